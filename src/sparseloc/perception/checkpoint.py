"""Perception checkpoints: their names and format, the config as stored, atomic writes,
loading with checks, and the slim export that ships."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import torch

from ..errors import InputError
from .config import PerceptionConfig

CHECKPOINT_FORMAT = "sparseloc.perception/1"
CHECKPOINT_NAME = "checkpoint.pt"


def config_to_dict(cfg: PerceptionConfig) -> dict:
    """The config as a checkpoint stores it (``config.config_from_dict`` is the inverse)."""
    return dataclasses.asdict(cfg)


def atomic_save(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary name beside ``path``, then rename: never a half file."""
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_checkpoint_dict(path: str | Path, map_location: Any = "cpu") -> dict:
    """Read and check a sparseloc checkpoint; InputError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # unpickling / zip / OS errors
        raise InputError(path, f"not a readable torch checkpoint ({type(e).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, "not a sparseloc perception checkpoint")
    for key in ("model", "config", "epoch", "iteration"):
        if key not in state:
            raise InputError(path, f"sparseloc checkpoint without {key!r}")
    return state


def export_checkpoint(src: str | Path, dst: str | Path, half: bool = True,
                      name: str | None = None) -> dict[str, Any]:
    """A checkpoint to ship: weights only (no optimizer state), float16 when ``half``; ``name``
    replaces the preset name in its config (the name it ships under).

    Loading casts the weights back to float32, so predictions differ from the source's only by
    float16 rounding of the weights. Returns ``{"checkpoint", "bytes"}``.
    """
    state = load_checkpoint_dict(src)
    if name:
        state["config"] = {**state["config"], "name": str(name)}
    sd = state["model"]
    if half:
        sd = {k: (v.half() if v.is_floating_point() else v) for k, v in sd.items()}
    slim = {k: v for k, v in state.items() if k != "optimizer"}
    slim["model"] = sd
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    atomic_save(slim, dst)
    return {"checkpoint": dst, "bytes": dst.stat().st_size}
