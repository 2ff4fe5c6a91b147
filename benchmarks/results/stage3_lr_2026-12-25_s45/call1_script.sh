# call 1: two stage-3 runs at 640x480 side by side on one card, from the shipped weights, batch 4, 4 sources,
# cosine over 900 steps: A at lr 5e-5 (gpu_session.sh, /tmp/run), B at lr 1e-4 (/tmp/runB); beside them the
# ext build and the paper's algorithm (--coarse-start none) on the GPU test table with the shipped weights
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > $OUT/gpu.txt
python3 -c "import torch; print(torch.__version__, torch.version.cuda)" >> $OUT/gpu.txt
cp $OUT/gpu.txt /tmp/gpu.txt
( IBMVS_BACKEND=torch timeout 150 python3 benchmarks/accuracy.py --weights ibmvs/weights/ibmvs_default.pt --device cuda --scenes 8 \
    --max-minutes 3 --coarse-start none --tag gpu_shipped_none --out-dir /tmp/acc1 > /tmp/acc1.log 2>&1; st "acc none rc $?"
  IBMVS_BACKEND=ext python3 -c "from ibmvs.ops import _ext; print('ext', _ext.available(True))" > /tmp/ext.log 2>&1; st "ext build rc $?" ) &
BG=$!
( nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv,noheader -l 5 > /tmp/smi.txt ) &
SMI=$!
COMMON="--data synthetic --device cuda --size 640x480 --steps 900 --lr-schedule cosine --grad-clip 1.0 --val-scenes 3 --val-sources 4 \
  --val-every 300 --ckpt-every 100 --no-progress --log-every 20 --warmup 50 --kinds object:1,room:2"
( st "B start"; python3 -m ibmvs_cli train --stage 3 --out /tmp/runB --init carry/init.pt --max-minutes ${S3M:-8.3} --batch 4 \
    --scene-reuse 4 --lr 1e-4 --seed 77 $COMMON > /tmp/trainB.log 2>&1; st "B rc $?" ) &
BB=$!
NCCL_CHECK=0 TRAIN_SIZE=640x480 S1_MIN=0 S2_MIN=0 S3_MIN=${S3M:-8.3} S3_LR=5e-5 S3_BATCH=4 S3_REUSE=4 S3_STEPS=900 \
  SEED=75 STEPS=900 VAL_SCENES=3 VAL_EVERY=300 LR_SCHEDULE=cosine KINDS=object:1,room:2 \
  OUT=$OUT bash benchmarks/gpu_session.sh 0 train > /tmp/sessionA.log 2>&1
st "A done"
while kill -0 $BB 2>/dev/null && [ $(( $(date +%s) - T0 )) -lt 560 ]; do sleep 2; done
python3 - /tmp/runB $OUT/B_fp16.pt <<'PY'
import sys, torch, pathlib
run = pathlib.Path(sys.argv[1]); f = run / "final.pt"
f = f if f.is_file() else run / "last.pt"
p = torch.load(f, map_location="cpu", weights_only=True)
keep = {k: p[k] for k in ("format", "version", "config", "state_dict", "step", "stage") if k in p}
keep["state_dict"] = {k: (v.half() if v.is_floating_point() else v) for k, v in p["state_dict"].items()}
keep["source"] = str(f)
torch.save(keep, sys.argv[2]); print("exported", f, "step", p.get("step"))
PY
st "B export rc $?"
while kill -0 $BG 2>/dev/null && [ $(( $(date +%s) - T0 )) -lt 575 ]; do sleep 2; done
kill $SMI 2>/dev/null
cp /tmp/runB/metrics.jsonl /tmp/metricsB.jsonl; cp /tmp/runB/config.json /tmp/configB.json
tar -cf $OUT/extra.tar -C /tmp acc1 acc1.log ext.log smi.txt trainB.log metricsB.jsonl configB.json sessionA.log gpu.txt
st "done"
