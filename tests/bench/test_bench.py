"""Smoke test of the speed-benchmark harness at tiny sizes: ours and torch agree, the records are complete.

No assertion on speed (docs/architecture.md: measure in benchmarks, never in timed tests). The matcher
case needs a checkout of zju3dv/OnePose_Plus_Plus (model code), found at $ONEPOSE_REFERENCE_REPO or /tmp/opp;
it is skipped where none is present. The cases need the parity extra (torch, kornia, einops).
"""

import copy
import dataclasses
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from onepose_jax.bench import flops as bench_flops
from onepose_jax.bench.cases import loftr_case, matcher_case
from onepose_jax.bench.runner import BenchSettings, markdown_table, run_case
from onepose_jax.nets.backbone import ResNetFPN
from onepose_jax.nets.configs import LOFTR_OUTDOOR, MATCHER, BackboneConfig

REFERENCE_REPO = Path(os.environ.get("ONEPOSE_REFERENCE_REPO", "/tmp/opp"))
SETTINGS = BenchSettings(repeats=2, warmup=0, stages=True)
KW = dict(dtype="float32", precision="highest", max_matches="auto", seed=3)


def _check_record(res, kpt_tol_px=1e-3, stages=True):
    a = res.agreement
    assert a["matches_torch"] > 0, "thr 0 on a structured input must give matches"
    assert a["same_match_set"] and a["matches_common"] == a["matches_torch"], a
    assert a["slots_K"] >= a["matches_torch"]
    assert a["conf_max_abs_diff"] <= 1e-4 * max(a["conf_max"], 1.0)
    assert a["kpts_max_diff_px"] <= kpt_tol_px
    assert res.compile_s > 0 and np.isfinite(res.ratio) and res.ratio > 0
    assert len(res.ours["runs"]) == len(res.torch["runs"]) == SETTINGS.repeats
    assert res.flops["analytic_ours"] > 0 and res.flops["xla"] > 0
    if stages:
        assert set(res.stages) == {"ours", "torch"} and res.stages["torch"]["backbone"] > 0
        assert set(res.stages["ours"]) == {"backbone", "coarse+dual_softmax", "dual_softmax", "match+fine", "total"}


def test_loftr_case_agrees_with_kornia():
    pytest.importorskip("torch")
    pytest.importorskip("kornia")
    sizes = dict(d_model=32, nhead=4, d_fine=16, fine_nhead=4, initial_dim=16, block_dims=(16, 24, 32),
                 n_coarse_layers=2)
    res = run_case(loftr_case("0", (64, 96), sizes, **KW), SETTINGS)
    _check_record(res)
    assert res.info["preset"] == "LOFTR_OUTDOOR" and res.info["thr"] == 0.0
    table = markdown_table({"machine": bench_flops.machine_info(), "results": [res.__dict__]})
    assert res.name in table and json.dumps(res.__dict__, default=float)


@pytest.mark.skipif(not (REFERENCE_REPO / "src" / "models" / "OnePosePlus").is_dir(),
                    reason=f"no OnePose_Plus_Plus checkout at {REFERENCE_REPO} (set ONEPOSE_REFERENCE_REPO)")
def test_matcher_case_agrees_with_reference():
    pytest.importorskip("torch")
    pytest.importorskip("einops")
    from onepose_jax.bench.reference_torch import ONEPOSE_DEFAULT_CONFIG

    cfg = copy.deepcopy(ONEPOSE_DEFAULT_CONFIG)
    cfg["loftr_backbone"]["resnetfpn"].update(initial_dim=16, block_dims=[16, 24, 32])
    cfg["keypoints_encoding"].update(descriptor_dim=32, keypoints_encoder=[8, 16])
    cfg["loftr_coarse"].update(d_model=32, nhead=4, layer_iter_n=1)
    cfg["loftr_fine"].update(d_model=16, nhead=4)
    settings = BenchSettings(repeats=2, warmup=0, stages=False)
    res = run_case(matcher_case(REFERENCE_REPO, 96, "0", (64, 64), cfg, **KW), settings)
    _check_record(res, stages=False)
    assert res.info["n_points"] == 96 and res.flops["analytic_torch"] <= res.flops["analytic_ours"]


def test_backbone_flop_count_matches_xla():
    """The analytic conv count of the backbone agrees with XLA's cost analysis to 2 %.

    XLA counts only the kernel taps inside the image (zero padding excluded) and adds the element-wise work;
    at 256 x 384 both effects are about 1 %."""
    cfg = BackboneConfig(initial_dim=16, block_dims=(16, 24, 32))
    model = nnx.eval_shape(lambda: ResNetFPN(cfg, rngs=nnx.Rngs(0)))  # shapes suffice for the cost analysis
    g, s = nnx.split(model)
    x = jax.ShapeDtypeStruct((2, 256, 384, 1), jnp.float32)
    cost = jax.jit(lambda s, x: nnx.merge(g, s)(x)).lower(s, x).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    ours = bench_flops.backbone_flops(cfg, 256, 384, batch=2)
    assert abs(ours / float(cost["flops"]) - 1.0) <= 0.02


def test_flop_counts_scale_and_peak():
    m = bench_flops.matcher_flops(MATCHER, 512, 512, 2000, 64)
    # the reference sizes: backbone ~ 252 GFLOP at 512x512 (SPEC 1.3 layer sizes), similarity 2*N*L*C
    assert m["similarity"] == 2 * 2000 * 4096 * 256
    assert m["total"] == sum(v for k, v in m.items() if k != "total")
    assert bench_flops.matcher_flops(MATCHER, 512, 512, 2000, 128)["fine"] == 2 * m["fine"]
    lo = bench_flops.loftr_flops(LOFTR_OUTDOOR, 480, 640, 0)
    assert lo["backbone"] == bench_flops.backbone_flops(LOFTR_OUTDOOR.backbone, 480, 640, batch=2)
    info = bench_flops.machine_info()
    assert info["cores"] >= 1 and info["peak_gflops_bf16"] >= info["peak_gflops_fp32"] >= 0


