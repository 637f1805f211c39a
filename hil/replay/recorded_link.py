"""``hil replay --check``, lockstep: the controller's transport when the plant is a recording.

:class:`RecordedLockstepLink` has :class:`~controller_target.link.PlantLink`'s interface, as
the in-process runner's :class:`~hil.runners.inprocess.MemoryLockstepLink` has, so the
controller's own loop body (``controller_target/loop.py``, through
``Executive.run_lockstep``) drives the firmware. Its peer is the recording:

* ``recv_state`` gives the tick row's received state frame (the last one received in that
  row), decoded from its recorded bytes; before it, the row's recorded events replay in
  recorded order: an admin request is applied to the firmware (``--inject`` ones too), a
  recorded link loss is raised as the :class:`~controller_target.link.LinkLost` the loop
  saw (code and cause as recorded), so the loop's own reconnect path tells the firmware
  and resets the driver's delay lines;
* ``connect`` takes the recorded ``link_up`` that follows (the first one: the loop's first
  connection), whose cause the loop gives the firmware;
* ``send_command`` compares the encoded command with the row's recorded sent bytes; the
  first difference is kept as ``divergence`` and stops the loop.
"""

from __future__ import annotations

from typing import Callable

from controller_target.driver import command_frame
from controller_target.link import LinkLost
from protocol import Decoder, FrameKind, StateFrame, Wire, encode

from hil.errors import UserError


class RecordedLockstepLink:
    """The recording as the controller's plant, row by row (module docstring).

    ``rows``: how many tick rows to replay; ``rx_at``/``tx_at``: row -> the state frames received / commands sent in it (bytes);
    ``events``: row -> (kind, data) to replay before it; ``on_divergence(i, want, got)``:
    called on the first command that differs (it returns what :attr:`divergence` keeps);
    ``stop()``: ends the loop at the tick boundary."""

    address = "the recording"
    states_duplicated = states_missing = send_stalls = 0
    BATCH_ROWS = 4096   # raw wire: the rows' state frames are decoded this many at a time

    def __init__(self, fw, n: int, wire: str, rows: int, rx_at: dict, tx_at: dict,
                 events: dict, *, source: str, on_divergence: Callable, stop: Callable) -> None:
        self.fw = fw
        self.n = n
        self.wire = Wire.parse(wire)
        self.dec_state = Decoder(FrameKind.STATE, n, wire)
        self._batch = None        # raw wire: rows [_batch_at, _batch_end) decoded at once
        self._batch_at = self._batch_end = 0
        self.rows = rows          # the rows to replay (each has its frames)
        self.rx_at, self.tx_at, self.events = rx_at, tx_at, events
        self.source = source
        self.on_divergence = on_divergence
        self.stop = stop
        self.on_wire = None
        self.connected = False
        self.connects = 0
        self.link_up_cause = ""
        self.row = 0              # the tick row being replayed
        self._next_event = 0      # its next event to replay
        self._seq = 0
        self.divergence: dict | None = None

    def _event(self):
        evs = self.events.get(self.row, ())
        return evs[self._next_event] if self._next_event < len(evs) else None

    def connect(self, timeout_s: float, backoff_s: float = 0.0, backoff_max_s: float = 0.0,
                should_stop=None) -> None:
        ev = self._event()
        if ev is None or ev[0] != "link" or ev[1]["code"] != "link_up":
            raise UserError(f"{self.source}: the controller connects before tick row {self.row} "
                            "but the recording has no link_up event there; cannot check it")
        self._next_event += 1
        self.link_up_cause = ev[1]["cause"]
        self.connected = True
        self.connects += 1

    def close(self, graceful: bool = False) -> None:
        self.connected = False

    def recv_state(self, timeout_s: float):
        if self.row >= self.rows:   # the loop's shutdown: the recording has ended
            self.connected = False
            raise LinkLost(f"{self.source}: the recording ends", "closed")
        fw = self.fw
        while (ev := self._event()) is not None:
            self._next_event += 1
            kind, data = ev
            code = data.get("code")
            if kind == "admin":
                fw.apply_admin(data["request"])
            elif code == "shutdown":
                fw.link_event(code, data["cause"])
            elif code == "link_up":
                raise UserError(f"{self.source}: a link_up event at tick row {self.row} without "
                                "a link loss before it; cannot check it")
            else:
                self.connected = False
                raise LinkLost(data["cause"], code)
        if self.wire is Wire.RAW:
            return self._raw_state(self.row)
        self.dec_state.feed(self.rx_at[self.row][-1])
        return self.dec_state.next_frame()

    def _raw_state(self, row: int):
        """Raw wire: the row's state frame, decoded with the next rows in one batch by the
        same decoder (the same frames; a bad one fails at its own row with the same error:
        the batch stops before it and the decoder raises it when that row asks)."""
        if row >= self._batch_end:
            end = min(self.rows, row + self.BATCH_ROWS)
            self._batch, self._batch_at, self._batch_end = None, row, end
            frames = [self.rx_at[i][-1] for i in range(row, end)]
            if all(len(f) == self.dec_state.frame_bytes for f in frames):
                self.dec_state.feed(b"".join(frames))
                self._batch = self.dec_state.next_batch()
        batch = self._batch
        if batch is None:   # a frame of another size among them: row by row, as recorded
            self.dec_state.feed(self.rx_at[row][-1])
            return self.dec_state.next_frame()
        i = row - self._batch_at
        if i < batch.shape[0]:
            return StateFrame._trusted(batch[i, :self.n], batch[i, self.n:])
        return self.dec_state.next_frame()   # the bad frame the batch stopped at: its error

    def send_command(self, duty, *, ack: int = 0, sim_time_s: float = 0.0, enable: bool = True):
        cmd = command_frame(self._seq, duty, ack=ack, sim_time_s=sim_time_s, enable=enable)
        self._seq += 1
        if self.divergence is None and self.row < self.rows:   # (not the drives-off one)
            got, want = encode(cmd, self.wire), self.tx_at[self.row][0]
            if got != want:
                self.divergence = self.on_divergence(self.row, want, got)
                self.stop()
            self.row += 1
            self._next_event = 0
        return cmd


__all__ = ["RecordedLockstepLink"]
