"""Varied looks for the driver's view, drawn from a seed: palette, textures, lighting, other cars.

A model trained on one look learns that look (grey asphalt, green grass, red/white kerbs) as much as
the road; drawing a new look per recorded session makes the road's geometry the only thing that
stays the same. ``varied_look(seed)`` keeps the plain look's structure (which surface is where) and
keeps each surface distinguishable: grass and asphalt differ in colour by a bound, kerbs are light
or saturated against the asphalt, the limit lines stay light.

    python -m simulator.looks sheet OUT.png --seeds 0 1 2 3 4 5 --track builtin   # a contact sheet
    python -m simulator.looks show 3                                             # one look as JSON
"""

from __future__ import annotations

import argparse
import colorsys
import json
import sys
from pathlib import Path

import numpy as np

from simulator.render import LookConfig

LOOKS = ("plain", "varied")

_KERBS = (
    ((200, 30, 30), (240, 240, 240)),
    ((210, 40, 30), (235, 225, 60)),
    ((30, 70, 200), (240, 240, 240)),
    ((40, 150, 60), (240, 240, 240)),
    ((230, 200, 40), (40, 40, 40)),
    ((220, 90, 30), (245, 245, 245)),
)
_BARRIERS = ((170, 170, 175), (210, 210, 215), (60, 90, 170), (190, 40, 40), (90, 90, 95), (40, 110, 70))


def _hsv(h: float, s: float, v: float) -> tuple[int, int, int]:
    return tuple(round(255 * c) for c in colorsys.hsv_to_rgb(h % 1.0, s, v))  # type: ignore[return-value]


def _dist(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a, float) - np.asarray(b, float)))


def varied_look(seed: int, brightness: float | None = None, colour_jitter: float = 0.0) -> LookConfig:
    """A look drawn from ``seed`` (the same seed, the same look); ``brightness`` and ``colour_jitter``
    as given (a collected session draws its own), otherwise an exposure of 0.85–1.15 and no jitter."""
    r = np.random.default_rng([int(seed), 1505])
    grey = r.uniform(48, 105)
    tint = r.uniform(-6, 6, 3)
    asphalt = tuple(int(v) for v in np.clip(grey + tint, 0, 255))
    # Grass: green to dry yellow-green, at least 45 (RGB distance) from the asphalt.
    for _ in range(20):
        grass = _hsv(r.uniform(0.17, 0.36), r.uniform(0.35, 0.7), r.uniform(0.32, 0.62))
        if _dist(grass, asphalt) > 45:
            break
    else:  # a grey grass never comes out of the loop's hues; this is a safety net
        grass = (62, 128, 52)
    g = np.asarray(grass, float)
    stripe_gain = r.uniform(1.08, 1.2) if r.random() < 0.5 else r.uniform(0.82, 0.92)
    kerb_a, kerb_b = _KERBS[int(r.integers(len(_KERBS)))]
    barrier = _BARRIERS[int(r.integers(len(_BARRIERS)))]
    ads = [_hsv(r.uniform(0, 1), r.uniform(0.5, 0.95), r.uniform(0.55, 0.95)) for _ in range(3)]
    sky_top = _hsv(r.uniform(0.55, 0.63), r.uniform(0.1, 0.55), r.uniform(0.6, 0.95))
    sky_h = np.asarray(sky_top, float)
    sky_horizon = tuple(int(v) for v in np.clip(sky_h + r.uniform(30, 80), 0, 255))
    runoff = tuple(int(v) for v in np.clip(grey * r.uniform(1.05, 1.35) + tint, 0, 255))
    gravel = _hsv(r.uniform(0.07, 0.13), r.uniform(0.2, 0.4), r.uniform(0.6, 0.8))
    palette = {
        "asphalt": asphalt,
        "asphalt_patch": tuple(int(v) for v in np.clip(np.asarray(asphalt) * r.uniform(0.78, 1.2), 0, 255)),
        "grass": grass,
        "grass_stripe": tuple(int(v) for v in np.clip(g * stripe_gain, 0, 255)),
        "trees": tuple(int(v) for v in np.clip(g * r.uniform(0.45, 0.7), 0, 255)),
        "runoff": runoff,
        "gravel": gravel,
        "line": tuple(int(v) for v in np.full(3, r.uniform(215, 250))),
        "kerb_red": kerb_a,
        "kerb_white": kerb_b,
        "barrier": barrier,
        "ad_a": ads[0],
        "ad_b": barrier,  # every third panel is bare barrier (the plain look's white ones)
        "ad_c": ads[2],
        "stand": _hsv(r.uniform(0, 1), r.uniform(0, 0.3), r.uniform(0.35, 0.65)),
    }
    return LookConfig(
        brightness=float(r.uniform(0.85, 1.15)) if brightness is None else brightness,
        colour_jitter=colour_jitter,
        sky_rgb=sky_top,
        sky_horizon_rgb=sky_horizon,
        palette=palette,
        kerb_stripe_m=float(r.uniform(3.0, 6.0)),
        kerb_width_m=float(r.uniform(0.9, 1.7)),
        ad_panel_m=float(r.uniform(6.0, 20.0)),
        asphalt_patches=float(r.uniform(0.0, 0.5)),
        grass_stripe_m=float(r.uniform(8.0, 16.0)) if r.random() < 0.6 else 0.0,
        ground_grain=float(r.uniform(0.04, 0.16)),
        grain_m=float(r.uniform(0.25, 0.8)),
        sun_azimuth_deg=float(r.uniform(0, 360)),
        sun_strength=float(r.uniform(0.1, 0.7)),
        haze=float(r.uniform(0.0, 0.45)) if r.random() < 0.6 else 0.0,
        haze_rgb=tuple(int(v) for v in np.clip(sky_horizon, 150, 235)),
        cars=int(r.integers(1, 4)) if r.random() < 0.5 else 0,
        show_cockpit=True,
    )


