"""Read PyTorch checkpoints (`torch.save` files) into numpy arrays without importing torch.

Two on-disk formats exist:

- zip (torch >= 1.6): `<prefix>/data.pkl` (pickle protocol 2) whose tensors refer, through pickle persistent ids
  `('storage', storage_type, key, location, numel)`, to raw little-endian storages `<prefix>/data/<key>`;
  `<prefix>/byteorder` (newer torch) says whether the storages are little- or big-endian.
- legacy (torch < 1.6, or `_use_new_zipfile_serialization=False`): a stream of pickles, magic number, protocol
  version, system info, the object (persistent ids `('storage', storage_type, key, location, numel, view)`), the
  sorted list of storage keys, then each storage as an int64 element count followed by its raw bytes (always
  little-endian).

The unpickler is restricted: it resolves only the globals a state_dict needs (OrderedDict, the tensor rebuild
functions, storage and dtype tags, a few plain builtins). Any other global becomes an `UnknownObject` subclass
that records what it was given, so a PyTorch Lightning checkpoint's hyper-parameters or optimizer state load as
inert placeholders and no code from the file ever runs.
"""

from __future__ import annotations

import collections
import io
import pickle
import tarfile
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001

# Storage classes (`torch.FloatStorage`, ...) and dtypes (`torch.float32`, ...) that may appear in a pickle.
_STORAGE_DTYPES: dict[str, np.dtype] = {
    "FloatStorage": np.dtype(np.float32),
    "DoubleStorage": np.dtype(np.float64),
    "HalfStorage": np.dtype(np.float16),
    "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
    "LongStorage": np.dtype(np.int64),
    "IntStorage": np.dtype(np.int32),
    "ShortStorage": np.dtype(np.int16),
    "CharStorage": np.dtype(np.int8),
    "ByteStorage": np.dtype(np.uint8),
    "BoolStorage": np.dtype(np.bool_),
    "UntypedStorage": np.dtype(np.uint8),
}
_TORCH_DTYPES: dict[str, np.dtype] = {
    "float32": np.dtype(np.float32), "float": np.dtype(np.float32),
    "float64": np.dtype(np.float64), "double": np.dtype(np.float64),
    "float16": np.dtype(np.float16), "half": np.dtype(np.float16),
    "bfloat16": np.dtype(ml_dtypes.bfloat16),
    "int64": np.dtype(np.int64), "long": np.dtype(np.int64),
    "int32": np.dtype(np.int32), "int": np.dtype(np.int32),
    "int16": np.dtype(np.int16), "short": np.dtype(np.int16),
    "int8": np.dtype(np.int8), "uint8": np.dtype(np.uint8), "bool": np.dtype(np.bool_),
}
_SAFE_BUILTINS = {"set": set, "frozenset": frozenset, "complex": complex, "slice": slice, "range": range,
                  "bytearray": bytearray, "list": list, "dict": dict, "tuple": tuple, "int": int, "float": float,
                  "str": str, "bytes": bytes, "bool": bool}


class TorchCheckpointError(ValueError):
    """A file that cannot be read as a PyTorch checkpoint (the message names the file)."""


class UnknownObject:
    """Inert stand-in for a pickled object whose class the reader does not resolve.

    Subclasses carry `module` and `name` of the original global; instances keep the constructor arguments
    (`args`, `kwargs`), the `state` given to `__setstate__`, and any items or list entries set by the pickle.
    """

    module = "?"
    name = "?"

    def __new__(cls, *args: Any, **kwargs: Any) -> UnknownObject:
        self = object.__new__(cls)
        self.args, self.kwargs, self.state, self.items, self.list_items = args, kwargs, None, {}, []
        return self

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def __setitem__(self, key: Any, value: Any) -> None:
        self.items[key] = value

    def append(self, value: Any) -> None:
        self.list_items.append(value)

    def extend(self, values: Any) -> None:
        self.list_items.extend(values)

    def __repr__(self) -> str:
        return f"<unresolved {self.module}.{self.name}>"


@dataclass(frozen=True)
class _DType:
    """A torch storage class or dtype seen in the pickle, resolved to its numpy dtype."""

    dtype: np.dtype


