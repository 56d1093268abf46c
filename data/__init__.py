"""onepose_jax.data."""
