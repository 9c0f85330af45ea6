"""The controller role: Bézier predictions + telemetry → joystick commands (numpy + zenoh, never torch).

Modules: ``config`` (settings), ``pure_pursuit_control`` (the math, pure functions), ``ego_motion``
(yaw rate, dead reckoning), ``speed_law`` (bang-bang, PI), ``failsafe`` (when not to follow),
``node`` (the Zenoh process), ``cli`` (``deepracing controller``). See docs/controller.md.
"""
