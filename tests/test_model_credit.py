"""ERPOLoss's default credit: action values on the empirical transition model, selected on with
the exponential replicator step; every piece pinned to values computed by hand."""

import math
import re

import pytest
import torch
from tensordict import TensorDict

from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.objectives import ERPOLoss
from erpo_torchrl.objectives.selection import (
    behaviour_policy,
    confident_values,
    exponential_update,
    ratio_update,
)
from erpo_torchrl.objectives.transition_model import TransitionModel

F64 = torch.float64


def add(model, steps):
    """Adds ``(s, a, r, s', terminated)`` tuples to a TransitionModel."""
    s, a, r, n, t = zip(*steps)
    model.add(states=torch.tensor(s), actions=torch.tensor(a), rewards=torch.tensor(r),
              next_states=torch.tensor(n), terminated=torch.tensor(t))


def transitions_batch(steps, traj_ids=None):
    """A flat collector-like batch of ``(s, a, r, s', terminated)`` steps."""
    s, a, r, n, t = zip(*steps)
    done = torch.tensor(t).unsqueeze(-1)
    td = TensorDict(
        {
            "observation": torch.tensor(s),
            "action": torch.tensor(a),
            "next": {"observation": torch.tensor(n),
                     "reward": torch.tensor(r, dtype=torch.float32).unsqueeze(-1),
                     "done": done, "terminated": done, "truncated": torch.zeros_like(done)},
        },
        [len(s)],
    )
    if traj_ids is not None:
        td["collector", "traj_ids"] = torch.tensor(traj_ids)
    return td


# state 0: action 0 stays (reward 0, twice), action 1 pays 1 and ends; state 1 is never acted from
STEPS = [(0, 0, 0.0, 0, False), (0, 0, 0.0, 0, False), (0, 1, 1.0, 1, True)]


def test_policy_evaluation_on_the_counted_model():
    model = TransitionModel(2, 2)
    add(model, STEPS)
    assert model.n_transitions == 2
    assert model.count.tolist() == [2.0, 1.0] and model.terminal_count.tolist() == [0.0, 1.0]
    q, known, v = model.action_values(torch.full((2, 2), 0.5), torch.zeros(2), gamma=0.5,
                                      sweeps=80)
    # V(0) = (0.5 * V(0) * 0.5 + 1 * 0.5)  ->  V(0) = 2/3, Q(0, 0) = 0.5 * V(0) = 1/3
    torch.testing.assert_close(q[0], torch.tensor([1 / 3, 1.0], dtype=F64))
    assert known.tolist() == [[True, True], [False, False]]
    # a state never acted from is worth the least of the states acted from
    assert v[1].item() == pytest.approx(2 / 3) and q[1].tolist() == pytest.approx([2 / 3, 2 / 3])
    assert model.state_visits().tolist() == [3.0, 0.0]


def test_untried_actions_take_their_states_value_under_the_tried_ones():
    model = TransitionModel(1, 3)
    add(model, [(0, 1, 1.0, 0, True), (0, 2, 0.0, 0, True)])
    q, known, _ = model.action_values(torch.tensor([[0.6, 0.2, 0.2]]), torch.zeros(1),
                                      gamma=0.9, sweeps=3)
    # V = (0.2 * 1 + 0.2 * 0) / 0.4 over the tried actions
    assert q[0].tolist() == pytest.approx([0.5, 1.0, 0.0])
    assert known[0].tolist() == [False, True, True]


def test_standard_errors_are_zero_under_deterministic_dynamics():
    model = TransitionModel(2, 2)
    add(model, STEPS * 5)
    q, _, v = model.action_values(torch.full((2, 2), 0.5), torch.zeros(2), gamma=0.5, sweeps=80)
    assert model.standard_errors(q, v, gamma=0.5).abs().max().item() == pytest.approx(0.0, abs=1e-12)


