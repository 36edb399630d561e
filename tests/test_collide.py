"""The analytic sphere-box collider (`cdan_jax.env.collide`) against MJX's own sphere-convex
path on random poses, and its scoped swap into MJX's collider table."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco.mjx._src import collision_convex, collision_driver, mesh
from mujoco.mjx._src.collision_types import GeomInfo
from mujoco.mjx._src.types import GeomType
from scipy.spatial.transform import Rotation

from cdan_jax.env.collide import analytic_sphere_box, sphere_box, sphere_box_contact


def _mjx_sphere_box(centre, radius, box_pos, box_mat, half):
    """MJX's sphere-box contact, batched the way its collider batches a pair group."""
    box = mesh.box(GeomInfo(box_pos, box_mat, half))
    box_axes = jax.tree_util.tree_map(lambda _: None, box).replace(pos=0, mat=0, size=0, face=0, vert=0)
    sph = GeomInfo(centre, jnp.broadcast_to(jnp.eye(3), centre.shape + (3,)),
                   jnp.stack([radius, 0 * radius, 0 * radius], -1))
    return jax.vmap(collision_convex._sphere_convex, in_axes=[0, box_axes])(sph, box)


def test_contacts_match_mjx_on_random_poses():
    """2000 sphere-box pairs, half with rotated boxes, centres from deep inside to well outside:
    the same pairs touch, and every touching pair has MJX's distance, point and normal."""
    rng = np.random.default_rng(0)
    n = 2000
    half = rng.uniform(0.2, 2.0, (n, 3)).astype(np.float32)
    box_pos = rng.normal(0, 1, (n, 3)).astype(np.float32)
    mat = Rotation.random(n, random_state=1).as_matrix().astype(np.float32)
    mat[: n // 2] = np.eye(3)  # the walls' case: axis-aligned
    radius = rng.uniform(0.05, 0.5, n).astype(np.float32)
    local = rng.uniform(-1.6, 1.6, (n, 3)).astype(np.float32) * half
    centre = box_pos + np.einsum("nij,nj->ni", mat, local)
    d0, p0, n0 = map(np.asarray, jax.jit(_mjx_sphere_box)(centre, radius, box_pos, mat, half))
    d1, p1, n1 = map(np.asarray, jax.jit(jax.vmap(sphere_box_contact))(centre, radius, box_pos, mat, half))
    touch = d0 < 0
    assert 0.3 < touch.mean() < 0.7  # both cases well represented
    np.testing.assert_array_equal(d1 < 0, touch)
    np.testing.assert_allclose(d1[touch], d0[touch], atol=1e-5)
    np.testing.assert_allclose(p1[touch], p0[touch], atol=5e-5)  # float32, rotated frames
    np.testing.assert_allclose(n1[touch], n0[touch], atol=1e-4)
    # separated pairs: the true (positive) distance, where MJX mostly reports 1.0
    assert (d1[~touch] > 0).all()


def test_hand_cases():
    """A unit cube (half 1) at the origin, sphere radius 0.5."""
    eye, half, r = jnp.eye(3), jnp.ones(3), jnp.asarray(0.5)
    # 0.2 into the +x face: normal -x (sphere -> box), midpoint between x = 1 and x = 0.8
    d, p, n = sphere_box_contact(jnp.array([1.3, 0.0, 0.0]), r, jnp.zeros(3), eye, half)
    np.testing.assert_allclose([d, *p, *n], [-0.2, 0.9, 0, 0, -1, 0, 0], atol=1e-6)
    # off the edge (x, y both outside): the closest point is the edge (1, 1, 0)
    c = jnp.array([1.3, 1.3, 0.0])
    d, p, n = sphere_box_contact(c, r, jnp.zeros(3), eye, half)
    np.testing.assert_allclose(d, np.sqrt(0.18) - 0.5, atol=1e-6)
    np.testing.assert_allclose(n, -np.array([1, 1, 0]) / np.sqrt(2), atol=1e-6)
    # centre inside, 0.1 under the top face: pushed out through it, depth 0.1 + r
    d, p, n = sphere_box_contact(jnp.array([0.0, 0.3, 0.9]), r, jnp.zeros(3), eye, half)
    np.testing.assert_allclose([d, *n], [-0.6, 0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(p, [0.0, 0.3, (1.0 + 0.4) / 2], atol=1e-6)


def test_swap_is_scoped():
    table = collision_driver._COLLISION_FUNC
    key = (GeomType.SPHERE, GeomType.BOX)
    mjx_fn = table[key]
    assert mjx_fn is not sphere_box
    with analytic_sphere_box():
        assert table[key] is sphere_box
    assert table[key] is mjx_fn
    with analytic_sphere_box(False):
        assert table[key] is mjx_fn
    with pytest.raises(RuntimeError):
        with analytic_sphere_box():
            raise RuntimeError("a failed trace")
    assert table[key] is mjx_fn
    assert sphere_box.ncon == mjx_fn.ncon == 1
