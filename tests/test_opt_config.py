"""OptConfig: defaults, the YAML mirror, and errors that name the field."""

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cr_opt.config import OptConfig, OptConfigError

ROOT = Path(__file__).resolve().parent.parent


def test_defaults_follow_the_paper():
    c = OptConfig()
    assert (c.degree, c.elements_per_step, c.Ts_bar, c.shrink, c.d_min) == (5, 5, 3.0, 0.5, 0.05)
    assert (c.cost, c.final, c.linear_solver, c.mu_strategy, c.dt) == ("paper", "paper", "mumps", "adaptive", 0.05)
    assert c.final_heading_tol == pytest.approx(math.pi / 10)
    opts = c.ipopt_options()
    assert opts["ipopt.linear_solver"] == "mumps" and opts["ipopt.mu_strategy"] == "adaptive"


def test_yaml_mirrors_the_defaults():
    data = yaml.safe_load((ROOT / "conf" / "opt" / "default.yaml").read_text())
    assert set(data) == set(OptConfig().to_dict())
    assert OptConfig.from_dict(data) == OptConfig()


def test_round_trip_and_overrides():
    c = OptConfig.from_dict({"degree": 3, "pair_margin": None, "Ts_bounds": [1, 5], "ipopt": {"mumps_pivtol": 1e-4}})
    assert c.degree == 3 and c.pair_margin is None and c.Ts_bounds == (1.0, 5.0)
    assert c.ipopt_options()["ipopt.mumps_pivtol"] == 1e-4
    assert OptConfig.from_dict(c.to_dict()) == c


@pytest.mark.parametrize("data, field", [
    ({"degre": 3}, "degre"),
    ({"degree": 0}, "degree"),
    ({"degree": 2.5}, "degree"),
    ({"cost": "time"}, "cost"),
    ({"final": "box"}, "final"),
    ({"linear_solver": "ma57"}, "linear_solver"),
    ({"mu_strategy": "fast"}, "mu_strategy"),
    ({"pair_margin": -1.0}, "pair_margin"),
    ({"shrink": 2.0}, "shrink"),
    ({"Ts_bar": 20.0}, "Ts_bar"),
    ({"Ts_bounds": [3, 1]}, "Ts_bounds"),
    ({"active_set": "yes"}, "active_set"),
    ({"dt": 0}, "dt"),
    ({"warm_mu_min": -1e-6}, "warm_mu_min"),
    ({"mumps_mem_percent": -5}, "mumps_mem_percent"),
    ({"mumps_mem_percent": 20.5}, "mumps_mem_percent"),
    ({"static_columns": 0}, "static_columns"),
])
def test_bad_options_name_the_field(data, field):
    with pytest.raises(OptConfigError) as e:
        OptConfig.from_dict(data)
    assert e.value.field == field and field in str(e.value)


def test_the_mumps_workspace_reaches_ipopt_and_the_user_may_override_it():
    assert OptConfig().ipopt_options()["ipopt.mumps_mem_percent"] == 20
    assert OptConfig(mumps_mem_percent=1000).ipopt_options()["ipopt.mumps_mem_percent"] == 1000
    assert OptConfig(ipopt={"mumps_mem_percent": 50}).ipopt_options()["ipopt.mumps_mem_percent"] == 50


def test_numbers_with_an_exponent_are_numbers():
    # YAML 1.1 (PyYAML) reads 1e-2 as a string; IPOPT then failed with "type mismatch" in the first solve
    import yaml

    c = OptConfig.from_dict(yaml.safe_load("d_min: 5e-2\nipopt: {mu_init: 1e-2, print_timing_statistics: 'no'}"))
    assert c.d_min == 0.05 and c.ipopt == {"mu_init": 0.01, "print_timing_statistics": "no"}


def test_importing_cr_opt_pins_casadis_openblas_to_one_thread_unless_the_user_set_it():
    code = "import os, cr_opt; print(os.environ['OPENBLAS_NUM_THREADS'])"
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"
    out = subprocess.run([sys.executable, "-c", code], env={**env, "OPENBLAS_NUM_THREADS": "2"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "2"
