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

    On a CPU without AVX512 both runs take the same path, so the two are equal there
    whatever the code does; on one with it, they are equal only where the code does not
    depend on those kernels.
    """
    outs = []
    for disabled in ("", NUMPY_AVX512):
        env = dict(os.environ, NPY_DISABLE_CPU_FEATURES=disabled)
        argv = [sys.executable, "-c", script, *args]
        outs.append(subprocess.run(argv, env=env, capture_output=True, text=True, check=True))
    return outs[0].stdout, outs[1].stdout
