"""ERPOTrainer end to end on TorchRL collectors: reaching V*, logging, checkpoints, stopping."""

import gymnasium as gym
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import GymWrapper
from torchrl.record.loggers.csv import CSVLogger

import erpo_torchrl  # noqa: F401
from erpo_torchrl.modules import TabularPolicy
from erpo_torchrl.objectives import ERPOLoss
from erpo_torchrl.tabular import TabularModel, evaluate_policy, value_iteration
from erpo_torchrl.trainers import ERPOTrainer, ExactEvaluation
from erpo_torchrl.trainers.checkpoint import checkpoint_frames

BASE = ["SFFF", "FHFH", "FFFH", "HFFG"]  # gymnasium's 4x4 lake
CHANGED = ["SFFF", "FHFH", "HFFH", "HFFG"]  # a hole where the base policy walks down


def lake(desc):
    return gym.make("FrozenLake-v1", desc=desc, is_slippery=False, max_episode_steps=50)


def small_problem(w=0.2, **loss_kwargs):
    base_model = TabularModel.from_toy_text(lake(BASE), gamma=0.99)
    model = TabularModel.from_toy_text(lake(CHANGED), gamma=0.99)
    pi_star = value_iteration(base_model).policy
    assert evaluate_policy(model, pi_star) < 0.5 * value_iteration(model).optimal_return

    def make_env():
        return GymWrapper(lake(CHANGED))

    policy = TabularPolicy.from_env(make_env(), pi_star=pi_star, w=w)
    loss = ERPOLoss(policy, gamma=0.99, episodes_per_batch=10, **loss_kwargs)
    return model, make_env, policy, loss


def test_erpo_adapts_the_base_policy_to_the_optimum_of_a_small_changed_lake():
    torch.manual_seed(0)
    model, make_env, policy, loss = small_problem(stopping="never")
    collector = Collector(make_env, policy, frames_per_batch=50, total_frames=-1)
    evaluation = ExactEvaluation(model, policy.training_policy)
    trainer = ERPOTrainer(collector=collector, total_frames=15_000, loss_module=loss,
                          progress_bar=False, seed=0, hooks=[evaluation])
    trainer.train()
    final = evaluation.evaluate(trainer.collected_frames)
    assert final["greedy_return"] == pytest.approx(evaluation.optimal_return, rel=1e-9)
    assert evaluation.frames_to_converge is not None
    assert float(policy.w) == 0.0
    # the collector's copy of the policy received the trainer's table (UpdateWeights)
    collector_policy = collector.policy
    torch.testing.assert_close(collector_policy.pi_new, policy.pi_new)


def test_training_runs_under_inference_mode_and_leaves_ordinary_tensors_behind():
    torch.manual_seed(0)
    model, make_env, policy, loss = small_problem(stopping="never")
    collector = Collector(make_env, policy, frames_per_batch=50, total_frames=-1)
    seen = []
    trainer = ERPOTrainer(collector=collector, total_frames=500, loss_module=loss,
                          progress_bar=False, seed=0)
    trainer.register_op("pre_steps_log",
                        lambda batch: seen.append(torch.is_inference_mode_enabled()))
    trainer.train()
    assert seen and all(seen)
    assert not torch.is_inference_mode_enabled()
    for table in (policy.pi_new, policy.pi_star, policy.w, loss.updates):
        assert not table.is_inference()
    policy.pi_new.mul_(1.0)  # the user's own in-place edits of the table still work


def test_logs_and_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    model, make_env, policy, loss = small_problem()
    logger = CSVLogger(exp_name="erpo", log_dir=str(tmp_path / "logs"))
    collector = Collector(make_env, policy, frames_per_batch=50, total_frames=-1)
    trainer = ERPOTrainer(
        collector=collector, total_frames=2_000, loss_module=loss, logger=logger,
        progress_bar=False, seed=0, save_trainer_file=tmp_path / "ckpt",
        hooks=[ExactEvaluation(model, policy.training_policy)],
    )
    trainer.train()
    logged = {str(p.relative_to(tmp_path / "logs" / "erpo" / "scalars")) for p in
              (tmp_path / "logs").rglob("*.csv")}
    assert {"fitness_mean.csv", "w.csv", "entropy.csv", "eval/greedy_return.csv"} <= logged
    # the project's checkpoint, read with no pickle, restores a trainer built the same way
    assert checkpoint_frames(tmp_path / "ckpt") == trainer.collected_frames
    _, make_env, fresh, fresh_loss = small_problem()
    restored = ERPOTrainer(
        collector=Collector(make_env, fresh, frames_per_batch=50, total_frames=-1),
        total_frames=2_000, loss_module=fresh_loss, progress_bar=False, seed=0,
        hooks=[ExactEvaluation(model, fresh.training_policy)],
    ).load_from_file(tmp_path / "ckpt")
    torch.testing.assert_close(fresh.pi_new, policy.pi_new)
    torch.testing.assert_close(fresh.w, policy.w)
    assert restored.collected_frames == trainer.collected_frames


