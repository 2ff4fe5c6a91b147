# call 2: the candidates of call 1 on the 72 validation scenes per kind (2:2): A (lr 5e-5), B (lr 1e-4) and the means
# of each with the shipped weights; the pre-set rule (carry/rule.py); then the GPU test table of the winner
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
left() { echo $(( ${1:-585} - $(date +%s) + T0 )); }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > $OUT/gpu.txt
mkdir -p /tmp/c2
python3 benchmarks/average_weights.py /tmp/c2/mA.pt ibmvs/weights/ibmvs_default.pt carry/A.pt > /tmp/c2/avg.log 2>&1; st "avg A rc $?"
python3 benchmarks/average_weights.py /tmp/c2/mB.pt ibmvs/weights/ibmvs_default.pt carry/B.pt >> /tmp/c2/avg.log 2>&1; st "avg B rc $?"
python3 - <<'PY'
import torch
for n in ("mA", "mB"):
    p = torch.load(f"/tmp/c2/{n}.pt", map_location="cpu", weights_only=True)
    p["state_dict"] = {k: (v.half() if v.is_floating_point() else v) for k, v in p["state_dict"].items()}
    torch.save(p, f"/tmp/c2/{n}_fp16.pt")
PY
cp /tmp/c2/mA_fp16.pt carry/mA_fp16.pt; cp /tmp/c2/mB_fp16.pt carry/mB_fp16.pt
cp /tmp/c2/mA_fp16.pt /tmp/c2/mB_fp16.pt $OUT/
st "means exported"
val() {  # $1 tag, rest weights
  t=$1; shift
  IBMVS_BACKEND=torch timeout $(left 470) python3 -u benchmarks/validate_weights.py "$@" --fusion wnet --size 640x480 --device cuda --scenes 32 --coarse-start "2:2" > /tmp/c2/v32_$t.jsonl 2>/tmp/c2/v32_$t.err; st "v32 $t rc $?"
  IBMVS_BACKEND=torch timeout $(left 500) python3 -u benchmarks/validate_weights.py "$@" --fusion wnet --size 640x480 --device cuda --scenes 40 --first-seed 532 --coarse-start "2:2" > /tmp/c2/v40_$t.jsonl 2>/tmp/c2/v40_$t.err; st "v40 $t rc $?"
}
val 1 carry/A.pt carry/mA_fp16.pt & P1=$!
val 2 carry/B.pt carry/mB_fp16.pt & P2=$!
( nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv,noheader -l 5 > /tmp/c2/smi.txt ) & SMI=$!
wait $P1 $P2
BEST=$(python3 carry/rule.py /tmp/c2/v32_1.jsonl /tmp/c2/v32_2.jsonl /tmp/c2/v40_1.jsonl /tmp/c2/v40_2.jsonl 2>/tmp/c2/rule.txt)
st "rule: $BEST"; cat /tmp/c2/rule.txt >> $OUT/timeline.txt
echo "$BEST" > /tmp/c2/best.txt
if [ "$BEST" != shipped ] && [ $(left) -gt 60 ]; then
  PA=""; for cs in 2:2 none; do
    IBMVS_BACKEND=torch timeout $(left) python3 benchmarks/accuracy.py --weights $BEST --device cuda --scenes 8 --max-minutes 3 --coarse-start $cs \
      --tag gpu_best_${cs/:/x} --out-dir /tmp/c2 > /tmp/c2/acc_${cs/:/x}.log 2>&1 &
    PA="$PA $!"; done; wait $PA
  st "acc done"
fi
kill $SMI 2>/dev/null
tar -cf $OUT/val.tar --exclude='*.pt' -C /tmp c2
st "done"
