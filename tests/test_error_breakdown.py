"""benchmarks/error_breakdown.py: visibility counts against a closed form, texture against float64."""
from __future__ import annotations

import numpy as np
import torch

from ibmvs.geometry import source_visibility
from tests.benchmark_script import load_benchmark


def _plane_rig(H=24, W=32, f=20.0, z=4.0, b=1.5):
    """A fronto-parallel plane at depth ``z``; source 0 is the reference shifted by ``b`` along x
    (``X_src = X_ref - (b, 0, 0)``), source 1 the same camera with a wrong depth map (occluder)."""
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=torch.float64)
    ref_depth = torch.full((H, W), z, dtype=torch.float64)
    ref_depth[0, :3] = 0.0  # invalid GT
    src_depths = torch.stack([torch.full((H, W), z, dtype=torch.float64), torch.full((H, W), 0.8 * z, dtype=torch.float64)])
    R = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    t = torch.tensor([[-b, 0, 0], [-b, 0, 0]], dtype=torch.float64)
    return ref_depth, src_depths, K, K.expand(2, 3, 3), R, t


def _visibility(ref_depth, src_depths, K, src_K, R, t, **kw):
    """``ibmvs.geometry.source_visibility`` of one unbatched sample: ``[S, H, W]``."""
    return source_visibility(*(x[None] for x in (ref_depth, src_depths, K, src_K, R, t)), **kw)[0]


def test_visibility_of_a_shifted_plane_is_the_closed_form():
    """Pixel centre u maps to u - f b / z in the source: seen by source 0 iff that lies in [0, W);
    source 1 shows a nearer surface everywhere (occluded); invalid reference pixels count 0."""
    ref_depth, src_depths, K, src_K, R, t = _plane_rig()
    H, W = ref_depth.shape
    seen = _visibility(ref_depth, src_depths, K, src_K, R, t)
    assert not seen[1].any()  # the occluder
    count = seen.sum(0)
    u = torch.arange(W, dtype=torch.float64) + 0.5
    expect = ((u - 20.0 * 1.5 / 4.0) >= 0).long().expand(H, W).clone()
    expect[0, :3] = 0
    assert torch.equal(count, expect)
    assert 0 < int(expect.sum()) < H * W  # both outcomes occur
    # within the tolerance the occluder counts as the same surface: 0.8 z agrees at tol 0.21, not at 0.19
    assert torch.equal(_visibility(ref_depth, src_depths, K, src_K, R, t, tol=0.21).sum(0), 2 * expect)
    assert torch.equal(_visibility(ref_depth, src_depths, K, src_K, R, t, tol=0.19).sum(0), expect)


def test_visibility_is_per_sample_in_a_batch():
    """Batched: each sample's rows equal its own unbatched result (a second sample with the
    sources swapped and another baseline)."""
    ref_depth, src_depths, K, src_K, R, t = _plane_rig()
    t2 = torch.tensor([[-0.5, 0, 0], [-2.5, 0, 0]], dtype=torch.float64)
    batch = [torch.stack(x) for x in ((ref_depth, ref_depth), (src_depths, src_depths.flip(0)), (K, K), (src_K, src_K),
                                      (R, R), (t, t2))]
    got = source_visibility(*batch)
    assert torch.equal(got[0], _visibility(ref_depth, src_depths, K, src_K, R, t))
    assert torch.equal(got[1], _visibility(ref_depth, src_depths.flip(0), K, src_K, R, t2))
    assert not torch.equal(got[0], got[1])


def test_local_texture_is_the_window_standard_deviation():
    eb = load_benchmark("error_breakdown")
    g = torch.Generator().manual_seed(5)
    img = torch.rand(3, 11, 13, generator=g, dtype=torch.float64)
    got = eb.local_texture(img, window=5).numpy()
    grey = np.pad(img.mean(0).numpy(), 2, mode="edge")
    want = np.array([[grey[i:i + 5, j:j + 5].std() for j in range(13)] for i in range(11)])
    assert np.allclose(got, want, atol=1e-9)


