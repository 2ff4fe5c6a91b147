"""benchmarks/sparse_depth_check.py: depth maps against the sparse points of a workspace, on a fabricated
workspace whose depth at each point's pixel is known (exact, 1.5 % off, 10 % off, missing)."""
from __future__ import annotations

import numpy as np
from click.testing import CliRunner

from ibmvs.io.colmap import Camera, Image, Point3D, SparseModel, write_model
from ibmvs.io.dense import write_dense_map
from tests.benchmark_script import load_benchmark

check = load_benchmark("sparse_depth_check")


def _workspace(tmp_path):
    W, H, fx, fy, cx, cy = 40, 30, 50.0, 52.0, 20.0, 15.0
    cam = Camera(1, "PINHOLE", W, H, np.array([fx, fy, cx, cy]))
    # camera at the origin looking down +z, rotated 90 degrees about z (q = (cos 45, 0, 0, sin 45))
    q = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    img = Image(1, q, np.array([0.1, -0.2, 0.3]), 1, "a.png")
    R = img.rotation()
    pixels = [(5.5, 4.5, 2.0), (30.2, 20.7, 3.0), (12.9, 25.1, 4.0), (35.0, 8.0, 5.0), (20.0, 15.0, 6.0)]
    points, ids, xys = {}, [], []
    for k, (u, v, z) in enumerate(pixels):
        Xc = np.array([(u - cx) / fx * z, (v - cy) / fy * z, z])
        points[k + 1] = Point3D(k + 1, R.T @ (Xc - img.tvec), np.zeros(3, np.uint8), 0.1,
                                np.array([1]), np.array([k]))
        ids.append(k + 1)
        xys.append((u, v))
    img.xys, img.point3D_ids = np.array(xys), np.array(ids)
    write_model(SparseModel({1: cam}, {1: img}, points), tmp_path / "sparse")
    depth = np.zeros((H, W), np.float32)
    factors = [1.0, 1.015, 1.10, 0.0, 1.0]  # exact, 1.5 % off, 10 % off, no estimate, exact
    for (u, v, z), f in zip(pixels, factors):
        depth[int(v), int(u)] = z * f
    (tmp_path / "stereo" / "depth_maps").mkdir(parents=True)
    write_dense_map(tmp_path / "stereo" / "depth_maps" / "a.png.photometric.bin", depth)
    return tmp_path


def test_errors_at_the_projected_pixels(tmp_path):
    ws = _workspace(tmp_path)
    errors, projected = check.sparse_depth_errors(ws)
    assert projected == 5
    np.testing.assert_allclose(np.sort(errors), [0.0, 0.0, 0.015, 0.10], atol=1e-6)
    s = check.summary(errors, projected)
    assert s["with_estimate"] == 80.0
    assert (s["under_1"], s["under_2"], s["under_5"]) == (50.0, 75.0, 75.0)


def test_cli_prints_the_summary(tmp_path):
    ws = _workspace(tmp_path)
    res = CliRunner().invoke(check.main, [str(ws), "--json", str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    assert "5 points, 80.0 % with an estimate" in res.output and "50.0 / 75.0 / 75.0" in res.output
    assert (tmp_path / "r.json").is_file()
