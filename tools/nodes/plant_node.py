"""The plant on the bus: sensors and the pilot's pedal out, motor current command in; owner of time.

Lockstep tick k: `begin_tick(k)` returns the sensor frames due at k and last the tick frames; the
loop sends them and feeds every reply to `on_frame`; once `missing(k)` is empty (or the wall-clock
timeout counts a missed deadline) `end_tick(k)` applies the commands and integrates the plant to
(k+1)·dt. `record_pending()` then hands the finished ticks to the recorder (bus.log, signals.csv,
plant.csv, metrics: tools/nodes/recorder.py); the loops call it right after sending the next tick, so the
recording overlaps the controllers' computation.

The bus log in lockstep mode is in simulated time: the plant's frames of tick k at k·dt, then the
nodes' replies at k·dt + dt/2 in CAN arbitration order (lowest id first), which is the order a real
bus gives frames queued at the same instant. So the log does not depend on process scheduling and
two runs of a scenario give the same file byte for byte.
"""
from __future__ import annotations

import math

from tools.frames import BASE_PERIOD_MS, TICK_MESSAGES, BusDatabase, Frame, RxValidator

Outgoing = tuple[str, int, bytes]
DT = BASE_PERIOD_MS / 1000.0
LOST_AFTER_MISSES = 3          # consecutive missed deadlines after which the plant stops waiting for a node
RELEASE_V_MIN = 4.0            # the released-brake bound of a friction jump: wheels spun back under the new bound, or
RELEASE_T_MAX = 10.0           # the aircraft below this speed (the ABS's cut-out), or this long (s)


def release_bound(plant, lam_max: float, v_min: float = RELEASE_V_MIN) -> float:
    """The time a wheel needs, from now, to be back under the slip bound `lam_max` with its brake released as fast
    as the actuator can (a copy of the plant: the motor driven backwards at the drive's current limit until the
    pads are off, then the drive disabled; EMA bypassed: pressure 0 at once). The physical bound of any anti-skid's
    recovery after a jump to a lower-friction surface (docs/campaigns.md, recovery_allowed_s)."""
    import copy

    twin = copy.deepcopy(plant)
    t0 = twin.t
    while max(twin.slip) >= lam_max and twin.v_x > v_min and twin.t - t0 < RELEASE_T_MAX:
        if twin._mode_direct:
            twin.set_brake_pressure(0.0)
        elif twin.p_brake_kg > 0.0:
            twin.set_motor_current_cmd(-twin.cfg.I_max, enable=True)
        else:
            twin.set_motor_current_cmd(0.0, enable=False)
        twin.step(DT)
    return round(twin.t - t0, 4)


def _frame_id(frame: Frame) -> int:
    return frame.arbitration_id


