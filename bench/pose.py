"""Per-frame pose estimation speed against the torch reference: the matcher plus PnP, side by side on the same
inputs (`onepose bench pose`, docs/benchmarks.md).

The inputs are real: an object model's points and averaged features and the gt-box query crops of a sequence.
Both sides run the same weights: our matcher's parameters (`nets.convert.to_torch_state_dict`) loaded into the
reference `OnePosePlus_model` built at the same sizes (`bench.reference_torch.reference_matcher_config`), and
the same N points (no padding) and coarse threshold. Per frame, interleaved run by run (`bench.runner`): the
matcher forward of each side (ours jitted, with K match slots sized to the reference's match count), the
reference's PnP-RANSAC on each side's matches (`ops.pnp.ransac_pnp`: the same OpenCV call), our refinement on
ours, the stage times of both networks and the agreement of their matches and poses.
"""

from __future__ import annotations

import statistics
from functools import partial
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
from onepose_jax.bench.cases import MatcherCase
from onepose_jax.bench.runner import BenchSettings, run_case, time_interleaved


class PoseCase(MatcherCase):
    """A `MatcherCase` whose weights are a trained matcher's and whose inputs are an object model and one query
    crop at a time (`set_query`)."""

    def __init__(self, reference_repo, net, model, **kw):
        import torch
        from onepose_jax.bench.cases import Case
        from onepose_jax.bench.reference_torch import load_onepose_reference, reference_matcher_config
        from onepose_jax.nets.convert import to_torch_state_dict

        Case.__init__(self, **kw)
        self.config = net.config
        ref_cfg = reference_matcher_config(self.config)
        self.torch_model = load_onepose_reference(reference_repo, ref_cfg)
        sd = to_torch_state_dict(net)
        missing, unexpected = self.torch_model.load_state_dict({k: torch.from_numpy(np.asarray(v)) for k, v in sd.items()},
                                                               strict=False)
        if unexpected or [k for k in missing if not k.endswith("num_batches_tracked")]:
            raise ValueError(f"our matcher's parameters do not fit the reference model: missing {missing}, "
                             f"unexpected {unexpected}")
        self.thr = self.config.match_coarse.thr
        self.torch_model.coarse_matching.thr = self.thr
        self.sd = {k: v.detach().numpy() for k, v in self.torch_model.state_dict().items()}
        self.points = (np.asarray(model.points, np.float32)[None], np.asarray(model.desc_coarse, np.float32)[None],
                       np.asarray(model.desc_fine, np.float32)[None])
        self.n = model.num_points
        self.info.update(model="OnePosePlusMatcher (our weights) / OnePosePlus_model", n_points=self.n, thr=self.thr)

    def set_query(self, image: np.ndarray, name: str) -> None:
        """The next query crop [H, W] float32 in [0, 1]."""
        import torch

        kp, dc, df = self.points
        self.hw = tuple(image.shape)
        self.torch_in = {"query_image": torch.from_numpy(image[None, None].copy()),
                         "query_image_scale": torch.ones(1, 2), "keypoints3d": torch.from_numpy(kp),
                         "descriptors3d_coarse_db": torch.from_numpy(dc.transpose(0, 2, 1).copy()),
                         "descriptors3d_db": torch.from_numpy(df.transpose(0, 2, 1).copy())}
        self.ours_in = (jnp.asarray(image[None, :, :, None]), jnp.asarray(kp), jnp.asarray(dc), jnp.asarray(df))
        self.name = f"{name} {self.hw[0]}x{self.hw[1]} N={self.n}"


