"""The plane sweep (accuracy.py's: 256 planes, NCC 7x7, top ceil(S/2), winner-take-all) on the Lund door with the
same views, sources, depth ranges and undistorted 427x640 cameras that `ibmvs reconstruct` used (read from its
workspace, argv[1]); writes a workspace argv[2] with the plane sweep's depth maps for sparse_depth_check.py."""
import json, shutil, sys, time
from pathlib import Path
import numpy as np, torch
from ibmvs.baselines.plane_sweep import plane_sweep_depth
from ibmvs.geometry import relative_pose
from ibmvs.io.colmap import read_model
from ibmvs.io.dense import write_dense_map
from ibmvs.io.images import load_image
from ibmvs.io.camera_models import split_params
torch.set_num_threads(2)
src_ws, out = Path(sys.argv[1]), Path(sys.argv[2])
shutil.rmtree(out, ignore_errors=True)
shutil.copytree(src_ws / "sparse", out / "sparse")
(out / "stereo" / "depth_maps").mkdir(parents=True)
model = read_model(src_ws / "sparse")
by_name = {im.name: im for im in model.images.values()}
def cam(im):
    c = model.cameras[im.camera_id]; fx, fy, cx, cy, _ = split_params(c.model, c.params)
    K = torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64)
    return K, torch.from_numpy(im.rotation()), torch.from_numpy(im.tvec)
def img(name):
    return torch.from_numpy(np.ascontiguousarray(load_image(src_ws / "images" / name))).permute(2, 0, 1).float()
for name, im in by_name.items():
    key = json.loads((src_ws / "stereo" / "ibmvs_state" / f"{name}.json").read_text())["key"]
    srcs = [by_name[n] for n in key["sources"]]
    K, R, t = cam(im)
    Ks, Rs, ts = (torch.stack(x) for x in zip(*[cam(s) for s in srcs]))
    rR, rt = relative_pose(R, t, Rs, ts)
    t0 = time.time()
    d = plane_sweep_depth(img(name), torch.stack([img(s.name) for s in srcs]), K.float(), Ks.float(), rR.float(), rt.float(),
                          *key["depth_range"], num_planes=256, window=7)
    write_dense_map(out / "stereo" / "depth_maps" / f"{name}.photometric.bin", d.numpy().astype(np.float32))
    print(name, "%.1f s" % (time.time() - t0), flush=True)
