#!/usr/bin/env bash
# One rank through torchrun on one GPU (NCCL): reconstruct and a training step, compared with a
# plain single process. Run on the GPU machine from the repo root with ibmvs_cli importable.
set -euo pipefail
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
DEV=${DEV:-cuda}; BACKEND=$([ "$DEV" = cpu ] && echo gloo || echo nccl)
W=${NCCL_WORK:-/tmp/nccl}; rm -rf "$W"; mkdir -p "$W"
python3 -m ibmvs_cli synth --out "$W/scene" --kind object --views 6 --size 192x144 --seed 901 --device $DEV
COMMON=(--images "$W/scene/images" --sparse "$W/scene/sparse/0" --device $DEV --iters 4 --no-previews --max-size 192)
python3 -m ibmvs_cli reconstruct "${COMMON[@]}" --out "$W/single.ply" --workspace "$W/ws_single"
torchrun --standalone --nproc-per-node 1 -m ibmvs_cli reconstruct "${COMMON[@]}" --out "$W/rank.ply" --workspace "$W/ws_rank"
python3 - "$W" "$BACKEND" <<'PY'
import json, sys, pathlib, numpy as np
from plyfile import PlyData
w = pathlib.Path(sys.argv[1])
a, b = (PlyData.read(str(w / n))["vertex"].data for n in ("single.ply", "rank.ply"))
print("points single", len(a), "torchrun", len(b))
same = len(a) == len(b) and all(np.array_equal(a[f], b[f]) for f in a.dtype.names)
print("clouds identical:", same)
s = json.loads((w / "ws_rank" / "ibmvs_summary.json").read_text())
print("ranks:", s.get("ranks"))
assert s["ranks"]["backend"] == sys.argv[2], s.get("ranks")
PY
torchrun --standalone --nproc-per-node 1 -m ibmvs_cli train --stage 2 --data synthetic --device $DEV --size 128x96 \
    --batch 2 --steps 3 --val-scenes 1 --no-progress --log-every 1 --out "$W/train"
python3 -c "import json,sys; r=[json.loads(l) for l in open('$W/train/metrics.jsonl')]; print(len(r), 'metric records; last:', r[-1])"
ls "$W/train"
echo "nccl check: ok"
