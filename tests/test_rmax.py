"""R-max and MBIE-EB (erpo_torchrl/baselines/rmax.py): the values by hand on a three-state chain,
the incremental planner against value iteration from scratch, the exact evaluation at every
change, seeds, convergence of rmax-b, and the command line."""

import json
import math

import numpy as np
import pytest
import torch

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl.baselines import train_baseline
from erpo_torchrl.baselines.rmax import (
    ChangeEvaluation,
    ModelBasedExplorer,
    explore,
    value_bounds,
)
from erpo_torchrl.cli import main
from erpo_torchrl.envs import tabular_model
from erpo_torchrl.sweep import summarise, sweep
from erpo_torchrl.tabular import TabularModel, evaluate_policy, greedy_policy, value_iteration

LEFT, RIGHT = 0, 1
GAMMA = 0.9


def chain() -> TabularModel:
    """States 0 - 1 - 2; left from 0 bumps into a wall, right from 2 pays 1 and ends."""
    P = torch.zeros(3, 2, 3, dtype=torch.float64)
    R = torch.zeros_like(P)
    T = torch.zeros_like(P, dtype=torch.bool)
    for s in range(3):
        P[s, LEFT, max(s - 1, 0)] = 1
        P[s, RIGHT, min(s + 1, 2)] = 1
    R[2, RIGHT, 2], T[2, RIGHT, 2] = 1.0, True
    return TabularModel.from_dense(P, R, T, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), GAMMA, 10)


def chain_explorer(**kwargs) -> ModelBasedExplorer:
    lower, upper = value_bounds(chain())
    return ModelBasedExplorer(3, 2, gamma=GAMMA, lower=lower, upper=upper, **kwargs)


def test_the_bounds_are_the_returns_the_rewards_allow():
    lower, upper = value_bounds(chain())
    assert lower == 0.0 and upper == pytest.approx(10.0)  # r_min = 0, r_max / (1 - gamma)
    assert value_bounds(chain(), "once") == (0.0, 1.0)
    assert value_bounds(chain(), 3) == (0.0, 3.0)
    lower, upper = value_bounds(tabular_model("erpo/CliffWalking-L1-v0"))
    assert lower == pytest.approx(-100 / 0.01) and upper == -1.0  # r_max < 0: one step of it
    lower, upper = value_bounds(tabular_model("erpo/Taxi-L1-v0"))
    assert lower == pytest.approx(-10 / 0.01) and upper == pytest.approx(20 / 0.01)


def test_rmax_first_action_and_known_model_by_hand():
    # nothing known: every action of a state worth v_max = 10, a tie, drawn by the uniform
    plain = chain_explorer()
    assert plain.act(0, 0.2) == LEFT and plain.act(0, 0.7) == RIGHT
    # with the base policy (right everywhere) the tie goes to its action
    rmax = chain_explorer(base_actions=[RIGHT] * 3)
    assert rmax.act(0, 0.2) == RIGHT and rmax.act(0, 0.7) == RIGHT
    assert rmax.reported_table().argmax(-1).tolist() == [RIGHT] * 3

    rmax.observe(0, RIGHT, reward=0.0, next_state=1, terminated=False)
    # acting: 0 + 0.9 * V(1), V(1) = 10 (nothing known there); reported: 0 + 0.9 * 0
    assert rmax.acting.q_value(0, RIGHT) == pytest.approx(9.0)
    assert rmax.known.q_value(0, RIGHT) == 0.0
    assert rmax.act(0, 0.7) == LEFT  # the unknown action (10) over the base one (9)

    rmax.observe(1, RIGHT, reward=0.0, next_state=2, terminated=False)
    changed = rmax.observe(2, RIGHT, reward=1.0, next_state=2, terminated=True)
    assert not changed  # the reported policy was right everywhere already (the base policy)
    assert [rmax.known.q_value(s, RIGHT) for s in range(3)] == pytest.approx([0.81, 0.9, 1.0])
    assert rmax.acting.q_value(2, RIGHT) == pytest.approx(1.0)  # it ends the episode
    assert rmax.acting.q_value(1, RIGHT) == pytest.approx(9.0)  # V(2) = 10: left is unknown
    assert rmax.act(2, 0.0) == LEFT and rmax.act(1, 0.0) == LEFT

    rmax.observe(2, LEFT, reward=0.0, next_state=1, terminated=False)
    assert rmax.acting.q_value(2, LEFT) == pytest.approx(9.0)  # 0.9 * V(1) = 0.9 * 10
    assert rmax.acting.q_value(1, RIGHT) == pytest.approx(8.1)  # 0.9 * V(2) = 0.9 * 9
    assert rmax.known.q_value(2, LEFT) == pytest.approx(0.81)  # 0.9 * 0.9 < 1: still right

    rmax.observe(1, LEFT, reward=0.0, next_state=0, terminated=False)
    rmax.observe(0, LEFT, reward=0.0, next_state=0, terminated=False)
    # everything known: both planners give Q* of the chain
    q_star = value_iteration(chain()).q_values
    assert torch.allclose(rmax.acting.q_table(), q_star, atol=1e-9)
    assert torch.allclose(rmax.known.q_table(), q_star, atol=1e-9)
    assert rmax.acting.q_table()[0].tolist() == pytest.approx([0.729, 0.81])  # 0.9 V(0), 0.9 V(1)
    assert [rmax.act(s, 0.0) for s in range(3)] == [RIGHT] * 3


