"""Strict JSON output: NaN and infinity become ``null``, so that every reader accepts the file.

``json.dumps`` writes ``NaN`` / ``Infinity`` by default, which is not JSON (``jq``, JavaScript and
most other readers reject it). Reports and metrics of this package go through :func:`dumps`.
"""
from __future__ import annotations

import json
import math

import numpy as np


def jsonable(obj):
    """A copy of ``obj`` that ``json.dumps(..., allow_nan=False)`` accepts: non-finite floats ->
    ``None``, tuples -> lists, numpy scalars -> Python numbers, dict keys -> ``str``."""
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj


def dumps(obj, **kwargs) -> str:
    """``json.dumps`` of :func:`jsonable` ``(obj)``, refusing anything that would not be strict JSON."""
    return json.dumps(jsonable(obj), allow_nan=False, **kwargs)
