"""The MuJoCo scene of Continual Ant Maze: the standard Ant plus wall-box *slots*.

Why slots. MJX has no real broadphase: every geom pair that the contact filter
(contype/conaffinity) allows is evaluated on every physics step, touching or
not (measured on an H200: 8 wall boxes that torso and feet may touch cost 0.32x of the plain
ant's speed). The scene therefore does not hold any particular maze. It holds a
small, fixed number of box geoms ("slots") whose positions and sizes are
per-env *model fields* (`geom_pos`, `geom_size`), batched like domain
randomisation in MuJoCo Playground. The env fills the slots from its maze at
every control step. Two layouts are offered (`wall_mode`):

- ``"union"``: ``K`` slots (the most wall boxes any maze needs after merging
  wall cells into rectangles), every slot collides with the torso and the four
  feet: ``5 K`` sphere-box pairs. Boxes a maze does not use are parked far below
  the floor.
- ``"nearest"``: each of the five wall-touching spheres (torso, four feet) owns
  ``M`` private slots (contype/conaffinity bits pair a sphere only with its own
  slots), refilled each control step with the ``M`` wall boxes nearest to that
  sphere: ``5 M`` pairs whatever the maze. With 4 m cells a sphere can touch at
  most two boxes at once (an inner corner), so ``M = 2`` is exact unless three
  merged boxes meet within reach; the env counts those steps
  (``metrics['wall/slot_overflow']``). With one slot for a sphere (``foot_slots=1``,
  ``slots_per_sphere=1``) an inner corner can need a second; the env then counts the spheres
  that end a step on a box no slot of theirs held, and how deep (``metrics['wall/missed_contact']``,
  ``metrics['wall/missed_depth']``).
- ``"none"``: the plain ant on a floor (the benchmark's baseline).

Only spheres collide with walls: the torso and the four foot spheres of brax's
ant. The leg capsules pass through walls (the issue asks for torso and feet at
least; each extra geom would add K or M pairs).

Collision bits: floor conaffinity 1; feet contype 1 (floor). Wall bit for
sphere ``i`` (``union``: one shared bit 2; ``nearest``: bit ``2 << i``) is set
in the sphere's contype and in its slots' conaffinity. Walls have contype 0, so
walls never collide with the floor or each other.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

from cdan_jax.config import WALL_CONDIMS, WALL_MODES, PhysicsConfig

# The wall-touching spheres of brax's ant.xml, in slot order.
WALL_SPHERES = (
    "torso_geom",
    "left_foot_geom",
    "right_foot_geom",
    "third_foot_geom",
    "fourth_foot_geom",
)
PARK_Z = -50.0  # parked (unused) slots sit this far below the floor: never touched


def brax_ant_xml_path() -> Path:
    """Path of brax's standard Ant MJCF (gear 150, timestep 0.01)."""
    from etils import epath

    return Path(str(epath.resource_path("brax") / "envs/assets/ant.xml"))


@dataclasses.dataclass(frozen=True)
class Scene:
    """A compiled scene and the ids the env needs (looked up once on the host)."""

    mj_model: mujoco.MjModel
    wall_mode: str
    num_slots: int  # total wall slots in the model
    slots_per_sphere: int  # "nearest": M (the torso's); "union": num_slots (shared); "none": 0
    slot_geom_ids: np.ndarray  # int [num_slots]
    sphere_geom_ids: np.ndarray  # int [5] torso + feet, order of WALL_SPHERES
    init_qpos: np.ndarray  # [nq] brax's init_qpos (torso at the origin, z 0.55)
    # "nearest": slots owned by each sphere of WALL_SPHERES (torso M, feet foot_slots or M)
    sphere_slot_counts: tuple[int, ...] = ()


def _brax_init_qpos(root: ET.Element) -> np.ndarray:
    for num in root.iter("numeric"):
        if num.get("name") == "init_qpos":
            return np.array([float(v) for v in num.get("data").split()])
    raise ValueError("brax ant.xml has no init_qpos numeric")


