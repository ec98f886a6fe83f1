"""Constraints declared once (facegraph.nodes.constraints): an estimator and the node that wraps
it accept exactly the same parameter values."""

from __future__ import annotations

import pytest

from facegraph.nodes.constraints import Interval, Options, node_params, validate_params
from facegraph.nodes.retarget.mapping import Retargeting
from facegraph.nodes.retarget.nodes_retarget import RetargetBuild, RetargetMap
from facegraph.runtime import InputError

CASES = {
    "clamp": [0, -1, 0.05, 3, None, float("inf")],
    "gain": [-0.1, 0, 1.5, 20],
    "max_sd_ratio": [0.99, 1, 1.5, 200],
    "min_missing": [0, 0.01, 0.5, 0.99, 1],
    "scaling": ["sd", "geometric", "other"],
    "pose": ["fixed", "follow", "still"],
}


def estimator_accepts(**kw):
    try:
        validate_params(Retargeting(**kw))
    except InputError:
        return False
    return True


@pytest.mark.parametrize("name", sorted(CASES))
def test_retargeting_and_its_node_accept_the_same_values(name):
    param = RetargetBuild.params[name]
    for v in CASES[name]:
        node_ok = param.check(v)[1] is None
        assert node_ok == estimator_accepts(**{name: v}), (name, v)
    assert param.default == getattr(Retargeting(), name)  # the defaults declared once too


def test_errors_name_the_estimator_parameter_and_rule():
    with pytest.raises(InputError, match=r"Retargeting: clamp must be > 0 or None, got 0"):
        validate_params(Retargeting(clamp=0))
    with pytest.raises(InputError, match=r"min_missing must be in \(0, 1\), got 1"):
        validate_params(Retargeting(min_missing=1))
    assert "out of range (0, 1)" in RetargetBuild.params["min_missing"].check(1.0)[1]


def test_the_map_override_follows_the_same_gain_rule():
    gain = RetargetMap.params["gain"]
    assert gain.default is None and gain.check(None) == (None, None)
    assert gain.check(-1.0)[1] and gain.check(50.0)[1] is None


def test_node_params_needs_one_constraint_per_parameter():
    class Est:
        _parameter_constraints = {"a": [Interval(int, 1, None), Options(0)], "b": [bool]}

        def __init__(self, a=1, b=True):
            self.a, self.b = a, b

    with pytest.raises(ValueError, match="exactly one"):
        node_params(Est, a="doc")
    assert node_params(Est, b="doc")["b"].default is True
    with pytest.raises(InputError, match="Est: b must be bool, got 1"):
        validate_params(Est(b=1))


def _estimators():
    import importlib
    import inspect
    import pkgutil

    import facegraph.nodes
    found = {}
    for info in pkgutil.walk_packages(facegraph.nodes.__path__, "facegraph.nodes."):
        module = importlib.import_module(info.name)
        for _, obj in inspect.getmembers(module, inspect.isclass):
            if "_parameter_constraints" in vars(obj):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return found


def test_every_constraint_table_matches_its_init_and_accepts_the_defaults():
    """The sklearn contract over every estimator that declares constraints: each constrained
    name is an ``__init__`` parameter stored under its own name, and the defaults pass."""
    import inspect
    found = _estimators()
    assert {"facegraph.nodes.retarget.mapping.Retargeting",
            "facegraph.nodes.aam.dense.RBFMeshFitter",
            "facegraph.nodes.aam.nrsfm.NRSfM"} <= set(found)
    for name, cls in found.items():
        init = inspect.signature(cls.__init__).parameters
        assert set(cls._parameter_constraints) <= set(init), name
        est = cls()
        for key in cls._parameter_constraints:
            assert getattr(est, key) is init[key].default or getattr(est, key) == init[key].default
        validate_params(est)
