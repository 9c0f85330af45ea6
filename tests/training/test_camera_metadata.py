"""The rendering camera travels collect → label → train into the checkpoint's ``extra``, where
``deepracing calibrate`` reads it (without torch)."""

from __future__ import annotations

from pathlib import Path

from capture_agent.calibrate import model_camera, read_checkpoint_metadata
from simulator.world import CameraConfig
from training.collect import CollectConfig, collect
from training.dataset import LabelledDataset
from training.label import label
from training.train import TrainConfig, _metadata


def test_camera_reaches_the_checkpoint_metadata(tmp_path: Path) -> None:
    cam = CameraConfig()
    expected = {"camera_hfov_deg": cam.fov_deg, "camera_pitch_deg": cam.pitch_deg, "camera_height_m": cam.height_m,
                "camera_supersample": 2}  # fmt: skip
    rec = tmp_path / "rec"
    cfg = CollectConfig(out=rec, sessions=2, seconds=3.0, perturb_every_s=0, supersample=2, progress=False)
    out = collect(cfg)
    manifest = label([Path(s["path"]) for s in out["sessions"]], tmp_path / "ds", progress=False)
    assert {k: manifest[k] for k in expected} == expected
    # two datasets of one camera trained together keep it
    label([Path(out["sessions"][0]["path"])], tmp_path / "ds2", progress=False)
    ds = LabelledDataset.open_all([tmp_path / "ds", tmp_path / "ds2"])
    assert {k: ds.manifest[k] for k in expected} == expected
    meta = _metadata(TrainConfig(model="bezier_no3d", data=[tmp_path / "ds"]), ds)
    assert {k: meta.extra[k] for k in expected} == expected
    assert meta.render_supersample == 2  # evaluation and DAgger render as the data was rendered
    # and calibrate's torch-free reader finds them in a saved checkpoint, with nothing assumed
    from inference_server.models.base import save_checkpoint
    from inference_server.models.registry import build_model

    save_checkpoint(tmp_path / "m.pt", build_model(meta))
    cam_read, notes = model_camera(read_checkpoint_metadata(tmp_path / "m.pt"))
    assert (cam_read.hfov_deg, cam_read.pitch_deg, cam_read.eye_height_m, notes) == (80.0, -2.0, 1.0, [])
    # a fine-tune learns its new data's view: the data's camera wins over the init's
    plain = meta.model_copy(update={"extra": {k: v for k, v in meta.extra.items() if k != "camera_supersample"}})
    save_checkpoint(tmp_path / "plain.pt", build_model(plain))
    from inference_server.models.base import read_metadata
    from training.train import train

    cfg = TrainConfig(model="bezier_no3d", data=[tmp_path / "ds"], out=tmp_path / "ft", init=tmp_path / "plain.pt",
                      epochs=1, max_steps=2, batch_size=4, val_limit=4, progress=False)  # fmt: skip
    train(cfg)
    assert read_metadata(tmp_path / "ft" / "best.pt").extra["camera_supersample"] == 2
    # the demo's simulator draws its screen at that multiple of the model's size; the agent shrinks it
    from launcher.demo_roles import model_screen_size, sim_screen_size

    assert (model_screen_size(tmp_path / "m.pt"), sim_screen_size(tmp_path / "m.pt")) == ("200x66", "400x132")
    assert sim_screen_size(tmp_path / "plain.pt") == "200x66"
