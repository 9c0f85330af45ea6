"""The driver's view: a pinhole camera at the driver's eye over a flat ground plane, drawn with OpenCV.

Everything is polygons projected from the ground plane: sky (gradient) and a treeline silhouette
that turns with the car's yaw, grass, run-off (gravel or tarmac by section), asphalt, white limit
lines, red/white kerbs at corners, a start line; then vertical things drawn far to near (painter's
order): barriers with alternating advertising panels, marker posts and grandstands, so motion
shows between frames. On a flat plane the image row of a ground point depends only on its forward
distance, so nearer ground never covers a farther object and ground layers need no sorting.
Strips are clipped against the near plane per polyline (the vertex behind it slides along the
track to the plane). Coordinates go to OpenCV with 4 fractional bits so motion is sub-pixel smooth
even at the model's 200×66.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from simulator.state import SimState
from simulator.track import Track


class CameraConfig(BaseModel):
    """The driver's-eye camera (a pinhole looking along the car's heading)."""

    model_config = ConfigDict(extra="forbid")

    fov_deg: float = Field(80.0, gt=10, lt=170, description="horizontal field of view")
    height_m: float = Field(1.0, gt=0.1, description="eye height above the ground")
    pitch_deg: float = Field(-2.0, description="camera pitch, negative looks down")
    forward_m: float = Field(-0.4, description="eye position ahead of the centre of gravity")
    width: int = Field(1280, gt=0)
    height: int = Field(720, gt=0)
    view_distance_m: float = Field(400.0, gt=10)
    supersample: int = Field(
        1,
        ge=1,
        le=4,
        description="render k× larger and area-downscale, as a capture agent shrinks the game's frame: a far "
        "line thinner than a pixel blends into it (at 1 the polygon fill draws it a whole pixel wide, bolder than "
        "a real capture shows it)",
    )


class LookConfig(BaseModel):
    """Colour/lighting variation for data diversity; jitter is drawn from the simulator's seed."""

    model_config = ConfigDict(extra="forbid")

    brightness: float = Field(1.0, gt=0, description="overall brightness multiplier (exposure)")
    colour_jitter: float = Field(0.0, ge=0, le=0.5, description="± relative random tint per palette colour")
    sky_rgb: tuple[int, int, int] = (110, 160, 225)
    show_cockpit: bool = True
    # Varied looks (simulator.looks.varied_look draws them from a seed). The defaults draw the plain
    # look byte for byte as before: the shipped model and the tests were made with it.
    palette: dict[str, tuple[int, int, int]] = Field(
        default_factory=dict, description="colours by name overriding the plain palette (render.PALETTE)"
    )
    sky_horizon_rgb: tuple[int, int, int] | None = Field(None, description="sky colour at the horizon (None: derived)")
    kerb_stripe_m: float = Field(4.0, gt=0.2, description="length of one kerb stripe")
    kerb_width_m: float = Field(1.3, gt=0, le=3, description="kerb width beside the limit line")
    ad_panel_m: float = Field(12.0, gt=0.5, description="length of one advertising panel on the barriers")
    asphalt_patches: float = Field(0.0, ge=0, le=1, description="share of the lap resurfaced in another shade")
    grass_stripe_m: float = Field(0.0, ge=0, description="mowing stripes this long along the track (0 = none)")
    ground_grain: float = Field(0.0, ge=0, le=0.4, description="± relative brightness noise fixed to the ground")
    grain_m: float = Field(1.0, gt=0.05, description="cell size of the ground grain")
    sun_azimuth_deg: float = Field(0.0, description="sun direction in the world's ground plane (0 = +x)")
    sun_strength: float = Field(0.0, ge=0, le=1, description="lit/shaded contrast of walls and across the image")
    haze: float = Field(0.0, ge=0, le=0.9, description="share of haze colour at the horizon (fog with distance)")
    haze_rgb: tuple[int, int, int] = (200, 205, 215)
    cars: int = Field(0, ge=0, le=8, description="other cars (ghosts: seen, not hit) a few tens of metres ahead")

    @property
    def effects(self) -> bool:
        """Whether any per-frame effect beyond the plain look's polygons is on."""
        return bool(self.ground_grain or self.sun_strength or self.haze or self.cars)


_SHIFT = 4
_SCALE = 1 << _SHIFT
_NEAR = 0.3

