"""The benchmark's cases: one network, one input size, one threshold, ours and the torch reference side by side.

`matcher_case` pairs our `OnePosePlusMatcher` with the reference `OnePosePlus_model` (built from a checkout by
`bench.reference_torch`); `loftr_case` pairs our `LoFTR` with kornia's. Both sides get one random torch init
with re-drawn BatchNorm / LayerNorm statistics (so identity norms cannot hide a mismatch), mapped to our
params by `nets.convert.load_state_dict`, and the same inputs.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from onepose_jax.bench import flops as bench_flops
from onepose_jax.nets.coarse_head import confidence
from onepose_jax.nets.configs import (
    LOFTR_OUTDOOR,
    MATCHER,
    loftr_config_from_reference,
    matcher_config_from_reference,
)
from onepose_jax.nets.convert import load_state_dict
from onepose_jax.nets.points import point_bucket


def randomize_norms(model, seed: int) -> None:
    """Re-draw every BatchNorm2d / LayerNorm affine and running statistic of a torch model (in place)."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for mod in model.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.weight.uniform_(0.5, 1.5, generator=gen)
                mod.bias.uniform_(-0.2, 0.2, generator=gen)
                mod.running_mean.uniform_(-0.2, 0.2, generator=gen)
                mod.running_var.uniform_(0.5, 1.5, generator=gen)
            elif isinstance(mod, torch.nn.LayerNorm):
                mod.weight.uniform_(0.5, 1.5, generator=gen)
                mod.bias.uniform_(-0.2, 0.2, generator=gen)


