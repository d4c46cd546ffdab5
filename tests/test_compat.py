"""erpo_torchrl.compat: each private TorchRL or tensordict name, reached through one function."""

import types

import pytest
import tensordict
import torch
import torchrl
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import EnvBase
from torchrl.trainers import Trainer

import erpo_torchrl  # noqa: F401  (registers the levels)
from erpo_torchrl import compat
from erpo_torchrl.collectors import TabularCollector
from erpo_torchrl.envs.tabular_env import make_tabular_env
from erpo_torchrl.modules import TabularPolicy


@pytest.fixture
def collector():
    env = make_tabular_env("erpo/FrozenLake-L1-v0", num_envs=4, seed=0, categorical_encoding=True)
    return TabularCollector(env, TabularPolicy.from_env(env), frames_per_batch=8, total_frames=-1,
                            track_traj_ids=False, auto_register_policy_transforms=False,
                            device="cpu")


def test_unchecked_tensordict_equals_the_checked_one():
    source = {"a": torch.arange(3), "b": torch.zeros(3, 2)}
    ours = compat.unchecked_tensordict(dict(source), torch.Size([3]), torch.device("cpu"))
    theirs = TensorDict(source, batch_size=[3], device="cpu")
    assert ours.batch_size == theirs.batch_size and ours.device == theirs.device
    assert (ours == theirs).all()


def test_a_missing_private_name_fails_naming_it_and_the_versions():
    with pytest.raises(compat.CompatError) as info:
        compat._override_of(EnvBase, "_no_such_hook")
    message = str(info.value)
    assert "EnvBase._no_such_hook" in message
    assert f"torchrl {torchrl.__version__}" in message
    assert f"tensordict {tensordict.__version__}" in message
    with pytest.raises(compat.CompatError, match=r"Collector\._carrier"):
        compat.carrier(object())
    with pytest.raises(compat.CompatError, match=r"Trainer\._stop_reason"):
        compat.stop_reason(object())


def test_an_override_must_have_the_private_name():
    def _step_proc_data(self, next_tensordict):
        return next_tensordict

    assert compat.overrides_step_proc_data(_step_proc_data) is _step_proc_data
    with pytest.raises(TypeError, match="does not override"):
        compat.overrides_step_and_maybe_reset(_step_proc_data)


def test_takes_generic_step():
    env = make_tabular_env("erpo/FrozenLake-L1-v0", num_envs=2, seed=0)
    assert not compat.takes_generic_step(env)
    env._post_step_mdp_hooks = lambda tensordict, tensordict_: (tensordict, tensordict_)
    assert compat.takes_generic_step(env)
    del env._post_step_mdp_hooks
    env.__dict__["_torchrl_native_autoreset"] = True
    assert compat.takes_generic_step(env)


def test_collector_state(collector):
    assert compat.acting_policy(collector) is collector.policy
    assert compat.rollout_is_plain(collector)
    assert set(compat.carrier(collector).keys()) == {"observation", "done", "terminated",
                                                     "truncated"}
    assert compat.batch_buffer(collector).batch_size == torch.Size([4, 2])
    root = compat.carrier(collector).clone()
    compat.set_carrier(collector, root)
    assert compat.carrier(collector) is root
    assert collector.fuses()
    batch = collector.rollout()
    assert batch is compat.batch_buffer(collector)  # filled in place
    assert compat.mark_last_step_truncated(collector, batch) is batch
    assert compat.weight_sync_schemes(collector) is None


def test_stop_reason_is_what_request_stop_was_given():
    trainer = types.SimpleNamespace()
    Trainer.request_stop(trainer, "enough")  # TorchRL's own method writes the private name
    assert compat.stop_reason(trainer) == "enough"


def test_set_writer_cursor_moves_the_next_write():
    buffer = ReplayBuffer(storage=LazyTensorStorage(8), batch_size=1)
    buffer.extend(TensorDict({"x": torch.arange(8)}, [8]))
    compat.set_writer_cursor(buffer.writer, 5)
    buffer.extend(TensorDict({"x": torch.tensor([7])}, [1]))
    assert int(buffer.storage[5]["x"]) == 7
    assert buffer.writer.state_dict()["_cursor"] == 6

    class Writer:
        def state_dict(self):
            return {}

    with pytest.raises(compat.CompatError, match="_cursor"):
        compat.set_writer_cursor(Writer(), 0)


def test_importing_the_package_patches_nothing_and_apply_patches_does_once():
    # a fresh interpreter: this test process has run the entry points' patches already
    import subprocess
    import sys

    code = (
        "import tensordict, torchrl.weight_update._ray as r\n"
        "before = (tensordict.TensorDict.from_any, r._DIST_TIMEOUT)\n"
        "import erpo_torchrl, erpo_torchrl.objectives, erpo_torchrl.run, erpo_torchrl.cli\n"
        "assert (tensordict.TensorDict.from_any, r._DIST_TIMEOUT) == before, 'import patched'\n"
        "from erpo_torchrl import compat\n"
        "notes = compat.apply_patches()\n"
        "assert compat.apply_patches() == notes\n"
        "assert r._DIST_TIMEOUT == compat.RAY_WEIGHT_SYNC_TIMEOUT, notes\n"
        "print(notes['from_any'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(("applied", "not applied"))


def test_module_outputs_skip_the_pandas_lookup_and_from_any_still_converts(monkeypatch):
    import importlib.util

    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule

    compat.apply_patches()  # what the entry points do; on tensordict 0.15 a no-op
    lookups = []
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: lookups.append(name) or real(name, *a))
    module = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["x"], out_keys=["y"])
    out = module(TensorDict({"x": torch.ones(4, 3)}, batch_size=[4]))
    assert out["y"].shape == (4, 2) and lookups == []
    tensor = torch.zeros(2)
    assert TensorDict.from_any(tensor) is tensor
    converted = TensorDict.from_any({"a": torch.zeros(2, 3)}, auto_batch_size=True)
    assert isinstance(converted, TensorDict) and converted.batch_size == (2, 3)


def test_the_ray_weight_sync_gives_workers_longer_to_join():
    import torchrl.weight_update._ray as ray_sync

    from erpo_torchrl.distributed import WORKER_SETUP_HOOK, ray_init_config

    compat.apply_patches()
    assert ray_sync._DIST_TIMEOUT == compat.RAY_WEIGHT_SYNC_TIMEOUT
    assert compat.RAY_WEIGHT_SYNC_TIMEOUT.total_seconds() > 60  # TorchRL's own
    # every Ray worker runs the same patches first
    assert ray_init_config(num_cpus=1)["runtime_env"]["worker_process_setup_hook"] == \
        WORKER_SETUP_HOOK
    module, name = WORKER_SETUP_HOOK.rsplit(".", 1)
    from erpo_torchrl.distributed import setup_ray_worker  # the patches, then the levels

    assert getattr(__import__(module, fromlist=[name]), name) is setup_ray_worker
