"""Evidential losses checked against independent numpy/scipy computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import special, stats

from sparseloc.perception.losses import (
    dirichlet_kl_uniform,
    evidential_classification_loss,
    evidential_regression_loss,
    kl_annealing,
    nig_moments,
    nig_nll,
    nig_parameters,
    nig_regularizer,
)


def _reference_pixel_loss(e: np.ndarray, label: int, lam: float) -> tuple[float, float]:
    """Slow per-pixel reference (Sensoy et al. 2018), written independently with scipy."""
    k = len(e)
    alpha = e + 1.0
    s = alpha.sum()
    risk = 0.0
    for j in range(k):
        yj = 1.0 if j == label else 0.0
        pj = alpha[j] / s
        risk += (yj - pj) ** 2 + pj * (1 - pj) / (s + 1)
    at = np.array([1.0 if j == label else alpha[j] for j in range(k)])
    st = at.sum()
    kl = special.gammaln(st) - special.gammaln(k) - sum(special.gammaln(a) for a in at)
    kl += sum((a - 1) * (special.digamma(a) - special.digamma(st)) for a in at)
    return risk + lam * kl, kl


def test_classification_loss_matches_reference_loop():
    rng = np.random.default_rng(0)
    b, k, h, w = 2, 3, 3, 4
    ev = rng.gamma(1.5, 2.0, size=(b, k, h, w))
    tg = rng.integers(0, k, size=(b, h, w))
    tg[0, 0, 0] = 255
    tg[1, 2, 3] = 255
    lam = 0.37
    loss, parts = evidential_classification_loss(
        torch.tensor(ev), torch.tensor(tg), lam, ignore_index=255
    )
    vals, kls = [], []
    for bi in range(b):
        for i in range(h):
            for j in range(w):
                if tg[bi, i, j] == 255:
                    continue
                v, kl = _reference_pixel_loss(ev[bi, :, i, j], int(tg[bi, i, j]), lam)
                vals.append(v)
                kls.append(kl)
    assert loss.item() == pytest.approx(np.mean(vals), rel=1e-10)
    assert parts["kl"].item() == pytest.approx(np.mean(kls), rel=1e-10)
    assert int(parts["n_valid"]) == len(vals)
    s, _ = evidential_classification_loss(torch.tensor(ev), torch.tensor(tg), lam, reduction="sum")
    assert s.item() == pytest.approx(np.sum(vals), rel=1e-10)
    per, _ = evidential_classification_loss(torch.tensor(ev), torch.tensor(tg), lam, reduction="none")
    assert per.shape == (b, h, w)
    assert per[0, 0, 0].item() == 0.0 and per[1, 2, 3].item() == 0.0


def test_kl_zero_when_alpha_tilde_is_one():
    # α̃ = 1 everywhere: either no evidence at all, or evidence only on the true class.
    a = torch.ones(2, 3, 4, 5, dtype=torch.float64)
    assert torch.allclose(dirichlet_kl_uniform(a, dim=1), torch.zeros(2, 4, 5, dtype=torch.float64), atol=1e-12)
    ev = torch.zeros(1, 3, 2, 2, dtype=torch.float64)
    tg = torch.tensor([[[0, 1], [2, 0]]])
    for i in range(2):
        for j in range(2):
            ev[0, tg[0, i, j], i, j] = 7.0
    _, parts = evidential_classification_loss(ev, tg, 1.0)
    assert parts["kl"].item() == pytest.approx(0.0, abs=1e-12)
    # Wrong-class evidence gives a positive KL.
    _, parts = evidential_classification_loss(ev, (tg + 1) % 3, 1.0)
    assert parts["kl"].item() > 0.1


def test_ignored_pixels_do_not_contribute():
    rng = np.random.default_rng(1)
    ev = torch.tensor(rng.gamma(1.0, 3.0, size=(1, 3, 4, 4)), requires_grad=True)
    tg = torch.tensor(rng.integers(0, 3, size=(1, 4, 4)))
    tg[0, :2] = 255
    loss, _ = evidential_classification_loss(ev, tg, 0.5)
    loss.backward()
    assert torch.all(ev.grad[0, :, :2] == 0)
    # Changing the evidence at ignored pixels changes nothing; the loss equals the loss on the
    # valid crop alone.
    ev2 = ev.detach().clone()
    ev2[0, :, :2] = 1e3
    loss2, _ = evidential_classification_loss(ev2, tg, 0.5)
    crop, _ = evidential_classification_loss(ev.detach()[:, :, 2:], tg[:, 2:], 0.5)
    assert loss2.item() == pytest.approx(loss.item(), rel=1e-12)
    assert crop.item() == pytest.approx(loss.item(), rel=1e-12)
    # All ignored: mean loss is 0, not NaN.
    z, parts = evidential_classification_loss(ev.detach(), torch.full_like(tg, 255), 0.5)
    assert z.item() == 0.0 and int(parts["n_valid"]) == 0


def test_classification_loss_rejects_bad_input():
    ev = torch.ones(1, 3, 2, 2)
    with pytest.raises(ValueError):
        evidential_classification_loss(ev, torch.full((1, 2, 2), 3), 1.0)
    with pytest.raises(ValueError):
        evidential_classification_loss(ev, torch.zeros(1, 3, 3, dtype=torch.long), 1.0)
    with pytest.raises(ValueError):
        evidential_classification_loss(ev, torch.zeros(1, 2, 2, dtype=torch.long), 1.0, reduction="x")


def test_classification_loss_gradcheck():
    rng = np.random.default_rng(2)
    ev = torch.tensor(rng.gamma(2.0, 1.0, size=(1, 3, 2, 3)) + 0.1, requires_grad=True)
    tg = torch.tensor([[[0, 1, 255], [2, 0, 1]]])
    assert torch.autograd.gradcheck(
        lambda e: evidential_classification_loss(e, tg, 0.7)[0], (ev,), eps=1e-6, atol=1e-6
    )


def test_kl_annealing_schedule():
    assert kl_annealing(0, 100) == 0.0
    assert kl_annealing(100, 100) == pytest.approx(0.25)
    assert kl_annealing(250, 100) == pytest.approx(0.625)
    assert kl_annealing(400, 100) == 1.0
    assert kl_annealing(10_000, 100) == 1.0
    with pytest.raises(ValueError):
        kl_annealing(1, 0)
    assert kl_annealing(50, 100, epochs=0.5) == 1.0 and kl_annealing(25, 100, epochs=0.5) == pytest.approx(0.5)
    assert kl_annealing(0, 100, epochs=0) == 1.0
    with pytest.raises(ValueError):
        kl_annealing(1, 100, epochs=-1)


def _nig_sample(n: int, seed: int):
    rng = np.random.default_rng(seed)
    y = rng.normal(0, 3, n)
    gamma = rng.normal(0, 2, n)
    nu = rng.uniform(0.1, 5, n)
    alpha = rng.uniform(1.05, 6, n)
    beta = rng.uniform(0.1, 4, n)
    return y, gamma, nu, alpha, beta


def test_nig_nll_matches_student_t():
    y, gamma, nu, alpha, beta = _nig_sample(200, 3)
    got = nig_nll(*(torch.tensor(v) for v in (y, gamma, nu, alpha, beta))).numpy()
    scale = np.sqrt(beta * (1 + nu) / (nu * alpha))
    ref = -stats.t.logpdf(y, df=2 * alpha, loc=gamma, scale=scale)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10)


def test_regression_loss_and_regularizer():
    y, gamma, nu, alpha, beta = (torch.tensor(v) for v in _nig_sample(50, 4))
    reg = nig_regularizer(y, gamma, nu, alpha)
    np.testing.assert_allclose(
        reg.numpy(), np.abs((y - gamma).numpy()) * (2 * nu + alpha).numpy(), rtol=1e-12
    )
    loss = evidential_regression_loss(y, gamma, nu, alpha, beta)
    ref = (nig_nll(y, gamma, nu, alpha, beta) + 0.04 * reg).mean()
    assert loss.item() == pytest.approx(ref.item(), rel=1e-12)
    loss2 = evidential_regression_loss(y, gamma, nu, alpha, beta, lambda_det=0.5, reduction="sum")
    assert loss2.item() == pytest.approx((nig_nll(y, gamma, nu, alpha, beta) + 0.5 * reg).sum().item())


def test_regression_gradcheck():
    y, gamma, nu, alpha, beta = (torch.tensor(v) for v in _nig_sample(6, 5))
    params = tuple(v.clone().requires_grad_(True) for v in (gamma, nu, alpha, beta))
    assert torch.autograd.gradcheck(
        lambda g, n, a, b: evidential_regression_loss(y, g, n, a, b), params, eps=1e-6, atol=1e-6
    )
    assert torch.autograd.gradcheck(lambda g, n, a, b: nig_nll(y, g, n, a, b).sum(), params)
    raw = torch.randn(5, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda r: evidential_regression_loss(y[:5], *nig_parameters(r)), (raw,)
    )


def test_nig_parameters_constraints_and_moments():
    raw = torch.tensor([[0.3, -50.0, -50.0, -50.0], [-2.0, 0.0, 3.0, 40.0]], dtype=torch.float64)
    gamma, nu, alpha, beta = nig_parameters(raw)
    assert gamma.shape == (2,)
    assert torch.equal(gamma, raw[:, 0])
    assert torch.all(nu > 0) and torch.all(alpha > 1) and torch.all(beta > 0)
    raw32 = torch.full((3, 4), -200.0)  # softplus underflows to 0 in float32
    _, nu, alpha, beta = nig_parameters(raw32)
    assert torch.all(nu > 0) and torch.all(alpha > 1) and torch.all(beta > 0)
    with pytest.raises(ValueError):
        nig_parameters(torch.zeros(2, 3))
    g = torch.tensor([1.0, 2.0])
    n = torch.tensor([0.5, 2.0])
    a = torch.tensor([2.0, 3.0])
    b = torch.tensor([1.0, 4.0])
    mean, alea, epi = nig_moments(g, n, a, b)
    assert torch.equal(mean, g)
    assert torch.allclose(alea, torch.tensor([1.0, 2.0]))
    assert torch.allclose(epi, torch.tensor([2.0, 1.0]))
