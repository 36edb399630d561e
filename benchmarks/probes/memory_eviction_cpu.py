"""How much of the self-correction memory was stored before the current stage, ring against random eviction.

    python benchmarks/probes/memory_eviction_cpu.py [--out FILE.json]

Why: self-correction can only pull the policy back towards what its memory still holds. At the
``gpu`` preset the trainer inserts ``buffer_insert`` = 256 windows per iteration into
``buffer_capacity`` = 10,000 slots, and a stage is 50 iterations (12,800 inserts). A ring
(``memory_eviction=ring``) overwrites its oldest windows, so nothing stored in an earlier stage
survives 40 iterations of the next one. The authors' memory (``EpiMemory`` in ``cppo2/memory.py``)
overwrites a random slot once full (``memory_eviction=random``): a window survives n later
inserts with probability (1 - 1/capacity)^n.

This runs the buffer's own insert functions (``cdan_jax.algo.buffer``, jitted, the sizes and
schedule of the ``gpu`` preset read from its config) on windows that carry only their id, with no
env or training, for ``--stages`` stages. It logs, per iteration, the share of filled slots whose
window was stored before the current stage began: the trainer's ``sc/past_stage_share``. No
self-correction replacement runs here; the trainer's in-place replacements keep a window's id, so
they do not change this share.
"""

from __future__ import annotations

import sys, pathlib  # noqa: E401
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from cdan_jax.algo import buffer as buffer_lib
from cdan_jax.config import MEMORY_EVICTIONS, apply_preset


def id_windows(ids: jax.Array) -> buffer_lib.Window:
    """Windows [N] with every field a 1-element placeholder except ``window_id``."""
    z = jnp.zeros((ids.shape[0], 1), jnp.float32)
    zi = jnp.zeros(ids.shape, jnp.int32)
    return buffer_lib.Window(qpos=z, qvel=z, maze_index=zi, context=z, step_count=zi, real_states=z[:, None],
                             actions=z[:, None], rewards=z, mask=z,
                             discounted_return=z[:, 0], window_id=ids)


def simulate(eviction: str, capacity: int, per_iter: int, iters_per_stage: int, stages: int, seed: int = 0):
    """-> [stages * iters_per_stage] share of the memory stored before each iteration's stage."""
    buf = buffer_lib.buffer_init(jax.tree.map(lambda x: x[0], id_windows(jnp.zeros(1, jnp.int32))), capacity)

    def iteration(carry, t):
        buf, key = carry
        key, k = jax.random.split(key)
        ids = t * per_iter + jnp.arange(per_iter, dtype=jnp.int32)
        win = id_windows(ids)
        buf = buffer_lib.insert_with_eviction(buf, win, eviction, k)
        first = (t // iters_per_stage) * iters_per_stage * per_iter  # StageData.first_window_id
        return (buf, key), buffer_lib.past_stage_share(buf, first)

    run = jax.jit(lambda: jax.lax.scan(iteration, (buf, jax.random.PRNGKey(seed)),
                                       jnp.arange(stages * iters_per_stage, dtype=jnp.int32))[1])
    return np.asarray(run())


def main(argv=None):
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--stages", type=int, default=3)
    ap.add_argument("--out", type=pathlib.Path, default=None)
    a = ap.parse_args(argv)
    cfg = apply_preset("gpu").replace(algo="sc")
    cap, per, ips = cfg.buffer_capacity, cfg.buffer_insert, cfg.iterations_per_stage
    rows = {}
    for ev in MEMORY_EVICTIONS:
        share = simulate(ev, cap, per, ips, a.stages)
        rows[ev] = {"per_iteration": share.round(4).tolist(),
                    **{f"stage{s + 1}_iter{i}": float(share[s * ips + i - 1])
                       for s in range(1, a.stages) for i in (1, 10, 25, 40, ips)}}
        print(ev, {k: round(v, 3) for k, v in rows[ev].items() if k != "per_iteration"}, flush=True)
    expected = (1 - 1 / cap) ** (per * np.arange(1, ips + 1))  # random: survival of the earlier stages
    out = {"device": str(jax.devices()[0]), "jax": jax.__version__, "buffer_capacity": cap, "buffer_insert": per,
           "iterations_per_stage": ips, "stages": a.stages, "rows": rows,
           "random_expected_stage2": {"iter1": float(expected[0]), "iter25": float(expected[24]),
                                      f"iter{ips}": float(expected[-1])},
           "command": f"python benchmarks/probes/memory_eviction_cpu.py --stages {a.stages}"}
    if a.out:
        a.out.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
