"""Linear and full attention against torch implementations written from SPEC 1.6 / LoFTR's FullAttention."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onepose_jax.ops.attention import full_attention, linear_attention, masked_softmax

SIZES = [(1, 7, 5, 2, 4), (2, 16, 23, 4, 8), (3, 1, 9, 1, 16), (1, 40, 40, 8, 8)]


def _torch_linear_attention(q, k, v, q_mask=None, kv_mask=None, eps=1e-6):
    """SPEC 1.6, written the reference's way: batch-first einsums over [N, L, H, D]."""
    import torch

    q, k, v = (torch.from_numpy(np.asarray(a)) for a in (q, k, v))
    Q = torch.nn.functional.elu(q) + 1
    K = torch.nn.functional.elu(k) + 1
    if q_mask is not None:
        Q = Q * torch.from_numpy(np.asarray(q_mask))[:, :, None, None]
    if kv_mask is not None:
        m = torch.from_numpy(np.asarray(kv_mask))[:, :, None, None]
        K = K * m
        v = v * m
    s = v.size(1)
    v = v / s
    KV = torch.einsum("nshd,nshv->nhdv", K, v)
    Z = 1 / (torch.einsum("nlhd,nhd->nlh", Q, K.sum(dim=1)) + eps)
    return (torch.einsum("nlhd,nhdv,nlh->nlhv", Q, KV, Z) * s).numpy()


def _torch_full_attention(q, k, v, kv_mask=None):
    import torch

    q, k, v = (torch.from_numpy(np.asarray(a)) for a in (q, k, v))
    qk = torch.einsum("nlhd,nshd->nlsh", q, k)
    if kv_mask is not None:
        qk = qk.masked_fill(~torch.from_numpy(np.asarray(kv_mask))[:, None, :, None], float("-inf"))
    a = torch.softmax(qk / q.size(3) ** 0.5, dim=2)
    return torch.einsum("nlsh,nshd->nlhd", a, v).numpy()


def _qkv(rng, n, nl, s, h, d, scale=1.0):
    q = (rng.standard_normal((n, nl, h, d)) * scale).astype(np.float32)
    k = (rng.standard_normal((n, s, h, d)) * scale).astype(np.float32)
    v = (rng.standard_normal((n, s, h, d)) * scale).astype(np.float32)
    return q, k, v


@pytest.mark.parametrize("size", SIZES)
def test_linear_attention_matches_torch(size):
    pytest.importorskip("torch")
    rng = np.random.default_rng(sum(size))
    q, k, v = _qkv(rng, *size, scale=2.0)
    ours = np.asarray(jax.jit(linear_attention)(q, k, v))
    ref = _torch_linear_attention(q, k, v)
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("size", SIZES)
def test_linear_attention_masks_match_torch(size):
    pytest.importorskip("torch")
    n, nl, s, h, d = size
    rng = np.random.default_rng(100 + sum(size))
    q, k, v = _qkv(rng, *size)
    q_mask = rng.random((n, nl)) < 0.7
    kv_mask = rng.random((n, s)) < 0.6
    kv_mask[:, 0] = True
    ours = np.asarray(linear_attention(q, k, v, q_mask, kv_mask))
    ref = _torch_linear_attention(q, k, v, q_mask.astype(np.float32), kv_mask.astype(np.float32))
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)
    # Masked queries give zero messages.
    assert np.all(ours[~q_mask] == 0)


def test_linear_attention_static_length_scaling_with_mask():
    """With a kv mask the result still depends on S (v/S ... *S cancels), so padded keys change nothing."""
    rng = np.random.default_rng(0)
    q, k, v = _qkv(rng, 2, 6, 5, 2, 4)
    pad_k = np.concatenate([k, rng.standard_normal((2, 3, 2, 4)).astype(np.float32)], axis=1)
    pad_v = np.concatenate([v, rng.standard_normal((2, 3, 2, 4)).astype(np.float32)], axis=1)
    kv_mask = np.concatenate([np.ones((2, 5), bool), np.zeros((2, 3), bool)], axis=1)
    padded = linear_attention(q, pad_k, pad_v, kv_mask=kv_mask)
    plain = linear_attention(q, k, v)
    np.testing.assert_allclose(np.asarray(padded), np.asarray(plain), rtol=1e-5, atol=1e-6)


