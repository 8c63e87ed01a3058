"""N2M studies: the variants each study trains, aggregation over seeds on hand-made runs, a
failed training recorded (not fatal), and a --quick ablation end to end."""

import json

import pytest

from n2m_drake.cli import UserError
from n2m_drake.experiments import study


def test_data_efficiency_trains_every_count_with_every_seed():
    runs = study.variants("data_efficiency", seeds=3, quick=False)
    assert [v.value for v in runs[:4]] == ["5", "5", "5", "10"]
    assert len(runs) == 5 * 3 and len({v.name for v in runs}) == 15
    assert runs[4].name == "data_efficiency_10_s1"
    assert runs[4].train_args == ("--max_rollouts", "10", "--seed", "1")
    # Unseeded studies train each value once; --quick keeps the first two values, one seed.
    assert [v.value for v in study.variants("viewpoints", 3, False)] == [
        "0", "10", "30", "100", "300", "1000"]  # fmt: skip
    quick = study.variants("data_efficiency", 3, quick=True)
    assert [(v.value, v.seed) for v in quick] == [("5", 0), ("10", 0)]
    off = study.variants("positional", 1, False)[1]
    assert off.train_args == ("--rotation_deg", "0", "--translation_m", "0", "--seed", "0")
    with pytest.raises(UserError, match="--pretrained"):
        study.variants("pretrained", 1, False)
    pre = study.variants("pretrained", 1, False, pretrained="enc.pt")
    assert pre[0].train_args[:2] == ("--pretrained", "enc.pt") and pre[1].train_args[0] == "--seed"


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


def test_a_failed_training_is_recorded_and_the_study_goes_on(tmp_path, rollout_factory,
                                                             monkeypatch):  # fmt: skip
    rollout_factory(tmp_path / "data", 3, task="pick")
    calls = []

    def fake_reposition(task, predictors, trials, seed, policy, **kw):
        calls.append((predictors, kw["output"].name))
        summary = {p: {"success_rate": 1.0, "successes": trials, "trials": trials}
                   for p in predictors}  # fmt: skip
        return {"summary": summary}

    monkeypatch.setattr(study.reposition, "run", fake_reposition)
    argv = ["--study", "encoder", "--task", "pick", "--data", str(tmp_path / "data"), "--quick",
            "--train_args", "--batch_size 0", "--output_dir", str(tmp_path / "out")]  # fmt: skip
    assert study.main(argv) == 0
    result = json.loads((tmp_path / "out" / "results.json").read_text())
    assert [r["train_error"].split(":")[0] for r in result["runs"]] == ["exit 2", "exit 2"]
    assert "batch_size" in result["runs"][0]["train_error"]
    assert calls == [(["oracle", "reachability"], "baselines.json")]  # no N2M without a model
    assert result["aggregate"]["values"]["point_bert"]["train_errors"] == 1


def test_quick_ablation_trains_evaluates_and_resumes(tmp_path, rollout_factory):
    rollout_factory(tmp_path / "data", 4, task="pick")
    out = tmp_path / "out"
    argv = ["--study", "positional", "--task", "pick", "--data", str(tmp_path / "data"),
            "--quick", "--workers", "1", "--output_dir", str(out)]  # fmt: skip
    assert study.main(argv) == 0
    result = json.loads((out / "results.json").read_text())
    assert [r["value"] for r in result["runs"]] == ["on", "off"]
    for r in result["runs"]:
        assert r["trials"] == study.QUICK_TRIALS and r["epochs"] >= 1
        assert (out / "checkpoints" / f"{r['variant']}.pt").is_file()
    assert set(result["aggregate"]["baselines"]) == {"oracle", "reachability"}
    assert (out / "success.png").stat().st_size > 0 and (out / "table.md").is_file()
    # A rerun trains nothing again: the logs keep one command each.
    before = {p.name: p.stat().st_mtime for p in (out / "checkpoints").glob("*.pt")}
    assert study.main(argv) == 0
    assert before == {p.name: p.stat().st_mtime for p in (out / "checkpoints").glob("*.pt")}
    assert (out / "train" / "positional_on.log").read_text().count("+ ") == 1
