"""N2M studies: the variants each study trains, aggregation over seeds on hand-made runs, a
failed training recorded (not fatal), and a --quick ablation end to end."""

import json
import subprocess
from pathlib import Path

import pytest

from n2m_drake.cli import StopSignalError, UserError
from n2m_drake.experiments import study, study_train
from n2m_drake.n2m.inference import INFERENCE_VERSION
from n2m_drake.n2m.train_config import parse_args as parse_train_args
from n2m_drake.paths import shipped_policy


def test_data_efficiency_trains_every_count_with_every_seed():
    runs = study.variants("data_efficiency", seeds=3, quick=False)
    # Seed-major: a whole curve at seed 0 comes first.
    assert [(v.value, v.seed) for v in runs[:6]] == [
        ("5", 0), ("10", 0), ("20", 0), ("40", 0), ("70", 0), ("5", 1)]  # fmt: skip
    assert len(runs) == 5 * 3 and len({v.name for v in runs}) == 15
    assert runs[6].name == "data_efficiency_10_s1"
    assert runs[6].train_args == ("--max_rollouts", "10", "--seed", "1")
    # Ablations train each value once unless --seeds says more; then seed 0 keeps the name
    # its runs always had; --quick keeps the first two values, one seed.
    assert [v.name for v in study.variants("viewpoints", None, False)] == [
        f"viewpoints_{m}" for m in ("0", "10", "30", "100", "300", "1000")]  # fmt: skip
    two = study.variants("positional", 2, False)
    assert [(v.name, v.seed) for v in two] == [
        ("positional_on", 0), ("positional_off", 0), ("positional_on_s1", 1),
        ("positional_off_s1", 1)]  # fmt: skip
    assert two[3].train_args[-2:] == ("--seed", "1")
    assert len(study.variants("data_efficiency", None, False)) == 5 * 3  # seeded: 3 by default
    assert study.study_seeds("encoder", None, False) == 1
    assert study.study_seeds("encoder", 2, True) == 1
    quick = study.variants("data_efficiency", 3, quick=True)
    assert [(v.value, v.seed) for v in quick] == [("5", 0), ("10", 0)]
    off = study.variants("positional", 1, False)[1]
    assert off.train_args == ("--rotation_deg", "0", "--translation_m", "0", "--seed", "0")
    with pytest.raises(UserError, match="--pretrained"):
        study.variants("pretrained", 1, False)
    pre = study.variants("pretrained", 1, False, pretrained="enc.pt")
    assert pre[0].train_args[:2] == ("--pretrained", "enc.pt") and pre[1].train_args[0] == "--seed"


def test_generalization_trains_on_the_first_scenes_and_tests_in_the_collections_group(tmp_path):
    runs = study.variants("generalization", seeds=2, quick=False)
    assert [v.value for v in runs[:5]] == ["1", "2", "3", "4", "5"]
    assert runs[6].train_args == ("--max_scenes", "2", "--seed", "1")
    manifest = {"collect": {"scenes": {"vary": "appearance", "layout_seed": 4, "count": 5,
                                       "per_scene": 10}}}  # fmt: skip
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    group = study.evaluation_scenes("generalization", tmp_path, quick=False)
    assert group.overrides(None, 77) == "{layout_seed: 4, appearance_seed: 77}"
    assert study.evaluation_scenes("viewpoints", tmp_path, quick=False).params() == {
        "vary": "layout"
    }
    manifest["collect"]["scenes"]["count"] = 3  # too few scenes for 1 … 5 (enough for --quick)
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    assert study.evaluation_scenes("generalization", tmp_path, quick=True).vary == "appearance"
    with pytest.raises(UserError, match="--scenes 5"):
        study.evaluation_scenes("generalization", tmp_path, quick=False)


def _row(value, seed, rate, nll=-1.0):
    return {"variant": f"v{value}_{seed}", "value": value, "seed": seed, "success_rate": rate,
            "successes": int(rate * 10), "trials": 10, "epochs": 20, "train_minutes": 30.0,
            "best_val_nll": nll}  # fmt: skip


