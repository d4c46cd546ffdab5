"""ERPO's collection on Ray workers (TorchRL's RayCollector) and the benchmark's cells on Ray
tasks, on one local Ray cluster of 2 CPUs for the whole module."""

import json
import os
import signal
import sys
import time
from contextlib import redirect_stdout
from io import StringIO

import pytest

# the system tier (scripts/test.sh --system; .ci/run runs both tiers)
pytestmark = pytest.mark.system

ray = pytest.importorskip(
    "ray", reason='the ray extra is not installed (pip install -e ".[ray]"; CI installs it)')

import torch  # noqa: E402
from hydra.utils import instantiate  # noqa: E402
from torchrl.collectors.distributed import RayCollector  # noqa: E402

import erpo_torchrl  # noqa: E402,F401  (registers the levels)
from erpo_torchrl.benchmark.cells import (  # noqa: E402
    RayExecutor,
    make_cells,
    make_executor,
    read_results,
    run_cells,
)
from erpo_torchrl.builders import EnvMaker, WorkerError, make_erpo_collector  # noqa: E402
from erpo_torchrl.cli import main as erpo_main  # noqa: E402
from erpo_torchrl.distributed import ray_init_config  # noqa: E402
from erpo_torchrl.hydra_configs import erpo as CE  # noqa: E402
from erpo_torchrl.modules import TabularPolicy  # noqa: E402
from erpo_torchrl.options import default_config  # noqa: E402
from erpo_torchrl.run import adapt, build_run  # noqa: E402

from helpers import bounded  # noqa: E402

ENV = "erpo/FrozenLake-L1-v0"


@pytest.fixture(scope="module", autouse=True)
def cluster():
    # one local cluster for the module: every run below finds Ray running and leaves it so
    ray.init(**ray_init_config(num_cpus=2))
    yield
    ray.shutdown()


def test_erpo_on_two_ray_workers_converges_to_v_star():
    config = default_config("FrozenLake").replace(stop_at_optimum=True)
    with bounded(240):
        result = adapt(ENV, seed=0, config=config, collector_cls=RayCollector, num_workers=2)
    assert result["converged"] and result["stopped_by"] == "exact optimum reached"
    assert result["greedy_return"] == pytest.approx(result["optimal_return"], rel=0.01)
    assert result["frames"] < config.total_frames
    assert ray.is_initialized()  # a Ray that was running is left running


def test_the_table_reaches_the_workers_before_the_first_batch_and_after_every_update():
    # each update is followed by a table that is one action everywhere: the next batch, from
    # both workers, must hold that action only
    config = default_config("FrozenLake").replace(total_frames=1_200)  # 4 batches
    run = build_run(EnvMaker.for_level(ENV, num_envs=config.num_envs), seed=0, config=config,
                    collector_cls=RayCollector, num_workers=2)
    policy, actions, batches = run.policy, [3, 0, 2, 1, 3], []

    def only(action):
        table = torch.nn.functional.one_hot(torch.full((policy.n_states,), action),
                                            policy.n_actions).float()
        policy.pi_star.copy_(table)
        policy.pi_new.copy_(table)

    update = run.loss.forward

    def forward(batch):
        batches.append(batch.clone())
        metrics = update(batch)
        only(actions[len(batches)])
        return metrics

    only(actions[0])  # set after the workers were made: only the first push carries it
    run.loss.forward = forward
    with bounded(240):
        run.trainer.train()
    assert len(batches) == 4
    for batch, action in zip(batches, actions):
        assert batch.batch_size == (2, config.num_envs, 5)  # [workers, copies, steps]
        assert (batch["action"] == action).all()
    # each row goes on where it stopped, within a batch and into the next (ERPO's carry-over)
    steps = torch.cat([b.reshape(-1, 5) for b in batches], dim=-1)  # [rows, 20 steps]
    going_on = ~steps["next", "done"][:, :-1].squeeze(-1)
    assert going_on.any()
    assert torch.equal(steps["next", "observation"][:, :-1][going_on],
                       steps["observation"][:, 1:][going_on])


def test_two_bench_cells_on_ray_equal_the_local_executor(tmp_path):
    cells = make_cells("quick", families=["FrozenLake"], levels=[1], algos=["erpo", "qlearning"],
                       seeds=[0])
    assert len(cells) == 2
    local = run_cells(cells, tmp_path / "local", progress=False)
    with bounded(240):
        on_ray = run_cells(cells, tmp_path / "ray", executor="ray", progress=False)
    assert local == on_ray == {"run": 2, "skipped": 0, "ok": 2, "errors": 0}
    fields = ("status", "table_sha256", "frames_to_converge", "frames", "greedy_return")
    records = {name: {r["key"]: {f: r.get(f) for f in fields}
                      for r in read_results(tmp_path / name / "results.jsonl")}
               for name in ("local", "ray")}
    assert records["local"] == records["ray"]
    # resumed as locally: nothing left to run
    assert run_cells(cells, tmp_path / "ray", executor="ray", progress=False)["skipped"] == 2


