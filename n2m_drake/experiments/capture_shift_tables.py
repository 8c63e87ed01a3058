"""The README's capture-shift tables (see `report`): the capture shift against the number of
training rollouts (a study's checkpoints, the candidates, the shipped checkpoints) and the
test-time averaging over checkpoints and point draws (`artifacts/checkpoints/ensembles/`)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from n2m_drake.experiments.n2m_tables import _capture_cell, _capture_median, fmt, load_json


def _capture_shift_evaluations(root: Path) -> list[tuple[str, Path]]:
    """The real-capture evaluations the capture-shift table reads, each with its group: a
    study's checkpoints judged on its collection's unseen scenes
    (``artifacts/studies/<study>/evaluate/<run>.eval.json``), then the retrained candidates
    (``artifacts/checkpoints/candidates/<name>.eval.json``) and the shipped checkpoints
    (``artifacts/checkpoints/<task>.eval.json``), each judged on its validation split."""
    ckpt = root / "artifacts" / "checkpoints"
    found = [
        (path.parent.parent.name, path)
        for path in sorted((root / "artifacts" / "studies").glob("*/evaluate/*.eval.json"))
    ]
    found += [("candidates", path) for path in sorted((ckpt / "candidates").glob("*.eval.json"))]
    return found + [("shipped", path) for path in sorted(ckpt.glob("*.eval.json"))]


def capture_shift_table(root: Path) -> list[str]:
    """The capture shift against the number of training rollouts, one row per real-capture
    evaluation of `_capture_shift_evaluations` whose checkpoint's training split
    (``<checkpoint>.metrics.json``, the path as the evaluation names it, from the repo root)
    is in the repo: a study's checkpoints (``n2m.evaluate --rollouts unseen``, e.g. the
    data-efficiency runs), the candidates and the shipped checkpoints (their validation
    split). Rows are grouped and, within a group, ordered by training rollouts."""
    evaluations = _capture_shift_evaluations(root)
    order = {group: i for i, group in enumerate(dict.fromkeys(g for g, _ in evaluations))}
    runs = []  # (group, training rollouts, table row, command line)
    for group, path in evaluations:
        e = load_json(path)["summary"]
        if not e.get("input", "real").startswith("real"):
            continue  # only what the robot sees at run time
        train = load_json((root / Path(e["checkpoint"])).with_suffix(".metrics.json"))
        train = train or load_json(path.with_name(path.name.replace(".eval.", ".metrics.")))
        if not train:
            continue
        num_train = len(train["train_rollouts"]) + len(train["val_rollouts"])
        name = path.name.removesuffix(".eval.json")
        if e.get("ensemble"):  # checkpoints averaged at test time (`--ensemble`)
            name += f" (ensemble of {1 + len(e['ensemble'])})"
        row = (
            f"| {group} | {name} | {num_train} | "
            f"{len(e['held_out_rollouts'])} ({e.get('rollouts', 'val')}) | "
            f"{_capture_cell(e)} | {e['nll_mean']:.2f} | "
            f"{e['n2m_dist_nearest_success_m_median']:.3f} m | "
            f"{e['render_gap_m_median']:.3f} m, {e['render_gap_deg_median']:.1f}° |"
        )
        command = f"- {path.relative_to(root)}: `{e.get('command', '')}`"
        runs.append((group, num_train, row, command))
    runs.sort(key=lambda run: (order[run[0]], run[1], run[2]))
    rows, commands = [run[2] for run in runs], [run[3] for run in runs]
    if not rows:
        return ["_No capture-shift evaluations yet._"]
    return [
        "The capture-shift check (a capture 0.3 m to either side of each navigation pose; target",
        "≤ 0.03 m) on real captures in scenes the checkpoint never trained on: a study's",
        "checkpoints, trained on more or fewer of one collection's rollouts, each on the",
        "collection's scenes it never saw (its own unseen set; the sets differ in size, not in",
        "distribution); the candidates and the shipped checkpoints on their validation split.",
        "",
        "| group | run | training rollouts | scenes evaluated | capture shift 0.3 m → moves | "
        "NLL (real) | N2M → nearest success | real vs re-rendered prediction |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        *commands,
    ]


def _member(root: Path, checkpoint: str) -> str:
    """A checkpoint's name, with the teachers it was distilled from, if any."""
    config = load_json((root / Path(checkpoint)).with_suffix(".config.json")) or {}
    teachers = config.get("teachers") or []
    if not teachers:
        return Path(checkpoint).stem
    return f"{Path(checkpoint).stem} (distilled from {', '.join(Path(t).stem for t in teachers)})"


