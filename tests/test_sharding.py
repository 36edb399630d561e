"""Several devices: a sharded step gives the parameters of a one-device step on the same global batch.

Runs in a subprocess because the emulated CPU devices must be set before JAX starts
(`XLA_FLAGS=--xla_force_host_platform_device_count=2`).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import dataclasses, jax, numpy as np
    from cdan_jax.algo.trainer import Trainer
    from cdan_jax.config import apply_preset
    from cdan_jax.env.mazes import MAZES_DIR
    assert jax.device_count() == 2, jax.devices()
    cur = "{cur}"
    base = apply_preset("smoke").replace(curriculum=cur, num_envs=8, unroll_length=8,
        num_minibatches=2, update_epochs=1, stage_steps=64, episode_length=30, hidden_sizes=(16,),
        iterations_per_call=2, algo="{algo}", disc_hidden=8, de_windows=4, buffer_capacity=16,
        replay_batch=4, buffer_insert=4, seeds=(0, 1))
    out = {{}}
    for n in (1, 2):
        tr = Trainer(dataclasses.replace(base, devices=n))
        ts = tr.init()
        if n == 2:
            assert len(ts.env_state.obs.sharding.device_set) == 2
        ts, m = tr.run_chunk(ts, tr.stage_data(1))
        if n == 2:  # a second call must not recompile (shardings in == shardings out)
            ts2, _ = tr.run_chunk(jax.tree.map(lambda x: x.copy(), ts), tr.stage_data(1))
            assert tr.run_chunk._cache_size() == 1, tr.run_chunk._cache_size()
            # a call with its last iteration skipped (a stage's iterations not a multiple of
            # iterations_per_call): one iteration's step, NaN metrics for the other, same program
            ts3, m3 = tr.run_chunk(jax.tree.map(lambda x: x.copy(), ts), tr.stage_data(1, active=1))
            assert tr.run_chunk._cache_size() == 1, tr.run_chunk._cache_size()
            np.testing.assert_array_equal(np.asarray(ts3.iteration), np.asarray(ts.iteration) + 1)
            loss3 = np.asarray(m3["ppo/total_loss"])  # [seeds, iterations]
            assert loss3.shape == (2, 2) and np.isfinite(loss3[:, 0]).all() and np.isnan(loss3[:, 1]).all(), loss3
        out[n] = (jax.device_get(ts.params), jax.device_get(m["ppo/total_loss"]), len(ts.env_state.obs.sharding.device_set))
    assert out[2][2] == 2, "env axis not sharded after the step"
    for a, b in zip(jax.tree.leaves(out[1][0]), jax.tree.leaves(out[2][0])):
        np.testing.assert_allclose(a, b, atol=2e-5, rtol=2e-4)
    # the losses of the second iteration come from rollouts under parameters that already differ
    # by float reduction order (above); the policy's log-prob divides by its std (0.37 at init),
    # which magnifies those differences about 3x, hence a looser bound than on the parameters
    np.testing.assert_allclose(out[1][1], out[2][1], rtol=1e-3, atol=1e-5)
    print("SHARDED_OK")
""")


def test_two_device_step_matches_one_device(tmp_path):
    cur = tmp_path / "two.curriculum"
    mazes = ROOT / "mazes"
    cur.write_text(f"{mazes / 'line.maze'}\n{mazes / 'corner1.maze'}\n")
    env = dict(os.environ, JAX_PLATFORMS="cpu",  # the suite's XLA flags (conftest) and two host devices
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip())
    script = SCRIPT.format(cur=cur, algo="de+sc")
    r = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0 and "SHARDED_OK" in r.stdout, r.stdout[-2000:] + r.stderr[-4000:]
