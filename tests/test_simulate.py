"""The host driver of chain runs (runs/driver.py, runs/programs.py, runs/simulate.py):
phases in order, chunk-size invariance, one run against the vmapped batch and ensemble,
the column-level programs, and one compiled program for both ways of building it."""

import concurrent.futures
import dataclasses
import os
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import fast_dynamic_chain, switching_chain, tree_allclose

import sbhl_jax as sb
from sbhl_jax.runs import programs
from sbhl_jax.runs.checkpoint import Checkpoint
from sbhl_jax.runs.driver import Phase, quasistatic_done, run_phases
from sbhl_jax.study import rundir


def small_config(**solver):
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=8, length=160.0),
        population=sb.PopulationParams(density=1.0, n_bonds=3),
        loading=sb.LoadingParams(duration=0.25),
        solver=sb.SolverParams(dt_max=5e-4, **solver),
    ).resolved()


def narrowing_config():
    """40 polymers a block, narrowed even on this chain: levels of 40, 20 and 10 columns."""
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=8, length=160.0),
        population=sb.PopulationParams(density=2.0, n_bonds=3),
        loading=sb.LoadingParams(duration=0.25),
        solver=sb.SolverParams(dt_max=5e-4, min_level_slots=1),
    ).resolved()


def assert_identical(a, b):
    tree_allclose(rundir.result_arrays(a), rundir.result_arrays(b))


def assert_rounding_close(a, b):
    """Every integer array (steps, codes, counts) equal, every float array equal to
    rounding: the same steps, whose sums XLA may order otherwise in another program."""
    tree_allclose(rundir.result_arrays(a), rundir.result_arrays(b), rtol=1e-10, scale=1e-10)


class Recording(Checkpoint):
    """A checkpoint that records the phase of every save."""

    def __init__(self, directory):
        super().__init__(directory)
        self.saves = []

    def saver(self, phase):
        save = super().saver(phase)

        def record(state):
            save(state)
            self.saves.append(phase)

        return record


def test_phases_run_in_order_each_from_the_state_before(capsys):
    shown, saved = [], []

    def counting(limit, name):
        return Phase(
            chunk=lambda s: s + 1,
            done=lambda s: s >= limit,
            show=lambda s, started, stream, final=False: shown.append((name, s, final)),
            start=lambda s: 10 * s,
            save=lambda s: saved.append((name, s)),
        )

    skipped = dataclasses.replace(counting(0, "skipped"), wanted=lambda s: False)
    ends = run_phases([counting(3, "a"), skipped, counting(32, "b")], 1, progress=True)
    # a: 10 -> 3 is done at once; b starts from a's last state (10), times 10
    assert ends == [10, None, 100]
    assert saved == [] and shown == []  # phases already done take no chunk
    ends = run_phases([counting(12, "a"), counting(123, "b")], 1, progress=True)
    assert ends == [12, 123]
    assert [n for n, _ in saved] == ["a", "a"] + ["b"] * 3
    assert shown[:3] == [("a", 11, False), ("a", 12, False), ("a", 12, True)]
    assert shown[3] == ("b", 121, False) and shown[-1] == ("b", 123, True)
    # a phase not wanted says nothing; one with nothing left to run says so
    err = capsys.readouterr().err
    assert err.count("compiling (first chunk) ...") == 4 and err.count("nothing to run") == 2


@pytest.mark.slow
def test_a_switching_run_goes_through_both_phases_in_order(tmp_path, capsys):
    cfg, key = switching_chain(), jax.random.PRNGKey(0)
    ckpt = Recording(tmp_path)
    res = sb.simulate(cfg, key, chunk_size=400, progress=True, checkpoint=ckpt)
    assert int(res.result) == int(sb.RESULTS.switched)
    assert int(res.ending) == sb.ENDINGS.time_limit
    n_qs = ckpt.saves.count("quasistatic")
    assert n_qs >= 2 and ckpt.saves == ["quasistatic"] * n_qs + ["dynamic"] * (
        len(ckpt.saves) - n_qs
    )
    assert len(ckpt.saves) > n_qs
    err = capsys.readouterr().err
    assert err.index("%  t = ") < err.index("[dynamic]")
    # the same steps in chunks of another size, in both phases
    assert_identical(res, sb.simulate(cfg, key, chunk_size=5000))


