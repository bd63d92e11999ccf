"""`MobileVLAKeyboardTeleop` (`--teleop.type=mobilevla_keyboard`): hold keys to drive the sim quadruped.

Keys (lerobot-record keeps the arrows, Esc and n / r / q for its own controls; none is used here):

    W / S   forward / backward (`linear_speed` m/s)     A / D   left / right (`lateral_speed` m/s)
    J / L   turn left / right (`turn_rate` rad/s)       C       crawl while held (moves as above, body low)
    U       unload the carried ball                     space   stop: ends the episode ("done")
    1 2 3 4 Go2 gestures: hello, stretch, jump, dance
    nothing held: `move` at zero velocity (stand still)

Precedence when several are held: space > gesture (lowest number) > U > the moves. The action is
`{x.vel m/s, y.vel m/s, theta.vel rad/s, action_id.pos}` (ids from `cot.DEFAULT_ACTIONS`).

Needs `pynput` (pip install pynput) and a keyboard it can read: an X11 session on Linux (not Wayland,
not headless), a Windows desktop, or macOS with Input Monitoring. Otherwise `connect()` raises a
RuntimeError that says why and what to use instead (`--teleop.type=mobilevla_scripted` headless).
"""

from __future__ import annotations

import importlib.util
import logging
import os
import platform
import threading
from collections.abc import Mapping

from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from lerobot_mobilevla.cot import DEFAULT_ACTIONS

from .configs import MobileVLAKeyboardTeleopConfig
from .sim_robot import vector_to_action
from .teleop_base import MobileVLATeleopBase

logger = logging.getLogger(__name__)

#: lerobot-record's own keys (lerobot.utils.keyboard_input.init_keyboard_listener), never bound here.
RECORD_CONTROL_KEYS = frozenset({"right", "left", "up", "down", "esc", "n", "r", "q"})
GESTURE_KEYS = {"1": "hello", "2": "stretch", "3": "jump", "4": "dance"}
#: every key this teleoperator reads
KEYS = frozenset({"w", "s", "a", "d", "j", "l", "c", "u", "space", *GESTURE_KEYS})


def keys_to_action(pressed: set[str], config: MobileVLAKeyboardTeleopConfig) -> dict[str, float]:
    """The action for the set of held keys (lower-case characters, "space"); see the module docstring."""
    pressed = {k.lower() for k in pressed} & KEYS
    if "space" in pressed:
        return vector_to_action([0.0, 0.0, 0.0, DEFAULT_ACTIONS.index("stop")])
    gestures = sorted(k for k in pressed if k in GESTURE_KEYS)
    if gestures:
        return vector_to_action([0.0, 0.0, 0.0, DEFAULT_ACTIONS.index(GESTURE_KEYS[gestures[0]])])
    if "u" in pressed:
        return vector_to_action([0.0, 0.0, 0.0, DEFAULT_ACTIONS.index("unload")])

    def axis(plus: str, minus: str) -> float:
        return float(plus in pressed) - float(minus in pressed)

    vx = config.linear_speed * axis("w", "s")
    vy = config.lateral_speed * axis("a", "d")
    wz = config.turn_rate * axis("j", "l")
    label = "crawl" if "c" in pressed else "move"
    return vector_to_action([vx, vy, wz, DEFAULT_ACTIONS.index(label)])


def keyboard_unavailable_reason(environ: Mapping[str, str] | None = None, system: str | None = None,
                                pynput_installed: bool | None = None) -> str | None:
    """Why pynput cannot read held keys here (None when it can): not installed, no display, Wayland."""
    environ = os.environ if environ is None else environ
    system = platform.system() if system is None else system
    if pynput_installed is None:
        pynput_installed = importlib.util.find_spec("pynput") is not None
    if not pynput_installed:
        return "the Python package pynput is not installed (pip install pynput)"
    if system == "Linux":
        if not (environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY")):
            return "no display: DISPLAY is not set (a headless machine or an SSH session without X forwarding)"
        if environ.get("XDG_SESSION_TYPE", "").lower() == "wayland" or environ.get("WAYLAND_DISPLAY"):
            return "this is a Wayland session, where pynput cannot read global key presses (use an X11 session)"
    return None


class MobileVLAKeyboardTeleop(MobileVLATeleopBase):
    """See the module docstring."""

    config_class = MobileVLAKeyboardTeleopConfig
    name = "mobilevla_keyboard"

    def __init__(self, config: MobileVLAKeyboardTeleopConfig):
        super().__init__(config)
        self.listener = None
        self._pressed: set[str] = set()
        self._lock = threading.Lock()

    @property
    def is_connected(self) -> bool:
        return self.listener is not None

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        """Start the pynput listener; RuntimeError when no keyboard can be read here."""
        reason = keyboard_unavailable_reason()
        if reason is not None:
            raise RuntimeError(
                f"--teleop.type=mobilevla_keyboard cannot read the keyboard: {reason}. It needs pynput and an "
                "X11 display (or a Windows / macOS desktop). Headless, record with --teleop.type=mobilevla_scripted."
            )
        from pynput import keyboard  # optional dependency, checked above

        def name_of(key) -> str | None:
            if key == keyboard.Key.space:
                return "space"
            char = getattr(key, "char", None)
            return char.lower() if char else None

        def on_press(key) -> None:
            name = name_of(key)
            if name in KEYS:
                with self._lock:
                    self._pressed.add(name)

        def on_release(key) -> None:
            with self._lock:
                self._pressed.discard(name_of(key))

        self.listener = keyboard.Listener(on_press=on_press, on_release=on_release)
        self.listener.start()
        logger.info("mobilevla_keyboard: W/S A/D J/L move, C crawl, U unload, space stop, 1-4 gestures")

    @check_if_not_connected
    def get_action(self) -> dict[str, float]:
        with self._lock:
            pressed = set(self._pressed)
        return keys_to_action(pressed, self.config)

    @check_if_not_connected
    def disconnect(self) -> None:
        self.listener.stop()
        self.listener = None
