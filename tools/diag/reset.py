"""How the bench learns that a tester has reset an ECU (UDS ECUReset, 0x11 01): from the ECU's positive answer on
its response id, a single frame 51 01. The ECU is silent while it boots; the plant, which waits for every
node's frames each lockstep tick, stops waiting for it meanwhile and then follows its alive counters, which
start again from 0 (tools/nodes/plant_node.py). A reset without that answer (suppress bit) is refused by the
ECU (NRC 0x12), so that the bench never waits for a node that reboots unannounced."""
from __future__ import annotations

from tools.frames import BusDatabase, Frame


def reset_watch(db: BusDatabase, senders: dict[str, str]) -> dict[int, str]:
    """Response id -> node name, for the ECUs of this run (`senders`: message -> node)."""
    nodes = set(senders.values())
    out = {}
    for codec in db.by_id.values():
        if codec.service == "UdsResponse":
            node = codec.senders[0].lower() if codec.senders else None
            if node in nodes:
                out[codec.frame_id] = node
    return out


def is_reset_answer(frame: Frame) -> bool:
    data = frame[1]
    return len(data) >= 3 and data[0] == 0x02 and data[1] == 0x51 and data[2] == 0x01
