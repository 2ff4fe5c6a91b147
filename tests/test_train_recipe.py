"""The default-weights recipe: stages chained through final.pt, resumable across calls."""
from __future__ import annotations

import json

import pytest
import torch

from ibmvs.model import load_model
from ibmvs.model.checkpoint import read_checkpoint
from ibmvs.train.loop import Trainer
from ibmvs.train.recipe import DEFAULT_RECIPE, RecipeStage, run_recipe

TINY = dict(model={"features": [8, 4, 2], "fpn_base_channels": 4}, width=32, height=32, iterations=2,
            val_scenes=1, val_iterations=3, log_every=1, checkpoint_every=1)
RECIPE = (RecipeStage(1, dict(max_steps=2, seed=1)), RecipeStage(2, dict(max_steps=2, seed=2)),
          RecipeStage(3, dict(max_steps=1, seed=3, num_sources=2)))


pytestmark = pytest.mark.usefixtures("torch_ops")


def test_default_recipe_is_valid():
    stages = [rs.config() for rs in DEFAULT_RECIPE]
    assert [c.stage for c in stages] == [1, 2, 3]
    assert [c.num_sources for c in stages] == [1, 1, 4] and all(c.iterations == 8 for c in stages)
    assert len({c.seed for c in stages}) == 3  # each stage trains on other scenes
    assert all(c.data == "synthetic" and set(c.kinds) == {"object", "room"} for c in stages)


def test_recipe_continues_an_interrupted_stage_and_chains_the_stages(tmp_path):
    out = tmp_path / "recipe"
    logs = []
    assert run_recipe(out, 0.01, "cpu", RECIPE, logs.append, **TINY) == {"status": "paused", "stage": 1, "step": 0}
    # an interrupted first call: stage 1 stopped after one step
    cfg1 = RECIPE[0].config(device="cpu", **TINY)
    Trainer(cfg1, out / "stage1", progress=False, log=logs.append).run(stop_at=1)
    assert read_checkpoint(out / "stage1" / "last.pt")["step"] == 1
    result = run_recipe(out, 10.0, "cpu", RECIPE, logs.append, **TINY)
    assert result == {"status": "done", "stage": 3, "step": 1}
    assert any("resuming stage 1" in m and "step 1" in m for m in logs)
    # stage 2 started from stage 1's weights, stage 3 from stage 2's
    s1 = read_checkpoint(out / "stage1" / "final.pt")
    cfg2 = json.loads((out / "stage2" / "config.json").read_text())
    cfg3 = json.loads((out / "stage3" / "config.json").read_text())
    assert cfg2["init"] == str(out / "stage1" / "final.pt") and cfg3["init"] == str(out / "stage2" / "final.pt")
    assert s1["step"] == 2
    final = load_model(out / "final.pt")
    s3 = read_checkpoint(out / "stage3" / "final.pt")
    for k, v in final.state_dict().items():
        assert torch.equal(v, s3["state_dict"][k])
    record = json.loads((out / "training.json").read_text())
    assert [s["stage"] for s in record["stages"]] == [1, 2, 3]
    assert [s["steps"] for s in record["stages"]] == [2, 2, 1]
    assert [s["seed"] for s in record["stages"]] == [1, 2, 3]
    assert all(0.0 <= s["validation"]["object"]["under_5"] <= 1.0 for s in record["stages"])
    assert record["device"] == "cpu"
    # a finished recipe stays finished
    assert run_recipe(out, 1.0, "cpu", RECIPE, logs.append, **TINY)["status"] == "done"
