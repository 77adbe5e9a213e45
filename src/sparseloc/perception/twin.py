"""The softmax twin of a trained network (the paper (§1)'s comparison): the same backbone, FPN and
detector, with the semantic head re-initialised and trained by cross-entropy on the same data
while everything else stays frozen. Only the head's output layer differs in kind (softmax logits
instead of ReLU evidence), so the two networks' probabilities and borders compare the
classification losses, not two trainings of different luck.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from ..errors import InputError
from .data import IGNORE_INDEX, BddPerceptionDataset, collate
from .model import EvidentialMultiTaskNet
from .checkpoint import atomic_save, config_to_dict, load_checkpoint_dict
from .config import config_from_dict


def _reset(module: torch.nn.Module) -> None:
    for m in module.modules():
        if m is not module and hasattr(m, "reset_parameters"):
            m.reset_parameters()


def train_softmax_twin(checkpoint: str | Path, data_dir: str | Path, out: str | Path, *,
                       iterations: int = 400, batch_size: int = 4, lr: float = 2e-3, seed: int = 0,
                       half: bool = True, progress: bool = True) -> dict[str, Any]:
    """Train the softmax twin of ``checkpoint`` on ``data_dir``'s train split; write it to ``out``.

    Args:
        checkpoint: an evidential checkpoint (``sparseloc train``).
        data_dir: BDD100K-layout folder (the one the checkpoint was trained on).
        out: checkpoint file to write (same format; its config has ``semantic.mode = softmax``).
        iterations: optimizer steps (AdamW, cosine decay). half: store the weights as float16.
    Returns: ``{"checkpoint", "iterations", "loss"}`` (mean cross-entropy of the last 50 steps).
    Raises:
        InputError: bad checkpoint or data folder; a checkpoint that is already a softmax one.
    """
    from tqdm import tqdm

    state = load_checkpoint_dict(checkpoint)
    cfg = config_from_dict(state["config"])
    if cfg.semantic.mode != "evidential":
        raise InputError(checkpoint, "is already a softmax network")
    twin_cfg = dataclasses.replace(cfg, semantic=dataclasses.replace(cfg.semantic, mode="softmax"))
    torch.manual_seed(seed)
    model = EvidentialMultiTaskNet(twin_cfg)
    model.load_state_dict({k: v.float() for k, v in state["model"].items()})
    _reset(model.semantic_head)
    for p in model.parameters():
        p.requires_grad_(False)
    head = model.semantic_head
    for p in head.parameters():
        p.requires_grad_(True)
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=1e-4)

    size = (cfg.input.height, cfg.input.width)
    data = BddPerceptionDataset(data_dir, "train", size, augment=True, seed=seed)
    if len(data) == 0:
        raise InputError(data_dir, "the train split has no usable images")
    gen = torch.Generator().manual_seed(seed)
    model.eval()          # frozen batch-norm statistics everywhere …
    head.train()          # … except in the head being trained
    losses: list[float] = []
    bar = tqdm(total=iterations, desc="softmax twin", unit="step", disable=not progress)
    step = 0
    while step < iterations:
        for images, targets in DataLoader(data, batch_size=batch_size, shuffle=True, generator=gen,
                                          collate_fn=collate):
            if step >= iterations:
                break
            with torch.no_grad():
                x = (images - model.mean) / model.std
                feats = list(model.backbone(x).values())
            logits = head(feats, model.image_size)
            target = torch.stack([t["drivable"] for t in targets]).long()
            loss = F.cross_entropy(logits, target, ignore_index=IGNORE_INDEX)
            for g in opt.param_groups:
                g["lr"] = lr * 0.5 * (1 + math.cos(math.pi * step / iterations))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            step += 1
            bar.update(1)
            bar.set_postfix(ce=f"{losses[-1]:.3f}")
    bar.close()
    sd = model.state_dict()
    if half:
        sd = {k: (v.half() if v.is_floating_point() else v) for k, v in sd.items()}
    twin_state = {**{k: v for k, v in state.items() if k not in ("optimizer",)},
                  "model": sd, "config": config_to_dict(twin_cfg),
                  "twin_of": str(Path(checkpoint).name), "twin_iterations": int(iterations)}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_save(twin_state, out)
    return {"checkpoint": out, "iterations": iterations, "loss": float(np.mean(losses[-50:]))}





__all__ = ["train_softmax_twin"]
