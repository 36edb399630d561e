"""Shared fixtures: one CAM env over all eight shipped mazes and its compiled functions.

MJX programs take 10-30 s to compile on a 2-core CPU, so every env test uses the same
jitted, vmapped ``step`` / ``reset_from_physics`` on batches of the same size ``B`` with
the same dtypes (`CamHarness.reset` pads and casts), and nothing recompiles.
"""

from __future__ import annotations

import collections
import dataclasses
import os

# The suite's time is mostly compiling tiny programs, so XLA's CPU backend is told to compile fast:
# - optimisation level 0: unoptimised code compiles faster (the two-device check alone: 64 s instead
#   of 90 s);
# - the legacy elemental emitters instead of the MLIR fusion emitters: one MJX env step compiles in
#   8.8-9.9 s instead of 18.5-19.7 s at level 0 (jax 0.10.2, 2-core CPU; README, "Test").
# Float semantics are the same; only the generated code differs. Subprocesses inherit the flags.
# Set before jax creates its backend (it reads XLA_FLAGS then). XLA aborts on a flag it does not
# know, so a flag a newer jaxlib dropped is tried in a subprocess first and left out if it fails.
import subprocess as _subprocess
import sys as _sys

# (flag, try it in a subprocess first): the optimisation level is an old flag every jaxlib has; the
# emitter switch is recent, and a later jaxlib may drop it.
FAST_COMPILE_FLAGS = (("--xla_backend_optimization_level=0", False), ("--xla_cpu_use_fusion_emitters=false", True))


def _xla_knows(flag: str) -> bool:
    """Whether a fresh jax starts its CPU backend with `flag` in XLA_FLAGS (about 3 s)."""
    env = {**os.environ, "XLA_FLAGS": flag, "JAX_PLATFORMS": "cpu"}
    probe = "import jax; jax.devices()"
    return _subprocess.run([_sys.executable, "-c", probe], env=env, capture_output=True).returncode == 0


for _flag, _check in FAST_COMPILE_FLAGS:
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", "") and (not _check or _xla_knows(_flag)):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()

import jax  # noqa: E402
import jax.numpy as jnp
import numpy as np
import pytest

from cdan_jax.env import mazes as mazes_lib
from cdan_jax.env.cam import ContinualAntMaze, EnvConfig

# Tests build several trainers with the same tiny config (a run, a killed run, its resume):
# XLA's persistent compilation cache lets the later ones reuse the first one's programs.
# A per-session directory keeps test sessions independent of each other; under pytest-xdist
# (`-n 2`) the workers of one session share it (PYTEST_XDIST_TESTRUNUID is the session's id),
# so a program one worker compiled is a cache hit for the other.
import tempfile as _tempfile


def _xla_cache_dir() -> str:
    run_id = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if not run_id:
        return _tempfile.mkdtemp(prefix="cdan-xla-cache-")
    path = os.path.join(_tempfile.gettempdir(), f"cdan-xla-cache-{run_id}")
    os.makedirs(path, exist_ok=True)
    return path


jax.config.update("jax_compilation_cache_dir", _xla_cache_dir())
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# The seven Table-1 mazes and the authors' U-maze: env i of a batch is in maze i by default.
MAZE_NAMES = ("line", "corner1", "corner2", "square1", "square2", "maze1", "maze2", "umaze")
B = 8  # every env-test batch has this many envs
# One config for (almost) every env test: a short time limit so auto-resets happen within a
# few hundred steps, wall rays on so the ray code runs too, and a healthy bonus so its term
# is checked (the default, the authors' reward, has none).
TEST_CONFIG = EnvConfig(episode_length=60, wall_rays=9, healthy_reward=0.25)


