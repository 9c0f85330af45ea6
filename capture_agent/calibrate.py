"""The crop that shows the model the view it was trained on (``deepracing calibrate``, the agent's aspect check).

Both cameras are pinholes with square pixels. The model's camera (field of view, pitch, eye height,
input size) comes from its checkpoint's metadata ``extra`` (``camera_*`` keys, written by training);
the source's from its frame size and a field of view the user gives. The crop keeps the model's
horizontal field of view and its aspect, and puts the source's horizon on the model's horizon row:

* crop width  = W_s · tan(hfov_m / 2) / tan(hfov_s / 2)   (= 2 f_s tan(hfov_m / 2))
* crop height = crop width · H_m / W_m                      (= H_s · tan(vfov_m / 2) / tan(vfov_s / 2))
* centre      = (W_s / 2, H_s / 2 + f_s · (tan pitch_s − tan pitch_m))

Eye height is not something a crop can change (it sets how the ground recedes); it is reported, not
corrected. Nothing here imports torch: checkpoints are read as the zip archives torch writes.
"""

from __future__ import annotations

import io
import math
import pickle
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capture_agent.resize import FrameProcessor, Roi
from protocol.errors import UsageError

ASPECT_TOLERANCE = 0.03  # a crop whose aspect is further off the model input's is refused by the agent
# The simulator's driver's-eye camera (simulator.world.CameraConfig; a test checks they agree): what a
# checkpoint trained on simulator frames saw when its metadata does not say.
SIM_CAMERA = {"camera_hfov_deg": 80.0, "camera_pitch_deg": -2.0, "camera_height_m": 1.0}
# The F1 games show their camera's field of view as a relative slider (default 0), not in degrees; this
# is our assumption for the default cockpit camera until measured (docs/game-host.md, "The crop").
DEFAULT_SOURCE_HFOV_DEG = 80.0
CROP_COLOUR = (255, 0, 255)  # magenta: drawn on the source frame (RGB)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with square pixels; pitch negative looks down (as the simulator's)."""

    hfov_deg: float
    pitch_deg: float
    width: int
    height: int
    eye_height_m: float | None = None

    @property
    def fx(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2 * math.atan((self.height / 2) / self.fx))

    @property
    def horizon_row(self) -> float:
        """Image row of the horizon (a level line at infinity), as the simulator renders it."""
        return self.height / 2 + self.fx * math.tan(math.radians(self.pitch_deg))


@dataclass(frozen=True)
class Crop:
    """The exact crop (floats) and the ROI the agent takes (rounded pixels)."""

    x: float
    y: float
    width: float
    height: float
    roi: Roi

    @property
    def roi_text(self) -> str:
        r = self.roi
        return f"{r.x},{r.y},{r.width},{r.height}"


def aspect_error(width: float, height: float, model_width: int, model_height: int) -> float:
    """Relative difference of a crop's aspect (w/h) from the model input's."""
    return (width / height) / (model_width / model_height) - 1.0


def check_aspect(roi: Roi, model_size: tuple[int, int], allow: bool = False) -> None:
    """ValueError (one line) if the ROI's aspect is off the model input's by more than ASPECT_TOLERANCE."""
    err = aspect_error(roi.width, roi.height, *model_size)
    if allow or abs(err) <= ASPECT_TOLERANCE:
        return
    w, h = model_size
    raise ValueError(
        f"ROI {roi.x},{roi.y},{roi.width},{roi.height} has aspect {roi.width / roi.height:.2f}, the model input "
        f"{w}x{h} {w / h:.2f} ({err:+.0%}): the model would see a squeezed view; take the ROI from "
        "`deepracing calibrate`, or pass --allow-aspect-mismatch"
    )


def model_camera(metadata: dict) -> tuple[Camera, list[str]]:
    """The training camera from a checkpoint's metadata, and notes on what was assumed."""
    extra = metadata.get("extra") or {}
    notes = []
    values = {}
    for key, default in SIM_CAMERA.items():
        if key in extra:
            values[key] = float(extra[key])
        else:
            values[key] = default
            notes.append(f"{key} not in the checkpoint: the simulator's {default:g} assumed")
    cam = Camera(
        values["camera_hfov_deg"],
        values["camera_pitch_deg"],
        int(metadata.get("image_width", 200)),
        int(metadata.get("image_height", 66)),
        values["camera_height_m"],
    )
    return cam, notes


def crop_for(model: Camera, source: Camera) -> Crop:
    """The source crop that shows the model's field of view at its aspect; UsageError if it does not fit."""
    fs = source.fx
    w = 2 * fs * math.tan(math.radians(model.hfov_deg) / 2)
    h = w * model.height / model.width
    cx = source.width / 2
    cy = source.height / 2 + fs * (math.tan(math.radians(source.pitch_deg)) - math.tan(math.radians(model.pitch_deg)))
    x, y = cx - w / 2, cy - h / 2
    wi, hi = max(1, round(w)), max(1, round(h))
    xi, yi = round(cx - wi / 2), round(cy - hi / 2)
    if wi > source.width:
        raise UsageError(
            f"the source shows {source.hfov_deg:g}° across, less than the model's {model.hfov_deg:g}°: widen the "
            "game's field of view (or give the source's true one with --source-hfov-deg)"
        )
    if yi < 0 or yi + hi > source.height:
        raise UsageError(
            f"the crop ({wi}x{hi} centred on row {cy:.0f}) does not fit in the {source.width}x{source.height} "
            "source vertically: the source camera's pitch or field of view differs too much from the model's"
        )
    return Crop(x, y, w, h, Roi(xi, yi, wi, hi))


