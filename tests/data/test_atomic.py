"""data/atomic.py: the project's one atomic writer (captures, reports, training logs)."""

import pytest
from onepose_jax.data.atomic import atomic_write_bytes


@pytest.mark.parametrize("fsync", [False, True])
def test_atomic_write_replaces_and_creates_folders(tmp_path, fsync):
    target = tmp_path / "a" / "b" / "out.txt"
    atomic_write_bytes(target, b"first", fsync=fsync)
    atomic_write_bytes(target, b"second", fsync=fsync)
    assert target.read_bytes() == b"second"
    assert [p.name for p in target.parent.iterdir()] == ["out.txt"]


@pytest.mark.parametrize("fsync", [False, True])
def test_atomic_write_keeps_the_old_file_on_failure(tmp_path, fsync):
    target = tmp_path / "out.txt"
    atomic_write_bytes(target, b"old")
    with pytest.raises(TypeError):
        atomic_write_bytes(target, "not bytes", fsync=fsync)  # fails inside the write
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]  # no temporary left behind


def test_callers_share_the_one_writer(tmp_path):
    from onepose_jax.data import onepose as op
    from onepose_jax.eval import report as R
    from onepose_jax.train.checkpoint import atomic_write_text

    assert op.atomic_write_bytes is atomic_write_bytes and R.atomic_write_bytes is atomic_write_bytes
    atomic_write_text(tmp_path / "cfg.json", "{\"é\": 1}\n")
    assert (tmp_path / "cfg.json").read_text(encoding="utf-8") == "{\"é\": 1}\n"
