"""A minimal viser websocket client (tests and the benchmark): what a browser tab does on the
wire, without the rendering. Receives the server's message windows and can press a button.
msgspec, websockets and zstandard are declared in the `dev` extra (viser itself needs them).

Wire format of viser 1.1 (server -> client): [8 B msgpack length][8 B compressed length]
[zstd(msgpack {"messages": [...], ...})][padding][raw array buffers]. Client -> server: plain
msgpack of one message dict. The websocket subprotocol must be ``viser-v<version>``.
"""

from __future__ import annotations

import threading
from typing import Any

import msgspec.msgpack
import viser
import websockets.sync.client
import zstandard
from websockets.exceptions import ConnectionClosed
from websockets.typing import Origin, Subprotocol


class ViserWsClient:
    """Connects to a viser server at `url` (``ws://`` or ``http://``) on a background thread.

    decode: unpack every window into `messages` (a list of dicts with "type"); False only counts
    bytes (the benchmark's light client). Call close() when done.
    """

    def __init__(
        self,
        url: str,
        *,
        decode: bool = True,
        origin: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        # origin: the Origin header a browser would send (None: none, as a program sends);
        # a ``?token=`` in `url` passes the dashboard's gate (dashboard/gate.py).
        ws_url = url.replace("http://", "ws://", 1)
        self._ws = websockets.sync.client.connect(
            ws_url,
            subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
            max_size=None,
            origin=None if origin is None else Origin(origin),
            additional_headers=headers,
        )
        self._decode = decode
        self._zstd = zstandard.ZstdDecompressor()
        self._lock = threading.Lock()
        self.messages: list[dict[str, Any]] = []
        self.bytes_received = 0
        self.windows = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="viser-ws-client", daemon=True)
        self._thread.start()
        # viser counts a client as connected (GUI callbacks run) after its first camera message.
        camera = {
            "type": "ViewerCameraMessage",
            "wxyz": (1.0, 0.0, 0.0, 0.0),
            "position": (-6.0, 0.0, 4.0),
            "fov": 1.0,
            "near": 0.01,
            "far": 1000.0,
            "image_height": 720,
            "image_width": 1280,
            "look_at": (0.0, 0.0, 0.0),
            "up_direction": (0.0, 0.0, 1.0),
        }
        self._ws.send(msgspec.msgpack.encode(camera))

    def _run(self) -> None:
        try:
            while True:
                raw = self._ws.recv()
                if not isinstance(raw, bytes):
                    continue
                self.bytes_received += len(raw)
                self.windows += 1
                if self._decode:
                    batch = self.decode_window(raw)
                    with self._lock:
                        self.messages.extend(batch)
        except ConnectionClosed:
            return
        except BaseException as err:  # kept for the caller
            self.error = err

    def decode_window(self, raw: bytes) -> list[dict[str, Any]]:
        inner_len = int.from_bytes(raw[:8], "little")
        comp_len = int.from_bytes(raw[8:16], "little")
        inner = self._zstd.decompress(raw[16 : 16 + comp_len], max_output_size=inner_len)
        obj = msgspec.msgpack.decode(inner)
        return list(obj.get("messages", ()))

    def find(self, type_name: str, **props: Any) -> list[dict[str, Any]]:
        """Messages of `type_name` whose props contain `props` (e.g. label="E-STOP")."""
        with self._lock:
            found = []
            for m in self.messages:
                if m.get("type") != type_name:
                    continue
                p = m.get("props") or {}
                if all(p.get(k) == v for k, v in props.items()):
                    found.append(m)
            return found

    def click(self, uuid: str) -> None:
        """Press a GUI button, as the browser does (GuiUpdateMessage value=True)."""
        message = {"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": True}}
        self._ws.send(msgspec.msgpack.encode(message))

    def hold(self, uuid: str, frequency: float) -> None:
        """One hold tick of a button with an on_hold callback at `frequency` (Hz)."""
        message = {"type": "GuiButtonHoldMessage", "uuid": uuid, "frequency": float(frequency)}
        self._ws.send(msgspec.msgpack.encode(message))

    def close(self) -> None:
        self._ws.close()
        self._thread.join(2.0)
