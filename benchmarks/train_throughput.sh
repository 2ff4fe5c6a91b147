#!/usr/bin/env bash
# Training throughput by batch size on the device machine (repo root): a short stage-2 run per
# batch size from the shipped weights, seconds per step over the steady log windows (the first
# window holds the CUDA-extension build and the first scene pool's rendering).
#   bash benchmarks/train_throughput.sh [BATCHES...]    (default: 4 8 16; STEPS=40, STAGE=2)
# Prints one line per batch size and writes them to $OUT/train_throughput.txt.
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
source benchmarks/device_env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee -a "$OUT/train_throughput.txt"
IBMVS_BACKEND=ext python3 -c "from ibmvs.ops import _ext; print('ext available:', _ext.available(True))"
STEPS=${STEPS:-40}; STAGE=${STAGE:-2}
for b in ${*:-4 8 16}; do
  rm -rf /tmp/tp_run
  python3 -m ibmvs_cli train --stage $STAGE --data synthetic --device cuda --size 320x256 --steps $STEPS --batch $b \
      --scene-reuse 4 --init ibmvs/weights/ibmvs_default.pt --warmup 50 --seed 99 --val-scenes 0 --ckpt-every 100000 \
      --log-every 10 --no-progress --out /tmp/tp_run > /tmp/tp_$b.log 2>&1
  python3 - "$b" "$STAGE" <<'PY' | tee -a "$OUT/train_throughput.txt"
import json, statistics, sys
rows = [json.loads(l) for l in open("/tmp/tp_run/metrics.jsonl") if '"train"' in l]
steady = [r["sec_per_step"] for r in rows[1:]]
b = int(sys.argv[1])
if steady:
    s = statistics.median(steady)
    print(f"stage {sys.argv[2]} batch {b}: {s:.4f} s/step, {b / s:.1f} samples/s (windows {[round(x, 4) for x in steady]})")
else:
    print(f"stage {sys.argv[2]} batch {b}: no steady window ({len(rows)} logged)")
PY
done
