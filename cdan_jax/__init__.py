"""cdan_jax: CDAN continual reinforcement learning on Continual Ant Maze, in JAX/MJX."""

__version__ = "0.1.0"
