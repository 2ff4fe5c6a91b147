# call 1 (finer patterns, narrowed baselines): two stage-3 runs side by side from the shipped weights (275b15b9), the
# recipe of run A (640x480, batch 4, 4 sources, lr 5e-5, cosine over 900, reuse 4, object:1,room:2, 8.3 min), seed 77
# for both (the same scene geometry): F1 --finer 0.5; FN --finer 0.5 --narrow 0.5; then fp16 exports and means with the shipped
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > /tmp/gpu.txt
python3 -c "import torch; print(torch.__version__, torch.version.cuda)" >> /tmp/gpu.txt
( nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv,noheader -l 5 > /tmp/smi.txt ) &
SMI=$!
COMMON="--data synthetic --device cuda --size 640x480 --steps 900 --lr-schedule cosine --grad-clip 1.0 --val-scenes 3 --val-sources 4 \
  --val-every 300 --ckpt-every 100 --no-progress --log-every 20 --warmup 50 --kinds object:1,room:2 --batch 4 --scene-reuse 4 --lr 5e-5"
for r in "F1:--finer 0.5" "FN:--finer 0.5 --narrow 0.5"; do
  N=${r%%:*}; OPT=${r#*:}
  ( st "$N start"; python3 -m ibmvs_cli train --stage 3 --out /tmp/run$N --init ibmvs/weights/ibmvs_default.pt --max-minutes ${S3M:-8.3} \
      $OPT --seed 77 $COMMON > /tmp/train$N.log 2>&1; st "$N rc $?" ) &
done
sleep 20; while [ $(jobs -r | wc -l) -gt 1 ] && [ $(( $(date +%s) - T0 )) -lt 555 ]; do sleep 2; done
kill $SMI 2>/dev/null
mkdir -p /tmp/w
for N in F1 FN; do
python3 - /tmp/run$N /tmp/w/${N}_fp16.pt <<'PY'
import sys, torch, pathlib
run = pathlib.Path(sys.argv[1]); f = run / "final.pt"
f = f if f.is_file() else run / "last.pt"
p = torch.load(f, map_location="cpu", weights_only=True)
keep = {k: p[k] for k in ("format", "version", "config", "state_dict", "step", "stage") if k in p}
keep["state_dict"] = {k: (v.half() if v.is_floating_point() else v) for k, v in p["state_dict"].items()}
keep["source"] = str(f)
torch.save(keep, sys.argv[2]); print("exported", f, "step", p.get("step"))
PY
st "$N export rc $?"
python3 benchmarks/average_weights.py /tmp/w/m${N}_fp16.pt ibmvs/weights/ibmvs_default.pt /tmp/w/${N}_fp16.pt >> $OUT/timeline.txt 2>&1; st "m$N rc $?"
cp /tmp/run$N/metrics.jsonl /tmp/metrics$N.jsonl; cp /tmp/run$N/config.json /tmp/config$N.json
done
cp /tmp/w/*.pt $OUT/
tar -cf $OUT/logs.tar -C /tmp smi.txt trainF1.log trainFN.log metricsF1.jsonl metricsFN.jsonl configF1.json configFN.json gpu.txt
st "done"
