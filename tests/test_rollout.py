"""cr-rollout and the strategies file: greedy rollout mechanics (through the training's policy module and
env, legal-move mask included), cr-strategies/1 round trip and validation errors, the incomplete case
(file written with complete: false, non-zero exit)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cr_opt.strategies import StrategiesError, load_strategies, validate_strategies_dict, write_strategies
from cr_torchrl.envs.options import EnvOptions
from cr_torchrl.grid.rules import FL, FR, B, F
from cr_torchrl.models import SharedCNN, save_policy_file
from cr_torchrl.rollout import greedy_policy, greedy_rollout, main, make_eval_env, rollout_net, to_strategies

PATH_1V = [B, B, FR, FR, F, FR, FL, F]  # car 0 of parking_1v: back out into the lower slot, then drive right


class Scripted(torch.nn.Module):
    """A stand-in Q-network that prefers a fixed action sequence (one action per call)."""

    def __init__(self, actions):
        super().__init__()
        self.actions, self.t = list(actions), 0

    def forward(self, obs):
        q = torch.zeros(*obs.shape[:-3], 7)
        q[..., self.actions[min(self.t, len(self.actions) - 1)]] = 1.0
        self.t += 1
        return q


def test_greedy_rollout_scripted_path():
    res = rollout_net(Scripted(PATH_1V), "parking_1v", EnvOptions(pixels_per_cell=2), legal=False)
    assert res.complete and res.success and res.collisions == 0
    assert res.makespan == len(PATH_1V) == res.steps == res.makespan_arrived
    assert res.states[0][0].front == (6, 8) and res.states[0][-1].front == (12, 6)


def test_greedy_rollout_acts_through_the_policy_module_and_its_mask():
    """The rollout uses the training's q_policy: with the legal-move mask a preferred move into a wall is
    never taken (the best legal one, Stop on a tie, is); without the mask it is, and collides."""
    env = make_eval_env("parking_1v", EnvOptions(pixels_per_cell=2, max_steps=5), legal=True)
    res = greedy_rollout(greedy_policy(Scripted([FR] * 5), env, legal=True), env)  # FR: into the wall at start
    assert res.collisions == 0 and res.looped and not res.complete
    free = rollout_net(Scripted([FR] * 5), "parking_1v", EnvOptions(pixels_per_cell=2, max_steps=5), legal=False)
    assert free.collisions >= 1
    seen = []

    class Spy(Scripted):
        def forward(self, obs):
            seen.append(obs.shape)
            return super().forward(obs)

    env = make_eval_env("parking_1v", EnvOptions(pixels_per_cell=2), legal=True)
    assert greedy_rollout(greedy_policy(Spy(PATH_1V), env, legal=True), env).success
    assert seen[0] == (1, 1, 3, 28, 28)  # the env's own observations, [copies, cars, 3, H, W]


def test_escape_moves_leave_a_loop_seeded_and_collision_free():
    """A policy that always stops loops at once: with escape 0 the rollout ends there; with escape > 0 the
    cars not home take seeded random legal moves at every repeated configuration, none of which collides
    (the policy's own Stop never does), the same seed giving the same rollout."""
    from cr_torchrl.grid.rules import STOP

    opts = EnvOptions(pixels_per_cell=2, max_steps=120, rules="body")

    def run(escape, seed=0):
        env = make_eval_env("parking_2v", opts, legal=True)
        return greedy_rollout(greedy_policy(Scripted([STOP]), env, legal=True), env, escape=escape, seed=seed)

    stuck = run(0.0)
    assert stuck.looped and stuck.steps == 1 and stuck.escapes == 0 and not stuck.complete
    a, b, c = run(0.5), run(0.5), run(0.5, seed=1)
    assert a.looped and a.escapes > 10 and a.collisions == 0 and c.collisions == 0
    assert a.states == b.states and a.steps == b.steps and a.states != c.states
    moved = {vid: len(set(s)) for vid, s in a.states.items()}
    assert all(k > 1 for k in moved.values()), moved  # every car left its start pose
    from cr_torchrl.planner.check import check_strategies

    rep = check_strategies(to_strategies(a, {"kind": "dqn"}), rules="body")  # replayed to the end: every step legal
    assert not rep.ok and rep.step == a.steps and rep.reason.startswith("never arrives"), rep
    with pytest.raises(ValueError, match="escape"):
        run(1.5)


def test_cli_escape_defaults_to_the_policy_file(tmp_path):
    """cr-rollout takes the escape chance and seed that training evaluated with (``meta["rollout"]``), so
    it writes the rollout training ranked: the states equal those of the same network rolled out here with
    that chance and seed; ``--escape 0`` gives the plain greedy rollout."""
    from cr_torchrl.rollout import escape_of, load_for_rollout, options_of

    assert escape_of({}) == (0.0, 0)  # a file from before escapes
    assert escape_of({"rollout": {"escape": 0.5, "seed": 3}}) == (0.5, 3)
    assert escape_of({"rollout": {"escape": 0.5, "seed": 3}}, 0.0, 7) == (0.0, 7)
    path = _untrained_policy(tmp_path / "policy.pt", scenario="parking_2v", rollout={"escape": 0.5, "seed": 3})
    net, meta, _ = load_for_rollout(path)
    opts = options_of(meta)
    direct = rollout_net(net, "parking_2v", opts, legal=False, escape=0.5, seed=3)
    assert direct.escapes > 0 and not direct.complete  # untrained: it loops, escapes, and runs to the limit
    assert main([str(tmp_path), "-o", str(tmp_path / "s.json"), "--no-retime"]) == 2  # incomplete
    st = load_strategies(tmp_path / "s.json")
    assert st.source["escape"] == 0.5 and st.source["seed"] == 3 and st.source["escapes"] == direct.escapes
    assert st.states == direct.states
    assert main([str(tmp_path), "-o", str(tmp_path / "g.json"), "--escape", "0"]) == 2
    g = load_strategies(tmp_path / "g.json")
    assert g.source["escape"] == 0.0 and g.source["escapes"] == 0
    assert g.states == rollout_net(net, "parking_2v", opts, legal=False).states
    assert main([str(tmp_path), "-o", str(tmp_path / "x.json"), "--escape", "2"]) == 2
    assert not (tmp_path / "x.json").exists()


def test_strategies_round_trip(tmp_path):
    res = rollout_net(Scripted(PATH_1V), "parking_1v", EnvOptions(pixels_per_cell=2), legal=False)
    st = to_strategies(res, {"kind": "dqn", "checkpoint": "x.pt", "seed": 0, "commit": None})
    path = write_strategies(tmp_path / "s.json", st)
    back = load_strategies(path)
    assert back.complete and back.makespan == len(PATH_1V)
    assert back.states == st.states and back.scenario.to_dict() == st.scenario.to_dict()
    data = json.loads(path.read_text())
    assert data["format"] == "cr-strategies/1" and data["complete"] is True and data["source"]["kind"] == "dqn"
    assert data["scenario"]["name"] == "parking_1v" and "collisions" in data


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(format="cr-strategies/0"), "format"),
    (lambda d: d["vehicles"][0]["states"].__setitem__(3, {"front": [12, 6], "back": [11, 6]}), "states[3]"),
    (lambda d: d["vehicles"][0]["states"].pop(), "states[-1]"),
    (lambda d: d["vehicles"][0].update(id=7), "vehicles"),
    (lambda d: d.update(complete=False), "complete"),
    (lambda d: d["source"].update(kind="oracle"), "source.kind"),
])
def test_strategies_validation_errors(tmp_path, mutate, field):
    res = rollout_net(Scripted(PATH_1V), "parking_1v", EnvOptions(pixels_per_cell=2), legal=False)
    d = to_strategies(res, {"kind": "dqn"}).to_dict()
    mutate(d)
    with pytest.raises(StrategiesError, match=field.replace("[", r"\[").replace("]", r"\]")):
        validate_strategies_dict(d, source="t.json")


