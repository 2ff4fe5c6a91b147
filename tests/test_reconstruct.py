"""``ibmvs reconstruct`` end to end (CPU-sized): quality, real data, bad input, resume, outputs."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from ibmvs.data.synthetic import SynthConfig, generate_scene, write_colmap_scene
from ibmvs.eval.cloud import evaluate_cloud
from ibmvs.io import read_dense_map, read_model, read_point_cloud, read_vis, write_model
from ibmvs.model import DEFAULT_WEIGHTS, IBMVS, ModelConfig, save_checkpoint
from ibmvs_cli.main import cli

TINY = ["--max-size", "96", "--iters", "4", "--num-src", "2", "--device", "cpu", "--no-previews"]


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory) -> Path:
    """A 5-view synthetic object scene at 96x72 in COLMAP layout, with GT."""
    root = tmp_path_factory.mktemp("scene")
    scene = generate_scene(SynthConfig(kind="object", num_views=5, width=96, height=72, seed=424242))
    write_colmap_scene(scene, root)
    return root


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory) -> Path:
    """An untrained, seeded network (small, so that plumbing tests are quick)."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "random.pt"
    save_checkpoint(path, IBMVS(ModelConfig(features=(8, 4, 2))))
    return path


def run_cli(args):
    """``(exit code, everything printed)``; the JSON summary of ``--json`` is the last stdout line."""
    result = CliRunner().invoke(cli, args, catch_exceptions=False)
    return result.exit_code, result.output


def reconstruct_args(scene: Path, out: Path, weights: Path | None, *extra):
    args = ["reconstruct", "--images", str(scene / "images"), "--sparse", str(scene / "sparse" / "0"),
            "--out", str(out), *TINY, *extra]
    return args + (["--weights", str(weights)] if weights else [])


# --------------------------------------------------------------------------- quality
def fscore(cloud: Path, scene: Path, rel_tol: float) -> float:
    gt = read_point_cloud(scene / "gt" / "points.ply")["xyz"].astype(np.float64)
    depths = np.concatenate([np.load(p).ravel() for p in sorted((scene / "gt" / "depth").glob("*.npy"))])
    tol = rel_tol * float(np.median(depths[depths > 0]))
    recon = read_point_cloud(cloud)["xyz"].astype(np.float64)
    return evaluate_cloud(recon, gt, [tol])["per_tolerance"][0]["f1"]


def test_shipped_weights_reconstruct_better_than_untrained(tmp_path_factory, tmp_path):
    """F-score at 2 % of the median depth: the shipped network must beat an untrained one.

    Both run with the shipped weights' settings (W-Net fusion, S = 2, T = 8, ETH3D high-res
    fusion preset) on a fixed 5-view object scene at 192x144 (the shipped weights were trained at
    320x256, then 640x480; at 96x72 they are no better than chance). Measured on the development machine (CPU,
    torch 2.13): shipped 0.573 (the weights before: 0.562, 0.560, 0.572, 0.567, 0.560, 0.564, 0.574, 0.568, 0.570, 0.573, 0.558, 0.569, 0.599, 0.537, 0.488; those of 2026-12-17: 0.394), untrained
    (seed 0) 0.171, the earlier CPU-trained weights 0.327.
    """
    assert DEFAULT_WEIGHTS.is_file(), "the package must ship trained default weights"
    scene = tmp_path_factory.mktemp("scene192")
    write_colmap_scene(generate_scene(SynthConfig(kind="object", num_views=5, width=192, height=144, seed=424242)), scene)
    torch.manual_seed(0)
    untrained = tmp_path / "untrained.pt"
    save_checkpoint(untrained, IBMVS(ModelConfig(fusion="wnet")))
    extra = ["--iters", "8", "--preset", "eth3d_high", "--max-size", "192"]
    code, out = run_cli(reconstruct_args(scene, tmp_path / "trained.ply", None, *extra))
    assert code == 0, out
    code, out = run_cli(reconstruct_args(scene, tmp_path / "untrained.ply", untrained, *extra))
    assert code == 0, out
    f_trained = fscore(tmp_path / "trained.ply", scene, 0.02)
    f_untrained = fscore(tmp_path / "untrained.ply", scene, 0.02)
    assert f_trained >= F_SCORE_THRESHOLD > f_untrained, (f_trained, f_untrained)


