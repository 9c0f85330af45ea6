"""A real ``deepracing server`` (the shipped checkpoint) as a subprocess on loopback, and independent checks."""

from __future__ import annotations

import io
import re
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from tests.launcher.cli_helpers import CLI
from tests.net_helpers import start_logged

REPO = Path(__file__).resolve().parents[2]
CHECKPOINT = REPO / "inference_server" / "checkpoints" / "bezier_no3d.pt"
TOKEN = "pr3dict-t0ken"


@dataclass
class Server:
    proc: subprocess.Popen
    out: list[str]
    url: str
    zenoh: str | None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def start_server(extra: list[str], zenoh_listen: str | None, timeout_s: float = 180.0) -> Server:
    """``deepracing server`` with the shipped checkpoint; returns once it prints ``ready`` (its HTTP URL parsed)."""
    argv = [*CLI, "server", "--checkpoint", str(CHECKPOINT), "--http-port", "0"]
    argv += ["--listen", zenoh_listen] if zenoh_listen else []
    argv += ["--token", TOKEN, "--accel", "eager", "--threads", "1", "--warmup-iters", "1", "--status-interval", "0"]
    proc, out = start_logged([*argv, *extra])
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready = [ln for ln in out if "deepracing server: ready" in ln]
        if ready:
            url = re.search(r"HTTP (https?://[^ ,]+)", ready[0]).group(1)
            return Server(proc, out, url, zenoh_listen)
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    srv = Server(proc, out, "", zenoh_listen)
    srv.stop()
    raise AssertionError(f"server did not get ready: {''.join(out)}")


def window(seed: int, c: int = 5, h: int = 66, w: int = 200) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(c)]


def png_bytes(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img[..., ::-1])
    assert ok
    return buf.tobytes()


def npy_bytes(images: list[np.ndarray]) -> bytes:
    b = io.BytesIO()
    np.save(b, np.stack(images))
    return b.getvalue()


def server_api(url: str, images: list[np.ndarray], samples: int | None = None, ca: Path | None = None) -> dict:
    """The server's own answer for ``images``: multipart PNG files to /v1/predict through httpx (not our client)."""
    import ssl

    import httpx

    verify = ssl.create_default_context(cafile=str(ca)) if ca is not None else True
    files = [("images", (f"f{i}.png", png_bytes(img), "image/png")) for i, img in enumerate(images)]
    params = {"samples": samples} if samples else None
    r = httpx.post(
        f"{url}/v1/predict",
        files=files,
        params=params,
        headers={"Authorization": f"Bearer {TOKEN}"},
        timeout=60,
        verify=verify,
    )
    assert r.status_code == 200, r.text
    return r.json()


def de_casteljau(cp: np.ndarray, num: int) -> np.ndarray:
    """The curve at ``num`` uniform parameters, by repeated interpolation (not the Bernstein matrix)."""
    out = []
    for t in np.linspace(0.0, 1.0, num):
        pts = np.asarray(cp, dtype=float)
        while len(pts) > 1:
            pts = (1 - t) * pts[:-1] + t * pts[1:]
        out.append(pts[0])
    return np.array(out)