def test_configs_differing_beyond_the_draw_share_the_tables_program():
    """The setup draws the tables in a program of their own (`programs.draw_tables`):
    configs that differ in the solver, the loading or the dynamic phase, static fields
    included, draw with one compiled program, and the same key gives the same tables."""
    base = sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=4, length=80.0),
        population=sb.PopulationParams(density=0.5, n_bonds=2),
        loading=sb.LoadingParams(duration=0.05),
    )
    other = dataclasses.replace(
        base,
        solver=sb.SolverParams(max_trials=1234, column_levels=1),
        loading=sb.LoadingParams(duration=0.07),  # more output rows
        dynamic=sb.DynamicParams(mode="quasistatic"),
    ).resolved()
    base = base.resolved()
    key = jax.random.PRNGKey(3)
    tables, state = programs.setup(key, base)
    compiled = programs.draw_tables.n_compiled()
    tables_other, state_other = programs.setup(key, other)
    assert programs.draw_tables.n_compiled() == compiled
    tree_allclose(tables, tables_other)
    assert state.out.time.shape != state_other.out.time.shape  # the state is the config's own
    tree_allclose(jax.jit(programs.first_state)(key, other), (tables_other, state_other))


@pytest.mark.slow
def test_results_identical_for_any_chunk_size():
    cfg = small_config()
    a = sb.simulate(cfg, jax.random.PRNGKey(1), chunk_size=37)
    b = sb.simulate(cfg, jax.random.PRNGKey(1), chunk_size=100_000)
    assert_identical(a, b)


@pytest.mark.slow
def test_one_run_a_batch_and_a_vmapped_ensemble_take_the_same_steps():
    """Through both phases. The vmapped ensemble is the batch of its config broadcast,
    bit for bit (on the batch's programs), at other chunk boundaries; the batch steps
    every column (the single run narrows): the same steps, their sums ordered otherwise
    by XLA (measured: within 3e-12 of each array's largest value)."""
    cfg, keys = switching_chain(), jax.random.split(jax.random.PRNGKey(5), 2)
    batch = sb.simulate_batch([cfg, cfg], keys, chunk_size=700)
    assert int(batch.stats["dynamic_trial_steps"][0]) > 0
    assert_identical(batch, sb.simulate_ensemble(cfg, keys, parallel="vmap", chunk_size=450))
    for i, key in enumerate(keys):
        one = sb.simulate(cfg, key, chunk_size=300)
        assert_rounding_close(one, jax.tree.map(lambda a: a[i], batch))


@pytest.mark.slow
def test_narrowing_to_the_attached_columns_changes_no_number():
    """Steps on the narrowest column level that holds every attached polymer (MODEL.md,
    "Slot layout") give the numbers of steps on every polymer."""
    cfg = narrowing_config()
    full_solver = dataclasses.replace(cfg.solver, column_levels=1)
    key = jax.random.PRNGKey(4)
    tables, state = programs.setup(key, cfg)
    levels, chunk = [], programs.narrowing_chunk(tables, cfg, 50)
    while not quasistatic_done(state, cfg):
        levels.append(int(state.level))
        state = chunk(state)
    assert levels[0] == 0 and max(levels) == 2  # it did narrow, to the last level
    # other chunk boundaries, the same steps: each level is left at the same step
    narrow = sb.simulate(cfg, key, chunk_size=37)
    assert int(narrow.stats["trial_steps"]) == int(state.n_trials)
    np.testing.assert_array_equal(narrow.block_detach_time, state.block_detach_time)
    full = sb.simulate(dataclasses.replace(cfg, solver=full_solver), key, chunk_size=50)
    assert int(narrow.stats["trial_steps"]) == int(full.stats["trial_steps"])
    for name in ("time", "crack_length", "interface_force", "block_detach_time"):
        np.testing.assert_allclose(getattr(narrow, name), getattr(full, name), rtol=1e-12)
    np.testing.assert_allclose(narrow.event_time, full.event_time, rtol=1e-12)
    np.testing.assert_allclose(
        narrow.energy["dissipated_polymers"], full.energy["dissipated_polymers"], rtol=1e-12
    )


def test_levels_compile_side_by_side_from_the_states_own():
    """`simulate` compiles the state's column level and every narrower one on a thread
    pool (`compile_levels`); a state already narrowed (a resumed run) skips the wider."""
    cfg = narrowing_config()
    tables, state = programs.setup(jax.random.PRNGKey(4), cfg)
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        assert sorted(programs.compile_levels(state, tables, cfg, 50, pool)) == [0, 1, 2]
        narrowed = eqx.tree_at(lambda s: s.level, state, jnp.asarray(1, state.level.dtype))
        compiled = programs.compile_levels(narrowed, tables, cfg, 50, pool)
        assert sorted(compiled) == [1, 2]
        out = compiled[1].result()(narrowed, tables, cfg, n_trials=50)
    ref = programs.quasistatic_chunk(narrowed, tables, cfg, n_trials=50, level=1)
    np.testing.assert_array_equal(out.block_detach_time, ref.block_detach_time)
    assert int(out.n_trials) == int(ref.n_trials)


