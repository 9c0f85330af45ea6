"""The controller's math drives the simulator's car round the built-in circuit from perfect predictions.

An "oracle" stands in for the model: each frame it predicts what a good model would — the next
``horizon`` seconds of the racing line at the simulator's speed profile, in the ego frame at the
frame's time, fitted with a degree-7 Bézier curve (protocol.bezier.fit) — so any failure here is
the controller's (steering sign, rear-axle geometry, speed law, traction cap, latency compensation).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.pure_pursuit_control import DEFAULT_GAMMA_S, PursuitParams, control
from controller.speed_law import BangBang, PiSpeed
from protocol import bezier

simulator_world = pytest.importorskip("simulator.world")
from simulator.expert import speed_profile  # noqa: E402
from simulator.metrics import ClosedLoopMetrics  # noqa: E402

HORIZON_S = 1.4
FPS = 60


class Oracle:
    def __init__(self, sim):
        rl = sim.track.raceline
        self.line, self.ds, self.rl = rl.xy, rl.ds, rl
        self.profile = speed_profile(rl, sim.config.vehicle)

    def predict(self, st) -> np.ndarray:
        i = int(self.rl.project(st.xz[None])[2][0])
        idx = (i + np.arange(int(90 * HORIZON_S / self.ds) + 10)) % len(self.line)
        v = np.maximum(self.profile[idx], 5.0)
        t = np.concatenate([[0.0], np.cumsum(self.ds / v[:-1])])
        tt = np.linspace(0.0, HORIZON_S, 60)
        pts = np.stack([np.interp(tt, t, self.line[idx, 0]), np.interp(tt, t, self.line[idx, 1])], -1) - st.xz
        f = np.array([math.cos(st.yaw), math.sin(st.yaw)])
        left = np.array([f[1], -f[0]])  # the simulator's world: left = −right = (sin yaw, −cos yaw)
        return bezier.fit(np.stack([pts @ f, pts @ left], -1), 7)


def drive_one_lap(
    law,
    latency_frames: int = 0,
    compensate: bool = True,
    max_s: float = 100.0,
    gamma: float = DEFAULT_GAMMA_S,
    speed_reference: str = "lookahead",
) -> dict:
    sim = simulator_world.Simulator(simulator_world.SimConfig(track="builtin"), seed=0)
    st = sim.reset()
    oracle = Oracle(sim)
    metrics = ClosedLoopMetrics(sim.track)
    # perfect predictions need no speed calibration (the default's is the shipped model's)
    params = PursuitParams(gamma=gamma, speed_reference=speed_reference, speed_scale=1.0)
    queue: list[np.ndarray] = []
    for _ in range(int(max_s * FPS)):
        queue.append(oracle.predict(st))
        cp = queue.pop(0) if len(queue) > latency_frames else queue[0]
        latency = latency_frames / FPS if compensate else 0.0
        c = control(cp, HORIZON_S, st.speed, params, law, st.yaw_rate, latency, 1 / FPS)
        assert -1 <= c.steer <= 1 and not (c.throttle > 0 and c.brake > 0)
        st = sim.step(c.steer, c.throttle, c.brake)
        metrics.update(st.time, st.xz, st.forward[[0, 2]])
        if sim.lap_times:
            break
    out = metrics.summary()
    out["lap_times"] = list(sim.lap_times)
    return out


@pytest.mark.timeout(180)
@pytest.mark.parametrize("law", [BangBang(), PiSpeed()], ids=["bangbang", "pi"])
@pytest.mark.parametrize(
    ("gamma", "raceline_m"),
    # perfect predictions are followed closest with a short lookahead; the default (tuned for a learned
    # model's noisier curves) cuts the corners a little more: 0.51 m measured with bang-bang
    [(0.3, 0.5), (DEFAULT_GAMMA_S, 0.7)],
    ids=["gamma0.3", "default"],
)
def test_oracle_predictions_drive_a_clean_lap(law, gamma, raceline_m):
    # the paper's reference speed (at the lookahead point): the controller's math with either law
    res = drive_one_lap(law, gamma=gamma)
    print(
        f"{type(law).__name__} γ {gamma}: {res['lap_times']}, BF {res['boundary_failures']}, "
        f"mean/max raceline distance {res['mean_raceline_distance_m']:.3f}/{res['max_raceline_distance_m']:.3f} m"
    )
    assert len(res["lap_times"]) == 1 and res["lap_times"][0] < 75.0  # the expert: ≈ 65 s
    assert res["boundary_failures"] == 0
    assert res["mean_raceline_distance_m"] < raceline_m


@pytest.mark.timeout(180)
def test_default_speed_preview_laps_within_five_percent_of_the_expert_and_stays_inside():
    # the paper's reference asks now for the speed due γ s later: it brakes γ early into each corner
    # (67.0 s on this line, measured); the default 0.1 s preview follows the profile: 65.1 s, measured.
    # The expert's standing lap is 63.6 s; 5 % over it is 66.8 s. (With the PI law the preview is too
    # short: PI lags the reference, so it overspeeds into the corners: docs/serving.md.)
    res = drive_one_lap(BangBang(), speed_reference=PursuitParams().speed_reference)
    assert PursuitParams().speed_reference == "preview"
    assert len(res["lap_times"]) == 1 and res["lap_times"][0] < 63.6 * 1.05
    assert res["boundary_failures"] == 0
    assert res["mean_raceline_distance_m"] < 0.7


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_dead_reckoning_rescues_a_200ms_late_prediction():
    # γ 0.3: with the default 0.6 the long lookahead alone absorbs 200 ms (no failure even uncompensated)
    late = drive_one_lap(PiSpeed(), latency_frames=12, compensate=True, gamma=0.3)
    assert len(late["lap_times"]) == 1 and late["boundary_failures"] == 0
    blind = drive_one_lap(PiSpeed(), latency_frames=12, compensate=False, max_s=80.0, gamma=0.3)
    assert blind["boundary_failures"] > late["boundary_failures"]
