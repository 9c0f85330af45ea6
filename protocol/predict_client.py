"""Query a running inference server for predictions over HTTP or Zenoh, without torch.

Your own code (a dashboard, an evaluation script, another team's tool) asks the server what it
would drive for a window of C driver's-view images and gets back the Bézier control points in the
car's frame (x forward, y left, metres) and the curve sampled over the model's horizon::

    from protocol.predict_client import HttpPredictClient, ZenohPredictClient, load_images

    with HttpPredictClient("https://gpu0.lan:8080", token="s3cret", ca="pki/ca.pem") as client:
        result = client.predict(load_images(["f0.png", "f1.png", "f2.png", "f3.png", "f4.png"]))
    result.control_points  # (order + 1, 2) array
    result.trajectory      # (S, 3) array of (t s, x m, y m)

    with ZenohPredictClient("tls/gpu0.lan:7447", car="A", token="s3cret", ca="pki/ca.pem") as client:
        result = client.predict(images)

Both send the window as the server's binary window payload (``application/x-deepracing-window``:
per frame a u32 little-endian length and one :mod:`protocol.frame_codec` frame, oldest first), so
HTTP and Zenoh see the same bytes. Images are (H, W, 3) uint8 RGB of the model's size (see
:meth:`HttpPredictClient.models`; :func:`fit_images` resizes others as the agent does). Every
failure a user can cause (bad URL, nothing listening, a refused token, a TLS problem, a window the
model cannot take) raises :class:`PredictError` with a one-line message. Imports: numpy and
pydantic; ``zenoh`` only for the Zenoh client and ``cv2`` only to read or resize images.
"""

from __future__ import annotations

import json
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol import bezier, keys
from protocol.errors import UsageError
from protocol.frame_codec import encode_frame
from protocol.messages import FrameMeta

WINDOW_MEDIA_TYPE = "application/x-deepracing-window"
_LEN = struct.Struct("<I")


class PredictError(UsageError):
    """A prediction the server could not give, or a server that could not be asked; ``code`` says which."""

    def __init__(self, message: str, code: str = "error", status: int | None = None):
        super().__init__(message)
        self.code, self.status = code, status


@dataclass(frozen=True)
class PredictionResult:
    """One answer of ``/v1/predict`` or the Zenoh queryable (``raw`` is the JSON as the server sent it)."""

    model_id: str
    model_version: str
    output: str
    horizon_s: float
    order: int | None
    control_points: np.ndarray | None  # (order + 1, 2), ego frame, metres
    trajectory: np.ndarray | None  # (S, 3): t s, x m, y m
    frame_id: int | None = None
    capture_time_ns: int | None = None
    speed_scale: float = 1.0  # the checkpoint's speed calibration (servers before it sent none: 1.0)
    steering: str = "pursuit"  # the steering law the checkpoint was trained through (servers before it: pursuit)
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> PredictionResult:
        cp, traj = body.get("control_points"), body.get("trajectory")
        return cls(
            model_id=body["model_id"],
            model_version=str(body.get("model_version", "0")),
            output=body["output"],
            horizon_s=float(body["horizon_s"]),
            order=body.get("order"),
            control_points=None if cp is None else np.asarray(cp, dtype=float).reshape(-1, 2),
            trajectory=None if traj is None else np.asarray(traj, dtype=float).reshape(-1, 3),
            frame_id=body.get("frame_id"),
            capture_time_ns=body.get("capture_time_ns"),
            speed_scale=float(body.get("speed_scale", 1.0)),
            steering=str(body.get("steering", "pursuit")),
            raw=body,
        )

    def sample(self, num: int) -> np.ndarray:
        """The curve at ``num`` times evenly spread over the horizon, as (t, x, y) rows (any ``num``, locally)."""
        if self.control_points is None:
            raise PredictError(f"model {self.model_id} predicts {self.output}, not a curve", "no_curve")
        t = bezier.uniform_t(num)
        return np.column_stack([t * self.horizon_s, bezier.evaluate(self.control_points, t)])


