"""Network faults between the controller and the plant (workflow 2).

* :mod:`.spec`: what a fault is (types, attributes, time window), validated; the live set.
* :mod:`.models`: the faults as pure, clock-driven stages of a byte stream (no I/O).
* :mod:`.proxy`: the asyncio TCP proxy that runs them (``hil proxy``).
* :mod:`.api`: its HTTP+JSON control API and the client (``hil fault``).
* :mod:`.process`: the proxy as a child process; :mod:`.bench`: what the proxy costs.
"""

from hil.faults.api import ControlClient, ControlError
from hil.faults.models import Close, Framing, Pipeline
from hil.faults.proxy import FaultProxy, ProxyConfig
from hil.faults.spec import (DOWNSTREAM, FAULT_TYPES, UPSTREAM, FaultError, FaultSet, FaultSpec,
                   parse_fault_spec)

__all__ = [
    "DOWNSTREAM", "FAULT_TYPES", "UPSTREAM", "Close", "ControlClient", "ControlError",
    "FaultError", "FaultProxy", "FaultSet", "FaultSpec", "Framing", "Pipeline", "ProxyConfig",
    "parse_fault_spec",
]
