"""onepose_jax.nets."""