def test_standard_errors_of_a_noisy_pair_and_of_a_pair_tried_once():
    model = TransitionModel(3, 1)
    # (0, 0) pays 1 once and 0 three times, always ending: Q = 0.25, targets 1, 0, 0, 0
    add(model, [(0, 0, 1.0, 1, True)] + [(0, 0, 0.0, 2, True)] * 3 + [(1, 0, 0.0, 2, True)])
    q, _, v = model.action_values(torch.ones(3, 1), torch.zeros(3), gamma=0.9, sweeps=2)
    se = model.standard_errors(q, v, gamma=0.9)
    # squares 0.75**2 + 3 * 0.25**2 = 0.75, variance 0.75 / 3 = 0.25, over 4 tries: se = 0.25
    assert se[0, 0].item() == pytest.approx(0.25)
    # (1, 0) was tried once, so it shows no spread: it takes the pooled variance 0.25 (and its
    # relative form, 4 * Q^2, is 0 at Q = 0), over 1 try
    assert se[1, 0].item() == pytest.approx(0.5)


def test_optimistic_values_make_every_untried_pair_worth_more_than_anything_known():
    model = TransitionModel(2, 2)
    add(model, [(0, 0, -1.0, 0, False)])
    q, v = model.optimistic_values(torch.zeros(2), gamma=0.5, sweeps=40)
    # largest reward -1: paid once (-1) or forever (-2), so the bound is -1 and V_max = 1;
    # Q(0, 0) = -1 + 0.5 * max(Q(0, 0), 1) = -0.5
    torch.testing.assert_close(q, torch.tensor([[-0.5, 1.0], [1.0, 1.0]], dtype=F64))
    assert v.tolist() == pytest.approx([1.0, 1.0])


def test_exponential_update_normalises_by_the_regret():
    pi = torch.tensor([[0.5, 0.5], [0.5, 0.5]])
    q = torch.tensor([[1.0, 0.99], [200.0, 100.0]], dtype=F64)
    new, n = exponential_update(pi, q, torch.ones(2, 2, dtype=torch.bool), eta=1.0)
    # a 1% difference and a 100% one move the table the same: e / (e + 1/e) on the better
    expected = math.e / (math.e + 1 / math.e)
    torch.testing.assert_close(new, torch.tensor([[expected, 1 - expected]] * 2))
    assert n == 4


def test_exponential_update_keeps_a_favoured_untried_action_at_the_pace_of_the_best():
    pi = torch.tensor([[0.6, 0.2, 0.2]])
    q = torch.tensor([[0.5, 1.0, 0.0]], dtype=F64)  # action 0 untried: V(s) of the tried ones
    new, n = exponential_update(pi, q, torch.tensor([[False, True, True]]), eta=1.0)
    # V = 0.5, regret 0.5: advantages +1 (action 1), -1 (action 2), +1 (action 0: favoured)
    weights = [0.6 * math.e, 0.2 * math.e, 0.2 / math.e]
    assert new[0].tolist() == pytest.approx([x / sum(weights) for x in weights], rel=1e-6)
    assert n == 2


def test_exponential_update_leaves_rows_without_regret_and_floors_the_others():
    pi = torch.tensor([[0.5, 0.5], [0.5, 0.5], [0.5, 0.5]])
    q = torch.tensor([[1.0, 1.0], [1.0, 0.0], [0.0, 0.0]], dtype=F64)
    known = torch.tensor([[True, True], [True, True], [False, False]])
    new, n = exponential_update(pi, q, known, eta=50.0, min_prob=0.01)
    assert new[0].tolist() == [0.5, 0.5] and new[2].tolist() == [0.5, 0.5]
    assert new[1].tolist() == pytest.approx([1 / 1.01, 0.01 / 1.01], rel=1e-6)
    assert n == 2


def test_ratio_update_on_values_is_the_papers_rule():
    pi = torch.tensor([[0.5, 0.5], [0.25, 0.75]])
    q = torch.tensor([[3.0, 1.0], [2.0, 3.0]], dtype=F64)
    new, n = ratio_update(pi, q, torch.ones(2, 2, dtype=torch.bool), alpha=2.0)
    # shifted fitness (lowest value 1): [2, 0] and [1, 2]; row 1: 0.25 * 1 and 0.75 * 2, normalised
    assert new[0].tolist() == [1.0, 0.0]
    assert new[1].tolist() == pytest.approx([0.25 / 1.75, 1.5 / 1.75])
    assert n == 4


