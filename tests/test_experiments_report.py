"""The README results block is rendered from the JSON artifacts alone."""

import json

import pytest

from n2m_drake.cli import UserError
from n2m_drake.experiments import n2m_tables, report
from n2m_drake.experiments.study_report import studies_table


def _write(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def _ablation(root, name, pretrained, nll):
    base = root / "artifacts" / "checkpoints" / "ablation" / name
    base.parent.mkdir(parents=True, exist_ok=True)
    base.with_suffix(".pt").write_bytes(b"")
    _write(base.with_suffix(".config.json"), {"pretrained": pretrained})
    _write(base.with_suffix(".metrics.json"),
           {"epochs_done": 14, "train_seconds": 600.0, "command": f"train {name}"})  # fmt: skip
    summary = {"task": "pick", "data": "outputs/n2m_rollouts/pick", "nll_mean": nll,
               "n2m_dist_nearest_success_m_median": 0.05,
               "n2m_yaw_to_nearest_success_deg_median": 7.0,
               "n2m_dist_label_m_median": 0.19, "command": f"evaluate {name}"}  # fmt: skip
    _write(base.with_suffix(".eval.json"), {"summary": summary})


def test_pretraining_table_reads_the_shipped_pretraining_metrics(tmp_path):
    encoder = "outputs/n2m_pretrain/2026-01-01/run_a/encoder.pt"  # not shipped: outputs/
    _write(tmp_path / "artifacts/checkpoints/pretrained/run_a/metrics.json",
           {"history": [{"chamfer": 2.0}, {"chamfer": 1.5}], "items": 900,
            "items_per_epoch": 300, "outcome": "failure", "train_seconds": 120.0})  # fmt: skip
    _ablation(tmp_path, "pick_pretrained", encoder, -1.9)
    _ablation(tmp_path, "pick_scratch", None, -1.2)
    lines = report.pretraining_table(tmp_path)
    pretrained = next(line for line in lines if "Point-MAE" in line)
    assert "2 epochs, 300 random of 900 views of failure rollouts" in pretrained
    assert "Chamfer 2.00 → 1.50" in pretrained and "| -1.90 |" in pretrained
    scratch = next(line for line in lines if "| random |" in line)
    assert "| -1.20 |" in scratch and "`outputs/n2m_rollouts/pick`" in scratch
    assert "- `train pick_scratch`; `evaluate pick_scratch`" in lines


def test_check_mode_flags_an_out_of_date_readme(tmp_path, monkeypatch):
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{report.BEGIN}\nstale\n{report.END}\nend\n")
    monkeypatch.setattr(report, "render", lambda: "fresh\n")
    try:
        report.main(["--readme", str(readme), "--check"])
    except SystemExit as e:
        assert "out of date" in str(e)
    else:
        raise AssertionError("--check accepted a stale README")
    assert report.main(["--readme", str(readme)]) == 0
    assert readme.read_text() == f"intro\n{report.BEGIN}\nfresh\n{report.END}\nend\n"
    assert report.main(["--readme", str(readme), "--check"]) == 0


def _checkpoint(root, task, summary):
    base = root / "artifacts" / "checkpoints" / task
    base.parent.mkdir(parents=True, exist_ok=True)
    base.with_suffix(".pt").write_bytes(b"")
    _write(base.with_suffix(".metrics.json"),
           {"train_rollouts": [0, 1, 2], "val_rollouts": [3], "epochs_done": 5,
            "train_seconds": 300.0, "command": f"train {task}"})  # fmt: skip
    _write(base.with_suffix(".eval.json"), {"summary": {"task": task, **summary}})


def test_n2m_table_reports_real_captures_and_labels_rendered_ones(tmp_path):
    common = {"nll_mean": -1.5, "n2m_dist_nearest_success_m_median": 0.04,
              "n2m_yaw_to_nearest_success_deg_median": 5.0, "n2m_dist_label_m_median": 0.11,
              "reference_dist_label_m_median": 0.07, "collision_free_fraction": 1.0}  # fmt: skip
    real = {**common, "input": "real head-camera captures at navigation poses",
            "n2m_yaw_to_label_deg_median": 6.0, "rendered_nll_mean": -2.5,
            "rendered_n2m_dist_label_m_median": 0.08, "render_gap_m_median": 0.123,
            "render_gap_deg_median": 4.0, "capture_shift_prediction_m_median": 0.021,
            "capture_shift_prediction_m_median_ci95": [0.015, 0.03], "capture_shift_pairs": 300,
            "capture_shift_at": "every navigation pose"}  # fmt: skip
    _checkpoint(tmp_path, "pick", real)
    _checkpoint(tmp_path, "drop", common)  # an older, re-rendered-only evaluation
    lines = report.n2m_table(tmp_path)
    pick = next(line for line in lines if line.startswith("| pick |"))
    assert "| -1.50 |" in pick and "0.123 m, 4.0°" in pick
    assert "| 0.021 m [0.015–0.030], 300 pairs |" in pick
    # An evaluation from before the check ran at every navigation pose says so.
    old = {k: v for k, v in real.items() if k != "capture_shift_at"}
    assert "(first pose of each rollout only)" in n2m_tables._capture_median(old)
    # A two-mode task's switches to the other mode are told apart from following the capture.
    switched = {**real, "capture_shift_along_offset_m_mean": 0.05,
                "capture_shift_in_sigmas_median": 0.3, "mode_sigma_m_median": 0.1,
                "capture_shift_mode_switch_fraction": 0.07,
                "capture_shift_along_offset_m_mean_same_mode": 0.015}  # fmt: skip
    assert "(along +0.050 m, +0.015 m without the 7% that switched mode;" in (
        n2m_tables._capture_cell(switched)
    )
    assert "switched" not in n2m_tables._capture_cell(
        {**switched, "capture_shift_mode_switch_fraction": 0.0}
    )
    drop = next(line for line in lines if line.startswith("| drop |"))
    rendered_header = next(i for i, line in enumerate(lines) if "re-rendered views" in line)
    assert lines.index(drop) > rendered_header > lines.index(pick)


def test_policy_table_names_policies_by_their_files_and_shows_recoloured_scenes(tmp_path):
    def evaluation(successes, command):
        return {"task": "pick", "policy": "cnn", "successes": successes, "num_trials": 50,
                "success_rate": successes / 50, "success_rate_ci95": [0.1, 0.9],
                "command": command}  # fmt: skip

    policies = tmp_path / "artifacts" / "policies" / "pick"
    _write(policies / "cnn_eval_reference.json", evaluation(47, "eval cnn"))
    _write(policies / "cnn_eval_reference_recoloured.json", evaluation(5, "eval cnn recoloured"))
    _write(policies / "cnn_appearance_eval_reference.json", evaluation(45, "eval appearance"))
    lines = report.policy_table(tmp_path)
    cnn = next(line for line in lines if line.startswith("| pick | cnn |"))
    appearance = next(line for line in lines if line.startswith("| pick | cnn_appearance |"))
    assert "| 47/50 (0.94, 95% CI 0.10–0.90) | 5/50 (0.10," in cnn and "eval cnn recoloured" in cnn
    assert "| 45/50 (0.90, 95% CI 0.10–0.90) | — | — |" in appearance  # not measured: a dash
    assert "recoloured furniture" in lines[-4]  # the header


def test_reposition_table_gives_the_ratio_to_the_oracle_and_modes(tmp_path):
    summary = {"n2m": {"successes": 8, "trials": 10, "ci95": [0.5, 0.95], "mode_counts": [4, 6]},
               "oracle": {"successes": 10, "trials": 10, "ci95": [0.7, 1.0],
                          "mode_counts": [5, 5]}}  # fmt: skip
    _write(
        tmp_path / "artifacts/reposition/close_drawer.json",
        {"task": "close_drawer", "policy": "cnn", "summary": summary, "command": "c"},
    )
    lines = report.reposition_table(tmp_path)
    assert "| n2m | 8/10 | 0.50–0.95 | 0.80 | [4, 6] |" in lines
    assert "| oracle | 10/10 | 0.70–1.00 | 1.00 | [5, 5] |" in lines
    _write(
        tmp_path / "artifacts/reposition/drop_in_pick_drop.json",
        {
            "task": "drop",
            "layout": "pick_drop",
            "policy": "cnn",
            "summary": summary,
            "command": "d",
        },  # fmt: skip
    )
    assert "**drop** in pick_drop's scenes (cnn) — `d`" in report.reposition_table(tmp_path)
    _write(
        tmp_path / "artifacts/reposition/drop_in_pick_drop.json",
        {"task": "drop", "policy": "cnn", "summary": summary, "commands": ["a", "b"]},
    )
    assert "**drop** (cnn) — `a`, then `b`" in report.reposition_table(tmp_path)


def test_sequence_table_lists_stage_successes_reference_distance_and_sankey(tmp_path):
    stage = {"stage": "pick", "predictor": "N2M", "reached": 20, "successes": 15,
             "reasons": {"grasp_missed": 5}, "predicted": 20,
             "reference_dist_m_median": 0.061, "reference_yaw_deg_median": 4.2}  # fmt: skip
    drop = {"stage": "drop", "predictor": "N2M", "reached": 15, "successes": 12,
            "reasons": {}, "predicted": 0}  # fmt: skip
    run = tmp_path / "artifacts/sequence/pick_drop/n2m"
    summary = {"trials": 20, "successes": 12, "stages": [stage, drop], "command": "rs n2m"}
    _write(run / "metrics.json", {"summary": summary})
    (run / "sankey.png").write_bytes(b"png")
    lines = report.sequence_table(tmp_path)
    assert "| N2M | 20 | 12/20 | 15/20 | 0.06 m, 4° | 12/15 | — | pick: grasp_missed ×5 |" in lines
    assert "- `rs n2m`" in lines
    assert "![pick_drop n2m](artifacts/sequence/pick_drop/n2m/sankey.png)" in lines
    assert report.sequence_table(tmp_path / "none") == ["_No sequence runs yet._"]


def test_view_source_table_sets_the_simulator_views_beside_the_shipped_ones(tmp_path):
    real = {"input": "real head-camera captures", "nll_mean": -1.0,
            "n2m_dist_label_m_median": 0.2, "n2m_yaw_to_label_deg_median": 9.0,
            "reference_dist_label_m_median": 0.14, "render_gap_m_median": 0.16,
            "render_gap_deg_median": 8.0, "capture_shift_prediction_m_median": 0.03}  # fmt: skip
    assert report.view_source_table(tmp_path) == ["_No training-view comparison yet._"]
    _checkpoint(tmp_path, "pick", real)
    _checkpoint(
        tmp_path, "views/pick_simulator", {**real, "task": "pick", "n2m_dist_label_m_median": 0.15}
    )
    ckpt = tmp_path / "artifacts/checkpoints"
    rollouts = "outputs/n2m_rollouts/pick_v3"
    shipped_config = {"data": rollouts, "augment": {"view_source": "stitched"}}
    _write(ckpt / "pick.config.json", shipped_config)
    _write(ckpt / "views/pick_simulator.config.json",
           {"augment": {"view_source": "simulator", "crop_radius_m": 3.5,
                        "crop_min_height_m": 0.03}})  # fmt: skip
    trials = {"n2m": {"successes": 27, "trials": 50}, "oracle": {"successes": 50, "trials": 50}}
    _write(tmp_path / "artifacts/reposition/pick.json", {"summary": trials, "command": "rp"})
    _write(tmp_path / "artifacts/reposition/views/pick_simulator.json",
           {"summary": {"n2m": {"successes": 18, "trials": 20}}, "command": "rs"})  # fmt: skip
    lines = report.view_source_table(tmp_path)
    shipped = next(line for line in lines if "| stitched (shipped) | off |" in line)
    assert "0.200 m, 9.0° (0.140 m)" in shipped and "| 27/50 (0.54 × oracle) |" in shipped
    assert shipped.startswith("| pick | pick_v3 | stitched")
    sim = next(line for line in lines if "| simulator | 3.5 m, above 0.03 m |" in line)
    # The single-predictor run takes the oracle of the task's full comparison.
    assert "0.150 m" in sim and "| 18/20 (0.90 × oracle) |" in sim  # rates, 20 vs 50 trials
    assert "- artifacts/checkpoints/views/pick_simulator.pt closed loop: `rs`" in lines


def test_benchmark_table_gives_mean_and_spread_per_policy(tmp_path):
    entry = {"success_mean": 0.8, "success_std": 0.1, "predict_s_mean": 0.036,
             "predict_s_std": 0.004}  # fmt: skip
    result = {
        "task": "pick", "command": "python -m n2m_drake.experiments.benchmark --task pick",
        "policies": ["cnn"], "predictors": ["n2m"], "seeds": 6, "trials": 50,
        "aggregate": {"cnn": {"n2m": entry}},
        "costs": {"policy_training_min": {"cnn": 31.0},
                  "n2m": {"cnn": {"checkpoint": "artifacts/checkpoints/pick.pt",
                                  "collection_min": 14.0, "rollouts": 101,
                                  "rollout_policy": "cnn", "training_min": 54.3}}},
    }  # fmt: skip
    _write(tmp_path / "artifacts/benchmark/pick/results.json", result)
    lines = report.benchmark_table(tmp_path)
    assert "| n2m | 0.80 ± 0.10 | 0.036 ± 0.004 |" in lines
    assert any("6 seeds × 50 trials" in line for line in lines)
    assert any(
        line.startswith("- cnn: policy training 31 min")
        and "rollouts of cnn" in line
        and "training 54 min" in line
        for line in lines
    )


def test_task_area_cell_counts_poses_the_expert_solves_and_the_policy_does_not():
    def ev(results):
        return {"successes": sum(results), "num_trials": len(results),
                "trials": [{"seed": i, "success": r} for i, r in enumerate(results)]}  # fmt: skip

    cell = report.task_area_cell(ev([True, False, False, True]), ev([True, True, False, False]))
    assert cell == "2/4 (expert 2/4; 1 expert-only)"
    assert report.task_area_cell(None, None) == "—"


def test_bench_table_names_the_cpu_and_the_precision_it_chose():
    machine = {"cpu_count": 2, "cpu_model": "AMD EPYC", "torch_cpu_capability": "AVX512",
               "avx512_bf16": True, "amx_tile": False, "precision": "bf16"}  # fmt: skip
    bench = {"machine": machine, "n2m": {"inference_ms_median": 12.84},
             "n2m_model": {"train_samples_per_s": 113.7}}  # fmt: skip
    lines = report.bench_table(bench)
    assert "2 cores of an AMD EPYC, torch CPU capability AVX512" in lines[0]
    assert "AVX512-BF16 yes, AMX no: N2M runs in bf16" in lines[0]
    assert "| N2M inference, head-camera cloud in → free pose out (ms) | 12.8 |" in lines
    assert "| N2M training step, batch 32 (samples/s) | 114 |" in lines
    assert not any("fp32" in line for line in lines[1:])  # rows without a value are left out


def test_success_maps_name_their_grid_and_a_run_in_progress_is_left_out(tmp_path):
    def success_map(name, half_m, step_m, rate):
        cells = [{"dx": 0.0, "dy": 0.0, "successes": 3, "trials": 3}]
        maps = {"cnn": {"success_rate": rate, "cells": cells, "cells_expert_ok_policy_fails": 1}}
        args = {"policies": ["cnn"], "trials": 3, "half_m": half_m, "step_m": step_m}
        _write(tmp_path / "artifacts" / "success_maps" / f"{name}.json",
               {"task": "pick", "command": f"map {name}", "args": args, "maps": maps})  # fmt: skip

    success_map("pick", 0.3, 0.1, 0.41)
    success_map("pick_fine", 0.1, 0.05, 0.87)
    partial = tmp_path / "artifacts" / "success_maps" / "drop.partial.json"
    _write(partial, {"key": {}, "results": {}})
    lines = report.success_map_lines(tmp_path)
    headings = [line for line in lines if line.startswith("**")]
    assert headings == [
        "**pick**, ±0.3 m at 10 cm, 3 trials per cell — `map pick`",
        "**pick**, ±0.1 m at 5 cm, 3 trials per cell — `map pick_fine`",
    ]
    assert "| cnn | 0.41 | 1 of 1 |" in lines and "| cnn | 0.87 | 1 of 1 |" in lines


def test_demo_seeds_table_gives_each_seeds_distance_to_the_reference_and_outcome(tmp_path):
    def trial(seed, pick_m, picked):
        pick = {"stage": "pick", "outcome": "success" if picked else "failed",
                "reason": None if picked else "grasp_missed", "reference_dist_m": pick_m,
                "reference_yaw_deg": 3.0}  # fmt: skip
        drop = {"stage": "drop", "outcome": "success" if picked else "not_reached",
                "reason": None, "reference_dist_m": 0.05 if picked else None,
                "reference_yaw_deg": 2.0 if picked else None}  # fmt: skip
        return {"seed": seed, "success": picked, "stages": [pick, drop]}

    trials = [trial(s, 0.30 if s == 0 else 0.04, s != 0) for s in range(12)][::-1]
    _write(tmp_path / "artifacts" / "sequence" / "pick_drop" / "n2m" / "metrics.json",
           {"summary": {"command": "rs"}, "trials": trials})  # fmt: skip
    lines = report.demo_seeds_table(tmp_path)
    rows = [line for line in lines if line.startswith("| ") and line[2].isdigit()]
    assert len(rows) == 10 and rows[0].startswith("| 0 |")  # seeds 0-9, in order
    assert rows[0] == "| 0 | 0.300 m, 3° | failed (grasp_missed) | — | not_reached | no |"
    assert rows[1] == "| 1 | 0.040 m, 3° | success | 0.050 m, 2° | success | yes |"
    assert "within 10 cm of its reference in 9/10 seeds; all stages succeeded in 9/10" in lines[-1]


def test_studies_table_names_the_test_scenes_and_reads_the_aggregate(tmp_path):
    value = {"success_mean": 0.6, "success_std": 0.1, "runs": 2, "train_errors": 0,
             "eval_errors": 0, "trials": 100, "epochs_mean": 15, "train_minutes_mean": 20.0,
             "best_val_nll_mean": -1.5}  # fmt: skip
    result = {
        "study": "generalization", "task": "pick", "trials": 50, "seeds": 2,
        "factor": "training scenes", "command": "python -m n2m_drake.experiments.study ...",
        "test_scenes": {"vary": "appearance", "layout_seed": 3},
        "aggregate": {"values": {"1": value},
                      "baselines": {"oracle": {"success_rate": 0.9, "trials": 50}}},
    }  # fmt: skip
    _write(tmp_path / "artifacts/studies/pick_gen/results.json", result)
    _write(tmp_path / "artifacts/studies/unfinished/results.json", {"study": "viewpoints"})
    lines = studies_table(tmp_path)
    assert any("layout 3, unseen colours" in line and "2 seed(s)" in line for line in lines)
    assert "| 1 | 2 | 0.60 ± 0.10 | 100 | 15 | 20.0 | -1.50 |" in lines
    assert "| oracle (reference) | — | 0.90 | 50 | | | |" in lines
    assert studies_table(tmp_path / "none") == ["_No studies run yet._"]
    assert not any("partial" in line for line in lines)  # no plan recorded: nothing to judge
    # A study with runs left to do says how far it got.
    result |= {"planned": ["gen_1_s0", "gen_2_s0", "gen_3_s0"], "runs": [{"variant": "gen_1_s0"}]}
    _write(tmp_path / "artifacts/studies/pick_gen/results.json", result)
    assert any("partial: 1 of 3 runs" in line for line in studies_table(tmp_path))
    # A results.json written by a --values run before it stored the whole study's command:
    # the table names the command that resumes the whole study.
    result["command"] = "python -m n2m_drake.experiments.study --seeds 3 --values 40 --trials 50"
    _write(tmp_path / "artifacts/studies/pick_gen/results.json", result)
    line = next(line for line in studies_table(tmp_path) if "partial" in line)
    assert "`python -m n2m_drake.experiments.study --seeds 3 --trials 50`" in line


def test_quick_runs_every_experiment_into_its_own_directory(tmp_path, monkeypatch):
    calls = []

    class Fake:
        def __init__(self, module):
            self.module = module

        def main(self, argv):
            calls.append((self.module, argv))
            return 0

    monkeypatch.setattr(report.importlib, "import_module", Fake)
    path = report.run_quick(tmp_path / "q")
    modules = [m for m, _ in calls]
    assert modules[:2] == ["n2m_drake.n2m.data.collect", "n2m_drake.experiments.benchmark"]
    studies = [argv[argv.index("--study") + 1] for m, argv in calls if m.endswith(".study")]
    assert set(studies) == set(report.STUDY_NAMES) - {"pretrained"}  # no encoder given
    assert all("--quick" in argv for m, argv in calls[1:])
    assert all(str(tmp_path / "q") in " ".join(argv) for _, argv in calls)
    assert "### Studies" in path.read_text()
    monkeypatch.setattr(Fake, "main", lambda self, argv: 1)
    with pytest.raises(UserError, match="exited 1"):
        report.run_quick(tmp_path / "q2")


def test_a_per_policy_checkpoint_is_labelled_with_its_policy():
    from pathlib import Path

    from n2m_drake.experiments.n2m_tables import _checkpoint_label

    assert _checkpoint_label(Path("a/pick.pt"), "pick") == "pick"
    assert _checkpoint_label(Path("a/pick_transformer.pt"), "pick") == "pick, transformer policy"
    assert _checkpoint_label(Path("a/other.pt"), "pick") == "other"


def test_capture_shift_table_orders_a_studys_runs_by_training_rollouts(tmp_path):
    study = tmp_path / "artifacts" / "studies" / "pick_data_efficiency_v2"
    summary = {"nll_mean": -1.0, "n2m_dist_nearest_success_m_median": 0.05,
               "render_gap_m_median": 0.04, "render_gap_deg_median": 2.0,
               "capture_shift_prediction_m_median": 0.1, "capture_shift_pairs": 40,
               "capture_shift_at": "every navigation pose", "rollouts": "unseen"}  # fmt: skip
    assert report.capture_shift_table(tmp_path)[0].startswith("_No capture-shift")
    for run, used, shift in (("data_efficiency_10_s0", 10, 0.07), ("data_efficiency_5_s0", 5, 0.1)):
        checkpoint = f"artifacts/studies/pick_data_efficiency_v2/checkpoints/{run}.pt"
        _write(tmp_path / checkpoint.replace(".pt", ".metrics.json"),
               {"train_rollouts": list(range(used - 1)), "val_rollouts": [used - 1]})  # fmt: skip
        _write(study / "evaluate" / f"{run}.eval.json",
               {"summary": {**summary, "checkpoint": checkpoint,
                            "capture_shift_prediction_m_median": shift,
                            "held_out_rollouts": list(range(used, 70)),
                            "command": f"evaluate {run}"}})  # fmt: skip
    lines = report.capture_shift_table(tmp_path)
    rows = [line for line in lines if line.startswith("| pick_data_efficiency_v2 |")]
    assert [row.split(" | ")[2] for row in rows] == ["5", "10"]  # by rollouts, not by name
    assert "| 65 (unseen) | 0.100 m, 40 pairs |" in rows[0]
    assert "| 60 (unseen) | 0.070 m, 40 pairs |" in rows[1]
    assert any("`evaluate data_efficiency_5_s0`" in line for line in lines)


def test_capture_shift_table_adds_candidates_then_shipped_and_skips_rerendered(tmp_path):
    ckpt = tmp_path / "artifacts" / "checkpoints"
    summary = {"nll_mean": -2.0, "n2m_dist_nearest_success_m_median": 0.02,
               "render_gap_m_median": 0.03, "render_gap_deg_median": 1.0,
               "capture_shift_pairs": 300, "capture_shift_at": "every navigation pose",
               "input": "real head-camera captures",
               "held_out_rollouts": list(range(50))}  # fmt: skip
    # A candidate whose checkpoint was evaluated where it was trained (outputs/, not in the
    # repo): its split is read beside the evaluation.
    _write(ckpt / "candidates" / "pick_big.metrics.json",
           {"train_rollouts": list(range(200)), "val_rollouts": list(range(50))})  # fmt: skip
    _write(ckpt / "candidates" / "pick_big.eval.json",
           {"summary": {**summary, "checkpoint": "outputs/x/pick.pt", "command": "evaluate big",
                        "capture_shift_prediction_m_median": 0.041}})  # fmt: skip
    _write(ckpt / "pick.metrics.json", {"train_rollouts": list(range(80)), "val_rollouts": [80]})
    _write(ckpt / "pick.eval.json",
           {"summary": {**summary, "checkpoint": "artifacts/checkpoints/pick.pt",
                        "capture_shift_prediction_m_median": 0.042}})  # fmt: skip
    _write(ckpt / "drop.metrics.json", {"train_rollouts": [0], "val_rollouts": [1]})
    _write(ckpt / "drop.eval.json",
           {"summary": {**summary, "checkpoint": "artifacts/checkpoints/drop.pt",
                        "input": "re-rendered views",
                        "capture_shift_prediction_m_median": 0.01}})  # fmt: skip
    # Checkpoints averaged at test time are named as such.
    _write(ckpt / "candidates" / "pick_big_ens.eval.json",
           {"summary": {**summary, "checkpoint": "outputs/x/pick.pt", "command": "evaluate ens",
                        "ensemble": ["outputs/y.pt", "outputs/z.pt"],
                        "capture_shift_prediction_m_median": 0.03}})  # fmt: skip
    _write(ckpt / "candidates" / "pick_big_ens.metrics.json",
           {"train_rollouts": list(range(200)), "val_rollouts": list(range(50))})  # fmt: skip
    lines = report.capture_shift_table(tmp_path)
    rows = [line for line in lines if line.startswith("| ")][1:]  # less the header
    assert [row.split(" | ")[:3] for row in rows] == [
        ["| candidates", "pick_big", "250"],
        ["| candidates", "pick_big_ens (ensemble of 3)", "250"],
        ["| shipped", "pick", "81"],
    ]  # the re-rendered drop evaluation is not a capture-shift figure of what runs
    assert "| 50 (val) | 0.041 m, 300 pairs |" in rows[0]
    assert any("`evaluate big`" in line for line in lines)


def test_ensemble_table_orders_by_forward_passes_and_leaves_out_other_scenes(tmp_path):
    folder = tmp_path / "artifacts" / "checkpoints" / "ensembles"
    assert report.ensemble_table(tmp_path)[0].startswith("_No ensemble")
    summary = {"data": "outputs/n2m_rollouts/pick_s7", "held_out_rollouts": [0, 1, 2],
               "data_commands": ["collect --seed 7"], "nll_mean": -2.4,
               "capture_shift_pairs": 150, "capture_shift_at": "every navigation pose",
               "rendered_capture_shift_prediction_m_median": 0.03,
               "inference_ms_median": 10.0, "cpu": {"cpu_model": "AMD EPYC"}}  # fmt: skip
    runs = {
        "a_alone": ("artifacts/checkpoints/pick.pt", [], 1, 0.048),
        "b_three": ("artifacts/checkpoints/pick.pt", ["x/view50.pt", "x/de250.pt"], 1, 0.034),
        "c_draws": ("artifacts/checkpoints/pick.pt", [], 8, 0.042),
        "a_student": ("x/student.pt", [], 1, 0.030),
    }
    _write(tmp_path / "x" / "student.config.json", {"teachers": ["x/view50.pt", "x/de250.pt"]})
    _write(tmp_path / "x" / "student.metrics.json", {"command": "train --teacher a b"})
    for name, (checkpoint, ensemble, draws, shift) in runs.items():
        _write(folder / f"{name}.eval.json",
               {"summary": {**summary, "checkpoint": checkpoint, "ensemble": ensemble,
                            "num_draws": draws, "command": f"evaluate {name}",
                            "capture_shift_prediction_m_median": shift}})  # fmt: skip
    _write(folder / "d_elsewhere.eval.json",
           {"summary": {**summary, "held_out_rollouts": [5], "checkpoint": "p.pt",
                        "capture_shift_prediction_m_median": 0.01}})  # fmt: skip
    # Views and seed, where recorded: the summaries without them share the others'.
    hashed = {"draw_order": "world_hash", "checkpoint": "p.pt", "command": "evaluate h",
              "capture_shift_prediction_m_median": 0.02}  # fmt: skip
    _write(folder / "g_hashed.eval.json", {"summary": {**summary, **hashed}})
    recorded = {
        "views": 4,
        "seed": 0,
        "checkpoint": "p.pt",
        "capture_shift_prediction_m_median": 0.01,
    }
    _write(folder / "e_views4.eval.json", {"summary": {**summary, **recorded}})
    _write(folder / "f_views2.eval.json", {"summary": {**summary, **recorded, "views": 2}})
    lines = report.ensemble_table(tmp_path)
    rows = [line for line in lines if line.startswith("| ")][1:]
    # 1, 3 and 8 forward passes per prediction; the other scenes' evaluation is not a row.
    assert [row.split(" | ")[:4] for row in rows] == [
        ["| a_alone", "pick", "1", "1"],
        ["| a_student", "student (distilled from view50, de250)", "1", "1"],
        ["| e_views4", "p", "1", "1"],
        ["| g_hashed", "p", "1 (world hash)", "1"],
        ["| b_three", "pick, view50, de250", "1", "3"],
        ["| c_draws", "pick", "8", "8"],
    ]
    three = next(row for row in rows if row.startswith("| b_three"))
    assert "| 0.034 m, 150 pairs | 0.030 m | -2.40 | 10 ms |" in three
    assert "same 3 scenes" in " ".join(lines) and "AMD EPYC" in " ".join(lines)
    assert "- data: `collect --seed 7`" in lines
    assert "- student trained by: `train --teacher a b`" in lines
    assert lines[-1] == "Left out (other scenes): d_elsewhere, f_views2."
    # Another collection's evaluations get a table of their own, after the larger group.
    drop = {"data": "outputs/n2m_rollouts/drop_s7", "task": "drop", "checkpoint": "q.pt",
            "capture_shift_prediction_m_median": 0.04}  # fmt: skip
    _write(folder / "h_drop.eval.json", {"summary": {**summary, **drop}})
    lines = report.ensemble_table(tmp_path)
    headings = [line for line in lines if line.startswith("**")]
    assert headings == ["**pick_s7** (`pick_s7`: the same 3 scenes for every row)",
                        "**drop** (`drop_s7`: the same 3 scenes for every row)"]  # fmt: skip
    drop_rows = lines[lines.index(headings[1]) :]
    assert [row.split(" | ")[0] for row in drop_rows if row.startswith("| h")] == ["| h_drop"]
    assert "Left out (other scenes): d_elsewhere, f_views2." in lines
