"""OnePose++ 2D-3D matcher: parity with onepose_small (both thresholds), padding invariance, input checks."""

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.nets.configs import MATCHER_TINY, matcher_config_from_reference
from onepose_jax.nets.matcher import OnePosePlusMatcher, pad_points, point_bucket
from onepose_jax.ops.encoding import normalize_keypoints_3d, sine_position_encoding
from onepose_jax.ops.fine import gather_windows

from ._load import (
    KPT_TOL_PX,
    Fixture,
    build_loaded,
    check_conf,
    check_match_set,
    dual_softmax_rel_tol,
    fixture_config,
    fixture_state_dict,
    nchw_to_nhwc,
)


def _inputs(bb: Fixture):
    """Fixture inputs in our layout: image NHWC, descriptors [B, N, C]."""
    return dict(
        query_image=jnp.asarray(nchw_to_nhwc(bb["input/query_image"])),
        keypoints3d=jnp.asarray(bb["input/keypoints3d"]),
        desc3d_coarse=jnp.asarray(np.transpose(bb["input/descriptors3d_coarse_db"], (0, 2, 1))),
        desc3d_fine=jnp.asarray(np.transpose(bb["input/descriptors3d_db"], (0, 2, 1))),
        # the reference's (h, w) order swapped to (x, y)
        query_scale_xy=jnp.asarray(bb["input/query_image_scale"][:, ::-1].copy()),
    )


# thr is passed as an array, so one compiled forward serves every threshold
forward = nnx.jit(OnePosePlusMatcher.__call__)


@pytest.fixture(scope="module")
def onepose(parity_dir):
    weights = parity_dir / "onepose_small_weights.npz"
    model = build_loaded(OnePosePlusMatcher, matcher_config_from_reference(fixture_config(weights)),
                         fixture_state_dict(weights))
    bb = Fixture(parity_dir / "onepose_small_backbone.npz")
    return model, bb, _inputs(bb)


def test_backbone_xyz_encoding_and_coarse_layers(parity_dir, onepose):
    model, bb, x = onepose
    co = Fixture(parity_dir / "onepose_small_coarse.npz")

    @nnx.jit
    def stages(m, x):
        coarse_map, fine_map = m.features(x["query_image"])
        kn = normalize_keypoints_3d(x["keypoints3d"])
        acts, h = [], kn
        for mod in m.kpt_3d_pos_encoding.encoder:
            h = mod(h)
            acts.append(h)
        desc3d = m.encode_points(x["keypoints3d"], x["desc3d_coarse"])
        _, hc, wc, c = coarse_map.shape
        stage = m.coarse(coarse_map, desc3d)
        desc2d = (coarse_map + sine_position_encoding(c, hc, wc, temp_bug_fix=False)[None]).reshape(1, hc * wc, c)
        return coarse_map, fine_map, kn, acts, desc3d, m.loftr_coarse.per_layer(desc2d, desc3d), stage

    coarse_map, fine_map, kn, acts, desc3d, layers, stage = stages(model, x)
    bb.check("backbone#0.0", coarse_map, nchw_to_nhwc)
    bb.check("backbone#0.1", fine_map, nchw_to_nhwc)
    co.check("aux/kpts3d_normalized", kn)
    for idx in (0, 1, 3, 4, 6, 7, 9):
        co.check(f"kpt_3d_pos_encoding.encoder.{idx}#0.0", acts[idx])
    co.check("kpt_3d_pos_encoding#0.0", desc3d, lambda r: np.transpose(r, (0, 2, 1)))
    for k in range(len(layers.feat0) - 1):
        co.check(f"loftr_coarse.layers.{k}#0.0", layers.feat0[k])  # call 0 = 2D query stream
        co.check(f"loftr_coarse.layers.{k}#1.0", layers.feat1[k])  # call 1 = 3D stream
    co.check("loftr_coarse#0.0", stage.desc3d)
    co.check("loftr_coarse#0.1", stage.desc2d)
    check_conf(stage.conf_matrix, Fixture(parity_dir / "onepose_small_match.npz")["data/conf_matrix"])


