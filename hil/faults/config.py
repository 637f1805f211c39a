"""The faults a configuration names (``link.faults``): parsed into a FaultSet, each bad
spec one UserError naming it. Light on purpose: ``hil up``'s parent checks the specs before
it starts the proxy without importing the cores (and numba's kernels with them)."""

from __future__ import annotations

from hil.errors import UserError
from hil_config.schema import Config

CLOSING = ("reset_peer", "limit_data", "slow_close")


def fault_set(cfg: Config, *, allow_closing: bool = False):
    """The FaultSet of ``cfg.link.faults`` (spec strings), or UserError naming the bad one
    (``allow_closing``: the TCP programs reconnect, in-process runs cannot)."""
    from hil.faults.spec import FaultError, FaultSet, parse_fault_spec

    faults = FaultSet()
    for i, text in enumerate(cfg.link.faults):
        try:
            spec = parse_fault_spec(text)
        except FaultError as exc:
            raise UserError(f"link.faults[{i + 1}] = {text!r}: {exc}") from None
        if not allow_closing and (spec.type in CLOSING or
                                  (spec.type == "stall" and spec.attributes.get("close"))):
            raise UserError(f"link.faults[{i + 1}] = {text!r}: a fault that closes the "
                            "connection is about TCP's close handshake, which in-process runs "
                            "do not have; use the TCP programs (hil up --via-proxy, hil fault "
                            "add)")
        try:
            faults.add(spec, 0.0)
        except FaultError as exc:
            raise UserError(f"link.faults[{i + 1}] = {text!r}: {exc}") from None
    return faults
