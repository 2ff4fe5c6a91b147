"""half_precision_copy and benchmarks/export_weights.py: a training checkpoint exported in float16 keeps
its config, step and stage, drops the rest, rounds every float weight to float16 exactly once, and loads
back into the same network."""
from __future__ import annotations

import torch
from click.testing import CliRunner

from ibmvs.model import half_precision_copy, load_model, read_checkpoint, save_checkpoint
from tests.benchmark_script import load_benchmark
from tests.test_train import tiny_model

export = load_benchmark("export_weights")


def _run(tmp_path, names=("last.pt",)):
    torch.manual_seed(0)
    model = tiny_model()
    for n in names:
        save_checkpoint(tmp_path / n, model, step=7 if n == "final.pt" else 5, stage=2,
                        optimizer={"lr": torch.tensor(1e-4)})
    return model


def test_half_precision_copy_keeps_what_ships(tmp_path):
    model = _run(tmp_path)
    out = half_precision_copy(tmp_path / "last.pt")
    assert set(out) == {"format", "version", "config", "state_dict", "step", "stage", "source"}
    assert out["step"] == 5 and out["source"] == str(tmp_path / "last.pt")
    for k, v in model.state_dict().items():
        if v.is_floating_point():
            assert out["state_dict"][k].dtype == torch.float16
            assert torch.equal(out["state_dict"][k], v.half()), k
        else:
            assert torch.equal(out["state_dict"][k], v), k


def test_cli_prefers_final_and_the_export_loads(tmp_path):
    model = _run(tmp_path, ("last.pt", "final.pt"))
    res = CliRunner().invoke(export.main, [str(tmp_path), str(tmp_path / "w.pt")])
    assert res.exit_code == 0, res.output
    assert read_checkpoint(tmp_path / "w.pt")["step"] == 7  # final.pt, not last.pt
    loaded = load_model(tmp_path / "w.pt")
    for k, v in model.state_dict().items():
        got = loaded.state_dict()[k]
        assert got.dtype == v.dtype
        assert torch.equal(got, v.half().to(v.dtype)) if v.is_floating_point() else torch.equal(got, v)
    missing = CliRunner().invoke(export.main, [str(tmp_path), str(tmp_path / "x.pt"), "--files", "best.pt"])
    assert missing.exit_code == 2 and "none of best.pt" in missing.output
