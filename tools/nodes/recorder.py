"""The bench's recorder in the plant node: the run's outputs written while it runs.

- ``bus.log``: every frame, in lockstep at simulated time (the plant's frames of tick k at k·dt, the replies at
  k·dt + dt/2 in arbitration order), in real time in arrival order with bus timestamps;
- ``signals.csv``: one row per tick, taken when the plant sends tick k: the latest physical value of every
  signal as the plant's checking receiver (DLC, E2E CRC and counter, SecOC MAC and freshness, every message of
  both buses) has accepted it, i.e. the plant's own frames of tick k and every answer up to tick k-1, the
  order of bus.log; injected, corrupted, spoofed or replayed frames stay in bus.log but never reach
  signals.csv;
- ``plant.csv``: the truth row of every tick;
- the run's metrics (tools/runmetrics.py): each tick's truth row with the commands of the same tick's row;
- the measured bus load (exact bit stuffing, tools/busload.py), per bus.

The plant hands over the payloads of the messages accepted anew since the last row; everything else (decoding,
text, metrics, bit stuffing) happens in `drain`, in a process of its own when files are written
(tools/nodes/writer.py), so it runs beside the loop instead of in it.
"""
from __future__ import annotations

import math
from pathlib import Path

from tools.frames import TICK_MESSAGES, BusDatabase, Frame

CSV_FLUSH_ROWS = 500
# Lockstep bus logs start at this epoch (2000-01-01T00:00:00Z) instead of 0, which can-utils (log2asc) and Vector
# tools take for "no time"; the same for every run, so the logs stay byte-identical. signals.csv, plant.csv and
# the bus load keep simulated time from 0. Real-time logs carry the wall clock.
LOG_EPOCH_S = 946_684_800.0


def _segment_format(codec):
    """A message's signals.csv columns from its raw values: integers as they are, scaled signals as physical
    values rounded to 6 decimals (generated once per message: one call per changed message and row)."""
    parts = []
    for name in codec.signal_names + ("Counter",) * codec.e2e:
        scale = codec.scales[name]
        parts.append(f"{{v[{name!r}]}}" if scale == 1 else f"{{round(v[{name!r}] * {scale!r}, 6)!r}}")
    namespace: dict = {}
    exec(f"def fmt(v):\n    return f{','.join(parts)!r}\n", namespace)   # noqa: S102 - built from the DBC
    return namespace["fmt"]


def signal_codecs(db: BusDatabase) -> list:
    """The messages of signals.csv, in column order (by frame id; the tick frames carry no signal)."""
    return [c for c in sorted(db.by_id.values(), key=lambda c: c.frame_id) if c.name not in TICK_MESSAGES.values()]


