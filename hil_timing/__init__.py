"""Time as both programs see it: clocks (``clock.py``: the wall clock and a simulated one that
tests and simulated runs pass in), the one seconds-to-ticks rounding rule (``ticks.py``),
pacing policies for the loops (``pacing.py``), constant-size latency statistics
(``stats.py``) and the real-time settings of a program's time-critical thread
(``realtime.py``: CPU pinning, SCHED_FIFO, the garbage collector between deadlines). No
sockets; no threads of its own.
"""
