"""ibmvs.eval.cloud and ``ibmvs eval cloud`` against brute force and constructed cases."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from ibmvs.errors import InputError
from ibmvs.eval.cloud import evaluate_cloud
from ibmvs_cli.main import cli


# ---------------------------------------------------------------------------------------------
# Independent reference: O(N M) distances and per-voxel averaging with dicts and loops.


def brute_nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each row of a to the nearest row of b, float64, by the full matrix."""
    if len(b) == 0:
        return np.full(len(a), np.inf)
    diff = a[:, None, :].astype(np.float64) - b[None, :, :].astype(np.float64)
    return np.sqrt((diff**2).sum(-1)).min(axis=1)


def brute_voxel_share(points: np.ndarray, hit: list[bool], voxel: float) -> float:
    """Per-voxel share of hits, averaged over the cells of two grids (offsets 0 and 0.5 cell)."""
    if len(points) == 0:
        return 0.0
    ratios = []
    for shift in (0.0, 0.5):
        cells: dict[tuple, list[int]] = {}
        for p, h in zip(points.tolist(), hit):
            key = tuple(math.floor(x / voxel + shift) for x in p)
            c = cells.setdefault(key, [0, 0])
            c[0] += 1
            c[1] += int(h)
        ratios += [hits / count for count, hits in cells.values()]
    return sum(ratios) / len(ratios)


def brute_evaluate(recon, gt, tolerances, voxel, max_dist=None):
    d_acc = brute_nearest(recon, gt)
    d_comp = brute_nearest(gt, recon)
    per = []
    for t in sorted(tolerances):
        p = brute_voxel_share(recon, [d <= t for d in d_acc], voxel)
        r = brute_voxel_share(gt, [d <= t for d in d_comp], voxel)
        per.append((t, p, r, 0.0 if p == 0 and r == 0 else 2 * p * r / (p + r)))

    def mean(d):
        kept = [x for x in d if max_dist is None or x < max_dist]
        return sum(kept) / len(kept) if kept else math.nan

    return per, mean(d_acc), mean(d_comp)


def random_clouds(seed: int, n_gt: int = 300, n_recon: int = 200):
    """GT in the unit cube; recon = noisy subset of GT plus some outliers."""
    rng = np.random.default_rng(seed)
    gt = rng.random((n_gt, 3))
    gt[: n_gt // 3] *= 0.2  # a dense cluster, so that per-voxel averaging matters
    idx = rng.choice(n_gt, n_recon - 20, replace=False)
    recon = gt[idx] + rng.normal(0, 0.03, (len(idx), 3))
    recon = np.concatenate([recon, rng.random((20, 3)) * 1.5 - 0.25])
    return recon, gt


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("voxel,max_dist", [(0.1, None), (0.25, 0.08), (None, None)])
def test_matches_brute_force(seed, voxel, max_dist):
    recon, gt = random_clouds(seed)
    tols = (0.05, 0.02, 0.1)  # unsorted on purpose
    res = evaluate_cloud(recon, gt, tols, voxel_size=voxel, max_dist=max_dist)
    per, mean_acc, mean_comp = brute_evaluate(recon, gt, tols, voxel if voxel else 0.02, max_dist)
    assert res["voxel_size"] == (voxel if voxel else 0.02)
    assert [r["tolerance"] for r in res["per_tolerance"]] == [0.02, 0.05, 0.1]
    for r, (t, p, c, f) in zip(res["per_tolerance"], per):
        assert r["accuracy"] == pytest.approx(p, abs=1e-12)
        assert r["completeness"] == pytest.approx(c, abs=1e-12)
        assert r["f1"] == pytest.approx(f, abs=1e-12)
    # the random case is not degenerate: some but not all points are within the tolerances
    assert 0 < res["per_tolerance"][0]["accuracy"] < 1
    assert 0 < res["per_tolerance"][0]["completeness"] < 1
    assert res["mean_accuracy_distance"] == pytest.approx(mean_acc, rel=1e-12)
    assert res["mean_completeness_distance"] == pytest.approx(mean_comp, rel=1e-12)
    assert res["overall_distance"] == pytest.approx((mean_acc + mean_comp) / 2, rel=1e-12)
    d_acc = brute_nearest(recon, gt)
    if max_dist is None:
        assert res["accuracy_outlier_share"] == 0.0
    else:
        assert res["accuracy_outlier_share"] == pytest.approx(np.mean(d_acc >= max_dist))
        assert 0 < res["accuracy_outlier_share"] < 1
    for r, t in zip(res["per_tolerance"], (0.02, 0.05, 0.1)):
        assert r["accuracy_unweighted"] == pytest.approx(np.mean(d_acc <= t))


def test_float32_input_and_negative_coordinates():
    recon, gt = random_clouds(5)
    recon, gt = (recon - 0.7).astype(np.float32), (gt - 0.7).astype(np.float32)
    res = evaluate_cloud(recon, gt, (0.03,), voxel_size=0.1)
    per, _, _ = brute_evaluate(recon.astype(np.float64), gt.astype(np.float64), (0.03,), 0.1)
    assert res["per_tolerance"][0]["accuracy"] == pytest.approx(per[0][1], abs=1e-12)
    assert res["per_tolerance"][0]["completeness"] == pytest.approx(per[0][2], abs=1e-12)


def plane_grid(n: int = 20, spacing: float = 0.1) -> np.ndarray:
    """``n x n`` points on the plane z = 0.05 at cell centres of a grid of the given spacing."""
    u = (np.arange(n) + 0.5) * spacing
    x, y = np.meshgrid(u, u, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.05)], axis=1)


