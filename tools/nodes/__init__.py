"""Nodes on the bus: the plant (time owner and bench recorder) and the controller nodes (ABS, EMA, signal
generator, ideal actuator, intruder).

A node object only turns frames into frames (`handle`, `begin_tick`/`end_tick`); the tick engine
(`tools.nodes.engine`) owns the buses and the clock, so the same nodes run as separate processes
(any python-can bus) or all in one process (MIL, the in-process router or python-can's `virtual`).
"""