def test_confident_values_give_the_incumbent_the_benefit_of_the_doubt():
    q = torch.tensor([[1.0, 1.25, 0.5]], dtype=F64)
    se = torch.tensor([[0.25, 0.25, 0.0]], dtype=F64)
    out = confident_values(q, se, torch.tensor([[0.8, 0.1, 0.1]]), confidence=2.0)
    assert out.tolist() == [[1.5, 0.75, 0.5]]


def test_behaviour_policy_explores_without_changing_the_greedy_action():
    target = torch.tensor([[0.5, 0.4, 0.1], [0.1, 0.1, 0.8], [0.5, 0.5, 0.0]])
    out = behaviour_policy(target, explore=torch.tensor([1, 2, 1]), optimism=0.5, floor=0.05)
    assert out.argmax(-1).tolist()[:2] == [0, 2]
    # row 0: 0.5 * target + 0.5 on action 1 = [0.25, 0.7, 0.05], action 1 capped below action 0
    assert out[0, 1].item() / out[0, 0].item() == pytest.approx(1 - 1e-6)
    # row 1: the explore action is the greedy one: [0.05, 0.05, 0.9]
    assert out[1].tolist() == pytest.approx([0.05, 0.05, 0.9])
    # row 2: tied in the target, both may stay tied; the floor lifts the third action
    assert out[2].tolist() == pytest.approx([0.25 / 1.05, 0.75 / 1.05, 0.05 / 1.05])
    torch.testing.assert_close(out.sum(-1), torch.ones(3))


def plain_loss(policy, **kwargs):
    """Model credit with the selection step alone (no confidence, exploration or prior)."""
    options = dict(confidence=0.0, optimism=0.0, exploration=0.0, prior=0.0, min_prob=0.0,
                   eta=1.0, gamma=0.5, sweeps=80, nu=0.1)
    return ERPOLoss(policy, **{**options, **kwargs})


def make_policy(**kwargs):
    return TabularPolicy(2, 2, observation_encoding="categorical", action_encoding="categorical",
                         **kwargs)


def test_one_model_credit_update_on_a_fixed_batch():
    policy = make_policy(w=0.3)
    loss = plain_loss(policy)
    out = loss(transitions_batch(STEPS))
    # Q(0, .) = [1/3, 1], V = 2/3, regret 1/3: advantages -1 and +1 from a uniform row
    expected = [math.exp(-1) / (math.exp(-1) + math.e), math.e / (math.exp(-1) + math.e)]
    assert loss.improved[0].tolist() == pytest.approx(expected)
    assert loss.improved[1].tolist() == [0.5, 0.5]  # never acted from: unchanged
    assert policy.pi_new[0].tolist() == pytest.approx(expected)
    assert float(policy.w) == pytest.approx(0.2)
    assert int(out["pairs_updated"]) == 2 and int(out["episodes"]) == 1
    assert out["fitness_max"].item() == pytest.approx(1.0)
    assert loss.credit.state_values[0].item() == pytest.approx(2 / 3)


def test_the_prior_starts_the_table_near_the_base_policy():
    pi_star = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    loss = ERPOLoss(make_policy(pi_star=pi_star, w=0.3), prior=0.9)
    torch.testing.assert_close(loss.improved, torch.tensor([[0.05, 0.95], [0.95, 0.05]]))


def test_trajectory_ids_and_row_layout_give_the_same_table():
    steps = [(0, 0, 0.0, 0, False), (0, 1, 1.0, 1, True), (0, 0, 0.0, 0, False),
             (0, 0, 0.0, 0, False)]
    with_ids, rows = (ERPOLoss(make_policy(w=0.5)) for _ in range(2))
    torch.manual_seed(0)
    with_ids(transitions_batch(steps, traj_ids=[0, 0, 1, 1]))
    rows(transitions_batch(steps).reshape(2, 2))
    torch.testing.assert_close(with_ids.actor_network.pi_new, rows.actor_network.pi_new)
    torch.testing.assert_close(with_ids.improved, rows.improved)


