"""Generated changed environments: random lakes and Garnet MDPs (erpo_torchrl/envs/generated/)."""

import hashlib
import json
import math
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from erpo_torchrl.cli import main
from erpo_torchrl.envs import base_policy, get_level, level_ids, tabular_model
from erpo_torchrl.envs import generated
from erpo_torchrl.envs.generated import describe, generated_ids, instance_id
from erpo_torchrl.tabular import evaluate_policy, value_iteration

LAKES = [
    "erpo/RandomLake-n8-wall-d10-h0.1-p0-s3-v0",
    "erpo/RandomLake-n12-serpentine-d24-h0.15-p0-s1-v0",
    "erpo/RandomLake-n9-holes-d7-h0.1-p0-s2-v0",  # odd: rounded up to 8
    "erpo/RandomLake-n5-wall-d2-h0-p0-s0-v0",
]
SLIPPERY = ["erpo/RandomLake-n8-wall-d6-h0.1-p0.1-s0-v0",
            "erpo/RandomLake-n6-holes-d4-h0.1-p0.6666666666666666-s4-v0"]
GARNETS = ["erpo/Garnet-S40-A3-b2-c4-both-g1_5-s0-v0", "erpo/Garnet-S40-A3-b2-c4-trans-g1-s1-v0",
           "erpo/Garnet-S30-A4-b3-c3-reward-g1_5-s2-v0"]


def model_digest(env_id):
    model = tabular_model(env_id)
    digest = hashlib.sha256()
    for tensor in (model.transitions, model.rewards, model.terminated, model.start):
        digest.update(tensor.numpy().tobytes())
    return digest.hexdigest()


def test_ids_name_every_parameter_and_read_back():
    env_id = instance_id("RandomLake", size=8, detour=10, seed=3)
    assert env_id == "erpo/RandomLake-n8-wall-d10-h0.1-p0-s3-v0"
    assert get_level(env_id).base_id == "erpo/RandomLake-n8-wall-d10-h0.1-p0-s3-base-v0"
    assert get_level(env_id).max_steps == 128 and get_level(env_id).gamma == 0.99
    assert generated_ids("RandomLake:size=6,kind=holes,slip=0.2,detour=4", [0, 1]) == [
        "erpo/RandomLake-n6-holes-d4-h0.1-p0.2-s0-v0",
        "erpo/RandomLake-n6-holes-d4-h0.1-p0.2-s1-v0"]
    assert generated_ids("Garnet:states=100,gap=1-5", [7]) == [
        "erpo/Garnet-S100-A4-b3-c10-both-g1_5-s7-v0"]
    # left-out parameters take their defaults, in any order: the same instance
    short = "erpo/RandomLake-s3-d10-n8-v0"
    assert short in level_ids() and model_digest(short) == model_digest(env_id)
    assert base_policy(short).equal(base_policy(env_id))


def test_an_instance_is_the_same_from_its_id_in_another_process():
    ids = [LAKES[0], SLIPPERY[0], GARNETS[0]]
    here = [model_digest(i) for i in ids]
    # drawn again from nothing: the caches emptied
    generated.lake_instance.cache_clear()
    generated.garnet_instance.cache_clear()
    generated.release_models()
    assert [model_digest(i) for i in ids] == here
    code = ("import hashlib, json, sys; from erpo_torchrl.envs import tabular_model\n"
            "def d(i):\n m = tabular_model(i); h = hashlib.sha256()\n"
            " for t in (m.transitions, m.rewards, m.terminated, m.start):\n"
            "  h.update(t.numpy().tobytes())\n"
            " return h.hexdigest()\n"
            "print(json.dumps([d(i) for i in sys.argv[1:]]))")
    out = subprocess.run([sys.executable, "-c", code, *ids], capture_output=True, text=True,
                         check=True, timeout=120, env={**os.environ, "PYTHONHASHSEED": "123"})
    assert json.loads(out.stdout.strip().splitlines()[-1]) == here
    # another seed, another lake
    assert model_digest(LAKES[0].replace("-s3-", "-s4-")) != here[0]


