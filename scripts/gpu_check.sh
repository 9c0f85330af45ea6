#!/usr/bin/env bash
# The GPU box's first run: install, serve on CUDA, measure. Run from anywhere on a machine with an
# NVIDIA GPU:  bash scripts/gpu_check.sh     (about 5 minutes after the install)
#
#  1. no GPU (nvidia-smi missing or failing) → one line saying so, exit 3, nothing installed;
#  2. scripts/setup.sh (it installs the CUDA build of torch when nvidia-smi finds a GPU); torch must
#     then see CUDA (else exit 4);
#  3. benchmarks/bench_loop.py for the Bézier predictor with the 3D conv (simulator → agent → server
#     on CUDA → controller → joystick): p50/p99 frame → command applied;
#  4. one server on CUDA, 60 Hz frames for 1, 4, 8, 16, 32, 64 cars until a car falls below 30 Hz:
#     capture → prediction p50/p99 and the most cars per GPU at ≥ 30 Hz each.
#
# The server runs --accel eager by default (plain fp32 PyTorch on CUDA, what torch guarantees; the
# CPU-tuned paths are unmeasured on CUDA): GPU_CHECK_ACCEL=auto to try the others. Goal: p99 ≤ 5 ms
# capture → prediction for one car. Environment: GPU_CHECK_ACCEL, GPU_CHECK_SECONDS (per step, 10),
# GPU_CHECK_SKIP_SETUP=1 (an installed .venv).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v nvidia-smi >/dev/null 2>&1; then
  echo "gpu_check: no NVIDIA GPU here (nvidia-smi not found): run this on the GPU box; nothing was installed" >&2
  exit 3
fi
if ! GPU=$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1); then
  echo "gpu_check: no NVIDIA GPU here (nvidia-smi failed: ${GPU//$'\n'/ }): run this on the GPU box; nothing was installed" >&2
  exit 3
fi
echo "gpu_check: GPU ${GPU}"
ACCEL=${GPU_CHECK_ACCEL:-eager}
SECONDS_PER=${GPU_CHECK_SECONDS:-10}
PY=.venv/bin/python

if [ "${GPU_CHECK_SKIP_SETUP:-0}" != 1 ]; then
  bash scripts/setup.sh
fi
if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  echo "gpu_check: torch in .venv does not see CUDA ($("$PY" -c 'import torch; print(torch.__version__)')): install a CUDA build of torch, then rerun with GPU_CHECK_SKIP_SETUP=1" >&2
  exit 4
fi
"$PY" -c "import torch; print('gpu_check: torch', torch.__version__, 'CUDA', torch.version.cuda, 'on', torch.cuda.get_device_name(0))"

echo "gpu_check: [1/2] closed loop, bezier (3D conv), server --accel $ACCEL on CUDA"
timeout 150 "$PY" benchmarks/bench_loop.py --configs bezier --seconds "$SECONDS_PER" --warm 3 --accel "$ACCEL" \
  --threads 0 --no-baseline --skip-cars || echo "gpu_check: the loop benchmark failed or ran out of time (above)"

echo "gpu_check: [2/2] cars per GPU at >= 30 Hz, bezier (3D conv), one server --accel $ACCEL on CUDA"
timeout 150 "$PY" - "$ACCEL" "$SECONDS_PER" <<'EOF' || echo "gpu_check: the many-car benchmark failed or ran out of time (above)"
import signal
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, "benchmarks")
from bench_server import make_checkpoint, open_session, run_cars, start_server, wait_ready  # noqa: E402

from launcher.ports import free_port  # noqa: E402

accel, seconds = sys.argv[1], min(float(sys.argv[2]), 6.0)
with tempfile.TemporaryDirectory() as tmp:
    ckpt = make_checkpoint("bezier", Path(tmp))
    port = free_port()
    proc = start_server(ckpt, port, accel, 0)
    session = open_session(port, proc)
    best, goal = 0, None
    try:
        wait_ready(session, f"bench{port}", proc)
        for cars in (1, 4, 8, 16, 32, 64):
            res = run_cars(session, cars, 60.0, seconds)
            lat = np.concatenate([r["lat"] for r in res.values()])
            rate = min(r["rate_hz"] for r in res.values())
            p50, p99 = (float(np.percentile(lat, q)) for q in (50, 99)) if lat.size else (float("nan"),) * 2
            print(f"gpu_check: {cars:2d} car(s): capture → prediction p50 {p50:.2f} ms p99 {p99:.2f} ms; "
                  f"per-car rate min {rate:.1f} Hz")
            if cars == 1:
                goal = p99
            if rate < 30:
                break
            best = cars
    finally:
        session.close()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    verdict = "met" if goal is not None and goal <= 5.0 else "MISSED"
    print(f"gpu_check: cars per GPU at >= 30 Hz: {best}{'+' if best == 64 else ''}; "
          f"one car p99 {goal:.2f} ms (goal <= 5 ms: {verdict})")
EOF
echo "gpu_check: done"