def _die(cell):
    os._exit(3)  # the task's worker process dies, as on a crash or an OOM kill


def test_a_ray_task_whose_worker_dies_is_recorded_and_run_again(tmp_path):
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # _die, for the workers
    cells = make_cells("quick", families=["FrozenLake"], levels=[1], algos=["qlearning"],
                       seeds=[0])
    with bounded(240):
        counts = run_cells(cells, tmp_path, executor=RayExecutor(run=_die), progress=False)
        assert counts == {"run": 1, "skipped": 0, "ok": 0, "errors": 1}
        (failed,) = read_results(tmp_path / "results.jsonl")
        assert failed["status"] == "error" and failed["key"] == cells[0].key
        assert "died" in failed["error"].lower()
        again = run_cells(cells, tmp_path, executor="ray", progress=False)
    assert again == {"run": 1, "skipped": 0, "ok": 1, "errors": 0}


def test_a_killed_ray_worker_stops_the_run_naming_it():
    config = default_config("FrozenLake").replace(total_frames=10_000_000)
    run = build_run(EnvMaker.for_level(ENV, num_envs=config.num_envs), seed=0, config=config,
                    collector_cls=RayCollector, num_workers=2)
    worker = run.collector.remote_collectors[1]
    pid = ray.get(worker.__ray_call__.remote(lambda self: os.getpid()))
    batches = []

    def kill_after_three(batch):
        batches.append(len(batches))
        if len(batches) == 3:
            os.kill(pid, signal.SIGKILL)
        return batch

    run.trainer.register_op("batch_process", kill_after_three)
    start = time.perf_counter()
    # Ray or the table's push notices first: either way the worker is named, with what is known
    why = (r"(pid \d+: The actor is dead because .+|the table's push to it lost its connection"
           r"|pid \d+, gone)")  # the last: the watch over the workers' processes saw it first
    with bounded(180), pytest.raises(WorkerError, match=rf"collector Ray worker 1 \({why}\) "
                                     r"died mid-run; the run stopped at \d+ frames"):
        run.train()
    assert time.perf_counter() - start < 60
    assert run.collector.remote_collectors == []  # the other worker was stopped with the run


def test_erpo_train_on_ray_prints_the_fields_of_the_local_run(tmp_path):
    def train(*options):
        out = StringIO()
        with redirect_stdout(out):
            code = erpo_main(["train", ENV, "--seed", "0", "--total-frames", "3000", "--json",
                              "--log-dir", str(tmp_path), "--no-progress", *options])
        assert code == 0
        return json.loads(out.getvalue())

    local = train()
    with bounded(240):
        on_ray = train("--collector", "ray", "--workers", "2")
    assert on_ray.keys() == local.keys()
    assert on_ray["frames"] == local["frames"] == 3000 and on_ray["env"] == ENV


def test_the_hydra_ray_collector_node_runs_erpo_on_ray_workers():
    env = EnvMaker.for_level(ENV, num_envs=30)
    node = instantiate(CE.RayCollectorConfig(num_workers=2))
    assert CE._collector_settings(node, env) == (RayCollector, 2, None, {})
    with bounded(240):
        run = CE.make_erpo_run(create_env_fn=env, collector=node, total_frames=600,
                               progress_bar=False)
        assert isinstance(run.collector, RayCollector) and run.collector.num_workers == 2
        assert run.train()["frames"] == 600


def test_bad_ray_settings_fail_with_what_is_allowed():
    maker = EnvMaker.for_level(ENV, num_envs=30)
    policy = TabularPolicy.from_env(maker())
    with pytest.raises(ValueError, match="frames_per_batch=301 must be a multiple of the 2 Ray"):
        make_erpo_collector(maker, policy, 301, num_workers=2, collector_cls=RayCollector)
    with pytest.raises(ValueError, match="sync=False: ERPO's Ray collection is synchronous"):
        make_erpo_collector(maker, policy, 300, num_workers=2, collector_cls=RayCollector,
                            sync=False)
    with pytest.raises(ValueError, match="needs 3 CPUs of the Ray cluster, which has 2"):
        make_erpo_collector(maker, policy, 300, num_workers=3, collector_cls=RayCollector)
    with pytest.raises(ValueError, match="ray_address='auto' is the cluster of a RayCollector"):
        make_erpo_collector(maker, policy, 300, ray_address="auto")
    with pytest.raises(ValueError, match="executor must be one of"):
        make_executor("dask")
    with pytest.raises(ValueError, match="jobs=2 sets the CPUs of a local Ray cluster"):
        make_executor("ray", jobs=2, ray_address="auto")
    with pytest.raises(ValueError, match="is for the Ray executor"):
        make_executor("local", ray_address="auto")
    with pytest.raises(ValueError, match="the Ray address must be 'auto' or HOST:PORT"):
        ray_init_config("")
