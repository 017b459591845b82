"""One step time per grid step: element lengths per element in the collocation, the file, the hold, the plots."""

import json
import math

import casadi as ca
import numpy as np
import pytest

from cr_opt.collocation import (
    dynamics_residuals,
    evaluate,
    evaluate_u,
    horizon,
    quadrature,
    step_element_lengths,
    t_to_u,
    u_to_t,
)
from cr_opt.model import bicycle
from cr_opt.plots import step_boundaries
from cr_opt.result import CarTrajectory
from cr_opt.solve import retimed
from cr_opt.synthetic import car, lane_scenario, make_result, straight_drive
from cr_opt.trajectories import TrajectoriesError, load_trajectories, validate_trajectories_dict, write_trajectories
from cr_opt.verify import integrate_inputs, verify

D = 3


def test_element_coordinates_and_seconds_map_both_ways():
    h = step_element_lengths([2.0, 0.5, 4.0], 3, 2)
    assert h.tolist() == [1.0, 1.0, 0.25, 0.25, 2.0, 2.0] and horizon(h, 6) == pytest.approx(6.5)
    u = np.array([0.0, 0.5, 2.0, 3.0, 4.5, 6.0])
    t = u_to_t(u, h, 6)
    assert t.tolist() == pytest.approx([0.0, 0.5, 2.0, 2.25, 3.5, 6.5])
    assert t_to_u(t, h, 6) == pytest.approx(u)
    assert u_to_t([2.5], 0.4, 5) == pytest.approx([1.0])  # one length for all: the old uniform clock


def _drive(h: np.ndarray):
    """A constant-input arc with unequal elements, exact at every collocation column (v, delta linear)."""
    N = len(h)
    U = np.tile(np.array([[0.3], [0.1]]), (1, N))
    from cr_opt.collocation import column_u

    t = u_to_t(column_u(N, D), h, N)
    v, dl = 0.3 * t, 0.1 * t
    # psi' = v tan(delta) / L is not polynomial: the residual test uses the linear states only
    return t, U, v, dl


def test_the_dynamics_and_the_cost_use_each_elements_own_length():
    h = np.array([0.5, 2.0, 1.0])
    t, U, v, dl = _drive(h)
    Z = np.zeros((5, len(t)))
    Z[3], Z[4] = v, dl
    f = bicycle(2.5)
    R = np.asarray(dynamics_residuals(ca.DM(Z), ca.DM(U), ca.DM(h[None, :]), f, D))
    assert np.max(np.abs(R[3:])) < 1e-9  # v' = a, delta' = omega hold with the per-element lengths
    wrong = np.asarray(dynamics_residuals(ca.DM(Z), ca.DM(U), float(h.mean()), f, D))
    assert np.max(np.abs(wrong[3:])) > 0.1  # one length for all does not
    one = ca.Function("one", [ca.SX.sym("z", 5), ca.SX.sym("u", 2)], [ca.SX(1.0)])
    assert float(quadrature(ca.DM(Z), ca.DM(U), ca.DM(h[None, :]), one, D)) == pytest.approx(h.sum())
    # evaluate() at seconds lands on the same polynomial as evaluate_u() at element coordinates
    z1, u1 = evaluate(Z, U, h, D, np.array([0.25, 1.5, 3.0]))
    z2, u2 = evaluate_u(Z, U, D, t_to_u(np.array([0.25, 1.5, 3.0]), h, 3))
    assert np.allclose(z1, z2) and np.allclose(u1, u2)
    assert z1[3] == pytest.approx(0.3 * np.array([0.25, 1.5, 3.0]))


def test_retimed_per_element_scales_each_element_by_its_own_ratio():
    N = 3
    Z = np.ones((5, N * D + 1))
    U = np.ones((2, N))
    Zr, Ur = retimed(Z, U, np.array([1.0, 2.0, 0.5]))
    assert Ur[0].tolist() == [1.0, 4.0, 0.25] and Ur[1].tolist() == [1.0, 2.0, 0.5]
    assert Zr[3, 0] == 1.0 and Zr[3, 1:D + 1].tolist() == [1.0] * D and Zr[3, D + 1:2 * D + 1].tolist() == [2.0] * D
    assert np.all(Zr[[0, 1, 2, 4]] == 1.0)  # the path is unchanged


