"""Checkpoints: a versioned dict of the model config and state dict, loaded without pickled code."""
from __future__ import annotations

import os
from pathlib import Path

import torch

from ibmvs.errors import InputError
from ibmvs.model.config import ModelConfig
from ibmvs.model.network import IBMVS

FORMAT = "ibmvs-checkpoint"
VERSION = 1
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "ibmvs_default.pt"


def save_checkpoint(path, model: IBMVS, **extra) -> None:
    """Write ``{format, version, config, state_dict, **extra}`` atomically (temp file + rename).

    ``extra`` values must be plain data (numbers, strings, lists, dicts, tensors).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "version": VERSION, "config": model.cfg.to_dict(),
               "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, **extra}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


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


def load_model(path=None, device="cpu") -> IBMVS:
    """The network of a checkpoint (the shipped default weights when ``path`` is None), in eval mode."""
    payload = read_checkpoint(DEFAULT_WEIGHTS if path is None else path)
    try:
        model = IBMVS(ModelConfig.from_dict(payload["config"]))
        model.load_state_dict(payload["state_dict"])
    except (ValueError, RuntimeError, KeyError) as exc:
        raise InputError(f"{path or DEFAULT_WEIGHTS}: checkpoint does not match the network ({str(exc).splitlines()[0][:160]})") from None
    return model.to(device).eval()