def test_rmax_waits_for_m_visits_and_without_a_base_reports_the_lowest_index():
    rmax = chain_explorer(m=2)
    rmax.observe(2, RIGHT, reward=1.0, next_state=2, terminated=True)
    assert not rmax.is_known(2, RIGHT) and rmax.acting.q_value(2, RIGHT) == pytest.approx(10.0)
    assert rmax.replans == 0
    assert rmax.observe(2, RIGHT, reward=1.0, next_state=2, terminated=True)  # now known
    assert rmax.is_known(2, RIGHT) and rmax.acting.q_value(2, RIGHT) == pytest.approx(1.0)
    # reported: known 1 over unknown 0 at state 2; elsewhere all 0, the lowest index
    assert rmax.reported_table().argmax(-1).tolist() == [LEFT, LEFT, RIGHT]
    rmax.observe(2, RIGHT, reward=5.0, next_state=2, terminated=True)  # a third visit: frozen
    assert rmax.empirical(2, RIGHT) == (1.0, [], 2) and rmax.counts[2 * 2 + RIGHT] == 3
    assert rmax.acting.q_value(2, RIGHT) == pytest.approx(1.0) and rmax.replans == 1


def test_mbie_eb_bonus_by_hand():
    mbie = chain_explorer(rule="mbie-eb", bonus_scale=0.5)
    expected = {1: 1 + 0.5, 2: 1 + 0.5 / math.sqrt(2), 3: 1 + 0.5 / math.sqrt(2), 4: 1 + 0.5 / 2}
    for n in range(1, 5):
        mbie.observe(2, RIGHT, reward=1.0, next_state=2, terminated=True)
        # the model reaches the planner at counts 1, 2, 4: at 3 the bonus is that of 2
        assert mbie.acting.q_value(2, RIGHT) == pytest.approx(expected[n]), n
        assert mbie.known.q_value(2, RIGHT) == pytest.approx(1.0)  # no bonus in the report
    assert mbie.replans == 3
    # one step to a state of which nothing is known: 0 + 0.9 * 10 + bonus, capped at v_max
    mbie.observe(1, RIGHT, reward=0.0, next_state=2, terminated=False)
    assert mbie.acting.q_value(1, RIGHT) == pytest.approx(0.9 * 10 + 0.5)
    # a bonus of 2: 0 + 0.9 * 10 + 2 > 10, capped at v_max
    large = chain_explorer(rule="mbie-eb", bonus_scale=2.0)
    large.observe(0, RIGHT, reward=0.0, next_state=1, terminated=False)
    assert large.acting.q_value(0, RIGHT) == pytest.approx(10.0)


def _value_iteration_of(planner, n_states, n_actions) -> np.ndarray:
    """Q of the planner's own model, by value iteration from scratch (numpy, dense)."""
    pairs = n_states * n_actions
    reward, known, P = np.zeros(pairs), np.zeros(pairs, bool), np.zeros((pairs, n_states))
    for s in range(n_states):
        for a in range(n_actions):
            is_known, r, successors = planner.planned_model(s, a)
            known[s * n_actions + a], reward[s * n_actions + a] = is_known, r
            for s2, p in successors:
                P[s * n_actions + a, s2] += p
    v = np.full(n_states, planner.unknown_value)
    for _ in range(50_000):
        raw = np.clip(reward + planner.gamma * P @ v, planner.lower, planner.upper)
        q = np.where(known, raw, planner.unknown_value)
        new = q.reshape(n_states, n_actions).max(-1)
        if np.abs(new - v).max() < 1e-13:
            break
        v = new
    return q.reshape(n_states, n_actions)


