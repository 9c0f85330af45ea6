"""``deepracing train MODEL --data DIR``: train one of the six configurations on a labelled dataset.

Single process on CPU or CUDA, or several processes through ``torchrun`` (DDP: the process group is
initialised when WORLD_SIZE > 1 and each rank reads its DistributedSampler share) with no code change.
Every epoch validates; ``best.pt`` (lowest validation loss) and ``last.pt`` (with optimizer and
scheduler state, for ``--resume``) go to the output directory beside ``log.csv``.
"""

from __future__ import annotations

import csv
import math
import os
import random
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator

from inference_server.models.base import DrivingModel, ModelMetadata, read_checkpoint, save_checkpoint
from inference_server.models.registry import CONFIGURATION_NAMES, build_model, default_metadata
from protocol.errors import UsageError
from training import augment
from training.dataset import LabelledDataset, sharp_corners
from training.losses import model_loss, waypoint_targets

Optim = Literal["adamw", "sgd"]
Schedule = Literal["onecycle", "cosine", "constant"]


class TrainConfig(BaseModel):
    """The recipe. Defaults are the fast CPU recipe (see docs/training.md); the paper's is --optimizer sgd
    --lr 1e-4 --schedule constant --epochs 100 --batch-size 128 --no-mirror --jitter 0."""

    model_config = ConfigDict(extra="forbid")

    model: str
    data: list[Path] = Field(min_length=1, description="dataset directories, trained on as one")
    out: Path = Path("runs/train")
    epochs: int = Field(default=10, ge=1)
    batch_size: int = Field(default=32, ge=1)
    lr: float = Field(default=2e-3, gt=0)
    weight_decay: float = Field(default=1e-4, ge=0)
    optimizer: Optim = "adamw"
    schedule: Schedule = "onecycle"
    bf16: bool = False
    device: str = "auto"
    threads: int = Field(default=0, ge=0, description="torch intra-op threads (0 = leave torch's default)")
    seed: int = 0
    mirror: float = Field(default=0.5, ge=0, le=1, description="probability of a mirrored sample")
    corner_weight: float = Field(
        default=0.0,
        ge=0,
        le=50,
        description="draw windows whose label ends in a sharp corner (> 10 m to the side) 1 + this many times "
        "as often (0: uniform): the mean loss lets a model give up the few frames that crash cars",
    )
    jitter: float = Field(default=0.2, ge=0, le=1, description="colour jitter strength")
    max_steps: int = Field(default=0, ge=0, description="stop after this many optimizer steps (0 = no limit)")
    train_limit: int = Field(default=0, ge=0, description="use at most this many training windows per epoch")
    val_limit: int = Field(default=2000, ge=0, description="validate on at most this many windows (0 = all)")
    resume: bool = False
    checkpoint_minutes: float = Field(
        default=10.0, ge=0, description="also save last.pt this often within an epoch (0: at epoch ends only)"
    )
    init: Path | None = Field(default=None, description="start from these weights (and their metadata), fresh schedule")
    order: int | None = Field(default=None, ge=1, description="Bézier order (default the metadata's)")
    hidden_size: int | None = Field(default=None, ge=1)
    extra_calls: int | None = Field(default=None, ge=1)
    conv3d_width: float | None = Field(default=None, gt=0)
    num_waypoints: int | None = Field(default=None, ge=2)
    dropout: float = Field(default=0.0, ge=0, lt=1)
    model_id: str | None = None
    run_length: int = Field(
        default=8, ge=1, description="windows per run of consecutive windows sharing frames (1 = independent windows)"
    )
    progress: bool = True
    command: str = Field(default="", description="the command line that ran this recipe, kept in the checkpoint")

    @field_validator("data", mode="before")
    @classmethod
    def _one_or_many(cls, v):
        return [v] if isinstance(v, str | Path) else v


def _distributed() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return world, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))


