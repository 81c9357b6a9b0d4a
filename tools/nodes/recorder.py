"""The bench's recorder: the run's outputs written while it runs, from the frames as bus.log has them.

- ``bus.log``: every frame, in lockstep at simulated time (the plant's frames of tick k at k·dt, the replies at
  k·dt + dt/2 in arbitration order), in real time in arrival order with bus timestamps;
- ``signals.csv``: one row per brake-bus tick frame: the latest physical value of every signal a checking
  receiver (DLC, E2E CRC and counter, SecOC MAC and freshness, every message of both buses: the bench's bus
  monitor) has accepted so far, in log order; injected, corrupted, spoofed or replayed frames stay in bus.log
  but never reach signals.csv;
- ``plant.csv``: the truth row of every tick;
- the run's metrics (tools/runmetrics.py): each tick's truth row with the commands of the same tick's row;
- the measured bus load (exact bit stuffing, tools/busload.py), per bus.

The plant node hands over each tick's frames and truth row; everything else (checking, decoding, text,
metrics, bit stuffing) happens in `drain`: beside an in-process run in a process of its own
(tools/nodes/writer.py), in the plant node's process after it has sent the next tick otherwise.
"""
from __future__ import annotations

import math
from pathlib import Path

from tools.frames import BASE_PERIOD_MS, TICK_MESSAGES, BusDatabase, Frame, RxValidator

ALL_RECEIVERS = ("ABS", "EMA", "PLANT", "MOTOR_DRIVE")
CSV_FLUSH_ROWS = 500
# Lockstep bus logs start at this epoch (2000-01-01T00:00:00Z) instead of 0, which can-utils (log2asc) and Vector
# tools take for "no time"; the same for every run, so the logs stay byte-identical. signals.csv, plant.csv and
# the bus load keep simulated time from 0. Real-time logs carry the wall clock.
LOG_EPOCH_S = 946_684_800.0
TICK_S = BASE_PERIOD_MS / 1000.0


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


class SignalTap:
    """The bus monitor: a checking receiver of every message on both buses, kept as the signals.csv columns."""

    def __init__(self, db: BusDatabase, secoc_keys: dict | None) -> None:
        secoc = None
        carriers: dict[int, int] = {}
        if secoc_keys is not None:
            from tools.secoc import SecocRx, secured_pdus

            pdus = secured_pdus(db)
            secoc = SecocRx(db, secoc_keys, list(pdus))
            carriers = {p.carrier.frame_id: p.authentic.frame_id for p in pdus.values() if not p.in_frame}
        self.rx = RxValidator(db, ALL_RECEIVERS, secoc=secoc)
        self.codecs = [c for c in db.cyclic if c.name not in TICK_MESSAGES.values()]   # not ISO-TP/XCP payloads
        self.columns = [f"{c.name}.{s}" for c in self.codecs for s in c.signal_names + ("Counter",) * c.e2e]
        self._slot = {c.frame_id: i for i, c in enumerate(self.codecs)}
        self._formats = [_segment_format(c) for c in self.codecs]
        self._entries = [self.rx.rx[c.frame_id] for c in self.codecs]
        self.segments = [",".join([""] * (len(c.signal_names) + c.e2e)) for c in self.codecs]
        self._dirty: set[int] = set()
        self._also = carriers            # a collection's MAC frame also commits its authentic frame
        self.brake_tick_id = db[TICK_MESSAGES["brake"]].frame_id
        self.tick = 0

    def feed(self, frame: Frame) -> bool:
        """One frame in log order; True if it is the brake bus's tick frame (a signals.csv row is due)."""
        fid = frame[0]
        if fid == self.brake_tick_id and not frame[5] and len(frame[1]) >= 4:
            self.tick = int.from_bytes(frame[1][:4], "little")
            return True
        slot = self._slot.get(fid)
        if slot is not None and self.rx.accept(frame, self.tick) is not None:
            self._dirty.add(slot)
            other = self._also.get(fid)
            if other is not None:
                self._dirty.add(self._slot[other])
        return False

    def line(self, t: float) -> str:
        """The signals.csv row as of now."""
        if self._dirty:
            segments, formats, entries = self.segments, self._formats, self._entries
            for i in self._dirty:
                segments[i] = formats[i](entries[i].values)
            self._dirty.clear()
        return f"{t:.6f},{self.tick}," + ",".join(self.segments) + "\n"

    def physical(self, message: str, signal: str) -> float:
        """Latest accepted value of a signal (nan before the first)."""
        entry = self.rx.by_name.get(message)
        if entry is None or not entry.accepted:
            return math.nan
        return entry.values[signal] * entry.codec.scales[signal]


