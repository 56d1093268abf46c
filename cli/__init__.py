"""onepose_jax.cli."""
