"""onepose_jax.ops: pure array functions (JAX and numpy), the base layer every other layer builds on.

Geometry (SE(3), projection, the depth warp and occlusion rule, pose errors, rigidity), attention, matching
(dual-softmax, mutual nearest neighbours, fixed-size extraction), fine matching, position encodings, feature
sampling, losses; and the file plumbing (`ops.files`: atomic writes, the config codec).

The JAX-only kernels (attention, dual-softmax and match extraction, fine windows and expectations, feature
sampling, losses) are `jax.jit` functions with `inline=True`: called on their own they run as one compiled
program per shape (not one per array operation), and inside a network's jit they trace into the caller's
program exactly as plain functions would. Their int, shape and plain-float options are static arguments.
"""

from onepose_jax.ops._exports import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "files": ("ConfigError", "atomic_dir", "atomic_write_bytes", "atomic_write_text", "decode_config",
              "encode_config", "load_config", "save_config", "write_ply", "read_ply_points"),
    "geometry": ("assert_rigid", "backproject", "camera_center", "compose", "depth_consistent", "invert",
                 "is_rigid", "make_transform", "points_visible", "pose_errors", "project", "project_points",
                 "quat_wxyz_to_matrix", "matrix_to_quat_wxyz", "relative_pose", "rotation_error_deg",
                 "grid_index", "sample_depth", "transform_points", "warp_with_depth", "axis_angle_to_matrix",
                 "matrix_to_axis_angle"),
    "attention": ("full_attention", "linear_attention"),
    "matching": ("dual_softmax", "dual_softmax_matches", "extract_matches", "mutual_matches", "mutual_nearest"),
    "fine": ("fine_expectation",),
    "sampling": ("sample_bilinear", "sample_nearest"),
})
