"""N2M training loss: GMM negative log-likelihood + the paper's three regularizers.

    L = mean_b NLL_b − α_w·H_w − α_dist·D − α_mode·H_mode          (paper, appendix A.2)

- H_w = −Σ_k w_k log w_k, the entropy of the mixture weights (maximised: no collapse
  onto one component);
- D = Σ_{i<j} (μ_i − μ_j)ᵀ Σ_avg⁻¹ (μ_i − μ_j), Σ_avg the mean of the K covariances and
  the θ difference wrapped (maximised: components do not converge to one another);
- H_mode = Σ_k w_k H_k, the weighted entropy of the components (maximised: no mode
  becomes overly narrow).

Ours, beside them (off by default): + α_view·C, the view-consistency term. Two samples of one
rollout are two views of one scene with one label, so their mixtures should agree where the
scene is: C is the mean, over the batch's pairs of samples from the same rollout, of
Σ_k w̄_k ‖m_a,k − m_b,k‖² with m = each component's mean expressed in the label's frame
(L⁻¹ ∘ μ, which removes the sample's own frame; x, y in m, θ wrapped, in rad) and w̄ the pair's
mean weights. A random batch of 32 over 80 rollouts holds ~6 such pairs.

And + α_distill·KL_match(T ‖ S), the distillation term: with a teacher ensemble's averaged
mixture T for the batch (`n2m.distill`), the matched KL divergence from it to the prediction.

Each term is averaged over the batch and each coefficient is applied as written (the
official implementation's nesting bug silently zeroed them; tests check that a non-zero
coefficient changes the loss and zero removes the term). D is unbounded above, so a
vanishing-weight component could fly away to farm it; by default each pair's term is
saturated as cap·tanh(d_ij/cap) (cap = 25, i.e. modes 5σ apart stop pushing);
`distance_cap=None` gives the paper's unbounded form.

The loss is computed in fp32 with autocast disabled.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from n2m_drake.n2m.distill import matched_kl
from n2m_drake.n2m.gmm import GMMParams, wrap_angle

_RIDGE = 1e-6


@dataclass(frozen=True)
class LossConfig:
    """Coefficients of the regularizers (0 disables a term).

    Attributes:
        weight_entropy: α_w, reward for the entropy of the mixture weights.
        inter_mode_distance: α_dist, reward for the Mahalanobis distance between means.
        mode_entropy: α_mode, reward for the weighted entropy of the components.
        distance_cap: saturation of each pair's distance term (None: unbounded).
        view_consistency: α_view, penalty on the disagreement of views of one rollout (needs
            the samples' rollout ids).
        distillation: α_distill, penalty on the matched KL divergence from a teacher's
            mixture (needs the teacher's mixture for the batch: `n2m.distill`).
    """

    weight_entropy: float = 0.01
    inter_mode_distance: float = 0.001
    mode_entropy: float = 0.01
    distance_cap: float | None = 25.0
    view_consistency: float = 0.0
    distillation: float = 0.0


def weight_entropy(params: GMMParams) -> Tensor:
    """(B,) entropy −Σ w log w of the mixture weights."""
    return -(params.weights * params.log_weights).sum(-1)


def inter_mode_distance(params: GMMParams, cap: float | None = None) -> Tensor:
    """(B,) Σ_{i<j} (μ_i − μ_j)ᵀ Σ_avg⁻¹ (μ_i − μ_j), each pair saturated at `cap` if given.

    Zero for K = 1.
    """
    k = params.num_components
    if k < 2:
        return params.means.new_zeros(params.batch_size)
    i, j = torch.triu_indices(k, k, offset=1, device=params.means.device)
    diff = params.means[:, i] - params.means[:, j]  # (B, P, 3)
    diff = torch.cat([diff[..., :2], wrap_angle(diff[..., 2:])], dim=-1)
    # Σ_avg can be nearly singular in fp32 (the bounds allow variances down to ~1e-10):
    # solve in fp64 with a (1 mm)² / (1 mrad)² ridge.
    cov_avg = params.covariances().double().mean(dim=1)  # (B, 3, 3)
    cov_avg = cov_avg + _RIDGE * torch.eye(3, dtype=cov_avg.dtype, device=cov_avg.device)
    solved = torch.linalg.solve(cov_avg.unsqueeze(1), diff.double().unsqueeze(-1)).squeeze(-1)
    d = (diff.double() * solved).sum(-1).to(params.means.dtype)
    if cap is not None:
        d = cap * torch.tanh(d / cap)
    return d.sum(-1)


def mode_entropy(params: GMMParams) -> Tensor:
    """(B,) Σ_k w_k H_k, the weight-averaged entropy of the components."""
    return (params.weights * params.component_entropies()).sum(-1)


def _in_label_frame(means: Tensor, poses: Tensor) -> Tensor:
    """(B, K, 3) means expressed in each sample's label frame L⁻¹ ∘ μ (poses (B, 3))."""
    c, s = torch.cos(poses[:, 2])[:, None], torch.sin(poses[:, 2])[:, None]
    d = means[..., :2] - poses[:, None, :2]
    x = c * d[..., 0] + s * d[..., 1]
    y = -s * d[..., 0] + c * d[..., 1]
    theta = wrap_angle(means[..., 2] - poses[:, None, 2])
    return torch.stack([x, y, theta], dim=-1)


def _view_pair_terms(params: GMMParams, poses: Tensor, rollouts: Tensor) -> tuple[Tensor, Tensor]:
    """For every pair of samples with equal `rollouts` ids (B,): the differences (P, K, 3) of
    their component means in their label frames (θ wrapped) and the pair's mean weights
    (P, K), detached."""
    same = rollouts[:, None] == rollouts[None, :]
    a, b = torch.nonzero(torch.triu(same, diagonal=1), as_tuple=True)
    m = _in_label_frame(params.means, poses)
    d = m[a] - m[b]
    d = torch.cat([d[..., :2], wrap_angle(d[..., 2:])], dim=-1)
    return d, 0.5 * (params.weights[a] + params.weights[b]).detach()


def view_consistency(params: GMMParams, poses: Tensor, rollouts: Tensor) -> Tensor:
    """Scalar C (module docstring) over the pairs of samples with equal `rollouts` ids (B,);
    0 when the batch holds no such pair."""
    d, w = _view_pair_terms(params, poses, rollouts)
    if len(d) == 0:
        return params.means.new_zeros(())
    return (w * (d**2).sum(-1)).sum(-1).mean()


def view_pair_gaps_m(params: GMMParams, poses: Tensor, rollouts: Tensor) -> Tensor:
    """(P,) how far apart (m, x-y, weight-averaged over components) two views of one rollout
    put the scene's modes: the validation counterpart of the capture-shift check."""
    d, w = _view_pair_terms(params, poses, rollouts)
    return torch.sqrt((w * (d[..., :2] ** 2).sum(-1)).sum(-1))


def n2m_loss(
    params: GMMParams,
    poses: Tensor,
    config: LossConfig = LossConfig(),
    rollouts: Tensor | None = None,
    teacher: GMMParams | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Total loss (scalar, differentiable) and its detached terms for poses (B, 3).

    The dict holds `loss`, `nll`, `weight_entropy`, `inter_mode_distance` and
    `mode_entropy` (batch means before their coefficients; every term is reported, but
    only terms with a non-zero coefficient enter the total), and `view_consistency` when the
    samples' `rollouts` ids (B,) are given, and `distillation` (`distill.matched_kl`) when the
    `teacher`'s mixture for the batch is.
    """
    if config.view_consistency != 0.0 and rollouts is None:
        raise ValueError("LossConfig.view_consistency needs the samples' rollout ids")
    if config.distillation != 0.0 and teacher is None:
        raise ValueError("LossConfig.distillation needs the teacher's mixture for the batch")
    with torch.autocast(device_type=poses.device.type, enabled=False):
        params = GMMParams(
            params.log_weights.float(), params.means.float(), params.S.float(), params.wrap_copies
        )
        terms = {
            "nll": params.nll(poses.float()).mean(),
            "weight_entropy": weight_entropy(params).mean(),
            "inter_mode_distance": inter_mode_distance(params, config.distance_cap).mean(),
            "mode_entropy": mode_entropy(params).mean(),
        }
        total = terms["nll"]
        for name in ("weight_entropy", "inter_mode_distance", "mode_entropy"):
            coefficient = getattr(config, name)
            if coefficient != 0.0:
                total = total - coefficient * terms[name]
        if rollouts is not None:
            terms["view_consistency"] = view_consistency(params, poses.float(), rollouts)
            if config.view_consistency != 0.0:
                total = total + config.view_consistency * terms["view_consistency"]
        if teacher is not None:
            terms["distillation"] = matched_kl(params, teacher).mean()
            if config.distillation != 0.0:
                total = total + config.distillation * terms["distillation"]
    terms["loss"] = total
    return total, {name: value.detach() for name, value in terms.items()}