# ------------------------------------------------------------------------------------ checkpoint metadata
class _MetadataOnly(pickle.Unpickler):
    """Unpickles a torch.save payload without torch: tensors become None, no class is ever loaded."""

    def find_class(self, module: str, name: str):
        if (module, name) == ("collections", "OrderedDict"):
            return _Dict  # a state dict: its ``_metadata`` attribute is set on it
        return _stub

    def persistent_load(self, pid):  # tensor storages
        return None


class _Dict(dict):
    pass


def _stub(*args, **kwargs) -> None:
    return None


def read_checkpoint_metadata(path: str | Path) -> dict:
    """A DeepRacing checkpoint's metadata (ModelMetadata as a dict), read without torch."""
    import json

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"no checkpoint at {path}")
    try:
        with zipfile.ZipFile(path) as z:
            name = next((n for n in z.namelist() if n.endswith("/data.pkl") or n == "data.pkl"), None)
            if name is None:
                raise UsageError(f"{path} is not a DeepRacing checkpoint: no data.pkl in the archive")
            payload = _MetadataOnly(io.BytesIO(z.read(name))).load()
        return json.loads(payload["metadata"])
    except UsageError:
        raise
    except Exception as exc:  # not a zip, not a pickle, no metadata, bad JSON
        raise UsageError(f"{path} is not a DeepRacing checkpoint ({type(exc).__name__}: {exc})"[:300]) from None


# ------------------------------------------------------------------------------------ one full frame
class _KeepFull(FrameProcessor):
    """A processor that keeps the source's full frame (RGB) instead of cropping it."""

    def __init__(self, dst_size: tuple[int, int]):
        super().__init__(dst_size)
        self.full: np.ndarray | None = None

    def __call__(self, image: np.ndarray, out: np.ndarray | None = None, bgr: bool = False) -> np.ndarray:
        img = np.asarray(image)
        if bgr or img.shape[2] == 4:
            import cv2

            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
        self.full = np.ascontiguousarray(img[..., :3]).copy()
        small = np.zeros((self.dst_size[1], self.dst_size[0], 3), np.uint8)
        if out is not None:
            np.copyto(out, small)
            return out
        return small


def grab_full_frame(spec: str, screen_backend: str = "auto", timeout_s: float = 10.0) -> np.ndarray:
    """One uncropped RGB frame from a frame-source spec (the agent's sources), within ``timeout_s``."""
    from capture_agent.sources import open_source

    keep = _KeepFull((200, 66))
    src = open_source(spec, keep, rate_hz=None, screen_backend=screen_backend)
    try:
        end = time.monotonic() + timeout_s
        while keep.full is None and time.monotonic() < end and not src.eof:
            src.read(timeout_s=min(1.0, max(0.01, end - time.monotonic())))
    finally:
        src.close()
    if keep.full is None:
        raise UsageError(f"no frame from {spec} within {timeout_s:g} s")
    return keep.full


# ------------------------------------------------------------------------------------ the picture
def _label(img: np.ndarray, text: str, x: int, y: int) -> None:
    import cv2

    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)


def draw_crop(image: np.ndarray, roi: Roi, thickness: int) -> None:
    """The ROI's border, ``thickness`` pixels inside it, in CROP_COLOUR (exact pixels, for checking)."""
    x0, y0, x1, y1 = roi.x, roi.y, roi.x + roi.width, roi.y + roi.height
    t = max(1, min(thickness, roi.width // 2, roi.height // 2))
    for sl in (
        np.s_[y0 : y0 + t, x0:x1],
        np.s_[y1 - t : y1, x0:x1],
        np.s_[y0:y1, x0 : x0 + t],
        np.s_[y0:y1, x1 - t : x1],
    ):
        image[sl] = CROP_COLOUR


def compose(
    source: np.ndarray, roi: Roi, model_input: np.ndarray, training_view: np.ndarray | None, lines: list[str]
) -> tuple[np.ndarray, dict]:
    """The source at full size with the crop drawn, beside the model input and the training view (×3).

    Returns the RGB picture and where each part lies in it (for readers and tests).
    """
    import cv2

    h_s, w_s = source.shape[:2]
    mh, mw = model_input.shape[:2]
    k = 3
    pw, ph = mw * k, mh * k
    gap, title = 16, 22
    panel_w = max(pw, 420) + 2 * gap
    panel_h = 2 * (ph + title + gap) + gap + 18 * len(lines) + 10
    canvas = np.full((max(h_s, panel_h), w_s + panel_w, 3), 24, np.uint8)
    canvas[:h_s, :w_s] = source
    thickness = max(2, round(w_s / 640))
    draw_crop(canvas, roi, thickness)
    px = w_s + gap
    y = gap + title
    _label(canvas, f"model input {mw}x{mh} (x{k}): the crop, as the agent sends it", px, y - 6)
    canvas[y : y + ph, px : px + pw] = cv2.resize(model_input, (pw, ph), interpolation=cv2.INTER_NEAREST)
    layout = {"source": [0, 0, w_s, h_s], "model_input": [px, y, pw, ph], "crop_thickness": thickness}
    y += ph + gap + title
    if training_view is not None:
        _label(canvas, "training view (what the model learned from)", px, y - 6)
        tv = cv2.resize(training_view, (pw, ph), interpolation=cv2.INTER_NEAREST)
        canvas[y : y + ph, px : px + pw] = tv
        layout["training_view"] = [px, y, pw, ph]
    else:
        _label(canvas, "no training view (pass --reference PNG)", px, y - 6)
    y += ph + gap
    for line in lines:
        y += 18
        _label(canvas, line[:70], px, y)
    return canvas, layout


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise UsageError(f"cannot write {path}")