@pytest.mark.parametrize("env_id", LAKES + SLIPPERY)
def test_the_change_cuts_the_base_policy_below_the_optimum(env_id):
    model, base_model = tabular_model(env_id), tabular_model(get_level(env_id).base_id)
    optimal = value_iteration(model).optimal_return
    base = evaluate_policy(model, base_policy(env_id))
    assert base < optimal - 1e-9
    # the base policy is value iteration's on the unchanged lake, optimal there (the capped
    # slippery optimum is not stationary: the stationary base policy comes within a hair)
    assert evaluate_policy(base_model, base_policy(env_id)) == pytest.approx(
        value_iteration(base_model).optimal_return, rel=1e-3 if "-p0-" not in env_id else 1e-12)
    # the generator's own check (on the successor table) found the same numbers; on a
    # slippery lake ties may break the other way there: it bounds every way of breaking them
    found = describe(env_id)
    assert found["optimal_return"] == pytest.approx(optimal, rel=1e-9, abs=1e-12)
    assert base <= found["base_return_bound"] * (1 + 1e-9) + 1e-12
    assert found["base_return_bound"] < optimal
    if "-p0-" in env_id:
        assert base == found["base_return"] == found["base_return_bound"] == 0.0  # a new hole


@pytest.mark.parametrize("env_id", LAKES)
def test_the_new_shortest_path_is_the_detour_longer(env_id):
    """On a deterministic lake V* = 0.99^(steps - 1): the path lengths read off the exact model
    of the unchanged and the changed lake."""
    d = int(env_id.split("-d")[1].split("-")[0])
    def steps(level_id):
        return 1 + round(math.log(value_iteration(tabular_model(level_id)).optimal_return)
                         / math.log(0.99))

    old, new = steps(get_level(env_id).base_id), steps(env_id)
    assert new - old == d + d % 2  # a grid is bipartite: an even detour
    found = describe(env_id)
    assert (found["old_length"], found["new_length"]) == (old, new)
    size = int(env_id.split("-n")[1].split("-")[0])
    assert old == 2 * (size - 1)
    base_map, changed_map = found["base_map"], found["changed_map"]
    assert len(base_map) == size and all(len(row) == size for row in changed_map)
    # only holes are added, start and goal stay
    for before, after in zip(base_map, changed_map):
        for a, b in zip(before, after):
            assert a == b or (a == "F" and b == "H")
    assert sum(row.count("H") for row in changed_map) > sum(row.count("H") for row in base_map)


@pytest.mark.parametrize("env_id", LAKES[:2])
def test_the_detour_walks_against_the_base_policy(env_id):
    """Along the new optimal path of a wall or serpentine lake, the base policy's action is
    not the optimal one on at least detour / 2 steps: every step back towards the start's
    side, which the base policy never takes."""
    model = tabular_model(env_id)
    optimal = value_iteration(model).policy.argmax(-1)
    old = base_policy(env_id).argmax(-1)
    state = int(model.start.argmax())
    disagree = steps = 0
    while not model.terminated[state, optimal[state]].any():
        disagree += int(old[state] != optimal[state])
        state = int(model.transitions[state, optimal[state]].argmax())
        steps += 1
    found = describe(env_id)
    assert steps == found["new_length"] - 1  # the last step, into the goal, ends it
    assert disagree >= found["detour"] // 2


@pytest.mark.parametrize("env_id", GARNETS)
def test_garnet_changes_keep_the_gap_in_range(env_id):
    model = tabular_model(env_id)
    optimal = value_iteration(model).optimal_return
    base = evaluate_policy(model, base_policy(env_id))
    gap = 100 * (optimal - base) / optimal
    assert gap >= 1.0 and (gap <= 5.0 or "_5-" not in env_id)
    assert describe(env_id)["gap"] == pytest.approx(gap, rel=1e-6)
    # the branching factor, and the change only on the base policy's pairs
    branching = int(env_id.split("-b")[1].split("-")[0])
    base_model = tabular_model(get_level(env_id).base_id)
    assert ((base_model.transitions > 0).sum(-1) == branching).all()
    assert ((model.transitions > 0).sum(-1) == branching).all()
    changed = ((model.transitions != base_model.transitions).any(-1)
               | (model.rewards != base_model.rewards).any(-1))
    pairs = describe(env_id)["changed_pairs"]
    assert sorted(map(tuple, changed.nonzero().tolist())) == sorted(map(tuple, pairs))
    pi = base_policy(env_id).argmax(-1)
    assert all(pi[s] == a for s, a in pairs)
    assert not value_iteration(model).policy.equal(base_policy(env_id))


