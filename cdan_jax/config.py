"""Configuration: the env's and the trainer's settings in one frozen dataclass, presets, validation.

`TrainConfig` holds the run's settings and, in its field ``env``, the `EnvConfig` the trainer
builds its env from (one source: nothing is copied between the two). Every field documents
itself in its metadata (``metadata["help"]``); train.py's ``--help`` is generated from it.
`flag_fields` lists the settings a flag or ``--set`` names: TrainConfig's own fields and the
env fields of ``ENV_FLAGS`` under their flat names (``--episode-length``, ``--set
healthy_reward=0``).

Static fields (shapes, switches) are part of the compiled program; coefficients
that a stage or sweep may change (learning rate, loss weights, maze weights)
enter the jitted step as traced values (rejax's split), so every curriculum
stage reuses one compiled program.

This module imports neither jax nor mujoco: train.py validates a configuration and prints
its help without loading them.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

ALGOS = ("baseline", "de", "sc", "de+sc")
TASK_DISTRIBUTIONS = ("current", "seen", "mix")
WALL_MODES = ("nearest", "union", "none")  # see cdan_jax/env/scene.py
WALL_CONDIMS = (1, 3, 4, 6)  # the contact dimensionalities MuJoCo allows (scene.build_scene checks them too)
MEMORY_EVICTIONS = ("random", "ring")  # see cdan_jax/algo/buffer.py
# --desired-kl's rule (legged_gym / rsl_rl PPO): the rate's step factor and bounds (trainer.adaptive_learning_rate)
ADAPTIVE_LR_FACTOR = 1.5
ADAPTIVE_LR_BOUNDS = (1e-5, 1e-2)
# fields with a fixed set of values (strings; wall_condim's integers), validated in TrainConfig.validate
CHOICES: dict[str, tuple[str | int, ...]] = {
    "algo": ALGOS,
    "task_distribution": TASK_DISTRIBUTIONS,
    "wall_mode": WALL_MODES,
    "wall_collider": ("mjx", "analytic"),
    "wall_condim": WALL_CONDIMS,
    "activation": ("tanh", "relu", "swish", "elu"),
    "state_head": ("critic", "separate", "actor"),
    "state_loss_reduction": ("mean", "sum"),
    "aux_optimizer": ("shared", "separate"),
    "grad_clip_scope": ("global", "per_network"),
    "disc_input": ("real", "pred"),
    "disc_loss": ("per_step", "window"),
    "sc_loss": ("hidden_l2", "soft_label"),
    "sc_reduction": ("mean", "sum"),
    "sc_replace": ("ended", "beaten"),
    "diversity_reward_center": ("prior", "context_step_mean"),
    "sc_imitation_scope": ("past_stages", "all"),
    "sc_imitation_target": ("nll", "mean"),
    "sc_imitation_gate": ("replay", "value"),
    "memory_eviction": MEMORY_EVICTIONS,
}


# TrainConfig fields whose default changed the trainer's behaviour when they were added: a saved
# config.json without them reloads (resume, report, Table 1's --collect) with the value that
# reproduces the run that wrote it, not today's default.
LEGACY_DEFAULTS: dict[str, Any] = {
    "sc_imitation_scope": "all",  # self-imitation used every replayed window before the field
    "memory_eviction": "ring",  # the memory overwrote its oldest window before the field
    # a0b8941 (the CDAN placement and variants): before it the head sat on the actor's trunk, the
    # L1 was a sum over dimensions with its own Adam, the discriminator trained on predicted
    # windows with window-mean logits, self-correction was the soft-label minimax replacing any
    # beaten window, and the evaluation used the mean action only
    "state_head": "actor",
    "state_loss_reduction": "sum",
    "aux_optimizer": "separate",
    "disc_input": "pred",
    "disc_loss": "window",
    "sc_loss": "soft_label",
    "sc_replace": "beaten",
    "eval_sampled": False,
    "init_log_std": 0.0,  # 0107f67: the policy started at std 1
    "stall_timeout_s": 0.0,  # 79e0e89: no watchdog before it
    "devices": 1,  # b5150b6: one device before sharding
    "diversity_episodes": 0,  # e9a6271: no diversity rollout before it
    # 1d30d0d / 6d075fb added them with true, the behaviour before them; false since 2026-12-24
    "normalize_context": True,
    "normalize_position": True,
}
# the same for EnvConfig's fields, in a config's env settings (flat or nested)
LEGACY_ENV_DEFAULTS: dict[str, Any] = {
    "healthy_reward": 0.0,  # 0107f67: no healthy bonus before it
}


class ConfigError(ValueError):
    """A configuration that cannot run; the message is one line naming the field."""


def _field(default, help: str, **metadata):  # noqa: A002 (help, as argparse names it)
    """A dataclass field that carries its own help text (and, optionally, ``shown_default``:
    how --help shows a default whose raw value would say nothing)."""
    return dataclasses.field(default=default, metadata={"help": help, **metadata})


# ---------------------------------------------------------------------- the env's settings
@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """MJX solver settings. brax's ant uses Newton, 1 iteration, 4 line-search steps."""

    timestep: float = _field(0.01, "physics time step in seconds")
    solver_iterations: int = _field(1, "Newton iterations per physics step")
    ls_iterations: int = _field(4, "line-search steps per Newton iteration")
    disable_eulerdamp: bool = _field(True, "skip the implicit joint-damping step (brax's ant)")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static settings of the CAM env (`cdan_jax.env.cam.ContinualAntMaze`; hashable: a field change
    is a new program). The defaults are the trainer's env; the reward's are the authors' code
    except ``healthy_reward`` (README "Reward and exploration")."""

    cell_size: float = _field(4.0, "metres per maze cell")
    wall_height: float = _field(1.0, "wall box height in metres")
    distance_metric: str = _field("grid", "geodesic distance to the goal (reward, NSD): grid (cell steps, "
                                          "Table 1) | euclidean (fine-grid paths with diagonals)")
    samples_per_cell: int = _field(9, "distance-field samples per cell side (odd, >= 3: a cell centre is a sample)")
    wall_mode: str = _field("nearest", "wall collision layout: nearest (fast), union, none (no walls)")
    slots_per_sphere: int = _field(2, '"nearest": wall slots of each colliding sphere (M)')
    foot_slots: int = _field(0, '"nearest": slots of each foot (0 = slots_per_sphere); the torso keeps M. '
                                '1 is faster but lets a foot into a wall it meets beside another one '
                                '(logged as env/missed_contact, env/missed_depth_max)')
    # 1 is cheaper: one constraint row per contact instead of four
    wall_condim: int = _field(3, "sphere-wall contacts: 3 with friction (the ant's), 1 frictionless")
    wall_collider: str = _field("mjx", "sphere-wall contacts: mjx (MJX's general sphere-convex) | analytic "
                                        "(a clamp to the box; the same contacts, cdan_jax/env/collide.py)")
    physics: PhysicsConfig = _field(PhysicsConfig(), "MJX solver settings")
    n_frames: int = _field(5, "physics steps per control step")
    episode_length: int = _field(1000, "time limit in control steps (truncation; the trainer needs >= 1); "
                                        "0 = none, for brax's EpisodeWrapper")
    auto_reset: bool = _field(True, "a finished episode restarts in a new maze inside `step` (the trainer's)")
    # --- reward
    progress_scale: float = _field(33.0, "reward per metre of geodesic progress (authors: 66 per 2 m unit = 33)")
    time_penalty: float = _field(0.0033, "eta, per-step time penalty")
    ctrl_cost: float = _field(0.5, "weight of |a|^2")
    # 0, not the authors' nominal 5e-4: with mujoco-py 2.x their cfrc_ext read all zeros (openai/gym#1541)
    contact_cost: float = _field(0.0, "weight of the clipped external contact forces, sum(clip(cfrc_ext, -1, 1)^2) "
                                      "(the authors' code: 5e-4; > 0 is slower: it runs mjx.rne_postconstraint)")
    goal_bonus: float = _field(1.0, "reward on reaching the goal cell")
    # above the authors' 0: with their reward every step costs more than it earns, so PPO learns to fall
    healthy_reward: float = _field(1.0, "reward per step while the torso height is in the healthy range "
                                        "(gym/brax ant's bonus; authors: 0; see README)")
    healthy_z_range: tuple[float, float] = _field((0.2, 1.0), "torso heights (m) that count as not fallen")
    # --- reset pose
    random_yaw: bool = _field(True, "random torso heading at each reset")
    reset_joint_noise: float = _field(0.1, "uniform noise on the joint angles at reset")
    reset_vel_noise: float = _field(0.1, "std of the Gaussian noise on the velocities at reset")
    # --- observation
    xy_scale: float = _field(0.1, "factor on the torso's x-y position in the observation")
    wall_rays: int = _field(0, "number of wall-range rays in the observation (0 = off; authors: 20)")
    ray_range: float = _field(10.0, "metres at which a wall ray reads 1, its maximum")
    # the authors' context has no random part (0)
    context_random_size: int = _field(4, "size of the random part of the context c (the one-hot maze "
                                         "part is always there)")
    overflow_margin: float = _field(0.6, '"nearest": a sphere within this distance of more boxes than it '
                                         'has slots counts as an overflow')
    # brax's AutoResetWrapper swaps the physics state back to the first one but not the info: the
    # previous distance to the goal is then taken from the physics state
    brax_wrappers: bool = _field(False, "brax's training wrappers own the episode: no own auto-reset or time "
                                        "limit (auto_reset False, episode_length 0), info['steps'] left to "
                                        "brax's EpisodeWrapper")

    def __post_init__(self):
        if self.brax_wrappers:
            object.__setattr__(self, "auto_reset", False)
            object.__setattr__(self, "episode_length", 0)
        if self.distance_metric not in ("grid", "euclidean"):
            raise ValueError(f"distance_metric must be 'grid' or 'euclidean', got {self.distance_metric!r}")
        if self.n_frames < 1:
            raise ValueError("n_frames must be >= 1")


# EnvConfig fields that a training run sets by a flat flag or --set name (--episode-length,
# --set healthy_reward=0); the env's other settings are set in code (TrainConfig(env=EnvConfig(...)))
ENV_FLAGS = ("wall_mode", "wall_collider", "wall_condim", "foot_slots", "episode_length", "context_random_size", "wall_rays", "progress_scale",
             "time_penalty", "ctrl_cost", "contact_cost", "goal_bonus", "healthy_reward")


# ---------------------------------------------------------------------- the run's settings
@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A run's settings: what to train, PPO, DE, self-correction, evaluation and checkpoints, and the
    env's settings in ``env``. Saved as the run directory's config.json (`to_json`, `from_dict`)."""

    # --- what to train
    algo: str = _field("baseline", "baseline (PPO with context), de (diversity exploration), "
                                   "sc (self-correction), de+sc (CDAN)")
    curriculum: str = _field("", "curriculum file listing the mazes in stage order",
                             shown_default="mazes/cam.curriculum")
    task_distribution: str = _field("seen", "p(T_i) of stage i: current (maze i only), seen (uniform over "
                                            "mazes 1..i, the authors'), mix")
    mix_weight: float = _field(0.5, "for --task-distribution mix: weight on the current maze (the rest "
                                    "spread over earlier ones)")
    stage_steps: int = _field(1_000_000, "env steps per curriculum stage (authors: 1e6)")
    seeds: tuple[int, ...] = _field((0,), "comma-separated seeds, vmapped in one program (e.g. 0,1,2,3)")
    # --- environment: its flat flags are ENV_FLAGS
    env: EnvConfig = _field(EnvConfig(), "the env's settings (cdan_jax.config.EnvConfig)")
    # --- PPO
    num_envs: int = _field(2048, "parallel training envs")
    unroll_length: int = _field(100, "rollout length per iteration; also the discriminator / "
                                     "self-correction window L")
    num_minibatches: int = _field(32, "PPO minibatches per epoch (split over envs)")
    update_epochs: int = _field(4, "PPO epochs per iteration")
    learning_rate: float = _field(3e-4, "Adam learning rate of policy and value")
    # per stage, as the authors anneal (baselines' schedule restarted at each stage)
    lr_decay: bool = _field(True, "linear learning-rate decay to 0 within each stage (true/false)")
    # beyond the paper: legged_gym / rsl_rl's PPO schedule, for the constant rate's KL growing over stages
    desired_kl: float = _field(0.0, "adaptive learning rate instead of a schedule (> 0; needs --lr-decay false): "
                                    f"after each iteration's PPO epochs the rate is divided by {ADAPTIVE_LR_FACTOR} "
                                    f"when their mean KL exceeds 2x this, multiplied by {ADAPTIVE_LR_FACTOR} under "
                                    f"half of it, within [{ADAPTIVE_LR_BOUNDS[0]:g}, {ADAPTIVE_LR_BOUNDS[1]:g}]; "
                                    "it starts at --learning-rate and carries over stages. 0 = off")
    max_grad_norm: float = _field(0.5, "gradient-norm clip of PPO's step (see --grad-clip-scope)")
    gamma: float = _field(0.99, "discount")
    gae_lambda: float = _field(0.95, "GAE lambda")
    clip_eps: float = _field(0.2, "PPO clip range")
    entropy_coef: float = _field(0.0, "entropy bonus weight")
    value_coef: float = _field(0.5, "value loss weight")
    reward_scaling: float = _field(1.0, "factor on the env's reward before GAE (brax's ant setting: 10); "
                                        "logged rewards stay unscaled")
    normalize_observations: bool = _field(True, "running mean/std observation normalisation (true/false)")
    # a maze's one-hot entry is 0 until its stage: std 1e-6 in the running statistics, so it enters at
    # 1e6 and the policy is blind to a maze it has not trained on (zero-shot NSD 0.0 in every such run).
    # Raw since 2026-12-24: the gpu shaft probe (benchmarks/results/cdan_probes/README.md) took maze2's
    # zero-shot NSD from 0.0 to 33-43%; the authors' code normalises no observation of their maze env
    normalize_context: bool = _field(False, "with --normalize-observations: normalise the context part too "
                                            "(true/false); false passes the one-hot and its random part raw")
    # the torso's x-y varies little on the first mazes (line is a corridor along x): a later maze's
    # other axis enters at many standard units, as the one-hot does; x-y * xy_scale is O(1) raw
    normalize_position: bool = _field(False, "with --normalize-observations: normalise the torso's x-y too "
                                             "(true/false); false passes x-y * xy_scale raw")
    hidden_sizes: tuple[int, ...] = _field((64, 64), "policy/value MLP widths, comma-separated")
    value_hidden_sizes: tuple[int, ...] = _field((), "value MLP widths, comma-separated, if not those of "
                                                     "--hidden-sizes (empty: the same; brax's ant: 5 x 256)")
    activation: str = _field("tanh", "tanh | relu | swish | elu")
    # below baselines' 0 (std 1 on [-1, 1]): early actions cost less and tip the torso over less
    init_log_std: float = _field(-1.0, "initial log std of the Gaussian policy (-1: std 0.37; 0 = std 1, "
                                       "as in the authors' baselines; see README)")
    # --- diversity exploration (DE)
    # unless actor, the actor gets PPO's gradient only
    state_head: str = _field("critic", "next-state head on the critic's trunk (authors' code), a separate "
                                       "MLP, or the actor's trunk (paper text)")
    state_loss_reduction: str = _field("mean", "L1 of eq. 4 as the mean (authors' code) or sum (paper's "
                                               "||.||_1) over the state's dimensions")
    state_loss_weight: float = _field(10.0, "weight of the L1 next-state loss (eq. 4; authors 10)")
    de_weight: float = _field(1.0, "policy-side weight of the diversity objective (eq. 3)")
    aux_optimizer: str = _field("shared", "policy-side DE / self-correction steps: PPO's Adam moments "
                                          "(shared, authors) or their own (separate)")
    # per_network: a large L1 gradient on the critic cannot shrink the actor's step
    grad_clip_scope: str = _field("global", "PPO gradient-norm clip over actor + critic + head together "
                                            "(global, baselines) or each network alone (per_network)")
    disc_input: str = _field("real", "the discriminator trains on real next-state windows (authors' code) "
                                     "or on predicted ones (pred)")
    disc_loss: str = _field("per_step", "discriminator cross entropy at every step (authors' code) or on "
                                        "window-mean logits (window)")
    disc_hidden: int = _field(128, "discriminator LSTM units (authors 128)")
    disc_learning_rate: float = _field(1e-3, "discriminator Adam learning rate (authors 1e-3)")
    disc_grad_clip: float = _field(1.5, "discriminator gradient-norm clip (authors 1.5)")
    # a clipped example has no gradient: a discriminator confidently wrong about a new stage's
    # maze would never learn it (tests/test_cdan_variants.py)
    disc_loss_clip: float = _field(0.0, "per-example clip of the discriminator cross entropy (authors 5; "
                                        "0 = none: a clipped example gets no gradient)")
    de_windows: int = _field(32, "windows per discriminator update (authors 32)")
    de_updates: int = _field(4, "discriminator / DE updates per iteration")
    # --- adversarial self-correction (ASC)
    sc_weight: float = _field(0.0033, "policy-side weight of self-correction (authors 0.0033, on a sum: "
                                      "see --sc-reduction)")
    # the discriminator maximises the soft cross-entropy
    sc_disc_weight: float = _field(0.0033, "discriminator-side weight of self-correction (soft_label only: "
                                           "with hidden_l2 the discriminator gets no self-correction gradient)")
    buffer_capacity: int = _field(10_000, "memory capacity in windows (authors 10000)")
    replay_batch: int = _field(64, "stored windows replayed per iteration (authors 64)")
    buffer_insert: int = _field(256, "windows inserted into the buffer per iteration")
    memory_eviction: str = _field("random", "where a new window goes once the memory is full: random (over a "
                                            "uniformly random slot, the authors' EpiMemory) | ring (over the oldest)")
    sc_loss: str = _field("hidden_l2", "self-correction: L2 between D's LSTM states on the stored real "
                                       "window and the new predicted one (authors' code) or the paper's "
                                       "soft-label eq. 5 (soft_label, minimax)")
    sc_reduction: str = _field("mean", "hidden_l2 over the replayed windows' steps: mean, so --sc-weight does not "
                                       "scale with --replay-batch, or sum (the authors' code: their 0.0033 on a "
                                       "sum over 64 windows x 100 steps)")
    sc_replace: str = _field("ended", "replace a memory window when the new rollout is not worse and its "
                                      "episode ended in the window (ended, authors) or whenever not worse "
                                      "(beaten)")
    # --- beyond the paper (DIAYN / VALOR style): it makes the actor itself diverse
    diversity_reward: float = _field(0.0, "weight of the intrinsic reward log q(context | real states so far) "
                                          "- log p(context) per step, p the batch's share of each context "
                                          "(0 = off; needs a discriminator)")
    diversity_reward_center: str = _field("prior", "what --diversity-reward subtracts from log q: log p(context) "
                                                   "only (prior; a discriminator better than chance then pays "
                                                   "every step alive, one worse charges it) or that and, at each "
                                                   "step of the window, the mean over the seed's training windows "
                                                   "of the same context there (context_step_mean: within a "
                                                   "window, staying alive earns nothing on average)")
    # --- beyond the paper (self-imitation, Oh et al. 2018): self-correction acts on the actor itself
    sc_imitation: float = _field(0.0, "weight of the actor's negative log-likelihood of a replayed memory window's "
                                      "stored actions on the windows --sc-imitation-gate takes (with the replay "
                                      "gate, where its stored return beats the new rollout's: eq. 5's condition) "
                                      "(0 = off; needs the memory: --algo sc or de+sc)")
    sc_imitation_steps: int = _field(4, "actor steps on the self-imitation loss per iteration (PPO's Adam)")
    # "all" collapsed on the GPU (results/cdan_probes, 2026-12-16 fourth): stage 1's memory holds the
    # untrained policy's windows, and imitating them kept the actor from learning to walk
    sc_imitation_scope: str = _field("past_stages", "memory windows self-imitation may use: past_stages (stored "
                                                   "before this stage began: nothing in stage 1) | all")
    # the two changes the CPU collapse of 2026-12-18 pointed at (results/cdan_probes/shaft_paper_cpu,
    # "Self-imitation from past stages"): imitating the full Gaussian held the spread wide, and the
    # replay gate let in more weak windows as the policy stalled
    sc_imitation_target: str = _field("nll", "what self-imitation fits: nll (the Gaussian's log-likelihood, mean and "
                                             "spread) | mean (the same with the spread under a stop-gradient: "
                                             "the imitation gradient reaches the mean action only; PPO's Adam "
                                             "momentum still moves the spread a little in those steps)")
    sc_imitation_gate: str = _field("replay", "which replayed windows self-imitation takes: replay (the stored "
                                              "return beats the new rollout's from the same start, eq. 5's "
                                              "condition) | value (the stored window's return, bootstrapped "
                                              "with the critic, beats the critic's value of its start: Oh et "
                                              "al.'s R > V(s))")
    # --- evaluation, logging, checkpoints
    eval_episodes: int = _field(50, "evaluation episodes per maze at each stage end (paper 50)")
    eval_sampled: bool = _field(True, "also evaluate with sampled actions (the authors' evaluation) beside "
                                      "the mean action")
    eval_steps: int = _field(0, "evaluation episode length (0 = --episode-length)")
    diversity_episodes: int = _field(10, "episodes per context in the open room after training, for the "
                                         "diversity plot (0 = skip)")
    iterations_per_call: int = _field(10, "iterations per compiled call (the host syncs once per call)")
    checkpoint_every: int = _field(50, "checkpoint every N iterations (and at every stage end)")
    # XLA:CPU has stalled for good (0% CPU) on 3 vmapped seeds (README, "XLA:CPU stalls"): without a
    # limit such a run waits forever and a queue of runs behind it never starts
    stall_timeout_s: float = _field(1800.0, "end the process (exit code 75, checkpoints kept) when no training "
                                            "call, evaluation or checkpoint has finished for this many seconds "
                                            "after the compile (0 = never)")
    devices: int = _field(0, "local devices (GPUs) to spread the envs over; 0 = all of them")
    run_dir: str = _field("", "run directory", shown_default="a fresh dated one under runs/")
    preset: str = _field("", "the preset the run started from (PRESETS)")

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
    def trained_steps_per_stage(self) -> int:
        """The env steps a stage trains: whole iterations, so up to one iteration under
        ``stage_steps`` (paper-gpu: 9 x 102,400 = 921,600 of its 1e6)."""
        return self.iterations_per_stage * self.steps_per_iteration

    def stage_steps_text(self, unit: str = " env steps per stage") -> str:
        """``"20,480,000 env steps per stage"`` (``unit`` after the number), with the requested
        budget beside it where whole iterations fall short of it."""
        done = self.trained_steps_per_stage
        return f"{done:,}{unit}" + (
            f" (of --stage-steps {self.stage_steps:,}: whole iterations of {self.steps_per_iteration:,})"
            if done != self.stage_steps else "")

    @property
    def minibatch_windows(self) -> int:
        """Envs (whole unrolls) per PPO minibatch: minibatches split the env axis."""
        return self.num_envs // self.num_minibatches

    def get(self, name: str) -> Any:
        """The value of a setting by its flat name (a `flag_fields` key: ``"episode_length"`` reads
        ``self.env.episode_length``)."""
        return getattr(self.env, name) if name in ENV_FLAGS else getattr(self, name)

    def replace(self, **changes) -> "TrainConfig":
        """`dataclasses.replace` that also takes the ENV_FLAGS under their flat names
        (``cfg.replace(num_envs=8, episode_length=40)``)."""
        env = {k: changes.pop(k) for k in ENV_FLAGS if k in changes}
        if env:
            changes["env"] = dataclasses.replace(changes.get("env", self.env), **env)
        return dataclasses.replace(self, **changes)

    def with_absolute_curriculum(self) -> "TrainConfig":
        """The config of a new run, its ``--curriculum`` file as an absolute path: config.json keeps
        it so, and a resume from another working directory finds the same file (a relative path
        was resolved against wherever the resume ran). ``""`` (the default file) stays ``""``."""
        if not self.curriculum:
            return self
        return dataclasses.replace(self, curriculum=str(Path(self.curriculum).resolve()))

    def validate(self) -> "TrainConfig":
        """Raises ConfigError (one line naming the option) for a configuration that cannot run.

        Numeric ranges come from the table ``RANGES`` and choices from ``CHOICES`` (a
        new field adds a row there); float fields without a row must still be finite. Nothing
        here imports jax or compiles.
        """
        def bad(msg):
            raise ConfigError(msg)

        for name, allowed in CHOICES.items():
            if self.get(name) not in allowed:
                bad(f"--{name.replace('_', '-')} must be one of {', '.join(map(str, allowed))}; got {self.get(name)!r}")
        if not self.env.auto_reset:  # brax_wrappers=True turns it off (and episode_length to 0) too
            bad("the trainer's env resets itself: env.auto_reset must be true and env.brax_wrappers false")
        check_ranges(self)
        if not self.hidden_sizes:
            bad("--hidden-sizes needs at least one layer width (e.g. 64,64)")
        if any(h < 1 for h in self.hidden_sizes):
            bad(f"--hidden-sizes must be positive widths; got {','.join(map(str, self.hidden_sizes))}")
        if any(h < 1 for h in self.value_hidden_sizes):
            bad(f"--value-hidden-sizes must be positive widths; got {','.join(map(str, self.value_hidden_sizes))}")
        if self.desired_kl > 0 and self.lr_decay:
            bad(f"--desired-kl {self.desired_kl} sets the learning rate from the KL: use it with --lr-decay false")
        if self.num_envs % self.num_minibatches:
            bad(f"--num-envs {self.num_envs} is not divisible by --num-minibatches {self.num_minibatches}")
        if self.iterations_per_stage < 1:
            bad(f"--stage-steps {self.stage_steps} is below one iteration "
                f"(num_envs x unroll_length = {self.steps_per_iteration} env steps)")
        if self.devices > 1 and self.num_envs % self.devices:
            bad(f"--num-envs {self.num_envs} is not divisible by --devices {self.devices}")
        if self.buffer_insert > self.num_envs:
            bad(f"--buffer-insert {self.buffer_insert} exceeds --num-envs {self.num_envs}")
        if self.buffer_insert > self.buffer_capacity:  # one iteration's windows would evict each other
            bad(f"--buffer-insert {self.buffer_insert} exceeds --buffer-capacity {self.buffer_capacity}")
        if self.de_windows > self.num_envs:
            bad(f"--de-windows {self.de_windows} exceeds --num-envs {self.num_envs}")
        if not self.seeds:
            bad("--seeds needs at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            bad(f"--seeds has duplicates: {self.seeds}")
        if any(not 0 <= s < 2 ** 32 for s in self.seeds):
            bad(f"--seeds must be in [0, 2^32); got {','.join(map(str, self.seeds))}")
        if self.curriculum and not Path(self.curriculum).is_file():
            bad(f"--curriculum: no such file: {self.curriculum}")
        if self.diversity_reward != 0 and not self.uses_discriminator:
            bad("--diversity-reward needs a discriminator: use --algo de, sc or de+sc")
        if self.diversity_reward == 0 and self.diversity_reward_center != "prior":
            bad("--diversity-reward-center acts only with --diversity-reward > 0")
        if self.sc_imitation != 0 and not self.uses_sc:
            bad("--sc-imitation needs self-correction's memory: use --algo sc or de+sc")
        if self.sc_imitation == 0 and (self.sc_imitation_target, self.sc_imitation_gate) != ("nll", "replay"):
            bad("--sc-imitation-target / --sc-imitation-gate act only with --sc-imitation > 0")
        if self.sc_reduction != "mean" and self.sc_loss != "hidden_l2":
            bad(f"--sc-reduction {self.sc_reduction} reduces the hidden_l2 term: use it with --sc-loss hidden_l2")
        if self.sc_imitation_gate == "value" and self.diversity_reward != 0:
            # the critic would value the diversity reward too, which the stored window's return lacks
            bad("--sc-imitation-gate value compares env returns with the critic: not with --diversity-reward")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Nested like the dataclasses: the env's settings under ``"env"``."""
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        """The inverse of `to_dict` (JSON lists back to tuples). A config.json written before the env
        settings were nested holds them as flat top-level keys: those move into ``env``. A field
        added since a run was written takes ``LEGACY_DEFAULTS``' value (``LEGACY_ENV_DEFAULTS``'
        for the env's) where it has one (the behaviour that run had), else its default."""
        d = dict(d)
        for name, value in LEGACY_DEFAULTS.items():  # a run written before the field existed
            d.setdefault(name, value)
        env_names = {f.name for f in dataclasses.fields(EnvConfig)}
        flat = [k for k in d if k in env_names]
        if flat:
            env = dict(d.get("env") or {})
            both = sorted(k for k in flat if k in env)
            if both:
                raise ConfigError(f"config fields both flat and under env: {', '.join(both)}")
            env.update((k, d.pop(k)) for k in flat)
            d["env"] = env
        if isinstance(d.get("env"), dict):
            d["env"] = {**LEGACY_ENV_DEFAULTS, **d["env"]}
        return _dataclass_from_dict(cls, d)


def _dataclass_from_dict(cls, d: dict[str, Any]):
    """``cls(**d)`` with nested dataclass fields built from their dicts and lists made tuples."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} fields: {', '.join(sorted(unknown))}")
    kw = {}
    for name, value in d.items():
        default = fields[name].default
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = _dataclass_from_dict(type(default), value)
        elif isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        kw[name] = value
    return cls(**kw)


def flag_fields() -> dict[str, dataclasses.Field]:
    """Flat name -> field of every setting a train.py flag or ``--set`` names, in --help order:
    TrainConfig's fields, with ``env`` standing for its ENV_FLAGS (``preset`` included: train.py
    gives it a flag of its own)."""
    env = {f.name: f for f in dataclasses.fields(EnvConfig)}
    out = {}
    for f in dataclasses.fields(TrainConfig):
        if f.name == "env":
            out.update((name, env[name]) for name in ENV_FLAGS)
        else:
            out[f.name] = f
    return out


# Allowed ranges of the numeric fields: "[a, b]" / "(a, b)" intervals, inf for no bound, and an
# optional note on what a boundary value means. TrainConfig.validate() checks every row; a new
# numeric field only needs a row here. Float fields without a row must be finite.
RANGES: dict[str, tuple[str, str]] = {
    "mix_weight": ("[0, 1]", ""),
    "stage_steps": ("[1, inf)", ""),
    "episode_length": ("[1, inf)", "control steps before truncation"),
    "context_random_size": ("[0, inf)", "0 = one-hot maze part only"),
    "wall_rays": ("[0, inf)", "0 = off"),
    "foot_slots": ("[0, inf)", "0 = as many as the torso"),
    "time_penalty": ("[0, inf)", ""),
    "ctrl_cost": ("[0, inf)", ""),
    "num_envs": ("[1, inf)", ""),
    "unroll_length": ("[1, inf)", ""),
    "num_minibatches": ("[1, inf)", ""),
    "update_epochs": ("[1, inf)", ""),
    "learning_rate": ("(0, inf)", ""),
    "desired_kl": ("[0, inf)", "0 = off"),
    "max_grad_norm": ("(0, inf)", ""),
    "gamma": ("(0, 1]", ""),
    "gae_lambda": ("(0, 1]", ""),
    "clip_eps": ("(0, inf)", ""),
    "entropy_coef": ("[0, inf)", ""),
    "value_coef": ("[0, inf)", ""),
    "reward_scaling": ("(0, inf)", ""),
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
    "sc_imitation": ("[0, inf)", "0 = off"),
    "sc_imitation_steps": ("[1, inf)", ""),
    "iterations_per_call": ("[1, inf)", ""),
    "checkpoint_every": ("[1, inf)", ""),
    "stall_timeout_s": ("[0, inf)", "0 = never"),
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
    """The RANGES table, plus finiteness of every other float setting (`flag_fields`)."""
    for name in flag_fields():
        value = config.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if name in RANGES:
            msg = range_message(name, value, *RANGES[name])
        elif isinstance(value, float) and not math.isfinite(value):
            msg = f"--{name.replace('_', '-')} must be a finite number; got {value}"
        else:
            msg = None
        if msg:
            raise ConfigError(msg)


# settings of how a run is executed, not of what it computes: `train.py --resume` may change them.
# --devices reshards the same batch (the same run up to float summation order), so a run started on
# one host resumes on another with fewer GPUs; the watchdog's timeout changes nothing computed.
RESUME_MAY_CHANGE = ("devices", "stall_timeout_s")


def check_devices(config: "TrainConfig") -> int:
    """The number of devices the run uses (``--devices``, or with 0 all of them); ConfigError
    unless it is at most the devices present and divides --num-envs. train.py asks before the
    run directory is made, the Trainer again when it builds its mesh (imports jax; compiles
    nothing)."""
    if config.devices == 1:
        return 1
    import jax

    n = len(jax.devices() if jax.process_count() > 1 else jax.local_devices())
    if config.devices > n:
        raise ConfigError(f"--devices {config.devices} but only {n} device{'s' if n != 1 else ''} "
                          f"({jax.default_backend()}) {'are' if n != 1 else 'is'} present")
    used = config.devices or n
    if config.num_envs % used:
        how = f"--devices 0 uses all {n} present" if config.devices == 0 else f"--devices {used}"
        raise ConfigError(f"--num-envs {config.num_envs} is not divisible by the {used} devices in use ({how}); "
                          f"pass --devices 1, or a --num-envs that {used} divides")
    return used


# Presets: a name -> the settings it changes from the defaults (flat names, as the flags).
# CPU, a minute or two: tiny batch, short episodes, two mazes' worth of steps per stage;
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


def parse_value(name: str, text: str) -> Any:
    """A setting's text (a flag's or ``--set``'s) -> its value, typed like its default.

    Tuples are comma-separated ints (``0,1``, ``64,64``; an empty text is the empty tuple);
    booleans go through `parse_bool`. ValueError if the text cannot be read so, an empty item
    included (``0,,1`` is more likely a typo than the seeds 0 and 1).
    """
    default = TrainConfig().get(name)
    if isinstance(default, bool):
        return parse_bool(text)
    if isinstance(default, tuple):
        if not text.strip():
            return ()
        items = [x.strip() for x in text.split(",")]
        if "" in items:
            raise ValueError(f"empty item in {text!r}")
        return tuple(int(x) for x in items)
    return type(default)(text)


def type_name(name: str) -> str:
    """What a setting's text must be: int, float, str, bool or ints (comma-separated)."""
    default = TrainConfig().get(name)
    return "comma-separated ints" if isinstance(default, tuple) else type(default).__name__


def parse_override(text: str, flag: str = "--set") -> tuple[str, Any]:
    """``"field=value"`` -> (flat name, value typed like the setting's default); ConfigError if unknown.

    The names are those of `flag_fields` (``num_envs``, ``healthy_reward``; ``-`` for ``_``).
    ``flag`` is the option the error message names (a benchmark's own ``--ours-set``, say).
    """
    name, sep, raw = text.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or name not in flag_fields() or name == "preset":
        raise ConfigError(f"{flag} expects FIELD=VALUE with a TrainConfig field; got {text!r}")
    try:
        return name, parse_value(name, raw)
    except ValueError:
        raise ConfigError(f"{flag} {name}: cannot read {raw!r} as {type_name(name)}") from None


def apply_preset(name: str, base: TrainConfig | None = None) -> TrainConfig:
    if name not in PRESETS:
        raise ConfigError(f"--preset must be one of {', '.join(PRESETS)}; got {name!r}")
    return (base or TrainConfig()).replace(preset=name, **PRESETS[name])
