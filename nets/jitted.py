"""A jitted call of a network whose module graph is walked once, not on every call.

`nnx.jit(f)(model, ...)` flattens the whole module graph of `model` on each call to find its state; for our
LoFTR that is about 5 ms of Python per call on 2 cores, serial with the computation (an SfM's coarse stage makes
one call per 4 pairs, a pose estimate one per 4 frames). `bind(f, model)` splits `model` once and returns
`f(model, ...)` as a plain `jax.jit` call over its state: per call only the state's arrays are flattened (under
1 ms), and the call returns before the computation ends (JAX's asynchronous dispatch), so a caller can prepare
its next call meanwhile.

The compiled programs are shared between bindings: `f` and the model's structure (its `nnx.GraphDef`, static)
are the cache key, so a second model of the same preset, or the same model bound again, compiles nothing new.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
from flax import nnx


@functools.cache
def _pure(fn: Callable, static_argnames: tuple[str, ...]) -> Callable:
    @functools.partial(jax.jit, static_argnums=0, static_argnames=static_argnames)
    def call(graphdef, state, *args, **kwargs):
        return fn(nnx.merge(graphdef, state), *args, **kwargs)

    return call


def bind(fn: Callable[..., Any], model: nnx.Module, static_argnames: Sequence[str] = ()) -> Callable[..., Any]:
    """`fn(model, *args, **kwargs)` as a jitted callable of `(*args, **kwargs)`.

    fn: a function defined once (module level or built once per process: it is part of the cache key) whose
    first argument is the model; it must not change the model (an inference call: eval mode, no state updates).
    static_argnames: keyword arguments of `fn` that are static (shapes, thresholds as Python floats), passed by
    keyword. Each call reads the model's weights as they are then (the split state holds the model's own
    `nnx.Variable`s, so `nnx.update` or an optimizer step is seen); its structure and mode (`eval()` /
    `train()`) are those at binding time: bind again after changing them.
    """
    if not isinstance(model, nnx.Module):
        raise TypeError(f"bind: model must be an nnx.Module, got {type(model).__name__}")
    graphdef, state = nnx.split(model)
    return functools.partial(_pure(fn, tuple(static_argnames)), graphdef, state)
