"""Coarse matching against torch code written from SPEC 1.7, the parity fixtures, and property tests."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from onepose_jax.ops.attention import masked_softmax
from onepose_jax.ops.matching import (
    Matches,
    _row_matches,
    border_mask,
    dual_softmax,
    dual_softmax_matches,
    extract_matches,
    mutual_matches,
    mutual_nearest,
    similarity,
)

from ..nets._load import dual_softmax_rel_tol

# name -> (coarse grid (h, w), temperature, run thresholds, border on rows side, top_left_only)
FIXTURES = {
    "loftr_small": ((30, 40), 0.1, {"thr0.2": 0.2, "thr0": 0.0}, True, False),
    "onepose_small": ((32, 32), 0.08 + 1e-4, {"thr0.1": 0.1, "thr0": 0.0}, False, True),
    "sfmloftr_small": ((32, 32), 0.1, {"coarse_thr0.2": 0.2, "coarse_thr0": 0.0}, True, False),
}


def _torch_conf(f0, f1, temperature, mask0=None, mask1=None):
    """LoFTR's dual softmax (masked_fill with -1e9), batch-first."""
    import torch

    f0, f1 = torch.from_numpy(f0), torch.from_numpy(f1)
    f0, f1 = f0 / f0.shape[-1] ** 0.5, f1 / f1.shape[-1] ** 0.5
    sim = torch.einsum("nlc,nsc->nls", f0, f1) / temperature
    if mask0 is not None:
        m = torch.from_numpy(mask0)[..., None] & torch.from_numpy(mask1)[:, None]
        sim = sim.masked_fill(~m, -1e9)
    return (torch.softmax(sim, 1) * torch.softmax(sim, 2)).numpy()


def _torch_matches(conf, thr, valid0, valid1):
    """Threshold, side masks, MNN by equality, then torch.where order (SPEC 1.7)."""
    import torch

    c = torch.from_numpy(np.array(conf))
    mask = c > thr
    mask = mask & torch.from_numpy(valid0)[:, :, None] & torch.from_numpy(valid1)[:, None, :]
    mask = mask & (c == c.max(dim=2, keepdim=True)[0]) & (c == c.max(dim=1, keepdim=True)[0])
    mask_v, all_j = mask.max(dim=2)
    b_ids, i_ids = torch.where(mask_v)
    j_ids = all_j[b_ids, i_ids]
    return i_ids.numpy(), j_ids.numpy(), c[b_ids, i_ids, j_ids].numpy()


@pytest.mark.parametrize(("n", "l", "s", "c"), [(1, 5, 7, 4), (2, 33, 20, 16), (3, 1, 9, 8), (1, 64, 48, 32)])
def test_dual_softmax_matches_torch(n, l, s, c):  # noqa: E741
    pytest.importorskip("torch")
    rng = np.random.default_rng(n * 1000 + l + s + c)
    f0 = (rng.standard_normal((n, l, c)) * 3).astype(np.float32)
    f1 = (rng.standard_normal((n, s, c)) * 3).astype(np.float32)
    mask0 = rng.random((n, l)) < 0.8
    mask1 = rng.random((n, s)) < 0.8
    mask0[:, 0] = mask1[:, 0] = True
    for temp in (0.1, 0.08 + 1e-4):
        conf = jax.jit(lambda a, b, t=temp: dual_softmax(similarity(a, b, t)))(f0, f1)
        np.testing.assert_allclose(np.asarray(conf), _torch_conf(f0, f1, temp), rtol=1e-5, atol=1e-6)
        masked = jax.jit(lambda a, b, m0, m1, t=temp: dual_softmax(similarity(a, b, t), m0, m1))
        masked = np.asarray(masked(f0, f1, mask0, mask1))
        ref = _torch_conf(f0, f1, temp, mask0, mask1)
        real = mask0[:, :, None] & mask1[:, None, :]
        one_side = mask0[:, :, None] ^ mask1[:, None, :]
        np.testing.assert_allclose(masked[real], ref[real], rtol=1e-5, atol=1e-6)
        # The reference's -1e9 fill also gives 0 where one side is masked; where both are, it leaves a
        # uniform 1/(L*S), which we set to 0 (padding stays exactly out of the result).
        assert np.all(ref[one_side] == 0) and np.all(masked[~real] == 0)