def _held_drive(starts: np.ndarray, a: np.ndarray, T: float, dt: float = 0.05) -> CarTrajectory:
    """A straight drive whose acceleration is held on intervals that begin at ``starts``."""
    t = np.arange(0.0, T + 1e-9, dt)
    k = np.searchsorted(starts, t + 1e-9, side="right") - 1
    acc = a[k]
    b = np.append(starts, T)
    v = np.zeros_like(t)
    x = np.zeros_like(t)
    for n, s in enumerate(t):  # exact integrals of the piecewise-constant acceleration
        j = k[n]
        v0 = np.sum(a[:j] * np.diff(b)[:j])
        x0 = sum(np.sum(a[:q] * np.diff(b)[:q]) * (b[q + 1] - b[q]) + 0.5 * a[q] * (b[q + 1] - b[q]) ** 2
                 for q in range(j))
        v[n] = v0 + a[j] * (s - b[j])
        x[n] = x0 + v0 * (s - b[j]) + 0.5 * a[j] * (s - b[j]) ** 2
    z = np.zeros_like(t)
    return CarTrajectory(0, t, 3.75 + x, 3.75 + z, z, v, z, acc, z)


def test_inputs_held_from_unequal_start_times_integrate_exactly():
    starts = np.array([0.0, 0.3, 1.6, 1.9])
    a = np.array([1.0, -0.5, 0.8, -1.0])
    tr = _held_drive(starts, a, 2.5)
    ok = integrate_inputs(tr, 2.5, period=starts)
    assert np.max(np.abs(ok["x"] - tr.x)) < 1e-6
    bad = integrate_inputs(tr, 2.5, period=0.5)  # a uniform hold reads the inputs on the wrong intervals
    assert np.max(np.abs(bad["x"] - tr.x)) > 1e-3
    with pytest.raises(ValueError, match="increase from 0"):
        integrate_inputs(tr, 2.5, period=np.array([0.1, 0.3]))


def test_step_times_and_hold_starts_round_trip_and_are_validated(tmp_path):
    sc = lane_scenario([car(0, ((2, 1), (1, 1)), ((9, 1), (8, 1)))])
    trajs = {0: straight_drive(0, (3.75, 3.75, 0.0), 17.5)}
    res = make_result(sc, trajs, Ts=3.0)
    res.step_times = [3.0, 1.0, 2.5]
    res.input_starts = [0.0, 1.5, 3.0, 3.5, 4.0, 5.25]
    res.verification = verify(sc, trajs, d_min=0.05, Ts=1.0)
    path = write_trajectories(tmp_path / "trajectories.json", res)
    raw = json.loads(path.read_text())
    assert raw["step_times"] == [3.0, 1.0, 2.5] and raw["input_hold"] == {"period": None, "starts": res.input_starts}
    back = load_trajectories(path)
    assert back.step_times == [3.0, 1.0, 2.5] and back.input_hold["starts"] == res.input_starts
    for field, value, msg in (("step_times", [3.0, -1.0], "positive seconds"),
                              ("input_hold", {"period": None, "starts": [0.5, 1.0]}, "increasing from 0")):
        bad = {**raw, field: value}
        with pytest.raises(TrajectoriesError, match=msg) as e:
            validate_trajectories_dict(bad, source="x.json")
        assert "x.json" in str(e.value) and field in str(e.value)


def test_step_boundaries_follow_the_step_times():
    assert step_boundaries(2.0, 6.0) == [0.0, 2.0, 4.0, 6.0]
    assert step_boundaries([3.0, 0.5, 1.5], 5.0) == pytest.approx([0.0, 3.0, 3.5, 5.0])
    assert step_boundaries([3.0, 0.5, 1.5], 3.2) == pytest.approx([0.0, 3.0])
    assert step_boundaries(None, 4.0) == [0.0] and not math.isnan(step_boundaries([1.0], 1.0)[-1])