def ensemble_table(root: Path) -> list[str]:
    """Test-time averaging, one table per collection judged on: every evaluation under
    ``artifacts/checkpoints/ensembles/`` (`n2m.evaluate` with ``--ensemble`` and/or
    ``--num_draws``), grouped by its ``data`` (collections with more evaluations first), one
    row each (see `_ensemble_group`)."""
    paths = sorted((root / "artifacts" / "checkpoints" / "ensembles").glob("*.eval.json"))
    evaluations = [(path, load_json(path)["summary"]) for path in paths]
    if not evaluations:
        return ["_No ensemble evaluations yet._"]
    groups: dict[str, list[tuple[Path, dict]]] = {}
    for path, e in evaluations:
        groups.setdefault(e["data"], []).append((path, e))
    ordered = sorted(groups.items(), key=lambda item: (-len(item[1]), item[0]))
    cpus = sorted({e.get("cpu", {}).get("cpu_model", "unknown CPU") for _, e in evaluations})
    lines = [
        "N2M alone and averaged at test time over checkpoints (`--ensemble`: every checkpoint",
        "on the same point draws, all mixtures averaged) and over point draws (`--num_draws`),",
        "or distilled from such an ensemble into one network (`n2m.train --teacher`), with",
        "the voxels drawn at random or by a hash of their world voxel (`--draw_order",
        "world_hash`: two captures of a scene draw the same voxels where they overlap), on real",
        "captures (target ≤ 0.03 m), one table per collection of scenes none of its checkpoints",
        "trained on. The re-rendered column is the same check on the views re-rendered from S",
        "at both poses, the training input. Inference times are those the evaluation measured",
        f"({', '.join(cpus)}, not the bench), for the cost ratio.",
    ]
    for data, group in ordered:
        lines += ["", *_ensemble_group(root, Path(data).name, group)]
    return lines


def _ensemble_group(root: Path, name: str, evaluations: list[tuple[Path, dict]]) -> list[str]:
    """One collection's table: ordered by the forward passes a prediction costs (checkpoints
    × draws × frames). A checkpoint distilled from an ensemble (`n2m.train --teacher`: the
    ``teachers`` of its ``<checkpoint>.config.json``, from the repo root) names its teachers.
    All rows are judged on the same scenes and navigation poses (those most of the
    evaluations share: rollouts, then views per rollout and seed where the summary records
    them); an evaluation of others is left out and named."""

    def where(e: dict) -> str:
        return json.dumps(e["held_out_rollouts"])

    scenes = Counter(where(e) for _, e in evaluations).most_common(1)[0][0]
    first = next(e for _, e in evaluations if where(e) == scenes)
    # The navigation poses: views per rollout and seed, where recorded (summaries written
    # before they were have neither, and are taken to share those of the others).
    poses = Counter(
        (e.get("views"), e.get("seed")) for _, e in evaluations if where(e) == scenes
        if "views" in e and "seed" in e
    )  # fmt: skip
    common = poses.most_common(1)[0][0] if poses else None
    runs, other = [], []
    for path, e in evaluations:
        run = path.name.removesuffix(".eval.json")
        recorded = (e.get("views"), e.get("seed")) if "views" in e and "seed" in e else None
        if where(e) != scenes or None not in (common, recorded) and recorded != common:
            other.append(run)
            continue
        members = [e["checkpoint"], *e.get("ensemble", [])]
        draws = e.get("num_draws", 1)
        passes = len(members) * draws * e.get("num_frames", 1)
        row = (
            f"| {run} | {', '.join(_member(root, m) for m in members)} | {draws}"
            f"{' (world hash)' if e.get('draw_order') == 'world_hash' else ''} | "
            f"{passes} | {_capture_median(e)} | "
            f"{fmt(e.get('rendered_capture_shift_prediction_m_median'), 3, ' m')} | "
            f"{e['nll_mean']:.2f} | {e['inference_ms_median']:.0f} ms |"
        )
        runs.append((passes, len(members), run, row, e))
    runs.sort(key=lambda run: run[:3])
    trained = {}  # a distilled checkpoint's training command (its teachers are in the rows)
    for run in runs:
        for member in [run[4]["checkpoint"], *run[4].get("ensemble", [])]:
            metrics = load_json((root / Path(member)).with_suffix(".metrics.json")) or {}
            if "--teacher" in metrics.get("command", ""):
                trained.setdefault(member, metrics["command"])
    lines = [
        f"**{first.get('task', name)}** (`{name}`: the same {len(first['held_out_rollouts'])} "
        "scenes for every row)",
        "",
        "| run | checkpoints | draws | forward passes | capture shift 0.3 m → moves | "
        "re-rendered | NLL (real) | inference |",
        "|---|---|---|---|---|---|---|---|",
        *[run[3] for run in runs],
        "",
        *[f"- data: `{command}`" for command in first.get("data_commands", [])],
        *[f"- {run[2]}: `{run[4].get('command', '')}`" for run in runs],
        *[f"- {Path(c).stem} trained by: `{command}`" for c, command in trained.items()],
    ]
    if other:
        lines += ["", f"Left out (other scenes): {', '.join(other)}."]
    return lines
