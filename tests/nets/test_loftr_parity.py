"""LoFTR parity with the torch fixtures: loftr_small (outdoor, fixed PE) and sfmloftr_small (SfM, buggy PE).

Every stage is chained from our own outputs (backbone -> PE -> transformer -> conf -> matches -> fine), and
each is compared with the reference's recorded value at the README tolerance; match sets must be identical.
Sizes come from the fixtures' configs and weights, never from the test.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.nets.configs import loftr_config_from_reference
from onepose_jax.nets.loftr import LoFTR

from ._load import (
    KPT_TOL_PX,
    Fixture,
    build_loaded,
    check_match_set,
    fixture_config,
    fixture_state_dict,
    nchw_to_nhwc,
    numpy_init,
)
from .test_float64_parity import coarse_logits, conf_ratio, dual_softmax_f32_budget


def check_chained_conf(model: LoFTR, stage, co: Fixture, ref_conf: np.ndarray) -> None:
    """Our confidence matrix, chained from our own final coarse features, against the reference's, entry by
    entry in log space: |log conf - log ref| <= X = 4 max|s(ours) - s(ref)| + E(ours) + E(ref).

    s(.) are the dual-softmax logits f0 . f1 / (C T) of either side's float32 features (ours: `stage`, the
    reference's: `co`), computed in float64; the log-sum-exp is 1-Lipschitz, so logits within D of each other
    move log conf by at most 4 D. E is each side's float32 budget for evaluating the dual softmax from its
    features (`dual_softmax_f32_budget`: (sqrt(C) + 3) u |f0|.|f1| / (C T) per logit, u = 2^-24). Nothing is
    fitted to a CPU: X follows from the features and u (3.5e-3 here), and entries flushed to 0 below
    float32's smallest normal pass. The same X rejects, by more than 10 X (asserted): a temperature 0.1 % off,
    one 1/sqrt(C) feature scaling missing, a one-sided softmax and the transposed matrix (image roles
    swapped). Feature errors are the feature checks' to catch."""
    from onepose_jax.nets.coarse_head import confidence
    from onepose_jax.ops.matching import similarity

    t = model.config.match_coarse.temperature
    f0, f1 = np.asarray(stage.feat_c0)[0], np.asarray(stage.feat_c1)[0]
    r0, r1 = co["loftr_coarse#0.0"][0], co["loftr_coarse#0.1"][0]
    (so, _), (sr, _) = coarse_logits(f0, f1, t), coarse_logits(r0, r1, t)
    x = 4 * float(np.abs(so - sr).max()) + dual_softmax_f32_budget(f0, f1, t) + dual_softmax_f32_budget(r0, r1, t)
    conf, ref = np.asarray(stage.conf_matrix)[0], ref_conf[0]
    ratio = conf_ratio(conf, ref, x)
    d = np.abs(conf.astype(np.float64) - ref).max()
    assert ratio <= 1, f"conf off by up to {d:.3g}: an entry's |log conf - log ref| is {ratio:.3g} x the bound {x:.3g}"

    a0, a1 = jnp.asarray(f0)[None], jnp.asarray(f1)[None]
    bugs = {"temperature 0.1 % off": confidence(a0, a1, t * 1.001)[0],
            "a 1/sqrt(C) scaling missing": confidence(a0 * np.sqrt(f0.shape[-1]), a1, t)[0],
            "one-sided softmax": jax.nn.softmax(similarity(a0, a1, t), axis=-1)[0]}
    if conf.shape[0] == conf.shape[1]:
        bugs["transposed (image roles swapped)"] = conf.T
    print(f"\nconf: max|ours - ref| {d:.3g}, |log ours - log ref| <= {x:.3g} (4 x logit gap {np.abs(so - sr).max():.3g}"
          f" + budgets): worst entry {ratio:.3f} x that, of those >= 1e-30 {conf_ratio(conf, ref, x, above=1e-30):.3f} x",
          end="")
    for label, bad in bugs.items():
        r = conf_ratio(np.asarray(bad), ref, x)
        print(f"; {label}: {r:.3g} x", end="")
        assert r > 10, f"{label}: only {r:.3g} x the conf bound {x:.3g}, the check would miss it"


