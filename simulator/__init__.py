"""The F1 game's stand-in: a track, an F1-like car, a rendered driver's view, the game's UDP
telemetry, a shared-memory "screen" and a virtual joystick.

In-process API (what training and evaluation use)::

    from simulator.world import Simulator, SimConfig        # SimConfig(track="builtin", ...)
    from simulator.expert import ExpertDriver, ExpertConfig, perturb
    from simulator.metrics import ClosedLoopMetrics
    from simulator.track import load_track                   # "builtin", TUMFTM CSV, trackfile prefix

    sim = Simulator(SimConfig(track="builtin"), seed=0)      # physics 240 Hz, frames 60 Hz
    expert = ExpertDriver(sim.track, sim.config.vehicle, ExpertConfig(lateral_offset_m=0.0, speed_scale=1.0))
    state = sim.reset()                                      # start line, standing; reset(progress, lateral, heading, speed)
    for _ in range(600):
        steer, throttle, brake = expert.control(state)       # steer +1 = full LEFT (our Command convention)
        state = sim.step(steer, throttle, brake)             # one frame = 1/60 s (frames=N holds it N frames)
        image = sim.render(200, 66)                          # RGB uint8 (66, 200, 3), driver's view
        packets = sim.telemetry_datagrams(2019)              # the game's UDP bytes for this frame
    state.position, state.velocity, state.forward, state.yaw # game world frame: x, z ground, y up
    state.lap, state.lap_distance, state.lap_time, sim.lap_times, sim.time

Frames: the game's world frame (x, z on the ground, y up), right-handed: seen from above with x
to the right, z points down the page (checked against the F1 25 capture: the game's right
vector is forward turned +90° in (x, z)). ``yaw`` = atan2(forward_z, forward_x); forward =
(cos yaw, 0, sin yaw), right = (−sin yaw, 0, cos yaw), left turns decrease yaw. The game's own
yaw field is atan2(forward_x, forward_z) (what the UDP motion packet carries). The CLI (``deepracing sim``) lives in ``simulator.cli``.
"""
