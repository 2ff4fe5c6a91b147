"""Checkpoints: a versioned dict of the model config and state dict, loaded without pickled code."""
from __future__ import annotations

from pathlib import Path

import torch

from ibmvs.errors import InputError
from ibmvs.io.atomic import atomic_open
from ibmvs.model.config import ModelConfig
from ibmvs.model.network import IBMVS

FORMAT = "ibmvs-checkpoint"
VERSION = 1
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "ibmvs_default.pt"


def save_checkpoint(path, model: IBMVS, **extra) -> None:
    """Write ``{format, version, config, state_dict, **extra}`` atomically (:func:`write_checkpoint`).

    ``extra`` values must be plain data (numbers, strings, lists, dicts, tensors).
    """
    payload = {"format": FORMAT, "version": VERSION, "config": model.cfg.to_dict(),
               "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, **extra}
    write_checkpoint(path, payload)


def write_checkpoint(path, payload: dict) -> None:
    """Write a checkpoint dict atomically (:func:`ibmvs.io.atomic.atomic_open`): never half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as f:
        torch.save(payload, f)


def read_checkpoint(path) -> dict:
    """The checkpoint's dict, loaded with ``weights_only=True`` (no code execution)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupted files
        raise InputError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise InputError(f"{path}: not an ibmvs checkpoint")
    if payload.get("version", 0) > VERSION:
        raise InputError(f"{path}: checkpoint version {payload['version']} is newer than this ibmvs supports ({VERSION})")
    return payload


#: entries of a training checkpoint that an exported copy keeps (the optimiser state and the like are dropped)
EXPORT_KEYS = ("format", "version", "config", "state_dict", "step", "stage")


def half_precision_copy(path) -> dict:
    """The checkpoint at ``path`` for shipping or carrying: its :data:`EXPORT_KEYS`, the floating-point
    weights in float16 (other entries as they are), and ``source = str(path)``. Shipped weights are
    stored so, at half the size; :func:`load_model` casts them back to float32."""
    payload = read_checkpoint(path)
    out = {k: payload[k] for k in EXPORT_KEYS if k in payload}
    out["state_dict"] = {k: (v.half() if v.is_floating_point() else v) for k, v in payload["state_dict"].items()}
    out["source"] = str(path)
    return out


def average_checkpoints(paths, weights=None) -> dict:
    """Checkpoint whose floating-point weights are the element-wise (weighted) mean of those of ``paths``.

    Averaging the weights of one run's checkpoints a few hundred steps apart is a cheap guard
    against the step-to-step noise of a constant-lr run; a point on the line between weights and
    their fine-tuned continuation (``weights=(1 - a, a)``) is another. The checkpoints must share the
    network config and state-dict keys (one run, or runs from the same weights); non-float entries
    must be equal. ``weights``: one positive share per checkpoint, summing to 1 (default: equal).
    The mean is taken in float64 and stored in the first checkpoint's dtypes. Returns
    ``{format, version, config, state_dict, averaged_from}`` (and ``average_weights`` if given).
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise InputError("average_checkpoints: no checkpoints given")
    if weights is not None:
        weights = [float(w) for w in weights]
        if len(weights) != len(paths) or min(weights) <= 0 or abs(sum(weights) - 1) > 1e-9:
            raise InputError(f"average_checkpoints: need {len(paths)} positive weights summing to 1, got {weights}")
    # equal shares stay a plain sum divided by n, so earlier means (n = 3) are reproduced bit for bit
    shares, divisor = ([1.0] * len(paths), len(paths)) if weights is None else (weights, 1.0)
    first = read_checkpoint(paths[0])
    sums = {k: v.double() * shares[0] if v.is_floating_point() else v for k, v in first["state_dict"].items()}
    for share, path in zip(shares[1:], paths[1:]):
        other = read_checkpoint(path)
        if other["config"] != first["config"] or other["state_dict"].keys() != sums.keys():
            raise InputError(f"{path}: not the same network as {paths[0]} (config or weights differ in layout)")
        for k, v in other["state_dict"].items():
            if v.shape != sums[k].shape:
                raise InputError(f"{path}: {k} has shape {tuple(v.shape)}, {paths[0]} {tuple(sums[k].shape)}")
            if v.is_floating_point():
                sums[k] += v.double() * share
            elif not torch.equal(v, sums[k]):
                raise InputError(f"{path}: non-float entry {k} differs from {paths[0]}'s")
    state = {k: (v / divisor).to(first["state_dict"][k].dtype) if v.is_floating_point() else v for k, v in sums.items()}
    payload = {"format": FORMAT, "version": VERSION, "config": first["config"], "state_dict": state,
               "averaged_from": [str(p) for p in paths]}
    if weights is not None:
        payload["average_weights"] = weights
    return payload


def load_model(path=None, device="cpu") -> IBMVS:
    """The network of a checkpoint (the shipped default weights when ``path`` is None), in eval mode."""
    payload = read_checkpoint(DEFAULT_WEIGHTS if path is None else path)
    try:
        model = IBMVS(ModelConfig.from_dict(payload["config"]))
        model.load_state_dict(payload["state_dict"])
    except (ValueError, RuntimeError, KeyError) as exc:
        raise InputError(f"{path or DEFAULT_WEIGHTS}: checkpoint does not match the network ({str(exc).splitlines()[0][:160]})") from None
    return model.to(device).eval()
