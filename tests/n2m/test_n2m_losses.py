"""The loss: regularizer coefficients are really applied, terms match their definitions,
and gradients stay finite over many random steps."""

import dataclasses
import math

import pytest
import torch

from n2m_drake.n2m.gmm import GMMHead, GMMHeadConfig, GMMParams
from n2m_drake.n2m.losses import (
    LossConfig,
    inter_mode_distance,
    mode_entropy,
    n2m_loss,
    view_consistency,
    view_pair_gaps_m,
    weight_entropy,
)

ZERO = LossConfig(weight_entropy=0.0, inter_mode_distance=0.0, mode_entropy=0.0)
TERMS = ("weight_entropy", "inter_mode_distance", "mode_entropy")


def _params(seed: int = 0, k: int = 3) -> tuple[GMMParams, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(4, k, 3, 3, generator=g) * 0.3
    S = 0.5 * (a + a.transpose(-1, -2)) - 3 * torch.eye(3)
    means = torch.randn(4, k, 3, generator=g)
    logits = torch.randn(4, k, generator=g)
    poses = torch.randn(4, 3, generator=g)
    return GMMParams(torch.log_softmax(logits, -1), means, S), poses


def test_zero_coefficients_give_plain_nll():
    p, poses = _params()
    total, terms = n2m_loss(p, poses, ZERO)
    torch.testing.assert_close(total, p.nll(poses).mean())
    assert set(terms) == {"loss", "nll", *TERMS}


@pytest.mark.parametrize("name", TERMS)
def test_each_coefficient_changes_the_loss_by_its_term(name):
    p, poses = _params()
    base, _ = n2m_loss(p, poses, ZERO)
    cfg = dataclasses.replace(ZERO, **{name: 0.5})
    total, terms = n2m_loss(p, poses, cfg)
    assert terms[name].abs() > 1e-3  # the term is not trivially zero here
    torch.testing.assert_close(total, base - 0.5 * terms[name])
    # And it reaches the gradients.
    means = p.means.clone().requires_grad_(True)
    S = p.S.clone().requires_grad_(True)
    lw = p.log_weights.clone().requires_grad_(True)
    grads = []
    for c in (ZERO, cfg):
        loss, _ = n2m_loss(GMMParams(lw, means, S), poses, c)
        grads.append(torch.autograd.grad(loss, (lw, means, S)))
    assert any(not torch.allclose(a, b) for a, b in zip(*grads, strict=True))


def test_default_config_applies_all_terms():
    p, poses = _params()
    total, terms = n2m_loss(p, poses, LossConfig())
    cfg = LossConfig()
    expected = terms["nll"] - sum(getattr(cfg, n) * terms[n] for n in TERMS)
    torch.testing.assert_close(total.detach(), expected)
    assert all(getattr(cfg, n) > 0 for n in TERMS)


def test_terms_match_definitions():
    w = torch.tensor([[0.25, 0.75]])
    means = torch.tensor([[[0.0, 0.0, 0.0], [0.3, 0.0, 2 * math.pi + 0.1]]])
    sig = torch.tensor([0.1, 0.2, 0.1])
    S = torch.diag_embed(torch.log(sig**2)).expand(1, 2, 3, 3)
    p = GMMParams.from_weights(w, means, S)
    h_w = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    torch.testing.assert_close(weight_entropy(p), torch.tensor([h_w]))
    # θ difference wraps to 0.1; Σ_avg = diag(σ²).
    d = (0.3 / 0.1) ** 2 + (0.1 / 0.1) ** 2
    torch.testing.assert_close(inter_mode_distance(p), torch.tensor([d]), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(
        inter_mode_distance(p, cap=5.0),
        torch.tensor([5.0 * math.tanh(d / 5.0)]),
        rtol=1e-4,
        atol=1e-4,
    )
    h = 0.5 * (3 * (1 + math.log(2 * math.pi)) + float(torch.log(sig**2).sum()))
    torch.testing.assert_close(mode_entropy(p), torch.tensor([h]), rtol=1e-5, atol=1e-5)
    single = GMMParams(torch.zeros(1, 1), means[:, :1], S[:, :1])
    assert inter_mode_distance(single).item() == 0.0


def test_gradients_finite_over_many_random_steps():
    torch.manual_seed(0)
    head = GMMHead(8, GMMHeadConfig(num_components=3, hidden_dims=(32,)))
    opt = torch.optim.Adam(head.parameters(), lr=0.05)  # deliberately aggressive
    g = torch.Generator().manual_seed(1)
    cfg = LossConfig(
        weight_entropy=0.1, inter_mode_distance=0.01, mode_entropy=0.1, distance_cap=None
    )
    for step in range(200):
        feats = torch.randn(16, 8, generator=g) * (1 + 10 * (step % 7 == 0))
        poses = torch.randn(16, 3, generator=g) * torch.tensor([0.5, 0.5, 3.0])
        if step % 5 == 0:  # targets right at the θ seam
            poses[:, 2] = math.pi * torch.sign(torch.randn(16, generator=g))
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=step % 2 == 0):
            params = head(feats)
        loss, _ = n2m_loss(params, poses, cfg)
        opt.zero_grad()
        loss.backward()
        assert torch.isfinite(loss), step
        for prm in head.parameters():
            assert torch.all(torch.isfinite(prm.grad)), step
        opt.step()


def _se2(X, p):
    """X ∘ p for planar poses (B, 3)."""
    c, s = torch.cos(X[:, 2]), torch.sin(X[:, 2])
    x = X[:, 0] + c * p[:, 0] - s * p[:, 1]
    y = X[:, 1] + s * p[:, 0] + c * p[:, 1]
    return torch.stack([x, y, X[:, 2] + p[:, 2]], dim=-1)


def test_views_that_agree_about_the_scene_are_consistent_whatever_their_frames():
    # One scene: label at the world origin, the mode 0.3 m in front of it. Three views of it
    # from different base frames F (the label and the mode move with the frame), one other
    # rollout.
    X_FW = torch.tensor([[0.0, 0.0, 0.0], [1.0, -0.5, 0.7], [-2.0, 0.3, -2.9], [0.4, 0.4, 1.0]])
    label_W = torch.zeros(4, 3)
    mode_W = torch.tensor([[0.3, 0.0, 0.1]]).expand(4, 3)
    poses, means = _se2(X_FW, label_W), _se2(X_FW, mode_W)[:, None]
    S = torch.full((4, 1, 3, 3), 0.0) + torch.eye(3) * -4.0
    params = GMMParams(torch.zeros(4, 1), means, S)
    rollouts = torch.tensor([7, 7, 7, 8])
    assert float(view_consistency(params, poses, rollouts)) == pytest.approx(0.0, abs=1e-10)
    assert float(view_pair_gaps_m(params, poses, rollouts).max()) < 1e-5
    # The third view puts the mode 5 cm further: 2 of its 3 pairs disagree by 5 cm.
    means[2, 0] = _se2(X_FW[2:3], torch.tensor([[0.35, 0.0, 0.1]]))[0]
    params = GMMParams(torch.zeros(4, 1), means, S)
    assert float(view_consistency(params, poses, rollouts)) == pytest.approx(
        2 / 3 * 0.05**2, rel=1e-4
    )
    gaps = view_pair_gaps_m(params, poses, rollouts)
    assert sorted(gaps.tolist()) == pytest.approx([0.0, 0.05, 0.05], abs=1e-5)
    # No pair (all rollouts distinct): no term.
    assert float(view_consistency(params, poses, torch.arange(4))) == 0.0


def test_view_consistency_enters_the_loss_only_with_its_coefficient():
    p, poses = _params(k=2)
    rollouts = torch.tensor([0, 0, 1, 1])
    plain, terms = n2m_loss(p, poses, ZERO, rollouts)
    assert "view_consistency" in terms and float(terms["view_consistency"]) > 0
    total, _ = n2m_loss(p, poses, dataclasses.replace(ZERO, view_consistency=2.0), rollouts)
    torch.testing.assert_close(total, plain + 2.0 * terms["view_consistency"])
    with pytest.raises(ValueError, match="rollout ids"):
        n2m_loss(p, poses, dataclasses.replace(ZERO, view_consistency=1.0))
