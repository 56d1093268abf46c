"""onepose_jax.pose: object pose estimation from an object model, the second half of the product (capture ->
reconstruct -> object model -> estimate -> poses; docs/architecture.md).

Query views and crops (`query`), the matchers behind one `Matcher2D3D` interface (`matchers`: the OnePose++
network against a model, LoFTR as a 2D-2D matcher), per-frame PnP-RANSAC and refinement yielding
`FrameRecord`s (`estimate`), LoFTR's matches lifted to the model's points (`lifted`), detection and tracking without ground truth (`detect`), and the pose loss that
back-propagates into the matcher (`differentiable`). Scoring, reports and pictures of the records live in
`onepose_jax.eval`.
"""

from onepose_jax.ops._exports import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "query": ("QueryView", "query_views"),
    "matchers": ("MatchSelection", "Matcher2D3D", "NetMatcher2D3D", "as_matcher_2d3d", "loftr_matcher", "matcher_2d3d",
                 "resolve_side"),
    "lifted": ("LiftConfig", "LoftrLifter", "ReferenceViews"),
    "estimate": ("ESTIMATE_PNP", "EstimateConfig", "FrameRecord", "estimate_sequence", "estimate_sequence_detect", "read_estimates",
                 "refine_padded", "solve_frame", "write_estimates"),
    "detect": ("DetectConfig", "Detection", "Detector", "reference_views", "track_box"),
    "differentiable": ("fine_keypoints", "matcher_pose_loss", "pose_loss"),
})
