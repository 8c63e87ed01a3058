"""What a study is made of: its variants (the n2m.train runs, one per value and seed), which of
them a run selects (``--values``) and the scenes they are judged in."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from n2m_drake.cli import UserError
from n2m_drake.experiments.n2m_tables import load_json
from n2m_drake.scene import SceneGroup


@dataclass(frozen=True)
class Variant:
    """One training run of a study: its value of the studied factor and its own flags."""

    name: str
    value: str
    seed: int
    train_args: tuple[str, ...]


@dataclass(frozen=True)
class Study:
    factor: str  # the axis label
    values: tuple[str, ...]
    flags: dict  # value -> n2m.train flags
    numeric: bool = False  # values on a log axis (counts)
    seeded: bool = False  # default: --seeds runs per value (else one; --seeds N gives N)


def studies(pretrained: str | None) -> dict[str, Study]:
    """Every study by name (`pretrained`: the encoder the ``pretrained`` study loads)."""
    counts = ("5", "10", "20", "40", "70")
    views = ("0", "10", "30", "100", "300", "1000")
    encoders = ("point_bert", "pointnet", "pointnet2_ssg")
    scenes = ("1", "2", "3", "4", "5")
    return {
        "data_efficiency": Study(
            "successful rollouts", counts, {n: ("--max_rollouts", n) for n in counts},
            numeric=True, seeded=True,
        ),
        "viewpoints": Study(
            "candidate viewpoints M", views, {m: ("--num_viewpoints", m) for m in views},
            numeric=True,
        ),
        "view_source": Study(
            "training views", ("stitched", "simulator"),
            {v: ("--view_source", v) for v in ("stitched", "simulator")},
        ),
        "positional": Study(
            "positional augmentation", ("on", "off"),
            {"on": (), "off": ("--rotation_deg", "0", "--translation_m", "0")},
        ),
        "encoder": Study("encoder", encoders, {e: ("--encoder", e) for e in encoders}),
        "pretrained": Study(
            "encoder initialisation", ("pretrained", "random"),
            {"pretrained": ("--pretrained", pretrained or ""), "random": ()},
        ),
        "generalization": Study(
            "training scenes", scenes, {n: ("--max_scenes", n) for n in scenes},
            numeric=True, seeded=True,
        ),
    }  # fmt: skip


STUDY_NAMES = tuple(studies(None))


DEFAULT_SEEDS = 3


def study_seeds(study: str, seeds: int | None, quick: bool) -> int:
    """Training seeds per value: `seeds` (``--seeds``) when given, else 3 for a seeded study
    (data efficiency, generalization) and 1 for an ablation; 1 with ``--quick``."""
    if quick:
        return 1
    if seeds is not None:
        return seeds
    return DEFAULT_SEEDS if studies(None)[study].seeded else 1


def variants(
    study: str, seeds: int | None, quick: bool, pretrained: str | None = None
) -> list[Variant]:
    """The study's training runs, in order: every value with seed 0, then every value with
    seed 1, … (an interrupted study has a whole curve at the first seeds, not a few values at
    every seed); `seeds` as in `study_seeds`. An ablation's seed-0 run is named by its value
    alone (``viewpoints_300``; later seeds ``viewpoints_300_s1``), a seeded study's every run
    with its seed."""
    spec = studies(pretrained)[study]
    if study == "pretrained" and not pretrained:
        raise UserError("--study pretrained needs --pretrained ENCODER.pt (from n2m.pretrain)")
    values = spec.values[:2] if quick else spec.values
    seed_list = range(study_seeds(study, seeds, quick))
    return [
        Variant(
            f"{study}_{value}" + (f"_s{k}" if spec.seeded or k > 0 else ""),
            value,
            k,
            (*spec.flags[value], "--seed", str(k)),
        )
        for k in seed_list
        for value in values
    ]


def check_values(study: str, values: list[str] | None, planned: list[Variant]) -> None:
    """Refuses a ``--values`` entry that is not one of the planned variants' values (the
    study's, or with ``--quick`` its first two)."""
    known = list(dict.fromkeys(v.value for v in planned))
    unknown = [v for v in values or () if v not in known]
    if unknown:
        raise UserError(
            f"--values: {', '.join(unknown)} not among the values of this --study {study} run "
            f"({', '.join(known)})"
        )


def evaluation_scenes(study: str, data: Path, quick: bool) -> SceneGroup:
    """The scene group of the study's test scenes: for ``generalization``, the collection's
    own group (what it varies, its fixed layout), every trial its own scene; else the
    default (every trial its own layout). Refuses a collection with too few scenes."""
    if study != "generalization":
        return SceneGroup()
    group = (load_json(data / "manifest.json") or {}).get("collect", {}).get("scenes", {})
    needed = int(studies(None)[study].values[1 if quick else -1])
    if group.get("count", 0) < needed:
        raise UserError(
            f"--data: {data} is not a collection of >= {needed} scenes (the generalization "
            f"study needs n2m.data.collect --scenes {needed}); its scenes: {group or 'none'}"
        )
    return SceneGroup(group["vary"], group.get("layout_seed"))
