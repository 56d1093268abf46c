"""Our own weight files: orbax-checkpoint arrays plus a JSON of the frozen config that rebuilds the model.

Layout of a saved model directory:

    <dir>/onepose_model.json   {"format": 1, "model": "<module>:<class>", "config": <encoded dataclass>,
                                "metadata": {...}}
    <dir>/params/              orbax StandardCheckpointer tree: {"<attr>": {"<attr or list index>": ...}}

The tree holds the model's Param and BatchStat leaves (the persistent state, the same set the torch state_dict
has); everything else (positional-encoding tables, RNG state) is rebuilt from the config. Configs are encoded as
{"__dataclass__": "<module>:<qualname>", "fields": {...}} with tuples as {"__tuple__": [...]}, so nested frozen
dataclasses come back with their own classes (`ops.files`, the project's one config codec). Classes are only
imported from trusted module prefixes (`onepose_jax.` by default), so a checkpoint cannot import arbitrary code.

Writes are atomic (`ops.files.atomic_dir`): everything goes to a hidden sibling directory that is renamed into
place at the end.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from onepose_jax.ops.files import TRUSTED_MODULES, atomic_dir, decode_config, encode_config, import_trusted

FORMAT_VERSION = 1
MANIFEST = "onepose_model.json"
PARAMS_DIR = "params"


class CheckpointError(ValueError):
    """A checkpoint directory that is missing, malformed, or does not match its config (names the path)."""


# ---------------------------------------------------------------------------------------------- arrays


def _tree_of(model: nnx.Module) -> dict[str, Any]:
    """Nested {str: ...} tree of the model's Param/BatchStat leaves as numpy arrays (list indices as str)."""
    tree: dict[str, Any] = {}
    for path, var in nnx.to_flat_state(nnx.state(model, (nnx.Param, nnx.BatchStat))):
        node = tree
        for part in path[:-1]:
            node = node.setdefault(str(part), {})
        node[str(path[-1])] = np.asarray(var.get_value())
    return tree


def _flatten(tree: Any, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flatten(v, (*prefix, str(k))))
        return out
    return {prefix: tree}


def _write_params(directory: Path, tree: dict[str, Any]) -> None:
    import orbax.checkpoint as ocp

    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(directory / PARAMS_DIR, tree)
    checkpointer.wait_until_finished()
    checkpointer.close()


def _read_params(path: Path) -> dict[tuple[str, ...], np.ndarray]:
    import orbax.checkpoint as ocp

    params = path / PARAMS_DIR
    if not params.is_dir():
        raise CheckpointError(f"{path}: no '{PARAMS_DIR}/' array directory; not an onepose checkpoint")
    checkpointer = ocp.StandardCheckpointer()
    try:
        tree = checkpointer.restore(params)
    except Exception as err:  # orbax raises many types for a damaged tree
        raise CheckpointError(f"{params}: cannot restore the arrays ({type(err).__name__}: {err})") from err
    finally:
        checkpointer.close()
    return {k: np.asarray(v) for k, v in _flatten(tree).items()}


def save_params(path: str | Path, tree: Any, *, metadata: dict | None = None, overwrite: bool = False) -> Path:
    """Atomically save a parameter tree (nested dict of arrays, or an `nnx.State`) with a JSON manifest.

    For a trainer's params: the manifest holds only `metadata` (JSON-ready), no model or config; `load_params`
    reads it back. Returns the absolute directory.
    """
    if isinstance(tree, nnx.State):
        tree = nnx.to_pure_dict(tree)
    tree = _numpy_tree(tree)
    text = json.dumps({"format": FORMAT_VERSION, "model": None, "config": None, "metadata": metadata or {}},
                      indent=2, sort_keys=True)

    def write(tmp: Path) -> None:
        _write_params(tmp, tree)
        (tmp / MANIFEST).write_text(text)

    return atomic_dir(path, write, overwrite=overwrite, exists_error=CheckpointError)


def _numpy_tree(tree: Any) -> Any:
    """The same nested dict with string keys and numpy leaves (orbax then restores numpy arrays)."""
    if isinstance(tree, dict):
        return {str(k): _numpy_tree(v) for k, v in tree.items()}
    return np.asarray(tree)


def load_params(path: str | Path) -> tuple[dict[str, Any], dict]:
    """Load a tree saved by `save_params` or `save_model`: (nested {str: numpy array}, metadata)."""
    path = Path(path).absolute()
    manifest = read_manifest(path)
    tree: dict[str, Any] = {}
    for key, value in _read_params(path).items():
        node = tree
        for part in key[:-1]:
            node = node.setdefault(part, {})
        node[key[-1]] = value
    return tree, manifest.get("metadata", {})


# ---------------------------------------------------------------------------------------------- models


