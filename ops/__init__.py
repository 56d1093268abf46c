"""onepose_jax.ops."""
