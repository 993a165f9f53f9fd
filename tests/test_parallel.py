"""Ensembles across processes: a local pool of single-threaded workers, and Dask distributed.

A run's numbers must not depend on where it ran: every way of running an ensemble
gives the arrays of `simulate(config, key)` for each key, bit for bit.
"""

import dataclasses
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from conftest import tree_allclose

import sbhl_jax as sb
from sbhl_jax.runs import host, parallel

FIELDS = ("time", "crack_length", "interface_force", "block_displacement", "block_detach_time")


def small_config():
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=8, length=160.0),
        population=sb.PopulationParams(density=1.0, n_bonds=3),
        loading=sb.LoadingParams(duration=0.25),
        solver=sb.SolverParams(dt_max=5e-4),
    )


@pytest.fixture(scope="module", autouse=True)
def cache_dir(tmp_path_factory):
    # workers and repeated runs share one persistent compilation cache (in a test folder)
    folder = tmp_path_factory.mktemp("xla-cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("SBHL_CACHE_DIR", str(folder))
    yield folder
    parallel.shutdown_pools()
    mp.undo()


@pytest.fixture(scope="module")
def reference():
    cfg = small_config()
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    return cfg, keys, [sb.simulate(cfg, k) for k in keys]


def assert_same_runs(batch, runs):
    for i, one in enumerate(runs):
        fields = {name: getattr(one, name) for name in FIELDS}
        tree_allclose({name: np.asarray(getattr(batch, name))[i] for name in FIELDS}, fields)
        tree_allclose(batch.energy["balance_error"][i], one.energy["balance_error"])
        assert int(batch.stats["trial_steps"][i]) == int(one.stats["trial_steps"])


@pytest.mark.slow
def test_process_pool_ensemble_equals_sequential_runs(reference, cache_dir):
    cfg, keys, runs = reference
    batch = sb.simulate_ensemble(cfg, keys, parallel="processes", workers=2)
    assert batch.time.shape[0] == 2
    assert_same_runs(batch, runs)
    # the workers wrote compiled programs for later workers and later calls
    assert any(cache_dir.iterdir())


def test_sequential_mode_equals_single_runs(reference):
    cfg, keys, runs = reference
    assert_same_runs(sb.simulate_ensemble(cfg, keys, parallel="sequential"), runs)


@pytest.mark.slow
def test_dask_local_cluster_equals_in_process_runs(reference):
    distributed = pytest.importorskip(
        "distributed", reason="Dask distributed (the dask extra) is not installed"
    )
    cfg, keys, runs = reference
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        batch = sb.simulate_ensemble(cfg, keys, scheduler=cluster.scheduler_address)
        with distributed.Client(cluster) as client:
            masks = client.run(host.usable_cores)
    assert_same_runs(batch, runs)
    if _two_cores():
        # each single-threaded worker was pinned to its own core before it computed
        assert sorted(len(m) for m in masks.values()) == [1, 1]
        assert len({m[0] for m in masks.values()}) == 2


def _affinity_at(barrier):
    import os

    barrier.wait(timeout=120)  # both tasks run at once, so on two distinct workers
    return os.getpid(), host.usable_cores()


def _two_cores():
    import os

    return hasattr(os, "sched_getaffinity") and len(host.usable_cores()) >= 2


def test_pool_workers_are_pinned_one_per_core():
    # XLA sizes its CPU thread pool from the affinity mask: unpinned, each worker ran a
    # thread per core and two workers on two cores slowed each other 2.3x
    if not _two_cores():
        pytest.skip("needs CPU affinity control and at least 2 usable cores")
    import multiprocessing

    pool = parallel._local_pool(2)
    with multiprocessing.get_context("spawn").Manager() as manager:
        barrier = manager.Barrier(2)
        seen = dict(f.result() for f in [pool.submit(_affinity_at, barrier) for _ in range(2)])
    assert len(seen) == 2
    assert all(len(mask) == 1 for mask in seen.values())
    assert len({mask[0] for mask in seen.values()}) == 2


def test_a_worker_that_computed_unpinned_is_left_alone():
    # its XLA thread pool has a thread per core already: pinned now, they would share one
    if not _two_cores():
        pytest.skip("needs CPU affinity control and at least 2 usable cores")
    code = (
        "import os, jax.numpy as jnp; from sbhl_jax.runs import parallel; "
        "before = os.sched_getaffinity(0); fresh = parallel._xla_started(); "
        "jnp.zeros(3).block_until_ready(); "
        "print(fresh, parallel._xla_started(), parallel._pin_dask_worker(0), "
        "os.sched_getaffinity(0) == before)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True", "False", "True"]


def test_bad_ensemble_arguments_are_refused_before_work():
    cfg = small_config()
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    with pytest.raises(ValueError, match="parallel"):
        sb.simulate_ensemble(cfg, keys, parallel="threads")
    with pytest.raises(ValueError, match="workers"):
        sb.simulate_ensemble(cfg, keys, parallel="processes", workers=0)
    with pytest.raises(ValueError, match="keys"):
        sb.simulate_ensemble(cfg, jax.random.PRNGKey(0))


def test_study_cache_stores_each_run_once_and_keys_every_setting(tmp_path):
    from sbhl_jax.runs import runcache

    cfg = small_config()
    runs = [(cfg, 0), (cfg, 1), (cfg, 0)]  # a repeated run is computed once
    logged = []
    wall = runcache.ensure_runs(tmp_path, runs, workers=2, log=logged.append)
    assert wall > 0 and logged[0].startswith("2 runs to compute")
    assert len(list(tmp_path.glob("*.npz"))) == 2
    one = sb.simulate(cfg, jax.random.PRNGKey(1))
    stored = runcache.load_run(tmp_path, cfg, 1)
    k = int(one.n_outputs)
    np.testing.assert_array_equal(stored.time, np.asarray(one.time)[:k])
    np.testing.assert_array_equal(stored.block_detach_time, np.asarray(one.block_detach_time))
    assert int(stored.ending) == int(one.ending) and stored.wall_s > 0
    assert sb.crack_metrics(stored)["critical_length"] == sb.crack_metrics(one)["critical_length"]
    # stored runs are not run again
    assert runcache.ensure_runs(tmp_path, runs, workers=2, log=logged.append) == 0.0
    # a changed default is a changed name (equinox's repr leaves defaults out)
    capped = dataclasses.replace(cfg, dynamic=sb.DynamicParams(max_duration=1e-3))
    assert runcache.run_name(capped, 0) != runcache.run_name(cfg, 0)
    assert runcache.load_run(tmp_path, capped, 0) is None


def test_a_script_without_the_main_guard_is_told_what_to_do(tmp_path, subprocess_env):
    """Workers import the script that starts them: one that runs an ensemble at import
    (no `if __name__ == "__main__":`) gets one clear error, not a worker that starts workers."""
    script = tmp_path / "no_guard.py"
    script.write_text(
        textwrap.dedent(
            """
            import jax
            jax.config.update("jax_enable_x64", True)
            import sbhl_jax as sb
            cfg = sb.ChainConfig(fibril=sb.FibrilParams(n_blocks=4, length=80.0),
                                 population=sb.PopulationParams(density=0.5, n_bonds=1))
            sb.simulate_ensemble(cfg, jax.random.split(jax.random.PRNGKey(0), 2),
                                 parallel="processes", workers=2)
            """
        )
    )
    out = subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=300,
    )
    assert out.returncode != 0
    assert 'if __name__ == "__main__":' in out.stderr, out.stderr[-2000:]
    assert "RuntimeError: a worker process died" in out.stderr, out.stderr[-2000:]


def test_xla_flags_are_added_unless_named_already(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")
    flags = host.add_xla_flags(
        {"--xla_cpu_multi_thread_eigen": "false", "--xla_force_host_platform_device_count": "2"}
    )
    # the user's setting kept, the other flag added after it, and only flags in the variable
    assert flags == "--xla_cpu_multi_thread_eigen=true --xla_force_host_platform_device_count=2"
    assert all(word.startswith("--") for word in flags.split())
    monkeypatch.delenv("XLA_FLAGS")
    assert host.add_xla_flags({"--xla_cpu_multi_thread_eigen": "false"}) == (
        "--xla_cpu_multi_thread_eigen=false"
    )
