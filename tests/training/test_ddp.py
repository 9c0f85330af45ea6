"""Training across processes: `torchrun --nproc-per-node 2 -m launcher.main train` (DDP over gloo on the CPU).

The exact check of the gradient averaging: the models have BatchNorm, so 2 ranks × batch b and one
process × batch 2b normalise over different batches and need not agree. Instead the dataset holds
exactly one training window: DistributedSampler pads it to one copy per rank, so both ranks step
on the same window, and DDP's averaged gradient (g + g) / 2 must equal the single process's g on
that window with batch 1, while a summed one would be 2g. One SGD step (no momentum history, no
weight decay, constant lr) moves each weight by -lr·g, so the two saved models (rank 0 writes the
checkpoint) agree to float tolerance; the test checks that |g| < 4.9, below the clipping norm (5),
where a summed 2g would have moved the weights by min(2|g|, 5)·lr instead. Rank 1's weights are not
read back (train() keeps its model to itself): that DDP keeps the ranks equal is torch's guarantee.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from inference_server.models.base import read_checkpoint
from inference_server.models.registry import build_model
from training.dataset import synthetic_dataset

ROOT = Path(__file__).resolve().parents[2]
LR = 0.05
# PilotNet (steer/throttle in [-1, 1], one frame per window): a gradient small enough to stay below the
# clipping norm; the Bézier models' loss holds velocities of 30-45 m/s, whose gradient is always clipped
MODEL = "pilotnet"


def _train_args(data: Path, out: Path) -> list[str]:
    return ["train", MODEL, "--data", str(data), "--out", str(out), "--epochs", "1", "--max-steps", "1",
            "--batch-size", "1", "--optimizer", "sgd", "--lr", str(LR), "--weight-decay", "0", "--schedule",
            "constant", "--mirror", "0", "--jitter", "0", "--threads", "1", "--no-progress", "--seed", "3"]  # fmt: skip


def _env() -> dict[str, str]:
    return {**os.environ, "GLOO_SOCKET_IFNAME": "lo", "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}


def _weights(path: Path) -> dict[str, torch.Tensor]:
    payload, _ = read_checkpoint(path)
    return {k: v.float() for k, v in payload["state_dict"].items() if v.is_floating_point()}


def test_two_ranks_average_the_gradient_and_save_the_single_process_step(tmp_path):
    # 2 recordings of 1 frame: recording 0 trains (one window), recording 1 validates
    data = synthetic_dataset(tmp_path / "ds", num_recordings=2, frames_per_recording=1, seed=1)
    ddp, single = tmp_path / "ddp", tmp_path / "single"
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    run = subprocess.run(
        [*torchrun, "-m", "launcher.main", *_train_args(data, ddp)],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]  # torchrun: 0 only if both ranks exit 0
    one = subprocess.run(
        [sys.executable, "-m", "launcher.main", *_train_args(data, single)],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert one.returncode == 0, one.stdout[-3000:] + one.stderr[-3000:]

    got, want = _weights(ddp / "last.pt"), _weights(single / "last.pt")
    assert got.keys() == want.keys()
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=1e-5, atol=1e-6, msg=lambda m, k=k: f"{k}: {m}")
    # the starting weights: rank 0's (seed 3 + rank 0), which DDP broadcasts to rank 1 — rebuilt here
    _, meta = read_checkpoint(single / "last.pt")
    torch.manual_seed(3)
    start = {k: v for k, v in build_model(meta).state_dict().items() if v.is_floating_point()}
    step = torch.cat([(want[k] - start[k]).flatten() for k in start if "running" not in k and "num_batches" not in k])
    assert step.abs().max() > 0  # the step moved the weights
    # |Δ| / lr is the gradient's norm (after clipping at 5): below 5, a summed 2g would have moved them differently
    assert step.norm() / LR < 4.9, float(step.norm() / LR)
    print(f"\nddp: 2 ranks = 1 process after one SGD step; gradient norm {float(step.norm() / LR):.3f}")
