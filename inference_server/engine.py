"""The model on its device behind one small interface: preprocess, encode one frame at a time, run the head.

Several execution paths ("accel") compute the same function: eager fp32, bf16 autocast (worth it for
the 3D-conv models on CPU), bf16 with the 3D branch compiled by inductor (``compile``; ``halves``:
one window as two column halves on two cores), the same with the branch's big convolutions in int8
(``compile-int8``, ``halves-int8``), the branch compiled in fp32 (``compile-fp32``) and onnxruntime.
A path is offered only where this CPU runs it right (cpu_support.py: no bf16 below AVX-512, no int8
without VNNI/AMX); ``auto`` builds each offered candidate, drops any whose output on a dummy window
strays from eager fp32, times the rest and keeps the fastest, so the default is the fastest
*correct* path on this machine.
"""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import logging
import os
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from inference_server.build_warnings import warnings_as_log
from inference_server.compiled_3d import (
    HalvesBranch,
    SecondCore,
    WindowByWindow,
    compile_frozen,
    same_convs,
    split_batch,
    whole_branch,
)
from inference_server.cpu_support import cpu_support
from inference_server.models.base import DrivingModel, ModelMetadata
from inference_server.quantized_3d import int8_convs
from inference_server.video_halves import plan_halves
from protocol.errors import UsageError

log = logging.getLogger("deepracing.server")

# the relative error against eager fp32 at which start-up rejects a path (bf16 keeps 8 mantissa bits)
TOLERANCE = {
    "eager": 0.0,
    "onnx": 1e-3,
    "bf16": 5e-2,
    "compile": 5e-2,
    "halves": 5e-2,
    "compile-int8": 5e-2,
    "halves-int8": 5e-2,
    "compile-fp32": 1e-3,
}


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"device {device!r} asked for but CUDA is not available here (use --device cpu or auto)")
    return torch.device(device)


def configure_threads(threads: int, interop_threads: int = 1) -> int:
    """Intra-op threads: ``threads``, else min(cores, 4), but 1 on a host of 2 cores or fewer.

    There the server's own Zenoh threads (and usually the game or the agent) share the cores, and a
    descheduled intra-op thread stalls every barrier: with two, 4 cars of the 3D model got 20.0 Hz
    per car against 38.0 Hz on one thread per core with the batch split between the cores, and a
    single car's step took 19 ms in the loop against 9.3 ms alone. The second core is used without
    barriers instead (``Engine._with_second_core``, ``halves``)."""
    cores = os.cpu_count() or 1
    n = threads or (1 if cores <= 2 else min(cores, 4))
    torch.set_num_threads(n)
    with contextlib.suppress(RuntimeError):  # only settable before the first parallel region
        torch.set_num_interop_threads(interop_threads)
    return n


@dataclass
class _Path:
    name: str
    encode: Callable[[torch.Tensor], torch.Tensor]
    head: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    cleanup: list = field(default_factory=list)
    set_threads: Callable[[int], None] = torch.set_num_threads
    threads: tuple[int, ...] | None = None  # the intra-op thread counts it runs with; None = any


class _EncodeWrap(nn.Module):
    def __init__(self, model: DrivingModel):
        super().__init__()
        self.m = model
        # the ONNX exporter puts a module back in its own mode after the export, and a new module is in
        # training mode: that flipped the served model's batch norm into training (batch statistics)
        self.eval()

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.m.encode_frames(frames)


