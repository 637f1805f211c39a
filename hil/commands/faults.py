"""The address helpers ``hil proxy`` and ``hil fault`` share, under their old import path
(``hil.faults.process`` and tests import them from here); they live in
:mod:`hil.commands._addresses`. Not a verb: ``hil proxy`` is ``proxy.py``, ``hil fault``
``fault.py``."""

from hil.commands._addresses import (DEFAULT_CONTROL, DEFAULT_LISTEN, DEFAULT_UPSTREAM,
                                     exposure_warning, format_address, is_loopback,
                                     parse_address)

__all__ = ["DEFAULT_CONTROL", "DEFAULT_LISTEN", "DEFAULT_UPSTREAM", "exposure_warning",
           "format_address", "is_loopback", "parse_address"]
