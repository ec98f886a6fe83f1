"""Unit tests of the example plugin's nodes: run_node and Chunk, no graph, no scheduler."""

import numpy as np
import pytest

from facegraph.runtime import Chunk, InputError, RunContext, run_node
from facegraph_example.plugin import Gain, Smooth, Stats, gain


def frames(data):
    """A stream chunk: one packet per row, 25 packets per second."""
    data = np.asarray(data, dtype=np.float64)
    return Chunk(data, np.arange(len(data)) * 40_000)


def test_smooth_pads_the_ends_like_the_schedulers():
    x = np.array([[0.0], [3.0], [6.0], [9.0]])
    y = run_node(Smooth, {"radius": 1}, {"x": frames(x)})["y"]
    # the first and last packets are repeated past the ends (context padding)
    np.testing.assert_allclose(y.data[:, 0], [1.0, 3.0, 6.0, 8.0])
    assert len(y) == len(x)


def test_gain_function_and_node_agree():
    x = np.arange(6.0).reshape(3, 2)
    out = run_node(Gain, {"factor": 3.0, "offset": 1.0}, {"x": frames(x)})
    np.testing.assert_allclose(out["y"].data, gain(x, factor=3.0, offset=1.0))
    np.testing.assert_array_equal(out["y"].t_us, [0, 40_000, 80_000])


def test_stats_is_a_value_and_warns_on_constant_columns():
    events = []
    ctx = RunContext(node_id="stats", emit=lambda name, **kw: events.append((name, kw)))
    x = np.array([[1.0, 5.0], [3.0, 5.0]])
    stats = run_node(Stats, {}, {"x": frames(x)}, ctx)["stats"]
    np.testing.assert_allclose(stats["mean"], [2.0, 5.0])
    np.testing.assert_allclose(stats["std"], [1.0, 0.0])
    assert stats["count"] == 2
    assert events and events[0][0] == "warning" and "constant" in events[0][1]["message"]
    weighted = run_node(Stats, {}, {"x": frames(x), "weights": [2.0, 1.0]})["stats"]
    np.testing.assert_allclose(weighted["mean"], [4.0, 5.0])


def test_bad_input_is_a_clear_error():
    with pytest.raises(InputError, match="min_count"):
        run_node(Stats, {"min_count": 5}, {"x": frames(np.ones((2, 1)))})
    with pytest.raises(InputError, match=r"input 'x': expected \(T, D\)"):
        run_node(Stats, {}, {"x": frames(np.ones(3))})