class RunRecorder:
    """The outputs of one run from what the plant node hands over: rows as (slot, payload) of the messages that
    changed (slots: `signal_codecs` order), truth rows, and the frames of each tick."""

    def __init__(self, db: BusDatabase, log_path: Path | None, signals_path: Path | None, truth_path: Path | None,
                 log_channels: dict[str, str], metrics=None, busload: bool = True) -> None:
        from plant_sim import CSV_COLUMNS

        if log_path is not None:
            from tools.canbus import open_log

            self.log = open_log(log_path)
        else:
            self.log = None
        self.channels = log_channels
        self.metrics = metrics
        self.rows = 0
        self.codecs = signal_codecs(db)
        self.columns = [f"{c.name}.{s}" for c in self.codecs for s in c.signal_names + ("Counter",) * c.e2e]
        self._formats = [_segment_format(c) for c in self.codecs]
        self._segments = [",".join([""] * (len(c.signal_names) + c.e2e)) for c in self.codecs]
        self._latest: list[dict | None] = [None] * len(self.codecs)       # values as of the last row drained
        self._slot = {c.name: i for i, c in enumerate(self.codecs)}
        self._signals = open(signals_path, "w", buffering=1 << 16) if signals_path is not None else None
        if self._signals is not None:
            self._signals.write(",".join(["t", "tick"] + self.columns) + "\n")
        self._truth = open(truth_path, "w", buffering=1 << 16) if truth_path is not None else None
        if self._truth is not None:
            self._truth.write(",".join(CSV_COLUMNS) + "\n")
            # Time to the microsecond, the rest to 9 significant digits (far below sensor resolution)
            self._truth_format = ",".join(["%.6f"] + ["%.9g"] * (len(CSV_COLUMNS) - 1)) + "\n"
        self._truth_rows: dict[int, tuple] = {}     # tick -> truth row, until its signals row is drained
        self._row_queue: list[tuple] = []           # (tick, t, changed buffers) not yet drained
        self._log_queue: list[tuple] = []
        self._truth_lines: list[str] = []
        self._csv_lines: list[str] = []
        self.load = None
        if busload:
            from tools.busload import LoadMeter

            self.load = LoadMeter()

    def row(self, tick: int, t: float, changed: list) -> None:
        """Tick k's signals row: (slot, payload) of each message accepted anew since the last row."""
        self._row_queue.append((tick, t, changed))

    def truth(self, tick: int, row: tuple) -> None:
        self._truth_rows[tick] = row

    def lockstep_tick(self, tick: int, t_own: float, own, t_replies: float, replies) -> None:
        """A finished lockstep tick for bus.log: the plant's frames (bus, id, data) at t_own, then the replies
        (sorted) at t_replies."""
        self._log_queue.append((t_own, own, t_replies, replies))

    def frames(self, frames, stamps, own: bool, log_offset: float = 0.0) -> None:
        """Real time: frames for bus.log in arrival order with their timestamps (own: sent by the plant); in
        lockstep (the late frames after the stop tick) simulated stamps, logged `log_offset` later."""
        log, load, channels = self.log, self.load, self.channels
        for frame, t in zip(frames, stamps):
            if log is not None:
                log.write(frame, channels.get(frame.bus, frame.bus), t + log_offset, is_rx=not own)
            if load is not None:
                load.add_frame(frame.bus, frame.arbitration_id, frame.data, frame.is_extended, frame.is_remote, t)

    # ---- the deferred part ------------------------------------------------------------------
    def drain(self) -> None:
        """Write what the ticks so far have left: log lines, signals rows, truth rows, metrics, bus load."""
        if self._log_queue:
            log, load, channels = self.log, self.load, self.channels
            for t_own, own, t_replies, replies in self._log_queue:
                if log is not None:
                    log.write_tick(t_own + LOG_EPOCH_S, own, t_replies + LOG_EPOCH_S, replies, channels)
                if load is not None:
                    load.add_tick(t_own, own, t_replies, replies)
            self._log_queue.clear()
        rows = self._row_queue
        done = 0
        for tick, t, changed in rows:
            row = self._truth_rows.pop(tick, None)
            if row is None:
                break                                # this tick's truth row is not in yet
            done += 1
            self._take_row(tick, t, changed, row)
        if done:
            del rows[:done]
        if len(self._truth_lines) >= CSV_FLUSH_ROWS:
            self._flush()

    def _take_row(self, tick: int, t: float, changed, truth_row) -> None:
        latest, segments, formats, codecs = self._latest, self._segments, self._formats, self.codecs
        for i, data in changed:
            values = latest[i]
            if values is None:
                values = latest[i] = {}
            codecs[i].decode_into(data, values)
            segments[i] = formats[i](values)
        if self._signals is not None:
            self._csv_lines.append(f"{t:.6f},{tick}," + ",".join(segments) + "\n")
        self.rows += 1
        if self._truth is not None:
            self._truth_lines.append(self._truth_format % truth_row)
        if self.metrics is not None:
            self.metrics.add(truth_row, self.physical("PRESSURE_CMD", "PressureCmd"),
                             self.physical("MOTOR_CMD", "CurrentCmd"))

    def physical(self, message: str, signal: str) -> float:
        """A signal's value in the row being taken (nan before its message's first accepted frame)."""
        i = self._slot[message]
        values = self._latest[i]
        if values is None:
            return math.nan
        return values[signal] * self.codecs[i].scales[signal]

    def _flush(self) -> None:
        if self._truth is not None and self._truth_lines:
            self._truth.write("".join(self._truth_lines))
        if self._signals is not None and self._csv_lines:
            self._signals.write("".join(self._csv_lines))
        self._truth_lines.clear()
        self._csv_lines.clear()

    def close(self) -> None:
        self.drain()
        for tick in sorted(self._truth_rows):       # ticks without a row (none in a normal run)
            if self._truth is not None:
                self._truth_lines.append(self._truth_format % self._truth_rows[tick])
        self._truth_rows.clear()
        self._flush()
        for f in (self._signals, self._truth):
            if f is not None:
                f.close()
        if self.log is not None:
            self.log.close()

    def results(self, dt: float) -> dict:
        """What the run's summary takes from the recorder (after close)."""
        out = {"log_frames": self.log.frames if self.log is not None else 0, "signals_rows": self.rows}
        if self.metrics is not None:
            out["metrics"] = self.metrics.result(dt)
        if self.load is not None:
            out["bus_load"] = {bus: {k: e[k] for k in ("frames", "bits", "duration_s", "load")}
                               for bus, e in self.load.result().items()}
        return out