def test_aggregation_over_seeds_of_hand_made_runs():
    failed = {"variant": "v10_1", "value": "10", "seed": 1, "train_error": "exit 1: boom"}
    rows = [_row("5", 0, 0.2), _row("5", 1, 0.4), _row("10", 0, 0.9), failed]
    baselines = {"summary": {"oracle": {"success_rate": 1.0, "trials": 10},
                             "reachability": {"success_rate": 0.5, "trials": 10}}}  # fmt: skip
    agg = study.aggregate("data_efficiency", rows, baselines)
    five, ten = agg["values"]["5"], agg["values"]["10"]
    assert five["success_mean"] == pytest.approx(0.3)
    assert five["success_std"] == pytest.approx(0.1414, abs=1e-3)
    assert (five["runs"], five["trials"], five["train_errors"]) == (2, 20, 0)
    assert (ten["runs"], ten["success_std"], ten["train_errors"]) == (1, None, 1)
    assert agg["baselines"]["oracle"]["success_rate"] == 1.0
    result = {"aggregate": agg, "factor": "successful rollouts"}
    lines = study.table(result)
    assert "| 5 | 2 | 0.30 ± 0.14 | 20 | 20 | 30.0 | -1.00 |" in lines
    assert "| 10 | 1 (1 failed) | 0.90 | 10 | 20 | 30.0 | -1.00 |" in lines
    assert "| reachability (reference) | — | 0.50 | 10 | | | |" in lines


def test_a_run_the_time_budget_cut_is_counted_in_the_table():
    assert study.budget_cut({"epochs_done": 12, "requested_epochs": 25}) is True
    assert study.budget_cut({"epochs_done": 25, "requested_epochs": 25}) is False
    assert study.budget_cut({"epochs_done": 25}) is None  # metrics from before the record
    rows = [_row("5", 0, 0.2) | {"budget_cut": True}, _row("5", 1, 0.4) | {"budget_cut": False}]
    agg = study.aggregate("data_efficiency", rows, None)
    assert agg["values"]["5"]["budget_cut"] == 1
    lines = study.table({"aggregate": agg, "factor": "successful rollouts"})
    assert "| 5 | 2 (1 cut by the time budget) | 0.30 ± 0.14 | 20 | 20 | 30.0 | -1.00 |" in lines


def test_the_table_keeps_the_run_order_after_a_json_round_trip():
    rows = [_row("5", 0, 0.2), _row("10", 0, 0.9), _row("70", 0, 1.0)]
    agg = study.aggregate("data_efficiency", rows, None)
    result = json.loads(
        json.dumps({"aggregate": agg, "factor": "n", "runs": rows}, sort_keys=True)
    )  # as write_json stores it
    assert list(result["aggregate"]["values"]) == ["10", "5", "70"]
    body = [line.split(" |")[0] for line in study.table(result)[2:]]
    assert body == ["| 5", "| 10", "| 70"]


def _fake_reposition(calls):
    def run(task, predictors, trials, seed, policy, **kw):
        calls.append((predictors, kw["output"].name))
        summary = {p: {"success_rate": 1.0, "successes": trials, "trials": trials}
                   for p in predictors}  # fmt: skip
        params = study.reposition.scene_params(task, policy, seed, scenes=kw.get("scenes"))
        return {"summary": summary, "params": params}

    return run


def _argv(study_name, data, out, *more):
    return ["--study", study_name, "--task", "pick", "--data", str(data), "--quick",
            "--output_dir", str(out), *more]  # fmt: skip


def test_a_failed_training_is_recorded_and_the_study_goes_on(tmp_path, rollout_factory,
                                                             monkeypatch):  # fmt: skip
    rollout_factory(tmp_path / "data", 3, task="pick")
    calls = []
    monkeypatch.setattr(study.reposition, "run", _fake_reposition(calls))
    missing = tmp_path / "no_such_encoder.pt"
    argv = _argv("encoder", tmp_path / "data", tmp_path / "out", "--train_args",
                 f"--pretrained {missing}")  # fmt: skip
    assert study.main(argv) == 0
    result = json.loads((tmp_path / "out" / "results.json").read_text())
    assert [r["train_error"].split(":")[0] for r in result["runs"]] == ["exit 2", "exit 2"]
    assert "no_such_encoder.pt" in result["runs"][0]["train_error"]
    assert calls == [(["oracle", "reachability"], "baselines.json")]  # no N2M without a model
    assert result["aggregate"]["values"]["point_bert"]["train_errors"] == 1


