"""The tick engine: the one lockstep tick (docs/architecture.md) driven over interchangeable transports.

Every mode runs the same node objects (tools/nodes/plant_node.py, controller_node.py; their task periods from
tools/nodes/schedule.py) through the same steps of base tick k:

1. ``plant.begin_tick(k)``: the sensor frames due at k, then the tick frames;
2. every controller ``handle``s the frames of its buses; on tick k's frame it runs the tasks due at k and
   answers (``on_tick``);
3. the plant takes the answers (``on_frame``) until every frame due at k is in (``missing``), then
   ``end_tick(k)`` applies the commands and integrates to (k+1)·dt; ``record_pending`` writes tick k's outputs.

Transports only move frames in one total order per bus; they never decide timing:

- `run_inprocess`: MIL and the in-process loops of tests and benches: a frame router in this process (no
  copies: one Frame object per frame, handed to each receiver in turn);
- `run_plant_lockstep` / `run_controller`: one process per node over a `tools.canbus.Link` (the default bus,
  SocketCAN, any python-can interface);
- `run_virtual`: MIL over python-can's ``virtual`` interface (kept to show the transport does not matter);
- `run_plant_realtime` and `run_controller(realtime=True)`: the monotonic clock instead of lockstep.
"""
from __future__ import annotations

import contextlib
import gc
import time
from collections import deque

from tools.frames import BASE_PERIOD_MS, BUSES, Frame

IDLE_EXIT_S = 10.0          # a controller that hears nothing for this long after time started gives up
START_TIMEOUT_S = 120.0     # how long a controller waits for the plant's first tick
_new_frame = tuple.__new__


@contextlib.contextmanager
def quiet_gc():
    """No cyclic garbage collection inside the loop (the loop makes no reference cycles; a collection of the
    whole heap would be a multi-millisecond pause in the middle of a tick)."""
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.enable()
        gc.unfreeze()


# ---------------------------------------------------------------------------------- in one process
def run_inprocess(plant, controllers: list, should_exit=lambda: False, probe=None) -> None:
    """Every node in this process, frames routed in one total order: each frame of the queue goes to every
    other node on its bus (controllers in `controllers` order, then the plant), and what a node answers joins
    the end of the queue, as it would follow on a real bus. A controller's acceptance filter (`rx_ids`) is
    applied here: a frame the DBC gives to other nodes is counted as received but not handed over (what the
    node's receive checks would do with it: nothing)."""
    routes = {bus: [(n, acceptance_filter(n)) for n in controllers if bus in n.buses] for bus in BUSES}
    tick = 0
    with quiet_gc():
        while not should_exit():
            queue = deque()
            for bus, fid, data in plant.begin_tick(tick):
                queue.append((plant, _new_frame(Frame, (fid, data, len(data), bus, 0.0, False, False, False))))
            on_frame = plant.on_frame
            while queue:
                sender, frame = queue.popleft()
                fid = frame[0]
                plain = not (frame[5] or frame[7])            # not extended, not an error frame
                for node, skip in routes[frame[3]]:
                    if node is sender:
                        continue
                    if plain and fid in skip:
                        node.frames_rx += 1
                        continue
                    out = node.handle(frame)
                    if out:
                        for bus, oid, data in out:
                            queue.append((node, _new_frame(Frame, (oid, data, len(data), bus, 0.0, False, False,
                                                                   False))))
                if sender is not plant:
                    on_frame(frame)
            plant.end_tick(tick)
            plant.record_pending()
            if probe is not None:
                probe(tick)
            if plant.stop_sent:
                return
            tick += 1


def run_virtual(plant, plant_link, controllers: list[tuple[object, object]]) -> None:
    """MIL over python-can's virtual interface: the same tick, each node draining its own bus instances."""
    tick = 0
    with quiet_gc():
        while True:
            plant_link.send(plant.begin_tick(tick))
            for node, link in controllers:
                out = node.handle_many(link.recv(0.0))
                if out:
                    link.send(out)
            plant.on_frames(plant_link.recv(0.0))
            plant.end_tick(tick)
            plant.record_pending()
            if plant.stop_sent:
                return
            tick += 1


