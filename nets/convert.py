"""Map a torch state_dict onto our NNX modules by the naming rule (docs/architecture.md, convention 4).

The model's Param and BatchStat leaves, flattened and '.'-joined, name the torch keys after one rule:

- `kernel` <-> `weight`, transposed: Linear [out, in] -> [in, out]; Conv2d OIHW -> HWIO (generally torch
  (O, I, *spatial) -> (*spatial, I, O));
- `scale` <-> `weight` (LayerNorm, BatchNorm); `bias` <-> `bias`;
- BatchNorm `mean` <-> `running_mean`, `var` <-> `running_var`; torch's `num_batches_tracked` is dropped;
- `nnx.List` indices are the ModuleList / Sequential indices; a leading `matcher.` (the PyTorch Lightning
  attribute holding the network) is stripped.

Loading checks the whole key set and every shape first and raises one `ConversionError` naming every missing,
unexpected and mis-shaped key; nothing is loaded unless everything fits.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
from flax import nnx

# Our leaf name -> torch leaf name.
_PARAM_NAMES = {"kernel": "weight", "scale": "weight", "bias": "bias"}
_STAT_NAMES = {"mean": "running_mean", "var": "running_var"}
_DROPPED = "num_batches_tracked"

# Model kinds the converter knows: (module, class, preset in onepose_jax.nets.configs, reference class).
MODEL_KINDS: dict[str, tuple[str, str, str, str]] = {
    "loftr_outdoor": ("onepose_jax.nets.loftr", "LoFTR", "LOFTR_OUTDOOR", "LoFTR (zju3dv/LoFTR, outdoor_ds)"),
    "loftr_sfm": ("onepose_jax.nets.loftr", "LoFTR", "LOFTR_SFM", "LoFTR_for_OnePose_Plus (LoFTR_wsize9)"),
    "matcher": ("onepose_jax.nets.matcher", "OnePosePlusMatcher", "MATCHER", "OnePosePlus_model"),
}


class ConversionError(ValueError):
    """A state_dict that does not fit a model; lists every missing, unexpected and mis-shaped key."""

    def __init__(self, model_name: str, missing: dict[str, tuple[int, ...]], unexpected: dict[str, tuple[int, ...]],
                 mismatched: dict[str, tuple[tuple[int, ...], tuple[int, ...], str]]):
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched
        n = len(missing) + len(unexpected) + len(mismatched)
        lines = [f"state_dict does not fit {model_name}: {n} problem(s)"]
        if missing:
            lines.append(f"  missing keys ({len(missing)}):")
            lines += [f"    {k} {list(s)}" for k, s in missing.items()]
        if unexpected:
            lines.append(f"  unexpected keys ({len(unexpected)}):")
            lines += [f"    {k} {list(s)}" for k, s in unexpected.items()]
        if mismatched:
            lines.append(f"  wrong shape or dtype ({len(mismatched)}):")
            lines += [f"    {k}: expected {list(e)}, got {list(g)}{' ' + why if why else ''}"
                      for k, (e, g, why) in mismatched.items()]
        super().__init__("\n".join(lines))


@dataclass(frozen=True)
class _Slot:
    """Where one torch key goes: the NNX path, the torch-side shape and the axis permutation torch -> ours."""

    path: tuple[Any, ...]
    torch_shape: tuple[int, ...]
    perm: tuple[int, ...] | None
    dtype: np.dtype
    learnable: bool


@dataclass(frozen=True)
class LoadReport:
    """What a load did: tensors and values loaded (`n_params` of them learnable, i.e. not BatchNorm
    statistics: the reference's parameter count), torch keys dropped by the rule (num_batches_tracked)."""

    n_tensors: int
    n_values: int
    n_params: int
    dropped: tuple[str, ...]


def _kernel_perm(ndim: int) -> tuple[int, ...]:
    # torch (O, I, *S) -> ours (*S, I, O); for ndim 2 this is the Linear transpose.
    return (*range(2, ndim), 1, 0)


def _state(model: nnx.Module) -> nnx.State:
    return nnx.state(model, (nnx.Param, nnx.BatchStat))


def torch_layout(model: nnx.Module) -> dict[str, _Slot]:
    """The torch state_dict layout our model expects: {torch key: slot} (works on `nnx.eval_shape` models)."""
    layout: dict[str, _Slot] = {}
    for path, var in nnx.to_flat_state(_state(model)):
        leaf = str(path[-1])
        names = _STAT_NAMES if isinstance(var, nnx.BatchStat) else _PARAM_NAMES
        if leaf not in names:
            raise ValueError(f"{type(model).__name__}: leaf {'.'.join(map(str, path))} ({type(var).__name__}) "
                             "has no torch name under the naming rule")
        shape, dtype = tuple(var.get_value().shape), np.dtype(var.get_value().dtype)
        perm = _kernel_perm(len(shape)) if leaf == "kernel" else None
        torch_shape = shape if perm is None else tuple(shape[perm.index(i)] for i in range(len(shape)))
        key = ".".join([*map(str, path[:-1]), names[leaf]])
        if key in layout:
            raise ValueError(f"{type(model).__name__}: two leaves map to the torch key {key}")
        layout[key] = _Slot(tuple(path), torch_shape, perm, dtype, not isinstance(var, nnx.BatchStat))
    return layout


def strip_prefix(state_dict: Mapping[str, Any], prefix: str | None) -> dict[str, Any]:
    """Remove `prefix` from every key that starts with it (keys without it are kept as they are)."""
    if not prefix:
        return dict(state_dict)
    return {(k[len(prefix):] if k.startswith(prefix) else k): v for k, v in state_dict.items()}


def _is_float(dtype: np.dtype) -> bool:
    return np.issubdtype(dtype, np.floating) or dtype == np.dtype(ml_dtypes.bfloat16)


def convert_state_dict(model: nnx.Module, state_dict: Mapping[str, Any], *,
                       strip: str | None = "matcher.") -> tuple[nnx.State, LoadReport]:
    """Convert a torch state_dict to the model's Param/BatchStat state; the model is not modified.

    `state_dict` maps torch keys to arrays (numpy or anything `np.asarray` takes) in torch layout. Returns the
    new state (numpy leaves in our layout and the model's dtypes) and a `LoadReport`. Raises `ConversionError`
    naming every missing, unexpected, mis-shaped or non-float key. Works with abstract (`nnx.eval_shape`) models.
    """
    layout = torch_layout(model)
    sd = strip_prefix(state_dict, strip)
    bn_prefixes = {k[: -len("running_mean")] for k in layout if k.endswith(".running_mean")}
    dropped = tuple(k for k in sd if k.endswith("." + _DROPPED) and k[: -len(_DROPPED)] in bn_prefixes)
    arrays = {k: np.asarray(v) for k, v in sd.items() if k not in dropped}
    missing = {k: s.torch_shape for k, s in layout.items() if k not in arrays}
    unexpected = {k: tuple(a.shape) for k, a in arrays.items() if k not in layout}
    mismatched = {}
    for key, slot in layout.items():
        if key not in arrays:
            continue
        got = arrays[key]
        if tuple(got.shape) != slot.torch_shape:
            mismatched[key] = (slot.torch_shape, tuple(got.shape), "")
        elif _is_float(slot.dtype) and not _is_float(got.dtype):
            mismatched[key] = (slot.torch_shape, tuple(got.shape), f"(dtype {got.dtype}, expected floating point)")
    if missing or unexpected or mismatched:
        raise ConversionError(type(model).__name__, missing, unexpected, mismatched)
    key_of = {slot.path: key for key, slot in layout.items()}
    flat = []
    for path, var in nnx.to_flat_state(_state(model)):
        key = key_of[tuple(path)]
        slot = layout[key]
        value = arrays[key] if slot.perm is None else np.transpose(arrays[key], slot.perm)
        flat.append((path, var.replace(np.ascontiguousarray(value, dtype=slot.dtype))))
    n_values = sum(int(np.prod(s.torch_shape)) for s in layout.values())
    n_params = sum(int(np.prod(s.torch_shape)) for s in layout.values() if s.learnable)
    return nnx.from_flat_state(flat), LoadReport(len(layout), n_values, n_params, dropped)


def load_state_dict(model: nnx.Module, state_dict: Mapping[str, Any], *,
                    strip: str | None = "matcher.") -> LoadReport:
    """Load a torch state_dict into `model` in place as jax arrays (all or nothing; see `convert_state_dict`).

    `model` may be an `nnx.eval_shape` model: its Param/BatchStat leaves then become real arrays, with no init.
    """
    new_state, report = convert_state_dict(model, state_dict, strip=strip)
    nnx.update(model, jax.tree.map(jnp.asarray, new_state))
    return report


def to_torch_state_dict(model: nnx.Module) -> dict[str, np.ndarray]:
    """The model's parameters as a torch-layout state_dict {key: numpy array} (the inverse of the rule).

    BatchNorm `num_batches_tracked` is not produced (it carries no value used at inference).
    """
    out = {}
    state = dict(nnx.to_flat_state(_state(model)))
    for key, slot in torch_layout(model).items():
        value = np.asarray(state[slot.path].get_value())
        out[key] = value if slot.perm is None else np.ascontiguousarray(np.transpose(value, np.argsort(slot.perm)))
    return out


def detect_model_kind(keys: Any, *, strip: str | None = "matcher.") -> str:
    """Guess the model kind ("loftr_outdoor" | "loftr_sfm" | "matcher") of a state_dict from its keys.

    The matcher has the 3D keypoint encoder (`kpt_3d_pos_encoding.*`); official LoFTR has `fine_preprocess.*`
    (coarse features concatenated into the fine windows); OnePose++'s SfM LoFTR has neither. The key set
    cannot tell LoFTR's fixed and buggy positional encodings apart (no parameters), so a buggy-PE outdoor
    checkpoint needs an explicit config.
    """
    names = list(strip_prefix(dict.fromkeys(keys), strip))
    has = lambda prefix: any(k.startswith(prefix) for k in names)  # noqa: E731
    if not (has("backbone.") and has("loftr_coarse.") and has("loftr_fine.")):
        raise ValueError("cannot tell the model kind: the state_dict has no backbone / loftr_coarse / loftr_fine "
                         f"keys (first keys: {names[:3]})")
    if has("kpt_3d_pos_encoding."):
        return "matcher"
    return "loftr_outdoor" if has("fine_preprocess.") else "loftr_sfm"


def model_class_and_preset(kind: str) -> tuple[type, Any]:
    """The model class and the reference-size preset config of a model kind (see `MODEL_KINDS`)."""
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; choose one of {sorted(MODEL_KINDS)}")
    module, cls_name, preset, _ = MODEL_KINDS[kind]
    cls = getattr(importlib.import_module(module), cls_name)
    config = importlib.import_module("onepose_jax.nets.configs").preset(preset)
    return cls, config


def abstract_model(cls: type, config: Any) -> nnx.Module:
    """`cls(config, rngs=nnx.Rngs(0))` built with `nnx.eval_shape`: shapes and dtypes only, no arrays."""
    return nnx.eval_shape(lambda: cls(config, rngs=nnx.Rngs(0)))
