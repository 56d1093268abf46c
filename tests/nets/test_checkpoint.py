"""checkpoint: save/load our models with their configs (orbax + JSON), atomic writes, checksums, errors."""

import json
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.nets import checkpoint as ckpt_module
from onepose_jax.nets.checkpoint import (
    MANIFEST,
    CheckpointError,
    checkpoint_sha256,
    load_model,
    load_params,
    read_manifest,
    save_model,
    save_params,
)

TRUSTED = ("onepose_jax.", __name__)


@dataclass(frozen=True)
class InnerConfig:
    width: int = 4
    names: tuple[str, ...] = ("self", "cross")


@dataclass(frozen=True)
class NetConfig:
    inner: InnerConfig = InnerConfig()
    depth: int = 2
    temperature: float = 0.08 + 1e-4
    max_matches: int | None = None
    flag: bool = True


class Net(nnx.Module):
    """Small model built as Net(config, rngs=...): a conv, a BatchNorm, a list of Linear with a gap."""

    def __init__(self, config: NetConfig, *, rngs: nnx.Rngs):
        w = config.inner.width
        self.config = config
        self.conv = nnx.Conv(1, w, (3, 3), use_bias=False, rngs=rngs)
        self.bn = nnx.BatchNorm(w, rngs=rngs)
        self.layers = nnx.List([nnx.Linear(w, w, rngs=rngs) if i % 2 == 0 else _Gap() for i in range(config.depth)])

    def __call__(self, x):
        """x [B, H, W, 1] -> [B, H, W, width]."""
        return self.layers[0](self.bn(self.conv(x), use_running_average=True))


class NetWithTable(Net):
    """Also holds a non-persistent table (neither Param nor BatchStat) that the config rebuilds."""

    def __init__(self, config: NetConfig, *, rngs: nnx.Rngs):
        super().__init__(config, rngs=rngs)
        self.table = nnx.Variable(jnp.arange(config.inner.width, dtype=jnp.float32) * 0.5)


class _Gap(nnx.Module):
    pass


def _leaves(model):
    return {tuple(map(str, p)): np.asarray(v.get_value())
            for p, v in nnx.to_flat_state(nnx.state(model, (nnx.Param, nnx.BatchStat)))}


def _perturbed(config, seed=3):
    model = Net(config, rngs=nnx.Rngs(seed))
    model.bn.mean[...] = np.arange(config.inner.width, dtype=np.float32)  # a BatchStat that is not the init
    return model


