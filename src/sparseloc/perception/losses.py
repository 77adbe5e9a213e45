"""Evidential losses of the perception network (Petek et al. 2022, §1), in torch.

Semantic head — evidential classification (Sensoy et al. 2018). The head outputs evidence
e ≥ 0 per class; Dirichlet α = e + 1, strength S = Σ_j α_j, expected probability p = α / S.
Per pixel, with one-hot target y:

    L_i = Σ_j (y_j − p_j)² + p_j (1 − p_j) / (S + 1)  +  λ · KL( Dir(α̃) ‖ Dir(1) ),
    α̃ = y + (1 − y) ⊙ α        (evidence of the true class removed)

and λ annealed by :func:`kl_annealing`.

Detection head — evidential regression (Amini et al. 2020). Each box coordinate is a
Normal-Inverse-Gamma NIG(γ, ν, α, β); the marginal of y is a Student-t with 2α degrees of
freedom, location γ and scale² β(1 + ν) / (ν α). Loss = NLL + λ_det · |y − γ| (2ν + α).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "dirichlet_kl_uniform",
    "evidential_classification_loss",
    "evidential_regression_loss",
    "kl_annealing",
    "nig_moments",
    "nig_nll",
    "nig_parameters",
    "nig_regularizer",
]

_REDUCTIONS = ("mean", "sum", "none")


def dirichlet_kl_uniform(alpha: Tensor, dim: int = 1) -> Tensor:
    """KL( Dir(α) ‖ Dir(1,…,1) ) in closed form, reduced over the class axis ``dim``.

    KL = ln Γ(Σα) − ln Γ(K) − Σ ln Γ(α_j) + Σ (α_j − 1)(ψ(α_j) − ψ(Σα)).

    Args:
        alpha: (…, K, …) Dirichlet parameters > 0, classes along ``dim``.
    Returns:
        alpha's shape without ``dim``; 0 where α = 1 everywhere.
    """
    k = alpha.shape[dim]
    s = alpha.sum(dim=dim, keepdim=True)
    return (
        torch.lgamma(s).squeeze(dim)
        - math.lgamma(k)
        - torch.lgamma(alpha).sum(dim=dim)
        + ((alpha - 1.0) * (torch.digamma(alpha) - torch.digamma(s))).sum(dim=dim)
    )


def _reduce(x: Tensor, valid: Tensor, reduction: str) -> Tensor:
    if reduction == "none":
        return x
    total = (x * valid).sum()
    if reduction == "sum":
        return total
    return total / valid.sum().clamp(min=1)


def evidential_classification_loss(
    evidence: Tensor,
    target: Tensor,
    lambda_kl: float,
    ignore_index: int = 255,
    reduction: str = "mean",
) -> tuple[Tensor, dict[str, Tensor]]:
    """Evidential (Dirichlet) classification loss of Sensoy et al. 2018, per pixel.

    Args:
        evidence: (B,K,H,W) evidence e ≥ 0 (the ReLU output of the semantic head).
        target: (B,H,W) long class indices in [0, K) or ``ignore_index``.
        lambda_kl: weight λ of the KL term (use :func:`kl_annealing`).
        ignore_index: target value of pixels that take no part in the loss.
        reduction: "mean" (over valid pixels; 0 when none is valid), "sum" (over valid pixels),
            or "none" (per-pixel (B,H,W) map, 0 at ignored pixels).
    Returns:
        (loss, parts): loss is a scalar (or (B,H,W) for "none"); parts holds the detached
        components, reduced the same way: "risk" (squared error + variance term), "kl" (the
        unweighted KL), and "n_valid" (number of valid pixels).
    Raises:
        ValueError: on shape mismatch, bad reduction, or a target outside [0, K) ∪ {ignore}.
    """
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    if evidence.dim() != 4:
        raise ValueError(f"evidence must be (B,K,H,W), got {tuple(evidence.shape)}")
    b, k, h, w = evidence.shape
    if tuple(target.shape) != (b, h, w):
        raise ValueError(f"target must be {(b, h, w)}, got {tuple(target.shape)}")
    target = target.long()
    valid = target != ignore_index  # (B,H,W)
    if bool(((target < 0) | (target >= k))[valid].any()):
        raise ValueError(f"target holds classes outside [0, {k}) that are not ignore_index")
    y = F.one_hot(torch.where(valid, target, 0), k).permute(0, 3, 1, 2).to(evidence.dtype)

    alpha = evidence + 1.0  # (B,K,H,W)
    s = alpha.sum(dim=1, keepdim=True)  # (B,1,H,W)
    p = alpha / s
    risk = ((y - p) ** 2 + p * (1.0 - p) / (s + 1.0)).sum(dim=1)  # (B,H,W)
    alpha_tilde = y + (1.0 - y) * alpha
    kl = dirichlet_kl_uniform(alpha_tilde, dim=1)  # (B,H,W)

    vf = valid.to(evidence.dtype)
    per_pixel = (risk + lambda_kl * kl) * vf
    loss = _reduce(per_pixel, vf, reduction)
    parts = {
        "risk": _reduce(risk * vf, vf, reduction).detach(),
        "kl": _reduce(kl * vf, vf, reduction).detach(),
        "n_valid": valid.sum().detach(),
    }
    return loss, parts


def kl_annealing(iteration: float, iterations_per_epoch: float, epochs: float = 4.0) -> float:
    """KL weight λ_s = min(1, t / epochs), t = iteration / iterations_per_epoch (epochs done).

    The paper's ``epochs`` = 4: λ reaches 1 after four epochs. Raises ValueError for
    iterations_per_epoch ≤ 0 or epochs < 0 (0: λ = 1 from the start).
    """
    if iterations_per_epoch <= 0:
        raise ValueError("iterations_per_epoch must be > 0")
    if epochs < 0:
        raise ValueError("epochs must be >= 0")
    if epochs == 0:
        return 1.0
    t = float(iteration) / float(iterations_per_epoch)
    return float(min(1.0, max(0.0, t / epochs)))


def nig_parameters(raw: Tensor, eps: float = 1e-6) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Map raw network outputs to NIG parameters.

    Args:
        raw: (…,4) unconstrained outputs, last axis (γ, ν, α, β).
        eps: floor added after softplus so that the constraints hold strictly even where
            softplus underflows in floating point.
    Returns:
        gamma (…) = raw[…,0] (unconstrained), nu (…) = softplus + eps > 0,
        alpha (…) = softplus + 1 + eps > 1, beta (…) = softplus + eps > 0.
    """
    if raw.shape[-1] != 4:
        raise ValueError(f"raw must end in 4 (γ, ν, α, β), got {tuple(raw.shape)}")
    gamma = raw[..., 0]
    nu = F.softplus(raw[..., 1]) + eps
    alpha = F.softplus(raw[..., 2]) + 1.0 + eps
    beta = F.softplus(raw[..., 3]) + eps
    return gamma, nu, alpha, beta


