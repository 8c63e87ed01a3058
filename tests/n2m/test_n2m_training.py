"""The fit loop and the synthetic bimodal problem (tiny budgets)."""

import dataclasses
import itertools
import math

import numpy as np
import torch

from n2m_drake.n2m.encoders import PointBertConfig
from n2m_drake.n2m.fitting import TrainConfig, fit, lr_factor
from n2m_drake.n2m.gmm import GMMHeadConfig
from n2m_drake.n2m.losses import LossConfig, n2m_loss
from n2m_drake.n2m.model import ModelConfig, build_model
from n2m_drake.n2m.synthetic import (
    SyntheticConfig,
    iterate_batches,
    make_dataset,
    mode_errors,
    mode_poses_O,
    true_modes_R,
)

DATA = SyntheticConfig(num_points=512)
TINY = ModelConfig(
    encoder=PointBertConfig(
        num_groups=16, group_size=16, dim=32, depth=1, num_heads=2, tokenizer_dims=(16, 32, 32)
    ),
    head=GMMHeadConfig(num_components=2, hidden_dims=(64,)),
)


def test_scenes_are_seeded_and_labels_lie_on_the_modes():
    a = make_dataset(20, (), seed=5, config=DATA)
    b = make_dataset(20, (), seed=5, config=DATA)
    np.testing.assert_array_equal(a.points, b.points)
    assert a.points.shape == (20, 512, 6) and a.points.dtype == np.float32
    assert a.points[..., 3:].min() >= 0 and a.points[..., 3:].max() <= 1
    truth = true_modes_R(a.object_poses, DATA)
    d = a.poses[:, None] - truth
    d[..., 2] = np.arctan2(np.sin(d[..., 2]), np.cos(d[..., 2]))
    # Every label is within 5σ of one of the two modes (noise in the object frame).
    z = np.abs(d) / (np.asarray(DATA.label_std) * [1.0, 1.0, 1.0])
    assert np.all(np.min(np.max(z, axis=-1), axis=1) < 5.0)
    # Modes face the object.
    m = mode_poses_O(DATA)
    np.testing.assert_allclose(m[:, 2], np.arctan2(-m[:, 1], -m[:, 0]))


def test_mode_errors_match_components_to_modes():
    truth = np.array([[[1.0, 0.3, 0.2], [1.0, -0.3, -0.2]]])
    swapped = truth[:, ::-1] + np.array([0.03, 0.0, math.radians(2)])
    e = mode_errors(swapped, np.array([[0.3, 0.7]]), truth, np.array([0.65, 0.35]))
    assert abs(e["position_error_m_mean"] - 0.03) < 1e-9
    assert abs(e["theta_error_deg_mean"] - 2.0) < 1e-9
    assert abs(e["weight_error_mean"] - 0.05) < 1e-9


def test_lr_schedule_warms_up_then_decays():
    cfg = TrainConfig(lr=1.0, warmup_steps=10, max_steps=100, min_lr_ratio=0.1)
    assert abs(lr_factor(0, 0.0, cfg) - 0.1) < 1e-9 and lr_factor(9, 0.0, cfg) == 1.0
    assert abs(lr_factor(50, 0.5, cfg) - 0.55) < 1e-9
    assert abs(lr_factor(99, 1.0, cfg) - 0.1) < 1e-9


def _tiny_run(train_cfg: TrainConfig, steps: int):
    model = build_model(TINY, seed=0)
    train = make_dataset(32, model.grouping_levels(), seed=0, config=DATA)
    model.head.initialize_from_poses(train.poses)
    batches = itertools.islice(iterate_batches(train, 8, seed=0, config=DATA), steps)
    return fit(model, batches, LossConfig(), train_cfg)


def test_fit_is_deterministic_and_a_time_cap_shortens_the_schedule():
    cfg = TrainConfig(lr=3e-3, warmup_steps=3, max_steps=15)
    a, b = _tiny_run(cfg, 15), _tiny_run(dataclasses.replace(cfg, max_time_s=1e6), 15)
    assert [h["loss"] for h in a.history] == [h["loss"] for h in b.history]
    assert a.scheduled_steps == b.scheduled_steps == 15
    # A cap far below max_steps' duration: the schedule is cut to fit, and still anneals.
    # The cap leaves room for the 11-step rate probe even on a loaded 2-core machine (a step
    # took ~0.2 s there); the hard limit still holds.
    capped = _tiny_run(
        TrainConfig(lr=3e-3, warmup_steps=3, max_steps=100_000, max_time_s=8.0), 10**6
    )
    assert 11 <= capped.scheduled_steps < 100_000 and capped.seconds < 16.0
    if capped.steps == capped.scheduled_steps:  # not stopped by the hard limit first
        assert capped.history[-1]["progress"] > 0.9


def test_tiny_training_run_reduces_the_loss():
    model = build_model(TINY, seed=0)
    levels = model.grouping_levels()
    train = make_dataset(64, levels, seed=0, config=DATA)
    held_out = next(iterate_batches(make_dataset(32, levels, seed=1, config=DATA), 32, seed=0))

    def held_out_nll() -> float:
        model.eval()
        with torch.no_grad():
            return float(
                n2m_loss(model(held_out.points, held_out.groups), held_out.poses)[1]["nll"]
            )

    before = held_out_nll()
    train_cfg = TrainConfig(lr=3e-3, warmup_steps=5, max_steps=40)
    batches = itertools.islice(iterate_batches(train, 16, seed=0, config=DATA), 40)
    result = fit(model, batches, LossConfig(), train_cfg)
    after = held_out_nll()
    assert result.steps == 40 and result.skipped_steps == 0
    assert all(math.isfinite(h["loss"]) for h in result.history)
    assert after < before - 5.0, (before, after)
