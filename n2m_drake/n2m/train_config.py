"""What an N2M training run depends on: `RunConfig` (stored as the run's ``config.json``) and
its command line (`parse_args`, `config_from_args`), used by `n2m_drake.n2m.train`."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from n2m_drake.cli import (
    DefaultsHelpFormatter,
    UserError,
    nonneg_float,
    nonneg_int,
    positive_float,
    positive_int,
)
from n2m_drake.n2m.data.augment import VIEW_SOURCES, AugmentConfig
from n2m_drake.n2m.data.render import RenderParams
from n2m_drake.n2m.encoders import ENCODER_REGISTRY, encoder_config
from n2m_drake.n2m.fitting import TrainConfig
from n2m_drake.n2m.gmm import GMMHeadConfig
from n2m_drake.n2m.losses import LossConfig
from n2m_drake.n2m.model import ModelConfig
from n2m_drake.tasks import make_task, task_names

# config.json also records the CPU the run trained on (model, torch capability, precision).
MACHINE_KEY = "machine"
# Sized for ~20 training rollouts x ~100 kept views (~2k items per epoch) at ~40 ms per batch
# item end to end on 2 cores (render + augment + grouping in the worker, bf16 step in the main
# process); the budget shortens the plan when the data set is larger or the machine is shared.
DEFAULT_EPOCHS = 30
ROTATION_NOTE = """The CLI's sample transform defaults to ±30° / 0.3 m instead of the paper's
±180° / 1 m: inference always runs in the robot's own frame (the transform is the identity
there), the viewpoint augmentation already varies the view by ±60° / ±2 m, and at our budget
(~25k samples) the fully rotated problem was not learned. Pick, 16 rollouts, 12-minute budget,
held out (`n2m.evaluate`): at ±180° / 1 m the chosen pose was 0.20 m / 33° from the nearest
success (the yaw no better than not moving); at ±30° / 0.3 m, 0.07 m / 9.5°."""
DEBUG = {
    "epochs": 2,
    "batch_size": 4,
    "max_rollouts": 4,
    "max_items_per_epoch": 8,
    "num_viewpoints": 12,
    "num_workers": 0,
}


DEFAULT_MAX_MINUTES = 15.0  # design §9


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Everything a training run depends on (stored as ``config.json``).

    Attributes:
        task, data: the task name and the rollout directory (its manifest's task must match).
        model, loss, optim, augment: the N2MNet, loss coefficients, optimizer and
            augmentation configs (`optim.max_steps` is recomputed from the plan).
        epochs: planned epochs (may be shortened by the time budget).
        steps: plan by optimizer steps instead (None: by `epochs`): as many whole epochs as
            reach this many steps, whatever the data size, so runs on fewer rollouts (the
            data-efficiency study's 5 … 70) get the same training budget, not fewer steps.
        batch_size, val_fraction, split_seed, seed: data and initialisation settings.
        max_minutes: time budget (None: unbounded).
        num_workers: DataLoader workers (0: load in the main process).
        max_rollouts: use only the first successful rollouts (None: all).
        max_scenes: use only the rollouts of the first scenes of a scene-group collection
            (`n2m.data.collect --scenes`), each scene's first share (None: all).
        max_items_per_epoch: cap the items per epoch (None: every kept viewpoint once); each
            epoch then trains on a fresh random subset.
        max_val_items: validate on a fixed, seeded subset of this many validation items
            (None: all); they are rendered once and kept in memory (~200 kB each).
        views_per_rollout: training batches hold views of one rollout this many at a time
            (`EpochSampler` groups; 1: a plain random draw).
        pretrained: encoder weights from `n2m_drake.n2m.pretrain` (None: random init).
        init_from_labels: start the head at k-means clusters of training labels.
    """

    task: str
    data: str
    model: ModelConfig
    loss: LossConfig = LossConfig()
    optim: TrainConfig = TrainConfig()
    augment: AugmentConfig = AugmentConfig()
    epochs: int = DEFAULT_EPOCHS
    steps: int | None = None
    batch_size: int = 32
    val_fraction: float = 0.2
    split_seed: int = 0
    seed: int = 0
    max_minutes: float | None = DEFAULT_MAX_MINUTES
    num_workers: int = 1
    max_rollouts: int | None = None
    max_scenes: int | None = None
    max_items_per_epoch: int | None = None
    max_val_items: int | None = 1024
    views_per_rollout: int = 1
    pretrained: str | None = None
    init_from_labels: bool = True
    teachers: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"RunConfig.steps must be >= 1 or None, got {self.steps}")
        if bool(self.teachers) != (self.loss.distillation != 0.0):
            raise ValueError(
                "RunConfig: teachers and a non-zero loss.distillation go together (got "
                f"{len(self.teachers)} teachers, distillation {self.loss.distillation})"
            )

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["model"] = self.model.to_dict()
        for name in ("loss", "optim", "augment"):
            out[name] = dataclasses.asdict(getattr(self, name))
        out["teachers"] = list(self.teachers)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        """The config of a `to_dict` (a stored config.json's `machine` record is ignored)."""
        data = {k: v for k, v in data.items() if k != MACHINE_KEY}
        augment = dict(data["augment"])
        augment["render"] = RenderParams(**augment["render"])
        return cls(
            **{
                **data,
                "model": ModelConfig.from_dict(data["model"]),
                "loss": LossConfig(**data["loss"]),
                "optim": TrainConfig(**data["optim"]),
                "augment": AugmentConfig(**augment),
                "teachers": tuple(data.get("teachers", ())),
            }
        )