@pytest.mark.parametrize("name", list(FIXTURES))
def test_conf_matrix_from_stored_coarse_features(parity_dir, name):
    (h, w), temperature, _, _, _ = FIXTURES[name]
    z = np.load(parity_dir / f"{name}_coarse.npz")
    ref = np.load(parity_dir / f"{name}_match.npz")["data/conf_matrix"]
    # loftr_coarse#0.0 is (feat0 | desc3d), #0.1 is (feat1 | desc2d): the rows and columns of conf.
    f0, f1 = z["loftr_coarse#0.0"], z["loftr_coarse#0.1"]
    conf = np.asarray(jax.jit(lambda a, b: dual_softmax(similarity(a, b, temperature)))(f0, f1))
    assert conf.shape == ref.shape
    np.testing.assert_allclose(conf, ref, rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", list(FIXTURES))
def test_matches_from_stored_conf(parity_dir, name):
    (h, w), _, runs, border_rows, top_left_only = FIXTURES[name]
    z = np.load(parity_dir / f"{name}_match.npz")
    conf = z["data/conf_matrix"][0]
    valid1 = border_mask(h, w, 2, top_left_only=top_left_only)
    # The matcher's rows are 3D points, never border-masked; LoFTR masks both images' grids.
    valid0 = border_mask(h, w, 2) if border_rows else None
    fn = jax.jit(lambda c, t: extract_matches(mutual_nearest(c, t, valid0, valid1), c, 128))
    for run, thr in runs.items():
        m = fn(conf, thr)
        num = int(m.num)
        assert num == len(z[f"{run}/data/i_ids"])
        np.testing.assert_array_equal(np.asarray(m.i_ids[:num]), z[f"{run}/data/i_ids"])
        np.testing.assert_array_equal(np.asarray(m.j_ids[:num]), z[f"{run}/data/j_ids"])
        np.testing.assert_array_equal(np.asarray(m.mconf[:num]), z[f"{run}/data/mconf"])
        assert np.all(np.asarray(m.valid[:num])) and not np.any(np.asarray(m.valid[num:]))


def test_border_mask_variants():
    full = np.asarray(border_mask(6, 7, 2)).reshape(6, 7)
    assert full[2:4, 2:5].all() and full.sum() == 2 * 3
    tl = np.asarray(border_mask(6, 7, 2, top_left_only=True)).reshape(6, 7)
    assert tl[2:, 2:].all() and not tl[:2].any() and not tl[:, :2].any()
    assert np.asarray(border_mask(3, 4, 0)).all()
    with pytest.raises(ValueError, match="h and w must be positive"):
        border_mask(0, 3, 1)


@pytest.mark.parametrize(("l", "s"), [(6, 9), (17, 11), (30, 40)])
def test_matches_match_torch_random(l, s):  # noqa: E741
    pytest.importorskip("torch")
    rng = np.random.default_rng(l * s)
    # Distinct values at the few dominant logits give MNN pairs; ties are impossible at float32 for these.
    f0 = rng.standard_normal((1, l, 8)).astype(np.float32)
    f1 = np.concatenate([f0[:, : s // 2], rng.standard_normal((1, s - s // 2, 8))], axis=1).astype(np.float32)
    conf = np.asarray(dual_softmax(similarity(f0, f1, 0.1)))
    valid0 = rng.random((1, l)) < 0.8
    valid1 = rng.random((1, s)) < 0.8
    fn = jax.jit(lambda c, t: extract_matches(mutual_nearest(c, t, valid0, valid1)[0], c[0], 8))
    for thr in (0.0, 0.05, 0.3):
        i_ref, j_ref, c_ref = _torch_matches(conf, thr, valid0, valid1)
        m = fn(conf, thr)
        k = min(len(i_ref), 8)
        assert int(m.num) == len(i_ref)
        np.testing.assert_array_equal(np.asarray(m.i_ids[:k]), i_ref[:k])
        np.testing.assert_array_equal(np.asarray(m.j_ids[:k]), j_ref[:k])
        np.testing.assert_array_equal(np.asarray(m.mconf[:k]), c_ref[:k])
        assert np.all(np.asarray(m.i_ids[k:]) == 0) and np.all(np.asarray(m.mconf[k:]) == 0)


def test_extract_matches_truncation_and_vmap():
    mask = np.zeros((2, 6, 5), bool)
    mask[0, [1, 2, 4, 5], [0, 3, 1, 2]] = True
    mask[1, 3, 4] = True
    conf = np.linspace(0.1, 0.9, 60, dtype=np.float32).reshape(2, 6, 5)
    m = jax.vmap(lambda a, b: extract_matches(a, b, 3))(mask, conf)
    assert isinstance(m, Matches)
    np.testing.assert_array_equal(np.asarray(m.num), [4, 1])
    np.testing.assert_array_equal(np.asarray(m.i_ids), [[1, 2, 4], [3, 0, 0]])
    np.testing.assert_array_equal(np.asarray(m.j_ids), [[0, 3, 1], [4, 0, 0]])
    np.testing.assert_array_equal(np.asarray(m.valid), [[True] * 3, [True, False, False]])
    np.testing.assert_array_equal(np.asarray(m.mconf[0]), conf[0, [1, 2, 4], [0, 3, 1]])
    assert m.i_ids.dtype == jnp.int32 and m.num.dtype == jnp.int32


@pytest.mark.usefixtures("unchecked")
def test_matching_shape_errors():
    with pytest.raises(ValueError, match=r"feat1 must have shape \[\*B, S, C\]"):
        similarity(jnp.zeros((1, 4, 8)), jnp.zeros((1, 5, 6)), 0.1)
    with pytest.raises(ValueError, match="mask1 must have shape"):
        dual_softmax(jnp.zeros((1, 4, 5)), jnp.ones((1, 4), bool), jnp.ones((1, 4), bool))
    with pytest.raises(ValueError, match="valid0 must have shape"):
        mutual_nearest(jnp.zeros((4, 5)), 0.1, jnp.ones((5,), bool))
    with pytest.raises(ValueError, match=r"mask must have shape \[L, S\]"):
        extract_matches(jnp.zeros((1, 4, 5), bool), jnp.zeros((1, 4, 5)), 3)
    with pytest.raises(ValueError, match="conf must have shape"):
        extract_matches(jnp.zeros((4, 5), bool), jnp.zeros((4, 6)), 3)
    with pytest.raises(ValueError, match="max_matches must be a positive int"):
        extract_matches(jnp.zeros((4, 5), bool), jnp.zeros((4, 5)), 0)


# Property tests at one static shape (one compile); hypothesis varies values, masks and thresholds.
L, S = 7, 9


@jax.jit
def _conf_and_grad(sim, mask0, mask1):
    conf = dual_softmax(sim, mask0, mask1)
    grad = jax.grad(lambda x: jnp.sum(dual_softmax(x, mask0, mask1) ** 2))(sim)
    # The two factors, from the same masked softmax dual_softmax uses.
    block = mask0[:, None] & mask1[None, :]
    factors = (masked_softmax(sim, block, axis=-2), masked_softmax(sim, block, axis=-1))
    return conf, grad, factors


_sim = st.integers(0, 2**31 - 1).map(
    lambda seed: (np.random.default_rng(seed).standard_normal((L, S)) * 10).astype(np.float32)
)
_mask = st.lists(st.booleans(), min_size=L + S, max_size=L + S).map(np.array)


@settings(max_examples=40, deadline=None)
@given(sim=_sim, m=_mask)
def test_dual_softmax_properties(sim, m):
    mask0, mask1 = m[:L], m[L:]
    conf, grad, (over_l, over_s) = _conf_and_grad(sim, mask0, mask1)
    conf, over_l, over_s = np.asarray(conf), np.asarray(over_l), np.asarray(over_s)
    assert np.all(conf >= 0) and np.all(conf <= 1)
    assert np.all(np.isfinite(np.asarray(grad)))
    # Masked rows and columns are exactly zero.
    assert np.all(conf[~mask0] == 0) and np.all(conf[:, ~mask1] == 0)
    rows, cols = np.flatnonzero(mask0), np.flatnonzero(mask1)
    if rows.size and cols.size:
        # Each softmax factor sums to one over its axis on the real block; conf is their product.
        np.testing.assert_allclose(over_l[np.ix_(rows, cols)].sum(0), 1, rtol=1e-5)
        np.testing.assert_allclose(over_s[np.ix_(rows, cols)].sum(1), 1, rtol=1e-5)
        np.testing.assert_allclose(conf, over_l * over_s, rtol=1e-6, atol=1e-30)  # XLA flushes denormals
        # Against an independent float64 computation on the real block alone.
        block = sim[np.ix_(rows, cols)].astype(np.float64)
        sm_s = np.exp(block - block.max(1, keepdims=True))
        sm_s /= sm_s.sum(1, keepdims=True)
        sm_l = np.exp(block - block.max(0, keepdims=True))
        sm_l /= sm_l.sum(0, keepdims=True)
        np.testing.assert_allclose(conf[np.ix_(rows, cols)], sm_s * sm_l, rtol=1e-4, atol=1e-7)
        # Masked entries do not change the real ones: their logits are irrelevant.
        other = np.where(mask0[:, None] & mask1[None], sim, 1e3).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(_conf_and_grad(jnp.asarray(other), mask0, mask1)[0]), conf)


@jax.jit
def _mnn_pair(conf, thr, v0, v1):
    return mutual_nearest(conf, thr, v0, v1), mutual_nearest(conf.T, thr, v1, v0)


@settings(max_examples=40, deadline=None)
@given(sim=_sim, m=_mask, thr=st.floats(0.0, 0.5), ties=st.booleans())
def test_mutual_nearest_properties(sim, m, thr, ties):
    if ties:  # coarse values make equal maxima likely
        sim = np.round(sim / 10).astype(np.float32)
    conf = np.asarray(dual_softmax(jnp.asarray(sim)))
    v0, v1 = m[:L], m[L:]
    mask, mask_t = (np.asarray(a) for a in _mnn_pair(conf, thr, v0, v1))
    np.testing.assert_array_equal(mask_t, mask.T)
    assert not np.any(mask & ~(conf > thr))
    assert not np.any(mask[~v0]) and not np.any(mask[:, ~v1])
    if not ties:  # with distinct values each row and column holds at most one match
        assert mask.sum(1).max(initial=0) <= 1 and mask.sum(0).max(initial=0) <= 1
    res = extract_matches(jnp.asarray(mask), jnp.asarray(conf), L)
    num = int(res.num)
    assert num == int(mask.any(1).sum())
    i_ids = np.asarray(res.i_ids[:num])
    assert np.all(np.diff(i_ids) > 0)
    assert np.all(mask[i_ids, np.asarray(res.j_ids[:num])])


@jax.jit
def _both_extractions(conf, thr, v0, v1):
    """mutual_matches on a batch of two, and extract_matches of mutual_nearest's mask per element."""
    fast = mutual_matches(conf, thr, v0, v1, L)
    slow = jax.vmap(lambda c, a, b: extract_matches(mutual_nearest(c, thr, a, b), c, L))(conf, v0, v1)
    return fast, slow, _row_matches(conf, thr, v0, v1)


@settings(max_examples=40, deadline=None)
@given(sim=_sim, m=_mask, thr=st.floats(0.0, 0.5), ties=st.booleans())
def test_mutual_matches_equal_the_mask_path(sim, m, thr, ties):
    """The vector path gives extract_matches(mutual_nearest(...)) exactly: with distinct values from the row's
    first maximum, and with tied row maxima above thr (coarse logits: likely) by falling back to the mask.
    Catches a wrong tie rule, a missing column-maximum or mask check, or an off-by-one in the compaction."""
    if ties:
        sim = np.round(sim / 10).astype(np.float32)
    conf = np.asarray(dual_softmax(jnp.asarray(np.stack([sim, sim[::-1]]))))
    v0, v1 = np.stack([m[:L], m[:L][::-1]]), np.stack([m[L:], m[L:]])
    fast, slow, (has, j, _, tied) = _both_extractions(conf, np.float32(thr), v0, v1)
    for field in fast._fields:
        np.testing.assert_array_equal(np.asarray(getattr(fast, field)), np.asarray(getattr(slow, field)), field)
    mask = np.stack([np.asarray(mutual_nearest(conf[k], thr, v0[k], v1[k])) for k in range(2)])
    row_max = conf.max(-1)
    expect_tied = bool((((conf == row_max[..., None]).sum(-1) > 1) & (row_max > np.float32(thr))).any())
    assert bool(tied) == expect_tied
    if not expect_tied:  # the vector path itself (not the fallback) gave the rows
        np.testing.assert_array_equal(np.asarray(has), mask.any(-1))
        np.testing.assert_array_equal(np.asarray(j)[mask.any(-1)], mask.argmax(-1)[mask.any(-1)])


def test_mutual_matches_checks_its_inputs(unchecked):
    with pytest.raises(ValueError, match="valid1 must have shape"):
        mutual_matches(jnp.zeros((2, 4, 5)), 0.1, None, jnp.ones((2, 4), bool), 3)
    with pytest.raises(ValueError, match="max_matches must be a positive int"):
        mutual_matches(jnp.zeros((4, 5)), 0.1, None, None, 0)


# ------------------------------------------------------------------ matches without the confidence matrix

def _conf64(f0, f1, temperature, mask0, mask1):
    """The dual-softmax confidence in float64 (numpy): the truth both float32 paths approximate."""
    f0 = np.asarray(f0, np.float64) / np.sqrt(f0.shape[-1])
    f1 = np.asarray(f1, np.float64) / np.sqrt(f1.shape[-1])
    s = np.einsum("blc,bsc->bls", f0, f1) / temperature
    keep = mask0[..., :, None] & mask1[..., None, :]
    s = np.where(keep, s, -np.inf)

    def softmax(axis):
        m = np.max(s, axis=axis, keepdims=True)
        e = np.where(keep, np.exp(s - np.where(np.isfinite(m), m, 0.0)), 0.0)
        d = e.sum(axis=axis, keepdims=True)
        return e / np.where(d > 0, d, 1.0)

    return softmax(-2) * softmax(-1)


def _near_tie(conf, i, j, thr, tol):
    """Whether entry (i, j) of a float64 confidence matrix is within rounding of a rival: thr, another entry of
    its row or another entry of its column (then float32 rounding may decide its match either way)."""
    c = conf[i, j]
    rivals = np.r_[thr, np.delete(conf[i], j), np.delete(conf[:, j], i)]
    return bool(np.min(np.abs(rivals - c)) <= 2 * tol * c)


_B2, _L2, _S2, _C2 = 2, 13, 11, 8


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), gain=st.floats(0.5, 3.0), thr=st.floats(0.0, 0.5), block=st.sampled_from([1, 4, 13, 64]))
def test_dual_softmax_matches_equal_the_matrix_path(seed, gain, thr, block):
    """The blocked path (no [L, S] matrix) against mutual_matches(dual_softmax(similarity(...))), with softmax
    masks (padding), eligibility masks and rows that do not fill the last block: each path's confidences
    within the float32 bound of the float64 truth, and the same matches except where the truth is a near tie.
    Catches a wrong column normalisation (the online rescaled sums), a padding row leaking into a column's
    softmax, a lost mask, a wrong row of a block, or a wrong maximising column."""
    rng = np.random.default_rng(seed)
    f0 = (gain * rng.standard_normal((_B2, _L2, _C2))).astype(np.float32)
    f1 = (gain * rng.standard_normal((_B2, _S2, _C2))).astype(np.float32)
    f1[:, :5] = f0[:, 2:7] + 0.3 * rng.standard_normal((_B2, 5, _C2)).astype(np.float32)  # some clear matches
    m0, m1 = rng.random((_B2, _L2)) > 0.2, rng.random((_B2, _S2)) > 0.2
    v0, v1 = m0 & (rng.random((_B2, _L2)) > 0.2), m1 & (rng.random((_B2, _S2)) > 0.2)
    t = 0.1
    lean = dual_softmax_matches(f0, f1, t, np.float32(thr), v0, v1, _L2, m0, m1, block=block)
    exact = mutual_matches(dual_softmax(similarity(f0, f1, t), m0, m1), np.float32(thr), v0, v1, _L2)
    truth = _conf64(f0, f1, t, m0, m1)
    tol = dual_softmax_rel_tol(f0, f1, t)
    for b in range(_B2):
        pairs = {}
        for name, m in (("lean", lean), ("exact", exact)):
            n = int(m.num[b])
            i, j, c = (np.asarray(x[b][:n]) for x in (m.i_ids, m.j_ids, m.mconf))
            assert np.asarray(m.valid[b]).sum() == n and np.all(np.diff(i) > 0), name
            assert np.all(v0[b][i]) and np.all(v1[b][j]) and np.all(c > np.float32(thr)), name
            np.testing.assert_allclose(c, truth[b][i, j], rtol=tol, atol=0, err_msg=name)
            pairs[name] = set(zip(i.tolist(), j.tolist(), strict=True))
        for i, j in pairs["lean"] ^ pairs["exact"]:
            assert _near_tie(truth[b], i, j, thr, tol), (b, i, j)


def test_dual_softmax_matches_take_the_matrix_path_at_an_exact_tie():
    """A row whose maximum is tied (two equal columns of feat1, clearly above thr): the blocked path cannot
    tell which maximum the matrix path keeps, so it returns the matrix path's matches (row 4 keeps its first
    maximum, column 3, which the blocked rows alone would drop). The confidences come from another compiled
    program than the standalone matrix path's, so they agree to the float32 bound, not bit for bit."""
    rng = np.random.default_rng(0)
    f0 = (2 * rng.standard_normal((1, 10, 8))).astype(np.float32)
    f1 = (2 * rng.standard_normal((1, 12, 8))).astype(np.float32)
    f0[0, 4] *= 3  # the longest row: the maximum of the columns along it
    f1[0, 7] = f1[0, 3] = f0[0, 4]  # row 4's maximum: columns 3 and 7, equal
    lean = dual_softmax_matches(f0, f1, 0.1, 0.0, None, None, 10, block=4)
    exact = mutual_matches(dual_softmax(similarity(f0, f1, 0.1)), 0.0, None, None, 10)
    conf = np.asarray(dual_softmax(similarity(f0, f1, 0.1)))[0]
    assert conf[4, 3] == conf[4, 7] == conf[4].max() > 0.0  # the tie is there
    for field in ("i_ids", "j_ids", "valid", "num"):
        np.testing.assert_array_equal(np.asarray(getattr(lean, field)), np.asarray(getattr(exact, field)), field)
    assert (4, 3) in set(zip(np.asarray(lean.i_ids[0]).tolist(), np.asarray(lean.j_ids[0]).tolist(), strict=True))
    np.testing.assert_allclose(np.asarray(lean.mconf), np.asarray(exact.mconf), rtol=2 * dual_softmax_rel_tol(f0, f1, 0.1), atol=0)


def test_dual_softmax_matches_run_in_float64():
    """A float64 run (jax x64, as the float64 parity runs use) computes in float64, keeps int32 indices on both
    branches of the tie fallback, and gives the float64 matrix path's matches and confidences to float64
    round-off."""
    rng = np.random.default_rng(1)
    f0 = 2 * rng.standard_normal((2, 20, 8))
    f1 = np.concatenate([f0[:, :10] + 0.1 * rng.standard_normal((2, 10, 8)), rng.standard_normal((2, 7, 8))], 1)
    with jax.enable_x64(True):
        a, b = jnp.asarray(f0, jnp.float64), jnp.asarray(f1, jnp.float64)
        lean = dual_softmax_matches(a, b, 0.1, 0.2, None, None, 17, block=6)
        exact = mutual_matches(dual_softmax(similarity(a, b, 0.1)), 0.2, None, None, 17)
    assert lean.mconf.dtype == jnp.float64 and lean.i_ids.dtype == lean.j_ids.dtype == jnp.int32
    assert int(lean.num.min()) > 0
    for field in ("i_ids", "j_ids", "valid", "num"):
        np.testing.assert_array_equal(np.asarray(getattr(lean, field)), np.asarray(getattr(exact, field)), field)
    np.testing.assert_allclose(np.asarray(lean.mconf), np.asarray(exact.mconf), rtol=1e-12, atol=0)


def test_dual_softmax_matches_check_their_inputs(unchecked):
    f = jnp.zeros((2, 6, 4))
    with pytest.raises(ValueError, match="must agree in"):
        dual_softmax_matches(f, jnp.zeros((2, 5, 3)), 0.1, 0.2, None, None, 4)
    with pytest.raises(ValueError, match="valid1 must have shape"):
        dual_softmax_matches(f, f, 0.1, 0.2, None, jnp.ones((2, 5), bool), 4)
    with pytest.raises(ValueError, match="mask0 must have shape"):
        dual_softmax_matches(f, f, 0.1, 0.2, None, None, 4, mask0=jnp.ones((6,), bool))
    with pytest.raises(ValueError, match="max_matches must be a positive int"):
        dual_softmax_matches(f, f, 0.1, 0.2, None, None, 0)
    with pytest.raises(ValueError, match="at least one row each"):
        dual_softmax_matches(f, jnp.zeros((2, 0, 4)), 0.1, 0.2, None, None, 4)
    with pytest.raises(ValueError, match="block must be a positive int"):
        dual_softmax_matches(f, f, 0.1, 0.2, None, None, 4, block=0)
