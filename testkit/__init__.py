"""Rigs and stand-ins shared by tests/ and benchmarks/ (never shipped: not in the wheel).

Benchmarks import this, never the `tests` package (tests/unit/test_layout.py checks that).
- `net`, `wait`, `configs`, `worker`: free ports, Zenoh loopback files, polling waits, config
  paths, a stoppable thread that reports its error.
- `service_rig`: the running service + simulator + Zenoh client of the service tests.
- `driver_rig`: the drive chain alone + simulator on a virtual bus.
- `reliability`: fault injection and load rows (tests/reliability, bench_reliability.py).
- `synthetic`, `wsclient`: the dashboard's kinematic service and a viser websocket client.
- `reference`: loop versions of the MPC/PPF steps the vectorised core is checked against.
- `convergence`, `tuning`: the convergence matrix and the tuning protocol of the controller
  studies (benchmarks/bench_convergence.py, tune_controllers.py and their tests).
"""
