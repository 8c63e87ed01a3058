"""What this CPU runs natively, and the numeric precision that follows from it.

Machines of our kind do not all have the same CPU: some run bf16 natively (AVX512-BF16 or
AMX), others emulate it 5–50× slower than fp32 (measured on an AVX2-only EPYC: the shipped
N2M forward 101 ms in bf16 vs 24.5 ms in fp32, training 2.9 vs 22 samples/s; on an AVX-512
Xeon without BF16 the same holds). torch's `get_cpu_capability()` alone does not tell: it
says "AVX512" for both kinds of AVX-512 CPU, so the bf16 decision reads the instruction
flags as well. Every benchmark and training run records `cpu_info()` beside its figures.
"""

from __future__ import annotations

import contextlib
import functools
import os
import platform
from collections.abc import Iterator

import torch


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


@functools.cache
def native_bf16() -> bool:
    """Whether bf16 matmuls run natively here (AVX512-BF16 or AMX tiles).

    ``N2M_PRECISION=fp32|bf16`` in the environment overrides the detection (for
    measurements of the other path; never needed for correctness).
    """
    forced = os.environ.get("N2M_PRECISION", "").strip().lower()
    if forced in ("fp32", "bf16"):
        return forced == "bf16"
    if forced:
        raise ValueError(f"N2M_PRECISION must be 'fp32' or 'bf16', not {forced!r}")
    cpu = torch.cpu
    return bool(cpu._is_avx512_bf16_supported() or cpu._is_amx_tile_supported())


def precision() -> str:
    """The precision N2M trains and infers in: "bf16" where it is native, else "fp32"."""
    return "bf16" if native_bf16() else "fp32"


def cpu_info() -> dict:
    """CPU model, torch's capability, the bf16 flags and the precision chosen."""
    cpu = torch.cpu
    return {
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "avx512_bf16": bool(cpu._is_avx512_bf16_supported()),
        "amx_tile": bool(cpu._is_amx_tile_supported()),
        "precision": precision(),
    }


@contextlib.contextmanager
def torch_threads(num_threads: int | None) -> Iterator[None]:
    """Run the block with torch (and, once torch is loaded, OpenMP libraries that resolve to
    its libgomp, such as pykdtree) on `num_threads` threads, restoring the count afterwards;
    None leaves the process's setting."""
    previous = torch.get_num_threads()
    if num_threads is None or num_threads == previous:
        yield
        return
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
