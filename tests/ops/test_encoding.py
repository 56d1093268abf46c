"""Sine PE, 3D keypoint normalisation and channel instance norm against torch and the parity fixtures."""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onepose_jax.ops.encoding import instance_norm_channels, normalize_keypoints_3d, sine_position_encoding


def _torch_pe(d_model, h, w, temp_bug_fix):
    """The reference's PositionEncodingSine table (SPEC 1.4), rebuilt in torch at max shape (h, w)."""
    import torch

    pe = torch.zeros((d_model, h, w))
    y = torch.ones((h, w)).cumsum(0).float().unsqueeze(0)
    x = torch.ones((h, w)).cumsum(1).float().unsqueeze(0)
    if temp_bug_fix:
        div = torch.exp(torch.arange(0, d_model // 2, 2).float() * (-math.log(10000.0) / (d_model // 2)))
    else:
        div = torch.exp(torch.arange(0, d_model // 2, 2).float() * (-math.log(10000.0) / d_model // 2))
    div = div[:, None, None]
    pe[0::4] = torch.sin(x * div)
    pe[1::4] = torch.cos(x * div)
    pe[2::4] = torch.sin(y * div)
    pe[3::4] = torch.cos(y * div)
    return pe.permute(1, 2, 0).numpy()


@pytest.mark.parametrize(
    ("name", "temp_bug_fix"),
    [("loftr_small", True), ("onepose_small", False), ("sfmloftr_small", False)],
)
def test_pe_matches_fixture(parity_dir, name, temp_bug_fix):
    ref = np.load(parity_dir / f"{name}_backbone.npz")["buffer/pe"][0].transpose(1, 2, 0)
    h, w, c = ref.shape
    ours = np.asarray(sine_position_encoding(c, h, w, temp_bug_fix=temp_bug_fix))
    assert ours.shape == ref.shape and ours.dtype == np.float32
    # float32 sin/cos of the same float32 arguments: a few ulp of values in [-1, 1].
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-6)
    # The wrong variant is far off, so the test tells the two apart.
    other = np.asarray(sine_position_encoding(c, h, w, temp_bug_fix=not temp_bug_fix))
    assert np.abs(other - ref).max() > 0.1


@pytest.mark.parametrize("temp_bug_fix", [True, False])
@pytest.mark.parametrize(("d_model", "h", "w"), [(8, 3, 5), (32, 17, 9), (128, 12, 40), (256, 64, 64)])
def test_pe_matches_torch(d_model, h, w, temp_bug_fix):
    pytest.importorskip("torch")
    ours = np.asarray(sine_position_encoding(d_model, h, w, temp_bug_fix=temp_bug_fix))
    # README tolerance atol = 1e-5 * max|ref| (max|ref| = 1): torch's float32 exp is off by an ulp for a few
    # div_term entries, which the products with positions up to 64 carry to ~2e-6.
    np.testing.assert_allclose(ours, _torch_pe(d_model, h, w, temp_bug_fix), rtol=0, atol=1e-5)


def test_pe_crop_equals_prefix_and_channel_layout():
    big = np.asarray(sine_position_encoding(16, 10, 12, temp_bug_fix=False))
    small = np.asarray(sine_position_encoding(16, 4, 7, temp_bug_fix=False))
    np.testing.assert_array_equal(big[:4, :7], small)
    # Buggy divisor: d_k = exp(-2k); 1-based positions; channel 4k+2 = sin(y d_k) with y = row + 1.
    row, col, k = 3, 5, 1
    np.testing.assert_allclose(big[row, col, 4 * k + 2], np.sin((row + 1) * np.exp(-2.0 * k)), atol=1e-6)
    np.testing.assert_allclose(big[row, col, 4 * k + 1], np.cos((col + 1) * np.exp(-2.0 * k)), atol=1e-6)


def test_pe_bad_sizes():
    with pytest.raises(ValueError, match="d_model must be a positive multiple of 4"):
        sine_position_encoding(30, 4, 4, temp_bug_fix=True)
    with pytest.raises(ValueError, match="h and w must be positive"):
        sine_position_encoding(32, 0, 4, temp_bug_fix=True)


def _torch_normalize_3d(kpts):
    """SPEC 1.5 in torch: batch element 0's extents scale every element, per-element centre."""
    import torch

    k = torch.from_numpy(kpts)
    ext = k[0].max(dim=0).values - k[0].min(dim=0).values
    center = k.mean(dim=-2)
    return ((k - center[:, None, :]) / (ext.max() * 0.6)).numpy()


def test_normalize_keypoints_3d_matches_fixture(parity_dir):
    z = np.load(parity_dir / "onepose_small_coarse.npz")
    kpts = np.load(parity_dir / "onepose_small_backbone.npz")["input/keypoints3d"]
    ref = z["aux/kpts3d_normalized"]
    ours = np.asarray(normalize_keypoints_3d(kpts))
    np.testing.assert_allclose(ours, ref, rtol=1e-4, atol=1e-5 * np.abs(ref).max())


@pytest.mark.parametrize(("b", "n"), [(1, 2), (1, 17), (3, 40), (4, 5)])
def test_normalize_keypoints_3d_matches_torch(b, n):
    pytest.importorskip("torch")
    rng = np.random.default_rng(b * 100 + n)
    kpts = rng.standard_normal((b, n, 3)) * rng.uniform(0.1, 3, (b, 1, 3)) + rng.standard_normal((b, 1, 3))
    kpts = kpts.astype(np.float32)
    ours = np.asarray(normalize_keypoints_3d(kpts))
    ref = _torch_normalize_3d(kpts)
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-6)


_N_PAD = 16
_normalize_jit = jax.jit(normalize_keypoints_3d)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_real=st.integers(2, _N_PAD))
def test_normalize_keypoints_3d_padding_invariant(seed, n_real):
    """Padded points (any values) change nothing for the real ones; one static shape, one compile."""
    rng = np.random.default_rng(seed)
    real = rng.standard_normal((2, n_real, 3))
    valid = np.zeros((2, _N_PAD), bool)
    valid[:, :n_real] = True
    kpts = (rng.standard_normal((2, _N_PAD, 3)) * 100).astype(np.float32)
    kpts[:, :n_real] = real
    out = np.asarray(_normalize_jit(kpts, valid))[:, :n_real]
    # Independent float64 formula on the real points only (SPEC 1.5).
    r64 = kpts[:, :n_real].astype(np.float64)
    ext = r64[0].max(0) - r64[0].min(0)
    ref = (r64 - r64.mean(1, keepdims=True)) / (0.6 * ext.max())
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)


@pytest.mark.usefixtures("unchecked")
def test_normalize_keypoints_3d_shape_errors():
    with pytest.raises(ValueError, match=r"kpts must have shape \[B, N, 3\]"):
        normalize_keypoints_3d(jnp.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"valid must have shape \[B, N\]"):
        normalize_keypoints_3d(jnp.zeros((2, 5, 3)), jnp.ones((2, 4), bool))


@pytest.mark.parametrize(("b", "n", "c"), [(1, 7, 16), (2, 300, 32), (3, 1, 64)])
def test_instance_norm_channels_matches_torch_instancenorm1d_quirk(b, n, c):
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(b + n + c)
    x = (rng.standard_normal((b, n, c)) * 3 + 1).astype(np.float32)
    # The reference applies InstanceNorm1d(C) to [B, N, C]: torch normalises each row over C (SPEC 1.5).
    norm = torch.nn.InstanceNorm1d(c)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch warns that N != num_features, which is the quirk itself
        ref = norm(torch.from_numpy(x)).numpy()
    ours = np.asarray(jax.jit(instance_norm_channels)(x))
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)