def test_an_interrupted_training_resumes_its_run_directory(tmp_path, rollout_factory,
                                                           monkeypatch):  # fmt: skip
    rollout_factory(tmp_path / "data", 3, task="pick")
    out = tmp_path / "out"
    run_dir = out / "train" / "positional_on" / "2026-01-01" / "00-00-00_pick_point_bert_s0"
    run_dir.mkdir(parents=True)
    (run_dir / "checkpoint_last.pt").write_bytes(b"")
    (run_dir / "metrics.json").write_text("{}")
    commands = []

    def fake_train(cmd, **kw):
        commands.append(cmd)
        copy_to = Path(cmd[cmd.index("--copy_to") + 1])
        copy_to.parent.mkdir(parents=True, exist_ok=True)
        copy_to.write_bytes(b"checkpoint")
        copy_to.with_suffix(".metrics.json").write_text(json.dumps({"epochs_done": 3}))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(study_train.subprocess, "run", fake_train)
    monkeypatch.setattr(study.reposition, "run", _fake_reposition([]))
    assert study.main(_argv("positional", tmp_path / "data", out)) == 0
    on, off = commands
    assert on[on.index("--resume") + 1] == str(run_dir) and "--task" not in on
    assert "--resume" not in off and off[off.index("--seed") + 1] == "0"
    assert off[off.index("--copy_to") + 1].endswith("positional_off.pt")
    assert off[off.index("--rotation_deg") + 1] == "0"
    assert "--epochs" in off  # --quick: a training of a few steps, explicit flags (not --debug)


def test_a_stop_signal_stops_the_study_and_keeps_the_training_to_resume(
    tmp_path, rollout_factory, monkeypatch
):
    """SIGTERM reaching a training (exit 143) or the closed-loop trials is no failure of the
    variant: the study stops with it, the run directory stays for --resume, nothing is
    recorded as a train_error or eval_error."""
    rollout_factory(tmp_path / "data", 3, task="pick")
    out = tmp_path / "out"
    run_dir = out / "train" / "positional_on" / "2026-01-01" / "00-00-00_pick_point_bert_s0"
    run_dir.mkdir(parents=True)
    (run_dir / "checkpoint_last.pt").write_bytes(b"")
    monkeypatch.setattr(study.reposition, "run", _fake_reposition([]))
    monkeypatch.setattr(
        study_train.subprocess, "run", lambda cmd, **kw: subprocess.CompletedProcess(cmd, 143)
    )
    with pytest.raises(StopSignalError, match="positional_on's training was stopped"):
        study.main(_argv("positional", tmp_path / "data", out))
    assert run_dir.is_dir()  # not set aside as failed: the next run resumes it
    assert not (out / "results.json").exists()

    def fake_train(cmd, **kw):
        copy_to = Path(cmd[cmd.index("--copy_to") + 1])
        copy_to.write_bytes(b"checkpoint")
        copy_to.with_suffix(".metrics.json").write_text(json.dumps({"epochs_done": 3}))
        return subprocess.CompletedProcess(cmd, 0)

    def stopped(task, predictors, trials, seed, policy, **kw):
        if predictors == ["n2m"]:
            raise StopSignalError(15)
        return _fake_reposition([])(task, predictors, trials, seed, policy, **kw)

    monkeypatch.setattr(study_train.subprocess, "run", fake_train)
    monkeypatch.setattr(study.reposition, "run", stopped)
    with pytest.raises(StopSignalError):
        study.main(_argv("positional", tmp_path / "data", out))
    assert not (out / "results.json").exists()  # no eval_error row was written
    assert study_train.stop_signal(130) == 2 and study_train.stop_signal(-15) == 15
    assert study_train.stop_signal(1) is None and study_train.stop_signal("timeout") is None


