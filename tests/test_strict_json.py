"""Strict JSON output (:mod:`ibmvs.io.strict_json`), read back by the standard library's parser."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ibmvs.io.strict_json import dumps, jsonable


def _reject_constants(name):
    raise ValueError(f"non-standard JSON constant {name}")


def test_non_finite_numbers_become_null_and_the_rest_survives():
    report = {"abs_rel": math.nan, "peak": math.inf, "under": {"1%": np.float32(0.25)}, 3: (1, np.int64(2)),
              "ok": [True, None, "x", -math.inf], "flag": np.bool_(True)}
    with pytest.raises(ValueError):
        json.dumps(report, allow_nan=False)  # what dumps must avoid
    text = dumps(report)
    back = json.loads(text, parse_constant=_reject_constants)  # NaN / Infinity in the text would raise here
    assert back == {"abs_rel": None, "peak": None, "under": {"1%": 0.25}, "3": [1, 2], "ok": [True, None, "x", None],
                    "flag": True}


def test_jsonable_leaves_finite_values_unchanged():
    obj = {"a": [0.1, 2, "s"], "b": {"c": 1e300}}
    assert jsonable(obj) == obj
    assert json.loads(dumps(obj, indent=1)) == obj
