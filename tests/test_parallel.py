"""Spreading a node's work over processes (runtime.parallel) gives the serial numbers, reports
worker warnings once, and carries no pickled data (results come back through files)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from facegraph.nodes.aam.corpus import summarise_warnings, track_corpus, track_corpus_parallel
from facegraph.runtime import InputError
from facegraph.runtime.parallel import cpu_workers, process_map, task_parts, worker_kept


def _square_and_warn(x):
    if x == 2:
        warnings.warn(f"two is {x}")
    if x < 0:
        raise InputError(f"negative {x}")
    return x * x


def test_process_map_keeps_order_and_collects_warnings():
    seen = []
    out, msgs = process_map(_square_and_warn, [(i,) for i in range(5)], workers=2,
                            progress=lambda d, n: seen.append((d, n)))
    assert out == [0, 1, 4, 9, 16] and msgs == ["two is 2"]
    assert seen[-1] == (5, 5) and len(seen) == 5
    out1, msgs1 = process_map(_square_and_warn, [(i,) for i in range(5)], workers=1)
    assert (out1, msgs1) == (out, msgs)
    with pytest.raises(InputError, match="negative -1"):   # a worker's error reaches the caller
        process_map(_square_and_warn, [(1,), (-1,)], workers=2)
    assert 1 <= cpu_workers() and cpu_workers(limit=1) == 1


_MADE = []   # what _kept_pid's make() was called for, in this process


def _kept_pid(key):
    """A task returning the pid of the process that made its kept value, and how many values
    this process has made so far."""
    import os

    def make():
        _MADE.append(key)
        return os.getpid()
    return worker_kept(("test", key), make), len(_MADE)


def test_worker_kept_is_made_once_per_worker_process_and_key():
    out, _ = process_map(_kept_pid, [("a",)] * 6, workers=2)
    # every task of a worker got the value its process made first, made once per process
    assert {pid for pid, _ in out} <= {pid for pid, made in out if made == 1}
    assert max(made for _, made in out) == 1
    _MADE.clear()
    assert _kept_pid("a")[1] == 1 and _kept_pid("a")[1] == 1   # in this process: once
    assert _kept_pid("b")[1] == 2 and _kept_pid("a")[1] == 3   # another key replaces it


def test_task_parts_keep_the_order_and_shrink_towards_the_end():
    parts = task_parts([f"c{i}" for i in range(270)], 10, workers=2)
    assert [x for p in parts for x in p] == [f"c{i}" for i in range(270)]
    sizes = [len(p) for p in parts]
    # full parts first, then shrinking ones: the two workers' last parts are small
    assert sizes[:20] == [10] * 20 and sizes == sorted(sizes, reverse=True)
    assert sizes[-3:] == [2, 2, 2] and len(parts) < 40
    assert [len(p) for p in task_parts(range(5), 1, workers=2)] == [1] * 5
    assert task_parts([], 10, workers=2) == []


def test_parallel_tracking_equals_serial_and_counts_damaged_frames_once(grid_aam, grid_corpus,
                                                                        grid_s1, tmp_path):
    names = ["bbaf2n", "sgib8n", "bbaf5a"]        # sgib8n has one damaged frame (46)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        serial = track_corpus(grid_aam, grid_corpus, names)
    par, msgs = track_corpus_parallel(grid_aam, grid_s1, names, tmp_path / "work", per_task=1)
    assert list(par) == names
    for n in names:   # equal up to float32 rounding (one BLAS thread sums in another order)
        np.testing.assert_array_equal(par[n]["converged"], serial[n]["converged"])
        np.testing.assert_array_equal(par[n]["timestamps_us"], serial[n]["timestamps_us"])
        np.testing.assert_allclose(par[n]["landmarks"], serial[n]["landmarks"], atol=1e-3)
        np.testing.assert_allclose(par[n]["params"], serial[n]["params"], rtol=1e-3, atol=1e-2)
    assert len(msgs) == 1 and "sgib8n" in msgs[0] and "damaged" in msgs[0]
    note = summarise_warnings(msgs * 3, "tracking")
    assert note.startswith("tracking: 3 warning(s): ") and note.count("sgib8n") == 1
    assert summarise_warnings([], "x") is None
