"""The ``"seen"`` loss pixels (TrainConfig.loss_pixels): each source's masks are trained only where
that source sees the GT point. Checked against a float64 hand computation, against the ``"valid"``
loss on a GT with the hidden pixels removed, and on real synthetic scenes with occlusions."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from ibmvs import ops
from ibmvs.data.datasets.synthetic_stream import SyntheticDataset, synthetic_sample
from ibmvs.data.synthetic import sample_training_batch
from ibmvs.errors import InputError
from ibmvs.geometry import source_visibility
from ibmvs.train.config import TrainConfig
from ibmvs.train.losses import ground_truth_pyramid, mask_pyramid, masked_bce, multilevel_loss
from ibmvs.train.stages import STAGE_LOSSES, pick_sources, seen_pixels
from tests.test_train import FakeNet, batch_of, tiny_cli_training, tiny_model

pytestmark = pytest.mark.usefixtures("torch_ops")

#: A room scene at the size of FakeNet (32x32) whose one source sees part of the reference only.
ROOM_SEED, SIZE = 3, 32


def _room_batch(num_src: int, dtype=torch.float32) -> dict:
    s = synthetic_sample("room", ROOM_SEED, num_src, SIZE, SIZE, src_depths=True)
    return {k: v.to(dtype) for k, v in batch_of(s).items()}


def _seen(batch) -> torch.Tensor:
    return source_visibility(*(batch[k] for k in ("ref_depth", "src_depths", "ref_K", "src_K", "rel_R", "rel_t")))


def test_the_room_scene_has_hidden_and_seen_pixels():
    batch = _room_batch(4)
    seen, valid = _seen(batch), batch["ref_depth"] > 0
    share = seen.sum((0, 2, 3)).double() / valid.sum()
    assert ((share > 0.05) & (share < 0.95)).all(), share  # every source sees some of the valid pixels, not all


def test_masked_bce_with_one_validity_per_mask_equals_float64_hand_computation():
    g = torch.Generator().manual_seed(0)
    B, S, h, w = 2, 3, 4, 5
    masks = torch.rand(B, S, h, w, generator=g, dtype=torch.float64)
    target = (torch.rand(B, 1, h, w, generator=g) > 0.5).double()
    valid = torch.rand(B, S, h, w, generator=g) > 0.4
    valid[1, 2] = False  # a mask without any valid pixel adds 0
    got = masked_bce(masks, target, valid)
    for b in range(B):
        expected = 0.0
        for s in range(S):
            terms = [-(target[b, 0, i, j] * math.log(masks[b, s, i, j]) + (1 - target[b, 0, i, j]) * math.log(1 - masks[b, s, i, j]))
                     for i in range(h) for j in range(w) if valid[b, s, i, j]]
            expected += sum(terms) / len(terms) if terms else 0.0
        np.testing.assert_allclose(got[b].item(), float(expected), rtol=1e-12)
    # one validity for all masks is the same as that validity repeated per mask
    torch.testing.assert_close(masked_bce(masks, target, valid[:, :1]), masked_bce(masks, target, valid[:, :1].expand(B, S, h, w)))
    with pytest.raises(ValueError, match="valid"):
        masked_bce(masks, target, valid[:, :2])


def test_mask_pyramid_follows_the_gt_validity_rule():
    g = torch.Generator().manual_seed(1)
    depth = 1.0 + torch.rand(2, 16, 24, generator=g, dtype=torch.float64)
    depth[torch.rand(2, 16, 24, generator=g) < 0.1] = 0.0
    gt = ground_truth_pyramid(depth)
    for a, b in zip(mask_pyramid((depth > 0)[:, None]), gt.valid):
        assert torch.equal(a, b)


def test_stage2_seen_loss_is_the_loss_on_the_gt_without_the_hidden_pixels():
    """One source: training on its seen pixels is training on a GT depth that is invalid elsewhere."""
    batch = _room_batch(1)
    seen = _seen(batch)[:, 0]
    torch.manual_seed(0)
    model = tiny_model()
    cfg_seen = TrainConfig.for_stage(2, iterations=3, loss_pixels="seen")
    cfg_valid = TrainConfig.for_stage(2, iterations=3)
    hidden_removed = dict(batch, ref_depth=batch["ref_depth"] * seen)
    with torch.no_grad():
        got = STAGE_LOSSES[2](model, batch, cfg_seen, torch.Generator().manual_seed(1))
        expected = STAGE_LOSSES[2](model, hidden_removed, cfg_valid, torch.Generator().manual_seed(1))
        everything = STAGE_LOSSES[2](model, batch, cfg_valid, torch.Generator().manual_seed(1))
    torch.testing.assert_close(got.loss, expected.loss, rtol=1e-6, atol=0)
    torch.testing.assert_close(torch.stack(got.info["per_iteration"]), torch.stack(expected.info["per_iteration"]), rtol=1e-6, atol=0)
    assert abs(got.loss.item() - everything.loss.item()) > 1e-4 * everything.loss.item()  # the hidden pixels did count before


def test_stage3_seen_loss_trains_each_mask_on_its_sources_pixels_and_the_fused_one_on_all():
    batch = _room_batch(4, torch.float64)
    seen = _seen(batch)  # [1, 4, H, W]
    net = FakeNet(4)
    cfg = TrainConfig.for_stage(3, iterations=8, loss_pixels="seen")
    out = STAGE_LOSSES[3](net, batch, cfg, torch.Generator().manual_seed(11))
    H_t = net.calls[-1][0]
    expected = sum(multilevel_loss([m[:, s:s + 1] for m in net.masks], H_t,
                                   ground_truth_pyramid(batch["ref_depth"] * seen[:, s])).total for s in range(4))
    fused = [ops.fuse_masks(m, w) for m, w in zip(net.masks, net.w)]
    expected = expected + multilevel_loss(fused, H_t, ground_truth_pyramid(batch["ref_depth"])).total
    torch.testing.assert_close(out.loss, expected)


def test_stage1_seen_loss_per_source():
    batch = _room_batch(2)
    torch.manual_seed(0)
    model = tiny_model()
    cfg = TrainConfig.for_stage(1, num_sources=2, loss_pixels="seen")
    with torch.no_grad():
        got = STAGE_LOSSES[1](model, batch, cfg, torch.Generator().manual_seed(3)).loss
        # each source alone (the hypothesis draw does not depend on the sources), on its own seen GT
        seen = _seen(batch)
        parts = []
        for s in range(2):
            one = {k: (v[:, s:s + 1] if k in ("src_images", "src_K", "rel_R", "rel_t", "src_depths") else v) for k, v in batch.items()}
            one["ref_depth"] = batch["ref_depth"] * seen[:, s]
            parts.append(STAGE_LOSSES[1](model, one, TrainConfig.for_stage(1), torch.Generator().manual_seed(3)).loss)
    torch.testing.assert_close(got, sum(parts), rtol=1e-5, atol=0)


def test_pick_sources_keeps_the_depths_with_their_sources():
    batch = _room_batch(4)
    picked = pick_sources(batch, 2, torch.Generator().manual_seed(0))
    for s in range(2):
        k = [i for i in range(4) if torch.equal(batch["rel_t"][0, i], picked["rel_t"][0, s])]
        assert len(k) == 1 and torch.equal(batch["src_depths"][0, k[0]], picked["src_depths"][0, s])


def test_synthetic_stream_returns_the_source_depths_only_when_asked():
    plain = SyntheticDataset(("room",), num_src=2, width=SIZE, height=SIZE)[0]
    ds = SyntheticDataset(("room",), num_src=2, width=SIZE, height=SIZE, src_depths=True)
    with_depths = ds[0]
    assert "src_depths" not in plain and with_depths["src_depths"].shape == (2, SIZE, SIZE)
    _, scene_seed = ds.scene(0)
    direct = sample_training_batch("room", 2, SIZE, SIZE, torch.Generator().manual_seed(scene_seed))
    torch.testing.assert_close(with_depths["src_depths"], direct["src_depths"].float())
    assert torch.equal(with_depths["ref_image"], plain["ref_image"])  # the same scene


def test_seen_needs_synthetic_data_and_the_depths(tmp_path):
    with pytest.raises(InputError, match="loss_pixels"):
        TrainConfig.for_stage(2, loss_pixels="seen", data=str(tmp_path))
    with pytest.raises(InputError, match="loss_pixels"):
        TrainConfig.for_stage(2, loss_pixels="visible")
    batch = _room_batch(1)
    del batch["src_depths"]
    with pytest.raises(InputError, match="src_depths"):
        seen_pixels(batch, TrainConfig.for_stage(2, loss_pixels="seen"))
    assert seen_pixels(batch, TrainConfig.for_stage(2)) is None


def test_cli_train_with_seen_loss_pixels(tmp_path):
    out = tmp_path / "run"
    losses = tiny_cli_training(out, "--loss-pixels", "seen", "--kinds", "room")
    assert json.loads((out / "config.json").read_text())["loss_pixels"] == "seen"
    assert len(losses) == 2 and all(math.isfinite(v) and v > 0 for v in losses)
