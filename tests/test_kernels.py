"""The compiled kernels are cached by numba: a new process loads them, it does not
compile them again (kernels made inside a function would be)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from agents import kernels

ROOT = Path(__file__).resolve().parents[1]
COUNT = """
from agents import filter_kernels, fusion_kernels, kernels
kernels.warm_up()
jitted = [d for m in (filter_kernels, fusion_kernels) for d in vars(m).values()
          if hasattr(d, "stats")]
print(len(jitted), sum(sum(d.stats.cache_misses.values()) for d in jitted),
      sum(sum(d.stats.cache_hits.values()) for d in jitted))
"""


def in_new_process(code: str) -> list[str]:
    """What ``code`` prints, run in a new Python process from the project root, split."""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=600, check=True)
    return out.stdout.split()


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_a_new_process_loads_every_kernel_from_the_cache() -> None:
    def counts() -> list[int]:
        return [int(x) for x in in_new_process(COUNT)]

    counts()  # compiles whatever this machine has not cached yet
    jitted, misses, hits = counts()
    assert jitted >= 8
    assert misses == 0
    assert hits >= 8


def test_an_agent_process_starts_without_scipy_optimize_or_linalg() -> None:
    # scipy.optimize cost an agent a tenth of its start-up (the assignment it was for is
    # compiled: agents.fusion_kernels.assign), and scipy.linalg, which numba's check for
    # a BLAS imports, a fifth (protocol.jit keeps that check from it).
    code = ("import sys, cslam.cli, agents.process; from agents import kernels; "
            "kernels.warm_up(); print('scipy.optimize' in sys.modules, "
            "'scipy.linalg' in sys.modules)")
    assert in_new_process(code) == ["False", "False"]


DOT = """
import sys
import numpy as np
from protocol.jit import njit
@njit
def dot(a):
    return np.dot(a, a)
print('scipy.linalg' in sys.modules, dot(np.ones(3)), 'scipy.linalg' in sys.modules)
"""


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_a_kernel_may_still_call_blas_which_then_brings_scipy_linalg() -> None:
    assert in_new_process(DOT) == ["False", "3.0", "True"]
