"""Reposition trials: the predicted pose is where the policy starts, in the same scene."""

import json
import shutil

import pytest

from n2m_drake.cli import UserError
from n2m_drake.experiments import reposition
from n2m_drake.scenario import ScenarioError
from n2m_drake.scene import SceneGroup


def test_oracle_pose_lets_the_expert_succeed(tmp_path):
    out = tmp_path / "r.json"
    argv = ["--task", "pick", "--predictors", "oracle", "stay", "--trials", "1",
            "--policy", "expert", "--output", str(out), "--workers", "1"]  # fmt: skip
    assert reposition.main(argv) == 0
    result = json.loads(out.read_text())
    (trial,) = result["trials"]
    assert trial["oracle"]["success"], trial
    assert trial["stay"]["pose"] == trial["navigation_pose"]
    assert result["summary"]["oracle"]["successes"] == 1
    assert "experiments.reposition" in result["command"]
    # Scenes never used for training: collections use base seeds below 1000.
    assert trial["seed"] == reposition.DEFAULT_SEED * 1_000_000


def _row(i, **outcomes):
    row = {"trial": i, "seed": i, "navigation_pose": [0.0, 0.0, 0.0]}
    for name, (success, mode) in outcomes.items():
        row[name] = {"success": success, "reason": None if success else "timeout", "mode": mode}
    return row


def test_summary_of_hand_made_trials():
    rows = [
        _row(0, n2m=(True, 0), oracle=(True, 0)),
        _row(1, n2m=(True, 1), oracle=(True, 1)),
        _row(2, n2m=(False, 1), oracle=(True, 0)),
        {**_row(3, oracle=(False, 1)), "n2m": {"success": False, "reason": "no_pose"}},
    ]
    summary = reposition.summarize(rows, ["n2m", "oracle"], num_modes=2)
    assert summary["n2m"]["successes"] == 2 and summary["n2m"]["trials"] == 4
    assert summary["n2m"]["success_rate"] == 0.5 and summary["n2m"]["no_pose"] == 1
    assert summary["n2m"]["mode_counts"] == [1, 2]  # the no-pose trial has no mode
    assert summary["oracle"]["successes"] == 3 and summary["oracle"]["mode_counts"] == [2, 2]
    lo, hi = summary["oracle"]["ci95"]
    assert 0.0 < lo < 0.75 < hi <= 1.0


def test_resume_redoes_nothing_and_refuses_other_parameters(tmp_path, monkeypatch):
    done = []

    def fake(trial):
        done.append(trial.index)
        return _row(trial.index, oracle=(trial.index % 2 == 0, 0))

    monkeypatch.setattr(reposition, "run_reposition_trial", fake)
    out = tmp_path / "r.json"
    kwargs = {"workers": 0, "output": out}
    reposition.run("pick", ["oracle"], 3, 5, "expert", **kwargs)
    assert done == [0, 1, 2]
    result = reposition.run("pick", ["oracle"], 5, 5, "expert", **kwargs)
    assert done == [0, 1, 2, 3, 4]
    assert result["summary"]["oracle"]["successes"] == 3
    assert json.loads(out.read_text())["summary"]["oracle"]["trials"] == 5
    with pytest.raises(UserError, match="same parameters"):
        reposition.run("pick", ["oracle"], 5, 6, "expert", **kwargs)


def test_a_layout_reaches_every_trial_and_is_part_of_the_parameters(tmp_path, monkeypatch):
    layouts = []

    def fake(trial):
        layouts.append(trial.layout)
        return _row(trial.index, oracle=(True, 0))

    monkeypatch.setattr(reposition, "run_reposition_trial", fake)
    out = tmp_path / "r.json"
    result = reposition.run(
        "drop", ["oracle"], 2, 5, "expert", workers=0, output=out, layout="pick_drop"
    )
    assert layouts == ["pick_drop", "pick_drop"] and result["params"]["layout"] == "pick_drop"
    with pytest.raises(UserError, match="same parameters"):  # drop's own scenes: another run
        reposition.run("drop", ["oracle"], 2, 5, "expert", workers=0, output=out)
    with pytest.raises(ScenarioError, match="not 'close_drawer'"):
        reposition.run("close_drawer", ["oracle"], 1, 5, "expert", workers=0, layout="pick_drop")


