"""Continual Ant Maze: the mazes, the MuJoCo scene and the env.

  mazes.py     the ``.maze`` format: parsing, validation, the curriculum, wall geometry
  distance.py  distance-to-goal fields (grid / euclidean / manhattan) and their lookup
  maze_cli.py  ``python -m cdan_jax.env.maze_cli check|show``
  scene.py     the MuJoCo model: brax's Ant, a floor and the wall-box slots
  cam.py       `ContinualAntMaze`, the brax `Env` on MJX, and its explicit brax `register()`

Importing this package imports none of them (the maze tools do not pay for jax / MuJoCo).
"""
