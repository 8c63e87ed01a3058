"""Point-cloud encoders, chosen by config name from `ENCODER_REGISTRY`.

Every encoder maps an XYZRGB cloud `points` (B, N, 6) -- xyz in metres in the robot
frame, rgb in [0, 1] -- plus precomputed grouping indices (`grouping.CloudGroups` as
torch tensors, levels given by `config.grouping_levels()`) to a feature (B, out_dim).
Grouping is done outside the network (numpy FPS + kNN, cacheable, see `grouping`).

Encoders:
- `point_bert`: Point-BERT-style. FPS centres + kNN groups, a slim mini-PointNet
  tokenizer per group, a transformer over [CLS] + group tokens with a learned positional
  embedding of the group centres added before every block; output [CLS] (+) max-pool.
- `pointnet`: shared per-point MLP + max-pool over an FPS subsample of the cloud.
- `pointnet2_ssg`: PointNet++ single-scale grouping, two set-abstraction levels with kNN
  neighbourhoods (instead of ball query: fixed group sizes, no padding) + a global level.

Default size (`PointBertConfig()`): 64 groups x 32 neighbours, dim 128, depth 3,
4 heads, slim tokenizer (32, 64, 128). Why: on the 2-core target (design §10, bf16
autocast) the paper's 512 x 32 / d384 / depth-12 model trains at ~3 samples/s (300 epochs
of 18k samples would take ~3 weeks) and runs in ~77 ms at batch 1, while 64 x 32 / d128 /
depth 3 trains at ~240 samples/s (~200k samples in the 15-minute training budget) and
runs in ~4 ms, which leaves room in the 15 ms end-to-end inference budget for filtering,
grouping and sampling. 128 x 32 / d192 / depth 4 (~65 samples/s, 8.5 ms) is the next step
up when a task needs finer geometry. Measured with this code on one thread of the shared
machine, no tcmalloc (`bench.bench_n2m_forward`): batch-1 forward ≈ 6.5 ms of CPU time,
training ≈ 95 samples per CPU-second; the (64, 128, 128) tokenizer cost ~1.4x more.

Choices: LayerNorm instead of BatchNorm keeps batch-1 inference and small training
batches consistent; attention is written out (see `TransformerBlock`); max-pooling is
`amax` with a cheaper backward (see `max_pool`); in training, the tokenizer's second MLP
applies its first layer to the per-point and the pooled features separately (see
`PointBertEncoder.tokenize`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar

import torch
from torch import Tensor, nn
from torch.nn.functional import linear

from n2m_drake.n2m.grouping import CloudGroups, GroupLevel


@dataclass(frozen=True)
class PointBertConfig:
    """Point-BERT-style encoder.

    Attributes:
        num_groups, group_size: FPS centres and kNN neighbours per centre.
        dim, depth, num_heads, mlp_ratio: transformer width, blocks, heads, MLP expansion.
        tokenizer_dims: (h1, h2, h3) widths of the slim mini-PointNet: per-point
            6 -> h1 -> h2, max-pool, concat with per-point features, 2*h2 -> h3 -> dim,
            max-pool (Point-BERT's full tokenizer is (128, 256, 512)).
        local_scale_m: neighbour offsets from their centre are divided by this.
        dropout: dropout inside the transformer blocks.
    """

    name: ClassVar[str] = "point_bert"
    num_groups: int = 64
    group_size: int = 32
    dim: int = 128
    depth: int = 3
    num_heads: int = 4
    mlp_ratio: float = 4.0
    tokenizer_dims: tuple[int, int, int] = (32, 64, 128)
    local_scale_m: float = 0.1
    dropout: float = 0.0

    def grouping_levels(self) -> tuple[GroupLevel, ...]:
        return (GroupLevel(self.num_groups, self.group_size),)


@dataclass(frozen=True)
class PointNetConfig:
    """PointNet: per-point MLP `dims` + max-pool over `num_points` FPS-sampled points."""

    name: ClassVar[str] = "pointnet"
    num_points: int = 1024
    dims: tuple[int, ...] = (64, 128, 256)

    def grouping_levels(self) -> tuple[GroupLevel, ...]:
        return (GroupLevel(self.num_points, 1),)


@dataclass(frozen=True)
class PointNet2Config:
    """PointNet++ SSG.

    Attributes:
        levels: (num_groups, group_size) per set-abstraction level.
        mlps: per-level point MLP widths.
        local_scales_m: per-level divisor of neighbour offsets from their centre.
        global_dims: MLP widths of the final global level (xyz + features -> max-pool).
    """

    name: ClassVar[str] = "pointnet2_ssg"
    levels: tuple[tuple[int, int], ...] = ((128, 32), (32, 16))
    mlps: tuple[tuple[int, ...], ...] = ((64, 64, 128), (128, 128, 256))
    local_scales_m: tuple[float, ...] = (0.1, 0.4)
    global_dims: tuple[int, ...] = (256, 256)

    def __post_init__(self) -> None:
        if not (len(self.levels) == len(self.mlps) == len(self.local_scales_m)):
            raise ValueError("PointNet2Config: levels, mlps and local_scales_m differ in length")

    def grouping_levels(self) -> tuple[GroupLevel, ...]:
        return tuple(GroupLevel(g, k) for g, k in self.levels)


EncoderConfig = PointBertConfig | PointNetConfig | PointNet2Config


class PointEncoder(nn.Module):
    """Base class: `forward(points (B, N, 6), groups) -> (B, out_dim)`."""

    config: EncoderConfig
    out_dim: int

    def grouping_levels(self) -> tuple[GroupLevel, ...]:
        return self.config.grouping_levels()


def _mlp(in_dim: int, dims: tuple[int, ...], last_activation: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, d in enumerate(dims):
        layers.append(nn.Linear(in_dim, d))
        if last_activation or i < len(dims) - 1:
            layers += [nn.LayerNorm(d), nn.GELU()]
        in_dim = d
    return nn.Sequential(*layers)


class _MaxPool(torch.autograd.Function):
    """`amax` over a dim whose backward is one compare and one select: the gradient goes to
    the maxima, split evenly among tied ones (amax's documented gradient). Measured on the
    tokenizer's (32, 64, 32, 128) bf16 activations, one thread: `max(dim)` (values and
    indices, then a scatter) ~23 + 31 ms forward + backward, autograd's `amax` ~3 + 76 ms,
    this ~3 + ~15 ms. Ties are not rare in bf16 (~1 % of the pooled (group, channel) pairs),
    and a cloud drawn with repeats ties many copies of one point. (A NaN column gets a zero
    gradient, where amax's is NaN: its loss is NaN anyway, and `fit` skips such a step.)"""

    @staticmethod
    def forward(ctx, x: Tensor, dim: int, keepdim: bool) -> Tensor:
        y = x.amax(dim=dim, keepdim=True)
        ctx.save_for_backward(x, y)
        ctx.dim = dim
        return y if keepdim else y.squeeze(dim)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:
        x, y = ctx.saved_tensors
        if grad.ndim < x.ndim:
            grad = grad.unsqueeze(ctx.dim)
        hit = x == y
        if x.shape[ctx.dim] <= 255:  # counted in bytes: ~100x cheaper than as bf16 (a cast first)
            ties = hit.view(torch.uint8).sum(dim=ctx.dim, keepdim=True, dtype=torch.uint8)
        else:
            ties = hit.sum(dim=ctx.dim, keepdim=True, dtype=torch.int32)
        return torch.where(hit, grad / ties.to(grad.dtype), 0), None, None


def max_pool(x: Tensor, dim: int, keepdim: bool = False) -> Tensor:
    """Max over `dim`: the same values as `amax`, with `_MaxPool`'s cheaper backward when
    autograd needs one (without it, plain `amax`, which skips computing indices)."""
    if torch.is_grad_enabled() and x.requires_grad:
        return _MaxPool.apply(x, dim, keepdim)
    return x.amax(dim=dim, keepdim=keepdim)


def gather_points(x: Tensor, idx: Tensor) -> Tensor:
    """x (B, N, C) gathered at idx (B, ...) -> (B, ..., C)."""
    b, _, c = x.shape
    flat = idx.reshape(b, -1, 1).expand(-1, -1, c)
    return torch.gather(x, 1, flat).reshape(*idx.shape, c)


def _check_inputs(points: Tensor, groups: CloudGroups, levels: tuple[GroupLevel, ...]) -> None:
    if points.ndim != 3 or points.shape[-1] != 6:
        raise ValueError(f"expected points (B, N, 6) xyz+rgb, got {tuple(points.shape)}")
    if groups.num_levels != len(levels):
        raise ValueError(f"expected {len(levels)} grouping levels, got {groups.num_levels}")
    for lvl, c, nb in zip(levels, groups.centers, groups.neighbors, strict=True):
        if tuple(c.shape) != (points.shape[0], lvl.num_groups) or tuple(nb.shape) != (
            points.shape[0],
            lvl.num_groups,
            lvl.group_size,
        ):
            raise ValueError(
                f"grouping indices {tuple(c.shape)}/{tuple(nb.shape)} do not match level {lvl} "
                f"for batch {points.shape[0]}; compute them with the encoder's grouping_levels()"
            )


class TransformerBlock(nn.Module):
    """Pre-norm transformer block with explicit attention.

    For the short sequences used here (≤ ~257 tokens) plain matmul attention trains ~3×
    faster on CPU than `scaled_dot_product_attention`'s flash kernel, whose backward
    dominates a step otherwise.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(mlp_ratio * dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim)
        )
        self.drop = nn.Dropout(dropout)

    def attention(self, x: Tensor) -> Tensor:
        """Attention weights (B, heads, T, T) of this block for input tokens x (B, T, dim)."""
        q, k, _ = self._qkv(self.norm1(x))
        return (q @ k.transpose(-1, -2) * q.shape[-1] ** -0.5).softmax(dim=-1)

    def _qkv(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        b, t, d = x.shape
        q, k, v = self.qkv(x).reshape(b, t, 3, self.num_heads, d // self.num_heads).unbind(2)
        return q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)

    def forward(self, x: Tensor) -> Tensor:
        b, t, d = x.shape
        q, k, v = self._qkv(self.norm1(x))
        attn = (q @ k.transpose(-1, -2) * q.shape[-1] ** -0.5).softmax(dim=-1)
        y = (self.drop(attn) @ v).transpose(1, 2).reshape(b, t, d)
        x = x + self.drop(self.proj(y))
        return x + self.drop(self.mlp(self.norm2(x)))


class PointBertEncoder(PointEncoder):
    """Point-BERT-style transformer over FPS + kNN point groups (see `PointBertConfig`)."""

    def __init__(self, config: PointBertConfig) -> None:
        super().__init__()
        self.config = config
        h1, h2, h3 = config.tokenizer_dims
        self.first_mlp = _mlp(6, (h1, h2), last_activation=False)
        self.second_mlp = _mlp(2 * h2, (h3, config.dim), last_activation=False)
        self.pos_embed = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, config.dim))
        self.cls_token = nn.Parameter(torch.zeros(1, 1, config.dim))
        self.cls_pos = nn.Parameter(torch.randn(1, 1, config.dim) * 0.02)
        self.blocks = nn.ModuleList(
            TransformerBlock(config.dim, config.num_heads, config.mlp_ratio, config.dropout)
            for _ in range(config.depth)
        )
        self.norm = nn.LayerNorm(config.dim)
        self.out_dim = 2 * config.dim

    def tokenize(self, points: Tensor, groups: CloudGroups) -> tuple[Tensor, Tensor]:
        """Group tokens (B, G, dim) and group centres (B, G, 3)."""
        _check_inputs(points, groups, self.grouping_levels())
        centers = gather_points(points[..., :3], groups.centers[0])
        nbrs = gather_points(points, groups.neighbors[0])  # (B, G, k, 6)
        local = (nbrs[..., :3] - centers.unsqueeze(2)) / self.config.local_scale_m
        f = self.first_mlp(torch.cat([local, nbrs[..., 3:] - 0.5], dim=-1))
        g = max_pool(f, dim=2, keepdim=True)  # (B, G, 1, h2)
        if torch.is_grad_enabled() and f.requires_grad:
            h = self._second_mlp_split(f, g)
        else:
            h = self.second_mlp(torch.cat([f, g.expand_as(f)], dim=-1))
        return max_pool(h, dim=2), centers

    def _second_mlp_split(self, f: Tensor, g: Tensor) -> Tensor:
        """`second_mlp(cat([f, g expanded]))`, with its first layer W [f; g] + b computed as
        W_f f + (W_g g + b): the pooled half once per group, not once per neighbour. The same
        function in exact arithmetic, half that layer's work and no concatenated copy: a
        training step ~10 % cheaper (one thread, batch 32). Only with autograd on: under bf16
        the two GEMMs round differently from the one, and inference keeps the one-GEMM form
        so that a checkpoint's poses stay what they were."""
        first = self.second_mlp[0]
        h2 = f.shape[-1]
        h = linear(f, first.weight[:, :h2]) + linear(g, first.weight[:, h2:], first.bias)
        for layer in self.second_mlp[1:]:
            h = layer(h)
        return h

    def forward(self, points: Tensor, groups: CloudGroups) -> Tensor:
        tokens, centers = self.tokenize(points, groups)
        b = tokens.shape[0]
        x = torch.cat([self.cls_token.expand(b, -1, -1), tokens], dim=1)
        pos = torch.cat([self.cls_pos.expand(b, -1, -1), self.pos_embed(centers)], dim=1)
        for block in self.blocks:
            x = block(x + pos)
        x = self.norm(x)
        return torch.cat([x[:, 0], max_pool(x[:, 1:], dim=1)], dim=-1)


class PointNetEncoder(PointEncoder):
    """PointNet over an FPS subsample (see `PointNetConfig`)."""

    def __init__(self, config: PointNetConfig) -> None:
        super().__init__()
        self.config = config
        self.mlp = _mlp(6, config.dims)
        self.out_dim = config.dims[-1]

    def forward(self, points: Tensor, groups: CloudGroups) -> Tensor:
        _check_inputs(points, groups, self.grouping_levels())
        p = gather_points(points, groups.centers[0])
        feats = self.mlp(torch.cat([p[..., :3], p[..., 3:] - 0.5], dim=-1))
        return max_pool(feats, dim=1)


class PointNet2SsgEncoder(PointEncoder):
    """PointNet++ single-scale grouping with kNN neighbourhoods (see `PointNet2Config`)."""

    def __init__(self, config: PointNet2Config) -> None:
        super().__init__()
        self.config = config
        in_dim = 3  # rgb at level 0, features afterwards; local xyz is added below
        self.level_mlps = nn.ModuleList()
        for dims in config.mlps:
            self.level_mlps.append(_mlp(in_dim + 3, dims))
            in_dim = dims[-1]
        self.global_mlp = _mlp(in_dim + 3, config.global_dims)
        self.out_dim = config.global_dims[-1]

    def forward(self, points: Tensor, groups: CloudGroups) -> Tensor:
        _check_inputs(points, groups, self.grouping_levels())
        xyz, feats = points[..., :3], points[..., 3:] - 0.5
        for mlp, scale, c_idx, nb_idx in zip(
            self.level_mlps,
            self.config.local_scales_m,
            groups.centers,
            groups.neighbors,
            strict=True,
        ):
            centers = gather_points(xyz, c_idx)
            local = (gather_points(xyz, nb_idx) - centers.unsqueeze(2)) / scale
            f = torch.cat([local, gather_points(feats, nb_idx)], dim=-1)
            xyz, feats = centers, max_pool(mlp(f), dim=2)
        return max_pool(self.global_mlp(torch.cat([xyz, feats], dim=-1)), dim=1)


ENCODER_REGISTRY: Mapping[str, tuple[type, type[PointEncoder]]] = MappingProxyType(
    {
        PointBertConfig.name: (PointBertConfig, PointBertEncoder),
        PointNetConfig.name: (PointNetConfig, PointNetEncoder),
        PointNet2Config.name: (PointNet2Config, PointNet2SsgEncoder),
    }
)


def make_encoder(config: EncoderConfig) -> PointEncoder:
    """Build the registered encoder for `config` (its type selects the encoder)."""
    for config_type, encoder_type in ENCODER_REGISTRY.values():
        if type(config) is config_type:
            return encoder_type(config)
    raise ValueError(f"no encoder registered for {type(config).__name__}")


def encoder_config(name: str, **overrides: Any) -> EncoderConfig:
    """The config of the encoder registered as `name`, with field overrides."""
    if name not in ENCODER_REGISTRY:
        raise ValueError(f"unknown encoder {name!r}; registered: {sorted(ENCODER_REGISTRY)}")
    return ENCODER_REGISTRY[name][0](**overrides)


def encoder_config_to_dict(config: EncoderConfig) -> dict[str, Any]:
    """Plain dict (`name` + fields) of an encoder config, inverse of `encoder_config_from_dict`."""
    return {"name": config.name, **dataclasses.asdict(config)}


def encoder_config_from_dict(data: Mapping[str, Any]) -> EncoderConfig:
    """Rebuild an encoder config from `encoder_config_to_dict` output (lists become tuples)."""
    fields = {k: _to_tuple(v) for k, v in data.items() if k != "name"}
    return encoder_config(data["name"], **fields)


def _to_tuple(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return tuple(_to_tuple(v) for v in value)
    return value
