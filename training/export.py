"""``deepracing export``: a checkpoint → TorchScript (.ts) and/or ONNX (.onnx) with the server's metadata.

Both exported graphs take the normalised window (B, C, 3, H, W) float32, like ``DrivingModel.forward``.
The metadata travels inside the file (TorchScript ``_extra_files['metadata.json']``, ONNX
``metadata_props['deepracing.metadata']``) and beside it as ``<file>.json``. ``--half`` writes a
compact copy of the checkpoint with float16 weights (load_checkpoint upcasts them to float32).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from protocol.errors import UsageError

MODEL_ID = re.compile(r"[A-Za-z0-9._-]{1,64}")  # printed in logs and sent in every prediction


def example_input(metadata, batch: int = 1):
    import torch

    g = torch.Generator().manual_seed(0)
    return torch.randn(batch, metadata.context_length, 3, metadata.image_height, metadata.image_width, generator=g)


def export_torchscript(model, path: Path) -> Path:
    import torch

    with torch.no_grad():
        traced = torch.jit.trace(model.eval(), example_input(model.metadata), check_trace=False)
        traced = torch.jit.freeze(traced)
    meta = model.metadata.model_dump_json()
    torch.jit.save(traced, str(path), _extra_files={"metadata.json": meta})
    path.with_suffix(path.suffix + ".json").write_text(meta)
    return path


def export_onnx(model, path: Path, opset: int = 17) -> Path:
    import onnx
    import torch

    x = example_input(model.metadata)
    with torch.no_grad():
        torch.onnx.export(
            model.eval(),
            (x,),
            str(path),
            input_names=["frames"],
            output_names=["output"],
            dynamic_axes={"frames": {0: "batch"}, "output": {0: "batch"}},
            opset_version=opset,
            dynamo=False,
        )
    proto = onnx.load(str(path))
    entry = proto.metadata_props.add()
    entry.key, entry.value = "deepracing.metadata", model.metadata.model_dump_json()
    onnx.save(proto, str(path))
    path.with_suffix(path.suffix + ".json").write_text(model.metadata.model_dump_json())
    return path


def save_half(model, path: Path) -> Path:
    """The checkpoint with float16 weights: half the size, upcast on load."""
    import torch

    from inference_server.models.base import CHECKPOINT_FORMAT

    state = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
    payload = {"format": CHECKPOINT_FORMAT, "metadata": model.metadata.model_dump_json(), "state_dict": state}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, path)
    return path


def check_export(model, path: Path, atol: float = 1e-4) -> float:
    """Max |exported − eager| on a random window (raises when it exceeds ``atol``)."""
    import torch

    x = example_input(model.metadata)
    with torch.no_grad():
        ref = model.eval()(x).numpy()
    if path.suffix == ".onnx":
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        got = sess.run(None, {"frames": x.numpy()})[0]
    else:
        got = torch.jit.load(str(path))(x).detach().numpy()
    err = float(abs(got - ref).max())
    scale = float(abs(ref).max()) + 1.0
    if err > atol * scale:
        raise RuntimeError(f"{path.name}: exported output differs from eager by {err:.3g}")
    return err


def export(
    checkpoint: Path,
    out_dir: Path,
    formats: list[str],
    half: bool = False,
    speed_scale: float | None = None,
    steering: str | None = None,
    model_id: str | None = None,
    supersample: int | None = None,
) -> dict:
    """``speed_scale`` sets the checkpoint's speed calibration (``ModelMetadata.speed_scale``) and ``steering``
    the steering law it was trained through (``ModelMetadata.steering``) in every file written, so the
    controller that follows this model's curves gets them with each prediction. ``model_id`` renames the
    model (what the server reports) so that two checkpoints of one architecture tell themselves apart.
    ``supersample`` names how its training frames were rendered (``extra["camera_supersample"]``), so that
    evaluation and DAgger render the view it learnt (a set of mixed renders carries none of its own)."""
    from inference_server.models.base import MAX_SPEED_SCALE
    from inference_server.models.registry import load_checkpoint

    if not checkpoint.exists():
        raise UsageError(f"checkpoint {checkpoint} does not exist")
    if speed_scale is not None and not 0 < speed_scale <= MAX_SPEED_SCALE:
        raise UsageError(f"--speed-scale {speed_scale:g}: need 0 < K ≤ {MAX_SPEED_SCALE:g}")
    if model_id is not None and not MODEL_ID.fullmatch(model_id):
        raise UsageError(f"--model-id {model_id!r}: use letters, digits and . _ - (at most 64)")
    if supersample is not None and not 1 <= supersample <= 4:
        raise UsageError(f"--supersample {supersample}: need an integer from 1 to 4")
    model = load_checkpoint(checkpoint)  # CheckpointError (a UsageError) names a foreign file
    if speed_scale is not None:
        model.metadata = model.metadata.model_copy(update={"speed_scale": speed_scale})
    if steering is not None:
        if model.metadata.output == "controls":
            raise UsageError(f"--steering {steering}: {checkpoint} is an end-to-end model; no controller steers for it")
        model.metadata = model.metadata.model_validate({**model.metadata.model_dump(), "steering": steering})
    if model_id is not None:
        model.metadata = model.metadata.model_copy(update={"model_id": model_id})
    if supersample is not None:
        extra = {**model.metadata.extra, "camera_supersample": supersample}
        model.metadata = model.metadata.model_copy(update={"extra": extra})
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = checkpoint.stem
    result: dict = {
        "checkpoint": str(checkpoint),
        "speed_scale": model.metadata.speed_scale,
        "steering": model.metadata.steering or "pursuit",
        "model_id": model.metadata.model_id,
        "supersample": int(model.metadata.extra.get("camera_supersample", 1)),
        "files": {},
        "max_abs_error": {},
    }
    for fmt in formats:
        if fmt == "torchscript":
            p = export_torchscript(model, out_dir / f"{stem}.ts")
        elif fmt == "onnx":
            p = export_onnx(model, out_dir / f"{stem}.onnx")
        else:
            raise UsageError(f"unknown export format {fmt!r} (torchscript, onnx)")
        result["files"][fmt] = str(p)
        result["max_abs_error"][fmt] = check_export(model, p)
    if half:
        result["files"]["half"] = str(save_half(model, out_dir / f"{stem}.half.pt"))
    (out_dir / f"{stem}.export.json").write_text(json.dumps(result, indent=2))
    return result
