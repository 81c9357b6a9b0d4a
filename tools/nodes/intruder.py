"""The intruder: a node on the bus *without* SecOC keys (tools/faults.py types spoof, replay, babble, fuzz).

It listens to both buses like any node, and on each tick frame k sends, for every active fault:

- ``spoof``: the message with a chosen value (``pressure_kg``, default 0: release the brake), the counter the
  genuine sender will use next and a correct E2E CRC (both public algorithms), the freshness value the
  genuine sender would use, and a MAC it cannot compute (random 24 bits);
- ``replay``: the genuine frame(s) of the message recorded ``lag_ticks`` ticks earlier, byte for byte
  (for WHEEL_SPEED also its cryptographic PDU WHEEL_SPEED_MAC);
- ``babble``: ``per_tick`` frames of id ``id`` (default 0x000, the highest priority), 8 random bytes;
- ``fuzz``: ``per_tick`` frames drawn from: random 11-bit id and DLC 0..8 with random data, bit flips
  of recorded valid frames, replays of recorded frames, and frames of id 0x000.

Bench equipment, not firmware. It answers no deadline (the plant does not wait for it); after the stop
tick it sends its last frames and exits, and the plant takes them into bus.log before it closes.
"""
from __future__ import annotations

import random
from collections import deque

from tools.faults import INTRUDER_TYPES, active, rng_for
from tools.frames import BUSES, TICK_MESSAGES, BusDatabase, Frame, crc8_profile2
from tools.nodes.controller_node import BusNode, record_tick

HISTORY_TICKS = 600