@dataclass
class _Storage:
    """One raw storage: bytes in file order, the dtype it was saved with and the file's byte order."""

    raw: bytes | bytearray
    dtype: np.dtype
    big_endian: bool = False

    def as_array(self, dtype: np.dtype) -> np.ndarray:
        dt = dtype.newbyteorder(">") if self.big_endian and dtype.itemsize > 1 else dtype
        usable = len(self.raw) - len(self.raw) % dt.itemsize
        return np.frombuffer(memoryview(self.raw)[:usable], dtype=dt)


def _strided_copy(storage: Any, offset: int, size: Any, stride: Any, dtype: np.dtype | None = None) -> np.ndarray:
    """Copy the view `storage[offset + sum(i_k * stride_k)]` of shape `size` into a new C-contiguous array."""
    if not isinstance(storage, _Storage):
        raise pickle.UnpicklingError(f"tensor rebuilt from {type(storage).__name__}, expected a storage")
    dtype = storage.dtype if dtype is None else dtype
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    if len(size) != len(stride) or offset < 0 or any(s < 0 for s in size) or any(s < 0 for s in stride):
        raise pickle.UnpicklingError(f"invalid tensor view: offset {offset}, size {size}, stride {stride}")
    flat = storage.as_array(dtype)
    if 0 in size:
        return np.empty(size, dtype=dtype)
    last = offset + sum((n - 1) * s for n, s in zip(size, stride, strict=True))
    if last >= flat.size:
        raise pickle.UnpicklingError(
            f"tensor view (offset {offset}, size {size}, stride {stride}) reaches element {last}, "
            f"but its storage holds {flat.size} elements")
    view = np.lib.stride_tricks.as_strided(flat[offset:], shape=size,
                                           strides=tuple(s * flat.itemsize for s in stride), writeable=False)
    return np.array(view, dtype=dtype, order="C", copy=True)


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None,
                       metadata=None):
    return _strided_copy(storage, storage_offset, size, stride)


def _rebuild_tensor_v3(storage, storage_offset, size, stride, requires_grad, backward_hooks, dtype,
                       metadata=None):
    if not isinstance(dtype, _DType):
        raise pickle.UnpicklingError(f"unsupported tensor dtype {dtype!r}")
    return _strided_copy(storage, storage_offset, size, stride, dtype.dtype)


def _rebuild_tensor(storage, storage_offset, size, stride):
    return _strided_copy(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, state=None):
    return data


def _rebuild_from_type_v2(func, new_type, args, state):
    # Tensor subclasses pickle as (rebuild function, subclass, args, state): keep the plain array.
    return func(*args)


def _reconstructor(cls, base, state):
    # copyreg's helper for protocol < 2 objects; only placeholders and plain builtins get built.
    if isinstance(cls, type) and issubclass(cls, UnknownObject):
        return cls.__new__(cls, state)
    if cls in _SAFE_BUILTINS.values():
        return cls() if state is None else cls(state)
    raise pickle.UnpicklingError(f"refusing to reconstruct {cls!r}")


def _codecs_encode(text, encoding="latin1"):
    # Protocol-2 pickles store bytes as _codecs.encode(str, 'latin1').
    if encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError(f"refusing _codecs.encode with encoding {encoding!r}")
    return text.encode("latin1")