class CamHarness:
    """An env, its jitted batched step/reset, and helpers that build [B] batches."""

    def __init__(self, config: EnvConfig):
        self.env = env = ContinualAntMaze(
            maze_list=[mazes_lib.resolve_maze(n) for n in MAZE_NAMES], config=config)
        self.nq, self.nv = int(env.mj_model.nq), int(env.mj_model.nv)
        self.A = env.action_size
        self.init_qpos = np.asarray(env.scene.init_qpos, np.float32)
        self.start_xy = np.asarray(env.tables.start_xy)
        self.goal_xy = (np.asarray(env.tables.goal_lo) + np.asarray(env.tables.goal_hi)) / 2
        self.step = jax.jit(jax.vmap(env.step))
        self._reset = jax.jit(jax.vmap(env.reset_from_physics))
        # pure jnp (no physics): compiles in about a second
        self._pose = jax.jit(jax.vmap(env.random_start_physics))

    # --------------------------------------------------------------- batch builders
    def standing_qpos(self, xy) -> np.ndarray:
        """[B, nq]: brax's initial ant pose (upright, yaw 0) with the torso at xy ([2] or [B, 2])."""
        q = np.tile(self.init_qpos, (B, 1))
        q[:, :2] = np.broadcast_to(np.asarray(xy, np.float32), (B, 2))
        return q

    def random_pose(self, key, maze) -> tuple[jax.Array, jax.Array]:
        """(qpos [B, nq], qvel [B, nv]): env.random_start_physics for each env's maze."""
        return self._pose(jax.random.split(key, B), jnp.asarray(np.broadcast_to(maze, (B,)), jnp.int32))

    def reset(self, qpos, qvel=None, maze=None, context=None, rng=None, steps=0,
              qacc_warmstart=None, maze_weights=None):
        """vmapped env.reset_from_physics with every argument given, broadcast to [B], fixed dtypes.

        Defaults: zero qvel; env i in maze i; context = one-hot of the maze and a zero random
        part; the same rng key (PRNGKey(0)) in every env; zero warm start; the env's default
        (uniform) maze weights.
        """
        env = self.env
        maze = np.arange(B) if maze is None else maze
        maze = jnp.asarray(np.broadcast_to(np.asarray(maze), (B,)), jnp.int32)
        if context is None:
            context = jnp.concatenate(
                [jax.nn.one_hot(maze, env.num_mazes), jnp.zeros((B, env.config.context_random_size))], -1)
        if rng is None:
            rng = jnp.stack([jax.random.PRNGKey(0)] * B)
        if maze_weights is None:
            maze_weights = env.default_maze_weights
        args = (
            jnp.broadcast_to(jnp.asarray(qpos, jnp.float32), (B, self.nq)),
            jnp.zeros((B, self.nv), jnp.float32) if qvel is None
            else jnp.broadcast_to(jnp.asarray(qvel, jnp.float32), (B, self.nv)),
            maze,
            jnp.broadcast_to(jnp.asarray(context, jnp.float32), (B, env.context_size)),
            jnp.asarray(rng, jnp.uint32).reshape(B, 2),
            jnp.broadcast_to(jnp.asarray(steps, jnp.int32), (B,)),
            jnp.zeros((B, self.nv), jnp.float32) if qacc_warmstart is None
            else jnp.broadcast_to(jnp.asarray(qacc_warmstart, jnp.float32), (B, self.nv)),
            jnp.broadcast_to(jnp.asarray(maze_weights, jnp.float32), (B, env.num_mazes)),
        )
        return self._reset(*args)

    def reset_like(self, state, qpos=None, qvel=None):
        """A reset from `state`'s own physics, maze, context, rng, steps, warm start and weights."""
        ps, info = state.pipeline_state, state.info
        return self.reset(ps.qpos if qpos is None else qpos, ps.qvel if qvel is None else qvel,
                          info["maze_index"], info["context"], info["rng"], info["steps"],
                          ps.qacc_warmstart, info["maze_weights"])

    def zeros_action(self) -> jax.Array:
        return jnp.zeros((B, self.A), jnp.float32)


@pytest.fixture(scope="session")
def cam() -> CamHarness:
    """The shared harness (nearest-slot walls, TEST_CONFIG)."""
    return CamHarness(TEST_CONFIG)


@pytest.fixture(scope="session")
def cam_union() -> CamHarness:
    """The same mazes with wall_mode='union' (its own compile: only the layout test uses it)."""
    return CamHarness(dataclasses.replace(TEST_CONFIG, wall_mode="union"))


# ------------------------------------------------------------------ the order modules run in
# README's test command, `-n 2 --dist loadfile --no-loadscope-reorder`, hands each pytest-xdist worker
# one whole module at a time, in collection order (a module's fixtures are built on one worker, once).
# Collecting the heaviest modules first makes that a longest-first schedule: the two big modules start
# at once on the two workers, and the light ones fill in at the end. Seconds per module, alone on a
# 2-core CPU (pytest --durations, 2026-12-17, jax 0.10.2); a module not listed counts 1 s per test.
# Only the order depends on these numbers, never a result.
MODULE_SECONDS = {
    "test_faults.py": 300,  # train.py subprocesses: a run, a kill and its resume, a corrupt checkpoint, Ctrl-C
    "test_trainer.py": 280,  # the de+sc, de and sc trainers, and the two-device subprocess
    "test_brax_interop.py": 120,  # brax's PPO on one and two mazes
    "test_env.py": 75,  # the shared `cam` harness and the union-slot one
    "test_wall_options.py": 70,  # three wall designs
    "test_report.py": 40,
    "test_evaluation.py": 35,
    "test_cdan_variants.py": 20,
    "test_input_checks.py": 15,
}


def pytest_collection_modifyitems(config, items):
    """Heaviest module first (a stable sort: the tests of a module keep their order)."""
    tests = collections.Counter(item.path.name for item in items)
    cost = {name: MODULE_SECONDS.get(name, n) for name, n in tests.items()}
    items.sort(key=lambda item: -cost[item.path.name])