def test_flags_that_clash_or_changed_are_refused(tmp_path, rollout_factory, monkeypatch):
    rollout_factory(tmp_path / "data", 3, task="pick")
    out, data = tmp_path / "out", tmp_path / "data"
    with pytest.raises(UserError, match="--max_rollouts is set by the study itself"):
        study.main(_argv("data_efficiency", data, out, "--train_args", "--max_rollouts 3"))
    with pytest.raises(UserError, match="--train_args"):
        study.main(_argv("encoder", data, out, "--train_args", "--lr '1e-3"))
    with pytest.raises(UserError, match="n2m.train refuses"):  # before any work
        study.main(_argv("encoder", data, out, "--train_args", "--batch_size 0"))
    assert not out.exists()
    stamp = out / "checkpoints" / "encoder_point_bert.study.json"
    stamp.parent.mkdir(parents=True)
    stamp.write_text(json.dumps({"train_argv": ["--task", "pick", "--lr", "1"]}))
    monkeypatch.setattr(study.reposition, "run", _fake_reposition([]))
    with pytest.raises(UserError, match="encoder_point_bert was trained with other flags"):
        study.main(_argv("encoder", data, out))


def test_quick_ablation_trains_evaluates_and_resumes(tmp_path, rollout_factory):
    offsets = [[-0.4, 0.0, 0.0], [-0.3, 0.2, 0.1], [-0.3, -0.2, -0.1]]
    rollout_factory(tmp_path / "data", 4, task="pick", capture_offsets=offsets)
    out = tmp_path / "out"
    argv = _argv("viewpoints", tmp_path / "data", out, "--workers", "1")
    assert study.main(argv) == 0
    result = json.loads((out / "results.json").read_text())
    assert [r["value"] for r in result["runs"]] == ["0", "10"]
    for r in result["runs"]:
        assert r["trials"] == study.QUICK_TRIALS and r["epochs"] >= 1
        assert (out / "checkpoints" / f"{r['variant']}.pt").is_file()
    # The values trained are the ones named: M = 0 (the capture poses) and M = 10.
    config = json.loads((out / "checkpoints" / "viewpoints_0.config.json").read_text())
    assert config["augment"]["num_viewpoints"] == 0
    assert set(result["aggregate"]["baselines"]) == {"oracle", "reachability"}
    assert (out / "success.png").stat().st_size > 0 and (out / "table.md").is_file()
    # A rerun trains nothing again: the logs keep one command each.
    before = {p.name: p.stat().st_mtime for p in (out / "checkpoints").glob("*.pt")}
    assert study.main(argv) == 0
    assert before == {p.name: p.stat().st_mtime for p in (out / "checkpoints").glob("*.pt")}
    assert (out / "train" / "viewpoints_0.log").read_text().count("+ ") == 1


def test_train_cli_accepts_no_viewpoint_augmentation():
    args = parse_train_args(["--task", "pick", "--data", "d", "--num_viewpoints", "0"])
    assert args.num_viewpoints == 0


def _fake_training(commands):
    def train(cmd, **kw):
        commands.append(cmd)
        copy_to = Path(cmd[cmd.index("--copy_to") + 1])
        copy_to.parent.mkdir(parents=True, exist_ok=True)
        copy_to.write_bytes(b"checkpoint " + copy_to.name.encode())
        copy_to.with_suffix(".metrics.json").write_text(json.dumps({"epochs_done": 3}))
        return subprocess.CompletedProcess(cmd, 0)

    return train


def _trials_file(path, checkpoint, successes, trials=1):
    path.parent.mkdir(parents=True, exist_ok=True)
    params = study.reposition.scene_params("pick", shipped_policy("pick"), 1000) | {
        "checkpoint": str(checkpoint), "n2m_inference": INFERENCE_VERSION}  # fmt: skip
    summary = {"n2m": {"success_rate": successes / trials, "successes": successes,
                       "trials": trials, "trial_errors": 0}}  # fmt: skip
    path.write_text(json.dumps({**params, "params": params, "summary": summary, "trials": []}))


