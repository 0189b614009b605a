"""Rigs and stand-ins shared by tests/ and benchmarks/ (never shipped: not in the wheel).

Benchmarks import this, never the `tests` package (tests/unit/test_layout.py checks that).
- `net`, `wait`, `configs`: free ports, Zenoh loopback files, polling waits, config paths.
- `service_rig`: the running service + simulator + Zenoh client of the service tests.
- `driver_rig`: the drive chain alone + simulator on a virtual bus.
- `reliability`: fault injection and load rows (tests/reliability, bench_reliability.py).
- `synthetic`, `wsclient`: the dashboard's kinematic service and a viser websocket client.
- `reference`: loop versions of the MPC/PPF steps the vectorised core is checked against.
"""
