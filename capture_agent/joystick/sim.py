"""The simulator's virtual joystick (protocol.shm.VirtualJoystick): the sim creates it, we attach."""

from __future__ import annotations

import time

from capture_agent.joystick.base import JoystickBackend


class SimJoystick(JoystickBackend):
    name = "sim"

    def __init__(self, instance: str, open_timeout_s: float = 10.0):
        from protocol.shm import VirtualJoystick, joystick_name

        deadline = time.monotonic() + open_timeout_s
        while True:
            try:
                self._joy = VirtualJoystick(instance)
                break
            except FileNotFoundError:
                if time.monotonic() >= deadline:
                    raise FileNotFoundError(
                        f"no simulator joystick {joystick_name(instance)!r}: is `deepracing sim --joystick {instance}` running?"
                    ) from None
                time.sleep(0.05)
        self.instance = instance
        self._sequence = self._joy.read().sequence

    def apply(self, steer: float, throttle: float, brake: float, new_step: bool = True) -> None:
        # A lockstep simulator advances once per new sequence: fail-safe rewrites keep the sequence.
        if new_step:
            self._sequence += 1
        self._joy.write(steer, throttle, brake, sequence=self._sequence)

    def close(self) -> None:
        self._joy.close()
