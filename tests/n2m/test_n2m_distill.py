"""Distilling an N2M ensemble: the matched KL, the teacher's averaged mixture, the loss term,
the checks on a teacher, and a training run that is pulled towards its teacher."""

import dataclasses

import numpy as np
import pytest
import torch
from test_n2m_train import SMALL, small_config
from torch.distributions import MultivariateNormal, kl_divergence

from n2m_drake.cli import UserError
from n2m_drake.n2m import train as train_module
from n2m_drake.n2m.batches import collate, to_batch
from n2m_drake.n2m.data.augment import AugmentConfig
from n2m_drake.n2m.data.dataset import N2MDataset
from n2m_drake.n2m.distill import Teacher, ensemble_mixture, load_teacher, matched_kl
from n2m_drake.n2m.encoders import PointNetConfig
from n2m_drake.n2m.gmm import GMMHeadConfig, GMMParams
from n2m_drake.n2m.losses import LossConfig, n2m_loss
from n2m_drake.n2m.model import ModelConfig, build_model, load_checkpoint, save_checkpoint
from n2m_drake.n2m.train_config import parse_args


def _mixture(seed: int, batch: int = 3, k: int = 1) -> GMMParams:
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(batch, k, 3, 3, generator=g) * 0.3
    S = 0.5 * (a + a.transpose(-1, -2)) - 3 * torch.eye(3)
    means = 0.3 * torch.randn(batch, k, 3, generator=g)
    logits = torch.randn(batch, k, generator=g)
    return GMMParams(torch.log_softmax(logits, -1), means, S)


