# call 2: the test table with the fine end (accuracy.py, 8 + 8 scenes and the motorcycle, 2:2 + 2:3, T = 8 and 9,
# no new scene after 3.5 min), the Lund door through reconstruct on the GPU (its defaults but --no-compile --backend torch;
# fine ends none and 2:3) with its sparse-point check, and bench at 640x480 and 1984x1312 (none vs 2:3, --no-compile)
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
left() { echo $(( ${1:-580} - $(date +%s) + T0 )); }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > $OUT/gpu.txt
L=carry/lund_door
for fe in none 2:3; do
  n=${fe/:/x}
  timeout $(left 150) python3 -m ibmvs_cli reconstruct --images $L/images --sparse $L/colmap_ground_truth --out /tmp/lund_$n/cloud.ply \
    --no-previews --no-compile --backend torch --fine-end $fe > /tmp/lund_$n.log 2>&1; st "lund $fe rc $?"
  python3 benchmarks/sparse_depth_check.py /tmp/lund_$n/cloud_workspace --json $OUT/lund_$n.json >> $OUT/timeline.txt 2>&1
  grep -i "coarse start\|per view\|s/view\|wall" /tmp/lund_$n.log | head -5 >> $OUT/timeline.txt
done
IBMVS_BACKEND=torch timeout $(left 470) python3 -u benchmarks/accuracy.py --device cuda --coarse-start 2:2 --fine-end 2:3 --max-minutes 3.5 \
  --tag fine_end_2x3 --out-dir $OUT > $OUT/accuracy.txt 2>&1; st "accuracy rc $?"
for res in 640x480 1984x1312; do for fe in none 2:3; do
  timeout $(left 585) python3 -m ibmvs_cli bench --resolution $res --fine-end $fe --no-compile --backend torch --no-profile --json \
    > /tmp/bench_${res}_${fe/:/x}.json 2>/tmp/bench.err; st "bench $res $fe rc $?"
  python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[1], json.dumps({k: r[k] for k in ('time','memory','accuracy','device')}))" /tmp/bench_${res}_${fe/:/x}.json >> $OUT/bench.txt 2>&1
done; done
st done
