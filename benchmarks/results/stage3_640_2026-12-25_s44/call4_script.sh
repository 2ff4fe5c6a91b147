T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name --format=csv,noheader > $OUT/gpu.txt
IBMVS_BACKEND=torch timeout 125 python3 -u benchmarks/validate_weights.py carry/m50_fp16.pt --fusion wnet --size 640x480 --device cuda --scenes 32 --coarse-start "2:2" > $OUT/v32_m50.jsonl 2>/tmp/e32; st "v32 rc $?"
IBMVS_BACKEND=torch timeout 135 python3 -u benchmarks/validate_weights.py carry/m50_fp16.pt --fusion wnet --size 640x480 --device cuda --scenes 40 --first-seed 532 --coarse-start "2:2" > $OUT/v40_m50.jsonl 2>/tmp/e40; st "v40 rc $?"
IBMVS_BACKEND=torch timeout 70 python3 benchmarks/accuracy.py --weights carry/m50_fp16.pt --device cuda --scenes 8 --max-minutes 1 --coarse-start 2:2 --tag gpu_m50b_2x2 --out-dir $OUT > $OUT/acc.log 2>&1; st "acc rc $?"
