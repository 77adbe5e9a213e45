"""The softmax twin and the shipped-checkpoint export."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sparseloc.errors import InputError
from sparseloc.perception.inference import Perception
from sparseloc.perception.checkpoint import export_checkpoint
from sparseloc.perception.twin import train_softmax_twin

from test_perception_train import train_tiny


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    base = tmp_path_factory.mktemp("twin")
    return (*train_tiny(base, seed=1), base)


def test_twin_shares_everything_but_the_semantic_head(trained):
    data, ckpt, base = trained
    res = train_softmax_twin(ckpt, data, base / "twin.pt", iterations=6, batch_size=2, progress=False, half=False)
    assert np.isfinite(res["loss"])
    ev = torch.load(ckpt, weights_only=True)["model"]
    tw = torch.load(res["checkpoint"], weights_only=True)
    assert tw["config"]["semantic"]["mode"] == "softmax"
    changed = [k for k in ev if not torch.equal(ev[k], tw["model"][k])]
    assert changed and all(k.startswith("semantic_head.") for k in changed)
    head = [k for k in ev if k.startswith("semantic_head.") and ev[k].is_floating_point()]
    assert set(head) & set(changed)
    out = Perception.from_checkpoint(res["checkpoint"]).predict([np.full((72, 128, 3), 90, np.uint8)])[0]
    assert np.allclose(out.probs.sum(axis=0), 1.0, atol=1e-5)


def test_twin_of_a_softmax_network_is_refused(trained):
    data, ckpt, base = trained
    twin = train_softmax_twin(ckpt, data, base / "t2.pt", iterations=1, batch_size=2, progress=False)["checkpoint"]
    with pytest.raises(InputError, match="already a softmax"):
        train_softmax_twin(twin, data, base / "t3.pt", iterations=1, progress=False)


def test_export_is_half_size_and_predicts_the_same(trained):
    data, ckpt, base = trained
    res = export_checkpoint(ckpt, base / "ship.pt")
    state = torch.load(res["checkpoint"], weights_only=True)
    assert "optimizer" not in state
    assert all(v.dtype != torch.float32 for v in state["model"].values())
    img = np.random.default_rng(0).integers(0, 255, (72, 128, 3), dtype=np.uint8)
    a = Perception.from_checkpoint(ckpt).predict([img])[0]
    b = Perception.from_checkpoint(res["checkpoint"]).predict([img])[0]
    assert np.abs(a.probs - b.probs).max() < 2e-2
    assert res["bytes"] < 0.6 * ckpt.stat().st_size


def test_export_ships_under_the_given_preset_name(trained):
    data, ckpt, base = trained
    before = Perception.from_checkpoint(ckpt).cfg.name
    shipped = export_checkpoint(ckpt, base / "named.pt", name="shipped")["checkpoint"]
    assert before != "shipped" and Perception.from_checkpoint(shipped).cfg.name == "shipped"
