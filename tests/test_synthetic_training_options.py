"""The synthetic-data training options (ours, not the paper's): --grain, --narrow and --finer each reach
the dataset, the config (a stream field a resume must not change; an old config loads with it off) and
a tiny CLI training run, and a bad value is refused."""
from __future__ import annotations

import json
import math

import pytest
import torch
from click.testing import CliRunner

from ibmvs.data.datasets.synthetic_stream import SyntheticDataset
from ibmvs.errors import InputError
from ibmvs.train.config import STREAM_FIELDS, TrainConfig
from tests.test_train import tiny_cli_training

# (CLI flag, TrainConfig field, SyntheticDataset keyword, a sample key it changes, scene kind)
OPTIONS = [("--grain", "synthetic_grain", "grain", "ref_image", "room"),
           ("--narrow", "synthetic_narrow", "narrow", "rel_t", "object"),
           ("--finer", "synthetic_finer", "finer", "ref_image", "room")]


@pytest.mark.parametrize("flag,field,kwarg,changed,kind", OPTIONS)
def test_dataset_and_config_carry_the_option(flag, field, kwarg, changed, kind):
    plain = SyntheticDataset((kind,), 1, 32, 32, seed=4)
    other = SyntheticDataset((kind,), 1, 32, 32, seed=4, **{kwarg: 1.0})
    assert torch.equal(plain[0]["ref_depth"], other[0]["ref_depth"])
    assert not torch.equal(plain[0][changed], other[0][changed])
    assert field in STREAM_FIELDS  # a resumed run must not change it
    cfg = TrainConfig.for_stage(3)
    assert cfg.stream_differences(TrainConfig.for_stage(3, **{field: 0.5})) == [field]
    for bad in (-0.1, 1.5):
        with pytest.raises(InputError, match=field):
            TrainConfig.for_stage(3, **{field: bad}).validate()
    d = cfg.to_dict()
    del d[field]  # a config saved before the field existed
    assert getattr(TrainConfig.from_dict(d), field) == 0.0


@pytest.mark.parametrize("flag,field,kwarg,changed,kind", OPTIONS)
def test_cli_train_with_the_option(tmp_path, flag, field, kwarg, changed, kind):
    from ibmvs_cli.main import cli

    out = tmp_path / "run"
    losses = tiny_cli_training(out, flag, "0.5", "--kinds", kind)
    assert json.loads((out / "config.json").read_text())[field] == 0.5
    assert len(losses) == 2 and all(math.isfinite(v) and v > 0 for v in losses)
    bad = CliRunner().invoke(cli, ["train", "--stage", "2", "--out", str(tmp_path / "r2"), flag, "2"])
    assert bad.exit_code == 2 and flag in bad.output
