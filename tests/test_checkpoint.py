"""Checkpoints (checkpoint.py): a run stopped after any chunk and continued from its
checkpoint ends with arrays identical to an uninterrupted run, in either phase.

The quasistatic phase is killed for real (SIGKILL) in tests/test_cli.py; here the
dynamic phase is stopped in-process by a checkpoint that raises after a save.
"""

import dataclasses

import jax
import numpy as np
import pytest
from conftest import fast_dynamic_chain

import sbhl_jax as sb
from sbhl_jax.runs.checkpoint import Checkpoint, CheckpointMismatch
from sbhl_jax.study import rundir


class Stopped(Exception):
    pass


class StopsAfter(Checkpoint):
    """Saves like a Checkpoint, then stops the run after `n` saves of `phase`."""

    def __init__(self, directory, phase, n):
        super().__init__(directory)
        self.stop_phase, self.n = phase, n

    def saver(self, phase):
        save = super().saver(phase)

        def stop_after(state):
            save(state)
            if phase == self.stop_phase and self.chunks[phase] == self.n:
                raise Stopped

        return stop_after


def dynamic_chain():
    return fast_dynamic_chain(1e-3)  # its dynamic phase cut at 1 ms


@pytest.mark.slow
def test_dynamic_phase_resumes_to_identical_arrays(tmp_path):
    cfg, key = dynamic_chain(), jax.random.PRNGKey(1)
    reference = sb.simulate(cfg, key, chunk_size=200)
    assert int(reference.stats["dynamic_trial_steps"]) > 600  # several chunks to stop between
    with pytest.raises(Stopped):
        sb.simulate(cfg, key, chunk_size=200, checkpoint=StopsAfter(tmp_path, "dynamic", 2))
    ckpt = Checkpoint(tmp_path)
    resumed = sb.simulate(cfg, key, chunk_size=200, checkpoint=ckpt)
    assert ckpt.resumed["dynamic"] and ckpt.chunks["dynamic"] > 2
    a, b = rundir.result_arrays(reference), rundir.result_arrays(resumed)
    assert sorted(a) == sorted(b)
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k


def test_checkpoint_of_another_run_is_refused(tmp_path):
    cfg, key = dynamic_chain().resolved(), jax.random.PRNGKey(1)
    Checkpoint(tmp_path).open(cfg, key)
    other = dataclasses.replace(cfg, loading=sb.LoadingParams(speed=2e5, duration=5e-3))
    with pytest.raises(CheckpointMismatch, match=r"loading.speed: 100000.0 -> 200000.0"):
        Checkpoint(tmp_path).open(other, key)
    with pytest.raises(CheckpointMismatch, match="another seed"):
        Checkpoint(tmp_path).open(cfg, jax.random.PRNGKey(2))
    Checkpoint(tmp_path, fresh=True).open(other, key)  # fresh: the old one is discarded
    Checkpoint(tmp_path).open(other, key)


def test_a_dynamic_checkpoint_of_the_earlier_layout_loads(tmp_path):
    # the leaves appended to the dynamic state (DynState.appended_leaves) are missing from
    # a checkpoint written before them: it loads, those leaves from the template; a file
    # short of more leaves than that is refused, naming what it holds
    import equinox as eqx

    from sbhl_jax.chain.dynamic import DynState
    from sbhl_jax.runs import programs

    cfg = dynamic_chain().resolved()
    tables, qs = programs.setup(jax.random.PRNGKey(1), cfg)
    template = programs.start_dynamic(qs, tables, cfg)
    # every leaf differs from the template's, in its own dtype
    saved = jax.tree.map(lambda a: ~a if a.dtype == bool else (a + 1).astype(a.dtype), template)
    leaves = jax.tree.leaves(saved)
    ckpt = Checkpoint(tmp_path)
    n_new = DynState.appended_leaves
    eqx.tree_serialise_leaves(tmp_path / "dynamic.eqx", leaves[:-n_new])
    with pytest.warns(UserWarning, match="earlier layout"):
        loaded = jax.tree.leaves(ckpt.restore("dynamic", template))
    for a, b in zip(loaded[:-n_new], leaves[:-n_new], strict=True):
        assert np.array_equal(a, b, equal_nan=True)
    for a, b in zip(loaded[-n_new:], jax.tree.leaves(template)[-n_new:], strict=True):
        assert np.array_equal(a, b, equal_nan=True)
    eqx.tree_serialise_leaves(tmp_path / "dynamic.eqx", leaves[: -n_new - 1])
    with pytest.raises(CheckpointMismatch, match="another layout"):
        ckpt.restore("dynamic", template)
