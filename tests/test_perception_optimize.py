"""The inference copy of the network (BatchNorm folded, channels-last) computes what the network does."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

from sparseloc.perception.config import load_config, override
from sparseloc.perception.inference import Perception
from sparseloc.perception.model import EvidentialMultiTaskNet
from sparseloc.perception.optimize import fold_batchnorm, for_inference

from conftest import tiny_network

H, W = 96, 128


def network(preset: str, seed: int) -> EvidentialMultiTaskNet:
    """A tiny network whose BatchNorms hold random statistics and affine parameters (the identity
    statistics of a fresh network would make folding trivially right)."""
    cfg = override(load_config(preset), {**tiny_network(H, W), "fpn.norm": "batch"})
    torch.manual_seed(seed)
    net = EvidentialMultiTaskNet(dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, weights=None)))
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            c = m.num_features
            m.running_mean.copy_(torch.randn(c, generator=g) * 0.5)
            m.running_var.copy_(torch.rand(c, generator=g) * 2 + 0.2)
            m.weight.data.copy_(torch.randn(c, generator=g))
            m.bias.data.copy_(torch.randn(c, generator=g) * 0.3)
    return net.eval()


@pytest.mark.parametrize("preset", ["cpu", "cpu_b0"])
def test_folded_channels_last_network_computes_the_same(preset):
    net = network(preset, seed=3)
    n_bn = sum(isinstance(m, nn.BatchNorm2d) for m in net.modules())
    fast = for_inference(net, torch.device("cpu"))
    assert sum(isinstance(m, nn.BatchNorm2d) for m in net.modules()) == n_bn > 10   # the argument is untouched
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.modules())            # every one folded
    x = torch.rand(2, 3, H, W, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = net.backbone((x - net.mean) / net.std)
        got = fast.backbone(((x - net.mean) / net.std).contiguous(memory_format=torch.channels_last))
        for k in ref:
            scale = ref[k].abs().max()
            assert scale > 0.1
            assert torch.allclose(got[k], ref[k], atol=2e-5 * float(scale), rtol=0), k
        a, b = net(x), fast(x.contiguous(memory_format=torch.channels_last))
    for ra, rb in zip(a, b):
        assert torch.allclose(ra["evidence"], rb["evidence"], rtol=1e-4, atol=1e-5)


def test_perception_predict_is_the_same_with_and_without_optimize():
    net = network("cpu", seed=5)
    images = [torch.randint(0, 256, (H, W, 3), generator=torch.Generator().manual_seed(i), dtype=torch.uint8).numpy()
              for i in range(3)]
    slow = Perception(net, optimize=False).predict(images)
    fast = Perception(net).predict(images)
    for s, f in zip(slow, fast):
        assert abs(s.probs - f.probs).max() < 1e-5
        assert abs(s.uncertainty - f.uncertainty).max() < 1e-5


def test_fold_refuses_a_training_module():
    net = network("cpu_b0", seed=0).train()
    with pytest.raises(ValueError, match="training mode"):
        fold_batchnorm(net)