def _device(name: str, local_rank: int) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise UsageError("--device cuda asked for, but torch sees no CUDA device")
        return torch.device("cuda", local_rank)
    return torch.device(name)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _data_camera(ds: LabelledDataset) -> dict[str, float]:
    """The camera every data set names (``camera_*``): where ``deepracing calibrate`` finds the view the model
    learnt, and evaluation and DAgger how to render it (``camera_supersample``)."""
    return {k: float(v) for k, v in ds.manifest.items() if k.startswith("camera_")}


def _metadata(cfg: TrainConfig, ds: LabelledDataset) -> ModelMetadata:
    m = ds.manifest
    overrides: dict = {
        "horizon_s": float(m["horizon_s"]),
        "image_height": int(m["image_height"]),
        "image_width": int(m["image_width"]),
        "model_id": cfg.model_id or cfg.model,
    }
    base = default_metadata(cfg.model)
    if base.architecture == "bezier":
        overrides["bezier_order"] = cfg.order or int(m.get("bezier_order", base.bezier_order))
        overrides["num_waypoints"] = int(m["num_points"])
    if cfg.num_waypoints and base.architecture == "waypoint":
        overrides["num_waypoints"] = cfg.num_waypoints
    if cfg.hidden_size:
        overrides["hidden_size"] = cfg.hidden_size
    extra: dict = {}
    if cfg.extra_calls:
        extra["extra_calls"] = cfg.extra_calls
    if cfg.conv3d_width:
        extra["conv3d_width"] = cfg.conv3d_width
    if cfg.dropout:
        extra["dropout"] = cfg.dropout
    if base.output in ("waypoints", "bezier"):
        pos = ds.arrays["positions"]
        extra["output_scale"] = float(max(1.0, round(float(np.abs(pos).mean()), 1)))
    if "frame_rate_hz" in m:
        extra["frame_rate_hz"] = float(m["frame_rate_hz"])
    extra.update(_data_camera(ds))
    overrides["extra"] = extra
    # input normalisation: per-channel statistics of (a sample of) the training frames
    ends = ds.window_ends("train", 1)
    pick = np.sort(np.random.default_rng(0).choice(ends, size=min(len(ends), 512), replace=False))
    px = np.asarray(ds.frames[pick], dtype=np.float32).reshape(-1, 3) / 255.0
    overrides["mean"] = tuple(float(v) for v in px.mean(0))
    overrides["std"] = tuple(float(max(v, 1e-3)) for v in px.std(0))
    return default_metadata(cfg.model, **overrides)


def corner_draw_probabilities(ds: LabelledDataset, starts: np.ndarray, run: int, weight: float) -> np.ndarray:
    """Each run's draw probability, ∝ 1 + ``weight`` × the share of its windows that end in a sharp corner."""
    sharp = sharp_corners(ds.arrays["positions"]).astype(np.float64)
    share = np.mean([sharp[starts + k] for k in range(run)], axis=0)
    w = 1.0 + weight * share
    return w / w.sum()


def _warm_start_metadata(metadata: ModelMetadata, model: str, init: Path) -> ModelMetadata:
    """``--init`` from another configuration: only a no-3D model into its streaming twin (same encoder,
    LSTM and head; the motion branch is new and starts at zero, so training begins at the init's output)."""
    from inference_server.models.registry import CONFIGURATIONS, configuration_name

    have = configuration_name(metadata)
    if have == model:
        return metadata
    if not (model.endswith("_stream3d") and have == model.replace("_stream3d", "_no3d")):
        raise UsageError(
            f"--init {init} holds a {have} model; it can start a {have} run"
            + (f" or a {have.replace('_no3d', '_stream3d')} one" if have.endswith("_no3d") else "")
            + f", not {model}"
        )
    fields = {k: v for k, v in CONFIGURATIONS[model].items() if k in ("use_3d", "temporal")}
    return metadata.model_copy(update={**fields, "model_id": model})


def _load_warm_start(model: DrivingModel, state: dict, init: Path, is_main: bool) -> None:
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or any(not k.startswith("motion.") for k in missing):
        raise UsageError(f"--init {init}: its weights do not fit this model ({len(unexpected)} unexpected tensors)")
    if missing and is_main:
        print(f"warm start from {init}: every tensor but the new motion branch ({len(missing)} tensors)")


