"""Train CDAN (or its ablations) on the Continual Ant Maze curriculum.

    python train.py                       # the main job: preset "gpu" on a GPU, "smoke" on a CPU
    python train.py --preset smoke        # CPU, a few minutes
    python train.py --preset gpu --algo de+sc --seeds 0,1,2,3
    python train.py --resume runs/XYZ     # continue a killed run where it stopped

Every field of cdan_jax.config.TrainConfig is a flag (--num-envs 4096, --lr-decay false,
--hidden-sizes 64,64, ...). Bad settings are refused before anything compiles.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import typing
from pathlib import Path

from cdan_jax.config import PRESETS, ConfigError, TrainConfig, apply_preset, parse_bool

HELP = {
    "algo": "baseline (PPO with context), de (diversity exploration), sc (self-correction), de+sc (CDAN)",
    "curriculum": "curriculum file listing the mazes in stage order",
    "task_distribution": "p(T_i) of stage i: current (maze i only), seen (uniform over mazes 1..i, the authors'), mix",
    "mix_weight": "for --task-distribution mix: weight on the current maze",
    "stage_steps": "env steps per curriculum stage",
    "seeds": "comma-separated seeds, vmapped in one program (e.g. 0,1,2,3)",
    "wall_mode": "wall collision layout: nearest (fast), union, none (no walls)",
    "episode_length": "time limit in control steps (truncation; at least 1)",
    "context_random_size": "size of the random part of the context c (the one-hot maze part is always there)",
    "wall_rays": "number of wall-range rays in the observation (0 = off; authors: 20)",
    "progress_scale": "reward per metre of geodesic progress (authors: 66 per 2 m unit = 33)",
    "time_penalty": "eta, per-step time penalty",
    "ctrl_cost": "weight of |a|^2",
    "goal_bonus": "reward on reaching the goal cell",
    "healthy_reward": "reward per step while the torso height is in the healthy range (gym/brax ant's bonus; authors: 0; see README)",
    "init_log_std": "initial log std of the Gaussian policy (0 = std 1, as in the authors' baselines; see README)",
    "num_envs": "parallel training envs",
    "unroll_length": "rollout length per iteration; also the discriminator / self-correction window",
    "num_minibatches": "PPO minibatches per epoch (split over envs)",
    "update_epochs": "PPO epochs per iteration",
    "learning_rate": "Adam learning rate of policy and value",
    "lr_decay": "linear learning-rate decay to 0 within each stage (true/false)",
    "max_grad_norm": "global gradient-norm clip of policy and value",
    "gamma": "discount", "gae_lambda": "GAE lambda", "clip_eps": "PPO clip range",
    "entropy_coef": "entropy bonus weight", "value_coef": "value loss weight",
    "normalize_observations": "running mean/std observation normalisation (true/false)",
    "hidden_sizes": "policy/value MLP widths, comma-separated",
    "activation": "tanh | relu | swish | elu",
    "state_loss_weight": "weight of the L1 next-state loss (eq. 4; authors 10)",
    "de_weight": "policy-side weight of the diversity objective (eq. 3)",
    "disc_hidden": "discriminator LSTM units (authors 128)",
    "disc_learning_rate": "discriminator Adam learning rate (authors 1e-3)",
    "disc_grad_clip": "discriminator gradient-norm clip (authors 1.5)",
    "disc_loss_clip": "per-example clip of the discriminator cross entropy (authors 5; 0 = none: clipped examples get no gradient)",
    "de_windows": "windows per discriminator update (authors 32)",
    "de_updates": "discriminator / DE updates per iteration",
    "sc_weight": "policy-side weight of self-correction (eq. 5; authors 0.0033)",
    "sc_disc_weight": "discriminator-side weight of self-correction",
    "buffer_capacity": "ring-buffer capacity in windows (authors 10000)",
    "replay_batch": "stored windows replayed per iteration (authors 64)",
    "buffer_insert": "windows inserted into the buffer per iteration",
    "eval_episodes": "evaluation episodes per maze at each stage end (paper 50)",
    "eval_sampled": "also evaluate with sampled actions (the authors' evaluation) beside the mean action",
    "state_head": "next-state head on the critic's trunk (authors' code), a separate MLP, or the actor's trunk (paper text)",
    "state_loss_reduction": "L1 of eq. 4 as the mean (authors' code) or sum (paper) over the state's dimensions",
    "aux_optimizer": "policy-side DE / self-correction steps: PPO's Adam moments (shared, authors) or their own (separate)",
    "grad_clip_scope": "PPO gradient-norm clip over all networks together (global) or each network alone (per_network)",
    "disc_input": "the discriminator trains on real next-state windows (authors' code) or on predicted ones",
    "disc_loss": "discriminator cross entropy at every step (authors' code) or on window-mean logits",
    "sc_loss": "self-correction: L2 between D's LSTM states (authors' code) or the paper's soft-label eq. 5",
    "sc_replace": "replace a memory window when the new rollout is not worse and its episode ended (authors) or whenever not worse",
    "diversity_reward": "beyond the paper: weight of the intrinsic reward log q(context | real states) + log K (0 = off)",
    "eval_steps": "evaluation episode length (0 = --episode-length)",
    "diversity_episodes": "episodes per context in the open room after training, for the diversity plot (0 = skip)",
    "iterations_per_call": "iterations per compiled call (the host syncs once per call)",
    "checkpoint_every": "checkpoint every N iterations (and at every stage end)",
    "devices": "local devices (GPUs) to spread the envs over; 0 = all of them",
    "run_dir": "run directory",
    "preset": "the preset the run started from",
}

# how a default is shown in --help where the raw value would say nothing
SHOWN_DEFAULT = {"curriculum": "mazes/cam.curriculum", "run_dir": "a fresh dated one under runs/"}


def _parse_bool(s: str) -> bool:
    try:
        return parse_bool(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected true or false, got {s!r}") from None


def _tuple_of(kind):
    def parse(s: str):
        try:
            return tuple(kind(x) for x in s.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {kind.__name__}s, got {s!r}")
    return parse


def _presets_epilog() -> str:
    lines = ["presets (the fields each changes from the defaults shown above):"]
    for name, changes in PRESETS.items():
        shown = " ".join(f"--{k.replace('_', '-')} {','.join(map(str, v)) if isinstance(v, tuple) else v}"
                         for k, v in changes.items())
        lines.append(f"  {name}: {shown}")
    lines.append("python train.py --preset P [flags] --print-config shows the resolved configuration.")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, epilog=_presets_epilog(),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help=f"one of {', '.join(PRESETS)}; what each changes is listed below "
                        "(default: gpu on a GPU, smoke on a CPU)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --run-dir")
    p.add_argument("--resume", metavar="DIR", default=None,
                   help="continue the run in DIR from its last good checkpoint, with its saved settings "
                        "(other flags are refused where they differ from them)")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved configuration (preset + flags) as JSON and exit")
    p.add_argument("--distributed", action="store_true",
                   help="several hosts: call jax.distributed.initialize() (coordinator, process count and id "
                        "from the environment, e.g. a SLURM or TPU pod launch) and train on every device of every host")
    hints = typing.get_type_hints(TrainConfig)
    defaults = TrainConfig()
    for f in dataclasses.fields(TrainConfig):
        if f.name == "preset":
            continue
        hint = hints[f.name]
        default = getattr(defaults, f.name)
        if hint is bool:
            kind = _parse_bool
        elif isinstance(default, tuple):
            kind = _tuple_of(int)
        else:
            kind = type(default)
        shown = SHOWN_DEFAULT.get(f.name, ",".join(map(str, default)) if isinstance(default, tuple) else default)
        text = HELP.get(f.name, "")
        p.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=kind, default=None,
                       help=f"{text}{' ' if text else ''}(default: {shown})")
    return p


def _overrides(args: argparse.Namespace) -> dict:
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)
            if f.name != "preset" and getattr(args, f.name, None) is not None}


def config_from_args(args: argparse.Namespace) -> tuple[TrainConfig, str]:
    """Resolves preset + overrides; returns (config, note about the preset choice)."""
    note = ""
    preset = args.preset
    if preset is None:
        import jax

        on_gpu = jax.default_backend() in ("gpu", "cuda", "rocm")
        preset = "gpu" if on_gpu else "smoke"
        note = f"no --preset given: using '{preset}' ({'a GPU is present' if on_gpu else 'no GPU found, CPU smoke size'})"
    cfg = apply_preset(preset)
    return dataclasses.replace(cfg, **_overrides(args)).validate(), note


def resume_config(args: argparse.Namespace) -> tuple[TrainConfig, Path]:
    """The saved config of --resume DIR; refuses flags that would change the run."""
    from cdan_jax.experiment import check_run_dir

    run_dir = Path(args.resume)
    if args.overwrite:
        raise ConfigError("--resume and --overwrite exclude each other")
    check_run_dir(run_dir, resume=True)
    path = run_dir / "config.json"
    try:
        cfg = TrainConfig.from_dict(json.loads(path.read_text()))
    except (ValueError, TypeError) as e:
        raise ConfigError(f"--resume {run_dir}: cannot read {path} ({str(e).splitlines()[0]})") from None
    changed = [f"--{k.replace('_', '-')} {_show(v)} (saved: {_show(getattr(cfg, k))})"
               for k, v in _overrides(args).items() if k != "run_dir" and v != getattr(cfg, k)]
    if args.preset is not None and args.preset != cfg.preset:
        changed.insert(0, f"--preset {args.preset} (saved: {cfg.preset or 'none'})")
    if args.run_dir is not None and Path(args.run_dir).resolve() != run_dir.resolve():
        changed.append(f"--run-dir {args.run_dir} (resuming {run_dir})")
    if changed:
        raise ConfigError(f"--resume continues {run_dir} with its saved settings; these flags would change it: "
                          + ", ".join(changed))
    return dataclasses.replace(cfg, run_dir=str(run_dir)).validate(), run_dir


def _show(v) -> str:
    return ",".join(map(str, v)) if isinstance(v, tuple) else str(v)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.distributed:
        import jax

        jax.distributed.initialize()
    from cdan_jax.devices import startup_lines

    if not args.print_config:  # --print-config prints the JSON alone
        print("\n".join(startup_lines()))  # the backend and its devices (+ how to get CUDA jax)
    from cdan_jax import mazes as mazes_lib
    from cdan_jax.config import check_devices
    from cdan_jax.experiment import TrainingInterrupted, check_run_dir, default_run_dir, run_training

    try:
        if args.resume:
            if args.print_config:
                raise ConfigError("--print-config shows a new run's settings; the saved ones are in DIR/config.json")
            cfg, run_dir = resume_config(args)
            note = f"resuming {run_dir}"
        else:
            cfg, note = config_from_args(args)
            if args.print_config:
                print(cfg.to_json())
                return 0
            run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
            cfg = dataclasses.replace(cfg, run_dir=str(run_dir))
            check_run_dir(run_dir, overwrite=args.overwrite)
        mazes_lib.load_curriculum(cfg.curriculum or mazes_lib.DEFAULT_CURRICULUM)
        check_devices(cfg)
    except (ConfigError, ValueError) as e:  # MazeError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    if note:
        print(note)
    print(f"run directory: {run_dir}  algo {cfg.algo}  seeds {list(cfg.seeds)}  "
          f"{cfg.num_envs} envs x {cfg.unroll_length} steps, {cfg.iterations_per_stage} iterations per stage",
          flush=True)
    try:
        res = run_training(cfg, run_dir, resume=bool(args.resume), overwrite=args.overwrite,
                           log=lambda line: print(line, flush=True))
    except TrainingInterrupted as e:
        print(str(e), file=sys.stderr)
        return 130
    except KeyboardInterrupt:  # a second Ctrl-C, or one before the loop began
        hint = (f"; resume from the last checkpoint (if any) with: python train.py --resume {run_dir}"
                if (run_dir / "config.json").is_file() else "")
        print(f"interrupted without saving a checkpoint{hint}", file=sys.stderr)
        return 130
    if res is not None:
        print(f"results: {run_dir / 'results.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
