"""Constraints declared once (facegraph.nodes.constraints): an estimator and the node that wraps
it accept exactly the same parameter values."""

from __future__ import annotations

import pytest

import numpy as np

from facegraph.nodes.audio.cca import CCA
from facegraph.nodes.audio.nodes_cca import CCAAnalysis
from facegraph.nodes.constraints import Interval, Items, Options, node_params, validate_params
from facegraph.nodes.retarget.mapping import Retargeting
from facegraph.nodes.retarget.nodes_retarget import RetargetBuild, RetargetMap
from facegraph.nodes.speech.common import SilenceFloor, Standardizer
from facegraph.nodes.speech.linear import LinearVoiceMap
from facegraph.nodes.speech.motion import MotionIndex
from facegraph.nodes.speech.network import VoiceNetwork
from facegraph.nodes.speech.nodes_linear import MapLinear, TrainLinear
from facegraph.nodes.speech.nodes_motion import BuildMotion
from facegraph.nodes.speech.nodes_network import MapNetwork, MapVoice, TrainNetwork
from facegraph.nodes.text.nodes_text import BuildUnits
from facegraph.nodes.text.unitsel import UnitIndex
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


# (estimator, node, node parameter, estimator parameter, values tried)
NODE_CASES = [
    (VoiceNetwork, TrainNetwork, "hidden", "hidden", [0, 1, 20, 1000, 1001]),
    (VoiceNetwork, TrainNetwork, "context", "context", [-1, 0, 12, 13]),
    (VoiceNetwork, TrainNetwork, "activation", "activation", ["tanh", "relu", "softmax"]),
    (VoiceNetwork, TrainNetwork, "alpha", "alpha", [-1.0, 0, 100.0]),
    (VoiceNetwork, TrainNetwork, "max_iter", "max_iter", [0, 1, 100000, 100001]),
    (VoiceNetwork, TrainNetwork, "validation_fraction", "validation_fraction",
     [-0.1, 0, 0.5, 0.9, 0.95]),
    (VoiceNetwork, TrainNetwork, "patience", "patience", [0, 1, 10**6]),
    (VoiceNetwork, TrainNetwork, "articulation", "articulation", ["match", "none", "more"]),
    (VoiceNetwork, TrainNetwork, "seed", "random_state", [-1, 0, 7, 2**32 - 1, 2**32]),
    (VoiceNetwork, MapNetwork, "context", "context", [-1, 0, 12, 13]),
    (VoiceNetwork, MapVoice, "context", "context", [-1, 0, 12, 13]),
    (LinearVoiceMap, TrainLinear, "context", "context", [-1, 0, 5, 6]),
    (LinearVoiceMap, MapLinear, "context", "context", [-1, 0, 5, 6]),
    (LinearVoiceMap, TrainLinear, "n_components", "n_components", [0, 1, 5, None]),
    (LinearVoiceMap, TrainLinear, "reg", "reg", [-1e-3, 0, 10, 11]),
    (LinearVoiceMap, TrainLinear, "feature", "feature", ["mfcc", "lsf", "pitch"]),
    (CCA, CCAAnalysis, "reg", "reg", [-1e-3, 0, 10, 11]),
    (UnitIndex, BuildUnits, "max_context", "max_context", [-1, 0, 5, 6]),
    (UnitIndex, BuildUnits, "n_app_features", "n_app_features", [-1, 0, 3, 30]),
    (MotionIndex, BuildMotion, "segment_s", "segment_s", [0.1, 0.2, 3.0, 3.5]),
    (MotionIndex, BuildMotion, "top", "top", [0, 1, 100, 101]),
]


def _accepts(cls, **kw):
    try:
        validate_params(cls(**kw))
    except InputError:
        return False
    return True


@pytest.mark.parametrize("cls, node, name, key, values", NODE_CASES,
                         ids=[f"{c[1].__name__}.{c[2]}" for c in NODE_CASES])
