"""The controller process: predictions + telemetry in (Zenoh, latest-only), commands out.

When a command goes out: on every new prediction (lowest latency) and, between predictions, at
least ``tick_hz`` times a second — re-pursuing the latest prediction with the longer dead-reckoned
latency — so the agent sees a steady stream and a stale prediction is caught at once. The loop
also wakes exactly when the current prediction turns stale and when the last server's liveliness
token goes away, so the first safe command follows within a millisecond or two, not a tick.

Timing carried by each command (all ``time.monotonic_ns``):
* ``timing.controller_ms`` = command sent − the prediction's arrival here (this process's clock);
* ``timing.total_ms`` = command sent − frame capture, the capture time on this host's clock
  (``age_reference`` auto: moved by the game host's clock offset, estimated from the telemetry's
  stamps, so it holds across machines too);
* the server's stages (transport, queue, preprocess, model) are copied from the prediction.
The first command that carries a new ``source_frame_id`` is the one that measures that frame's
latency; later ones re-issue the same prediction.

Lockstep (``lockstep = true``, for ``deepracing sim --lockstep``, where every joystick command
advances the world): exactly one command per prediction, no ticks, no age limits and no latency
compensation — the simulated world waits for the loop, so wall-clock age means nothing there. Only
when no prediction came for ``lockstep_idle_ms`` (the server is still filling its first window of
C frames, or a frame was dropped) does a safe command advance the world, brake on. Each prediction
is followed with the telemetry of its own frame (session time ≥ the frame's, which the agent takes
from the simulator's stamp): telemetry and frames travel different paths, and on a busy host the
frame's prediction can overtake the frame's telemetry; the loop then waits for it (at most
``lockstep_telemetry_wait_ms``) instead of pursuing with the previous frame's speed and yaw rate.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from controller.config import ControllerSettings
from controller.ego_motion import YawRateEstimator, ego_speed
from controller.failsafe import FailSafeRules
from controller.pure_pursuit_control import PursuitParams, control
from controller.speed_law import BangBang, PiSpeed, SpeedLaw
from protocol import keys
from protocol.clock_offset import RemoteClockOffset
from protocol.messages import Command, Prediction, Telemetry, Timing
from protocol.session_renewal import SessionRenewal

log = logging.getLogger("deepracing.controller")


def make_speed_law(s: ControllerSettings) -> SpeedLaw:
    if s.speed_law == "pi":
        return PiSpeed(
            kp=s.pi_kp,
            ki=s.pi_ki,
            integral_max=s.pi_integral_max,
            ff_speed_mps=s.pi_ff_speed_mps,
            brake_gain=s.pi_brake_gain,
            max_throttle=s.max_throttle,
            max_brake=s.max_brake,
        )
    return BangBang(max_throttle=s.max_throttle, max_brake=s.max_brake)


@dataclass
class _PredictionIn:
    msg: Prediction
    points: np.ndarray
    received_ns: int


@dataclass
class Stats:
    commands: int = 0
    safe: int = 0
    predictions: int = 0
    telemetry: int = 0
    bad_messages: int = 0
    stale: int = 0
    no_server: int = 0
    waiting: int = 0
    errors: int = 0
    telemetry_waits: int = 0  # lockstep: predictions that came before their frame's telemetry
    telemetry_late: int = 0  # lockstep: ... and were followed with older telemetry after the wait


class ControllerNode:
    """Owns the subscriptions, the fail-safe rules and the control loop of one car."""

    def __init__(self, settings: ControllerSettings, session, reopen: Callable[[], object] | None = None):
        """``session`` is the node's from then on: ``close()`` closes it. ``reopen`` opens another like it: a
        client's session is replaced through it when its link to the router dies (``SessionRenewal``)."""
        self.s = settings
        self.session = session
        self._reopen = reopen
        self._renewal: SessionRenewal | None = None
        self._generation = 0
        self.params = PursuitParams.from_settings(settings)
        self._model_params: PursuitParams | None = None  # self.params at the checkpoint's speed scale
        self.rules = FailSafeRules.from_settings(settings)
        self.speed_law = make_speed_law(settings)
        self.yaw = YawRateEstimator()
        self.stats = Stats()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._pred: _PredictionIn | None = None
        self._new_pred = False
        self._telemetry: Telemetry | None = None
        self._telemetry_ns: int | None = None
        self.agent_clock = RemoteClockOffset()  # the game host's clock, from the telemetry's stamps
        self._servers: set[str] = set()
        self._threads: list[threading.Thread] = []
        self._entities: list[object] = []
        self._pub = None
        self._pub_lock = threading.Lock()  # a renewal swaps the publisher under the control loop
        self._sequence = 0
        self._controller_ms: deque[float] = deque(maxlen=2000)  # first command of each frame only
        self._last_frame: int | None = None

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._entities, self._threads = self._declare(self.session, self._generation)
        if self._reopen is not None and self.s.zenoh.effective_mode == "client":
            self._renewal = SessionRenewal(self.session, self._reopen, self._renewed)
            self._renewal.start()

    def _declare(self, session, generation: int) -> tuple[list[object], list[threading.Thread]]:
        """Publisher, subscriptions and liveliness token of this car on ``session``, with their reader threads."""
        import zenoh

        car = self.s.car
        pub = session.declare_publisher(keys.command(car), express=True)
        pred_sub = session.declare_subscriber(keys.prediction(car), zenoh.handlers.RingChannel(1))
        tel_sub = session.declare_subscriber(keys.telemetry(car), zenoh.handlers.RingChannel(1))
        live_sub = session.liveliness().declare_subscriber(
            keys.alive_pattern("server"), lambda sample: self._on_server_liveliness(sample, generation), history=True
        )
        token = session.liveliness().declare_token(keys.alive("controller", car))
        threads = []
        for name, handler, fn in (
            ("predictions", pred_sub.handler, self._on_prediction),
            ("telemetry", tel_sub.handler, self._on_telemetry),
        ):
            th = threading.Thread(target=self._read, args=(handler, fn), name=f"deepracing-ctl-{name}", daemon=True)
            th.start()
            threads.append(th)
        with self._pub_lock:
            self._pub = pub
        return [token, live_sub, pred_sub, tel_sub, pub], threads

    def _renewed(self, session) -> None:
        """The link to the router died and ``session`` replaces the old one: declare everything there.

        The old session's liveliness subscriber may still report its servers gone as it closes; the
        generation check ignores it, and the new subscriber's history lists the servers alive now."""
        old_entities, old_threads = self._entities, self._threads
        with self._lock:
            self._generation += 1
            self._servers.clear()
            self._pred = None  # never follow a prediction from before the loss
            generation = self._generation
        self.session = session
        self._entities, self._threads = self._declare(session, generation)
        self._wake.set()
        *others, old_pub = old_entities
        with self._pub_lock, contextlib.suppress(Exception):  # no put is on its way through it now
            old_pub.undeclare()
        for ent in reversed(others):
            with contextlib.suppress(Exception):
                ent.undeclare()
        for th in old_threads:
            th.join(timeout=1)

    @property
    def renewals(self) -> int:
        """Zenoh sessions opened afresh after the link to the router died."""
        return 0 if self._renewal is None else self._renewal.renewals

    def close(self) -> None:
        """Send a last safe command, undeclare everything (the reader threads end with their channels), then
        close the session the node runs on (after a renewal, the fresh one; the old one is closed already)."""
        if self._renewal is not None:
            self._renewal.stop()
        with contextlib.suppress(Exception):
            self._publish(self._safe("controller stopping"))
        for ent in reversed(self._entities):
            with contextlib.suppress(Exception):  # the session may already be closing
                ent.undeclare()
        for th in self._threads:
            th.join(timeout=2)
        self._entities.clear()
        with contextlib.suppress(Exception):
            self.session.close()

    # ------------------------------------------------------------ inputs
    @staticmethod
    def _read(handler, fn) -> None:
        """Block on a latest-only channel; the channel closing (undeclare) ends the thread."""
        while True:
            try:
                sample = handler.recv()
            except Exception:
                return
            try:
                fn(sample.payload.to_bytes())
            except Exception:  # a bug must not silently end the subscription (the loop would only see staleness)
                log.exception("handling a message failed")

    def _bad(self, what: str, exc: Exception) -> None:
        """Count a malformed message; log the first few and then every 100th, not 60 lines a second."""
        self.stats.bad_messages += 1
        n = self.stats.bad_messages
        if n <= 3 or n % 100 == 0:
            log.warning("ignoring malformed %s (%d so far): %s", what, n, str(exc).splitlines()[0])

    def _on_prediction(self, payload: bytes) -> None:
        now = time.monotonic_ns()
        try:
            msg = Prediction.from_bytes(payload)
            pts = np.asarray(msg.control_points, dtype=np.float64)
        except ValueError as exc:
            self._bad("prediction", exc)
            return
        with self._lock:
            self._pred = _PredictionIn(msg, pts, now)
            self._new_pred = True
            self.stats.predictions += 1
        self._wake.set()

    def _on_telemetry(self, payload: bytes) -> None:
        now = time.monotonic_ns()
        try:
            msg = Telemetry.from_bytes(payload)
            if not all(math.isfinite(v) for v in (msg.speed, msg.session_time, msg.forward.x, msg.forward.z)):
                raise ValueError("non-finite speed, time or heading")
        except ValueError as exc:
            self._bad("telemetry", exc)
            return
        with self._lock:
            self.yaw.update(msg)
            self._telemetry, self._telemetry_ns = msg, now
            self.agent_clock.add(msg.receive_time_ns, now)
            self.stats.telemetry += 1
        if self.s.lockstep:  # a prediction may be waiting for exactly this frame's telemetry
            self._wake.set()

    def _on_server_liveliness(self, sample, generation: int) -> None:
        import zenoh

        key = str(sample.key_expr)
        with self._lock:
            if generation != self._generation:
                return  # from a session already replaced
            if sample.kind == zenoh.SampleKind.PUT:
                self._servers.add(key)
                log.info("server alive: %s", key)
            else:
                self._servers.discard(key)
                log.warning("server gone: %s", key)
                if not self._servers:
                    self._pred = None  # never follow a prediction from before the loss
        self._wake.set()

    # ------------------------------------------------------------ loop
    def run(self, stop: threading.Event, duration_s: float | None = None) -> int:
        """The control loop; returns when ``stop`` is set or after ``duration_s`` seconds."""
        period_ns = int(1e9 / self.s.tick_hz)
        lockstep = self.s.lockstep
        idle_ns = int(self.s.lockstep_idle_ms * 1e6)
        tel_wait_ns = int(self.s.lockstep_telemetry_wait_ms * 1e6)
        waiting_since: int | None = None  # lockstep: a new prediction waits for its frame's telemetry
        last_pub = 0
        last_reason: str | None = "start"
        last_control: tuple[int, float] | None = None  # (monotonic ns, telemetry session time)
        t_start = time.monotonic()
        next_status = t_start + self.s.status_interval_s
        last_status = (t_start, 0, 0)
        servers = 0
        while not stop.is_set():
            if duration_s is not None and time.monotonic() - t_start >= duration_s:
                break
            if self.s.status_interval_s and time.monotonic() >= next_status:
                last_status = self._status(last_status, servers)
                next_status = time.monotonic() + self.s.status_interval_s
            now = time.monotonic_ns()
            with self._lock:
                pred = self._pred
            if lockstep:
                # only new predictions matter, or the idle limit (wake now and then for stop/status too)
                wake_at = min(now + 250_000_000, last_pub + idle_ns)
                if waiting_since is not None:
                    wake_at = min(wake_at, waiting_since + tel_wait_ns)
            else:
                wake_at = last_pub + period_ns
                if pred is not None:
                    deadline = self.rules.prediction_deadline_ns(self._captured_here(pred), pred.received_ns)
                    if deadline > now:
                        wake_at = min(wake_at, deadline)
            self._wake.wait(max(0.0, (wake_at - now) / 1e9))
            self._wake.clear()
            if stop.is_set():
                break
            now = time.monotonic_ns()
            with self._lock:
                pred, new_pred = self._pred, self._new_pred
                self._new_pred = False
                tel, tel_ns, yaw_rate = self._telemetry, self._telemetry_ns, self.yaw.yaw_rate
                servers = len(self._servers)
            reason = self.rules.reason(
                now, servers, None if pred is None else (self._captured_here(pred), pred.received_ns), tel_ns
            )
            if lockstep and new_pred and pred is not None and not _telemetry_of_frame(pred.msg, tel):
                if waiting_since is None:
                    waiting_since = now
                    self.stats.telemetry_waits += 1
                if now - waiting_since < tel_wait_ns:
                    with self._lock:  # keep it pending unless a newer prediction replaced it meanwhile
                        self._new_pred = self._new_pred or self._pred is pred
                    continue
                self.stats.telemetry_late += 1
                log.warning(
                    "lockstep: no telemetry of frame %s after %g ms; following it with older telemetry",
                    pred.msg.frame_id,
                    self.s.lockstep_telemetry_wait_ms,
                )
            waiting_since = None
            if lockstep:
                if not new_pred:
                    if now - last_pub < idle_ns:
                        continue  # each command advances a lockstep world: one per prediction
                    # the loop stalled (the server has no full window yet, or dropped a frame): advance the
                    # world one command with the brake on, so a new frame comes
                    reason = reason or f"lockstep: no new prediction for {self.s.lockstep_idle_ms:g} ms"
            elif not (new_pred or now - last_pub >= period_ns or reason != last_reason):
                continue
            cmd = None
            if reason is None:
                assert pred is not None and tel is not None
                dt = self._dt(last_control, now, tel, lockstep)
                try:
                    cmd, received_ns = self._follow(pred, tel, yaw_rate, now, dt), pred.received_ns
                    last_control = (now, tel.session_time)
                except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
                    # a prediction the math cannot follow must not take the loop down: fail safe
                    self.stats.errors += 1
                    reason = f"cannot follow the prediction ({str(exc).splitlines()[0]})"
            if cmd is None:
                if last_reason is None:
                    log.warning("safe command: %s", reason)
                self._count_safe(reason)
                cmd, received_ns = self._safe(reason, pred), None
                self.speed_law.reset()
                last_control = None
            last_reason = reason
            self._publish(cmd, received_ns)
            last_pub = time.monotonic_ns()
        return 0

    @staticmethod
    def _dt(last: tuple[int, float] | None, now: int, tel: Telemetry, lockstep: bool) -> float:
        """Seconds since the last followed command: wall time, or game time in lockstep (the world waits)."""
        if last is None:
            return 0.0
        return max(0.0, tel.session_time - last[1]) if lockstep else (now - last[0]) / 1e9

    def _captured_here(self, pred: _PredictionIn) -> int:
        """The prediction's frame capture time on this host's clock: as stamped (``capture``), or moved
        by the game host's clock offset (``auto``; until telemetry gives one, its arrival time here)."""
        if self.s.age_reference != "auto":
            return pred.msg.capture_time_ns
        with self._lock:
            here = self.agent_clock.to_local(pred.msg.capture_time_ns)
        return pred.received_ns if here is None else here

    def _params_for(self, msg: Prediction) -> PursuitParams:
        """The pursuit parameters with the checkpoint's speed calibration and steering law, unless the
        settings give their own."""
        scale = msg.speed_scale if self.s.speed_scale is None and msg.speed_scale is not None else None
        steering = msg.steering if self.s.steering is None and msg.steering is not None else None
        want = (scale or self.params.speed_scale, steering or self.params.steering)
        if want == (self.params.speed_scale, self.params.steering):
            return self.params
        if self._model_params is None or (self._model_params.speed_scale, self._model_params.steering) != want:
            self._model_params = replace(self.params, speed_scale=want[0], steering=want[1])
        return self._model_params

    def _follow(self, pred: _PredictionIn, tel: Telemetry, yaw_rate: float, now: int, dt: float) -> Command:
        msg = pred.msg
        latency_s = 0.0
        if self.s.compensate_latency and not self.s.lockstep:  # a lockstep world did not move meanwhile
            ref = pred.received_ns if self.s.age_reference == "receive" else self._captured_here(pred)
            latency_s = max(0.0, (now - ref) / 1e9)
        params = self._params_for(msg)
        c = control(pred.points, msg.horizon_s, ego_speed(tel), params, self.speed_law, yaw_rate, latency_s, dt)
        up = msg.timing  # the server's stages travel on; controller_ms and total_ms are stamped at send
        return Command(
            car_id=self.s.car,
            sequence=0,
            steer=c.steer,
            throttle=c.throttle,
            brake=c.brake,
            source_frame_id=msg.frame_id,
            capture_time_ns=msg.capture_time_ns,
            timing=Timing(
                transport_ms=up.transport_ms,
                queue_ms=up.queue_ms,
                preprocess_ms=up.preprocess_ms,
                model_ms=up.model_ms,
            ),
        )

    def _safe(self, reason: str, pred: _PredictionIn | None = None) -> Command:
        return Command(
            car_id=self.s.car,
            sequence=0,
            steer=0.0,
            throttle=0.0,
            brake=self.s.safe_brake,
            safe=True,
            reason=reason,
            source_frame_id=None if pred is None else pred.msg.frame_id,
            capture_time_ns=None if pred is None else pred.msg.capture_time_ns,
        )

    def _publish(self, cmd: Command, received_ns: int | None = None) -> None:
        """Stamp sequence, send time and timing, then put; ``received_ns`` = the prediction's arrival."""
        self._sequence += 1
        cmd.sequence = self._sequence
        cmd.publish_time_ns = time.monotonic_ns()
        if received_ns is not None:
            cmd.timing.controller_ms = (cmd.publish_time_ns - received_ns) / 1e6
            if cmd.source_frame_id != self._last_frame:  # re-issues of a prediction measure nothing new
                self._controller_ms.append(cmd.timing.controller_ms)
                self._last_frame = cmd.source_frame_id
        if cmd.capture_time_ns is not None and self.s.age_reference != "receive":
            with self._lock:
                here = (
                    self.agent_clock.to_local(cmd.capture_time_ns)
                    if self.s.age_reference == "auto"
                    else cmd.capture_time_ns
                )
            if here is not None:
                cmd.timing.total_ms = (cmd.publish_time_ns - here) / 1e6
        with self._pub_lock:
            self._pub.put(cmd.to_bytes())
        self.stats.commands += 1
        if cmd.safe:
            self.stats.safe += 1

    def _count_safe(self, reason: str) -> None:
        if reason.startswith("prediction stale"):
            self.stats.stale += 1
        elif reason.startswith("no inference server"):
            self.stats.no_server += 1
        else:
            self.stats.waiting += 1

    def _status(self, last: tuple[float, int, int], servers: int) -> tuple[float, int, int]:
        t0, c0, p0 = last
        t = time.monotonic()
        st = self.stats
        span = max(t - t0, 1e-9)
        ms = np.array(self._controller_ms) if self._controller_ms else np.zeros(1)
        log.info(
            "car %s: %.1f cmd/s, %.1f pred/s, servers %d, safe %d (stale %d, no server %d, waiting %d), "
            "controller p50 %.2f ms p99 %.2f ms, game host clock offset %s%s",
            self.s.car,
            (st.commands - c0) / span,
            (st.predictions - p0) / span,
            servers,
            st.safe,
            st.stale,
            st.no_server,
            st.waiting,
            float(np.percentile(ms, 50)),
            float(np.percentile(ms, 99)),
            "unknown" if self.agent_clock.offset_ns is None else f"{self.agent_clock.offset_ns / 1e6:+.1f} ms",
            f", waited for telemetry {st.telemetry_waits} (late {st.telemetry_late})" if self.s.lockstep else "",
        )
        return t, st.commands, st.predictions


def _telemetry_of_frame(pred: Prediction, tel: Telemetry | None, tolerance_s: float = 1e-3) -> bool:
    """Is ``tel`` from the prediction's frame or later? Unknown frame time (no stamp): yes.

    The packet's session time is float32 (≈ 2e-5 s at 300 s), the frame's float64; frames are 16.7 ms
    apart, so a millisecond tells them apart with room to spare."""
    if pred.session_time is None:
        return True
    return tel is not None and tel.session_time >= pred.session_time - tolerance_s


def open_session(settings: ControllerSettings, connect_timeout_ms: int | None = None):
    import zenoh

    return zenoh.open(zenoh.Config.from_json5(settings.zenoh.to_json5(connect_timeout_ms)))
