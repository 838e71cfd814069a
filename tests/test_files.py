"""Atomic writes: the artefact cache is shared by processes (xdist workers, Ray tasks, parallel runs)."""

import numpy as np
import pytest

from guardian.files import write_atomic
from guardian.reach import Grid
from guardian.reach.value_function import ValueFunction


class Unwritable:
    """Data whose write fails halfway: the file object refuses it."""


def test_write_atomic_replaces_the_whole_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "deeper" / "entry.npz"
    write_atomic(path, b"first")
    write_atomic(path, b"second, longer")
    assert path.read_bytes() == b"second, longer"
    assert [p.name for p in path.parent.iterdir()] == ["entry.npz"]


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path):
    path = tmp_path / "entry.npz"
    write_atomic(path, b"old")
    with pytest.raises(TypeError):
        write_atomic(path, Unwritable())
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["entry.npz"]


def test_a_saved_value_function_loads_back_from_its_atomic_write(tmp_path):
    grid = Grid((0.0, 0.0), (1.0, 2.0), (3, 4))
    value_fn = ValueFunction(grid, np.arange(12, dtype=np.float32).reshape(3, 4), {"k": 1}, {"m": 2})
    path = value_fn.save(tmp_path / "v.npz")
    loaded = ValueFunction.load(path, expected_config={"k": 1})
    assert loaded.hash == value_fn.hash and [p.name for p in tmp_path.iterdir()] == ["v.npz"]