# ------------------------------------------------------------------ window payload


def encode_window(images: Sequence[np.ndarray], car: str = "0", first_frame_id: int = 0) -> bytes:
    """C RGB images (oldest first) → the binary window payload, raw rgb8 frames stamped with this host's clock."""
    parts: list[bytes] = []
    now = time.monotonic_ns()
    for i, img in enumerate(images):
        img = check_image(img, f"image {i}")
        meta = FrameMeta(
            car_id=car, frame_id=first_frame_id + i, capture_time_ns=now, width=img.shape[1], height=img.shape[0]
        )
        buf = encode_frame(meta, img)
        parts += [_LEN.pack(len(buf)), buf]
    if not parts:
        raise PredictError("no images: a window needs the model's C frames, oldest first", "wrong_count")
    return b"".join(parts)


def check_image(img: np.ndarray, what: str = "image") -> np.ndarray:
    arr = np.asarray(img)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise PredictError(f"{what} must be an (H, W, 3) uint8 RGB array, got {arr.shape} {arr.dtype}", "bad_image")
    return np.ascontiguousarray(arr)


# ------------------------------------------------------------------ images and videos (cv2)


def load_images(paths: Sequence[str | Path]) -> list[np.ndarray]:
    """Image files (PNG, JPEG, anything OpenCV reads) → RGB arrays; one-line errors for missing or unreadable ones."""
    import cv2

    out = []
    for p in paths:
        path = Path(p)
        if not path.is_file():
            raise PredictError(f"{path}: no such image file", "missing_file")
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise PredictError(f"{path}: not a readable image (PNG, JPEG, ...)", "bad_image")
        out.append(np.ascontiguousarray(img[..., ::-1]))
    return out


def read_video(path: str | Path, count: int, last: int | None = None) -> list[np.ndarray]:
    """``count`` consecutive RGB frames of a video ending at frame ``last`` (default: the first full window)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise PredictError(f"{path}: no such video file", "missing_file")
    end = count - 1 if last is None else last
    if end < count - 1:
        raise PredictError(f"frame {end} has fewer than {count} frames before it (a window is {count})", "wrong_count")
    cap = cv2.VideoCapture(str(path))
    frames: list[np.ndarray] = []
    try:
        if not cap.isOpened():
            raise PredictError(f"{path}: not a readable video", "bad_video")
        i = 0
        while i <= end:
            ok, img = cap.read()
            if not ok:
                break
            if i > end - count:
                frames.append(np.ascontiguousarray(img[..., ::-1]))
            i += 1
    finally:
        cap.release()
    if i == 0:
        raise PredictError(f"{path}: not a readable video (no frame decoded)", "bad_video")
    if len(frames) < count or i <= end:
        raise PredictError(
            f"{path}: {i} frame(s) read, the window needs {count} ending at frame {end}"
            + (" (the model's context)" if last is None else ""),
            "wrong_count",
        )
    return frames


def fit_images(images: Sequence[np.ndarray], width: int, height: int) -> list[np.ndarray]:
    """Resize to the model's size with area averaging (as the capture agent does); same-size images untouched."""
    out = []
    for i, img in enumerate(images):
        img = check_image(img, f"image {i}")
        if img.shape[:2] != (height, width):
            import cv2

            img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        out.append(img)
    return out


# ------------------------------------------------------------------ HTTP


def _error_message(body: bytes) -> tuple[str, str]:
    try:
        err = json.loads(body)["error"]
        return str(err["code"]), str(err["message"])
    except (ValueError, KeyError, TypeError):
        return "error", body[:200].decode("utf-8", "replace").strip() or "(empty body)"