def build_scene(
    wall_mode: str = "nearest",
    num_boxes: int = 6,
    slots_per_sphere: int = 2,
    physics: PhysicsConfig = PhysicsConfig(),
    ant_xml: str | Path | None = None,
    foot_slots: int = 0,
    wall_condim: int = 3,
) -> Scene:
    """Builds the MjModel: brax's ant, a floor and the wall slots.

    Args:
      wall_mode: "union", "nearest" or "none" (see the module docstring).
      num_boxes: slots of the "union" layout (the maze batch's largest box count).
      slots_per_sphere: M of the "nearest" layout.
      physics: solver settings.
      ant_xml: an MJCF of the same ant; defaults to brax's asset.
      foot_slots: "nearest": slots of each foot sphere (0 = slots_per_sphere, as the torso).
      wall_condim: contact dimensionality of sphere-wall contacts (3: friction, the ant's
        own setting; 1: frictionless walls, one constraint row per contact instead of four).
        Not 3 sets the slots' priority so their condim wins over the spheres' 3.
    """
    if wall_condim not in WALL_CONDIMS:
        raise ValueError(f"wall_condim must be one of {WALL_CONDIMS}, got {wall_condim}")
    if wall_mode not in WALL_MODES:
        raise ValueError(f"wall_mode must be one of {WALL_MODES}, got {wall_mode!r}")
    root = ET.parse(str(ant_xml or brax_ant_xml_path())).getroot()
    init_qpos = _brax_init_qpos(root)
    # brax's <custom> numerics would shift MJX's lookup of max_geom_pairs /
    # max_contact_points (it indexes numeric_data by id, not by address), and
    # the rest are brax-only; drop them.
    for custom in root.findall("custom"):
        root.remove(custom)
    option = root.find("option")
    option.attrib.clear()
    option.set("timestep", repr(physics.timestep))
    option.set("iterations", str(physics.solver_iterations))
    option.set("ls_iterations", str(physics.ls_iterations))
    option.set("solver", "Newton")
    if physics.disable_eulerdamp:
        flag = ET.SubElement(option, "flag")
        flag.set("eulerdamp", "disable")

    geoms = {g.get("name"): g for g in root.iter("geom")}
    world = root.find("worldbody")
    slot_names: list[str] = []
    counts: tuple[int, ...] = ()
    if wall_mode == "union":
        slot_bits = [2] * num_boxes
        for name in WALL_SPHERES:
            g = geoms[name]
            g.set("contype", str(int(g.get("contype", "0")) | 2))
        n_slots = num_boxes
    elif wall_mode == "nearest":
        slot_bits = []
        counts = tuple([slots_per_sphere] + [foot_slots or slots_per_sphere] * (len(WALL_SPHERES) - 1))
        for i, name in enumerate(WALL_SPHERES):
            bit = 2 << i
            g = geoms[name]
            g.set("contype", str(int(g.get("contype", "0")) | bit))
            slot_bits += [bit] * counts[i]
        n_slots = len(slot_bits)
    else:
        slot_bits, n_slots = [], 0
    for k, bit in enumerate(slot_bits):
        name = f"wall_slot_{k}"
        slot_names.append(name)
        ET.SubElement(
            world,
            "geom",
            name=name,
            type="box",
            pos=f"0 0 {PARK_Z}",
            size="0.1 0.1 0.1",
            contype="0",
            conaffinity=str(bit),
            condim=str(wall_condim),
            friction="1 0.5 0.5",
            rgba="0.55 0.55 0.6 1",
            **({"priority": "1"} if wall_condim != 3 else {}),
        )
    xml = ET.tostring(root, encoding="unicode")
    mj_model = mujoco.MjModel.from_xml_string(xml)

    def gid(name: str) -> int:
        i = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if i < 0:
            raise ValueError(f"geom {name!r} not in the ant model")
        return i

    return Scene(
        mj_model=mj_model,
        wall_mode=wall_mode,
        num_slots=n_slots,
        slots_per_sphere=(
            slots_per_sphere if wall_mode == "nearest" else n_slots
        ),
        slot_geom_ids=np.array([gid(n) for n in slot_names], dtype=np.int32),
        sphere_geom_ids=np.array([gid(n) for n in WALL_SPHERES], dtype=np.int32),
        init_qpos=init_qpos,
        sphere_slot_counts=counts if wall_mode == "nearest" else (),
    )


def count_collision_pairs(scene: Scene) -> int:
    """Geom pairs MJX evaluates every physics step (its contact filter, no broadphase)."""
    m = scene.mj_model
    n = 0
    for a in range(m.ngeom):
        for b in range(a + 1, m.ngeom):
            if m.geom_bodyid[a] == m.geom_bodyid[b]:
                continue
            if (m.geom_contype[a] & m.geom_conaffinity[b]) or (
                m.geom_contype[b] & m.geom_conaffinity[a]
            ):
                n += 1
    return n
