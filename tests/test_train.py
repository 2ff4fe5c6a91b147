"""Training (Sec. 4.1): losses, the three stages, the trainer's resume, the ``train`` command."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from ibmvs import ops
from ibmvs.errors import InputError
from ibmvs.model import IBMVS, LevelOutput, ModelConfig, load_model
from ibmvs.train.config import TrainConfig
from ibmvs.train.losses import ground_truth_pyramid, gt_mask, multilevel_loss
from ibmvs.train.loop import BatchStream, Trainer
from ibmvs.geometry import inverse_depth_range
from ibmvs.train.stages import STAGE_LOSSES, _context, pick_sources, stage1_hypotheses, trainable_parameters
from tests.test_model import rig_cameras, small_rig

H, W = 32, 32
#: A narrow network keeps these CPU tests fast; the stages do not depend on the widths.
TINY = {"features": (8, 4, 2), "fpn_base_channels": 4}


def tiny_model() -> IBMVS:
    return IBMVS(ModelConfig(**TINY))


pytestmark = pytest.mark.usefixtures("torch_ops")


def tiny_sample(S: int, seed: int = 0, H: int = H, W: int = W) -> dict:
    """A hand-built sample: random images, a small rig, a GT depth of two planes with a hole."""
    g = torch.Generator().manual_seed(seed)
    K, ref, srcs = small_rig(S, H, W)
    cams = rig_cameras(K, ref, srcs)
    depth = torch.full((H, W), 1.6)
    depth[:, W // 2:] = 2.8
    depth[: H // 4, : W // 4] = 0.0  # invalid
    return {
        "ref_image": torch.rand(3, H, W, generator=g), "src_images": torch.rand(S, 3, H, W, generator=g),
        "ref_K": cams.K_ref[0], "src_K": cams.K_src[0], "rel_R": cams.R[0], "rel_t": cams.t[0],
        "ref_depth": depth, "depth_min": torch.tensor(1.0), "depth_max": torch.tensor(4.0),
    }


def tiny_cli_training(out, *options: str) -> list[float]:
    """``ibmvs train --stage 2`` for 2 steps at 48x32 on the CPU with ``options`` added; asserts
    that it succeeded and returns the logged losses."""
    from ibmvs_cli.main import cli

    res = CliRunner().invoke(cli, ["train", "--stage", "2", "--out", str(out), "--steps", "2", "--size", "48x32",
                                   "--device", "cpu", "--val-scenes", "0", "--no-progress", "--features", "8,4,2",
                                   "--iterations", "2", "--log-every", "1", *options])
    assert res.exit_code == 0, res.output
    return [json.loads(x)["loss"] for x in (out / "metrics.jsonl").read_text().splitlines() if '"train"' in x]


def batch_of(*samples) -> dict:
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}


class ListDataset(torch.utils.data.Dataset):
    """A finite dataset of fixed samples (with the ``set_epoch`` hook the trainer calls)."""

    def __init__(self, samples):
        self.samples = samples

    def __len__(self):
        return len(self.samples)

    def set_epoch(self, epoch):
        pass

    def __getitem__(self, i):
        return self.samples[i]


# ------------------------------------------------------------------------------------ losses
def test_gt_mask_direction():
    depth = torch.tensor([[1.0, 2.0, 3.0, 5.0]]).expand(4, 4)[None]
    gt = ground_truth_pyramid(depth)
    hyp = torch.full((1, 1, 4, 4), 1.0 / 2.5)  # hypothesis depth h = 2.5
    mask = gt_mask(gt.inv_depth[-1], hyp)[0, 0, 0]
    # B_GT = 1 where the GT depth is in front of (closer than) the hypothesis: d_GT < h
    assert mask.tolist() == [1.0, 1.0, 0.0, 0.0]


def test_ground_truth_pyramid_blocks():
    g = torch.Generator().manual_seed(3)
    depth = 1.0 + 3.0 * torch.rand(1, 8, 8, generator=g, dtype=torch.float64)
    depth[0, 0, 1] = 0.0  # invalidates the first 2x2 block and the first 4x4 block
    gt = ground_truth_pyramid(depth)
    inv = 1.0 / np.where(depth[0].numpy() > 0, depth[0].numpy(), np.nan)
    assert gt.valid[1][0, 0].tolist()[0][:2] == [False, True]
    assert gt.valid[0][0, 0].tolist() == [[False, True], [True, True]]
    np.testing.assert_allclose(gt.inv_depth[1][0, 0, 0, 1].item(), inv[0:2, 2:4].mean(), rtol=1e-12)
    np.testing.assert_allclose(gt.inv_depth[0][0, 0, 1, 1].item(), inv[4:8, 4:8].mean(), rtol=1e-12)
    assert gt.valid[2][0, 0].sum() == 63


def test_multilevel_loss_equals_float64_hand_computation():
    g = torch.Generator().manual_seed(0)
    B, S, Hh, Ww = 2, 3, 8, 12
    depth = 1.0 + 4.0 * torch.rand(B, Hh, Ww, generator=g, dtype=torch.float64)
    depth[0, 2:5, 3:7] = 0.0
    depth[1, :, :2] = float("nan")
    hyp = 1.0 / (1.0 + 4.0 * torch.rand(B, 1, Hh, Ww, generator=g, dtype=torch.float64))
    masks = [torch.rand(B, S, Hh // 4 * 2 ** l, Ww // 4 * 2 ** l, generator=g, dtype=torch.float64) for l in range(3)]
    masks[2][0, 0, 0, 0] = 0.0  # exercises the clamp
    lam = (0.25, 0.5, 1.0)
    eps = 1e-6
    out = multilevel_loss(masks, hyp, ground_truth_pyramid(depth), lam, eps)

    d = depth.numpy()
    Hy = hyp.numpy()[:, 0]
    expected = 0.0
    for l in range(3):
        f = 2 ** (2 - l)
        level = 0.0
        for b in range(B):
            total, count = 0.0, 0
            for i in range(Hh // f):
                for j in range(Ww // f):
                    block = d[b, i * f:(i + 1) * f, j * f:(j + 1) * f]
                    if not (np.isfinite(block).all() and (block > 0).all()):
                        continue
                    gt_inv = np.mean(1.0 / block)
                    h_inv = Hy[b, i * f:(i + 1) * f, j * f:(j + 1) * f].mean()
                    y = 1.0 if gt_inv > h_inv else 0.0
                    count += 1
                    for s in range(S):
                        p = min(max(masks[l][b, s, i, j].item(), eps), 1 - eps)
                        total += -(y * math.log(p) + (1 - y) * math.log(1 - p))
            level += total / count / B
        np.testing.assert_allclose(out.levels[l].item(), level, rtol=1e-10)
        expected += lam[l] * level
    np.testing.assert_allclose(out.total.item(), expected, rtol=1e-10)


# ------------------------------------------------------------------------------------ stages
@pytest.fixture(scope="module")
def tiny_batches():
    return {1: batch_of(tiny_sample(1)), 2: batch_of(tiny_sample(2)), 4: batch_of(tiny_sample(4))}


@pytest.mark.parametrize("stage", [1, 2, 3])
def test_each_stage_overfits_a_tiny_batch(stage, tiny_batches):
    torch.manual_seed(0)
    model = tiny_model()
    cfg = TrainConfig.for_stage(stage, iterations=3, lr=1e-3, num_sources=2 if stage == 3 else None)
    batch = tiny_batches[cfg.num_sources]
    loss_fn = STAGE_LOSSES[stage]
    params = trainable_parameters(model, stage)
    opt = torch.optim.Adam(params, lr=cfg.lr)

    def loss():  # fixed batch and fixed random draws (the same D_rand / t / sources each time)
        return loss_fn(model, batch, cfg, torch.Generator().manual_seed(1)).loss

    with torch.no_grad():
        before = loss().item()
    for _ in range(15):
        opt.zero_grad()
        loss().backward()
        opt.step()
    with torch.no_grad():
        after = loss().item()
    assert after < 0.8 * before, (before, after)


def test_stage1_hypothesis_is_constant_and_uniform_in_inverse_depth(tiny_batches, monkeypatch):
    model = tiny_model()
    seen = []
    decide = model.decide
    monkeypatch.setattr(model, "decide", lambda ctx, h, **kw: seen.append(h.clone()) or decide(ctx, h, **kw))
    cfg = TrainConfig.for_stage(1)
    for k in range(20):
        with torch.no_grad():
            STAGE_LOSSES[1](model, tiny_batches[1], cfg, torch.Generator().manual_seed(k))
    vals = torch.stack([h.flatten()[0] for h in seen])
    assert all((h == h.flatten()[0]).all() for h in seen)  # constant over the image
    assert vals.min() >= 1 / 4.0 and vals.max() <= 1 / 1.0  # within [D_max, D_min]
    assert vals.max() - vals.min() > 0.3  # spread over the range


def test_stage1_near_gt_hypotheses_lie_within_a_late_search_interval(tiny_batches):
    batch = tiny_batches[1]
    gt = ground_truth_pyramid(batch["ref_depth"])
    valid, h_gt = gt.valid[-1], gt.inv_depth[-1]
    D_min, D_max, R = inverse_depth_range(batch["depth_min"].float(), batch["depth_max"].float())
    lo, hi = D_max.view(-1, 1, 1, 1), D_min.view(-1, 1, 1, 1)
    cfg = TrainConfig.for_stage(1, stage1_hypothesis="near_gt", iterations=8)
    worst, above, below = 0.0, 0, 0
    for k in range(20):
        hyp = stage1_hypotheses(batch, gt, cfg, torch.Generator().manual_seed(k))
        assert hyp.shape == h_gt.shape and (hyp >= lo - 1e-6).all() and (hyp <= hi + 1e-6).all()
        off = (hyp - h_gt)[valid] / R.abs().view(-1, 1, 1, 1).expand_as(h_gt)[valid]
        worst = max(worst, off.abs().max().item())
        above, below = above + int((off > 0).sum()), below + int((off < 0).sum())
        # a smooth offset: between neighbours it changes by at most its range over one grid cell
        W = hyp.shape[-1]
        rel = torch.where(valid, (hyp - h_gt) / R.abs().view(-1, 1, 1, 1), torch.nan)
        free = (hyp > lo + 1e-6) & (hyp < hi - 1e-6)  # not clamped
        both = (free & valid)[..., 1:] & (free & valid)[..., :-1]
        d = (rel[..., 1:] - rel[..., :-1])[both]
        assert d.abs().max() <= 0.5 * 2 * (W // 16 + 1) / (W - 1) * 1.01
    assert worst <= 0.5 + 1e-6 and worst > 0.2  # within |R| / 2^k, k >= 1, and not collapsed onto the GT
    assert above > 0 and below > 0  # both decisions occur
    # invalid pixels keep the paper's draw: the constant hypothesis of the same seed
    assert (~valid).any()
    constant = stage1_hypotheses(batch, gt, TrainConfig.for_stage(1), torch.Generator().manual_seed(19))
    assert torch.equal(hyp[~valid], constant[~valid]) and not torch.equal(hyp[valid], constant[valid])


def test_stage1_mixed_hypotheses_draw_both_kinds(tiny_batches):
    batch = tiny_batches[1]
    gt = ground_truth_pyramid(batch["ref_depth"])
    cfg = TrainConfig.for_stage(1, stage1_hypothesis="mixed")
    kinds = set()
    for k in range(16):
        hyp = stage1_hypotheses(batch, gt, cfg, torch.Generator().manual_seed(k))
        for b in range(hyp.shape[0]):
            kinds.add(bool((hyp[b] == hyp[b].flatten()[0]).all()))  # constant over the image or not
    assert kinds == {True, False}
    with pytest.raises(InputError, match="stage1_hypothesis"):
        TrainConfig.for_stage(1, stage1_hypothesis="gt")


def test_stage2_iterates_without_gradient_across_iterations(tiny_batches, monkeypatch):
    model = tiny_model()
    seen = []
    decide = model.decide
    monkeypatch.setattr(model, "decide", lambda ctx, h, **kw: seen.append(h) or decide(ctx, h, **kw))
    cfg = TrainConfig.for_stage(2, iterations=4)
    out = STAGE_LOSSES[2](model, tiny_batches[1], cfg, torch.Generator().manual_seed(0))
    assert len(seen) == 4 and len(out.info["per_iteration"]) == 4
    assert all(not h.requires_grad and h.grad_fn is None for h in seen)
    # H^0 is the middle of the inverse range, and each step moves by at most R / 2^(t+1)
    np.testing.assert_allclose(seen[0].flatten()[0].item(), (1.0 + 0.25) / 2, rtol=1e-6)
    for t in range(3):
        assert (seen[t + 1] - seen[t]).abs().max() <= 0.375 / 2 ** (t + 1) + 1e-6
    np.testing.assert_allclose(out.loss.item(), sum(out.info["per_iteration"]).item(), rtol=1e-5)
    out.loss.backward()  # the loss is differentiable through every iteration's decision


@pytest.mark.parametrize("stage", [1, 2])
def test_stages_1_and_2_skip_the_wnets_without_changing_loss_or_gradients(stage, tiny_batches, monkeypatch):
    """The W-Nets are frozen in stages 1 and 2 and their outputs do not enter the loss, so the
    stages skip them: the same loss and gradients as a run that evaluates them."""
    cfg = TrainConfig.for_stage(stage, iterations=3)

    def loss_and_grads(model):
        trainable_parameters(model, stage)
        out = STAGE_LOSSES[stage](model, tiny_batches[1], cfg, torch.Generator().manual_seed(3))
        out.loss.backward()
        return out.loss.detach(), [p.grad.clone() for p in model.parameters() if p.grad is not None]

    torch.manual_seed(0)
    skipping = tiny_model()
    evaluating = tiny_model()
    evaluating.load_state_dict(skipping.state_dict())
    wnet_calls = []
    for wnet in evaluating.wnets:
        wnet.register_forward_hook(lambda *_: wnet_calls.append(1))
    decide = evaluating.decide
    monkeypatch.setattr(evaluating, "decide", lambda ctx, h, **kw: decide(ctx, h))  # always with W-Nets
    loss_a, grads_a = loss_and_grads(skipping)
    loss_b, grads_b = loss_and_grads(evaluating)
    assert wnet_calls  # the reference run did evaluate them
    torch.testing.assert_close(loss_a, loss_b, rtol=0, atol=0)
    assert len(grads_a) == len(grads_b) > 0
    for a, b in zip(grads_a, grads_b):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_decide_without_weights_gives_the_same_masks(tiny_batches):
    torch.manual_seed(0)
    model = tiny_model().eval()
    model.source_chunk = 1  # the chunked path concatenates per-source parts
    batch = tiny_batches[2]
    with torch.no_grad():
        ctx = _context(model, batch)
        hyp = torch.full((1, 1, H, W), 0.5)
        full, masks_only = model.decide(ctx, hyp), model.decide(ctx, hyp, weights=False)
    assert ctx.chunk == 1
    for a, b in zip(full, masks_only):
        assert b.weights_logit is None and a.weights_logit.shape == a.masks.shape
        torch.testing.assert_close(a.masks, b.masks, rtol=0, atol=0)


class FakeNet(torch.nn.Module):
    """Stands in for IBMVS: fixed masks/weights with a learnable scale, records its calls."""

    def __init__(self, S):
        super().__init__()
        g = torch.Generator().manual_seed(5)
        self.masks = [torch.rand(1, S, H // 4 * 2 ** l, W // 4 * 2 ** l, generator=g, dtype=torch.float64) for l in range(3)]
        self.w = [torch.randn(1, S, H // 4 * 2 ** l, W // 4 * 2 ** l, generator=g, dtype=torch.float64) for l in range(3)]
        self.scale = torch.nn.Parameter(torch.ones((), dtype=torch.float64))
        self.calls = []

    def encode(self, images):
        from ibmvs.model.network import Features
        return Features([images[:, :1]] * 3)

    def prepare(self, ref, src, cams):
        return type("Ctx", (), {"B": 1, "S": cams.K_src.shape[1]})()

    def decide(self, ctx, h):
        self.calls.append((h.detach().clone(), torch.is_grad_enabled()))
        return [LevelOutput(m * self.scale, w * self.scale) for m, w in zip(self.masks, self.w)]


def test_stage3_loss_is_individual_plus_fused_at_one_iteration(tiny_batches):
    net = FakeNet(4)
    cfg = TrainConfig.for_stage(3, iterations=8)
    batch = {k: v.double() for k, v in tiny_batches[4].items()}
    rand = torch.Generator().manual_seed(11)
    out = STAGE_LOSSES[3](net, batch, cfg, rand)
    t = out.info["t"]
    assert 0 <= t < 8 and len(net.calls) == t + 1
    assert [c[1] for c in net.calls] == [False] * t + [True]  # iterations before t run without gradients
    # the hypothesis at t follows the inference update (Eq. 2 and 3 with the W-Net weights)
    H_ref = net.calls[0][0]
    for k in range(t):
        H_ref, _ = ops.hypothesis_update(H_ref, net.masks[2], net.w[2], torch.tensor([-0.375 / 2 ** (k + 1)], dtype=torch.float64))
    torch.testing.assert_close(net.calls[-1][0], H_ref)
    gt = ground_truth_pyramid(batch["ref_depth"])
    individual = multilevel_loss(net.masks, H_ref, gt).total
    fused = multilevel_loss([ops.fuse_masks(m, w) for m, w in zip(net.masks, net.w)], H_ref, gt).total
    torch.testing.assert_close(out.loss, individual + fused)
    # several draws give several t
    ts = {STAGE_LOSSES[3](FakeNet(4), batch, cfg, torch.Generator().manual_seed(k)).info["t"] for k in range(30)}
    assert len(ts) >= 5


@pytest.mark.parametrize("stage", [1, 2, 3])
def test_which_networks_get_gradients(stage, tiny_batches):
    torch.manual_seed(0)
    model = IBMVS()  # the default network
    cfg = TrainConfig.for_stage(stage, iterations=2, num_sources=2 if stage == 3 else None)
    trainable_parameters(model, stage)
    STAGE_LOSSES[stage](model, tiny_batches[cfg.num_sources], cfg, torch.Generator().manual_seed(1)).loss.backward()
    wnet_grads = [p.grad for p in model.wnets.parameters()]
    dnet_grads = [p.grad for p in model.dnets.parameters()]
    assert any(g is not None and g.abs().sum() > 0 for g in dnet_grads)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.fpn.parameters())
    if stage == 3:
        assert sum(int(g is not None and g.abs().sum() > 0) for g in wnet_grads) >= len(wnet_grads) // 2
    else:
        assert all(g is None for g in wnet_grads)


def test_pick_sources_draws_per_sample():
    batch = batch_of(tiny_sample(4, 0), tiny_sample(4, 1))
    picked = pick_sources(batch, 2, torch.Generator().manual_seed(0))
    assert picked["src_images"].shape == (2, 2, 3, H, W) and picked["rel_t"].shape == (2, 2, 3)
    for b in range(2):
        for s in range(2):  # every picked source is one of that sample's sources, consistently
            k = [i for i in range(4) if torch.equal(batch["rel_t"][b, i], picked["rel_t"][b, s])]
            assert len(k) == 1 and torch.equal(batch["src_images"][b, k[0]], picked["src_images"][b, s])


# ------------------------------------------------------------------------------------ config
def test_config_defaults_follow_the_paper():
    c1, c2, c3 = (TrainConfig.for_stage(s) for s in (1, 2, 3))
    assert (c1.lr, c2.lr, c3.lr) == (1e-4, 1e-4, 1e-5)
    assert (c1.num_sources, c2.num_sources, c3.num_sources) == (1, 1, 4)
    assert c1.level_weights == (0.25, 0.5, 1.0) and c2.iterations == 8 and c1.batch_size == 1
    assert TrainConfig.from_dict(json.loads(json.dumps(c3.to_dict()))) == c3
    with pytest.raises(InputError, match="width"):
        TrainConfig.for_stage(1, width=30)
    with pytest.raises(InputError, match="stage"):
        TrainConfig.for_stage(4)


def test_learning_rate_warmup_then_schedule():
    from ibmvs.train.loop import learning_rate

    const = TrainConfig.for_stage(2, lr=1e-3, warmup_steps=4)
    assert [learning_rate(const, s) for s in range(6)] == pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3, 1e-3])
    assert learning_rate(TrainConfig.for_stage(2, lr=1e-3), 0) == 1e-3  # default: no warm-up (the paper)
    cos = TrainConfig.for_stage(2, lr=1e-3, lr_schedule="cosine", max_steps=100, warmup_steps=10)
    plain = TrainConfig.for_stage(2, lr=1e-3, lr_schedule="cosine", max_steps=100)
    for s in (0, 4, 9, 10, 50, 99):
        factor = min(1.0, (s + 1) / 10)
        cosine = 1e-3 * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * s / 100)))
        assert learning_rate(cos, s) == pytest.approx(factor * cosine) == pytest.approx(factor * learning_rate(plain, s))
    with pytest.raises(InputError, match="warmup_steps"):
        TrainConfig.for_stage(2, warmup_steps=-1)


def test_trainer_applies_the_warmup_learning_rate(tmp_path):
    data = ListDataset([tiny_sample(1, seed=k) for k in range(2)])
    cfg = _trainer_cfg(stage=1, max_steps=3, warmup_steps=3)
    Trainer(cfg, tmp_path / "w", progress=False, log=lambda m: None, dataset=data).run()
    lrs = [json.loads(x)["lr"] for x in (tmp_path / "w" / "metrics.jsonl").read_text().splitlines() if '"train"' in x]
    assert lrs == pytest.approx([1e-3 / 3, 2e-3 / 3, 1e-3])


# ------------------------------------------------------------------------------------ trainer
def test_batch_stream_epochs_cover_the_dataset():
    data = ListDataset([{"x": torch.tensor(float(i))} for i in range(5)])
    stream = BatchStream(data, 2, seed=0, device=torch.device("cpu"))
    assert stream.steps_per_epoch == 2
    first = [i for s in range(2) for i in stream.indices(s)[1]]
    second = [i for s in range(2, 4) for i in stream.indices(s)[1]]
    assert len(set(first)) == 4 and len(set(second)) == 4 and stream.indices(2)[0] == 1
    assert stream.indices(3) == BatchStream(data, 2, 0, torch.device("cpu")).indices(3)


def test_batch_stream_workers_give_the_same_batches():
    data = ListDataset([{"x": torch.tensor([float(i)])} for i in range(5)])
    plain = BatchStream(data, 2, seed=4, device=torch.device("cpu"))
    workers = BatchStream(data, 2, seed=4, device=torch.device("cpu"), num_workers=1)
    it = workers.iterate(1)  # starts mid-epoch, crosses into the next epochs
    for step in range(1, 6):
        got_step, batch = next(it)
        assert got_step == step and torch.equal(batch["x"], plain.batch(step)["x"])


def _trainer_cfg(**kw):
    base = dict(model=dict(TINY), iterations=2, lr=1e-3, max_steps=4, checkpoint_every=100, log_every=1, val_scenes=0, device="cpu",
                width=W, height=H)
    base.update(kw)
    return TrainConfig.for_stage(kw.pop("stage", 2), **{k: v for k, v in base.items() if k != "stage"})


def test_resume_reproduces_an_uninterrupted_run(tmp_path):
    data = ListDataset([tiny_sample(1, seed=k) for k in range(3)])
    cfg = _trainer_cfg(stage=2)
    straight = Trainer(cfg, tmp_path / "a", progress=False, log=lambda m: None, dataset=data)
    assert straight.run()["status"] == "done"

    first = Trainer(cfg, tmp_path / "b", progress=False, log=lambda m: None, dataset=data)
    assert first.run(stop_at=2) == {"status": "paused", "step": 2, "final": None, "validation": None,
                                    "validation_step": None}
    assert not (tmp_path / "b" / "final.pt").exists()
    logs = []
    second = Trainer(cfg, tmp_path / "b", resume=True, progress=False, log=logs.append, dataset=data)
    assert second.step == 2 and any("step 2" in m for m in logs)
    assert second.run()["status"] == "done"
    a = load_model(tmp_path / "a" / "final.pt").state_dict()
    b = load_model(tmp_path / "b" / "final.pt").state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert any(not torch.equal(a[k], v) for k, v in tiny_model().state_dict().items())  # training changed something
    steps = [json.loads(x)["step"] for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]
    # the stream settings cannot change on resume
    with pytest.raises(InputError, match="lr"):
        Trainer(_trainer_cfg(stage=2, lr=5e-4), tmp_path / "b", resume=True, progress=False, log=lambda m: None, dataset=data)


def test_a_fresh_run_in_an_earlier_runs_folder_keeps_none_of_its_results(tmp_path):
    """Without --resume, the earlier run's final.pt and log lines must not pass for the new run's
    (an export that takes final.pt before last.pt would otherwise ship the earlier weights)."""
    data = ListDataset([tiny_sample(1, seed=k) for k in range(3)])
    Trainer(_trainer_cfg(stage=2), tmp_path / "r", progress=False, log=lambda m: None, dataset=data).run()
    assert (tmp_path / "r" / "final.pt").is_file()
    with pytest.raises(InputError):  # bad input: nothing of the earlier run is lost
        Trainer(_trainer_cfg(stage=2, init=str(tmp_path / "missing.pt")), tmp_path / "r", progress=False,
                log=lambda m: None, dataset=data)
    assert (tmp_path / "r" / "final.pt").is_file() and (tmp_path / "r" / "metrics.jsonl").read_text()
    logs = []
    again = Trainer(_trainer_cfg(stage=2, lr=5e-4, max_steps=3), tmp_path / "r", progress=False, log=logs.append,
                    dataset=data)
    assert again.run(stop_at=2)["status"] == "paused"
    assert not (tmp_path / "r" / "final.pt").exists()
    records = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2] and all(r["lr"] == pytest.approx(5e-4) for r in records)  # not 1e-3
    assert any("earlier run's final.pt, metrics.jsonl removed" in m for m in logs)
    assert torch.load(tmp_path / "r" / "last.pt", weights_only=True)["step"] == 2


def _scripted_validation(monkeypatch, scores):
    """Replace the validation by one that returns the objects' share under 1 % from ``scores`` in turn
    (the rooms' is half of it) and keeps a copy of the weights it saw; returns the list of those copies."""
    import ibmvs.train.loop as loop
    seen, it = [], iter(scores)

    def fake_validate(model, scenes, iterations, amp=False):
        seen.append({k: v.detach().clone() for k, v in model.state_dict().items()})
        s = next(it)
        m = {"under_1": s, "under_2": s, "under_5": s, "abs_rel": 1 - s, "num_valid": 1}
        return {"object": m, "room": dict(m, under_1=s / 2), "all": m}  # score = 0.75 s

    monkeypatch.setattr(loop, "validate", fake_validate)
    monkeypatch.setattr(loop, "validation_scenes", lambda *a, **k: [])
    return seen


def test_best_checkpoint_keeps_the_best_validated_weights_across_a_resume(tmp_path, monkeypatch):
    data = ListDataset([tiny_sample(1, seed=k) for k in range(3)])
    t1 = Trainer(_trainer_cfg(stage=1, max_steps=1), tmp_path / "s1", progress=False, log=lambda m: None, dataset=data)
    t1.run()
    init = str(tmp_path / "s1" / "final.pt")
    # validations at steps 0 (the init), 1, 2 | resume | 3, 4 (the end); step 2 scores best until step 4;
    # the last score is for the fresh run at the end
    seen = _scripted_validation(monkeypatch, [0.3, 0.2, 0.6, 0.5, 0.8, 0.9])
    cfg = _trainer_cfg(stage=2, init=init, validate_every=1, val_scenes=1)
    logs = []
    first = Trainer(cfg, tmp_path / "b", progress=False, log=logs.append, dataset=data)
    first.run(stop_at=2)
    best = torch.load(tmp_path / "b" / "best.pt", weights_only=True)
    assert best["step"] == 2 and best["score"] == pytest.approx(0.45)
    assert best["validation"]["object"]["under_1"] == 0.6
    for k, v in load_model(tmp_path / "b" / "best.pt").state_dict().items():
        assert torch.equal(v, seen[2][k]), k
    for k, v in load_model(init).state_dict().items():  # the step-0 validation saw the init
        assert torch.equal(v, seen[0][k]), k
    assert sum("(best so far)" in m for m in logs) == 2  # steps 0 and 2
    second = Trainer(cfg, tmp_path / "b", resume=True, progress=False, log=lambda m: None, dataset=data)
    assert second.best_score == pytest.approx(0.45)
    logs = []  # resumed with other validation settings, best.pt's score does not count
    other = Trainer(_trainer_cfg(stage=2, init=init, validate_every=1, val_scenes=1, val_sources=2), tmp_path / "b",
                    resume=True, progress=False, log=logs.append, dataset=data)
    assert other.best_score == -math.inf and any("other validation settings" in m for m in logs)
    second.run(stop_at=3)  # step 3 scores 0.5 < 0.6: best.pt stays
    assert torch.load(tmp_path / "b" / "best.pt", weights_only=True)["step"] == 2
    Trainer(cfg, tmp_path / "b", resume=True, progress=False, log=lambda m: None, dataset=data).run()
    best = torch.load(tmp_path / "b" / "best.pt", weights_only=True)
    assert best["step"] == 4 and best["score"] == pytest.approx(0.6)
    final = load_model(tmp_path / "b" / "final.pt").state_dict()
    for k, v in load_model(tmp_path / "b" / "best.pt").state_dict().items():
        assert torch.equal(v, final[k]), k
    # a fresh run in the same folder does not inherit the old best.pt; validated only at the end, it writes none
    Trainer(_trainer_cfg(stage=2, init=init, val_scenes=1), tmp_path / "b", progress=False, log=lambda m: None,
            dataset=data).run()
    assert not (tmp_path / "b" / "best.pt").exists() and len(seen) == 6


def test_a_paused_run_reports_the_step_its_validation_measured(tmp_path, monkeypatch):
    """A pause does not validate: the validation a paused run returns and saves is of an earlier step,
    and says which (a log once read the step-600 numbers as the paused step 790's)."""
    data = ListDataset([tiny_sample(1, seed=k) for k in range(3)])
    _scripted_validation(monkeypatch, [0.2, 0.4])
    cfg = _trainer_cfg(stage=2, validate_every=2, val_scenes=1)
    paused = Trainer(cfg, tmp_path / "r", progress=False, log=lambda m: None, dataset=data).run(stop_at=3)
    assert (paused["step"], paused["validation_step"], paused["validation"]["object"]["under_1"]) == (3, 2, 0.2)
    last = torch.load(tmp_path / "r" / "last.pt", weights_only=True)
    assert (last["step"], last["validation_step"]) == (3, 2)
    resumed = Trainer(cfg, tmp_path / "r", resume=True, progress=False, log=lambda m: None, dataset=data)
    assert resumed.last_validation_step == 2
    done = resumed.run()  # validated afresh at the end
    assert (done["step"], done["validation_step"], done["validation"]["object"]["under_1"]) == (4, 4, 0.4)
    assert torch.load(tmp_path / "r" / "final.pt", weights_only=True)["validation_step"] == 4


def test_validation_uses_val_sources_views(tmp_path):
    """Stage 2 trains with one source; ``val_sources`` validates with more (as inference runs)."""
    data = ListDataset([tiny_sample(1)])
    for val_sources, expected in ((None, 1), (2, 2)):
        tr = Trainer(_trainer_cfg(stage=2, max_steps=1, val_scenes=1, val_sources=val_sources), tmp_path / str(expected),
                     progress=False, log=lambda m: None, dataset=data)
        result = tr.run()["validation"]
        assert {"object", "room"} <= set(result)
        assert [sc.sample["src_images"].shape[0] for sc in tr._val_scenes] == [expected, expected]
    with pytest.raises(InputError, match="val_sources"):
        TrainConfig.for_stage(2, val_sources=0)


def test_stage1_and_2_leave_wnet_untouched_and_stage3_trains_it(tmp_path):
    data = ListDataset([tiny_sample(2, seed=k) for k in range(2)])
    for stage in (1, 3):
        cfg = _trainer_cfg(stage=stage, max_steps=2, iterations=2, num_sources=2 if stage == 3 else None)
        tr = Trainer(cfg, tmp_path / f"s{stage}", progress=False, log=lambda m: None, dataset=data)
        w0 = [p.detach().clone() for p in tr.model.wnets.parameters()]
        d0 = [p.detach().clone() for p in tr.model.dnets.parameters()]
        tr.run()
        w_changed = any(not torch.equal(a, b) for a, b in zip(w0, tr.model.wnets.parameters()))
        assert any(not torch.equal(a, b) for a, b in zip(d0, tr.model.dnets.parameters()))
        assert w_changed == (stage == 3)


def test_wnet_only_stage3_trains_the_wnet_alone(tmp_path, tiny_batches):
    """``wnet_only``: the W-Net changes, every other weight stays bit-identical; the W-Net's
    gradient is the one of joint stage 3 and no other parameter gets one."""
    data = ListDataset([tiny_sample(2, seed=k) for k in range(2)])
    cfg = _trainer_cfg(stage=3, max_steps=2, iterations=2, num_sources=2, wnet_only=True)
    tr = Trainer(cfg, tmp_path / "w", progress=False, log=lambda m: None, dataset=data)
    before = {k: v.clone() for k, v in tr.model.state_dict().items()}
    tr.run()
    after = tr.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("wnets.") for k in changed)
    assert json.loads((tmp_path / "w" / "config.json").read_text())["wnet_only"] is True

    # the W-Net's gradient is the joint stage 3's; nothing else gets one
    torch.manual_seed(0)
    model = IBMVS()
    grads = {}
    for wnet_only in (False, True):
        cfg = TrainConfig.for_stage(3, iterations=2, num_sources=2, wnet_only=wnet_only)
        params = trainable_parameters(model, 3, wnet_only=wnet_only)
        model.zero_grad(set_to_none=True)
        STAGE_LOSSES[3](model, tiny_batches[2], cfg, torch.Generator().manual_seed(1)).loss.backward()
        grads[wnet_only] = {n: p.grad for n, p in model.named_parameters()}
    assert {id(p) for p in params} == {id(p) for p in model.wnets.parameters()}
    assert all((g is None) != n.startswith("wnets.") for n, g in grads[True].items())
    assert any(grads[True][n].abs().sum() > 0 for n in grads[True] if n.startswith("wnets."))
    for n, g in grads[True].items():
        if g is not None:
            torch.testing.assert_close(g, grads[False][n], rtol=1e-5, atol=0)
    for stage in (1, 2):
        with pytest.raises(InputError, match="wnet_only"):
            TrainConfig.for_stage(stage, wnet_only=True)
    with pytest.raises(InputError, match="wnet_only"):
        TrainConfig.for_stage(3, wnet_only=True, fusion="mean")