# ---------------------------------------------------------------------------------- one node per process
def run_controller(node, link, realtime: bool, should_exit=lambda: False, stats: dict | None = None) -> None:
    """A controller process: lockstep (tick frames drive it) or real time (its own timer; `stats` gets what the
    OS granted, tools/nodes/rt.py)."""
    others = acceptance_filter(node)
    if others:
        link.set_acceptance_filter(others)
    try:
        if realtime:
            return _run_controller_realtime(node, link, should_exit, {} if stats is None else stats)
        return _run_controller_lockstep(node, link, should_exit)
    finally:
        node.frames_rx += link.filtered             # received, as in MIL, though never handed over


def acceptance_filter(node) -> frozenset[int]:
    """The ids of the DBC's messages for other nodes on this node's buses (what its acceptance filter drops)."""
    rx_ids = getattr(node, "rx_ids", None)
    if rx_ids is None:
        return frozenset()
    return frozenset(fid for fid in node.db.by_id if fid <= 0x7FF) - rx_ids


def _run_controller_lockstep(node, link, should_exit) -> None:
    started = False
    last_heard = time.monotonic()
    with quiet_gc():
        while not node.done and not should_exit():
            frames = link.recv(0.2)
            now = time.monotonic()
            if not frames:
                limit = IDLE_EXIT_S if started else START_TIMEOUT_S
                if now - last_heard > limit:
                    raise TimeoutError(f"{node.name}: no frame from the plant for {limit:.0f} s; is the plant running?")
                continue
            last_heard = now
            out = node.handle_many(frames)
            if node.last_tick_on_bus:
                started = True
            if out:
                link.send(out)


def receive_until(link, deadline: float, handle_many, keep_waiting=lambda: True) -> None:
    """Hand every batch of frames to `handle_many` until the monotonic `deadline` (or until keep_waiting()
    is False)."""
    while keep_waiting():
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return
        frames = link.recv(remaining)
        if frames:
            handle_many(frames)


REJOIN_TIMEOUT_S = 60.0     # how long a lockstep plant holds time for a restarted node's new process


def run_plant_lockstep(plant, link, timeout_s: float, should_exit=lambda: False) -> None:
    tick = 0
    restarts = plant.restart_ticks if hasattr(link, "await_rejoin") else {}
    left: dict[str, set] = {}
    with quiet_gc():
        while not should_exit():
            if restarts and tick in restarts:
                # a restart fault: the node leaves at its first tick and must be back for the end of its boot
                for role, leaving in restarts[tick]:
                    if leaving:
                        left[role] = link.node_pids(role)
                    else:
                        link.await_rejoin(role, left.pop(role, set()), REJOIN_TIMEOUT_S, should_exit)
            link.send(plant.begin_tick(tick))
            plant.record_pending()                  # tick k-1's outputs, while the controllers compute tick k
            deadline = time.monotonic() + timeout_s
            missing = plant.missing
            while missing(tick):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                frames = link.recv(remaining)
                if frames:
                    plant.on_frames(frames)
            plant.end_tick(tick)
            if plant.stop_sent:
                linger(plant, link)
                return
            tick += 1


def linger(plant, link) -> None:
    """After the stop tick: take the frames still on their way (a fault node's last frames) into the log,
    until the bus has been quiet for `linger_s`, so that every frame sent is in bus.log."""
    quiet = getattr(plant, "linger_s", 0.0)
    if not quiet:
        return
    late: list[Frame] = []
    while frames := link.recv(quiet):
        plant.frames_rx += len(frames)
        late.extend(frames)
    plant.record_pending()
    if late and plant.recorder is not None:
        from tools.nodes.recorder import LOG_EPOCH_S

        t = plant.ticks * (BASE_PERIOD_MS / 1000.0)
        plant.recorder.frames(late, [t] * len(late), own=False, log_offset=LOG_EPOCH_S)


