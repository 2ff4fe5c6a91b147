# call 3: (a) the test table with both methods' input magnified (accuracy.py --upscale), the shipped weights;
# (b) the grain candidates through the pre-set rule (carry/rule_grain.py): one validate_weights process at a time
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
left() { echo $(( ${1:-580} - $(date +%s) + T0 )); }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > $OUT/gpu.txt
mkdir -p /tmp/acc
for job in "2 2:2 8" "1.5 2:2 8" "3 2:2 0" "2 none 0" "3 none 0"; do
  set -- $job
  [ $(left 300) -lt 20 ] && break
  IBMVS_BACKEND=torch timeout $(left 300) python3 benchmarks/accuracy.py --device cuda --scenes $3 --max-minutes 0 --upscale $1 \
    --coarse-start $2 --tag up$1_${2/:/x}_s$3 --out-dir /tmp/acc > /tmp/acc/up$1_${2/:/x}_s$3.log 2>&1
  st "upscale $1 $2 scenes $3 rc $?"
done
W="carry/g/G1_fp16.pt carry/g/G2_fp16.pt carry/g/mG1_fp16.pt carry/g/mG2_fp16.pt"
IBMVS_BACKEND=torch timeout $(left 430) python3 -u benchmarks/validate_weights.py $W --fusion wnet --size 640x480 --device cuda --scenes 32 --coarse-start "2:2" > $OUT/v32_g.jsonl 2>/tmp/acc/v32.err; st "v32 rc $?"
IBMVS_BACKEND=torch timeout $(left 575) python3 -u benchmarks/validate_weights.py $W --fusion wnet --size 640x480 --device cuda --scenes 40 --first-seed 532 --coarse-start "2:2" > $OUT/v40_g.jsonl 2>/tmp/acc/v40.err; st "v40 rc $?"
python3 carry/rule_grain.py $OUT/v32_g.jsonl $OUT/v40_g.jsonl >> $OUT/timeline.txt 2>&1
tar -cf $OUT/acc.tar -C /tmp acc
st "done"
