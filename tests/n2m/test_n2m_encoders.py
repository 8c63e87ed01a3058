"""Every registered encoder: config round trip, forward shapes, grouping validation."""

import numpy as np
import pytest
import torch

from n2m_drake.n2m.encoders import (
    ENCODER_REGISTRY,
    encoder_config,
    encoder_config_from_dict,
    encoder_config_to_dict,
    gather_points,
    make_encoder,
    max_pool,
)
from n2m_drake.n2m.grouping import group_batch

# Small sizes keep the parametrized forward passes fast; the defaults are checked too.
SMALL = {
    "point_bert": {"num_groups": 16, "group_size": 8, "dim": 32, "depth": 1, "num_heads": 2},
    "pointnet": {"num_points": 64, "dims": (16, 32)},
    "pointnet2_ssg": {
        "levels": ((32, 8), (8, 4)),
        "mlps": ((16, 32), (32, 48)),
        "global_dims": (40,),
    },
}


def _clouds(b: int, n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [
        np.concatenate([rng.uniform(-1, 2, (n, 3)), rng.uniform(0, 1, (n, 3))], 1).astype(
            np.float32
        )
        for _ in range(b)
    ]


def test_registry_lists_the_three_encoders():
    assert set(ENCODER_REGISTRY) == {"point_bert", "pointnet", "pointnet2_ssg"}
    assert set(SMALL) == set(ENCODER_REGISTRY)


@pytest.mark.parametrize("name", sorted(ENCODER_REGISTRY))
def test_forward_shapes(name):
    cfg = encoder_config(name, **SMALL[name])
    torch.manual_seed(0)
    enc = make_encoder(cfg)
    clouds = _clouds(3, 600)
    groups = group_batch(clouds, cfg.grouping_levels()).to_torch()
    points = torch.from_numpy(np.stack(clouds))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = enc(points, groups)
    assert out.shape == (3, enc.out_dim)
    assert torch.all(torch.isfinite(out.float()))
    out.float().sum().backward()
    assert all(p.grad is not None for p in enc.parameters() if p.requires_grad)
    # Batch-independence: a sample's feature does not depend on the rest of its batch.
    enc.eval()
    with torch.no_grad():
        one = groups.index(slice(1, 2))
        torch.testing.assert_close(
            enc(points[1:2], one), enc(points, groups)[1:2], atol=1e-4, rtol=1e-4
        )


@pytest.mark.parametrize("name", sorted(ENCODER_REGISTRY))
def test_default_size_forward(name):
    cfg = encoder_config(name)
    enc = make_encoder(cfg).eval()
    clouds = _clouds(1, 2048)
    groups = group_batch(clouds, cfg.grouping_levels()).to_torch()
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = enc(torch.from_numpy(np.stack(clouds)), groups)
    assert out.shape == (1, enc.out_dim) and torch.all(torch.isfinite(out.float()))


@pytest.mark.parametrize("name", sorted(ENCODER_REGISTRY))
def test_config_round_trip(name):
    cfg = encoder_config(name, **SMALL[name])
    assert encoder_config_from_dict(encoder_config_to_dict(cfg)) == cfg


def test_bad_inputs_fail_clearly():
    cfg = encoder_config("point_bert", **SMALL["point_bert"])
    enc = make_encoder(cfg)
    clouds = _clouds(2, 200)
    groups = group_batch(clouds, cfg.grouping_levels()).to_torch()
    points = torch.from_numpy(np.stack(clouds))
    with pytest.raises(ValueError, match="grouping_levels"):
        enc(points[:1], groups)
    with pytest.raises(ValueError, match=r"\(B, N, 6\)"):
        enc(points[..., :3], groups)
    with pytest.raises(ValueError, match="unknown encoder"):
        encoder_config("dgcnn")


def test_max_pool_has_amax_values_and_gradient_ties_split_evenly():
    # Ties on purpose: bf16 activations tie in ~1 % of pooled pairs.
    x = torch.tensor([[[3.0, 3.0], [3.0, 2.0], [3.0, -1.0], [0.0, 2.0]]])  # (1, 4, 2), pool dim 1
    w = torch.tensor([[2.0, -5.0]])
    for keepdim in (False, True):
        ours = x.clone().requires_grad_(True)
        ref = x.clone().requires_grad_(True)
        y, y_ref = max_pool(ours, dim=1, keepdim=keepdim), ref.amax(dim=1, keepdim=keepdim)
        assert torch.equal(y, y_ref)
        (y * (w if not keepdim else w[:, None])).sum().backward()
        (y_ref * (w if not keepdim else w[:, None])).sum().backward()
        torch.testing.assert_close(ours.grad, ref.grad, rtol=0, atol=0)
        # column 0: three tied maxima share the 2.0; column 1: the single maximum takes -5
        assert ours.grad[0, :, 0].tolist() == pytest.approx([2 / 3, 2 / 3, 2 / 3, 0.0])
        assert ours.grad[0, :, 1].tolist() == [-5.0, 0.0, 0.0, 0.0]
    with torch.no_grad():  # no autograd: plain amax
        assert torch.equal(max_pool(x, dim=1), x.amax(dim=1))
    # More than 255 tied copies (a small cloud drawn with repeats): counted without overflow.
    many = torch.zeros(1, 300, 2, requires_grad=True)
    max_pool(many, dim=1).sum().backward()
    torch.testing.assert_close(many.grad, torch.full((1, 300, 2), 1 / 300))


def _small_point_bert(seed: int):
    """A small Point-BERT encoder (eval mode, seeded weights), 2 clouds and their groups."""
    cfg = encoder_config("point_bert", **SMALL["point_bert"])
    torch.manual_seed(seed)
    enc = make_encoder(cfg).eval()
    clouds = _clouds(2, 300)
    groups = group_batch(clouds, cfg.grouping_levels()).to_torch()
    return cfg, enc, torch.from_numpy(np.stack(clouds)), groups


def test_point_bert_training_form_is_the_inference_function():
    """With autograd on, the tokenizer's second MLP takes the pooled features once per group
    (a split first layer); it must compute the one-GEMM inference form's function and give
    that function's gradient."""
    cfg, enc, points, groups = _small_point_bert(seed=0)
    with torch.no_grad():
        inference = enc(points, groups)
    torch.testing.assert_close(enc(points, groups), inference, rtol=1e-5, atol=1e-5)
    # In float64 the two forms agree to rounding, values and gradients (f, W, b).
    enc64 = make_encoder(cfg).double()
    enc64.load_state_dict(enc.state_dict())
    first = enc64.second_mlp[0]
    f = torch.randn(2, 3, 4, first.weight.shape[1] // 2, dtype=torch.float64, requires_grad=True)
    wrt = (f, first.weight, first.bias)

    def grads(out):
        return torch.autograd.grad(out.square().sum(), wrt, retain_graph=True)

    g = f.amax(dim=2, keepdim=True)
    split = enc64._second_mlp_split(f, g)
    concatenated = enc64.second_mlp(torch.cat([f, g.expand_as(f)], dim=-1))
    torch.testing.assert_close(split, concatenated, rtol=1e-12, atol=1e-12)
    for a, b in zip(grads(split), grads(concatenated), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_point_bert_inference_is_the_one_gemm_form_bit_for_bit():
    """Shipped checkpoints' poses depend on it: under inference mode and bf16 autocast the
    tokenizer is exactly second_mlp(cat([f, pooled f])) then amax, as it was trained and shipped."""
    cfg, enc, points, groups = _small_point_bert(seed=1)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        tokens, _ = enc.tokenize(points, groups)
        centers = gather_points(points[..., :3], groups.centers[0])
        nbrs = gather_points(points, groups.neighbors[0])
        local = (nbrs[..., :3] - centers.unsqueeze(2)) / cfg.local_scale_m
        f = enc.first_mlp(torch.cat([local, nbrs[..., 3:] - 0.5], dim=-1))
        g = f.amax(dim=2, keepdim=True).expand_as(f)
        expected = enc.second_mlp(torch.cat([f, g], dim=-1)).amax(dim=2)
    assert tokens.dtype == torch.bfloat16 and torch.equal(tokens, expected)