def test_a_run_of_the_same_recipe_is_copied_from_another_study(tmp_path, rollout_factory,
                                                               monkeypatch):  # fmt: skip
    rollout_factory(tmp_path / "data", 3, task="pick")
    first, second = tmp_path / "positional", tmp_path / "encoder"
    commands, calls = [], []
    monkeypatch.setattr(study_train.subprocess, "run", _fake_training(commands))
    monkeypatch.setattr(study.reposition, "run", _fake_reposition(calls))
    assert study.main(_argv("positional", tmp_path / "data", first)) == 0
    _trials_file(first / "reposition" / "positional_on.json",
                 first / "checkpoints" / "positional_on.pt", 0)  # fmt: skip
    # Baselines: the first source whose trials are of the same scenes is copied.
    other = tmp_path / "other_seed"
    _trials_file(other / "reposition" / "baselines.json", "", 1)
    stale = json.loads((other / "reposition" / "baselines.json").read_text())
    stale["params"]["seed"] = 7
    (other / "reposition" / "baselines.json").write_text(json.dumps(stale))
    _trials_file(first / "reposition" / "baselines.json", "", 1)
    commands.clear()
    argv = _argv("encoder", tmp_path / "data", second, "--reuse", str(other), str(first))
    assert study.main(argv) == 0
    copied = json.loads((second / "reposition" / "baselines.json").read_text())
    assert copied == json.loads((first / "reposition" / "baselines.json").read_text())
    # "point_bert" is the default encoder: the positional study's "on" run, not trained again.
    assert [c[c.index("--copy_to") + 1].split("/")[-1] for c in commands] == ["encoder_pointnet.pt"]
    copied = second / "checkpoints" / "encoder_point_bert"
    assert Path(f"{copied}.pt").read_bytes() == b"checkpoint positional_on.pt"
    stamp = json.loads(Path(f"{copied}.study.json").read_text())
    assert stamp["reused_from"] == str(first / "checkpoints" / "positional_on")
    assert "--encoder" in stamp["train_argv"]  # its own flags, for the next run's check
    trials = json.loads((second / "reposition" / "encoder_point_bert.json").read_text())
    assert trials["params"]["checkpoint"] == f"{copied}.pt" == trials["checkpoint"]
    # PointNet is another recipe: trained (above), not copied.
    assert "reused_from" not in json.loads(
        (second / "checkpoints" / "encoder_pointnet.study.json").read_text()
    )


def test_a_finished_run_without_its_checkpoint_keeps_its_trials(tmp_path, rollout_factory,
                                                                monkeypatch):  # fmt: skip
    rollout_factory(tmp_path / "data", 3, task="pick")
    out, calls = tmp_path / "out", []
    monkeypatch.setattr(study_train.subprocess, "run", _fake_training([]))
    monkeypatch.setattr(study.reposition, "run", _fake_reposition(calls))
    assert study.main(_argv("positional", tmp_path / "data", out)) == 0
    # A fresh clone: the study's checkpoints (not committed) are gone, their trials are kept.
    for name in ("on", "off"):
        (out / "checkpoints" / f"positional_{name}.pt").unlink()
    _trials_file(out / "reposition" / "positional_on.json",
                 out / "checkpoints" / "positional_on.pt", 0)  # fmt: skip
    _trials_file(out / "reposition" / "positional_off.json", "another.pt", 0)  # not its own
    calls.clear()
    assert study.main(_argv("positional", tmp_path / "data", out)) == 0
    on, off = json.loads((out / "results.json").read_text())["runs"]
    assert on["success_rate"] == 0.0 and "eval_error" not in on  # read back, not rerun
    assert "positional_off.pt is missing" in off["eval_error"]  # no trials of its own
    assert calls == [(["oracle", "reachability"], "baselines.json")]


def test_a_finished_run_is_checked_against_the_rollouts_it_was_trained_on(
    tmp_path, rollout_factory, monkeypatch
):
    data, out = tmp_path / "data", tmp_path / "out"
    rollout_factory(data, 3, task="pick")
    monkeypatch.setattr(study_train.subprocess, "run", _fake_training([]))
    monkeypatch.setattr(study.reposition, "run", _fake_reposition([]))
    assert study.main(_argv("positional", data, out)) == 0
    manifest = json.loads((data / "manifest.json").read_text())
    # The same rollouts captured anew (another cloud size): kept, and said in the table.
    manifest["rollouts"][0]["num_points"] += 1
    (data / "manifest.json").write_text(json.dumps(manifest))
    assert study.main(_argv("positional", data, out)) == 0
    result = json.loads((out / "results.json").read_text())
    assert [r["recaptured"] for r in result["runs"]] == [True, True]
    assert "2 trained on earlier captures" not in "\n".join(study.table(result))
    assert "1 trained on earlier captures" in "\n".join(study.table(result))
    # Other rollouts (another start pose): refused, nothing is mixed.
    manifest["rollouts"][1]["X_WB"][0] += 0.01
    (data / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="other rollouts than positional_on"):
        study.main(_argv("positional", data, out))


