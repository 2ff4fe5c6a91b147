"""ibmvs.eval.depth and ``ibmvs eval depth`` against a float64 loop and analytic cases."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from ibmvs.errors import InputError
from ibmvs.eval.depth import depth_metrics, evaluate_depth_dirs, pooled_depth_metrics, resize_nearest
from ibmvs_cli.main import cli

THRESHOLDS = (0.01, 0.02, 0.05)


def brute_metrics(pred, gt, mask=None, thresholds=THRESHOLDS):
    """Pixel-by-pixel float64 loop with the documented definitions."""
    n_valid = n_pred = 0
    sum_rel = sum_inv = 0.0
    under = [0] * len(thresholds)
    inv_under = [0] * len(thresholds)
    for i in range(gt.shape[0]):
        for j in range(gt.shape[1]):
            g, d = float(gt[i, j]), float(pred[i, j])
            if not (math.isfinite(g) and g > 0) or (mask is not None and not mask[i, j]):
                continue
            n_valid += 1
            if not (math.isfinite(d) and d > 0):
                rel = inv = math.inf  # missing: wrong for every threshold
            else:
                n_pred += 1
                rel = abs(d - g) / g
                inv = abs(1 / d - 1 / g) / (1 / g)
                sum_rel += rel
                sum_inv += inv
            for k, t in enumerate(thresholds):
                under[k] += rel < t
                inv_under[k] += inv < t
    return n_valid, n_pred, sum_rel / n_pred, sum_inv / n_pred, [u / n_valid for u in under], [
        u / n_valid for u in inv_under
    ]


def random_pair(seed, h=24, w=32):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(1.0, 20.0, (h, w))
    pred = gt * (1 + rng.normal(0, 0.03, (h, w)))
    gt[rng.random((h, w)) < 0.1] = 0.0  # no GT
    gt[0, :3] = [np.nan, np.inf, -1.0]
    pred[rng.random((h, w)) < 0.1] = 0.0  # missing predictions
    pred[1, :3] = [np.nan, -np.inf, -2.0]
    return pred.astype(np.float32), gt.astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("use_mask", [False, True])
def test_matches_float64_loop(seed, use_mask):
    pred, gt = random_pair(seed)
    mask = np.random.default_rng(seed + 10).random(gt.shape) < 0.7 if use_mask else None
    m = depth_metrics(pred, gt, mask=mask)
    n_valid, n_pred, abs_rel, inv_rel, under, inv_under = brute_metrics(pred, gt, mask)
    assert m["num_valid"] == n_valid and m["num_predicted"] == n_pred
    assert 0 < n_pred < n_valid
    assert m["completeness"] == pytest.approx(n_pred / n_valid)
    assert m["missing"] == pytest.approx(1 - n_pred / n_valid)
    assert m["abs_rel"] == pytest.approx(abs_rel, rel=1e-12)
    assert m["inv_abs_rel"] == pytest.approx(inv_rel, rel=1e-12)
    assert list(m["under"].values()) == pytest.approx(under, abs=1e-15)
    assert list(m["inv_under"].values()) == pytest.approx(inv_under, abs=1e-15)
    assert list(m["under"]) == ["1%", "2%", "5%"]
    assert 0 < m["under"]["1%"] < m["under"]["5%"] < 1


def test_analytic_scale_error():
    gt = np.linspace(0.5, 30.0, 48 * 64).reshape(48, 64)
    m = depth_metrics(gt * 1.015, gt)
    assert m["under"] == {"1%": 0.0, "2%": 1.0, "5%": 1.0}
    assert m["abs_rel"] == pytest.approx(0.015)
    # inverse depth: |1/(1.015 g) - 1/g| * g = 1 - 1/1.015 = 0.01478
    assert m["inv_abs_rel"] == pytest.approx(1 - 1 / 1.015)
    assert m["inv_under"] == {"1%": 0.0, "2%": 1.0, "5%": 1.0}
    assert m["completeness"] == 1.0 and m["missing"] == 0.0


def test_missing_pixels_count_as_wrong_but_not_in_the_mean():
    gt = np.full((4, 4), 2.0)
    pred = gt.copy()
    pred[:2] = 0.0  # half missing, the other half exact
    m = depth_metrics(pred, gt)
    assert m["completeness"] == 0.5 and m["missing"] == 0.5
    assert m["abs_rel"] == 0.0
    assert m["under"]["1%"] == 0.5


def test_no_valid_pixels_gives_nan():
    m = depth_metrics(np.ones((3, 3)), np.zeros((3, 3)))
    assert m["num_valid"] == 0 and math.isnan(m["abs_rel"]) and math.isnan(m["under"]["1%"])


@pytest.mark.parametrize("pred,gt", [(np.ones((3, 4)), np.ones((4, 3))), (np.ones((3,)), np.ones((3,)))])
def test_bad_shapes(pred, gt):
    with pytest.raises(InputError):
        depth_metrics(pred, gt)


def test_resize_nearest_pixel_centres():
    a = np.arange(4.0).reshape(2, 2)
    up = resize_nearest(a, 4, 4)
    assert np.array_equal(up, np.kron(a, np.ones((2, 2))))
    b = np.arange(16.0).reshape(4, 4)
    down = resize_nearest(b, 2, 2)  # centres 0.5, 1.5 of the 2-grid -> 1, 3 of the 4-grid
    assert np.array_equal(down, b[[1, 3]][:, [1, 3]])


# ---------------------------------------------------------------------------------------------
# Folders of maps. Files are written here by hand from the format descriptions (FORMATS.md).


def write_colmap_bin(path, depth):
    h, w = depth.shape
    with open(path, "wb") as f:
        f.write(f"{w}&{h}&1&".encode())
        f.write(depth.astype("<f4").tobytes())


def write_pfm(path, depth):
    h, w = depth.shape
    with open(path, "wb") as f:
        f.write(f"Pf\n{w} {h}\n-1.0\n".encode())
        f.write(np.flipud(depth).astype("<f4").tobytes())


@pytest.fixture
def dirs(tmp_path):
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gt"
    pred_dir.mkdir()
    gt_dir.mkdir()
    p1, g1 = random_pair(0, 12, 16)
    p2, g2 = random_pair(1, 8, 10)
    write_colmap_bin(pred_dir / "DSC_1.JPG.geometric.bin", p1)
    write_colmap_bin(pred_dir / "DSC_1.JPG.photometric.bin", g1 * 1.015)
    np.save(pred_dir / "DSC_2.npy", p2)
    np.save(pred_dir / "only_pred.npy", p2)
    (pred_dir / "notes.txt").write_text("not a map")
    write_pfm(gt_dir / "DSC_1.pfm", g1)
    write_pfm(gt_dir / "DSC_2.png.pfm", g2)
    np.save(gt_dir / "only_gt.npy", g2)
    return pred_dir, gt_dir, (p1, g1, p2, g2)


def test_pooled_metrics_constructed_case():
    g1, d1 = np.full((2, 2), 10.0), np.full((2, 2), 10.05)  # 0.5 % error
    g2, d2 = np.full((1, 4), 10.0), np.array([[0.0, 10.3, 10.3, 10.3]])  # one missing, three at 3 %
    pooled, per_view = pooled_depth_metrics([d1, d2], [g1, g2])
    assert pooled["num_valid"] == 8 and pooled["num_predicted"] == 7
    assert pooled["under"] == pytest.approx({"1%": 4 / 8, "2%": 4 / 8, "5%": 7 / 8})
    assert pooled["abs_rel"] == pytest.approx((4 * 0.005 + 3 * 0.03) / 7)
    assert pooled["completeness"] == pytest.approx(7 / 8)
    assert per_view[1]["num_predicted"] == 3 and per_view[1]["under"] == pytest.approx({"1%": 0, "2%": 0, "5%": 3 / 4})
    # a mask drops pixels from both the valid and the predicted counts
    pooled_m, _ = pooled_depth_metrics([d1, d2], [g1, g2], masks=[None, np.array([[True, True, False, False]])])
    assert pooled_m["num_valid"] == 6 and pooled_m["num_predicted"] == 5
    with pytest.raises(ValueError):
        pooled_depth_metrics([d1], [g1, g2])


def test_dirs_match_views_across_formats(dirs):
    pred_dir, gt_dir, (p1, g1, p2, g2) = dirs
    res = evaluate_depth_dirs(pred_dir, gt_dir)
    assert list(res["views"]) == ["DSC_1", "DSC_2"]
    assert res["unmatched_pred"] == ["only_pred"] and res["unmatched_gt"] == ["only_gt"]
    for view, (p, g) in {"DSC_1": (p1, g1), "DSC_2": (p2, g2)}.items():
        ref = depth_metrics(p, g)
        got = res["views"][view]
        assert got["num_valid"] == ref["num_valid"] and got["abs_rel"] == pytest.approx(ref["abs_rel"])
        assert got["under"] == pytest.approx(ref["under"])
    # overall is pixel-weighted: the same as one map made of all pixels
    both = depth_metrics(np.concatenate([p1.ravel(), p2.ravel()])[None], np.concatenate([g1.ravel(), g2.ravel()])[None])
    for key in ("num_valid", "num_predicted", "completeness", "abs_rel", "inv_abs_rel"):
        assert res["overall"][key] == pytest.approx(both[key], rel=1e-12)
    assert res["overall"]["under"] == pytest.approx(both["under"])
    assert res["overall"]["inv_under"] == pytest.approx(both["inv_under"])


def test_dirs_photometric_kind(dirs):
    pred_dir, gt_dir, _ = dirs
    res = evaluate_depth_dirs(pred_dir, gt_dir, kind="photometric")
    assert res["views"]["DSC_1"]["under"] == {"1%": 0.0, "2%": 1.0, "5%": 1.0}


def test_dirs_colmap_workspace_and_resize(tmp_path):
    ws, gt_dir = tmp_path / "ws", tmp_path / "gt"
    (ws / "stereo" / "depth_maps").mkdir(parents=True)
    gt_dir.mkdir()
    gt = np.kron(np.arange(1.0, 13.0).reshape(3, 4), np.ones((2, 2)))  # 6 x 8
    write_colmap_bin(ws / "stereo" / "depth_maps" / "a.png.geometric.bin", np.arange(1.0, 13.0).reshape(3, 4))
    np.save(gt_dir / "a.npy", gt)
    res = evaluate_depth_dirs(ws, gt_dir)
    assert res["resized"] == ["a"] and res["views"]["a"]["abs_rel"] == 0.0
    with pytest.raises(InputError, match="resize refused"):
        evaluate_depth_dirs(ws, gt_dir, resize="refuse")
    np.save(gt_dir / "a.npy", np.ones((6, 16)))  # other aspect ratio
    with pytest.raises(InputError, match="aspect"):
        evaluate_depth_dirs(ws, gt_dir)


def test_dirs_bad_input(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    with pytest.raises(InputError, match="no depth maps found"):
        evaluate_depth_dirs(a, b)
    np.save(a / "x.npy", np.ones((2, 2)))
    np.save(b / "y.npy", np.ones((2, 2)))
    with pytest.raises(InputError, match="no depth map whose view matches"):
        evaluate_depth_dirs(a, b)
    (a / "x.npy").unlink()
    (b / "y.npy").unlink()
    with pytest.raises(InputError, match="does not exist"):
        evaluate_depth_dirs(tmp_path / "nope", b)
    (a / "v.npy").write_bytes(b"garbage")
    np.save(b / "v.npy", np.ones((2, 2)))
    with pytest.raises(InputError, match="v.npy"):
        evaluate_depth_dirs(a, b)
    np.save(a / "v.npy", np.ones((2, 2, 3)))
    with pytest.raises(InputError, match="one-channel"):
        evaluate_depth_dirs(a, b)
    (a / "v.npy").unlink()
    (b / "v.npy").unlink()
    # the same view in two formats: the .pfm wins over the .npy (ibmvs synth writes both)
    np.save(a / "w.npy", np.full((2, 2), 5.0))
    write_pfm(a / "w.pfm", np.ones((2, 2), np.float32))
    np.save(b / "w.npy", np.ones((2, 2)))
    assert evaluate_depth_dirs(a, b)["views"]["w"]["abs_rel"] == 0.0
    # two maps of the same format for one view are ambiguous
    write_pfm(a / "w.png.pfm", np.ones((2, 2), np.float32))
    with pytest.raises(InputError, match="two prediction maps"):
        evaluate_depth_dirs(a, b)


# ---------------------------------------------------------------------------------------------
# CLI


def test_cli_json_and_table(dirs):
    pred_dir, gt_dir, _ = dirs
    args = ["eval", "depth", "--pred", str(pred_dir), "--gt", str(gt_dir)]
    out = CliRunner().invoke(cli, args + ["--json"])
    assert out.exit_code == 0, out.output
    res = json.loads(out.output)
    ref = evaluate_depth_dirs(pred_dir, gt_dir)
    assert res["overall"]["abs_rel"] == pytest.approx(ref["overall"]["abs_rel"])
    assert res["views"]["DSC_2"]["under"] == pytest.approx(ref["views"]["DSC_2"]["under"])
    assert res["config"]["kind"] == "geometric"
    table = CliRunner().invoke(cli, args + ["--thresholds", "0.01,0.1"])
    assert table.exit_code == 0, table.output
    assert "overall" in table.output and "<10%" in table.output and "only_gt" in table.output


@pytest.mark.parametrize("extra", [["--thresholds", "x"], ["--thresholds", "0"], ["--gt", "/nonexistent"]])
def test_cli_bad_input_exit_2(dirs, extra):
    pred_dir, gt_dir, _ = dirs
    args = ["eval", "depth", "--pred", str(pred_dir), "--gt", str(gt_dir)] + extra
    proc = subprocess.run([sys.executable, "-m", "ibmvs_cli"] + args, capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1, proc.stderr