def test_the_model_and_the_table_survive_a_state_dict_round_trip():
    first = ERPOLoss(make_policy(w=0.5))
    first(transitions_batch(STEPS))
    second = ERPOLoss(make_policy(w=0.5))
    second.load_state_dict(first.state_dict())
    for name in ("keys", "count", "reward_sum", "terminal_count"):
        torch.testing.assert_close(getattr(second.credit.transitions, name),
                                   getattr(first.credit.transitions, name))
    torch.testing.assert_close(second.improved, first.improved)
    torch.testing.assert_close(second.credit.state_values, first.credit.state_values)
    second(transitions_batch(STEPS))  # and training goes on from there
    assert second.credit.transitions.count.tolist() == [4.0, 2.0]


def test_a_checkpoint_of_the_layout_before_the_credit_modules_still_loads():
    # the credit's state used to sit on the loss itself: "preference", "transitions.*", ...
    first = ERPOLoss(make_policy(w=0.5))
    first(transitions_batch(STEPS))
    renamed = {"credit.improved_table": "preference"}
    old = {renamed.get(k, k.removeprefix("credit.")): v for k, v in first.state_dict().items()}
    old["_extra_state"] = {}
    assert "preference" in old and "transitions.count" in old and "credit.settled" not in old
    second = ERPOLoss(make_policy(w=0.5))
    second.load_state_dict(old)
    for key, value in first.state_dict().items():
        torch.testing.assert_close(second.state_dict()[key], value, msg=key)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(credit="returns"),
         re.escape("credit must be one of ('episode', 'model'), got 'returns'")),
        (dict(selection="softmax"), re.escape("selection must be one of ('ratio', 'exponential')")),
        (dict(eta=0.0), r"eta must be in \(0, inf\), got 0.0"),
        (dict(confidence=-1.0), r"confidence must be in \[0, inf\), got -1.0"),
        (dict(optimism=1.5), r"optimism must be in \[0, 1\], got 1.5"),
        (dict(exploration=-0.1), r"exploration must be in \[0, inf\), got -0.1"),
        (dict(prior=1.0), r"prior must be in \[0, 1\), got 1.0"),
        (dict(sweeps=0), "sweeps must be a positive integer, got 0"),
    ],
)
def test_model_credit_options_are_validated(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ERPOLoss(make_policy(), **kwargs)


def test_model_credit_needs_the_next_observation():
    data = transitions_batch(STEPS)
    del data["next", "observation"]
    with pytest.raises(KeyError, match=r"credit='model' needs the next observation"):
        ERPOLoss(make_policy())(data)


def test_the_run_defaults_are_the_objectives_defaults():
    import inspect

    from erpo_torchrl.cli import build_parser
    from erpo_torchrl.options import ERPOConfig

    signature = inspect.signature(ERPOLoss).parameters
    config = ERPOConfig()
    train = build_parser()._subparsers._group_actions[0].choices["train"]
    flags = {action.dest for action in train._actions}
    for name in ("credit", "selection", "eta", "sweeps", "confidence", "optimism", "exploration",
                 "prior", "min_prob", "stopping"):
        assert getattr(config, name) == signature[name].default, name
        assert name in flags, name


def test_a_users_stock_env_without_time_limit_from_a_uniform_table():
    # gymnasium's own CliffWalking, through TorchRL's GymEnv: its episodes never end while the
    # policy falls (no time limit), which the episode credit cannot learn from; the model
    # credit needs no episode to end
    import gymnasium as gym
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv

    from erpo_torchrl.tabular import TabularModel
    from erpo_torchrl.trainers import ERPOTrainer, ExactEvaluation

    torch.manual_seed(0)
    model = TabularModel.from_toy_text(gym.make("CliffWalking-v1"), gamma=0.99, max_steps=500)
    policy = TabularPolicy.from_env(GymEnv("CliffWalking-v1"))
    loss = ERPOLoss(policy, gamma=0.99)
    evaluation = ExactEvaluation(model, policy.training_policy)
    collector = Collector(lambda: GymEnv("CliffWalking-v1"), policy, frames_per_batch=300,
                          total_frames=-1)
    ERPOTrainer(collector=collector, total_frames=15_000, loss_module=loss, hooks=[evaluation],
                progress_bar=False).train()
    assert evaluation.frames_to_converge is not None
    assert evaluation.history[-1]["greedy_return"] == pytest.approx(evaluation.optimal_return)


def test_stored_steps_update_the_table_as_a_collector_batch_does():
    from_buffer, from_batch = (plain_loss(make_policy(w=0.3)) for _ in range(2))
    from_buffer.update_from_episodes(transitions_batch(STEPS))
    from_batch(transitions_batch(STEPS))
    torch.testing.assert_close(from_buffer.improved, from_batch.improved)
    assert from_buffer.credit.transitions.count.tolist() == [2.0, 1.0]


def categorical_policy(n_states, n_actions, pi_star=None):
    policy = TabularPolicy(n_states, n_actions, observation_encoding="categorical",
                           action_encoding="categorical")
    if pi_star is not None:
        policy.pi_star.copy_(pi_star)
    return policy


def test_planner_actions_break_ties_towards_the_table():
    from erpo_torchrl.objectives.selection import planner_actions

    q = torch.tensor([[9.0, 9.0, 9.0], [1.0, 9.0, 9.0], [1.0, 2.0, 3.0]], dtype=F64)
    table = torch.tensor([[0.1, 0.1, 0.8], [0.8, 0.1, 0.1], [0.8, 0.1, 0.1]])
    # row 0: all tied, the table's best (2); row 1: the table's best is not among the best, the
    # first of them (1); row 2: no tie, the best (2)
    assert planner_actions(q, table).tolist() == [2, 1, 2]


def test_replan_on_changes_updates_only_when_the_model_changed():
    # state 0: action 0 loops (reward 0), action 1 ends with reward 1 (deterministic)
    loss = ERPOLoss(categorical_policy(2, 2), replan="changes", confidence=0.0)
    first = loss(transitions_batch([(0, 1, 1.0, 1, True)]))
    assert bool(first["updated"]) and loss.credit.planned_tries.tolist() == [0.0, 1.0, 0.0, 0.0]
    # the same transition again: nothing new, but the table has not settled (it moved)
    loops = 0
    while bool(loss(transitions_batch([(0, 1, 1.0, 1, True)]))["updated"]):
        loops += 1
        assert loops < 50
    credit = loss.credit
    assert bool(credit.settled) and credit.transitions.pair_tries()[1] < 2 * credit.planned_tries[1]
    # settled: the same step teaches nothing until the pair's tries double since the update
    planned = int(credit.planned_tries[1])
    while not bool(loss(transitions_batch([(0, 1, 1.0, 1, True)]))["updated"]):
        assert int(credit.transitions.pair_tries()[1]) < 2 * planned
    assert int(credit.transitions.pair_tries()[1]) == 2 * planned == int(credit.planned_tries[1])
    # a transition never seen before is an update at once
    assert bool(loss(transitions_batch([(0, 0, 0.0, 0, False)]))["updated"])
    # replan="every" updates after every batch
    every = ERPOLoss(categorical_policy(2, 2), replan="every", confidence=0.0)
    assert all(bool(every(transitions_batch([(0, 1, 1.0, 1, True)]))["updated"])
               for _ in range(5))


def test_acting_on_the_planner_follows_it_and_reports_the_improved_table():
    base = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    policy = categorical_policy(2, 3, pi_star=base)
    loss = ERPOLoss(policy, behaviour="planner", exploration=0.0, confidence=0.0)
    # the base action of state 0 is tried and pays 0, looping: the planner now heads for an
    # untried action of state 0 (both tied at R-max's value: the first, 1), and the collector
    # samples it with all but the floor's mass
    loss(transitions_batch([(0, 0, 0.0, 0, False)]))
    assert policy.pi_new[0].argmax().item() == 1 and policy.pi_new[0, 1] > 0.99
    # state 1 was never acted from: every action ties, and the base action (0) goes first
    assert policy.pi_new[1].argmax().item() == 0
    # the run reports the improved table, still the base policy's choice where nothing showed
    # a better action (the untried ones take their state's value)
    assert loss.reported_policy() is loss.improved
    assert loss.reported_policy().argmax(-1).tolist() == [0, 0]
    # the mixture keeps reporting the training policy
    mixed = ERPOLoss(categorical_policy(2, 3, pi_star=base))
    assert torch.equal(mixed.reported_policy(), mixed.actor_network.training_policy())


def test_the_planners_bonus_is_mbie_ebs_and_zero_changes_nothing():
    model = TransitionModel(2, 2)
    # state 0: action 0 tried 4 times (reward 0, back to 0), action 1 once (reward 1, ends)
    add(model, [(0, 0, 0.0, 0, False)] * 4 + [(0, 1, 1.0, 1, True)])
    plain, _ = model.optimistic_values(torch.zeros(2), gamma=0.5, sweeps=60)
    zero, _ = model.optimistic_values(torch.zeros(2), gamma=0.5, sweeps=60, bonus=0.0)
    assert torch.equal(plain, zero)
    q, _ = model.optimistic_values(torch.zeros(2), gamma=0.5, sweeps=60, bonus=0.5)
    # rewards seen span 1: action 1 gains 0.5 / sqrt(1), action 0 0.5 / sqrt(4) per step;
    # Q(0, 1) = 1 + 0.5; Q(0, 0) = 0.25 + 0.5 * max(Q(0, .)) = 0.25 + 0.75 = 1.0
    assert q[0].tolist() == pytest.approx([1.0, 1.5])
    # the untried pairs of state 1 are worth the most, and no tried pair more
    assert bool((q[1] >= q[0].max()).all())
    # before any reward differs the bonus is 0, and a known route to untried pairs keeps its
    # optimism (gamma * v_max), as without the bonus
    fresh = TransitionModel(3, 2)
    add(fresh, [(0, 0, 0.0, 1, False)])
    with_bonus, _ = fresh.optimistic_values(torch.zeros(3), gamma=0.5, sweeps=60, bonus=0.5)
    without, _ = fresh.optimistic_values(torch.zeros(3), gamma=0.5, sweeps=60)
    assert torch.equal(with_bonus, without) and with_bonus[0, 0] == 0.5 * with_bonus[1, 0]


def _safe_report_loss(**options):
    # 4 states, 2 actions; the base policy takes action 0 in state 0
    pi_star = torch.tensor([[1.0, 0.0]] + [[0.5, 0.5]] * 3)
    policy = TabularPolicy(4, 2, pi_star=pi_star, w=0.0, observation_encoding="categorical",
                           action_encoding="categorical")
    return ERPOLoss(policy, behaviour="planner", confidence=0.0, eta=10.0, exploration=0.0,
                    **options)


def test_safe_report_keeps_the_base_action_until_the_better_one_is_confidently_better():
    # action 1 ends in state 1 (reward 1) or state 2 (reward 0): Q = 0.5, a spread of targets
    # 1 and 0 over 2 tries; action 0 ends in state 3 with reward 0.4 (tried once). By hand: the
    # pooled variance of the one noisy pair is 0.5 / 1, so se(0, 1) = sqrt(0.5 / 2) = 0.5 and
    # se(0, 0) = sqrt(0.5 / 1) = 0.707: with c = 0.1, 0.5 - 0.05 < 0.4 + 0.0707
    noisy = [(0, 1, 1.0, 1, True), (0, 1, 0.0, 2, True), (0, 0, 0.4, 3, True)]
    loss = _safe_report_loss(safe_report=0.1)
    loss(transitions_batch(noisy))
    assert loss.improved[0].argmax().item() == 1  # the table moved to the better estimate
    assert loss.reported_policy()[0].tolist() == [1.0, 0.0]  # the report did not, yet
    errors = loss.credit.transitions.standard_errors(*_q_and_v(loss), gamma=0.99)
    assert errors[0].tolist() == pytest.approx([0.5 ** 0.5, 0.5])
    # without the test the better estimate is reported at once
    plain = _safe_report_loss()
    plain(transitions_batch(noisy))
    assert plain.reported_policy()[0].argmax().item() == 1
    # with deterministic dynamics (se = 0) a better action is reported once tried twice: one
    # try shows no spread whatever the dynamics
    certain = _safe_report_loss(safe_report=2.0)
    certain(transitions_batch([(0, 1, 0.5, 1, True), (0, 0, 0.4, 3, True)]))
    assert certain.reported_policy()[0].tolist() == [1.0, 0.0]
    certain(transitions_batch([(0, 1, 0.5, 1, True)]))
    assert certain.reported_policy()[0].tolist() == [0.0, 1.0]


def test_safe_report_is_refused_where_the_reported_policy_is_the_sampled_one():
    with pytest.raises(ValueError, match="safe_report applies to credit='model' with "
                       "behaviour='planner'.*behaviour='mixture'"):
        ERPOLoss(make_policy(), safe_report=2.0)


def _q_and_v(loss):
    model, table = loss.credit.transitions, loss.improved
    q, _, v = model.action_values(table, loss.credit.state_values, gamma=0.99, sweeps=1)
    return q, v


def test_the_sampled_rows_of_states_never_acted_from_are_kept_and_rebuilt_after_a_load():
    loss = plain_loss(make_policy(w=0.3))
    loss(transitions_batch(STEPS))
    credit = loss.credit
    cached = credit._sampled.clone()  # the kept table is written in place
    assert cached is not None
    # a second update recomputes only the rows of the states acted from: the others are the
    # rows computed whole at the first
    visits = credit.transitions.state_visits()
    loss(transitions_batch(STEPS))
    never = visits == 0
    assert never.any() and not never.all()
    assert torch.equal(credit._sampled[never], cached[never])
    # a loaded state is another run's: its rows are computed whole again
    other = plain_loss(make_policy(w=0.3))
    credit.load_state_dict(other.credit.state_dict())
    assert credit._sampled is None


def make_policy_of(pi_star):
    """A categorical policy with the base policy ``pi_star`` and a uniform ``pi_new``."""
    return TabularPolicy(*pi_star.shape, observation_encoding="categorical",
                         action_encoding="categorical", pi_star=pi_star,
                         pi_new=torch.full(pi_star.shape, 1.0 / pi_star.shape[1]))


@pytest.mark.parametrize("large", [False, True])
def test_a_state_never_visited_is_sampled_uniformly_or_as_the_table_says(large):
    # state 0 is acted from; state 1, never visited, has the base policy's action 2
    pi_star = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    options = dict(exploration_states="visited", planner_ties="table") if large else {}
    policy = make_policy_of(pi_star)
    loss = ERPOLoss(policy, confidence=0.0, optimism=0.5, exploration=0.3, prior=0.9,
                    min_prob=1e-3, gamma=0.5, **options)
    loss(transitions_batch([(0, 0, 0.0, 0, False), (0, 1, 1.0, 0, True)]))
    row = [0.1 / 3, 0.1 / 3, 0.9 + 0.1 / 3]  # the improved table: 0.9 base + 0.1 uniform
    assert loss.improved[1].tolist() == pytest.approx(row)
    if large:
        # the planner's tie (every pair untried) goes to the table's best, and no floor here
        expected = [0.5 * row[0], 0.5 * row[1], 0.5 * row[2] + 0.5]
    else:
        # half the mass to the planner's first untried action, every entry raised to the floor
        # 0.3 / sqrt(1 + 0) and held below the table's best action (the cap), renormalised
        mixed = [0.5 * row[0] + 0.5, 0.5 * row[1], 0.5 * row[2]]
        floored = [max(p, 0.3) for p in mixed]
        capped = [min(floored[0], floored[2] * (1 - 1e-6)), floored[1], floored[2]]
        expected = [p / sum(capped) for p in capped]
    assert policy.pi_new[1].tolist() == pytest.approx(expected, rel=1e-6)  # float32 tables
    assert int(policy.pi_new[1].argmax()) == 2  # exploration never changes the best action


def test_the_large_preset_keeps_the_floor_where_the_copies_have_been():
    policy = make_policy_of(torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    loss = ERPOLoss(policy, confidence=0.0, optimism=0.0, exploration=0.3, prior=0.9,
                    min_prob=1e-3, gamma=0.5, exploration_states="visited")
    loss(transitions_batch([(0, 0, 0.0, 0, False)] * 3))  # state 0: three visits
    floor = 0.3 / math.sqrt(1 + 3)
    assert policy.pi_new[0].min().item() >= floor / (1 + 3 * floor) - 1e-12
    assert policy.pi_new[1].min().item() == pytest.approx(0.1 / 3)  # never visited: the table


def test_the_exploring_copies_sample_their_own_table_and_the_others_the_training_policy():
    policy = make_policy_of(torch.tensor([[1.0, 0.0, 0.0]] * 4))
    policy.pi_new.copy_(policy.pi_star)
    policy.set_explorers(2, torch.tensor([[0.0, 0.0, 1.0]] * 4))
    states = torch.tensor([0, 1, 2, 3, 0])
    assert policy.act(states).tolist() == [2, 2, 0, 0, 0]
    assert policy.act(states[:2]).tolist() == [0, 0]  # no more copies than explorers: none
    assert "pi_explore" not in policy.state_dict()  # rebuilt by the loss, never saved
    with pytest.raises(ValueError, match=r"explorers must be an integer >= 0, got -1"):
        policy.set_explorers(-1, policy.pi_star)
    with pytest.raises(ValueError, match=r"must have shape \[4, 3\], got \[2, 3\]"):
        policy.set_explorers(1, torch.ones(2, 3))


def test_the_exploring_copies_follow_the_optimistic_planner():
    # state 0: actions 0 and 1 tried, 2 untried (the planner's choice); state 1 never visited:
    # every pair untried, so the planner's tie goes to the table's best action (the base's, 2)
    policy = make_policy_of(torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    loss = ERPOLoss(policy, confidence=0.0, optimism=0.5, prior=0.9, min_prob=1e-3, gamma=0.5,
                    explorers=1)
    loss(transitions_batch([(0, 0, 0.0, 0, False), (0, 1, 1.0, 0, True)]))
    floored = [1e-3 / 1.002, 1e-3 / 1.002, 1.0 / 1.002]  # one-hot, every entry >= min_prob
    assert policy.explorers == 1
    assert policy.pi_explore[0].tolist() == pytest.approx(floored, rel=1e-6)
    assert policy.pi_explore[1].tolist() == pytest.approx(floored, rel=1e-6)
    # the others sample the mixture, whose most probable action stays the improved table's
    assert policy.pi_new[0].argmax().item() == loss.improved[0].argmax().item() == 0
    assert policy.pi_new[0, 2].item() < 0.5


@pytest.mark.parametrize("options, message", [
    (dict(explorers=2, behaviour="planner"), "explorers applies to credit='model' with "
     "behaviour='mixture'"),
    (dict(explorers=2, credit="episode"), "explorers applies to credit='model'"),
])
def test_explorers_are_refused_where_no_copy_samples_the_mixture(options, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        ERPOLoss(make_policy(), **options)


def test_a_run_keeps_a_copy_that_samples_the_table():
    from erpo_torchrl.options import default_config

    with pytest.raises(ValueError, match="explorers=30 must be below num_envs=30"):
        default_config("FrozenLake").replace(explorers=30)
    assert default_config("FrozenLake").replace(explorers=29).explorers == 29


def test_explorers_need_the_collector_in_this_process():
    import erpo_torchrl  # noqa: F401  (registers the levels)
    from erpo_torchrl.builders import EnvMaker
    from erpo_torchrl.options import default_config
    from erpo_torchrl.run import build_run

    config = default_config("FrozenLake").replace(explorers=3)
    with pytest.raises(ValueError, match="explorers=3 needs the collector in this process"):
        build_run(EnvMaker.for_level("erpo/FrozenLake-L1-v0", num_envs=30), seed=0,
                  config=config, num_workers=2)


def test_exploring_copies_spread_over_the_untried_pairs_of_a_state_acted_from():
    # state 0: action 0 tried, 1 and 2 untried (tied at the planner's top value): the first
    # update (every state at once) takes the table's best, or the first tied pair where the
    # table's best is not among them; each later one spreads the explorers' mass evenly over
    # the tied pairs, so that the copies head for different ones
    policy = make_policy_of(torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    loss = ERPOLoss(policy, confidence=0.0, optimism=0.5, prior=0.9, min_prob=1e-3, gamma=0.5,
                    explorers=1)
    batch = transitions_batch([(0, 0, 0.0, 1, False)])
    loss(batch)
    assert policy.pi_explore[0].tolist() == pytest.approx([1e-3 / 1.002, 1 / 1.002,
                                                           1e-3 / 1.002], rel=1e-6)
    loss(batch)
    spread = [1e-3 / 1.001, 0.5 / 1.001, 0.5 / 1.001]
    assert policy.pi_explore[0].tolist() == pytest.approx(spread, rel=1e-6)
    # state 1, never acted from: the table's best (the base policy's action 2)
    assert policy.pi_explore[1].argmax().item() == 2