def test_linear_attention_leading_batch_dims_and_vmap():
    rng = np.random.default_rng(1)
    q = rng.standard_normal((2, 3, 6, 2, 4)).astype(np.float32)
    k = rng.standard_normal((2, 3, 5, 2, 4)).astype(np.float32)
    v = rng.standard_normal((2, 3, 5, 2, 4)).astype(np.float32)
    direct = linear_attention(q, k, v)
    mapped = jax.vmap(jax.vmap(linear_attention))(q, k, v)
    assert direct.shape == (2, 3, 6, 2, 4)
    np.testing.assert_allclose(np.asarray(direct), np.asarray(mapped), rtol=1e-6, atol=1e-6)


def test_attention_dtype_follows_input():
    rng = np.random.default_rng(2)
    q, k, v = (jnp.asarray(a, jnp.bfloat16) for a in _qkv(rng, 1, 4, 4, 2, 4))
    assert linear_attention(q, k, v).dtype == jnp.bfloat16
    assert full_attention(q, k, v).dtype == jnp.bfloat16
    q32, k32, v32 = _qkv(rng, 1, 4, 4, 2, 4)
    assert linear_attention(q32, k32, v32).dtype == jnp.float32


@pytest.mark.parametrize("size", SIZES)
def test_full_attention_matches_torch(size):
    pytest.importorskip("torch")
    n, nl, s, h, d = size
    rng = np.random.default_rng(200 + sum(size))
    q, k, v = _qkv(rng, *size)
    kv_mask = rng.random((n, s)) < 0.6
    kv_mask[:, -1] = True
    np.testing.assert_allclose(
        np.asarray(full_attention(q, k, v)), _torch_full_attention(q, k, v), rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(full_attention(q, k, v, kv_mask=kv_mask)),
        _torch_full_attention(q, k, v, kv_mask),
        rtol=1e-5,
        atol=1e-6,
    )


def test_full_attention_fully_masked_gives_zeros_not_nan():
    rng = np.random.default_rng(3)
    q, k, v = _qkv(rng, 2, 4, 3, 2, 4)
    kv_mask = np.array([[False, False, False], [True, False, True]])
    q_mask = np.array([[True, True, True, True], [True, False, True, True]])
    out = np.asarray(full_attention(q, k, v, q_mask=q_mask, kv_mask=kv_mask))
    assert np.all(np.isfinite(out))
    assert np.all(out[0] == 0)
    assert np.all(out[1, 1] == 0)
    assert np.any(out[1, 0] != 0)


def test_masked_softmax_excludes_masked_entries():
    x = jnp.array([[1.0, 2.0, 3.0], [0.5, -1.0, 4.0]])
    mask = jnp.array([[True, False, True], [False, False, False]])
    out = np.asarray(masked_softmax(x, mask, axis=-1))
    e = np.exp(np.array([1.0, 3.0]) - 3.0)
    np.testing.assert_allclose(out[0], [e[0] / e.sum(), 0.0, e[1] / e.sum()], rtol=1e-6)
    assert np.all(out[1] == 0)


@pytest.mark.usefixtures("unchecked")
@pytest.mark.parametrize(
    ("q_shape", "k_shape", "v_shape", "name"),
    [
        ((4, 2, 8), (5, 2, 8), (5, 2, 8), None),  # valid, unbatched
        ((4, 8), (5, 8), (5, 8), "q"),
        ((1, 4, 2, 8), (1, 5, 2, 4), (1, 5, 2, 4), "k"),
        ((1, 4, 2, 8), (1, 5, 2, 8), (1, 6, 2, 8), "v"),
        ((1, 4, 2, 8), (2, 5, 2, 8), (2, 5, 2, 8), "k"),
    ],
)
def test_attention_shape_errors_name_argument(q_shape, k_shape, v_shape, name):
    q, k, v = jnp.zeros(q_shape), jnp.zeros(k_shape), jnp.zeros(v_shape)
    for fn in (linear_attention, full_attention):
        if name is None:
            assert fn(q, k, v).shape == q_shape
        else:
            with pytest.raises(ValueError, match=rf"^{name} must have shape"):
                fn(q, k, v)


