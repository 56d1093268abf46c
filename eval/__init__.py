"""onepose_jax.eval."""