def test_stopping_rule_ends_training_before_the_frame_budget():
    torch.manual_seed(0)
    _, make_env, policy, loss = small_problem(w=0.0, stopping="paper", delta=10.0)
    collector = Collector(make_env, policy, frames_per_batch=50, total_frames=-1)
    trainer = ERPOTrainer(collector=collector, total_frames=100_000, loss_module=loss,
                          progress_bar=False, seed=0)
    trainer.train()
    assert loss.should_stop
    assert trainer.collected_frames < 2_000


def test_trainer_refuses_a_loss_that_is_not_erpo():
    with pytest.raises(TypeError, match="loss_module must be an ERPOLoss"):
        ERPOTrainer(collector=None, total_frames=10, loss_module=torch.nn.Identity())


def test_stop_at_optimum_ends_the_run_where_the_greedy_policy_becomes_optimal():
    from erpo_torchrl.options import default_config
    from erpo_torchrl.run import adapt

    config = default_config("FrozenLake").replace(stop_at_optimum=True)
    result = adapt("erpo/FrozenLake-L1-v0", seed=0, config=config)
    assert result["stopped_by"] == "exact optimum reached" and result["converged"]
    assert result["frames"] == result["frames_to_converge"] < config.total_frames
    assert result["greedy_return"] == pytest.approx(result["optimal_return"], rel=0.01)


def test_stop_at_optimum_must_be_a_bool():
    model, _, policy, _ = small_problem()
    with pytest.raises(ValueError, match="stop_at_optimum must be True or False, got 'yes'"):
        ExactEvaluation(model, policy.training_policy, stop_at_optimum="yes")


@pytest.mark.parametrize("collector_cls", ["MultiSyncCollector", "MultiAsyncCollector"])
def test_multi_process_collectors_keep_their_trajectory_ids(collector_cls):
    # the batches of MultiAsyncCollector come from the workers in any order: only trajectory ids
    # tell which episode a step continues; multi-process collectors always write them
    import torchrl.collectors

    from erpo_torchrl.envs import base_policy
    from erpo_torchrl.builders import EnvMaker, make_erpo_collector

    env_id = "erpo/FrozenLake-L1-v0"
    maker = EnvMaker.for_level(env_id, num_envs=4)
    policy = TabularPolicy.from_env(maker(), pi_star=base_policy(env_id), w=0.5)
    with pytest.raises(ValueError, match="track_traj_ids=False applies to Collector only"):
        make_erpo_collector(maker, policy, 200, num_workers=2,
                            collector_cls=getattr(torchrl.collectors, collector_cls),
                            track_traj_ids=False)
    collector = make_erpo_collector(maker, policy, 200, num_workers=2,
                                    collector_cls=getattr(torchrl.collectors, collector_cls))
    loss = ERPOLoss(policy, episodes_per_batch=1)
    try:
        for batch, _ in zip(collector, range(4)):
            assert ("collector", "traj_ids") in batch.keys(True)
            loss(batch)
    finally:
        collector.shutdown()
    assert int(loss.updates) >= 1


def test_a_collector_with_its_own_copy_of_the_policy_receives_every_update():
    # the collector's policy is another module than the objective's: the trainer pushes the
    # table after every batch (a collector sharing the objective's module needs no push)
    import copy

    torch.manual_seed(0)
    _, make_env, policy, loss = small_problem(stopping="never")
    own = copy.deepcopy(policy)
    collector = Collector(make_env, own, frames_per_batch=50, total_frames=-1)
    assert collector.policy is own
    start = policy.pi_new.clone()
    trainer = ERPOTrainer(collector=collector, total_frames=3_000, loss_module=loss,
                          progress_bar=False, seed=0)
    trainer.train()
    assert not torch.equal(policy.pi_new, start) and float(policy.w) < 0.2
    torch.testing.assert_close(own.pi_new, policy.pi_new)
    torch.testing.assert_close(own.w, policy.w)