class _HeadWrap(nn.Module):
    def __init__(self, model: DrivingModel):
        super().__init__()
        self.m = model
        self.eval()  # see _EncodeWrap

    def forward(self, features: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        return self.m.head(features, frames)


class Engine:
    """One loaded model; thread-safe (calls are serialised by ``lock``)."""

    def __init__(
        self, model: DrivingModel, device: str = "auto", accel: str = "auto", threads: int = 0, interop_threads: int = 1
    ):
        self.device = resolve_device(device)
        self.threads = (
            configure_threads(threads, interop_threads) if self.device.type == "cpu" else torch.get_num_threads()
        )
        self.model = model.to(self.device).eval()
        self.metadata: ModelMetadata = model.metadata
        self.context = self.metadata.context_length
        self.shape = (self.metadata.image_height, self.metadata.image_width, 3)
        self.lock = threading.RLock()
        self.requested_accel = accel
        self.path_timings_ms: dict[str, float] = {}
        self.rejected: dict[str, str] = {}
        self._builders: dict[str, Callable[[], _Path]] = {
            "bf16": self._bf16,
            "compile": self._compile,
            "halves": self._halves,
            "compile-int8": lambda: self._compile(int8=True),
            "halves-int8": lambda: self._halves(int8=True),
            "compile-fp32": lambda: self._compile(fp32=True),
            "onnx": self._onnx,
        }
        self._paths: dict[str, _Path] = {"eager": self._eager()}
        self.path = self._paths["eager"]
        self.feature_dim = int(self.encode(self.dummy_frames(1)).shape[-1])
        # auto threads: on a host shared with other busy processes (the demo's simulator and agent, other
        # users) 2+ intra-op threads can be far slower than one (a descheduled thread stalls every barrier)
        self._may_use_two_cores = threads != 1 and (os.cpu_count() or 1) >= 2
        self._thread_options = [self.threads] + (
            [1] if threads == 0 and self.device.type == "cpu" and self.threads > 1 else []
        )
        self._select(accel)

    # ----------------------------------------------------------------- paths
    def _eager(self) -> _Path:
        return _Path("eager", self.model.encode_frames, self.model.head)

    def _bf16(self) -> _Path:
        for m in self.model.modules():
            if isinstance(m, nn.Conv3d):
                # oneDNN's bf16 conv3d is ~1.5x faster on channels-last weights (same values, other layout)
                m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last_3d)
        return self._autocast_path("bf16", self.model)

    def _autocast_path(self, name: str, model: DrivingModel, **kw) -> _Path:
        dev = self.device.type

        def encode(x: torch.Tensor) -> torch.Tensor:
            with torch.autocast(dev, dtype=torch.bfloat16):
                return model.encode_frames(x)

        def head(f: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
            with torch.autocast(dev, dtype=torch.bfloat16):
                return model.head(f, x).float()

        # bf16 features are cached as they come; the head autocasts anyway
        return _Path(name, encode, head, **kw)

    def _path_of(self, name: str, model: DrivingModel, dtype: torch.dtype, **kw) -> _Path:
        """``model`` served in ``dtype``: autocast for bf16, as it is for fp32."""
        if dtype == torch.bfloat16:
            return self._autocast_path(name, model, **kw)
        return _Path(name, model.encode_frames, lambda f, x: model.head(f, x).float(), **kw)

    def _video_branch(self) -> nn.Module:
        video = getattr(self.model, "video", None)
        if video is None:
            raise ValueError("only a 3D-conv model has a branch worth compiling")
        if self.device.type != "cpu":
            raise ValueError("the compiled 3D branch is built for the CPU here")
        return video

    def _window(self) -> tuple[int, ...]:
        return (1, self.context, 3, *self.shape[:2])

    def _convs_for(self, video: nn.Module, int8: bool):
        """Where the compiled graphs take the 3D branch's convolutions from: bf16 copies, or int8 ones
        quantised from the float32 model (quantized_3d.py)."""
        if not int8:
            return same_convs(video)
        fp32_convs = self._video_branch().convs
        return lambda shape: int8_convs(fp32_convs, shape)

    def _compile(self, int8: bool = False, fp32: bool = False) -> _Path:
        """bf16 autocast with the 3D branch compiled (compiled_3d.py), its big convolutions in int8 if
        asked, or all of it in fp32 (``fp32``: for CPUs without bf16 kernels). Inductor bakes the
        thread count into its kernels: one compile per thread count. At one intra-op thread, where two
        cores are allowed, a batch is split with a second core."""
        self._video_branch()
        dtype = torch.float32 if fp32 else torch.bfloat16
        model = copy.deepcopy(self.model).to(dtype)  # autocast then has no weights to cast per call
        worker_model = copy.deepcopy(model) if self._may_use_two_cores else None
        video = model.video
        convs_for = self._convs_for(video, int8)
        branches: dict[int, nn.Module] = {}
        current: list[nn.Module] = []

        def set_threads(k: int) -> None:
            torch.set_num_threads(k)
            if k not in branches:
                log.info("compiling the 3D branch for %d thread(s) (≈ 5–25 s; cached on disk after)", k)
                example = torch.zeros(self._window(), dtype=dtype)
                branches[k] = compile_frozen(whole_branch(video, convs_for, self._window()), example)
            current[:] = [branches[k]]

        set_threads(torch.get_num_threads())
        model.video = WindowByWindow(current, dtype)
        name = "compile-fp32" if fp32 else "compile-int8" if int8 else "compile"
        main = self._path_of(name, model, dtype, set_threads=set_threads)
        if worker_model is None:
            return main
        return self._with_second_core(main, worker_model, SecondCore(video, convs_for, self._window(), dtype))

    def _with_second_core(self, main: _Path, worker_model: DrivingModel, core, single: _Path | None = None) -> _Path:
        """``main`` with batches (several cars' frames or windows) split with a second core: the worker
        thread runs whole encodes and heads on its own copy of the model, so the two meet once.
        ``single``, if given, runs a head of one window (``halves``: that window split by columns)."""
        worker_model.video = WindowByWindow([core.whole], core.dtype)
        other = self._path_of(main.name, worker_model, core.dtype)

        def encode(x: torch.Tensor) -> torch.Tensor:
            if torch.get_num_threads() > 1:  # intra-op threads share the batch already
                return main.encode(x)
            return split_batch(core, main.encode, other.encode, x)

        def head(f: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
            if single is not None and x.shape[0] == 1:
                return single.head(f, x)
            if torch.get_num_threads() > 1:
                return main.head(f, x)
            return split_batch(core, main.head, other.head, f, x)

        return _Path(
            main.name, encode, head, cleanup=[*main.cleanup, core], set_threads=main.set_threads, threads=main.threads
        )

    def _halves(self, int8: bool = False) -> _Path:
        """As ``compile``, on two cores with one intra-op thread each: one window as two exact column
        halves (video_halves.py, compiled_3d.HalvesBranch), a batch split between the two cores."""
        self._video_branch()
        if (os.cpu_count() or 1) < 2:
            raise ValueError("two column halves need two cores")
        log.info("compiling the 3D branch as two column halves (≈ 10–40 s; cached on disk after)")
        torch.set_num_threads(1)  # inductor bakes the thread count in: each half's graph is single-threaded
        model = copy.deepcopy(self.model).to(torch.bfloat16)
        whole_model, worker_model = copy.deepcopy(model), copy.deepcopy(model)
        video = model.video
        convs_for = self._convs_for(video, int8)
        core = SecondCore(video, convs_for, self._window())
        model.video = HalvesBranch(video, plan_halves(video, self.shape[1]), self._window(), convs_for, core)
        example = torch.zeros(self._window(), dtype=torch.bfloat16)
        whole_model.video = WindowByWindow([compile_frozen(whole_branch(video, convs_for, self._window()), example)])
        name = "halves-int8" if int8 else "halves"
        halves = self._autocast_path(name, model)
        main = self._autocast_path(name, whole_model, threads=(1,))
        return self._with_second_core(main, worker_model, core, single=halves)

    def _onnx(self) -> _Path:
        import onnxruntime as ort

        tmp = tempfile.TemporaryDirectory(prefix="deepracing-onnx-")
        x = self.dummy_frames(2)
        f = self.model.encode_frames(x)
        win = self.dummy_frames(2 * self.context).view(2, self.context, *x.shape[1:])
        feats = f.new_zeros(2, self.context, f.shape[-1])
        enc_path, head_path = Path(tmp.name) / "encoder.onnx", Path(tmp.name) / "head.onnx"
        with warnings_as_log():
            torch.onnx.export(
                _EncodeWrap(self.model),
                (x,),
                enc_path,
                input_names=["frames"],
                output_names=["f"],
                dynamic_axes={"frames": {0: "n"}, "f": {0: "n"}},
                dynamo=False,
            )
            torch.onnx.export(
                _HeadWrap(self.model),
                (feats, win),
                head_path,
                input_names=["features", "frames"],
                output_names=["out"],
                dynamic_axes={"features": {0: "b"}, "frames": {0: "b"}, "out": {0: "b"}},
                dynamo=False,
            )
        sessions: dict[int, tuple] = {}
        current: list = []

        def set_threads(k: int) -> None:
            if k not in sessions:
                opts = ort.SessionOptions()
                opts.intra_op_num_threads = k
                opts.inter_op_num_threads = 1
                # spinning workers would keep a core busy between frames on a 2-core host
                opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
                providers = ["CPUExecutionProvider"]
                enc_s = ort.InferenceSession(str(enc_path), opts, providers=providers)
                head_s = ort.InferenceSession(str(head_path), opts, providers=providers)
                # the exporter drops unused inputs (no 3D conv: the head never reads the frames)
                sessions[k] = (enc_s, head_s, {i.name for i in head_s.get_inputs()})
            current[:] = sessions[k]

        set_threads(self.threads)

        def encode(t: torch.Tensor) -> torch.Tensor:
            return torch.from_numpy(current[0].run(None, {"frames": t.numpy()})[0])

        def head(ft: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
            feed = {"features": ft.float().numpy(), "frames": w.numpy()}
            return torch.from_numpy(current[1].run(None, {k: v for k, v in feed.items() if k in current[2]})[0])

        return _Path("onnx", encode, head, cleanup=[tmp], set_threads=set_threads)

    def _candidates(self, accel: str) -> list[str]:
        """The paths to build: ``accel`` itself, or for ``auto`` those worth trying that this CPU offers
        (the others are recorded in ``rejected`` with the CPU's reason, one log line each)."""
        if accel != "auto":
            reason = self._refusal(accel)
            if reason is not None:
                raise UsageError(f"--accel {accel} is not offered on this CPU: {reason}")
            return [accel]
        names = ["eager", "bf16"]
        if getattr(self.model, "video", None) is not None and self.device.type == "cpu":  # the paper's 3D branch
            layouts = ["compile"] + (["halves"] if self._may_use_two_cores else [])  # --threads 1: one core
            # with int8 dot products (VNNI, AMX) the int8 twin of a layout is the faster one (one core:
            # 7.0 vs 10.9 ms a window); the bf16 one is built only if the int8 one is rejected. Without
            # bf16 kernels (AVX2 only) onnxruntime is the fastest fp32 path: compile-fp32 measured
            # 458 ms a window against onnx 388 and eager 450 ms on a loaded AVX2 EPYC core, and its
            # compile adds ≈ 60 s to the start, so it is built only when asked for.
            names += [f"{n}-int8" for n in layouts] + ([] if _fast_int8() else layouts)
        if self.device.type == "cpu":
            names.append("onnx")
        offered = []
        for name in names:
            reason = self._refusal(name)
            if reason is None:
                offered.append(name)
            else:
                self.rejected[name] = reason
                log.info("inference path %s not offered: %s", name, reason)
        return offered

    def _refusal(self, name: str) -> str | None:
        """Why this CPU cannot run ``name`` right (cpu_support.py), or None; a GPU decides for itself."""
        if self.device.type != "cpu":
            return None
        if name == "onnx" and importlib.util.find_spec("onnxruntime") is None:
            return "onnx needs onnxruntime (pip install onnxruntime)"
        return cpu_support().refusal(name)

    def _select(self, accel: str) -> None:
        """Build, check against eager fp32 and time each candidate; keep the fastest correct one."""
        with torch.inference_mode():
            feats_in = torch.randn(2, self.context, self.feature_dim, device=self.device) * 0.1
            win = self.dummy_frames(2 * self.context).view(2, self.context, 3, *self.shape[:2])
            ref_f = self.model.encode_frames(win[0])
            ref = self.model.head(feats_in, win)
        ok: dict[str, _Path] = {}
        names = self._candidates(accel)
        for name in names:
            if name == "onnx" and self.device.type != "cpu":
                self.rejected[name] = "onnxruntime path is CPU only here"
                continue
            try:
                with torch.no_grad():
                    p = self._paths.get(name) or self._builders[name]()
                with torch.inference_mode():
                    out = p.head(feats_in, win).float()
                    f = p.encode(win[0]).float()
                err = max(_rel_err(out, ref), _rel_err(f, ref_f))
                if not torch.isfinite(out).all() or err > TOLERANCE[name]:
                    self.rejected[name] = f"output differs from eager fp32 by {err:.2e} (limit {TOLERANCE[name]:.0e})"
                    for c in p.cleanup:
                        c.cleanup()
                else:
                    ok[name] = p
            except Exception as exc:  # a path that cannot be built here is skipped, with the reason kept
                self.rejected[name] = f"{type(exc).__name__}: {exc}"
                log.warning("inference path %s could not be built: %s", name, self.rejected[name].splitlines()[0])
                if accel != "auto":
                    raise UsageError(f"--accel {name} does not work for this model here: {exc}") from exc
            twin = name.removesuffix("-int8")
            if accel == "auto" and name in self.rejected and twin not in (name, *names) and not self._refusal(twin):
                names.append(twin)  # the int8 twin was rejected: the bf16 layout after all
        if accel != "auto" and accel not in ok:
            raise UsageError(f"--accel {accel} is not usable for this model: {self.rejected.get(accel)}")
        combos = {(n, k): p for n, p in ok.items() for k in (p.threads or self._thread_options)}
        timings = self._time_paths(combos) if len(combos) > 1 else dict.fromkeys(combos, float("nan"))
        best, k = min(timings, key=timings.get) if len(combos) > 1 else next(iter(combos), ("eager", self.threads))
        self.path_timings_ms = {f"{n}@{t}" if len(self._thread_options) > 1 else n: v for (n, t), v in timings.items()}
        self._paths.update(ok)
        self.path = self._paths[best]
        self.path.set_threads(k)
        if self.device.type == "cpu":
            torch.set_num_threads(k)
            self.threads = k
        for name, p in list(self._paths.items()):
            if p is not self.path and name != "eager":
                for c in p.cleanup:
                    c.cleanup()
                del self._paths[name]

    def _time_paths(self, paths: dict, rounds: int = 9) -> dict:
        """Median time of one serving step (encode one frame + head) per path, measured round-robin so a
        load spike from other processes hits every candidate alike."""
        one = self.dummy_frames(1)
        win = self.dummy_frames(self.context).view(1, self.context, 3, *self.shape[:2])
        times: dict = {n: [] for n in paths}
        with torch.inference_mode():
            feats = {n: p.encode(win[0]).view(1, self.context, -1) for n, p in paths.items()}
            live = dict(paths)
            for r in range(rounds + 2):
                for n, p in live.items():
                    if isinstance(n, tuple):  # (path, threads)
                        p.set_threads(n[1])
                    t0 = time.perf_counter()
                    p.encode(one)
                    self._sync(p.head(feats[n], win))
                    if r >= 2:
                        times[n].append(time.perf_counter() - t0)
                if r == 4 and len(live) > 1:  # drop clear losers early: start-up time matters on a busy box
                    best = min(float(np.median(times[n])) for n in live)
                    live = {n: p for n, p in live.items() if float(np.median(times[n])) <= 2.0 * best}
        return {n: float(np.median(v) * 1e3) for n, v in times.items()}

    # ----------------------------------------------------------------- calls
    @property
    def accel(self) -> str:
        return self.path.name

    def dummy_frames(self, n: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(n)
        img = torch.randint(0, 256, (1, n, *self.shape), dtype=torch.uint8, generator=g)
        return self.model.normalise(img.to(self.device))[0]

    def _sync(self, t: torch.Tensor) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def preprocess(self, images: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 RGB → (N, 3, H, W) normalised on the device (converted to float once, here)."""
        t = torch.from_numpy(np.ascontiguousarray(images))
        if self.device.type == "cuda":
            t = t.pin_memory().to(self.device, non_blocking=True)
        return self.model.normalise(t.unsqueeze(0))[0]

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        with self.lock, torch.inference_mode():
            return self.path.encode(frames)

    def head(self, features: torch.Tensor, frames: torch.Tensor) -> np.ndarray:
        """(B, C, F), (B, C, 3, H, W) → the model's output as float32 numpy on the host."""
        with self.lock, torch.inference_mode():
            return self.path.head(features, frames).float().cpu().numpy()

    def predict_window(self, images: np.ndarray) -> np.ndarray:
        """Request–reply: (B, C, H, W, 3) uint8 windows → outputs, with no cache involved."""
        b, c = images.shape[:2]
        x = self.preprocess(images.reshape(b * c, *images.shape[2:]))
        with self.lock, torch.inference_mode():
            feats = self.path.encode(x).view(b, c, -1)
            return self.path.head(feats, x.view(b, c, *x.shape[1:])).float().cpu().numpy()

    def warmup(self, iters: int) -> float:
        """Run the serving path ``iters`` times (allocators, caches, lazy kernels); returns the last time (ms)."""
        ms = 0.0
        win = self.dummy_frames(self.context).view(1, self.context, 3, *self.shape[:2])
        for _ in range(iters):
            t0 = time.perf_counter()
            feats = self.encode(win[0]).view(1, self.context, -1)
            self.head(feats, win)
            ms = (time.perf_counter() - t0) * 1e3
        return ms

    def describe(self) -> dict:
        return {
            "device": str(self.device),
            "accel": self.accel,
            "threads": self.threads,
            "candidates_ms": {k: round(v, 3) for k, v in self.path_timings_ms.items()},
            "rejected": self.rejected,
        }


def _fast_int8() -> bool:
    """Whether oneDNN may use int8 dot-product instructions (VNNI or AMX) here."""
    return cpu_support().has("vnni")


def _rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.float().cpu(), b.float().cpu()
    return float((a - b).abs().max() / (b.abs().max() + 1e-3))
