"""The campaign's scripted tester: UDS requests at simulated times, in the plant's process on the plant's clock
(a ScriptedClient, tools/nodes/plant_node.py), so a lockstep run with it is byte-identical run to run.

Each step of `[[scenario.diag]]` (RunConfig.diag): `at` (s), `ecu` ("abs", "ema" or "all": functional, single
frame), `request` (hex bytes, "19 02 08"), optionally `expect` (hex bytes the response must start with, ".."
for any byte; "none": no response within P2) and `description`. A step starts at `at` or, if its ECU is still
busy with the step before, as soon as that exchange is over. Every exchange (request, each response with its
tick, the response time, the verdict) goes into `diag.json` in the run folder; the response times are checked
against the P2 / P2* the ECU announces (50 ms / 5 s of simulated time).
"""
from __future__ import annotations

import json
from pathlib import Path

from firmware.ecu.uds import P2_MS, P2_STAR_MS, RESPONSE_PENDING
from tools.diag.ecu import diag_ids
from tools.diag.isotp import IsoTpEndpoint
from tools.errors import UserError
from tools.frames import BASE_PERIOD_MS, BusDatabase
from tools.nodes.plant_node import ScriptedClient

ECUS = {"abs": "ABS", "ema": "EMA"}
STEP_KEYS = {"at", "ecu", "request", "expect", "description"}


def parse_hex(text, where: str) -> bytes:
    if not isinstance(text, str):
        raise UserError(f"{where}: give hex bytes as a string, e.g. \"19 02 08\"")
    try:
        data = bytes.fromhex(text.replace(" ", "").replace(",", ""))
    except ValueError:
        raise UserError(f"{where} = {text!r} is not hex bytes; write e.g. \"22 F1 95\"") from None
    if not data:
        raise UserError(f"{where} is empty; give at least a service id, e.g. \"3E 00\"")
    return data


def parse_expect(text, where: str) -> list[int | None] | None:
    """"62 F1 95 .." -> [0x62, 0xF1, 0x95, None]; "none" -> None (silence expected)."""
    if not isinstance(text, str):
        raise UserError(f"{where}: give hex bytes as a string (\"..\" for any byte) or \"none\"")
    if text.strip().lower() == "none":
        return None
    out: list[int | None] = []
    for part in text.replace(",", " ").split():
        if part == "..":
            out.append(None)
            continue
        try:
            chunk = bytes.fromhex(part)
        except ValueError:
            raise UserError(f"{where} = {text!r}: {part!r} is not hex; write e.g. \"59 02 .. D1 40 87\"") from None
        out.extend(chunk)
    if not out:
        raise UserError(f"{where} is empty: give the response's first bytes, or \"none\"")
    return out


def parse_steps(steps, where: str = "diag") -> list[dict]:
    """Validate the tester's steps (one line naming the step and field on error); normalised dicts."""
    if not isinstance(steps, list):
        raise UserError(f"{where}: give a list of tables ([[scenario.diag]] with at, ecu, request, expect)")
    out = []
    for i, raw in enumerate(steps):
        w = f"{where}[{i}]"
        if not isinstance(raw, dict):
            raise UserError(f"{w}: a step is a table with at, ecu, request (and expect)")
        unknown = sorted(set(raw) - STEP_KEYS)
        if unknown:
            raise UserError(f"{w}: unknown field(s) {', '.join(unknown)}; allowed: {', '.join(sorted(STEP_KEYS))}")
        at = raw.get("at")
        if isinstance(at, bool) or not isinstance(at, (int, float)) or at < 0:
            raise UserError(f"{w}: at = {at!r}: give the simulated time of the request in seconds, >= 0")
        ecu = raw.get("ecu", "abs")
        if ecu not in (*ECUS, "all"):
            raise UserError(f"{w}: ecu = {ecu!r}: give abs, ema or all (functional)")
        request = parse_hex(raw.get("request"), f"{w}: request")
        if ecu == "all" and len(request) > 7:
            raise UserError(f"{w}: a functional request (ecu = \"all\") is one single frame: at most 7 bytes")
        step = {"at": float(at), "ecu": ecu, "request": request.hex(" ").upper(),
                "description": str(raw.get("description", ""))}
        if "expect" in raw:
            parse_expect(raw["expect"], f"{w}: expect")
            step["expect"] = raw["expect"]
        out.append(step)
    return out


def matches(pattern: list[int | None], data: bytes) -> bool:
    return len(data) >= len(pattern) and all(p is None or p == b for p, b in zip(pattern, data))


