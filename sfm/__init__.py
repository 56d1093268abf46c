"""onepose_jax.sfm: the keypoint-free SfM and the object model it produces (`ObjectModel`), with the
ground-truth model of rendered captures, pairs from poses, point filters and feature averaging."""

from onepose_jax.ops._exports import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "object_model": ("ObjectModel", "ObjectModelError"),
    "gt_model": ("GroundTruthModelConfig", "ground_truth_model"),
    "pairs": ("pairs_by_rotation",),
    "filters": ("inside_box",),
    "features": ("average_features", "backbone_maps"),
})