_ALLOWED: dict[tuple[str, str], Any] = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_tensor_v3"): _rebuild_tensor_v3,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
    ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
    ("copyreg", "_reconstructor"): _reconstructor,
    ("_codecs", "encode"): _codecs_encode,
}


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only state_dict globals; storages come from `storage_for(key, dtype, numel)`."""

    def __init__(self, file, storage_for):
        super().__init__(file, encoding="utf-8")
        self._storage_for = storage_for
        self._placeholders: dict[tuple[str, str], type] = {}

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names that protocol 0-2 pickles may carry (the base class maps these only when not overridden)
        module = {"copy_reg": "copyreg", "__builtin__": "builtins"}.get(module, module)
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module in ("torch", "torch.storage", "torch.cuda") and name in _STORAGE_DTYPES:
            return _DType(_STORAGE_DTYPES[name])
        if module == "torch" and name in _TORCH_DTYPES:
            return _DType(_TORCH_DTYPES[name])
        if module == "builtins" and name in _SAFE_BUILTINS:
            return _SAFE_BUILTINS[name]
        key = (module, name)
        if key not in self._placeholders:
            self._placeholders[key] = type(name, (UnknownObject,), {"module": module, "name": name})
        return self._placeholders[key]

    def persistent_load(self, pid: Any) -> Any:
        if not isinstance(pid, tuple) or len(pid) < 5 or pid[0] != "storage":
            raise pickle.UnpicklingError(f"unsupported persistent id {pid!r:.80}")
        storage_type, key, numel = pid[1], str(pid[2]), int(pid[4])
        if not isinstance(storage_type, _DType):
            raise pickle.UnpicklingError(f"unsupported storage type {storage_type!r}")
        storage = self._storage_for(key, storage_type.dtype, numel)
        view = pid[5] if len(pid) > 5 else None
        if view is not None:
            # Legacy storage views: (view key, element offset, element count) into the root storage.
            _, view_offset, view_size = view
            itemsize = storage_type.dtype.itemsize
            storage = _Storage(storage.raw[view_offset * itemsize:(view_offset + view_size) * itemsize],
                               storage.dtype, storage.big_endian)
        return storage


@dataclass
class TorchCheckpoint:
    """A loaded checkpoint: the state_dict as numpy arrays plus the file's other top-level entries.

    `format` is "zip" or "legacy"; `container` is "lightning" (a dict with a `state_dict` entry) or "state_dict";
    `extras` holds the other top-level entries (epoch, hyper_parameters, optimizer states, ...), where objects of
    unresolved classes are `UnknownObject` placeholders.
    """

    path: Path
    format: str
    container: str
    state_dict: dict[str, np.ndarray]
    extras: dict[str, Any] = field(default_factory=dict)


def _read_zip(path: Path) -> Any:
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        pkls = [n for n in names if n.endswith("data.pkl") and n.count("/") == 1]
        if not pkls:
            raise TorchCheckpointError(f"{path}: zip archive without '<prefix>/data.pkl'; not a torch.save file")
        prefix = pkls[0][: -len("data.pkl")]
        big_endian = False
        if prefix + "byteorder" in names:
            order = zf.read(prefix + "byteorder").decode("ascii", "replace").strip()
            if order not in ("little", "big"):
                raise TorchCheckpointError(f"{path}: unknown byteorder {order!r}")
            big_endian = order == "big"
        cache: dict[str, _Storage] = {}

        def storage_for(key: str, dtype: np.dtype, numel: int) -> _Storage:
            if key not in cache:
                member = f"{prefix}data/{key}"
                if member not in names:
                    raise TorchCheckpointError(f"{path}: storage {member!r} is missing from the archive")
                raw = zf.read(member)
                # numel counts elements of the storage class (bytes for UntypedStorage).
                if len(raw) < numel * dtype.itemsize:
                    raise TorchCheckpointError(
                        f"{path}: storage {member!r} has {len(raw)} bytes, expected {numel * dtype.itemsize}")
                cache[key] = _Storage(raw, dtype, big_endian)
            return cache[key]

        return _RestrictedUnpickler(io.BytesIO(zf.read(pkls[0])), storage_for).load()


def _read_legacy(path: Path, data: bytes) -> Any:
    stream = io.BytesIO(data)

    def header(what: str, check) -> Any:
        try:
            value = _RestrictedUnpickler(stream, _no_storage).load()
        except Exception as err:
            raise TorchCheckpointError(f"{path}: cannot read the legacy {what}: {err}") from err
        if not check(value):
            raise TorchCheckpointError(f"{path}: bad legacy {what} {value!r:.80}")
        return value

    header("magic number", lambda v: v == _LEGACY_MAGIC)
    header("protocol version", lambda v: v == _LEGACY_PROTOCOL)
    header("system info", lambda v: isinstance(v, dict))
    # Storages follow the object pickle, so a first pass with empty storages finds where the object ends.
    object_start = stream.tell()
    shapes: dict[str, np.dtype] = {}

    def record(key: str, dtype: np.dtype, numel: int) -> _Storage:
        shapes[key] = dtype
        return _Storage(b"\0" * (numel * dtype.itemsize), dtype)

    _RestrictedUnpickler(stream, record).load()
    keys = _RestrictedUnpickler(stream, _no_storage).load()
    if not isinstance(keys, list) or set(map(str, keys)) != set(shapes):
        raise TorchCheckpointError(f"{path}: legacy storage key list does not match the pickled tensors")
    storages: dict[str, _Storage] = {}
    for key in keys:
        dtype = shapes[str(key)]
        head = stream.read(8)
        if len(head) != 8:
            raise TorchCheckpointError(f"{path}: truncated legacy file (storage {key})")
        numel = int.from_bytes(head, "little", signed=True)
        raw = stream.read(numel * dtype.itemsize)
        if len(raw) != numel * dtype.itemsize or numel < 0:
            raise TorchCheckpointError(f"{path}: truncated legacy file (storage {key})")
        storages[str(key)] = _Storage(raw, dtype)
    stream.seek(object_start)
    return _RestrictedUnpickler(stream, lambda key, dtype, numel: storages[key]).load()


def _no_storage(key: str, dtype: np.dtype, numel: int) -> _Storage:
    raise pickle.UnpicklingError("unexpected tensor storage in a header pickle")


def read_torch_file(path: str | Path) -> tuple[Any, str]:
    """Unpickle a `torch.save` file safely; returns (object with tensors as numpy arrays, "zip" | "legacy")."""
    path = Path(path)
    if not path.is_file():
        raise TorchCheckpointError(f"{path}: no such file")
    try:
        if zipfile.is_zipfile(path):
            return _read_zip(path), "zip"
        data = path.read_bytes()
        if data[:1] == b"\x80":
            return _read_legacy(path, data), "legacy"
    except TorchCheckpointError:
        raise
    except Exception as err:  # a damaged or hostile file can fail anywhere in unpickling: name it, no traceback
        raise TorchCheckpointError(f"{path}: corrupt PyTorch checkpoint ({type(err).__name__}: {err})") from err
    if tarfile.is_tarfile(path):
        raise TorchCheckpointError(f"{path}: tar-format checkpoint of torch < 0.4 is not supported; re-save it "
                                   "with torch.save in any torch >= 1.0")
    raise TorchCheckpointError(
        f"{path}: not a PyTorch checkpoint (neither a torch zip archive nor a legacy torch.save pickle)")


def _as_state_dict(obj: Any, path: Path, where: str) -> dict[str, np.ndarray]:
    bad = [k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, np.ndarray)]
    if bad:
        shown = ", ".join(repr(k) for k in bad[:5])
        raise TorchCheckpointError(f"{path}: {where} has {len(bad)} entries that are not tensors: {shown}")
    return dict(obj)


def load_torch_checkpoint(path: str | Path) -> TorchCheckpoint:
    """Read a `.ckpt`/`.pth` file: a PyTorch Lightning checkpoint (dict with `state_dict`) or a bare state_dict.

    Returns a `TorchCheckpoint` whose `state_dict` maps each torch key to a C-contiguous numpy array with the
    tensor's shape and dtype (bfloat16 as `ml_dtypes.bfloat16`).
    """
    path = Path(path)
    obj, fmt = read_torch_file(path)
    if not isinstance(obj, Mapping):
        raise TorchCheckpointError(f"{path}: holds a {type(obj).__name__}, expected a state_dict or a dict with "
                                   "'state_dict'")
    if isinstance(obj.get("state_dict"), Mapping):
        sd = _as_state_dict(obj["state_dict"], path, "'state_dict'")
        extras = {k: v for k, v in obj.items() if k != "state_dict"}
        return TorchCheckpoint(path, fmt, "lightning", sd, extras)
    if obj and all(isinstance(v, np.ndarray) for v in obj.values()):
        return TorchCheckpoint(path, fmt, "state_dict", _as_state_dict(obj, path, "the state_dict"))
    top = ", ".join(repr(k) for k in list(obj)[:8])
    raise TorchCheckpointError(f"{path}: no state_dict found (top-level entries: {top or 'none'})")


def read_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    """The state_dict of a checkpoint file as {torch key: numpy array} (see `load_torch_checkpoint`)."""
    return load_torch_checkpoint(path).state_dict
