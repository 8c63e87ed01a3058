"""Batches of N2M items and their validation, shared by training and pretraining.

``collate`` stacks dataset items and computes their FPS + kNN grouping (in a DataLoader
worker); ``to_batch`` turns that into the model's input; ``validate`` measures the mean NLL and
the nearest-mode errors over a loader; ``validation_items`` fixes the validation subset by the
split seed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Subset

from n2m_drake.cpu import native_bf16
from n2m_drake.n2m.data.dataset import N2MDataset
from n2m_drake.n2m.fitting import Batch
from n2m_drake.n2m.gmm import GMMParams
from n2m_drake.n2m.grouping import FpsConfig, GroupLevel, group_batch
from n2m_drake.n2m.losses import view_pair_gaps_m
from n2m_drake.n2m.model import N2MNet

VAL_SUBSET_STREAM = 31  # seeds the validation subset, with the split seed


def collate(
    items: list[dict], levels: tuple[GroupLevel, ...], fps: FpsConfig | None = None
) -> dict[str, Any]:
    """Stack dataset items and compute their grouping (numpy, in the loader's worker)."""
    clouds = torch.stack([item["cloud"] for item in items])
    return {
        "points": clouds,
        "groups": group_batch([c.numpy() for c in clouds], levels, fps or FpsConfig()),
        "poses": torch.stack([item["label"] for item in items]),
        "rollout": torch.as_tensor([int(item["rollout"]) for item in items]),
    }


def to_batch(collated: dict[str, Any]) -> Batch:
    return Batch(
        points=collated["points"],
        groups=collated["groups"].to_torch(),
        poses=collated["poses"],
        rollouts=collated.get("rollout"),
    )


def mode_errors(params: GMMParams, poses: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and |θ| (rad) error of the nearest mode mean to each label pose."""
    d = params.residuals(poses)  # (B, K, 3), θ wrapped
    pos = torch.linalg.norm(d[..., :2], dim=-1)
    nearest = pos.argmin(dim=-1)
    rows = torch.arange(len(poses))
    return pos[rows, nearest].numpy(), d[rows, nearest, 2].abs().numpy()


@torch.inference_mode()
def validate(model: N2MNet, loader, bf16: bool | None = None) -> dict[str, float]:
    """Mean NLL and nearest-mode errors over `loader` (empty loader: NaNs), and, where batches
    hold several views of a rollout, the median gap between their modes in the label's frame
    (`val_view_gap_m`, `losses.view_pair_gaps_m`); `bf16` None: where the CPU runs it
    natively."""
    bf16 = native_bf16() if bf16 is None else bf16
    model.eval()
    nll, pos, yaw, gaps = [], [], [], []
    for collated in loader:
        batch = to_batch(collated)
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            params = model(batch.points, batch.groups)
        nll.append(params.nll(batch.poses).numpy())
        p, y = mode_errors(params, batch.poses)
        pos.append(p)
        yaw.append(y)
        if batch.rollouts is not None:
            gaps.append(view_pair_gaps_m(params, batch.poses.float(), batch.rollouts).numpy())
    model.train()
    if not nll:
        return {
            "val_nll": math.nan,
            "val_pos_err_m": math.nan,
            "val_yaw_err_deg": math.nan,
            "val_view_gap_m": math.nan,
        }
    gaps = np.concatenate(gaps) if gaps else np.zeros(0)
    return {
        "val_view_gap_m": float(np.median(gaps)) if len(gaps) else math.nan,
        "val_nll": float(np.concatenate(nll).mean()),
        "val_pos_err_m": float(np.median(np.concatenate(pos))),
        "val_yaw_err_deg": float(np.degrees(np.median(np.concatenate(yaw)))),
        "val_items": int(sum(len(x) for x in nll)),
    }


def validation_items(val_ds: N2MDataset, max_items: int | None, split_seed: int) -> Dataset:
    """`val_ds`, or a seeded subset of `max_items` of its items (in index order) that depends
    only on the split seed: runs that differ in their seed validate on the same items."""
    if max_items is None or len(val_ds) <= max_items:
        return val_ds
    rng = np.random.default_rng([split_seed, VAL_SUBSET_STREAM])
    keep = rng.choice(len(val_ds), max_items, replace=False)
    return Subset(val_ds, sorted(int(i) for i in keep))


def owned(collated: dict[str, Any]) -> dict[str, Any]:
    """A collated batch whose tensors live in this process's own memory."""
    return {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in collated.items()}
