"""The method registry: every method found by discovery, with what the harness needs to know,
and a harness (``crowdgp.analysis``) that never tests a method's name."""

from __future__ import annotations

import ast

import numpy as np
import pytest

from crowdgp.analysis.stage_cache import package_sources
from crowdgp.inference import predictors
from crowdgp.inference.predictors import (
    DEFAULT_METHODS,
    PAPER_HORIZONS,
    REGISTRY,
    RESOURCES,
    Method,
    Prediction,
    build,
    load_methods,
    method,
    reading,
    register,
    with_bayes_twins,
)

TABLE_METHODS = {"ours", "ours_frozen", "ours_untuned", "ours_map", "ours_laplace", "ours_nuts", "igp", "constant_velocity", "social_force",
                 "crowdgp", "crowdgp_nuts", "crowdgp_cal", "crowdgp_nuts_cal"}


def test_discovery_finds_every_method_of_the_table():
    assert set(load_methods()) == TABLE_METHODS
    assert set(DEFAULT_METHODS) <= TABLE_METHODS


def test_entries_are_consistent():
    registry = load_methods()
    assert [m.name for m in registry.values() if m.baseline] == ["constant_velocity"]
    assert [m.name for m in registry.values() if m.paper_model] == ["ours"]
    for entry in registry.values():
        assert entry.reads in (None, *RESOURCES)
        assert entry.bayes_twin_of is None or entry.bayes_twin_of in registry
        for values in (entry.published or {}).values():
            assert len(values) == len(PAPER_HORIZONS)
    # the Bayesian twins read a posterior or fit in their own stage (never the run's MAP fit),
    # and are sampled like the method they are the twin of
    for entry in registry.values():
        if entry.bayes_twin_of is not None:
            assert entry.reads in (None, "posterior", "motion_posterior")
            assert entry.sampled == registry[entry.bayes_twin_of].sampled


def test_bayes_twins_follow_their_methods_in_order():
    assert with_bayes_twins(DEFAULT_METHODS) == [*DEFAULT_METHODS, "ours_map", "ours_laplace", "ours_nuts",
                                                 "crowdgp_nuts", "crowdgp_nuts_cal"]
    assert with_bayes_twins(["constant_velocity"]) == ["constant_velocity"]
    assert with_bayes_twins(["ours", "ours_nuts"]) == ["ours", "ours_nuts"]
    assert reading("posterior", with_bayes_twins(DEFAULT_METHODS)) == ["ours_nuts"]
    assert reading("fit", DEFAULT_METHODS) == ["ours", "ours_frozen"]


def test_cost_order_starts_the_slowest_first():
    order = sorted(load_methods().values(), key=lambda m: -m.cost)
    assert [m.name for m in order][:2] == ["crowdgp_nuts_cal", "crowdgp_nuts"]
    assert order[-1].name == "constant_velocity"


def test_unknown_method_and_missing_resource_are_clear_errors():
    with pytest.raises(ValueError, match="unknown method 'kalman'.*known"):
        method("kalman")
    with pytest.raises(ValueError, match="ours_nuts.*posterior"):
        build("ours_nuts", None, None, None, fit=object())
    with pytest.raises(ValueError, match="reads must be one of"):
        Method("x", lambda *a: None, reads="model.nc")


def test_a_new_method_is_one_registration():
    class Still:
        name, horizon_independent = "standing_still", True

        def predict(self, crowd, horizon, key):
            return Prediction(np.zeros((horizon, 1, 2)))

    try:
        register("standing_still", cost=0.5, bayes_twin_of=None)(lambda scene, split, config: Still())
        assert method("standing_still").cost == 0.5
        assert build("standing_still", None, None, None, fit=object()).name == "standing_still"
        with pytest.raises(ValueError, match="registered twice"):
            register("standing_still")(lambda *a: Still())
    finally:
        REGISTRY.pop("standing_still", None)


def _string_constants(path) -> set[str]:
    tree = ast.parse(path.read_text())
    docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                  if isinstance(node, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef))
                  and node.body and isinstance(node.body[0], ast.Expr)
                  and isinstance(node.body[0].value, ast.Constant)}
    return {node.value for node in ast.walk(tree) if isinstance(node, ast.Constant)
            and isinstance(node.value, str) and id(node) not in docstrings}


def test_the_harness_never_names_a_method():
    """``crowdgp.analysis`` reads the registry's fields (or a method module's name constant)
    instead of testing method names: no string literal in it is a method's name."""
    names = set(load_methods())
    found = {name: sorted(_string_constants(path) & names) for name, path in package_sources()
             if name.startswith("crowdgp.analysis")}
    assert {k: v for k, v in found.items() if v} == {}


def test_registry_module_docstring_names_the_discovery_rule():
    assert "predictor" in predictors.__doc__ and "load_methods" in predictors.__doc__
