"""Joystick output: backends chosen by a spec (``none``, ``sim:INSTANCE``, ``vjoy[:ID]``, ``vigem``,
``uinput``), steering calibration, and the deadman (capture_agent.joystick.deadman)."""

from __future__ import annotations

from capture_agent.joystick.base import Calibration, JoystickBackend, NullJoystick
from protocol.errors import UsageError

SPEC_HELP = "none | sim:INSTANCE | vjoy[:DEVICE] | vigem | uinput"


def open_backend(spec: str) -> JoystickBackend:
    """The backend a spec names; its driver is imported only here. UsageError if unusable."""
    kind, _, arg = spec.partition(":")
    if kind == "none":
        return NullJoystick()
    if kind == "sim":
        if not arg:
            raise UsageError("the sim joystick needs an instance: sim:INSTANCE")
        from capture_agent.joystick.sim import SimJoystick

        return SimJoystick(arg)
    from capture_agent.joystick import devices

    if kind == "vjoy":
        try:
            return devices.VJoyJoystick(int(arg) if arg else 1)
        except ValueError:
            raise UsageError(f"vjoy device {arg!r} is not a number") from None
    if kind == "vigem":
        return devices.ViGEmJoystick()
    if kind == "uinput":
        return devices.UinputJoystick()
    raise UsageError(f"joystick {spec!r} is not one of {SPEC_HELP}")


__all__ = ["SPEC_HELP", "Calibration", "JoystickBackend", "NullJoystick", "open_backend"]
