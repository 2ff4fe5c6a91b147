# call 4: mean(shipped, A) alone on the 72 validation scenes (one process: call 2 ran two side by side, each
# with all 16 CPU threads, and neither had finished rendering its scenes on the CPU after 450 s)
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name --format=csv,noheader > $OUT/gpu.txt
IBMVS_BACKEND=torch timeout ${T32:-115} python3 -u benchmarks/validate_weights.py carry/mA_fp16.pt --fusion wnet --size 640x480 --device cuda --scenes 32 --coarse-start "2:2" > $OUT/v32_mA.jsonl 2>$OUT/v32.err; st "v32 rc $?"
IBMVS_BACKEND=torch timeout ${T40:-135} python3 -u benchmarks/validate_weights.py carry/mA_fp16.pt --fusion wnet --size 640x480 --device cuda --scenes 40 --first-seed 532 --coarse-start "2:2" > $OUT/v40_mA.jsonl 2>$OUT/v40.err; st "v40 rc $?"
python3 carry/rule.py $OUT/v32_mA.jsonl $OUT/v40_mA.jsonl >> $OUT/timeline.txt 2>&1
st "done"
