"""benchmarks/validate_weights.py's --sharpen experiment: what the update receives instead of B."""
from __future__ import annotations

import json
import math

import pytest
import torch

import ibmvs.ops
from ibmvs.ops import _torch_impl as ref
from tests.benchmark_script import load_benchmark


@pytest.fixture
def script(monkeypatch):
    monkeypatch.setattr(ibmvs.ops, "hypothesis_update", ibmvs.ops.hypothesis_update)  # restored afterwards
    return load_benchmark("validate_weights")


@pytest.mark.parametrize("k", [2.0, math.inf])
def test_sharpen_replaces_the_masks_of_the_update(script, k):
    g = torch.Generator().manual_seed(0)
    inv = 0.2 + torch.rand(1, 1, 6, 5, generator=g, dtype=torch.float64)
    masks = torch.rand(1, 3, 6, 5, generator=g, dtype=torch.float64)
    logits = torch.randn(1, 3, 6, 5, generator=g, dtype=torch.float64)
    step = torch.tensor([-0.1], dtype=torch.float64)
    script.sharpen_update_masks(k)
    h, _ = ibmvs.ops.hypothesis_update(inv, masks, logits, step, "wnet", backend="torch")
    # independent form: sigmoid(k logit b) = b^k / (b^k + (1 - b)^k); k = inf: the hard decision
    sharp = (masks > 0.5).double() if math.isinf(k) else masks**k / (masks**k + (1 - masks) ** k)
    expected, _ = ref.hypothesis_update(inv, sharp, logits, step, "wnet")
    torch.testing.assert_close(h, expected, rtol=1e-9, atol=1e-12)
    unsharpened, _ = ref.hypothesis_update(inv, masks, logits, step, "wnet")
    assert (h - unsharpened).abs().max() > 1e-3  # it did change something


def test_several_checkpoints_see_the_same_scenes(tmp_path):
    """Each checkpoint's line equals what a run with that checkpoint alone prints."""
    from click.testing import CliRunner

    from ibmvs.model import IBMVS, ModelConfig
    from ibmvs.model.checkpoint import DEFAULT_WEIGHTS, save_checkpoint

    script = load_benchmark("validate_weights")
    torch.manual_seed(0)
    other = tmp_path / "untrained.pt"
    save_checkpoint(other, IBMVS(ModelConfig()))
    args = ["--fusion", "wnet", "--size", "48x32", "--scenes", "1", "--first-seed", "7", "--trace"]
    alone = CliRunner().invoke(script.main, [str(other), *args])
    both = CliRunner().invoke(script.main, [str(DEFAULT_WEIGHTS), str(other), *args])
    assert alone.exit_code == 0 and both.exit_code == 0, (alone.output, both.output)
    lines = [json.loads(line) for line in both.output.splitlines()]
    assert [r["checkpoint"] for r in lines] == [str(DEFAULT_WEIGHTS), str(other)]
    assert lines[1] == json.loads(alone.output)
    assert lines[0]["object"] != lines[1]["object"]  # two networks, two results
    assert lines[1]["setting"].startswith("seeds 7-7 per kind") and "48x32" in lines[1]["setting"]


def test_seeds_outside_the_validation_range_are_refused():
    from click.testing import CliRunner

    r = CliRunner().invoke(load_benchmark("validate_weights").main, ["x.pt", "--first-seed", "990", "--scenes", "16"])
    assert r.exit_code == 2 and "validation seeds 0-999" in r.output


def test_coarse_start_schedules_each_print_a_line():
    """--coarse-start ';2:1': the 'none' line is the run without the option (but for its key), the 2:1 line
    differs; a schedule without a full-size iteration is refused."""
    from click.testing import CliRunner

    from ibmvs.model.checkpoint import DEFAULT_WEIGHTS

    script = load_benchmark("validate_weights")
    args = [str(DEFAULT_WEIGHTS), "--fusion", "wnet", "--size", "64x64", "--scenes", "1", "--first-seed", "7"]
    plain = CliRunner().invoke(script.main, args)
    both = CliRunner().invoke(script.main, [*args, "--coarse-start", ";2:1"])
    assert plain.exit_code == 0 and both.exit_code == 0, (plain.output, both.output)
    lines = [json.loads(line) for line in both.output.splitlines()]
    assert [r.pop("coarse_start") for r in lines] == ["none", "2:1"]
    assert lines[0] == json.loads(plain.output)
    assert lines[1]["room"]["under_1"] != lines[0]["room"]["under_1"]
    assert len(lines[0]["room"]["under_1_per_scene"]) == 1
    bad = CliRunner().invoke(script.main, [*args, "--coarse-start", "2:8"])
    assert bad.exit_code == 2 and "at least one of the 8 iterations" in bad.output


def test_fine_ends_run_with_each_schedule():
    """--coarse-start ';2:1' --fine-end 'none;2:2': four lines, in that order; those without a fine end are
    the lines without the option, the fine end changes the result; a fine end that leaves no full-size
    iteration is refused."""
    from click.testing import CliRunner

    from ibmvs.model.checkpoint import DEFAULT_WEIGHTS

    script = load_benchmark("validate_weights")
    args = [str(DEFAULT_WEIGHTS), "--fusion", "wnet", "--size", "64x64", "--scenes", "1", "--first-seed", "7"]
    coarse = CliRunner().invoke(script.main, [*args, "--coarse-start", ";2:1"])
    both = CliRunner().invoke(script.main, [*args, "--coarse-start", ";2:1", "--fine-end", "none;2:2"])
    assert coarse.exit_code == 0 and both.exit_code == 0, (coarse.output, both.output)
    lines = [json.loads(line) for line in both.output.splitlines()]
    assert [(r["coarse_start"], r.pop("fine_end")) for r in lines] == [("none", "none"), ("none", "2:2"),
                                                                       ("2:1", "none"), ("2:1", "2:2")]
    assert [lines[0], lines[2]] == [json.loads(line) for line in coarse.output.splitlines()]
    assert lines[1]["object"]["under_1"] != lines[0]["object"]["under_1"]
    bad = CliRunner().invoke(script.main, [*args, "--coarse-start", "2:2", "--fine-end", "2:6"])
    assert bad.exit_code == 2 and "--coarse-start and --fine-end must leave at least one of the 8" in bad.output