def nig_nll(y: Tensor, gamma: Tensor, nu: Tensor, alpha: Tensor, beta: Tensor) -> Tensor:
    """Per-element negative log-likelihood of y under the NIG's Student-t marginal.

    With Ω = 2β(1 + ν) (Amini et al. 2020, eq. 8):
    NLL = ½ ln(π/ν) − α ln Ω + (α + ½) ln((y − γ)² ν + Ω) + ln Γ(α) − ln Γ(α + ½),
    equal to −ln St(y; loc γ, scale² β(1+ν)/(να), df 2α).

    All inputs broadcast to a common shape (…); returns that shape (no reduction).
    """
    omega = 2.0 * beta * (1.0 + nu)
    return (
        0.5 * torch.log(math.pi / nu)
        - alpha * torch.log(omega)
        + (alpha + 0.5) * torch.log((y - gamma) ** 2 * nu + omega)
        + torch.lgamma(alpha)
        - torch.lgamma(alpha + 0.5)
    )


def nig_regularizer(y: Tensor, gamma: Tensor, nu: Tensor, alpha: Tensor) -> Tensor:
    """Evidence regularizer L_R = |y − γ| · (2ν + α), per element (broadcast shape (…))."""
    return (y - gamma).abs() * (2.0 * nu + alpha)


def evidential_regression_loss(
    y: Tensor,
    gamma: Tensor,
    nu: Tensor,
    alpha: Tensor,
    beta: Tensor,
    lambda_det: float = 0.04,
    reduction: str = "mean",
) -> Tensor:
    """L = NLL + λ_det · L_R, averaged over all elements (the paper (§1): λ_det = 0.04).

    Args:
        y, gamma, nu, alpha, beta: broadcastable (…) tensors, e.g. (N,4) box coordinates.
        reduction: "mean" (default), "sum", or "none" (per-element).
    Returns:
        scalar (or (…) for "none"); for zero elements "mean" returns 0.
    """
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    per = nig_nll(y, gamma, nu, alpha, beta) + lambda_det * nig_regularizer(y, gamma, nu, alpha)
    if reduction == "none":
        return per
    if reduction == "sum":
        return per.sum()
    if per.numel() == 0:
        return per.sum()
    return per.mean()


def nig_moments(
    gamma: Tensor, nu: Tensor, alpha: Tensor, beta: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """(mean γ, aleatoric variance β/(α−1), epistemic variance β/(ν(α−1))), each shape (…)."""
    aleatoric = beta / (alpha - 1.0)
    return gamma, aleatoric, aleatoric / nu
