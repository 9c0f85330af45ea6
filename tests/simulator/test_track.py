"""Track loading (built-in, TUMFTM, the game's trackfiles) and geometry."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sim_data import CAPTURES, F1_TRACKS, TUMFTM, need

from protocol.errors import UsageError
from simulator.geometry import ClosedCurve
from simulator.track import RACELINE_MARGIN, load_track, load_trackfiles, load_tumftm, read_trackfile

R = 200.0


def _circle(n: int = 400, r: float = R, clockwise: bool = True) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    # In the game's (x, z) plane seen from above, z points down the page: increasing angle in
    # (x, z) coordinates is clockwise seen from above, i.e. a right-hand circuit.
    a = a if clockwise else -a
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def test_builtin_circuit_is_a_closed_smooth_racing_circuit():
    tr = load_track("builtin")
    assert 3000 < tr.length < 5000
    assert np.allclose(tr.w_left + tr.w_right, 13.0)
    c = tr.centre
    # closed: the last sample is one step from the first
    assert np.hypot(*(c.xy[-1] - c.xy[0])) == pytest.approx(c.ds, rel=0.05)
    radii = 1 / np.maximum(np.abs(c.curvature), 1e-9)
    assert radii.min() < 60, "needs slow corners"
    assert np.mean(radii > 500) > 0.25, "needs straights"
    # the computed racing line keeps the whole car inside the limits
    assert tr.raceline_source == "computed"
    assert tr.distance_outside(tr.raceline.xy, margin=RACELINE_MARGIN - 0.1).max() == 0.0
    # and it really is less curved than the centre line
    assert np.sum(tr.raceline.curvature**2) * tr.raceline.ds < 0.95 * np.sum(c.curvature**2) * c.ds
    assert load_track("default") is tr


def test_circle_geometry():
    c = ClosedCurve(_circle(), ds=1.0)
    assert c.length == pytest.approx(2 * math.pi * R, rel=1e-4)
    # a clockwise circle (seen from above) turns right everywhere: negative curvature
    assert np.allclose(c.curvature, -1 / R, rtol=2e-3)
    # the left normal of a right-hand circle points outward
    assert np.allclose(np.einsum("ij,ij->i", c.normal, c.xy / R), 1.0, atol=1e-3)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.01, 2 * math.pi - 0.01), st.floats(-20.0, 20.0))
def test_projection_on_a_circle(angle: float, offset: float):
    c = _CIRCLE
    p = np.array([[(R + offset) * math.cos(angle), (R + offset) * math.sin(angle)]])
    s, lat, _ = c.project(p)
    assert s[0] == pytest.approx(R * angle, abs=0.05)
    assert lat[0] == pytest.approx(offset, abs=0.01)  # + = left of the driving direction = outward


_CIRCLE = ClosedCurve(_circle(), ds=1.0)


def test_tumftm_csv_roundtrip(tmp_path):
    pts = _circle(300)
    rows = np.column_stack([pts, np.full(300, 5.0), np.full(300, 7.0)])  # right 5, left 7
    path = tmp_path / "Ring_track.csv"
    np.savetxt(path, rows, delimiter=",", header="x_m,y_m,w_tr_right_m,w_tr_left_m", fmt="%.4f")
    tr = load_tumftm(path)
    assert tr.name == "Ring"
    assert np.allclose(tr.w_left, 7.0, atol=0.01) and np.allclose(tr.w_right, 5.0, atol=0.01)
    # a point 6.5 m left (outward) is inside, 7.5 m is 0.5 m out, 5.5 m right is 0.5 m out
    probe = np.array([[R + 6.5, 0.0], [R + 7.5, 0.0], [R - 5.5, 0.0]])
    assert np.allclose(tr.distance_outside(probe), [0.0, 0.5, 0.5], atol=0.02)
    assert np.allclose(tr.distance_outside(probe, margin=1.0), [0.5, 1.5, 1.5], atol=0.02)
    assert tr.raceline_source == "computed"
    # the raceline file beside it is picked up
    rl = _circle(300, R + 1.0)
    np.savetxt(tmp_path / "Ring_raceline.csv", rl, delimiter=",", header="x_m,y_m", fmt="%.4f")
    tr2 = load_tumftm(path)
    assert tr2.raceline_source == "file"
    assert np.allclose(tr2.raceline_distance(rl[::10]), 0.0, atol=0.05)
    assert tr2.distance_outside(tr2.raceline.xy, margin=RACELINE_MARGIN - 0.1).max() == 0.0


def _write_trackfile(path, xz, height=0.0, comments=(), lap_m=2 * math.pi * R):
    """Rows as the game writes them: dist is the lap distance (the same scale on both limits)."""
    lines = [
        '"Trackfile for a test,"2017-09-03 03:00:46",0.000,0,1,"v3"',
        '"dist","pos_z","pos_x","pos_y","drs","sector"',
    ]
    for i, (x, z) in enumerate(xz):
        d = lap_m * i / len(xz)
        if i in comments:
            lines.append(f"#{d:.3f},{x + 500:.5f},{z:.5f},{height:.5f},0,0")  # junk that must be ignored
        lines.append(f"{d:.3f},{x:.5f},{z:.5f},{height:.5f},1,0")  # pos_z column = world x, pos_x = world z
    path.write_text("\n".join(lines) + "\n")


def test_trackfile_columns_and_comments(tmp_path):
    prefix = tmp_path / "Test"
    inner = _circle(500, R - 6.0)
    outer = _circle(500, R + 6.0)
    _write_trackfile(tmp_path / "Test_innerlimit.track", inner, 3.0, comments=(10, 11, 200))
    _write_trackfile(tmp_path / "Test_outerlimit.track", outer, 3.0)
    rows = read_trackfile(tmp_path / "Test_innerlimit.track")
    assert rows.shape == (500, 4)
    assert np.allclose(rows[:, 1:3], inner, atol=1e-4)  # (world x, world z) from (pos_z, pos_x)
    tr = load_trackfiles(prefix)
    assert tr.length == pytest.approx(2 * math.pi * R, rel=2e-3)
    # the limits rebuilt from the centre line and widths lie on the recorded limits
    assert np.allclose(tr.w_left + tr.w_right, 12.0, atol=0.05)
    inner_r = np.hypot(*tr.right_limit.T)  # a right-hand circuit: the inner limit is on the right
    outer_r = np.hypot(*tr.left_limit.T)
    assert np.allclose(inner_r, R - 6.0, atol=0.05) and np.allclose(outer_r, R + 6.0, atol=0.05)
    assert np.allclose(tr.height, 3.0)
    assert load_track(str(prefix)).length == pytest.approx(tr.length)
    assert load_track(str(tmp_path / "Test_outerlimit.track")).length == pytest.approx(tr.length)


def test_unknown_and_missing_specs_are_usage_errors(tmp_path):
    with pytest.raises(UsageError, match="unknown track"):
        load_track("no-such-track")
    with pytest.raises(UsageError, match="not found"):
        load_track(str(tmp_path / "missing.csv"))
    bad = tmp_path / "bad.csv"
    bad.write_text("hello,world\n")
    with pytest.raises(UsageError):
        load_track(str(bad))
    (tmp_path / "X_innerlimit.track").write_text("x\n")
    with pytest.raises(UsageError):
        load_track(str(tmp_path / "X"))


def test_australia_trackfiles(australia_prefix):
    tr = load_track(australia_prefix)
    assert 5200 < tr.length < 5400  # Albert Park is 5.3 km
    w = tr.w_left + tr.w_right
    assert 9 < np.median(w) < 15
    # clockwise circuit: the turning adds up to one right-hand turn
    assert np.sum(tr.centre.curvature) * tr.centre.ds / (2 * math.pi) == pytest.approx(-1.0, abs=0.01)
    assert tr.raceline_source.startswith("file")
    # the game's recorded starting pose (x, y, z in the world frame) lies on the track near the line
    pose = json.loads((F1_TRACKS / "Australia_startingpose.json").read_text())["position"]
    xz = np.array([[pose["x"], pose["z"]]])
    assert tr.distance_outside(xz)[0] == 0.0
    s = tr.progress(xz)[0]
    assert min(s, tr.length - s) < 30.0
    assert tr.height_at(s) == pytest.approx(pose["y"], abs=1.0)


@pytest.mark.parametrize("spec", ["builtin", "Australia"])
def test_inset_raceline_keeps_the_extra_margin(spec):
    """Computed (built-in) and file (Australia) lines alike: the inset line stays ``extra`` further
    inside the limits everywhere, where the racing line uses the whole margin somewhere. A file's
    line is pushed and smoothed, which gives back up to ~12 cm (the racing line itself: 6 cm)."""
    if spec != "builtin":
        need(F1_TRACKS / f"{spec}_innerlimit.track")
        spec = str(F1_TRACKS / spec)
    tr = load_track(spec)
    extra = 1.0
    assert tr.inset_raceline(0.0) is tr.raceline
    inset = tr.inset_raceline(extra)
    assert tr.inset_raceline(extra) is inset  # computed once per track
    assert tr.distance_outside(inset.xy, RACELINE_MARGIN + extra - 0.15).max() == 0.0
    assert tr.distance_outside(tr.raceline.xy, RACELINE_MARGIN + extra - 0.15).max() > 0.5  # the premise
    assert inset.length == pytest.approx(tr.raceline.length, rel=0.02)
    assert np.abs(inset.curvature).max() < 1.5 * np.abs(tr.raceline.curvature).max()  # still a smooth line


def test_tumftm_melbourne():
    need(TUMFTM / "Melbourne_track.csv")
    tr = load_track(str(TUMFTM / "Melbourne_track.csv"))
    assert 5200 < tr.length < 5400
    assert tr.raceline_source.startswith("file")
    assert tr.distance_outside(tr.raceline.xy).max() == 0.0


def test_trackfile_column_mapping_against_the_f1_25_catalunya_capture(spain_prefix):
    """The player car's world_position_x/z of a real F1 25 session at Catalunya lie on the Spain
    trackfiles' track with (pos_z → x, pos_x → z), and not with the labels taken at face value."""
    from protocol import f1

    cap = need(CAPTURES / "f1-25-catalunya.pcap")
    tr = load_track(spain_prefix)
    rows = []
    for _, payload in f1.read_capture(cap):
        p = f1.decode(payload)
        if isinstance(p, f1.Rejection) or p.packet_id != f1.PacketId.MOTION or p.player_car_index >= p.layout.num_cars:
            continue
        i, k = p.player_car_index, "car_motion_data"
        rows.append(
            [
                p[k, i, n]
                for n in (
                    "world_position_x",
                    "world_position_z",
                    "world_velocity_x",
                    "world_velocity_z",
                    "world_right_dir_x",
                    "world_right_dir_z",
                )
            ]
        )
    a = np.asarray(rows, dtype=float)
    moving = np.hypot(a[:, 2], a[:, 3]) > 20.0
    assert moving.sum() > 200
    xz, vel, right = a[moving, 0:2], a[moving, 2:4], a[moving, 4:6] / 32767.0
    inside = np.mean(tr.distance_outside(xz) == 0.0)
    inside_swapped = np.mean(tr.distance_outside(xz[:, ::-1]) == 0.0)
    # (the F1 25 layout differs from the 2017 trackfiles in places — turn 10 was reprofiled)
    assert inside > 0.6
    assert inside_swapped < 0.1
    _, _, idx = tr.centre.project(xz)
    # the car drives in the direction of increasing lap distance ...
    assert np.mean(np.einsum("ij,ij->i", vel, tr.centre.tangent[idx]) > 0) > 0.98
    # ... and the game's right vector is opposite to our left normal (the handedness of the frame)
    assert np.mean(np.einsum("ij,ij->i", right, tr.centre.normal[idx])) < -0.9