class RunRecorder:
    def __init__(self, db: BusDatabase, log_path: Path | None, signals_path: Path | None, truth_path: Path | None,
                 log_channels: dict[str, str], secoc_keys: dict | None, metrics=None, busload: bool = True,
                 truth_every: int = 1, host_watch: bool = False) -> None:
        from plant_sim import CSV_COLUMNS

        if log_path is not None:
            from tools.canbus import open_log

            self.log = open_log(log_path)
        else:
            self.log = None
        self.channels = log_channels
        self.tap = SignalTap(db, secoc_keys)
        self.metrics = metrics
        self.rows = 0
        self._signals = open(signals_path, "w", buffering=1 << 16) if signals_path is not None else None
        if self._signals is not None:
            self._signals.write(",".join(["t", "tick"] + self.tap.columns) + "\n")
        self._truth = open(truth_path, "w", buffering=1 << 16) if truth_path is not None else None
        if self._truth is not None:
            self._truth.write(",".join(CSV_COLUMNS) + "\n")
            # Time to the microsecond, the rest to 9 significant digits (far below sensor resolution)
            self._truth_format = ",".join(["%.6f"] + ["%.9g"] * (len(CSV_COLUMNS) - 1)) + "\n"
        self._truth_every = truth_every               # plant.csv: every truth row, or every n-th (a light run)
        self._truth_rows: dict[int, tuple] = {}     # tick -> truth row, until its signals row is taken
        self._rows: list[tuple] = []                # (tick, p_cmd, i_cmd) of signals rows awaiting their truth row
        self._ticks: list[tuple] = []               # lockstep ticks not yet drained
        self._truth_lines: list[str] = []
        self._csv_lines: list[str] = []
        self.watch = None
        if host_watch:                              # real time: stalls of the host and FAILSAFE episodes
            from tools.hoststall import HostWatch

            self.watch = HostWatch(db)
        self.load = None
        if busload:
            from tools.busload import LoadMeter

            self.load = LoadMeter()

    # ---- inputs (cheap: the plant's tick) ----------------------------------------------------
    def truth(self, tick: int, row: tuple) -> None:
        self._truth_rows[tick] = row

    def lockstep_tick(self, tick: int, t_own: float, own, t_replies: float, replies) -> None:
        """A finished lockstep tick: the plant's frames (bus, id, data) at t_own, then the replies (sorted)."""
        self._ticks.append((t_own, own, t_replies, replies))

    def frames(self, frames, stamps, own: bool, log_offset: float = 0.0) -> None:
        """Real time: frames for bus.log in arrival order with their timestamps (own: sent by the plant); in
        lockstep (the late frames after the stop tick) simulated stamps, logged `log_offset` later."""
        log, load, channels, feed = self.log, self.load, self.channels, self.tap.feed
        watch = None if own else self.watch
        for frame, t in zip(frames, stamps):
            if watch is not None:
                watch.frame(frame.arbitration_id, t, self.tap.tick * TICK_S)
            if log is not None:
                log.write(frame, channels.get(frame.bus, frame.bus), t + log_offset, is_rx=not own)
            if load is not None:
                load.add_frame(frame.bus, frame.arbitration_id, frame.data, frame.is_extended, frame.is_remote, t)
            if feed(frame):
                self._row(t)
        self._pair()

    # ---- the deferred part ------------------------------------------------------------------
    def drain(self) -> None:
        """Write what the ticks so far have left: log lines, signals rows, truth rows, metrics, bus load."""
        if self._ticks:
            log, load, channels, feed = self.log, self.load, self.channels, self.tap.feed
            new_frame = tuple.__new__
            for t_own, own, t_replies, replies in self._ticks:
                if log is not None:
                    log.write_tick(t_own + LOG_EPOCH_S, own, t_replies + LOG_EPOCH_S, replies, channels)
                if load is not None:
                    load.add_tick(t_own, own, t_replies, replies)
                for bus, fid, data in own:
                    if feed(new_frame(Frame, (fid, data, len(data), bus, 0.0, False, False, False))):
                        self._row(t_own)
                for frame in replies:
                    if feed(frame):
                        self._row(t_replies)
            self._ticks.clear()
        self._pair()
        if len(self._truth_lines) >= CSV_FLUSH_ROWS:
            self._flush()

    def _row(self, t: float) -> None:
        tap = self.tap
        line = tap.line(t)
        if self._signals is not None:
            self._csv_lines.append(line)
        self.rows += 1
        mode = tap.physical("ABS_STATUS", "Mode")
        if self.watch is not None:
            self.watch.mode(tap.tick * TICK_S, mode, tap.physical("AIRCRAFT_SPEED", "Vx"))
        self._rows.append((tap.tick, tap.physical("PRESSURE_CMD", "PressureCmd"), tap.physical("MOTOR_CMD", "CurrentCmd"),
                           mode))

    def _pair(self) -> None:
        """Each tick's truth row meets the commands of the same tick's signals row, in order."""
        rows, truths = self._rows, self._truth_rows
        done = 0
        for tick, p_cmd, i_cmd, abs_mode in rows:
            row = truths.pop(tick, None)
            if row is None:
                break                                # this tick's truth row is not in yet
            done += 1
            if self._truth is not None and tick % self._truth_every == 0:
                self._truth_lines.append(self._truth_format % row)
            if self.metrics is not None:
                self.metrics.add(row, p_cmd, i_cmd, abs_mode)
        if done:
            del rows[:done]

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
        out = {"log_frames": self.log.frames if self.log is not None else 0, "signals_rows": self.rows,
               "monitor_rejected": self.tap.rx.frames_rejected,
               "monitor_rejected_by_reason": {k: v for k, v in self.tap.rx.rejected_by_reason().items() if v}}
        if self.metrics is not None:
            out["metrics"] = self.metrics.result(dt)
        if self.watch is not None:
            out["host_watch"] = self.watch.results(self.tap.tick * TICK_S)
        if self.load is not None:
            out["bus_load"] = {bus: {k: e[k] for k in ("frames", "bits", "duration_s", "load")}
                               for bus, e in self.load.result().items()}
        return out