def _untrained_policy(path, scenario="parking_2v", rollout=None):
    from cr_opt.scenario import load_scenario

    torch.manual_seed(0)
    net = SharedCNN((3, 28, 28), channels=[8, 16], kernels=[2, 3], strides=[2, 2], paddings=[0, 1], hidden=[32])
    model = {"name": "small", "channels": [8, 16], "kernels": [2, 3], "strides": [2, 2], "paddings": [0, 1],
             "hidden": [32], "dueling": False}
    meta = {"scenario": load_scenario(scenario).to_dict(), "seed": 0,
            "env_options": {"rewards": {"collision": -1000.0, "stop": -10.0, "distance": -1.0, "time": -1.0,
                                        "goal": 10000.0, "metric": "frobenius", "scale": 1.0},
                            "max_steps": 60, "arrival": None, "pixels_per_cell": 2}}
    if rollout is not None:
        meta["rollout"] = rollout
    save_policy_file(path, net, model, meta)
    return path


def test_cli_incomplete_writes_file_and_exits_nonzero(tmp_path, capsys):
    pol = _untrained_policy(tmp_path / "policy.pt")
    out = tmp_path / "strategies.json"
    rc = main([str(pol), "-o", str(out)])
    assert rc != 0
    assert "INCOMPLETE" in capsys.readouterr().err
    data = json.loads(out.read_text())
    assert data["complete"] is False and data["source"]["kind"] == "dqn"
    assert load_strategies(out).complete is False
    assert out.with_suffix(".png").exists()


