"""Train CDAN (or its ablations) on the Continual Ant Maze curriculum.

    python train.py                       # the main job: preset "gpu" on a GPU, "smoke" on a CPU
    python train.py --preset smoke        # CPU, a minute or two
    python train.py --preset gpu --algo de+sc --seeds 0,1,2,3
    python train.py --resume runs/XYZ     # continue a killed run where it stopped

Every setting of cdan_jax.config.TrainConfig is a flag (--num-envs 4096, --lr-decay false,
--hidden-sizes 64,64, ...; the env's ENV_FLAGS too: --episode-length 500, --healthy-reward 0),
with the help text its field carries. Bad settings are refused before anything compiles.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from cdan_jax.config import (PRESETS, RESUME_MAY_CHANGE, ConfigError, TrainConfig, apply_preset, flag_fields, parse_value,
                             type_name)


def _flag_type(name: str):
    """argparse's ``type=`` for a setting: `config.parse_value`, its error as argparse's message."""
    def parse(text: str):
        try:
            return parse_value(name, text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"cannot read {text!r} as {type_name(name)}") from None
    parse.__name__ = type_name(name)
    return parse


def _presets_epilog() -> str:
    lines = ["presets (the fields each changes from the defaults shown above):"]
    for name, changes in PRESETS.items():
        shown = " ".join(f"--{k.replace('_', '-')} {_show(v)}" for k, v in changes.items())
        lines.append(f"  {name}: {shown}")
    lines.append("python train.py --preset P [flags] --print-config shows the resolved configuration.")
    return "\n".join(lines)


class _OneLineErrors(argparse.ArgumentParser):
    """A flag argparse cannot read fails like a bad setting: one line on stderr, exit status 2
    (argparse's default prints the whole usage block first)."""

    def error(self, message):
        self.exit(2, f"error: {message} (python train.py --help lists the flags)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _OneLineErrors(allow_abbrev=False, description=__doc__, epilog=_presets_epilog(),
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
    defaults = TrainConfig()
    for name, f in flag_fields().items():  # the help is the field's own (config.py)
        if name == "preset":
            continue
        default = defaults.get(name)
        shown = f.metadata.get("shown_default", _show(default))
        p.add_argument("--" + name.replace("_", "-"), dest=name, type=_flag_type(name), default=None,
                       help=f"{f.metadata['help']} (default: {shown})")
    return p


def _overrides(args: argparse.Namespace) -> dict:
    return {name: getattr(args, name) for name in flag_fields()
            if name != "preset" and getattr(args, name, None) is not None}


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
    return cfg.replace(**_overrides(args)).validate().with_absolute_curriculum(), note


def resume_config(args: argparse.Namespace) -> tuple[TrainConfig, Path]:
    """The saved config of --resume DIR, with any RESUME_MAY_CHANGE flags given; refuses flags that
    would change the run."""
    from cdan_jax.run.directory import check_run_dir

    run_dir = Path(args.resume)
    if args.overwrite:
        raise ConfigError("--resume and --overwrite exclude each other")
    check_run_dir(run_dir, resume=True)
    path = run_dir / "config.json"
    try:
        cfg = TrainConfig.from_dict(json.loads(path.read_text()))
    except (ValueError, TypeError) as e:
        raise ConfigError(f"--resume {run_dir}: cannot read {path} ({str(e).splitlines()[0]})") from None
    from cdan_jax.env import mazes as mazes_lib

    saved_file = mazes_lib.curriculum_file(cfg.curriculum)
    if not saved_file.is_file():  # else validate() names a --curriculum flag the user did not give
        where = ("" if saved_file.is_absolute() else  # a run started before the path was kept absolute
                 f": a path relative to the directory the run started in, not found from {Path.cwd()}; resume "
                 "from that directory")
        raise ConfigError(f"--resume {run_dir}: the run's curriculum file {saved_file} is not there{where}")
    overrides = _overrides(args)
    changed = [f"--{k.replace('_', '-')} {_shown_flag(k, v)} (saved: {_shown_flag(k, cfg.get(k))})"
               for k, v in overrides.items() if k not in ("run_dir", *RESUME_MAY_CHANGE) and not _same(k, v, cfg.get(k))]
    if args.preset is not None and args.preset != cfg.preset:
        changed.insert(0, f"--preset {args.preset} (saved: {cfg.preset or 'none'})")
    if args.run_dir is not None and Path(args.run_dir).resolve() != run_dir.resolve():
        changed.append(f"--run-dir {args.run_dir} (resuming {run_dir})")
    if changed:
        raise ConfigError(f"--resume continues {run_dir} with its saved settings; these flags would change it: "
                          + ", ".join(changed))
    allowed = {k: v for k, v in overrides.items() if k in RESUME_MAY_CHANGE}
    return dataclasses.replace(cfg, run_dir=str(run_dir), **allowed).validate(), run_dir


def _same(field: str, given, saved) -> bool:
    """A flag's value equals the saved one. A curriculum is the file it names (``""``, the saved
    value of a run that gave no --curriculum, is the default file): the same file however it is
    spelled (a relative path from another directory, the absolute one), or another whose mazes
    are the saved file's, in order (a copy): the run trains the same curriculum either way."""
    if field != "curriculum":
        return given == saved
    from cdan_jax.env import mazes as mazes_lib

    a, b = mazes_lib.curriculum_file(given), mazes_lib.curriculum_file(saved)
    if a.resolve() == b.resolve():
        return True
    try:  # Maze equality is by content: name, walls, start, goal
        return mazes_lib.load_curriculum(a) == mazes_lib.load_curriculum(b)
    except ValueError:  # MazeError: a file that does not read is not shown to be the same
        return False


def _shown_flag(field: str, v) -> str:
    """A flag's value in a resume's refusal; a curriculum as its file and mazes, so that neither
    side is empty (the default curriculum is saved as "")."""
    if field != "curriculum":
        return _show(v)
    from cdan_jax.env import mazes as mazes_lib

    path = mazes_lib.curriculum_file(v)
    try:
        names = [m.name for m in mazes_lib.load_curriculum(path)]
    except ValueError as e:  # MazeError: one line that begins with the file
        return str(e)
    return f"{path} (mazes {','.join(names)})"


def _show(v) -> str:
    return ",".join(map(str, v)) if isinstance(v, tuple) else str(v)


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help (0) or a flag it cannot read (2, one line already printed)
        return e.code if isinstance(e.code, int) else 2
    if args.distributed:
        import jax

        jax.distributed.initialize()
    from cdan_jax.devices import startup_lines

    if not args.print_config:  # --print-config prints the JSON alone
        print("\n".join(startup_lines()))  # the backend and its devices (+ how to get CUDA jax)
    from cdan_jax.config import check_devices
    from cdan_jax.env import mazes as mazes_lib
    from cdan_jax.run.directory import check_run_dir, default_run_dir
    from cdan_jax.run.loop import TrainingInterrupted, run_training

    try:
        if args.resume:
            if args.print_config:
                raise ConfigError("--print-config shows a new run's settings; the saved ones are in DIR/config.json")
            cfg, run_dir = resume_config(args)
            note = f"resuming {run_dir}"
        else:
            cfg, note = config_from_args(args)
            if args.print_config:  # "" means the default curriculum: show which file that is
                shown = dataclasses.replace(cfg, curriculum=str(mazes_lib.curriculum_file(cfg.curriculum)))
                print(shown.to_json())
                return 0
            run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
            cfg = dataclasses.replace(cfg, run_dir=str(run_dir))
            check_run_dir(run_dir, overwrite=args.overwrite)
        mazes_lib.load_curriculum(mazes_lib.curriculum_file(cfg.curriculum))
        check_devices(cfg)
    except (ConfigError, ValueError) as e:  # MazeError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    if note:
        print(note)
    print(f"run directory: {run_dir}  algo {cfg.algo}  seeds {list(cfg.seeds)}  "
          f"{cfg.num_envs} envs x {cfg.unroll_length} steps, {cfg.iterations_per_stage} iterations per stage "
          f"({cfg.stage_steps_text()})",
          flush=True)
    try:
        res = run_training(cfg, run_dir, resume=bool(args.resume), overwrite=args.overwrite,
                           log=lambda line: print(line, flush=True))
    except TrainingInterrupted as e:
        print(str(e), file=sys.stderr)
        return 130
    except ConfigError as e:  # found once the run began: e.g. the run directory is in use
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # a second Ctrl-C, or one before the loop began
        hint = (f"; resume from the last checkpoint (if any) with: python train.py --resume {run_dir}"
                if (run_dir / "config.json").is_file() else "")
        print(f"interrupted without saving a checkpoint{hint}", file=sys.stderr)
        return 130
    if res is not None:
        print(f"results: {run_dir / 'results.md'}")
    return 0


def run_cli(argv=None) -> int:
    """`main`, but a stdout whose reader has gone (``--print-config | head``, ``--help | head``)
    ends it with exit status 1 and no traceback, as the Python docs' recipe for SIGPIPE does:
    stdout then points at /dev/null, so the interpreter's own flush at exit does not raise again."""
    try:
        rc = main(argv)
        sys.stdout.flush()  # inside the try: a pipe closed after the last write fails here
        return rc
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    raise SystemExit(run_cli())