def build(parity_dir, name: str) -> LoFTR:
    weights = parity_dir / f"{name}_weights.npz"
    cfg = loftr_config_from_reference(fixture_config(weights))
    return build_loaded(LoFTR, cfg, fixture_state_dict(weights))


# thr is passed as an array, so one compiled forward serves every threshold
forward = nnx.jit(LoFTR.__call__)
forward_coarse_only = nnx.jit(LoFTR.match_coarse_only)


def images(bb: Fixture):
    return jnp.asarray(nchw_to_nhwc(bb["input/image0"])), jnp.asarray(nchw_to_nhwc(bb["input/image1"]))


@pytest.fixture(scope="module")
def loftr_run(parity_dir):
    model = build(parity_dir, "loftr_small")
    bb = Fixture(parity_dir / "loftr_small_backbone.npz")

    @nnx.jit
    def stages(m, im0, im1):
        feats = m.features(im0, im1)
        f0, f1 = m.position_encoded(feats.coarse0), m.position_encoded(feats.coarse1)
        return feats, f0, m.loftr_coarse.per_layer(f0, f1), m.coarse(feats)

    im0, im1 = images(bb)
    return model, bb, im0, im1, stages(model, im0, im1)


def test_loftr_backbone_and_pe(loftr_run):
    model, bb, _, _, (feats, pe0, _, _) = loftr_run
    bb.check("backbone#0.0", np.concatenate([feats.coarse0, feats.coarse1]), nchw_to_nhwc)
    bb.check("backbone#0.1", np.concatenate([feats.fine0, feats.fine1]), nchw_to_nhwc)
    pe = np.asarray(pe0[0]) - np.asarray(feats.coarse0[0]).reshape(pe0.shape[1:])
    ref = nchw_to_nhwc(bb["buffer/pe"])[0].reshape(pe.shape)
    # PE recovered by subtracting our map from our map + PE: exact up to rounding at the map's magnitude
    np.testing.assert_allclose(pe, ref, atol=1e-6 * (1 + np.abs(np.asarray(pe0)).max()))


def test_loftr_coarse_transformer_per_layer(parity_dir, loftr_run):
    *_, (_, _, layers, stage) = loftr_run
    co = Fixture(parity_dir / "loftr_small_coarse.npz")
    n = len(layers.feat0)
    for k in range(n - 1):  # the last layer's outputs are stored as loftr_coarse#0.*
        co.check(f"loftr_coarse.layers.{k}#0.0", layers.feat0[k])
        co.check(f"loftr_coarse.layers.{k}#1.0", layers.feat1[k])
    co.check("loftr_coarse#0.0", stage.feat_c0)
    co.check("loftr_coarse#0.1", stage.feat_c1)


def test_loftr_conf_matrix(parity_dir, loftr_run):
    model, *_, (_, _, _, stage) = loftr_run
    check_chained_conf(model, stage, Fixture(parity_dir / "loftr_small_coarse.npz"),
                       Fixture(parity_dir / "loftr_small_match.npz")["data/conf_matrix"])


@pytest.mark.parametrize("thr", [0.2, 0.0])
def test_loftr_matches_and_fine(parity_dir, loftr_run, thr):
    model, _, im0, im1, (feats, _, _, stage) = loftr_run
    fx = Fixture(parity_dir / "loftr_small_match.npz")
    run = f"thr{thr:g}"
    out = forward(model, im0, im1, thr=jnp.float32(thr))
    n = check_match_set(out, fx, run)
    fx.check(f"{run}/data/mconf", out.mconf[0, :n])
    np.testing.assert_array_equal(np.asarray(out.mkpts0_c[0, :n]), fx[f"{run}/data/mkpts0_c"])
    np.testing.assert_array_equal(np.asarray(out.mkpts1_c[0, :n]), fx[f"{run}/data/mkpts1_c"])
    np.testing.assert_array_equal(np.asarray(out.mkpts0_f[0, :n]), fx[f"{run}/data/mkpts0_f"])
    fx.check(f"{run}/data/expec_f", out.expec_f[0, :n])
    err = np.abs(np.asarray(out.mkpts1_f[0, :n]) - fx[f"{run}/data/mkpts1_f"]).max()
    assert err <= KPT_TOL_PX, f"mkpts1_f off by {err} px"
    assert not np.asarray(out.valid[0, n:]).any() and not np.asarray(out.mkpts1_f[0, n:]).any()

    # fine internals at our (identical) matches
    down, (win0, win1), layers = fine_internals(model, feats, stage, out.i_ids[:, :n], out.j_ids[:, :n])
    fx.check(f"{run}/fine_preprocess.down_proj#0.0", down)
    fx.check(f"{run}/fine_preprocess#0.0", win0[0])
    fx.check(f"{run}/fine_preprocess#0.1", win1[0])
    fx.check(f"{run}/loftr_fine.layers.0#0.0", layers.feat0[0][0])
    fx.check(f"{run}/loftr_fine.layers.0#1.0", layers.feat1[0][0])
    fx.check(f"{run}/loftr_fine#0.0", layers.feat0[-1][0])
    fx.check(f"{run}/loftr_fine#0.1", layers.feat1[-1][0])


