"""The 3D branch compiled by inductor with frozen weights: the CPU paths ``compile`` and ``halves``.

Freezing folds batch norm into the convolutions, prepacks the weights once for oneDNN's AMX kernels
(eager reorders them on every call) and fuses the pointwise work: ≈ 1.6× the eager bf16 branch.
Each graph is compiled once for batch 1 with fixed strides (a batch of B windows runs it B times),
so a new number of cars never recompiles mid-run; a compile takes ≈ 5–25 s and inductor caches it
on disk for the next start.
"""

from __future__ import annotations

import copy
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import nn

from inference_server.engine import warnings_as_log
from inference_server.models.layers import VideoEncoder
from inference_server.video_halves import HalfColumnSum, HalvesPlan, combine_halves


def compile_frozen(module: nn.Module, example: torch.Tensor) -> nn.Module:
    """``module`` compiled with frozen weights, compiled now (its first call) on ``example``."""
    import torch._inductor.config as inductor_config

    # the config in force at torch.compile() is the one its compile uses
    with inductor_config.patch(freezing=True), warnings_as_log():
        compiled = torch.compile(module, dynamic=False)
        warm(compiled, example)
    return compiled


def warm(compiled: nn.Module, example: torch.Tensor) -> None:
    """A first call, as served (an inference tensor: its dispatch keys are guarded too). On another
    thread than the compiling one this shows no thread-local state differs (no recompile)."""
    import torch._inductor.config as inductor_config

    # inductor's own imports raise torch.jit deprecation warnings (torch internals, not calls of
    # ours): logged, as for the ONNX exporter
    with inductor_config.patch(freezing=True), torch.inference_mode(), warnings_as_log():
        compiled(example.clone())


def _bf16_batch(frames: torch.Tensor) -> torch.Tensor:
    return frames.to(torch.bfloat16, memory_format=torch.contiguous_format)  # the graphs' strides


def _window_by_window(graph: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The batch-1 ``graph`` on each window of ``x``. The graph is bf16 already and the head's
    autocast state would be a guard failure (a recompile); inference mode is thread-local, so a
    worker thread needs its own."""
    with torch.inference_mode(), torch.autocast(x.device.type, enabled=False):
        return torch.cat([graph(x[i : i + 1]) for i in range(x.shape[0])])


class WindowByWindow(nn.Module):
    """Stands in for the model's 3D branch: the compiled batch-1 graph ``current[0]`` on each window."""

    def __init__(self, current: list[nn.Module]):
        super().__init__()
        self._current = current

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return _window_by_window(self._current[0], _bf16_batch(frames))


class HalvesBranch(nn.Module):
    """Stands in for the model's 3D branch on two cores, one intra-op thread each: a single window as
    two column halves (video_halves.py), the calling thread doing the left one while a worker does
    the right; a batch of windows as two halves of the batch, each window whole."""

    def __init__(self, video: VideoEncoder, plan: HalvesPlan, window: tuple[int, ...]):
        super().__init__()
        self.video, self.plan = video, plan
        self._pool = ThreadPoolExecutor(
            1, thread_name_prefix="deepracing-3d", initializer=torch.set_num_threads, initargs=(1,)
        )
        example = torch.zeros(window, dtype=torch.bfloat16)
        # each graph is compiled (or warmed) on the thread that runs it, so its first real call meets
        # the same thread-local state and never recompiles
        self._left = compile_frozen(HalfColumnSum(video, plan.left_input, plan.left_keep), example)
        self._whole = compile_frozen(video, example)
        self._right = self._pool.submit(
            compile_frozen, HalfColumnSum(video, plan.right_input, plan.right_keep), example
        ).result()
        # the worker's own copy: one compiled graph called from two threads at once ran them in turn
        # (2 windows: 20.3 ms; with a copy each, 12.9 ms)
        self._whole_worker = self._pool.submit(compile_frozen, copy.deepcopy(video), example).result()

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = _bf16_batch(frames)
        if x.shape[0] == 1:
            right = self._pool.submit(_window_by_window, self._right, x)
            left = _window_by_window(self._left, x)
            return combine_halves(self.video, left, right.result(), self.plan)
        k = (x.shape[0] + 1) // 2
        rest = self._pool.submit(_window_by_window, self._whole_worker, x[k:])
        return torch.cat([_window_by_window(self._whole, x[:k]), rest.result()])

    def cleanup(self) -> None:
        self._pool.shutdown(wait=False)
