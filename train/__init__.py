"""onepose_jax.train."""
