"""A controller ECU on the bus: receive checks, a cyclic executive, E2E-protected transmission."""
from __future__ import annotations

from tools.frames import E2E_VALID, TICK_MESSAGES, BusDatabase, Frame, RxValidator

Outgoing = tuple[str, int, bytes]  # (bus, arbitration id, data)
MAX_DEFERRED = 256                 # frames held back while a tick has reached only some buses
NOTHING: tuple = ()                # what a frame that triggers no tick makes a node send


class PlannedFault(Exception):
    """A node fault of the run's fault list (kill, stop, restart) fires at this tick (tools/faults.py)."""

    def __init__(self, kind: str, tick: int, index: int) -> None:
        super().__init__(f"injected fault: {kind} at tick {tick}")
        self.kind, self.tick, self.index = kind, tick, index


def record_tick(node, frame: Frame, bus: str) -> tuple[int | None, bool]:
    """Note a tick frame of `bus` in node.last_tick_on_bus (and its stop request in node.stop_requested).
    Returns (k, stop): k is the tick to run now, once tick k has arrived on every bus of node.buses and has
    not run yet (a repeated tick frame does not run it again); otherwise None."""
    data = frame.data
    tick = int.from_bytes(data[0:4], "little")
    stop = bool(data[4] & 1)
    seen = node.last_tick_on_bus
    seen[bus] = tick
    if stop:
        node.stop_requested = True
    if tick == node.last_fired:
        return None, stop
    for b in node.buses:
        if seen.get(b) != tick:
            return None, stop
    return tick, stop


class BusNode:
    """What the tick engine needs of a node: `buses`, `handle(frame) -> frames to send`, and batches of them."""

    def handle_many(self, frames: list[Frame]) -> list[Outgoing]:
        """A batch of received frames in arrival order; everything to send because of them, in order."""
        out: list[Outgoing] = []
        handle = self.handle
        for frame in frames:
            reply = handle(frame)
            if reply:
                out.extend(reply)
        return out


class EcuService:
    """What an ECU service beside the control loop (a UDS server over ISO-TP, an XCP slave, the fault memory)
    gives the node runner: the frame ids it takes (`rx_ids`, standard ids of the DBC's service frames for this
    node), `on_frame` for each such frame as it arrives (between ticks: store it, as a CAN controller's receive
    buffer), and `on_tick` at the end of every base tick, after the node's control tasks of that tick have run
    (so it samples their results), returning the frames it sends in this tick. It reads the ECU through `node`
    (its controller, state, last outputs, receive checks) and never blocks."""

    rx_ids: frozenset[int] = frozenset()
    frames_rejected = 0                # frames of its ids the service refused (counted as the node's "service")
    # the first tick whose on_tick the service needs (the node skips it before): a periodic task sets its next
    # period, an idle one a far tick until a frame for it arrives (its on_frame sets it back)
    next_tick = 0

    def on_frame(self, frame: Frame, tick: int) -> None:
        """One received frame of `rx_ids` (any flags: judging it is the service's)."""

    def on_tick(self, node: "ControllerNode", tick: int) -> list[Outgoing]:
        return []

    def stats(self) -> dict:
        return {}


