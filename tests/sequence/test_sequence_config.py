"""The scenario's sequence and planner sections, the stage checks and the Sankey counts."""

import pytest

from n2m_drake.run_sequence import apply_predictor, summarize
from n2m_drake.scenario import ScenarioError, load_scenario
from n2m_drake.sequence.builder import check_stages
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
