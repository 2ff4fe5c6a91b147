# call 1: the fine end on the 72 validation scenes per kind (the pre-set rule's (a)): the weights shipped now,
# 640x480, S = 4, T = 8, W-Net fusion, --coarse-start 2:2, fine ends none and 2:3 in the same run, float32
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
left() { echo $(( ${1:-580} - $(date +%s) + T0 )); }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > $OUT/gpu.txt
W=ibmvs/weights/ibmvs_default.pt
IBMVS_BACKEND=torch timeout $(left 290) python3 -u benchmarks/validate_weights.py $W --fusion wnet --size 640x480 --device cuda --scenes 32 --coarse-start "2:2" --fine-end "none;2:3" > $OUT/v32.jsonl 2>/tmp/v32.err; st "v32 rc $?"
IBMVS_BACKEND=torch timeout $(left 585) python3 -u benchmarks/validate_weights.py $W --fusion wnet --size 640x480 --device cuda --scenes 40 --first-seed 532 --coarse-start "2:2" --fine-end "none;2:3" > $OUT/v40.jsonl 2>/tmp/v40.err; st "v40 rc $?"
tail -5 /tmp/v32.err /tmp/v40.err >> $OUT/timeline.txt
st done