def test_an_appearance_group_keeps_the_layout_and_gives_each_trial_its_colours(
    tmp_path, monkeypatch
):
    seen = []

    def fake(trial):
        seen.append(trial.overrides)
        return _row(trial.index, oracle=(True, 0))

    monkeypatch.setattr(reposition, "run_reposition_trial", fake)
    out = tmp_path / "r.json"
    group = SceneGroup("appearance", layout_seed=3)
    result = reposition.run("pick", ["oracle"], 2, 5, "expert", workers=0, output=out, scenes=group)
    assert seen == [
        "{layout_seed: 3, appearance_seed: 5000000}",
        "{layout_seed: 3, appearance_seed: 5000001}",
    ]
    assert result["params"]["scenes"] == {"vary": "appearance", "layout_seed": 3}
    with pytest.raises(UserError, match="same parameters"):  # the default group: other scenes
        reposition.run("pick", ["oracle"], 2, 5, "expert", workers=0, output=out)
    with pytest.raises(UserError, match="no scene count"):
        reposition.run(
            "pick", ["oracle"], 1, 5, "expert", workers=0, scenes=SceneGroup(count=2, per_scene=1)
        )


def test_a_retrained_policy_at_the_same_path_does_not_resume(tmp_path, monkeypatch):
    monkeypatch.setattr(reposition, "run_reposition_trial", lambda t: _row(t.index, oracle=(1, 0)))
    policy = tmp_path / "cnn.pt"
    shutil.copyfile("artifacts/policies/pick/cnn.pt", policy)
    out = tmp_path / "r.json"
    reposition.run("pick", ["oracle"], 2, 5, str(policy), workers=0, output=out)
    reposition.run("pick", ["oracle"], 2, 5, str(policy), workers=0, output=out)  # resumes
    shutil.copyfile("artifacts/policies/drop/cnn.pt", policy)  # another network, same path
    with pytest.raises(UserError, match="same parameters"):
        reposition.run("pick", ["oracle"], 2, 5, str(policy), workers=0, output=out)


def test_a_trial_that_fails_every_attempt_is_a_recorded_failure(tmp_path, monkeypatch):
    def flaky(trial):
        if trial.index == 1:
            raise RuntimeError("simulation diverged")
        return _row(trial.index, oracle=(True, 0))

    monkeypatch.setattr(reposition, "run_reposition_trial", flaky)
    out = tmp_path / "r.json"
    result = reposition.run("pick", ["oracle"], 3, 5, "expert", workers=0, output=out)
    row = result["trials"][1]
    assert row["oracle"] == {"success": False, "reason": "trial_error", "pose": None}
    assert "simulation diverged" in row["error"] and row["attempts"] == 2
    summary = result["summary"]["oracle"]
    assert (summary["successes"], summary["trials"], summary["trial_errors"]) == (2, 3, 1)
    # A rerun tries the failed trial again (a transient failure is not kept for good) and
    # reports only the trials asked for.
    monkeypatch.setattr(reposition, "run_reposition_trial", lambda t: _row(t.index, oracle=(1, 0)))
    result = reposition.run("pick", ["oracle"], 3, 5, "expert", workers=0, output=out)
    assert result["summary"]["oracle"]["successes"] == 3
    assert "error" not in result["trials"][1] and result["trials"][1]["navigation_pose"]
    with pytest.raises(UserError, match="already holds 3 trials"):  # no silent truncation
        reposition.run("pick", ["oracle"], 2, 5, "expert", workers=0, output=out)


def _columns(calls):
    """A fake trial that records which predictors it was asked for."""

    def fake(trial):
        calls.append((trial.index, trial.predictors))
        return _row(trial.index, **{name: (True, 0) for name in trial.predictors})

    return fake


