#!/usr/bin/env bash
# The README's second test pass: the serving and protocol tests again as on an AVX2-only CPU
# (ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2), most users' CPUs. Where this CPU offers
# nothing beyond AVX2 the suite's own pass already ran there, so this one would repeat it exactly
# and is skipped (it says so); DEEPRACING_AVX2_PASS=always runs it anyway.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${VENV:-.venv}/bin/python
beyond=$("$PY" -c 'from inference_server.cpu_support import detect
print(" ".join(sorted(detect(environ={}).hardware - {"avx2"})))')
if [ -n "$beyond" ] || [ "${DEEPRACING_AVX2_PASS:-}" = always ]; then
  echo "test: this CPU also has ${beyond:-nothing beyond AVX2}; the serving and protocol tests again as on an AVX2-only CPU" >&2
  ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 "$PY" -m pytest tests/inference_server tests/protocol
else
  echo "test: this CPU has no instruction set beyond AVX2 that the inference paths use, so the pass above already ran as on an AVX2-only CPU; a second pass would repeat it (DEEPRACING_AVX2_PASS=always runs it)" >&2
fi
