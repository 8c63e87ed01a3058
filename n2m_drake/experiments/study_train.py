"""Training a study's variants: each an `n2m.train` subprocess (one at a time, its log beside
it) that resumes when interrupted, is retried after a failure, and is copied instead of trained
again when another study already ran the same recipe (``--reuse``)."""

from __future__ import annotations

import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from n2m_drake.cli import StopSignalError, UserError
from n2m_drake.experiments.n2m_tables import load_json
from n2m_drake.experiments.study_spec import Variant, studies
from n2m_drake.n2m.inference import INFERENCE_VERSION
from n2m_drake.n2m.train_config import budget_minutes
from n2m_drake.n2m.train_config import parse_args as parse_train_args
from n2m_drake.runs import write_atomic, write_json

# A training of a few steps; the variant's own flags come after these and win.
QUICK_TRAIN_ARGS = ("--epochs", "2", "--batch_size", "4", "--items_per_epoch", "8",
                    "--max_val_items", "8", "--num_workers", "0", "--max_minutes", "5")  # fmt: skip
# n2m.train flags the study sets itself: not accepted in --train_args.
RESERVED_FLAGS = {
    "--task", "--data", "--output_dir", "--copy_to", "--resume", "--debug", "--seed", "--cache_dir"
}  # fmt: skip


def shared_train_args(text: str, study: str) -> list[str]:
    """``--train_args`` as a list; a flag the study sets itself (or varies) is refused."""
    try:
        argv = shlex.split(text)
    except ValueError as e:
        raise UserError(f"--train_args {text!r}: {e}") from None
    varied = {flag for flags in studies(None)[study].flags.values() for flag in flags[::2]}
    clash = sorted({a.split("=", 1)[0] for a in argv} & (RESERVED_FLAGS | varied))
    if clash:
        raise UserError(f"--train_args: {', '.join(clash)} is set by the study itself")
    return argv


def train_argv(variant: Variant, args, train_dir: Path) -> list[str]:
    """The n2m.train flags of a fresh run of `variant` (its own flags last, so they win)."""
    argv = ["--task", args.task, "--data", str(args.data), "--output_dir", str(train_dir)]
    if args.quick:
        argv += QUICK_TRAIN_ARGS
    return argv + shared_train_args(args.train_args, args.study) + list(variant.train_args)


def timeout_s(argv: list[str]) -> float | None:
    """Twice the run's time budget + 15 min (None: the run has no budget); flags n2m.train
    would refuse are a UserError here, before any work."""
    try:
        budget = budget_minutes(parse_train_args(argv).max_minutes)
    except SystemExit:
        raise UserError(f"n2m.train refuses {shlex.join(argv)} (its message above)") from None
    return None if budget is None else 60.0 * (2 * budget + 15)


def _run_dirs(train_dir: Path) -> list[Path]:
    """Resumable run directories (a last checkpoint and its metrics), newest last."""
    runs = [c.parent for c in train_dir.glob("*/*/checkpoint_last.pt")]
    runs = [r for r in runs if (r / "metrics.json").is_file()]
    return sorted(runs, key=lambda p: p.stat().st_mtime)


#: n2m.train settings that are paths: compared as resolved paths (``./x`` is ``x``).
PATH_SETTINGS = ("data", "pretrained")


def recipe(argv: list[str]) -> dict:
    """What a run of these n2m.train flags is: every setting n2m.train reads from them (its
    defaults filled in, so ``--encoder point_bert`` is the run without the flag; paths
    resolved) but ``--output_dir``, which says where the run lives. Two variants of one recipe
    are the same training run."""
    settings = vars(parse_train_args(argv))
    settings.pop("output_dir", None)
    for key in PATH_SETTINGS:
        if settings.get(key):
            settings[key] = str(Path(settings[key]).resolve())
    return settings


def finished_summary(output: Path, trials: int, scene: dict, checkpoint: Path) -> dict | None:
    """The N2M summary of a finished evaluation in `output`: all `trials` trials of
    `checkpoint`, none a trial error, in the study's scenes (`scene`) and by the current
    inference; else None."""
    result = load_json(output) or {}
    params = result.get("params", {})
    summary = result.get("summary", {}).get("n2m")
    if (
        not summary
        or summary["trials"] != trials
        or summary.get("trial_errors", 0)
        or params.get("checkpoint") != str(checkpoint)
        or params.get("n2m_inference") != INFERENCE_VERSION
        or not _in_scene(params, scene)
    ):
        return None
    return summary


def _in_scene(params: dict, scene: dict) -> bool:
    """Whether trials of run parameters `params` were run in `scene` (its `SCENE_KEYS`)."""
    return all(params.get(k) == v for k, v in scene.items())


