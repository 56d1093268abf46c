"""The base layer's file plumbing: atomic writes (files and folders) and the one config codec.

Every layer writes through these (captures, reports, pictures, checkpoints, training logs, object models), so
a reader never sees a half-written file and a killed command leaves the old content or the complete new one:
a temporary name in the target's folder, then `os.replace` (atomic on one file system).

Configs (frozen dataclasses, nested) are written as JSON by `encode_config`:
`{"__dataclass__": "<module>:<qualname>", "fields": {...}}`, tuples as `{"__tuple__": [...]}`, so nested
configs come back with their own classes (`decode_config`). Classes are imported only from trusted module
prefixes (`onepose_jax.` by default), so a file cannot make us import arbitrary code. Shipped checkpoints
record class paths such as `onepose_jax.nets.configs:LoFTRConfig`; keep those importable.

No JAX here: this module is plain Python so that every layer (and `onepose --help`) can import it cheaply.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

TRUSTED_MODULES = ("onepose_jax.",)


class ConfigError(ValueError):
    """A config file or encoded config that cannot be decoded (names the file or the offending class/field)."""


# ------------------------------------------------------------------------------------------- atomic writes


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = False) -> None:
    """Write `data` to `path` through a temporary file in the same folder and a rename.

    The parent folder is created. fsync: flush the file to disk before the rename (files that must survive a
    crash, such as a run's config; off for the many small files of a capture). On any failure the temporary
    file is removed and `path` keeps its previous content.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp's 0600 -> what open() would give (0644 under umask 022)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _umask() -> int:
    """The process's umask, read without changing it where Linux reports it (os.umask can only be read by
    setting it, which races with threads creating files)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str, *, fsync: bool = True) -> None:
    """Write `text` (UTF-8) to `path` atomically, flushed to disk by default (configs, logs, reports)."""
    atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync)


def atomic_dir(path: str | os.PathLike, write: Callable[[Path], None], *, overwrite: bool = False,
               exists_error: type[Exception] = FileExistsError) -> Path:
    """Build a folder atomically: `write(tmp)` fills a hidden sibling of `path`, which is then renamed to `path`.

    An existing `path` raises `exists_error` unless `overwrite`, in which case it is swapped out only once the
    new folder is complete. On any failure nothing is left behind and `path` is unchanged. Returns the
    absolute path.
    """
    path = Path(path).absolute()
    if path.exists() and not overwrite:
        raise exists_error(f"{path}: already exists (pass overwrite=True to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        tmp.mkdir()
        write(tmp)
        if path.exists():
            old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


# -------------------------------------------------------------------------------------------- config codec


def encode_config(config: Any) -> Any:
    """JSON-ready encoding of a (nested) frozen dataclass config, keeping class names and tuples."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        cls = type(config)
        return {"__dataclass__": f"{cls.__module__}:{cls.__qualname__}",
                "fields": {f.name: encode_config(getattr(config, f.name)) for f in dataclasses.fields(config)}}
    if isinstance(config, tuple):
        return {"__tuple__": [encode_config(v) for v in config]}
    if isinstance(config, list):
        return [encode_config(v) for v in config]
    if isinstance(config, dict):
        if not all(isinstance(k, str) for k in config):
            raise TypeError(f"config dict keys must be strings, got {list(config)[:3]}")
        return {k: encode_config(v) for k, v in config.items()}
    if config is None or isinstance(config, bool | int | float | str):
        return config
    raise TypeError(f"cannot encode config value of type {type(config).__name__}: {config!r:.60}")


def import_trusted(ref: str, trusted: tuple[str, ...] = TRUSTED_MODULES, error: type[Exception] = ConfigError):
    """The object named `"<module>:<qualname>"`, imported only from a module under one of `trusted`."""
    module, _, qualname = ref.partition(":")
    if not qualname or not any(module == t.rstrip(".") or module.startswith(t) for t in trusted):
        raise error(f"refusing to import {ref!r}: only modules under {list(trusted)} are trusted")
    try:
        obj = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as err:
        raise error(f"cannot import {ref!r}: {err}") from err
    return obj


def decode_config(data: Any, *, trusted_modules: tuple[str, ...] = TRUSTED_MODULES,
                  error: type[Exception] = ConfigError) -> Any:
    """Inverse of `encode_config`: rebuild the dataclass instances (unknown fields or a bad value -> `error`)."""
    def dec(x: Any) -> Any:
        return decode_config(x, trusted_modules=trusted_modules, error=error)

    if isinstance(data, dict) and "__dataclass__" in data:
        cls = import_trusted(data["__dataclass__"], trusted_modules, error)
        if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
            raise error(f"{data['__dataclass__']} is not a dataclass")
        fields = {f.name for f in dataclasses.fields(cls) if f.init}
        given = data.get("fields", {})
        unknown = sorted(set(given) - fields)
        if unknown:
            raise error(f"config fields {unknown} are not fields of {cls.__qualname__} (it has {sorted(fields)})")
        try:
            return cls(**{k: dec(v) for k, v in given.items()})
        except (TypeError, ValueError) as err:
            if isinstance(err, error):
                raise
            raise error(f"{cls.__qualname__}: {err}") from err
    if isinstance(data, dict) and "__tuple__" in data:
        return tuple(dec(v) for v in data["__tuple__"])
    if isinstance(data, dict):
        return {k: dec(v) for k, v in data.items()}
    if isinstance(data, list):
        return [dec(v) for v in data]
    return data


def require_at_least(config: Any, minimum: int, *names: str) -> None:
    """ValueError `"<Class>.<name> must be >= <minimum>, got <value>"` for the first field of `names` below it
    (the shared check of the frozen configs' `__post_init__`)."""
    for name in names:
        if getattr(config, name) < minimum:
            raise ValueError(f"{type(config).__name__}.{name} must be >= {minimum}, got {getattr(config, name)}")


def require_image_side(config: Any, name: str = "size", stride: int = 8) -> None:
    """ValueError unless `config.<name>` is a side the networks take (`ops.side.check_side`) of at least two
    strides (one coarse cell pair): the rule of the training and image-pair configs, whose crops may be smaller
    than the pose side's minimum."""
    from onepose_jax.ops.side import check_side

    check_side(getattr(config, name), f"{type(config).__name__}.{name}", minimum=2 * stride)


def save_config(path: str | os.PathLike, config: Any) -> None:
    """Write `config` (a dataclass, or a JSON-ready dict/list holding dataclasses) to `path` as encoded JSON."""
    atomic_write_text(path, json.dumps(encode_config(config), indent=2, sort_keys=True) + "\n")


def load_config(path: str | os.PathLike, *, expected: type | None = None,
                trusted_modules: tuple[str, ...] = TRUSTED_MODULES) -> Any:
    """Read a file written by `save_config`; with `expected`, the decoded config must be an instance of it.

    Raises `ConfigError` naming the file for a missing or unreadable file, invalid JSON, an untrusted or
    unknown class, unknown fields, or a config of another class.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: cannot read config ({err})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"{path}: not valid JSON ({err})") from None
    try:
        config = decode_config(data, trusted_modules=trusted_modules)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    if expected is not None and not isinstance(config, expected):
        raise ConfigError(f"{path}: holds a {type(config).__name__}, expected a {expected.__name__}")
    return config


def write_ply(path: str | os.PathLike, points, colors=None) -> None:
    """Write points [N, 3] (float32 x, y, z) with colours [N, 3] (uint8, or float in [0, 1]) as binary PLY.

    Little-endian binary with `red green blue` uchar properties, readable by trimesh, MeshLab, Open3D.
    Without colours every point is written grey (128).
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be [N, 3], got shape {points.shape}")
    if colors is None:
        colors = np.full((len(points), 3), 128, np.uint8)
    colors = np.asarray(colors)
    if colors.shape != points.shape:
        raise ValueError(f"colors must be [N, 3] like points {points.shape}, got shape {colors.shape}")
    if colors.dtype != np.uint8:
        colors = (np.clip(colors.astype(np.float64), 0.0, 1.0) * 255).round().astype(np.uint8)
    vertex = np.empty(len(points), dtype=[("xyz", "<f4", (3,)), ("rgb", "u1", (3,))])
    vertex["xyz"], vertex["rgb"] = points, colors
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    atomic_write_bytes(path, header.encode("ascii") + vertex.tobytes())


def read_ply_points(path: str | os.PathLike) -> np.ndarray:
    """Points [N, 3] (float64) of a PLY that `write_ply` wrote (binary little-endian, xyz float + rgb uchar)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only the binary little-endian PLY of write_ply is read here")
    n = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    vertex = np.frombuffer(data[end + len(b"end_header\n"):], dtype=[("xyz", "<f4", (3,)), ("rgb", "u1", (3,))],
                           count=n)
    return vertex["xyz"].astype(np.float64)