@nnx.jit
def fine_internals(m, feats, stage, ids0, ids1):
    """down_proj outputs [2M, Cf] (image0 rows then image1), merged windows, fine transformer per layer."""
    fp = m.fine_preprocess
    down = jnp.concatenate([fp.down_proj(stage.feat_c0[0, ids0[0]]), fp.down_proj(stage.feat_c1[0, ids1[0]])])
    w0, w1 = feats.coarse0.shape[2], feats.coarse1.shape[2]
    wins = fp(feats.fine0, feats.fine1, ids0, ids1, w0, w1, stage.feat_c0, stage.feat_c1)
    return down, wins, m.loftr_fine.per_layer(*wins)


# -- OnePose++ SfM LoFTR ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sfm_model(parity_dir):
    return build(parity_dir, "sfmloftr_small"), Fixture(parity_dir / "sfmloftr_small_backbone.npz")


def test_sfm_coarse_transformer_and_conf(parity_dir, sfm_model):
    model, bb = sfm_model
    feats, stage = nnx.jit(lambda m, a, b: (m.features(a, b), m.coarse(m.features(a, b))))(model, *images(bb))
    bb.check("backbone#0.0", np.concatenate([feats.coarse0, feats.coarse1]), nchw_to_nhwc)
    bb.check("backbone#0.1", np.concatenate([feats.fine0, feats.fine1]), nchw_to_nhwc)
    co = Fixture(parity_dir / "sfmloftr_small_coarse.npz")
    co.check("loftr_coarse#0.0", stage.feat_c0)
    co.check("loftr_coarse#0.1", stage.feat_c1)
    check_chained_conf(model, stage, co, Fixture(parity_dir / "sfmloftr_small_match.npz")["data/conf_matrix"])


@pytest.mark.parametrize("thr", [0.2, 0.0])
def test_sfm_coarse_only(parity_dir, sfm_model, thr):
    model, bb = sfm_model
    fx = Fixture(parity_dir / "sfmloftr_small_match.npz")
    run = f"coarse_thr{thr:g}"
    out = forward_coarse_only(model, *images(bb), thr=jnp.float32(thr))
    n = check_match_set(out, fx, run)
    fx.check(f"{run}/data/mconf", out.mconf[0, :n])
    np.testing.assert_array_equal(np.asarray(out.mkpts0_c[0, :n]), fx[f"{run}/data/mkpts0_c"])
    np.testing.assert_array_equal(np.asarray(out.mkpts1_c[0, :n]), fx[f"{run}/data/mkpts1_c"])


