"""GMM over (x, y, θ): densities against scipy, θ wrapping, sampling, head bounds."""

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from n2m_drake.n2m.gmm import GMMHead, GMMHeadConfig, GMMParams, kmeans_poses, wrap_angle


def _random_params(b: int, k: int, seed: int, scale: float = 1.0) -> GMMParams:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(b, k, 3, 3, generator=g, dtype=torch.float64) * 0.5 * scale
    S = 0.5 * (a + a.transpose(-1, -2)) + torch.diag(torch.tensor([-3.0, -3.0, -2.0]))
    means = torch.randn(b, k, 3, generator=g, dtype=torch.float64) * 0.5
    weights = torch.rand(b, k, generator=g, dtype=torch.float64) + 0.2
    return GMMParams.from_weights(weights.float(), means.float(), S.float())


@pytest.mark.parametrize("k", [1, 3])
def test_log_prob_matches_scipy(k):
    p = _random_params(8, k, seed=k)
    g = torch.Generator().manual_seed(10 + k)
    # Poses near the components, θ residuals well inside (−π, π): no wrapping involved.
    pose = p.means[:, 0] + 0.2 * torch.randn(8, 3, generator=g)
    ours = p.log_prob(pose).numpy()
    for b in range(8):
        terms = [
            math.log(p.weights[b, j].item())
            + multivariate_normal(
                p.means[b, j].double().numpy(), scipy.linalg.expm(p.S[b, j].double().numpy())
            ).logpdf(pose[b].double().numpy())
            for j in range(k)
        ]
        np.testing.assert_allclose(ours[b], logsumexp(terms), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(p.nll(pose).numpy(), -ours)


def test_covariance_identities():
    p = _random_params(4, 2, seed=0)
    cov, prec = p.covariances().double(), p.precisions().double()
    eye = torch.eye(3, dtype=torch.float64).expand_as(cov)
    torch.testing.assert_close(cov @ prec, eye, atol=1e-4, rtol=0)
    torch.testing.assert_close(
        torch.logdet(cov), p.log_det_covariances().double(), atol=1e-4, rtol=0
    )
    assert torch.all(torch.linalg.eigvalsh(cov) > 0)


@pytest.mark.parametrize("wrap_copies", [False, True])
def test_theta_wrap_symmetry(wrap_copies):
    p = _random_params(16, 3, seed=3)
    p.wrap_copies = wrap_copies
    g = torch.Generator().manual_seed(4)
    pose = torch.randn(16, 3, generator=g) * 2
    pose[:, 2] = torch.rand(16, generator=g) * 2 * math.pi - math.pi
    shift = torch.tensor([0.0, 0.0, 2 * math.pi])
    base = p.nll(pose)
    torch.testing.assert_close(p.nll(pose + shift), base, atol=2e-4, rtol=1e-5)
    torch.testing.assert_close(p.nll(pose - 2 * shift), base, atol=2e-4, rtol=1e-5)
    shifted_means = GMMParams(p.log_weights, p.means + shift, p.S, wrap_copies)
    torch.testing.assert_close(shifted_means.nll(pose), base, atol=2e-4, rtol=1e-5)


def test_wrap_copies_approximate_the_wrapped_normal():
    # σ_θ = 1.5 rad: the single wrapped residual underestimates the density, the
    # k ∈ {−1, 0, 1} copies match the wrapped normal (sum over many copies) closely.
    S = torch.diag(torch.log(torch.tensor([0.1, 0.1, 1.5]) ** 2)).reshape(1, 1, 3, 3)
    means = torch.zeros(1, 1, 3)
    thetas = torch.linspace(-math.pi, math.pi, 25)
    pose = torch.stack([torch.zeros(25), torch.zeros(25), thetas], -1).unsqueeze(0)
    cov = np.diag([0.01, 0.01, 2.25])
    ref = [
        logsumexp(
            [
                multivariate_normal(np.zeros(3), cov).logpdf([0, 0, t + 2 * math.pi * j])
                for j in range(-6, 7)
            ]
        )
        for t in thetas.tolist()
    ]
    single = GMMParams(torch.zeros(1, 1), means, S, False).log_prob(pose)[0].numpy()
    copies = GMMParams(torch.zeros(1, 1), means, S, True).log_prob(pose)[0].numpy()
    assert np.max(np.abs(copies - ref)) < 0.02
    assert np.max(np.abs(single - ref)) > 0.3


def test_wrap_angle_range():
    t = torch.tensor([-3 * math.pi, -math.pi, 0.0, math.pi, 3 * math.pi, 7.0])
    w = wrap_angle(t)
    assert torch.all(w > -math.pi - 1e-6) and torch.all(w <= math.pi + 1e-6)
    torch.testing.assert_close(torch.cos(w), torch.cos(t))


def test_sampling_matches_moments_and_is_seeded():
    S = torch.tensor([[-4.0, 0.5, 0.0], [0.5, -3.0, 0.2], [0.0, 0.2, -2.5]]).reshape(1, 1, 3, 3)
    p = GMMParams(torch.zeros(1, 1), torch.tensor([[[1.0, -0.5, 0.3]]]), S)
    x = p.sample(40000, torch.Generator().manual_seed(0))[0].double()
    torch.testing.assert_close(x.mean(0), p.means[0, 0].double(), atol=0.01, rtol=0)
    torch.testing.assert_close(
        torch.cov(x.T), p.covariances()[0, 0].double(), atol=0.003, rtol=0.05
    )
    y = p.sample(100, torch.Generator().manual_seed(0))
    torch.testing.assert_close(y, p.sample(100, torch.Generator().manual_seed(0)))
    mix = _random_params(2, 3, seed=5)
    z = mix.sample(500, torch.Generator().manual_seed(1))
    assert z.shape == (2, 500, 3)
    assert torch.all(z[..., 2] > -math.pi) and torch.all(z[..., 2] <= math.pi)


def test_mode_means_are_ordered_by_weight():
    means = torch.tensor([[[0.0, 0, 4.0], [1.0, 0, 0], [2.0, 0, 0]]])
    p = GMMParams.from_weights(torch.tensor([[0.2, 0.5, 0.3]]), means, torch.zeros(1, 3, 3, 3))
    m = p.mode_means()
    torch.testing.assert_close(m[0, :, 0], torch.tensor([1.0, 2.0, 0.0]))
    assert abs(m[0, 2, 2].item() - (4.0 - 2 * math.pi)) < 1e-5


def test_head_is_bounded_and_fp32_under_autocast():
    cfg = GMMHeadConfig(num_components=3, hidden_dims=(32,))
    head = GMMHead(16, cfg)
    with torch.no_grad():
        head.out.weight.mul_(1e4)  # absurd raw outputs
    feats = torch.randn(5, 16, generator=torch.Generator().manual_seed(0)) * 100
    with torch.autocast("cpu", dtype=torch.bfloat16):
        p = head(feats)
    assert p.means.dtype == torch.float32 and p.S.dtype == torch.float32
    s0 = torch.log(torch.tensor(cfg.init_std) ** 2)
    off = p.S - torch.diag_embed(s0)
    assert torch.all(off.abs() <= cfg.cov_bound + 1e-4)
    torch.testing.assert_close(p.S, p.S.transpose(-1, -2))
    assert torch.all(torch.isfinite(p.covariances())) and torch.all(torch.isfinite(p.precisions()))
    torch.testing.assert_close(p.weights.sum(-1), torch.ones(5))


def test_kmeans_start_puts_components_on_the_clusters():
    rng = np.random.default_rng(0)
    a = rng.normal([1.0, 0.5, math.pi - 0.05], 0.02, size=(70, 3))
    a[::2, 2] -= 2 * math.pi - 0.1  # the cluster straddles the θ seam
    b = rng.normal([0.5, -0.5, 0.0], 0.02, size=(30, 3))
    centroids, shares = kmeans_poses(np.concatenate([a, b]), 2, seed=0)
    order = np.argsort(-shares)
    np.testing.assert_allclose(shares[order], [0.7, 0.3])
    np.testing.assert_allclose(centroids[order[0], :2], [1.0, 0.5], atol=0.01)
    assert abs(abs(centroids[order[0], 2]) - math.pi) < 0.05
    np.testing.assert_allclose(centroids[order[1]], [0.5, -0.5, 0.0], atol=0.01)
    head = GMMHead(8, GMMHeadConfig(num_components=2, hidden_dims=(16,)))
    head.initialize_from_poses(np.concatenate([a, b]))
    with torch.no_grad():
        p = head(torch.zeros(1, 8))
    # Near the centroids: the (small-initialised) weights still add W·h to the biases.
    torch.testing.assert_close(p.means[0], torch.from_numpy(centroids).float(), atol=0.1, rtol=0)
    torch.testing.assert_close(p.weights[0], torch.from_numpy(shares).float(), atol=0.05, rtol=0)
    # S₀ follows the per-axis spread around the clusters, largest entry = max(init_std).
    sigma0 = torch.exp(0.5 * head.s0_diag)
    assert abs(sigma0.max().item() - 0.1) < 1e-6
    assert torch.all(sigma0 >= 0.01 - 1e-7)


def test_average_over_batch_is_the_component_wise_mean_and_wraps_theta():
    weights = torch.tensor([[0.2, 0.8], [0.6, 0.4]])
    means = torch.tensor(
        [
            [[1.0, 0.0, math.pi - 0.1], [0.0, 1.0, 0.0]],
            [[3.0, 2.0, -math.pi + 0.1], [0.0, 3.0, 0.2]],
        ]
    )
    S = torch.stack(
        [torch.diag(torch.tensor([0.0, -1.0, -2.0])), torch.diag(torch.tensor([-2.0, -1.0, 0.0]))]
    )[:, None].expand(2, 2, 3, 3)
    mixture = GMMParams.from_weights(weights, means, S).average_over_batch()
    assert mixture.batch_size == 1 and mixture.num_components == 2
    torch.testing.assert_close(mixture.weights[0], torch.tensor([0.4, 0.6]))
    torch.testing.assert_close(mixture.means[0, :, :2], torch.tensor([[2.0, 1.0], [0.0, 2.0]]))
    # π − 0.1 and −π + 0.1 average to π (not 0, as the plain mean would give).
    assert abs(float(wrap_angle(mixture.means[0, 0, 2] - math.pi))) < 1e-6
    assert float(mixture.means[0, 1, 2]) == pytest.approx(0.1)
    # log-Euclidean mean: Σ = expm(mean S), positive definite.
    torch.testing.assert_close(mixture.S[0, 0], torch.diag(torch.tensor([-1.0, -1.0, -1.0])))
    assert torch.all(torch.linalg.eigvalsh(mixture.covariances()[0]) > 0)


def test_head_output_layer_is_not_rounded_to_bf16_under_autocast():
    # Means of a few metres: bf16 would round them to 1/64 m steps.
    head = GMMHead(16, GMMHeadConfig(hidden_dims=(32,)))
    with torch.no_grad():
        head.out.bias[1:4] = torch.tensor([2.345678, -3.210987, 0.123456])
    feats = torch.randn(4, 16, generator=torch.Generator().manual_seed(0))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        hidden = head.mlp(feats)
        p = head(feats)
    torch.testing.assert_close(p.means, head.out(hidden.float())[:, None, 1:4])
    assert torch.any(p.means != p.means.bfloat16().float())


def test_widened_scales_every_covariance_by_the_square():
    params = GMMParams.from_weights(
        torch.tensor([[0.3, 0.7]]), torch.randn(1, 2, 3), torch.randn(1, 2, 3, 3) * 0.0 - 2.0
    )
    wide = params.widened(3.0)
    torch.testing.assert_close(wide.covariances(), 9.0 * params.covariances())
    torch.testing.assert_close(wide.means, params.means)
    assert params.widened(1.0) is params


def test_in_frame_maps_the_density_with_the_poses():
    gen = torch.Generator().manual_seed(4)
    A = torch.randn(2, 3, 3, generator=gen)
    S = 0.3 * (A + A.transpose(-1, -2)) - 2.0 * torch.eye(3)
    mixture = GMMParams.from_weights(
        torch.tensor([[0.3, 0.7], [0.5, 0.5]]),
        torch.randn(2, 2, 3, generator=gen),
        S[None].expand(2, 2, 3, 3),
    )
    X_AB = torch.tensor([[0.4, -1.2, 2.5], [-0.3, 0.1, -1.0]])
    poses_B = torch.randn(2, 5, 3, generator=gen)
    c, s = torch.cos(X_AB[:, 2:3]), torch.sin(X_AB[:, 2:3])
    x, y = poses_B[..., 0], poses_B[..., 1]
    poses_A = torch.stack(
        [c * x - s * y + X_AB[:, :1], s * x + c * y + X_AB[:, 1:2], poses_B[..., 2] + X_AB[:, 2:]],
        dim=-1,
    )
    moved = mixture.in_frame(X_AB)
    # A rigid map has unit Jacobian: the density at a pose is the density at its image.
    torch.testing.assert_close(
        moved.log_prob(poses_A), mixture.log_prob(poses_B), atol=1e-4, rtol=0
    )
    torch.testing.assert_close(moved.weights, mixture.weights)
    # And back: X_BA undoes it.
    X_BA = torch.stack(
        [
            -(c[:, 0] * X_AB[:, 0] + s[:, 0] * X_AB[:, 1]),
            s[:, 0] * X_AB[:, 0] - c[:, 0] * X_AB[:, 1],
            -X_AB[:, 2],
        ],
        dim=-1,
    )
    back = moved.in_frame(X_BA)
    torch.testing.assert_close(back.means, mixture.means, atol=1e-5, rtol=0)
    torch.testing.assert_close(back.S, mixture.S, atol=1e-5, rtol=0)


def test_aligned_to_first_pairs_components_by_their_means():
    means = torch.tensor(
        [
            [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]],
            [[-0.9, 0.1, 0.0], [1.1, 0.0, 0.1]],  # the same two modes, in the other order
        ]
    )
    S = torch.stack([torch.eye(3) * -2.0, torch.eye(3) * -1.0])[None].expand(2, 2, 3, 3)
    mixture = GMMParams.from_weights(torch.tensor([[0.9, 0.1], [0.2, 0.8]]), means, S)
    aligned = mixture.aligned_to_first()
    torch.testing.assert_close(aligned.means[1], means[1, [1, 0]])
    torch.testing.assert_close(aligned.weights[1], torch.tensor([0.8, 0.2]))
    torch.testing.assert_close(aligned.S[1], S[1, [1, 0]])
    torch.testing.assert_close(aligned.means[0], means[0])
    # Without the alignment the average would mix the two modes into two at the origin.
    averaged = aligned.average_over_batch()
    torch.testing.assert_close(averaged.means[0, :, 0], torch.tensor([1.05, -0.95]))
    torch.testing.assert_close(averaged.weights[0], torch.tensor([0.85, 0.15]))