def copy_trials(
    source: Path, target: Path, trials: int, scene: dict, checkpoint: Path | None = None
) -> bool:
    """Copies the closed-loop trials file `source` to `target` when they were run in `scene`
    (`SCENE_KEYS`) and are at most `trials` (a study would refuse more), as trials of
    `checkpoint` when given (the same bytes under another name); whether it did (a `target`
    already there is kept)."""
    result = load_json(source)
    if not result or target.exists():
        return False
    params = result.get("params", {})
    done = max((entry["trials"] for entry in result.get("summary", {}).values()), default=0)
    if done > trials or not _in_scene(params, scene):
        return False
    if checkpoint is not None:
        for entry in (result, params):
            entry["checkpoint"] = str(checkpoint)
    write_json(target, result)
    return True


def reuse_baselines(sources, target: Path, trials: int, scene: dict) -> None:
    """Copies the first of the `sources` studies' baseline trials that were run in `scene`
    (the same unseen scenes and policy: the Oracle and Reachability columns are the same
    trials) to `target`, when it does not exist yet; the study's reposition run resumes them."""
    for source in map(Path, sources):
        if copy_trials(source / "reposition" / "baselines.json", target, trials, scene):
            print(f"[study] baselines: {source}'s, copied", flush=True)
            return


def reuse_variant(
    variant: Variant, fresh: list[str], out_dir: Path, sources, trials: int, scene: dict,
    data: dict | None,
) -> dict | None:  # fmt: skip
    """Copies a finished run of the same recipe as `fresh` from another study's folder
    (`sources`, searched in order) instead of training it again: its metrics and config, its
    checkpoint while it is still there (study checkpoints are not committed), and its
    closed-loop trials when they were run in the same scenes (`scene`: the `SCENE_KEYS` of this
    study's trials; at most `trials` of them) — their checkpoint is the same file, renamed. A
    source without its checkpoint is used only when its trials are all there. Returns the
    metrics (``recaptured`` as in `train_variant`), or None when no run matches (a run on other
    rollouts, by `data`, does not)."""
    wanted = recipe(fresh)
    for source in map(Path, sources):
        for stamp in sorted((source / "checkpoints").glob("*.study.json")):
            name = stamp.name.removesuffix(".study.json")
            origin = source / "checkpoints" / name
            metrics = load_json(Path(f"{origin}.metrics.json"))
            stored = load_json(stamp) or {}
            try:
                same = metrics is not None and recipe(stored.get("train_argv", [])) == wanted
            except SystemExit:  # flags this n2m.train no longer takes: another recipe
                same = False
            theirs = (stored.get("data") or {}).get("outcomes")
            if not same or (data and theirs and theirs != data["outcomes"]):
                continue
            has_checkpoint = Path(f"{origin}.pt").is_file()
            their_trials = source / "reposition" / f"{name}.json"
            if not has_checkpoint and not finished_summary(
                their_trials, trials, scene, Path(f"{origin}.pt")
            ):
                continue  # neither a checkpoint to judge nor its judgement: train instead
            if theirs is None:
                print(f"[study] {variant.name}: {origin} did not record its rollouts; its "
                      f"--data is the same path", flush=True)  # fmt: skip
            here = out_dir / "checkpoints" / variant.name
            write_json(
                Path(f"{here}.study.json"),
                {"train_argv": fresh, "data": stored.get("data"), "reused_from": str(origin)},
            )
            for suffix in (".pt", ".config.json"):
                if Path(f"{origin}{suffix}").is_file():
                    write_atomic(f"{here}{suffix}", Path(f"{origin}{suffix}").read_bytes())
            target = out_dir / "reposition" / f"{variant.name}.json"
            copy_trials(their_trials, target, trials, scene, Path(f"{here}.pt"))
            write_json(Path(f"{here}.metrics.json"), metrics)  # last: the run is finished
            print(f"[study] {variant.name}: the same run as {origin}, copied", flush=True)
            return checked_metrics(variant.name, metrics, stored.get("data"), data)
    if sources:
        print(f"[study] {variant.name}: no run of its recipe in --reuse; training", flush=True)
    return None


def data_changed(name: str, stored: dict | None, data: dict | None) -> bool:
    """Whether a variant trained on `stored` (its collection's `fingerprint`, None when not
    recorded) is now given `data` with the same rollouts captured anew (True: its figures are
    of the earlier captures); other rollouts are refused (the fingerprint covers every rollout
    of the collection: one extended since is other rollouts too)."""
    if not stored or not data:
        return False
    if stored["outcomes"] != data["outcomes"]:
        raise UserError(
            f"--data holds other rollouts than {name} was trained on ({stored['rollouts']} "
            f"then, {data['rollouts']} now: recollected differently or extended); use the "
            "collection it was trained on, or another --output_dir"
        )
    if stored["captures"] != data["captures"]:
        print(f"[study] {name}: the rollouts were captured anew since it was trained", flush=True)
        return True
    return False


