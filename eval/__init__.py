"""onepose_jax.eval: metrics, reports and pictures, matching quality of 2D-2D matchers on pairs with exact
geometry, and benchmarks against the torch reference."""

from onepose_jax.ops._exports import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "view_pairs": ("PairConfig", "ViewPairs"),
    "match_quality": ("MatchQualityConfig", "evaluate_matchers", "heldout_pairs", "loftr_matcher",
                      "sift_matcher"),
    "match_eval": ("run_match_eval",),
    "metrics": ("Thresholds", "add_error", "adds_error", "pose_errors", "proj2d_error"),
    "report": ("FrameResult", "evaluate_frame", "summarize", "write_report"),
})