def _record_writes(monkeypatch):
    """The values of the runs in every results.json the study writes, in order."""
    writes, real_write = [], study.write_json

    def write(path, data):
        writes.append([r["value"] for r in data["runs"]])
        real_write(path, data)

    monkeypatch.setattr(study, "write_json", write)
    return writes


def test_values_trains_only_those_named_and_keeps_finished_others(tmp_path, rollout_factory,
                                                                 monkeypatch):  # fmt: skip
    rollout_factory(tmp_path / "data", 3, task="pick")
    out, commands, calls = tmp_path / "out", [], []
    monkeypatch.setattr(study_train.subprocess, "run", _fake_training(commands))
    monkeypatch.setattr(study.reposition, "run", _fake_reposition(calls))
    assert study.main(_argv("positional", tmp_path / "data", out, "--values", "off")) == 0
    assert [c[c.index("--copy_to") + 1].split("/")[-1] for c in commands] == ["positional_off.pt"]
    result = json.loads((out / "results.json").read_text())
    assert [r["variant"] for r in result["runs"]] == ["positional_off"]  # "on": not run yet
    # results.json names the whole study's command; this run's is kept beside it.
    assert "--values" not in result["command"] and "--values off" in result["last_command"]
    assert result["command"] == result["last_command"].replace(" --values off", "")
    assert study.main(_argv("positional", tmp_path / "data", out, "--values", "on")) == 0
    # "off" is finished and its trials are in their file: read back, nothing run for it.
    _trials_file(out / "reposition" / "positional_off.json",
                 out / "checkpoints" / "positional_off.pt", 0)  # fmt: skip
    calls.clear()
    writes = _record_writes(monkeypatch)  # each results.json holds "off", not only the last
    assert study.main(_argv("positional", tmp_path / "data", out, "--values", "on")) == 0
    assert writes == [["off"], ["on", "off"]]  # at once, then after "on"
    runs = json.loads((out / "results.json").read_text())["runs"]
    assert [(r["value"], r["success_rate"]) for r in runs] == [("on", 1.0), ("off", 0.0)]
    assert [name for _, name in calls] == ["baselines.json", "positional_on.json"]
    assert len(commands) == 2  # each trained once
    with pytest.raises(UserError, match="--values: 1000 not among the values of this"):
        study.main(_argv("viewpoints", tmp_path / "data", out, "--values", "1000"))  # --quick


def test_the_study_command_drops_only_the_values_option():
    argv = ["--study", "viewpoints", "--values", "10", "30", "--trials", "50", "--values=5"]
    assert study.without_values(argv) == ["--study", "viewpoints", "--trials", "50"]
    assert study.without_values(["--values", "on"]) == []


def test_reuse_skips_what_this_study_could_not_judge(tmp_path, rollout_factory, monkeypatch):
    rollout_factory(tmp_path / "data", 3, task="pick")
    source, commands = tmp_path / "positional", []
    monkeypatch.setattr(study_train.subprocess, "run", _fake_training(commands))
    monkeypatch.setattr(study.reposition, "run", _fake_reposition([]))
    assert study.main(_argv("positional", tmp_path / "data", source)) == 0
    on = source / "checkpoints" / "positional_on.pt"
    _trials_file(source / "reposition" / "positional_on.json", on, 1, trials=2)  # > --trials
    argv = _argv("encoder", tmp_path / "data", tmp_path / "b", "--reuse", str(source))
    assert study.main(argv) == 0
    assert (tmp_path / "b" / "checkpoints" / "encoder_point_bert.pt").is_file()  # copied
    assert not (tmp_path / "b" / "reposition" / "encoder_point_bert.json").exists()  # not these
    # Without its checkpoint, a source whose trials do not fit this study is trained again.
    on.unlink()
    commands.clear()
    argv = _argv("encoder", tmp_path / "data", tmp_path / "c", "--reuse", str(source))
    assert study.main(argv) == 0
    trained = [c[c.index("--copy_to") + 1].split("/")[-1] for c in commands]
    assert trained == ["encoder_point_bert.pt", "encoder_pointnet.pt"]