def test_sfm_refine_mode(parity_dir, sfm_model):
    model, bb = sfm_model
    fx = Fixture(parity_dir / "sfmloftr_small_refine.npz")
    im0, im1 = images(bb)
    k0 = jnp.asarray(fx["refine/input/mkpts0_c"])[None]
    k1 = jnp.asarray(fx["refine/input/mkpts1_c"])[None]

    @nnx.jit
    def run(m, im0, im1, k0, k1):
        out = m.refine(im0, im1, k0, k1)
        feats = m.features(im0, im1)
        w = feats.coarse0.shape[2]
        wins = m.fine_preprocess(feats.fine0, feats.fine1, out.i_ids, out.j_ids, w, w)
        return out, wins, m.loftr_fine(*wins)

    out, (win0, win1), (t0, t1) = run(model, im0, im1, k0, k1)
    for ours, key in ((out.mkpts0_c, "mkpts0_c"), (out.mkpts1_c, "mkpts1_c"), (out.mkpts0_f, "mkpts0_f"),
                      (out.i_ids, "i_ids"), (out.j_ids, "j_ids")):
        np.testing.assert_array_equal(np.asarray(ours[0]), fx[f"refine/data/{key}"], err_msg=key)
    fx.check("refine/data/expec_f", out.expec_f[0])
    err = np.abs(np.asarray(out.mkpts1_f[0]) - fx["refine/data/mkpts1_f"]).max()
    assert err <= KPT_TOL_PX, f"mkpts1_f off by {err} px"
    # sampled backbone features: relative tolerance 1e-4 of the feature magnitude
    for ours, key in ((out.feat_coarse0, "feat_coarse_b_0"), (out.feat_coarse1, "feat_coarse_b_1"),
                      (out.feat_fine0, "feat_ext0"), (out.feat_fine1, "feat_ext1")):
        ref = fx[f"refine/data/{key}"]
        err = np.abs(np.asarray(ours[0]) - ref).max()
        assert err <= 1e-4 * np.abs(ref).max(), f"{key}: max|diff| {err}"
    fx.check("refine/fine_preprocess#0.0", win0[0])
    fx.check("refine/fine_preprocess#0.1", win1[0])
    fx.check("refine/loftr_fine#0.0", t0[0])
    fx.check("refine/loftr_fine#0.1", t1[0])


# -- encoder layer: full attention against numpy, masked sources ---------------------------------------------


def _layer_numpy(layer, x, src):
    """LoFTR encoder layer with softmax attention, written directly in float64 numpy (SPEC 1.6)."""
    flat = nnx.to_flat_state(nnx.state(layer, nnx.Param))
    p = {".".join(map(str, path)): np.asarray(v.get_value(), np.float64) for path, v in flat}
    h = layer.nhead
    d = x.shape[-1] // h

    def ln(y, pre):
        mu, var = y.mean(-1, keepdims=True), y.var(-1, keepdims=True)
        return (y - mu) / np.sqrt(var + 1e-5) * p[f"{pre}.scale"] + p[f"{pre}.bias"]

    q = (x @ p["q_proj.kernel"]).reshape(*x.shape[:-1], h, d)
    k = (src @ p["k_proj.kernel"]).reshape(*src.shape[:-1], h, d)
    v = (src @ p["v_proj.kernel"]).reshape(*src.shape[:-1], h, d)
    logits = np.einsum("blhd,bshd->bhls", q, k) / np.sqrt(d)
    a = np.exp(logits - logits.max(-1, keepdims=True))
    a /= a.sum(-1, keepdims=True)
    msg = np.einsum("bhls,bshd->blhd", a, v).reshape(x.shape)
    msg = ln(msg @ p["merge.kernel"], "norm1")
    msg = np.maximum(np.concatenate([x, msg], -1) @ p["mlp.0.kernel"], 0) @ p["mlp.2.kernel"]
    return x + ln(msg, "norm2")


def test_full_attention_layer_matches_numpy():
    from onepose_jax.nets.transformer import LoFTREncoderLayer

    layer = LoFTREncoderLayer(16, 4, "full", rngs=nnx.Rngs(0))
    rng = np.random.default_rng(0)
    x, src = rng.standard_normal((2, 7, 16)), rng.standard_normal((2, 5, 16))
    ours = layer(jnp.asarray(x, jnp.float32), jnp.asarray(src, jnp.float32))
    np.testing.assert_allclose(np.asarray(ours), _layer_numpy(layer, x, src), atol=1e-5)


@pytest.mark.parametrize("attention", ["linear", "full"])
def test_masked_source_tokens_are_ignored(attention):
    from onepose_jax.nets.transformer import LoFTREncoderLayer

    layer = LoFTREncoderLayer(16, 4, attention, rngs=nnx.Rngs(1))
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.standard_normal((1, 6, 16)), jnp.float32)
    src = jnp.asarray(rng.standard_normal((1, 9, 16)), jnp.float32)
    mask = jnp.asarray([[True] * 6 + [False] * 3])
    np.testing.assert_allclose(np.asarray(layer(x, src, None, mask)), np.asarray(layer(x, src[:, :6])), atol=1e-5)


