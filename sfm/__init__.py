"""onepose_jax.sfm."""