PALETTE = {
    "grass": (62, 128, 52),
    "gravel": (196, 178, 140),
    "runoff": (92, 92, 96),
    "asphalt": (70, 70, 74),
    "line": (235, 235, 235),
    "kerb_red": (200, 30, 30),
    "kerb_white": (240, 240, 240),
    "barrier": (170, 170, 175),
    "ad_a": (20, 70, 170),
    "ad_b": (230, 230, 230),
    "ad_c": (210, 40, 40),
    "post": (245, 245, 245),
    "post_top": (230, 120, 20),
    "stand": (120, 122, 135),
    "stand_roof": (60, 60, 70),
    "trees": (38, 84, 40),
    "cockpit": (22, 22, 26),
    "start": (250, 250, 250),
}
# Colours only varied looks use (drawn with their own random stream so the plain ones stay as they were).
EXTRA_PALETTE = {
    "asphalt_patch": (58, 58, 62),
    "grass_stripe": (72, 142, 60),
    "car_tyre": (18, 18, 20),
    "car_0": (200, 20, 30),
    "car_1": (20, 60, 190),
    "car_2": (240, 240, 240),
    "car_3": (240, 140, 20),
    "car_4": (30, 150, 90),
    "car_5": (250, 210, 30),
}
_CAR_COLOURS = 6
_GRAIN_TEXELS = 256.0  # the grain texture's period
_CAR_L = np.array([-2.6, -2.6, 2.6, 2.6])  # corner offsets along the car (m)
_CAR_W = np.array([0.95, -0.95, -0.95, 0.95])  # and to its left
_CAR_FACE_AXIS = np.array([0, 1, 0, 1])  # faces rear, right, front, left: normal along the car (0) or across (1)
_CAR_FACE_SIGN = np.array([-1.0, -1.0, 1.0, 1.0])
_CAR_NEXT = np.array([1, 2, 3, 0])  # the other end of each face's bottom edge
_CAR_Y = np.array([0.0, 0.25, 0.95, 0.5])[:, None, None]  # ground, top of the tyres, roof, middle
_CAR_QY = np.array([[0, 0, 1, 1], [1, 1, 2, 2]])  # (band, corner) → height index
_CAR_QE = np.array([[0, 1, 1, 0], [0, 1, 1, 0]])  # (band, corner) → edge end a (0) or b (1)