def test_save_load_model_round_trip(tmp_path):
    cfg = NetConfig(InnerConfig(6), depth=3)
    model = _perturbed(cfg)
    out = save_model(tmp_path / "ckpt", model, cfg, metadata={"source": "unit test", "step": 12})
    assert out == (tmp_path / "ckpt").absolute()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind
    loaded, cfg2 = load_model(out, trusted_modules=TRUSTED, seed=99)
    assert cfg2 == cfg and type(loaded) is Net
    want, got = _leaves(model), _leaves(loaded)
    assert set(got) == set(want) and ("layers", "2", "kernel") in got
    for k in want:
        assert got[k].dtype == want[k].dtype and np.array_equal(got[k], want[k]), k
    assert read_manifest(out)["metadata"] == {"source": "unit test", "step": 12}
    x = jnp.asarray(np.random.default_rng(0).standard_normal((1, 5, 4, 1)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(loaded(x)), np.asarray(model(x)))


def test_non_persistent_variables_are_rebuilt(tmp_path):
    cfg = NetConfig()
    model = NetWithTable(cfg, rngs=nnx.Rngs(0))
    save_model(tmp_path / "ckpt", model, cfg)
    loaded, _ = load_model(tmp_path / "ckpt", trusted_modules=TRUSTED)
    np.testing.assert_array_equal(np.asarray(loaded.table[...]), np.arange(4) * 0.5)
    np.testing.assert_array_equal(np.asarray(loaded.conv.kernel[...]), np.asarray(model.conv.kernel[...]))


def test_existing_directory_needs_overwrite(tmp_path):
    cfg = NetConfig()
    first = _perturbed(cfg, seed=1)
    save_model(tmp_path / "ckpt", first, cfg)
    with pytest.raises(CheckpointError, match="already exists"):
        save_model(tmp_path / "ckpt", _perturbed(cfg, seed=2), cfg)
    second = _perturbed(cfg, seed=2)
    save_model(tmp_path / "ckpt", second, cfg, overwrite=True)
    loaded, _ = load_model(tmp_path / "ckpt", trusted_modules=TRUSTED)
    assert np.array_equal(loaded.conv.kernel[...], second.conv.kernel[...])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    class Unencodable:
        pass

    cfg = NetConfig()
    with pytest.raises(TypeError):
        save_model(tmp_path / "bad", _perturbed(cfg), {"not": "a dataclass"})
    with pytest.raises(TypeError, match="cannot encode"):
        save_model(tmp_path / "bad", _perturbed(cfg), NetConfig(inner=Unencodable()))
    assert list(tmp_path.iterdir()) == []
    # a crash half-way through writing the arrays leaves neither the target nor the temporary directory
    save_model(tmp_path / "kept", _perturbed(cfg, seed=1), cfg)
    before = checkpoint_sha256(tmp_path / "kept")

    def crash(directory, tree):
        (directory / "params").mkdir()
        (directory / "params" / "partial").write_bytes(b"x")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt_module, "_write_params", crash)
    with pytest.raises(OSError, match="disk full"):
        save_model(tmp_path / "bad", _perturbed(cfg), cfg)
    with pytest.raises(OSError, match="disk full"):
        save_model(tmp_path / "kept", _perturbed(cfg, seed=2), cfg, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept"]
    assert checkpoint_sha256(tmp_path / "kept") == before


def test_config_that_does_not_match_the_arrays(tmp_path):
    cfg = NetConfig(InnerConfig(4), depth=3)
    path = save_model(tmp_path / "ckpt", _perturbed(cfg), cfg)
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["config"]["fields"]["inner"]["fields"]["width"] = 5
    manifest["config"]["fields"]["depth"] = 1
    (path / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError) as info:
        load_model(path, trusted_modules=TRUSTED)
    msg = str(info.value)
    assert "unexpected ['layers.2.bias', 'layers.2.kernel']" in msg
    assert "conv.kernel: expected [3, 3, 1, 5] float32, got [3, 3, 1, 4] float32" in msg


def test_missing_and_foreign_paths(tmp_path):
    with pytest.raises(CheckpointError, match="nowhere: no such checkpoint directory"):
        load_model(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="not an onepose checkpoint"):
        load_model(tmp_path / "empty")
    (tmp_path / "empty" / MANIFEST).write_text("{broken")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_model(tmp_path / "empty")
    with pytest.raises(CheckpointError, match="no such checkpoint directory"):
        checkpoint_sha256(tmp_path / "nowhere")


def test_params_only_round_trip_and_state_input(tmp_path):
    cfg = NetConfig()
    model = _perturbed(cfg)
    state = nnx.state(model, nnx.Param)
    path = save_params(tmp_path / "step_10", state, metadata={"step": 10})
    tree, meta = load_params(path)
    assert meta == {"step": 10}
    assert sorted(tree) == ["bn", "conv", "layers"] and sorted(tree["bn"]) == ["bias", "scale"]  # Params only
    want = {k: v for k, v in _leaves(model).items() if k[-1] not in ("mean", "var")}
    got = {tuple(str(getattr(e, "key", e)) for e in path): leaf
           for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}
    assert set(got) == set(want)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k])
    with pytest.raises(CheckpointError, match="bare parameter tree"):
        load_model(path, trusted_modules=TRUSTED)


def test_sha256_identifies_the_directory(tmp_path):
    cfg = NetConfig()
    path = save_model(tmp_path / "ckpt", _perturbed(cfg), cfg)
    digest = checkpoint_sha256(path)
    assert len(digest) == 64 and digest == checkpoint_sha256(path)
    load_model(path, trusted_modules=TRUSTED, expected_sha256=digest.upper())
    (path / MANIFEST).write_text((path / MANIFEST).read_text() + " ")
    assert checkpoint_sha256(path) != digest
    with pytest.raises(CheckpointError, match="differs from the expected"):
        load_model(path, trusted_modules=TRUSTED, expected_sha256=digest)