def session_look(looks: str, seed: int, brightness: float = 1.0, colour_jitter: float = 0.0) -> LookConfig:
    """The look of one session: ``plain`` (today's palette, brightness and jitter) or ``varied``."""
    if looks == "plain":
        return LookConfig(brightness=brightness, colour_jitter=colour_jitter)
    if looks == "varied":
        return varied_look(seed, brightness=brightness, colour_jitter=colour_jitter)
    raise ValueError(f"looks must be one of {', '.join(LOOKS)}, not {looks!r}")


def look_metadata(looks: str, look: LookConfig) -> dict[str, str]:
    """The look as recording metadata (strings): which kind, and every parameter (JSON)."""
    return {"looks": looks, "look": json.dumps(look.model_dump(mode="json"), sort_keys=True)}


def contact_sheet(
    out: Path, seeds: list[int], tracks: list[str], size: tuple[int, int] = (320, 180), cols: int = 3
) -> Path:
    """A grid of the driver's view in each seed's varied look, tile k on ``tracks[k % len(tracks)]``,
    each from a different point of its lap."""
    import cv2

    from simulator.track import load_track
    from simulator.world import SimConfig, Simulator

    loaded = {t: load_track(t) for t in dict.fromkeys(tracks)}
    tiles = []
    for k, seed in enumerate(seeds):
        name = tracks[k % len(tracks)]
        sim = Simulator(SimConfig(track=name, look=varied_look(seed)), seed=seed, track=loaded[name])
        sim.reset(progress=(0.1 + 0.37 * k) % 1.0 * sim.track.length, speed=40.0)
        img = sim.render(*size)
        label = f"seed {seed}, {Path(name).name}"
        cv2.putText(img, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(img)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i : i + cols]) for i in range(0, len(tiles), cols)]
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m simulator.looks", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("sheet", help="write a PNG contact sheet of varied looks")
    p.add_argument("out", type=Path, help="PNG file to write")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(6)), help="look seeds (default 0..5)")
    p.add_argument(
        "--track",
        nargs="+",
        default=["builtin"],
        help="tracks (built-in name, TUMFTM CSV or trackfile prefix), used in turn by the tiles",
    )
    p.add_argument("--cols", type=int, default=3, help="tiles per row (default 3)")
    p = sub.add_parser("show", help="print the varied look of a seed as JSON")
    p.add_argument("seed", type=int, help="look seed")
    args = ap.parse_args(argv)
    if args.cmd == "show":
        print(varied_look(args.seed).model_dump_json(indent=2))
        return 0
    if args.cols < 1:
        print("--cols must be ≥ 1", file=sys.stderr)
        return 2
    try:
        print(contact_sheet(args.out, args.seeds, args.track, cols=args.cols))
    except (OSError, ValueError) as exc:
        print(f"python -m simulator.looks: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