def checked_metrics(name: str, metrics: dict, stored: dict | None, data: dict | None) -> dict:
    """A finished variant's `metrics`, with ``recaptured`` when it was trained on `stored`
    captures of the rollouts `data` now holds anew (`data_changed`, which refuses others)."""
    return metrics | {"recaptured": True} if data_changed(name, stored, data) else metrics


def check_stamp(variant: Variant, args, out_dir: Path, data: dict | None) -> None:
    """Refuses, before any work, a variant of `out_dir` trained with other flags or on other
    rollouts than this run would use (`data_changed`)."""
    fresh = train_argv(variant, args, out_dir / "train" / variant.name)
    timeout_s(fresh)  # flags n2m.train would refuse
    stored = load_json(out_dir / "checkpoints" / f"{variant.name}.study.json")
    if stored is None:
        return
    if stored.get("train_argv") != fresh:
        raise UserError(
            f"--output_dir {out_dir}: {variant.name} was trained with other flags "
            f"({shlex.join(stored.get('train_argv', []))}); use another --output_dir"
        )
    data_changed(variant.name, stored.get("data"), data)


def train_variant(
    variant: Variant, args, out_dir: Path, trials: int, scene: dict, data: dict | None
) -> dict:
    """Trains (or resumes, or copies from ``args.reuse``: `reuse_variant`) one variant on the
    collection of fingerprint `data` (`check_stamp` has passed); its checkpoint's metrics (with
    ``recaptured`` when the collection was captured anew since: `data_changed`), or
    ``{"train_error": …}``. `trials`, `scene`: what its closed-loop judgement will be."""
    checkpoint = out_dir / "checkpoints" / f"{variant.name}.pt"
    train_dir = out_dir / "train" / variant.name
    fresh = train_argv(variant, args, train_dir)
    stamp = checkpoint.with_suffix(".study.json")
    stored = load_json(stamp)
    metrics = load_json(checkpoint.with_suffix(".metrics.json"))
    if metrics is not None:
        return checked_metrics(variant.name, metrics, (stored or {}).get("data"), data)
    if args.reuse and not _run_dirs(train_dir):
        metrics = reuse_variant(variant, fresh, out_dir, args.reuse, trials, scene, data)
        if metrics is not None:
            return metrics
    write_json(stamp, {"train_argv": fresh, "data": data})
    runs = _run_dirs(train_dir)
    argv = ["--resume", str(runs[-1])] if runs else fresh
    # One view cache for the study: its variants train on the same rollouts, and those with
    # the same seed and view settings share entries (exact: no result depends on it).
    cache = out_dir / "viewpoint_cache"
    cmd = [sys.executable, "-m", "n2m_drake.n2m.train", *argv, "--no_progress",
           "--copy_to", str(checkpoint), "--cache_dir", str(cache)]  # fmt: skip
    log = out_dir / "train" / f"{variant.name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"[study] train {variant.name}: {shlex.join(cmd[1:])}", flush=True)
    timeout = timeout_s(fresh)
    with open(log, "a") as f:
        f.write("+ " + shlex.join(cmd) + "\n")
        f.flush()
        try:
            code = subprocess.run(
                cmd, stdout=f, stderr=subprocess.STDOUT, check=False, timeout=timeout
            ).returncode
        except subprocess.TimeoutExpired:
            f.write(f"timed out after {timeout / 60:.0f} min\n")
            code = "timeout"
    signum = stop_signal(code)
    if signum is not None:  # stopped (the study's group or the training itself): resumable
        raise StopSignalError(
            signum, f"{variant.name}'s training was stopped by a signal; the same command resumes"
        )
    metrics = load_json(checkpoint.with_suffix(".metrics.json"))
    if code != 0 or metrics is None:
        if runs:  # a run that does not resume is set aside: the next study run starts afresh
            runs[-1].rename(runs[-1].with_name(f"{runs[-1].name}.failed-{time.time_ns()}"))
        lines = [line for line in log.read_text().splitlines() if line.strip()]
        return {"train_error": f"exit {code}: {lines[-1] if lines else 'no output'}"}
    return metrics


def stop_signal(code) -> int | None:
    """The stop signal (SIGTERM / SIGINT) a training's exit status says it was stopped by:
    n2m.train exits with 128 + the signal (`cli.run_main`), a process killed outright with
    minus the signal; None for any other status (a failure or success)."""
    if not isinstance(code, int):
        return None
    for signum in (signal.SIGTERM, signal.SIGINT):
        if code in (128 + signum, -signum):
            return int(signum)
    return None


def budget_cut(metrics: dict) -> bool | None:
    """Whether the time budget (``--max_minutes``) stopped the variant's training before the
    epochs it asked for (its result then depends on the machine's load); None when its metrics
    predate the record (``requested_epochs``)."""
    requested = metrics.get("requested_epochs")
    if requested is None:
        return None
    return metrics.get("epochs_done", 0) < requested
