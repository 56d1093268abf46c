"""Focal and fine losses: hand-computed values, a numpy re-implementation of the reference, masks, gradients."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onepose_jax.ops.losses import (
    LOFTR_DENSE_FOCAL,
    LOFTR_SPARSE_FOCAL,
    ONEPOSE_PLUS_FOCAL,
    fine_l2_loss,
    fine_l2_with_std_loss,
    focal_loss,
)


def _np_focal(conf, gt, alpha, gamma, pos_w=1.0, neg_w=1.0, neg_alpha=None, weight=None):
    """SPEC 3 / OnePose++ losses.py written the reference's way: boolean gathers, then means."""
    c = np.clip(conf.astype(np.float64), 1e-6, 1 - 1e-6)
    a_neg = 1 - alpha if neg_alpha is None else neg_alpha
    lp = -alpha * (1 - c[gt == 1]) ** gamma * np.log(c[gt == 1])
    ln = -a_neg * c[gt == 0] ** gamma * np.log(1 - c[gt == 0])
    if weight is not None:
        lp, ln = lp * weight[gt == 1], ln * weight[gt == 0]
    if lp.size == 0:
        return neg_w * ln.mean()
    if ln.size == 0:
        return pos_w * lp.mean()
    return pos_w * lp.mean() + neg_w * ln.mean()


def _np_fine_std(expec_f, gt, thr=1.0):
    """LoFTR `_compute_fine_loss_l2_std` on numpy (training-mode corner case left out: tested separately)."""
    correct = np.abs(gt).max(-1) < thr
    inv = 1 / np.maximum(expec_f[:, 2], 1e-10)
    w = inv / inv.mean()
    return ((((gt - expec_f[:, :2]) ** 2).sum(-1)) * w)[correct].mean()


def test_focal_hand_computed():
    conf = jnp.array([[0.9, 0.2], [0.1, 0.6]])
    gt = jnp.array([[1, 0], [0, 1]])
    pos = (-0.25 * 0.1**2 * math.log(0.9) - 0.25 * 0.4**2 * math.log(0.6)) / 2
    neg = (-0.75 * 0.2**2 * math.log(0.8) - 0.75 * 0.1**2 * math.log(0.9)) / 2
    assert float(focal_loss(conf, gt, alpha=0.25, gamma=2.0)) == pytest.approx(pos + neg, rel=1e-6)
    assert float(
        focal_loss(conf, gt, alpha=0.25, gamma=2.0, pos_weight=2.0, neg_weight=0.5)
    ) == pytest.approx(2 * pos + 0.5 * neg, rel=1e-6)
    # LoFTR presets: dense weights negatives by alpha, sparse drops them.
    neg_loftr = neg * 0.25 / 0.75
    dense = focal_loss(conf, gt, **dataclasses.asdict(LOFTR_DENSE_FOCAL))
    assert float(dense) == pytest.approx(pos + neg_loftr, rel=1e-6)
    assert float(focal_loss(conf, gt, **dataclasses.asdict(LOFTR_SPARSE_FOCAL))) == pytest.approx(
        pos, rel=1e-6
    )


def test_focal_clamps_extremes():
    conf = jnp.array([[0.0, 1.0], [1.0, 0.0]])
    gt = jnp.array([[1, 1], [0, 0]])
    lo = float(np.float32(1e-6))
    hi = float(np.float32(1 - 1e-6))  # float32 rounds the upper clamp: 1 - hi is not exactly 1e-6
    big_pos = -0.5 * (1 - lo) ** 2 * math.log(lo)  # conf 0 labelled 1
    big_neg = -0.5 * hi**2 * math.log(1 - hi)  # conf 1 labelled 0
    expected = big_pos / 2 + big_neg / 2  # the other two terms are ~1e-12
    loss = float(focal_loss(conf, gt, alpha=0.5, gamma=2.0))
    assert np.isfinite(loss) and loss == pytest.approx(expected, rel=1e-4)


@pytest.mark.parametrize("seed", range(4))
def test_focal_matches_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    l0, l1 = rng.integers(1, 40, size=2)
    conf = rng.uniform(0, 1, (l0, l1)).astype(np.float32)
    gt = (rng.uniform(size=(l0, l1)) < 0.1).astype(np.int16)
    weight = (rng.uniform(size=(l0, l1)) < 0.8).astype(np.float32) if seed % 2 else None
    for cfg in (ONEPOSE_PLUS_FOCAL, LOFTR_DENSE_FOCAL, dataclasses.replace(ONEPOSE_PLUS_FOCAL, gamma=1.5)):
        kw = dataclasses.asdict(cfg)
        ref = _np_focal(conf, gt, cfg.alpha, cfg.gamma, cfg.pos_weight, cfg.neg_weight, cfg.neg_alpha, weight)
        got = focal_loss(
            jnp.asarray(conf), jnp.asarray(gt), weight=None if weight is None else jnp.asarray(weight), **kw
        )
        np.testing.assert_allclose(float(got), ref, rtol=2e-5)