@pytest.fixture
def n2m_run(tmp_path, monkeypatch):
    """Fake trials recording their columns, a fake N2M checkpoint file, the run's kwargs."""
    calls = []
    monkeypatch.setattr(reposition, "run_reposition_trial", _columns(calls))
    monkeypatch.setattr(reposition, "trial_predictor", lambda *a, **k: None)  # no real network
    checkpoint = tmp_path / "n2m.pt"
    checkpoint.write_bytes(b"first")
    out = tmp_path / "r.json"
    return calls, checkpoint, {"workers": 0, "output": out, "checkpoint": str(checkpoint)}


def test_a_retrained_checkpoint_reruns_its_column_alone(n2m_run):
    calls, checkpoint, kwargs = n2m_run
    out = kwargs["output"]
    reposition.run("pick", ["n2m", "oracle"], 2, 5, "expert", **kwargs)
    assert calls == [(0, ("n2m", "oracle")), (1, ("n2m", "oracle"))]
    first = json.loads(out.read_text())
    calls.clear()
    checkpoint.write_bytes(b"retrained")  # same path, other weights
    result = reposition.run("pick", ["n2m"], 2, 5, "expert", **kwargs)
    assert calls == [(0, ("n2m",)), (1, ("n2m",))]  # the oracle's column is kept
    assert result["predictors"] == ["n2m", "oracle"]
    assert result["params"]["checkpoint_sha256"] != first["params"]["checkpoint_sha256"]
    assert [t["oracle"] for t in result["trials"]] == [t["oracle"] for t in first["trials"]]
    calls.clear()
    result = reposition.run("pick", ["n2m", "oracle"], 2, 5, "expert", command="c3", **kwargs)
    assert calls == []  # nothing left to run
    assert result["commands"] == ["c3"]  # the earlier calls gave no command


def test_a_new_inference_version_reruns_the_n2m_column_alone(n2m_run, monkeypatch):
    calls, _, kwargs = n2m_run
    out = kwargs["output"]
    reposition.run("pick", ["n2m", "oracle"], 2, 5, "expert", **kwargs)
    assert json.loads(out.read_text())["params"]["n2m_inference"] == reposition.INFERENCE_VERSION
    calls.clear()
    monkeypatch.setattr(reposition, "INFERENCE_VERSION", reposition.INFERENCE_VERSION + 1)
    result = reposition.run("pick", ["n2m", "oracle"], 2, 5, "expert", **kwargs)
    assert calls == [(0, ("n2m",)), (1, ("n2m",))]  # same weights, other inference: rerun
    assert result["params"]["n2m_inference"] == reposition.INFERENCE_VERSION


def test_added_predictors_fill_in_the_finished_trials_and_none_are_dropped(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(reposition, "run_reposition_trial", _columns(calls))
    out = tmp_path / "r.json"
    reposition.run("pick", ["oracle"], 2, 5, "expert", workers=0, output=out, command="c1")
    calls.clear()
    result = reposition.run(
        "pick", ["oracle", "stay"], 3, 5, "expert", workers=0, output=out, command="c2"
    )
    assert result["commands"] == ["c1", "c2"]  # the file says how each column was made
    assert calls == [(0, ("stay",)), (1, ("stay",)), (2, ("oracle", "stay"))]
    assert result["summary"]["stay"]["trials"] == result["summary"]["oracle"]["trials"] == 3
    result = reposition.run("pick", ["stay"], 3, 5, "expert", workers=0, output=out)
    assert set(result["summary"]) == {"oracle", "stay"}  # asking for fewer keeps the rest


def test_mobipi_without_demonstrations_is_a_clear_error(tmp_path):
    with pytest.raises(UserError, match="--mobipi_demos"):
        reposition.run("pick", ["mobipi"], 1, 5, "expert", workers=0,
                       mobipi_demos=str(tmp_path / "none"))  # fmt: skip


def test_ray_and_local_backends_give_the_same_rows(tmp_path):
    pytest.importorskip("ray")

    def rows(backend):
        result = reposition.run("drop", ["stay"], 4, 5, "expert", workers=2, backend=backend,
                                output=tmp_path / f"{backend}.json")  # fmt: skip
        for row in result["trials"]:
            row["stay"].pop("predict_s")  # wall time, not a result
        return result["trials"]

    local = rows("local")
    assert len(local) == 4
    assert rows("ray") == local