class ScriptedTester(ScriptedClient):
    def __init__(self, db: BusDatabase, steps: list[dict], out: str | Path | None, ecus: tuple[str, ...]) -> None:
        self.ends: dict[str, IsoTpEndpoint] = {}
        func_id = bus = None
        for ecu in ecus:
            req_id, resp_id, func_id, bus = diag_ids(db, ECUS[ecu])
            self.ends[ecu] = IsoTpEndpoint(bus, req_id, resp_id)
        self.functional = IsoTpEndpoint(bus, func_id, None) if func_id is not None else None
        self.rx_ids = frozenset(e.rx_id for e in self.ends.values())
        self._of_id = {e.rx_id: (ecu, e) for ecu, e in self.ends.items()}
        self.path = Path(out) / "diag.json" if out is not None else None
        self.p2 = P2_MS // BASE_PERIOD_MS
        self.p2_star = P2_STAR_MS // BASE_PERIOD_MS
        self.todo = [dict(s, tick=int(round(s["at"] * 1000 / BASE_PERIOD_MS))) for s in steps
                     if s["ecu"] == "all" or s["ecu"] in self.ends]
        self.todo.sort(key=lambda s: s["tick"])
        self.active: dict[str, dict] = {}          # ecu (or "all") -> the exchange in progress
        self.done: list[dict] = []
        self._arrived: dict[str, int] = {}         # ecu -> tick its last complete message arrived
        self.unsolicited = 0                       # responses nobody waited for (late ones)

    # ------------------------------------------------------------------ the plant's calls
    def on_frame(self, frame, tick: int) -> None:
        ecu, end = self._of_id[frame[0]]
        waiting = len(end.inbox)
        end.on_frame(frame, tick)
        if len(end.inbox) > waiting:
            self._arrived[ecu] = tick

    def frames_at(self, tick: int) -> list:
        self._collect(tick)
        for step in list(self.todo):
            key = step["ecu"]
            if step["tick"] > tick:
                break
            busy = key in self.active or (key == "all" and any(k in self.active for k in self.ends)) \
                or (key != "all" and "all" in self.active)
            if busy:
                continue
            self.todo.remove(step)
            end = self.functional if key == "all" else self.ends[key]
            end.send(bytes.fromhex(step["request"]))
            self.active[key] = {**step, "sent_tick": tick, "responses": [], "deadline": None, "late": False}
        out = []
        for end in (*self.ends.values(), self.functional):
            if end is not None:
                out.extend(end.poll(tick))
        for key, ex in self.active.items():
            end = self.functional if key == "all" else self.ends[key]
            if ex["deadline"] is None and not end.busy:
                ex["deadline"] = tick + self.p2      # the request is out: P2 from now
                ex["complete_tick"] = tick
        return out

    def _collect(self, tick: int) -> None:
        """Responses that arrived during the last tick, and exchanges that are over."""
        waiting = set(self.ends) if "all" in self.active else set(self.active)
        for ecu, end in self.ends.items():
            if ecu not in waiting and end.take() is not None:
                self.unsolicited += 1
        for key in list(self.active):
            ex = self.active[key]
            ecus = list(self.ends) if key == "all" else [key]
            for ecu in ecus:
                got = self.ends[ecu].take()
                if got is None:
                    continue
                at = self._arrived.get(ecu, tick)
                payload = got[0]
                ex["responses"].append({"ecu": ecu, "tick": at, "response": payload.hex(" ").upper()})
                since = at - ex.get("complete_tick", ex["sent_tick"])
                limit = self.p2_star if ex.get("pending") else self.p2
                if since > limit:
                    ex["late"] = True
                if len(payload) >= 3 and payload[0] == 0x7F and payload[2] == RESPONSE_PENDING:
                    ex["pending"] = True
                    ex["complete_tick"] = at
                    ex["deadline"] = at + self.p2_star
                elif key != "all":
                    self._finish(key, tick)
                    break
            if key in self.active and ex["deadline"] is not None and tick > ex["deadline"]:
                self._finish(key, tick)

    def _finish(self, key: str, tick: int) -> None:
        ex = self.active.pop(key)
        finals = [r for r in ex["responses"] if not r["response"].startswith("7F") or
                  not r["response"].endswith(f"{RESPONSE_PENDING:02X}")]
        ex["response_ms"] = [(r["tick"] - ex["sent_tick"]) * BASE_PERIOD_MS for r in finals]
        verdict = None
        if "expect" in ex:
            pattern = parse_expect(ex["expect"], "expect")
            if pattern is None:
                verdict = not finals
            else:
                verdict = bool(finals) and all(matches(pattern, bytes.fromhex(r["response"])) for r in finals)
        ex["timing_ok"] = not ex["late"]
        ex["passed"] = (verdict is not False) and ex["timing_ok"]
        self.done.append({k: ex[k] for k in ("at", "ecu", "request", "description", "sent_tick", "responses",
                                             "response_ms", "timing_ok", "passed") if k in ex}
                         | ({"expect": ex["expect"]} if "expect" in ex else {}))

    def close(self) -> None:
        """At the end of the run: exchanges still open are over (no response), the record is written."""
        for key in list(self.active):
            self._finish(key, 1 << 62)
        for step in self.todo:
            self.done.append({"at": step["at"], "ecu": step["ecu"], "request": step["request"],
                              "description": step["description"], "responses": [], "passed": False,
                              "not_sent": "the run ended first", **({"expect": step["expect"]} if "expect" in step
                                                                    else {})})
        self.todo = []
        if self.path is not None:
            self.path.write_text(json.dumps(self.done, indent=1))

    def stats(self) -> dict:
        times = [t for ex in self.done for t in ex.get("response_ms", [])]
        return {"diag_tester": {"exchanges": len(self.done), "failed": sum(1 for ex in self.done if not ex["passed"]),
                                "max_response_ms": max(times, default=None), "unsolicited": self.unsolicited}}
