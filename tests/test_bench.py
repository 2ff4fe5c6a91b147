"""``ibmvs bench`` and the floor helpers of :mod:`ibmvs.bench` (CPU, tiny sizes)."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from ibmvs.bench import (STAGES, BenchConfig, bench_fusion_config, count_view_work, load_bench_model, parse_resolution,
                         prepare_scene, run_bench_detailed, view_floor)
from ibmvs.bench.runner import _view_schedule, _ViewRunner
from ibmvs.errors import InputError
from ibmvs.eval.depth import depth_metrics
from ibmvs.fusion import FusionConfig, fuse_point_cloud
from ibmvs.geometry import relative_pose
from ibmvs.model import IBMVS, ViewCameras, estimate_depth
from ibmvs.model.layers import EpipolarDeformConv
from ibmvs_cli.main import cli

TINY = dict(resolution=(64, 48), iters=2, repeats=2, warmup=1, views=6, device="cpu", backend="torch", seed=3)
TINY_ARGS = ["bench", "--resolution", "64x48", "--iters", "2", "--repeats", "2", "--warmup", "1", "--views", "6",
             "--device", "cpu", "--backend", "torch", "--seed", "3"]


pytestmark = pytest.mark.usefixtures("one_cpu_thread")


@pytest.fixture(scope="module")
def tiny():
    cfg = BenchConfig(**TINY)
    scene = prepare_scene(cfg, torch.device("cpu"))
    return cfg, scene, run_bench_detailed(cfg, scene=scene)


def _close(a, b, tol=1e-9):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], tol) for k in a)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return abs(a - b) <= tol * max(1.0, abs(b))


# ------------------------------------------------------------------------------------ accuracy


def test_accuracy_is_depth_metrics_of_the_timed_views(tiny):
    _, _, run = tiny
    acc = run.report["accuracy"]
    assert len(run.depths) == len(run.gts) == 2
    for m, d, g in zip(acc["per_view"], run.depths, run.gts):
        ref = depth_metrics(d, g)
        assert _close(m["abs_rel"], ref["abs_rel"]) and _close(m["under"], ref["under"])
        assert m["num_valid"] == ref["num_valid"]
    pooled = depth_metrics(np.concatenate(run.depths, 1), np.concatenate(run.gts, 1))  # all pixels at once
    for key in ("abs_rel", "under", "inv_abs_rel", "inv_under", "completeness", "num_valid", "num_predicted"):
        assert _close(acc[key], pooled[key]), key


def test_bench_measures_the_scene_views(tiny):
    """The maps are the network's depth of the scheduled views; the GT is the rendered scene's."""
    from ibmvs.data.synthetic import SynthConfig, generate_scene

    cfg, scene, run = tiny
    synth = generate_scene(SynthConfig(kind="room", num_views=cfg.views, width=64, height=48, seed=cfg.seed))
    _, timed, _ = _view_schedule(cfg)
    assert run.refs == timed == run.report["scene"]["timed_views"]
    model, _, _ = load_bench_model(None, torch.device("cpu"), cfg.seed)
    for i, r in enumerate(timed):
        np.testing.assert_array_equal(run.gts[i], synth.depths[r].numpy())
        src = run.report["scene"]["sources"][str(r)]
        assert len(src) == cfg.sources and r not in src
        R, t = relative_pose(synth.R[r].double(), synth.t[r].double(), synth.R[src].double(), synth.t[src].double())
        cams = ViewCameras(synth.K[r][None], synth.K[src][None], R[None].float(), t[None].float())
        lo, hi = run.report["scene"]["depth_ranges"][str(r)]
        out = estimate_depth(model, synth.images[r][None], synth.images[src][None], cams,
                             torch.tensor([lo]), torch.tensor([hi]), iterations=cfg.iters)
        np.testing.assert_allclose(run.depths[i], out.depth[0, 0].numpy(), rtol=1e-5)


def test_fusion_of_two_timed_views_keeps_the_consistent_pixels(tiny):
    """The timed fusion is not an empty one: with two timed views the default S_g = 3 could keep no
    pixel, so the benchmark asks for one agreeing view; on the GT depth maps it keeps the pixels
    both views see."""

    cfg, scene, run = tiny
    assert run.report["fusion"]["views"] == 2 and bench_fusion_config(2).min_consistent_views == 1
    assert bench_fusion_config(8) == FusionConfig()
    model, _, _ = load_bench_model(None, torch.device("cpu"), cfg.seed)
    on_gt = _ViewRunner(cfg, scene, model, torch.device("cpu")).fusion(run.refs, run.gts)
    valid = sum(int((g > 0).sum()) for g in run.gts)
    assert 0.3 * valid < on_gt["points"] <= valid
    idx = torch.tensor(run.refs)
    gts = torch.from_numpy(np.stack(run.gts))
    args = (gts, scene.K[idx], scene.R[idx], scene.t[idx], scene.images[idx], on_gt["neighbours"])
    assert len(fuse_point_cloud(*args, bench_fusion_config(2))) == on_gt["points"]
    assert len(fuse_point_cloud(*args, FusionConfig())) == 0  # what the benchmark timed before


# ------------------------------------------------------------------------------------ the CLI


def test_cli_json_has_every_field():
    res = CliRunner().invoke(cli, TINY_ARGS + ["--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)  # exactly one JSON object on stdout
    for key in ("ibmvs_version", "config", "device", "backend", "dtype", "weights", "warnings", "scene", "time",
                "memory", "stages", "fusion", "accuracy", "levers"):
        assert key in report, key
    assert report["backend"] == "torch" and report["dtype"] == "float32"
    assert report["config"]["resolution"] == [64, 48] and report["scene"]["resolution"] == [64, 48]
    tm = report["time"]
    assert tm["timer"] == "perf_counter" and tm["view_ms"] > 0 and len(tm["view_ms_all"]) == 2
    assert all(x > 0 for x in tm["view_ms_all"])
    assert report["memory"]["peak_allocated_bytes"] is None and report["memory"]["host_max_rss_bytes"] > 0
    T = 2
    calls = {"fpn": 1, "dnet0": T, "dnet1": T, "dnet2": T, "wnet0": T, "wnet1": T, "wnet2": T,
             "sampling": 9 * T, "update": T, "view": 1}
    for name in (*STAGES, "view"):
        st = report["stages"][name]
        assert st["calls"] == calls[name], name
        assert st["cpu_ms"] > 0 and st["device_ms"] is None
    fu = report["fusion"]
    assert fu["ms"] > 0 and fu["views"] == 2 and fu["neighbours"] == [[1], [0]]
    assert fu["config"]["min_consistent_views"] == 1  # two timed views: one other view can agree
    acc = report["accuracy"]
    for share in (*acc["under"].values(), *acc["inv_under"].values(), acc["completeness"]):
        assert 0.0 <= share <= 1.0
    assert acc["abs_rel"] >= 0 and acc["num_valid"] > 0
    assert report["weights"]["random_init"] == (report["weights"]["path"] is None)
    if report["weights"]["random_init"]:
        assert any("RANDOMLY INITIALISED" in w for w in report["warnings"])
        assert "RANDOMLY INITIALISED" in res.stderr


def test_cli_table_without_profile_or_fusion():
    args = ["bench", "--resolution", "32x32", "--iters", "1", "--repeats", "1", "--warmup", "0", "--views", "5",
            "--device", "cpu", "--backend", "torch", "--no-profile"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    assert "time / view" in res.stdout and "accuracy" in res.stdout
    assert "fusion not timed" in res.stdout  # one timed view cannot be fused


def test_cli_coarse_start_times_the_coarse_start_depth():
    """--coarse-start reaches the timed depth maps: they are estimate_depth's with that schedule."""
    from ibmvs.data.synthetic import SynthConfig, generate_scene

    args = ["bench", "--resolution", "64x64", "--iters", "3", "--coarse-start", "2:1", "--repeats", "1", "--warmup",
            "0", "--views", "5", "--device", "cpu", "--backend", "torch", "--no-profile", "--json", "--seed", "4"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["config"]["coarse_start"] == [[2, 1]]
    cfg = BenchConfig(resolution=(64, 64), iters=3, coarse_start=((2, 1),), repeats=1, warmup=0, views=5,
                      device="cpu", backend="torch", seed=4, profile=False)
    run = run_bench_detailed(cfg)
    (r,) = run.refs
    synth = generate_scene(SynthConfig(kind="room", num_views=5, width=64, height=64, seed=4))
    src = run.report["scene"]["sources"][str(r)]
    R, t = relative_pose(synth.R[r].double(), synth.t[r].double(), synth.R[src].double(), synth.t[src].double())
    cams = ViewCameras(synth.K[r][None], synth.K[src][None], R[None].float(), t[None].float())
    lo, hi = run.report["scene"]["depth_ranges"][str(r)]
    model, _, _ = load_bench_model(None, torch.device("cpu"), 4)
    args = (model, synth.images[r][None], synth.images[src][None], cams, torch.tensor([lo]), torch.tensor([hi]), 3)
    np.testing.assert_allclose(run.depths[0], estimate_depth(*args, coarse_start=((2, 1),)).depth[0, 0].numpy(), rtol=1e-5)
    assert not np.allclose(run.depths[0], estimate_depth(*args).depth[0, 0].numpy(), rtol=1e-5)


def test_cli_bad_input_is_one_line_error():
    for bad in (["--resolution", "64by48"], ["--views", "3"]):
        proc = subprocess.run([sys.executable, "-m", "ibmvs_cli", "bench", "--device", "cpu", *bad],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: --"), proc.stderr


# ------------------------------------------------------------------------------------ config


def test_config_validation_and_schedule():
    assert parse_resolution("1984x1312") == (1984, 1312)
    for bad in ("1984", "axb", "10x10x10"):
        with pytest.raises(InputError):
            parse_resolution(bad)
    for kw in (dict(views=4), dict(repeats=0), dict(dtype="float16"), dict(resolution=(8, 64)), dict(backend="cuda"),
               dict(iters=3, coarse_start=((2, 3),)), dict(iters=3, coarse_start=((2, 1),), fine_end=(2, 2))):
        with pytest.raises(InputError):
            BenchConfig(**kw).validate()
    warm, timed, prof = _view_schedule(BenchConfig(views=10, repeats=5, warmup=2))
    assert len(set(timed)) == 5 and not set(warm) & set(timed) and prof not in timed


# ------------------------------------------------------------------------------------ the floor


def test_count_view_work_against_hand_counts():
    torch.manual_seed(0)
    model = IBMVS().eval()
    S, T = 2, 1
    a = count_view_work(model, S, T, proxy=(32, 32))
    b = count_view_work(model, S, T, proxy=(64, 32))
    # FPN per image pixel, layer by layer: full res 3->8, 8->8 (3x3); half 8->16 (5x5), 2x 16->16;
    # quarter 16->32 (5x5), 2x 32->32; laterals 16->32 (half), 8->32 (full); outputs 32->32 1x1
    # (quarter), 32->16 3x3 (half), 32->8 3x3 (full). FLOPs = 2 * Cin * Cout * k^2 per output pixel.
    fpn = (2 * 9 * (3 * 8 + 8 * 8) + 2 * (25 * 8 * 16 + 2 * 9 * 16 * 16) / 4 + 2 * (25 * 16 * 32 + 2 * 9 * 32 * 32) / 16
           + 2 * 16 * 32 / 4 + 2 * 8 * 32 + 2 * 32 * 32 / 16 + 2 * 9 * 32 * 16 / 4 + 2 * 9 * 32 * 8)
    assert a["flops_per_pixel_by_stage"]["fpn"] == pytest.approx((1 + S) * fpn, rel=1e-12)
    # deformable convs: per level l (F = 32, 16, 8 at 1/16, 1/4, 1 of the pixels) three internal
    # grids (1, 1/4, 1/16 of the level), 2 * F^2 * 25 FLOPs per output pixel, S sources, T passes
    deform = sum(2 * F * F * 25 * S * T * (1 + 1 / 4 + 1 / 16) * share for F, share in ((32, 1 / 16), (16, 1 / 4), (8, 1)))
    assert a["deform_flops_per_pixel_analytic"] == pytest.approx(deform, rel=1e-12)
    assert a["deform_seen_by_counter"]
    assert a["deform_flops_per_pixel_counted"] == pytest.approx(deform, rel=0.01)
    # everything but a few 3x3 matrix products scales with the pixels
    assert b["flops_per_pixel"] == pytest.approx(a["flops_per_pixel"], rel=1e-3)
    assert b["elements_per_pixel"] == pytest.approx(a["elements_per_pixel"], rel=1e-12)
    assert b["weight_elements_per_view"] == a["weight_elements_per_view"]
    # with T = 1 every convolution runs once: its weights are read once
    convs = (torch.nn.Conv2d, torch.nn.ConvTranspose2d, EpipolarDeformConv)
    conv_params = sum(p.numel() for m in model.modules() if isinstance(m, convs) for p in m.parameters(recurse=False))
    assert a["weight_elements_per_view"] == conv_params
    assert a["elements_per_pixel_by_stage"]["update"] == T * (2 + 2 * S)


def test_view_floor_arithmetic():
    work = {"flops_per_pixel": 1e6, "elements_per_pixel": 1e3, "weight_elements_per_view": 5e5}
    rates = {"matmul_bf16_flops": 1e15, "matmul_tf32_flops": 4e14, "matmul_fp32_flops": 5e13, "copy_bytes_per_s": 2e12}
    f = view_floor(work, (100, 50), "bfloat16", rates)
    assert f["flops"] == 5e9 and f["bytes"] == (5e6 + 5e5) * 2
    assert f["compute_s"] == pytest.approx(5e-6) and f["memory_s"] == pytest.approx(5.5e-6)
    assert f["floor_s"] == f["memory_s"]
    assert view_floor(work, (100, 50), "float32", rates, tf32=False)["compute_s"] == pytest.approx(1e-4)
    assert view_floor(work, (100, 50), "float32", rates, tf32=True)["rate"] == "matmul_tf32_flops"


def test_top_operators_are_the_profiled_view_s_largest_self_times():
    res = CliRunner().invoke(cli, TINY_ARGS + ["--kernels", "5", "--json"])
    assert res.exit_code == 0, res.output
    top = json.loads(res.stdout)["top_kernels"]
    assert len(top) == 5 and [k["ms"] for k in top] == sorted((k["ms"] for k in top), reverse=True)
    assert all(k["calls"] >= 1 and 0 < k["share"] <= 1 for k in top) and sum(k["share"] for k in top) <= 1 + 1e-9
    assert any("conv" in k["name"] or "grid_sampler" in k["name"] for k in top)  # the network's work, not bookkeeping
    table = CliRunner().invoke(cli, TINY_ARGS + ["--kernels", "3"])
    assert table.exit_code == 0 and "operator (self time)" in table.stdout
    assert json.loads(CliRunner().invoke(cli, TINY_ARGS + ["--no-profile", "--json"]).stdout)["top_kernels"] is None


def test_top_operators_on_a_device_count_each_kernel_once():
    """The CPU operator that launches a kernel carries the kernel's device time too: only the device entries count."""
    from types import SimpleNamespace

    from torch.autograd import DeviceType

    from ibmvs.bench import top_operators

    def entry(key, dev, device_us, cpu_us, count=1):
        return SimpleNamespace(key=key, device_type=dev, self_device_time_total=device_us, self_cpu_time_total=cpu_us,
                               count=count)

    prof = SimpleNamespace(key_averages=lambda: [
        entry("aten::cudnn_convolution", DeviceType.CPU, 3000.0, 50.0), entry("sm90_conv_kernel", DeviceType.CUDA, 3000.0, 0.0, 9),
        entry("aten::add", DeviceType.CPU, 1000.0, 20.0), entry("add_kernel", DeviceType.CUDA, 1000.0, 0.0, 9)])
    top = top_operators(prof, 5, device=True)
    assert [k["name"] for k in top] == ["sm90_conv_kernel", "add_kernel"]
    assert [k["ms"] for k in top] == [3.0, 1.0] and [k["share"] for k in top] == [0.75, 0.25] and top[0]["calls"] == 9
    cpu = top_operators(prof, 1, device=False)
    assert [(k["name"], k["ms"]) for k in cpu] == [("aten::cudnn_convolution", 0.05)]
