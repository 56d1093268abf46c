"""The one jitted train step (docs/architecture.md, convention 10): split model, grads on params, optax update.

The task supplies `loss_fn(model, batch, key) -> (loss, terms)`:
  model: the NNX module rebuilt by `nnx.merge` inside the jit, in the mode it was split in
    (train mode: BatchNorm uses batch statistics and updates its nnx.BatchStat in place);
  batch: one micro-batch, a pytree of arrays with leading batch axis B;
  key: a PRNG key for this micro-batch (fold_in(fold_in(key(seed), step), micro_index));
  loss: scalar float (a mean over the micro-batch, so accumulation averages correctly);
  terms: dict of scalar arrays to log (e.g. loss_c, loss_f).
Everything in the model that is not an nnx.Param (BatchStat, counters) is carried as `rest`
and returned updated by the step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx
from jax.sharding import Mesh
from onepose_jax.train.parallel import replicated

LossFn = Callable[[nnx.Module, Any, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]
StepFn = Callable[..., tuple[Any, Any, Any, dict[str, jax.Array]]]


def split_model(model: nnx.Module) -> tuple[nnx.GraphDef, nnx.State, nnx.State]:
    """(graphdef, params, rest): nnx.Param leaves apart from everything else (BatchStat, ...)."""
    return nnx.split(model, nnx.Param, ...)


def merge_model(graphdef: nnx.GraphDef, params: nnx.State, rest: nnx.State, *, train: bool) -> nnx.Module:
    """Rebuild the module from its state and set train/eval mode (for validation, export)."""
    model = nnx.merge(graphdef, params, rest, copy=True)
    model.train() if train else model.eval()
    return model


def _check_loss_output(out: Any) -> tuple[jax.Array, dict[str, jax.Array]]:
    if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[1], dict)):
        raise TypeError("loss_fn must return (loss, terms) with terms a dict of scalar arrays")
    loss, terms = out
    if jnp.shape(loss) != ():
        raise TypeError(f"loss_fn must return a scalar loss, got shape {jnp.shape(loss)}")
    for name, value in terms.items():
        if jnp.shape(value) != ():
            raise TypeError(f"loss term {name!r} must be a scalar, got shape {jnp.shape(value)}")
    return jnp.asarray(loss, jnp.float32), {k: jnp.asarray(v, jnp.float32) for k, v in terms.items()}


def make_train_step(
    graphdef: nnx.GraphDef,
    loss_fn: LossFn,
    optimizer: optax.GradientTransformation,
    schedule: optax.Schedule,
    *,
    accum_steps: int = 1,
    mesh: Mesh | None = None,
    donate: bool = True,
    unroll: bool | None = None,
) -> StepFn:
    """Build `step(params, rest, opt_state, batch, key, step) -> (params, rest, opt_state, metrics)`.

    batch: pytree with leaves [accum_steps, B, ...] (micro-batches along axis 0).
    key: typed PRNG key of the run (jax.random.key(seed)); step: int32 scalar update index.
    With accum_steps > 1 the micro-batches run one after another in a lax.scan, BatchStat updates
    chain through them as in torch's repeated forward passes, and the update uses the mean gradient;
    grad_norm is the global norm of that mean before clipping. unroll: unroll that scan into
    straight-line code; None = on the CPU backend only. On XLA's CPU backend a convolution network's
    gradient inside the scan's loop runs about 20x slower than the same code unrolled (the tiny matcher,
    2 x 2 samples at 256 px: 60 s against 3.1 s per update, docs/training.md); elsewhere the rolled loop
    keeps one micro-batch's activations in memory at a time.
    params, rest and opt_state are donated (their buffers are reused for the outputs).
    metrics: loss, each term, grad_norm, lr (of this update), all float32 scalars.
    """
    if accum_steps < 1:
        raise ValueError(f"accum_steps must be >= 1, got {accum_steps}")

    def micro(params, rest, batch, key):
        model = nnx.merge(graphdef, params, rest, copy=True)
        loss, terms = _check_loss_output(loss_fn(model, batch, key))
        _, _, new_rest = nnx.split(model, nnx.Param, ...)
        return loss, (terms, new_rest)

    grad_fn = jax.value_and_grad(micro, has_aux=True)
    if unroll is None:
        unroll = jax.default_backend() == "cpu"

    def step_fn(params, rest, opt_state, batch, key, step):
        leading = {jnp.shape(x)[0] for x in jax.tree.leaves(batch)}
        if leading != {accum_steps}:
            raise ValueError(
                f"batch leaves must have leading axis accum_steps={accum_steps}, got sizes {sorted(leading)}"
            )
        step_key = jax.random.fold_in(key, step)
        if accum_steps == 1:
            mb = jax.tree.map(lambda x: x[0], batch)
            (loss, (terms, rest)), grads = grad_fn(params, rest, mb, jax.random.fold_in(step_key, 0))
        else:
            mb0 = jax.tree.map(lambda x: x[0], batch)
            terms_shape = jax.eval_shape(lambda: grad_fn(params, rest, mb0, step_key)[0][1][0])
            zeros = jax.tree.map(jnp.zeros_like, params)
            carry0 = (rest, zeros, jnp.zeros((), jnp.float32), jax.tree.map(lambda s: jnp.zeros((), s.dtype), terms_shape))

            def body(carry, xs):
                r, gsum, lsum, tsum = carry
                mb, i = xs
                (loss_i, (terms_i, r)), g = grad_fn(params, r, mb, jax.random.fold_in(step_key, i))
                return (r, jax.tree.map(jnp.add, gsum, g), lsum + loss_i, jax.tree.map(jnp.add, tsum, terms_i)), None

            idx = jnp.arange(accum_steps, dtype=jnp.int32)
            (rest, gsum, lsum, tsum), _ = jax.lax.scan(body, carry0, (batch, idx), unroll=bool(unroll))
            inv = 1.0 / accum_steps
            grads = jax.tree.map(lambda g: g * inv, gsum)
            loss = lsum * inv
            terms = jax.tree.map(lambda t: t * inv, tsum)
        grad_norm = optax.tree.norm(grads)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        if mesh is not None:
            # keep the state replicated so the next call sees the shardings it was compiled for
            params, rest, opt_state = jax.lax.with_sharding_constraint((params, rest, opt_state), replicated(mesh))
        metrics = {"loss": loss, **terms, "grad_norm": grad_norm, "lr": schedule(step)}
        return params, rest, opt_state, metrics

    return jax.jit(step_fn, donate_argnums=(0, 1, 2) if donate else ())