def test_leading_self_layers_then_the_rest_is_the_whole_stack():
    """self_layers on each stream, then the stack from start = num_leading_self: the whole stack's output
    (what the SfM's per-image coarse tokens rely on); a start that skips or repeats a layer would differ."""
    from onepose_jax.nets.configs import TransformerConfig
    from onepose_jax.nets.transformer import LocalFeatureTransformer

    cfg = TransformerConfig(16, 4, ("self", "self", "cross", "self", "cross"))
    tr = LocalFeatureTransformer(cfg, simultaneous=False, rngs=nnx.Rngs(0))
    assert tr.num_leading_self == 2
    rng = np.random.default_rng(2)
    a, b = (jnp.asarray(rng.standard_normal((2, n, 16)), jnp.float32) for n in (7, 5))
    whole = tr(a, b)
    split = tr(tr.self_layers(a), tr.self_layers(b), start=2)
    for w, s_ in zip(whole, split, strict=True):
        np.testing.assert_allclose(np.asarray(s_), np.asarray(w), rtol=1e-6, atol=1e-6)
    assert np.abs(np.asarray(tr(a, b, start=1)[0]) - np.asarray(whole[0])).max() > 1e-3
    with pytest.raises(ValueError, match="start must be in"):
        tr(a, b, start=6)


# -- input checks -----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny():
    from onepose_jax.nets.configs import LOFTR_SFM_TINY

    return nnx.eval_shape(lambda: LoFTR(LOFTR_SFM_TINY, rngs=nnx.Rngs(0)))


@pytest.mark.parametrize(
    "shape0, shape1, words",
    [
        ((64, 64, 1), (1, 64, 64, 1), "rank"),
        ((1, 64, 64, 3), (1, 64, 64, 1), "1 channel"),
        ((1, 64, 60, 1), (1, 64, 64, 1), "multiples of 8"),
        ((1, 64, 64, 1), (2, 64, 64, 1), "batch sizes differ"),
    ],
)
def test_bad_images_raise(tiny, shape0, shape1, words):
    with pytest.raises(ValueError, match=words):
        tiny.match_coarse_only(jnp.zeros(shape0), jnp.zeros(shape1))


def test_bad_refine_inputs_raise(tiny):
    im = jnp.zeros((1, 64, 64, 1))
    with pytest.raises(ValueError, match="mkpts0_c"):
        tiny.refine(im, im, jnp.zeros((5, 2)), jnp.zeros((1, 5, 2)))
    with pytest.raises(ValueError, match="shapes differ"):
        tiny.refine(im, im, jnp.zeros((1, 5, 2)), jnp.zeros((1, 4, 2)))
    with pytest.raises(ValueError, match="scale0_xy"):
        tiny.match_coarse_only(im, im, scale0_xy=jnp.ones((2, 2)))


def test_different_image_sizes_and_scale():
    from onepose_jax.nets.configs import LOFTR_SFM_TINY

    tiny = numpy_init(LoFTR, LOFTR_SFM_TINY)
    # image0 and image1 of different sizes run through separate backbone passes; scales multiply keypoints
    im0 = jax.random.uniform(jax.random.key(0), (1, 64, 96, 1))
    im1 = jax.random.uniform(jax.random.key(1), (1, 80, 64, 1))
    a = forward_coarse_only(tiny, im0, im1, thr=jnp.float32(0), scale0_xy=jnp.ones((1, 2)))
    assert a.conf_matrix.shape == (1, 8 * 12, 10 * 8)
    b = forward_coarse_only(tiny, im0, im1, thr=jnp.float32(0), scale0_xy=jnp.asarray([[2.0, 3.0]]))
    n = int(a.num[0])
    assert n > 0
    np.testing.assert_array_equal(np.asarray(b.mkpts0_c[0, :n]), np.asarray(a.mkpts0_c[0, :n]) * [2.0, 3.0])
    np.testing.assert_array_equal(np.asarray(b.mkpts1_c), np.asarray(a.mkpts1_c))
