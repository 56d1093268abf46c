"""ops/files.py: the project's one atomic writer (files and folders) and its one config codec."""

import json
from dataclasses import dataclass

import pytest
from onepose_jax.ops.files import (
    ConfigError,
    atomic_dir,
    atomic_write_bytes,
    atomic_write_text,
    decode_config,
    encode_config,
    load_config,
    require_at_least,
    require_image_side,
    save_config,
)

TRUSTED = ("onepose_jax.", __name__)


@dataclass(frozen=True)
class Inner:
    width: int = 4
    names: tuple[str, ...] = ("self", "cross")


@dataclass(frozen=True)
class Outer:
    inner: Inner = Inner()
    depth: int = 2
    lr: float | None = 1e-3

    def __post_init__(self):
        if self.depth < 1:
            raise ValueError(f"Outer.depth must be >= 1, got {self.depth}")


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


def test_atomic_write_text_is_utf8(tmp_path):
    atomic_write_text(tmp_path / "cfg.json", "{\"é\": 1}\n")
    assert (tmp_path / "cfg.json").read_text(encoding="utf-8") == "{\"é\": 1}\n"


def test_atomic_dir_builds_replaces_and_cleans_up(tmp_path):
    out = tmp_path / "model"
    atomic_dir(out, lambda d: (d / "a.txt").write_text("1"))
    with pytest.raises(FileExistsError, match="already exists"):
        atomic_dir(out, lambda d: (d / "a.txt").write_text("2"))

    def broken(d):
        (d / "half.txt").write_text("x")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_dir(out, broken, overwrite=True)
    assert [p.name for p in out.iterdir()] == ["a.txt"] and (out / "a.txt").read_text() == "1"
    atomic_dir(out, lambda d: (d / "b.txt").write_text("2"), overwrite=True)
    assert [p.name for p in out.iterdir()] == ["b.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]  # no hidden sibling left behind


def test_callers_share_the_one_writer():
    """Every writer of the project goes through ops.files (no private copies)."""
    from onepose_jax.data import onepose as op
    from onepose_jax.eval import report as R
    from onepose_jax.nets import checkpoint as ckpt

    assert op.atomic_write_bytes is atomic_write_bytes and R.atomic_write_bytes is atomic_write_bytes
    assert ckpt.atomic_dir is atomic_dir


def test_config_round_trip_keeps_classes_and_tuples(tmp_path):
    cfg = Outer(Inner(8, ("self",) * 3), depth=5, lr=None)
    data = json.loads(json.dumps(encode_config(cfg)))
    back = decode_config(data, trusted_modules=TRUSTED)
    assert back == cfg and isinstance(back.inner.names, tuple) and type(back.inner) is Inner
    save_config(tmp_path / "c.json", {"train": cfg, "extra": [1, "a"]})
    assert load_config(tmp_path / "c.json", trusted_modules=TRUSTED) == {"train": cfg, "extra": [1, "a"]}


def test_config_errors_name_the_problem(tmp_path):
    with pytest.raises(ConfigError, match="refusing to import 'os:system'"):
        decode_config({"__dataclass__": "os:system", "fields": {}})
    enc = encode_config(Outer())
    enc["fields"]["batchsize"] = 3
    with pytest.raises(ConfigError, match=r"\['batchsize'\] are not fields of Outer"):
        decode_config(enc, trusted_modules=TRUSTED)
    bad = encode_config(Outer(depth=2))
    bad["fields"]["depth"] = 0
    with pytest.raises(ConfigError, match="Outer.depth must be >= 1"):
        decode_config(bad, trusted_modules=TRUSTED)
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(ConfigError, match="broken.json: not valid JSON"):
        load_config(tmp_path / "broken.json")
    save_config(tmp_path / "inner.json", Inner())
    with pytest.raises(ConfigError, match="holds a Inner, expected a Outer"):
        load_config(tmp_path / "inner.json", expected=Outer, trusted_modules=TRUSTED)
    with pytest.raises(ConfigError, match="missing.json: cannot read config"):
        load_config(tmp_path / "missing.json")


def test_field_checks_name_the_config_and_the_field():
    @dataclass(frozen=True)
    class Sized:
        size: int = 64
        steps: int = 1

    require_at_least(Sized(), 1, "steps")
    require_image_side(Sized())
    with pytest.raises(ValueError, match=r"Sized.steps must be >= 1, got 0"):
        require_at_least(Sized(steps=0), 1, "size", "steps")
    for bad in (60, 8):
        with pytest.raises(ValueError, match=rf"Sized.size must be a multiple of 8 and >= 16, got {bad}"):
            require_image_side(Sized(size=bad))


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_writes_honour_the_umask(tmp_path, mask, mode):
    """Files come out as open() would make them (not mkstemp's 0600), so others can read shared results."""
    import os
    import stat

    from onepose_jax.ops.files import atomic_write_bytes, atomic_write_text

    old = os.umask(mask)
    try:
        atomic_write_bytes(tmp_path / "a.bin", b"x")
        atomic_write_text(tmp_path / "b.txt", "y")
    finally:
        os.umask(old)
    for name in ("a.bin", "b.txt"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, (name, oct(mode))
