"""The core's parameters (daemon/core/params.py): plain frozen dataclasses built once from
the validated config, field for field, so the core never sees pydantic."""

import dataclasses

import pytest

from pathtrackd.daemon.config import config_from_dict, tracker_params
from pathtrackd.daemon.core import params as core_params
from pathtrackd.daemon.core.params import TrackerParams
from pathtrackd.daemon.core.tracker import PathTracker


def test_each_core_dataclass_holds_exactly_its_config_section():
    """A field added to a config section and not to its dataclass (or the other way) fails
    here; the values are the config's, overrides and all."""
    cfg = config_from_dict({"mpc": {"q_lateral_error": 7.5, "solver": "piqp"}, "estimator": {"method": "rls"},
                            "vehicle": {"steering_ratio": 18.0}}, environ={})
    p = tracker_params(cfg)
    assert isinstance(p, TrackerParams)
    for f in dataclasses.fields(TrackerParams):
        section, built = getattr(cfg, f.name), getattr(p, f.name)
        cls = getattr(core_params, f.type)
        assert type(built) is cls and dataclasses.is_dataclass(built)
        expected = set(type(section).model_fields) - ({"id"} if f.name == "vehicle" else set())
        assert {g.name for g in dataclasses.fields(cls)} == expected, f.name
        assert all(getattr(built, k) == getattr(section, k) for k in expected), f.name
    assert (p.mpc.q_lateral_error, p.estimator.method, p.vehicle.steering_ratio) == (7.5, "rls", 18.0)
    assert p.vehicle.wheelbase_m == pytest.approx(cfg.vehicle.cg_to_front_axle_m + cfg.vehicle.cg_to_rear_axle_m)


def test_core_parameters_are_frozen_and_carry_no_pydantic():
    p = tracker_params(config_from_dict({}, environ={}))
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.mpc.q_lateral_error = 1.0
    with pytest.raises((AttributeError, TypeError)):     # slots: no stray attribute slips in
        p.vehicle.cornering_stiffness = 1.0
    for f in dataclasses.fields(p):
        assert not hasattr(getattr(p, f.name), "model_fields"), f.name


def test_the_tracker_hands_its_components_the_dataclasses():
    """(The closed-loop tests of test_tracker.py run every component on them: slots raise on
    any field a component reads that the dataclass lacks.)"""
    tr = PathTracker(tracker_params(config_from_dict({}, environ={})))
    assert type(tr.controller.cfg) is core_params.MpcParams
    assert type(tr.error_filter.cfg) is core_params.ErrorFilterParams
    assert type(tr.estimator.cfg) is core_params.EstimatorParams
    assert type(tr.understeer.cfg) is core_params.EstimatorParams