def test_class_shares_pool_by_pixel_counts():
    eb = load_benchmark("error_breakdown")
    labels = torch.tensor([[0, 0, 1, 1], [2, 2, 2, 0]])
    rel = torch.tensor([[0.001, 0.03, 0.2, 0.004], [0.0, 0.009, 0.5, float("inf")]])
    valid = torch.tensor([[True, True, True, True], [True, True, True, False]])
    rows = eb.class_shares(labels, rel, valid, range(3))
    assert [(r["pixels"], r["under_1"], r["under_5"]) for r in rows] == [(2, 1, 2), (2, 1, 1), (3, 2, 2)]
    pooled = eb._pool([rows, rows])  # two identical scenes: the same shares, doubled counts
    assert [p["pixels"] for p in pooled] == [4, 4, 6]
    assert abs(sum(p["share_of_pixels"] for p in pooled) - 1) < 1e-12
    assert [p["share_under_1"] for p in pooled] == [0.5, 0.5, 2 / 3]


def test_replaced_fusion_logits_hiding_a_source_give_the_network_without_it():
    """Logits that hide source 1 everywhere give the network run on source 0 alone (the sources'
    decisions are independent; only Eq. 3 mixes them), on a small untrained network and a tiny
    synthetic scene; after the block the network is itself again."""
    from ibmvs.model import IBMVS

    eb = load_benchmark("error_breakdown")
    torch.manual_seed(0)
    model = IBMVS().eval()
    cpu = torch.device("cpu")
    s = eb.render_scene("room", 11, eb.AccuracyConfig(num_src=2, width=64, height=48))

    def depth(sample):
        return torch.as_tensor(eb.run_network(model, sample, (3,), cpu)[0][3])

    def hide_source_1(full):
        logit = torch.zeros_like(full.masks)
        logit[:, 1] = eb.ORACLE_HIDDEN_LOGIT
        return logit

    both = depth(s)
    alone = depth({**s, **{k: s[k][:1] for k in ("src_images", "src_K", "rel_R", "rel_t")}})
    with eb.fusion_logits_replaced(model, hide_source_1):
        hidden = depth(s)
    assert torch.allclose(hidden, alone, rtol=1e-5, atol=0)
    assert not torch.allclose(alone, both, rtol=1e-4, atol=0)  # source 1 does matter in the network
    assert torch.equal(depth(s), both) and "decide" not in vars(model)


def test_rendered_scene_is_the_accuracy_benchmarks_scene():
    """error_breakdown renders the scene itself (to keep the sources' GT depths); it must be the
    scene accuracy.py measures (synthetic_sample), tensor for tensor."""
    from ibmvs.data.datasets import SAMPLE_KEYS, synthetic_sample

    eb = load_benchmark("error_breakdown")
    cfg = eb.AccuracyConfig(num_src=2, width=64, height=48)
    mine = eb.render_scene("object", 900_000, cfg)
    theirs = synthetic_sample("object", 900_000, cfg.num_src, cfg.width, cfg.height)
    assert mine["src_depths"].shape == (2, 48, 64)
    for k in SAMPLE_KEYS:
        assert mine[k].dtype == torch.float32 and torch.equal(mine[k], theirs[k]), k


def test_breakdown_runs_the_network_with_the_configured_coarse_start():
    """``--coarse-start`` reaches the network: the breakdown's pooled counts under 1 % and 5 % are those
    of accuracy.py's run with the same schedule on the same scene, and the paper's schedule gives other
    per-class counts (a small untrained network, one tiny room scene, T = 3)."""
    from ibmvs.model import IBMVS

    eb = load_benchmark("error_breakdown")
    torch.manual_seed(0)
    model = IBMVS().eval()
    cpu = torch.device("cpu")

    def counts(schedule):
        cfg = eb.AccuracyConfig(num_src=2, width=64, height=48, iterations=(3,), coarse_start=schedule)
        report = eb.breakdown(model, "room", [950_000], cfg, 3, cpu, log=lambda *_: None)
        per_class = [(p["under_1"], p["under_5"]) for p in report["ibmvs T=3"]["visibility"]]
        s = eb.render_scene("room", 950_000, cfg)
        pred = torch.as_tensor(eb.run_network(model, s, (3,), cpu, schedule)[0][3])
        gt = s["ref_depth"]
        rel = ((pred - gt).abs() / gt.clamp_min(1e-12))[gt > 0]
        direct = (int((rel < 0.01).sum()), int((rel < 0.05).sum()))
        return per_class, direct

    coarse, coarse_direct = counts(((2, 2),))
    paper, paper_direct = counts(())
    assert tuple(map(sum, zip(*coarse))) == coarse_direct
    assert tuple(map(sum, zip(*paper))) == paper_direct
    assert coarse != paper
