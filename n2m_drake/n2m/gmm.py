"""Gaussian mixture over base poses (x, y, θ) and the MLP head that predicts it.

Covariances are parameterised as Σ = expm(S) with S symmetric, so Σ is always SPD and
Σ⁻¹ = expm(−S), log det Σ = tr(S) exactly, with no inverse or Cholesky factorisation.
S = S₀ + c·tanh(raw/c) entry-wise, where S₀ = diag(log σ₀²) puts the untrained head at
standard deviations `init_std` and the bound c keeps fp32 `matrix_exp` far from
overflow: with the defaults (σ₀ = 0.1, c = 6) the per-axis standard deviations of a
diagonal S lie in [5 mm, 2 m] (radians for θ).

The θ residual pose − mean is wrapped to (−π, π] with atan2(sin, cos) (stable, gradient
±1 at the seam); this is an upper bound on the wrapped-normal NLL that is tight while
σ_θ is well below π. With `wrap_copies=True` the density also sums the residual's
k ∈ {−1, 0, 1} 2π copies, which is accurate up to σ_θ of about 1 rad and more.

All densities are computed in fp32 with autocast disabled, whatever the caller's mode.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor, nn

POSE_DIM = 3
_LOG_2PI = math.log(2.0 * math.pi)
_NUM_RAW_PER_COMPONENT = 1 + POSE_DIM + 6  # logit, mean, upper triangle of S


def wrap_angle(theta: Tensor) -> Tensor:
    """Angles wrapped to (−π, π] via atan2(sin θ, cos θ)."""
    return torch.atan2(torch.sin(theta), torch.cos(theta))


def _no_autocast(device: torch.device) -> torch.autocast:
    return torch.autocast(device_type=device.type, enabled=False)


def _symmetric_basis(device: torch.device, dtype: torch.dtype) -> Tensor:
    """(6, 3, 3): basis of symmetric matrices, diagonal first, then (0,1), (0,2), (1,2)."""
    basis = torch.zeros(6, 3, 3, device=device, dtype=dtype)
    for m, (i, j) in enumerate([(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]):
        basis[m, i, j] = 1.0
        basis[m, j, i] = 1.0
    return basis


@dataclass
class GMMParams:
    """A batch of K-component mixtures over (x, y, θ), in fp32.

    Attributes:
        log_weights: (B, K) log mixture weights (log-softmax of the head's logits).
        means: (B, K, 3) component means; θ is not necessarily wrapped.
        S: (B, K, 3, 3) symmetric matrices with Σ = expm(S).
        wrap_copies: sum the θ residual's k ∈ {−1, 0, 1} 2π copies in densities.
    """

    log_weights: Tensor
    means: Tensor
    S: Tensor
    wrap_copies: bool = False

    @classmethod
    def from_weights(
        cls, weights: Tensor, means: Tensor, S: Tensor, wrap_copies: bool = False
    ) -> GMMParams:
        """Mixture from explicit weights (B, K) (renormalised), means and S."""
        weights = weights / weights.sum(dim=-1, keepdim=True)
        return cls(torch.log(weights), means, S, wrap_copies)

    @property
    def weights(self) -> Tensor:
        """(B, K) mixture weights, summing to one."""
        return self.log_weights.exp()

    @property
    def batch_size(self) -> int:
        return self.means.shape[0]

    @property
    def num_components(self) -> int:
        return self.means.shape[1]

    def covariances(self) -> Tensor:
        """(B, K, 3, 3) Σ = expm(S)."""
        with _no_autocast(self.S.device):
            return torch.linalg.matrix_exp(self.S.float())

    def precisions(self) -> Tensor:
        """(B, K, 3, 3) Σ⁻¹ = expm(−S)."""
        with _no_autocast(self.S.device):
            return torch.linalg.matrix_exp(-self.S.float())

    def log_det_covariances(self) -> Tensor:
        """(B, K) log det Σ = tr(S)."""
        return torch.diagonal(self.S, dim1=-2, dim2=-1).sum(-1)

    def component_entropies(self) -> Tensor:
        """(B, K) differential entropy of each Gaussian, ½(3(1 + log 2π) + log det Σ)."""
        return 0.5 * (POSE_DIM * (1.0 + _LOG_2PI) + self.log_det_covariances())

    def residuals(self, pose: Tensor) -> Tensor:
        """pose (B, 3) or (B, M, 3) minus each mean -> (B, [M,] K, 3), θ wrapped."""
        if (
            pose.shape[0] != self.batch_size
            or pose.shape[-1] != POSE_DIM
            or pose.ndim not in (2, 3)
        ):
            raise ValueError(
                f"pose must be (B, 3) or (B, M, 3) with B={self.batch_size}, "
                f"got {tuple(pose.shape)}"
            )
        means = self.means if pose.ndim == 2 else self.means.unsqueeze(1)
        d = pose.float().unsqueeze(-2) - means.float()
        return torch.cat([d[..., :2], wrap_angle(d[..., 2:])], dim=-1)

    def component_log_probs(self, pose: Tensor) -> Tensor:
        """(B, [M,] K) log N(pose | μ_k, Σ_k) for pose (B, 3) or (B, M, 3)."""
        with _no_autocast(self.means.device):
            d = self.residuals(pose)
            precision = self.precisions()
            log_det = self.log_det_covariances().float()
            if pose.ndim == 3:
                precision, log_det = precision.unsqueeze(1), log_det.unsqueeze(1)
            norm = -0.5 * (POSE_DIM * _LOG_2PI + log_det)
            if not self.wrap_copies:
                return norm - 0.5 * _mahalanobis_sq(d, precision)
            shifts = torch.tensor([-2.0 * math.pi, 0.0, 2.0 * math.pi], device=d.device)
            offsets = torch.zeros(3, POSE_DIM, device=d.device)
            offsets[:, 2] = shifts
            dc = d.unsqueeze(-2) + offsets  # (..., K, 3 copies, 3)
            quad = _mahalanobis_sq(dc, precision.unsqueeze(-3))
            return norm + torch.logsumexp(-0.5 * quad, dim=-1)

    def log_prob(self, pose: Tensor) -> Tensor:
        """Mixture log density at pose (B, 3) -> (B,) or (B, M, 3) -> (B, M)."""
        comp = self.component_log_probs(pose)
        log_w = self.log_weights.float() if pose.ndim == 2 else self.log_weights.float()[:, None]
        return torch.logsumexp(log_w + comp, dim=-1)

    def nll(self, pose: Tensor) -> Tensor:
        """Per-sample negative log-likelihood −log p(pose) for pose (B, 3) -> (B,)."""
        if pose.ndim != 2:
            raise ValueError(f"nll expects pose (B, 3), got {tuple(pose.shape)}")
        return -self.log_prob(pose)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """(B, n, 3) samples, θ wrapped to (−π, π]; deterministic for a seeded generator."""
        with torch.no_grad(), _no_autocast(self.means.device):
            b = self.batch_size
            comp = torch.multinomial(self.weights.float(), n, replacement=True, generator=generator)
            sqrt_cov = torch.linalg.matrix_exp(0.5 * self.S.float())  # symmetric Σ^½
            z = torch.randn(b, n, POSE_DIM, generator=generator, device=self.means.device)
            rows = torch.arange(b, device=comp.device)[:, None]
            x = self.means.float()[rows, comp] + (sqrt_cov[rows, comp] @ z.unsqueeze(-1)).squeeze(
                -1
            )
            return torch.cat([x[..., :2], wrap_angle(x[..., 2:])], dim=-1)

    def mode_order(self) -> Tensor:
        """(B, K) component indices by decreasing weight."""
        return torch.argsort(self.log_weights, dim=-1, descending=True, stable=True)

    def mode_means(self, order: Tensor | np.ndarray | None = None) -> Tensor:
        """(B, K, 3) component means ordered by decreasing weight (`order`: `mode_order()`,
        when the caller has it already), θ wrapped to (−π, π]."""
        order = self.mode_order() if order is None else torch.as_tensor(order)
        m = torch.gather(self.means, 1, order.unsqueeze(-1).expand(-1, -1, POSE_DIM))
        return torch.cat([m[..., :2], wrap_angle(m[..., 2:])], dim=-1)

    def widened(self, sigma_scale: float) -> GMMParams:
        """The same mixture with every Σ scaled by `sigma_scale`² (S + 2 log(scale)·I)."""
        if sigma_scale == 1.0:
            return self
        eye = torch.eye(POSE_DIM, dtype=self.S.dtype, device=self.S.device)
        S = self.S + 2.0 * math.log(sigma_scale) * eye
        return GMMParams(self.log_weights, self.means, S, self.wrap_copies)

    def in_frame(self, X_AB: Tensor) -> GMMParams:
        """The mixtures, over poses of frame B, expressed in frame A: X_AB (B, 3) holds one
        planar pose (x, y, θ) of B in A per batch member. Means map as poses
        (μ_A = X_AB ∘ μ_B) and S as Σ does, S_A = J S J^T with J = diag(R(θ_AB), 1)
        (orthogonal, so expm(J S J^T) = J expm(S) J^T); the weights do not change."""
        with torch.no_grad(), _no_autocast(self.means.device):
            X_AB = torch.as_tensor(X_AB, dtype=torch.float32, device=self.means.device)
            c, s = torch.cos(X_AB[:, 2]), torch.sin(X_AB[:, 2])
            J = torch.zeros(self.batch_size, POSE_DIM, POSE_DIM, device=self.means.device)
            J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1], J[:, 2, 2] = c, -s, s, c, 1.0
            J = J[:, None]  # (B, 1, 3, 3), one per member, for all K
            means = self.means.float()
            xy = (J[..., :2, :2] @ means[..., :2, None]).squeeze(-1) + X_AB[:, None, :2]
            theta = means[..., 2:] + X_AB[:, None, 2:]
            S = J @ self.S.float() @ J.transpose(-1, -2)
            return GMMParams(
                self.log_weights.float(), torch.cat([xy, theta], -1), S, self.wrap_copies
            )

    def aligned_to_first(self) -> GMMParams:
        """The batch with each member's components permuted to match the first member's
        (the assignment of least total squared distance between means, xy in m and wrapped θ
        in rad), so that `average_over_batch` pairs like with like when the members are
        views of one scene whose network outputs need not keep a mode's component index
        (e.g. the same cloud presented rotated). One component: unchanged."""
        if self.num_components == 1 or self.batch_size == 1:
            return self
        with torch.no_grad(), _no_autocast(self.means.device):
            means = self.means.float()
            d = means[:, None, :, :] - means[:1, :, None, :]  # (B, K first, K member, 3)
            d = torch.cat([d[..., :2], wrap_angle(d[..., 2:])], dim=-1)
            cost = (d**2).sum(-1).cpu().numpy()
            perm = np.stack([linear_sum_assignment(c)[1] for c in cost])  # (B, K)
            perm = torch.as_tensor(perm, dtype=torch.int64, device=self.means.device)
            rows = torch.arange(self.batch_size, device=perm.device)[:, None]
            return GMMParams(
                self.log_weights[rows, perm],
                self.means[rows, perm],
                self.S[rows, perm],
                self.wrap_copies,
            )

    def average_over_batch(self) -> GMMParams:
        """The batch's B mixtures averaged, component by component, into a batch of one.

        For B predictions of the same scene (e.g. different point draws of one capture): the
        weights are averaged, the means too (θ as the mean of its wrapped offsets from the
        first mixture's, so ±π cannot cancel), and S = log Σ in the log-Euclidean sense (the
        mean of the S, so Σ stays positive definite). A component keeps its index in every
        mixture of the batch, which is what makes the component-wise mean meaningful.
        """
        with torch.no_grad(), _no_autocast(self.means.device):
            means = self.means.float()
            theta0 = means[:1, :, 2:]
            theta = theta0 + wrap_angle(means[:, :, 2:] - theta0).mean(dim=0, keepdim=True)
            mean = torch.cat([means[:, :, :2].mean(dim=0, keepdim=True), theta], dim=-1)
            weights = self.weights.float().mean(dim=0, keepdim=True)
            S = self.S.float().mean(dim=0, keepdim=True)
            return GMMParams.from_weights(weights, mean, S, self.wrap_copies)

    @staticmethod
    def concatenate(batches: Sequence[GMMParams]) -> GMMParams:
        """The batches one after another along the batch axis (the same K and wrap)."""
        if not batches:
            raise ValueError("GMMParams.concatenate needs at least one batch")
        first = batches[0]
        if any(b.num_components != first.num_components for b in batches) or any(
            b.wrap_copies != first.wrap_copies for b in batches
        ):
            raise ValueError("GMMParams.concatenate: the batches differ in K or wrap_copies")
        return GMMParams(
            torch.cat([b.log_weights for b in batches]),
            torch.cat([b.means for b in batches]),
            torch.cat([b.S for b in batches]),
            first.wrap_copies,
        )

    def detach(self) -> GMMParams:
        return GMMParams(
            self.log_weights.detach(), self.means.detach(), self.S.detach(), self.wrap_copies
        )


def _mahalanobis_sq(d: Tensor, precision: Tensor) -> Tensor:
    return (d.unsqueeze(-2) @ precision @ d.unsqueeze(-1)).squeeze(-1).squeeze(-1)


def kmeans_poses(
    poses: np.ndarray, k: int, seed: int = 0, iterations: int = 25
) -> tuple[np.ndarray, np.ndarray]:
    """k-means of poses (n, 3) in (x, y, cos θ, sin θ); returns centroids (k, 3) with θ in
    (−π, π] and cluster shares (k,). k-means++ seeding from `seed`; deterministic."""
    if poses.ndim != 2 or poses.shape[1] != POSE_DIM or len(poses) < k:
        raise ValueError(f"need at least {k} poses of shape (n, 3), got {poses.shape}")
    rng = np.random.default_rng(seed)
    f = np.concatenate([poses[:, :2], np.cos(poses[:, 2:]), np.sin(poses[:, 2:])], axis=1)
    centers = [f[rng.integers(len(f))]]
    for _ in range(1, k):
        d2 = np.min(((f[:, None] - np.asarray(centers)[None]) ** 2).sum(-1), axis=1)
        centers.append(f[rng.choice(len(f), p=d2 / d2.sum())] if d2.sum() > 0 else f[0])
    c = np.asarray(centers)
    for _ in range(iterations):
        assign = ((f[:, None] - c[None]) ** 2).sum(-1).argmin(1)
        c = np.stack([f[assign == j].mean(0) if np.any(assign == j) else c[j] for j in range(k)])
    shares = np.bincount(assign, minlength=k) / len(f)
    return np.concatenate([c[:, :2], np.arctan2(c[:, 3:], c[:, 2:3])], axis=1), shares


@dataclass(frozen=True)
class GMMHeadConfig:
    """MLP head producing a K-component GMM over (x, y, θ).

    Attributes:
        num_components: K (1 by default; 2 for bimodal tasks such as close_drawer).
        hidden_dims: widths of the MLP's hidden layers.
        cov_bound: c in S = S₀ + c·tanh(raw/c).
        init_std: standard deviations (m, m, rad) of the untrained head (S₀ = diag(log σ₀²));
            `GMMHead.initialize_from_poses` replaces them with the data's spread.
        wrap_copies: sum 2π copies of the θ residual in densities (see module docstring).
        dropout: dropout between hidden layers.
    """

    num_components: int = 1
    hidden_dims: tuple[int, ...] = (256, 256)
    cov_bound: float = 6.0
    init_std: tuple[float, float, float] = (0.1, 0.1, 0.1)
    wrap_copies: bool = False
    dropout: float = 0.0


class GMMHead(nn.Module):
    """features (B, in_dim) -> GMMParams (B, K); the output layer and the mixture are fp32."""

    def __init__(self, in_dim: int, config: GMMHeadConfig) -> None:
        super().__init__()
        if config.num_components < 1:
            raise ValueError("GMMHeadConfig.num_components must be >= 1")
        self.config = config
        layers: list[nn.Module] = []
        for d in config.hidden_dims:
            layers += [nn.Linear(in_dim, d), nn.GELU()]
            if config.dropout > 0:
                layers.append(nn.Dropout(config.dropout))
            in_dim = d
        self.mlp = nn.Sequential(*layers)
        self.out = nn.Linear(in_dim, config.num_components * _NUM_RAW_PER_COMPONENT)
        with torch.no_grad():
            # Small outputs at init: near-uniform weights, S near S0; the weights stay
            # random so the K components start apart and do not move in lockstep.
            self.out.weight.mul_(0.1)
            self.out.bias.zero_()
        self.register_buffer(
            "s0_diag", torch.log(torch.tensor(config.init_std, dtype=torch.float32) ** 2)
        )

    @torch.no_grad()
    def initialize_from_poses(self, poses: np.ndarray | Tensor, seed: int = 0) -> np.ndarray:
        """Start the mixture at k-means clusters of training poses (n, 3).

        Sets the output biases so that, before training, component k's mean is near the
        k-th centroid and its weight near the cluster's share (up to the small-initialised
        output weights' contribution; the usual mixture-density-network start), and sets
        S₀ (the `s0_diag` buffer, saved with the weights) to σ₀ proportional to the
        per-axis spread of the poses around their centroids, scaled so that its largest
        entry is max(`init_std`).

        Why: without it the means start at 0 and must first travel ~1 m at the
        optimizer's step size; and with one σ₀ for all axes the axis with the largest
        spread (here θ) dominates the NLL while the covariance is held fixed, so the
        others are learned last: on the synthetic check, seeds stalled with 15 cm depth
        errors while θ was within 2°. Keeping σ₀ small (rather than the spread itself)
        keeps the components' responsibilities sharp, so the weights are learned too:
        with σ₀ = spread the weights came out ~0.11 off. θ is clustered through
        (cos θ, sin θ). Returns the centroids (K, 3).
        """
        poses = np.asarray(poses, dtype=np.float64)
        centroids, shares = kmeans_poses(poses, self.config.num_components, seed)
        d = poses[:, None, :] - centroids[None]
        d[..., 2] = np.arctan2(np.sin(d[..., 2]), np.cos(d[..., 2]))
        nearest = d[np.arange(len(poses)), (d**2).sum(-1).argmin(1)]
        spread = np.maximum(np.sqrt((nearest**2).mean(0)), 1e-6)
        sigma0 = spread / spread.max() * max(self.config.init_std)
        sigma0 = np.maximum(sigma0, 0.1 * max(self.config.init_std))
        self.s0_diag.copy_(torch.as_tensor(np.log(sigma0**2), dtype=self.s0_diag.dtype))
        bias = self.out.bias.view(self.config.num_components, _NUM_RAW_PER_COMPONENT)
        bias[:, 1:4] = torch.as_tensor(centroids, dtype=bias.dtype)
        log_shares = np.log(np.maximum(shares, 1e-3))
        bias[:, 0] = torch.as_tensor(log_shares - log_shares.mean(), dtype=bias.dtype)
        return centroids

    def initial_S(self) -> Tensor:
        """(3, 3) S₀ = diag(log σ₀²), the covariance log of the untrained head."""
        return torch.diag(self.s0_diag.float())

    def forward(self, features: Tensor, fixed_covariance: bool = False) -> GMMParams:
        """Mixture for `features` (B, in_dim).

        With `fixed_covariance`, every component's S is S₀ (σ = `init_std`), with no
        gradient: a covariance warm-up during which the means learn as in a
        responsibility-weighted least-squares fit (see `fitting.TrainConfig`).
        """
        hidden = self.mlp(features)
        with _no_autocast(hidden.device):
            # The output layer runs in fp32 even under bf16 autocast: its means are metres in
            # the base frame, and bf16's 8-bit mantissa would round them to 1.6 cm steps at
            # 2–4 m (the capture-shift probe's moves came out in whole steps; removing the
            # rounding left their size unchanged: it was not the cause of the shift).
            raw = self.out(hidden.float())
            raw = raw.reshape(raw.shape[0], self.config.num_components, -1)
            logits, means, s_raw = raw[..., 0], raw[..., 1:4], raw[..., 4:]
            if fixed_covariance:
                S = self.initial_S().expand(raw.shape[0], self.config.num_components, 3, 3)
            else:
                c = self.config.cov_bound
                s_vals = c * torch.tanh(s_raw / c)
                basis = _symmetric_basis(raw.device, raw.dtype)
                S = torch.einsum("bkm,mij->bkij", s_vals, basis) + self.initial_S()
            return GMMParams(torch.log_softmax(logits, dim=-1), means, S, self.config.wrap_copies)
