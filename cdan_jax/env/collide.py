"""An analytic sphere-box collider for MJX, used for the wall slots.

Why. MJX has no sphere-box primitive: it collides a sphere with a box through its general
``sphere_convex``, which turns each box into a convex mesh (8 vertices and 6 faces of 4 points,
scaled per pair) and searches faces and edges. The wall slots make 10 sphere-box pairs per env
and physics step (5 spheres x 2 slots), so that generic path is a large part of what walls cost.

The closest point of an axis-aligned box (in its own frame) to a point is a clamp, so the same
contact follows in a few vector operations:
- sphere centre outside the box: the box point is ``clip(p, -h, h)``; the normal points from the
  centre to it; the distance is ``|clip(p) - p| - r``;
- centre inside (deep penetration): the nearest face; the normal points into the box, the
  distance is ``-(h_i - |p_i|) - r``.
The contact position is the midpoint between the box point and the sphere's surface point, and
the frame is ``mjx.math.make_frame(normal)``, as MJX's ``sphere_convex`` returns them. So every
penetrating contact is MJX's own up to float rounding (``tests/test_collide.py`` checks this on
random poses, and an env rollout against a wall). One deliberate difference: for a separated pair
MJX returns a distance of 1.0 when a face plane separates them; this returns the true distance.
Both are inactive unless the pair has a margin, and the scene's walls have none.

``analytic_sphere_box()`` swaps the collider in MJX's table for the duration of a trace. MJX looks
the function up while it traces ``mjx.step``, so the program compiled inside the ``with`` keeps
it, and MJX's table is restored on exit: other MJX models in the process are not affected.
The table is MJX's private ``mujoco.mjx._src.collision_driver._COLLISION_FUNC``, so it is imported
only when the option is on: a later MJX that moves it fails the analytic option with a clear
error, and never the default (``wall_collider="mjx"``).

Measured (``benchmarks/results/issue13_h200/env_profile_analytic.json``, one H200, 16384 envs):
the collision phase 1.13x faster, the whole control step 1.03x (0.634x the plain ant against
0.617x). Small, so it stays an option, not the default.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp

_EPS = 1e-9


def sphere_box_contact(
    centre: jax.Array, radius: jax.Array, box_pos: jax.Array, box_mat: jax.Array, half: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One sphere against one box.

    Args:
      centre: [3] sphere centre (world). radius: [] sphere radius.
      box_pos: [3] box centre (world). box_mat: [3, 3] box orientation. half: [3] half sizes.
    Returns:
      dist [] (negative when penetrating), pos [3] contact midpoint (world), normal [3] (world),
      pointing from the sphere towards the box.
    """
    p = box_mat.T @ (centre - box_pos)  # centre in the box frame
    q = jnp.clip(p, -half, half)
    delta = q - p
    d_out = jnp.linalg.norm(delta)
    outside = d_out > _EPS
    # inside: push out through the face of least depth
    depth = half - jnp.abs(p)
    axis = jnp.argmin(depth)
    onehot = jax.nn.one_hot(axis, 3, dtype=p.dtype)
    sgn = jnp.where(p[axis] >= 0, 1.0, -1.0).astype(p.dtype)
    face_pt = jnp.where(onehot > 0, sgn * half, p)
    n_in = -sgn * onehot  # into the box, away from the face the centre is pushed through
    n_out = delta / jnp.where(outside, d_out, 1.0)
    n = jnp.where(outside, n_out, n_in)
    pt = jnp.where(outside, q, face_pt)
    dist = jnp.where(outside, d_out, -depth[axis]) - radius
    spt = p + n * radius
    pos = box_mat @ ((pt + spt) * 0.5) + box_pos
    return dist, pos, box_mat @ n


def sphere_box(m, d, key, geom: jax.Array):
    """MJX collider signature: (model, data, FunctionKey, geom [npair, 2]) -> (dist, pos, frame)."""
    from mujoco.mjx._src import math as mjx_math

    del key
    g1, g2 = geom.T  # MJX orders a pair by geom type: the sphere first
    dist, pos, n = jax.vmap(sphere_box_contact)(
        d.geom_xpos[g1], m.geom_size[g1, 0], d.geom_xpos[g2], d.geom_xmat[g2], m.geom_size[g2])
    return dist, pos, jax.vmap(mjx_math.make_frame)(n)


sphere_box.ncon = 1  # what collision_driver reads to size the contact arrays


@contextlib.contextmanager
def analytic_sphere_box(enabled: bool = True):
    """While active (and ``enabled``), MJX traces sphere-box pairs with ``sphere_box``."""
    if not enabled:
        yield
        return
    try:
        from mujoco.mjx._src import collision_driver
        from mujoco.mjx._src.types import GeomType

        table = collision_driver._COLLISION_FUNC
        key = (GeomType.SPHERE, GeomType.BOX)
        old = table[key]
    except (ImportError, AttributeError, KeyError) as e:
        raise RuntimeError(f"wall_collider='analytic' needs MJX's collider table "
                           f"(mujoco.mjx._src.collision_driver._COLLISION_FUNC), which this mujoco-mjx "
                           f"lacks ({e}); use wall_collider='mjx'") from e
    table[key] = sphere_box
    try:
        yield
    finally:
        table[key] = old