class Renderer:
    """Renders ``SimState`` snapshots of one track at one resolution (reuse it: it caches geometry)."""

    def __init__(self, track: Track, camera: CameraConfig | None = None, look: LookConfig | None = None, seed: int = 0):
        self.track = track
        self.cam = camera or CameraConfig()
        self.look = look or LookConfig()
        rng = np.random.default_rng([seed, 7])
        self.colours: dict[str, tuple[int, int, int]] = {}
        for name, rgb in PALETTE.items():
            rgb = self.look.palette.get(name, rgb)
            jitter = 1.0 + rng.uniform(-1, 1, 3) * self.look.colour_jitter
            c = np.clip(np.asarray(rgb) * jitter * self.look.brightness, 0, 255)
            self.colours[name] = tuple(int(v) for v in c)
        sky = np.clip(np.asarray(self.look.sky_rgb) * self.look.brightness, 0, 255)
        self.sky = sky
        rng2 = np.random.default_rng([seed, 8])  # the varied look's own stream
        for name, rgb in EXTRA_PALETTE.items():
            rgb = self.look.palette.get(name, rgb)
            jitter = 1.0 + rng2.uniform(-1, 1, 3) * self.look.colour_jitter
            c = np.clip(np.asarray(rgb) * jitter * self.look.brightness, 0, 255)
            self.colours[name] = tuple(int(v) for v in c)
        self._rng2 = rng2
        self.w, self.h = self.cam.width, self.cam.height
        self.fx = (self.w / 2) / math.tan(math.radians(self.cam.fov_deg) / 2)
        self.cx, self.cy = self.w / 2, self.h / 2
        self._build_geometry()
        self._sky_img = self._sky_gradient()
        self._tree_phase = rng.uniform(0, 2 * np.pi, 6)
        if self.look.effects:
            self._build_effects()

    # ------------------------------------------------------------------ geometry

    def _build_geometry(self) -> None:
        tr = self.track
        c = tr.centre
        n = len(c)
        s = c.s
        wl, wr, nrm = tr.w_left, tr.w_right, c.normal
        k = np.abs(c.curvature)
        win = max(1, round(20.0 / c.ds))
        kmax = np.max([np.roll(k, j) for j in range(-win, win + 1, max(1, win // 4))], axis=0)
        self.kerb = kmax > 1.0 / 260.0
        kerb_w = np.where(self.kerb, self.look.kerb_width_m, 0.0)

        def off(lat: np.ndarray) -> np.ndarray:
            return c.xy + nrm * lat[:, None]

        self.lines = {
            "edge_l": off(wl),
            "line_l": off(wl - 0.3),
            "edge_r": off(-wr),
            "line_r": off(-wr + 0.3),
            "kerb_l": off(wl + kerb_w),
            "kerb_r": off(-wr - kerb_w),
            "run_l": off(wl + 9.0),
            "run_r": off(-wr - 9.0),
            "barrier_l": off(wl + 11.0),
            "barrier_r": off(-wr - 11.0),
            "post_l": off(wl + 4.0),
            "post_r": off(-wr - 4.0),
            "stand_l": off(wl + 16.0),
            "stand_r": off(-wr - 16.0),
            "start_a": off(wl),
            "start_b": off(-wr),
        }
        if self.look.grass_stripe_m > 0:
            self.lines["field_l"] = off(wl + 30.0)
            self.lines["field_r"] = off(-wr - 30.0)
            self.grass_stripe = np.floor(s / self.look.grass_stripe_m) % 2 == 0
        if self.look.asphalt_patches > 0:
            self.patches = _patches(s, tr.length, self.look.asphalt_patches, self._rng2)
        self.gravel = (np.floor(s / 250.0) % 2 == 0) & self.kerb
        self.kerb_red = np.floor(s / self.look.kerb_stripe_m) % 2 == 0
        self.ad_kind = (np.floor(s / self.look.ad_panel_m) % 3).astype(int)
        self.post_at = np.zeros(n, dtype=bool)
        self.post_at[(np.arange(0, tr.length, 30.0) / c.ds).astype(int) % n] = True
        length = tr.length
        ds_from_start = np.minimum(s, length - s)
        self.stand_l = ds_from_start < 220.0
        self._k = {name: i for i, name in enumerate(self.lines)}
        self._stack = np.stack(list(self.lines.values()))
        cdist = self.cam.view_distance_m
        if self.w <= 400:  # the model-size fast path: far detail is sub-pixel, sample the track coarser
            self._offs = np.concatenate(
                [np.arange(-8.0, 40.0, 1.5), np.arange(40.0, 120.0, 4.0), np.arange(120.0, min(cdist, 320.0), 12.0)]
            )
        else:
            self._offs = np.concatenate(
                [np.arange(-8.0, 40.0, 1.0), np.arange(40.0, 120.0, 3.0), np.arange(120.0, cdist, 8.0)]
            )
        self._offs_idx = np.round(self._offs / c.ds).astype(int)
        self._near = self._offs < 80.0  # where the varied look's stripes and patches are drawn (farther: sub-pixel)
        self._palette_list = list(self.colours.values())
        self._palette_arr = np.asarray(self._palette_list, dtype=float)
        self._cidx = {name: i for i, name in enumerate(self.colours)}
        self._ad_colour_idx = np.array([self._cidx["ad_a"], self._cidx["ad_b"], self._cidx["ad_c"]])
        self.stand_r = ((s > 0.30 * length) & (s < 0.30 * length + 160)) | (
            (s > 0.62 * length) & (s < 0.62 * length + 120)
        )

    def _sky_gradient(self) -> np.ndarray:
        t = np.linspace(0.0, 1.0, self.h)[:, None]
        top = self.sky * 0.8
        bottom = np.minimum(255, self.sky * 1.1 + 30)
        if self.look.sky_horizon_rgb is not None:
            top = self.sky
            bottom = np.clip(np.asarray(self.look.sky_horizon_rgb) * self.look.brightness, 0, 255)
            t = np.clip(t * self.h / max(1.0, self._horizon()), 0, 1) ** 0.7  # the horizon colour at the horizon
        col = top[None, :] * (1 - t) + bottom[None, :] * t
        img = np.repeat(col[:, None, :], self.w, axis=1)
        return img.astype(np.uint8)

    def _shade(self, normal: np.ndarray) -> np.ndarray:
        """Light on faces with these world (x, z) normals: brighter facing the sun, darker away."""
        return 1.0 + 0.5 * self.look.sun_strength * (normal @ self._sun)

    def _horizon(self) -> float:
        return self.cy + self.fx * math.tan(math.radians(self.cam.pitch_deg))

    def _build_effects(self) -> None:
        """Per-renderer tables of the varied look's effects: sun, haze by image row, ground grain, cars."""
        look, h = self.look, self.h
        az = math.radians(look.sun_azimuth_deg)
        self._sun = np.array([math.cos(az), math.sin(az)])
        # Walls face the track: the left side's faces look along -normal, the right side's along +normal.
        nrm = self.track.centre.normal
        self._wall_shade = {"l": self._shade(-nrm), "r": self._shade(nrm)}
        # Forward ground distance of each image row (inf above the horizon): on a flat plane a row is a distance.
        a = (self.cy - np.arange(h)) / self.fx
        th = math.radians(self.cam.pitch_deg)
        den = math.sin(th) + a * math.cos(th)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(den < 0, -self.cam.height_m / den, np.inf)
        self._row_depth = np.minimum(depth, self.cam.view_distance_m)  # camera depth, for the grain
        fw = np.where(den < 0, depth * (math.cos(th) - a * math.sin(th)), np.inf)
        above = np.clip((self._horizon() - np.arange(h)) / (0.12 * h), 0, None)
        alpha = np.where(np.isfinite(fw), 1 - np.exp(-np.nan_to_num(fw, posinf=1e9) / 140.0), np.exp(-above))
        self._haze_alpha = (look.haze * alpha).astype(np.float32)
        haze_rgb = np.clip(np.asarray(look.haze_rgb, dtype=np.float32) * look.brightness, 0, 255)
        add = np.round(self._haze_alpha[:, None] * haze_rgb[None, :]).astype(np.uint8)
        self._haze_add = np.ascontiguousarray(np.broadcast_to(add[:, None, :], (h, self.w, 3)))
        step = max(1, self.w // 64)
        rows = np.linspace(0, h - 1, max(2, h // step)).round().astype(int)
        self._light_rows128 = 128.0 * (1.0 - self._haze_alpha[rows])
        self._light_az = np.arctan((np.arange(0, self.w, step) - self.cx) / self.fx)
        self._sun_az = az
        self._light_cache: dict[int, np.ndarray] = {}
        if look.ground_grain > 0 and h > 1:
            self._build_grain()
        r = self._rng2
        n = look.cars
        self._car_gap = r.uniform(15.0, 90.0, n)
        self._car_amp = r.uniform(2.0, 10.0, n)
        self._car_omega = r.uniform(0.05, 0.3, n)
        self._car_phase = r.uniform(0, 2 * np.pi, n)
        self._car_lat = r.uniform(-1, 1, n)
        self._car_colour = np.array([self._cidx[f"car_{k}"] for k in r.integers(0, _CAR_COLOURS, n)], dtype=int)

    # ------------------------------------------------------------------ projection

    def _camera(self, state: SimState) -> None:
        yaw = state.yaw
        self.f = np.array([math.cos(yaw), math.sin(yaw)])
        self.r = np.array([-math.sin(yaw), math.cos(yaw)])  # the driver's right
        self.eye = state.xz + self.f * self.cam.forward_m
        th = math.radians(self.cam.pitch_deg)
        self.cos_t, self.sin_t = math.cos(th), math.sin(th)

    def project_ground(self, state: SimState, ego_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (u, v) of ground points in the car's ego frame (x forward, y left, origin the car: the
        frame of the labels and the predictions), and which of them lie beyond the near plane. Lets a
        path be drawn on the view it was predicted from."""
        self._camera(state)
        p = np.asarray(ego_points, dtype=float).reshape(-1, 2)
        fw = p[:, 0] - self.cam.forward_m  # the eye sits forward_m ahead of the car's reference point
        uv, _ = self._uv(fw, -p[:, 1], 0.0)
        return uv / _SCALE, fw > _NEAR

    def _uv(self, fw: np.ndarray, rt: np.ndarray, y: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame ground coordinates (forward, right) at height ``y`` → (pixels × 2^shift, depth)."""
        up = np.asarray(y, dtype=float) - self.cam.height_m
        depth = fw * self.cos_t + up * self.sin_t
        vert = -fw * self.sin_t + up * self.cos_t
        dd = np.maximum(depth, 1e-3)
        uv = np.stack([self.cx + self.fx * rt / dd, self.cy - self.fx * vert / dd], axis=-1)
        return np.clip(uv * _SCALE, -4e6, 4e6), depth

    @staticmethod
    def _clip(fw: np.ndarray, rt: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per polyline (rows of (K, M) arrays): slide vertices behind the near plane along the
        polyline to the plane; mask the rest."""
        valid = fw > near
        fw, rt = fw.copy(), rt.copy()
        bad = ~valid
        nxt = np.zeros_like(valid)
        nxt[:, :-1] = bad[:, :-1] & valid[:, 1:]
        prv = np.zeros_like(valid)
        prv[:, 1:] = bad[:, 1:] & valid[:, :-1]
        for mask, step in ((nxt, 1), (prv, -1)):
            k, i = np.nonzero(mask)
            if len(i):
                j = i + step
                w = (near - fw[k, i]) / (fw[k, j] - fw[k, i])
                rt[k, i] = rt[k, i] + (rt[k, j] - rt[k, i]) * w
                fw[k, i] = near
        return fw, rt, valid | nxt | prv

    # ------------------------------------------------------------------ drawing

    def _strip(self, img: np.ndarray, a: str, b: str, colour, mask: np.ndarray | None = None) -> None:
        """Fill the ground strip between the window's polylines ``a`` and ``b`` (rows where ``mask``)."""
        ka, kb = self._k[a], self._k[b]
        ok = self._valid[ka] & self._valid[kb]
        if mask is not None:
            ok &= mask
        if not ok.any():
            return
        ua, ub = self._ground_uv[ka], self._ground_uv[kb]
        # Runs of consecutive valid rows, cut in chunks so a strip that curls back can't self-overlap
        # (OpenCV fills with the even-odd rule).
        edges = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
        starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
        polys = []
        for s0, e0 in zip(starts, ends, strict=True):
            for c0 in range(s0, e0 - 1, 16):
                c1 = min(e0, c0 + 17)
                if c1 - c0 >= 2:
                    polys.append(np.concatenate([ua[c0:c1], ub[c0:c1][::-1]]))
        for poly in polys:
            cv2.fillPoly(img, [poly], colour, lineType=cv2.LINE_8, shift=_SHIFT)

    def _walls(self, line: str, mask: np.ndarray, y0: float, y1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vertical quads standing on polyline segments (i, i+1) where both ends are in front."""
        fw, rt = self._fw[self._k[line]], self._rt[self._k[line]]
        ok = fw > _NEAR
        qi = np.nonzero(ok[:-1] & ok[1:] & mask[:-1])[0]
        if not len(qi):
            return np.zeros((0, 4, 2)), np.zeros(0), qi
        g0, d0 = self._uv(fw[qi], rt[qi], y0)
        g1, d1 = self._uv(fw[qi + 1], rt[qi + 1], y0)
        t0, _ = self._uv(fw[qi], rt[qi], y1)
        t1, _ = self._uv(fw[qi + 1], rt[qi + 1], y1)
        return np.stack([g0, g1, t1, t0], axis=1), 0.5 * (d0 + d1), qi

    def render(self, state: SimState, out: np.ndarray | None = None) -> np.ndarray:
        """The RGB uint8 image (height, width, 3) seen from the car in ``state``."""
        col = self.colours
        self._camera(state)
        img = out if out is not None else np.empty((self.h, self.w, 3), np.uint8)
        horizon = self.cy + self.fx * math.tan(math.radians(self.cam.pitch_deg))
        hz = int(max(0, min(self.h, math.floor(horizon))))
        np.copyto(img[: hz + 1], self._sky_img[: hz + 1])  # memcpy of the sky rows only
        if hz + 1 < self.h:  # cv2 fills far faster than numpy broadcasting a colour
            cv2.rectangle(img, (0, hz + 1), (self.w - 1, self.h - 1), col["grass"], thickness=-1)
        self._treeline(img, state.yaw, horizon)

        tr = self.track
        n = len(tr.centre)
        i0 = int(tr.centre.index(state.lap_distance))
        idx = (i0 + self._offs_idx) % n
        d = self._stack[:, idx] - self.eye  # (K, M, 2)
        self._fw = d @ self.f
        self._rt = d @ self.r
        # Every ground polyline clipped and projected once per frame (strips share edges).
        fwc, rtc, self._valid = self._clip(self._fw, self._rt, _NEAR)
        self._ground_uv = self._uv(fwc, rtc, 0.0)[0].astype(np.int32)

        # Ground layers (bottom to top).
        look = self.look
        if look.grass_stripe_m > 0:  # under everything else: wide offsets may reach other parts of the lap
            stripe = self.grass_stripe[idx] & self._near
            for side in ("l", "r"):
                self._strip(img, "run_" + side, "field_" + side, col["grass_stripe"], stripe)
        grav = self.gravel[idx]
        for side in ("l", "r"):
            self._strip(img, "kerb_" + side, "run_" + side, col["gravel"], grav)
            self._strip(img, "kerb_" + side, "run_" + side, col["runoff"], ~grav)
        self._strip(img, "edge_l", "edge_r", col["asphalt"])
        if look.asphalt_patches > 0:
            self._strip(img, "edge_l", "edge_r", col["asphalt_patch"], self.patches[idx] & self._near)
        self._strip(img, "edge_l", "line_l", col["line"])
        self._strip(img, "edge_r", "line_r", col["line"])
        kerb = self.kerb[idx]
        red = kerb & self.kerb_red[idx]
        for side in ("l", "r"):
            self._strip(img, "edge_" + side, "kerb_" + side, col["kerb_white"], kerb)
            self._strip(img, "edge_" + side, "kerb_" + side, col["kerb_red"], red)
        start = np.abs(((self._offs + state.lap_distance) + tr.length / 2) % tr.length - tr.length / 2) < 1.5
        if start.any():
            self._strip(img, "edge_l", "edge_r", col["start"], start)

        if look.ground_grain > 0 and hz + 1 < self.h:
            self._grain(img, hz + 1)

        # Vertical things, far to near.
        quads, depths, colours = [], [], []
        lit = look.sun_strength > 0
        shades: list[np.ndarray] = []  # each quad's light (when lit by a sun)
        everywhere = np.ones(len(idx), dtype=bool)
        for side in ("l", "r"):
            q, dq, qi = self._walls("barrier_" + side, everywhere, 0.0, 1.1)
            quads.append(q)
            depths.append(dq)
            colours.append(self._ad_colour_idx[self.ad_kind[idx[qi]]])
            if lit:
                shades.append(self._wall_shade[side][idx[qi]])
            stand = (self.stand_l if side == "l" else self.stand_r)[idx]
            q, dq, qi = self._walls("stand_" + side, stand, 0.0, 9.0)
            quads.append(q)
            depths.append(dq + 0.01)
            colours.append(np.full(len(dq), self._cidx["stand"]))
            if lit:
                shades.append(self._wall_shade[side][idx[qi]])
            q, dq, qi = self._walls("stand_" + side, stand, 9.0, 10.5)
            quads.append(q)
            depths.append(dq)
            colours.append(np.full(len(dq), self._cidx["stand_roof"]))
            if lit:
                shades.append(self._wall_shade[side][idx[qi]])
            k = self._k["post_" + side]
            pi = np.nonzero(self.post_at[idx] & (self._fw[k] > 1.0))[0]
            if len(pi):
                fw, rt = self._fw[k][pi], self._rt[k][pi]
                g, dg = self._uv(fw, rt, 0.0)
                m, _ = self._uv(fw, rt, 2.0)
                t, _ = self._uv(fw, rt, 2.6)
                hw = np.zeros((len(pi), 2))
                hw[:, 0] = 0.15 * self.fx * _SCALE / np.maximum(dg, 1e-3)
                quads.append(np.stack([g - hw, g + hw, m + hw, m - hw], axis=1))
                quads.append(np.stack([m - hw, m + hw, t + hw, t - hw], axis=1))
                depths += [dg, dg - 0.001]
                colours += [np.full(len(pi), self._cidx["post"]), np.full(len(pi), self._cidx["post_top"])]
                if lit:  # posts show the camera their lit or shaded side
                    shades += [np.full(len(pi), self._shade(-self.f))] * 2
        if look.cars:
            q, dq, cq, nq = self._cars(state)
            quads.append(q)
            depths.append(dq)
            colours.append(cq)
            if lit:
                shades.append(self._shade(nq))
        q_all = np.concatenate(quads)
        d_all = np.concatenate(depths)
        c_all = np.concatenate(colours).astype(int)
        # Cull what cannot show: off-screen, or smaller than a pixel (far away in a small image).
        lo, hi = q_all.min(axis=1), q_all.max(axis=1)
        size = (hi - lo) / _SCALE
        keep = (
            (hi[:, 0] >= 0)
            & (lo[:, 0] <= self.w * _SCALE)
            & (hi[:, 1] >= 0)
            & (lo[:, 1] <= self.h * _SCALE)
            & (size[:, 0] * size[:, 1] >= 0.5)
        )
        q_all, d_all, c_all = q_all[keep].astype(np.int32), d_all[keep], c_all[keep]
        if lit:  # each face lit by the sun or in its shade
            shade = np.concatenate(shades)[keep]
            palette = np.clip(self._palette_arr[c_all] * shade[:, None], 0, 255).astype(int).tolist()
            c_all = np.arange(len(c_all))
        else:
            palette = self._palette_list
        for j in np.argsort(-d_all, kind="stable"):
            cv2.fillConvexPoly(img, q_all[j], palette[c_all[j]], lineType=cv2.LINE_8, shift=_SHIFT)
        if look.sun_strength > 0 or look.haze > 0:
            self._light(img, state.yaw)
        if self.look.show_cockpit:
            self._cockpit(img, state)
        return img

    def _grain(self, img: np.ndarray, row0: int) -> None:
        """Brightness noise fixed to the ground (it moves with the ground, not the image): a tiling
        texture of ``grain_m`` texels sampled at the world point under each pixel (coarse samples,
        upscaled), faded where texels are smaller than a sample."""
        fw, rt, fade128 = self._grain_grid
        k = 1.0 / self.look.grain_m
        f, r, e = self.f * k, self.r * k, self.eye * k
        mx = cv2.addWeighted(fw, float(f[0]), rt, float(r[0]), float(e[0]))
        mz = cv2.addWeighted(fw, float(f[1]), rt, float(r[1]), float(e[1]))
        # Into one period (the texture carries a wrapped extra row and column for the interpolation):
        # remap's border handling of far-out coordinates costs twice the modulo.
        np.mod(mx, _GRAIN_TEXELS, out=mx)
        np.mod(mz, _GRAIN_TEXELS, out=mz)
        n = cv2.remap(self._grain_tex, mx, mz, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        n *= fade128
        g8 = cv2.convertScaleAbs(n, alpha=1.0, beta=128.0)  # 128 = 1.0, as cv2.multiply's scale
        # Across (width × 3 channels): the gain is constant within a sample, so channels share it.
        g8 = cv2.resize(g8, (3 * self.w, self.h - row0), interpolation=cv2.INTER_NEAREST)
        part = img[row0:].reshape(self.h - row0, 3 * self.w)
        cv2.multiply(part, g8, dst=part, scale=1.0 / 128.0)

    def _build_grain(self) -> None:
        """The grain texture (fine noise plus a periodic blur of it: mottling) and the sample grid."""
        size = int(_GRAIN_TEXELS)
        r = self._rng2
        fine = r.uniform(-1, 1, (size, size))
        freq = np.fft.fftfreq(size)
        sigma = 4.0  # texels
        kern = np.exp(-2 * (np.pi * sigma) ** 2 * (freq[:, None] ** 2 + freq[None, :] ** 2))
        coarse = np.real(np.fft.ifft2(np.fft.fft2(r.uniform(-1, 1, (size, size))) * kern))
        coarse /= max(1e-9, coarse.std())
        tex = np.clip(0.35 * fine + 0.5 * coarse, -1.2, 1.2)
        self._grain_tex = np.pad(self.look.ground_grain * tex, ((0, 1), (0, 1)), mode="wrap").astype(np.float32)
        row0 = int(max(0, min(self.h, math.floor(self._horizon())))) + 1
        step = max(3, self.w // 160)
        rows = np.arange(row0, self.h, step)
        cols = np.arange(0, self.w, step, dtype=float)
        depth = self._row_depth[rows][:, None]
        th = math.radians(self.cam.pitch_deg)
        a = ((self.cy - rows) / self.fx)[:, None]
        fw = np.broadcast_to(depth * (math.cos(th) - a * math.sin(th)), (len(rows), len(cols)))
        rt = depth * ((cols - self.cx) / self.fx)[None, :]
        texel_px = self.look.grain_m * self.fx / depth / step
        fade = np.clip(texel_px / 1.5 - 0.3, 0, 1) * 128.0
        self._grain_grid = (
            np.ascontiguousarray(fw, dtype=np.float32),
            np.ascontiguousarray(rt, dtype=np.float32),
            np.ascontiguousarray(np.broadcast_to(fade, fw.shape), dtype=np.float32),
        )

    def _light(self, img: np.ndarray, yaw: float) -> None:
        """Brighter toward the sun across the image; haze toward the horizon (a colour blended by row)."""
        # The map depends on the sun's bearing only: 512 bearings, the last few kept (yaw turns slowly).
        b = math.floor((yaw - self._sun_az) * (512 / (2 * math.pi)) + 0.5) % 512
        m8 = self._light_cache.get(b)
        if m8 is None:
            gain = 1.0 + (0.18 * self.look.sun_strength) * np.cos(self._light_az + b * (2 * math.pi / 512))
            # A smooth map: computed coarse, stretched over width × 3 channels (128 = 1.0; gain ≤ 1.18).
            m8 = np.outer(self._light_rows128, gain).astype(np.uint8)
            m8 = cv2.resize(m8, (3 * self.w, self.h), interpolation=cv2.INTER_LINEAR)
            if len(self._light_cache) >= 4:
                self._light_cache.pop(next(iter(self._light_cache)))
            self._light_cache[b] = m8
        flat = img.reshape(self.h, 3 * self.w)
        cv2.multiply(flat, m8, dst=flat, scale=1.0 / 128.0)
        if self.look.haze > 0:
            cv2.add(img, self._haze_add, dst=img)

    def _cars(self, state: SimState) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Other cars as boxes a few tens of metres ahead, drifting nearer and farther: their visible
        faces (a dark tyre band under the body) as quads for the painter's sort."""
        tr, c = self.track, self.track.centre
        s = state.lap_distance + self._car_gap + self._car_amp * np.sin(self._car_omega * state.time + self._car_phase)
        i = c.index(s)
        lat = self._car_lat * np.where(self._car_lat > 0, tr.w_left[i], tr.w_right[i]) - 1.3 * self._car_lat
        centre = c.xy[i] + c.normal[i] * lat[:, None]
        t = c.tangent[i]
        left = c.normal[i]  # the centre line's left, the car's left (it drives along the track)
        # Corners back-left, back-right, front-right, front-left (one winding: a face is seen from
        # outside when the camera is to the left of its edge a → b in camera (forward, right) axes).
        corners = centre[:, None, :] + t[:, None, :] * _CAR_L[None, :, None] + left[:, None, :] * _CAR_W[None, :, None]
        d = corners - self.eye
        fw, rt = d @ self.f, d @ self.r  # (N, 4)
        fb, rb = fw[:, _CAR_NEXT], rt[:, _CAR_NEXT]
        seen = ((fb - fw) * -rt - (rb - rt) * -fw > 0) & (fw.min(axis=1) > 1.5)[:, None]
        n_i, k_i = np.nonzero(seen)
        if not len(n_i):
            return np.zeros((0, 4, 2)), np.zeros(0), np.zeros(0, int), np.zeros((0, 2))
        m = len(n_i)
        nn, kk = np.concatenate([n_i, n_i]), np.concatenate([k_i, _CAR_NEXT[k_i]])
        uv, dep = self._uv(fw[nn, kk].reshape(1, 2, m), rt[nn, kk].reshape(1, 2, m), _CAR_Y)  # (4, 2, M, 2)
        depth = 0.5 * (dep[3, 0] + dep[3, 1])
        # Tyre band (ground → 0.25 m) then body (0.25 → 0.95 m): corners a-low, b-low, b-high, a-high.
        quads = uv[_CAR_QY, _CAR_QE].transpose(0, 2, 1, 3).reshape(2 * m, 4, 2)
        normals = np.where(_CAR_FACE_AXIS[k_i, None] == 0, t[n_i], left[n_i]) * _CAR_FACE_SIGN[k_i, None]
        colours = np.concatenate([np.full(m, self._cidx["car_tyre"]), self._car_colour[n_i]])
        return quads, np.concatenate([depth, depth]), colours, np.concatenate([normals, normals])

    def _treeline(self, img: np.ndarray, yaw: float, horizon: float) -> None:
        u = np.arange(0, self.w + 1, max(1, self.w // 160), dtype=float)
        az = yaw + np.arctan((u - self.cx) / self.fx)
        ph = self._tree_phase
        hgt = (
            0.018
            + 0.010 * np.sin(3 * az + ph[0])
            + 0.007 * np.sin(7 * az + ph[1])
            + 0.004 * np.sin(17 * az + ph[2])
            + 0.003 * np.sin(41 * az + ph[3])
        )
        top = horizon - np.maximum(hgt, 0.004) * self.fx
        poly = np.vstack([np.column_stack([u, top]), [[self.w, horizon + 2], [0, horizon + 2]]])
        cv2.fillPoly(img, [(poly * _SCALE).astype(np.int32)], self.colours["trees"], lineType=cv2.LINE_8, shift=_SHIFT)

    def _cockpit(self, img: np.ndarray, state: SimState) -> None:
        """The car's nose and halo edges, fixed in the image (the game's cockpit view shows them)."""
        w, h = self.w, self.h
        c = self.colours["cockpit"]
        nose = np.array([[0.44 * w, h], [0.47 * w, 0.86 * h], [0.53 * w, 0.86 * h], [0.56 * w, h]])
        cv2.fillConvexPoly(img, (nose * _SCALE).astype(np.int32), c, lineType=cv2.LINE_8, shift=_SHIFT)
        # Steering wheel hint: a bar that turns with the front wheels.
        ang = -state.steer_angle * 3.0
        cxw, cyw, r = 0.5 * w, 0.99 * h, 0.16 * w
        dx, dy = math.cos(ang) * r, math.sin(ang) * r
        p = np.array([[cxw - dx, cyw - dy], [cxw + dx, cyw + dy]])
        thick = max(1, round(0.03 * h))
        cv2.line(
            img, tuple((p[0] * _SCALE).astype(int)), tuple((p[1] * _SCALE).astype(int)), c, thick, cv2.LINE_8, _SHIFT
        )


def _patches(s: np.ndarray, length: float, share: float, rng: np.random.Generator) -> np.ndarray:
    """Resurfaced stretches along the lap: which centre samples are patched (``share`` of the stretches)."""
    patch = np.zeros(len(s), dtype=bool)
    a = 0.0
    while a < length:
        b = a + rng.uniform(15.0, 90.0)
        if rng.random() < share:
            patch[(s >= a) & (s < b)] = True
        a = b
    return patch
