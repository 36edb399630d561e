"""Scaling of the full de+sc step over local GPUs: same work per GPU, 1, 2, 4, 8 devices.

For each device count n (up to the local device count) the trainer runs with
``--envs-per-device x n`` envs sharded over n devices (`TrainConfig.devices`),
and the timed env steps/s are compared with n times the one-device rate:
efficiency(n) = sps(n) / (n * sps(1)). All counts run in this one process.

    python benchmarks/scaling.py --envs-per-device 4096 --counts 1,2,4,8
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax

from benchmarks._common import environment_stamp, write_result
from benchmarks.train_throughput import time_trainer
from cdan_jax.config import apply_preset


def main(argv=None):
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs-per-device", type=int, default=4096)
    p.add_argument("--counts", default="1,2,4,8")
    p.add_argument("--algo", default="de+sc")
    p.add_argument("--preset", default="gpu")
    p.add_argument("--iterations-per-call", type=int, default=4)
    p.add_argument("--calls", type=int, default=2)
    p.add_argument("--out-dir", default=None)
    p.add_argument("--name", default="scaling")
    args = p.parse_args(argv)
    have = jax.local_device_count()
    counts = [int(c) for c in args.counts.split(",") if int(c) <= have]
    skipped = [int(c) for c in args.counts.split(",") if int(c) > have]
    if skipped:
        print(f"only {have} local devices: skipping counts {skipped}")
    base = dataclasses.replace(apply_preset(args.preset), algo=args.algo,
                               iterations_per_call=args.iterations_per_call)
    rows = []
    for n in counts:
        envs = args.envs_per_device * n
        cfg = dataclasses.replace(base, num_envs=envs, devices=n, stage_steps=10 * envs * base.unroll_length)
        r, _ = time_trainer(cfg, args.calls)
        r.update(devices=n, num_envs=envs)
        rows.append(r)
        one = next((x["env_steps_per_s"] for x in rows if x["devices"] == 1), None)
        if one is not None:  # against the one-device row, wherever --counts puts it
            for x in rows:
                x["efficiency"] = x["env_steps_per_s"] / (x["devices"] * one)
        print(f"devices={n} envs={envs:7d} {r['env_steps_per_s']:14,.0f} steps/s efficiency "
              f"{r.get('efficiency', float('nan')):.3f}", flush=True)
        write_result(args.name, {**environment_stamp(), "algo": args.algo, "envs_per_device": args.envs_per_device,
                                 "skipped_counts": skipped, "results": rows}, args.out_dir)


if __name__ == "__main__":
    main()
