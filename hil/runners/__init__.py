"""Ways to run a configuration: the two real programs (``launcher.py``), both cores in one process
in lockstep (``inprocess.py``) or on simulated realtime with link faults (``inprocess_rt.py``)."""
