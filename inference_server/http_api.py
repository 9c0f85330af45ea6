"""HTTP API (FastAPI, served by uvicorn on its own thread in the server process).

``POST /v1/predict`` takes one window of C images as multipart PNG/JPEG files, as a binary window of
frame_codec frames (``application/x-deepracing-window``) or as a ``.npy`` array (``application/x-npy``,
(C, H, W, 3) uint8 or float in [0, 255]); every error is JSON ``{"error": {"code", "message"}}``.
``/docs`` (Swagger UI) and ``/redoc`` are served from the files that the ``fastapi-offline`` package
ships, not from a CDN, so they work on a host with no internet access.
"""

from __future__ import annotations

import hmac
import io
import logging
import threading
import time
from typing import Any, Literal

import numpy as np
from fastapi import Depends, FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from inference_server.window import MEDIA_TYPE, InputError, array_window, decode_image_bytes, decode_window, fit_shape
from protocol.messages import Steering

log = logging.getLogger("deepracing.server")


class ErrorBody(BaseModel):
    code: str
    message: str


class ErrorResponse(BaseModel):
    error: ErrorBody


class Controls(BaseModel):
    steer: float
    throttle: float


class PredictResponse(BaseModel):
    model_id: str
    model_version: str
    speed_scale: float = Field(default=1.0, description="the checkpoint's speed calibration for the controller")
    steering: Steering = Field(
        default="pursuit", description="the controller's steering law the checkpoint was trained through"
    )
    output: Literal["controls", "waypoints", "bezier"]
    horizon_s: float
    order: int | None = Field(description="Bézier degree; None for an end-to-end (controls) model")
    control_points: list[tuple[float, float]] | None = Field(description="ego frame (x forward, y left), metres")
    trajectory: list[tuple[float, float, float]] | None = Field(description="(t s, x m, y m) samples of the curve")
    waypoints: list[tuple[float, float]] | None = None
    controls: Controls | None = None
    frame_id: int | None = None
    capture_time_ns: int | None = None
    timing: dict[str, float]


class ModelInfo(BaseModel):
    model_id: str
    version: str
    architecture: str
    use_3d: bool
    output: str
    context_length: int
    image_width: int
    image_height: int
    bezier_order: int | None
    horizon_s: float
    speed_scale: float
    steering: Steering
    device: str
    accel: str
    checkpoint: str | None


class Health(BaseModel):
    status: str
    ready: bool
    uptime_s: float


class HTTPError(Exception):
    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.headers = status, code, message, headers


def _error(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers)