class IntruderNode(BusNode):
    def __init__(self, db: BusDatabase, faults: list[dict], seed: int = 0, lockstep: bool = True) -> None:
        self.db = db
        self.name = "intruder"
        self.lockstep = lockstep
        self.faults = [(i, f, rng_for(f.get("seed", seed), "intruder", i)) for i, f in enumerate(faults)
                       if f["type"] in INTRUDER_TYPES]
        self.buses = list(BUSES)
        self.tick_ids = {db[TICK_MESSAGES[b]].frame_id: b for b in self.buses}
        self.last_tick_on_bus: dict[str, int] = {}
        self.last_fired: int | None = None
        self.done = False
        self.stop_requested = False
        self.frames_tx = 0
        self.frames_rx = 0
        self.sent_by_type = dict.fromkeys(INTRUDER_TYPES, 0)
        self.sent_by_message: dict[str, int] = {}
        self.history: dict[int, deque] = {}          # frame id -> (tick, bus, data) of genuine frames
        self.last_seen: dict[int, bytes] = {}
        self.valid_pool: deque = deque(maxlen=256)   # recent frames for mutation
        self.current_tick = 0
        self.first_tick: dict[str, int] = {}
        self.sent_by_fault: dict[str, int] = {}

    @property
    def frames_rejected(self) -> int:
        return 0

    def handle(self, frame: Frame) -> list:
        self.frames_rx += 1
        bus = self.tick_ids.get(frame.arbitration_id)
        if bus is None or bus != frame.bus:
            codec = self.db.by_id.get(frame.arbitration_id)
            if codec is not None and len(frame.data) == codec.length and not frame.is_extended:
                self.history.setdefault(frame.arbitration_id, deque(maxlen=HISTORY_TICKS)).append(
                    (self.current_tick, frame.bus, bytes(frame.data)))
                self.last_seen[frame.arbitration_id] = bytes(frame.data)
                self.valid_pool.append((frame.bus, frame.arbitration_id, bytes(frame.data)))
            return []
        if len(frame.data) < 5:
            return []
        tick, stop = record_tick(self, frame, bus)
        if tick is None:
            return []
        self.last_fired = tick
        out = self.on_tick(tick)
        if stop:
            self.done = True
        return out

    def on_tick(self, tick: int) -> list:
        self.current_tick = tick
        out = []
        for i, f, rng in self.faults:
            if not active(f, tick) or (f["probability"] < 1 and rng.random() >= f["probability"]):
                continue
            kind = f["type"]
            frames = getattr(self, f"_{kind}")(f, rng, tick)
            if frames:
                self.first_tick.setdefault(str(i), tick)
            self.sent_by_type[kind] += len(frames)
            self.sent_by_fault[str(i)] = self.sent_by_fault.get(str(i), 0) + len(frames)
            for _bus, fid, _data in frames:
                name = self.db.by_id[fid].name if fid in self.db.by_id else f"0x{fid:03X}"
                self.sent_by_message[name] = self.sent_by_message.get(name, 0) + 1
            out.extend(frames)
        self.frames_tx += len(out)
        return out

    # --- attacks ------------------------------------------------------------------------------
    def _spoof(self, f: dict, rng: random.Random, tick: int) -> list:
        codec = self.db[f["message"]]
        last = self.last_seen.get(codec.frame_id)
        counter = ((last[1] & 0xF) + 1) if last is not None else 0
        raw = {}
        if "PressureCmd" in codec.signal_names:
            raw["PressureCmd"] = codec.to_raw("PressureCmd", float(f.get("pressure_kg", 0.0)))
        out = []
        for k in range(f["per_tick"]):
            data = bytearray(codec.encode(raw, counter + k))
            if "SecocMac" in codec.signal_names:
                fv_byte = codec.message.get_signal_by_name("SecocFreshness").start // 8
                mac_byte = codec.message.get_signal_by_name("SecocMac").start // 8
                data[fv_byte] = (last[fv_byte] + 2) & 0xFF if last is not None else tick & 0xFF
                data[mac_byte:mac_byte + 3] = rng.getrandbits(24).to_bytes(3, "little")
            if codec.e2e:
                data[0] = crc8_profile2(data, codec.data_id + (data[1] & 0xF))
            out.append((codec.bus, codec.frame_id, bytes(data)))
        return out

    def _replay(self, f: dict, rng: random.Random, tick: int) -> list:
        names = [f["message"]]
        if f["message"] == "WHEEL_SPEED":
            names.append("WHEEL_SPEED_MAC")
        out = []
        for name in names:
            codec = self.db[name]
            hist = self.history.get(codec.frame_id)
            if not hist:
                continue
            target = tick - f["lag_ticks"]
            old = [h for h in hist if h[0] <= target]
            if old:
                _t, bus, data = old[-1]
                out.extend([(bus, codec.frame_id, data)] * f["per_tick"])
        return out

    def _babble(self, f: dict, rng: random.Random, tick: int) -> list:
        return [("brake", f["id"], rng.randbytes(8)) for _ in range(f["per_tick"])]

    def _fuzz(self, f: dict, rng: random.Random, tick: int) -> list:
        out = []
        for _ in range(f["per_tick"]):
            r = rng.random()
            bus = rng.choice(BUSES)
            if r < 0.4 or not self.valid_pool:           # random id, random DLC, random data
                fid = rng.randrange(0x800)
                if fid in self.tick_ids:
                    fid = 0x7FF
                out.append((bus, fid, rng.randbytes(rng.randrange(9))))
            elif r < 0.75:                               # bit flips of a recorded valid frame
                bus, fid, data = rng.choice(self.valid_pool)
                buf = bytearray(data)
                if buf:
                    for _ in range(rng.randrange(1, 4)):
                        bit = rng.randrange(8 * len(buf))
                        buf[bit // 8] ^= 1 << (bit % 8)
                out.append((bus, fid, bytes(buf)))
            elif r < 0.9:                                # replay of a recorded frame
                out.append(rng.choice(self.valid_pool))
            else:                                        # flood of id 0x000
                out.append((bus, 0x000, rng.randbytes(rng.randrange(9))))
        return out

    def stats(self) -> dict:
        return {"name": self.name, "frames_tx": self.frames_tx, "frames_rx": self.frames_rx,
                "frames_rejected": 0, "rejected_by_reason": {}, "sent_by_type": self.sent_by_type,
                "sent_by_message": self.sent_by_message,
                "sent_by_fault": self.sent_by_fault, "first_tick": self.first_tick}
