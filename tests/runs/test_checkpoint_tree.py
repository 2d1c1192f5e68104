"""Checkpoints store each leaf of a state under its key path and refuse a changed structure by
name."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import TINY_RUN
from mbrax import tasks
from mbrax.algos.pets import PETS, PETSConfig
from mbrax.cli import main
from mbrax.cli.train import _identity
from mbrax.models import ModelConfig
from mbrax.runs.checkpoint import (
    CheckpointError,
    config_hash,
    load_checkpoint,
    restore_tree,
    save_checkpoint,
    tree_arrays,
    tree_layout,
)


def pets(hidden=(8,)):
    cfg = PETSConfig(episodes=2, particles=2, ensemble=ModelConfig(members=2, hidden=hidden))
    return PETS(tasks.make("pendulum-swingup"), cfg, seed=0)


def test_leaves_are_named_by_key_path_and_come_back_equal():
    p = pets()
    arrays = tree_arrays(p.state)
    assert (
        ".params.net.layers[0].weight" in arrays
        and ".buffer.data.obs" in arrays
        and ".key" in arrays
    )
    assert arrays[".params.net.layers[0].weight"].shape == (2, 8, 4)  # [E, out, in]
    back = restore_tree(p.state, arrays, tree_layout(arrays))
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(p.state), strict=True):
        np.testing.assert_array_equal(a, b)
        assert np.asarray(a).dtype == np.asarray(b).dtype


def test_a_changed_structure_is_refused_with_its_key_path():
    arrays = tree_arrays(pets().state)
    with pytest.raises(
        CheckpointError, match=r"\.params\.net\.layers\[0\]\.weight is float32\[2, 8, 4\]"
    ):
        restore_tree(pets(hidden=(16,)).state, arrays)  # reshaped
    with pytest.raises(
        CheckpointError, match=r"has no state at \.params\.net\.layers\[2\]\.weight"
    ):
        restore_tree(pets(hidden=(8, 8)).state, arrays)  # a layer more in this run
    with pytest.raises(CheckpointError, match=r"holds state at \.params\.net\.layers\[1\]\.weight"):
        restore_tree(pets(hidden=()).state, arrays)  # a layer fewer in this run
    bad = {**arrays, ".key": arrays[".key"].astype(np.int32)}
    with pytest.raises(CheckpointError, match=r"\.key is int32\[2\], this run's is uint32\[2\]"):
        restore_tree(pets().state, bad)
    with pytest.raises(CheckpointError, match="layout does not match"):
        restore_tree(pets().state, arrays, tree_layout(bad))


def test_resume_refuses_a_checkpoint_of_another_structure_by_name(tmp_path, capsys):
    out = tmp_path / "run"
    # the suite's tiny run (conftest): its programs are compiled once for the suite
    assert main([*TINY_RUN, "--out", str(out)]) == 0
    arrays, header = load_checkpoint(out / "checkpoint.npz", header_hash(out))
    assert set(header["layout"]) == set(arrays)
    # a checkpoint as another version of the state would write it: a leaf renamed
    arrays = dict(arrays)
    arrays[".model_params"] = arrays.pop(".params.net.layers[0].weight")
    layout = tree_layout(arrays)
    save_checkpoint(out, arrays, {**header, "layout": layout})
    (out / "checkpoint.prev.npz").unlink()
    capsys.readouterr()
    assert main(["train", "pets", "--resume", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ".params.net.layers[0].weight" in err[0], err


def header_hash(out):
    """The run's identity hash, as `train` computes it from its config."""
    return config_hash(_identity(json.loads((out / "config.json").read_text())))


def test_the_loop_is_a_function_of_its_state():
    p = pets()
    s0 = p.state
    s1, row = p.iterate(s0)
    assert row["episode"] == 1 and int(s1.episode) == 1 and int(s0.episode) == 0
    assert int(s1.buffer.size) == 200 and int(s0.buffer.size) == 0  # s0 is a value, unchanged
    # the same state in gives the same state out
    s1b, _ = pets().iterate(s0)
    for a, b in zip(jax.tree.leaves(s1), jax.tree.leaves(s1b), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert jnp.all(s1.key != s0.key)


def test_a_saved_model_is_stored_by_key_path_and_a_changed_one_is_refused(tmp_path):
    from mbrax.runs.rundir import load_model, save_model

    p = pets()
    save_model(tmp_path, p.model, p.params, np.array([1, 0]))
    model, params, elites = load_model(tmp_path)
    assert model.config == p.model.config and list(elites) == [1, 0]
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(p.params), strict=True):
        np.testing.assert_array_equal(a, b)
    with np.load(tmp_path / "model.npz") as z:
        arrays = {k: z[k] for k in z.files}
    assert ".net.layers[1].bias" in arrays
    arrays[".net.layers[1].bias"] = arrays[".net.layers[1].bias"][:, :1]
    np.savez(tmp_path / "model.npz", **arrays)
    with pytest.raises(ValueError, match="layout does not match"):  # model.json disagrees
        load_model(tmp_path)
    meta = json.loads((tmp_path / "model.json").read_text())
    meta["layout"] = tree_layout({k: a for k, a in arrays.items() if k != "elites"})
    (tmp_path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"\.net\.layers\[1\]\.bias is float32\[2, 1\]"):
        load_model(tmp_path)
    del meta["layout"]  # as a model saved with its leaves by order
    (tmp_path / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="older mbrax"):
        load_model(tmp_path)
