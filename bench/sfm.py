"""The keypoint-free SfM's stages against the torch reference's, side by side on the same inputs
(`onepose bench sfm`, docs/benchmarks.md).

The inputs are a finished `onepose reconstruct` run: its capture (read again with the run's own settings) and
its stage outputs (pairs, coarse matches, tracks, fine targets). Both sides hold the same LoFTR weights: ours
and the reference's `LoFTR_for_OnePose_Plus` built at the same sizes (`bench.reference_torch`). Stage by stage,
interleaved round by round (`bench.runner.time_interleaved`), each side doing the same work:

- coarse: every pair's coarse-only matches. Ours: each image's backbone once (`sfm.features.backbone_maps`),
  then the pairs batched through one jitted program (`sfm.reconstruct.coarse_match_pairs`); the reference:
  its forward in coarse-only mode pair by pair, as its `coarse_match_worker` runs it. Agreement: the matched
  cells of every pair.
- fine: every track's fine targets. Ours: `sfm.refine.fine_match_tracks` on the cached maps; the reference:
  its refine-mode forward (coarse keypoints given) once per (reference image, other image) group, which
  recomputes both backbones. Agreement: the refined pixels.
- depth: every track's depth. Ours: the vmapped Levenberg-Marquardt (`sfm.depth_solve`); the reference: its
  CPU optimiser, `FirstOrderSolve` (Adam, lr 3e-2, up to 1000 steps with its early stop) on `depth_residual`,
  float64 both. Agreement: each side's final cost under one residual (ours), and the depths.

COLMAP's triangulation is the same pycolmap call on both sides and is not timed. Our compile time is reported
apart (a warm-up round runs before timing, for both sides).
"""

from __future__ import annotations

import json
import time
from dataclasses import fields
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from onepose_jax.bench.runner import time_interleaved


def _run_config(report: dict):
    from onepose_jax.sfm.depth_solve import DepthSolveConfig
    from onepose_jax.sfm.reconstruct import ReconstructConfig

    raw = dict(report["config"])
    depth = raw.pop("depth", {})
    depth = DepthSolveConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in depth.items()})
    names = {f.name for f in fields(ReconstructConfig)}
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.items() if k in names}
    return ReconstructConfig(**kw, depth=depth)


def load_run(model_dir: str | Path, capture: str | Path | None = None):
    """(capture, config, stage outputs) of a finished `onepose reconstruct` run in `model_dir`."""
    from onepose_jax.sfm.reconstruct import read_capture

    model_dir = Path(model_dir)
    report_path = model_dir / "report.json"
    if not report_path.is_file():
        raise FileNotFoundError(f"{model_dir} is not an `onepose reconstruct` output: {report_path} is missing")
    report = json.loads(report_path.read_text())
    config = _run_config(report)
    stages = {}
    need = ("pairs", "coarse", "keypoints", "triangulate") + (("fine", "depth") if config.refine else ())
    for name in need:
        path = model_dir / "stages" / f"{name}.npz"
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing (rerun `onepose reconstruct` on this folder)")
        with np.load(path, allow_pickle=False) as z:
            stages[name] = {k: z[k] for k in z.files if k != "_key"}
    cap = read_capture(capture if capture is not None else report["capture"], config)
    return cap, config, stages, report


def _torch(a: np.ndarray, dtype=None):
    import torch

    return torch.from_numpy(np.array(a, dtype=dtype))  # a copy: the reference writes into its inputs


def _cells(m: np.ndarray) -> set:
    return {tuple(r) for r in np.round(np.asarray(m)[:, :4], 3).tolist()}


