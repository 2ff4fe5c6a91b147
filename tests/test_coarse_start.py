"""Coarse start and fine end (ibmvs.model.coarse_start): the first iterations on downscaled images, the last on magnified ones."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from ibmvs.errors import InputError
from ibmvs.model import IBMVS, Features, ViewCameras, estimate_depth
from ibmvs.model.coarse_start import (AUTO_FIRST_SIDE, auto_coarse_start, check_coarse_start, coarse_start_infer,
                                      auto_fine_end, format_coarse_start, format_fine_end, parse_coarse_start,
                                      parse_fine_end, pass_scales, resolve_coarse_start, resolve_fine_end)
from tests.test_model import rig_cameras, small_rig


def test_parse_coarse_start():
    assert parse_coarse_start("") == () and parse_coarse_start("none") == () and parse_coarse_start(" None ") == ()
    assert parse_coarse_start("auto") == "auto" and parse_coarse_start("AUTO") == "auto"
    for text in ("4:2,2:1", "2:3", "8:2,4:1,2:1"):
        assert format_coarse_start(parse_coarse_start(text)) == text
    assert format_coarse_start(()) == "none"
    assert parse_coarse_start("2:3") == ((2, 3),)
    assert parse_coarse_start(" 4:1, 2:3 ") == ((4, 1), (2, 3))
    for bad in ("2", "2:x", "3:1", "2:0", "2:1,4:1", "2:1,2:1"):
        with pytest.raises(InputError, match="^--coarse-start: "):
            parse_coarse_start(bad)


def test_auto_coarse_start_by_image_size():
    # the sizes the rule was chosen at (benchmarks/README.md) and its ends
    assert auto_coarse_start(320, 240, 9) == () and auto_coarse_start(639, 400, 9) == ()
    assert auto_coarse_start(640, 480, 8) == ((2, 2),) and auto_coarse_start(480, 640, 8) == ((2, 2),)
    assert auto_coarse_start(1024, 768, 9) == ((2, 2),)
    for w, h in [(1025, 700), (1280, 960), (1600, 1067), (1984, 1312), (2048, 1536)]:
        assert auto_coarse_start(w, h, 9) == ((4, 2), (2, 1)), (w, h)
    assert auto_coarse_start(4000, 3000, 9) == ((8, 2), (4, 1), (2, 1))
    assert auto_coarse_start(9000, 6000, 9) == ((8, 2), (4, 1), (2, 1))  # 8 is the largest factor
    assert auto_coarse_start(1984, 1312, 5) == ()  # too few iterations: the paper's algorithm
    for side in range(640, 9000, 37):
        schedule = auto_coarse_start(side, side // 2, 6)
        first, n = schedule[0]
        assert n == 2 and (side / first <= AUTO_FIRST_SIDE or first == 8)  # the first decisions at <= 512 px
        assert first == 2 or side / (first // 2) > AUTO_FIRST_SIDE  # ... with the smallest such factor
        assert [f for f, _ in schedule] == [first >> k for k in range(len(schedule))] and schedule[-1][0] == 2
        check_coarse_start(schedule, 6)  # leaves full-size iterations
        assert 6 - sum(n for _, n in schedule) >= 2
    assert resolve_coarse_start("auto", 640, 480, 8) == ((2, 2),)
    assert resolve_coarse_start(((4, 1),), 640, 480, 8) == ((4, 1),)  # an explicit schedule stays
    assert resolve_coarse_start((), 1984, 1312, 9) == ()


def _rig(H=64, W=96, S=2, seed=5):
    torch.manual_seed(seed)
    model = IBMVS().eval()
    K, ref, srcs = small_rig(S, H, W, f=80.0)
    cams = rig_cameras(K, ref, srcs, torch.float64)
    ref_img, src_img = torch.rand(1, 3, H, W), torch.rand(1, S, 3, H, W)
    return model, ref_img, src_img, cams, torch.tensor([1.0]), torch.tensor([4.0])


def _f32(cams: ViewCameras) -> ViewCameras:
    return ViewCameras(*(x.float() for x in (cams.K_ref, cams.K_src, cams.R, cams.t)))


@torch.inference_mode()
def test_coarse_start_is_the_half_size_search_then_the_full_size_one(one_cpu_thread):
    """Built by hand: k iterations of the plain algorithm on 2x2-averaged images with intrinsics
    diag(1/2, 1/2, 1) K (float64), the hypothesis H^k upsampled, then iterations k .. T-1 at full size."""
    model, ref, src, cams, d_min, d_max = _rig()
    T, k = 5, 2
    out = estimate_depth(model, ref, src, _f32(cams), d_min, d_max, T, coarse_start=((2, k),))

    half = torch.diag(torch.tensor([0.5, 0.5, 1.0], dtype=torch.float64))
    small_cams = ViewCameras(half @ cams.K_ref, half @ cams.K_src, cams.R, cams.t)
    small_ref = ref.unfold(2, 2, 2).unfold(3, 2, 2).mean((-1, -2))
    small_src = src.unfold(3, 2, 2).unfold(4, 2, 2).mean((-1, -2))
    small = estimate_depth(model, small_ref, small_src, _f32(small_cams), d_min, d_max, T, return_history=True)
    H_k = small.history[k].inv_depth  # the hypothesis after k iterations
    init = F.interpolate(H_k, scale_factor=2, mode="bilinear", align_corners=False)
    feats = model.encode(torch.cat([ref, src.flatten(0, 1)], 0))
    fine = model.infer(Features([x[:1] for x in feats.levels]), Features([x[1:] for x in feats.levels]), _f32(cams),
                       d_min, d_max, T, start=k, init=init)
    torch.testing.assert_close(out.inv_depth, fine.inv_depth, rtol=1e-5, atol=1e-6)
    # the fine pass moved at most R / 2^k from the upsampled start
    assert (out.inv_depth - init).abs().max() <= 0.75 / 2 ** k + 1e-6
    assert 0 <= out.confidence.min() and out.confidence.max() <= 1


@torch.inference_mode()
def test_coarse_start_pads_to_its_factor_and_crops_back(one_cpu_thread):
    model, ref, src, cams, d_min, d_max = _rig(H=40, W=56)  # multiples of 8, not of 16 * 4
    out = estimate_depth(model, ref, src, _f32(cams), d_min, d_max, 4, return_history=True,
                         coarse_start=((4, 1), (2, 1)))
    assert out.depth.shape == out.confidence.shape == (1, 1, 40, 56)
    assert torch.isfinite(out.depth).all() and out.depth.min() >= 1 - 1e-5 and out.depth.max() <= 4 + 1e-5
    assert [it.t for it in out.history] == [2, 3]  # the full-size iterations
    assert out.history[0].inv_depth.shape[-2:] == (64, 64)  # padded to multiples of 64
    plain = estimate_depth(model, ref, src, _f32(cams), d_min, d_max, 4)
    assert not torch.equal(out.depth, plain.depth)


def test_coarse_start_needs_a_full_size_iteration():
    model, ref, src, cams, d_min, d_max = _rig()
    with pytest.raises(InputError, match="at least one of the 3 iterations at full size"):
        coarse_start_infer(model, ref, src, _f32(cams), d_min, d_max, 3, ((2, 3),))


def test_parse_fine_end():
    assert parse_fine_end("") == () and parse_fine_end("none") == () and parse_fine_end(" NONE ") == ()
    assert parse_fine_end("2:3") == (2, 3) and parse_fine_end(" 3 : 1 ") == (3, 1)
    for text in ("2:3", "4:1"):
        assert format_fine_end(parse_fine_end(text)) == text
    assert format_fine_end(()) == "none"
    assert parse_fine_end("auto") == "auto" and parse_fine_end(" Auto ") == "auto"
    for bad in ("2", "2:x", "5:1", "1:2", "2:0", "2:1,2:1"):
        with pytest.raises(InputError, match="^--fine-end: "):
            parse_fine_end(bad)
    assert pass_scales(((4, 1), (2, 2)), (2, 3), 9) == [(0.25, 1), (0.5, 2), (1.0, 3), (2.0, 3)]
    assert pass_scales((), (), 8) == [(1.0, 8)]
    check_coarse_start(((2, 2),), 8, (2, 5))  # one full-size iteration left
    with pytest.raises(InputError, match="--coarse-start and --fine-end must leave at least one of the 8"):
        check_coarse_start(((2, 2),), 8, (2, 6))


def test_auto_fine_end_where_the_coarse_start_is_half_size():
    for w, h in [(640, 480), (480, 640), (741, 500), (1024, 768)]:
        assert auto_fine_end(w, h, 8) == (2, 3) == auto_fine_end(w, h, 9), (w, h)
        assert auto_coarse_start(w, h, 8) == ((2, 2),)
        check_coarse_start(auto_coarse_start(w, h, 6), 6, auto_fine_end(w, h, 6))  # leaves a full-size iteration
    for w, h, T in [(639, 400, 9), (320, 240, 9), (1025, 700, 9), (1984, 1312, 9), (640, 480, 5)]:
        assert auto_fine_end(w, h, T) == (), (w, h, T)
    assert resolve_fine_end("auto", 640, 480, 8) == (2, 3) and resolve_fine_end((3, 1), 320, 240, 8) == (3, 1)
    assert resolve_fine_end((), 640, 480, 8) == ()


@torch.inference_mode()
def test_fine_end_is_the_magnified_search_averaged_back(one_cpu_thread):
    """Built by hand: k iterations of the plain algorithm at full size, the hypothesis H^k upsampled,
    iterations k .. T-1 on bicubically magnified images with intrinsics diag(2, 2, 1) K (float64),
    then the inverse depth averaged over each 2x2 block."""
    model, ref, src, cams, d_min, d_max = _rig()
    T, k = 5, 3
    out = estimate_depth(model, ref, src, _f32(cams), d_min, d_max, T, return_history=True, fine_end=(2, T - k))

    plain = estimate_depth(model, ref, src, _f32(cams), d_min, d_max, T, return_history=True)
    init = F.interpolate(plain.history[k].inv_depth, scale_factor=2, mode="bilinear", align_corners=False)
    double = torch.diag(torch.tensor([2.0, 2.0, 1.0], dtype=torch.float64))
    big_cams = ViewCameras(double @ cams.K_ref, double @ cams.K_src, cams.R, cams.t)
    images = torch.cat([ref, src.flatten(0, 1)], 0)
    big = F.interpolate(images, size=(128, 192), mode="bicubic", align_corners=False).clamp(0, 1)
    feats = model.encode(big)
    fine = model.infer(Features([x[:1] for x in feats.levels]), Features([x[1:] for x in feats.levels]),
                       _f32(big_cams), d_min, d_max, T, start=k, init=init)
    expected = fine.inv_depth.unfold(2, 2, 2).unfold(3, 2, 2).mean((-1, -2))
    torch.testing.assert_close(out.inv_depth, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out.depth, 1 / expected, rtol=1e-5, atol=1e-6)
    assert out.depth.shape == out.confidence.shape == (1, 1, 64, 96)
    assert [it.t for it in out.history] == [0, 1, 2]  # the full-size iterations
    assert 0 <= out.confidence.min() and out.confidence.max() <= 1
    assert not torch.allclose(out.inv_depth, plain.inv_depth)  # the magnified iterations decided otherwise somewhere


@torch.inference_mode()
def test_fine_end_after_a_coarse_start_pads_and_crops(one_cpu_thread):
    model, ref, src, cams, d_min, d_max = _rig(H=40, W=56)
    out = estimate_depth(model, ref, src, _f32(cams), d_min, d_max, 5, coarse_start=((2, 1),), fine_end=(2, 2))
    assert out.depth.shape == out.confidence.shape == (1, 1, 40, 56)
    assert torch.isfinite(out.depth).all() and out.depth.min() >= 1 - 1e-5 and out.depth.max() <= 4 + 1e-5
    coarse = estimate_depth(model, ref, src, _f32(cams), d_min, d_max, 5, coarse_start=((2, 1),))
    # the fine end only moves the last two steps: R / 2^4 + R / 2^5 at most, plus the block average's spread
    assert (out.inv_depth - coarse.inv_depth).abs().max() <= 2 * 0.75 * (1 / 16 + 1 / 32) + 1e-6
