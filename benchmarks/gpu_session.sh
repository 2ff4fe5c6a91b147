#!/usr/bin/env bash
# One GPU lease, many jobs. Usage on the device machine (repo root):
#   bash benchmarks/gpu_session.sh TRAIN_MINUTES [JOBS...]
# JOBS (run in this order):
#   train     three training stages in the foreground (S1_MIN/S2_MIN/S3_MIN minutes each; S1_MIN=0
#             skips stage 1, S3_MIN=0 stage 3 (stage 2's checkpoint is exported as weights_s2_fp16.pt); carry/init.pt, if present, initialises the first stage run;
#             carry/resume_s3.pt resumes stage 3 only; S{1,2,3}_BATCH batch sizes (4, 4, 2);
#             S{1,2,3}_REUSE samples per rendered scene (default REUSE, default 1); S1_HYP the stage-1
#             hypotheses (constant, the paper's, by default; near_gt or mixed: see TrainConfig), S1_LR its lr;
#             WARMUP steps of linear lr warm-up at the start of each stage, default 50: every stage
#             starts a fresh Adam on weights that already learned something; SEED the data stream's
#             seed, default 0: a continuation of shipped weights should take a new one, or it replays
#             the scenes of the earlier runs; KINDS the scene mix, e.g. object:1,room:2 (default equal shares); S2_RESUME=1 continues stage 2 from /tmp/run/s2/last.pt of
#             an earlier call on the same warm machine, with its Adam state, step and settings; S3_RESUME=1 does
#             the same for stage 3 from /tmp/run/s3/last.pt, with S2_MIN=0 so that stage 2 is skipped)
#             VAL_SCENES (default 6) held-out scenes per kind validated every VAL_EVERY (default 300) steps and at
#             the start of a run from a checkpoint, with VAL_SOURCES (default 4) source views, as inference runs
#             (stages 1-2 train with one); the best-scoring weights of each stage are exported too
#             (weights_s2_best_fp16.pt, weights_best_fp16.pt; VAL_SCENES=0 turns this off)
#             STEPS (default 100000) each stage's max_steps, LR_SCHEDULE constant (default) or cosine (decays to
#             1 % of the lr at STEPS), S2_LR stage 2's lr (default 1e-4); S2_MIN=0 skips stage 2 (stage 3 starts from
#             stage 1 or carry/init.pt); S3_LR stage 3's lr (default 2e-5), S3_WNET_ONLY=1 trains the W-Net alone
#             in stage 3 (D-Net frozen: refits the fusion to a D-Net trained further); S3_STEPS stage 3's own
#             max_steps (default STEPS), e.g. for a cosine that ends within the call; LOSS_PIXELS valid (the
#             paper's, default) or seen (each source's masks trained only where it sees the GT point; see TrainConfig)
#   checks    in the background while training: JIT build of the CUDA ops, the GPU tests
#             (pytest -m gpu), the one-rank NCCL torchrun check (benchmarks/nccl_check.sh; NCCL_CHECK=0 skips)
#   accuracy  benchmarks/accuracy.py with the weights just trained
#   opsbench  benchmarks/bench_ops.py (quiet GPU)
#   bench     benchmarks/bench_depth.py (quiet GPU; BENCH_MIN minutes)
#   scaling   benchmarks/multi_gpu_scaling.py over 1,2,4,8 GPUs (those present), 48 views at 1984x1312
#             (SCALE_ARGS: more options; a multi-GPU kind only)
#   levers    `ibmvs bench` at 1984x1312 bf16 (warm-up 2, 3 timed views) with and without the levers:
#             LEVER_RUNS="tag:flags,..." (default: eager, CUDA graphs, compiled, compiled + graphs; --compile
#             is the CUDA default, so the eager runs pass --no-compile)
#   quick     `ibmvs bench` at 1984x1312 bf16, eager (--no-compile, as before compile became the CUDA
#             default, so the rows compare with earlier leases): source chunk by size / all sources x NHWC kernel off / on,
#             then one profiled view with the 25 costliest kernels (QUICK_PROFILE_ENV: its settings;
#             QUICK_PROFILE=0 skips it; QUICK_RUNS="auto 1,0 0" picks the runs "CHUNK NHWC [VEC]";
#             VEC, the 4-pixels-per-thread update kernel, defaults to NHWC's value; then
#             benchmarks/tensor_peak.py on CUDA in bfloat16 and float32)
# Everything it produces goes under $OUT (logs.tar, weights_fp16.pt: only of the stages this call ran, though a
# warm machine keeps earlier calls' /tmp/run).
# A call brings back at most 8 files from $OUT: this script writes up to 5 (logs.tar and four weight exports),
# so a wrapper that adds its own must keep to 3 more (on 2026-12-25 a call wrote 11; the validation record and both
# weight exports did not come back).
set -uo pipefail
TRAIN_MIN=${1:-6}; shift || true
JOBS=" ${*:-train checks accuracy} "
OUT=${OUT:-/tmp/out}; LOG=/tmp/logs; rm -rf "$LOG"; mkdir -p "$OUT" "$LOG"  # (a warm machine keeps /tmp: no earlier call's logs)
source benchmarks/device_env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader | tee "$LOG/gpu.txt"
python3 -c "import torch,sys;print('torch',torch.__version__,'cuda',torch.version.cuda,'py',sys.version.split()[0])" | tee -a "$LOG/gpu.txt"
CARD=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -n1 | grep -oE 'H100|H200|A100|L40S' | tr A-Z a-z || true); CARD=${CARD:-gpu}
# (atomic: the background checks pack too, and a run cut off by its time limit keeps the last whole tar)
pack() { tar -cf "$OUT/.logs_$BASHPID.tar" -C "$LOG" . && mv -f "$OUT/.logs_$BASHPID.tar" "$OUT/logs.tar"; }
has() { [[ $JOBS == *" $1 "* ]]; }
T0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - T0 )) s] $*" | tee -a "$LOG/timeline.txt"; }

