"""Helpers shared by the simulation tests."""

from __future__ import annotations

import os
import subprocess
import sys

NUMPY_AVX512 = "X86_V4 AVX512_ICL AVX512_SPR"
"""numpy's CPU features whose kernels round ``exp``, ``log``, ``pow`` and the inverse
trigonometric functions differently from the C library (``NPY_DISABLE_CPU_FEATURES``)."""


def outputs_with_and_without_avx512(script: str, args: list[str]) -> tuple[str, str]:
    """The stdout of ``python -c script *args`` with numpy's AVX512 kernels on, then off.

    On a CPU without AVX512 both runs would take the same path, equal whatever the code
    does, so the test is skipped there; on one with it, they are equal only where the
    code does not depend on those kernels.
    """
    import pytest
    from numpy._core._multiarray_umath import __cpu_features__

    if not __cpu_features__.get("AVX512_ICL", False):
        pytest.skip("this CPU has no AVX512_ICL: both runs would take numpy's same path")
    outs = []
    for disabled in ("", NUMPY_AVX512):
        env = dict(os.environ, NPY_DISABLE_CPU_FEATURES=disabled)
        argv = [sys.executable, "-c", script, *args]
        outs.append(subprocess.run(argv, env=env, capture_output=True, text=True, check=True))
    return outs[0].stdout, outs[1].stdout