def test_matched_kl_of_one_component_is_the_gaussians_kl():
    student, teacher = _mixture(0), _mixture(1)
    expected = kl_divergence(
        MultivariateNormal(teacher.means[:, 0], teacher.covariances()[:, 0]),
        MultivariateNormal(student.means[:, 0], student.covariances()[:, 0]),
    )
    torch.testing.assert_close(matched_kl(student, teacher), expected, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(matched_kl(teacher, teacher), torch.zeros(3), atol=1e-4, rtol=0)


def test_matched_kl_pairs_components_by_their_means_and_wraps_theta():
    teacher = _mixture(2, k=2)
    teacher.means[:, 1, :2] += 2.0  # the two modes far apart
    swapped = GMMParams(
        teacher.log_weights.flip(1), teacher.means.flip(1), teacher.S.flip(1), False
    )
    torch.testing.assert_close(matched_kl(swapped, teacher), torch.zeros(3), atol=1e-4, rtol=0)
    turned = GMMParams(
        teacher.log_weights, teacher.means + torch.tensor([0.0, 0.0, 2 * np.pi]), teacher.S
    )
    torch.testing.assert_close(matched_kl(turned, teacher), torch.zeros(3), atol=1e-3, rtol=0)
    # A moved student is penalised by the weight-averaged Gaussian terms plus the weights' KL.
    moved = GMMParams(teacher.log_weights, teacher.means + 0.05, teacher.S)
    assert (matched_kl(moved, teacher) > 0.01).all()
    with pytest.raises(ValueError, match="differ in shape"):
        matched_kl(_mixture(0, k=1), teacher)


def test_matched_kl_trains_the_student_only():
    teacher = _mixture(3)
    means = torch.zeros_like(teacher.means, requires_grad=True)
    S = teacher.S.clone().requires_grad_(True)
    student = GMMParams(teacher.log_weights, means, S)
    matched_kl(student, teacher).sum().backward()
    assert means.grad.abs().sum() > 0 and S.grad is not None
    assert not teacher.means.requires_grad


def test_the_teacher_averages_its_members_as_the_inference_ensemble_does():
    a = _mixture(4, batch=2, k=2)
    a.means[:, 1, :2] += 2.0
    b = GMMParams(a.log_weights.flip(1), a.means.flip(1) + 0.1, a.S.flip(1))  # swapped, moved
    averaged = ensemble_mixture([a, b])
    torch.testing.assert_close(averaged.means, a.means + 0.05)
    for item in range(2):  # the same as inference's average over a batch of the members
        one = GMMParams.concatenate(
            [GMMParams(p.log_weights[item : item + 1], p.means[item : item + 1],
                       p.S[item : item + 1]) for p in (a, b)]
        ).aligned_to_first().average_over_batch()  # fmt: skip
        torch.testing.assert_close(averaged.means[item : item + 1], one.means)
    torch.testing.assert_close(ensemble_mixture([a]).means, a.means)
    with pytest.raises(ValueError, match="at least one"):
        ensemble_mixture([])


def test_the_distillation_coefficient_adds_its_term_and_needs_a_teacher():
    params, teacher = _mixture(5), _mixture(6)
    poses = torch.zeros(3, 3)
    base, terms = n2m_loss(params, poses, LossConfig(), teacher=teacher)
    assert "distillation" in terms and terms["distillation"] > 0.1
    total, _ = n2m_loss(params, poses, LossConfig(distillation=2.0), teacher=teacher)
    torch.testing.assert_close(total, base + 2.0 * terms["distillation"])
    with pytest.raises(ValueError, match="needs the teacher's mixture"):
        n2m_loss(params, poses, LossConfig(distillation=1.0))


AUGMENT = AugmentConfig(num_viewpoints=12, num_points=1024)


def _teacher_checkpoint(path, task="synthetic", model_config=SMALL, augment=AUGMENT):
    """A teacher whose mixture sits at one pose whatever it sees (far from every label)."""
    model = build_model(model_config, seed=7)
    model.head.initialize_from_poses(np.array([[1.5, -1.0, 1.0]] * 4))
    save_checkpoint(
        path, model, model_config, {"task": task, "augment": dataclasses.asdict(augment)}
    )
    return path


def test_a_teacher_must_read_the_students_input(tmp_path):
    student = build_model(SMALL)
    augment = dataclasses.asdict(AUGMENT)
    good = _teacher_checkpoint(tmp_path / "good.pt")
    assert isinstance(load_teacher([good], "synthetic", augment, student), Teacher)
    with pytest.raises(ValueError, match="task is 'pick'"):
        load_teacher([_teacher_checkpoint(tmp_path / "t.pt", task="pick")], "synthetic",
                     augment, student)  # fmt: skip
    points = dataclasses.replace(AUGMENT, num_points=2048)
    with pytest.raises(ValueError, match="num_points is 2048"):
        load_teacher([_teacher_checkpoint(tmp_path / "p.pt", augment=points)], "synthetic",
                     augment, student)  # fmt: skip
    grouped = ModelConfig(
        encoder=PointNetConfig(num_points=128, dims=(32, 64)), head=GMMHeadConfig(hidden_dims=(64,))
    )
    with pytest.raises(ValueError, match="grouping"):
        load_teacher([_teacher_checkpoint(tmp_path / "g.pt", model_config=grouped)], "synthetic",
                     augment, student)  # fmt: skip
    with pytest.raises(ValueError, match="twice"):
        load_teacher([good, good], "synthetic", augment, student)


def test_teachers_and_the_distillation_weight_go_together(tmp_path):
    with pytest.raises(ValueError, match="go together"):
        small_config(tmp_path, teachers=("a.pt",))
    with pytest.raises(ValueError, match="go together"):
        small_config(tmp_path, loss=LossConfig(distillation=1.0))
    with pytest.raises(SystemExit):
        parse_args(["--task", "pick", "--data", "d", "--distillation", "2"])
    args = parse_args(["--task", "pick", "--data", "d", "--teacher", "a.pt", "b.pt"])
    assert args.teacher == ["a.pt", "b.pt"] and args.distillation is None


def _gap_to_teacher(run_dir, config, teacher_path) -> float:
    """Mean matched KL from the teacher to the run's last weights on the validation items."""
    student = load_checkpoint(run_dir / "checkpoint_last.pt").model.eval()
    teacher = load_checkpoint(teacher_path).model.eval()
    val = N2MDataset(config.data, split="val", config=config.augment, lenient=True)
    batch = to_batch(collate([val[i] for i in range(len(val))], student.grouping_levels()))
    with torch.no_grad():
        return float(
            matched_kl(
                student(batch.points, batch.groups), teacher(batch.points, batch.groups)
            ).mean()
        )


def test_a_distilled_run_is_pulled_towards_its_teacher(tmp_path, rollout_factory):
    data = tmp_path / "data"
    rollout_factory(data, 5)
    teacher = _teacher_checkpoint(tmp_path / "teacher.pt")
    gaps = {}
    for name, extra in {
        "alone": {},
        "distilled": {"teachers": (str(teacher),), "loss": LossConfig(distillation=5.0)},
    }.items():
        config = small_config(data, epochs=4, **extra)
        run_dir = tmp_path / "runs" / name / "run"
        metrics = train_module.train(config, run_dir, progress=False)
        assert (metrics["history"][-1]["train_distillation"] is None) == (name == "alone")
        gaps[name] = _gap_to_teacher(run_dir, config, teacher)
    assert gaps["distilled"] < 0.5 * gaps["alone"], gaps
    # A teacher that does not fit is the user's error, before any work.
    rollout_factory(tmp_path / "pick", 4, task="pick")
    with pytest.raises(UserError, match="task is 'synthetic'"):
        train_module.main(
            ["--task", "pick", "--data", str(tmp_path / "pick"),
             "--output_dir", str(tmp_path / "o"), "--num_components", "1", "--debug",
             "--teacher", str(teacher)]
        )  # fmt: skip