def test_cli_from_run_dir_and_other_scenario(tmp_path):
    _untrained_policy(tmp_path / "policy.pt")
    out = tmp_path / "s1.json"
    rc = main([str(tmp_path), "--scenario", "parking_1v", "-o", str(out), "--max-steps", "20"])
    st = load_strategies(out)
    assert st.scenario.name == "parking_1v" and rc == (0 if st.complete else 2)
    assert st.source["checkpoint"].endswith("policy.pt") and st.source["seed"] == 0
    assert np.all([len(s) <= 21 for s in st.states.values()])


def test_legal_actions_mask_at_start():
    from cr_torchrl.envs.options import build_core
    from cr_torchrl.models import legal_actions

    core, _ = build_core("parking_1v", EnvOptions(pixels_per_cell=2))
    st = core.reset(1)
    m = legal_actions(core, st.front, st.back)[0, 0]
    # car 0 faces up from the aisle into the upper slot: FR and FL turn into walls
    assert m.tolist() == [True, False, True, False, True, True, True]
    # every masked-out move really is refused by a wall (or ends in a walled X) when taken alone
    for a in np.nonzero(~m)[0]:
        res = core.step(core.reset(1), np.array([[a]]))
        assert res.collided[0, 0] and (res.state.front == st.front).all()


def _waiting_1v(monkeypatch):
    """cr-rollout's rollout replaced by PATH_1V with two waits at the start (10 steps; a greedy policy that
    waits would repeat a state, which the rollout ends as a loop, so the waits are put in by hand)."""
    from dataclasses import replace

    import cr_torchrl.rollout as ro

    real = ro.rollout_net

    def waiting(net, sc, options, legal, **kw):
        res = real(Scripted(PATH_1V), "parking_1v", options, legal=False)
        return replace(res, states={k: [v[0], v[0], *v] for k, v in res.states.items()}, steps=res.steps + 2)

    monkeypatch.setattr(ro, "rollout_net", waiting)


def test_cli_retimes_by_default_and_keeps_the_policy_makespan(tmp_path, monkeypatch, capsys):
    _waiting_1v(monkeypatch)
    _untrained_policy(tmp_path / "policy.pt", scenario="parking_1v")
    out = tmp_path / "s.json"
    assert main([str(tmp_path), "-o", str(out)]) == 0
    st = load_strategies(out)
    # the two waits dropped, and the path shortcut to the car's single-car optimum (7 moves under plain rules)
    assert st.complete and st.makespan == 7
    assert st.source["policy_makespan"] == len(PATH_1V) + 2 and st.source["retimed"]["makespan_before"] == 10
    assert "retimed: makespan 10 -> 7" in capsys.readouterr().out
    from cr_torchrl.planner.check import check_strategies

    assert check_strategies(st, rules="plain")
    assert main([str(tmp_path), "-o", str(out), "--no-retime"]) == 0
    assert load_strategies(out).makespan == 10


def test_cli_writes_the_policy_schedule_when_retiming_fails(tmp_path, monkeypatch, capsys):
    import cr_torchrl.rollout as ro

    def broken(*a, **k):
        raise RuntimeError("boom")

    _waiting_1v(monkeypatch)
    monkeypatch.setattr(ro, "retime", broken)
    _untrained_policy(tmp_path / "policy.pt", scenario="parking_1v")
    out = tmp_path / "s.json"
    assert main([str(tmp_path), "-o", str(out)]) == 0
    assert load_strategies(out).makespan == 10
    assert "retiming failed (RuntimeError: boom)" in capsys.readouterr().err
