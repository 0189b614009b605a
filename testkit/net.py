"""Free loopback ports and Zenoh loopback config files (tests and benchmarks)."""

from __future__ import annotations

import json
import socket
from pathlib import Path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def zenoh_loopback_file(
    directory: Path, listen_port: int, connect: list[int] | None = None
) -> Path:
    """A standard Zenoh JSON5 file: peer, multicast scouting off, tcp/127.0.0.1 endpoints only."""
    config = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": [f"tcp/127.0.0.1:{listen_port}"]},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{p}" for p in (connect or [])]},
    }
    path = directory / f"zenoh-{listen_port}.json5"
    path.write_text(json.dumps(config, indent=2))
    return path
