# call 1: stage 3 at 640x480 from the shipped weights (seed 73, cosine over 3000 steps, resumed in call 2);
# beside it: GPU tests on the refactored coarse path, then a default (compiled) reconstruct at 1984x1312 with a
# cold inductor cache, and the same again warm
T0=$(date +%s); st() { echo "[$(( $(date +%s) - T0 )) s] $*" >> $OUT/timeline.txt; }
source benchmarks/device_env.sh >/dev/null 2>&1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > $OUT/gpu.txt
python3 -c "import torch; print(torch.__version__, torch.version.cuda)" >> $OUT/gpu.txt
( st "gpu tests"; timeout 300 python3 -m pytest -q -rs -m gpu tests/ > $OUT/gpu_tests.log 2>&1; st "gpu tests rc $?" ) &
BT=$!
( python3 -m ibmvs_cli synth --out /tmp/big --kind room --views 6 --size 1984x1312 --seed 900 --device cuda > /tmp/synth.log 2>&1; st "synth rc $?"
  for k in cold warm; do
    TORCHINDUCTOR_CACHE_DIR=/tmp/ind_fresh timeout 420 python3 -m ibmvs_cli reconstruct --images /tmp/big/images --sparse /tmp/big/sparse/0 \
      --out /tmp/big_$k.ply --workspace /tmp/ws_$k --max-size 1984 --no-previews --json > /tmp/rc_$k.json \
      2> >(while IFS= read -r l; do echo "[$(( $(date +%s) - T0 )) s] $l"; done > /tmp/rc_$k.log)
    st "reconstruct $k rc $?"; tar -cf $OUT/compile.tar -C /tmp $(cd /tmp && ls rc_*.json rc_*.log synth.log); done ) &
BG=$!
NCCL_CHECK=0 TRAIN_SIZE=640x480 S1_MIN=0 S2_MIN=0 S3_MIN=${S3M:-8.2} S3_LR=2e-5 S3_REUSE=4 S3_STEPS=3000 \
  SEED=73 STEPS=3000 VAL_SCENES=3 VAL_EVERY=700 LR_SCHEDULE=cosine KINDS=object:1,room:2 \
  OUT=$OUT bash benchmarks/gpu_session.sh 0 train > $OUT/session.log 2>&1
st "train done"
while { kill -0 $BG 2>/dev/null || kill -0 $BT 2>/dev/null; } && [ $(( $(date +%s) - T0 )) -lt 575 ]; do sleep 2; done
st "done"
