"""The `n2m` bench section on a real head-camera view (small: 1 scene, 1 pose, 3 repeats)."""

import torch

from n2m_drake.n2m.bench import bench_n2m_inference


def test_inference_bench_reports_its_stages_and_restores_the_thread_setting():
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        out = bench_n2m_inference(checkpoint=None, repeats=3, seeds=(0,), poses_per_scene=1)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(previous)
    assert out["num_observations"] == 1 and out["num_points_in_median"] > 1000
    stages = [out[f"{s}_ms_median"] for s in ("filter", "forward", "sampling", "footprint")]
    assert min(stages) > 0 and max(stages) < out["inference_ms_median"]
    assert out["checkpoint"] is None and out["precision"] in ("bf16", "fp32")
