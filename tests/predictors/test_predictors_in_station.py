"""Every predictor tag builds in the sequence beside the station and outputs a pose inside
its region."""

import numpy as np
import pytest

from n2m_drake.policies.demos import DemoWriter, Episode
from n2m_drake.scenario import load_scenario
from n2m_drake.sequence.builder import build_sequence
from n2m_drake.tasks import make_task


def _fake_demos(root):
    rng = np.random.default_rng(0)
    writer = DemoWriter(root, "pick")
    for i in range(3):
        writer.add(
            i,
            Episode(
                images=rng.integers(0, 255, (2, 96, 96, 3), dtype=np.uint8),
                proprio=np.zeros((2, 6), np.float32),
                actions=np.zeros((2, 5), np.float32),
                X_WB=np.zeros(3),
                seed=i,
                success=True,
            ),
        )
    return root


@pytest.mark.parametrize(
    "tag",
    [
        "!Stay {}",
        "!Oracle {}",
        "!Heuristic {}",
        "!Reachability {num_samples: 64}",
        "!MobiPi {num_initial: 4, num_iterations: 4, batch_size: 4, demos: DEMOS}",
        "!N2M {checkpoint: CHECKPOINT}",
    ],
)
def test_tag_builds_in_station_and_predicts_in_region(tag, tmp_path, tiny_n2m_checkpoint):
    tag = tag.replace("DEMOS", str(_fake_demos(tmp_path / "demos")))
    tag = tag.replace("CHECKPOINT", str(tiny_n2m_checkpoint))
    # Render the head camera on demand so the cloud exists at t = 0.
    scenario = load_scenario(
        filename="diagrams/pick.yaml",
        data=f"{{seed: 3, head_camera: {{fps: 0}}, predictor: {tag}}}",
    )
    # The predictor as `build_sequence` wires it: the station's cloud and base pose in, the
    # target hint and reference poses from the sequencer (ground truth of this context).
    sequence = build_sequence(scenario)
    station, (system,) = sequence.station, sequence.predictor_systems
    task = make_task("pick")
    context = sequence.diagram.CreateDefaultContext()
    p_target = task.target_position(station, context)
    (X_WRef,) = task.reference_poses(station, context)
    system_context = system.GetMyContextFromRoot(context)
    pose = system.GetOutputPort("target_pose").Eval(system_context)
    prediction = system.GetOutputPort("prediction").Eval(system_context)
    name = tag.split()[0][1:]
    d = np.linalg.norm(pose[:2] - p_target[:2])
    if name == "Stay":
        np.testing.assert_allclose(pose, scenario.robot.base.start_pose)
    elif name == "Oracle":
        np.testing.assert_allclose(pose, X_WRef)
    elif name == "Heuristic":
        assert prediction.collision_free and d < 0.5 + 0.5 + 1e-6
    elif name == "Reachability":
        assert prediction.X_WB is not None and d <= 1.0 + 1e-6
    elif name == "N2M":
        # An untrained head predicts near its initial mean: the base pose itself, in the
        # base frame; the sampler then finds a collision-free pose close to it.
        assert prediction.collision_free and prediction.X_WB is not None
        assert np.linalg.norm(pose[:2] - np.asarray(scenario.robot.base.start_pose[:2])) < 1.5
        assert set(prediction.diagnostics["timing_ms"]) >= {"filter", "forward", "footprint"}
    else:  # MobiPi searches the 2 x 2 m task area.
        assert prediction.X_WB is not None and d <= 2.5