@pytest.mark.parametrize("thr", [0.1, 0.0])
def test_matches_and_fine(parity_dir, onepose, thr):
    model, _, x = onepose
    fx = Fixture(parity_dir / "onepose_small_match.npz")
    run = f"thr{thr:g}"
    out = forward(model, **x, thr=jnp.float32(thr))
    n = check_match_set(out, fx, run)
    fx.check(f"{run}/data/mconf", out.mconf[0, :n])
    np.testing.assert_array_equal(np.asarray(out.mkpts_3d[0, :n]), fx[f"{run}/data/mkpts_3d_db"])
    np.testing.assert_array_equal(np.asarray(out.mkpts_query_c[0, :n]), fx[f"{run}/data/mkpts_query_c"])
    fx.check(f"{run}/data/expec_f", out.expec_f[0, :n])
    err = np.abs(np.asarray(out.mkpts_query_f[0, :n]) - fx[f"{run}/data/mkpts_query_f"]).max()
    assert err <= KPT_TOL_PX, f"mkpts_query_f off by {err} px"
    if thr == 0.0:
        # top/left-only border quirk: the reference has matches in the last two rows / columns of the grid
        wc = x["query_image"].shape[2] // 8
        j = np.asarray(out.j_ids[0, :n])
        assert ((j % wc) >= wc - 2).any() or ((j // wc) >= wc - 2).any()


def test_fine_internals(parity_dir, onepose):
    model, _, x = onepose
    fx = Fixture(parity_dir / "onepose_small_match.npz")
    run = "thr0"
    i_ids = jnp.asarray(fx[f"{run}/data/i_ids"], jnp.int32)[None]
    j_ids = jnp.asarray(fx[f"{run}/data/j_ids"], jnp.int32)[None]

    @nnx.jit
    def run_fine(m, x, i_ids, j_ids):
        _, fine_map = m.features(x["query_image"])
        wc = x["query_image"].shape[2] // 8
        win = gather_windows(fine_map[0], j_ids[0], wc, m.config.fine_window_size, fine_map.shape[2] // wc)
        tok = x["desc3d_fine"][0, i_ids[0]][:, None, :]
        return win, tok, m.loftr_fine.per_layer(win, tok), m.fine(fine_map, x["desc3d_fine"], i_ids, j_ids, wc)

    win, tok, layers, expec = run_fine(model, x, i_ids, j_ids)
    fx.check(f"{run}/fine_preprocess#0.1", win)
    fx.check(f"{run}/fine_preprocess#0.0", tok, lambda r: np.transpose(r, (0, 2, 1)))
    fx.check(f"{run}/loftr_fine.layers.0#0.0", layers.feat0[0])
    fx.check(f"{run}/loftr_fine.layers.0#1.0", layers.feat1[0])
    fx.check(f"{run}/loftr_fine#0.1", layers.feat0[-1])
    fx.check(f"{run}/loftr_fine#0.0", layers.feat1[-1])
    fx.check(f"{run}/data/expec_f", expec[0])


def test_padding_does_not_change_results(onepose):
    model, _, x = onepose
    n = x["keypoints3d"].shape[1]
    size = point_bucket(n + 1)
    assert size > n
    p = pad_points(x["keypoints3d"][0], x["desc3d_coarse"][0], x["desc3d_fine"][0], size=size)
    padded = dict(x, keypoints3d=jnp.asarray(p.keypoints3d)[None], desc3d_coarse=jnp.asarray(p.desc3d_coarse)[None],
                  desc3d_fine=jnp.asarray(p.desc3d_fine)[None], valid3d=jnp.asarray(p.valid)[None])
    a, b = forward(model, **x, thr=jnp.float32(0)), forward(model, **padded, thr=jnp.float32(0))
    k = int(a.num[0])
    assert k > 0 and int(b.num[0]) == k
    np.testing.assert_array_equal(np.asarray(a.i_ids[0, :k]), np.asarray(b.i_ids[0, :k]))
    np.testing.assert_array_equal(np.asarray(a.j_ids[0, :k]), np.asarray(b.j_ids[0, :k]))
    assert np.abs(np.asarray(a.mkpts_query_f[0, :k]) - np.asarray(b.mkpts_query_f[0, :k])).max() <= KPT_TOL_PX
    np.testing.assert_allclose(np.asarray(b.conf_matrix[0, :n]), np.asarray(a.conf_matrix[0]), atol=1e-5)
    assert not np.asarray(b.conf_matrix[0, n:]).any(), "padded rows must have zero confidence"


@pytest.mark.parametrize("blocked", [False, True])
def test_inference_without_the_conf_matrix_gives_the_same_matches(onepose, blocked, monkeypatch):
    """`conf_matrix=False` (what pose estimation runs): the matches and fine keypoints of the full forward, on the
    reference fixture's weights and inputs with padded points; `blocked`: the matches computed without the
    matrix (`ops.matching.dual_softmax_matches`, which this forward uses from 2^22 entries on), so the padding
    rows must stay out of the column softmax there too."""
    from onepose_jax.nets import coarse_head

    if blocked:
        monkeypatch.setattr(coarse_head, "BLOCKED_MIN_ENTRIES", 0)
    model, _, x = onepose
    n = x["keypoints3d"].shape[1]
    # padding rows that copy real points: were they to enter a column's softmax, they would halve its matches'
    # confidences (pad_points' own filler has small similarities, so a leak could hide below the tolerance)
    rows = np.r_[np.arange(n), np.arange(point_bucket(n + 1) - n) % n]
    padded = dict(x, **{k: jnp.asarray(np.asarray(x[k])[:, rows]) for k in ("keypoints3d", "desc3d_coarse",
                                                                          "desc3d_fine")},
                  valid3d=jnp.asarray(np.arange(len(rows)) < n)[None])
    full = forward(model, **padded, thr=jnp.float32(0))
    lean = nnx.jit(lambda m, **kw: m(**kw, conf_matrix=False))(model, **padded, thr=jnp.float32(0))
    assert lean.conf_matrix is None
    k = int(full.num[0])
    assert k > 0 and int(lean.num[0]) == k
    for field in ("i_ids", "j_ids", "valid"):
        np.testing.assert_array_equal(np.asarray(getattr(lean, field)), np.asarray(getattr(full, field)), field)
    # two float32 computations of one confidence (different summation orders, possibly other matmul blocking on
    # another instruction set): twice the derived worst-case bound, about 1 % here (large logits, T = 0.08). A
    # padding row leaking into a column's softmax halves a confidence, a wrong normalisation is off by O(1)
    desc2d, desc3d = nnx.jit(lambda m, img, kp, dc, v: m.coarse_features(m.features(img)[0], m.encode_points(kp, dc, v),
                                                                        v))(
        model, padded["query_image"], padded["keypoints3d"], padded["desc3d_coarse"], padded["valid3d"])
    tol = 2 * dual_softmax_rel_tol(np.asarray(desc3d)[:, :n], desc2d, model.config.match_coarse.temperature)
    np.testing.assert_allclose(np.asarray(lean.mconf), np.asarray(full.mconf), rtol=tol, atol=0)
    assert np.abs(np.asarray(lean.mkpts_query_f) - np.asarray(full.mkpts_query_f)).max() <= KPT_TOL_PX


def test_point_buckets():
    assert [point_bucket(n) for n in (0, 1, 64, 65, 96, 97, 129, 300, 5000)] == [64, 64, 64, 96, 96, 128, 192, 384, 6144]
    with pytest.raises(ValueError, match="smaller"):
        pad_points(np.zeros((10, 3)), np.zeros((10, 4)), np.zeros((10, 2)), size=5)
    with pytest.raises(ValueError, match="desc3d_fine"):
        pad_points(np.zeros((10, 3)), np.zeros((10, 4)), np.zeros((9, 2)))


def _tiny_inputs(b=1, n=20, h=64, w=64):
    c, f = MATCHER_TINY.coarse.d_model, MATCHER_TINY.fine.d_model
    return dict(query_image=jnp.zeros((b, h, w, 1)), keypoints3d=jnp.zeros((b, n, 3)),
                desc3d_coarse=jnp.zeros((b, n, c)), desc3d_fine=jnp.zeros((b, n, f)))


@pytest.mark.parametrize(
    "change, words",
    [
        (dict(query_image=jnp.zeros((1, 64, 64))), "rank"),
        (dict(query_image=jnp.zeros((1, 60, 64, 1))), "multiples of 8"),
        (dict(keypoints3d=jnp.zeros((2, 20, 3))), "batch"),
        (dict(desc3d_coarse=jnp.zeros((1, 19, MATCHER_TINY.coarse.d_model))), "desc3d_coarse"),
        (dict(desc3d_fine=jnp.zeros((1, 20, 7))), "desc3d_fine"),
        (dict(valid3d=jnp.ones((1, 21), bool)), "valid3d"),
        (dict(query_scale_xy=jnp.ones((1, 3))), "query_scale_xy"),
    ],
)
def test_bad_inputs_raise(change, words):
    model = nnx.eval_shape(lambda: OnePosePlusMatcher(MATCHER_TINY, rngs=nnx.Rngs(0)))  # checks run before compute
    with pytest.raises(ValueError, match=words):
        model(**dict(_tiny_inputs(), **change))


@pytest.mark.parametrize(
    "kind, preset",
    [("OnePosePlus_model", "MATCHER"), ("LoFTR_outdoor", "LOFTR_OUTDOOR"), ("LoFTR_for_OnePose_Plus", "LOFTR_SFM")],
)
def test_reference_presets_have_the_checkpoint_layout(parity_dir, kind, preset):
    """Our full-size presets give exactly the torch key set and shapes of the released checkpoints."""
    import json

    from onepose_jax.nets import configs
    from onepose_jax.nets.loftr import LoFTR

    from ._load import torch_layout

    ref = json.loads((parity_dir / "keys_default.json").read_text())["models"][kind]["keys"]
    ref = {k: tuple(v) for k, v in ref.items() if not k.endswith("num_batches_tracked")}
    cls = OnePosePlusMatcher if kind == "OnePosePlus_model" else LoFTR
    model = nnx.eval_shape(lambda: cls(getattr(configs, preset), rngs=nnx.Rngs(0)))
    assert torch_layout(model) == ref
