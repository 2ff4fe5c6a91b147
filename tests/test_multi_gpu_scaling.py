"""benchmarks/multi_gpu_scaling.py on the CPU: gloo ranks stand in for GPUs (tiny scene, tiny network)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ibmvs.io import read_point_cloud, write_point_cloud
from ibmvs.model import IBMVS, ModelConfig, save_checkpoint
from tests.benchmark_script import load_benchmark


@pytest.fixture(scope="module")
def scaling():
    return load_benchmark("multi_gpu_scaling")


def test_speedups_are_ratios_to_the_first_run(scaling):
    runs = scaling.scaling_rows([{"wall_s": 10.0, "depth_s": 8.0}, {"wall_s": 6.0, "depth_s": 4.0},
                                 {"wall_s": 4.0, "depth_s": 2.5}])
    assert [r["speedup_wall"] for r in runs] == pytest.approx([1.0, 10 / 6, 2.5])
    assert [r["speedup_depth"] for r in runs] == pytest.approx([1.0, 2.0, 3.2])


def test_same_cloud_sees_a_moved_point_and_a_missing_point(scaling, tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(50, 3), dtype=np.uint8)
    write_point_cloud(tmp_path / "a.ply", xyz, rgb=rgb)
    write_point_cloud(tmp_path / "b.ply", xyz, rgb=rgb)
    moved = xyz.copy()
    moved[7, 1] += 0.25
    write_point_cloud(tmp_path / "c.ply", moved, rgb=rgb)
    write_point_cloud(tmp_path / "d.ply", xyz[:-1], rgb=rgb[:-1])
    assert scaling.same_cloud(tmp_path / "a.ply", tmp_path / "b.ply") == (True, 0.0)
    identical, diff = scaling.same_cloud(tmp_path / "a.ply", tmp_path / "c.ply")
    assert not identical and diff == pytest.approx(0.25, rel=1e-6)
    assert scaling.same_cloud(tmp_path / "a.ply", tmp_path / "d.ply") == (False, None)


def test_one_and_two_gloo_ranks_give_the_same_cloud_and_a_table(scaling, tmp_path):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        save_checkpoint(tmp_path / "w.pt", IBMVS(ModelConfig(features=(8, 4, 2), fpn_base_channels=4)))
    out = tmp_path / "scaling"
    result = scaling.main(["--device", "cpu", "--gpus", "1,2,100000", "--views", "4", "--size", "64x48",
                           "--iters", "2", "--num-src", "2", "--dtype", "float32", "--seed", "3",
                           "--weights", str(tmp_path / "w.pt"), "--out-dir", str(out),
                           "--recon-args", "--min-views 1 --reproj-error 4 --depth-error 0.2"])
    assert [r["ranks"] for r in result["runs"]] == [1, 2] and result["skipped"] == [100000]
    one, two = result["runs"]
    assert one["views_per_rank"] == [4] and two["views_per_rank"] == [2, 2] and two["backend"] == "gloo"
    assert two["identical_to_first"] and two["max_xyz_diff_to_first"] == 0.0 and one["points"] == two["points"] > 0
    assert two["speedup_wall"] == pytest.approx(one["wall_s"] / two["wall_s"])
    a, b = (read_point_cloud(out / f"ranks{n}" / "cloud.ply") for n in (1, 2))
    np.testing.assert_array_equal(a["xyz"], b["xyz"])  # the script's verdict, checked independently
    assert json.loads((out / "scaling.json").read_text())["runs"][1]["ranks"] == 2
    table = (out / "scaling.md").read_text()
    assert "| 2 |" in table and "Skipped" in table and "[2, 2]" in table
    # a second call into the same folder renders its own scene, not the one left there
    again = scaling.main(["--device", "cpu", "--gpus", "1", "--views", "3", "--size", "48x64", "--iters", "1",
                          "--num-src", "2", "--dtype", "float32", "--weights", str(tmp_path / "w.pt"),
                          "--out-dir", str(out), "--recon-args", "--min-views 1 --reproj-error 4 --depth-error 0.2"])
    assert again["views"] == 3 and len(list((out / "scene" / "images").iterdir())) == 3
    summary = json.loads((out / "ranks1" / "workspace" / "ibmvs_summary.json").read_text())
    assert summary["size"] == [48, 64]  # portrait: --max-size is the longest side, so full resolution