@pytest.mark.usefixtures("unchecked")
def test_attention_mask_shape_errors():
    q, k = jnp.zeros((2, 4, 2, 8)), jnp.zeros((2, 5, 2, 8))
    with pytest.raises(ValueError, match="q_mask must have shape"):
        linear_attention(q, k, k, q_mask=jnp.ones((2, 5), bool))
    with pytest.raises(ValueError, match="kv_mask must have shape"):
        full_attention(q, k, k, kv_mask=jnp.ones((5,), bool))


def _attention_loss(q, k, v, q_mask, kv_mask):
    lin = linear_attention(q, k, v, q_mask=q_mask, kv_mask=kv_mask)
    full = full_attention(q, k, v, q_mask=q_mask, kv_mask=kv_mask)
    return jnp.sum(lin**2) + jnp.sum(full**2)


# One static shape, so hypothesis varies values and masks without recompiling.
_attention_grad = jax.jit(jax.grad(_attention_loss, argnums=(0, 1, 2)))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.1, 5.0), p_keep=st.floats(0.0, 1.0))
def test_attention_gradients_finite(seed, scale, p_keep):
    rng = np.random.default_rng(seed)
    q, k, v = _qkv(rng, 1, 6, 5, 2, 4, scale=scale)
    kv_mask = rng.random((1, 5)) < p_keep
    q_mask = rng.random((1, 6)) < p_keep
    for g in _attention_grad(q, k, v, q_mask, kv_mask):
        assert np.all(np.isfinite(np.asarray(g)))


def _encoder_layer(sd, prefix, x, source, nhead):
    """LoFTR's encoder layer (SPEC 1.6) in jnp around our linear_attention, from PyTorch weights."""

    def linear(name, a):
        return a @ jnp.asarray(sd[f"{prefix}.{name}.weight"]).T

    def layer_norm(name, a):
        mean = a.mean(-1, keepdims=True)
        var = jnp.square(a - mean).mean(-1, keepdims=True)
        scale, bias = jnp.asarray(sd[f"{prefix}.{name}.weight"]), jnp.asarray(sd[f"{prefix}.{name}.bias"])
        return (a - mean) / jnp.sqrt(var + 1e-5) * scale + bias

    b, n, c = x.shape
    heads = (b, -1, nhead, c // nhead)
    q = linear("q_proj", x).reshape(heads)
    k = linear("k_proj", source).reshape(heads)
    v = linear("v_proj", source).reshape(heads)
    msg = linear("merge", linear_attention(q, k, v).reshape(b, n, c))
    msg = layer_norm("norm1", msg)
    msg = linear("mlp.2", jax.nn.relu(linear("mlp.0", jnp.concatenate([x, msg], -1))))
    return x + layer_norm("norm2", msg)


def test_linear_attention_in_loftr_layers_matches_fixture(parity_dir):
    """Layers 1 (cross) and 2 (self) of the small LoFTR from the stored previous-layer outputs."""
    z = np.load(parity_dir / "loftr_small_coarse.npz")
    w = np.load(parity_dir / "loftr_small_weights.npz")
    sd = {k[3:]: w[k] for k in w.files if k.startswith("sd/")}
    meta = json.loads(str(z["meta"]))["arrays"]
    nhead = 4  # loftr_small config: coarse.nhead

    def check(name, ours):
        ref = z[name]
        atol = max(1e-5 * float(np.abs(ref).max()), 10 * meta[name]["fp64_dev"])
        np.testing.assert_allclose(np.asarray(ours), ref, rtol=0, atol=atol, err_msg=name)

    f0, f1 = z["loftr_coarse.layers.0#0.0"], z["loftr_coarse.layers.0#1.0"]
    # Cross layer, sequential update (LoFTR): feat1 attends to the updated feat0.
    new0 = _encoder_layer(sd, "loftr_coarse.layers.1", f0, f1, nhead)
    check("loftr_coarse.layers.1#0.0", new0)
    check(
        "loftr_coarse.layers.1#1.0",
        _encoder_layer(sd, "loftr_coarse.layers.1", f1, z["loftr_coarse.layers.1#0.0"], nhead),
    )
    g0 = z["loftr_coarse.layers.1#0.0"]
    check("loftr_coarse.layers.2#0.0", _encoder_layer(sd, "loftr_coarse.layers.2", g0, g0, nhead))