#: Between the measured F-scores of the shipped (0.573) and an untrained (0.171) network.
F_SCORE_THRESHOLD = 0.30


# --------------------------------------------------------------------------- outputs
def test_outputs_follow_colmap_dense_layout(tiny_scene, random_weights, tmp_path):
    out = tmp_path / "cloud.ply"
    code, log = run_cli(reconstruct_args(tiny_scene, out, random_weights, "--min-views", "1", "--reproj-error", "2",
                                         "--depth-error", "0.05"))
    assert code == 0, log
    ws = tmp_path / "cloud_workspace"
    model = read_model(ws / "sparse")
    names = sorted(im.name for im in model.images.values())
    assert names == sorted(p.name for p in (tiny_scene / "images").iterdir())
    for cam in model.cameras.values():
        assert cam.model == "PINHOLE" and max(cam.width, cam.height) <= 96
    for img in model.images.values():
        cam = model.cameras[img.camera_id]
        for kind in ("photometric", "geometric"):
            d = read_dense_map(ws / "stereo" / "depth_maps" / f"{img.name}.{kind}.bin")
            n = read_dense_map(ws / "stereo" / "normal_maps" / f"{img.name}.{kind}.bin")
            assert d.shape == (cam.height, cam.width) and n.shape == (cam.height, cam.width, 3)
        raw = read_dense_map(ws / "stereo" / "depth_maps" / f"{img.name}.photometric.bin")
        geo = read_dense_map(ws / "stereo" / "depth_maps" / f"{img.name}.geometric.bin")
        assert (raw > 0).all()  # IB-MVS gives a depth everywhere
        kept = geo > 0
        assert np.allclose(geo[kept], raw[kept], rtol=0.06)  # fused depth averages agreeing views
        conf = read_dense_map(ws / "stereo" / "confidence_maps" / f"{img.name}.bin")
        assert conf.shape == raw.shape and (conf >= 0).all() and (conf <= 1 + 1e-6).all()
    assert (ws / "stereo" / "fusion.cfg").read_text().split() == [im.name for im in model.images.values()]
    cfg_lines = (ws / "stereo" / "patch-match.cfg").read_text().splitlines()
    assert len(cfg_lines) == 2 * len(model.images)
    cloud = read_point_cloud(out)
    vis = read_vis(out.with_name(out.name + ".vis"))
    assert len(vis) == len(cloud["xyz"]) > 0
    assert all(len(v) >= 2 and v.max() < len(model.images) for v in vis)  # reference + >= 1 agreeing view
    summary = json.loads((ws / "ibmvs_summary.json").read_text())
    assert summary["points"] == len(cloud["xyz"]) and summary["views"] == len(model.images)
    assert set(summary["times_s"]) >= {"load", "prepare", "depth", "fusion", "total"}
    assert (summary["dtype"], summary["compiled"]) == ("float32", False)  # --dtype / --compile auto on the CPU


