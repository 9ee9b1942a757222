"""The compiled kernels are cached by numba: a new process loads them, it does not
compile them again (kernels made inside a function would be)."""

from __future__ import annotations

import os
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


NEW_SIGNATURES = """
import tempfile
from dataclasses import replace
from pathlib import Path
from numba.core.registry import CPUDispatcher
from agents import compact_kernels, filter_kernels, fusion_kernels, kernels
from protocol import check_kernels
kernels.warm_up()
def signatures():
    return {(m.__name__, name, str(s)) for m in (filter_kernels, fusion_kernels,
            compact_kernels, check_kernels) for name, d in vars(m).items()
            if isinstance(d, CPUDispatcher) for s in d.signatures}
warmed = signatures()
from cslam.sim import simulate
from world.scenario import load_scenario
paper = load_scenario("paper").with_overrides(steps=60)
for encoding in ("full", "compact"):
    simulate(replace(paper, consensus=replace(paper.consensus, encoding=encoding)),
             Path(tempfile.mkdtemp()) / encoding)
print(sorted(name for _, name, _ in signatures() - warmed))
"""


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_warm_up_gives_every_kernel_the_argument_types_of_a_run() -> None:
    # A kernel called with types warm_up did not pass compiles (or loads) inside a
    # timestep: on a fresh machine 0.5-1 s per kernel and agent, mid-run. The paper
    # scenario's first 60 timesteps (robots meet from timestep 32) pass a neighbour's
    # relabelled labels, and the compact encoding its rebuilt (writable, strided) arrays.
    assert in_new_process(NEW_SIGNATURES) == ["[]"]


BOUNDS = """
import numpy as np
from agents.fusion_kernels import change_between
from tests.factories import random_particles
a = random_particles(6, 4, seed=1)
wide, few = random_particles(6, 9, seed=1), random_particles(5, 4, seed=1)
print(change_between(a.log_w, a.poses, a.labels, a.means, wide.log_w, wide.poses,
                     wide.labels, wide.means),
      change_between(wide.log_w, wide.poses, wide.labels, wide.means, a.log_w, a.poses,
                     a.labels, a.means),
      change_between(a.log_w, a.poses, a.labels, a.means, few.log_w, few.poses,
                     few.labels, few.means))
"""


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_the_state_change_kernel_never_reads_past_either_set(tmp_path: Path) -> None:
    # Sets of other widths or particle counts are a change without end; compiled code
    # does not check its indices, so only with numba's bounds checks on (and a cache of
    # their own) would a read past an array show rather than give some value.
    out = subprocess.run([sys.executable, "-c", BOUNDS], cwd=ROOT, capture_output=True,
                         text=True, timeout=600, check=True,
                         env={**os.environ, "NUMBA_BOUNDSCHECK": "1",
                              "NUMBA_CACHE_DIR": str(tmp_path)})
    assert out.stdout.split() == ["inf", "inf", "inf"]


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


DIVIDE = """
from protocol.jit import njit
@njit(cache=False)
def ratio(a, b):
    return a / b
print(ratio(1.0, 0.0), ratio(-1.0, 0.0), ratio(0.0, 0.0))
"""


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_kernels_divide_as_numpy_does_without_testing_each_divisor() -> None:
    # Python's error model raises on a zero divisor, so numba tests every divisor, and
    # those tests kept LLVM from vectorising the kernels' loops (protocol.jit).
    assert in_new_process(DIVIDE) == ["inf", "-inf", "nan"]
