"""SIGTERM and Ctrl-C to a real 2-worker collection (issue #13): the workers are terminated,
nothing is orphaned, every file the manifest lists loads, the exit is prompt, non-zero and one
line, and a resumed run redoes nothing that had finished.

The CLIs run as ``python -m`` on the drop task (the quickest expert) with tiny budgets. One
test waits for a real trial to finish before SIGTERM; the others start from a directory that
already holds a finished trial and signal once both workers are busy, so they cost one real
trial (the resumed one) or none."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from n2m_drake.n2m.data.rollouts import load_rollout
from n2m_drake.paths import REPO_ROOT
from n2m_drake.policies.demos import DemoWriter, Episode, load_episode

DEMOS = ["n2m_drake.policies.collect_demos", "--task", "drop"]
ROLLOUTS = ["n2m_drake.n2m.data.collect", "--task", "drop"]


def _stat_fields(pid: int) -> list[str] | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _alive(pid: int) -> bool:
    fields = _stat_fields(pid)
    return fields is not None and fields[0] != "Z"  # a zombie has exited


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        fields = _stat_fields(int(entry.name)) if entry.name.isdigit() else None
        if fields:
            children.setdefault(int(fields[1]), []).append(int(entry.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def _entries(out: Path) -> list[dict]:
    try:
        manifest = json.loads((out / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError):
        return []
    return manifest.get("episodes", manifest.get("rollouts", []))


def _file_stats(out: Path, entries: list[dict]) -> dict[str, tuple[int, int]]:
    return {
        e["file"]: ((out / e["file"]).stat().st_mtime_ns, (out / e["file"]).stat().st_ino)
        for e in entries
        if e["file"]
    }


def _seed_demo(out: Path) -> None:
    """Episode 0, finished (synthetic content), in a directory that records no collection
    parameters (so any resume is accepted)."""
    rng = np.random.default_rng(0)
    DemoWriter(out, "drop").add(
        0,
        Episode(
            images=rng.integers(0, 255, (2, 96, 96, 3), dtype=np.uint8),
            proprio=np.zeros((2, 6), np.float32),
            actions=np.zeros((2, 5), np.float32),
            X_WB=np.zeros(3),
            seed=0,
            success=True,
        ),
    )


def _run_and_signal(module_argv, out, signum, *, wait_for_a_trial: bool) -> list[dict]:
    """Starts the 2-worker collection, signals it (SIGTERM to the main process, SIGINT to
    the process group like Ctrl-C) once a trial finished or both workers are busy, checks the
    shutdown and returns the manifest's entries."""
    process = subprocess.Popen(
        [sys.executable, "-m", *module_argv, "--output_dir", str(out), "--workers", "2"],
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    before = len(_entries(out))
    children: set[int] = set()
    try:
        deadline, busy_since = time.monotonic() + 300, None
        while True:
            assert process.poll() is None, process.communicate()[1]
            assert time.monotonic() < deadline, "the collection did not get going"
            children |= _descendants(process.pid)
            if wait_for_a_trial and len(_entries(out)) > before:
                break
            # Two workers and the resource tracker: give the workers a moment to start.
            if not wait_for_a_trial and len(children) >= 3:
                busy_since = busy_since or time.monotonic()
                if time.monotonic() - busy_since > 3.0:
                    break
            time.sleep(0.2)
        children |= _descendants(process.pid)
        assert len(children) >= 2
        if signum == signal.SIGINT:
            os.killpg(process.pid, signal.SIGINT)
        else:
            os.kill(process.pid, signal.SIGTERM)
        t0 = time.monotonic()
        _, err = process.communicate(timeout=120)
        assert time.monotonic() - t0 < 15.0  # prompt: the workers are not awaited
        assert process.returncode == 128 + signum
        assert "Traceback" not in err, err
        last = [line for line in err.replace("\r", "\n").splitlines() if line.strip()][-1]
        name = signal.Signals(signum).name
        assert last.startswith(f"python -m {module_argv[0]}: error: stopped by {name}: "), last
        assert "the same command resumes" in last
        deadline = time.monotonic() + 15
        while any(_alive(pid) for pid in children) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [pid for pid in children if _alive(pid)], "orphaned processes"
    finally:
        for pid in [process.pid, *children]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    entries = _entries(out)
    load = load_episode if "collect_demos" in module_argv[0] else load_rollout
    for entry in entries:
        if entry["file"]:
            load(out / entry["file"])
    return entries


def _resume_redoes_nothing_finished(module_argv, out, finished: list[dict], total: int = 2) -> None:
    """Resumes in one process with a budget of `total` trials in all: it runs what is
    missing."""
    before = _file_stats(out, finished)
    command = [sys.executable, "-m", *module_argv, "--output_dir", str(out), "--workers", "1"]
    subprocess.run(command, cwd=REPO_ROOT, check=True, timeout=300, capture_output=True)
    after = _entries(out)
    assert len(after) == total  # the budget is complete
    by_index = {e["index"]: e for e in after}
    assert all(by_index[e["index"]] == e for e in finished)
    assert {f: s for f, s in _file_stats(out, after).items() if f in before} == before


def test_sigterm_to_collect_demos_keeps_a_finished_trial_and_resume_redoes_none(tmp_path):
    out = tmp_path / "demos"
    # Four demos on two workers: when the first is written, work is still in flight (with
    # two, both could finish before the signal lands and the run exit 0).
    finished = _run_and_signal([*DEMOS, "--num", "4"], out, signal.SIGTERM, wait_for_a_trial=True)
    assert finished and all(e["file"] for e in finished) and len(finished) < 4
    _resume_redoes_nothing_finished([*DEMOS, "--num", "4"], out, finished, total=4)


def test_sigterm_to_n2m_collect_stops_busy_workers_and_resume_redoes_none(
    tmp_path, rollout_factory
):
    out = tmp_path / "rollouts"
    # Two attempts in flight, one per worker, when SIGTERM comes: both are lost ...
    budget = ["--successes", "3", "--max_attempts", "3"]
    assert _run_and_signal([*ROLLOUTS, *budget], out, signal.SIGTERM, wait_for_a_trial=False) == []
    manifest = json.loads((out / "manifest.json").read_text())  # flushed, with its parameters
    assert manifest["task"] == "drop" and manifest["collect"]["base_seed"] == 0
    # ... and one finished trial (synthetic content) stands in the directory: a resume with
    # a budget of 2 attempts runs the other one only.
    rollout_factory(out, 1, task="drop")
    _resume_redoes_nothing_finished(
        [*ROLLOUTS, "--successes", "2", "--max_attempts", "2"], out, _entries(out)
    )


def test_ctrl_c_to_collect_demos_exits_promptly_keeping_finished_episodes(tmp_path):
    out = tmp_path / "demos"
    _seed_demo(out)
    kept = _file_stats(out, _entries(out))
    finished = _run_and_signal([*DEMOS, "--num", "3"], out, signal.SIGINT, wait_for_a_trial=False)
    assert [e["index"] for e in finished][:1] == [0]
    assert {f: s for f, s in _file_stats(out, finished).items() if f in kept} == kept
