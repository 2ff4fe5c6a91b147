# the Lund door through ibmvs reconstruct (CPU defaults: 427x640, S=4, T=9, 2:2) per weights, then its sparse-point check
for w in "$@"; do
  n=$(basename $w .pt)
  python -m ibmvs_cli reconstruct --images /work/shared/data/lund_door/images --sparse /work/shared/data/lund_door/colmap_ground_truth \
    --out /tmp/lund_$n/cloud.ply --no-previews --weights $w > /tmp/lund_$n.log 2>&1
  python benchmarks/sparse_depth_check.py /tmp/lund_$n/cloud_workspace --json benchmarks/results/finer_narrow_2026-12-25_s47/lund_$n.json
done