class ControllerNode(BusNode):
    """Runs `controller.step` every `period_ticks` base ticks on the frames it has received, and sends
    each of its messages when the DBC's GenMsgCycleTime makes it due (tools/nodes/schedule.py).

    Lockstep: a tick frame k on every bus the node listens to triggers tick k. Real time: the loop
    calls `on_tick` from the node's own timer and tick frames only carry the stop request.

    The step gets the same input mapping every time: each received message's values dict (updated in place
    by the receive checks, as an ECU's receive buffers) and a "valid" dict of flags refreshed before the step.

    `services` (EcuService) run beside the control tasks: frames of their ids go to them instead of the
    receive checks, and what they send follows the node's cyclic frames of the same tick. A frame of a
    service id the DBC gives this node but no service takes is rejected and counted ("service").
    """

    def __init__(self, db: BusDatabase, name: str, dbc_node: str, controller, period_ticks: int,
                 tx_names: list[str] | None = None, lockstep: bool = True, e2e=None,
                 secoc_keys: dict | None = None, faults: list | None = None, seed: int = 0,
                 services: list | None = None) -> None:
        self.db = db
        self.name = name
        self.controller = controller
        self.period_ticks = period_ticks
        self.lockstep = lockstep
        tx = [db[n] for n in tx_names] if tx_names else db.sent_by(dbc_node)
        self.secoc_tx = None
        secoc_rx = None
        carriers: set[str] = set()
        if secoc_keys is not None:
            from tools.secoc import SecocRx, SecocTx, secured_pdus

            rx_all = {c.name for c in db.received_by(dbc_node)}
            self.secoc_tx = SecocTx(db, secoc_keys, [c.name for c in tx])
            secoc_rx = SecocRx(db, secoc_keys, [n for n in secured_pdus(db) if n in rx_all])
            carriers = {p.carrier.name for p in secured_pdus(db).values() if not p.in_frame}
        self.validator = RxValidator(db, dbc_node, e2e=e2e, secoc=secoc_rx)
        self.tx = tx
        self.counters = {c.name: 0 for c in tx}
        self.outputs: dict[str, dict] = {c.name: {} for c in tx}
        protected = set(self.secoc_tx.pdus) if self.secoc_tx is not None else set()
        # (codec, period, protect) per sent message: the per-tick loop reads only this
        self._tx_plan = [(c, c.period_ticks, c.name in protected) for c in tx]
        self.rx_names = [e.codec.name for e in self.validator.rx.values()
                         if e.codec.name not in TICK_MESSAGES.values() and e.codec.name not in carriers]
        self._rx_entries = [(n, self.validator.by_name[n]) for n in self.rx_names]
        self._valid = dict.fromkeys(self.rx_names, False)
        self._inputs = {n: e.values for n, e in self._rx_entries}
        self._inputs["valid"] = self._valid
        from tools.faults import FaultInjector, node_faults

        self.injector = FaultInjector(faults or [], name, {c.frame_id: c.name for c in tx}, seed)
        self._injecting = bool(self.injector)
        self.node_faults = node_faults(faults or [], name)
        self.first_tick_seen: int | None = None
        self.buses = sorted({c.bus for c in tx} | {self.validator.rx[i].codec.bus for i in self.validator.rx})
        self.tick_ids = {db[TICK_MESSAGES[b]].frame_id: b for b in self.buses}
        self.tick_len = {fid: db.by_id[fid].length for fid in self.tick_ids}
        # what this node's acceptance filter passes: its receive messages and tick frames (anything else the DBC
        # knows is another node's business; unknown ids, extended and error frames always pass, to be counted)
        self.services = list(services or [])
        self._service_of = {fid: svc for svc in self.services for fid in svc.rx_ids}
        service_rx = frozenset(c.frame_id for c in db.services_of(dbc_node) if dbc_node in c.receivers)
        self.unserved_frames = 0               # service frames for this ECU that no service of it takes
        self.pre_step = None                   # a service's hook before the control step (a built-in test)
        self.boot_until: int | None = None     # after an ECU reset: silent until this tick
        self._service_ids = service_rx | frozenset(self._service_of)
        self.rx_ids = frozenset(self.validator.rx) | frozenset(self.tick_ids) | self._service_ids
        self.state = controller.init()
        self.last_tick_on_bus: dict[str, int] = {}
        self.last_fired: int | None = None
        self._deferred: list[Frame] = []
        self.current_tick = 0
        self.ticks_run = 0
        self.stop_requested = False
        self.done = False
        self.frames_tx = 0
        self.frames_rx = 0
        self.bad_tick_frames = 0

    @property
    def frames_rejected(self) -> int:
        return self.validator.frames_rejected + self.bad_tick_frames + self.service_rejected

    @property
    def service_rejected(self) -> int:
        return self.unserved_frames + sum(svc.frames_rejected for svc in self.services)

    @property
    def inputs(self) -> dict:
        """The control law's input mapping: each received message's values and the "valid" flags."""
        return self._inputs

    def reset(self, tick: int, boot_ticks: int) -> None:
        """An ECU reset (UDS ECUReset): RAM starts afresh from tick + 1 (control state, receive buffers and E2E
        states, alive counters, outputs) and the node is silent, its CAN controller off, for `boot_ticks`. The
        bench's counts (frames, rejections) run on; the services restart themselves."""
        self.state = self.controller.init()
        self.validator.reset()
        for name in self._valid:
            self._valid[name] = False
        self.counters = dict.fromkeys(self.counters, 0)
        self.outputs = {name: {} for name in self.outputs}
        if self.secoc_tx is not None:
            self.secoc_tx.fv = dict.fromkeys(self.secoc_tx.fv, -1)
        self._deferred.clear()
        self.boot_until = tick + 1 + boot_ticks
        self.handle = self._handle_booting

    def _handle_booting(self, frame: Frame) -> list[Outgoing]:
        """`handle` while the ECU boots: frames are not taken (a tick frame still tells the time and a stop)."""
        if "handle" not in self.__dict__:
            return ControllerNode.handle(self, frame)     # booted (a batch's later frames)
        bus = self.tick_ids.get(frame[0])
        self.frames_rx += 1
        if bus is None or bus != frame[3] or frame.dlc != self.tick_len[frame[0]]:
            return NOTHING
        tick = int.from_bytes(frame.data[0:4], "little")
        if tick < self.boot_until:
            self.last_tick_on_bus[bus] = tick
            self.last_fired = tick
            if frame.data[4] & 1:
                self.stop_requested = self.done = True
            return NOTHING
        self.frames_rx -= 1                     # counted again by the class's handle, from this tick frame on
        del self.handle
        return ControllerNode.handle(self, frame)

    def _accept(self, frame: Frame) -> None:
        """A received frame that is not a tick frame: to the service of its id, else to the receive checks."""
        if frame[0] not in self._service_ids or not self._to_service(frame):
            self.validator.accept(frame, self.current_tick)

    def _to_service(self, frame: Frame) -> bool:
        """A frame of a service id to its service (True), or to the receive checks if it has an extended id."""
        if frame[5]:                                             # an extended id is another frame
            return False
        svc = self._service_of.get(frame[0])
        if svc is None:
            self.unserved_frames += 1
        else:
            svc.on_frame(frame, self.current_tick)
        return True

    def handle(self, frame: Frame) -> list[Outgoing]:
        """One received frame in; the frames to send because of it out (a tick's outputs, or nothing)."""
        self.frames_rx += 1
        bus = self.tick_ids.get(frame[0])
        if bus is None or bus != frame[3]:
            seen = self.last_tick_on_bus
            if seen and self.lockstep:
                ahead = seen.get(frame[3])
                if ahead is not None and ahead != self.last_fired and len(self._deferred) < MAX_DEFERRED:
                    # This bus has delivered tick k but another has not yet: what follows the tick frame on
                    # this bus belongs to tick k's answers, not to its inputs. Keep it until tick k has run.
                    self._deferred.append(frame)
                    return NOTHING
            if frame[0] not in self._service_ids or not self._to_service(frame):     # _accept, inline
                self.validator.accept(frame, self.current_tick)
            return NOTHING
        if frame.dlc != self.tick_len[frame.arbitration_id] or frame.is_remote or frame.is_error \
                or len(frame.data) != frame.dlc:
            self.bad_tick_frames += 1
            return NOTHING
        tick, stop = record_tick(self, frame, bus)
        if not self.lockstep:
            heard = self.last_tick_on_bus[bus]
            if heard > self.current_tick:
                self.current_tick = heard          # real time: frames from now on are stamped with the plant's tick
            return NOTHING
        if tick is None:
            return NOTHING
        self.last_fired = tick
        out = self.on_tick(tick)
        if self._deferred:
            for later in self._deferred:
                self._accept(later)
            self._deferred.clear()
        if stop:
            self.done = True
        return out

    def on_tick(self, tick: int) -> list[Outgoing]:
        if self.boot_until is not None:        # an ECU reset: silent while it boots (real time: its own timer)
            if tick < self.boot_until:
                return NOTHING
            self.boot_until = None
        if self.first_tick_seen is None:
            self.first_tick_seen = tick
        if self.node_faults:
            from tools.faults import tick_of

            for index, f in self.node_faults:
                at = tick_of(f["start"])
                if at <= tick and self.first_tick_seen < at:
                    self.node_faults = []
                    raise PlannedFault(f["type"], tick, index)
        # Message ages count in the bench's time: the tick being run (lockstep) or, in real time, the plant's
        # latest tick heard (as the SecOC freshness does). A host stall that stops every process (a VM's
        # scheduler) then ages nothing; a node that falls silent while the plant runs on ages as it should.
        now = self.current_tick = tick if self.lockstep or not self.last_tick_on_bus \
            else max(self.last_tick_on_bus.values())
        if tick % self.period_ticks == 0:
            validator = self.validator
            e2e = validator.e2e is not None
            valid = self._valid
            for name, entry in self._rx_entries:      # RxValidator.entry_valid, inline
                last = entry.last_ok_tick
                if last is None:
                    valid[name] = False
                    continue
                if e2e:
                    if (now - entry.base_tick) // entry.cycle_ticks > entry.next_window:
                        validator.run_state_machine(entry, now)
                    if entry.state != E2E_VALID:
                        valid[name] = False
                        continue
                valid[name] = now - last <= entry.window_ticks
            if self.pre_step is not None:
                self.pre_step(self, tick)
            self.state, outputs = self.controller.step(self.state, self._inputs)
            self.outputs.update(outputs)
            self.ticks_run += 1
        out = []
        counters = self.counters
        for codec, period, protect in self._tx_plan:
            if period and tick % period == 0:
                name = codec.name
                counter = counters[name]
                data = codec.encode(self.outputs[name], counter)
                if protect:
                    data = self.secoc_tx.protect(name, data, self.freshness_tick(tick))
                out.append((codec.bus, codec.frame_id, data))
                counters[name] = (counter + 1) & 0xF
        for service in self.services:
            if tick >= service.next_tick:
                sent = service.on_tick(self, tick)
                if sent:
                    out.extend(sent)
        if self._injecting:
            out = self.injector.apply(tick, out)
            if self.stop_requested:
                out.extend(self.injector.flush())
        self.frames_tx += len(out)
        return out

    def freshness_tick(self, tick: int) -> int:
        """SecOC freshness time base: the plant's tick (lockstep: the tick being run; real time: the
        latest tick frame heard, so that every node counts on the plant's clock)."""
        if self.lockstep or not self.last_tick_on_bus:
            return tick
        return max(self.last_tick_on_bus.values())

    def stats(self) -> dict:
        return {
            "name": self.name,
            "frames_tx": self.frames_tx,
            "frames_rx": self.frames_rx,
            "frames_rejected": self.frames_rejected,
            "rejected_by_reason": {**self.validator.rejected_by_reason(), "bad_tick": self.bad_tick_frames,
                                   "service": self.service_rejected},
            "ticks_run": self.ticks_run,
            "e2e": self.validator.e2e_report(),
            "faults": self.injector.stats() if self._injecting else {},
            **{k: v for svc in self.services for k, v in svc.stats().items()},
        }
