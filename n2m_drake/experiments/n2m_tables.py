"""The README's N2M tables, each from its JSON artifacts (see `report`): shipped checkpoints
and their held-out evaluation, the pretraining ablation and the training-view comparison (the
closed-loop tables: `closed_loop_tables`)."""

from __future__ import annotations

import json
from pathlib import Path


def load_json(path: Path):
    """The JSON at `path`, or None when there is no such file."""
    return json.loads(path.read_text()) if path.is_file() else None


def fmt(value, digits: int, unit: str = "") -> str:
    return "—" if value is None else f"{value:.{digits}f}{unit}"


def _checkpoint_label(path: Path, task: str) -> str:
    """``pick`` for ``pick.pt`` (the CNN's rollouts); ``pick, transformer policy`` for
    ``pick_transformer.pt`` (`paths.shipped_n2m_checkpoint`); other names as they are."""
    if path.stem == task:
        return task
    if path.stem.startswith(task + "_"):
        return f"{task}, {path.stem[len(task) + 1 :]} policy"
    return path.stem


def _training_cells(e: dict, train: dict, label: str) -> str:
    """The checkpoint's label, its rollouts, the training time and the held-out NLL: the first
    columns."""
    return (
        f"| {label} | {len(train['train_rollouts'])} / {len(train['val_rollouts'])} | "
        f"{train['epochs_done']} ({train['train_seconds'] / 60:.1f} min) | "
        f"{e['nll_mean']:.2f} | "
    )


def _real_row(e: dict, train: dict, label: str) -> str:
    return _training_cells(e, train, label) + (
        f"{e['n2m_dist_label_m_median']:.3f} m, {e['n2m_yaw_to_label_deg_median']:.1f}° "
        f"({e['reference_dist_label_m_median']:.3f} m) | "
        f"{e['n2m_dist_nearest_success_m_median']:.3f} m, "
        f"{e['n2m_yaw_to_nearest_success_deg_median']:.1f}° | "
        f"{e['rendered_nll_mean']:.2f} | {e['rendered_n2m_dist_label_m_median']:.3f} m | "
        f"{e['render_gap_m_median']:.3f} m, {e['render_gap_deg_median']:.1f}° | "
        f"{_capture_cell(e)} | {e['collision_free_fraction']:.2f} |"
    )


def _capture_median(e: dict) -> str:
    """The capture-shift median with its bootstrap interval and pair count; an evaluation from
    before the check ran at every navigation pose (one per rollout) says so."""
    cell = fmt(e.get("capture_shift_prediction_m_median"), 3, " m")
    if e.get("capture_shift_prediction_m_median") is None:
        return cell
    ci = e.get("capture_shift_prediction_m_median_ci95")
    if ci:
        cell += f" [{ci[0]:.3f}–{ci[1]:.3f}]"
    if "capture_shift_pairs" in e:
        cell += f", {e['capture_shift_pairs']} pairs"
    if "capture_shift_at" not in e:
        cell += " (first pose of each rollout only)"
    return cell


def _capture_cell(e: dict) -> str:
    """The capture-shift median (`_capture_median`), with (where evaluated) its signed mean
    along the offset and the median move in units of the prediction's own spread σ."""
    cell = _capture_median(e)
    if e.get("capture_shift_along_offset_m_mean") is not None:
        along = f"along {e['capture_shift_along_offset_m_mean']:+.3f} m"
        if e.get("capture_shift_mode_switch_fraction"):  # a two-mode task turned to the other
            along += (
                f", {e['capture_shift_along_offset_m_mean_same_mode']:+.3f} m without the "
                f"{e['capture_shift_mode_switch_fraction']:.0%} that switched mode"
            )
        cell += (
            f" ({along}; "
            f"{e['capture_shift_in_sigmas_median']:.2f} σ, σ {e['mode_sigma_m_median']:.3f} m)"
        )
    return cell


def _rendered_row(e: dict, train: dict, label: str) -> str:
    return _training_cells(e, train, label) + (
        f"{e['n2m_dist_nearest_success_m_median']:.3f} m, "
        f"{e['n2m_yaw_to_nearest_success_deg_median']:.1f}° | "
        f"{e['n2m_dist_label_m_median']:.3f} m ({e['reference_dist_label_m_median']:.3f} m) | "
        f"{e['collision_free_fraction']:.2f} |"
    )


