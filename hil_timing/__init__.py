"""Time as both programs see it: clocks (``clock.py``: the wall clock and a simulated one that
tests and simulated runs pass in), the one seconds-to-ticks rounding rule (``ticks.py``),
pacing policies for the loops (``pacing.py``), and constant-size latency statistics
(``stats.py``). No sockets, no threads.
"""
