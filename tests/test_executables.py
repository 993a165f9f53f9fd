"""Compiled programs kept on disk (runs/executables.py): a new process loads a run's
programs without tracing them and gets the same numbers; the key follows what a program
depends on; what is saved is what XLA compiled, never a copy read from JAX's cache."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sbhl_jax.runs import executables

STORE_RUN = textwrap.dedent(
    """
    import hashlib, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import sbhl_jax as sb
    from sbhl_jax.runs import host
    from sbhl_jax.study import rundir
    host.enable_compilation_cache(sys.argv[1])
    compiles = []  # programs handed to XLA (or to JAX's cache) in this process
    jax.monitoring.register_event_listener(
        lambda event, **kw: compiles.append(event)
        if event == "/jax/compilation_cache/compile_requests_use_cache" else None
    )
    # through both phases: the quasistatic run switches near yield, 1 ns of dynamics follows
    cfg = sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=10, length=200.0, mineralization=0.0, side=20.0),
        population=sb.PopulationParams(density=10.0, n_bonds=2),
        dynamic=sb.DynamicParams(max_duration=1e-9, output_interval=1e-13, output_rows=8),
    )
    res = sb.simulate(cfg, jax.random.PRNGKey(5), chunk_size=700)
    h = hashlib.sha256()
    for name, a in sorted(rundir.result_arrays(res).items()):
        h.update(name.encode())
        h.update(np.ascontiguousarray(a).tobytes())
    print("RESULT", h.hexdigest(), int(res.stats["dynamic_trial_steps"]), len(compiles))
    """
)


@pytest.mark.slow
def test_a_new_process_loads_the_programs_of_a_run_and_gets_the_same_numbers(
    tmp_path, subprocess_env
):
    cache = tmp_path / "xla"
    store = cache / executables.STORE

    def run():
        out = subprocess.run(
            [sys.executable, "-c", STORE_RUN, str(cache)],
            capture_output=True,
            text=True,
            env=subprocess_env,
            timeout=600,
        )
        assert "RESULT" in out.stdout, out.stderr[-3000:]
        digest, dynamic_steps, compiles = out.stdout.split("RESULT")[1].split()
        return digest, int(dynamic_steps), int(compiles), sorted(os.listdir(store))

    digest, dynamic_steps, compiles, saved = run()
    assert dynamic_steps > 0  # the dynamic phase's programs are among them
    names = {f.split("-")[0] for f in saved}
    assert {"draw_tables", "initial_state", "quasistatic_chunk", "dynamic_chunk"} <= names
    assert {"start_dynamic", "dynamic_running", "result_arrays"} <= names
    # a second process loads every one of them: the same numbers, nothing new compiled or saved
    digest_2, _, compiles_2, saved_2 = run()
    assert digest_2 == digest and saved_2 == saved
    assert compiles_2 <= compiles - len(saved)
    # without the store (a package edited or upgraded, its programs unchanged), JAX's
    # cache gives the programs it holds, and an executable read from it serialises without
    # its kernels: each is compiled once more, by XLA, and saved, to the same numbers; the
    # next process loads every one of them again
    for f in saved:
        (store / f).unlink()
    digest_3, _, _, saved_3 = run()
    assert digest_3 == digest and saved_3 == saved
    digest_4, _, compiles_4, saved_4 = run()
    assert digest_4 == digest and saved_4 == saved
    assert compiles_4 <= compiles - len(saved)


def test_the_key_holds_the_static_arguments_the_types_and_the_shapes(monkeypatch):
    """One executable per signature, found by a new `Program` of the same name (a new
    process) without lowering; another static value, dtype or shape is another program."""
    assert executables.store_folder() is not None  # the suite's cache is the library's own

    def affine(x, scale, *, power):
        return scale * x**power

    make = lambda: executables.Program(  # noqa: E731
        "test_affine", jax.jit(affine, static_argnames=("power",)), static_argnames=("power",)
    )
    first = make()
    x = jnp.arange(3.0)
    np.testing.assert_array_equal(first(x, 2.0, power=2), 2.0 * x**2)
    again = make()
    monkeypatch.setattr(again, "jitted", None)  # any lowering would fail
    np.testing.assert_array_equal(again(x, 2.0, power=2), 2.0 * x**2)
    np.testing.assert_array_equal(again(x, 3.0, power=2), 3.0 * x**2)  # a value: the same
    assert again.n_compiled() == 1
    other = make()
    np.testing.assert_array_equal(other(x, 2.0, power=3), 2.0 * x**3)
    np.testing.assert_array_equal(other(x.astype(jnp.float32), 2.0, power=2), 2.0 * x**2)
    np.testing.assert_array_equal(other(jnp.arange(4.0), 2.0, power=2), 2.0 * jnp.arange(4.0) ** 2)
    assert other.n_compiled() == 3
    with pytest.raises(TypeError, match="by keyword"):
        other(x, 2.0, 2)


def test_inside_a_transformation_a_program_is_its_jitted_function():
    prog = executables.Program("test_square", jax.jit(lambda x: x * x))
    assert jax.grad(lambda x: prog(x))(3.0) == 6.0
    assert prog.n_compiled() == 0


def test_files_of_another_package_source_are_removed_once_stale(tmp_path):
    now = executables._source_hash()[:8]
    old = 8 * 86400  # past STALE_DAYS
    files = {
        "mine_old": f"quasistatic_chunk-{now}-{'a' * 40}.bin",
        "other_old": f"quasistatic_chunk-{'0' * 8}-{'b' * 40}.bin",
        "other_new": f"draw_tables-{'0' * 8}-{'c' * 40}.bin",
        "tmp_old": f"draw_tables-{now}-{'d' * 40}.bin.123.456.tmp",
    }
    for kind, name in files.items():
        f = tmp_path / name
        f.write_bytes(b"x")
        if kind.endswith("_old"):
            t = f.stat().st_mtime - old
            os.utime(f, (t, t))
    executables._prune.__wrapped__(tmp_path)
    kept = {kind for kind, name in files.items() if (tmp_path / name).exists()}
    assert kept == {"mine_old", "other_new"}
