"""Where pose accuracy goes: per frame the cause of a miss, and the oracle figures that locate the loss
(`onepose evaluate-poses --analyse`, docs/pose.md).

For each gt-box query frame of a sequence with true poses, the matcher's matches are checked against the true
pose (a match is correct when its point projects within the PnP threshold of its pixel) and solved four ways
with the same PnP settings:

- as estimated (`pose.estimate.solve_frame` with the configured refinement, the matches found in the same
  batches as `pose.estimate.estimate_sequence` finds them);
- without the refinement (PnP's own pose: the refinement's ablation);
- on the correct matches only (the ceiling under perfect outlier rejection: what the matches allow);
- with the coarse cells' positions in place of the fine stage's (the fine stage's ablation, where the matcher is
  the network: `pose.matchers.MatchSelection(keypoints="coarse")`).

A frame succeeds at `success` (5 cm and 5 degrees). A missed frame gets one cause, the first that applies:
"too-few-matches" (fewer matches than PnP's minimum), "too-few-correct" (fewer correct matches than that:
no outlier rejection could solve it), "degenerate" (the points or inliers on one line), "no-consensus" (PnP found
no pose), "wrong-consensus" (PnP's pose misses and fewer than half of its inliers are correct: the outliers won),
"refinement-worse" (PnP's pose succeeds, the refined one does not), "imprecise" (a consensus of mostly correct
matches that still misses: the matches' accuracy).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from onepose_jax.pose.estimate import EstimateConfig, FrameRecord, solve_frame
from onepose_jax.pose.matchers import Matcher2D3D, PerImage, as_matcher_2d3d, resolve_side
from onepose_jax.pose.query import query_views

CAUSES = ("too-few-matches", "too-few-correct", "degenerate", "no-consensus", "wrong-consensus",
          "refinement-worse", "imprecise")
#: the oracle and ablation columns of `analyse_sequence`, in table order
VARIANTS = ("estimated", "no-refine", "correct-only", "coarse")


def _succeeds(T: np.ndarray | None, T_gt: np.ndarray, cm: float, deg: float) -> bool:
    from onepose_jax.ops.geometry import pose_errors

    if T is None:
        return False
    R_err, t_err = pose_errors(np.asarray(T), T_gt)
    return bool(R_err < deg and t_err * 100 < cm)


def _cause(est: FrameRecord, correct: np.ndarray, inliers_correct: float, config: EstimateConfig,
           ok_pnp: bool) -> str:
    if est.matches < config.pnp.min_matches:
        return "too-few-matches"
    if int(correct.sum()) < config.pnp.min_matches:
        return "too-few-correct"
    if est.status.startswith("degenerate"):
        return "degenerate"
    if est.T_cam_obj is None:
        return "no-consensus"
    if not ok_pnp and inliers_correct < 0.5:
        return "wrong-consensus"
    if ok_pnp:
        return "refinement-worse"
    return "imprecise"


def analyse_sequence(match: Matcher2D3D | PerImage, seq_dir: str | Path, config: EstimateConfig | None = None,
                     *, coarse: Matcher2D3D | PerImage | None = None,
                     success: tuple[float, float] = (5.0, 5.0)) -> list[dict[str, Any]]:
    """Per-frame analysis rows of a sequence's gt-box frames (module docstring): frame, matches, correct,
    inliers, inliers_correct (the share of PnP's inliers that are correct), cause (None where the frame
    succeeds) and, per variant of `VARIANTS`, whether it succeeds (`coarse` only where a coarse matcher is
    given). success: (cm, deg)."""
    from onepose_jax.ops.geometry import reprojection_errors
    from onepose_jax.ops.pnp import ransac_pnp

    config = EstimateConfig() if config is None else config
    match = as_matcher_2d3d(match)
    side = resolve_side(match.side, config.side)
    cm, deg = success
    views = list(query_views(seq_dir, side))
    found = []  # in batches, as `pose.estimate.estimate_sequence` matches (so "estimated" is its result)
    for start in range(0, len(views), config.batch):
        found += match.batch(np.stack([v.image for v in views[start:start + config.batch]]))
    rows = []
    for view, (pts, pix) in zip(views, found, strict=True):
        correct = reprojection_errors(pts, pix, view.K, view.T_cam_obj) < config.pnp.threshold_px
        pnp = ransac_pnp(pts, pix, view.K, config.pnp)  # one seeded solve: PnP's own pose, and the estimate's start
        est = solve_frame(view.name, pts, pix, view.K, config, 0.0, pnp=pnp)
        oracle = solve_frame(view.name, pts[correct], pix[correct], view.K, config, 0.0)
        ok = {"estimated": _succeeds(est.T_cam_obj, view.T_cam_obj, cm, deg),
              "no-refine": _succeeds(pnp.T_cam_obj, view.T_cam_obj, cm, deg),
              "correct-only": _succeeds(oracle.T_cam_obj, view.T_cam_obj, cm, deg)}
        if coarse is not None:
            pc, xc = as_matcher_2d3d(coarse)(view.image)
            ok["coarse"] = _succeeds(solve_frame(view.name, pc, xc, view.K, config, 0.0).T_cam_obj, view.T_cam_obj,
                                     cm, deg)
        share = float(correct[pnp.inliers].mean()) if pnp.ok and pnp.inliers.any() else 0.0
        cause = None if ok["estimated"] else _cause(est, correct, share, config, ok["no-refine"])
        rows.append({"frame": view.name, "matches": int(len(pts)), "correct": int(correct.sum()),
                     "inliers": int(est.inliers), "inliers_correct": share, "cause": cause, "success": ok})
    return rows


def summarize_analysis(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Frames, the success rate of each variant, the count of each cause, and the mean correct matches."""
    n = len(rows)
    variants = [v for v in VARIANTS if rows and v in rows[0]["success"]]
    causes = Counter(r["cause"] for r in rows if r["cause"] is not None)
    return {"frames": n, "rates": {v: sum(r["success"][v] for r in rows) / n if n else 0.0 for v in variants},
            "causes": {c: int(causes.get(c, 0)) for c in CAUSES},
            "correct_per_frame": float(np.mean([r["correct"] for r in rows])) if n else 0.0}


def analysis_table(per_object: dict[str, dict[str, Any]]) -> str:
    """Markdown table: per object (and the mean over objects) the variants' success rates in %, then the count
    of frames per cause."""
    if not per_object:
        raise ValueError("no objects to tabulate")
    variants = list(next(iter(per_object.values()))["rates"])
    head = ["object", "frames", "correct / frame", *variants, *CAUSES]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]

    def row(name: str, s: dict[str, Any]) -> str:
        cells = [name, str(s["frames"]), f"{s['correct_per_frame']:.1f}",
                 *(f"{100 * s['rates'][v]:.1f}" for v in variants), *(str(s["causes"][c]) for c in CAUSES)]
        return "| " + " | ".join(cells) + " |"

    lines += [row(name, s) for name, s in per_object.items()]
    mean = {"frames": sum(s["frames"] for s in per_object.values()),
            "correct_per_frame": float(np.mean([s["correct_per_frame"] for s in per_object.values()])),
            "rates": {v: float(np.mean([s["rates"][v] for s in per_object.values()])) for v in variants},
            "causes": {c: sum(s["causes"][c] for s in per_object.values()) for c in CAUSES}}
    lines.append(row("**mean over objects**", mean))
    return "\n".join(lines)
