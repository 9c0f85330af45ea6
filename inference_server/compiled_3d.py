"""The 3D branch compiled by inductor with frozen weights: the CPU paths ``compile`` and ``halves``.

Freezing folds batch norm into the convolutions, prepacks the weights once for oneDNN's AMX kernels
(eager reorders them on every call) and fuses the pointwise work: ≈ 1.6× the eager bf16 branch.
Each graph is compiled once for batch 1 with fixed strides (a batch of B windows runs it B times),
so a new number of cars never recompiles mid-run; a compile takes ≈ 5–25 s and inductor caches it
on disk for the next start.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import nn

from inference_server.engine import warnings_as_log
from inference_server.models.layers import VideoEncoder
from inference_server.video_halves import HalfColumnSum, HalvesPlan, combine_halves

log = logging.getLogger("deepracing.server")


def compile_frozen(module: nn.Module, example: torch.Tensor) -> nn.Module:
    """``module`` compiled with frozen weights, compiled now (its first call) on ``example``."""
    import torch._inductor.config as inductor_config

    # the config in force at torch.compile() is the one its compile uses; inductor's own imports raise
    # torch.jit deprecation warnings (torch internals, not calls of ours): logged, as for the exporter
    with inductor_config.patch(freezing=True), torch.inference_mode(), warnings_as_log():
        compiled = torch.compile(module, dynamic=False)
        compiled(example.clone())  # an inference tensor, as served: its dispatch keys are guarded too
    return compiled


def _bf16_batch(frames: torch.Tensor) -> torch.Tensor:
    return frames.to(torch.bfloat16, memory_format=torch.contiguous_format)  # the graphs' strides


class WindowByWindow(nn.Module):
    """Stands in for the model's 3D branch: the compiled batch-1 graph ``current[0]`` on each window."""

    def __init__(self, current: list[nn.Module]):
        super().__init__()
        self._current = current

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = _bf16_batch(frames)
        # the graph is bf16 already; the head's autocast state would be a guard failure (a recompile)
        with torch.autocast(x.device.type, enabled=False):
            return torch.cat([self._current[0](x[i : i + 1]) for i in range(x.shape[0])])


class HalvesBranch(nn.Module):
    """Stands in for the model's 3D branch: the left column half on the calling thread, the right one
    on a worker thread at the same time, one intra-op thread each (see video_halves.py)."""

    def __init__(self, video: VideoEncoder, plan: HalvesPlan, window: tuple[int, ...]):
        super().__init__()
        self.video, self.plan = video, plan
        self._pool = ThreadPoolExecutor(
            1, thread_name_prefix="deepracing-3d-right", initializer=torch.set_num_threads, initargs=(1,)
        )
        example = torch.zeros(window, dtype=torch.bfloat16)
        # each half is compiled on the thread that runs it, so its first real call meets the same state
        self._left = compile_frozen(HalfColumnSum(video, plan.left_input, plan.left_keep), example)
        self._right = self._pool.submit(
            compile_frozen, HalfColumnSum(video, plan.right_input, plan.right_keep), example
        ).result()

    def _rights(self, x: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return torch.cat([self._right(x[i : i + 1]) for i in range(x.shape[0])])

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = _bf16_batch(frames)
        with torch.autocast(x.device.type, enabled=False):
            right = self._pool.submit(self._rights, x)
            left = torch.cat([self._left(x[i : i + 1]) for i in range(x.shape[0])])
            right_sums = right.result()
        return combine_halves(self.video, left, right_sums, self.plan)

    def cleanup(self) -> None:
        self._pool.shutdown(wait=False)