def test_settings_reject_bad_values():
    with pytest.raises(ValueError, match="dtype"):
        BenchSettings(dtype="float16")
    with pytest.raises(ValueError, match="models"):
        BenchSettings(models=("superglue",))
    with pytest.raises(ValueError, match="repeats"):
        BenchSettings(repeats=0)


def test_bfloat16_switch_makes_convs_and_dots_bf16():
    from onepose_jax.bench.cases import _bf16_matmuls

    model = nnx.eval_shape(lambda: ResNetFPN(BackboneConfig(initial_dim=8, block_dims=(8, 8, 8)), rngs=nnx.Rngs(0)))
    _bf16_matmuls(model)
    g, s = nnx.split(model)
    hlo = jax.jit(lambda s, x: nnx.merge(g, s)(x)).lower(s, jnp.zeros((1, 32, 32, 1))).as_text()
    convs = [line for line in hlo.splitlines() if "convolution" in line]
    assert convs and all("bf16" in line for line in convs)


def test_cli_refuses_bad_arguments(tmp_path, capsys):
    from onepose_jax.cli.main import main

    assert main(["bench", "nets", "--models", "matcher"]) == 2  # a command-line error
    assert "--reference-repo" in capsys.readouterr().err
    assert main(["bench", "nets", "--reference-repo", str(tmp_path)]) == 1
    assert "not a OnePose_Plus_Plus checkout" in capsys.readouterr().err
    assert main(["bench", "nets", "--max-matches", "-3"]) == 2
    assert main(["bench", "nets", "--max-matches", "many"]) == 2  # not a number: tyro's parse error


def test_reference_matcher_config_round_trips():
    from onepose_jax.bench.reference_torch import reference_matcher_config
    from onepose_jax.nets.configs import MATCHER_TINY, matcher_config_from_reference

    for cfg in (MATCHER, MATCHER_TINY):
        assert matcher_config_from_reference(reference_matcher_config(cfg)) == cfg
    odd = dataclasses.replace(MATCHER_TINY, coarse=dataclasses.replace(MATCHER_TINY.coarse, layer_names=("cross", "self")))
    assert reference_matcher_config(odd)["loftr_coarse"]["layer_iter_n"] == 1


@pytest.mark.skipif(not (REFERENCE_REPO / "src").is_dir(), reason=f"no OnePose_Plus_Plus checkout at {REFERENCE_REPO}")
def test_pose_bench_runs_our_weights_in_the_reference_with_the_same_matches(tmp_path):
    """`onepose bench pose`: a (random) tiny matcher's weights in the reference model give the same matches and
    the same PnP pose as ours on a rendered query frame and a made-up object model."""
    from types import SimpleNamespace

    from onepose_jax.bench.pose import bench_pose, markdown_summary
    from onepose_jax.data.synth import PRESETS, load_bundled, render_capture
    from onepose_jax.nets.configs import MATCHER_TINY
    from onepose_jax.nets.matcher import OnePosePlusMatcher

    spec = next(o.spec for o in load_bundled().objects if o.spec.name == "cereal")
    cfg = dataclasses.replace(PRESETS["tiny"], frames=2, test_frames=2, crop_size=128, full_size=(160, 128))
    render_capture(spec, tmp_path / "cap", seed=2, config=cfg)
    rng = np.random.default_rng(0)
    n = 300
    model = SimpleNamespace(points=rng.uniform(-0.05, 0.05, (n, 3)), num_points=n, side=128,
                            desc_coarse=rng.standard_normal((n, 96)), desc_fine=rng.standard_normal((n, 32)))
    net = OnePosePlusMatcher(dataclasses.replace(MATCHER_TINY, match_coarse=dataclasses.replace(
        MATCHER_TINY.match_coarse, thr=0.0)), rngs=nnx.Rngs(0))
    net.eval()
    out = bench_pose(REFERENCE_REPO, net, model, tmp_path / "cap" / "cereal-2", frames=1,
                     settings=BenchSettings(repeats=1, warmup=0, stages=True), log=lambda s: None)
    [row] = out["frames"]
    a = row["agreement"]
    assert a["matches_torch"] > 0 and a["same_match_set"] and a["kpts_max_diff_px"] < 1e-2, a
    assert row["pnp_status"]["ours"] == row["pnp_status"]["torch"]
    if row["pose_diff"] is not None:
        assert row["pose_diff"]["R_deg"] < 0.1 and row["pose_diff"]["t_m"] < 1e-3
    s = out["summary"]
    assert s["frame_ours_s"] == pytest.approx(s["matcher_ours_s"] + s["pnp_ours_s"])
    assert set(s["stages_ours"]) >= {"backbone", "total"} and s["stages_torch"]["backbone"] > 0
    assert "matcher + PnP" in markdown_summary(out)


def test_sfm_bench_names_what_it_needs(tmp_path, capsys):
    """`onepose bench sfm` without a model folder, with a folder that is no checkout, or on a folder that is no
    reconstruction: one line each, before any work."""
    from onepose_jax.bench.sfm import load_run
    from onepose_jax.cli.main import main

    assert main(["bench", "sfm", "--reference-repo", str(tmp_path)]) == 2
    assert "bench sfm needs --reference-repo and --model" in capsys.readouterr().err
    assert main(["bench", "sfm", "--reference-repo", str(tmp_path), "--model", str(tmp_path)]) == 1
    assert "is not a OnePose_Plus_Plus checkout" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="report.json is missing"):
        load_run(tmp_path)
