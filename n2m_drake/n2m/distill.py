"""Distilling a test-time N2M ensemble into one network (`n2m.train --teacher A B …`).

An ensemble (`N2MInference` with several checkpoints, `n2m.ensemble`) averages its members'
mixtures, aligned component by component, and that average moves less when the capture moves
than any member's: on 24 unseen pick scenes the capture shift of three checkpoints averaged
was 0.034 m against 0.038–0.048 m alone (`artifacts/checkpoints/ensembles/`). It costs one
forward pass per member at run time. Distillation moves that cost to training: the teacher is
the same ensemble, run on each training batch (the student's own points and grouping, no
gradient), and the student is pulled towards the teacher's averaged mixture by

    KL_match(T ‖ S) = KL(w_T ‖ w_S) + Σ_k w_T,k · KL(N(μ_T,k, Σ_T,k) ‖ N(μ_S,π(k), Σ_S,π(k)))

with π the assignment of the student's components to the teacher's of least total squared
distance between means (the alignment the ensemble's average uses). This is the matched upper
bound on the KL divergence of the two mixtures (Hershey & Olsen 2007), exact for K = 1, in
closed form (no sampling noise): with Σ = expm(S), Σ⁻¹ = expm(−S) and log det Σ = tr S,

    KL(N_T ‖ N_S) = ½ [tr(Σ_S⁻¹ Σ_T) + dᵀ Σ_S⁻¹ d − 3 + tr S_S − tr S_T],  d = μ_T − μ_S

(θ of d wrapped). The teacher sees one point draw per item, a fresh one each time the item is
drawn, so the student also learns the teacher's average over draws, which at run time costs
another forward pass per draw.

Measured (session 22, AMD EPYC, pick): the three checkpoints above as the teacher, the
student trained on `pick_de250`'s collection with `pick_de250`'s recipe. The teacher's
forward passes took ~0.2 s of each ~0.4 s step (a run twice as long). On the 24 unseen
`pick_s7` scenes the student's capture shift was 0.036 m at α = 1, 0.0315 m at α = 5 and
0.031 m at α = 20, the same recipe without a teacher 0.040 m, the teacher itself 0.034 m at
one draw and 0.029 m at eight (`artifacts/checkpoints/ensembles/`, candidates
`pick_distill_a*`): the student is steadier than its teacher at one draw, as if it had
learnt the teacher's average over draws, and α beyond ~5 adds little.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from n2m_drake.n2m.ensemble import input_signature, load_ensemble, signature
from n2m_drake.n2m.gmm import POSE_DIM, GMMParams, wrap_angle
from n2m_drake.n2m.grouping import CloudGroups
from n2m_drake.n2m.model import N2MNet


def _item(params: GMMParams, b: int) -> GMMParams:
    return GMMParams(
        params.log_weights[b : b + 1], params.means[b : b + 1], params.S[b : b + 1],
        params.wrap_copies,
    )  # fmt: skip


def ensemble_mixture(outputs: Sequence[GMMParams]) -> GMMParams:
    """Item by item, the members' mixtures of a batch (each (B, K)) averaged as
    `N2MInference` averages an ensemble's: aligned to the first member, then component-wise
    (`GMMParams.aligned_to_first`, `average_over_batch`). No gradient."""
    if not outputs:
        raise ValueError("ensemble_mixture needs at least one member's output")
    if len(outputs) == 1:
        return outputs[0].detach()
    return GMMParams.concatenate(
        [
            GMMParams.concatenate([_item(o, b) for o in outputs])
            .aligned_to_first()
            .average_over_batch()
            for b in range(outputs[0].batch_size)
        ]
    )


def _student_order(student: GMMParams, teacher: GMMParams) -> Tensor:
    """(B, K): for each teacher component, the student component matched to it."""
    if teacher.num_components == 1:
        return torch.zeros(teacher.batch_size, 1, dtype=torch.int64)
    with torch.no_grad():
        d = teacher.means.float()[:, :, None, :] - student.means.detach().float()[:, None, :, :]
        d = torch.cat([d[..., :2], wrap_angle(d[..., 2:])], dim=-1)
        cost = (d**2).sum(-1).cpu().numpy()  # (B, K teacher, K student)
    perm = np.stack([linear_sum_assignment(c)[1] for c in cost])
    return torch.as_tensor(perm, dtype=torch.int64)


def matched_kl(student: GMMParams, teacher: GMMParams) -> Tensor:
    """(B,) KL_match(teacher ‖ student) (module docstring), differentiable in the student,
    in fp32 with autocast disabled."""
    if (student.batch_size, student.num_components) != (teacher.batch_size, teacher.num_components):
        raise ValueError(
            f"matched_kl: student {student.batch_size}×{student.num_components} and teacher "
            f"{teacher.batch_size}×{teacher.num_components} mixtures differ in shape"
        )
    with torch.autocast(device_type=student.means.device.type, enabled=False):
        order = _student_order(student, teacher)
        rows = torch.arange(student.batch_size)[:, None]
        log_w_s = student.log_weights.float()[rows, order]
        mu_s = student.means.float()[rows, order]
        S_s = student.S.float()[rows, order]
        log_w_t = teacher.log_weights.float().detach()
        mu_t = teacher.means.float().detach()
        S_t = teacher.S.float().detach()
        precision_s = torch.linalg.matrix_exp(-S_s)
        cov_t = torch.linalg.matrix_exp(S_t)
        d = mu_t - mu_s
        d = torch.cat([d[..., :2], wrap_angle(d[..., 2:])], dim=-1)
        trace = (precision_s * cov_t.transpose(-1, -2)).sum((-1, -2))
        quad = (d.unsqueeze(-2) @ precision_s @ d.unsqueeze(-1)).squeeze(-1).squeeze(-1)
        log_det = torch.diagonal(S_s, dim1=-2, dim2=-1).sum(-1) - torch.diagonal(
            S_t, dim1=-2, dim2=-1
        ).sum(-1)
        gaussians = 0.5 * (trace + quad - POSE_DIM + log_det)  # (B, K)
        w_t = log_w_t.exp()
        weights = (w_t * (log_w_t - log_w_s)).sum(-1)
        return weights + (w_t * gaussians).sum(-1)


class Teacher:
    """The ensemble a student is distilled from: its members' averaged mixture for a batch
    (`ensemble_mixture`), computed without gradient under the caller's autocast."""

    def __init__(self, members: Sequence[N2MNet]) -> None:
        if not members:
            raise ValueError("a Teacher needs at least one member")
        self.members = [m.eval() for m in members]
        for member in self.members:
            member.requires_grad_(False)

    def __call__(self, points: Tensor, groups: CloudGroups) -> GMMParams:
        with torch.no_grad():
            return ensemble_mixture([m(points, groups) for m in self.members])


def load_teacher(
    paths: Sequence[str | os.PathLike],
    task: str,
    augment: dict,
    student: N2MNet,
) -> Teacher:
    """The checkpoints at `paths` as a Teacher for `student`, trained for `task` on inputs made
    with `augment` (an `AugmentConfig` as a dict). Raises ValueError, naming the first
    difference, when the members do not fit together (`load_ensemble`) or differ from the
    student in task, input settings, grouping or mixture shape: the teacher runs on the
    student's own batches, so it must read them as it was trained to."""
    members = load_ensemble(paths)
    theirs = input_signature(members[0])
    ours = signature(task, augment, student)
    for key, value in theirs.items():
        if ours[key] != value:
            raise ValueError(
                f"--teacher {paths[0]}: its {key} is {value!r}, the student's {ours[key]!r}; "
                "a teacher must share the student's task, input settings, grouping and "
                "mixture shape"
            )
    return Teacher([m.model for m in members])