class HttpPredictClient:
    """``POST /v1/predict`` and ``GET /v1/models`` with urllib; HTTPS verified against ``ca`` (or the system CAs)."""

    def __init__(self, url: str, token: str | None = None, ca: str | Path | None = None, timeout_s: float = 30.0):
        from urllib.parse import urlsplit

        parts = urlsplit(url)
        try:
            port = parts.port
        except ValueError:
            port = -1
        if parts.scheme not in ("http", "https") or not parts.hostname or port == -1:
            raise PredictError(f"URL {url!r} is not http(s)://HOST[:PORT] (e.g. http://127.0.0.1:8080)", "bad_url")
        self.base = url.rstrip("/")
        self.token, self.timeout_s = token, timeout_s
        self._ctx = None
        if parts.scheme == "https":
            import ssl

            try:
                self._ctx = ssl.create_default_context(cafile=str(ca) if ca is not None else None)
            except (OSError, ssl.SSLError) as exc:
                raise PredictError(f"CA file {ca}: {exc}", "bad_ca") from None
        elif ca is not None:
            raise PredictError(f"--ca is for HTTPS; {url} is plain HTTP", "bad_url")

    def __enter__(self) -> HttpPredictClient:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def close(self) -> None:  # urllib keeps no connection open; here for symmetry with the Zenoh client
        pass

    def _request(self, method: str, path: str, body: bytes | None = None, ctype: str | None = None) -> Any:
        try:
            return self._send(method, path, body, ctype)
        except PredictError as exc:
            if body is None or exc.code not in ("tls", "closed", "unreachable") or "not trusted" in str(exc):
                raise
            # a server that refuses a request (401, 413) before reading its body closes the connection
            # while the body is still being sent, so that answer is lost: ask again without a body
            self._send("GET", "/v1/models", None, None)  # raises the refusal itself (401) if that was it
            raise

    def _send(self, method: str, path: str, body: bytes | None, ctype: str | None) -> Any:
        import http.client
        import ssl
        import urllib.error
        import urllib.request

        headers = {"Accept": "application/json"}
        if self.token is not None:
            headers["Authorization"] = f"Bearer {self.token}"
        if ctype is not None:
            headers["Content-Type"] = ctype
        req = urllib.request.Request(self.base + path, data=body, method=method, headers=headers)
        where = f"{self.base}{path}"
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s, context=self._ctx) as resp:
                return json.loads(resp.read())
        except urllib.error.HTTPError as exc:
            code, message = _error_message(exc.read())
            if exc.code == 401:
                hint = "pass the server's --token" if self.token is None else "the token was refused"
                raise PredictError(f"{where}: 401 unauthorized ({hint})", "unauthorized", 401) from None
            raise PredictError(f"{where}: {exc.code} {code}: {message}", code, exc.code) from None
        except urllib.error.URLError as exc:
            reason = exc.reason
            if isinstance(reason, ssl.SSLCertVerificationError):
                msg = f"TLS certificate not trusted ({reason.verify_message}): pass the server's CA with --ca"
                raise PredictError(f"{where}: {msg}", "tls", None) from None
            if isinstance(reason, ssl.SSLError):
                raise PredictError(f"{where}: TLS failed ({reason.reason or reason}): is it HTTPS?", "tls") from None
            if isinstance(reason, ConnectionRefusedError):
                raise PredictError(f"{where}: connection refused (is the server running there?)", "refused") from None
            raise PredictError(f"{where}: cannot connect ({reason})", "unreachable") from None
        except (http.client.RemoteDisconnected, ConnectionResetError) as exc:
            hint = " (is it HTTPS? use https://)" if self._ctx is None else ""
            raise PredictError(f"{where}: the server closed the connection without an answer{hint}", "closed") from exc
        except (TimeoutError, http.client.HTTPException, ConnectionError, ValueError) as exc:
            raise PredictError(f"{where}: no usable answer ({type(exc).__name__}: {exc})", "unreachable") from None

    def models(self) -> list[dict[str, Any]]:
        """``/v1/models``: id, context length, image size, Bézier order, horizon of what the server hosts."""
        return self._request("GET", "/v1/models")

    def predict(self, images: Sequence[np.ndarray] | bytes, samples: int | None = None) -> PredictionResult:
        """A window (C RGB images oldest first, or a window payload) → the prediction; ``samples`` points on the curve."""
        body = images if isinstance(images, bytes | bytearray) else encode_window(images)
        query = "" if samples is None else f"?samples={int(samples)}"
        return PredictionResult.from_json(self._request("POST", "/v1/predict" + query, bytes(body), WINDOW_MEDIA_TYPE))


