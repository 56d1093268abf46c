"""Fine windows and expectation against torch F.unfold, kornia's spatial_expectation2d and the fixtures."""

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onepose_jax.ops.fine import (
    fine_expectation,
    gather_windows,
    gather_windows_stacked,
    spatial_expectation,
    unfold_windows,
)


def _readme_atol(z, name):
    """README tolerance for a stored float array: max(1e-5 * max|ref|, 10 * fp64_dev)."""
    ref = z[name]
    dev = json.loads(str(z["meta"]))["arrays"][name]["fp64_dev"] or 0.0
    return max(1e-5 * float(np.abs(ref).max()), 10 * dev)


def _torch_unfold(feat_nhwc, window, stride):
    import torch

    x = torch.from_numpy(np.ascontiguousarray(feat_nhwc.transpose(0, 3, 1, 2)))
    u = torch.nn.functional.unfold(x, kernel_size=(window, window), stride=stride, padding=window // 2)
    n, c = x.shape[:2]
    # 'n (c ww) l -> n l ww c'
    return u.reshape(n, c, window * window, -1).permute(0, 3, 2, 1).numpy()


def _torch_expectation(heat):
    """kornia spatial_expectation2d plus the reference's std (SPEC 1.8), in torch."""
    import torch

    kornia = pytest.importorskip("kornia")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # kornia's deprecation notes for moved helpers
        h = torch.from_numpy(heat)
        coords = kornia.geometry.subpix.spatial_expectation2d(h[None], normalized_coordinates=True)[0]
        grid = kornia.geometry.create_meshgrid(heat.shape[1], heat.shape[2], True).reshape(1, -1, 2)
    var = torch.sum(grid**2 * h.reshape(h.shape[0], -1, 1), dim=1) - coords**2
    std = torch.sum(torch.sqrt(torch.clamp(var, min=1e-10)), -1)
    return coords.numpy(), std.numpy()


@pytest.mark.parametrize(
    ("b", "hc", "wc", "stride", "window", "c"),
    [(1, 4, 5, 4, 5, 3), (2, 3, 3, 2, 9, 2), (1, 6, 2, 4, 9, 4), (1, 2, 7, 3, 3, 1), (1, 3, 4, 1, 1, 2)],
)
def test_unfold_windows_matches_torch(b, hc, wc, stride, window, c):
    pytest.importorskip("torch")
    rng = np.random.default_rng(hc * wc + window)
    feat = rng.standard_normal((b, hc * stride, wc * stride, c)).astype(np.float32)
    ours = np.asarray(unfold_windows(feat, window, stride))
    assert ours.shape == (b, hc * wc, window * window, c)
    np.testing.assert_array_equal(ours, _torch_unfold(feat, window, stride))


@pytest.mark.parametrize(("name", "window"), [("onepose_small", 5), ("sfmloftr_small", 9)])
def test_windows_match_fixture(parity_dir, name, window):
    fine = np.load(parity_dir / f"{name}_backbone.npz")["backbone#0.1"].transpose(0, 2, 3, 1)  # NHWC
    stride = 4
    grid_w = fine.shape[2] // stride
    if name == "onepose_small":
        z = np.load(parity_dir / "onepose_small_match.npz")
        cases = [(0, z[f"{r}/data/j_ids"], z[f"{r}/fine_preprocess#0.1"]) for r in ("thr0.1", "thr0")]
    else:
        z = np.load(parity_dir / "sfmloftr_small_refine.npz")
        cases = [
            (0, z["refine/data/i_ids"], z["refine/fine_preprocess#0.0"]),
            (1, z["refine/data/j_ids"], z["refine/fine_preprocess#0.1"]),
        ]
    full = np.asarray(unfold_windows(fine, window, stride))
    for k, ids, ref in cases:
        ours = np.asarray(gather_windows(fine[k], jnp.asarray(ids, jnp.int32), grid_w, window, stride))
        np.testing.assert_array_equal(ours, ref)  # a copy: exact
        np.testing.assert_array_equal(full[k][ids], ref)


def _expec_cases(parity_dir):
    """(file, run, ref token [M, C], window tokens [M, WW, C]) for the three fixtures."""
    z = np.load(parity_dir / "onepose_small_match.npz")
    for run in ("thr0.1", "thr0"):
        yield z, run, z[f"{run}/loftr_fine#0.0"][:, 0], z[f"{run}/loftr_fine#0.1"]
    z = np.load(parity_dir / "loftr_small_match.npz")
    for run in ("thr0.2", "thr0"):
        f0 = z[f"{run}/loftr_fine#0.0"]
        yield z, run, f0[:, f0.shape[1] // 2], z[f"{run}/loftr_fine#0.1"]
    z = np.load(parity_dir / "sfmloftr_small_refine.npz")
    f0 = z["refine/loftr_fine#0.0"]
    yield z, "refine", f0[:, f0.shape[1] // 2], z["refine/loftr_fine#0.1"]


def test_expec_f_matches_fixture(parity_dir):
    fn = jax.jit(fine_expectation)
    for z, run, ref_tok, win in _expec_cases(parity_dir):
        name = f"{run}/data/expec_f"
        ours = np.asarray(fn(ref_tok, win))
        np.testing.assert_allclose(ours, z[name], rtol=0, atol=_readme_atol(z, name), err_msg=name)


@pytest.mark.parametrize(("m", "h", "w"), [(1, 5, 5), (7, 9, 9), (3, 4, 6), (2, 1, 3), (4, 8, 1)])
def test_spatial_expectation_matches_kornia(m, h, w):
    pytest.importorskip("torch")
    rng = np.random.default_rng(m * 100 + h * 10 + w)
    logits = rng.standard_normal((m, h * w)) * 3
    heat = np.exp(logits - logits.max(-1, keepdims=True))
    heat = (heat / heat.sum(-1, keepdims=True)).reshape(m, h, w).astype(np.float32)
    coords, std = (np.asarray(a) for a in spatial_expectation(heat))
    ref_coords, ref_std = _torch_expectation(heat)
    np.testing.assert_allclose(coords, ref_coords, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(std, ref_std, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("m", "ww", "c"), [(3, 25, 8), (5, 81, 16), (1, 9, 4)])
def test_fine_expectation_matches_torch(m, ww, c):
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(m + ww + c)
    f0 = rng.standard_normal((m, c)).astype(np.float32)
    f1 = rng.standard_normal((m, ww, c)).astype(np.float32)
    w = int(round(ww**0.5))
    sim = torch.einsum("mc,mrc->mr", torch.from_numpy(f0), torch.from_numpy(f1))
    heat = torch.softmax(sim / c**0.5, dim=1).view(-1, w, w).numpy()
    coords, std = _torch_expectation(heat)
    ours = np.asarray(fine_expectation(f0, f1))
    np.testing.assert_allclose(ours[:, :2], coords, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ours[:, 2], std, rtol=1e-5, atol=1e-6)


@pytest.mark.usefixtures("unchecked")
def test_fine_shape_errors():
    feat = jnp.zeros((8, 12, 3))
    with pytest.raises(ValueError, match="window must be a positive odd int"):
        unfold_windows(feat[None], 4, 4)
    with pytest.raises(ValueError, match="divisible by stride"):
        unfold_windows(jnp.zeros((1, 9, 12, 3)), 5, 4)
    with pytest.raises(ValueError, match=r"feat must have shape \[H, W, C\]"):
        gather_windows(feat[None], jnp.zeros(2, jnp.int32), 3, 5, 4)
    with pytest.raises(ValueError, match="grid_w must equal W // stride = 3"):
        gather_windows(feat, jnp.zeros(2, jnp.int32), 4, 5, 4)
    with pytest.raises(ValueError, match=r"cell_ids must have shape \[M\]"):
        gather_windows(feat, jnp.zeros((2, 1), jnp.int32), 3, 5, 4)
    with pytest.raises(ValueError, match=r"image_ids and cell_ids must both have shape \[M\]"):
        gather_windows_stacked(feat[None], jnp.zeros(3, jnp.int32), jnp.zeros(2, jnp.int32), 3, 5, 4)
    with pytest.raises(ValueError, match=r"feats must have shape \[N, H, W, C\]"):
        gather_windows_stacked(feat, jnp.zeros(2, jnp.int32), jnp.zeros(2, jnp.int32), 3, 5, 4)
    with pytest.raises(ValueError, match=r"heatmap must have shape \[M, H, W\]"):
        spatial_expectation(jnp.zeros((5, 5)))
    with pytest.raises(ValueError, match=r"feat_win must have shape \[M, WW, C\]"):
        fine_expectation(jnp.zeros((3, 8)), jnp.zeros((3, 25, 4)))
    with pytest.raises(ValueError, match="square window count"):
        fine_expectation(jnp.zeros((3, 8)), jnp.zeros((3, 24, 8)))


# Property tests at static shapes (one compile each); hypothesis varies values and cell ids.
_HC, _WC, _STRIDE, _WIN, _C, _M = 4, 5, 2, 5, 3, 6


@jax.jit
def _windows_both(feat, ids):
    return unfold_windows(feat, _WIN, _STRIDE)[ids], gather_windows(feat, ids, _WC, _WIN, _STRIDE)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), ids=st.lists(st.integers(0, _HC * _WC - 1), min_size=_M, max_size=_M))
def test_gather_equals_unfold_at_cells(seed, ids):
    feat = np.random.default_rng(seed).standard_normal((_HC * _STRIDE, _WC * _STRIDE, _C)).astype(np.float32)
    full, picked = _windows_both(feat, jnp.asarray(ids, jnp.int32))
    np.testing.assert_array_equal(np.asarray(full), np.asarray(picked))


@jax.jit
def _expec_and_grad(f0, f1):
    out = fine_expectation(f0, f1)
    grads = jax.grad(lambda a, b: jnp.sum(fine_expectation(a, b) ** 2), argnums=(0, 1))(f0, f1)
    return out, grads


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.0, 30.0))
def test_expectation_properties(seed, scale):
    rng = np.random.default_rng(seed)
    f0 = (rng.standard_normal((_M, 8)) * scale).astype(np.float32)
    f1 = (rng.standard_normal((_M, 25, 8)) * scale).astype(np.float32)
    out, grads = _expec_and_grad(f0, f1)
    out = np.asarray(out)
    # A convex combination of grid values in [-1, 1] (up to float32 rounding of the weights' sum).
    assert np.all(np.abs(out[:, :2]) <= 1 + 1e-6)
    assert np.all(out[:, 2] >= 0)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))