def default_num_components(task: str) -> int:
    """K = the task's number of reference poses (modes)."""
    return int(getattr(make_task(task), "num_modes", 1))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.n2m.train",
        description=__doc__.split("\n\n")[0],
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument("--task", choices=task_names())
    parser.add_argument("--data", help="rollout directory (n2m.data.collect output)")
    parser.add_argument("--output_dir", default="outputs/n2m_train", help="root of run dirs")
    parser.add_argument("--encoder", default="point_bert", choices=sorted(ENCODER_REGISTRY))
    parser.add_argument("--num_components", type=positive_int, help="K (default: the task's modes)")
    parser.add_argument(
        "--num_groups", type=positive_int, default=None,
        help="Point-BERT tokens (FPS centres; default 64): more tokens steady the prediction "
        "against which centres FPS picks, at a forward-time cost",
    )  # fmt: skip
    parser.add_argument("--epochs", type=positive_int, default=DEFAULT_EPOCHS)
    parser.add_argument(
        "--steps", type=positive_int, default=None,
        help="plan by optimizer steps (whole epochs that reach them); overrides --epochs",
    )  # fmt: skip
    parser.add_argument(
        "--max_minutes", type=float, default=None,
        help="training time budget, <= 0: no limit (default 15; with --resume: the run's own, "
        "or a new total for a run its budget stopped)",
    )  # fmt: skip
    parser.add_argument("--batch_size", type=positive_int, default=32)
    parser.add_argument("--lr", type=positive_float, default=TrainConfig.lr)
    parser.add_argument(
        "--num_viewpoints", type=nonneg_int, default=AugmentConfig.num_viewpoints,
        help="M candidate viewpoints per rollout; 0: no viewpoint augmentation (the rollout's "
        "own capture poses)",
    )  # fmt: skip
    parser.add_argument(
        "--rotation_deg", type=float, default=30.0,
        help="random planar rotation of each sample, ± (the paper: 180; see ROTATION_NOTE)",
    )  # fmt: skip
    parser.add_argument(
        "--translation_m", type=float, default=0.3, help="random planar translation radius"
    )
    parser.add_argument(
        "--num_points", type=positive_int, default=AugmentConfig.num_points,
        help="points per sample (inference draws as many); with more points than the tokens "
        "cover (Point-BERT: --num_groups × 32) part of every sample is never seen",
    )  # fmt: skip
    parser.add_argument(
        "--crop_radius_m",
        type=positive_float,
        default=None,
        help="workspace crop: keep points within this distance of the base (off by default)",
    )
    parser.add_argument(
        "--crop_min_height_m", type=float, default=None,
        help="workspace crop: drop points lower than this (the floor; off by default)",
    )  # fmt: skip
    parser.add_argument("--val_fraction", type=float, default=0.2)
    parser.add_argument(
        "--max_rollouts", type=positive_int, help="use the first N successful rollouts"
    )
    parser.add_argument(
        "--max_scenes", type=positive_int,
        help="use the rollouts of the first N scenes of a --scenes collection",
    )  # fmt: skip
    parser.add_argument(
        "--items_per_epoch",
        type=positive_int,
        help="random training items per epoch (default: all)",
    )
    parser.add_argument(
        "--max_val_items", type=int, default=RunConfig.max_val_items,
        help="fixed random subset of the validation items (<= 0: all)",
    )  # fmt: skip
    parser.add_argument(
        "--num_workers",
        type=nonneg_int,
        default=2,
        help="DataLoader workers (loading is the bottleneck)",
    )
    parser.add_argument(
        "--view_source", default="stitched", choices=VIEW_SOURCES,
        help="training views: S re-rendered (the paper's augmentation) or the simulator's "
        "head camera at the same viewpoints (the upper bound; n2m.data.sim_views)",
    )  # fmt: skip
    parser.add_argument(
        "--view_consistency", type=nonneg_float, default=0.0,
        help="α_view: penalty on the disagreement of two views of one rollout (losses)",
    )  # fmt: skip
    parser.add_argument(
        "--teacher", nargs="+", default=(), metavar="CHECKPOINT",
        help="distil the ensemble of these checkpoints (n2m.distill): its averaged mixture on "
        "every batch enters the loss, weighed by --distillation",
    )  # fmt: skip
    parser.add_argument(
        "--distillation", type=positive_float, default=None,
        help="α_distill: weight of the matched KL divergence from the teacher's mixture "
        "(default 1 with --teacher)",
    )  # fmt: skip
    parser.add_argument(
        "--views_per_rollout", type=positive_int, default=1,
        help="training batches hold views of one rollout this many at a time (2: every batch "
        "gives the view-consistency term batch/2 pairs; the batch size must be a multiple)",
    )  # fmt: skip
    parser.add_argument("--pretrained", help="encoder weights from n2m.pretrain")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--copy_to", type=Path, help="also copy the best checkpoint here")
    parser.add_argument(
        "--cache_dir",
        type=Path,
        help="viewpoint and view-index cache (exact; ~20 MB per rollout and set of view "
        "settings and --seed, shared by runs that agree on them; default "
        "OUTPUT_DIR/viewpoint_cache)",
    )
    parser.add_argument("--debug", action="store_true", help="tiny run, finishes in seconds")
    parser.add_argument("--no_progress", action="store_true")
    parser.add_argument("--resume", type=Path, help="run directory to continue")
    args = parser.parse_args(argv)
    if args.resume is None and (args.task is None or args.data is None):
        parser.error("--task and --data are required (unless --resume)")
    if args.distillation is not None and not args.teacher:
        parser.error("--distillation needs --teacher")
    batch_size = DEBUG["batch_size"] if args.debug else args.batch_size
    if batch_size % args.views_per_rollout:
        parser.error(
            f"--batch_size {batch_size} is not a multiple of --views_per_rollout "
            f"{args.views_per_rollout} (a rollout's views would be split across batches)"
        )
    return args


