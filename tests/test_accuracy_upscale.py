"""accuracy.py --upscale: magnified inputs keep the cameras' geometry (an analytic ramp, a projected
point), and depth maps come back to the GT grid exactly where the inverse depth is linear."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ibmvs.errors import InputError
from ibmvs.geometry import backproject, pixel_centers, project, transform
from tests.benchmark_script import load_benchmark

acc = load_benchmark("accuracy")


def _sample(H=24, W=32):
    x = (torch.arange(W, dtype=torch.float64) + 0.5) / W  # a ramp in the continuous x of pixel centres
    ref = (0.2 + 0.6 * x).expand(3, H, W).float().contiguous()
    K = torch.tensor([[30.0, 0, 16.3], [0, 31.0, 11.8], [0, 0, 1]])
    return {"ref_image": ref, "src_images": ref[None].clone(), "ref_K": K, "src_K": K[None].clone(),
            "rel_R": torch.eye(3)[None], "rel_t": torch.tensor([[-0.1, 0.0, 0.0]]),
            "ref_depth": torch.full((H, W), 2.0), "depth_min": torch.tensor(1.0), "depth_max": torch.tensor(4.0)}


@pytest.mark.parametrize("factor", [2.0, 1.5])
def test_upscaled_images_sample_the_same_continuous_picture(factor):
    s = _sample()
    u = acc.upscale_sample(s, factor)
    h, w = u["ref_image"].shape[-2:]
    assert (h, w) == (round(24 * factor), round(32 * factor))
    assert torch.equal(u["ref_depth"], s["ref_depth"])  # the GT is not touched
    # new pixel j shows the old picture at x = (j + 0.5) * W / w: PyTorch's bicubic (a = -0.75) follows a
    # ramp to a small periodic error that averages out; half a pixel off would be 0.6 / 64 ~ 0.009 everywhere
    x_old = (torch.arange(w, dtype=torch.float64) + 0.5) * 32 / w / 32
    expected = 0.2 + 0.6 * x_old
    inner = slice(4, w - 4)  # away from the border, where the resize clamps
    err = u["ref_image"][0, 5, inner].double() - expected[inner]
    assert float(err.abs().max()) < 1.5e-3 and abs(float(err.mean())) < 2e-4


def test_upscaled_cameras_project_a_point_to_the_scaled_pixel():
    s = _sample()
    u = acc.upscale_sample(s, 2.0)
    uv = torch.tensor([[[7.5, 3.5], [20.25, 13.0]]], dtype=torch.float64)
    X = backproject(uv, torch.tensor([[2.0, 3.0]], dtype=torch.float64), torch.linalg.inv(s["ref_K"].double())[None])

    def in_source(sc):
        return project(transform(X, sc["rel_R"].double(), sc["rel_t"].double()), sc["src_K"].double())[0]

    torch.testing.assert_close(in_source(u), in_source(s) * 2.0)
    # and a reference pixel centre of the magnified image back-projects onto the same ray
    X2 = backproject(uv * 2.0, torch.tensor([[2.0, 3.0]], dtype=torch.float64), torch.linalg.inv(u["ref_K"].double())[None])
    torch.testing.assert_close(X2, X)


def test_to_gt_grid_is_exact_for_linear_inverse_depth_and_keeps_missing_pixels_missing():
    H, W, f = 12, 16, 2
    c = pixel_centers(H * f, W * f, dtype=torch.float64) / f  # fine pixel centres in coarse coordinates
    inv_fine = 0.3 + 0.01 * c[..., 0] + 0.02 * c[..., 1]
    got = acc.to_gt_grid((1.0 / inv_fine).numpy(), H, W)
    cc = pixel_centers(H, W, dtype=torch.float64)
    expected = 1.0 / (0.3 + 0.01 * cc[..., 0] + 0.02 * cc[..., 1])
    inner = (slice(1, -1), slice(1, -1))  # the antialiasing filter is clamped at the border
    np.testing.assert_allclose(got[inner], expected.numpy()[inner], rtol=1e-6)
    assert acc.to_gt_grid(np.zeros((H * f, W * f)), H, W).max() == 0.0
    half = np.full((H * f, W * f), 2.0)
    half[:, : W * f // 2] = 0.0
    out = acc.to_gt_grid(half, H, W)
    assert (out[:, : W // 2 - 1] == 0).all() and np.allclose(out[:, W // 2 + 1:], 2.0)
    assert out[0, W // 2 - 1] == 0 or out[0, W // 2 - 1] > 2.0  # a mixed pixel: missing or too deep, never too near
    same = np.random.default_rng(0).uniform(1, 2, (H, W))
    assert acc.to_gt_grid(same, H, W) is same


def test_nearest_back_mapping_takes_the_sample_centred_on_each_gt_pixel():
    H, W, k = 4, 5, 3
    fine = np.arange(H * k * W * k, dtype=np.float64).reshape(H * k, W * k) + 1.0
    got = acc.to_gt_grid(fine, H, W, "nearest")
    # GT pixel (i, j) has its centre at ((j + 0.5) k, (i + 0.5) k) in fine pixels: fine pixel (k i + 1, k j + 1)
    assert got.shape == (H, W) and all(got[i, j] == fine[k * i + 1, k * j + 1] for i in range(H) for j in range(W))
    # at an even factor it still takes one sample, never a mix across an edge
    edge = np.where(np.arange(2 * W)[None, :] < W, 1.0, 4.0).repeat(2 * H, 0)
    assert set(np.unique(acc.to_gt_grid(edge, H, W, "nearest"))) == {1.0, 4.0}
    with pytest.raises(InputError, match="--back-map"):
        acc.AccuracyConfig(upscale=2.0, back_map="centre").validate()


def test_quick_run_with_upscale_records_the_input_size(tmp_path):
    cfg = acc.AccuracyConfig(weights="untrained", device="cpu", scenes=1, kinds=("object",), motorcycle=False,
                             width=64, height=48, planes=8, iterations=(2,), upscale=1.5, out_dir=str(tmp_path),
                             tag="t", max_minutes=0, quick=True)
    report = acc.run(cfg)
    view = report["per_view"][0]
    assert view["size"] == [64, 48] and view["input_size"] == [96, 72]
    saved = json.loads((tmp_path / "accuracy_t.json").read_text())
    assert saved["config"]["upscale"] == 1.5
    assert {"ibmvs T=2", "plane sweep"} <= set(view["methods"])
    with pytest.raises(InputError, match="--upscale"):
        acc.AccuracyConfig(upscale=0.5).validate()
