# call 3: 72 validation scenes per kind (2:2) for shipped / S3 final / their mean, the pre-set rule, the GPU test
# table, and the eager reconstruct time at 1984x1312 of this code vs aaa0049 (before the coarse-feature cache)
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name --format=csv,noheader > $OUT/gpu.txt
ls -la $(dirname $OUT) > /tmp/outdirs.txt 2>&1; P=$(ls $(dirname $OUT)/*/v32.jsonl 2>/dev/null | head -n1)
F=/tmp/run/s3/final.pt; W="ibmvs/weights/ibmvs_default.pt $F /tmp/m50.pt"
python3 - $F $OUT/s3final_fp16.pt <<'PY'
import sys, torch
p = torch.load(sys.argv[1], map_location="cpu", weights_only=True)
keep = {k: p[k] for k in ("format", "version", "config", "state_dict", "step", "stage") if k in p}
keep["state_dict"] = {k: (v.half() if v.is_floating_point() else v) for k, v in p["state_dict"].items()}
torch.save(keep, sys.argv[2])
PY
if [ -n "$P" ] && [ $(wc -l < $P) -ge 3 ]; then cp $P /tmp/v32.jsonl; st "v32 recovered from $P"
else IBMVS_BACKEND=torch timeout 200 python3 -u benchmarks/validate_weights.py $W --fusion wnet --size 640x480 --device cuda --scenes 32 --coarse-start "2:2" > /tmp/v32.jsonl 2>/tmp/v32.err; st "v32 rc $?"; fi
IBMVS_BACKEND=torch timeout 220 python3 -u benchmarks/validate_weights.py $W --fusion wnet --size 640x480 --device cuda --scenes 40 --first-seed 532 --coarse-start "2:2" > /tmp/v40.jsonl 2>/tmp/v40.err; st "v40 rc $?"
cat /tmp/v32.jsonl /tmp/v40.jsonl > $OUT/v72.jsonl
BEST=$(python3 - /tmp/v32.jsonl /tmp/v40.jsonl <<'PY'
import json, sys
rows = {}
for path, n in ((sys.argv[1], 32), (sys.argv[2], 40)):
    for line in open(path):
        r = json.loads(line)
        acc = rows.setdefault(r["checkpoint"], {"object": 0.0, "room": 0.0})
        for k in ("object", "room"):
            acc[k] += r[k]["under_1"] * n / 72
score = {c: (a["object"] + a["room"]) / 2 for c, a in rows.items()}
for c, a in rows.items():
    print(c, round(100 * a["object"], 2), round(100 * a["room"], 2), round(100 * score[c], 2), file=sys.stderr)
print(max(score, key=score.get))
PY
)
st "rule: $BEST"
i=0; for w in $BEST $W; do i=$((i+1)); for cs in 2:2 none; do
  [ $i -gt 1 ] && [ $cs = none ] && continue; [ $i -gt 1 ] && [ $w = $BEST ] && continue
  timeout 60 python3 benchmarks/accuracy.py --weights $w --device cuda --scenes 8 --max-minutes 1 --coarse-start $cs --tag gpu_${i}_${cs/:/x} --out-dir /tmp/acc > /tmp/acc_${i}_${cs/:/x}.log 2>&1
  st "acc $w $cs rc $?"; done; done
tar -cf $OUT/acc.tar -C /tmp acc $(cd /tmp && ls acc_*.log) outdirs.txt
for v in new old; do
  R=""; [ $v = old ] && R="env PYTHONPATH=$PWD/carry/old:/tmp/site"
  $R timeout 120 python3 -m ibmvs_cli reconstruct --images /tmp/big/images --sparse /tmp/big/sparse/0 --weights ibmvs/weights/ibmvs_default.pt \
    --out /tmp/eager_$v.ply --workspace /tmp/wse_$v --max-size 1984 --no-compile --no-previews --json > /tmp/eager_$v.json 2> /tmp/eager_$v.log
  st "eager $v rc $?"; done
tar -cf $OUT/eager.tar -C /tmp eager_new.json eager_new.log eager_old.json eager_old.log
st "done"