def n2m_table(root: Path) -> list[str]:
    """Shipped N2M checkpoints: training (``<task>.metrics.json``) and held-out evaluation
    (``<task>.eval.json``, `n2m.evaluate`): from real head-camera captures where the
    evaluation has them, else (older evaluations) from re-rendered views, labelled as such."""
    real, rendered, commands = [], [], []
    for path in sorted((root / "artifacts" / "checkpoints").glob("*.pt")):
        train, ev = (
            load_json(path.with_suffix(".metrics.json")),
            load_json(path.with_suffix(".eval.json")),
        )
        if not train or not ev:
            continue
        e = ev["summary"]
        label = _checkpoint_label(path, e["task"])
        if str(e.get("input", "")).startswith("real"):
            real.append(_real_row(e, train, label))
        else:
            rendered.append(_rendered_row(e, train, label))
        commands += [f"- {label}: `{train.get('command', '')}`; `{e.get('command', '')}`"]
    if not real and not rendered:
        return ["_No N2M checkpoints yet._"]
    lines = []
    if real:
        lines += [
            "Held-out rollouts (validation split, never trained on), each in its own scene with",
            "the robot at 10 seeded navigation poses: the **real head-camera capture** there goes",
            "through the full inference pipeline (what runs in the sequence). Beside it, the same",
            "poses' views re-rendered from the stitched cloud (the training input), their",
            "prediction gap, and the capture-pose check (the same scene captured 0.3 m to either",
            "side: how far the predicted pose moves; in brackets, where evaluated, the signed",
            "mean of that move along the capture offset, +0.3 m for a model that follows the",
            "capture, and the median move in units of the prediction's own position spread σ).",
            "Distances are medians, in the task frame;",
            "the own-label distance, next to the reference pose's, shows how precisely N2M places",
            "the base.",
            "",
            "| task | rollouts train / held out | epochs (time) | NLL (real) | N2M pose → "
            "own label (reference → label) | N2M pose → nearest success | NLL (re-rendered) | "
            "re-rendered: N2M → own label | real vs re-rendered prediction | capture shift "
            "0.3 m → prediction moves | collision-free |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
            *real,
            "",
        ]
    if rendered:
        lines += [
            "Older evaluations, from **re-rendered views** of the stitched cloud only (the",
            "training input, not what the robot sees; superseded once re-evaluated):",
            "",
            "| task | rollouts train / held out | epochs (time) | NLL (re-rendered) | N2M pose → "
            "nearest success | N2M pose → its own label (reference pose → label) | "
            "collision-free |",
            "|---|---|---|---|---|---|---|",
            *rendered,
            "",
        ]
    return [*lines, *commands]


def _pretraining_metrics(root: Path, encoder: str) -> dict | None:
    """`n2m.pretrain`'s metrics for an encoder path: the run's shipped copy
    ``artifacts/checkpoints/pretrained/<run name>/`` (run directories live in the ignored
    ``outputs/``), else the run directory itself."""
    run = (root / encoder).parent
    shipped = root / "artifacts" / "checkpoints" / "pretrained" / run.name / "metrics.json"
    return load_json(shipped) or load_json(run / "metrics.json")


def pretraining_table(root: Path) -> list[str]:
    """The pretrained-vs-scratch ablation (``artifacts/checkpoints/ablation/<task>_<variant>``,
    same data, split, seed and epochs; only the encoder's initial weights differ)."""
    rows, commands = [], []
    for path in sorted((root / "artifacts" / "checkpoints" / "ablation").glob("*.pt")):
        train = load_json(path.with_suffix(".metrics.json"))
        config = load_json(path.with_suffix(".config.json"))
        ev = load_json(path.with_suffix(".eval.json"))
        if not train or not config or not ev:
            continue
        e, pretrained = ev["summary"], config.get("pretrained")
        mae = _pretraining_metrics(root, pretrained) if pretrained else None
        init = "random"
        if pretrained:
            init = f"Point-MAE `{pretrained}`"
            if mae:
                per_epoch = mae.get("items_per_epoch")
                seen = f"{per_epoch} random of " if per_epoch else "draws from "
                scenes = f" of {mae['outcome']} rollouts" if mae.get("outcome") else ""
                init += (
                    f" ({len(mae['history'])} epochs, {seen}{mae['items']} views{scenes}, "
                    f"{mae['train_seconds'] / 60:.0f} min, Chamfer "
                    f"{mae['history'][0]['chamfer']:.2f} → {mae['history'][-1]['chamfer']:.2f})"
                )
        rows.append(
            f"| {e['task']} | `{e['data']}` | {init} | {train['epochs_done']} "
            f"({train['train_seconds'] / 60:.1f} min) | {e['nll_mean']:.2f} | "
            f"{e['n2m_dist_nearest_success_m_median']:.3f} m, "
            f"{e['n2m_yaw_to_nearest_success_deg_median']:.1f}° | "
            f"{e['n2m_dist_label_m_median']:.3f} m |"
        )
        commands += [f"- `{train.get('command', '')}`; `{e.get('command', '')}`"]
    if not rows:
        return ["_No pretraining ablation yet._"]
    return [
        "Held-out rollouts as above; the same data, split, seed and number of epochs for both.",
        "",
        "| task | rollouts | encoder initialisation | epochs (time) | held-out NLL | N2M pose → "
        "nearest success | N2M pose → its own label |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        *commands,
    ]


