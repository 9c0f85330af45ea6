"""The 3D branch compiled by inductor with frozen weights: the CPU paths ``compile`` and ``halves``
(and their int8 variants, whose convolutions come from quantized_3d.py), and ``compile-fp32`` for
CPUs without bf16 or int8 dot products.

Freezing folds batch norm into the convolutions, prepacks the weights once for oneDNN's AMX kernels
(eager reorders them on every call) and fuses the pointwise work: ≈ 1.6× the eager bf16 branch.
Each graph is compiled once for batch 1 with fixed strides (a batch of B windows runs it B times),
so a new number of cars never recompiles mid-run; a compile takes ≈ 5–25 s and inductor caches it
on disk for the next start.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import nn

from inference_server.build_warnings import warnings_as_log
from inference_server.models.layers import VideoEncoder
from inference_server.video_halves import HalfColumnSum, HalvesPlan, combine_halves

# freezing: batch norm folded, weights prepacked. cpp_wrapper: the whole graph is one C++ call that
# releases the GIL; a Python-wrapped graph holds it in every fused kernel, so two cores' graphs (and
# the Zenoh callbacks) took turns: 4 cars with the 3D model 29.3 → 35.7 Hz per car
_INDUCTOR = {"freezing": True, "cpp_wrapper": True}


def compile_frozen(module: nn.Module, example: torch.Tensor) -> nn.Module:
    """``module`` compiled with frozen weights, compiled now (its first call) on ``example``."""
    import torch._inductor.config as inductor_config

    # the config in force at torch.compile() is the one its compile uses
    with inductor_config.patch(**_INDUCTOR), warnings_as_log():
        compiled = torch.compile(module, dynamic=False)
        # every graph is one more cache entry on the same forward(): up to a dozen with every path built
        with torch._dynamo.config.patch(recompile_limit=64):
            warm(compiled, example)
    return compiled


def warm(compiled: nn.Module, example: torch.Tensor) -> None:
    """A first call, as served (an inference tensor: its dispatch keys are guarded too). On another
    thread than the compiling one this shows no thread-local state differs (no recompile)."""
    import torch._inductor.config as inductor_config

    # inductor's own imports raise torch.jit deprecation warnings (torch internals, not calls of
    # ours): logged, as for the ONNX exporter
    with inductor_config.patch(**_INDUCTOR), torch.inference_mode(), warnings_as_log():
        compiled(example.clone())


# the branch's convolutions for an input of a given shape (B, 3, C, H, W): the int8 ones are built per shape
ConvsFor = Callable[[tuple[int, ...]], nn.Module]


def same_convs(video: VideoEncoder) -> ConvsFor:
    """The branch's own convolutions, whatever the shape (one copy per graph)."""
    return lambda shape: copy.deepcopy(video.convs)


def _conv_input(window: tuple[int, ...], columns: tuple[int, int] | None = None) -> tuple[int, ...]:
    b, c, channels, h, w = window
    return (b, channels, c, h, w if columns is None else columns[1] - columns[0])


def whole_branch(video: VideoEncoder, convs_for: ConvsFor, window: tuple[int, ...]) -> VideoEncoder:
    """A copy of the branch for whole windows of shape ``window`` (1, C, 3, H, W)."""
    branch = copy.deepcopy(video)
    branch.convs = convs_for(_conv_input(window))
    return branch


def _graph_batch(frames: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return frames.to(dtype, memory_format=torch.contiguous_format)  # the graphs' dtype and strides


def _window_by_window(graph: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The batch-1 ``graph`` on each window of ``x``. The graph has its dtype already and the head's
    autocast state would be a guard failure (a recompile); inference mode is thread-local, so a
    worker thread needs its own."""
    with torch.inference_mode(), torch.autocast(x.device.type, enabled=False):
        return torch.cat([graph(x[i : i + 1]) for i in range(x.shape[0])])


class WindowByWindow(nn.Module):
    """Stands in for the model's 3D branch: the compiled batch-1 graph ``current[0]`` on each window
    (a list, not a submodule: ``compile`` swaps in the graph of the current thread count)."""

    def __init__(self, current: list[nn.Module], dtype: torch.dtype = torch.bfloat16):
        super().__init__()
        self._current, self._dtype = current, dtype

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return _window_by_window(self._current[0], _graph_batch(frames, self._dtype))


class SecondCore:
    """A worker thread with one intra-op thread and its own whole-window graph of the branch: the
    second core of the two-core paths. A batch of frames or windows is split between it and the
    calling thread as whole computations (``split_batch``), so they meet once, not at every op."""

    def __init__(
        self, video: VideoEncoder, convs_for: ConvsFor, window: tuple[int, ...], dtype: torch.dtype = torch.bfloat16
    ):
        self.dtype = dtype
        self.pool = ThreadPoolExecutor(
            1, thread_name_prefix="deepracing-3d", initializer=torch.set_num_threads, initargs=(1,)
        )
        # its own copy, compiled on its thread: one compiled graph called from two threads at once ran
        # them in turn (2 windows: 20.3 ms; with a copy each, 12.9 ms)
        example = torch.zeros(window, dtype=dtype)
        self.whole = self.pool.submit(compile_frozen, whole_branch(video, convs_for, window), example).result()

    def cleanup(self) -> None:
        self.pool.shutdown(wait=False)


def split_batch(core: SecondCore, main: Callable, other: Callable, *batches: torch.Tensor) -> torch.Tensor:
    """``main`` on the first half of the batch here while ``other`` does the rest on ``core``; one
    meeting at the end. Inference mode is thread-local: the worker enters its own."""
    n = batches[0].shape[0]
    if n < 2:
        return main(*batches)
    k = (n + 1) // 2

    def rest() -> torch.Tensor:
        with torch.inference_mode():
            return other(*(b[k:] for b in batches))

    later = core.pool.submit(rest)
    first = main(*(b[:k] for b in batches))
    return torch.cat([first, later.result()])


class HalvesBranch(nn.Module):
    """Stands in for the model's 3D branch for ``halves``: each window as two column halves
    (video_halves.py), the calling thread doing the left one while ``core`` does the right. Only for
    one window at a time: the engine splits a batch between the two cores as whole windows."""

    def __init__(
        self, video: VideoEncoder, plan: HalvesPlan, window: tuple[int, ...], convs_for: ConvsFor, core: SecondCore
    ):
        super().__init__()
        self.video, self.plan, self._core = video, plan, core
        example = torch.zeros(window, dtype=torch.bfloat16)

        def half(columns: tuple[int, int], keep: tuple[int, int]) -> HalfColumnSum:
            return HalfColumnSum(convs_for(_conv_input(window, columns)), columns, keep)

        # each graph is compiled (or warmed) on the thread that runs it, so its first real call meets
        # the same thread-local state and never recompiles
        self._left = compile_frozen(half(plan.left_input, plan.left_keep), example)
        self._right = core.pool.submit(compile_frozen, half(plan.right_input, plan.right_keep), example).result()

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = _graph_batch(frames, torch.bfloat16)
        sums = []
        for i in range(x.shape[0]):
            right = self._core.pool.submit(_window_by_window, self._right, x[i : i + 1])
            left = _window_by_window(self._left, x[i : i + 1])
            sums.append((left, right.result()))
        return torch.cat([combine_halves(self.video, left, right, self.plan) for left, right in sums])