BG=""
if has checks; then
  ( stamp "checks: ext build"
    IBMVS_BACKEND=ext python3 -c "from ibmvs.ops import _ext; print('ext available:', _ext.available(True), _ext.build_info() if hasattr(_ext, 'build_info') else '')" > "$LOG/ext_build.log" 2>&1
    stamp "checks: ext tests"
    timeout 200 python3 -m pytest -q -rs -m gpu --continue-on-collection-errors tests/ 2>&1 | tail -n 80 > "$LOG/ext_tests.log"
    pack
    if [ "${NCCL_CHECK:-1}" = 1 ]; then stamp "checks: nccl"; timeout 150 bash benchmarks/nccl_check.sh > "$LOG/nccl.log" 2>&1; fi
    stamp "checks: done"; pack ) &
  BG=$!
fi

if has train; then
  RUN=/tmp/run
  COMMON="--data synthetic --device cuda --size ${TRAIN_SIZE:-320x256} --steps ${STEPS:-100000} --lr-schedule ${LR_SCHEDULE:-constant} \
          --grad-clip 1.0 --val-scenes ${VAL_SCENES:-6} --val-sources ${VAL_SOURCES:-4} --val-every ${VAL_EVERY:-300} --ckpt-every 100 --no-progress \
          --log-every 20 --warmup ${WARMUP:-50} --seed ${SEED:-0} ${KINDS:+--kinds $KINDS} ${LOSS_PIXELS:+--loss-pixels $LOSS_PIXELS}"
  S1=${S1_MIN:-2.5}; S2=${S2_MIN:-2.2}; S3=${S3_MIN:-1.6}
  R1="--scene-reuse ${S1_REUSE:-${REUSE:-1}}"; R2="--scene-reuse ${S2_REUSE:-${REUSE:-1}}"; R3="--scene-reuse ${S3_REUSE:-${REUSE:-1}}"
  H1="--hypotheses ${S1_HYP:-constant}"; B1="--batch ${S1_BATCH:-4}"; B2="--batch ${S2_BATCH:-4}"; B3="--batch ${S3_BATCH:-2}"
  INIT1=""; [ -f carry/init.pt ] && INIT1="--init carry/init.pt"
  # (say which weights a continuation starts from: a stale carry/init.pt went unnoticed once)
  if [ -n "$INIT1" ]; then
    if cmp -s carry/init.pt ibmvs/weights/ibmvs_default.pt; then stamp "train: init carry/init.pt = the shipped weights"
    else stamp "train: init carry/init.pt, NOT the shipped weights (sha256 $(sha256sum carry/init.pt | cut -c1-16))"; fi
  fi
  RAN=""  # the stages this call ran: only their folders are exported (a warm machine keeps earlier calls' /tmp/run)
  { if [ -f carry/resume_s3.pt ]; then
      stamp "train: stage 3 from carry/resume_s3.pt"
      python3 -m ibmvs_cli train --stage 3 --out $RUN/s3 --init carry/resume_s3.pt --max-minutes $S3 $B3 $R3 --lr 2e-5 $COMMON
      RAN="s3"
    else
      INIT2=$INIT1
      if [ "$S1" != 0 ]; then
        stamp "train: stage 1"
        python3 -m ibmvs_cli train --stage 1 --out $RUN/s1 --max-minutes $S1 $B1 $R1 $H1 --lr ${S1_LR:-2e-4} $INIT1 $COMMON
        RAN="$RAN s1"
        INIT2="--init $RUN/s1/last.pt"
      fi
      INIT3="--init $RUN/s2/last.pt"
      if [ "$S2" = 0 ]; then
        INIT3=$INIT2
      elif [ "${S2_RESUME:-0}" = 1 ] && [ -f $RUN/s2/last.pt ]; then
        stamp "train: stage 2 resumed from $RUN/s2/last.pt"
        python3 -m ibmvs_cli train --stage 2 --out $RUN/s2 --resume --max-minutes $S2 --no-progress
      else
        stamp "train: stage 2"
        python3 -m ibmvs_cli train --stage 2 --out $RUN/s2 $INIT2 --max-minutes $S2 $B2 $R2 --lr ${S2_LR:-1e-4} $COMMON
      fi
      [ "$S2" != 0 ] && RAN="$RAN s2"
      if [ "$S3" != 0 ] && [ "${S3_RESUME:-0}" = 1 ] && [ -f $RUN/s3/last.pt ]; then
        stamp "train: stage 3 resumed from $RUN/s3/last.pt"
        python3 -m ibmvs_cli train --stage 3 --out $RUN/s3 --resume --max-minutes $S3 --no-progress
        RAN="$RAN s3"
      elif [ "$S3" != 0 ]; then
        W3=""; [ "${S3_WNET_ONLY:-0}" = 1 ] && W3="--wnet-only"
        stamp "train: stage 3 ${W3}"
        python3 -m ibmvs_cli train --stage 3 --out $RUN/s3 $INIT3 --max-minutes $S3 $B3 $R3 --lr ${S3_LR:-2e-5} $W3 $COMMON ${S3_STEPS:+--steps $S3_STEPS}
        RAN="$RAN s3"
      fi
    fi; } > "$LOG/train.log" 2>&1
  stamp "train: done"
  for s in $RAN; do
    cp "$RUN/$s/metrics.jsonl" "$LOG/metrics_$s.jsonl" 2>/dev/null; cp "$RUN/$s/config.json" "$LOG/config_$s.json" 2>/dev/null
  done
  # stage 2's checkpoint too (mean fusion), in case stage 3's W-Net turns out no better than the mean
  for job in "s3 weights_fp16.pt final.pt,last.pt" "s2 weights_s2_fp16.pt final.pt,last.pt" \
             "s3 weights_best_fp16.pt best.pt" "s2 weights_s2_best_fp16.pt best.pt"; do
    read -r st name files <<< "$job"
    case " $RAN " in *" $st "*) ;; *) continue ;; esac
    for f in ${files//,/ }; do  # export only where the run left one of the files
      [ -f "$RUN/$st/$f" ] && { python3 benchmarks/export_weights.py "$RUN/$st" "$OUT/$name" --files "$files"; break; }
    done
  done
  pack
fi

if has accuracy; then
  stamp "accuracy"
  W=$OUT/weights_fp16.pt; [ -f "$W" ] || W=""
  timeout ${ACC_TIMEOUT:-100} python3 benchmarks/accuracy.py ${W:+--weights $W} --scenes ${ACC_SCENES:-2} \
      --max-minutes ${ACC_MIN:-1.0} --tag $CARD --out-dir "$LOG" > "$LOG/accuracy.log" 2>&1
  stamp "accuracy: done"; pack
fi
[ -n "$BG" ] && wait $BG
if has opsbench; then
  stamp "opsbench"
  timeout 150 python3 benchmarks/bench_ops.py --no-cpu --json "$LOG/ops_$CARD.json" ${OPS_ARGS:-} > "$LOG/opsbench.log" 2>&1
  stamp "opsbench: done"; pack
fi
if has bench; then
  stamp "bench"
  timeout $(( ${BENCH_MIN:-5} * 60 + 60 )) python3 benchmarks/bench_depth.py --out "$LOG" --max-minutes ${BENCH_MIN:-5} ${BENCH_ARGS:-} \
      > "$LOG/bench.log" 2>&1
  stamp "bench: done"; pack
fi
if has scaling; then
  stamp "scaling"
  timeout ${SCALE_TIMEOUT:-480} python3 benchmarks/multi_gpu_scaling.py --gpus 1,2,4,8 --views 48 --size 1984x1312 --iters 9 \
      --num-src 4 --dtype bfloat16 --out-dir /tmp/scaling ${SCALE_ARGS:-} > "$LOG/scaling.log" 2>&1
  cp /tmp/scaling/scaling.json /tmp/scaling/scaling.md "$LOG/" 2>/dev/null
  stamp "scaling: done"; pack
fi
if has levers; then
  stamp "levers"
  IFS=, read -ra RUNS <<< "${LEVER_RUNS:-eager:--no-compile,graphs:--no-compile --cuda-graphs,compile:--compile,compile_graphs:--compile --cuda-graphs}"
  for run in "${RUNS[@]}"; do
    tag=${run%%:*}; flags=${run#*:}
    timeout ${LEVER_TIMEOUT:-240} python3 -m ibmvs_cli bench --resolution ${LEVER_RES:-1984x1312} --dtype bfloat16 --warmup 2 \
        --repeats 3 --no-profile $flags --json > "$LOG/levers_$tag.json" 2> "$LOG/levers_$tag.log"
    stamp "levers: $tag rc $?"
    python3 -c "import json,sys; r=json.load(open(sys.argv[1])); m=r['memory']; print(sys.argv[2], 'ms', [round(x,1) for x in r['time']['view_ms_all']], 'median', round(r['time']['view_ms'],1), 'peak alloc GB', round(m['peak_allocated_bytes']/1e9,3), 'reserved GB', round(m['peak_reserved_bytes']/1e9,3), '<1%', r['accuracy']['under']['1%'], 'graphs', r.get('cuda_graphs'), r['warnings'])" \
        "$LOG/levers_$tag.json" $tag 2>&1 | tee -a "$LOG/levers.txt"
    pack
  done
  stamp "levers: done"
fi
if has quick; then
  stamp "quick"
  IFS=, read -ra RUNS <<< "${QUICK_RUNS:-auto 0,auto 1,0 0,0 1}"
  for run in "${RUNS[@]}"; do  # source chunk (auto = by image size), NHWC kernel off/on, 4-pixel update (default: as NHWC)
    set -- $run; A=""; [ "$1" != auto ] && A="--source-chunk $1"; V=${3:-$2}; tag="chunk_$1_nhwc_$2_vec_$V"
    IBMVS_NHWC_KERNEL=$2 IBMVS_VEC_UPDATE=$V timeout 60 python3 -m ibmvs_cli bench --resolution 1984x1312 --dtype bfloat16 --no-compile --warmup 1 \
        --repeats 2 --no-profile $A --json > "$LOG/bench_$tag.json" 2> "$LOG/bench_$tag.log"
    python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[2], r['levers'], 'ms', round(r['time']['view_ms'],1), 'peak GB', round(r['memory']['peak_allocated_bytes']/1e9,2), '<1%', r['accuracy']['under']['1%'])" \
        "$LOG/bench_$tag.json" $tag 2>&1 | tee -a "$LOG/quick.txt"
    pack
  done
  for dt in bfloat16 float32; do  # peak per chunking configuration (benchmarks/tensor_peak.py), this card
    timeout 60 python3 benchmarks/tensor_peak.py --device cuda --dtype $dt --resolution 1984x1312 \
        --json "$LOG/tensor_peak_${CARD}_$dt.json" 2>&1 | tee -a "$LOG/quick.txt"
  done; pack
  [ "${QUICK_PROFILE:-1}" = 1 ] && env ${QUICK_PROFILE_ENV:-IBMVS_NHWC_KERNEL=1 IBMVS_VEC_UPDATE=1} timeout 90 python3 -m ibmvs_cli bench --resolution 1984x1312 --dtype bfloat16 --no-compile \
      --warmup 1 --repeats 1 --kernels 25 > "$LOG/bench_profile.txt" 2>&1
  stamp "quick: done"; pack
fi
pack
ls -la "$OUT"; cat "$LOG/timeline.txt"; tail -n 4 "$LOG"/*.log
