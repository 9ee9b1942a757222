"""Where the compiled kernels (numba) come from: ``slam()`` gives the FastSLAM 1.0
kernels (``agents.filter_kernels``), ``fusion()`` the consensus ones
(``agents.fusion_kernels``), ``compact()`` the compact encoding's
(``agents.compact_kernels``). numba is imported only when one is first asked for, so
processes that never use them start faster; ``warm_up()`` loads them from numba's
cache (compiling them the first time on a machine) before a process joins a run. Without
numba, ``AVAILABLE`` is False and everything runs through the numpy reference
functions.
"""

from __future__ import annotations

import importlib
from functools import cache
from types import ModuleType

import numpy as np

from protocol.messages import COMPILED_CHECK, landmarks_problem

AVAILABLE = COMPILED_CHECK  # numba is installed


@cache
def slam() -> ModuleType:
    """``agents.filter_kernels``: ``predict``, ``update_known``, ``resample``,
    ``candidates``, ``gate_unknown``, ``update_unknown``."""
    return importlib.import_module("agents.filter_kernels")


@cache
def fusion() -> ModuleType:
    """``agents.fusion_kernels``: ``align_labels``, ``information``, ``fuse_add``,
    ``fuse_finish``, ``change_between``, ``missing``, ``width``, ``unshared``, ``assign``."""
    return importlib.import_module("agents.fusion_kernels")


@cache
def compact() -> ModuleType:
    """``agents.compact_kernels``: ``delta_flags``."""
    return importlib.import_module("agents.compact_kernels")


def readonly(a: np.ndarray) -> np.ndarray:
    """A read-only copy, as arrays decoded from a message are (numba types them apart)."""
    out = a.copy()
    out.flags.writeable = False
    return out


def strided(a: np.ndarray) -> np.ndarray:
    """A writable non-contiguous view of a copy of ``a`` (N, C, ...): what the compact
    encoding's rebuilt states give, slices of wider arrays (numba's layout 'A')."""
    wide = np.zeros((a.shape[0], a.shape[1] + 1, *a.shape[2:]), a.dtype)
    wide[:, : a.shape[1]] = a
    return wide[:, : a.shape[1]]


def warm_up() -> None:
    """Call every kernel once, on a tiny problem, with the argument types a run passes,
    so that numba loads (or compiles) each now and not inside the first timestep."""
    f, k = slam(), fusion()
    n, c = 2, 2
    poses, log_w = np.zeros((n, 3)), np.zeros(n)
    means = np.ones((n, c, 2))
    covs = np.tile(np.eye(2), (n, c, 1, 1))
    labels = np.zeros((n, c), dtype=np.int64)
    obs = readonly(np.ones((1, 2)))  # sensor data comes decoded
    f.predict(poses, readonly(np.full(1, 0.1)), readonly(np.zeros((1, 2))),
              np.zeros((n, 1, 2), np.float32), 0.1, 0.1, 1.0, True)
    f.update_known(poses, means, covs, labels, np.ones((n, c), np.int16), log_w, c, obs,
                   np.zeros(1, np.int64), 1.0, 0.0, 1.0)
    f.resample(np.full(n, 1.0 / n), np.zeros(1))
    cols, valid = f.candidates(poses, means, labels, c, 100.0)
    slot, _, _, near = f.gate_unknown(poses, means, covs, cols, valid, obs, 1.0, 0.0, 1.0,
                                      9.0, 13.0)
    f.update_unknown(poses, means, covs, labels, np.ones((n, c), np.int16), log_w, slot,
                     cols, near, obs, 1.0, 0.0, 0.0, 1.0, True, -5.0, 2, 1000, 100.0, 1.0)
    align = k.align_labels(labels, labels.copy())
    own = k.information(means, covs, labels, c)
    pair = np.arange(n, dtype=np.int64)
    # A neighbour's arrays come decoded (read-only), or, in the compact encoding,
    # rebuilt (writable, contiguous or slices); its labels relabelled by global data
    # association are writable.
    as_sent = (readonly, np.copy, strided)
    for form in as_sent:
        k.fuse_add(own.copy(), own, labels, form(means), form(covs), pair, align, 0.5)
        landmarks_problem(form(means), form(covs), form(labels))  # decoding
    k.fuse_finish(own, means, covs, labels)
    k.change_between(log_w, poses, labels, means, log_w.copy(), poses.copy(),
                     labels.copy(), means.copy())
    counts = np.ones((n, c), dtype=np.int16)
    for their_labels, form in ((readonly, readonly), (np.copy, readonly), (np.copy, np.copy),
                               (np.copy, strided), (strided, strided)):
        k.missing(labels, means, covs, c, their_labels(labels), form(counts), form(means),
                  form(covs), pair, align, 0, 9.0, 0.25)
    k.width(labels)
    compact().delta_flags(means, covs, np.ones((n, c), np.int16), labels, means, covs,
                          np.ones((n, c), np.int16), labels, np.arange(n, dtype=np.int32),
                          align)
    k.unshared(labels[0], labels[1])  # best maps are gathered: writable copies
    k.assign(np.ones((1, 2)))