def test_identical_clouds():
    pts = plane_grid()
    res = evaluate_cloud(pts, pts, (0.01, 0.02))
    for r in res["per_tolerance"]:
        assert (r["accuracy"], r["completeness"], r["f1"]) == (1.0, 1.0, 1.0)
    assert res["mean_accuracy_distance"] == 0.0 and res["overall_distance"] == 0.0


def test_shift_by_one_and_a_half_tolerances():
    tol = 0.01
    gt = plane_grid(spacing=0.1)  # neighbours 10 tol apart: the nearest point is the shifted twin
    recon = gt + np.array([0.0, 0.0, 1.5 * tol])
    res = evaluate_cloud(recon, gt, (tol, 2 * tol))
    at_tol, at_2tol = res["per_tolerance"]
    assert at_tol["accuracy"] == 0.0 and at_tol["completeness"] == 0.0 and at_tol["f1"] == 0.0
    assert at_2tol["accuracy"] == 1.0 and at_2tol["completeness"] == 1.0 and at_2tol["f1"] == 1.0
    assert res["mean_accuracy_distance"] == pytest.approx(1.5 * tol)
    assert res["mean_completeness_distance"] == pytest.approx(1.5 * tol)


def test_half_of_gt_missing():
    gt = plane_grid(n=20, spacing=0.05)  # 1 m x 1 m, 4 points per 0.1 voxel column
    recon = gt[gt[:, 0] < 0.5]
    res = evaluate_cloud(recon, gt, (0.01,), voxel_size=0.1)
    r = res["per_tolerance"][0]
    assert r["accuracy"] == 1.0
    assert r["completeness"] == pytest.approx(0.5, abs=0.03)
    assert r["completeness_unweighted"] == 0.5
    assert r["f1"] == pytest.approx(2 * 0.5 / 1.5, abs=0.03)


def test_per_voxel_averaging_known_answer():
    # 100 GT points in one voxel (complete) and 1 GT point far away (incomplete): both grids have
    # two cells, so completeness = (1 + 0 + 1 + 0) / 4 while the plain point share is 100 / 101.
    rng = np.random.default_rng(0)
    cluster = 0.25 + 0.1 * rng.random((100, 3))  # within [0.25, 0.35]: one cell in both grids
    lone = np.array([[5.25, 0.25, 0.25]])
    gt = np.concatenate([cluster, lone])
    res = evaluate_cloud(cluster, gt, (0.001,), voxel_size=1.0)
    r = res["per_tolerance"][0]
    assert r["completeness"] == pytest.approx(0.5)
    assert r["completeness_unweighted"] == pytest.approx(100 / 101)
    assert r["accuracy"] == 1.0