class BodyLimit:
    """ASGI middleware: a body over ``limit`` bytes is refused with 413 (declared or streamed)."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        msg = f"request body exceeds the {self.limit}-byte limit (start the server with a larger --max-body-bytes)"
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            return await _error(413, "body_too_large", msg)(scope, receive, send)
        if declared is not None:
            return await self.app(scope, receive, send)  # the server enforces the declared length
        # streamed (chunked) body: read it here, up to the limit, then replay it to the app
        chunks, seen = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return
            chunks.append(message.get("body", b""))
            seen += len(chunks[-1])
            if seen > self.limit:
                return await _error(413, "body_too_large", msg)(scope, receive, send)
            if not message.get("more_body", False):
                break
        body, replayed = b"".join(chunks), False

        async def replay():
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        await self.app(scope, replay, send)


def build_app(service: Any) -> FastAPI:
    """``service`` is the running InferenceService (pipeline, engine, metrics, settings, ready flag)."""
    settings = service.settings
    app = _offline_docs_app(
        title="DeepRacing inference server",
        version="1",
        description="AdmiralNet predictions over HTTP: a window of C driver's-view images → Bézier control points "
        "in the car's frame and a sampled trajectory. Zenoh clients use the same model through "
        "deepracing/v1/<car>/predict.",
        responses={401: {"model": ErrorResponse}, 413: {"model": ErrorResponse}},
    )
    started = time.monotonic()

    @app.exception_handler(HTTPError)
    async def _http_error(_req: Request, exc: HTTPError):
        return _error(exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(_req: Request, exc: RequestValidationError):
        first = exc.errors()[0] if exc.errors() else {}
        where = ".".join(str(p) for p in first.get("loc", ()))
        return _error(422, "invalid_request", f"{where}: {first.get('msg', 'invalid request')}")

    @app.exception_handler(StarletteHTTPException)
    async def _starlette(_req: Request, exc: StarletteHTTPException):
        return _error(exc.status_code, "http_error", str(exc.detail))

    expected = f"Bearer {settings.token}".encode() if settings.token is not None else None

    def auth(request: Request) -> None:
        if expected is None:
            return
        header = request.headers.get("authorization", "").encode("utf-8", "surrogateescape")
        if not hmac.compare_digest(header, expected):  # constant time: no timing oracle on the token
            raise HTTPError(
                401,
                "unauthorized",
                "missing or wrong bearer token (Authorization: Bearer <token>)",
                {"WWW-Authenticate": "Bearer"},
            )

    @app.get("/healthz", response_model=Health, tags=["ops"])
    def healthz() -> Health:
        return Health(status="ok", ready=service.ready, uptime_s=time.monotonic() - started)

    @app.get("/readyz", response_model=Health, tags=["ops"], responses={503: {"model": Health}})
    def readyz():
        # 503 while the model loads and warms up (the CLI listens before loading), 200 once ready
        phase = "ready" if service.ready else getattr(service, "phase", "warming up")
        body = Health(status=phase, ready=service.ready, uptime_s=time.monotonic() - started)
        return JSONResponse(body.model_dump(), status_code=200 if service.ready else 503)

    @app.get("/metrics", tags=["ops"], dependencies=[Depends(auth)])
    def metrics() -> Response:
        from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

        return Response(generate_latest(service.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.get(
        "/v1/models",
        response_model=list[ModelInfo],
        tags=["predict"],
        dependencies=[Depends(auth)],
        responses={503: {"model": ErrorResponse}},
    )
    def models() -> list[ModelInfo]:
        if service.engine is None:
            raise HTTPError(503, "not_ready", "the server is still loading its model; retry when /readyz says ready")
        m, e = service.engine.metadata, service.engine
        return [
            ModelInfo(
                model_id=m.model_id or m.architecture,
                version=m.version,
                architecture=m.architecture,
                use_3d=m.use_3d,
                output=m.output,
                context_length=m.context_length,
                image_width=m.image_width,
                image_height=m.image_height,
                bezier_order=service.pipeline.order,
                horizon_s=m.horizon_s,
                speed_scale=m.speed_scale,
                steering=m.steering or "pursuit",
                device=str(e.device),
                accel=e.accel,
                checkpoint=str(service.checkpoint) if service.checkpoint else None,
            )
        ]

    @app.post(
        "/v1/predict",
        response_model=PredictResponse,
        tags=["predict"],
        dependencies=[Depends(auth)],
        responses={415: {"model": ErrorResponse}, 422: {"model": ErrorResponse}, 503: {"model": ErrorResponse}},
        openapi_extra={
            "requestBody": {
                "required": True,
                "description": "C images, oldest first: multipart files (field 'images', PNG/JPEG), a binary window "
                "(u32 length + frame_codec frame, repeated) or a .npy (C, H, W, 3) array.",
                "content": {
                    "multipart/form-data": {
                        "schema": {
                            "type": "object",
                            "properties": {
                                "images": {"type": "array", "items": {"type": "string", "format": "binary"}}
                            },
                        }
                    },
                    MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
                    "application/x-npy": {"schema": {"type": "string", "format": "binary"}},
                },
            }
        },
    )
    async def predict(request: Request, samples: int | None = None) -> PredictResponse:
        if not service.ready:
            raise HTTPError(503, "not_ready", "the server is still warming up; retry when /readyz says ready")
        if samples is not None and not 2 <= samples <= 1000:
            raise HTTPError(422, "invalid_request", "samples must be between 2 and 1000")
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        engine = service.engine
        c, shape = engine.context, engine.shape
        frame_id = capture_ns = None
        try:
            if ctype == "multipart/form-data":
                form = await request.form(max_files=max(64, c), max_fields=max(64, c))
                files = [v for _, v in form.multi_items() if hasattr(v, "read")]
                if len(files) != c:
                    raise InputError(f"got {len(files)} images; the model needs a window of {c}", "wrong_count")
                imgs = []
                for i, f in enumerate(files):
                    img = decode_image_bytes(await f.read())
                    imgs.append(fit_shape(img, shape, settings.resize, f"image {i} ({f.filename})"))
                images = np.stack(imgs)
            elif ctype == MEDIA_TYPE:
                from inference_server.window import to_rgb

                frames = decode_window(await request.body(), max_frames=max(64, c))
                if len(frames) != c:
                    raise InputError(f"window has {len(frames)} frames; the model needs {c}", "wrong_count")
                images = np.stack([to_rgb(f, shape, settings.resize) for f in frames])
                frame_id, capture_ns = frames[-1].meta.frame_id, frames[-1].meta.capture_time_ns
            elif ctype == "application/x-npy":
                try:
                    arr = np.load(io.BytesIO(await request.body()), allow_pickle=False)
                except (ValueError, OSError, EOFError) as exc:
                    raise InputError(f"body is not a .npy array: {exc}", "bad_npy") from exc
                images = array_window(arr, c, shape)
            else:
                raise HTTPError(
                    415,
                    "unsupported_media_type",
                    f"content type {ctype or '(none)'!r}; send multipart/form-data, {MEDIA_TYPE} or application/x-npy",
                )
            resp = await run_in_threadpool(service.pipeline.predict_images, images, samples)
        except InputError as exc:
            service.metrics.queries.labels("http", "error").inc()
            status = 500 if exc.code == "non_finite_output" else 422
            raise HTTPError(status, exc.code, str(exc)) from exc
        service.metrics.queries.labels("http", "ok").inc()
        resp["frame_id"], resp["capture_time_ns"] = frame_id, capture_ns
        return PredictResponse(**resp)

    return app


DOCS_STATIC = "/docs-static"


def _offline_docs_app(**kwargs: Any) -> FastAPI:
    """FastAPI whose ``/docs`` and ``/redoc`` load their scripts from this server (FastAPI's own use a CDN).

    Swagger UI 5 (in ``fastapi-offline``) reads the OpenAPI 3.1 that FastAPI writes; Swagger UI 4
    (``swagger-ui-bundle``) refuses it. Without the package, ``/docs`` is a plain page that says so.
    """
    try:
        from fastapi_offline import FastAPIOffline
    except ImportError:
        from fastapi.responses import HTMLResponse

        app = FastAPI(docs_url=None, redoc_url=None, **kwargs)

        @app.get("/docs", include_in_schema=False)
        def docs() -> HTMLResponse:
            return HTMLResponse(
                "<!doctype html><title>DeepRacing API</title><p>Swagger UI needs the <code>fastapi-offline</code> "
                'package (pip install "deepracing[server]"); the OpenAPI document is at '
                '<a href="/openapi.json">/openapi.json</a>.</p>'
            )

        return app
    return FastAPIOffline(static_url=DOCS_STATIC, **kwargs)


class HttpServer:
    """uvicorn on a daemon thread; ``port`` is the bound port (useful with port 0). HTTPS with a cert and key."""

    def __init__(self, asgi_app, host: str, port: int, tls_cert=None, tls_key=None):
        import uvicorn

        tls = {"ssl_certfile": str(tls_cert), "ssl_keyfile": str(tls_key)} if tls_cert is not None else {}
        cfg = uvicorn.Config(
            asgi_app, host=host, port=port, log_level="warning", access_log=False, lifespan="off", **tls
        )
        self.scheme = "https" if tls else "http"
        self.server = uvicorn.Server(cfg)
        self.host = host
        self.port = port
        self._thread = threading.Thread(target=self.server.run, name="deepracing-http", daemon=True)

    def start(self, timeout_s: float = 10.0) -> None:
        if self.scheme == "https":  # a bad certificate or key file is one line now, not a dead thread
            import ssl

            from protocol.errors import UsageError

            try:
                ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(
                    self.server.config.ssl_certfile, self.server.config.ssl_keyfile
                )
            except (OSError, ssl.SSLError) as exc:
                raise UsageError(f"cannot serve HTTPS with --tls-cert/--tls-key: {exc}") from None
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self.server.started:
            if not self._thread.is_alive():
                from protocol.errors import UsageError

                raise UsageError(
                    f"the HTTP API could not listen on {self.host}:{self.port} (in use?): pass another "
                    "--http-port, 0 for any free port, or --no-http"
                )
            if time.monotonic() > deadline:
                raise TimeoutError("HTTP server did not start in time")
            time.sleep(0.02)
        self.port = self.server.servers[0].sockets[0].getsockname()[1]

    def stop(self) -> None:
        self.server.should_exit = True
        self._thread.join(timeout=5)
