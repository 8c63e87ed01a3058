"""Visual check of the augmentation: ``python -m n2m_drake.n2m.data.visualize --data DIR
--output check.png``.

Left: one rollout's scene cloud S from above (true colours), its label pose (the base's
footprint and heading), the target, and every candidate viewpoint coloured by its fate (kept,
footprint collision, target out of view, target occluded). Right: a few augmented samples, each
in its own frame F (after the random rotation/translation), with the label pose and the
viewpoint it was rendered from drawn in F — the label must sit where it sits relative to the
scene on the left.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from n2m_drake.cli import run_main
from n2m_drake.n2m.data.augment import (
    KEPT,
    STATUS_NAMES,
    AugmentConfig,
    make_sample,
    sample_viewpoints,
    se2_compose,
    se2_inverse,
    select_viewpoints,
)
from n2m_drake.n2m.data.dataset import VIEW_STREAM
from n2m_drake.n2m.data.render import SceneRenderer
from n2m_drake.n2m.data.rollouts import load_rollout, read_manifest
from n2m_drake.perception.occupancy import Footprint
from n2m_drake.runs import write_figure

STATUS_COLOURS = ("tab:green", "tab:red", "tab:gray", "tab:orange", "tab:purple")


def _draw_pose(ax, pose, colour, label=None, footprint=True) -> None:
    x, y, theta = pose
    if footprint:
        corners = Footprint().corners_W(np.asarray(pose))
        ax.fill(corners[:, 0], corners[:, 1], fill=False, ec=colour, lw=1.5, label=label)
        label = None
    ax.arrow(
        x, y, 0.35 * np.cos(theta), 0.35 * np.sin(theta), width=0.02, color=colour, label=label
    )


def _scatter_cloud(ax, xyz, rgb01, max_points=40000, seed=0) -> None:
    """Top-down scatter: floor points (z < 3 cm) light grey, the rest in their true colours
    with a dark edge, low points first so that table tops cover what is under them."""
    if len(xyz) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(xyz), max_points, replace=False))
        xyz, rgb01 = xyz[keep], rgb01[keep]
    floor = xyz[:, 2] < 0.03
    ax.scatter(xyz[floor, 0], xyz[floor, 1], c="0.85", s=0.3, marker=".", linewidths=0)
    above = np.flatnonzero(~floor)
    above = above[np.argsort(xyz[above, 2])]
    ax.scatter(
        xyz[above, 0],
        xyz[above, 1],
        c=rgb01[above],
        s=3,
        marker="o",
        edgecolors="0.2",
        linewidths=0.1,
    )


def render_check(
    data_dir: str | Path,
    output: str | Path,
    *,
    rollout_index: int | None = None,
    num_samples: int = 6,
    config: AugmentConfig | None = None,
) -> dict:
    """Writes the figure; returns a few numbers about what it shows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    config = config if config is not None else AugmentConfig()
    data_dir = Path(data_dir)
    entries = [e for e in read_manifest(data_dir)["rollouts"] if e["success"]]
    if not entries:
        raise ValueError(f"{data_dir}: no successful rollout to show")
    if rollout_index is not None:
        entries = [e for e in entries if e["index"] == rollout_index]
        if not entries:
            raise ValueError(f"{data_dir}: no successful rollout with index {rollout_index}")
    rollout = load_rollout(data_dir / entries[0]["file"])
    rng = np.random.default_rng([config.seed, rollout.index, VIEW_STREAM])
    candidates = sample_viewpoints(rollout.X_WB, config, rng)
    renderer = SceneRenderer(rollout.cloud.xyz, rollout.camera, config.render)
    views = select_viewpoints(renderer, rollout.cloud.xyz, rollout.p_WTarget, candidates, config)
    rgb01 = rollout.cloud.rgb / 255.0

    fig = plt.figure(figsize=(18, 9))
    grid = fig.add_gridspec(2, 5, width_ratios=[1.6, 1.6, 1, 1, 1])
    ax = fig.add_subplot(grid[:, :2])
    _scatter_cloud(ax, rollout.cloud.xyz, rgb01)
    for code, name in enumerate(STATUS_NAMES):
        sel = views.status == code
        if sel.any():
            c = views.candidates[sel]
            ax.quiver(
                c[:, 0],
                c[:, 1],
                np.cos(c[:, 2]),
                np.sin(c[:, 2]),
                color=STATUS_COLOURS[code],
                scale=40,
                width=0.003,
                label=f"{name} ({int(sel.sum())})",
            )
    _draw_pose(ax, rollout.X_WB, "blue", label="label pose")
    ax.plot(*rollout.p_WTarget[:2], "m*", ms=14, label="target")
    half = config.area_half_size_m + 0.5
    ax.set_xlim(rollout.X_WB[0] - half, rollout.X_WB[0] + half)
    ax.set_ylim(rollout.X_WB[1] - half, rollout.X_WB[1] + half)
    ax.set_aspect("equal")
    ax.set_title(
        f"rollout {rollout.index}: S ({len(rollout.cloud)} pts) and {len(candidates)} "
        "candidate viewpoints (world, top-down)"
    )
    ax.legend(loc="upper left", fontsize=8)

    kept = np.flatnonzero(views.status == KEPT)
    picks = np.linspace(0, len(views.poses_WB) - 1, min(num_samples, len(views.poses_WB)))
    errors = []
    sample_rng = np.random.default_rng([config.seed, rollout.index, 0])
    for n, k in enumerate(np.round(picks).astype(int)):
        sample = make_sample(
            rollout.cloud,
            views.indices[k],
            views.poses_WB[k],
            rollout.X_WB,
            config,
            sample_rng,
            pixels=views.pixels[k],
            camera=rollout.camera,
        )
        errors.append(np.abs(se2_compose(sample.X_WF, sample.label) - rollout.X_WB).max())
        sub = fig.add_subplot(grid[n // 3, 2 + n % 3])
        _scatter_cloud(sub, sample.cloud[:, :3], sample.cloud[:, 3:], seed=n)
        _draw_pose(sub, sample.label, "blue")
        view_F = se2_compose(se2_inverse(sample.X_WF), views.poses_WB[k])
        _draw_pose(sub, view_F, "green")
        sub.set_xlim(sample.label[0] - 3.0, sample.label[0] + 3.0)
        sub.set_ylim(sample.label[1] - 3.0, sample.label[1] + 3.0)
        sub.set_aspect("equal")
        sub.set_title(f"view {k}: label (blue), viewpoint (green)", fontsize=9)
    if len(kept) == 0:
        fig.text(0.7, 0.5, "no viewpoint kept", ha="center")
    fig.tight_layout()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    write_figure(output, fig, dpi=110)
    plt.close(fig)
    return {
        "rollout": rollout.index,
        "status_counts": views.counts(),
        "label_round_trip_max_error": float(max(errors)) if errors else None,
        "output": str(output),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.n2m.data.visualize",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--data", type=Path, required=True, help="rollout directory")
    parser.add_argument("--output", type=Path, required=True, help="PNG to write")
    parser.add_argument("--rollout", type=int, default=None, help="rollout index (default: first)")
    parser.add_argument("--num_samples", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    info = render_check(
        args.data,
        args.output,
        rollout_index=args.rollout,
        num_samples=args.num_samples,
        config=AugmentConfig(seed=args.seed),
    )
    print(info)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