def bench_pose(reference_repo: str | Path, net, model, seq_dir: str | Path, *, frames: int = 4, side: int | None = None,
               settings: BenchSettings | None = None, log=print) -> dict[str, Any]:
    """`frames` evenly spaced gt-box crops of `seq_dir` at the object model's side (`side`, where given, must equal it): each side's matcher forward and PnP per frame
    (module docstring); returns {"frames": [per-frame dict], "summary": medians over frames and the ratios}."""
    from onepose_jax.ops.geometry import pose_errors
    from onepose_jax.ops.pnp import ransac_pnp
    from onepose_jax.pose.estimate import refine_padded
    from onepose_jax.pose.matchers import resolve_side
    from onepose_jax.pose.query import query_views

    settings = settings or BenchSettings(repeats=3, warmup=1)
    side = resolve_side(model.side, side)
    views = list(query_views(seq_dir, side))
    pick = np.unique(np.linspace(0, len(views) - 1, min(frames, len(views))).round().astype(int)).tolist()
    case = PoseCase(reference_repo, net, model, dtype=settings.dtype, precision=settings.precision,
                    max_matches=settings.max_matches, seed=settings.seed)
    rows = []
    for i in pick:
        name, image, K, _ = views[i]
        case.set_query(image, f"frame {name}")
        res = run_case(case, settings)  # compiles for this frame's match count bucket, times both matchers
        ours_out, ref_out = case.ours_forward(), case.torch_forward()
        n = int(ours_out.num[0])
        m_ours = (np.asarray(ours_out.mkpts_3d[0][:n]), np.asarray(ours_out.mkpts_query_f[0][:n]))
        m_ref = (ref_out["mkpts_3d_db"].numpy(), ref_out["mkpts_query_f"].numpy())
        pnp = {"ours": partial(ransac_pnp, *m_ours, K), "torch": partial(ransac_pnp, *m_ref, K)}
        t_pnp = time_interleaved(pnp, settings.repeats, settings.warmup)
        p_ours, p_ref = pnp["ours"](), pnp["torch"]()
        t_ref = None
        if p_ours.ok and p_ours.inliers.sum() >= 3:
            X, x = m_ours[0][p_ours.inliers], m_ours[1][p_ours.inliers]
            refine = partial(refine_padded, p_ours.T_cam_obj, X, x, K)
            refine()  # its compilation
            t_ref = time_interleaved({"r": refine}, settings.repeats, settings.warmup)["r"]["median"]
        pose_diff = None
        if p_ours.ok and p_ref.ok:
            pose_diff = dict(zip(("R_deg", "t_m"), (float(v) for v in pose_errors(p_ours.T_cam_obj, p_ref.T_cam_obj)),
                                 strict=True))
        row = {"frame": name, "matcher_ours_s": res.ours["median"], "matcher_torch_s": res.torch["median"],
               "pnp_ours_s": t_pnp["ours"]["median"], "pnp_torch_s": t_pnp["torch"]["median"], "refine_ours_s": t_ref,
               "compile_s": res.compile_s, "stages": res.stages, "agreement": res.agreement,
               "pnp_status": {"ours": p_ours.status, "torch": p_ref.status},
               "inliers": {"ours": int(p_ours.inliers.sum()), "torch": int(p_ref.inliers.sum())},
               "pose_diff": pose_diff}
        row["frame_ours_s"] = row["matcher_ours_s"] + row["pnp_ours_s"]
        row["frame_torch_s"] = row["matcher_torch_s"] + row["pnp_torch_s"]
        rows.append(row)
        log(f"[bench pose] frame {name}: matcher ours {row['matcher_ours_s'] * 1e3:.1f} ms, torch "
            f"{row['matcher_torch_s'] * 1e3:.1f} ms; PnP ours {row['pnp_ours_s'] * 1e3:.1f} ms, torch "
            f"{row['pnp_torch_s'] * 1e3:.1f} ms; matches {res.agreement['matches_ours']}/"
            f"{res.agreement['matches_torch']} ({res.agreement['matches_common']} common); pose diff {pose_diff}")
    med = lambda key: statistics.median(r[key] for r in rows)  # noqa: E731
    summary = {k: med(k) for k in ("matcher_ours_s", "matcher_torch_s", "pnp_ours_s", "pnp_torch_s",
                                   "frame_ours_s", "frame_torch_s")}
    summary["matcher_ratio"] = summary["matcher_ours_s"] / summary["matcher_torch_s"]
    summary["frame_ratio"] = summary["frame_ours_s"] / summary["frame_torch_s"]
    refines = [r["refine_ours_s"] for r in rows if r["refine_ours_s"] is not None]
    summary["refine_ours_s"] = statistics.median(refines) if refines else None
    for side in ("ours", "torch"):
        stages = [r["stages"][side] for r in rows if r["stages"].get(side)]
        if stages:
            summary[f"stages_{side}"] = {k: statistics.median(s[k] for s in stages) for k in stages[0]}
    return {"frames": rows, "summary": summary, "points": case.n, "side": side}


def markdown_summary(out: dict[str, Any]) -> str:
    """`bench_pose`'s medians over frames as a markdown table (milliseconds) and the stage times."""
    s = out["summary"]
    ms = lambda v: "-" if v is None else f"{1000 * v:.1f}"  # noqa: E731
    lines = ["| per frame (median) | ours (ms) | reference (ms) | ours / reference |", "| --- | --- | --- | --- |",
             f"| matcher forward | {ms(s['matcher_ours_s'])} | {ms(s['matcher_torch_s'])} | {s['matcher_ratio']:.2f} |",
             f"| PnP-RANSAC on its matches | {ms(s['pnp_ours_s'])} | {ms(s['pnp_torch_s'])} | "
             f"{s['pnp_ours_s'] / s['pnp_torch_s']:.2f} |",
             f"| matcher + PnP | {ms(s['frame_ours_s'])} | {ms(s['frame_torch_s'])} | {s['frame_ratio']:.2f} |",
             f"| our refinement (no counterpart) | {ms(s['refine_ours_s'])} | - | - |"]
    for side in ("ours", "torch"):
        if f"stages_{side}" in s:
            lines.append(f"\nstages {side} (ms): " + ", ".join(f"{k} {1000 * v:.1f}" for k, v in s[f"stages_{side}"].items()))
    return "\n".join(lines)
