"""Per-iteration decisions of the shipped network at the Lund door's sparse points (GT = each point's z in the view),
the paper's algorithm (no coarse start), T = 9, S = 4, with reconstruct's views, sources and ranges (its workspace,
argv[1]); views argv[2:] (names). Also the shares under 1 % of the network and of the plane sweep's maps (argv[1]'s
sibling /tmp/lund_ps) at the same points."""
import json, sys
from pathlib import Path
import numpy as np, torch
from ibmvs.eval.decisions import decision_trace, pool_traces
from ibmvs.geometry import relative_pose
from ibmvs.io.colmap import read_model
from ibmvs.io.dense import read_dense_map
from ibmvs.io.images import load_image
from ibmvs.io.camera_models import split_params
from ibmvs.model import DEFAULT_WEIGHTS, ViewCameras, estimate_depth, load_model
torch.set_num_threads(2)
ws = Path(sys.argv[1]); model = read_model(ws / "sparse"); by_name = {im.name: im for im in model.images.values()}
net = load_model(DEFAULT_WEIGHTS, "cpu").eval()
def cam(im):
    c = model.cameras[im.camera_id]; fx, fy, cx, cy, _ = split_params(c.model, c.params)
    return torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64), torch.from_numpy(im.rotation()), torch.from_numpy(im.tvec)
img = lambda n: torch.from_numpy(np.ascontiguousarray(load_image(ws / "images" / n))).permute(2, 0, 1).float()
traces, tot = [], np.zeros(3)
for name in sys.argv[2:]:
    im = by_name[name]; key = json.loads((ws / "stereo" / "ibmvs_state" / f"{name}.json").read_text())["key"]
    srcs = [by_name[n] for n in key["sources"]]
    K, R, t = cam(im); Ks, Rs, ts = (torch.stack(x) for x in zip(*[cam(s) for s in srcs]))
    rR, rt = relative_pose(R, t, Rs, ts)
    ref = img(name); H, W = ref.shape[-2:]
    ids = np.unique(im.point3D_ids[im.point3D_ids >= 0])
    Xc = np.stack([model.points3D[int(i)].xyz for i in ids]) @ im.rotation().T + im.tvec
    u = K[0, 0].item() * Xc[:, 0] / Xc[:, 2] + K[0, 2].item(); v = K[1, 1].item() * Xc[:, 1] / Xc[:, 2] + K[1, 2].item()
    col, row = np.floor(u).astype(int), np.floor(v).astype(int); ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    gt = torch.zeros(H, W); gt[row[ok], col[ok]] = torch.from_numpy(Xc[ok, 2]).float()  # one point per pixel (the last)
    cams = ViewCameras(K.float()[None], Ks.float()[None], rR.float()[None], rt.float()[None])
    lo, hi = key["depth_range"]
    with torch.no_grad():
        out = estimate_depth(net, ref[None], torch.stack([img(s.name) for s in srcs])[None], cams, torch.tensor([lo]),
                             torch.tensor([hi]), 9, return_history=True, coarse_start=())
    traces.append(decision_trace(out.history, gt, lo, hi, net.cfg.fusion))
    g = gt.numpy(); m = g > 0; d = out.depth[0, 0].numpy()
    ps = read_dense_map(Path("/tmp/lund_ps/stereo/depth_maps") / f"{name}.photometric.bin")
    a, p = (np.abs(x[m] - g[m]) < 0.01 * g[m] for x in (d, ps))
    tot += [a.sum(), p.sum(), m.sum()]
    print(name, f"{m.sum()} points: network {100 * a.mean():.1f}, plane sweep {100 * p.mean():.1f} under 1 %;"
          f" plane sweep right, network wrong {100 * (p & ~a).mean():.1f}, the reverse {100 * (a & ~p).mean():.1f}", flush=True)
print(f"pooled: network {100 * tot[0] / tot[2]:.1f}, plane sweep {100 * tot[1] / tot[2]:.1f} under 1 %")
for r in pool_traces(traces):
    print(f"t {r['t']}: fused decisions right {100 * r['fused_correct']:.1f}, sources {100 * r['source_correct']:.1f}, in reach {100 * r['in_reach']:.1f}")