def test_gather_windows_clamps_padding_ids():
    feat = np.random.default_rng(0).standard_normal((8, 12, 2)).astype(np.float32)
    full = np.asarray(unfold_windows(feat, 3, 4))
    out = np.asarray(gather_windows(feat, jnp.array([-1, 6, 99], jnp.int32), 3, 3, 4))
    np.testing.assert_array_equal(out, full[[0, 5, 5]])


def test_stacked_gather_reads_each_rows_own_image():
    """gather_windows_stacked: row m is image image_ids[m]'s window at cell_ids[m], exactly as gather_windows
    on that image alone (a mixed-up image index or a shared padding would show); ids are clamped as there."""
    rng = np.random.default_rng(1)
    feats = rng.standard_normal((3, _HC * _STRIDE, _WC * _STRIDE, _C)).astype(np.float32)
    img = rng.integers(0, 3, 40).astype(np.int32)
    ids = rng.integers(-2, _HC * _WC + 2, 40).astype(np.int32)
    out = np.asarray(gather_windows_stacked(feats, img, ids, _WC, _WIN, _STRIDE))
    for n in range(3):
        alone = np.asarray(gather_windows(feats[n], ids[img == n], _WC, _WIN, _STRIDE))
        np.testing.assert_array_equal(out[img == n], alone)
