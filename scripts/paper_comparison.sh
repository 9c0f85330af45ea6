#!/usr/bin/env bash
# The paper's comparison in closed loop: every configuration trained by our pipeline on the same data
# (16 expert sessions + one DAgger round driven by a fixed pilot) for the same budget of samples seen,
# from scratch, then evaluated open loop on the same validation windows and closed loop over 5 runs of a
# lap from the same start.
#
# Resumable: every step is skipped when its output is complete, and a training run that was interrupted
# continues from its last.pt (checkpointed every epoch). Run it again after an interruption; nothing done
# is redone. Everything stays under runs/paper (ignored by git).
#
#   bash scripts/paper_comparison.sh                    # all seven, in the order below
#   CONFIGS="bezier_no3d pilotnet" bash scripts/paper_comparison.sh
#   THREADS=1 nice -n 10 bash scripts/paper_comparison.sh
#
# Budget: EPOCHS × TRAIN_LIMIT samples (default 5 × 8,000 = 40,000, the first stage of the shipped model's
# recipe). Order: the four models without a 3D branch first (minutes each here), then the streaming 3D
# model, then the paper's two 3D models (about an hour each on a 2-core AVX2 CPU).
set -euo pipefail
cd "$(dirname "$0")/.."

D=${DEEPRACING:-.venv/bin/deepracing}
OUT=${OUT:-runs/paper}
DATA=${DATA:-runs/s15}
THREADS=${THREADS:-2}
EPOCHS=${EPOCHS:-5}
TRAIN_LIMIT=${TRAIN_LIMIT:-8000}
RUNS=${RUNS:-5}
# the controller the comparison drives with, fixed so every configuration meets the same one (the
# values every report so far used; the shipped defaults may move with tuning of the shipped model)
GAMMA=${GAMMA:-0.3}
SPEED_SCALE=${SPEED_SCALE:-1.0}
SPEED_REFERENCE=${SPEED_REFERENCE:-lookahead}  # the paper's: the curve's speed at the lookahead point
CONFIGS=${CONFIGS:-"bezier_no3d waypoint_no3d cnn_lstm pilotnet bezier_stream3d bezier waypoint"}
# the DAgger round's pilot, pinned so the data does not change with every model we ship: the checkpoint
# shipped at this commit (v3, the pilot of the rows already in docs/paper-comparison.md), or PILOT=FILE
PILOT_COMMIT=${PILOT_COMMIT:-7666f86}
PILOT=${PILOT:-}

log() { echo "[$(date -u +%H:%M:%S)] $*"; }

# the data: the same commands as docs/models.md ("The streaming 3D configuration against its no-3D twin")
if [ ! -f "$DATA/ds/.done" ]; then
  log "data: expert sessions"
  [ -f "$DATA/rec/.done" ] || {
    $D collect --out "$DATA/rec" --sessions 16 --seconds 50 --frame-rate 60 --seed 1 --no-progress
    touch "$DATA/rec/.done"
  }
  $D label "$DATA/rec" --out "$DATA/ds" --no-progress
  touch "$DATA/ds/.done"
fi
mkdir -p "$DATA"
if [ ! -f "$DATA/dg1/.done" ]; then
  if [ -z "$PILOT" ]; then
    PILOT="$DATA/pilot_$PILOT_COMMIT.pt"
    [ -s "$PILOT" ] || git show "$PILOT_COMMIT:inference_server/checkpoints/bezier_no3d.pt" > "$PILOT" || {
      rm -f "$PILOT"
      echo "paper_comparison: the pilot is the checkpoint of commit $PILOT_COMMIT, which this checkout's git" \
        "history lacks (a shallow clone?): fetch the history, or give PILOT=FILE" >&2
      exit 2
    }
  fi
  log "data: one DAgger round driven by $PILOT"
  $D dagger "$PILOT" --out "$DATA/dg1" --sessions 4 --seconds 60 --seed 21 --val-sessions 1 --no-progress
  touch "$DATA/dg1/.done"
fi

mkdir -p "$OUT"
for cfg in $CONFIGS; do
  run="$OUT/$cfg"
  if [ ! -f "$run/.done" ]; then
    resume=()
    [ -f "$run/last.pt" ] && resume=(--resume)
    log "$cfg: training ($((EPOCHS * TRAIN_LIMIT)) samples${resume:+, resumed})"
    $D train "$cfg" --data "$DATA/ds" "$DATA/dg1" --out "$run" --epochs "$EPOCHS" --train-limit "$TRAIN_LIMIT" \
      --batch-size 32 --lr 2e-3 --seed 0 --threads "$THREADS" --val-limit 2000 --no-progress "${resume[@]}" \
      > "$run.train.log" 2>&1
    touch "$run/.done"
  fi
  if [ ! -f "$OUT/ol_$cfg/report.json" ]; then
    log "$cfg: open loop"
    $D evaluate-openloop "$run/best.pt" --data "$DATA/ds" --out "$OUT/ol_$cfg" --no-progress > "$OUT/ol_$cfg.log" 2>&1
  fi
  if [ ! -f "$OUT/cl_$cfg/report.json" ]; then
    log "$cfg: closed loop, $RUNS runs"
    $D evaluate-closedloop "$run/best.pt" --laps 1 --runs "$RUNS" --max-seconds 200 --threads "$THREADS" \
      --gamma "$GAMMA" --speed-scale "$SPEED_SCALE" --speed-reference "$SPEED_REFERENCE" --out "$OUT/cl_$cfg" --no-progress > "$OUT/cl_$cfg.log" 2>&1
  fi
  log "$cfg: done"
done
