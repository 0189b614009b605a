"""Browser teleop (OFF unless ``[dashboard].teleop_enabled``): a 2-D pad and a rotation control.

The pad is a 3 x 3 grid of hold buttons (diagonals included) and a rotation pair; while a
button is held the browser calls back at ``teleop_rate_hz`` and each call publishes cmd_vel
(source ``"dashboard-teleop"``), scaled by the speed slider. A watchdog thread sends zero
once when no hold callback came for two periods: releasing a button (or closing the tab, or
losing the connection) stops the base at once, not only after the service's stale timeout.

What the browser sends is input from the network, checked before it moves anything: a speed
slider value that is not a finite number in the slider's range [SPEED_MIN, SPEED_MAX] (a
client can send any value, e.g. -1, which would turn "fwd" into backwards, or NaN) is refused
and the slider set back to its last good value; a hold while it is bad publishes nothing
(the watchdog then stops the base). Every twist published is finite, within the configured
maxima, and has the signs of its button's label (`labelled`).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import viser

from ppf_driver.teleop.mapping import ZERO, Twist, twist_from_pad

_log = logging.getLogger(__name__)

SPEED_MIN = 0.1
SPEED_MAX = 1.0
SPEED_INITIAL = 0.5

PublishTwist = Callable[[float, float, float], None]

# label -> (pad x forward, pad y left, rotation)
PAD_BUTTONS: tuple[tuple[str, float, float, float], ...] = (
    ("↖", 0.7071, 0.7071, 0.0),
    ("↑ fwd", 1.0, 0.0, 0.0),
    ("↗", 0.7071, -0.7071, 0.0),
    ("← left", 0.0, 1.0, 0.0),
    ("→ right", 0.0, -1.0, 0.0),
    ("↙", -0.7071, 0.7071, 0.0),
    ("↓ back", -1.0, 0.0, 0.0),
    ("↘", -0.7071, -0.7071, 0.0),
    ("⟲ rotate left", 0.0, 0.0, 1.0),
    ("⟳ rotate right", 0.0, 0.0, -1.0),
)


def labelled(
    twist: Twist, button: tuple[float, float, float], max_linear: float, max_angular: float
) -> bool:
    """`twist` is finite, within the maxima, and each component has its button's sign
    (zero where the button has zero)."""
    vx, vy, wz = twist
    if not all(math.isfinite(v) for v in twist):
        return False
    if math.hypot(vx, vy) > max_linear * (1 + 1e-9) or abs(wz) > max_angular * (1 + 1e-9):
        return False
    maxima = (max_linear, max_linear, max_angular)
    for v, b, top in zip(twist, button, maxima, strict=True):
        if b == 0 or top == 0:
            if v != 0:
                return False
        elif (b > 0) != (v > 0) or v == 0:
            return False
    return True


class TeleopPanel:
    """The teleop folder and its release watchdog (a thread: ``ppf-dashboard-teleop``)."""

    def __init__(
        self,
        server: viser.ViserServer,
        publish: PublishTwist,
        *,
        max_linear: float,
        max_angular: float,
        rate_hz: float,
    ) -> None:
        self._publish = publish
        self.max_linear = max_linear
        self.max_angular = max_angular
        self.period = 1.0 / rate_hz
        self._lock = threading.Lock()
        self._last_hold = -1e9
        self._active = False
        self.sent = 0
        self.rejected = 0
        self._last_reject_log = -1e9
        self.last_twist: Twist | None = None
        gui = server.gui
        with gui.add_folder("Teleop (browser)"):
            gui.add_markdown(
                f"Hold a button to drive (up to {max_linear:.2f} m/s, {max_angular:.2f} rad/s); "
                "release stops the base."
            )
            self.speed = gui.add_slider(
                "speed", min=SPEED_MIN, max=SPEED_MAX, step=0.05, initial_value=SPEED_INITIAL
            )
            self._good_speed = SPEED_INITIAL
            self.speed.on_update(self._on_speed)
            self.buttons: dict[str, Any] = {}
            for label, x, y, r in PAD_BUTTONS:
                button = gui.add_button(label)
                button.on_hold(self._holder(x, y, r), callback_hz=rate_hz)
                self.buttons[label] = button
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._watch, name="ppf-dashboard-teleop", daemon=True
        )
        self._thread.start()

    @staticmethod
    def speed_ok(value: Any) -> bool:
        return (
            isinstance(value, int | float)
            and not isinstance(value, bool)
            and math.isfinite(value)
            and SPEED_MIN <= value <= SPEED_MAX
        )

    def _reject(self, what: str) -> None:
        self.rejected += 1
        now = time.monotonic()
        if now - self._last_reject_log > 5.0:
            self._last_reject_log = now
            _log.warning("teleop: refused %s (%d refused so far)", what, self.rejected)

    def _on_speed(self, _event: Any) -> None:
        value = self.speed.value
        if self.speed_ok(value):
            self._good_speed = float(value)
            return
        self._reject(f"speed slider value {value!r} (expected {SPEED_MIN}..{SPEED_MAX})")
        self.speed.value = self._good_speed  # type: ignore[misc]

    def twist_for(self, x: float, y: float, r: float) -> Twist:
        """The twist a pad deflection gives at the current speed slider; ValueError when the
        slider's value is not a finite number in [SPEED_MIN, SPEED_MAX]."""
        k = self.speed.value
        if not self.speed_ok(k):
            raise ValueError(f"teleop: speed {k!r} is not a number in [{SPEED_MIN}, {SPEED_MAX}]")
        twist = twist_from_pad(x * k, y * k, r * k, self.max_linear, self.max_angular)
        if not labelled(twist, (x, y, r), self.max_linear, self.max_angular):
            raise ValueError(f"teleop: twist {twist} does not match the button ({x}, {y}, {r})")
        return twist

    def _holder(self, x: float, y: float, r: float) -> Callable[[Any], None]:
        def on_hold(_event: Any) -> None:
            try:
                twist = self.twist_for(x, y, r)
            except ValueError as err:
                self._reject(str(err))
                return
            self.hold(twist)

        return on_hold

    def hold(self, twist: Twist) -> None:
        """One hold callback: publish `twist` and re-arm the release watchdog."""
        with self._lock:
            self._last_hold = time.monotonic()
            self._active = True
        self._send(twist)

    def _send(self, twist: Twist) -> None:
        self._publish(*twist)
        self.sent += 1
        self.last_twist = twist

    def _watch(self) -> None:
        while not self._stop.wait(self.period / 2):
            with self._lock:
                released = self._active and time.monotonic() - self._last_hold > 2 * self.period
                if released:
                    self._active = False
            if released:
                try:
                    self._send(ZERO)
                except Exception:  # the e-stop path is separate; keep watching
                    _log.exception("teleop: sending zero on release failed")

    def close(self) -> None:
        """Stop the watchdog; a held control is released with one zero command."""
        self._stop.set()
        self._thread.join(1.0)
        with self._lock:
            was_active, self._active = self._active, False
        if was_active:
            self._send(ZERO)
