"""Settings every test shares: one torch thread per process, each test in its own empty working
directory, and the tests that share an expensive module fixture, or a Ray cluster, on one
pytest-xdist worker.

scripts/test.sh runs the suite on every core (``-n auto --dist loadgroup``); a test that must
not be spread over workers is put in an ``xdist_group`` here (or by its own
``@pytest.mark.xdist_group``): the tests of a group run one after another on one worker, so a
module fixture is built once and one Ray cluster runs at a time.
"""

import os

import pytest

# One torch (OpenMP) thread per process unless set otherwise: the tests' tensors are small, and
# with a pytest-xdist worker per core (and the subprocesses, collector workers and Ray workers
# the tests start, which inherit it) more threads only fight over the cores; on this project's
# 2-core machine, busy with other work, a run of ERPO took 14 times longer with 2 threads than 1.
if "OMP_NUM_THREADS" not in os.environ:
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)

# module file -> group of all its tests: a module-wide fixture that must exist once
_MODULE_GROUPS = {
    # one local Ray cluster of 2 CPUs for the whole module (its autouse ``cluster`` fixture)
    "test_ray.py": "ray",
}
# (module file, fixture) -> group of the tests that use that module-scoped fixture
_FIXTURE_GROUPS = {
    ("test_reliability.py", "uninterrupted"): "reliability-uninterrupted",
    ("test_hydra_baselines.py", "sweeps"): "hydra-baselines-sweeps",
    ("test_throughput.py", "result"): "throughput-result",
}


# the slowest tests (tens of seconds each, most of them starting processes), first in line on
# pytest-xdist workers, longest first: a worker that starts one of them near the end of the run
# would leave the others idle (the groups above go first anyway: xdist starts with the largest)
_SLOW_FIRST = (
    "tests/test_docs.py::",
    "tests/test_examples.py::",
    "tests/test_trainer.py::test_a_collector_with_its_own_copy_of_the_policy",
    "tests/test_baselines.py::test_every_baseline_trains_and_is_evaluated_exactly",
    "erpo_torchrl/baselines/ppo.py::",
    "tests/test_reliability.py::test_a_dead_worker_stops_the_run",
    "tests/test_trainer.py::test_multi_process_collectors_keep_their_trajectory_ids",
    "tests/test_properties.py::",
    "tests/test_hydra_configs.py::test_train_py_multirun_sweep",
    "erpo_torchrl/baselines/ppo_bc.py::",
    "tests/test_cli.py::test_train_with_worker_processes",
    "tests/test_sweep.py::test_sweep_runs_variants_and_baselines_in_worker_processes",
    "tests/test_reliability.py::test_two_runs_in_one_log_dir",
    "tests/test_tabular_policy.py::test_weights_reach_collector_workers_in_other_processes",
    "tests/test_baselines.py::test_compiled_ppo_makes_the_updates_of_eager_ppo",
)


def _slow_rank(item):
    return next((rank for rank, prefix in enumerate(_SLOW_FIRST)
                 if item.nodeid.startswith(prefix)), len(_SLOW_FIRST))


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist reads the groups (--dist loadgroup)
def pytest_collection_modifyitems(config, items):
    if hasattr(config, "workerinput"):  # a pytest-xdist worker: the order only schedules
        items.sort(key=_slow_rank)  # stable: the rest keep their order
    for item in items:
        name = item.path.name
        group = _MODULE_GROUPS.get(name)
        if group is None:
            group = next((g for (module, fixture), g in _FIXTURE_GROUPS.items()
                          if module == name and fixture in item.fixturenames), None)
        if group is not None and item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(autouse=True)
def _own_working_directory(tmp_path_factory, monkeypatch):
    """Each test in a fresh empty directory: what a command writes where it is run (``runs/``
    of ``erpo train``, Hydra's outputs) goes there, never into the repository, and no two tests
    (on two workers at once) write the same path. The test's own ``tmp_path`` is left empty."""
    monkeypatch.chdir(tmp_path_factory.mktemp("cwd"))