def budget_minutes(max_minutes: float | None) -> float | None:
    """`RunConfig.max_minutes` from ``--max_minutes``: 15 when not given, None (no limit) for
    <= 0."""
    if max_minutes is None:
        return DEFAULT_MAX_MINUTES
    return max_minutes if max_minutes > 0 else None


def _encoder_from_args(args: argparse.Namespace):
    """The ``--encoder`` config with ``--num_groups`` (an encoder without tokens: an error)."""
    default = encoder_config(args.encoder)
    if args.num_groups is None:
        return default
    if not hasattr(default, "num_groups"):
        raise UserError(f"--num_groups applies to point_bert, not to --encoder {args.encoder}")
    return encoder_config(args.encoder, num_groups=args.num_groups)


def config_from_args(args: argparse.Namespace) -> RunConfig:
    k = args.num_components or default_num_components(args.task)
    debug = DEBUG if args.debug else {}
    return RunConfig(
        task=args.task,
        data=str(args.data),
        model=ModelConfig(encoder=_encoder_from_args(args), head=GMMHeadConfig(k)),
        loss=LossConfig(
            view_consistency=args.view_consistency,
            distillation=(args.distillation or 1.0) if args.teacher else 0.0,
        ),
        optim=TrainConfig(lr=args.lr, warmup_steps=2 if args.debug else 50),
        augment=AugmentConfig(
            num_viewpoints=debug.get("num_viewpoints", args.num_viewpoints),
            view_source=args.view_source,
            rotation_half_range_deg=args.rotation_deg,
            translation_radius_m=args.translation_m,
            num_points=args.num_points,
            crop_radius_m=args.crop_radius_m,
            crop_min_height_m=args.crop_min_height_m,
            seed=args.seed,
        ),
        epochs=debug.get("epochs", args.epochs),
        steps=None if args.debug else args.steps,
        batch_size=debug.get("batch_size", args.batch_size),
        val_fraction=args.val_fraction,
        seed=args.seed,
        max_minutes=budget_minutes(args.max_minutes),
        num_workers=debug.get("num_workers", args.num_workers),
        max_rollouts=debug.get("max_rollouts", args.max_rollouts),
        max_scenes=args.max_scenes,
        max_items_per_epoch=debug.get("max_items_per_epoch", args.items_per_epoch),
        max_val_items=args.max_val_items if args.max_val_items and args.max_val_items > 0 else None,
        views_per_rollout=args.views_per_rollout,
        pretrained=args.pretrained,
        teachers=tuple(str(p) for p in args.teacher),
    )