@pytest.mark.slow
def test_no_level_programs_compiled_for_a_run_without_quasistatic_steps(monkeypatch):
    """Mode "dynamic" takes no quasistatic step: `simulate` must not compile the
    quasistatic level programs beside it (they would only compete with the run)."""
    calls = []

    def spy(*args, **kwargs):  # records the call; no programs, so the run compiles lazily
        calls.append(1)
        return {}

    monkeypatch.setattr(programs, "compile_levels", spy)
    monkeypatch.setattr(programs.host, "usable_cores", lambda: [0, 1])
    solver = sb.SolverParams(dt_max=5e-4, min_level_slots=1)  # narrow even this chain
    cfg = fast_dynamic_chain(1e-4, solver)
    sb.simulate(cfg, jax.random.PRNGKey(1), chunk_size=200)
    assert calls == []
    quasistatic = dataclasses.replace(cfg, dynamic=sb.DynamicParams(mode="quasistatic"))
    sb.simulate(quasistatic, jax.random.PRNGKey(1), chunk_size=200)
    assert calls == [1]  # the same chain stepped quasistatically does compile its levels


CACHE_RUN = textwrap.dedent(
    """
    import os, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import sbhl_jax as sb
    from sbhl_jax.runs import host, programs
    host.enable_compilation_cache(sys.argv[1])
    # "ahead": the level programs compiled on a thread pool; "lazy": each compiled when called
    cores = [0, 1] if sys.argv[2] == "ahead" else [0]
    programs.host.usable_cores = lambda: cores
    cfg = sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=4, length=80.0),
        population=sb.PopulationParams(density=2.0, n_bonds=2),
        loading=sb.LoadingParams(duration=0.05, speed=1e4),
        solver=sb.SolverParams(min_level_slots=1, column_levels=2),
    )
    res = sb.simulate(cfg, jax.random.PRNGKey(0), chunk_size=100)
    print("CRACK", float(res.crack_length[int(res.n_outputs) - 1]))
    """
)


@pytest.mark.slow
def test_a_program_compiled_ahead_is_the_one_compiled_when_called(tmp_path, subprocess_env):
    """The persistent compilation cache holds one entry per program, whichever way it was
    compiled: a process that compiles each level when it reaches it finds those that
    another compiled ahead of time, and writes none of its own."""
    cache = tmp_path / "xla"

    def run(how):
        out = subprocess.run(
            [sys.executable, "-c", CACHE_RUN, str(cache), how],
            capture_output=True,
            text=True,
            env=subprocess_env,
            timeout=600,
        )
        assert "CRACK" in out.stdout, out.stderr[-3000:]
        chunks = {f for f in os.listdir(cache) if "run_chunk" in f}
        return out.stdout.split("CRACK")[1].strip(), chunks

    crack_ahead, chunks = run("ahead")
    assert len(chunks) == 2  # one program for each column level
    crack_lazy, chunks_after = run("lazy")
    assert chunks_after == chunks and crack_lazy == crack_ahead


@pytest.mark.slow
def test_ensemble_matches_single_runs():
    cfg = small_config()
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    ens = sb.simulate_ensemble(cfg, keys)
    assert ens.time.shape[0] == 3
    one = sb.simulate(cfg, keys[1])
    k = int(one.n_outputs)
    assert int(ens.n_outputs[1]) == k
    np.testing.assert_allclose(ens.crack_length[1, :k], one.crack_length[:k], rtol=1e-10)
    np.testing.assert_allclose(
        ens.interface_force[1, :k], one.interface_force[:k], rtol=1e-9, atol=1e-6
    )


@pytest.mark.slow
def test_sharded_ensemble_equals_unsharded():
    code = textwrap.dedent(
        """
        import jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        import sbhl_jax as sb
        assert len(jax.local_devices()) == 2
        cfg = sb.ChainConfig(fibril=sb.FibrilParams(n_blocks=8, length=160.0),
                             population=sb.PopulationParams(density=1.0, n_bonds=3),
                             loading=sb.LoadingParams(duration=0.25))
        keys = jax.random.split(jax.random.PRNGKey(2), 2)
        a = sb.simulate_ensemble(cfg, keys, shard=True)
        b = sb.simulate_ensemble(cfg, keys, shard=False)
        np.testing.assert_allclose(a.crack_length, b.crack_length, rtol=1e-10)
        np.testing.assert_allclose(a.interface_force, b.interface_force, rtol=1e-9, atol=1e-6)
        print("SHARDED-OK")
        """
    )
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600
    )
    assert "SHARDED-OK" in out.stdout, out.stderr[-3000:]


