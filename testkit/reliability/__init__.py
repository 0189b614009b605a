"""Fault injection and measurement on a running service rig (`testkit.service_rig.Rig`).

A row of the fault table is one function ``row_*(rig, ...)``: it drives the base with a sweeping
command (every one of the eight motors turning), injects the fault, samples the simulator's
ground truth until every motor stands, then recovers the way an operator would (clear the
cause, ``{prefix}/reset`` over Zenoh) and drives again. tests/reliability asserts what must hold
(all stopped, quick stop to every motor in one cycle, recovery); benchmarks/bench_reliability.py
prints the times. Times are taken by polling the simulator, which can only make them later,
never earlier.

- `drive`: commanding the rig (the sweep), recovery, loop and fault figures.
- `stops`: recording a stop, reading the quick stop off the bus, the `FaultRow`.
- `faults`: the fault rows (drive dropout, EMCY, late/duplicated frames, bus-off, frozen
  service, stalled loop).
- `load`: the load rows (peers, busy cores, cmd_vel flood, many subscribers).
"""
