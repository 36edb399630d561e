"""video_<maze>.gif: the final policy in each maze, rendered with MuJoCo's offscreen renderer.

The episodes are those of the evaluation itself: `Trainer.evaluate` (`cdan_jax.algo.evaluation.make_evaluate`)
with one episode per maze and ``record_qpos=True``, so the video shows the loop that the NSD numbers
come from, frozen after the episode's first done like the evaluation. Each recorded ``qpos`` is
set on a render-only MuJoCo model (brax's ant plus the maze's wall boxes and a goal pad) and drawn
from a camera that follows the torso. Without a working GL backend (``MUJOCO_GL``, default egl),
or without a readable checkpoint, the video is skipped with one line; it never fails the report.
"""

from __future__ import annotations

import os

# mujoco picks its GL backend when it is first imported; the report is usually the first to import
# it (only the video path does). egl works on GPU hosts and on Mesa CPU hosts.
os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import numpy as np

from cdan_jax.analysis.rundir import RunData
from cdan_jax.env import mazes as mazes_lib

__all__ = ["make_videos", "final_policy_qpos"]

class _Skip(Exception):
    """A reason to skip the video (one line for the log)."""


def _make_renderer(model, height: int, width: int):
    """mujoco.Renderer (its own function so the tests can make GL fail)."""
    import mujoco

    return mujoco.Renderer(model, height=height, width=width)


def _render_model(maze: mazes_lib.Maze, cell: float):
    """brax's ant on a floor plus the maze's wall boxes and a goal pad (for rendering only)."""
    import xml.etree.ElementTree as ET

    import mujoco

    from cdan_jax.env.scene import brax_ant_xml_path

    root = ET.parse(str(brax_ant_xml_path())).getroot()
    for custom in root.findall("custom"):
        root.remove(custom)
    world = root.find("worldbody")
    centres, half = mazes_lib.wall_boxes(maze, cell)
    f = lambda v: " ".join(f"{float(x):.4f}" for x in v)
    for k, (c, h) in enumerate(zip(centres, half)):
        ET.SubElement(world, "geom", name=f"render_wall_{k}", type="box", pos=f(c), size=f(h),
                      contype="0", conaffinity="0", rgba="0.55 0.55 0.62 1")
    g = maze.cell_center(maze.goal, cell)
    s = maze.cell_center(maze.start, cell)
    ET.SubElement(world, "geom", name="render_goal", type="box", pos=f([g[0], g[1], 0.01]),
                  size=f([cell / 2, cell / 2, 0.01]), contype="0", conaffinity="0", rgba="1 0.15 0.15 0.5")
    ET.SubElement(world, "geom", name="render_start", type="cylinder", pos=f([s[0], s[1], 0.01]),
                  size="0.3 0.01", contype="0", conaffinity="0", rgba="0.1 0.2 1 0.6")
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


def _restore_state(run: RunData):
    """(Trainer, TrainState [S seeds]) from the run's latest readable orbax checkpoint."""
    import jax

    from cdan_jax.algo.trainer import Trainer
    from cdan_jax.config import TrainConfig
    from cdan_jax.run.checkpoints import Checkpoints

    ck_dir = run.run_dir / "checkpoints"
    if not ck_dir.is_dir():
        raise _Skip(f"{run.run_dir} has no checkpoints/")
    ckpt = Checkpoints(ck_dir)
    try:
        if ckpt.latest() is None:
            raise _Skip(f"{ck_dir} holds no checkpoint")
        trainer = Trainer(TrainConfig.from_dict(run.config))
        if [m.name for m in trainer.maze_list] != list(run.maze_names):
            raise _Skip("the config's curriculum does not match the evaluated mazes")
        abstract = jax.eval_shape(trainer.init)  # shapes only: nothing is compiled or allocated
        found = ckpt.restore_newest_good(abstract, log=print, set_aside=False)  # the report changes nothing
        if found is None:
            raise _Skip(f"{ck_dir} holds no readable checkpoint")
        state = found[0]
    finally:
        ckpt.close()
    return trainer, state


def final_policy_qpos(trainer, state, steps: int, seed_index: int = 0, seed: int = 12345):
    """One evaluation episode per maze with the deterministic policy of seed ``seed_index``.

    Returns ``qpos`` [n_mazes, steps + 1, nq] (row 0: the start pose; frozen after the first
    done) and ``lengths`` int [n_mazes] (control steps until the first done, or ``steps``): the
    episode is ``qpos[m, :lengths[m] + 1]``. Every seed is evaluated (one vmapped program, as in
    training); the others are dropped.
    """
    import jax

    ev = jax.device_get(trainer.evaluate(state, jax.random.PRNGKey(seed), episodes=1, steps=steps,
                                         record_qpos=True))
    return np.asarray(ev.qpos[seed_index, :, 0]), np.asarray(ev.lengths[seed_index, :, 0])


def make_videos(run: RunData, out: Path, steps: int = 200, every: int = 2,
                size: tuple[int, int] = (240, 320), log=print) -> list[Path]:
    """video_<maze>.gif per maze (every ``every``-th control step, ``size`` = (height, width)
    pixels); on any failure one line is logged and nothing is written."""
    gl = os.environ.get("MUJOCO_GL", "")
    try:
        import mujoco

        model0 = _render_model(run.mazes[0], run.cell_size)
        renderer = _make_renderer(model0, *size)
        renderer.close()
    except Exception as e:
        log(f"report: video skipped: no working GL backend for mujoco.Renderer (MUJOCO_GL={gl or 'unset'}; "
            f"try MUJOCO_GL=egl or osmesa): {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
        return []
    try:
        from PIL import Image

        # the env's time limit ends the episode (env settings: nested, or flat in older runs)
        limit = int(run.config.get("env", run.config).get("episode_length") or 0)
        steps = max(1, min(steps, limit) if limit > 0 else steps)
        trainer, state = _restore_state(run)
        qpos, lengths = final_policy_qpos(trainer, state, steps)
        paths = []
        for m, maze in enumerate(run.mazes):
            model = _render_model(maze, run.cell_size)
            if model.nq != qpos.shape[-1]:
                raise _Skip(f"render model has nq {model.nq}, the policy's states {qpos.shape[-1]}")
            data = mujoco.MjData(model)
            last = int(lengths[m])
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            cam.distance, cam.elevation, cam.azimuth = 12.0, -60.0, 90.0
            frames = []
            renderer = _make_renderer(model, *size)
            try:
                for t in list(range(0, last + 1, every)) + ([last] if last % every else []):
                    data.qpos[:] = qpos[m, t]
                    mujoco.mj_kinematics(model, data)
                    cam.lookat[:] = [qpos[m, t, 0], qpos[m, t, 1], 0.3]
                    renderer.update_scene(data, camera=cam)
                    frames.append(Image.fromarray(np.asarray(renderer.render())))
            finally:
                renderer.close()
            path = out / f"video_{maze.name}.gif"
            # real-time pace: env.dt seconds per control step (5 physics steps of 0.01 s by default)
            frames[0].save(path, save_all=True, append_images=frames[1:],
                           duration=int(round(1000 * float(trainer.env.dt) * every)), loop=0)
            paths.append(path)
        return paths
    except Exception as e:  # the video is optional: never fail the report
        msg = str(e).splitlines()[0] if str(e) else ""
        log(f"report: video skipped: {msg if isinstance(e, _Skip) else type(e).__name__ + ': ' + msg}")
        return []