def _to_tensors(batch: dict[str, np.ndarray], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device, non_blocking=True) for k, v in batch.items()}


class _Batches:
    """Windows for one epoch, gathered from the memory map one batch ahead in a thread."""

    def __init__(self, ds: LabelledDataset, ends: np.ndarray, order: np.ndarray, batch_size: int, c: int, run: int = 1):
        self.ds, self.ends, self.order, self.bs, self.c, self.run = ds, ends, order, batch_size, c, run
        self.pool = ThreadPoolExecutor(1)

    def __len__(self) -> int:
        return math.ceil(len(self.order) / self.bs)

    def _get(self, i: int) -> dict[str, np.ndarray]:
        sel = np.sort(self.ends[self.order[i * self.bs : (i + 1) * self.bs]])
        if self.run > 1:
            return self.ds.run_batch(sel, self.c, self.run)
        return self.ds.batch(sel, self.c)

    def __iter__(self):
        if len(self) == 0:
            return
        fut = self.pool.submit(self._get, 0)
        for i in range(len(self)):
            batch = fut.result()
            if i + 1 < len(self):
                fut = self.pool.submit(self._get, i + 1)
            yield batch


def _autocast(device: torch.device, bf16: bool):
    if not bf16:
        return nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


class RunForward(torch.nn.Module):
    """Forward over runs of L consecutive windows: each frame goes through the 2D CNN once, and the
    L windows of a run gather their C feature vectors from the run's L+C−1 (≈ C× less encoder work)."""

    def __init__(self, model: DrivingModel, run_length: int):
        super().__init__()
        self.model, self.run_length = model, run_length
        c = model.metadata.context_length
        self.register_buffer("gather", torch.arange(run_length)[:, None] + torch.arange(c)[None, :], persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(R, L+C−1, 3, H, W) normalised → outputs of the R·L windows (run-major)."""
        r, t = x.shape[:2]
        feats = self.model.encode_frames(x.flatten(0, 1)).view(r, t, -1)
        f = feats[:, self.gather].flatten(0, 1)  # (R·L, C, F)
        windows = x[:, self.gather].flatten(0, 1) if getattr(self.model, "video", None) is not None else x
        return self.model.head(f, windows)


def forward_batch(model: DrivingModel, batch: dict[str, torch.Tensor], jitter: float = 0.0) -> torch.Tensor:
    x = augment.to_model_input(batch["frames"], model.input_mean, model.input_std, jitter)
    return model(x)


@torch.no_grad()
def validate(
    model: DrivingModel, ds: LabelledDataset, ends: np.ndarray, device: torch.device, batch_size: int, bf16: bool
) -> dict[str, float]:
    """Mean validation loss and the open-loop errors (ADE/FDE or steering/throttle RMSE)."""
    from training.losses import bezier_curve, controls_target

    md = model.metadata
    model.eval()
    sums: dict[str, float] = {}
    count = 0
    for i in range(0, len(ends), batch_size):
        b = _to_tensors(ds.batch(ends[i : i + batch_size], md.context_length), device)
        with _autocast(device, bf16):
            pred = forward_batch(model, b)
        pred = pred.float()
        loss, _ = model_loss(md.output, pred, b, md.horizon_s)
        n = len(b["frames"])
        vals = {"loss": float(loss) * n}
        if md.output == "controls":
            err = (pred - controls_target(b["controls"])) ** 2
            vals["steer_se"] = float(err[:, 0].sum())
            vals["throttle_se"] = float(err[:, 1].sum())
        else:
            if md.output == "bezier":
                pos, _ = bezier_curve(pred, b["positions"].shape[1], md.horizon_s)
                gt = b["positions"]
            else:
                pos, gt = pred, waypoint_targets(b["positions"], pred.shape[1])
            d = (pos - gt).norm(dim=-1)
            vals["ade"] = float(d.mean(1).sum())
            vals["fde"] = float(d[:, -1].sum())
        for k, v in vals.items():
            sums[k] = sums.get(k, 0.0) + v
        count += n
    model.train()
    if count == 0:
        return {}
    out = {k: v / count for k, v in sums.items()}
    if "steer_se" in out:
        out["steer_rmse"] = math.sqrt(out.pop("steer_se"))
        out["throttle_rmse"] = math.sqrt(out.pop("throttle_se"))
    return out


def train(cfg: TrainConfig) -> dict:
    """Run the recipe; returns a summary (best validation loss, steps, throughput, paths)."""
    if cfg.model not in CONFIGURATION_NAMES:
        raise UsageError(f"unknown model {cfg.model!r}; choose one of {', '.join(CONFIGURATION_NAMES)}")
    world, rank, local_rank = _distributed()
    device = _device(cfg.device, local_rank)
    if world > 1:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed + rank)
    ds = LabelledDataset.open_all(cfg.data)
    out = Path(cfg.out)
    last_path, best_path = out / "last.pt", out / "best.pt"

    state: dict = {}
    if cfg.resume:
        if not last_path.is_file():
            raise UsageError(f"--resume: no {last_path} to resume from")
        state, metadata = read_checkpoint(last_path)
    elif cfg.init is not None:
        if not Path(cfg.init).is_file():
            raise UsageError(f"--init: no checkpoint at {cfg.init}")
        init, metadata = read_checkpoint(cfg.init)
        # a calibration belongs to the weights it was measured on: a fine-tune starts without one
        metadata = _warm_start_metadata(metadata, cfg.model, cfg.init).model_copy(update={"speed_scale": 1.0})
        if cfg.model_id:
            metadata = metadata.model_copy(update={"model_id": cfg.model_id})
        # the weights learn the new data's view: its camera wins over the init's where the data names one
        metadata = metadata.model_copy(update={"extra": {**metadata.extra, **_data_camera(ds)}})
        state_init = {k: (v.float() if v.is_floating_point() else v) for k, v in init["state_dict"].items()}
    else:
        metadata = _metadata(cfg, ds)
    c = metadata.context_length
    train_ends = ds.window_ends("train", c)
    val_ends = ds.window_ends("val", c)
    if len(train_ends) == 0:
        raise UsageError(f"{', '.join(map(str, cfg.data))}: no complete {c}-frame training windows")
    if cfg.val_limit and len(val_ends) > cfg.val_limit:
        val_ends = val_ends[np.linspace(0, len(val_ends) - 1, cfg.val_limit).astype(int)]

    model = build_model(metadata).to(device)
    if state:
        model.load_state_dict(state["state_dict"])
    elif cfg.init is not None:
        _load_warm_start(model, state_init, cfg.init, is_main=rank == 0)
    run = cfg.run_length if c > 1 else 1
    if run > 1:
        run = min(run, cfg.batch_size)
        starts = ds.run_starts("train", c, run)
        if len(starts) == 0:
            run, starts = 1, train_ends
    else:
        starts = train_ends
    net: torch.nn.Module = RunForward(model, run) if run > 1 else model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(net, device_ids=[local_rank] if device.type == "cuda" else None)
    runs_per_batch = max(1, cfg.batch_size // run)
    draw_p = corner_draw_probabilities(ds, starts, run, cfg.corner_weight) if cfg.corner_weight > 0 else None

    per_epoch = min(len(starts) * run, cfg.train_limit) if cfg.train_limit else len(starts) * run
    if run > 1 and not cfg.train_limit:
        per_epoch = len(train_ends)  # an epoch sees about every window once
    steps_per_epoch = math.ceil(math.ceil(per_epoch / world) / (runs_per_batch * run))
    total_steps = cfg.epochs * steps_per_epoch
    if cfg.max_steps:
        total_steps = min(total_steps, cfg.max_steps)
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.optimizer == "adamw":
        opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    else:
        opt = torch.optim.SGD(params, lr=cfg.lr, momentum=0.9, weight_decay=cfg.weight_decay)
    if cfg.schedule == "onecycle":
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(total_steps, 2), pct_start=0.15)
    elif cfg.schedule == "cosine":
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(total_steps, 1))
    else:
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    start_epoch, step, best = 0, 0, math.inf
    mid_epoch: dict | None = None  # where an interrupted epoch stood: its order, batches done, running loss
    if state:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start_epoch, step, best = int(state["epoch"]) + 1, int(state["step"]), float(state["best_val"])
        mid_epoch = state.get("mid_epoch")
        if mid_epoch is not None:
            start_epoch = int(state["epoch"])

    recipe = {
        "recipe": f"{cfg.optimizer} lr={cfg.lr} {cfg.schedule} bs={cfg.batch_size} bf16={cfg.bf16}"
        + (f" corner_weight={cfg.corner_weight:g}" if cfg.corner_weight else ""),
        "dataset": str(ds.manifest.get("name", ds.root.name)),
        "data": " ".join(str(d) for d in cfg.data),
        "tracks": ",".join(sorted({str(m.get("track", "?")) for m in ds.manifest.get("recording_metadata", [])})),
        "looks": ",".join(sorted({str(m.get("looks", "plain")) for m in ds.manifest.get("recording_metadata", [])})),
        "train_windows": len(train_ends),
        "seed": cfg.seed,
        **({"command": cfg.command} if cfg.command else {}),
    }
    model.metadata = metadata.model_copy(update={"training": {**metadata.training, **recipe}})
    log_path = out / "log.csv"
    is_main = rank == 0
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(cfg.model_dump_json(indent=2))
    fields = ["epoch", "step", "lr", "train_loss", "val_loss", "ade", "fde", "steer_rmse", "throttle_rmse",
              "samples_per_s", "elapsed_s"]  # fmt: skip
    writer = None
    if is_main:
        # a run killed before its first row left the header alone (or nothing): start the file over
        new = not (cfg.resume and log_path.is_file() and len(log_path.read_text().splitlines()) > 1)
        fh = log_path.open("a" if not new else "w", newline="")
        writer = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        if new:
            writer.writeheader()
            fh.flush()
    tb = None
    if is_main:
        try:
            from torch.utils.tensorboard import SummaryWriter

            tb = SummaryWriter(str(out / "tb"))
        except Exception:  # tensorboard is optional
            tb = None

    sampler_gen = torch.Generator().manual_seed(cfg.seed)
    progress = None
    if is_main and cfg.progress:
        from tqdm import tqdm

        progress = tqdm(total=total_steps, initial=step, desc=f"train {cfg.model}", unit="step", dynamic_ncols=True)
    # elapsed_s and the throughput count the whole run, the parts before a --resume included
    t0 = time.perf_counter() - float(state.get("elapsed_s", 0.0))
    seen = int(state.get("samples_seen", 0))
    checkpoint_every_s = cfg.checkpoint_minutes * 60.0
    last_save = time.perf_counter()
    history: list[dict] = []
    step_losses: list[float] = []
    mirror_gen = torch.Generator().manual_seed(cfg.seed + 1000 + rank)
    epoch = start_epoch
    net.train()
    for epoch in range(start_epoch, cfg.epochs):
        if step >= total_steps:
            break
        if world > 1:
            from torch.utils.data import DistributedSampler

            sampler = DistributedSampler(range(len(starts)), num_replicas=world, rank=rank, seed=cfg.seed)
            sampler.set_epoch(epoch)
            order = np.fromiter(iter(sampler), dtype=np.int64)
        else:
            order = torch.randperm(len(starts), generator=sampler_gen).numpy()
        if draw_p is not None:  # with replacement, the same draw on every rank, each taking its share
            order = np.random.default_rng([cfg.seed, epoch, 71]).choice(len(starts), size=len(starts), p=draw_p)
            order = order[rank::world]
        order = order[: math.ceil(per_epoch / world / run)]
        running, nb = 0.0, 0
        if mid_epoch is not None and epoch == start_epoch:
            order = np.asarray(mid_epoch["order"], dtype=np.int64)
            running, nb = float(mid_epoch["running"]), int(mid_epoch["nb"])
        for np_batch in _Batches(ds, starts, order[nb * runs_per_batch :], runs_per_batch, c, run):
            if step >= total_steps:
                break
            batch = _to_tensors(np_batch, device)
            if cfg.mirror > 0:  # one flip per run: a run's windows share its frames
                mask = (torch.rand(len(batch["frames"]), generator=mirror_gen) < cfg.mirror).to(device)
                batch = augment.mirror_labels(batch, mask.repeat_interleave(run)) | {
                    "frames": augment.mirror_frames(batch["frames"], mask)
                }
            with _autocast(device, cfg.bf16):
                pred = net(augment.to_model_input(batch["frames"], model.input_mean, model.input_std, cfg.jitter))
            loss, _ = model_loss(metadata.output, pred.float(), batch, metadata.horizon_s)
            if not torch.isfinite(loss):
                raise RuntimeError(f"loss became {float(loss)} at step {step}; lower --lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 5.0)
            opt.step()
            sched.step()
            step += 1
            nb += 1
            running += loss.item()
            step_losses.append(loss.item())
            seen += len(batch["positions"])
            if progress is not None:
                progress.update(1)
                progress.set_postfix(loss=f"{running / nb:.4f}", ep=epoch)
            if checkpoint_every_s and time.perf_counter() - last_save >= checkpoint_every_s and world == 1:
                # an interruption loses at most checkpoint_minutes (a 3D epoch is an hour on a 2-core CPU);
                # nb batches of this epoch's order are done
                save_checkpoint(last_path, model, optimizer=opt.state_dict(), scheduler=sched.state_dict(),
                                epoch=epoch, step=step, best_val=best, elapsed_s=time.perf_counter() - t0,
                                samples_seen=seen, mid_epoch={"order": order.tolist(), "running": running, "nb": nb})  # fmt: skip
                last_save = time.perf_counter()
        elapsed = time.perf_counter() - t0
        row = {"epoch": epoch, "step": step, "lr": sched.get_last_lr()[0], "train_loss": running / max(nb, 1),
               "samples_per_s": seen * world / max(elapsed, 1e-9), "elapsed_s": elapsed}  # fmt: skip
        if is_main:
            row.update({("val_loss" if k == "loss" else k): v for k, v in
                        validate(model, ds, val_ends, device, cfg.batch_size * 2, cfg.bf16).items()})  # fmt: skip
            history.append(row)
            writer.writerow(row)
            fh.flush()
            if tb is not None:
                for k, v in row.items():
                    if k not in ("epoch", "step"):
                        tb.add_scalar(k, v, step)
            score = row.get("val_loss", row["train_loss"])
            if score < best:
                best = score
                save_checkpoint(best_path, model, epoch=epoch, step=step, val=score)
            save_checkpoint(last_path, model, optimizer=opt.state_dict(), scheduler=sched.state_dict(),
                            epoch=epoch, step=step, best_val=best, elapsed_s=elapsed, samples_seen=seen)  # fmt: skip
            last_save = time.perf_counter()
            if progress is not None:
                progress.write(
                    f"epoch {epoch}: train {row['train_loss']:.4f} val {row.get('val_loss', float('nan')):.4f} "
                    + " ".join(f"{k} {row[k]:.3f}" for k in ("ade", "fde", "steer_rmse", "throttle_rmse") if k in row)
                )
        if world > 1:
            import torch.distributed as dist

            dist.barrier()
    if progress is not None:
        progress.close()
    if writer is not None:
        fh.close()
    if tb is not None:
        tb.close()
    elapsed = time.perf_counter() - t0
    summary = {
        "model": cfg.model,
        "steps": step,
        "epochs_done": epoch + 1 - start_epoch,
        "best_val": best,
        "samples_per_s": seen * world / max(elapsed, 1e-9),
        "elapsed_s": elapsed,
        "best": str(best_path),
        "last": str(last_path),
        "history": history,
        "step_losses": step_losses,
    }
    if world > 1:
        import torch.distributed as dist

        dist.destroy_process_group()
    return summary
