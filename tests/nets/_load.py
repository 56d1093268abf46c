"""Test helper: load a fixture's torch state_dict into an NNX model by the naming rule.

Uses `onepose_jax.nets.convert.load_state_dict` when the converter exists; otherwise a minimal copy of the
rule (Linear/conv weight -> kernel transposed, norm weight -> scale, running_mean/var -> mean/var,
num_batches_tracked dropped), requiring exact key and shape equality.
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
from flax import nnx

_RENAME = {"kernel": "weight", "scale": "weight", "mean": "running_mean", "var": "running_var"}


def fixture_state_dict(path) -> dict[str, np.ndarray]:
    """The `sd/*` arrays of a weights fixture, keyed by torch name."""
    z = np.load(path)
    return {k[3:]: z[k] for k in z.files if k.startswith("sd/")}


def fixture_config(path) -> dict:
    """The reference constructor config recorded in a fixture's meta."""
    return json.loads(str(np.load(path)["meta"]))["config"]


def _to_ours(name: str, value: np.ndarray) -> np.ndarray:
    if name == "kernel" and value.ndim == 4:
        return np.transpose(value, (2, 3, 1, 0))  # OIHW -> HWIO
    if name == "kernel" and value.ndim == 2:
        return value.T  # [out, in] -> [in, out]
    return value


def _torch_shape(name: str, shape: tuple) -> tuple:
    if name == "kernel" and len(shape) == 4:
        return (shape[3], shape[2], shape[0], shape[1])  # HWIO -> OIHW
    if name == "kernel" and len(shape) == 2:
        return (shape[1], shape[0])
    return tuple(shape)


def torch_layout(model: nnx.Module) -> dict[str, tuple]:
    """{torch key: torch shape} of a model by the naming rule (works on an `nnx.eval_shape` model)."""
    out = {}
    for path, var in nnx.iter_graph(model):
        if isinstance(var, (nnx.Param, nnx.BatchStat)):
            key = ".".join(str(p) for p in path[:-1] + (_RENAME.get(path[-1], path[-1]),))
            out[key] = _torch_shape(path[-1], var.get_value().shape)
    return out


def _load_by_rule(model: nnx.Module, sd: dict[str, np.ndarray]) -> None:
    sd = {k.removeprefix("matcher."): v for k, v in sd.items() if not k.endswith("num_batches_tracked")}
    seen, problems = set(), []
    for path, var in nnx.iter_graph(model):
        if not isinstance(var, (nnx.Param, nnx.BatchStat)):
            continue
        key = ".".join(str(p) for p in path[:-1] + (_RENAME.get(path[-1], path[-1]),))
        seen.add(key)
        if key not in sd:
            problems.append(f"missing in state_dict: {key}")
            continue
        new = _to_ours(path[-1], np.asarray(sd[key], np.float32))
        if new.shape != var.get_value().shape:
            problems.append(f"shape mismatch {key}: ours {var.get_value().shape}, torch (converted) {new.shape}")
            continue
        var.set_value(jnp.asarray(new))
    problems += [f"unexpected in state_dict: {k}" for k in sorted(set(sd) - seen)]
    if problems:
        raise ValueError("state_dict does not fit the model:\n" + "\n".join(problems))


def build_loaded(cls, config, sd: dict[str, np.ndarray]) -> nnx.Module:
    """`cls(config)` built abstractly (no random init: it is overwritten anyway) with `sd` loaded into it."""
    return load_into(nnx.eval_shape(lambda: cls(config, rngs=nnx.Rngs(0))), sd)


def load_into(model: nnx.Module, sd: dict[str, np.ndarray]) -> nnx.Module:
    """Load `sd` (torch names and layouts) into `model` in place and return it."""
    try:
        from onepose_jax.nets.convert import load_state_dict
    except ImportError:
        _load_by_rule(model, sd)
    else:
        load_state_dict(model, sd)
    return model


