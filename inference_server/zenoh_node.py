"""The Zenoh side of the server: frames in (latest-only per car), predictions out, a queryable, liveliness.

Several servers share the cars (``shard="auto"``, docs/scale-out.md): each watches the others'
liveliness tokens and serves only the cars that rendezvous hashing gives it
(:mod:`inference_server.sharding`); a frame of another server's car is dropped in the callback,
before anything is decoded, and a predict query for it gets no reply from this server (the
queryables are declared incomplete, so a query reaches every server and only the owner answers).

The subscriber callback only files the payload under its car (keeping at most C frames per car —
older ones can never be in the next window — and counting what it drops), so a slow model never
builds a backlog; one worker thread runs :class:`Pipeline.step` on whatever is pending.

A client of a router (``reopen`` given) opens a fresh session when its link dies and declares all of
it again there (``protocol.session_renewal``: Zenoh's own reconnect joins the router's dying session
and recovers only 0.6-1.3 s after the link returns). The cars' windows stay: the frame-id and
capture-time gap rules of :mod:`inference_server.sessions` restart a window that the outage broke.
"""

from __future__ import annotations

import contextlib
import hmac
import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from inference_server.pipeline import Arrival, Pipeline
from inference_server.sharding import Shard
from inference_server.window import InputError, decode_window, to_rgb
from protocol import keys
from protocol.messages import Prediction
from protocol.session_renewal import SessionRenewal

log = logging.getLogger("deepracing.server")