def test_image(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """An 8-bit-quantised grey image [h, w] in [0, 1]: blocky low-frequency structure plus pixel noise."""
    coarse = rng.random((h // 16 + 1, w // 16 + 1))
    base = np.kron(coarse, np.ones((16, 16)))[:h, :w]
    img = 0.8 * base + 0.2 * rng.random((h, w))
    return (np.round(img * 255) / 255).astype(np.float32)


def _bf16_matmuls(model: nnx.Module) -> None:
    """Mixed precision: every Conv / Linear computes in bfloat16 (inputs and kernels cast per call)."""
    for _, mod in nnx.iter_modules(model):
        if isinstance(mod, (nnx.Conv, nnx.Linear)):
            mod.dtype = jnp.bfloat16


def _build_ours(cls, config, state_dict, dtype: str):
    model = nnx.eval_shape(lambda: cls(config, rngs=nnx.Rngs(0)))
    load_state_dict(model, state_dict)
    if dtype == "bfloat16":
        _bf16_matmuls(model)
    graphdef, state = nnx.split(model)
    return graphdef, jax.device_put(state)


def _median_time(fn, repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def _agreement(out_i, out_j, out_kpts, n_ours: int, k: int, ref_i, ref_j, ref_kpts, conf_o, conf_t) -> dict:
    """Conf matrix max |diff|, match counts, the matches (i, j) both sides found, keypoint max |diff| over them."""
    n = min(n_ours, k)
    pairs_o = {(int(a), int(b)): r for r, (a, b) in enumerate(zip(out_i[:n], out_j[:n], strict=True))}
    common = [(pairs_o[(int(a), int(b))], r) for r, (a, b) in enumerate(zip(ref_i, ref_j, strict=True))
              if (int(a), int(b)) in pairs_o]
    kdiff = None
    if common:
        ro, rt = (np.asarray(x) for x in zip(*common, strict=True))
        kdiff = float(np.abs(np.asarray(out_kpts)[ro] - np.asarray(ref_kpts)[rt]).max())
    return {"conf_max_abs_diff": float(np.abs(np.asarray(conf_o, np.float32) - conf_t).max()),
            "conf_max": float(conf_t.max()), "matches_torch": len(ref_i), "matches_ours": n_ours,
            "matches_common": len(common), "same_match_set": n_ours == len(ref_i) == len(common),
            "kpts_max_diff_px": kdiff, "slots_K": k}


class _StageClock:
    """Forward pre/post hooks on named torch submodules: seconds spent in each group during one forward."""

    def __init__(self, model, groups: dict[str, tuple[str, ...]]):
        self.model, self.groups, self.totals, self._start, self._hooks = model, groups, {}, {}, []

    def __enter__(self):
        for group, names in self.groups.items():
            for name in names:
                mod = getattr(self.model, name, None)
                if mod is None:
                    continue
                self._hooks.append(mod.register_forward_pre_hook(partial(self._pre, name)))
                self._hooks.append(mod.register_forward_hook(partial(self._post, name, group)))
        return self

    def _pre(self, name, *_):
        self._start[name] = time.perf_counter()

    def _post(self, name, group, *_):
        self.totals[group] = self.totals.get(group, 0.0) + time.perf_counter() - self._start[name]

    def __exit__(self, *exc):
        for h in self._hooks:
            h.remove()


class Case:
    """Shared machinery; subclasses set the models and inputs and define the forward passes."""

    name: str
    torch_stage_groups: dict[str, tuple[str, ...]]

    def __init__(self, *, dtype: str, precision: str, max_matches, seed: int):
        self.dtype, self.precision, self.max_matches, self.seed = dtype, precision, max_matches, seed
        self.compile_s, self.xla_flops, self.k = float("nan"), None, None
        self.info: dict = {"dtype": dtype, "matmul_precision": precision}

    def slots(self, n_ref: int, default: int) -> int:
        """Our static match slots K: the bucket of the reference's match count ("auto"), the default or a number."""
        if self.max_matches == "auto":
            return min(point_bucket(n_ref), default)
        return default if self.max_matches is None else int(self.max_matches)

    def _compile(self, fn, *args):
        with jax.default_matmul_precision(self.precision):
            t0 = time.perf_counter()
            compiled = jax.jit(fn).lower(*args).compile()
            self.compile_s = time.perf_counter() - t0
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        self.xla_flops = float(cost["flops"]) if cost and "flops" in cost else None
        return compiled

    def _stage(self, fn, *args):
        with jax.default_matmul_precision(self.precision):
            return jax.jit(fn).lower(*args).compile()

    def torch_stage_times(self, repeats: int, warmup: int) -> dict[str, float]:
        """Median seconds per stage group of the torch forward (hooks), plus the forward's total."""
        for _ in range(warmup):
            self.torch_forward()
        per_run = []
        for _ in range(repeats):
            with _StageClock(self.torch_model, self.torch_stage_groups) as clock:
                t0 = time.perf_counter()
                self.torch_forward()
                total = time.perf_counter() - t0
            per_run.append(dict(clock.totals, total=total))
        return {k: statistics.median(r.get(k, 0.0) for r in per_run) for k in per_run[0]}


class MatcherCase(Case):
    """OnePose++ 2D-3D matcher at `MATCHER` sizes: one h x w query against n_points random 3D points."""

    torch_stage_groups = {
        "backbone": ("backbone",),
        "coarse_transformer": ("dense_pos_encoding", "kpt_3d_pos_encoding", "loftr_coarse"),
        "coarse_matching": ("coarse_matching",),
        "fine": ("fine_preprocess", "loftr_fine", "fine_matching"),
    }

    def __init__(self, reference_repo, n_points: int, thr: str, hw=(512, 512), reference_config=None, **kw):
        super().__init__(**kw)
        import torch
        from onepose_jax.bench.reference_torch import ONEPOSE_DEFAULT_CONFIG, load_onepose_reference

        torch.manual_seed(self.seed)
        self.torch_model = load_onepose_reference(reference_repo, reference_config)
        randomize_norms(self.torch_model, self.seed + 1)
        self.config = matcher_config_from_reference(reference_config or ONEPOSE_DEFAULT_CONFIG)
        if reference_config is None and self.config != MATCHER:
            raise ValueError("eval.reference_torch.ONEPOSE_DEFAULT_CONFIG no longer describes MATCHER")
        self.thr = self.config.match_coarse.thr if thr == "config" else float(thr)
        self.torch_model.coarse_matching.thr = self.thr
        self.sd = {k: v.detach().numpy() for k, v in self.torch_model.state_dict().items()}
        rng = np.random.default_rng(self.seed + 2)
        self.hw, self.n = tuple(hw), n_points
        img = test_image(rng, *self.hw)
        kp = rng.uniform(-0.1, 0.1, (1, n_points, 3)).astype(np.float32)
        dc = rng.standard_normal((1, n_points, self.config.coarse.d_model)).astype(np.float32)
        df = rng.standard_normal((1, n_points, self.config.fine.d_model)).astype(np.float32)
        self.torch_in = {"query_image": torch.from_numpy(img[None, None]), "query_image_scale": torch.ones(1, 2),
                         "keypoints3d": torch.from_numpy(kp),
                         "descriptors3d_coarse_db": torch.from_numpy(dc.transpose(0, 2, 1).copy()),
                         "descriptors3d_db": torch.from_numpy(df.transpose(0, 2, 1).copy())}
        self.ours_in = (jnp.asarray(img[None, :, :, None]), jnp.asarray(kp), jnp.asarray(dc), jnp.asarray(df))
        self.name = f"matcher {self.hw[0]}x{self.hw[1]} N={n_points} thr={self.thr:g}"
        self.info.update(model="OnePosePlusMatcher / OnePosePlus_model", preset="MATCHER", image_hw=self.hw,
                         n_points=n_points, thr=self.thr)

    def torch_forward(self):
        import torch

        data = dict(self.torch_in)
        with torch.no_grad():
            self.torch_model(data)
        return data

    def compile(self, ref) -> None:
        from onepose_jax.nets.matcher import OnePosePlusMatcher

        lc = (self.hw[0] // 8) * (self.hw[1] // 8)
        self.k = self.slots(int(ref["i_ids"].numel()), min(self.n, lc))
        cfg = dataclasses.replace(self.config, match_coarse=dataclasses.replace(self.config.match_coarse,
                                                                                max_matches=self.k))
        self.graphdef, self.state = _build_ours(OnePosePlusMatcher, cfg, self.sd, self.dtype)
        self.info.update(max_matches=self.k, n_torch_matches=int(ref["i_ids"].numel()))
        g, thr = self.graphdef, self.thr
        self.fn = self._compile(lambda s, *x: nnx.merge(g, s)(*x, thr=thr), self.state, *self.ours_in)

    def ours_forward(self):
        return jax.block_until_ready(self.fn(self.state, *self.ours_in))

    def compare(self, ref) -> dict:
        out = self.ours_forward()
        return _agreement(np.asarray(out.i_ids[0]), np.asarray(out.j_ids[0]), out.mkpts_query_f[0], int(out.num[0]),
                          self.k, ref["i_ids"].numpy(), ref["j_ids"].numpy(), ref["mkpts_query_f"].numpy(),
                          out.conf_matrix[0], ref["conf_matrix"][0].numpy())

    def flops(self) -> dict:
        ours = bench_flops.matcher_flops(self.config, *self.hw, self.n, self.k)
        ref = bench_flops.matcher_flops(self.config, *self.hw, self.n, self.info["n_torch_matches"])
        return {"xla": self.xla_flops, "analytic_ours": ours["total"], "analytic_torch": ref["total"],
                "analytic_stages_ours": ours}

    def stage_times(self, repeats: int, warmup: int) -> dict:
        g, thr, hw = self.graphdef, self.thr, self.hw
        img, kp, dc, df = self.ours_in
        temp = self.config.match_coarse.temperature
        bb = self._stage(lambda s, x: nnx.merge(g, s).features(x), self.state, img)
        cmap, fmap = bb(self.state, img)
        co = self._stage(lambda s, c, k, d: nnx.merge(g, s).coarse(c, nnx.merge(g, s).encode_points(k, d)),
                         self.state, cmap, kp, dc)
        st = co(self.state, cmap, kp, dc)
        ds = self._stage(lambda a, b: confidence(a, b, temp), st.desc3d, st.desc2d)

        def match_fine(s, conf, fmap, df):
            m = nnx.merge(g, s)
            mm = m.match_coarse(conf, (hw[0] // 8, hw[1] // 8), None, thr)
            return m.fine(fmap, df, mm.i_ids, mm.j_ids, hw[1] // 8)

        mf = self._stage(match_fine, self.state, st.conf_matrix, fmap, df)
        run = lambda f, *a: (lambda: jax.block_until_ready(f(*a)))  # noqa: E731
        ours = {"backbone": _median_time(run(bb, self.state, img), repeats, warmup),
                "coarse+dual_softmax": _median_time(run(co, self.state, cmap, kp, dc), repeats, warmup),
                "dual_softmax": _median_time(run(ds, st.desc3d, st.desc2d), repeats, warmup),
                "match+fine": _median_time(run(mf, self.state, st.conf_matrix, fmap, df), repeats, warmup),
                "total": _median_time(self.ours_forward, repeats, warmup)}
        return {"ours": ours, "torch": self.torch_stage_times(repeats, warmup)}


def matcher_case(reference_repo, n_points: int, thr: str, hw=(512, 512), reference_config=None,
                 **kw) -> MatcherCase:
    """The matcher case (see `MatcherCase`); thr "config" (0.1) or a number as a string; reference_config a
    reference model config dict (default: the reference's inference config, our `MATCHER`)."""
    return MatcherCase(reference_repo, n_points, thr, hw, reference_config, **kw)


class LoFTRCase(Case):
    """LoFTR at `LOFTR_OUTDOOR` sizes against kornia's LoFTR: one h x w pair (image1 = image0 shifted by whole
    coarse cells plus noise, so mutual nearest neighbours exist even with random weights)."""

    torch_stage_groups = {
        "backbone": ("backbone",),
        "coarse_transformer": ("pos_encoding", "loftr_coarse"),
        "coarse_matching": ("coarse_matching",),
        "fine": ("fine_preprocess", "loftr_fine", "fine_matching"),
    }

    def __init__(self, thr: str, hw=(480, 640), sizes: dict | None = None, **kw):
        super().__init__(**kw)
        import torch
        from onepose_jax.bench.reference_torch import kornia_loftr_config, load_kornia_loftr

        self.thr_config = LOFTR_OUTDOOR.match_coarse.thr
        self.thr = self.thr_config if thr == "config" else float(thr)
        torch_cfg = kornia_loftr_config(thr=self.thr, **(sizes or {}))
        torch.manual_seed(self.seed)
        self.torch_model = load_kornia_loftr(torch_cfg)
        randomize_norms(self.torch_model, self.seed + 1)
        self.config = loftr_config_from_reference(torch_cfg)
        if not sizes and dataclasses.replace(self.config, match_coarse=LOFTR_OUTDOOR.match_coarse) != LOFTR_OUTDOOR:
            raise ValueError("kornia_loftr_config() no longer describes LOFTR_OUTDOOR")
        self.sd = {k: v.detach().numpy() for k, v in self.torch_model.state_dict().items()}
        self.seen = {}
        self.torch_model.coarse_matching.register_forward_hook(lambda m, i, o: self.seen.update(i[2]))
        rng = np.random.default_rng(self.seed + 2)
        self.hw = tuple(hw)
        img0 = test_image(rng, *self.hw)
        img1 = 0.9 * np.roll(img0, shift=(16, -24), axis=(0, 1)) + 0.1 * rng.random(self.hw)
        img1 = (np.round(img1 * 255) / 255).astype(np.float32)
        self.torch_in = {"image0": torch.from_numpy(img0[None, None]), "image1": torch.from_numpy(img1[None, None])}
        self.ours_in = (jnp.asarray(img0[None, :, :, None]), jnp.asarray(img1[None, :, :, None]))
        self.name = f"loftr {self.hw[0]}x{self.hw[1]} pair thr={self.thr:g}"
        self.info.update(model="LoFTR / kornia.feature.LoFTR", preset="LOFTR_OUTDOOR", image_hw=self.hw, thr=self.thr)

    def torch_forward(self):
        import torch

        with torch.no_grad():
            out = self.torch_model(dict(self.torch_in))
        return dict(out, conf_matrix=self.seen["conf_matrix"], i_ids=self.seen["i_ids"], j_ids=self.seen["j_ids"])

    def compile(self, ref) -> None:
        from onepose_jax.nets.loftr import LoFTR

        lc = (self.hw[0] // 8) * (self.hw[1] // 8)
        self.k = self.slots(int(ref["i_ids"].numel()), lc)
        cfg = dataclasses.replace(self.config, match_coarse=dataclasses.replace(self.config.match_coarse,
                                                                                max_matches=self.k))
        self.graphdef, self.state = _build_ours(LoFTR, cfg, self.sd, self.dtype)
        self.info.update(max_matches=self.k, n_torch_matches=int(ref["i_ids"].numel()))
        g, thr = self.graphdef, self.thr
        self.fn = self._compile(lambda s, a, b: nnx.merge(g, s)(a, b, thr=thr), self.state, *self.ours_in)

    def ours_forward(self):
        return jax.block_until_ready(self.fn(self.state, *self.ours_in))

    def compare(self, ref) -> dict:
        out = self.ours_forward()
        return _agreement(np.asarray(out.i_ids[0]), np.asarray(out.j_ids[0]), out.mkpts1_f[0], int(out.num[0]), self.k,
                          ref["i_ids"].numpy(), ref["j_ids"].numpy(), ref["keypoints1"].numpy(),
                          out.conf_matrix[0], ref["conf_matrix"][0].numpy())

    def flops(self) -> dict:
        ours = bench_flops.loftr_flops(self.config, *self.hw, self.k)
        ref = bench_flops.loftr_flops(self.config, *self.hw, self.info["n_torch_matches"])
        return {"xla": self.xla_flops, "analytic_ours": ours["total"], "analytic_torch": ref["total"],
                "analytic_stages_ours": ours}

    def stage_times(self, repeats: int, warmup: int) -> dict:
        g, thr = self.graphdef, self.thr
        a, b = self.ours_in
        temp = self.config.match_coarse.temperature
        bb = self._stage(lambda s, a, b: nnx.merge(g, s).features(a, b), self.state, a, b)
        feats = bb(self.state, a, b)
        co = self._stage(lambda s, f: nnx.merge(g, s).coarse(f), self.state, feats)
        st = co(self.state, feats)
        ds = self._stage(lambda x, y: confidence(x, y, temp), st.feat_c0, st.feat_c1)

        def match_fine(s, feats, st):
            m = nnx.merge(g, s)
            cm = m.match_coarse(st.conf_matrix, feats, thr=thr)
            return m.fine(feats, cm.i_ids, cm.j_ids, st)

        mf = self._stage(match_fine, self.state, feats, st)
        run = lambda f, *x: (lambda: jax.block_until_ready(f(*x)))  # noqa: E731
        ours = {"backbone": _median_time(run(bb, self.state, a, b), repeats, warmup),
                "coarse+dual_softmax": _median_time(run(co, self.state, feats), repeats, warmup),
                "dual_softmax": _median_time(run(ds, st.feat_c0, st.feat_c1), repeats, warmup),
                "match+fine": _median_time(run(mf, self.state, feats, st), repeats, warmup),
                "total": _median_time(self.ours_forward, repeats, warmup)}
        return {"ours": ours, "torch": self.torch_stage_times(repeats, warmup)}


def loftr_case(thr: str, hw=(480, 640), sizes: dict | None = None, **kw) -> LoFTRCase:
    """The LoFTR case (see `LoFTRCase`); thr "config" (0.2) or a number as a string; sizes: keyword arguments
    of `bench.reference_torch.kornia_loftr_config` (default: the official outdoor sizes, our `LOFTR_OUTDOOR`)."""
    return LoFTRCase(thr, hw, sizes, **kw)