@pytest.mark.parametrize("env_id", [LAKES[0], SLIPPERY[1], GARNETS[0]])
def test_the_model_agrees_with_sampled_steps(env_id):
    model = tabular_model(env_id)
    env = gym.make(env_id)
    rng = np.random.default_rng(0)
    state, _ = env.reset(seed=0)
    assert model.start[state] > 0
    for _ in range(400):
        action = int(rng.integers(model.n_actions))
        nxt, reward, terminated, truncated, _ = env.step(action)
        assert model.transitions[state, action, nxt] > 0
        assert model.rewards[state, action, nxt] == pytest.approx(reward)
        assert bool(model.terminated[state, action, nxt]) == terminated
        state = env.reset()[0] if terminated or truncated else nxt
    # the frequencies of one pair's next states
    base = env.unwrapped
    counts = np.zeros(model.n_states)
    s, a = (0, 0) if "Garnet" in env_id else (int(model.start.argmax()), 1)
    for _ in range(3000):
        base.s = s
        counts[base.step(a)[0]] += 1
    expected = model.transitions[s, a].numpy()
    assert np.abs(counts / 3000 - expected).max() < 0.04


def test_largest_instances_draw_in_seconds():
    lake = describe("erpo/RandomLake-n50-serpentine-d40-h0.1-p0-s0-v0")
    assert lake["new_length"] - lake["old_length"] == 40 and len(lake["changed_map"]) == 50
    assert lake["optimal_return"] == pytest.approx(0.99 ** (lake["new_length"] - 1))
    garnet = describe("erpo/Garnet-S2500-A4-b3-c250-both-g1_5-s0-v0")
    assert 1 <= garnet["gap"] <= 5 and len(garnet["changed_pairs"]) == 250


def test_bad_ids_and_impossible_instances_are_refused_by_name():
    with pytest.raises(KeyError, match="size must be an integer in \\[4, 50\\], got 51"):
        get_level("erpo/RandomLake-n51-s0-v0")
    with pytest.raises(KeyError, match="unknown part 'x3'"):
        get_level("erpo/Garnet-S10-x3-v0")
    assert "erpo/RandomLake-n51-s0-v0" not in level_ids()
    assert main(["train", "erpo/RandomLake-n8-d40-s0-v0", "--logger", "none"]) == 2
    with pytest.raises(ValueError, match="makes a detour of at most 14 steps, not 40"):
        gym.make("erpo/RandomLake-n8-d40-s0-v0")
    with pytest.raises(ValueError, match="a 4x4 lake holds no detour"):
        describe("erpo/RandomLake-n4-holes-d2-s0-v0")
    with pytest.raises(ValueError, match="a RandomLake generator takes key=value pairs"):
        generated_ids("RandomLake:size=8,seed=3", [0])


def test_erpo_train_json_on_a_generated_instance(capsys):
    assert main(["train", LAKES[3], "--total-frames", "3000", "--json", "--logger",
                 "none"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["env"] == LAKES[3] and result["evaluation"] == "exact"
    assert result["optimal_return"] == pytest.approx(0.99 ** (describe(LAKES[3])["new_length"] - 1))
    assert result["base_return"] == 0.0 and result["frames"] >= 3000
    assert result["max_steps"] == 100 and result["gamma"] == 0.99


def test_erpo_sweep_over_generated_instances(capsys):
    assert main(["sweep", "--generated", "RandomLake:size=5,detour=2", "--generated",
                 "Garnet:states=10,changes=2", "--instances", "0-1", "--seeds", "0", "--set",
                 "total_frames=3000,num_envs=10", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [r["env"] for r in out["runs"]] == [
        "erpo/RandomLake-n5-wall-d2-h0.1-p0-s0-v0", "erpo/RandomLake-n5-wall-d2-h0.1-p0-s1-v0",
        "erpo/Garnet-S10-A4-b3-c2-both-g1-s0-v0", "erpo/Garnet-S10-A4-b3-c2-both-g1-s1-v0"]
    assert all(r["base_return"] < r["optimal_return"] for r in out["runs"])
    assert out["summary"][0]["runs"] == 4 and len(out["levels"]) == 4


def test_exploring_copies_complete_a_serpentine_the_mixture_never_does(capsys):
    # a 30-step serpentine against the base policy (docs/results.md, "Generated changes"): the
    # default's mixture follows the planner about half the steps and never completes it; ten
    # copies that follow the planner alone do, and the reported policy is then optimal
    serpentine = "erpo/RandomLake-n10-serpentine-d30-h0.1-p0-s2000-v0"
    runs = {}
    for name, extra in (("default", []), ("detours", ["--preset", "detours"])):
        assert main(["train", serpentine, "--total-frames", "60000", "--stop-at-optimum",
                     "--json", "--logger", "none", *extra]) == 0
        runs[name] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert not runs["default"]["converged"] and runs["default"]["greedy_return"] == 0.0
    assert runs["detours"]["converged"]
    assert runs["detours"]["greedy_return"] == pytest.approx(runs["detours"]["optimal_return"])
    assert runs["detours"]["min_greedy_return"] >= runs["detours"]["base_return"]