@pytest.mark.parametrize("env_id, rule, m, frames", [
    ("erpo/FrozenLakeSlippery-L1-v0", "rmax", 3, 3000),  # stochastic: the solves
    ("erpo/FrozenLakeSlippery-L1-v0", "mbie-eb", 1, 1500),
    ("erpo/CliffWalking-L2-v0", "rmax", 1, 3000),
    ("erpo/CliffWalking-L1-v0", "mbie-eb", 1, 3000),
])
def test_incremental_planning_is_value_iteration_from_scratch(env_id, rule, m, frames):
    model = tabular_model(env_id)
    lower, upper = value_bounds(model)
    learner = ModelBasedExplorer(model.n_states, model.n_actions, gamma=model.gamma, lower=lower,
                                 upper=upper, rule=rule, m=m, bonus_scale=0.3)
    explore(model, learner, total_frames=frames, seed=0)
    assert learner.replans > 10
    for planner in (learner.acting, learner.known):
        reference = _value_iteration_of(planner, model.n_states, model.n_actions)
        assert np.abs(planner.q_table().numpy() - reference).max() < 1e-6
    # the planners plan with the model of a pair's first m visits (R-max), of all its visits
    # at its last count that is a power of two (MBIE-EB)
    checked = 0
    for s in range(model.n_states):
        for a in range(model.n_actions):
            n = learner.counts[s * model.n_actions + a]
            if n == 0 or (rule == "mbie-eb" and n & (n - 1)):
                continue
            reward, successors, _ = learner.empirical(s, a)
            known, planned_reward, planned = learner.known.planned_model(s, a)
            assert known == (n >= m)
            if known:
                assert planned_reward == pytest.approx(reward)
                assert dict(planned) == pytest.approx(dict(successors))
            checked += 1
    assert checked > 10


def test_change_evaluation_is_exact_and_reuses_only_what_cannot_change():
    model = tabular_model("erpo/FrozenLake-L1-v0")
    generator = torch.Generator().manual_seed(0)
    table = [value_iteration(model).policy]
    evaluation = ChangeEvaluation(model, lambda: table[0])
    first = evaluation.evaluate(0)
    assert first["return"] == pytest.approx(value_iteration(model).optimal_return, abs=1e-12)
    reached = evaluation.reachable(table[0].argmax(-1).tolist())
    unreached = next(s for s in range(model.n_states) if s not in reached)
    other = table[0].clone()
    other[unreached] = torch.roll(other[unreached], 1)
    table[0] = other
    assert evaluation.evaluate(10)["return"] == first["return"]
    assert evaluation.exact_evaluations == 1  # reused: that state is never reached
    table[0] = value_iteration(tabular_model("erpo/FrozenLake-L0-v0")).policy  # the base one
    assert evaluation.evaluate(20)["return"] == 0.0 and evaluation.exact_evaluations == 2
    assert evaluation.frames_to_converge is None
    for frames in range(30, 130, 20):  # random policies, exact whether reused or not
        actions = torch.randint(model.n_actions, (model.n_states,), generator=generator)
        table[0] = torch.nn.functional.one_hot(actions, model.n_actions).float()
        record = evaluation.evaluate(frames)
        assert record["return"] == pytest.approx(evaluate_policy(model, table[0]), abs=1e-12)
    for env_id in ("erpo/Taxi-L1-v0", "erpo/FrozenLakeSlippery-L2-v0"):
        model = tabular_model(env_id)
        evaluation = ChangeEvaluation(model, None)
        actions = torch.randint(model.n_actions, (model.n_states,), generator=generator)
        one_hot = torch.nn.functional.one_hot(actions, model.n_actions).double()
        assert evaluation.policy_return(actions.tolist()) == pytest.approx(
            evaluate_policy(model, one_hot), abs=1e-9)


