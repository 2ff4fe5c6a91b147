"""Training datasets on tiny fabricated DTU / BlendedMVS / COLMAP-GT folders, and the synthetic stream."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image as PILImage

from ibmvs.data.datasets import (
    TRAIN_SEED_BASE, VALIDATION_SEEDS, ColmapGTDataset, MVSNetDataset, SyntheticDataset, collate, detect_layout,
    open_dataset,
)
from ibmvs.errors import InputError
from ibmvs.io import load_image, read_model, read_pfm, write_cam_txt, write_pair_txt, write_pfm
from ibmvs.view_selection import ViewSelectionConfig, plan_views

W, H = 64, 48  # image size of the fabricated datasets


def look_at(center, target=(0.0, 0.0, 3.0), up=(0.0, -1.0, 0.0)):
    center, target, up = (np.asarray(v, float) for v in (center, target, up))
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ center


POSES = [look_at((0.0, 0.0, 0.0)), look_at((0.3, 0.05, 0.0)), look_at((-0.25, -0.1, 0.1)), look_at((0.1, 0.3, -0.1))]


def extrinsic(k):
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = POSES[k]
    return E


def write_png(path, seed):
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    PILImage.fromarray(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)).save(path)


def pairs(n):
    """pair.txt content: sources by descending score 10 - |i - j| (ties: lower index first)."""
    return [(i, sorted(((j, 10.0 - abs(i - j)) for j in range(n) if j != i), key=lambda x: -x[1])) for i in range(n)]


def expected_relative(k_ref, k_src):
    """Source-from-reference pose in float64 numpy: X_src = R_s R_r^T X_ref + (t_s - R_s R_r^T t_r)."""
    (Rr, tr), (Rs, ts) = POSES[k_ref], POSES[k_src]
    R = Rs @ Rr.T
    return R, ts - R @ tr


@pytest.fixture
def dtu_root(tmp_path):
    """3 views of scan1 at light 3; cams for quarter resolution (16x12) with a 2-number depth line."""
    root = tmp_path / "dtu"
    (root / "Cameras" / "train").mkdir(parents=True)
    K_quarter = np.array([[20.0, 0.0, 8.3], [0.0, 20.5, 6.1], [0.0, 0.0, 1.0]])
    for v in range(3):
        E = extrinsic(v)
        text = "extrinsic\n" + "\n".join(" ".join(repr(float(x)) for x in row) for row in E)
        text += "\n\nintrinsic\n" + "\n".join(" ".join(repr(float(x)) for x in row) for row in K_quarter)
        text += "\n\n425.0 2.5\n"
        (root / "Cameras" / "train" / f"{v:08d}_cam.txt").write_text(text)
        write_png(root / "Rectified" / "scan1_train" / f"rect_{v + 1:03d}_3_r5000.png", v)
        depth = np.full((H, W), 500.0 + v, np.float32)
        depth[:4, :4] = 0.0
        (root / "Depths" / "scan1_train").mkdir(parents=True, exist_ok=True)
        write_pfm(root / "Depths" / "scan1_train" / f"depth_map_{v:04d}.pfm", depth)
    write_pair_txt(root / "Cameras" / "pair.txt", pairs(3))
    return root, K_quarter


def test_dtu_sample_shapes_range_intrinsics_and_pose(dtu_root):
    root, Kq = dtu_root
    assert detect_layout(root) == "dtu"
    ds = MVSNetDataset(root, lights=[3], num_src=2, src_pool=2, random_sources=False)
    assert len(ds) == 3 and ds.layout == "dtu"
    s = ds[1]
    assert s["ref_image"].shape == (3, H, W) and s["src_images"].shape == (2, 3, H, W)
    assert s["ref_K"].shape == (3, 3) and s["src_K"].shape == (2, 3, 3)
    assert s["rel_R"].shape == (2, 3, 3) and s["rel_t"].shape == (2, 3) and s["ref_depth"].shape == (H, W)
    assert all(v.dtype == torch.float32 for v in s.values())
    # DTU's two-number depth line is "depth_min depth_interval" over 192 planes
    assert s["depth_min"].item() == pytest.approx(425.0)
    assert s["depth_max"].item() == pytest.approx(425.0 + 2.5 * 191)
    # the cams are for 16x12: K is scaled by 4 to the 64x48 images
    np.testing.assert_allclose(s["ref_K"].numpy(), np.diag([4.0, 4.0, 1.0]) @ Kq, rtol=1e-6)
    # reference 1, sources 0 and 2 (best first: both score 9)
    for i, src in enumerate((0, 2)):
        R, t = expected_relative(1, src)
        np.testing.assert_allclose(s["rel_R"][i].numpy(), R, atol=1e-6)
        np.testing.assert_allclose(s["rel_t"][i].numpy(), t, atol=1e-6)
    img = load_image(root / "Rectified" / "scan1_train" / "rect_002_3_r5000.png")
    np.testing.assert_array_equal(s["ref_image"].permute(1, 2, 0).numpy(), img)
    assert s["ref_depth"][0, 0] == 0 and s["ref_depth"][10, 10] == pytest.approx(501.0)
    batch = collate([ds[0], ds[2]])
    assert batch["src_images"].shape == (2, 2, 3, H, W) and batch["depth_min"].shape == (2,)


def test_dtu_depths_raw_are_halved_and_centre_cropped(dtu_root):
    root, _ = dtu_root
    raw = 1000.0 + np.arange(120)[:, None] * 200.0 + np.arange(160)[None, :]  # unique per raw pixel
    for v in range(3):
        (root / "Depths_raw" / "scan1").mkdir(parents=True, exist_ok=True)
        write_pfm(root / "Depths_raw" / "scan1" / f"depth_map_{v:04d}.pfm", raw.astype(np.float32))
    s = MVSNetDataset(root, lights=[3], num_src=1, src_pool=1)[0]  # Depths_raw preferred
    d = s["ref_depth"].numpy()
    # 160x120 -> every 2nd pixel (80x60) -> centred 64x48 crop at (x0, y0) = (8, 6)
    ys, xs = np.mgrid[0:H, 0:W]
    np.testing.assert_array_equal(d, raw[2 * (ys + 6) + 1, 2 * (xs + 8) + 1].astype(np.float32))


def test_random_crop_and_sources_are_consistent_and_reproducible(dtu_root):
    root, Kq = dtu_root
    ds = MVSNetDataset(root, lights=[3], num_src=1, src_pool=2, width=32, height=32, seed=5)
    full = MVSNetDataset(root, lights=[3], num_src=2, src_pool=2, random_sources=False, random_crop=False)
    crops, sources = set(), set()
    for epoch in range(6):
        ds.set_epoch(epoch)
        s = ds[0]
        assert s["ref_image"].shape == (3, 32, 32) and s["ref_depth"].shape == (32, 32)
        x0 = 4 * Kq[0, 2] - s["ref_K"][0, 2].item()
        y0 = 4 * Kq[1, 2] - s["ref_K"][1, 2].item()
        assert x0 == pytest.approx(round(x0), abs=1e-4) and y0 == pytest.approx(round(y0), abs=1e-4)
        x0, y0 = round(x0), round(y0)
        crops.add((x0, y0))
        ref_full = full[0]
        torch.testing.assert_close(s["ref_image"], ref_full["ref_image"][:, y0:y0 + 32, x0:x0 + 32])
        k = [i for i in range(2) if torch.allclose(ref_full["rel_t"][i], s["rel_t"][0])]
        assert len(k) == 1
        sources.add(k[0])
        torch.testing.assert_close(s["src_images"][0], ref_full["src_images"][k[0]][:, y0:y0 + 32, x0:x0 + 32])
        torch.testing.assert_close(s["src_K"][0, :2, 2], ref_full["src_K"][k[0], :2, 2] - torch.tensor([float(x0), float(y0)]))
        again = ds[0]
        assert all(torch.equal(again[key], s[key]) for key in s)  # same (seed, epoch, index) -> same sample
    assert len(crops) > 1 and sources == {0, 1}


def test_dtu_missing_depth_is_a_one_line_input_error(dtu_root):
    root, _ = dtu_root
    (root / "Depths" / "scan1_train" / "depth_map_0001.pfm").unlink()
    ds = MVSNetDataset(root, lights=[3], num_src=1)
    with pytest.raises(InputError, match="depth_map_0001.pfm: file not found"):
        ds[1]
    with pytest.raises(InputError, match="source views"):
        MVSNetDataset(root, lights=[3], num_src=3, src_pool=3)


def test_blendedmvs_scene(tmp_path):
    root = tmp_path / "blended"
    scene = root / "5a3ca9cb270f0e3f14d0eddb"
    K = np.array([[50.0, 0.0, W / 2], [0.0, 50.0, H / 2], [0.0, 0.0, 1.0]])
    for sub in ("cams", "blended_images", "rendered_depth_maps"):
        (scene / sub).mkdir(parents=True)
    for v in range(4):
        write_cam_txt(scene / "cams" / f"{v:08d}_cam.txt", extrinsic(v), K, 2.0 + v, 9.0 + v)
        rng = np.random.default_rng(v)
        PILImage.fromarray(rng.integers(0, 256, (H, W, 3), dtype=np.uint8)).save(scene / "blended_images" / f"{v:08d}.jpg")
        write_pfm(scene / "rendered_depth_maps" / f"{v:08d}.pfm", np.full((H, W), 3.0 + v, np.float32))
    write_pair_txt(scene / "cams" / "pair.txt", pairs(4))
    assert detect_layout(root) == "blendedmvs"
    ds = open_dataset(root, num_src=3, src_pool=3, random_sources=False)
    assert isinstance(ds, MVSNetDataset) and ds.layout == "blendedmvs" and len(ds) == 4
    s = ds[2]
    assert s["src_images"].shape == (3, 3, H, W) and s["ref_depth"].shape == (H, W)
    assert (s["depth_min"].item(), s["depth_max"].item()) == pytest.approx((4.0, 11.0))
    np.testing.assert_allclose(s["ref_K"].numpy(), K, rtol=1e-6)  # cams at image resolution: scale 1
    R, t = expected_relative(2, 1)  # best source of view 2 (score 9, lower index first)
    np.testing.assert_allclose(s["rel_R"][0].numpy(), R, atol=1e-6)
    np.testing.assert_allclose(s["rel_t"][0].numpy(), t, atol=1e-6)
    assert torch.all(s["ref_depth"] == 5.0)


def test_colmap_gt_scene_written_by_the_generator(tmp_path):
    from ibmvs.data.synthetic import SynthConfig, generate_scene, write_colmap_scene

    out = tmp_path / "synth"
    scene = generate_scene(SynthConfig(kind="object", num_views=4, width=W, height=H, seed=3, sparse_points_per_view=200))
    write_colmap_scene(scene, out)
    assert detect_layout(out) == "colmap"
    ds = ColmapGTDataset(out, num_src=2, src_pool=3, random_sources=False, random_crop=False)
    assert len(ds) == 4
    s = ds[0]
    assert s["ref_image"].shape == (3, H, W) and s["src_images"].shape == (2, 3, H, W)
    np.testing.assert_array_equal(s["ref_depth"].numpy(), read_pfm(out / "gt" / "depth" / "0000.pfm"))
    np.testing.assert_allclose(s["ref_K"].numpy(), scene.K[0].numpy(), rtol=1e-6)
    # depth range and sources as at inference: from the sparse model
    from ibmvs.scene import Scene

    sc = Scene.load(out / "sparse", out / "images")
    plan = plan_views(sc, ViewSelectionConfig(num_src=3))
    assert (s["depth_min"].item(), s["depth_max"].item()) == pytest.approx(tuple(plan.depth.ranges[0]), rel=1e-6)
    model = read_model(out / "sparse")
    imgs = list(model.images.values())
    Rr, tr = imgs[0].rotation(), imgs[0].tvec
    for i, j in enumerate(plan.sources[0][:2]):
        Rs, ts = imgs[j].rotation(), imgs[j].tvec
        np.testing.assert_allclose(s["rel_R"][i].numpy(), Rs @ Rr.T, atol=1e-6)
        np.testing.assert_allclose(s["rel_t"][i].numpy(), ts - Rs @ Rr.T @ tr, atol=1e-5)
    # a missing GT map is reported with its path
    (out / "gt" / "depth" / "0002.pfm").unlink()
    (out / "gt" / "depth" / "0002.npy").unlink()
    with pytest.raises(InputError, match="0002"):
        ColmapGTDataset(out, num_src=1)


def test_unknown_layout_is_an_input_error(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(InputError, match="unknown dataset layout"):
        open_dataset(tmp_path / "x")


def test_synthetic_dataset_is_deterministic_and_disjoint_from_validation():
    ds = SyntheticDataset(("object", "room"), num_src=2, width=32, height=32, seed=0)
    a, b = ds[3], ds[3]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert a["src_images"].shape == (2, 3, 32, 32) and a["ref_depth"].shape == (32, 32)
    assert set(a) == {"ref_image", "src_images", "ref_K", "src_K", "rel_R", "rel_t", "ref_depth", "depth_min", "depth_max"}
    kinds = {ds.scene(i)[0] for i in range(20)}
    assert kinds == {"object", "room"}
    seeds = [SyntheticDataset(seed=s).scene(i)[1] for s in (0, 1, 7) for i in (0, 1, 10**6)]
    assert min(seeds) >= TRAIN_SEED_BASE > max(VALIDATION_SEEDS) and len(set(seeds)) == len(seeds)
    assert not torch.equal(ds[4]["ref_image"], a["ref_image"])


def test_synthetic_scene_reuse_serves_each_scene_reuse_times_per_block():
    plain = SyntheticDataset(seed=3)
    reused = SyntheticDataset(seed=3, reuse=3, pool=4)
    assert [plain.scene_number(i) for i in range(30)] == list(range(30))  # no reuse: unchanged stream
    for block in range(3):
        numbers = [reused.scene_number(i) for i in range(block * 12, block * 12 + 12)]
        assert sorted(numbers) == sorted(list(range(block * 4, block * 4 + 4)) * 3)
    first = [reused.scene_number(i) for i in range(12)]
    assert first != sorted(first)  # shuffled, not four runs of one scene
    assert [reused.scene_number(i) for i in range(12)] == first  # a pure function of the index (resume)


def test_synthetic_scene_reuse_renders_each_scene_once_and_matches_a_fresh_render(monkeypatch):
    import ibmvs.data.datasets.synthetic_stream as stream

    calls = []
    real = stream.synthetic_sample
    monkeypatch.setattr(stream, "synthetic_sample", lambda *a, **k: calls.append(a[1]) or real(*a, **k))
    ds = SyntheticDataset(num_src=1, width=32, height=32, seed=0, reuse=2, pool=3)
    samples = [ds[i] for i in range(6)]
    assert len(calls) == 3 and len(set(calls)) == 3  # three scenes, each rendered once
    for i, s in enumerate(samples):
        kind, seed = ds.scene(i)
        fresh = real(kind, seed, 1, 32, 32)
        assert all(torch.equal(s[k], fresh[k]) for k in s)
    ds[6]  # the next block drops the cache of the previous one
    assert set(ds._cache) == {ds.scene_number(6)}
    with pytest.raises(InputError):
        SyntheticDataset(reuse=0)