def test_focal_batched_pools_all_entries():
    rng = np.random.default_rng(5)
    conf = rng.uniform(size=(3, 6, 7)).astype(np.float32)
    gt = (rng.uniform(size=(3, 6, 7)) < 0.2).astype(np.int32)
    ref = _np_focal(conf, gt, 0.5, 2.0)
    np.testing.assert_allclose(float(focal_loss(jnp.asarray(conf), jnp.asarray(gt))), ref, rtol=2e-5)


def test_focal_no_positive_and_empty():
    rng = np.random.default_rng(6)
    conf = jnp.asarray(rng.uniform(size=(5, 4)), jnp.float32)
    none = jnp.zeros((5, 4), jnp.int32)
    loss = focal_loss(conf, none, alpha=0.25, gamma=2.0, pos_weight=3.0)
    ref = _np_focal(np.asarray(conf), np.asarray(none), 0.25, 2.0)  # = neg_weight * mean(L_neg)
    np.testing.assert_allclose(float(loss), ref, rtol=1e-5)
    grad = jax.grad(lambda c: focal_loss(c, none))(conf)
    assert np.all(np.isfinite(np.asarray(grad)))
    nothing = focal_loss(conf, none, valid0=jnp.zeros((5,), bool))
    assert float(nothing) == 0.0
    assert np.all(
        np.asarray(jax.grad(lambda c: focal_loss(c, none, valid0=jnp.zeros((5,), bool)))(conf)) == 0
    )


def test_focal_masking_invariance():
    """Padded rows/cols (even NaN) change neither the loss nor the gradient of the real entries."""
    rng = np.random.default_rng(7)
    conf = rng.uniform(size=(6, 9)).astype(np.float32)
    gt = (rng.uniform(size=(6, 9)) < 0.15).astype(np.int32)
    conf_pad = np.full((10, 12), np.nan, np.float32)
    conf_pad[:6, :9] = conf
    gt_pad = np.ones((10, 12), np.int32)  # padded GT set to 1 everywhere: must still be ignored
    gt_pad[:6, :9] = gt
    v0, v1 = np.arange(10) < 6, np.arange(12) < 9

    def f_real(c):
        return focal_loss(c, jnp.asarray(gt))

    def f_pad(c):
        return focal_loss(c, jnp.asarray(gt_pad), valid0=jnp.asarray(v0), valid1=jnp.asarray(v1))

    np.testing.assert_allclose(
        float(f_pad(jnp.asarray(conf_pad))), float(f_real(jnp.asarray(conf))), rtol=1e-6
    )
    g_pad = np.asarray(jax.grad(f_pad)(jnp.asarray(conf_pad)))
    g_real = np.asarray(jax.grad(f_real)(jnp.asarray(conf)))
    np.testing.assert_allclose(g_pad[:6, :9], g_real, rtol=1e-6, atol=1e-12)
    assert np.all(g_pad[6:] == 0) and np.all(g_pad[:, 9:] == 0)


@settings(max_examples=30, deadline=None)
@given(
    st.lists(st.sampled_from([0.0, 1e-9, 1e-6, 0.3, 0.5, 1 - 1e-7, 1.0]), min_size=12, max_size=12),
    st.lists(st.sampled_from([0, 1]), min_size=12, max_size=12),
    st.sampled_from([0.25, 0.5]),
)
def test_focal_gradients_finite(values, labels, alpha):
    conf = jnp.asarray(values, jnp.float32).reshape(3, 4)
    gt = jnp.asarray(labels).reshape(3, 4)
    loss, grad = _focal_value_and_grad(conf, gt, alpha)
    assert np.isfinite(float(loss)) and np.all(np.isfinite(np.asarray(grad)))


@jax.jit
def _focal_value_and_grad(conf, gt, alpha):
    return jax.value_and_grad(lambda c: focal_loss(c, gt, alpha=alpha, gamma=2.0))(conf)


@pytest.mark.usefixtures("unchecked")
def test_focal_shape_errors():
    with pytest.raises(ValueError, match="conf_gt must have the shape"):
        focal_loss(jnp.ones((3, 4)), jnp.ones((3, 5)))
    with pytest.raises(ValueError, match=r"valid1 must have shape \(4,\)"):
        focal_loss(jnp.ones((3, 4)), jnp.ones((3, 4)), valid1=jnp.ones((3,), bool))


