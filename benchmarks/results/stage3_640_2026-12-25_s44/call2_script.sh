# call 2: stage 3 resumed from /tmp/run/s3/last.pt (same machine), then mean(shipped, S3) and validation on 32 scenes
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name --format=csv,noheader > $OUT/gpu.txt
NCCL_CHECK=0 TRAIN_SIZE=640x480 S1_MIN=0 S2_MIN=0 S3_MIN=${S3M:-4.6} S3_RESUME=1 VAL_SCENES=3 \
  OUT=$OUT bash benchmarks/gpu_session.sh 0 train > $OUT/session.log 2>&1
st "train done"
F=/tmp/run/s3/last.pt; [ -f /tmp/run/s3/final.pt ] && F=/tmp/run/s3/final.pt; ls -la /tmp/run/s3 > $OUT/s3_files.txt; echo $F >> $OUT/s3_files.txt
python3 benchmarks/average_weights.py /tmp/m50.pt ibmvs/weights/ibmvs_default.pt $F > $OUT/avg.log 2>&1; st "avg rc $?"
python3 - /tmp/m50.pt $OUT/m50_fp16.pt <<'PY'
import sys, torch
p = torch.load(sys.argv[1], map_location="cpu", weights_only=True)
p["state_dict"] = {k: (v.half() if v.is_floating_point() else v) for k, v in p["state_dict"].items()}
torch.save(p, sys.argv[2])
PY
IBMVS_BACKEND=torch timeout $(( 585 - $(date +%s) + T0 )) python3 -u benchmarks/validate_weights.py ibmvs/weights/ibmvs_default.pt $F /tmp/m50.pt --fusion wnet --size 640x480 --device cuda --scenes 32 --coarse-start "2:2" > $OUT/v32.jsonl 2>$OUT/v32.err
st "val32 rc $?"
