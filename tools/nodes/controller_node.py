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


class ControllerNode(BusNode):
    """Runs `controller.step` every `period_ticks` base ticks on the frames it has received, and sends
    each of its messages when the DBC's GenMsgCycleTime makes it due (tools/nodes/schedule.py).

    Lockstep: a tick frame k on every bus the node listens to triggers tick k. Real time: the loop
    calls `on_tick` from the node's own timer and tick frames only carry the stop request.

    The step gets the same input mapping every time: each received message's values dict (updated in place
    by the receive checks, as an ECU's receive buffers) and a "valid" dict of flags refreshed before the step.
    """

    def __init__(self, db: BusDatabase, name: str, dbc_node: str, controller, period_ticks: int,
                 tx_names: list[str] | None = None, lockstep: bool = True, e2e=None,
                 secoc_keys: dict | None = None, faults: list | None = None, seed: int = 0) -> None:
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
        self.rx_ids = frozenset(self.validator.rx) | frozenset(self.tick_ids)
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
        return self.validator.frames_rejected + self.bad_tick_frames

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
                self.validator.accept(later, self.current_tick)
            self._deferred.clear()
        if stop:
            self.done = True
        return out

    def on_tick(self, tick: int) -> list[Outgoing]:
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
            "rejected_by_reason": {**self.validator.rejected_by_reason(), "bad_tick": self.bad_tick_frames},
            "ticks_run": self.ticks_run,
            "e2e": self.validator.e2e_report(),
            "faults": self.injector.stats() if self._injecting else {},
        }