def test_init_loads_the_previous_stage(tmp_path):
    data = ListDataset([tiny_sample(1)])
    t1 = Trainer(_trainer_cfg(stage=1, max_steps=1), tmp_path / "s1", progress=False, log=lambda m: None, dataset=data)
    t1.run()
    cfg2 = _trainer_cfg(stage=2, max_steps=1, init=str(tmp_path / "s1" / "final.pt"))
    t2 = Trainer(cfg2, tmp_path / "s2", progress=False, log=lambda m: None, dataset=data)
    for k, v in load_model(tmp_path / "s1" / "final.pt").state_dict().items():
        assert torch.equal(t2.model.state_dict()[k], v)


def test_stage3_weights_infer_with_the_fusion_they_were_trained_for(tmp_path):
    """A stage-3 run from a mean-fusion checkpoint produces weights that infer with the W-Net."""
    from ibmvs.model import save_checkpoint

    save_checkpoint(tmp_path / "s2.pt", IBMVS(ModelConfig(features=(8, 4, 2), fusion="mean")), step=1)
    data = ListDataset([tiny_sample(2)])
    cfg3 = _trainer_cfg(stage=3, max_steps=1, num_sources=2, init=str(tmp_path / "s2.pt"))
    assert cfg3.fusion == "wnet"
    Trainer(cfg3, tmp_path / "s3", progress=False, log=lambda m: None, dataset=data).run()
    assert load_model(tmp_path / "s3" / "final.pt").cfg.fusion == "wnet"
    cfg2 = _trainer_cfg(stage=2, max_steps=1, init=str(tmp_path / "s2.pt"))
    Trainer(cfg2, tmp_path / "s2", progress=False, log=lambda m: None, dataset=data).run()
    assert load_model(tmp_path / "s2" / "final.pt").cfg.fusion == "mean"  # stages 1-2 leave it alone