# ------------------------------------------------------------------ Zenoh


class ZenohPredictClient:
    """Queries ``deepracing/v1/<car>/predict`` as a Zenoh client of ``endpoint`` (the server or a router).

    The token travels as the query's attachment. ``tls/`` endpoints verify the listener against
    ``ca``; ``cert``/``key`` present this host's certificate (mutual TLS, where the router's access
    control matches its common name: an observer's may query predictions).
    """

    def __init__(
        self,
        endpoint: str,
        car: str = "0",
        token: str | None = None,
        ca: str | Path | None = None,
        cert: str | Path | None = None,
        key: str | Path | None = None,
        timeout_s: float = 10.0,
    ):
        from pydantic import ValidationError

        from protocol.settings import describe_validation_error
        from protocol.zenoh_config import ZenohSettings, ZenohTls, missing_tls_files, split_endpoint

        try:
            split_endpoint(endpoint)
            self.key = keys.predict_query(car)
        except ValueError as exc:
            raise PredictError(str(exc), "bad_endpoint") from None
        try:
            tls = None
            if ca is not None or cert is not None:
                tls = ZenohTls(ca=ca, cert=cert, key=key, mtls=cert is not None)
            self.settings = ZenohSettings(mode="client", connect=[endpoint], tls=tls, connect_timeout_ms=2000)
        except ValidationError as exc:
            raise PredictError(f"invalid Zenoh options: {describe_validation_error(exc)}", "bad_endpoint") from None
        if endpoint.startswith("tls/") and ca is None:
            raise PredictError(f"{endpoint}: a tls/ endpoint needs the CA that signed the server's certificate (--ca)")
        if missing := missing_tls_files(tls):
            raise PredictError(f"TLS file not found: {', '.join(missing)}", "bad_endpoint")
        self.endpoint, self.car, self.token, self.timeout_s = endpoint, car, token, timeout_s
        import zenoh

        try:
            self.session = zenoh.open(zenoh.Config.from_json5(self.settings.to_json5()))
        except Exception as exc:  # zenoh raises ZError for every open failure
            first = " ".join(str(exc).split(" at /", 1)[0].split())[:200]  # drop zenoh's Rust source location
            raise PredictError(f"cannot reach {endpoint} over Zenoh (is a server or router there?): {first}") from None

    def __enter__(self) -> ZenohPredictClient:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def close(self) -> None:
        self.session.close()

    def predict(self, images: Sequence[np.ndarray] | bytes) -> PredictionResult:
        """A window → the prediction (the curve is sampled as the server is configured; :meth:`PredictionResult.sample`
        gives any other count)."""
        payload = images if isinstance(images, bytes | bytearray) else encode_window(images, car=self.car)
        replies = self.session.get(
            self.key,
            payload=bytes(payload),
            attachment=self.token.encode() if self.token is not None else None,
            timeout=self.timeout_s,
        )
        for reply in replies:
            if reply.ok is not None:
                return PredictionResult.from_json(json.loads(reply.ok.payload.to_bytes()))
            code, message = _error_message(reply.err.payload.to_bytes())
            if code == "unauthorized":
                hint = "pass the server's --token" if self.token is None else "the token was refused"
                raise PredictError(f"{self.key}: unauthorized ({hint})", code)
            raise PredictError(f"{self.key}: {code}: {message}", code)
        raise PredictError(
            f"no server answered {self.key} through {self.endpoint} within {self.timeout_s:g} s "
            "(none running, or the router's access control does not let this host query)",
            "no_reply",
        )
