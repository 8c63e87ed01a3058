"""Precision is chosen from what the CPU runs natively, never emulated bf16."""

import pytest
import torch

from n2m_drake import cpu
from n2m_drake.n2m.fitting import TrainConfig
from n2m_drake.n2m.inference import InferenceConfig


@pytest.fixture
def fresh_detection(monkeypatch):
    cpu.native_bf16.cache_clear()
    yield monkeypatch
    cpu.native_bf16.cache_clear()


@pytest.mark.parametrize(
    ("avx512_bf16", "amx", "expected"),
    [(False, False, False), (True, False, True), (False, True, True)],
)
def test_bf16_only_where_native(fresh_detection, avx512_bf16, amx, expected):
    fresh_detection.delenv("N2M_PRECISION", raising=False)
    fresh_detection.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    fresh_detection.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    assert cpu.native_bf16() is expected
    assert cpu.precision() == ("bf16" if expected else "fp32")
    # The configs' defaults follow the CPU (computed at construction).
    assert InferenceConfig().bf16 is expected
    assert TrainConfig().bf16_autocast is expected


def test_environment_override_and_bad_value(fresh_detection):
    fresh_detection.setenv("N2M_PRECISION", "bf16")
    assert cpu.native_bf16() is True
    cpu.native_bf16.cache_clear()
    fresh_detection.setenv("N2M_PRECISION", "fp16")
    with pytest.raises(ValueError, match="N2M_PRECISION"):
        cpu.native_bf16()


def test_cpu_info_records_model_capability_and_precision():
    info = cpu.cpu_info()
    assert info["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert info["precision"] in ("bf16", "fp32")
    assert isinstance(info["cpu_model"], str) and info["cpu_model"]