# ----------------------------------------------------------------------------- real trackfile sets

REAL_SETS = ("Australia", "Spain", "Britain", "Russia")


def _last_dist(path) -> float:
    """The file's last ``dist``, read with the csv module (not the loader's reader)."""
    import csv

    with open(path, newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    return float(rows[-1][0])


def _crosses_itself(xy: np.ndarray, step: int = 3) -> bool:
    """Brute force on every ``step``-th point: does any segment properly cross a non-adjacent one?
    (Parametric solve of p + t·r = q + u·s for all pairs — unlike the loader's orientation test.)"""
    p = xy[::step]
    r = np.roll(p, -1, axis=0) - p
    n = len(p)
    for i0 in range(0, n, 400):
        i = np.arange(i0, min(n, i0 + 400))[:, None]
        j = np.arange(n)[None, :]
        qp = p[j] - p[i]
        den = r[i, 0] * r[j, 1] - r[i, 1] * r[j, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (qp[..., 0] * r[j, 1] - qp[..., 1] * r[j, 0]) / den
            u = (qp[..., 0] * r[i, 1] - qp[..., 1] * r[i, 0]) / den
        near = np.minimum((j - i) % n, (i - j) % n) <= 1
        if np.any((t > 0) & (t < 1) & (u > 0) & (u < 1) & ~near & (np.abs(den) > 1e-12)):
            return True
    return False


def test_crossing_check_itself():
    figure_eight = np.column_stack(
        [np.sin(np.linspace(0, 2 * np.pi, 400, endpoint=False)), np.sin(np.linspace(0, 4 * np.pi, 400, endpoint=False))]
    )
    assert _crosses_itself(figure_eight * 100) and not _crosses_itself(_circle())


@pytest.mark.parametrize("name", REAL_SETS)
def test_real_trackfile_sets_build_the_circuit(name):
    need(F1_TRACKS / f"{name}_innerlimit.track")
    tr = load_track(str(F1_TRACKS / name))
    for part in ("innerlimit", "outerlimit"):
        d = _last_dist(F1_TRACKS / f"{name}_{part}.track")
        assert abs(tr.length - d) <= 0.01 * d, (part, tr.length, d)
    assert not _crosses_itself(tr.centre.xy)
    for w in (tr.w_left, tr.w_right):
        assert w.min() >= 1.0 and w.max() <= 40.0
    # one turn round: a simple closed circuit
    assert abs(np.sum(tr.centre.curvature) * tr.centre.ds / (2 * math.pi)) == pytest.approx(1.0, abs=0.01)
    # the limits the track reports lie on the recorded points (all rows, glitches included, so
    # a high quantile rather than the maximum)
    for part, lim in (("innerlimit", tr.right_limit), ("outerlimit", tr.left_limit)):
        raw = read_trackfile(F1_TRACKS / f"{name}_{part}.track")[:, 1:3]
        from scipy.spatial import cKDTree

        d, _ = cKDTree(lim).query(raw)
        assert np.median(d) < 0.3 and np.quantile(d, 0.99) < 1.0, (part, np.median(d), np.quantile(d, 0.99))
    assert tr.raceline_source.startswith("file")
    assert tr.distance_outside(tr.raceline.xy, margin=RACELINE_MARGIN - 0.1).max() == 0.0


# Glitches injected into real sets: the loader must build the same circuit (or refuse in one line).


def _copy_set(name: str, dest, inner: np.ndarray | None = None, outer: np.ndarray | None = None) -> str:
    """Write the set's three files to ``dest`` with (optionally) replaced limit rows."""
    for part, rows in (("innerlimit", inner), ("outerlimit", outer), ("racingline", None)):
        src = F1_TRACKS / f"{name}_{part}.track"
        head = "".join(src.read_text().splitlines(keepends=True)[:2])
        if rows is None:
            (dest / src.name).write_text(src.read_text())
        else:
            body = "".join(f"{r[0]:.5f},{r[1]:.5f},{r[2]:.5f},{r[3]:.5f},0,0\n" for r in rows)
            (dest / src.name).write_text(head + body)
    return str(dest / name)


def _inject(kind: str, inner: np.ndarray, outer: np.ndarray, at: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    rows = inner.copy()
    i = int(at * (len(rows) - 40)) + 20
    near = cKDTree(outer[:, 1:3])
    if kind == "dist_steps_back":  # a stretch re-recorded: 6 rows again, their dist stepping back
        rows = np.vstack([rows[:i], rows[i - 6 : i] + np.array([0.0, 0.05, 0.05, 0.0]), rows[i:]])
    elif kind == "dist_jumps_ahead":  # one row's dist far ahead: all the rows after it step back
        rows[i, 0] += 2000.0
    elif kind == "point_jumps_across":  # one point lands beyond the other limit
        _, j = near.query(rows[i, 1:3])
        rows[i, 1:3] = outer[j, 1:3] + 0.3 * (outer[j, 1:3] - rows[i, 1:3])
    elif kind == "limits_touch":  # 20 rows (≈ 45 m) of this limit lie on the other one
        for k in range(i, i + 20):
            _, j = near.query(rows[k, 1:3])
            rows[k, 1:3] = outer[j, 1:3]
    else:
        raise ValueError(kind)
    return rows


GLITCHES = ("dist_steps_back", "dist_jumps_ahead", "point_jumps_across", "limits_touch")


def _check_same_circuit(name: str, prefix: str, kind: str) -> None:
    clean = load_track(str(F1_TRACKS / name))
    try:
        tr = load_trackfiles(prefix)
    except UsageError as exc:  # refusing is allowed, but in one line naming a file of the set
        msg = str(exc)
        assert "\n" not in msg and name in msg and ".track" in msg, msg
        pytest.fail(f"refused a repairable glitch: {msg}")
    # Where the limits touch, ~45 m of one limit is lost and rebuilt from the other with the width
    # interpolated across: the real width changes there by up to ~2 m in corners.
    tol = 2.5 if kind == "limits_touch" else 1.5
    assert tr.length == pytest.approx(clean.length, rel=0.002)
    assert clean.centre.distance(tr.centre.xy).max() < tol
    _, _, idx = clean.centre.project(tr.centre.xy)
    assert np.abs(tr.w_left + tr.w_right - (clean.w_left + clean.w_right)[idx]).max() < tol + 0.5
    assert min(tr.w_left.min(), tr.w_right.min()) >= 1.0


@pytest.mark.parametrize("kind", GLITCHES)
def test_glitches_injected_into_russia(kind, tmp_path):
    need(F1_TRACKS / "Russia_innerlimit.track")
    inner = read_trackfile(F1_TRACKS / "Russia_innerlimit.track")
    outer = read_trackfile(F1_TRACKS / "Russia_outerlimit.track")
    _check_same_circuit("Russia", _copy_set("Russia", tmp_path, inner=_inject(kind, inner, outer, 0.4)), kind)


@pytest.mark.slow
@settings(max_examples=8, deadline=None, derandomize=True)
@given(st.sampled_from(REAL_SETS), st.sampled_from(GLITCHES), st.floats(0.0, 1.0), st.booleans())
def test_glitches_anywhere_in_any_set(name, kind, at, on_outer):
    import tempfile
    from pathlib import Path

    need(F1_TRACKS / f"{name}_innerlimit.track")
    inner = read_trackfile(F1_TRACKS / f"{name}_innerlimit.track")
    outer = read_trackfile(F1_TRACKS / f"{name}_outerlimit.track")
    with tempfile.TemporaryDirectory() as d:
        if on_outer:
            prefix = _copy_set(name, Path(d), outer=_inject(kind, outer, inner, at))
        else:
            prefix = _copy_set(name, Path(d), inner=_inject(kind, inner, outer, at))
        _check_same_circuit(name, prefix, kind)


def test_broken_sets_are_refused_in_one_line(tmp_path):
    need(F1_TRACKS / "Russia_innerlimit.track")
    inner = read_trackfile(F1_TRACKS / "Russia_innerlimit.track")
    outer = read_trackfile(F1_TRACKS / "Russia_outerlimit.track")
    spain = (
        read_trackfile(F1_TRACKS / "Spain_innerlimit.track")
        if (F1_TRACKS / "Spain_innerlimit.track").exists()
        else None
    )
    cases = {
        "truncated": (inner, outer[: int(0.6 * len(outer))], "Russia_outerlimit.track"),
        "dist_in_half_metres": (inner * [0.5, 1, 1, 1], outer, "Russia_innerlimit.track"),
    }
    if spain is not None:
        cases["another_circuit"] = (spain, outer, "limit.track")
    for case, (a, b, who) in cases.items():
        d = tmp_path / case
        d.mkdir()
        with pytest.raises(UsageError) as err:
            load_trackfiles(_copy_set("Russia", d, inner=a, outer=b))
        msg = str(err.value)
        assert "\n" not in msg and who in msg, (case, msg)