def _run_controller_realtime(node, link, should_exit, stats: dict) -> None:
    """Free-running on the node's own timer, aligned once to the plant's time base: the first tick frame
    k0 heard at wall time w0 sets tick k to fall at w0 + (k - k0)·dt (as an ECU syncs to a time master).
    So counters, freshness values and the plant's ticks share one numbering."""
    from tools.nodes import rt

    period = BASE_PERIOD_MS / 1000.0

    def poll(timeout: float) -> None:
        frames = link.recv(timeout)
        if frames:
            node.handle_many(frames)

    with quiet_gc():              # collected before time starts: a collection is a pause of tens of ms
        # real-time scheduling only now, after the start-up work: the kernel's RT throttling would stop every
        # FIFO task for the rest of a second once they had used 95 % of it (seen: a 60 ms stall at the start)
        stats["realtime_setup"] = rt.configure(node.name)
        waited = time.monotonic()
        while not node.last_tick_on_bus:
            if should_exit():
                return
            if time.monotonic() - waited > START_TIMEOUT_S:
                raise TimeoutError(f"{node.name}: no tick frame from the plant for {START_TIMEOUT_S:.0f} s")
            poll(0.2)
        tick = max(node.last_tick_on_bus.values())
        start = time.monotonic() - tick * period
        while not should_exit():
            rt.wait_until(start + tick * period, poll)
            if node.stop_requested:
                link.send(node.on_tick(tick))
                node.done = True
                return
            link.send(node.on_tick(tick))
            tick += 1


class JitterStats:
    def __init__(self) -> None:
        self.lateness: list[float] = []

    def dump(self, path) -> None:
        """Developers: each tick's lateness in ms, one per line (ABS_HIL_JITTER_DUMP=FILE)."""
        with open(path, "w") as f:
            f.write("\n".join(f"{1000.0 * x:.4f}" for x in self.lateness) + "\n")

    def summary(self) -> dict:
        if not self.lateness:
            return {"p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0}
        data = sorted(self.lateness)

        def pct(p: float) -> float:
            return round(1000.0 * data[min(len(data) - 1, int(p * (len(data) - 1)))], 4)

        return {"p50_ms": pct(0.5), "p99_ms": pct(0.99), "max_ms": round(1000.0 * data[-1], 4)}

    def stalls(self) -> list[dict]:
        """The ticks the host held back by more than a few ms (tools/hoststall.py)."""
        from tools.hoststall import plant_stalls

        return plant_stalls(self.lateness, BASE_PERIOD_MS / 1000.0)


def run_plant_realtime(plant, link, should_exit=lambda: False, stats: dict | None = None) -> JitterStats:
    """Real time: tick k starts at start + k·dt by the monotonic clock (a sleep, then a short spin: tools/nodes/rt.py);
    a tick that starts a full period late is a missed deadline. Nodes free-run; the plant applies whatever
    arrived."""
    from tools.nodes import rt

    period = BASE_PERIOD_MS / 1000.0
    jitter = JitterStats()

    def poll(timeout: float) -> None:
        frames = link.recv(timeout)
        if frames:
            plant.on_frames(frames)

    tick = 0
    with quiet_gc():
        setup = rt.configure("plant")
        if stats is not None:
            stats["realtime_setup"] = setup
        start = time.monotonic()
        wall0 = time.time()
        while not should_exit():
            deadline = start + tick * period
            rt.wait_until(deadline, poll)
            late = time.monotonic() - deadline
            jitter.lateness.append(late)
            if late > period:
                plant.deadline_misses += 1
            wall = wall0 + (deadline - start) + late
            plant.flush_replies(wall)
            link.send(plant.begin_tick(tick))
            plant.end_tick_realtime(tick, wall)
            if plant.stop_sent:
                receive_until(link, time.monotonic() + 0.05, plant.on_frames)   # the nodes' last answers
                plant.flush_replies(wall0 + (time.monotonic() - start))
                return jitter
            tick += 1
    return jitter