def test_tolerance_is_inclusive_and_max_dist_excludes():
    gt = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    recon = np.array([[0.0, 0.0, 0.5], [10.0, 0.0, 3.0]])
    res = evaluate_cloud(recon, gt, (0.5,), voxel_size=100.0, max_dist=2.0)
    r = res["per_tolerance"][0]
    assert r["accuracy"] == pytest.approx(0.5)  # one voxel per grid holding both points
    assert res["mean_accuracy_distance"] == pytest.approx(0.5)  # the 3.0 is left out (DTU)
    assert res["accuracy_outlier_share"] == pytest.approx(0.5)


def test_empty_reconstruction():
    res = evaluate_cloud(np.zeros((0, 3)), plane_grid(), (0.01,))
    r = res["per_tolerance"][0]
    assert (r["accuracy"], r["completeness"], r["f1"]) == (0.0, 0.0, 0.0)
    assert math.isnan(res["mean_accuracy_distance"]) and math.isnan(res["overall_distance"])


@pytest.mark.parametrize(
    "recon,gt,kw",
    [
        (np.zeros((5, 2)), np.zeros((5, 3)), {}),
        (np.zeros((5, 3)), np.zeros((0, 3)), {}),
        (np.array([[0.0, np.nan, 0.0]]), np.zeros((5, 3)), {}),
        (np.zeros((5, 3)), np.zeros((5, 3)), {"tolerances": (0.01, -1.0)}),
        (np.zeros((5, 3)), np.zeros((5, 3)), {"tolerances": ()}),
        (np.zeros((5, 3)), np.zeros((5, 3)), {"voxel_size": 0.0}),
        (np.zeros((5, 3)), np.zeros((5, 3)), {"max_dist": float("inf")}),
    ],
)
def test_bad_input_raises_input_error(recon, gt, kw):
    with pytest.raises(InputError):
        evaluate_cloud(recon, gt, **kw)


# ---------------------------------------------------------------------------------------------
# CLI


def write_ply(path, xyz):
    from plyfile import PlyData, PlyElement

    v = np.empty(len(xyz), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    v["x"], v["y"], v["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    PlyData([PlyElement.describe(v, "vertex")]).write(str(path))


def test_cli_json(tmp_path):
    recon, gt = random_clouds(3)
    recon, gt = recon.astype(np.float32), gt.astype(np.float32)
    write_ply(tmp_path / "recon.ply", recon)
    write_ply(tmp_path / "gt.ply", gt)
    args = ["eval", "cloud", "--cloud", str(tmp_path / "recon.ply"), "--gt", str(tmp_path / "gt.ply")]
    out = CliRunner().invoke(cli, args + ["--tol", "0.02,0.05", "--voxel", "0.1", "--json"])
    assert out.exit_code == 0, out.output
    res = json.loads(out.output)
    ref = evaluate_cloud(recon, gt, (0.02, 0.05), voxel_size=0.1)
    assert res["num_recon"] == 200 and res["num_gt"] == 300
    for a, b in zip(res["per_tolerance"], ref["per_tolerance"]):
        assert a["accuracy"] == pytest.approx(b["accuracy"]) and a["f1"] == pytest.approx(b["f1"])
    assert res["mean_completeness_distance"] == pytest.approx(ref["mean_completeness_distance"])
    table = CliRunner().invoke(cli, args + ["--max-dist", "0.2"])
    assert table.exit_code == 0, table.output
    assert "accuracy" in table.output and "F1" in table.output and "left out" in table.output


@pytest.mark.parametrize(
    "extra",
    [
        ["--tol", "abc"],
        ["--tol", "0.01,-2"],
        ["--voxel", "-1"],
        ["--gt", "/nonexistent/gt.ply"],
        ["--gt", "GARBAGE"],
    ],
)
def test_cli_bad_input_exit_2(tmp_path, extra):
    write_ply(tmp_path / "a.ply", plane_grid())
    (tmp_path / "garbage.ply").write_bytes(b"ply\nformat nonsense\n\x00\x01")
    extra = [str(tmp_path / "garbage.ply") if x == "GARBAGE" else x for x in extra]
    args = ["eval", "cloud", "--cloud", str(tmp_path / "a.ply"), "--gt", str(tmp_path / "a.ply")]
    proc = subprocess.run([sys.executable, "-m", "ibmvs_cli"] + args + extra, capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1, proc.stderr
