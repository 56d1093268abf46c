"""onepose_jax.eval: scoring and reports of what the product outputs. Metrics (cm-degree, ADD(-S), Proj2D,
point-cloud accuracy), reports and pictures, the evaluation drivers (pose estimation scored per method, 2D-2D
and 2D-3D match quality, SfM point clouds), and the SIFT baseline they put beside ours (`eval.sift`)."""

from onepose_jax.ops._exports import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "match_quality": ("MatchQualityConfig", "evaluate_matchers", "heldout_pairs"),
    "match_eval": ("run_match_eval",),
    "metrics": ("Thresholds", "add_error", "adds_error", "pose_errors", "proj2d_error"),
    "report": ("FrameResult", "evaluate_frame", "summarize", "write_report"),
    "pose_eval": ("estimate_methods", "run_pose_eval", "score_records"),
    "sift": ("sift_baseline", "sift_matcher", "sift_matcher_2d3d", "sift_sfm"),
})