def read_manifest(path: str | Path) -> dict:
    """The JSON manifest of a checkpoint directory (format, model, config, metadata)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint directory")
    file = path / MANIFEST
    if not file.is_file():
        raise CheckpointError(f"{path}: no {MANIFEST}; not an onepose checkpoint directory")
    try:
        manifest = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{file}: not valid JSON ({err})") from err
    if manifest.get("format") != FORMAT_VERSION:
        raise CheckpointError(f"{file}: format {manifest.get('format')!r}, this code reads {FORMAT_VERSION}")
    return manifest


def save_model(path: str | Path, model: nnx.Module, config: Any, *, metadata: dict | None = None,
               overwrite: bool = False) -> Path:
    """Atomically save `model` (built as `type(model)(config, rngs=...)`) with its config and metadata.

    `metadata` must be JSON-ready (e.g. source checkpoint, command, training figures). Returns the absolute path.
    """
    if not (dataclasses.is_dataclass(config) and not isinstance(config, type)):
        raise TypeError(f"config must be a dataclass instance, got {type(config).__name__}")
    cls = type(model)
    manifest = {"format": FORMAT_VERSION, "model": f"{cls.__module__}:{cls.__qualname__}",
                "config": encode_config(config), "metadata": metadata or {}}
    text = json.dumps(manifest, indent=2, sort_keys=True)
    tree = _tree_of(model)

    def write(tmp: Path) -> None:
        _write_params(tmp, tree)
        (tmp / MANIFEST).write_text(text)

    return atomic_dir(path, write, overwrite=overwrite, exists_error=CheckpointError)


def load_model(path: str | Path, *, trusted_modules: tuple[str, ...] = TRUSTED_MODULES, seed: int = 0,
               expected_sha256: str | None = None) -> tuple[nnx.Module, Any]:
    """Rebuild the model saved by `save_model` from its config and load its arrays: returns (model, config).

    `seed` only seeds the init of variables that are neither Param nor BatchStat, if the model has any (every
    Param/BatchStat is replaced by the stored array). With `expected_sha256` (shipped
    weights) the directory's `checkpoint_sha256` must match. Raises `CheckpointError` for a missing, malformed
    or altered directory and when the stored arrays do not match the model its config builds (every missing,
    unexpected and mis-shaped array is named).
    """
    path = Path(path).absolute()
    manifest = read_manifest(path)
    if expected_sha256 is not None and (digest := checkpoint_sha256(path)) != expected_sha256.lower():
        raise CheckpointError(f"{path}: sha256 {digest} differs from the expected {expected_sha256}")
    if not manifest.get("model") or manifest.get("config") is None:
        raise CheckpointError(f"{path}: holds a bare parameter tree (save_params); use load_params")
    config = decode_config(manifest["config"], trusted_modules=trusted_modules, error=CheckpointError)
    cls = import_trusted(manifest["model"], trusted_modules, CheckpointError)
    model = _shell(cls, config, seed)
    stored = _read_params(path)
    flat = nnx.to_flat_state(nnx.state(model, (nnx.Param, nnx.BatchStat)))
    expected = {tuple(map(str, p)): v for p, v in flat}
    missing = sorted(".".join(k) for k in expected if k not in stored)
    unexpected = sorted(".".join(k) for k in stored if k not in expected)
    wrong = sorted(f"{'.'.join(k)}: expected {list(v.get_value().shape)} {v.get_value().dtype}, got "
                   f"{list(stored[k].shape)} {stored[k].dtype}" for k, v in expected.items()
                   if k in stored and (stored[k].shape != v.get_value().shape or stored[k].dtype != v.get_value().dtype))
    if missing or unexpected or wrong:
        parts = [f"missing {missing}" if missing else "", f"unexpected {unexpected}" if unexpected else "",
                 f"wrong shape/dtype {wrong}" if wrong else ""]
        raise CheckpointError(f"{path}: arrays do not match the config's {cls.__qualname__}: "
                              + "; ".join(p for p in parts if p))
    nnx.update(model, nnx.from_flat_state([(p, v.replace(jnp.asarray(stored[tuple(map(str, p))])))
                                           for p, v in flat]))
    return model, config


def _shell(cls: type, config: Any, seed: int) -> nnx.Module:
    """The model with the right structure, to be filled with stored arrays.

    When all its state is Param/BatchStat (our networks), an `nnx.eval_shape` build suffices and skips the
    random init (about 30 s for the full-size matcher on a loaded 2-core CPU); otherwise it is built for real
    so that the other variables (tables, RNG state) have values.
    """
    abstract = nnx.eval_shape(lambda: cls(config, rngs=nnx.Rngs(seed)))
    others = nnx.state(abstract, nnx.Not(nnx.Any(nnx.Param, nnx.BatchStat)))
    return abstract if not jax.tree.leaves(others) else cls(config, rngs=nnx.Rngs(seed))


def checkpoint_sha256(path: str | Path) -> str:
    """sha256 over every file of a checkpoint directory (sorted relative paths, names and contents).

    Identifies the exact bytes of one saved directory (for shipped weights); two saves of the same arrays can
    differ, as orbax records timestamps.
    """
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: no such checkpoint directory")
    digest = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        rel = file.relative_to(path).as_posix()
        digest.update(rel.encode() + b"\0")
        digest.update(hashlib.sha256(file.read_bytes()).hexdigest().encode() + b"\n")
    return digest.hexdigest()
