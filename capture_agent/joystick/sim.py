"""The simulator's virtual joystick (protocol.shm.VirtualJoystick): the sim creates it, we attach."""

from __future__ import annotations

import time

from capture_agent.joystick.base import JoystickBackend


class SimJoystick(JoystickBackend):
    name = "sim"

    def __init__(self, instance: str, open_timeout_s: float = 10.0):
        from capture_agent.sources.sim import shm_identity
        from protocol.shm import VirtualJoystick, joystick_name

        self._name = joystick_name(instance)
        self._identity_of = shm_identity
        deadline = time.monotonic() + open_timeout_s
        while True:
            try:
                self._identity = shm_identity(self._name)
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
        self._checked = time.monotonic()
        self.reattached = 0

    def _maybe_reattach(self) -> None:
        """Once a second: if the simulator was restarted (a new joystick block), attach to the new one."""
        from protocol.shm import VirtualJoystick

        self._checked = time.monotonic()
        ident = self._identity_of(self._name)
        if ident is None or ident == self._identity:
            return
        try:
            new = VirtualJoystick(self.instance)
        except (FileNotFoundError, ValueError):
            return
        self._joy.close()
        self._joy, self._identity = new, ident
        self._sequence = new.read().sequence
        self.reattached += 1

    def apply(self, steer: float, throttle: float, brake: float, new_step: bool = True) -> None:
        if time.monotonic() - self._checked > 1.0:
            self._maybe_reattach()
        # A lockstep simulator advances once per new sequence: fail-safe rewrites keep the sequence.
        if new_step:
            self._sequence += 1
        self._joy.write(steer, throttle, brake, sequence=self._sequence)

    def close(self) -> None:
        self._joy.close()