def _batch_member(density, mineralization, width=None):
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=4, length=80.0, mineralization=mineralization),
        population=sb.PopulationParams(density=density, n_bonds=2),
        loading=sb.LoadingParams(speed=1e4, duration=0.05),
        max_polymers_per_block=width,
    )


@pytest.mark.slow
def test_batch_of_configs_gives_each_run_its_own_numbers():
    # a sweep over D and φ as one vmapped batch: padded to the widest block (SPEC 2)
    configs = [_batch_member(3.0, 1.0), _batch_member(5.0, 0.0)]
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    batch = sb.simulate_batch(configs, keys)
    for i, (d, phi) in enumerate(((3.0, 1.0), (5.0, 0.0))):
        # the single runs at the batch's block width (100 slots), so one compile serves both
        one = sb.simulate(_batch_member(d, phi, width=100), keys[i])
        k = int(one.n_outputs)
        assert int(batch.n_outputs[i]) == k
        np.testing.assert_array_equal(np.asarray(batch.time[i, :k]), np.asarray(one.time[:k]))
        # padding slots add exact zeros; only the order of the polymer sums can differ
        for name in ("interface_force", "edge_displacement", "crack_length"):
            np.testing.assert_allclose(
                np.asarray(getattr(batch, name)[i, :k]),
                np.asarray(getattr(one, name)[:k]),
                rtol=1e-12,
                atol=1e-9,
            )
        np.testing.assert_allclose(
            float(batch.energy["dissipated"][i, k - 1]),
            float(one.energy["dissipated"][k - 1]),
            rtol=1e-12,
        )


def test_stack_configs_names_what_differs():
    import equinox as eqx

    a = _batch_member(3.0, 1.0)
    with pytest.raises(ValueError, match="n_blocks"):
        sb.stack_configs([a, sb.ChainConfig(fibril=sb.FibrilParams(n_blocks=7, length=80.0))])
    with pytest.raises(ValueError, match="fibril.length"):
        shorter = eqx.tree_at(lambda c: c.fibril, a, sb.FibrilParams(n_blocks=4, length=100.0))
        sb.stack_configs([a, shorter])
    with pytest.raises(ValueError, match="2 configs but 3 keys"):
        sb.simulate_batch([a, a], jax.random.split(jax.random.PRNGKey(0), 3))
    with pytest.raises(TypeError, match="item 1"):
        sb.stack_configs([a, "fibril"])
    # a field that is None in one config (no leaf) and a number in the other
    with pytest.raises(ValueError, match=r"dynamic\.relax_transits \(None vs 2\.0\)"):
        sb.stack_configs(
            [a, eqx.tree_at(lambda c: c.dynamic, a, sb.DynamicParams(relax_transits=None))][::-1]
        )


def test_a_stopped_run_ends_its_progress_line(capsys):
    """Ctrl-C (or any error) inside a chunk: the progress line is ended, so what reports
    the stop starts a line of its own instead of being glued to "compiling ..."."""

    def interrupted(state):
        raise KeyboardInterrupt

    phase = Phase(chunk=interrupted, done=lambda s: False, show=lambda *a, **k: None)
    with pytest.raises(KeyboardInterrupt):
        run_phases([phase], 0, progress=True)
    err = capsys.readouterr().err
    assert err.startswith("compiling (first chunk) ...") and err.endswith("\n")


@pytest.mark.slow
def test_rate_heterogeneity_reaches_a_chain_run():
    """Spreads of α0 and α_e across the polymers (`PopulationParams`) change the run and
    leave it deterministic: the same key, the same numbers."""
    base = small_config()
    spread = dataclasses.replace(base.population, alpha0_spread=1.0, alpha_end_spread=1.0)
    het = dataclasses.replace(base, population=spread)
    key = jax.random.PRNGKey(0)
    a = sb.simulate(het, key)
    assert sb.RESULTS(int(a.result)) == sb.RESULTS.successful
    assert_identical(a, sb.simulate(het, key, chunk_size=97))
    plain = sb.simulate(base, key)
    assert not np.array_equal(a.block_detach_time, plain.block_detach_time, equal_nan=True)