def view_source_table(root: Path) -> list[str]:
    """N2M trained on the paper's augmentation (S re-rendered) vs the simulator's head camera
    at the same viewpoints: the shipped checkpoint and ``artifacts/checkpoints/views/<task>_
    <source>.pt``, each with its real-capture evaluation and, where run, its closed-loop
    trials (``artifacts/reposition/<task>.json`` for the shipped one,
    ``artifacts/reposition/views/<task>_<source>.json`` for the others)."""
    ckpt, repo = root / "artifacts" / "checkpoints", root / "artifacts" / "reposition"
    candidates = [(p, repo / f"{p.stem}.json") for p in sorted(ckpt.glob("*.pt"))]
    candidates += [(p, repo / "views" / f"{p.stem}.json") for p in sorted(ckpt.glob("views/*.pt"))]
    rows, commands = [], []
    for path, trials_path in candidates:
        train, config, ev = (
            load_json(path.with_suffix(x)) for x in (".metrics.json", ".config.json", ".eval.json")
        )
        if not (train and config and ev) or not ev["summary"].get("input", "").startswith("real"):
            continue  # only checkpoints evaluated on real captures
        e, trials = ev["summary"], load_json(trials_path)
        closed = "—"
        if trials:
            n2m = trials["summary"]["n2m"]
            oracle = trials["summary"].get("oracle") or _oracle(repo / f"{e['task']}.json")
            ratio = ""
            if oracle and oracle["successes"] and n2m["trials"]:  # rates: trial counts may differ
                rate = (n2m["successes"] / n2m["trials"]) / (oracle["successes"] / oracle["trials"])
                ratio = f" ({rate:.2f} × oracle)"
            closed = f"{n2m['successes']}/{n2m['trials']}{ratio}"
            commands.append(
                f"- {path.relative_to(root)} closed loop: `{trials.get('command', '')}`"
            )
        shipped = "" if path.parent.name == "views" else " (shipped)"
        augment = config["augment"]
        crop = (
            f"{fmt(augment.get('crop_radius_m'), 1, ' m')}, "
            f"above {fmt(augment.get('crop_min_height_m'), 2, ' m')}"
            if augment.get("crop_radius_m") or augment.get("crop_min_height_m")
            else "off"
        )
        rows.append(
            f"| {e['task']} | {Path(config['data']).name if config.get('data') else '—'} | "
            f"{augment.get('view_source', 'stitched')}{shipped} | {crop} | "
            f"{train['epochs_done']} ({train['train_seconds'] / 60:.0f} min) | "
            f"{e['nll_mean']:.2f} | {e['n2m_dist_label_m_median']:.3f} m, "
            f"{e['n2m_yaw_to_label_deg_median']:.1f}° "
            f"({e['reference_dist_label_m_median']:.3f} m) | "
            f"{e['render_gap_m_median']:.3f} m, {e['render_gap_deg_median']:.1f}° | "
            f"{_capture_median(e)} | {closed} |"
        )
        commands.append(
            f"- {path.relative_to(root)}: `{train.get('command', '')}`; `{e.get('command', '')}`"
        )
    if not any("views" in line for line in commands):
        return ["_No training-view comparison yet._"]
    return [
        "Rows of a task on the same rollouts (`rollouts`, the folder under",
        "`outputs/n2m_rollouts/`) share the split and encoder initialisation; the training",
        "views differ — S",
        "re-rendered at the kept viewpoints (`stitched`, the paper's augmentation) or the",
        "simulator's head camera captured there (`simulator`, `n2m.train --view_source",
        "simulator`: what the robot would really see, the upper bound) — and so does the",
        "workspace crop (`--crop_radius_m`, `--crop_min_height_m`); each run trained to its time",
        "cap. Evaluated on real captures at navigation poses of held-out scenes; closed loop: the",
        "policy from the predicted pose in unseen scenes (`experiments.reposition`; a run of N2M",
        "alone is compared with the oracle's success rate in the task's full comparison). The",
        "uncropped checkpoint and the cropped `pick_v2` one were shipped before; their files",
        "moved to `views/` as they were.",
        "",
        "| task | rollouts | training views | workspace crop | epochs (time) | NLL (real) | "
        "N2M → own label (reference → label) | real vs re-rendered prediction | "
        "capture shift 0.3 m → moves | closed loop |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        *commands,
    ]


def _oracle(path: Path) -> dict | None:
    m = load_json(path)
    return m["summary"].get("oracle") if m else None
