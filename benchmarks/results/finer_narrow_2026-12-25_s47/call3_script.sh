# call 3 (a probe, not a candidate: no device time is left to validate it): one stage-3 run from the shipped weights
# with a stronger dose of both data changes (--finer 1.0 --narrow 0.7) at lr 1e-4 on a cosine over 450 steps, 4.3 min
# alone on the card, seed 79; its fp16 export comes back for the motorcycle on the CPU
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > $OUT/gpu.txt
st start
python3 -m ibmvs_cli train --stage 3 --out /tmp/runP --init ibmvs/weights/ibmvs_default.pt --max-minutes 4.3 --finer 1.0 --narrow 0.7 \
  --seed 79 --data synthetic --device cuda --size 640x480 --steps 450 --lr-schedule cosine --grad-clip 1.0 --val-scenes 3 \
  --val-sources 4 --val-every 10000 --ckpt-every 50 --no-progress --log-every 20 --warmup 30 --kinds object:1,room:2 --batch 4 \
  --scene-reuse 4 --lr 1e-4 > $OUT/trainP.log 2>&1; st "rc $?"
python3 - /tmp/runP $OUT/P_fp16.pt <<'PY'
import sys, torch, pathlib
run = pathlib.Path(sys.argv[1]); f = run / "final.pt"
f = f if f.is_file() else run / "last.pt"
p = torch.load(f, map_location="cpu", weights_only=True)
keep = {k: p[k] for k in ("format", "version", "config", "state_dict", "step", "stage") if k in p}
keep["state_dict"] = {k: (v.half() if v.is_floating_point() else v) for k, v in p["state_dict"].items()}
keep["source"] = str(f)
torch.save(keep, sys.argv[2]); print("exported", f, "step", p.get("step"))
PY
cp /tmp/runP/metrics.jsonl $OUT/metricsP.jsonl; st done