def test_every_results_write_keeps_the_finished_runs(tmp_path, rollout_factory, monkeypatch):
    rollout_factory(tmp_path / "data", 3, task="pick")
    out, commands = tmp_path / "out", []
    monkeypatch.setattr(study_train.subprocess, "run", _fake_training(commands))
    monkeypatch.setattr(study.reposition, "run", _fake_reposition([]))
    assert study.main(_argv("positional", tmp_path / "data", out, "--values", "off")) == 0
    _trials_file(out / "reposition" / "positional_off.json",
                 out / "checkpoints" / "positional_off.pt", 0)  # fmt: skip
    writes = _record_writes(monkeypatch)
    # The whole sweep: "on" is trained first; "off" (planned after it, finished) is in the
    # results from the first write on, as it would be if the run were stopped after "on".
    assert study.main(_argv("positional", tmp_path / "data", out)) == 0
    assert writes == [["off"], ["on", "off"], ["on", "off"]]
    assert len(commands) == 2  # "off" is not trained again


def test_a_run_finished_beside_this_one_is_in_its_next_write(tmp_path, rollout_factory,
                                                             monkeypatch):  # fmt: skip
    rollout_factory(tmp_path / "data", 3, task="pick")
    out, commands = tmp_path / "out", []
    fake = _fake_training(commands)

    def train(cmd, **kw):  # while "on" trains, another run of the study finishes "off"
        off = out / "checkpoints" / "positional_off.pt"
        off.parent.mkdir(parents=True, exist_ok=True)
        off.write_bytes(b"checkpoint positional_off.pt")
        off.with_suffix(".metrics.json").write_text(json.dumps({"epochs_done": 3}))
        _trials_file(out / "reposition" / "positional_off.json", off, 0)
        return fake(cmd, **kw)

    monkeypatch.setattr(study_train.subprocess, "run", train)
    monkeypatch.setattr(study.reposition, "run", _fake_reposition([]))
    writes = _record_writes(monkeypatch)
    assert study.main(_argv("positional", tmp_path / "data", out, "--values", "on")) == 0
    assert writes == [["on", "off"]]  # nothing was finished at the start: no write then


def test_a_run_cut_short_leaves_a_table_of_what_it_finished(tmp_path, rollout_factory,
                                                            monkeypatch):  # fmt: skip
    rollout_factory(tmp_path / "data", 3, task="pick")
    out, commands = tmp_path / "out", []
    fake = _fake_training(commands)

    def train(cmd, **kw):  # the second training is cut (the session ends, a kill)
        if commands:
            raise KeyboardInterrupt
        return fake(cmd, **kw)

    monkeypatch.setattr(study_train.subprocess, "run", train)
    monkeypatch.setattr(study.reposition, "run", _fake_reposition([]))
    with pytest.raises(KeyboardInterrupt):
        study.main(_argv("positional", tmp_path / "data", out))
    table = (out / "table.md").read_text()  # written with the results, not only at the end
    assert "| on | 1 |" in table and "| off |" not in table
    assert (out / "success.png").stat().st_size > 0


def test_a_run_with_fewer_seeds_than_its_results_is_refused(tmp_path, rollout_factory,
                                                           monkeypatch):  # fmt: skip
    # Its results.json would list only this run's seeds: the others' rows would be lost.
    rollout_factory(tmp_path / "data", 3, task="pick")
    monkeypatch.setattr(study.reposition, "run", _fake_reposition([]))
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.json").write_text(json.dumps({"seeds": 2, "runs": []}))
    with pytest.raises(UserError, match="holds 2 seeds per value .* pass --seeds 2"):
        study.main(_argv("positional", tmp_path / "data", tmp_path / "out"))