def bench_sfm(reference_repo: str | Path, loftr, model_dir: str | Path, *, capture: str | Path | None = None,
              max_pairs: int | None = None, repeats: int = 1, warmup: int = 1, log=print) -> dict[str, Any]:
    """Time our SfM stages and the reference's on one reconstruction (module docstring); returns
    {"stages": {name: times and agreement}, "total": both sides' sums and their ratio, "inputs": counts}."""
    import jax
    import jax.numpy as jnp
    import torch
    from onepose_jax.bench.reference_torch import load_sfm_loftr_reference, reference_depth_optimiser
    from onepose_jax.sfm.depth_solve import residuals, solve_depths
    from onepose_jax.sfm.features import backbone_maps
    from onepose_jax.sfm.reconstruct import coarse_match_pairs, split_ragged
    from onepose_jax.sfm.refine import depth_tracks, fine_match_tracks, track_groups
    from scipy.spatial.transform import Rotation

    cap, config, st, report = load_run(model_dir, capture)
    pairs = st["pairs"]["pairs"].reshape(-1, 2)
    matches = split_ragged(st["coarse"]["matches"], st["coarse"]["offsets"])
    if max_pairs is not None:
        pairs, matches = pairs[:max_pairs], matches[:max_pairs]
    thr = loftr.config.match_coarse.thr if config.coarse_thr is None else config.coarse_thr
    ref_c = load_sfm_loftr_reference(reference_repo, loftr, fine=False)
    ref_c.coarse_matching.thr = thr
    images = cap.images
    out: dict[str, Any] = {"inputs": {"model": str(model_dir), "capture": str(cap.path), "frames": len(images),
                                      "image_hw": list(images.shape[1:]), "pairs": int(len(pairs)),
                                      "weights": report.get("weights")}, "stages": {}}

    # ---- coarse
    used = np.unique(pairs)
    state: dict[str, Any] = {}

    def ours_coarse():
        maps = backbone_maps(loftr, images[used], chunk=8)
        full = tuple(np.zeros((len(images),) + m.shape[1:], m.dtype) for m in maps)
        for f, m in zip(full, maps, strict=True):
            f[used] = m
        state["maps"] = full
        state["ours_coarse"] = coarse_match_pairs(loftr, full, pairs, thr)

    def torch_coarse():
        res = []
        with torch.no_grad():
            for i, j in pairs:
                data = {"image0": _torch(images[i][None, None]), "image1": _torch(images[j][None, None])}
                ref_c(data)
                res.append(np.c_[data["mkpts0_f"].numpy(), data["mkpts1_f"].numpy(), data["mconf"].numpy()])
        state["torch_coarse"] = res

    t0 = time.perf_counter()
    ours_coarse()
    compile_coarse = time.perf_counter() - t0
    t = time_interleaved({"ours": ours_coarse, "torch": torch_coarse}, repeats, warmup)
    same = [_cells(a) == _cells(b) for a, b in zip(state["ours_coarse"], state["torch_coarse"], strict=True)]
    n_o, n_t = (sum(len(m) for m in state[k]) for k in ("ours_coarse", "torch_coarse"))
    common = sum(len(_cells(a) & _cells(b)) for a, b in zip(state["ours_coarse"], state["torch_coarse"], strict=True))
    out["stages"]["coarse"] = {"ours_s": t["ours"]["median"], "torch_s": t["torch"]["median"],
                               "first_call_s": compile_coarse, "pairs_per_s_ours": len(pairs) / t["ours"]["median"],
                               "pairs_per_s_torch": len(pairs) / t["torch"]["median"],
                               "agreement": {"pairs_identical": int(sum(same)), "pairs": len(pairs),
                                             "matches_ours": n_o, "matches_torch": n_t, "matches_common": common}}
    log(f"[bench sfm] coarse, {len(pairs)} pairs: ours {t['ours']['median']:.2f} s, torch "
        f"{t['torch']['median']:.2f} s; identical match sets on {sum(same)}/{len(pairs)} pairs")

    if not config.refine:
        return _totals(out)
    maps = state["maps"] if max_pairs is None else backbone_maps(loftr, images, chunk=8)
    kps = split_ragged(st["keypoints"]["keypoints"], st["keypoints"]["kp_offsets"])
    tr, fm = st["triangulate"], st["fine"]
    obs_point, obs_image, obs_kp, ref = tr["obs_point"], tr["obs_image"], tr["obs_kp"], fm["ref_row"]

    # ---- fine: the same (reference image, other image) groups on both sides
    xy, groups = track_groups(kps, obs_point, obs_image, obs_kp, ref)
    ref_of_row = ref[obs_point]
    others = np.nonzero(ref_of_row != np.arange(len(obs_point)))[0]
    ref_f = load_sfm_loftr_reference(reference_repo, loftr, fine=True)

    def ours_fine():
        state["ours_fine"] = fine_match_tracks(loftr, maps, kps, obs_point, obs_image, obs_kp, ref)

    def torch_fine():
        target = xy.copy()
        with torch.no_grad():
            for (a, b), rows in groups.items():
                rows = np.asarray(rows)
                data = {"image0": _torch(images[a][None, None]), "image1": _torch(images[b][None, None]),
                        "mkpts0_c": _torch(xy[ref_of_row[rows]], np.float32), "mkpts1_c": _torch(xy[rows], np.float32)}
                ref_f(data)
                target[rows] = data["mkpts1_f"].numpy()
        state["torch_fine"] = target

    t0 = time.perf_counter()
    ours_fine()
    compile_fine = time.perf_counter() - t0
    t = time_interleaved({"ours": ours_fine, "torch": torch_fine}, repeats, warmup)
    diff = np.abs(state["ours_fine"][others] - state["torch_fine"][others])
    out["stages"]["fine"] = {"ours_s": t["ours"]["median"], "torch_s": t["torch"]["median"], "first_call_s": compile_fine,
                             "groups": len(groups), "observations": int(len(others)),
                             "agreement": {"max_px": float(diff.max()) if diff.size else 0.0,
                                           "median_px": float(np.median(diff)) if diff.size else 0.0}}
    log(f"[bench sfm] fine, {len(groups)} image pairs, {len(others)} observations: ours {t['ours']['median']:.2f} s, "
        f"torch {t['torch']['median']:.2f} s; refined pixels differ by at most {out['stages']['fine']['agreement']['max_px']:.2g} px")

    # ---- depth: the same residuals, our tracks laid out as the reference's rows
    target = state["ours_fine"]
    tracks = depth_tracks(tr["points"], cap.K, cap.T_cam_obj, obs_point, obs_image, xy, target, ref)
    solve_cfg = config.depth
    aa = Rotation.from_matrix(cap.T_cam_obj[:, :3, :3].astype(np.float64)).as_rotvec()
    pose = np.concatenate([aa, cap.T_cam_obj[:, :3, 3]], 1)  # [N, 6]: the reference's angle-axis world->camera
    has_other = np.bincount(obs_point[others], minlength=len(tr["points"])) > 0
    var_of_point = np.cumsum(has_other) - 1
    rows = others[has_other[obs_point[others]]]
    ref_img_row = obs_image[ref_of_row[rows]]
    solve, depth_residual = reference_depth_optimiser(reference_repo)
    consts = [_torch(pose[ref_img_row], np.float64), _torch(pose[obs_image[rows]], np.float64),
              _torch(cap.K[ref_img_row], np.float64), _torch(cap.K[obs_image[rows]], np.float64),
              _torch(xy[ref_of_row[rows]], np.float64), _torch(xy[rows], np.float64), _torch(target[rows], np.float64)]
    index = torch.from_numpy(var_of_point[obs_point[rows]])

    def ours_depth():
        state["ours_depth"] = solve_depths(tracks, solve_cfg)

    def torch_depth():
        d0 = _torch(tracks.depth0[has_other][:, None], np.float64)
        (d,) = solve([d0], consts, [index], partial(depth_residual, mode="geometry_error"),
                     optimization_cfgs={"lr": 3e-2, "optimizer": "Adam", "max_steps": 1000})
        state["torch_depth"] = d.numpy()[:, 0]

    t0 = time.perf_counter()
    ours_depth()
    compile_depth = time.perf_counter() - t0
    t = time_interleaved({"ours": ours_depth, "torch": torch_depth}, repeats, warmup)
    with jax.enable_x64(True):
        fields64 = [jnp.asarray(np.asarray(x, bool if k == "valid" else np.float64))
                    for k, x in zip(tracks._fields, tracks, strict=True) if k != "depth0"]
        sel = [f[has_other] for f in fields64]
        cost = jax.jit(jax.vmap(lambda d, *trk: 0.5 * jnp.sum(residuals(d, trk) ** 2)))
        c0 = np.asarray(cost(jnp.asarray(tracks.depth0[has_other]), *sel))
        c_ours = np.asarray(cost(jnp.asarray(state["ours_depth"].depth[has_other]), *sel))
        c_torch = np.asarray(cost(jnp.asarray(state["torch_depth"]), *sel))
    rel = np.abs(state["ours_depth"].depth[has_other] - state["torch_depth"]) / np.abs(tracks.depth0[has_other])
    out["stages"]["depth"] = {"ours_s": t["ours"]["median"], "torch_s": t["torch"]["median"], "first_call_s": compile_depth,
                              "tracks": int(has_other.sum()), "residual_rows": int(len(rows)),
                              "agreement": {"cost_start": float(c0.sum()), "cost_ours": float(c_ours.sum()),
                                            "cost_torch": float(c_torch.sum()),
                                            "tracks_ours_lower": int((c_ours < c_torch - 1e-9).sum()),
                                            "tracks_torch_lower": int((c_torch < c_ours - 1e-9).sum()),
                                            "depth_rel_diff_median": float(np.median(rel))}}
    log(f"[bench sfm] depth, {int(has_other.sum())} tracks: ours {t['ours']['median']:.2f} s, torch "
        f"{t['torch']['median']:.2f} s; total cost {c0.sum():.4g} -> ours {c_ours.sum():.4g}, torch {c_torch.sum():.4g}")
    return _totals(out)


