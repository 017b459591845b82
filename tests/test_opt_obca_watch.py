"""``obca_slow_iteration``: the single-car OBCA solves are watched for slow iterations, as the joint ones are."""

from opt_helpers import DATA

from cr_opt.config import OptConfig
from cr_opt.solve import solve
from cr_opt.stages import nlp as nlp_mod
from cr_opt.strategies import load_strategies

BASE = dict(degree=3, elements_per_step=2)


def test_a_slow_single_car_solve_is_stopped_and_the_car_falls_back_to_its_steps():
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(**BASE, obca_slow_iteration=1e-9))  # every watched iteration is too slow
    first = [st for st in r.stages if st.name == "obca"][0]
    assert first.status == nlp_mod.SLOW and first.iterations == nlp_mod.SLOW_WINDOW
    assert any(st.name == "obca_steps" for st in r.stages)  # the failed car's steps are checked, as for any failure


def test_without_the_watch_the_same_solves_run_to_their_end():
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(**BASE, obca_slow_iteration=None))
    assert r.status == "solved" and r.verification["passed"]
    assert all(st.status != nlp_mod.SLOW for st in r.stages)
    assert all(st.success for st in r.stages if st.name == "obca")
