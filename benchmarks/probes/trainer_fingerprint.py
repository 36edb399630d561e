"""Bit-level fingerprint of the trainer: guards refactors that must not change behaviour.

    python benchmarks/probes/trainer_fingerprint.py --out /tmp/fp_before.json [--variants baseline,de]
    python benchmarks/probes/trainer_fingerprint.py --out /tmp/fp_after.json --compare /tmp/fp_before.json

For each variant (an algo plus config options) it builds a tiny two-seed `Trainer` on
line + corner1, runs one `run_chunk` (two iterations) of stage 0 then one of stage 1, and
records the float64 sum and sum of squares of every leaf of the final TrainState (params,
discriminator params, optimiser states, buffer, env state) and of every metric. With
``--compare`` it prints each leaf that differs from an earlier fingerprint and exits 1 if any
does (exact equality is expected on one CPU for a refactor that keeps the op order). A metric that
only the new fingerprint has is listed, not counted: a change may add metrics.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from cdan_jax.algo.trainer import Trainer
from cdan_jax.config import apply_preset
from cdan_jax.env.mazes import MAZES_DIR

# every algo with the defaults, then the non-default options spread over two more runs
VARIANTS = {
    "baseline": dict(algo="baseline"),
    "de": dict(algo="de"),
    "sc": dict(algo="sc"),
    "de+sc": dict(algo="de+sc"),
    "de+sc/alt": dict(algo="de+sc", state_head="actor", aux_optimizer="separate", disc_input="pred",
                      disc_loss="window", sc_loss="soft_label", sc_replace="beaten", diversity_reward=0.1,
                      grad_clip_scope="per_network", state_loss_reduction="sum"),
    "sc/separate": dict(algo="sc", state_head="separate", sc_loss="soft_label", aux_optimizer="separate"),
}


def tiny(curriculum: Path, **kw):
    base = apply_preset("smoke").replace(
        curriculum=str(curriculum), num_envs=8, unroll_length=10,
        num_minibatches=2, update_epochs=1, stage_steps=160, episode_length=40, eval_episodes=2,
        eval_steps=15, iterations_per_call=2, checkpoint_every=1, hidden_sizes=(16,), disc_hidden=8,
        de_windows=4, buffer_capacity=16, replay_batch=4, buffer_insert=4, seeds=(0, 1))
    return base.replace(**kw).validate()


def leaf_stats(tree) -> dict[str, list[float]]:
    out = {}
    for path, x in jax.tree_util.tree_leaves_with_path(tree):
        a = np.asarray(x)
        if a.dtype == bool:
            a = a.astype(np.int64)
        a = a.astype(np.float64)
        out[jax.tree_util.keystr(path)] = [float(np.sum(a)), float(np.sum(a * a))]
    return out


def fingerprint(name: str, curriculum: Path) -> dict:
    tr = Trainer(tiny(curriculum, **VARIANTS[name]))
    ts = tr.init()
    metrics = {}
    for stage in (0, 1):
        ts, m = tr.run_chunk(ts, tr.stage_data(stage))
        for k, v in jax.device_get(m).items():
            metrics[f"stage{stage}/{k}"] = v
    ts = jax.device_get(ts)
    return {"state": leaf_stats(ts), "metrics": leaf_stats(metrics),
            "compiles": int(tr.run_chunk._cache_size())}


def _same(x, y) -> bool:
    """Bit-equal fingerprints, a NaN equal to a NaN (a metric with no sample is NaN in both)."""
    if x is None or y is None:
        return x is y
    a, b = np.asarray(x, float), np.asarray(y, float)
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def compare(new: dict, old: dict) -> int:
    bad = 0
    for variant in sorted(set(new) | set(old)):
        if variant not in new or variant not in old:
            print(f"{variant}: only in {'new' if variant in new else 'old'}")
            continue
        n_leaves, added = 0, []
        for part in ("state", "metrics"):
            a, b = new[variant][part], old[variant][part]
            for k in sorted(set(a) | set(b)):
                if part == "metrics" and k not in b:  # a metric the change adds: reported, not a difference
                    added.append(k)
                    continue
                n_leaves += 1
                if not _same(a.get(k), b.get(k)):
                    bad += 1
                    print(f"DIFF {variant} {part} {k}: new={a.get(k)} old={b.get(k)}")
        print(f"{variant}: {n_leaves} leaves compared" + (f"; new metrics: {', '.join(added)}" if added else ""))
    print("IDENTICAL" if bad == 0 else f"{bad} leaves differ")
    return 1 if bad else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.split("\n")[0])
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--out", required=True)
    p.add_argument("--compare", default="")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        cur = Path(d) / "two.curriculum"
        cur.write_text(f"{MAZES_DIR / 'line.maze'}\n{MAZES_DIR / 'corner1.maze'}\n")
        result = {}
        for name in args.variants.split(","):
            t0 = time.time()
            result[name] = fingerprint(name, cur)
            print(f"{name}: {time.time() - t0:.0f} s", flush=True)
    Path(args.out).write_text(json.dumps(result, indent=1, sort_keys=True))
    if args.compare:
        old = json.loads(Path(args.compare).read_text())
        return compare(result, {k: v for k, v in old.items() if k in result})
    return 0


if __name__ == "__main__":
    sys.exit(main())