def _totals(out: dict) -> dict:
    s = out["stages"]
    ours, ref = sum(v["ours_s"] for v in s.values()), sum(v["torch_s"] for v in s.values())
    for v in s.values():
        v["ratio"] = v["ours_s"] / v["torch_s"]
    out["total"] = {"ours_s": ours, "torch_s": ref, "ratio": ours / ref, "speedup": ref / ours,
                    "first_call_s": sum(v["first_call_s"] for v in s.values())}
    return out


def markdown_summary(out: dict[str, Any]) -> str:
    """`bench_sfm`'s stages as a markdown table (seconds) with the agreement of each."""
    rows = ["| stage | work | ours (s) | reference (s) | ours / reference | agreement |", "| --- | --- | --- | --- | --- | --- |"]
    s = out["stages"]
    if "coarse" in s:
        a = s["coarse"]["agreement"]
        rows.append(f"| coarse matching (+ our backbone once per image) | {a['pairs']} pairs | {s['coarse']['ours_s']:.2f} | "
                    f"{s['coarse']['torch_s']:.2f} | {s['coarse']['ratio']:.3f} | identical matches on "
                    f"{a['pairs_identical']}/{a['pairs']} pairs ({a['matches_common']}/{a['matches_torch']} common) |")
    if "fine" in s:
        f = s["fine"]
        rows.append(f"| fine matching (refine mode) | {f['groups']} image pairs, {f['observations']} obs. | {f['ours_s']:.2f} | "
                    f"{f['torch_s']:.2f} | {f['ratio']:.3f} | max {f['agreement']['max_px']:.2g} px, median "
                    f"{f['agreement']['median_px']:.2g} px |")
    if "depth" in s:
        d = s["depth"]
        a = d["agreement"]
        rows.append(f"| depth solve (ours LM, reference Adam) | {d['tracks']} tracks | {d['ours_s']:.2f} | {d['torch_s']:.2f} | "
                    f"{d['ratio']:.3f} | cost {a['cost_start']:.4g} -> ours {a['cost_ours']:.4g}, reference "
                    f"{a['cost_torch']:.4g} |")
    tot = out["total"]
    rows.append(f"| **total** | | {tot['ours_s']:.2f} | {tot['torch_s']:.2f} | {tot['ratio']:.3f} "
                f"({tot['speedup']:.1f}x faster) | |")
    rows.append(f"\nour first calls (compiles included), not in the table: {tot['first_call_s']:.1f} s")
    return "\n".join(rows)
