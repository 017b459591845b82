"""``obca_form``: the single-car OBCA stages' car-obstacle blocks as half-planes (no duals)."""

import pytest
from opt_helpers import DATA

from cr_opt.config import OptConfig, OptConfigError
from cr_opt.solve import solve
from cr_opt.strategies import load_strategies

BASE = dict(degree=3, elements_per_step=2)


def _obca_records(r):
    return [st for st in r.stages if st.name == "obca"]


@pytest.mark.parametrize("form", ["halfplane", "halfplane_fixed"])
def test_single_car_stages_with_halfplane_blocks_fit_no_duals_and_the_lot_solves(form):
    s = load_strategies(DATA / "opt_2v_conflict.json")
    ref = solve(s, OptConfig(**BASE))
    r = solve(s, OptConfig(**BASE, obca_form=form))
    assert r.status == "solved" and r.verification["passed"], r.verification
    # no duals: smaller single-car problems, and no H-OBCA dual fits, since the joint form needs none either
    assert not any(st.name == "hobca_dual" for st in r.stages)
    assert any(st.name == "hobca_dual" for st in ref.stages)
    by_car = {st.vehicle: st.extra["variables"] for st in _obca_records(ref)}
    for st in _obca_records(r):
        assert st.extra["variables"] < by_car[st.vehicle]


def test_an_obca_joint_form_after_halfplane_single_car_stages_gets_its_duals_fitted_at_the_joint_start():
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(**BASE, obca_form="halfplane", static_form="obca", static_fallback=None))
    assert r.status == "solved" and r.verification["passed"], r.verification
    names = [st.name for st in r.stages]
    fits = [k for k, n in enumerate(names) if n == "hobca_dual"]
    assert fits, names  # the joint stage's OBCA blocks start from fitted duals
    assert min(fits) > max(k for k, n in enumerate(names) if n == "obca")  # fitted after the single-car stages
    assert all(st.extra["static_form"] == "obca" for st in r.stages if st.name == "joint")


def test_the_single_car_form_and_the_handover_knobs_are_validated():
    with pytest.raises(OptConfigError, match="obca_form"):
        OptConfig(obca_form="halfplanes").validate()
    OptConfig(obca_form="halfplane_fixed").validate()
    for bad in (0, -5, 1.5, True):
        with pytest.raises(OptConfigError, match="joint_handover_iter"):
            OptConfig(joint_handover_iter=bad).validate()
    OptConfig(joint_handover_iter=None).validate()
    with pytest.raises(OptConfigError, match="obca_refine_restart"):
        OptConfig(obca_refine_restart="no").validate()
