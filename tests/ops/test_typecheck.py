"""The test run checks every jaxtyping annotation at call time (pyproject addopts `--jaxtyping-packages`).

These fail if the checker is switched off (`--jaxtyping-packages=`) or if onepose_jax was imported before
jaxtyping's import hook was installed (then nothing is instrumented).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import TypeCheckError
from onepose_jax.ops.attention import linear_attention
from onepose_jax.ops.matching import similarity


def test_wrong_shape_is_a_type_check_error():
    q = jnp.zeros((1, 4, 2, 8))  # [B, L, H, D=8]
    k = jnp.zeros((1, 5, 2, 4))  # [B, S, H, D=4]: D disagrees with q
    with pytest.raises(TypeCheckError, match="linear_attention"):
        linear_attention(q, k, k)


def test_wrong_shape_is_caught_while_tracing():
    f = jax.jit(similarity, static_argnums=2)
    with pytest.raises(TypeCheckError, match="similarity"):
        f(jnp.zeros((4, 8)), jnp.zeros((5, 6)), 0.1)  # C = 8 vs 6


def test_numpy_inputs_pass_the_checker():
    q = np.zeros((1, 4, 2, 8), np.float32)
    assert linear_attention(q, q, q).shape == (1, 4, 2, 8)


@pytest.mark.usefixtures("unchecked")
def test_unchecked_fixture_gives_our_own_message():
    with pytest.raises(ValueError, match="k must have shape"):
        linear_attention(jnp.zeros((1, 4, 2, 8)), jnp.zeros((1, 5, 2, 4)), jnp.zeros((1, 5, 2, 4)))
