"""onepose_jax.sfm: the keypoint-free SfM (`reconstruct` and its stages) and the object model it produces
(`ObjectModel`), with the ground-truth model of rendered captures, point filters and feature averaging."""

from onepose_jax.ops._exports import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "object_model": ("ObjectModel", "ObjectModelError", "capture_fingerprint", "reference_capture"),
    "gt_model": ("GroundTruthModelConfig", "ground_truth_model"),
    "pairs": ("covis_from_pose",),
    "reconstruct": ("ReconstructConfig", "ReconstructionError", "reconstruct", "read_capture"),
    "keypoints": ("group_keypoints",),
    "triangulate": ("Triangulated", "triangulate"),
    "refine": ("greedy_reference_nodes", "fine_match_tracks", "refine_depths", "reproject_observations"),
    "depth_solve": ("DepthSolveConfig", "Tracks", "DepthSolution", "solve_depths", "solve_depths_jax"),
    "postprocess": ("track_length_threshold", "merge_close"),
    "filters": ("inside_box",),
    "features": ("average_features", "backbone_maps"),
})
