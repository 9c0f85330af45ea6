"""OS joystick devices for the real game; each imports its driver only when chosen.

* vJoy (Windows, pyvjoy): axes X = steer, Y = throttle, Z = brake, 0x1..0x8000.
* ViGEm (Windows, vgamepad): an Xbox 360 pad; left stick X = steer, right trigger = throttle,
  left trigger = brake.
* uinput (Linux, python-evdev): a virtual gamepad; ABS_X = steer, ABS_RZ = throttle, ABS_Z = brake.

Steer +1 = full left, so device X = −steer (devices count right as positive).
"""

from __future__ import annotations

import sys

from capture_agent.joystick.base import JoystickBackend
from protocol.errors import UsageError


def _need(platform_prefix: str, what: str) -> None:
    if not sys.platform.startswith(platform_prefix):
        raise UsageError(
            f"the {what} joystick backend works on {'Windows' if platform_prefix == 'win' else 'Linux'} only"
        )


class VJoyJoystick(JoystickBackend):
    name = "vjoy"
    _MIN, _MAX = 0x1, 0x8000

    def __init__(self, device_id: int = 1):
        _need("win", "vJoy")
        try:
            import pyvjoy
        except ImportError:
            raise UsageError("pyvjoy is not installed: pip install pyvjoy (and install the vJoy driver)") from None
        try:
            self._dev = pyvjoy.VJoyDevice(device_id)
        except Exception as exc:
            raise UsageError(f"cannot open vJoy device {device_id}: {exc}") from None

    def _axis(self, v: float) -> int:  # -1..1 → MIN..MAX
        return round(self._MIN + (v + 1.0) / 2.0 * (self._MAX - self._MIN))

    def apply(self, steer: float, throttle: float, brake: float, new_step: bool = True) -> None:
        d = self._dev.data
        d.wAxisX = self._axis(-steer)
        d.wAxisY = self._axis(throttle * 2.0 - 1.0)
        d.wAxisZ = self._axis(brake * 2.0 - 1.0)
        self._dev.update()

    def close(self) -> None:
        self.apply(0.0, 0.0, 0.0)


class ViGEmJoystick(JoystickBackend):
    name = "vigem"

    def __init__(self):
        _need("win", "ViGEm")
        try:
            import vgamepad
        except ImportError:
            raise UsageError(
                "vgamepad is not installed: pip install vgamepad (it installs the ViGEmBus driver)"
            ) from None
        try:
            self._pad = vgamepad.VX360Gamepad()
        except Exception as exc:
            raise UsageError(f"cannot create a ViGEm gamepad: {exc}") from None

    def apply(self, steer: float, throttle: float, brake: float, new_step: bool = True) -> None:
        p = self._pad
        p.left_joystick_float(x_value_float=-steer, y_value_float=0.0)
        p.right_trigger_float(value_float=throttle)
        p.left_trigger_float(value_float=brake)
        p.update()

    def close(self) -> None:
        self.apply(0.0, 0.0, 0.0)


class UinputJoystick(JoystickBackend):
    name = "uinput"
    _RANGE = 32767

    def __init__(self, device_name: str = "DeepRacing virtual gamepad"):
        _need("linux", "uinput")
        try:
            from evdev import AbsInfo, UInput, ecodes
        except ImportError:
            raise UsageError("python-evdev is not installed: pip install evdev") from None
        self._e = ecodes
        axis = AbsInfo(value=0, min=-self._RANGE, max=self._RANGE, fuzz=0, flat=0, resolution=0)
        trig = AbsInfo(value=0, min=0, max=self._RANGE, fuzz=0, flat=0, resolution=0)
        caps = {
            ecodes.EV_ABS: [(ecodes.ABS_X, axis), (ecodes.ABS_Z, trig), (ecodes.ABS_RZ, trig)],
            ecodes.EV_KEY: [ecodes.BTN_SOUTH],
        }
        try:
            self._ui = UInput(caps, name=device_name)
        except Exception as exc:  # /dev/uinput missing or not writable
            raise UsageError(f"cannot create a uinput device ({exc}); is /dev/uinput writable by this user?") from None

    def apply(self, steer: float, throttle: float, brake: float, new_step: bool = True) -> None:
        e, ui = self._e, self._ui
        ui.write(e.EV_ABS, e.ABS_X, round(-steer * self._RANGE))
        ui.write(e.EV_ABS, e.ABS_RZ, round(throttle * self._RANGE))
        ui.write(e.EV_ABS, e.ABS_Z, round(brake * self._RANGE))
        ui.syn()

    def close(self) -> None:
        self.apply(0.0, 0.0, 0.0)
        self._ui.close()
