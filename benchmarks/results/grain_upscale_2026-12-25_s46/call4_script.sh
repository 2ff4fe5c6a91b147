# call 4: magnified inputs, x3 with the depth brought back to the GT grid by the GT pixel centre's sample (no
# mixing across depth edges) and by area-averaging, 8 test scenes per kind; the motorcycle at x4
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
left() { echo $(( ${1:-290} - $(date +%s) + T0 )); }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > $OUT/gpu.txt
mkdir -p /tmp/acc
for job in "3 centre 8 --no-motorcycle" "3 area 8 --no-motorcycle" "4 area 0" "3 centre 0"; do
  set -- $job
  [ $(left) -lt 15 ] && break
  IBMVS_BACKEND=torch timeout $(left) python3 benchmarks/accuracy.py --device cuda --scenes $3 --max-minutes 0 --upscale $1 \
    --back-map $2 --coarse-start 2:2 $4 --tag up$1_$2_s$3 --out-dir /tmp/acc > /tmp/acc/up$1_$2_s$3.log 2>&1
  st "upscale $1 $2 scenes $3 rc $?"
done
tar -cf $OUT/acc.tar -C /tmp acc
st "done"
