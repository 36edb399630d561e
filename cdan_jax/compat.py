"""Compatibility shims for running brax's own trainers next to this package.

brax 0.14's PPO (`brax.training.agents.ppo.train`) and `brax.training.pmap` call
`jax.device_put_replicated`, which newer jax removed (it is absent in jax 0.10.2 and
0.11). `ensure_device_put_replicated()` puts back a function with the old
meaning: stack the value once per device along a new leading axis, one slice per
device. It is NOT applied on import: only the benchmarks and tests that run brax's
trainers call it (cdan_jax itself never needs it).

    from cdan_jax.compat import ensure_device_put_replicated
    ensure_device_put_replicated()           # no-op where jax still has it
    from brax.training.agents.ppo import train as ppo
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def device_put_replicated(x, devices):
    """The removed `jax.device_put_replicated`: x stacked len(devices) times, slice i on devices[i]."""
    devices = list(devices)
    n = len(devices)
    stacked = jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * n), x)
    if n == 1:
        return jax.device_put(stacked, devices[0])
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    sharding = NamedSharding(Mesh(np.array(devices), ("i",)), PartitionSpec("i"))
    return jax.device_put(stacked, sharding)


def ensure_device_put_replicated() -> bool:
    """Installs `device_put_replicated` on the jax module if it is missing; True if it installed it."""
    if hasattr(jax, "device_put_replicated"):
        return False
    jax.device_put_replicated = device_put_replicated
    return True
