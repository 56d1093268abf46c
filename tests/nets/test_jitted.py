"""nets.jitted.bind: a jitted network call that walks the module graph once."""

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.nets import jitted


class _Net(nnx.Module):
    def __init__(self, seed: int):
        self.a = nnx.Linear(3, 4, rngs=nnx.Rngs(seed))
        self.b = nnx.Linear(4, 2, rngs=nnx.Rngs(seed + 1))

    def __call__(self, x, scale):
        return self.b(jnp.tanh(self.a(x))) * scale


def _forward(model, x, scale):
    return model(x, scale)


def test_bound_call_equals_the_module_call_and_shares_programs_between_models():
    """The same values as calling the module; a second model of the same structure reuses the compiled program
    (a bug that keyed the cache on the model object, or closed over its weights, would compile again or give
    the first model's values); `scale` static as asked."""
    x = jnp.asarray(np.random.default_rng(0).standard_normal((5, 3)), jnp.float32)
    one, two = _Net(0), _Net(10)
    f1 = jitted.bind(_forward, one, ("scale",))
    f2 = jitted.bind(_forward, two, ("scale",))
    program = jitted._pure(_forward, ("scale",))
    before = program._cache_size()
    np.testing.assert_allclose(np.asarray(f1(x, scale=2.0)), np.asarray(one(x, 2.0)), rtol=1e-6, atol=1e-7)
    assert program._cache_size() == before + 1
    got2 = np.asarray(f2(x, scale=2.0))
    assert program._cache_size() == before + 1  # no new program for the second model
    np.testing.assert_allclose(got2, np.asarray(two(x, 2.0)), rtol=1e-6, atol=1e-7)
    assert not np.allclose(got2, np.asarray(f1(x, scale=2.0)))
    f1(x, scale=3.0)
    assert program._cache_size() == before + 2  # a static argument's new value: a new program


def test_a_binding_reads_the_weights_at_each_call():
    """Documented: a weight changed in place after binding (what `nnx.update` and an optimizer step do) is
    used by the next call (a stale copy would give the old output)."""
    x = jnp.ones((1, 3), jnp.float32)
    net = _Net(0)
    f = jitted.bind(_forward, net, ("scale",))
    old = np.asarray(f(x, scale=1.0))
    net.b.kernel.value = net.b.kernel.value * 2
    np.testing.assert_allclose(np.asarray(f(x, scale=1.0)), 2 * old, rtol=1e-6, atol=1e-7)
    nnx.update(net, nnx.state(_Net(5)))
    np.testing.assert_allclose(np.asarray(f(x, scale=1.0)), np.asarray(_Net(5)(x, 1.0)), rtol=1e-6, atol=1e-7)


def test_bind_names_a_non_module():
    # (under the test run's beartype the annotation check names the parameter first; both are TypeErrors)
    with pytest.raises(TypeError, match="model"):
        jitted.bind(_forward, {"w": 1.0})
