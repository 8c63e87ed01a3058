"""Every predictor tag, set for every stage of pick_drop (`run_sequence --predictor`), builds
in the sequence diagram and predicts each stage's pose from the head camera at a navigation
end pose of that stage."""

import numpy as np
import pytest

from n2m_drake.policies.demos import DemoWriter, Episode
from n2m_drake.run_sequence import apply_predictor
from n2m_drake.scenario import load_scenario
from n2m_drake.sequence.builder import build_sequence
from n2m_drake.tasks.regions import offset_pose

TAGS = [
    "!Stay {}",
    "!Oracle {}",
    "!Heuristic {}",
    "!Reachability {mode: best, num_samples: 64}",
    "!MobiPi {num_initial: 4, num_iterations: 4, batch_size: 4, demos: DEMOS}",
    None,  # the scenario's own: N2M with the shipped pick and drop checkpoints
]


def _fake_demos(root):
    rng = np.random.default_rng(0)
    writer = DemoWriter(root, "pick")
    for i in range(3):
        images = rng.integers(0, 255, (2, 96, 96, 3), dtype=np.uint8)
        writer.add(i, Episode(images=images, proprio=np.zeros((2, 6), np.float32),
                              actions=np.zeros((2, 5), np.float32), X_WB=np.zeros(3), seed=i,
                              success=True))  # fmt: skip
    return root


@pytest.mark.parametrize("tag", TAGS, ids=lambda t: (t or "!N2M").split()[0][1:])
def test_tag_predicts_every_pick_drop_stage(tag, tmp_path):
    scenario = load_scenario(filename="diagrams/pick_drop.yaml", data="{seed: 4}")
    if tag is not None:
        apply_predictor(scenario, tag.replace("DEMOS", str(_fake_demos(tmp_path / "demos"))))
    sequence = build_sequence(scenario)
    station = sequence.station
    context = sequence.diagram.CreateDefaultContext()
    for k, (task, system) in enumerate(zip(sequence.tasks, sequence.predictor_systems,
                                           strict=True)):  # fmt: skip
        X_WRef = task.reference_poses(station, context)[0]
        p_target = task.target_position(station, context)
        # A navigation end pose: 0.6 m behind the reference pose, the target ahead.
        nav = offset_pose(X_WRef, dx_m=-0.6)
        station.set_base_pose(context, nav)
        prediction = system.GetOutputPort("prediction").Eval(system.GetMyContextFromRoot(context))
        name = type(sequence.stages[k].predictor).__name__
        assert prediction.X_WB is not None, (task.name, name)
        pose = np.asarray(prediction.X_WB)
        if name == "Stay":
            np.testing.assert_allclose(pose, nav, atol=1e-6)
        elif name == "Oracle":
            np.testing.assert_allclose(pose, X_WRef, atol=1e-9)
        else:
            assert np.linalg.norm(pose[:2] - p_target[:2]) < 2.5, (task.name, name, pose)
