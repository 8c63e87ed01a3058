"""The benchmark: aggregation over seeds on hand-made trial records, and a --quick run."""

import json

import pytest

from n2m_drake.experiments import benchmark


def _result(successes: list[bool], times: list[float | None]) -> dict:
    rows = [
        {"trial": i, "n2m": {"success": s, "predict_s": t}}
        for i, (s, t) in enumerate(zip(successes, times, strict=True))
    ]
    k = sum(successes)
    return {
        "summary": {"n2m": {"successes": k, "trials": len(rows), "success_rate": k / len(rows)}},
        "trials": rows,
        "wall_time_s": 1.0,
    }


def test_aggregation_over_seeds_of_hand_made_trials():
    runs = {
        "cnn": [
            _result([True, True, False, False], [0.1, 0.2, 0.3, None]),  # 0.5, one no-pose
            _result([True, True, True, False], [0.1, 0.1, 0.1, 0.1]),  # 0.75
            _result([True, True, True, True], [0.2, 0.2, 0.2, 0.2]),  # 1.0
        ]
    }
    agg = benchmark.aggregate(runs, ["n2m"])["cnn"]["n2m"]
    assert agg["success_rate_per_seed"] == [0.5, 0.75, 1.0]
    assert agg["success_mean"] == pytest.approx(0.75)
    assert agg["success_std"] == pytest.approx(0.25)  # sample std over the 3 seeds
    assert (agg["seeds"], agg["trials"]) == (3, 12)
    times = [0.1, 0.2, 0.3] + [0.1] * 4 + [0.2] * 4
    assert agg["predict_s_mean"] == pytest.approx(sum(times) / len(times))


def test_one_seed_has_no_spread():
    agg = benchmark.aggregate({"cnn": [_result([True, False], [0.1, 0.1])]}, ["n2m"])
    assert agg["cnn"]["n2m"]["success_std"] is None  # no spread from one seed, not 0


def test_policy_names_resolve_to_shipped_checkpoints():
    assert benchmark.policy_path("pick", "cnn") == "artifacts/policies/pick/cnn.pt"
    assert benchmark.policy_path("pick", "x/y.pt") == "x/y.pt"
    assert benchmark.policy_path("pick", "expert") == "expert"


def test_quick_run_writes_results_table_and_plot(tmp_path):
    out = tmp_path / "bench"
    argv = ["--task", "pick", "--policies", "expert", "--predictors", "oracle", "stay",
            "--quick", "--workers", "2", "--output_dir", str(out)]  # fmt: skip
    assert benchmark.main(argv) == 0
    result = json.loads((out / "results.json").read_text())
    assert (result["seeds"], result["trials"]) == (benchmark.QUICK_SEEDS, benchmark.QUICK_TRIALS)
    oracle = result["aggregate"]["expert"]["oracle"]
    assert oracle["trials"] == benchmark.QUICK_SEEDS * benchmark.QUICK_TRIALS
    assert oracle["success_mean"] == 1.0  # the expert from its own reference pose
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "expert_seed0.json",
        "expert_seed1.json",
    ]
    table = (out / "table.md").read_text()
    assert "| oracle | 1.00 ± 0.00 |" in table
    assert (out / "success.png").stat().st_size > 1000
    # Rerun: resumes, no trial redone (same rows, same files).
    before = (out / "runs" / "expert_seed0.json").read_text()
    assert benchmark.main(argv) == 0
    assert (
        json.loads((out / "runs" / "expert_seed0.json").read_text())["trials"]
        == json.loads(before)["trials"]
    )


def test_missing_policy_checkpoint_is_a_clear_error(tmp_path):
    from n2m_drake.cli import UserError

    with pytest.raises(UserError, match="no checkpoint"):
        benchmark.main(["--task", "pick", "--policies", "nonexistent", "--predictors", "stay",
                        "--quick", "--output_dir", str(tmp_path)])  # fmt: skip


def test_two_policies_with_one_name_are_refused(tmp_path):
    from n2m_drake.cli import UserError

    with pytest.raises(UserError, match="share a name"):
        benchmark.main(["--task", "pick", "--policies", "a/cnn.pt", "b/cnn.pt", "--predictors",
                        "stay", "--quick", "--output_dir", str(tmp_path)])  # fmt: skip


def test_a_ray_address_without_the_ray_backend_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        benchmark.main(["--task", "pick", "--ray_address", "auto", "--output_dir", str(tmp_path)])


def test_each_policy_gets_the_n2m_checkpoint_trained_on_its_rollouts(tmp_path):
    from n2m_drake.cli import UserError

    assert benchmark.n2m_checkpoint("pick", "cnn") == "artifacts/checkpoints/pick.pt"
    assert benchmark.n2m_checkpoint("pick", "transformer") == (
        "artifacts/checkpoints/pick_transformer.pt"
    )
    assert benchmark.n2m_checkpoint("pick", "a/transformer.pt", "x.pt") == "x.pt"  # one for all
    with pytest.raises(UserError, match="that policy's rollouts"):
        benchmark.main(["--task", "pick", "--policies", "expert", "--predictors", "n2m",
                        "--quick", "--output_dir", str(tmp_path)])  # fmt: skip


def test_seeds_run_in_turn_for_every_policy_and_partial_results_are_written(tmp_path, monkeypatch):
    """Seed 0 of every policy before seed 1: an interrupted run stays balanced, and what is
    done so far is in results.json / table.md (marked incomplete) after every run."""
    calls, seen = [], []

    def fake_run(task, predictors, trials, seed, policy, output, **kwargs):
        calls.append((policy, seed))
        if calls[1:]:  # the file written after the previous run
            seen.append(json.loads((tmp_path / "results.json").read_text())["seeds_done"])
        return _result([True, False], [0.1, 0.2])

    monkeypatch.setattr(benchmark.reposition, "run", fake_run)
    argv = ["--task", "pick", "--policies", "expert", "transformer", "--predictors", "n2m",
            "--checkpoint", "artifacts/checkpoints/pick.pt", "--seeds", "2", "--trials", "2",
            "--output_dir", str(tmp_path)]  # fmt: skip
    monkeypatch.setattr(benchmark, "costs", lambda *a, **k: {"policy_training_min": {}})
    assert benchmark.main(argv) == 0
    tf = "artifacts/policies/pick/transformer.pt"
    assert calls == [("expert", 1000), (tf, 1000), ("expert", 1001), (tf, 1001)]
    assert seen == [
        {"expert": 1, "transformer": 0},
        {"expert": 1, "transformer": 1},
        {"expert": 2, "transformer": 1},
    ]
    result = json.loads((tmp_path / "results.json").read_text())
    assert result["complete"] and result["seeds_done"] == {"expert": 2, "transformer": 2}
    partial = {**result, "complete": False, "seeds_done": {"expert": 2, "transformer": 1}}
    from n2m_drake.experiments.closed_loop_tables import benchmark_result_table

    assert (
        "Partial (rerun the command to continue): seeds done expert 2, transformer 1 (of 2), × 2"
        in "\n".join(benchmark_result_table(partial))
    )
