"""Shared helpers of the benchmarks: device and version stamp, timing, JSON output."""

from __future__ import annotations

import json
import re
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import jax

# the stamp every result JSON carries (device, versions, XLA flags, commit, command) has one source
from cdan_jax.provenance import PACKAGES, environment_stamp  # noqa: F401 (re-exported)
from cdan_jax.runfiles import write_text_atomic

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def cpu_probe_args(doc: str, argv=None, num_envs: int = 64, add=None):
    """The CPU mechanism probes' command line: --num-envs (default ``num_envs``), --iterations, --out,
    and what ``add`` (a function of the ArgumentParser) adds."""
    import argparse

    ap = argparse.ArgumentParser(allow_abbrev=False, description=doc.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=num_envs)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    if add is not None:
        add(ap)
    return ap.parse_args(argv)


def write_probe(a, script: str, rows: list, flags: str = "", **extra) -> dict:
    """A CPU probe's JSON (device, jax, size, ``extra``, rows, the command with ``flags`` beyond
    the size), written to ``a.out`` when given (``a``: `cpu_probe_args`'s namespace); returns it."""
    out = {"device": str(jax.devices()[0]), "jax": jax.__version__, "num_envs": a.num_envs,
           "iterations": a.iterations, **extra, "rows": rows,
           "command": f"python benchmarks/probes/{script} --num-envs {a.num_envs} --iterations {a.iterations}"
                      + (f" {flags}" if flags else "")}
    if a.out:
        a.out.write_text(json.dumps(out, indent=2) + "\n")
    return out


def print_table(rows: list, columns) -> None:
    """Prints a CPU probe's ``rows`` as a fixed-width table. ``columns``: (header, format spec that
    starts with the width, e.g. "8.3f" or ">9s", a row's key or a function of the row)."""
    def width(spec):
        return int(re.match(r"[<>^]?(\d+)", spec).group(1))
    print(" ".join(f"{h:>{width(s)}s}" for h, s, _ in columns))
    for r in rows:
        print(" ".join(format(get(r) if callable(get) else r[get], s) for _, s, get in columns))


class Fork(NamedTuple):
    state: object  # the trainer state on the host; each fork runs on jax.tree.map(jnp.array, state)
    obs: object  # [T * B, obs] a fresh rollout's normalised observations (seed 0): the KLs' points
    pi_before: object  # the policy's (mean, log_std) on ``obs``
    rollout: object  # that rollout's Transition [T, B, ...]
    metrics: dict  # the warm-up call's metrics


def fork_after_warmup(warm, stage: int, seed: int = 7, start=None) -> Fork:
    """Trains ``warm`` (a Trainer) one call on ``stage``, from ``start`` (a TrainState; default a
    fresh ``warm.init()``), and forks its state for the CPU probes (on the host: ``run_chunk``
    donates its input)."""
    ts, metrics = warm.run_chunk(warm.init() if start is None else start, warm.stage_data(stage))
    state = jax.device_get(jax.block_until_ready(ts))
    ts1 = jax.tree.map(lambda x: x[0], state)
    _, trj = jax.jit(warm.rollout)(ts1, ts1.env_state, jax.random.PRNGKey(seed))
    obs = warm._normalize(ts1.obs_stats, trj.obs).reshape(-1, trj.obs.shape[-1])
    return Fork(state, obs, warm.networks.policy_apply(ts1.params["policy"], obs), trj, metrics)


def ppo_term_grads(tr, ts1, trj) -> tuple[dict, object]:
    """Gradients of PPO's loss terms at ``ts1`` (one seed's TrainState) on the rollout ``trj``
    [T, B] (GAE with ``ts1``'s critic, everything normalised with its statistics), each a tree
    like ``ts1.params``: ``"policy"`` the clipped surrogate alone, ``"value"`` value_coef x the
    value loss, ``"l1"`` state_loss_weight x the L1 of eq. 4 (only with a state head).
    -> (grads, the flat PPOBatch [T * B] they were taken on)."""
    import jax.numpy as jnp

    from cdan_jax.algo import cdan_losses
    from cdan_jax.algo.ppo_losses import PPOBatch, compute_gae, ppo_loss

    cfg, net = tr.config, tr.networks
    obs_n, next_n = tr._normalize(ts1.obs_stats, trj.obs), tr._normalize(ts1.obs_stats, trj.final_obs)
    nv = net.value_apply(ts1.params["value"], next_n)
    adv, ret = compute_gae(trj.reward, trj.value, nv, trj.done * (1 - trj.truncation), trj.done,
                           cfg.gamma, cfg.gae_lambda)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    batch = PPOBatch(obs=flat(obs_n), actions=flat(trj.action), log_probs=flat(trj.log_prob),
                     values=flat(trj.value), advantages=flat(adv), returns=flat(ret))
    target = flat(next_n[..., : tr.state_size])

    def surrogate(p):
        return ppo_loss(p["policy"], p["value"], net, batch, clip_eps=cfg.clip_eps, value_coef=0.0,
                        entropy_coef=0.0)[0]

    def value(p):
        return cfg.value_coef * ppo_loss(p["policy"], p["value"], net, batch, clip_eps=cfg.clip_eps, value_coef=1.0,
                                         entropy_coef=0.0)[1]["value_loss"]

    def l1(p):
        pred = net.state_apply(p, batch.obs)
        return cfg.state_loss_weight * cdan_losses.state_prediction_loss(
            pred, target, jnp.ones(pred.shape[:-1]), cfg.state_loss_reduction)

    terms = {"policy": surrogate, "value": value}
    if net.state_owner is not None:  # the baseline has no state head
        terms["l1"] = l1
    return {k: jax.grad(f)(ts1.params) for k, f in terms.items()}, batch


def gpu_preset_at(num_envs: int, **overrides):
    """The `gpu` preset shrunk to ``num_envs`` envs for a CPU probe: its networks and weights, 2
    minibatches, the window counts clamped to the envs, one evaluation episode and no diversity
    episodes; ``overrides`` (TrainConfig fields) on top, validated."""
    from cdan_jax.config import apply_preset

    gpu = apply_preset("gpu")
    return gpu.replace(**{
        "num_envs": num_envs, "num_minibatches": 2, "buffer_insert": min(gpu.buffer_insert, num_envs),
        "replay_batch": min(gpu.replay_batch, num_envs), "de_windows": min(gpu.de_windows, num_envs),
        "eval_episodes": 1, "diversity_episodes": 0, **overrides}).validate()


def two_maze_curriculum() -> Path:
    """A temporary curriculum file of the probes' two mazes: line, then corner1."""
    from cdan_jax.env.mazes import MAZES_DIR

    path = Path(tempfile.mkdtemp()) / "two.curriculum"
    path.write_text(f"{MAZES_DIR / 'line.maze'}\n{MAZES_DIR / 'corner1.maze'}\n")
    return path


def timed(fn, *args, repeats: int = 3):
    """Runs fn(*args) once to compile, then `repeats` times; returns (compile_s, [run_s...], last output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return compile_s, runs, out


def write_result(name: str, payload: dict, out_dir: str | None = None) -> Path:
    """``<out_dir>/<name>.json``, replaced whole: written to a temp file and renamed, so a kill
    (a benchmark's `timeout`) mid-write keeps the previous rows rather than a truncated file."""
    out = Path(out_dir) if out_dir else RESULTS_DIR
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    write_text_atomic(path, json.dumps(payload, indent=2, sort_keys=False) + "\n")
    print(f"wrote {path}")
    return path