class PlantNode:
    def __init__(self, db: BusDatabase, plant, pilot, expected: list[str], senders: dict[str, str],
                 recorder=None, ema_only: bool = False, stop_at_standstill: bool = True,
                 duration: float | None = None, max_duration: float = 120.0, faults: list | None = None,
                 seed: int = 0, secoc_keys: dict | None = None, linger_s: float = 0.0,
                 actuator: str = "ema", scripted: list | None = None) -> None:
        from tools.faults import FaultInjector, SensorFaults, tick_of

        self.db = db
        self.plant = plant
        self.pilot = pilot
        self.actuator = actuator                   # "ema": MOTOR_CMD drives the motor; "ideal": PRESSURE_CMD at the brake
        roles = ("MOTOR_DRIVE", "PLANT") + (("EMA",) if actuator == "ideal" else ())
        secoc_rx = None
        if secoc_keys is not None and actuator == "ideal":       # the ideal actuator takes PRESSURE_CMD itself
            from tools.secoc import SecocRx

            secoc_rx = SecocRx(db, secoc_keys, ["PRESSURE_CMD"])
        self.validator = RxValidator(db, roles, secoc=secoc_rx)
        self.expected = [db[n] for n in expected]
        self.sender_of = senders                   # message name -> node name (for deadline reports)
        self.expected_counter = {c.frame_id: 0 for c in self.expected}
        # the replies due at tick k, per k modulo the cycles' common multiple: (frame id, name, sender)
        cycle = math.lcm(*(c.period_ticks for c in self.expected if c.period_ticks)) if self.expected else 1
        self._due = [[(c.frame_id, c.name, senders[c.name]) for c in self.expected
                      if c.period_ticks and k % c.period_ticks == 0] for k in range(cycle)]
        tx = db.sent_by("PLANT") + db.sent_by("MOTOR_DRIVE")
        if ema_only:
            tx = [c for c in tx if c.name in ("MOTOR_FB",) or c.name in TICK_MESSAGES.values()]
        ticks = [c for c in tx if c.name in TICK_MESSAGES.values()]
        self.sensor_tx = sorted((c for c in tx if c not in ticks), key=lambda c: c.frame_id)
        self.tick_tx = sorted(ticks, key=lambda c: -c.frame_id)   # actuator bus tick first, brake last
        self.counters = {c.name: 0 for c in self.sensor_tx}
        self.secoc_tx = None
        if secoc_keys is not None:
            from tools.secoc import SecocTx

            self.secoc_tx = SecocTx(db, secoc_keys, [c.name for c in self.sensor_tx])
        self.crypto_of = {}         # carrier name -> authentic name (secured PDU collections)
        in_frame = set()
        if self.secoc_tx is not None:
            self.crypto_of = {p.carrier.name: p.name for p in self.secoc_tx.pdus.values() if not p.in_frame}
            in_frame = {n for n, p in self.secoc_tx.pdus.items() if p.in_frame}
        self._sensor_plan = [(c, c.period_ticks, self.crypto_of.get(c.name), c.name in in_frame)
                             for c in self.sensor_tx]
        self.faults = faults or []
        self.injector = FaultInjector(self.faults, "plant", {c.frame_id: c.name for c in self.sensor_tx}, seed)
        self.sensor_faults = SensorFaults(self.faults, seed)
        self.supply_faults = [f for f in self.faults if f["type"] == "supply_sag"]
        # restarted nodes booting: (node, first tick, end tick) not waited for (tools/faults.py RESTART_BOOT_MS)
        self._booting = [(f["node"], tick_of(f["start"]), tick_of(f["start"] + f.get("boot_ms", 0.0) / 1000.0))
                         for f in self.faults if f["type"] == "restart"]
        # ... for the lockstep loop: at the first tick the node's process leaves, for the last it must have joined
        # again (tools/nodes/engine.py); its first frames then restart the alive counters (`_resync`)
        self.restart_ticks: dict[int, list] = {}
        for node, first, end in self._booting:
            self.restart_ticks.setdefault(first, []).append((node, True))
            self.restart_ticks.setdefault(end, []).append((node, False))
        self.u_supply_nominal = getattr(getattr(plant, "cfg", None), "U_supply", None)
        # scripted bus clients driven by the plant's clock (a campaign's tester, calibration steps): ScriptedClient
        self.scripted = list(scripted or [])
        # what the plant looks at besides the replies it waits for, by id: the scripted clients' replies, and the
        # ECUs' answers to a tester's ECUReset (the ECU reboots: not waited for while it boots, then its alive
        # counters start again, which the plant follows: tools/diag/reset.py)
        from tools.diag.reset import reset_watch

        self._resets = reset_watch(db, senders)
        self._watch: dict[int, list] = {fid: [self._reset_announced] for fid in self._resets}
        for client in self.scripted:
            for fid in client.rx_ids:
                self._watch.setdefault(fid, []).append(client.on_frame)
        self._resync: set[int] = set()             # expected ids whose counter is taken afresh (a reset node)
        self.linger_s = linger_s
        self.recorder = recorder
        self._pending: list = []
        self.duration = duration
        self.max_duration = max_duration
        self.stop_at_standstill = stop_at_standstill
        self.arrived: set[int] = set()
        self.replies: list[Frame] = []
        self.own: list[Outgoing] = []
        self.deadline_misses = 0
        self.missed_by: dict[str, int] = {}
        self.consecutive_misses: dict[str, int] = {}
        self.lost_nodes: set[str] = set()
        self.frames_tx = 0
        self.frames_rx = 0
        self.ticks = 0
        self.stop_sent = False
        self.stop_time_s: float | None = None
        self.stop_distance_m: float | None = None
        self.motor_cmd = self.db["MOTOR_CMD"]
        self._motor_entry = self.validator.by_name["MOTOR_CMD"]
        self._pcmd_entry = self.validator.by_name.get("PRESSURE_CMD")
        self._current_scale = self.motor_cmd.scales["CurrentCmd"]
        self.last_truth: tuple | None = None
        runway = getattr(getattr(plant, "cfg", None), "runway", None)
        self._segments = list(runway.segments) if runway is not None else []
        self._segment = 0
        self.release_bounds: dict[int, float] = {}      # runway segment -> released-brake bound at its entry, s
        self._values = {"WHEEL_SPEED": {}, "AIRCRAFT_SPEED": {}, "PILOT_BRAKE": {}, "MOTOR_FB": {}}
        self._ws_values, self._ac_values, self._pb_values, self._fb_values = (
            self._values[n] for n in ("WHEEL_SPEED", "AIRCRAFT_SPEED", "PILOT_BRAKE", "MOTOR_FB"))

    # --- one tick -----------------------------------------------------------------------------
    def should_stop(self) -> bool:
        t = self.plant.t
        if self.duration is not None:
            return t >= self.duration - 1e-9
        if self.stop_at_standstill and self.plant.stopped:
            return True
        return t >= self.max_duration - 1e-9

    def sensor_values(self, tick: int) -> dict:
        """Physical values of the sensor frames at this tick (sensor faults applied), by message and signal."""
        om, v_x, wow, p_kg, i_a, w_m = self.plant.read_sensors()
        v = self._values
        ws, ac, fb = self._ws_values, self._ac_values, self._fb_values
        ws["Omega1"] = om[0]
        ws["Omega2"] = om[1] if len(om) > 1 else om[0]
        ac["Vx"] = v_x
        ac["WeightOnWheels"] = 1 if wow else 0
        self._pb_values["PilotDemand"] = self.pilot(self.plant.t)
        fb["MotorCurrent"] = i_a
        fb["MotorSpeed"] = w_m
        fb["PressureSensor"] = p_kg
        if self.sensor_faults:
            v = self.sensor_faults.apply(tick, {k: dict(d) for k, d in v.items()})
        return v

    def begin_tick(self, tick: int) -> list[Outgoing]:
        """The frames of tick k: the sensor frames due, then the tick frames."""
        if self.restart_ticks and tick in self.restart_ticks:
            for node, leaving in self.restart_ticks[tick]:
                if leaving:                          # a restart fault: the node's process leaves at this tick
                    self._follow_restart(node)
        stop = self.should_stop()
        self.stop_sent = stop
        values = self.sensor_values(tick)
        out: list[Outgoing] = []
        sent: dict[str, bytes] = {}
        counters = self.counters
        for codec, period, authentic, protect in self._sensor_plan:
            if not period or tick % period:
                continue
            name = codec.name
            counter = counters[name]
            if authentic is not None:
                if authentic not in sent:
                    continue
                data = self.secoc_tx.crypto_pdu(authentic, sent[authentic], tick, counter)
            else:
                data = codec.encode_physical(values[name], counter)
                if protect:
                    data = self.secoc_tx.protect(name, data, tick)
            sent[name] = data
            out.append((codec.bus, codec.frame_id, data))
            counters[name] = (counter + 1) & 0xF
        if self.injector:
            out = self.injector.apply(tick, out)
            if stop:
                out.extend(self.injector.flush())
        for client in self.scripted:
            sent = client.frames_at(tick)
            if sent:
                out.extend(sent)
        tick_data = (tick & 0xFFFFFFFF).to_bytes(4, "little") + bytes([1 if stop else 0])
        for codec in self.tick_tx:
            out.append((codec.bus, codec.frame_id, tick_data))
        self.arrived = set()
        self.replies = []
        self.own = out
        self.frames_tx += len(out)
        return out

    def on_frame(self, frame: Frame) -> None:
        self.frames_rx += 1
        self.replies.append(frame)
        accepted = self.validator.accept(frame, self.ticks)
        fid = frame[0]
        if fid in self._watch and not frame[5]:        # (rarely: `in`, not a .get call, on every frame)
            for watch in self._watch[fid]:
                watch(frame, self.ticks)
        expected = self.expected_counter.get(fid)
        if expected is not None and not frame[5]:
            # A node's answer for this tick: intact (DLC, CRC) and carrying the counter value due now,
            # so a late answer to an earlier tick is not taken for this one. (Intact but refused by the receive
            # checks, e.g. a counter jump after a dropped frame, still answers the tick.)
            data = frame[1]
            codec = self.db.by_id[fid]
            if self._resync and fid in self._resync and len(data) == frame[2] == codec.length \
                    and codec.crc_ok(data):
                self._resync.discard(fid)           # the first frame of a node that has rebooted
                expected = self.expected_counter[fid] = data[1] & 0xF
            if (accepted is not None or (len(data) == frame[2] == codec.length and codec.crc_ok(data))) \
                    and (data[1] & 0xF) == expected:
                self.arrived.add(fid)

    def _reset_announced(self, frame: Frame, tick: int) -> None:
        from tools.diag.reset import is_reset_answer
        from tools.faults import RESTART_BOOT_MS, tick_of

        if not is_reset_answer(frame):
            return
        node = self._resets[frame[0]]
        self._booting.append((node, tick + 1, tick + 1 + tick_of(RESTART_BOOT_MS / 1000.0)))
        self._follow_restart(node)

    def _follow_restart(self, node: str) -> None:
        """The node's next frames are its first after a restart: their alive counters start again."""
        self._resync.update(fid for fid, _name, sender in (e for due in self._due for e in due) if sender == node)

    def on_frames(self, frames: list[Frame]) -> None:
        on_frame = self.on_frame
        for frame in frames:
            on_frame(frame)

    def missing(self, tick: int) -> list[str]:
        arrived, lost = self.arrived, self.lost_nodes
        if self._booting:
            lost = lost | {node for node, first, end in self._booting if first <= tick < end}
        return [name for fid, name, sender in self._due[tick % len(self._due)]
                if fid not in arrived and sender not in lost]

    def end_tick(self, tick: int) -> None:
        due = self._due[tick % len(self._due)]
        late = self.missing(tick)
        if late:
            self.deadline_misses += 1
            late_nodes = {self.sender_of[name] for name in late}
            for node in late_nodes:
                self.missed_by[node] = self.missed_by.get(node, 0) + 1
                self.consecutive_misses[node] = self.consecutive_misses.get(node, 0) + 1
                if self.consecutive_misses[node] >= LOST_AFTER_MISSES:
                    self.lost_nodes.add(node)
        else:
            late_nodes = ()
        consecutive = self.consecutive_misses
        counters = self.expected_counter
        for fid, _name, sender in due:
            if sender not in late_nodes and consecutive.get(sender):
                consecutive[sender] = 0
            counters[fid] = (counters[fid] + 1) & 0xF
        if self.recorder is not None:
            replies = self.replies
            if len(replies) > 1:
                replies = sorted(replies, key=_frame_id)
            self._pending.append((tick, self.own, replies))
        self._advance(tick)

    def _advance(self, tick: int) -> None:
        """Apply the commands of tick k, record the truth at k·dt, integrate to (k+1)·dt."""
        self.apply_commands(tick)
        if self.supply_faults:
            self.apply_plant_faults(tick)
        self.record_truth(tick)
        if not self.stop_sent:
            self.plant.step(DT)
        self.ticks += 1

    def apply_plant_faults(self, tick: int) -> None:
        """Supply-voltage sag of the motor drive (a plant configuration hook, the physics stays truthful)."""
        if self.u_supply_nominal is None:
            return
        from tools.faults import active

        factor = 1.0
        for f in self.supply_faults:
            if active(f, tick):
                factor = min(factor, f["factor"])
        self.plant.ema.u_s = self.u_supply_nominal * factor

    def record_pending(self) -> None:
        """Hand the finished lockstep ticks to the recorder (after the next tick has been sent)."""
        if not self._pending:
            return
        rec = self.recorder
        for tick, own, replies in self._pending:
            t = tick * DT
            rec.lockstep_tick(tick, t, own, t + 0.5 * DT, replies)
        self._pending.clear()
        rec.drain()

    def flush_replies(self, wall_time: float) -> None:
        """Real time: record what arrived since the last tick, in arrival order, with its bus timestamps."""
        if self.recorder is not None and self.replies:
            self.recorder.frames(self.replies, [f.timestamp or wall_time for f in self.replies], own=False)
        self.replies = []

    def end_tick_realtime(self, tick: int, wall_time: float) -> None:
        if self.recorder is not None:
            own = [Frame(fid, data, len(data), bus) for bus, fid, data in self.own]
            self.recorder.frames(own, [wall_time] * len(own), own=True)
        self._advance(tick)
        if self.recorder is not None and tick % 10 == 0:
            self.recorder.drain()

    def apply_commands(self, tick: int) -> None:
        if self.actuator == "ideal":
            entry = self._pcmd_entry
            if self.validator.entry_valid(entry, tick):
                self.plant.set_brake_pressure(entry.values["PressureCmd"] * entry.codec.scales["PressureCmd"])
            else:
                self.plant.set_brake_pressure(0.0)
            return
        entry = self._motor_entry
        if self.validator.entry_valid(entry, tick):
            raw = entry.values
            self.plant.set_motor_current_cmd(raw["CurrentCmd"] * self._current_scale,
                                             enable=bool(raw.get("DriveEnable", 1)))
        else:
            # No fresh valid command: the drive's own safe state is to disable (coast) the motor.
            self.plant.set_motor_current_cmd(0.0, enable=False)

    def record_truth(self, tick: int) -> None:
        segs = self._segments
        if len(segs) > 1 and self._segment + 1 < len(segs) and self.plant.x >= segs[self._segment + 1].x_start:
            while self._segment + 1 < len(segs) and self.plant.x >= segs[self._segment + 1].x_start:
                self._segment += 1
            self.release_bounds[self._segment] = release_bound(self.plant, segs[self._segment].lambda_max)
        row = self.last_truth = self.plant.truth_row()
        if self.stop_time_s is None and self.plant.stopped:
            self.stop_time_s = row[0]
            self.stop_distance_m = row[7]
        if self.recorder is not None:
            self.recorder.truth(tick, row)

    def close(self) -> None:
        for client in self.scripted:
            client.close()
        if self.recorder is not None:
            self.record_pending()
            self.recorder.close()

    def stats(self) -> dict:
        last = self.plant.truth_row()
        rec = self.recorder.results(DT) if self.recorder is not None else {}
        out = {
            "name": "plant",
            "frames_tx": self.frames_tx,
            "frames_rx": self.frames_rx,
            "frames_rejected": self.validator.frames_rejected,
            "rejected_by_reason": self.validator.rejected_by_reason(),
            "ticks": self.ticks,
            "sim_time_s": round(self.plant.t, 6),
            "deadline_misses": self.deadline_misses,
            "missed_by_node": self.missed_by,
            "lost_nodes": sorted(self.lost_nodes),
            "stop_time_s": self.stop_time_s,
            "stop_distance_m": self.stop_distance_m if self.stop_distance_m is not None else last[7],
            "log_frames": rec.get("log_frames", 0),
            "signals_rows": rec.get("signals_rows", 0),
            "e2e": self.validator.e2e_report(),
            "faults": {**(self.injector.stats() if self.injector else {}),
                       "sensor_first_tick": self.sensor_faults.stats()["first_tick"]},
        }
        for key in ("metrics", "bus_load", "monitor_rejected", "monitor_rejected_by_reason", "host_watch"):
            if key in rec:
                out[key] = rec[key]
        for k, seg in enumerate((out.get("metrics") or {}).get("segments") or []):
            seg["release_bound_s"] = self.release_bounds.get(k, 0.0 if k == 0 else None)
        for client in self.scripted:
            out.update(client.stats())
        return out


class ScriptedClient:
    """A bus client driven by the plant's clock, in the plant's process (so that it is in lockstep with time and
    a run with it is as repeatable as one without): a campaign's scripted tester or calibration master. At tick
    k, `frames_at(k)` are sent with the plant's frames, before the tick frames (the ECUs take them in tick k);
    the replies of its `rx_ids` reach `on_frame`. Its results go into the plant's stats (`stats`)."""

    rx_ids: frozenset[int] = frozenset()

    def frames_at(self, tick: int) -> list[Outgoing]:
        return []

    def on_frame(self, frame: Frame, tick: int) -> None:
        """A reply of `rx_ids` (it answers tick `tick`)."""

    def stats(self) -> dict:
        return {}

    def close(self) -> None:
        """The run is over (write what it recorded)."""