def test_fine_l2_with_std_hand_computed():
    expec_f = jnp.array([[0.1, 0.2, 0.5], [0.0, -0.3, 1.0], [0.4, 0.4, 0.25]])
    gt = jnp.array([[0.2, 0.0], [0.5, 0.5], [1.2, 0.0]])  # third is outside the window
    inv = np.array([2.0, 1.0, 4.0])
    w = inv / inv.mean()  # mean over all 3, not just the two correct ones
    l2 = np.array([0.1**2 + 0.2**2, 0.5**2 + 0.8**2])
    assert float(fine_l2_with_std_loss(expec_f, gt)) == pytest.approx(float(np.mean(w[:2] * l2)), rel=1e-6)
    assert float(fine_l2_loss(expec_f, gt)) == pytest.approx(float(np.mean(l2)), rel=1e-6)
    assert float(fine_l2_loss(expec_f[:, :2], gt)) == pytest.approx(float(np.mean(l2)), rel=1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_fine_l2_with_std_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(2, 60))
    expec_f = np.concatenate([rng.uniform(-1, 1, (m, 2)), rng.uniform(0.01, 2, (m, 1))], -1).astype(
        np.float32
    )
    gt = rng.uniform(-1.3, 1.3, (m, 2)).astype(np.float32)
    gt[0] = 0.0  # at least one correct
    ref = _np_fine_std(expec_f.astype(np.float64), gt.astype(np.float64))
    np.testing.assert_allclose(
        float(fine_l2_with_std_loss(jnp.asarray(expec_f), jnp.asarray(gt))), ref, rtol=2e-5
    )
    # padded to a bucket with NaN rows: same value, and the padded rows get zero gradient
    pad = 64 - m
    ef_pad = jnp.asarray(np.concatenate([expec_f, np.full((pad, 3), np.nan, np.float32)]))
    gt_pad = jnp.asarray(np.concatenate([gt, np.full((pad, 2), np.nan, np.float32)]))
    valid = jnp.arange(64) < m
    np.testing.assert_allclose(float(fine_l2_with_std_loss(ef_pad, gt_pad, valid)), ref, rtol=2e-5)
    grad = np.asarray(jax.grad(lambda e: fine_l2_with_std_loss(e, gt_pad, valid))(ef_pad))
    assert np.all(np.isfinite(grad)) and np.all(grad[m:] == 0)


def test_fine_std_weight_is_detached():
    expec_f = jnp.array([[0.1, 0.2, 0.5], [0.0, -0.3, 1.0]])
    gt = jnp.array([[0.2, 0.0], [0.5, 0.5]])
    grad = np.asarray(jax.grad(fine_l2_with_std_loss)(expec_f, gt))
    assert np.all(grad[:, 2] == 0) and np.all(grad[:, :2] != 0)


@pytest.mark.parametrize("loss_fn", [fine_l2_with_std_loss, fine_l2_loss])
def test_fine_nothing_valid_is_zero_without_nan(loss_fn):
    expec_f = jnp.array([[0.1, 0.2, 0.0], [np.nan, 0.3, 1.0]])
    gt_out = jnp.array([[1.0, 0.0], [0.0, -1.5]])  # |gt|_inf >= 1: none correct
    for valid in (None, jnp.array([True, False])):
        ef = expec_f if valid is not None else expec_f.at[1, 0].set(0.0)
        loss, grad = jax.value_and_grad(loss_fn)(ef, gt_out, valid)
        assert float(loss) == 0.0 and np.all(np.asarray(grad) == 0)
    loss, grad = jax.value_and_grad(loss_fn)(expec_f, jnp.zeros((2, 2)), jnp.zeros((2,), bool))
    assert float(loss) == 0.0 and np.all(np.asarray(grad) == 0)


@settings(max_examples=25, deadline=None)
@given(
    st.lists(st.floats(-2, 2), min_size=8, max_size=8),
    st.lists(st.sampled_from([0.0, 1e-12, 1e-3, 0.5, 3.0]), min_size=4, max_size=4),
    st.lists(st.booleans(), min_size=4, max_size=4),
)
def test_fine_gradients_finite(xy, std, valid):
    expec_f = jnp.concatenate(
        [jnp.asarray(xy, jnp.float32).reshape(4, 2), jnp.asarray(std, jnp.float32)[:, None]], -1
    )
    gt = jnp.asarray(xy[::-1], jnp.float32).reshape(4, 2) * 0.5
    loss, grad = _fine_value_and_grad(expec_f, gt, jnp.asarray(valid))
    assert np.isfinite(float(loss)) and np.all(np.isfinite(np.asarray(grad)))


@jax.jit
def _fine_value_and_grad(expec_f, gt, valid):
    return jax.value_and_grad(fine_l2_with_std_loss)(expec_f, gt, valid)


@pytest.mark.usefixtures("unchecked")
def test_fine_shape_errors():
    with pytest.raises(ValueError, match="expec_f must have shape"):
        fine_l2_with_std_loss(jnp.ones((4, 2)), jnp.ones((4, 2)))
    with pytest.raises(ValueError, match="expec_f_gt must have shape"):
        fine_l2_loss(jnp.ones((4, 2)), jnp.ones((4, 3)))
    with pytest.raises(ValueError, match="valid must have shape"):
        fine_l2_loss(jnp.ones((4, 2)), jnp.ones((4, 2)), jnp.ones((3,), bool))