# ------------------------------------------------------------------------------------ CLI
def test_cli_train_writes_the_run_folder(tmp_path):
    from ibmvs_cli.main import cli

    out = tmp_path / "run"
    args = ["train", "--stage", "1", "--out", str(out), "--steps", "2", "--size", "48x32", "--device", "cpu",
            "--val-scenes", "1", "--log-every", "1", "--no-progress", "--features", "8,4,2", "--scene-reuse", "2"]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    for name in ("metrics.jsonl", "config.json", "last.pt", "final.pt"):
        assert (out / name).is_file(), name
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in lines if r["type"] == "train"]
    val = [r for r in lines if r["type"] == "val"]
    assert [r["step"] for r in train] == [1, 2] and all(math.isfinite(r["loss"]) for r in train)
    assert set(train[0]) >= {"loss", "levels", "lr", "time"} and train[0]["lr"] == 1e-4
    assert len(val) == 1 and {"object", "room"} <= set(val[0]) and 0 <= val[0]["object"]["under_1"] <= 1
    assert "validation at step 2: object: <1%" in res.output
    cfg = json.loads((out / "config.json").read_text())
    assert (cfg["width"], cfg["height"], cfg["max_steps"], cfg["stage"], cfg["scene_reuse"]) == (48, 32, 2, 1, 2)
    assert isinstance(load_model(out / "final.pt"), IBMVS)
    # resume with a larger step budget continues at step 2
    res = CliRunner().invoke(cli, ["train", "--stage", "1", "--out", str(out), "--resume", "--steps", "3",
                                   "--no-progress", "--val-scenes", "0"])
    assert res.exit_code == 0, res.output
    assert "step 3/3" in res.output
    steps = [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines() if '"train"' in x]
    assert steps == [1, 2, 3]