class Fixture:
    """One fixture file: arrays by name plus the per-array `fp64_dev` noise level from its meta."""

    def __init__(self, path):
        self.z = np.load(path)
        self.meta = json.loads(str(self.z["meta"]))

    def __getitem__(self, name: str) -> np.ndarray:
        return self.z[name]

    def __contains__(self, name: str) -> bool:
        return name in self.z.files

    def tol(self, name: str) -> float:
        """README tolerance: atol = max(1e-5 * max|ref|, 10 * fp64_dev)."""
        ref = self.z[name]
        dev = self.meta["arrays"][name].get("fp64_dev", 0.0)
        dev = 0.0 if not isinstance(dev, (int, float)) else float(dev)
        return max(1e-5 * float(np.max(np.abs(ref))), 10.0 * dev)

    def check(self, name: str, ours, transform=None) -> None:
        """Assert `ours` matches array `name` within its README tolerance (shape must match exactly)."""
        ref = self.z[name]
        ours = np.asarray(ours)
        if transform is not None:
            ref = transform(ref)
        assert ours.shape == ref.shape, f"{name}: shape {ours.shape} != reference {ref.shape}"
        err = float(np.max(np.abs(ours.astype(np.float64) - ref.astype(np.float64)))) if ref.size else 0.0
        tol = self.tol(name)
        assert err <= tol, f"{name}: max|diff| {err:.3g} > tol {tol:.3g}"


def nchw_to_nhwc(x: np.ndarray) -> np.ndarray:
    """[B, C, H, W] -> [B, H, W, C]."""
    return np.transpose(x, (0, 2, 3, 1))


def numpy_init(cls, config, seed: int = 0) -> nnx.Module:
    """`cls(config)` with seeded numpy weights (kernels N(0, 1/fan_in), norms 1/0, BN stats 0/1).

    Much cheaper in tests than the JAX initialisers, which compile one small program per parameter shape.
    """
    model = nnx.eval_shape(lambda: cls(config, rngs=nnx.Rngs(0)))
    rng = np.random.default_rng(seed)
    for path, var in nnx.iter_graph(model):
        if not isinstance(var, (nnx.Param, nnx.BatchStat)):
            continue
        shape = var.get_value().shape
        name = path[-1]
        if name == "kernel":
            value = rng.standard_normal(shape) / np.sqrt(np.prod(shape[:-1]))
        elif name in ("scale", "var"):
            value = np.ones(shape)
        else:
            value = np.zeros(shape)
        var.set_value(jnp.asarray(value, jnp.float32))
    return model


# float32 unit roundoff
U32 = 2.0**-24


def dual_softmax_rel_tol(f0, f1, temperature: float) -> float:
    """First-order bound on the relative float32 error of a dual-softmax confidence of features f0 [*B, L, C] and
    f1 [*B, S, C], for any summation order: the logits' dot products (C + 2 roundings of terms up to
    max sum|f0 f1| / (C T)) enter each of the two exponentials twice (the entry and the maximum it is shifted by),
    each softmax sums L or S terms ((n - 1) u) and rounds its exp and division, and the product rounds once:
    8 ds + (L + S + 8) u. Two float32 computations of one confidence differ by at most twice this."""
    f0, f1 = np.asarray(f0, np.float64), np.asarray(f1, np.float64)
    c = f0.shape[-1]
    abs_dot = np.einsum("...lc,...sc->...ls", np.abs(f0), np.abs(f1)).max()
    ds = (c + 2) * U32 * abs_dot / (c * temperature)
    return float(8 * ds + (f0.shape[-2] + f1.shape[-2] + 8) * U32)


# Keypoint tolerance of the parity tests (brief / parity README: fine keypoints to 1e-3 px).
KPT_TOL_PX = 1e-3


def check_conf(ours, ref):
    """Confidence criterion of the README's recomputation check: |d| <= 1e-5 + 5e-5 * conf."""
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape
    excess = np.abs(ours - ref) - (1e-5 + 5e-5 * np.abs(ref))
    assert excess.max() <= 0, f"conf off by up to {np.abs(ours - ref).max():.3g}"


def check_match_set(m, fx: Fixture, run: str, row_key: str = "i_ids", col_key: str = "j_ids"):
    """Valid rows of our fixed-size matches equal the reference's (ids exact, same order)."""
    valid = np.asarray(m.valid[0])
    n_ref = fx[f"{run}/data/{row_key}"].shape[0]
    assert int(m.num[0]) == n_ref and valid.sum() == n_ref
    assert valid[:n_ref].all(), "valid rows must come first"
    np.testing.assert_array_equal(np.asarray(m.i_ids[0])[:n_ref], fx[f"{run}/data/{row_key}"])
    np.testing.assert_array_equal(np.asarray(m.j_ids[0])[:n_ref], fx[f"{run}/data/{col_key}"])
    return n_ref
