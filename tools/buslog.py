"""The candump ``-L`` bus log (``bus.log``), written line for line as python-can's CanutilsLogWriter writes it
(tests compare the two byte for byte), but without a `can.Message` per frame: a lockstep tick's frames share
one timestamp string and go out in one write.

python-can's rules kept here: a timestamp below the first one written is replaced by the first; error frames
are written with id ``CAN_ERR_FLAG | CAN_ERR_BUSERROR`` (``200000080``) and no direction; remote frames as
``R``; every other line ends with `` R`` (received) or `` T`` (sent by the logging node).
"""
from __future__ import annotations

from pathlib import Path

from tools.errors import UserError
from tools.frames import Frame

_ERR_ID = "%08X" % (0x20000000 | 0x00000080)      # CAN_ERR_FLAG | CAN_ERR_BUSERROR, as python-can writes it
FLUSH_EVERY = 50                                   # ticks between flushes of the file


def _channel_name(channel) -> str:
    return f"can{channel}" if isinstance(channel, int) or str(channel).isdigit() else str(channel)


class CandumpWriter:
    def __init__(self, path: Path) -> None:
        try:
            self._file = open(path, "w", buffering=1 << 16)
        except OSError as exc:
            raise UserError(f"cannot write bus log {path}: {exc.strerror}; pick a writable --out") from exc
        self.path = Path(path)
        self.frames = 0
        self._first: float | None = None
        self._ticks = 0
        self._channels_seen: dict | None = None
        self._channel_names: dict[str, str] = {}

    def _stamp(self, timestamp: float) -> str:
        if self._first is None:
            self._first = timestamp or 0.0
        if timestamp is None or timestamp < self._first:
            timestamp = self._first
        return f"({timestamp:f}) "

    @staticmethod
    def _line(stamp: str, channel: str, fid: int, data: bytes, extended: bool, remote: bool, error: bool,
              direction: str) -> str:
        if error:
            ident, direction = _ERR_ID, ""
        else:
            ident = f"{fid:08X}" if extended else f"{fid:03X}"
        if remote:
            return f"{stamp}{channel} {ident}#R{direction}\n"
        return f"{stamp}{channel} {ident}#{data.hex().upper()}{direction}\n"

    def _names(self, channels: dict[str, str]) -> dict[str, str]:
        """Channel names as python-can writes them (a number n becomes can<n>), per bus; cached."""
        if channels is not self._channels_seen:
            self._channels_seen = channels
            self._channel_names = {b: _channel_name(c) for b, c in channels.items()}
        return self._channel_names

    def write(self, frame: Frame, channel: str, timestamp: float, is_rx: bool = True) -> None:
        self._file.write(self._line(self._stamp(timestamp), _channel_name(channel), frame.arbitration_id, frame.data,
                                    frame.is_extended, frame.is_remote, frame.is_error, " R" if is_rx else " T"))
        self.frames += 1

    def write_tick(self, t_own: float, own, t_replies: float, replies, channels: dict[str, str]) -> None:
        """One lockstep tick: the logging node's own frames (bus, id, data) at t_own, then the replies
        (Frames) at t_replies."""
        names = self._names(channels)
        stamp = self._stamp(t_own)
        lines = [f"{stamp}{names[bus]} {fid:03X}#{data.hex().upper()} T\n" for bus, fid, data in own]
        if replies:
            stamp = self._stamp(t_replies)
            line = self._line
            for f in replies:
                lines.append(line(stamp, names[f.bus], f.arbitration_id, f.data, f.is_extended, f.is_remote,
                                  f.is_error, " R"))
        self._file.write("".join(lines))
        self.frames += len(lines)
        self._ticks += 1
        if self._ticks % FLUSH_EVERY == 0:
            self._file.flush()

    def flush(self) -> None:
        if not self._file.closed:
            self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()