def test_each_node_accepts_what_its_estimator_accepts(cls, node, name, key, values):
    param = node.params[name]
    for v in values:
        assert (param.check(v)[1] is None) == _accepts(cls, **{key: v}), (name, v)


@pytest.mark.parametrize("cls, node, name, key", [
    (VoiceNetwork, TrainNetwork, "max_iter", "max_iter"),
    (VoiceNetwork, TrainNetwork, "seed", "random_state"),
    (LinearVoiceMap, TrainLinear, "reg", "reg"),
    (UnitIndex, BuildUnits, "max_context", "max_context"),
    (MotionIndex, BuildMotion, "top", "top")])
def test_node_defaults_are_the_estimators_unless_the_node_says_otherwise(cls, node, name, key):
    assert node.params[name].default == getattr(cls(), key)


def test_fit_checks_the_table_before_touching_the_data():
    """Each estimator's ``fit`` refuses a bad parameter with the table's message, whatever the
    data (here: none)."""
    X = np.random.RandomState(0).normal(size=(20, 3))
    cases = [
        (lambda: VoiceNetwork(hidden=0).fit([], []),
         r"VoiceNetwork: hidden must be in \[1, 1000\]"),
        (lambda: VoiceNetwork(silence_column=-1).fit([], []),
         r"silence_column must be >= 0 or None"),
        (lambda: LinearVoiceMap(context=(1, 9)).fit(X, X),
         r"LinearVoiceMap: context must be in \[0, 5\] or a list of 2 values in \[0, 5\]"),
        (lambda: CCA(reg=-1).fit(X, X), r"CCA: reg must be in \[0, 10\], got -1"),
        (lambda: CCA(n_components=0).fit(X, X), r"CCA: n_components must be >= 1 or None"),
        (lambda: UnitIndex(max_context=9).fit({}, {}, n_shape=1), r"UnitIndex: max_context"),
        (lambda: MotionIndex(weights=(1.0, 0.5)).fit({}, {}, {}, n_shape=1),
         r"MotionIndex: weights must be a list of 3 values >= 0"),
        (lambda: Standardizer(eps=-1.0).fit(X), r"Standardizer: eps must be >= 0"),
        (lambda: SilenceFloor(quantile=1.0).fit(X), r"SilenceFloor: quantile must be in \(0, 1\)"),
    ]
    for call, message in cases:
        with pytest.raises(InputError, match=message):
            call()


def test_cca_keeps_the_bound_the_data_set():
    X = np.random.RandomState(0).normal(size=(20, 3))
    with pytest.raises(InputError, match=r"CCA: n_components must be in \[1, 2\], got 3"):
        CCA(n_components=3).fit(X, X[:, :2])


def test_items_takes_lists_and_tuples_of_the_right_length():
    pair = Items(Interval(int, 0, 5), 2)
    assert pair.accepts((0, 5)) and pair.accepts([2, np.int64(3)])
    assert not pair.accepts((0, 6)) and not pair.accepts((1,)) and not pair.accepts(3)
    assert str(pair) == "a list of 2 values in [0, 5]"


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
            "facegraph.nodes.aam.nrsfm.NRSfM",
            "facegraph.nodes.speech.network.VoiceNetwork",
            "facegraph.nodes.speech.linear.LinearVoiceMap",
            "facegraph.nodes.speech.motion.MotionIndex",
            "facegraph.nodes.speech.common.Standardizer",
            "facegraph.nodes.speech.common.SilenceFloor",
            "facegraph.nodes.text.unitsel.UnitIndex",
            "facegraph.nodes.audio.cca.CCA"} <= set(found)
    for name, cls in found.items():
        init = inspect.signature(cls.__init__).parameters
        assert set(cls._parameter_constraints) <= set(init), name
        est = cls()
        for key in cls._parameter_constraints:
            assert getattr(est, key) is init[key].default or getattr(est, key) == init[key].default
        validate_params(est)
