"""Training configuration: one frozen dataclass, presets, and validation before any compile.

Static fields (shapes, switches) are part of the compiled program; coefficients
that a stage or sweep may change (learning rate, loss weights, maze weights)
enter the jitted step as traced values (rejax's split), so every curriculum
stage reuses one compiled program.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

ALGOS = ("baseline", "de", "sc", "de+sc")
# string fields with a fixed set of values (validated in TrainConfig.validate)
CHOICES: dict[str, tuple[str, ...]] = {
    "state_head": ("critic", "separate", "actor"),
    "state_loss_reduction": ("mean", "sum"),
    "aux_optimizer": ("shared", "separate"),
    "grad_clip_scope": ("global", "per_network"),
    "disc_input": ("real", "pred"),
    "disc_loss": ("per_step", "window"),
    "sc_loss": ("hidden_l2", "soft_label"),
    "sc_replace": ("ended", "beaten"),
}
TASK_DISTRIBUTIONS = ("current", "seen", "mix")


class ConfigError(ValueError):
    """A configuration that cannot run; the message is one line naming the field."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    # --- what to train
    algo: str = "baseline"  # baseline | de | sc | de+sc
    curriculum: str = ""  # curriculum file; "" = the shipped mazes/cam.curriculum
    task_distribution: str = "seen"  # p(T_i): current (maze i) | seen (uniform 1..i, authors) | mix
    mix_weight: float = 0.5  # "mix": weight on the current maze, the rest spread over earlier ones
    stage_steps: int = 1_000_000  # env steps per curriculum stage (authors: 1e6 per stage)
    seeds: tuple[int, ...] = (0,)  # several seeds are vmapped in one program
    # --- environment (see cdan_jax.env.EnvConfig)
    wall_mode: str = "nearest"
    episode_length: int = 1000
    context_random_size: int = 4
    wall_rays: int = 0
    progress_scale: float = 33.0
    time_penalty: float = 0.0033
    ctrl_cost: float = 0.5
    goal_bonus: float = 1.0
    # Two departures from the authors' settings (0.0 and 0.0 there): with their reward every step
    # costs more than it earns, so falling early is the best policy PPO finds. CPU probe, line maze,
    # 1e6 steps, 64 envs (README "Reward and exploration"): authors' 0/0: 5.1% NSD, every episode ends
    # in a fall within ~15 steps; healthy 1 alone: 3.7%; std 0.37 alone: still falls; both: 9.6%
    # NSD, episodes of hundreds of steps. --healthy-reward 0 --init-log-std 0 restores the authors'.
    healthy_reward: float = 1.0  # per step while not fallen (gym/brax ant's bonus)
    # --- PPO
    num_envs: int = 2048
    unroll_length: int = 100  # also the discriminator / self-correction window length L
    num_minibatches: int = 32
    update_epochs: int = 4
    learning_rate: float = 3e-4
    lr_decay: bool = True  # linear to 0 over each stage (baselines' annealing, per stage as the authors)
    max_grad_norm: float = 0.5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    entropy_coef: float = 0.0
    value_coef: float = 0.5
    normalize_observations: bool = True
    hidden_sizes: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    init_log_std: float = -1.0  # initial log std of the Gaussian (std 0.37; baselines: 0, std 1 on [-1, 1])
    # --- diversity exploration (DE)
    # where the next-state head sits: critic (value trunk; authors' code) | separate (own MLP) |
    # actor (policy trunk; the paper's wording). Unless actor, the actor gets PPO's gradient only.
    state_head: str = "critic"
    state_loss_reduction: str = "mean"  # L1 over the state's dims: mean (authors' code) | sum (paper's ||.||_1)
    state_loss_weight: float = 10.0  # equation 4, L1 (authors: 10)
    de_weight: float = 1.0  # equation 3 weight on the policy side
    # the policy-side DE / self-correction steps: shared (PPO's Adam moments, authors' code) | separate Adam
    aux_optimizer: str = "shared"
    # gradient-norm clip of PPO's step: global (over actor + critic + head, baselines) | per_network
    # (each network clipped alone, so a large L1 gradient on the critic cannot shrink the actor's step)
    grad_clip_scope: str = "global"
    disc_input: str = "real"  # what D trains on: real (next-state windows; authors' code) | pred (predicted)
    disc_loss: str = "per_step"  # cross entropy at every step (authors' code) | window (window-mean logits)
    disc_hidden: int = 128
    disc_learning_rate: float = 1e-3
    disc_grad_clip: float = 1.5
    # per-example CE clip (authors: 5). 0 = none: a clipped example has no gradient, so a discriminator
    # confidently wrong about a new stage's maze never learns it (tests/test_cdan_losses.py)
    disc_loss_clip: float = 0.0
    de_windows: int = 32  # windows per discriminator update (authors: 32)
    de_updates: int = 4  # discriminator / DE updates per iteration
    # --- adversarial self-correction (ASC)
    sc_weight: float = 0.0033  # policy side of equation 5 (authors: 0.0033)
    sc_disc_weight: float = 0.0033  # discriminator side (it maximises the soft cross-entropy)
    buffer_capacity: int = 10_000  # windows (authors: 10000)
    replay_batch: int = 64  # stored windows replayed per iteration (authors: 64)
    buffer_insert: int = 256  # windows inserted per iteration
    # the self-correction term: hidden_l2 (L2 between D's LSTM states on the stored real window and the
    # new predicted one; authors' code) | soft_label (eq. 5 of the paper, D(tau') as a soft label, minimax)
    sc_loss: str = "hidden_l2"
    # when a replayed window replaces its memory entry: ended (new rollout not worse AND its episode ended
    # in the window; authors' code) | beaten (whenever the new rollout is not worse)
    sc_replace: str = "ended"
    # --- beyond the paper: intrinsic reward w * (log q(c | real states so far) + log K) per step (DIAYN /
    # VALOR style), which makes the actor itself diverse; needs a discriminator (algo != baseline)
    diversity_reward: float = 0.0
    # --- evaluation, logging, checkpoints
    eval_episodes: int = 50  # per maze (paper: 50)
    eval_sampled: bool = True  # also evaluate with sampled actions (authors' evaluation) beside the mean action
    eval_steps: int = 0  # 0 = episode_length
    diversity_episodes: int = 10  # per context, in the open room at the end of training (0 = skip)
    iterations_per_call: int = 10  # host syncs once per this many iterations
    checkpoint_every: int = 50  # iterations; and at every stage end
    devices: int = 0  # GPUs (local devices) to spread the env batch over; 0 = all local devices
    run_dir: str = ""
    preset: str = ""

    # ------------------------------------------------------------------
    @property
    def uses_discriminator(self) -> bool:
        """Every algo but baseline: the discriminator, and with it the next-state head that feeds it
        predicted windows (DE's gradient and self-correction both go through the head)."""
        return self.algo != "baseline"

    @property
    def uses_de(self) -> bool:
        return self.algo in ("de", "de+sc")

    @property
    def uses_sc(self) -> bool:
        return self.algo in ("sc", "de+sc")

    @property
    def steps_per_iteration(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def iterations_per_stage(self) -> int:
        return self.stage_steps // self.steps_per_iteration

    @property
    def minibatch_windows(self) -> int:
        """Envs (whole unrolls) per PPO minibatch: minibatches split the env axis."""
        return self.num_envs // self.num_minibatches

    def validate(self) -> "TrainConfig":
        """Raises ConfigError (one line naming the option) for a configuration that cannot run.

        Numeric ranges come from the table ``RANGES`` (a new field adds a row there); float
        fields without a row must still be finite. Nothing here imports jax or compiles.
        """
        def bad(msg):
            raise ConfigError(msg)

        if self.algo not in ALGOS:
            bad(f"--algo must be one of {', '.join(ALGOS)}; got {self.algo!r}")
        if self.task_distribution not in TASK_DISTRIBUTIONS:
            bad(f"--task-distribution must be one of {', '.join(TASK_DISTRIBUTIONS)}; got {self.task_distribution!r}")
        check_ranges(self)
        if not self.hidden_sizes:
            bad("--hidden-sizes needs at least one layer width (e.g. 64,64)")
        if any(h < 1 for h in self.hidden_sizes):
            bad(f"--hidden-sizes must be positive widths; got {','.join(map(str, self.hidden_sizes))}")
        if self.num_envs % self.num_minibatches:
            bad(f"--num-envs {self.num_envs} is not divisible by --num-minibatches {self.num_minibatches}")
        if self.iterations_per_stage < 1:
            bad(f"--stage-steps {self.stage_steps} is below one iteration "
                f"(num_envs x unroll_length = {self.steps_per_iteration} env steps)")
        if self.devices > 1 and self.num_envs % self.devices:
            bad(f"--num-envs {self.num_envs} is not divisible by --devices {self.devices}")
        if self.buffer_insert > self.num_envs:
            bad(f"--buffer-insert {self.buffer_insert} exceeds --num-envs {self.num_envs}")
        if self.de_windows > self.num_envs:
            bad(f"--de-windows {self.de_windows} exceeds --num-envs {self.num_envs}")
        if not self.seeds:
            bad("--seeds needs at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            bad(f"--seeds has duplicates: {self.seeds}")
        if any(not 0 <= s < 2 ** 32 for s in self.seeds):
            bad(f"--seeds must be in [0, 2^32); got {','.join(map(str, self.seeds))}")
        if self.wall_mode not in ("nearest", "union", "none"):
            bad(f"--wall-mode must be nearest, union or none; got {self.wall_mode!r}")
        if self.curriculum and not Path(self.curriculum).is_file():
            bad(f"--curriculum: no such file: {self.curriculum}")
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                bad(f"--{name.replace('_', '-')} must be one of {', '.join(allowed)}; got {getattr(self, name)!r}")
        if self.diversity_reward != 0 and not self.uses_discriminator:
            bad("--diversity-reward needs a discriminator: use --algo de, sc or de+sc")
        if self.activation not in ("tanh", "relu", "swish", "elu"):
            bad(f"--activation must be tanh, relu, swish or elu; got {self.activation!r}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(fields)
        if unknown:
            raise ConfigError(f"unknown config fields: {', '.join(sorted(unknown))}")
        d = dict(d)
        for k in ("seeds", "hidden_sizes"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


# Allowed ranges of the numeric fields: "[a, b]" / "(a, b)" intervals, inf for no bound, and an
# optional note on what a boundary value means. TrainConfig.validate() checks every row; a new
# numeric field only needs a row here. Float fields without a row must be finite.
RANGES: dict[str, tuple[str, str]] = {
    "mix_weight": ("[0, 1]", ""),
    "stage_steps": ("[1, inf)", ""),
    "episode_length": ("[1, inf)", "control steps before truncation"),
    "context_random_size": ("[0, inf)", "0 = one-hot maze part only"),
    "wall_rays": ("[0, inf)", "0 = off"),
    "time_penalty": ("[0, inf)", ""),
    "ctrl_cost": ("[0, inf)", ""),
    "num_envs": ("[1, inf)", ""),
    "unroll_length": ("[1, inf)", ""),
    "num_minibatches": ("[1, inf)", ""),
    "update_epochs": ("[1, inf)", ""),
    "learning_rate": ("(0, inf)", ""),
    "max_grad_norm": ("(0, inf)", ""),
    "gamma": ("(0, 1]", ""),
    "gae_lambda": ("(0, 1]", ""),
    "clip_eps": ("(0, inf)", ""),
    "entropy_coef": ("[0, inf)", ""),
    "value_coef": ("[0, inf)", ""),
    "state_loss_weight": ("[0, inf)", ""),
    "de_weight": ("[0, inf)", ""),
    "disc_hidden": ("[1, inf)", ""),
    "disc_learning_rate": ("(0, inf)", ""),
    "disc_grad_clip": ("(0, inf)", ""),
    "disc_loss_clip": ("[0, inf)", "0 = no clip"),
    "de_windows": ("[1, inf)", ""),
    "de_updates": ("[1, inf)", ""),
    "sc_weight": ("[0, inf)", ""),
    "sc_disc_weight": ("[0, inf)", ""),
    "buffer_capacity": ("[1, inf)", ""),
    "replay_batch": ("[1, inf)", ""),
    "buffer_insert": ("[1, inf)", ""),
    "eval_episodes": ("[1, inf)", ""),
    "eval_steps": ("[0, inf)", "0 = --episode-length"),
    "diversity_episodes": ("[0, inf)", "0 = skip"),
    "diversity_reward": ("[0, inf)", "0 = off"),
    "iterations_per_call": ("[1, inf)", ""),
    "checkpoint_every": ("[1, inf)", ""),
    "devices": ("[0, inf)", "0 = all local devices"),
}


def _interval(spec: str) -> tuple[float, bool, float, bool]:
    lo, hi = (x.strip() for x in spec[1:-1].split(","))
    return float(lo), spec[0] == "[", float(hi), spec[-1] == "]"


def range_message(name: str, value, spec: str, note: str = "") -> str | None:
    """None if ``value`` lies in ``spec``, else the one-line error naming the option."""
    lo, lo_closed, hi, hi_closed = _interval(spec)
    ok = (lo <= value if lo_closed else lo < value) and (value <= hi if hi_closed else value < hi)
    if ok:  # NaN fails both comparisons
        return None
    fmt = lambda v: str(int(v)) if float(v).is_integer() else str(v)  # noqa: E731
    if hi == math.inf:
        want = f"{'>=' if lo_closed else '>'} {fmt(lo)}"
    else:
        want = f"in {spec}"
    return f"--{name.replace('_', '-')} must be {want}{f' ({note})' if note else ''}; got {value}"


def check_ranges(config: "TrainConfig") -> None:
    """The RANGES table, plus finiteness of every other float field."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if f.name in RANGES:
            msg = range_message(f.name, value, *RANGES[f.name])
        elif isinstance(value, float) and not math.isfinite(value):
            msg = f"--{f.name.replace('_', '-')} must be a finite number; got {value}"
        else:
            msg = None
        if msg:
            raise ConfigError(msg)


def check_devices(config: "TrainConfig") -> None:
    """--devices at most the devices present (imports jax; compiles nothing)."""
    if config.devices <= 1:
        return
    import jax

    n = len(jax.devices() if jax.process_count() > 1 else jax.local_devices())
    if config.devices > n:
        raise ConfigError(f"--devices {config.devices} but only {n} device{'s' if n != 1 else ''} "
                          f"({jax.default_backend()}) {'are' if n != 1 else 'is'} present")


# Presets: a name -> the fields it changes from the defaults (train.py's --preset and table1's).
# CPU, a few minutes: tiny batch, short episodes, two mazes' worth of steps per stage;
# eval_sampled off: one evaluation program, not two (a CPU compile saved)
_SMOKE = dict(num_envs=16, unroll_length=20, num_minibatches=2, update_epochs=2, stage_steps=640,
              episode_length=100, eval_episodes=2, eval_steps=60, iterations_per_call=2,
              checkpoint_every=2, hidden_sizes=(32, 32), disc_hidden=16, de_windows=4, de_updates=1,
              buffer_capacity=64, replay_batch=4, buffer_insert=8, diversity_episodes=2,
              eval_sampled=False)
# the paper / authors where they fit: 8 envs, lr 1e-3, 10 epochs, 1e6 steps per stage. Unrolls are
# 100 steps (not 2048): the unroll is also the discriminator / self-correction window.
_PAPER = dict(num_envs=8, unroll_length=100, num_minibatches=4, update_epochs=10, learning_rate=1e-3,
              stage_steps=1_000_000, iterations_per_call=50, checkpoint_every=250,
              de_windows=8, buffer_insert=8)
# one GPU: thousands of envs, the same per-stage budget semantics scaled up
_GPU = dict(num_envs=4096, unroll_length=100, num_minibatches=32, update_epochs=4, learning_rate=3e-4,
            stage_steps=20_480_000, iterations_per_call=10, checkpoint_every=50)
PRESETS: dict[str, dict[str, Any]] = {
    "smoke": _SMOKE,
    "paper": _PAPER,
    "gpu": _GPU,
    # Table 1 at the paper's budget (1e6 env steps per stage) with GPU parallelism: 1024 envs, only 9
    # iterations per stage, far fewer gradient steps than the authors'
    "paper-gpu": dict(_GPU, num_envs=1024, stage_steps=1_000_000, iterations_per_call=9, checkpoint_every=1000),
    # the paper's budget with about the authors' number of gradient steps per stage (156 iterations x
    # 16 minibatches x 10 epochs = 25k; authors: 61 x 32 x 10 = 20k): 64 envs, so it runs on a CPU
    # (timings: benchmarks/results/table1_paper_budget_cpu/) as well as on a GPU
    "paper-cpu": dict(_PAPER, num_envs=64, num_minibatches=16, learning_rate=3e-4, buffer_insert=8,
                      de_windows=8, replay_batch=16, iterations_per_call=4, checkpoint_every=1000,
                      eval_episodes=10),
}


def parse_bool(text: str) -> bool:
    """true/false, 1/0, yes/no, on/off (any case, spaces around) -> bool; ValueError otherwise."""
    low = text.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected true or false, got {text!r}")


def parse_override(text: str) -> tuple[str, Any]:
    """``"field=value"`` -> (field, value typed like the field's default); ConfigError if unknown.

    Tuples are comma-separated ints (``seeds=0,1``, ``hidden_sizes=64,64``); booleans
    take true/false/1/0.
    """
    name, sep, raw = text.partition("=")
    name = name.strip().replace("-", "_")
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    if not sep or name not in fields:
        raise ConfigError(f"--set expects FIELD=VALUE with a TrainConfig field; got {text!r}")
    default = getattr(TrainConfig(), name)
    try:
        if isinstance(default, bool):
            return name, parse_bool(raw)
        if isinstance(default, tuple):
            return name, tuple(int(x) for x in raw.split(",") if x.strip())
        return name, type(default)(raw)
    except ValueError:
        raise ConfigError(f"--set {name}: cannot read {raw!r} as {type(default).__name__}") from None


def apply_preset(name: str, base: TrainConfig | None = None) -> TrainConfig:
    if name not in PRESETS:
        raise ConfigError(f"--preset must be one of {', '.join(PRESETS)}; got {name!r}")
    return dataclasses.replace(base or TrainConfig(), preset=name, **PRESETS[name])
