# call 1 (grain): two stage-3 runs side by side, from carry/init.pt (cd518414, the weights run A of
# 2026-12-25 started from), A's recipe (640x480, batch 4, 4 sources, lr 5e-5, cosine over 900, reuse 4,
# object:1,room:2, 8.3 min) with the pixel-scale grain: G1 --grain 0.5 --seed 75 (A's seed), G2 --grain 1.0 --seed 76;
# then their fp16 exports and their equal means with carry/init.pt
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > $OUT/gpu.txt
python3 -c "import torch; print(torch.__version__, torch.version.cuda)" >> $OUT/gpu.txt
cp $OUT/gpu.txt /tmp/gpu.txt
( nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv,noheader -l 5 > /tmp/smi.txt ) &
SMI=$!
COMMON="--data synthetic --device cuda --size 640x480 --steps 900 --lr-schedule cosine --grad-clip 1.0 --val-scenes 3 --val-sources 4 \
  --val-every 300 --ckpt-every 100 --no-progress --log-every 20 --warmup 50 --kinds object:1,room:2 --batch 4 --scene-reuse 4 --lr 5e-5"
for r in G1:0.5:75 G2:1.0:76; do
  IFS=: read N GR SD <<< "$r"
  ( st "$N start"; python3 -m ibmvs_cli train --stage 3 --out /tmp/run$N --init carry/init.pt --max-minutes ${S3M:-8.3} \
      --grain $GR --seed $SD $COMMON > /tmp/train$N.log 2>&1; st "$N rc $?" ) &
done
sleep 20; wait_all() { while [ $(jobs -r | wc -l) -gt 1 ] && [ $(( $(date +%s) - T0 )) -lt 555 ]; do sleep 2; done; }
wait_all
kill $SMI 2>/dev/null
for N in G1 G2; do
python3 - /tmp/run$N $OUT/${N}_fp16.pt <<'PY'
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
python3 benchmarks/average_weights.py $OUT/m${N}_fp16.pt carry/init.pt $OUT/${N}_fp16.pt >> $OUT/timeline.txt 2>&1; st "m$N rc $?"
cp /tmp/run$N/metrics.jsonl /tmp/metrics$N.jsonl; cp /tmp/run$N/config.json /tmp/config$N.json
done
tar -cf $OUT/logs.tar -C /tmp smi.txt trainG1.log trainG2.log metricsG1.jsonl metricsG2.jsonl configG1.json configG2.json gpu.txt
st "done"