def test_same_seed_same_run_other_seed_other_run():
    runs = [train_baseline("erpo/Taxi-L1-v0", "rmax", seed=seed, hparams={"total_frames": 1000})
            for seed in (3, 3, 4)]
    same = [{k: r[k] for k in ("table_sha256", "curve", "frames_to_converge", "updates",
                                "acting_return")} for r in runs]
    assert same[0] == same[1]
    assert same[0]["curve"] != same[2]["curve"]  # other start states, other tie draws


def test_rmax_b_converges_on_frozenlake_l1_at_frame_resolution():
    env_id = "erpo/FrozenLake-L1-v0"
    result = train_baseline(env_id, "rmax-b", seed=0, hparams={"total_frames": 4096})
    model = tabular_model(env_id)
    assert result["converged"] and result["frames"] == 4096
    assert result["base_return"] == 0.0 and result["optimal_return"] == pytest.approx(0.99**17)
    ftc = result["frames_to_converge"]
    assert ftc is not None and ftc < 200  # the base policy as the prior: a few episodes
    curve = result["curve"]
    # evaluated at every change: the record at ftc is within 1% of V*, the one before it not
    at = curve["frames"].index(ftc)
    optimum = result["optimal_return"]
    assert abs(curve["greedy_return"][at] - optimum) <= 0.01 * optimum
    assert abs(curve["greedy_return"][at - 1] - optimum) > 0.01 * optimum
    assert all(abs(g - optimum) <= 0.01 * optimum for g in curve["greedy_return"][at:])
    assert ftc % 4096 != 0 and curve["frames"][0] == 0
    # the reported table and its exact returns; the acting policy's return beside it
    table = result["policy"].double()
    assert result["final_return"] == pytest.approx(evaluate_policy(model, table), rel=1e-9)
    assert result["greedy_return"] == pytest.approx(
        evaluate_policy(model, greedy_policy(table)), rel=1e-9)
    assert 0 <= result["acting_return"] <= optimum + 1e-9
    assert result["min_greedy_return"] == 0.0  # the base policy's, at frame 0
    # without the base policy, R-max explores for longer before its report is optimal
    plain = train_baseline(env_id, "rmax", seed=0, hparams={"total_frames": 4096})
    assert plain["converged"] and plain["frames_to_converge"] > ftc


def test_stop_when_stable_and_mbie_eb_b():
    result = train_baseline("erpo/FrozenLake-L1-v0", "mbie-eb-b", seed=1,
                            hparams={"total_frames": 50_000}, stop_when_stable=500)
    assert result["converged"] and result["stopped_by"] == "stable at the optimum"
    assert result["frames"] == result["frames_to_converge"] + 500


def test_cli_json_and_sweep(capsys, tmp_path):
    code = main(["train", "erpo/FrozenLake-L1-v0", "--algo", "rmax-b", "--json", "--logger",
                 "none", "--total-frames", "4096", "--seed", "1", "--log-dir", str(tmp_path)])
    assert code == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["algo"] == "rmax-b" and result["seed"] == 1 and result["converged"] is True
    assert result["frames_to_converge"] < 4096 and result["config"]["m"] == 1
    assert {"acting_return", "known_pairs", "policy_path", "min_greedy_return"} <= set(result)
    results = sweep(["erpo/DistributionShift-L1-v0"], [0], [], run=None, algos=["rmax-b"])
    assert results[0]["variant"] == {"algo": "rmax-b"} and results[0]["frames"] == 20_000
    assert summarise(results)[0]["converged"] == 1


@pytest.mark.parametrize("hparams, message", [
    ({"m": 0}, "m must be a positive integer, got 0"),
    ({"beta": -1}, "beta must be a finite number >= 0, got -1"),
    ({"v_max": "huge"}, "v_max must be 'discounted', 'once' or a finite number, got 'huge'"),
    ({"v_max": -5}, "v_max must be at least the lowest return possible \\(0.0\\), got -5"),
    ({"tol": 0}, "tol must be a finite number > 0, got 0"),
    ({"num_envs": 0}, "num_envs must be a positive integer, got 0"),
    ({"mm": 1}, "'mm' is not a hyperparameter of rmax"),
])
def test_bad_hyperparameters_are_named(hparams, message):
    with pytest.raises(ValueError, match=message):
        train_baseline("erpo/FrozenLake-L1-v0", "rmax", hparams=hparams)


def test_bad_backend_is_named():
    with pytest.raises(ValueError, match="backend must be 'tabular', got 'gym'"):
        train_baseline("erpo/FrozenLake-L1-v0", "mbie-eb", backend="gym")
