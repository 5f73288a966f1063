"""What machine a measurement or a training run was made on (results files, training summaries).

Floating-point results of the same code can differ between CPU models (vector paths of the BLAS and
convolution kernels), so every benchmark and training record names the CPU it ran on.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any

import numpy as np


def _cpuinfo() -> str:
    """``/proc/cpuinfo``; empty where there is none (not Linux)."""
    try:
        return Path("/proc/cpuinfo").read_text(encoding="utf-8")
    except OSError:
        return ""


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what ``platform`` knows elsewhere."""
    for line in _cpuinfo().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


# The vector instruction sets ONNX Runtime's and OpenCV's kernels choose between at run time: the model name
# does not tell them apart (one "AMD EPYC" VM type comes with and without AVX-512), and they set the matcher's
# speed (docs/matching.md, "Speed"). x86 names as /proc/cpuinfo spells them, then Arm's.
VECTOR_FLAGS = (
    "sse4_2",
    "avx",
    "avx2",
    "fma",
    "f16c",
    "avx512f",
    "avx512bw",
    "avx512vl",
    "avx512_vnni",
    "avx512_bf16",
    "avx512_fp16",
    "avx_vnni",
    "amx_tile",
    "amx_int8",
    "amx_bf16",
    "asimd",
    "asimddp",
    "sve",
    "sve2",
    "i8mm",
    "bf16",
)


def vector_extensions(cpuinfo: str | None = None) -> list[str]:
    """Those of :data:`VECTOR_FLAGS` the CPU has, in that order, from the first ``flags`` (x86) or
    ``Features`` (Arm) line of ``cpuinfo`` (default: ``/proc/cpuinfo``); empty where there is none."""
    for line in (_cpuinfo() if cpuinfo is None else cpuinfo).splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() in ("flags", "Features"):
            have = set(value.split())
            return [f for f in VECTOR_FLAGS if f in have]
    return []


def machine_info() -> dict[str, Any]:
    """Cores usable by this process, CPU model and vector extensions, platform, Python, OpenCV, NumPy and
    ONNX Runtime versions."""
    import cv2

    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 0
    return {
        "nproc": cores,
        "cpu": cpu_model(),
        "vector_extensions": vector_extensions(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "onnxruntime": _onnxruntime_version(),
    }


def _onnxruntime_version() -> str:
    try:
        import onnxruntime
    except ImportError:  # the training environment may lack it; the record says so
        return "not installed"
    return str(onnxruntime.__version__)