def test_dense_maps_read_back_by_pycolmap(tiny_scene, random_weights, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    code, log = run_cli(reconstruct_args(tiny_scene, tmp_path / "c.ply", random_weights))
    assert code == 0, log
    for path in sorted((tmp_path / "c_workspace" / "stereo" / "depth_maps").glob("*.bin")):
        dm = pycolmap.DepthMap()
        dm.read(str(path))
        np.testing.assert_array_equal(dm.to_array(), read_dense_map(path))
    rec = pycolmap.Reconstruction(str(tmp_path / "c_workspace" / "sparse"))
    assert rec.num_images() == 5


# --------------------------------------------------------------------------- resume
def test_resume_after_interruption_gives_the_same_cloud(tiny_scene, random_weights, tmp_path):
    out = tmp_path / "cloud.ply"
    args = reconstruct_args(tiny_scene, out, random_weights, "--min-views", "1", "--reproj-error", "2")
    assert run_cli(args)[0] == 0
    reference = out.read_bytes()
    ws = tmp_path / "cloud_workspace"
    # simulate an interruption after two views: the rest of the per-view results and the cloud are gone
    states = sorted((ws / "stereo" / "ibmvs_state").glob("*.json"))
    for s in states[2:]:
        s.unlink()
    out.unlink()
    result = CliRunner().invoke(cli, args + ["--resume", "--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["views_resumed"] == 2 and summary["views_computed"] == len(states) - 2
    assert out.read_bytes() == reference


# --------------------------------------------------------------------------- bad input
def copy_scene(scene: Path, dst: Path) -> Path:
    shutil.copytree(scene, dst)
    return dst


def bad_input_cases(scene: Path, tmp: Path):
    """(name, args or None, mutate(scene_copy)) for every bad input the issue lists."""

    def truncate_cameras(s):
        p = s / "sparse" / "0" / "cameras.bin"
        p.write_bytes(p.read_bytes()[:20])

    def garbage_images(s):
        (s / "sparse" / "0" / "images.bin").write_bytes(b"\x05" + b"\xff" * 40)

    def remove_image(s):
        next((s / "images").iterdir()).unlink()

    def resize_image(s):
        from PIL import Image

        p = next((s / "images").iterdir())
        Image.new("RGB", (50, 40)).save(p)

    def fisheye(s):
        m = read_model(s / "sparse" / "0")
        for c in m.cameras.values():
            c.model, c.params = "OPENCV_FISHEYE", np.array([50.0, 50.0, 48.0, 36.0, 0.1, 0.0, 0.0, 0.0])
        write_model(m, s / "sparse" / "0")

    def escaping_name(s):
        m = read_model(s / "sparse" / "0")
        img = next(iter(m.images.values()))
        shutil.copy(s / "images" / img.name, s / "outside.png")
        img.name = "../outside.png"
        write_model(m, s / "sparse" / "0")

    def no_points(s):
        m = read_model(s / "sparse" / "0")
        m.points3D = {}
        for img in m.images.values():
            img.point3D_ids = np.full(len(img.point3D_ids), -1, np.int64)
        write_model(m, s / "sparse" / "0")

    return [
        ("missing sparse folder", lambda s: shutil.rmtree(s / "sparse"), "sparse"),
        ("truncated cameras.bin", truncate_cameras, "cameras.bin"),
        ("corrupted images.bin", garbage_images, "images.bin"),
        ("missing image", remove_image, ".png"),
        ("image of the wrong size", resize_image, "50x40"),
        ("unsupported camera model", fisheye, "OPENCV_FISHEYE"),
        ("image name escaping the folder", escaping_name, "outside.png"),
        ("no points and no --depth-range", no_points, "--depth-range"),
    ]


@pytest.mark.parametrize("case", range(8))
def test_bad_input_is_one_line_error_before_any_output(tiny_scene, random_weights, tmp_path, case):
    name, mutate, needle = bad_input_cases(tiny_scene, tmp_path)[case]
    scene = copy_scene(tiny_scene, tmp_path / "scene")
    mutate(scene)
    out = tmp_path / "result" / "cloud.ply"
    proc = subprocess.run([sys.executable, "-m", "ibmvs_cli", *reconstruct_args(scene, out, random_weights)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, (name, proc.stderr)
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], (name, proc.stderr)
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "result").exists(), f"{name}: output written before the error"


def test_unwritable_output_is_refused(tiny_scene, random_weights, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    code, log = run_cli(reconstruct_args(tiny_scene, blocker / "cloud.ply", random_weights))
    assert code == 2 and "cannot write" in log
    code, log = run_cli(reconstruct_args(tiny_scene, tmp_path, random_weights))  # a folder, not a file
    assert code == 2 and "is a folder" in log


def test_grey_rgba_and_16bit_images_are_ordinary_input(tiny_scene, random_weights, tmp_path):
    from PIL import Image

    scene = copy_scene(tiny_scene, tmp_path / "scene")
    paths = sorted((scene / "images").iterdir())
    rgb = [np.asarray(Image.open(p).convert("RGB")) for p in paths]
    Image.fromarray(rgb[0]).convert("L").save(paths[0])  # grey PNG
    Image.fromarray(rgb[1]).convert("RGBA").save(paths[1])  # RGBA
    Image.fromarray((rgb[2][..., 0].astype(np.uint16) * 257)).save(paths[2])  # 16-bit grey
    code, log = run_cli(reconstruct_args(scene, tmp_path / "c.ply", random_weights))
    assert code == 0, log


# --------------------------------------------------------------------------- real data
def test_lund_door_real_model_with_distortion(shared_data, tmp_path):
    """Real COLMAP text model, SIMPLE_RADIAL camera, at a reduced resolution."""
    src = shared_data / "lund_door"
    out = tmp_path / "door.ply"
    code, log = run_cli(["reconstruct", "--images", str(src / "images"), "--sparse", str(src / "colmap_ground_truth"),
                         "--out", str(out), "--max-size", "128", "--iters", "6", "--num-src", "3", "--device", "cpu",
                         "--no-previews", "--preset", "eth3d_high"])
    assert code == 0, log
    cloud = read_point_cloud(out)["xyz"].astype(np.float64)
    assert len(cloud) > 500
    sparse = read_model(src / "colmap_ground_truth")
    pts = np.array([p.xyz for p in sparse.points3D.values()])
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(cloud).query(pts)
    extent = np.linalg.norm(np.percentile(pts, 95, axis=0) - np.percentile(pts, 5, axis=0))
    assert np.median(dist) < 0.02 * extent, (np.median(dist), extent)
    ws = tmp_path / "door_workspace"
    model = read_model(ws / "sparse")
    assert all(c.model == "PINHOLE" for c in model.cameras.values())
    pycolmap = pytest.importorskip("pycolmap")
    assert pycolmap.Reconstruction(str(ws / "sparse")).num_images() == 12


@pytest.mark.slow
def test_middlebury_temple_ring_at_640x480(shared_data, tmp_path):
    """Four views of the temple ring, converted to COLMAP, depth range from the bounding box."""
    from ibmvs.data.middlebury import middlebury_to_colmap

    info = middlebury_to_colmap(shared_data / "middlebury" / "templeSparseRing", tmp_path / "temple")
    model = read_model(tmp_path / "temple" / "sparse" / "0")
    keep = sorted(model.images)[:4]
    model.images = {k: model.images[k] for k in keep}
    write_model(model, tmp_path / "temple" / "sparse" / "0")
    lo, hi = info["depth_range"]
    out = tmp_path / "temple.ply"
    code, log = run_cli(["reconstruct", "--images", str(tmp_path / "temple" / "images"),
                         "--sparse", str(tmp_path / "temple" / "sparse" / "0"), "--out", str(out),
                         "--depth-range", f"{lo},{hi}", "--max-size", "640", "--iters", "6", "--num-src", "2",
                         "--device", "cpu", "--no-previews", "--preset", "eth3d_high"])
    assert code == 0, log
    xyz = read_point_cloud(out)["xyz"]
    assert len(xyz) > 1000
    bmin, bmax = np.array([-0.073568, 0.021728, -0.012445]), np.array([0.028855, 0.181892, 0.062736])
    pad = 0.1 * (bmax - bmin)
    inside = np.all((xyz > bmin - pad) & (xyz < bmax + pad), axis=1)
    assert inside.mean() > 0.5, inside.mean()


def test_demo_runs_end_to_end_and_reports_scores(random_weights, tmp_path):
    result = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path / "demo"), "--views", "4", "--size", "64x48",
                                      "--iters", "3", "--num-src", "2", "--device", "cpu",
                                      "--weights", str(random_weights)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert "accuracy" in result.output and "F-score" in result.output
    assert (tmp_path / "demo" / "cloud.ply").is_file()
    assert (tmp_path / "demo" / "scene" / "gt" / "points.ply").is_file()


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_reconstruct_matches_cpu(tiny_scene, random_weights, tmp_path):
    """On a GPU (channels-last network, compiled or pure-PyTorch ops, TF32 convolutions, the
    networks compiled when Triton is there) the float32 depth maps agree with the CPU run up to
    float rounding; the default GPU mode (bfloat16, compiled) runs and says so in its summary."""
    from ibmvs.model import use_compile

    maps, summaries = {}, {}
    for run, dev, extra in (("cpu", "cpu", ["--dtype", "float32"]), ("cuda", "cuda", ["--dtype", "float32"]),
                            ("cuda_default", "cuda", [])):
        out = tmp_path / run / "cloud.ply"
        args = reconstruct_args(tiny_scene, out, random_weights, *extra)
        args[args.index("--device") + 1] = dev
        code, log = run_cli(args)
        assert code == 0, log
        ws = out.parent / "cloud_workspace"
        maps[run] = {p.name: read_dense_map(p) for p in (ws / "stereo" / "depth_maps").glob("*.photometric.bin")}
        summaries[run] = json.loads((ws / "ibmvs_summary.json").read_text())
    assert maps["cpu"].keys() == maps["cuda"].keys() == maps["cuda_default"].keys() and maps["cpu"]
    rel = np.concatenate([np.abs(maps["cuda"][k] / maps["cpu"][k] - 1).ravel() for k in maps["cpu"]])
    assert np.median(rel) < 1e-3 and np.quantile(rel, 0.99) < 0.02, (np.median(rel), np.quantile(rel, 0.99))
    compiled = use_compile(torch.device("cuda"))
    assert (summaries["cuda_default"]["dtype"], summaries["cuda_default"]["compiled"]) == ("bfloat16", compiled)
    assert summaries["cuda"]["compiled"] == compiled
    for d in maps["cuda_default"].values():
        assert np.isfinite(d).all() and (d > 0).mean() > 0.5


@pytest.mark.parametrize("chunk_pixels,coarse_start,fine_end", [(None, (), ()), (160 * 128, (), ()), (None, ((2, 2),), ()),
                                                                (None, ((4, 1), (2, 1)), ()), (None, ((2, 2),), (2, 1))],
                         ids=["all_sources", "one_source_per_batch", "coarse_2x2", "coarse_4x1_2x1", "coarse_2x2_fine_2x1"])
def test_memory_estimate_bounds_the_traced_peak(chunk_pixels, coarse_start, fine_end, monkeypatch):
    """estimate_view_bytes is an upper bound of one view's traced tensor peak, and a tight one, also
    with a coarse start (whose downscaled features the cache keeps too) and a fine end (its magnified
    features, and its pass the largest)."""
    import ibmvs.model.inference as inference
    from ibmvs.geometry import intrinsic_matrix
    from ibmvs.memtrace import trace_peak
    from ibmvs.reconstruct.depth_stage import DepthEstimator, estimate_view_bytes
    from ibmvs.reconstruct.views import WorkView

    if chunk_pixels is not None:
        monkeypatch.setattr(inference, "SOURCE_CHUNK_PIXELS", chunk_pixels)
    W, H, S = 160, 128, 4
    K = intrinsic_matrix(0.8 * W, 0.8 * W, W / 2, H / 2).numpy()
    views = [WorkView(f"v{i}", Path("unused"), (W, H), (W, H), K, np.eye(3), np.array([0.1 * i, 0, 0]))
             for i in range(S + 1)]
    torch.manual_seed(0)
    est = DepthEstimator(IBMVS().eval(), views, torch.device("cpu"), "float32", cache_size=S + 1,
                         coarse_start=coarse_start, fine_end=fine_end)
    est.images = {i: torch.rand(3, H, W) for i in range(S + 1)}  # in memory: no image files
    _, trace = trace_peak(est.estimate, 0, list(range(1, S + 1)), (1.0, 10.0), 4)
    assert trace.peak_region.startswith("ibmvs.")
    Hp, Wp = est.padded  # 192x128 with a factor of 4 (the grid is padded to 16 x 4), as _fit_memory pads
    need = estimate_view_bytes(Wp, Hp, S, "float32", S + 1, coarse_start, fine_end)
    assert trace.peak_bytes <= need <= 1.3 * trace.peak_bytes, (need, trace.peak_bytes)


def test_memory_estimate_lowers_the_resolution_or_stops(tiny_scene, random_weights, tmp_path, monkeypatch):
    import ibmvs.reconstruct.pipeline as pipeline
    from ibmvs.reconstruct.depth_stage import estimate_view_bytes

    budget = estimate_view_bytes(64, 64, 2, "float32", 5) / 0.9  # room for a 64x64 view, not for 96x80
    monkeypatch.setattr(pipeline, "available_bytes", lambda device: budget)
    args = ["reconstruct", "--images", str(tiny_scene / "images"), "--sparse", str(tiny_scene / "sparse" / "0"),
            "--out", str(tmp_path / "auto.ply"), "--iters", "2", "--num-src", "2", "--device", "cpu",
            "--no-previews", "--weights", str(random_weights)]
    result = CliRunner().invoke(cli, args + ["--json"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert "lowering the resolution" in result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert max(summary["size"]) <= 64
    # with an explicit --max-size the run stops instead, before writing anything
    args[6] = str(tmp_path / "explicit" / "cloud.ply")
    code, log = run_cli(args + ["--max-size", "96"])
    assert code == 2 and "lower --max-size" in log
    assert not (tmp_path / "explicit").exists()


# --------------------------------------------------------------------------- coarse start
@pytest.mark.parametrize("fine_end", [(), (2, 1)], ids=["coarse_start", "and_fine_end"])
def test_depth_stage_coarse_start_is_estimate_depths(fine_end):
    """DepthEstimator with --coarse-start (and --fine-end; features from its cache) gives what
    estimate_depth with the same schedule gives on the same images and cameras."""
    from ibmvs.geometry import intrinsic_matrix, relative_pose
    from ibmvs.model import ViewCameras, estimate_depth
    from ibmvs.reconstruct.depth_stage import DepthEstimator
    from ibmvs.reconstruct.views import WorkView

    W, H, S, T, schedule = 80, 56, 2, 4, ((2, 2),)  # not multiples of 32: both pad to 96x64
    K = intrinsic_matrix(0.8 * W, 0.8 * W, W / 2, H / 2).numpy()
    views = [WorkView(f"v{i}", Path("unused"), (W, H), (W, H), K, np.eye(3), np.array([0.1 * i, 0, 0]))
             for i in range(S + 1)]
    torch.manual_seed(0)
    model = IBMVS(ModelConfig(features=(8, 4, 2))).eval()
    est = DepthEstimator(model, views, torch.device("cpu"), "float32", cache_size=S + 1, coarse_start=schedule,
                         fine_end=fine_end)
    est.images = {i: torch.rand(3, H, W) for i in range(S + 1)}
    depth, conf = est.estimate(0, [1, 2], (1.0, 10.0), T)
    R, t = relative_pose(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64),
                         torch.eye(3, dtype=torch.float64).expand(S, 3, 3),
                         torch.tensor(np.stack([views[s].t for s in (1, 2)])))
    Kt = torch.tensor(K, dtype=torch.float32)
    cams = ViewCameras(Kt[None], Kt.expand(1, S, 3, 3), R[None].float(), t[None].float())
    ref = estimate_depth(model, est.images[0][None], torch.stack([est.images[1], est.images[2]])[None], cams,
                         torch.tensor([1.0]), torch.tensor([10.0]), T, coarse_start=schedule, fine_end=fine_end)
    np.testing.assert_allclose(depth, ref.depth[0, 0].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(conf, ref.confidence[0, 0].numpy(), rtol=1e-5, atol=1e-6)


def test_depth_stage_encodes_each_image_once_per_size(monkeypatch):
    """With a coarse start every image is encoded once per size (its own and each factor's), as the
    full-size features always were: a second view on the same images encodes nothing new, and its
    depth is what a fresh estimator gives."""
    from ibmvs.reconstruct.depth_stage import DepthEstimator
    from ibmvs.reconstruct.views import WorkView

    W, H, S, T, schedule = 64, 64, 2, 4, ((4, 1), (2, 1))
    K = np.array([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    views = [WorkView(f"v{i}", Path("unused"), (W, H), (W, H), K, np.eye(3), np.array([0.1 * i, 0, 0]))
             for i in range(S + 1)]
    torch.manual_seed(0)
    model = IBMVS(ModelConfig(features=(8, 4, 2))).eval()
    images = {i: torch.rand(3, H, W) for i in range(S + 1)}
    encoded = []
    encode = model.encode
    monkeypatch.setattr(model, "encode", lambda x: encoded.append(tuple(x.shape[-2:])) or encode(x))
    est = DepthEstimator(model, views, torch.device("cpu"), "float32", cache_size=S + 1, coarse_start=schedule)
    est.images = dict(images)
    first = est.estimate(0, [1, 2], (1.0, 10.0), T)
    assert sorted(encoded) == sorted([(16, 16), (32, 32), (64, 64)] * (S + 1))  # 3 images x 3 sizes, one each
    encoded.clear()
    est.estimate(1, [0, 2], (1.0, 10.0), T)
    assert encoded == []
    fresh = DepthEstimator(model, views, torch.device("cpu"), "float32", cache_size=S + 1, coarse_start=schedule)
    fresh.images = dict(images)
    again = fresh.estimate(0, [1, 2], (1.0, 10.0), T)
    np.testing.assert_array_equal(first[0], again[0])


@pytest.mark.parametrize("option,value,key,stored,logged,resume_extra,resume_logged", [
    ("--coarse-start", "2:2", "coarse_start", [[2, 2]], "coarse start: 2:2; fine end: none (auto, by the depth-map size",
     (), "coarse start: none (auto, by the depth-map size"),  # the default, at 96 pixels: the paper's
    ("--fine-end", "2:1", "fine_end", [2, 1], "; fine end: 2:1\n", ("--fine-end", "none"), "; fine end: none\n"),
], ids=["coarse_start", "fine_end"])
def test_reconstruct_with_coarse_start_or_fine_end(tiny_scene, random_weights, tmp_path, option, value, key, stored,
                                                   logged, resume_extra, resume_logged):
    out = tmp_path / "cloud.ply"
    code, log = run_cli(reconstruct_args(tiny_scene, out, random_weights, option, value, "--min-views", "1"))
    assert code == 0, log
    assert logged in log
    config = json.loads((tmp_path / "cloud_workspace" / "ibmvs_config.json").read_text())
    assert config[key] == stored and config["config"][key] == stored
    depth_maps = sorted((tmp_path / "cloud_workspace" / "stereo" / "depth_maps").glob("*.photometric.bin"))
    changed = {p.name: read_dense_map(p) for p in depth_maps}
    # --resume without the option recomputes every view (the settings differ), and differently
    code, log = run_cli(reconstruct_args(tiny_scene, out, random_weights, "--min-views", "1", "--resume", *resume_extra))
    assert code == 0, log
    assert resume_logged in log
    plain = {p.name: read_dense_map(p) for p in depth_maps}
    assert len(changed) == 5 and all(not np.array_equal(changed[n], plain[n]) for n in changed)
    assert all(changed[n].shape == plain[n].shape and (changed[n] > 0).all() for n in changed)


def test_bad_fine_end_is_one_line_error(tiny_scene, random_weights, tmp_path):
    code, log = run_cli(reconstruct_args(tiny_scene, tmp_path / "bad" / "cloud.ply", random_weights, "--fine-end", "5:1"))
    assert code == 2 and log.strip().splitlines() == ["error: --fine-end: '5:1': the factor must be 2, 3 or 4 and the iterations at least 1"]
    assert not (tmp_path / "bad").exists()


def test_depth_stage_resolves_auto_coarse_start_by_the_largest_view():
    from ibmvs.reconstruct.depth_stage import DepthEstimator
    from ibmvs.reconstruct.views import WorkView

    model = IBMVS(ModelConfig(features=(8, 4, 2))).eval()
    K = np.eye(3)

    def views(*sizes):
        return [WorkView(f"v{i}", Path("unused"), s, s, K, np.eye(3), np.zeros(3)) for i, s in enumerate(sizes)]

    def resolved(vs, spec="auto", iters=9):
        return DepthEstimator(model, vs, torch.device("cpu"), "float32", cache_size=1, coarse_start=spec,
                              iters=iters).coarse_start

    assert resolved(views((320, 240), (320, 240))) == ()
    assert resolved(views((600, 400), (480, 640))) == ((2, 2),)  # the largest side of all views: 640
    assert resolved(views((1600, 1067), (1200, 800))) == ((4, 2), (2, 1))
    assert resolved(views((1600, 1067)), iters=4) == ()
    assert resolved(views((1600, 1067)), spec=()) == () and resolved(views((320, 240)), spec=((2, 1),)) == ((2, 1),)
    est = DepthEstimator(model, views((1600, 1067)), torch.device("cpu"), "float32", cache_size=1,
                         coarse_start="auto", iters=9)
    assert est.padded == (1088, 1600)  # padded to 16 x 4, the stride times the largest factor


@pytest.mark.parametrize("value,needle", [("3:1", "factor must be 2, 4 or 8"), ("2:4", "at least one of the 4"),
                                          ("2:x", "FACTOR:ITERATIONS")])
def test_bad_coarse_start_is_one_line_error(tiny_scene, random_weights, tmp_path, value, needle):
    out = tmp_path / "result" / "cloud.ply"
    proc = subprocess.run([sys.executable, "-m", "ibmvs_cli",
                           *reconstruct_args(tiny_scene, out, random_weights, "--coarse-start", value)],
                          capture_output=True, text=True, timeout=300)
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: --coarse-start") \
        and needle in lines[0], proc.stderr
    assert not (tmp_path / "result").exists()
