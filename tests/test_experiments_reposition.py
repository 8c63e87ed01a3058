"""Reposition trials: the predicted pose is where the policy starts, in the same scene."""

import json

from n2m_drake.experiments import reposition


def test_oracle_pose_lets_the_expert_succeed(tmp_path):
    out = tmp_path / "r.json"
    argv = ["--task", "pick", "--predictors", "oracle", "stay", "--trials", "1",
            "--policy", "expert", "--output", str(out)]  # fmt: skip
    assert reposition.main(argv) == 0
    result = json.loads(out.read_text())
    (trial,) = result["trials"]
    assert trial["oracle"]["success"], trial
    assert trial["stay"]["pose"] == trial["navigation_pose"]
    assert result["summary"]["oracle"]["successes"] == 1
    assert "experiments.reposition" in result["command"]
