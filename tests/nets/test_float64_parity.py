"""Our networks run in float64 against the torch fixtures, judged by the reference's own float32 noise.

The fixtures hold the reference's float32 outputs; each array's `fp64_dev` (parity README, "Numerical noise and
tolerances") is max |ref32 - ref64|, ref64 being the same reference code run in float64. For each fixture
(loftr_small, onepose_small, sfmloftr_small) we run our model on the fixture's weights and inputs twice, in
float32 and in float64 (x64 enabled only around that run, params and inputs cast to float64), and check:

(a) max |ours64 - ref32| <= fp64_dev: were ours64 = ref64 the two sides would be equal, so this says our float64
    result sits where the reference's float64 result does, to the reference's own float32 precision (checked
    two-sided, see below);
(b) our float32 rounding noise max |ours32 - ours64| is no larger than the reference's: <= 2 fp64_dev for the
    final coarse features and the fine expectation `expec_f` (maxima over 10^2 to 10^5 entries of like noise,
    whose ratio to the reference's stayed within 0.7 to 1.4 with and without FMA, on one thread or two),
    <= KPT_TOL_PX = 1e-3 px for the fine keypoints, and for the confidence matrix, entry by entry,
    |log ours32 - log ours64| within the float32 budget of the dual softmax given our features' float32 noise
    (`conf_log_tol`);
(c) identical match sets (ids, coarse keypoints) in float32, float64 and the reference at every recorded
threshold. One jitted function per model and dtype computes every recorded run (thresholds passed as arrays).
Run with `-s` to see the measured figures.

Why the confidence matrix is not judged by 2 fp64_dev: its max noise sits on the ~10 entries with conf > 0.01
and is set by the float32 rounding of logits of |s| up to 370 (temperature 0.1; u |s| = 2.2e-5, u = 2^-24),
amplified up to 4-fold by the dual softmax. A maximum over so few entries, decided by the exact operation
order, varies more than 2-fold between instruction sets (2.34 x fp64_dev on an AVX2-only CPU for
sfmloftr_small, 0.7 to 1.1 x on an AVX-512 one with and without FMA). The noise that carries the network's
precision is judged on the features; the conf check bounds, from first principles, what the last stage adds.

The sine PE table is a float32 constant in both codes (the reference builds its buffer in float32, so its
float64 run uses the float32 table cast). Ours is correctly rounded and torch's float32 sin/cos is one ulp off
in some entries, an input difference that alone moves max|ours64 - ref32| by up to 9e-4 of fp64_dev (measured).
So the runs here use the reference's own table (`buffer/pe`), after asserting ours is within one ulp of it: then
ours64 and ref64 see identical inputs and (a) can be two-sided, |max|ours64 - ref32| - fp64_dev| <= 1e-6 fp64_dev.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.nets import loftr as loftr_module
from onepose_jax.nets import matcher as matcher_module
from onepose_jax.nets.configs import loftr_config_from_reference, matcher_config_from_reference
from onepose_jax.nets.loftr import LoFTR
from onepose_jax.nets.matcher import OnePosePlusMatcher
from onepose_jax.ops.encoding import sine_position_encoding

from ._load import KPT_TOL_PX, Fixture, build_loaded, fixture_config, fixture_state_dict, nchw_to_nhwc

# (b): our float32 may differ from our float64 by at most this factor times the reference's float32 noise
NOISE_FACTOR = 2.0
# (a): with identical inputs, ours64 and ref64 are two float64 computations in different operation orders; their
# difference is float64 rounding amplified like the float32 noise, about eps64 / eps32 = 2e-9 of fp64_dev. 1e-6
# of fp64_dev covers that 500 times over and is 85 times below the smallest float32 effect seen
# (8.5e-5 of fp64_dev: loftr_small conf with our own PE table).
F64_SLACK = 1e-6

FIXTURES = ("loftr_small", "onepose_small", "sfmloftr_small")

U32 = float(np.finfo(np.float32).eps) / 2  # float32 unit roundoff u = 2^-24
# XLA flushes float32 subnormals to zero: a conf entry whose softmax factor or product falls below the smallest
# normal may become 0, an absolute error under 2 TINY32; conf_ratio's absolute floor is twice that
TINY32 = float(np.finfo(np.float32).tiny)
CONF_FLOOR = 4 * TINY32


def coarse_logits(f0, f1, temperature: float) -> tuple[np.ndarray, np.ndarray]:
    """Dual-softmax logits s = f0 . f1 / (C T) [L, S] of one pair's final coarse features f0 [L, C], f1 [S, C],
    and A = |f0| . |f1| / (C T), the sum of magnitudes that bounds the rounding of s; both in float64."""
    f0, f1 = np.asarray(f0, np.float64), np.asarray(f1, np.float64)
    scale = 1.0 / (f0.shape[-1] * temperature)
    return f0 @ f1.T * scale, np.abs(f0) @ np.abs(f1).T * scale


def dual_softmax_f32_budget(f0, f1, temperature: float) -> float:
    """Bound on max |log conf32 - log conf| for ONE float32 evaluation of the dual softmax from given features.

    log conf_ij = 2 s_ij - LSE_j(s[:, j]) - LSE_i(s[i, :]) and the log-sum-exp is 1-Lipschitz in the max norm, so
    logit errors of at most d move log conf by at most 4 d (exactly, not to first order). Per logit,
    d = (sqrt(C) + 3) u A_max: the C-term float32 dot product rounds by <= sqrt(C) u A (rounding errors of a sum
    add as a random walk: the probabilistic bound of Higham & Mary 2019, SIAM J. Sci. Comput. 41(5)), and
    the two 1/sqrt(C) scalings and the 1/T one round once each. The softmax arguments s - max
    (|s - max| <= 2 max|s|) round by <= 2 u max|s|, which moves each log softmax by <= 4 u max|s|: 8 u max|s|
    for the two. exp (<= 2 ulp each), the sums of N terms (sqrt(N) u), the division and the product add
    (2 sqrt(N) + 19) u. With |s| ~ 370 (temperature 0.1, C = 64) this is 1.1e-3, 5 x the float32 error of the
    last stage measured with and without FMA (1.4e-4 to 2.4e-4); TF32-rounded features move log conf by
    0.04 to 0.08, 35 x more (the conf checks assert the margin)."""
    s, a = coarse_logits(f0, f1, temperature)
    c, n = np.shape(f0)[-1], max(s.shape)
    return float(4 * (np.sqrt(c) + 3) * U32 * a.max() + 8 * U32 * np.abs(s).max() + (2 * np.sqrt(n) + 19) * U32)


def conf_ratio(conf, ref, log_tol: float, *, above: float = 0.0) -> float:
    """max over entries of |conf - ref| / (max(conf, ref) (1 - exp(-log_tol)) + CONF_FLOOR): <= 1 when every
    entry has |log conf - log ref| <= log_tol, or is a flushed subnormal (whose ratio can reach 0.25). With
    `above`, only entries with max(conf, ref) >= above count (to print the margin of the normal ones)."""
    conf, ref = np.asarray(conf, np.float64), np.asarray(ref, np.float64)
    assert conf.shape == ref.shape, f"shape {conf.shape} != {ref.shape}"
    top = np.maximum(conf, ref)
    r = np.abs(conf - ref) / (top * -np.expm1(-log_tol) + CONF_FLOOR)
    return float(r[top >= above].max(initial=0.0))


def tf32_conf(f0, f1, temperature: float) -> np.ndarray:
    """The confidence matrix of f0 [L, C], f1 [S, C] with the features rounded to float16's 11-bit significand
    (TF32 matmul inputs, a GPU's default precision): a precision bug that the conf checks must reject."""
    from onepose_jax.nets.coarse_head import confidence

    def half(f):
        return jnp.asarray(np.asarray(f, np.float32).astype(np.float16).astype(np.float32))[None]

    return np.asarray(confidence(half(f0), half(f1), temperature))[0]


class Compared(NamedTuple):
    """One compared array: kind "feat" | "conf" | "expec" | "kpts", our float32 / float64 values, the
    reference's; for "conf", aux = (temperature, our float32 features f0, f1, our float64 features f0, f1)."""

    label: str
    kind: str
    ours32: np.ndarray
    ours64: np.ndarray
    ref32: np.ndarray
    dev: float
    aux: tuple = ()


class Result(NamedTuple):
    """Compared arrays and match-set checks (label, ours, reference) of one fixture, both dtypes."""

    compared: list[Compared]
    matches: list[tuple[str, np.ndarray, np.ndarray]]


def _cast_floats(tree, dtype):
    """Every floating leaf of a pytree cast to `dtype` (integer / bool leaves unchanged)."""
    return jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def _inputs_as(inputs: dict, dtype) -> dict:
    """Fixture inputs as jax arrays, floating ones cast to `dtype` in numpy (exact: they are float32 values)."""
    return {k: jnp.asarray(np.asarray(v, dtype) if np.issubdtype(np.asarray(v).dtype, np.floating) else v)
            for k, v in inputs.items()}


def _reference_pe(bb: Fixture, fixed: bool):
    """A stand-in for `sine_position_encoding` returning the fixture's float32 table `buffer/pe` as [h, w, C],
    after checking that our own table for the same size is within one float32 ulp of it."""
    table = np.ascontiguousarray(nchw_to_nhwc(bb["buffer/pe"])[0])
    h, w, c = table.shape
    np.testing.assert_array_max_ulp(np.asarray(sine_position_encoding(c, h, w, temp_bug_fix=fixed)), table, 1)

    def pe(d_model, hh, ww, *, temp_bug_fix, dtype=jnp.float32):
        assert (hh, ww, d_model, temp_bug_fix) == (h, w, c, fixed), (
            f"PE asked for {(hh, ww, d_model, temp_bug_fix)}, the fixture table is {(h, w, c, fixed)}")
        return jnp.asarray(table, dtype)

    return pe


def _run_both(model: nnx.Module, fn, inputs: dict, pe) -> dict[str, object]:
    """{"32": outputs, "64": outputs} of `fn(model, **inputs)` as numpy, the second with x64 on and all cast;
    both traced with `pe` as the networks' sine PE table."""
    jitted = nnx.jit(fn)
    with pytest.MonkeyPatch.context() as mp:
        for module in (loftr_module, matcher_module):
            mp.setattr(module, "sine_position_encoding", pe)
        out32 = jax.tree.map(np.asarray, jitted(model, **_inputs_as(inputs, np.float32)))
        with jax.enable_x64(True):
            graphdef, state = nnx.split(model)
            model64 = nnx.merge(graphdef, _cast_floats(state, jnp.float64))
            assert all(a.dtype == jnp.float64 for a in jax.tree.leaves(nnx.state(model64, (nnx.Param, nnx.BatchStat))))
            out64 = jax.tree.map(np.asarray, jitted(model64, **_inputs_as(inputs, np.float64)))
    return {"32": out32, "64": out64}


def _dev(fx: Fixture, name: str) -> float:
    dev = fx.meta["arrays"][name]["fp64_dev"]
    assert isinstance(dev, (int, float)) and dev > 0, f"{name}: fp64_dev not recorded ({dev!r})"
    return float(dev)


def _compare(label, kind, per: dict, field: str, fx: Fixture, key: str, n: int | None) -> Compared:
    take = (lambda a: a[0]) if n is None else (lambda a: a[0, :n])
    ref = fx[key] if kind != "conf" else fx[key][0]
    return Compared(label, kind, take(per["32"][field]), take(per["64"][field]), ref, _dev(fx, key))


def _coarse_compared(name: str, feats: dict, conf_per: dict, fx: Fixture, co: Fixture, temperature: float) -> list:
    """Compared entries of the final coarse features f0, f1 (`feats`: {dtype: {"f0", "f1"}}) against the
    reference's `loftr_coarse#0.0/1`, and of the confidence matrix, carrying the features its check needs."""
    f = {dt: (np.asarray(v["f0"])[0], np.asarray(v["f1"])[0]) for dt, v in feats.items()}
    out = [Compared(f"{name} coarse feat{k}", "feat", f["32"][k], f["64"][k], co[f"loftr_coarse#0.{k}"][0],
                    _dev(co, f"loftr_coarse#0.{k}")) for k in (0, 1)]
    conf = _compare(f"{name} conf", "conf", conf_per, "conf_matrix", fx, "data/conf_matrix", None)
    return out + [conf._replace(aux=(temperature, *f["32"], *f["64"]))]


def _match_rows(label, per: dict, fx: Fixture, run: str, pairs) -> list:
    """Match-set checks of one run in both dtypes: count, validity, and each (our field, reference key)."""
    n = fx[f"{run}/data/i_ids"].shape[0]
    rows = []
    for dt, out in per.items():
        rows.append((f"{label} {run} ({dt}) num", np.asarray([out["num"][0], out["valid"][0].sum()]), np.asarray([n, n])))
        rows += [(f"{label} {run} ({dt}) {field}", out[field][0, :n], fx[f"{run}/data/{key}"]) for field, key in pairs]
    return rows


# -- the three fixtures --------------------------------------------------------------------------------------


def _loftr(parity_dir, name: str) -> LoFTR:
    weights = parity_dir / f"{name}_weights.npz"
    return build_loaded(LoFTR, loftr_config_from_reference(fixture_config(weights)), fixture_state_dict(weights))


def _run_pair(parity_dir, name: str, fn, **extra) -> tuple[dict[str, object], float]:
    """Both runs of `fn` on the fixture's pair, and the model's dual-softmax temperature."""
    model = _loftr(parity_dir, name)
    bb = Fixture(parity_dir / f"{name}_backbone.npz")
    pe = _reference_pe(bb, model.config.temp_bug_fix)
    return _run_both(model, fn, dict(_pair(bb), **extra), pe), model.config.match_coarse.temperature


def _coarse_feats(m, image0, image1) -> dict:
    """Final coarse features of a LoFTR pair, the dual softmax's inputs (XLA merges the repeated stages)."""
    stage = m.coarse(m.features(image0, image1))
    return dict(f0=stage.feat_c0, f1=stage.feat_c1)


def _pair(bb: Fixture) -> dict:
    return dict(image0=nchw_to_nhwc(bb["input/image0"]), image1=nchw_to_nhwc(bb["input/image1"]))


def _loftr_runs(m, image0, image1, thrs):
    return [m(image0, image1, thr=thrs[k])._asdict() for k in range(thrs.shape[0])], _coarse_feats(m, image0, image1)


def _run_loftr_small(parity_dir) -> Result:
    thrs = (0.2, 0.0)
    fx = Fixture(parity_dir / "loftr_small_match.npz")
    outs, temperature = _run_pair(parity_dir, "loftr_small", _loftr_runs, thrs=np.asarray(thrs))
    first = {dt: o[0][0] for dt, o in outs.items()}
    compared = _coarse_compared("loftr_small", {dt: o[1] for dt, o in outs.items()}, first, fx,
                                Fixture(parity_dir / "loftr_small_coarse.npz"), temperature)
    matches = []
    for k, thr in enumerate(thrs):
        run, per = f"thr{thr:g}", {dt: o[0][k] for dt, o in outs.items()}
        n = fx[f"{run}/data/i_ids"].shape[0]
        compared += [_compare(f"loftr_small {run} expec_f", "expec", per, "expec_f", fx, f"{run}/data/expec_f", n),
                     _compare(f"loftr_small {run} mkpts1_f", "kpts", per, "mkpts1_f", fx, f"{run}/data/mkpts1_f", n)]
        matches += _match_rows("loftr_small", per, fx, run, [(f, f) for f in (
            "i_ids", "j_ids", "mkpts0_c", "mkpts1_c", "mkpts0_f")])
    return Result(compared, matches)


def _matcher_runs(m, query_image, keypoints3d, desc3d_coarse, desc3d_fine, query_scale_xy, thrs):
    stage = m.coarse(m.features(query_image)[0], m.encode_points(keypoints3d, desc3d_coarse))
    return [m(query_image, keypoints3d, desc3d_coarse, desc3d_fine, query_scale_xy=query_scale_xy,
              thr=thrs[k])._asdict() for k in range(thrs.shape[0])], dict(f0=stage.desc3d, f1=stage.desc2d)


def _run_onepose_small(parity_dir) -> Result:
    thrs = (0.1, 0.0)
    weights = parity_dir / "onepose_small_weights.npz"
    model = build_loaded(OnePosePlusMatcher, matcher_config_from_reference(fixture_config(weights)),
                         fixture_state_dict(weights))
    bb = Fixture(parity_dir / "onepose_small_backbone.npz")
    inputs = dict(
        query_image=nchw_to_nhwc(bb["input/query_image"]),
        keypoints3d=bb["input/keypoints3d"],
        desc3d_coarse=np.transpose(bb["input/descriptors3d_coarse_db"], (0, 2, 1)),
        desc3d_fine=np.transpose(bb["input/descriptors3d_db"], (0, 2, 1)),
        query_scale_xy=bb["input/query_image_scale"][:, ::-1].copy(),  # reference (h, w) -> our (x, y)
        thrs=np.asarray(thrs),
    )
    outs = _run_both(model, _matcher_runs, inputs, _reference_pe(bb, model.config.temp_bug_fix))
    fx = Fixture(parity_dir / "onepose_small_match.npz")
    first = {dt: o[0][0] for dt, o in outs.items()}
    compared = _coarse_compared("onepose_small", {dt: o[1] for dt, o in outs.items()}, first, fx,
                                Fixture(parity_dir / "onepose_small_coarse.npz"), model.config.match_coarse.temperature)
    matches = []
    for k, thr in enumerate(thrs):
        run, per = f"thr{thr:g}", {dt: o[0][k] for dt, o in outs.items()}
        n = fx[f"{run}/data/i_ids"].shape[0]
        compared += [
            _compare(f"onepose_small {run} expec_f", "expec", per, "expec_f", fx, f"{run}/data/expec_f", n),
            _compare(f"onepose_small {run} mkpts_query_f", "kpts", per, "mkpts_query_f", fx,
                     f"{run}/data/mkpts_query_f", n)]
        matches += _match_rows("onepose_small", per, fx, run, [
            ("i_ids", "i_ids"), ("j_ids", "j_ids"), ("mkpts_query_c", "mkpts_query_c"), ("mkpts_3d", "mkpts_3d_db")])
    return Result(compared, matches)


def _sfm_runs(m, image0, image1, kpts0, kpts1, thrs):
    coarse = [m.match_coarse_only(image0, image1, thr=thrs[k])._asdict() for k in range(thrs.shape[0])]
    r = m.refine(image0, image1, kpts0, kpts1)
    return coarse, dict(i_ids=r.i_ids, j_ids=r.j_ids, mkpts0_f=r.mkpts0_f, mkpts1_f=r.mkpts1_f,
                        expec_f=r.expec_f), _coarse_feats(m, image0, image1)


def _run_sfmloftr_small(parity_dir) -> Result:
    thrs = (0.2, 0.0)
    rf = Fixture(parity_dir / "sfmloftr_small_refine.npz")
    outs, temperature = _run_pair(parity_dir, "sfmloftr_small", _sfm_runs, kpts0=rf["refine/input/mkpts0_c"][None],
                                  kpts1=rf["refine/input/mkpts1_c"][None], thrs=np.asarray(thrs))
    fx = Fixture(parity_dir / "sfmloftr_small_match.npz")
    first = {dt: o[0][0] for dt, o in outs.items()}
    compared = _coarse_compared("sfmloftr_small", {dt: o[2] for dt, o in outs.items()}, first, fx,
                                Fixture(parity_dir / "sfmloftr_small_coarse.npz"), temperature)
    matches = []
    for k, thr in enumerate(thrs):
        per = {dt: o[0][k] for dt, o in outs.items()}
        matches += _match_rows("sfmloftr_small", per, fx, f"coarse_thr{thr:g}", [(f, f) for f in (
            "i_ids", "j_ids", "mkpts0_c", "mkpts1_c")])
    ref = {dt: o[1] for dt, o in outs.items()}
    compared += [_compare("sfmloftr_small refine expec_f", "expec", ref, "expec_f", rf, "refine/data/expec_f", None),
                 _compare("sfmloftr_small refine mkpts1_f", "kpts", ref, "mkpts1_f", rf, "refine/data/mkpts1_f", None)]
    for dt, r in ref.items():  # the refine mode's cells and reference points are exact
        matches += [(f"sfmloftr_small refine ({dt}) {f}", r[f][0], rf[f"refine/data/{f}"])
                    for f in ("i_ids", "j_ids", "mkpts0_f")]
    return Result(compared, matches)


_RUNNERS = {"loftr_small": _run_loftr_small, "onepose_small": _run_onepose_small,
            "sfmloftr_small": _run_sfmloftr_small}


@pytest.fixture(scope="module")
def results(parity_dir):
    """name -> Result, each fixture's two runs computed once per module on first use."""
    cache: dict[str, Result] = {}

    def get(name: str) -> Result:
        if name not in cache:
            cache[name] = _RUNNERS[name](parity_dir)
        return cache[name]

    return get


# -- checks --------------------------------------------------------------------------------------------------


def _max_abs(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape, f"shape {a.shape} != {b.shape}"
    return float(np.abs(a - b).max()) if a.size else 0.0


@pytest.mark.parametrize("name", FIXTURES)
def test_float64_run_is_float64(results, name):
    """The x64 run really computed in float64 (and the plain run in float32): no silent downcast to float32."""
    for c in results(name).compared:
        assert c.ours64.dtype == np.float64, f"{c.label}: float64 run returned {c.ours64.dtype}"
        assert c.ours32.dtype == np.float32, f"{c.label}: float32 run returned {c.ours32.dtype}"


@pytest.mark.parametrize("name", FIXTURES)
def test_float64_equals_reference_float64(results, name):
    """(a) max|ours64 - ref32| = fp64_dev (to F64_SLACK) for the coarse features, conf, expec_f and fine
    keypoints: ours64 = ref64."""
    failed = []
    for c in results(name).compared:
        d = _max_abs(c.ours64, c.ref32)
        print(f"\n{c.label}: max|ours64 - ref32| = {d:.6g}, fp64_dev = {c.dev:.6g} (ratio {d / c.dev:.7f})", end="")
        if abs(d - c.dev) > F64_SLACK * c.dev:
            failed.append(f"{c.label}: max|ours64 - ref32| {d:.7g} != fp64_dev {c.dev:.7g} (ratio {d / c.dev:.7f})")
    assert not failed, "\n".join(failed)


def conf_log_tol(temperature: float, f0_32, f1_32, f0_64, f1_64) -> float:
    """Bound on max |log conf32 - log conf64| for our two runs: the logits' difference caused by our features'
    float32 noise (exact, in float64), times 4 (see `dual_softmax_f32_budget`), plus the float32 budget of
    the dual softmax itself (the float64 run's own rounding is 5e8 times smaller)."""
    s32, _ = coarse_logits(f0_32, f1_32, temperature)
    s64, _ = coarse_logits(f0_64, f1_64, temperature)
    return 4 * float(np.abs(s32 - s64).max()) + dual_softmax_f32_budget(f0_32, f1_32, temperature)


@pytest.mark.parametrize("name", FIXTURES)
def test_float32_noise_within_reference_noise(results, name):
    """(b) max|ours32 - ours64| <= 2 fp64_dev (coarse features, expec_f) or <= KPT_TOL_PX (fine keypoints, px);
    conf within `conf_log_tol` of the float64 run, entry by entry, while TF32-rounded features are rejected.

    Catches a float32 precision bug (reduced-precision matmuls, a cancelling formulation, a half-precision
    intermediate): those multiply some array's float32 noise by 10 to 10^4, the features' or expec_f's past
    2 fp64_dev and the conf's past its budget (TF32-rounded features exceed it ~35-fold, checked here)."""
    failed = []
    for c in results(name).compared:
        d = _max_abs(c.ours32, c.ours64)
        info = (f"\n{c.label}: max|ours32 - ours64| = {d:.4g} ({d / c.dev:.2f} x fp64_dev {c.dev:.4g}), "
                f"max|ours32 - ref32| = {_max_abs(c.ours32, c.ref32):.4g}")
        if c.kind == "conf":
            tol = conf_log_tol(*c.aux)
            ratio = conf_ratio(c.ours32, c.ours64, tol)
            tf32 = conf_ratio(tf32_conf(c.aux[1], c.aux[2], c.aux[0]), c.ours64, tol)
            print(f"{info}, |log conf32 - log conf64| <= {tol:.3g}: worst entry {ratio:.3f} x that, worst of those "
                  f">= 1e-30 {conf_ratio(c.ours32, c.ours64, tol, above=1e-30):.3f} x (TF32-rounded features: "
                  f"{tf32:.3g} x)", end="")
            if ratio > 1:
                failed.append(f"{c.label}: an entry's |log conf32 - log conf64| is {ratio:.3g} x the bound {tol:.3g}")
            if tf32 <= 10:
                failed.append(f"{c.label}: TF32-rounded features only {tf32:.3g} x the bound: the check is too loose")
            continue
        tol = KPT_TOL_PX if c.kind == "kpts" else NOISE_FACTOR * c.dev
        print(f"{info}, tol {tol:.3g}", end="")
        if d > tol:
            failed.append(f"{c.label}: max|ours32 - ours64| {d:.4g} > {tol:.4g}")
    assert not failed, "\n".join(failed)


@pytest.mark.parametrize("name", FIXTURES)
def test_match_sets_identical(results, name):
    """(c) match ids, counts and coarse keypoints equal the reference's in both dtypes, every threshold."""
    for label, ours, ref in results(name).matches:
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(ref), err_msg=label)