def test_cli_train_bad_option_is_one_line_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "ibmvs_cli", "train", "--stage", "1", "--out", str(tmp_path / "r"),
                           "--size", "50x32", "--device", "cpu"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: training config: width must be a positive multiple of 16, got 50"]


def test_cli_train_kind_weights(tmp_path):
    from ibmvs.data.datasets.synthetic_stream import SyntheticDataset
    from ibmvs_cli.main import cli

    out = tmp_path / "run"
    res = CliRunner().invoke(cli, ["train", "--stage", "1", "--out", str(out), "--steps", "1", "--size", "48x32",
                                   "--device", "cpu", "--val-scenes", "0", "--no-progress", "--features", "8,4,2",
                                   "--kinds", "object:1, room:3"])
    assert res.exit_code == 0, res.output
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["kinds"] == ["object", "room"] and cfg["kind_weights"] == [1.0, 3.0]
    # the stream draws the kinds in those shares (2000 scenes: the binomial sd of the share is 0.01)
    ds = SyntheticDataset(tuple(cfg["kinds"]), kind_weights=cfg["kind_weights"], width=48, height=32)
    rooms = sum(ds.scene(i)[0] == "room" for i in range(2000)) / 2000
    assert abs(rooms - 0.75) < 0.04
    proc = subprocess.run([sys.executable, "-m", "ibmvs_cli", "train", "--stage", "1", "--out", str(tmp_path / "r"),
                           "--kinds", "object,room:x", "--device", "cpu"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: --kinds: expected KIND or KIND:WEIGHT such as room:2, got 'room:x'"]
    assert not (tmp_path / "r").exists()  # nothing written for bad input
    for weights in ((1.0, math.inf), (1.0, math.nan), (1.0, -1.0), (0.0, 0.0)):  # refused before any scene is drawn
        with pytest.raises(InputError, match="kind_weights"):
            TrainConfig.for_stage(1, kind_weights=weights)


def test_cli_train_wnet_only_flag(tmp_path):
    from ibmvs_cli.main import cli

    out = tmp_path / "run"
    res = CliRunner().invoke(cli, ["train", "--stage", "3", "--wnet-only", "--out", str(out), "--steps", "1",
                                   "--size", "48x32", "--device", "cpu", "--val-scenes", "0", "--no-progress",
                                   "--features", "8,4,2", "--sources", "2", "--iterations", "2"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "config.json").read_text())["wnet_only"] is True
    res = CliRunner().invoke(cli, ["train", "--stage", "2", "--wnet-only", "--out", str(tmp_path / "r2"),
                                   "--device", "cpu", "--no-progress"])
    assert res.exit_code != 0 and "wnet_only" in res.output
