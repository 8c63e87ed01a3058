"""The scenario's sequence and planner sections, the stage checks and the Sankey counts."""

import json

import numpy as np
import pytest

from n2m_drake.cli import UserError
from n2m_drake.run_sequence import apply_predictor, summarize
from n2m_drake.scenario import ScenarioError, load_scenario
from n2m_drake.sequence import sankey
from n2m_drake.sequence.builder import check_stages
from n2m_drake.sequence.core import nearest_reference
from n2m_drake.sequence.sankey import plot_sankey, sankey_counts

PICK_DROP = "diagrams/pick_drop.yaml"


def test_pick_drop_names_a_predictor_and_checkpoint_per_stage():
    scenario = load_scenario(filename=PICK_DROP)
    pick, drop = scenario.sequence.stages
    assert (pick.task, drop.task) == ("pick", "drop")
    assert pick.predictor.checkpoint.endswith("pick.pt")
    assert drop.predictor.checkpoint.endswith("drop.pt")
    assert [s.task for s in check_stages(scenario)] == ["pick", "drop"]


def test_a_checkpoint_trained_for_another_task_names_both():
    text = "{sequence: {stages: [{task: pick, predictor: !N2M {checkpoint: " \
           "artifacts/checkpoints/drop.pt}}, {task: drop}]}}"  # fmt: skip
    scenario = load_scenario(filename=PICK_DROP, data=text)
    with pytest.raises(ScenarioError, match=r"stages\[0\].predictor.*'drop', not 'pick'"):
        check_stages(scenario)


def test_stages_must_be_the_tasks_own():
    scenario = load_scenario(filename=PICK_DROP, data="{sequence: {stages: [{task: drop}]}}")
    with pytest.raises(ScenarioError, match="sequence.stages.*'pick', 'drop'"):
        check_stages(scenario)


@pytest.mark.parametrize(
    "text, field",
    [
        ("{predictor: !Heuristic {}}", "predictor"),  # pick_drop sets them per stage
        ("{sequence: {stages: [{task: fly}, {task: drop}]}}", r"sequence.stages\[0\].task"),
        ("{sequence: {stages: [{task: pick, policy: none.pt}, {task: drop}]}}",
         r"sequence.stages\[0\].policy"),
        ("{sequence: {period_s: 0}}", "sequence.period_s"),
        ("{sequence: {start_area_m: [1, 0, 0, 1]}}", "sequence.start_area_m"),
        ("{planner: {algorithm: LazyPRM}}", "planner.algorithm"),
        ("{planner: {drive: sideways}}", "planner.drive"),
        ("{planner: {resolution_m: 0}}", "planner.resolution_m"),
    ],
)  # fmt: skip
def test_bad_sections_name_the_field(text, field):
    with pytest.raises(ScenarioError, match=field):
        load_scenario(filename=PICK_DROP, data=text)


def test_predictor_flag_sets_every_stage():
    scenario = load_scenario(filename=PICK_DROP)
    apply_predictor(scenario, "!Reachability {mode: best}")
    assert [type(s.predictor).__name__ for s in scenario.sequence.stages] == ["Reachability"] * 2
    assert all(s.predictor.mode == "best" for s in scenario.sequence.stages)
    single = load_scenario(filename="diagrams/pick.yaml")
    apply_predictor(single, "!Heuristic {}")
    assert type(single.predictor).__name__ == "Heuristic"
    with pytest.raises(ScenarioError, match="unknown tag"):
        apply_predictor(scenario, "!Guess {}")


def _trial(seed, *outcomes):
    stages = []
    for name, (outcome, failed_in) in zip(("pick", "drop"), outcomes, strict=True):
        stages.append({"stage": name, "predictor": "Stay", "outcome": outcome,
                       "failed_in": failed_in, "reason": failed_in and f"{failed_in}:x",
                       "base_motion_contacts": 0, "base_motion_checks": 3})  # fmt: skip
    return {"seed": seed, "success": all(o == "success" for o, _ in outcomes), "stages": stages}


def test_sankey_counts_and_summary(tmp_path):
    trials = [
        _trial(0, ("success", None), ("success", None)),
        _trial(1, ("success", None), ("failed", "manipulate")),
        _trial(2, ("failed", "navigate"), ("not_reached", None)),
    ]
    columns, links = sankey_counts(trials)
    assert columns[0] == {"trials": 3}
    assert columns[1] == {"pick: success": 2, "pick: failed (navigate)": 1}
    assert columns[2] == {"drop: success": 1, "drop: failed (manipulate)": 1}
    assert links[(1, "pick: success", "drop: failed (manipulate)")] == 1
    summary = summarize(trials)
    assert summary["successes"] == 1
    assert [(s["reached"], s["successes"]) for s in summary["stages"]] == [(3, 2), (2, 1)]
    assert summary["stages"][1]["failed_in"] == {"manipulate": 1}
    plot_sankey(trials, tmp_path / "sankey.png")
    assert (tmp_path / "sankey.png").stat().st_size > 1000
    # Redrawn from a run directory's metrics.json: the same picture.
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps({"summary": summary, "trials": trials}))
    assert sankey.main([str(run)]) == 0
    plot_sankey(trials, tmp_path / "titled.png", title="pick_drop, Stay")
    assert (run / "sankey.png").read_bytes() == (tmp_path / "titled.png").read_bytes()
    with pytest.raises(UserError, match="no metrics.json"):
        sankey.main([str(tmp_path / "empty")])


def test_summary_reports_how_far_predictions_stood_from_the_reference():
    trials = [
        _trial(0, ("success", None), ("success", None)),
        _trial(1, ("failed", "manipulate"), ("not_reached", None)),
        _trial(2, ("success", None), ("failed", "manipulate")),
    ]
    # pick: 2 cm / 3° (near, succeeded), 30 cm (far, failed), 8 cm but 15° (far, succeeded)
    for trial, (dist, yaw) in zip(trials, [(0.02, 3.0), (0.30, 1.0), (0.08, 15.0)], strict=True):
        trial["stages"][0].update(reference_dist_m=dist, reference_yaw_deg=yaw)
    pick, drop = summarize(trials)["stages"]
    assert pick["predicted"] == 3 and pick["reference_dist_m_median"] == pytest.approx(0.08)
    assert pick["reference_yaw_deg_median"] == pytest.approx(3.0)
    assert (pick["near_reference"], pick["near_reference_successes"]) == (1, 1)
    assert pick["far_successes"] == 1
    assert drop == {**drop, "predicted": 0} and "reference_dist_m_median" not in drop


def test_nearest_reference_picks_the_closest_mode_and_wraps_yaw():
    refs = np.array([[0.0, 0.5, np.pi - 0.05], [0.0, -0.5, 0.0]])
    ref, dist, yaw = nearest_reference([0.1, 0.45, -np.pi + 0.05], refs)
    np.testing.assert_array_equal(ref, refs[0])
    assert dist == pytest.approx(np.hypot(0.1, 0.05))
    assert yaw == pytest.approx(np.degrees(0.1))