class ZenohNode:
    def __init__(
        self,
        pipeline: Pipeline,
        session,
        name: str,
        token: str | None = None,
        shard: str = "auto",
        reopen: Callable[[], object] | None = None,
    ):
        """``reopen`` opens another session like ``session`` (a client's): given, the node replaces its
        session through it when the link to the router dies, and ``session`` is then closed here."""
        self.pipeline = pipeline
        self.shard = Shard(name, shard)
        self.not_owned = 0  # frames of cars another server owns, dropped undecoded
        self._token_bytes = token.encode() if token is not None else None
        self.session = session
        self.name = name
        self.context = pipeline.engine.context
        self._cond = threading.Condition()
        self._pending: dict[str, deque[Arrival]] = {}
        self._publishers: dict[str, object] = {}
        self._pub_lock = threading.Lock()  # a renewal swaps the publishers under the serving loop
        self._swap = threading.Lock()  # one declaration at a time: a renewal, or the token at readiness
        self._generation = 0  # callbacks of a replaced session carry an older one and are ignored
        self._ready = False
        self._reopen = reopen
        self.renewal: SessionRenewal | None = None
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._queries = ThreadPoolExecutor(max_workers=1, thread_name_prefix="deepracing-query")
        self._token = None
        self._sub = None
        self._queryable = None
        self._live_sub = None
        self.errors = 0

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        with self._swap:
            self._declare(self.session, self._generation)
        self._worker = threading.Thread(target=self._run, name="deepracing-serve", daemon=True)
        self._worker.start()
        if self._reopen is not None:
            self.renewal = SessionRenewal(self.session, self._reopen, self._renewed)
            self.renewal.start()

    def _declare(self, session, generation: int) -> None:
        """Subscriptions and queryable on ``session``, their callbacks tagged with ``generation``."""
        if self.shard.mode == "auto":
            self._live_sub = session.liveliness().declare_subscriber(
                keys.alive_pattern("server"), lambda s: self._on_server(s, generation), history=True
            )
        self._sub = session.declare_subscriber(keys.all_cars(keys.FRAME), lambda s: self._on_frame(s, generation))
        self._queryable = session.declare_queryable(keys.predict_query("*"), lambda q: self._on_query(q, generation))

    def _renewed(self, session) -> None:
        """The link to the router died and ``session`` replaces the old one: declare everything there.

        Subscriptions first (frames flow at once), then the cars' publishers and, once ready, the
        token. Sharded, the servers alive are read afresh: the new liveliness subscriber's history
        adds them, a liveliness get tells which of those known before are gone (the old session's
        own reports are ignored, by generation, as it closes).
        """
        with self._swap:
            old = [self._token, self._live_sub, self._sub, self._queryable]
            self._generation += 1
            known = set(self.shard.live()) - {self.shard.name}
            self.session = session
            self._declare(session, self._generation)
            with self._pub_lock:  # no put is on its way through the old ones after this
                old_pubs = self._publishers
                self._publishers = {c: session.declare_publisher(keys.prediction(c), express=True) for c in old_pubs}
            self._token = session.liveliness().declare_token(keys.alive("server", self.name)) if self._ready else None
        for ent in (*old, *old_pubs.values()):
            if ent is not None:
                with contextlib.suppress(Exception):  # the old session is closing
                    ent.undeclare()
        if self.shard.mode == "auto":
            alive = self._servers_alive(session)
            if alive is not None:
                for name in known - alive:
                    self.shard.server_down(name)
        log.info("declared again on the fresh session: %d car publisher(s), token %s", len(old_pubs), self._ready)

    @property
    def renewals(self) -> int:
        """Zenoh sessions opened afresh after the link to the router died."""
        return 0 if self.renewal is None else self.renewal.renewals

    def declare_ready(self) -> None:
        """Readiness = the liveliness token; declared only after warm-up.

        Sharded, the servers already alive are read first (a synchronous liveliness get, besides the
        subscriber's history), so a server joining a fleet does not serve every car for the moment
        before it has heard of the others.
        """
        if self.shard.mode == "auto":
            for name in self._servers_alive(self.session) or ():  # best effort: the history follows anyway
                self.shard.server_up(name)
            self.shard.join()
        with self._swap:  # on the session of the moment, should a renewal have just replaced it
            self._ready = True
            self._token = self.session.liveliness().declare_token(keys.alive("server", self.name))

    @staticmethod
    def _servers_alive(session) -> set[str] | None:
        """The servers' names in the liveliness tokens alive now (a synchronous get); None if it failed."""
        try:
            replies = session.liveliness().get(keys.alive_pattern("server"), timeout=1.0)
            return {_server_name(r.ok.key_expr) for r in replies if r.ok is not None}
        except Exception:
            return None

    def stop(self) -> None:
        """Stop serving and undeclare everything; the session (after a renewal, the fresh one) stays open."""
        if self.renewal is not None:
            self.renewal.stop()
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._worker:
            self._worker.join(timeout=5)
        self._queries.shutdown(wait=True, cancel_futures=True)
        self.shard.leave()
        with self._pub_lock:
            pubs, self._publishers = self._publishers, {}
        for ent in (self._token, self._live_sub, self._sub, self._queryable, *pubs.values()):
            if ent is not None:
                with contextlib.suppress(Exception):  # the session may already be closing
                    ent.undeclare()

    # ------------------------------------------------------------ sharding
    def _on_server(self, sample, generation: int) -> None:
        import zenoh

        if generation != self._generation:
            return  # a replaced session reporting its servers gone as it closes
        name = _server_name(sample.key_expr)
        if name == self.shard.name:
            return  # this server's own token
        if sample.kind == zenoh.SampleKind.PUT:
            self.shard.server_up(name)
            log.info("server %s alive: %d live, cars re-hashed", name, len(self.shard.live()))
        else:
            self.shard.server_down(name)
            log.warning("server %s gone: %d live, its cars re-hashed", name, len(self.shard.live()))

    # ------------------------------------------------------------ frames
    def _on_frame(self, sample, generation: int) -> None:
        recv = time.monotonic_ns()
        if generation != self._generation:
            return  # a replaced session's late delivery
        try:
            car = keys.check_car_id(keys.car_of(str(sample.key_expr)))
        except ValueError:
            self.pipeline.drop("bad_car_id")
            return
        if not self.shard.owns(car):
            self.not_owned += 1
            return
        payload = sample.payload.to_bytes()
        with self._cond:
            q = self._pending.get(car)
            if q is None:
                if (
                    car not in self.pipeline.sessions.sessions
                    and len(self.pipeline.sessions) + len(self._pending) >= self.pipeline.settings.max_cars
                ):
                    self.pipeline.drop("too_many_cars")
                    return
                q = self._pending[car] = deque()
            if len(q) >= self.context:
                q.popleft()
                self.pipeline.drop("stale")
            q.append(Arrival(car, payload, recv))
            self._cond.notify()

    def _run(self) -> None:
        last_sweep = time.monotonic()
        while not self._stop.is_set():
            with self._cond:
                if not self._pending:
                    self._cond.wait(timeout=0.25)
            arrivals = self._take_pending()
            if arrivals:
                try:
                    self.pipeline.step(arrivals, self._publish, more=self._take_pending)
                except Exception:  # a bug must not take the serving loop down; it is logged and counted
                    self.errors += 1
                    self.pipeline.drop("internal_error", len(arrivals))
                    log.exception("serving step failed")
            now = time.monotonic()
            if now - last_sweep > 0.5:
                last_sweep = now
                for car in self.pipeline.sessions.expire(now):
                    with self._pub_lock:
                        pub = self._publishers.pop(car, None)
                    if pub is not None:
                        with contextlib.suppress(Exception):  # declared on a session since replaced
                            pub.undeclare()
                    log.info("car %s idle for %.1f s: session closed", car, self.pipeline.settings.idle_timeout_s)
                self.pipeline.metrics.cars.set(len(self.pipeline.sessions))

    def _take_pending(self) -> list[Arrival]:
        with self._cond:
            pending, self._pending = self._pending, {}
        return [a for q in pending.values() for a in q]

    def _publish(self, car: str, pred: Prediction) -> None:
        with self._pub_lock:
            pub = self._publishers.get(car)
            if pub is None:
                pub = self._publishers[car] = self.session.declare_publisher(keys.prediction(car), express=True)
            pub.put(pred.to_bytes())

    # ------------------------------------------------------------ queries
    def _authorized(self, query) -> bool:
        """The server's token, carried in the query's attachment or as its ``token=`` parameter (constant time)."""
        if self._token_bytes is None:
            return True
        given = query.attachment.to_bytes() if query.attachment is not None else None
        if given is None:
            param = query.parameters.get("token")
            given = param.encode() if param is not None else b""
        return hmac.compare_digest(given, self._token_bytes)

    def _on_query(self, query, generation: int) -> None:
        if generation != self._generation:
            query.drop()  # asked of a replaced session: its reply could not get back
            return
        if not self.shard.owns(_query_car(query.key_expr)):
            query.drop()  # the car's owner answers; this server sends no reply (the query finalises)
            return
        if not self._authorized(query):
            self.pipeline.metrics.queries.labels("zenoh", "unauthorized").inc()
            msg = "missing or wrong token: send it as the query's attachment or its token= parameter"
            query.reply_err(json.dumps({"error": {"code": "unauthorized", "message": msg}}).encode())
            query.drop()
            return
        payload = query.payload.to_bytes() if query.payload is not None else b""
        self._queries.submit(self._answer, query, payload)

    def _answer(self, query, payload: bytes) -> None:
        key = str(query.key_expr)
        try:
            frames = decode_window(payload, max_frames=max(64, self.context))
            if len(frames) != self.context:
                raise InputError(f"window has {len(frames)} frames; the model needs {self.context}", "wrong_count")
            engine = self.pipeline.engine
            images = np.stack([to_rgb(f, engine.shape, self.pipeline.settings.resize) for f in frames])
            resp = self.pipeline.predict_images(images)
            last = frames[-1].meta
            resp["frame_id"], resp["capture_time_ns"] = last.frame_id, last.capture_time_ns
            query.reply(key, json.dumps(resp).encode())
            self.pipeline.metrics.queries.labels("zenoh", "ok").inc()
        except InputError as exc:
            self.pipeline.metrics.queries.labels("zenoh", "error").inc()
            query.reply_err(json.dumps({"error": {"code": exc.code, "message": str(exc)}}).encode())
        except Exception as exc:
            self.pipeline.metrics.queries.labels("zenoh", "error").inc()
            log.exception("query failed")
            query.reply_err(json.dumps({"error": {"code": "internal", "message": str(exc)}}).encode())
        finally:
            query.drop()


def _server_name(key_expr) -> str:
    """``deepracing/v1/alive/server/<name>`` → ``<name>``."""
    return str(key_expr).rsplit("/", 1)[-1]


def _query_car(key_expr) -> str:
    """The car chunk of a predict query's key (a wildcard chunk too: it hashes like any car id, so one server answers)."""
    parts = str(key_expr).split("/")
    return parts[2] if len(parts) > 2 else str(key_expr)
