# call 2: the finer/narrow candidates through the pre-set rule's synthetic part (72 validation scenes per kind, 2:2);
# one validate_weights process at a time. Weights from call 1's /tmp/w if this is the same machine, else carry/s47/w.
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
left() { echo $(( ${1:-580} - $(date +%s) + T0 )); }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > $OUT/gpu.txt
mkdir -p /tmp/w; for f in F1 FN mF1 mFN; do [ -f /tmp/w/${f}_fp16.pt ] || cp carry/s47/w/${f}_fp16.pt /tmp/w/; done
ls -la /tmp/w >> $OUT/timeline.txt
W="/tmp/w/F1_fp16.pt /tmp/w/FN_fp16.pt /tmp/w/mF1_fp16.pt /tmp/w/mFN_fp16.pt"
IBMVS_BACKEND=torch timeout $(left 300) python3 -u benchmarks/validate_weights.py $W --fusion wnet --size 640x480 --device cuda --scenes 32 --coarse-start "2:2" > $OUT/v32_n.jsonl 2>/tmp/v32.err; st "v32 rc $?"
IBMVS_BACKEND=torch timeout $(left 560) python3 -u benchmarks/validate_weights.py $W --fusion wnet --size 640x480 --device cuda --scenes 40 --first-seed 532 --coarse-start "2:2" > $OUT/v40_n.jsonl 2>/tmp/v40.err; st "v40 rc $?"
tail -5 /tmp/v32.err /tmp/v40.err >> $OUT/timeline.txt
st "done"
