"""The fused trainer: rollout, GAE, PPO, diversity exploration and self-correction in one jitted step.

`Trainer.run_chunk` is ONE compiled program for every curriculum stage: it runs
``iterations_per_call`` training iterations under `lax.scan`, vmapped over seeds,
with the stage entering as data (`StageData`: maze sampling weights, learning
rate schedule, loss weights). The host calls it, then syncs to log, evaluate and
checkpoint.

One iteration, `Trainer._iteration` (shapes for one seed; B envs, R replay envs, L = unroll_length),
is a short list of phases, each returning its own metrics:
 1. (sc) `self_correction.prepare_replay`: sample R stored windows from the memory;
    reset R *replay envs* to their stored physics states (same maze and context). The
    replay envs step in the SAME vmapped batch as the B training envs, so self-correction
    adds R/B of env work and no sequential latency.
 2. `rollout`: L steps of B + R envs (`lax.scan`, auto-reset) -> `Transition` [L, B + R].
    GAE and PPO use it time-major; everything on windows (D, self-correction, memory) uses
    its one batch-major copy [B + R, L] (`Transition.batch_major`).
 3. `_ppo_data`: values and GAE on the B training envs (truncation bootstraps from the
    pre-reset obs).
 4. `ppo_update`: ``update_epochs`` x ``num_minibatches``; a minibatch is B / num_minibatches
    whole envs ([L, M] transitions). With a state head the L1 loss of equation 4
    joins each minibatch loss.
 4b. (sc, ``sc_imitation`` > 0; beyond the paper) `self_imitation_update`: the actor alone
    imitates the stored actions of the replayed windows its gate takes (they beat the new
    rollout, or with ``sc_imitation_gate="value"`` the critic's value of their start).
 5. (de / sc) `discriminator_update`: ``de_updates`` discriminator updates on ``de_windows``
    rollout windows [W, L, S]: the discriminator minimises the cross entropy of the maze
    label; with DE the policy minimises it too through its predicted states (equation 3).
    With SC, equation 5 on the replayed windows where the stored return beats the new one.
 6. (sc) `self_correction.update_memory`: replace the stored windows that the new rollout
    beat; insert ``buffer_insert`` new windows from the training envs.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.training.acme import running_statistics

from cdan_jax.agent.discriminator import TrajectoryDiscriminator
from cdan_jax.agent.networks import gaussian_log_prob, make_networks, sample_action
from cdan_jax.algo import buffer as buffer_lib
from cdan_jax.algo import cdan_losses
from cdan_jax.algo import rollout as rollout_lib
from cdan_jax.algo import self_correction as sc_lib
from cdan_jax.algo.ppo_losses import PPOBatch, compute_gae, ppo_loss
from cdan_jax.algo.rollout import Transition
from cdan_jax.config import ADAPTIVE_LR_BOUNDS, ADAPTIVE_LR_FACTOR, TrainConfig
from cdan_jax.env import mazes as mazes_lib
from cdan_jax.env.cam import ContinualAntMaze
from cdan_jax.algo.self_correction import memory_replacement  # noqa: F401  (re-exported: tests, probes)


@flax.struct.dataclass
class StageData:
    """Everything a stage changes, as traced values (no recompilation between stages)."""

    maze_weights: jax.Array  # [n_mazes] p(T_i): sampling weights of each new episode's maze
    stage_iteration: jax.Array  # [] int32, iterations already done in this stage
    stage_iterations: jax.Array  # [] int32, iterations in this stage (learning-rate schedule)
    active_iterations: jax.Array  # [] int32, how many of this call's iterations run (the rest are skipped)
    learning_rate: jax.Array  # [] base learning rate
    desired_kl: jax.Array  # [] > 0: the adaptive learning rate's KL target (`adaptive_learning_rate`); 0 = schedule
    entropy_coef: jax.Array
    state_loss_weight: jax.Array
    de_weight: jax.Array
    sc_weight: jax.Array
    sc_disc_weight: jax.Array
    sc_imitation: jax.Array
    # [] int32: memory windows with a smaller id were stored before this stage began
    # (ids count buffer_insert per iteration from 0; self-imitation's "past_stages" scope)
    first_window_id: jax.Array


@flax.struct.dataclass
class TrainState:
    """One seed's whole training state (the trainer stacks seeds on a leading axis)."""

    params: Any  # {"policy": ..., "value": ...}
    opt_state: Any
    disc_params: Any
    disc_opt_state: Any
    aux_opt_state: Any  # Adam state of the policy's DE / self-correction steps (kept apart from PPO's)
    obs_stats: running_statistics.RunningStatisticsState
    env_state: Any  # brax State [B]
    buffer: buffer_lib.WindowBuffer
    episode_return: jax.Array  # [B] running undiscounted return of each env's episode
    key: jax.Array
    iteration: jax.Array  # [] int32, iterations done in total
    window_counter: jax.Array  # [] int32, ids of inserted windows


@flax.struct.dataclass
class WindowBatch:
    """The training envs' rollout as discriminator windows (one seed; normalised with the rollout's statistics)."""

    obs: jax.Array  # [B, L, O] observations, the state head's input
    real: jax.Array  # [B, L, S] real next states s_t
    mask: jax.Array  # [B, L] 1 up to the first episode end
    labels: jax.Array  # [B] int32 maze index of each window


@flax.struct.dataclass
class ReplayBatch:
    """Self-correction's inputs: the new rollouts from R stored starts beside the stored windows."""

    obs: jax.Array  # [R, L, O] normalised observations of the new rollout
    mask: jax.Array  # [R, L] its window mask
    stored_real: jax.Array  # [R, L, S] the stored window's real states, normalised
    stored_mask: jax.Array  # [R, L]
    better: jax.Array  # [R] bool, the stored return beats the new one (eq. 5's condition)
    valid: jax.Array  # [R] bool, the sampled slot was filled
    # self-imitation only (sc_imitation > 0), else None: the stored window's observations and actions
    stored_obs: Any = None  # [R, L, O] normalised
    stored_actions: Any = None  # [R, L, A]
    imitate: Any = None  # [R] bool: the gate's choice, and the window is in `sc_imitation_scope`
    gate: Any = None  # [R] bool: `sc_imitation_gate`'s choice before the scope (`better` for "replay")


def stage_weights(num_mazes: int, stage: int, distribution: str, mix_weight: float = 0.5) -> np.ndarray:
    """p(T_i) for stage ``stage`` (0-based) over the curriculum's mazes -> [num_mazes]."""
    w = np.zeros(num_mazes, np.float32)
    if distribution == "current" or stage == 0:
        w[stage] = 1.0
    elif distribution == "seen":
        w[: stage + 1] = 1.0 / (stage + 1)
    elif distribution == "mix":
        w[stage] = mix_weight
        w[:stage] = (1.0 - mix_weight) / stage
    else:
        raise ValueError(f"unknown task distribution {distribution!r}")
    return w


def clip_by_subtree_norm(max_norm: float) -> optax.GradientTransformation:
    """`optax.clip_by_global_norm` applied to each top-level subtree of a dict on its own
    (``{"policy": ..., "value": ...}``): one network's large gradient cannot shrink another's step."""
    inner = optax.clip_by_global_norm(max_norm)

    def update_fn(updates, state, params=None):
        del params
        return {k: inner.update(u, optax.EmptyState())[0] for k, u in updates.items()}, state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update_fn)


def _adam(clip: float, per_subtree: bool = False):
    return optax.chain(clip_by_subtree_norm(clip) if per_subtree else optax.clip_by_global_norm(clip),
                       optax.inject_hyperparams(optax.adam)(learning_rate=1e-3))


def _subtree_update(optimizer, grads, opt_state, params, owner: str):
    """One step of ``optimizer`` (a dict-of-networks Adam) on ``params[owner]`` alone.

    The authors' policy-side DE / self-correction steps reuse PPO's Adam (TF1's
    ``apply_gradients`` skips variables without a gradient): only ``owner``'s
    parameters and moments change; the other networks' moments are left as they
    were (a zero gradient would otherwise decay them and momentum move the weights).
    """
    full = {k: (g if k == owner else jax.tree.map(jnp.zeros_like, g)) for k, g in grads.items()}
    updates, new_state = optimizer.update(full, opt_state, params)
    params = {**params, owner: optax.apply_updates(params[owner], updates[owner])}

    def keep_owner(path, old, new):
        in_other = any(isinstance(k, jax.tree_util.DictKey) and k.key in grads and k.key != owner for k in path)
        return old if in_other else new

    new_state = jax.tree_util.tree_map_with_path(keep_owner, opt_state, new_state)
    return params, new_state


def adaptive_learning_rate(lr, kl, desired_kl):
    """The next learning rate from this update's mean KL (rsl_rl's ``schedule="adaptive"``, applied
    once per iteration rather than per minibatch): / 1.5 when ``kl > 2 desired_kl``, x 1.5 when
    ``0 < kl < desired_kl / 2``, else unchanged; kept within ``ADAPTIVE_LR_BOUNDS``.
    lr, kl: [] (or any matching shape); desired_kl: [] > 0."""
    lo, hi = ADAPTIVE_LR_BOUNDS
    down = jnp.maximum(lr / ADAPTIVE_LR_FACTOR, lo)
    up = jnp.minimum(lr * ADAPTIVE_LR_FACTOR, hi)
    return jnp.where(kl > 2.0 * desired_kl, down, jnp.where((kl > 0) & (kl < desired_kl / 2.0), up, lr))


def _get_lr(opt_state):
    """The learning rate held in a `_adam` state (the one `_set_lr` wrote) -> []."""
    return opt_state[1].hyperparams["learning_rate"]


def _set_lr(opt_state, lr):
    """optax.inject_hyperparams keeps the learning rate in the state: set it as traced data."""
    inner = opt_state[1]
    hp = dict(inner.hyperparams)
    hp["learning_rate"] = jnp.asarray(lr, jnp.float32)
    return (opt_state[0], inner._replace(hyperparams=hp)) + tuple(opt_state[2:])


class Trainer:
    """Builds the env, networks and the compiled per-stage step for one `TrainConfig`.

    Nothing is compiled at construction; `run_chunk` and `evaluate` compile on
    first call (once for all stages).
    """

    def __init__(self, config: TrainConfig, maze_list: Sequence[mazes_lib.Maze] | None = None):
        self.config = cfg = config.validate()
        if maze_list is None:
            maze_list = mazes_lib.load_curriculum(mazes_lib.curriculum_file(cfg.curriculum))
        self.maze_list = tuple(maze_list)
        self.env_config = cfg.env  # validate() refuses one that does not auto-reset
        self.env = ContinualAntMaze(self.maze_list, self.env_config)
        # the algo's switches, resolved once: a next-state head (and with it the discriminator and
        # its update phase: every algo but baseline), and R replay envs of self-correction (0: none)
        self._has_head = cfg.uses_discriminator
        self._replays = cfg.replay_batch if cfg.uses_sc else 0
        self.num_mazes = self.env.num_mazes
        self.num_stages = self.num_mazes
        self.state_size = self.env.disc_observation_size
        self.networks = make_networks(
            self.env.observation_size, self.env.action_size,
            state_pred_size=self.state_size if self._has_head else 0,
            hidden_sizes=cfg.hidden_sizes, activation=cfg.activation, init_log_std=cfg.init_log_std,
            state_head=cfg.state_head, value_hidden_sizes=cfg.value_hidden_sizes)
        self.discriminator = TrajectoryDiscriminator(num_classes=self.num_mazes, hidden_size=cfg.disc_hidden)
        self.optimizer = _adam(cfg.max_grad_norm, per_subtree=cfg.grad_clip_scope == "per_network")
        self.disc_optimizer = _adam(cfg.disc_grad_clip)
        # aux_optimizer="separate": the policy-side DE / self-correction steps on the state head's
        # network get an Adam state of their own; "shared" (authors) steps PPO's (`_subtree_update`)
        self.aux_optimizer = _adam(cfg.max_grad_norm)
        self._eval_steps = cfg.eval_steps or cfg.env.episode_length
        self._eval_programs = {}  # (episodes, steps, record_qpos) -> jitted evaluation, built on first use
        self._setup_devices()
        self.run_chunk = jax.jit(self._chunk_all_seeds, donate_argnums=0)

    # ------------------------------------------------------------------ devices
    def _setup_devices(self):
        """A 1-D `Mesh` over the local devices; the env axis of the state is sharded along it.

        Everything else (parameters, optimiser and normaliser state, buffer) is
        replicated. jit (GSPMD) partitions the step from these shardings: each device
        steps its share of the envs, and the losses, being means over the global
        batch, give the same gradients as on one device (up to float summation order).
        """
        from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

        from cdan_jax.config import check_devices

        # one process: its local devices; several processes (after jax.distributed.initialize,
        # `train.py --distributed`): every device of every host, one global mesh
        local = jax.devices() if jax.process_count() > 1 else jax.local_devices()
        n = check_devices(self.config)  # at most len(local), and it divides num_envs
        self.num_devices = n
        self.mesh = Mesh(np.array(local[:n]), ("env",))
        self._replicated = NamedSharding(self.mesh, P())
        self._env_sharded = NamedSharding(self.mesh, P(None, "env"))  # [S, B, ...]

    def state_shardings(self, ts: TrainState):
        rep, env = self._replicated, self._env_sharded
        shard = jax.tree.map(lambda _: rep, ts)
        # zero-size leaves (mjx.Data's empty fields) come back replicated: give them that
        # sharding from the start, or the second call would see new input shardings and recompile
        return shard.replace(env_state=jax.tree.map(lambda x: env if x.size else rep, ts.env_state),
                             episode_return=env)

    def _chunk_all_seeds(self, ts: TrainState, stage: StageData):
        ts, metrics = jax.vmap(self._chunk, in_axes=(0, None))(ts, stage)
        if self.num_devices > 1:  # keep the env axis where it was, chunk after chunk
            ts = jax.lax.with_sharding_constraint(ts, self.state_shardings(ts))
        return ts, metrics

    # ------------------------------------------------------------------ set-up
    def stage_data(self, stage: int, stage_iteration: int = 0, active: int | None = None) -> StageData:
        cfg = self.config
        k = cfg.iterations_per_call
        return StageData(
            maze_weights=jnp.asarray(stage_weights(self.num_mazes, stage, cfg.task_distribution, cfg.mix_weight)),
            stage_iteration=jnp.int32(stage_iteration),
            stage_iterations=jnp.int32(cfg.iterations_per_stage),
            active_iterations=jnp.int32(k if active is None else active),
            learning_rate=jnp.float32(cfg.learning_rate),
            desired_kl=jnp.float32(cfg.desired_kl),
            entropy_coef=jnp.float32(cfg.entropy_coef),
            state_loss_weight=jnp.float32(cfg.state_loss_weight),
            de_weight=jnp.float32(cfg.de_weight),
            sc_weight=jnp.float32(cfg.sc_weight),
            sc_disc_weight=jnp.float32(cfg.sc_disc_weight),
            sc_imitation=jnp.float32(cfg.sc_imitation),
            first_window_id=jnp.int32(stage * cfg.iterations_per_stage * cfg.buffer_insert),
        )

    def init(self, seeds: Sequence[int] | None = None) -> TrainState:
        """A fresh TrainState per seed, stacked on a leading [S] axis."""
        seeds = tuple(self.config.seeds if seeds is None else seeds)
        init = jax.vmap(self._init_one)
        seeds = jnp.asarray(seeds, jnp.uint32)
        if self.num_devices == 1:
            return jax.jit(init)(seeds)
        # created in place with its shardings (no host copy: works across hosts too)
        shardings = self.state_shardings(jax.eval_shape(init, seeds))
        return jax.jit(init, out_shardings=shardings)(seeds)

    def _example_window(self) -> buffer_lib.Window:
        """A zero window (shapes and dtypes of the memory's rows), through `self_correction.make_windows`."""
        L, S, O, A = self.config.unroll_length, self.state_size, self.env.observation_size, self.env.action_size
        nq, nv = self.env.mj_model.nq, self.env.mj_model.nv
        z = jnp.zeros
        starts = dict(qpos=z(nq), qvel=z(nv), maze_index=jnp.int32(0), context=z(self.env.context_size),
                      step_count=jnp.int32(0), qacc_warmstart=z(nv))
        steps = Transition(obs=z((L, O)), action=z((L, A)), final_obs=z((L, O)), state_pred=z((L, S)),
                           **{f: z(L) for f in ("log_prob", "value", "reward", "done", "truncation", "success",
                                                "fell", "nan", "overflow")})
        return sc_lib.make_windows(starts, steps, S, self.config.gamma, jnp.int32(0))

    def _init_one(self, seed) -> TrainState:
        cfg = self.config
        key = jax.random.PRNGKey(seed)
        k_net, k_disc, k_env, key = jax.random.split(key, 4)
        params = self.networks.init(k_net)
        disc_params = self.discriminator.init(
            k_disc, jnp.zeros((1, cfg.unroll_length, self.state_size)), jnp.ones((1, cfg.unroll_length)))
        weights = jnp.asarray(stage_weights(self.num_mazes, 0, cfg.task_distribution, cfg.mix_weight))
        env_state = jax.vmap(self.env.reset_with_weights, in_axes=(0, None))(
            jax.random.split(k_env, cfg.num_envs), weights)
        capacity = cfg.buffer_capacity if self._replays else 1
        return TrainState(
            # the adaptive rate's start (a schedule overwrites it every iteration)
            params=params, opt_state=_set_lr(self.optimizer.init(params), cfg.learning_rate),
            disc_params=disc_params, disc_opt_state=self.disc_optimizer.init(disc_params),
            aux_opt_state=self.aux_optimizer.init(params[self.networks.state_owner or "policy"]),
            obs_stats=running_statistics.init_state(jnp.zeros(self.env.observation_size)),
            env_state=env_state,
            buffer=buffer_lib.buffer_init(self._example_window(), capacity),
            episode_return=jnp.zeros(cfg.num_envs), key=key,
            iteration=jnp.int32(0), window_counter=jnp.int32(0))

    # ------------------------------------------------------------------ policy
    def _normalize(self, stats, obs):
        """obs [..., O] -> the policy's input [..., O]: running mean/std normalisation, with the parts
        whose ``normalize_<part>`` is false left raw: the context's last C entries (a maze not yet
        trained has std 1e-6 there: its one-hot would enter at 1e6, then shrink over its stage as the
        statistics catch up) and the torso's x-y."""
        if not self.config.normalize_observations:
            return obs
        out = running_statistics.normalize(obs, stats)
        raw = self._raw_inputs(obs.shape[-1])
        return out if raw is None else jnp.where(raw, obs, out)

    def _raw_inputs(self, size: int):
        """[O] bool, true where the input stays raw; None when every part is normalised."""
        cfg, raw = self.config, np.zeros(size, bool)
        for part, normalized in (("context", cfg.normalize_context), ("position", cfg.normalize_position)):
            if not normalized:
                lo, hi = self.env.observation_parts()[part]
                raw[lo:hi] = True
        return jnp.asarray(raw) if raw.any() else None

    def _input_metrics(self, obs_n: jax.Array) -> dict:
        """The policy's input [L, B, O] per observation part: its largest |value| and the share of
        values beyond 5 (a tanh unit that one such input feeds is near saturation)."""
        out = {}
        for name, (lo, hi) in self.env.observation_parts().items():
            a = jnp.abs(obs_n[..., lo:hi])
            out[f"input/{name}_abs_max"] = jnp.max(a)
            out[f"input/{name}_over_5"] = jnp.mean(a > 5.0)
        return out

    def _eval_policy(self, eval_params, obs, key):
        """The evaluation policy: the Gaussian's mean (clipped by the env), or where the traced flag
        ``sampled`` is true an action drawn from it (the authors' evaluation). One flag in the data,
        not two programs: the mean-action and sampled-action evaluations share one compile."""
        policy_params, stats, sampled = eval_params
        dist = self.networks.policy_apply(policy_params, self._normalize(stats, obs))
        return jnp.where(sampled, sample_action(key, dist), dist.mean)

    def open_room_index(self) -> int:
        """The curriculum maze with the most free cells (square2 in CAM): the diversity plot's room."""
        return int(np.argmax([(~m.walls).sum() for m in self.maze_list]))

    def _rollout_eval(self, ts: TrainState, key: jax.Array, episodes: int, steps: int,
                      layout_maze: int | None = None, sampled: bool = False, record_qpos: bool = False):
        """Runs (building and caching on first use) a seed-vmapped `make_evaluate` program. The open-room
        layout and the sampled actions are traced flags: the evaluation and the diversity rollout share
        one program where their episode counts are the same (the smoke preset's)."""
        spec = (episodes, steps, record_qpos)
        if spec not in self._eval_programs:
            from cdan_jax.algo.evaluation import make_evaluate

            self._eval_programs[spec] = jax.jit(jax.vmap(make_evaluate(
                self.env, self._eval_policy, episodes, steps, record_qpos=record_qpos), in_axes=((0, 0, None), 0, None)))
        # [S, 2]: one key per seed as given (`seed_keys`), or one key split over the seed axis
        keys = key if key.ndim == 2 else jax.random.split(key, ts.iteration.shape[0])
        layout = jnp.int32(-1 if layout_maze is None else layout_maze)
        return self._eval_programs[spec]((*self.eval_params(ts), jnp.asarray(sampled)), keys, layout)

    def seed_keys(self, base: int, tag: int) -> jax.Array:
        """[S, 2] evaluation keys, each from its seed alone: ``split(fold_in(PRNGKey(base + seed), tag), 1)[0]``.
        A seed's evaluation (start yaws, joint noise, sampled actions) is then the same in a one-seed
        run and in a vmapped run of several, wherever it sits there, so models trained in different
        runs are paired by seed in their evaluations too. For a one-seed run it is the key that
        splitting ``fold_in(PRNGKey(base + seed), tag)`` over the seed axis gave before."""
        return jnp.stack([jax.random.split(jax.random.fold_in(jax.random.PRNGKey(base + s), tag), 1)[0]
                          for s in self.config.seeds])

    def diversity(self, ts: TrainState, key: jax.Array, episodes: int = 10, steps: int | None = None):
        """Trajectories in the open room under each maze's context -> EvalResult [S, ...]
        (its per-maze axis is the context's maze)."""
        return self._rollout_eval(ts, key, episodes, steps or self._eval_steps, self.open_room_index())

    def eval_params(self, ts: TrainState):
        return (ts.params["policy"], ts.obs_stats)

    def evaluate(self, ts: TrainState, key: jax.Array, sampled: bool = False, *, episodes: int | None = None,
                 steps: int | None = None, record_qpos: bool = False):
        """EvalResult with a leading [S] seed axis: every maze of the curriculum; the mean
        action, or with ``sampled`` an action drawn from the policy (the authors' evaluation).
        ``episodes`` / ``steps`` default to the config's evaluation; ``record_qpos`` also returns
        every step's qpos (the report's video renders those)."""
        return self._rollout_eval(ts, key, episodes or self.config.eval_episodes, steps or self._eval_steps,
                                  sampled=sampled, record_qpos=record_qpos)

    # ------------------------------------------------------------------ one iteration
    def _chunk(self, ts: TrainState, stage: StageData):
        """`iterations_per_call` iterations (the inactive tail is skipped by an unbatched cond)."""

        # The skipped branch needs the metrics' shapes. lax.cond traces the taken branch first, so
        # `run` records them there; the skipped branch reads them instead of tracing the whole
        # iteration (MJX step and all) a second time, which was half of the step's trace time.
        traced = {}

        def run(t, k):
            t, metrics = self._iteration(t, stage.replace(stage_iteration=stage.stage_iteration + k))
            traced["metrics"] = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), metrics)
            return t, metrics

        def body(ts, k):
            return jax.lax.cond(
                k < stage.active_iterations,
                lambda t: run(t, k),
                lambda t: (t, self._nan_metrics(t, stage, traced.get("metrics"))),
                ts)

        return jax.lax.scan(body, ts, jnp.arange(self.config.iterations_per_call))

    def _nan_metrics(self, ts, stage, shapes=None):
        """NaN metrics of one iteration (a skipped one); ``shapes`` if known, else traced here."""
        if shapes is None:
            shapes = jax.eval_shape(lambda t: self._iteration(t, stage)[1], ts)
        return jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shapes)

    def _iteration(self, ts: TrainState, stage: StageData):
        """replay set-up -> rollout -> GAE -> PPO -> discriminator / DE / SC -> memory."""
        cfg = self.config
        B, R = cfg.num_envs, self._replays
        key, k_roll, k_perm, k_de, k_ins, k_rep, k_rep_env = jax.random.split(ts.key, 7)
        frac = jnp.clip(stage.stage_iteration / jnp.maximum(stage.stage_iterations, 1), 0.0, 1.0)
        adaptive = stage.desired_kl > 0  # then the rate is the one the previous iteration left in Adam's state
        lr = jnp.where(adaptive, _get_lr(ts.opt_state),
                       stage.learning_rate * jnp.where(cfg.lr_decay, 1.0 - frac, 1.0))

        # the training envs sample new episodes from this stage's p(T_i); their state now is the windows' start
        start = ts.env_state.replace(info={**ts.env_state.info, "maze_weights": jnp.broadcast_to(
            stage.maze_weights, ts.env_state.info["maze_weights"].shape)})
        env_state = start
        if R:
            replay = sc_lib.prepare_replay(self.env, ts.buffer, start, stage.maze_weights, k_rep, k_rep_env, R)
            env_state = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), start, replay.env_state)
        final_state, tr = self.rollout(ts, env_state, k_roll)  # [L, B + R]
        windows = tr.batch_major()  # [B + R, L]: the layout of D, self-correction and the memory
        train = jax.tree.map(lambda x: x[:, :B], tr)  # GAE and PPO stay time-major
        train_windows = jax.tree.map(lambda x: x[:B], windows)
        d_batch = self._window_batch(ts, train_windows, start.info["maze_index"])
        metrics = {}

        data, m = self._ppo_data(ts, train, d_batch)
        metrics.update(m)
        params, opt_state, m = self.ppo_update(ts.params, _set_lr(ts.opt_state, lr), data, stage, k_perm)
        metrics.update(m)
        obs_stats = running_statistics.update(ts.obs_stats, train.obs.reshape(-1, train.obs.shape[-1])) \
            if cfg.normalize_observations else ts.obs_stats

        disc_params, disc_opt_state = ts.disc_params, ts.disc_opt_state
        aux_opt_state = _set_lr(ts.aux_opt_state, lr)
        r_batch = None
        if R:
            rep_windows = jax.tree.map(lambda x: x[B:], windows)
            replayed, r_batch = self._replay_batch(ts, replay, rep_windows, stage)
            if cfg.sc_imitation != 0:
                params, opt_state, m = self.self_imitation_update(params, opt_state, r_batch, stage)
                metrics.update(m)
        if self._has_head:
            (params, opt_state, aux_opt_state, disc_params, disc_opt_state), m = self.discriminator_update(
                (params, opt_state, aux_opt_state, disc_params, _set_lr(disc_opt_state, cfg.disc_learning_rate)),
                d_batch, r_batch, stage, k_de)
            metrics.update(m)

        buf, counter = ts.buffer, ts.window_counter
        if R:
            ins = jax.random.choice(k_ins, B, (cfg.buffer_insert,), replace=False)
            fresh = sc_lib.make_windows(
                sc_lib.env_starts(start, ins), jax.tree.map(lambda x: x[ins], train_windows), self.state_size,
                cfg.gamma, counter + jnp.arange(cfg.buffer_insert, dtype=jnp.int32))
            buf, m = sc_lib.update_memory(buf, replay, replayed, rep_windows.done, r_batch.better, fresh,
                                          cfg.sc_replace, eviction=cfg.memory_eviction,
                                          key=jax.random.fold_in(k_ins, 1))
            metrics.update(m)
            metrics["sc/past_stage_share"] = buffer_lib.past_stage_share(buf, stage.first_window_id)
            counter = counter + cfg.buffer_insert

        ep_return, m = rollout_lib.episode_metrics(train, ts.episode_return)
        metrics.update(m)
        metrics.update(rollout_lib.maze_metrics(train, [maze.name for maze in self.maze_list]))
        # adaptive: the next iteration's rate from this one's PPO KL (the DE / SC steps above used `lr`)
        opt_state = _set_lr(opt_state, jnp.where(
            adaptive, adaptive_learning_rate(lr, metrics["ppo/approx_kl"], stage.desired_kl), lr))
        metrics.update({"train/learning_rate": lr,
                        "train/policy_log_std": jnp.mean(params["policy"]["params"]["log_std"])})
        ts = ts.replace(
            params=params, opt_state=opt_state, disc_params=disc_params, disc_opt_state=disc_opt_state,
            aux_opt_state=aux_opt_state, obs_stats=obs_stats,
            env_state=jax.tree.map(lambda x: x[:B], final_state) if R else final_state,
            buffer=buf, episode_return=ep_return, key=key, iteration=ts.iteration + 1, window_counter=counter)
        return ts, metrics

    # ------------------------------------------------------------------ the phases
    def rollout(self, ts: TrainState, env_state, key):
        """L steps of the envs in ``env_state`` (B training + R replay) -> (final env state, Transition [L, N])."""
        return rollout_lib.rollout(self.networks, self.env, lambda o: self._normalize(ts.obs_stats, o),
                                   ts.params, env_state, key, self.config.unroll_length)

    def _window_batch(self, ts: TrainState, windows: Transition, labels: jax.Array) -> WindowBatch:
        """The training envs' windows [B, L] (batch-major) as the discriminator's batch, normalised
        with ``ts``'s statistics; ``labels`` [B]: each window's maze index at its start."""
        return WindowBatch(
            obs=self._normalize(ts.obs_stats, windows.obs),
            real=self._normalize(ts.obs_stats, windows.final_obs)[..., : self.state_size],
            mask=buffer_lib.window_mask(windows.done), labels=labels)

    def _ppo_data(self, ts: TrainState, train: Transition, d_batch: WindowBatch):
        """Values and GAE of the training envs' rollout [L, B] -> (PPO's data [L, B, ...], metrics).

        Everything is normalised with the rollout-time statistics, as the log-probs were.
        """
        cfg, net = self.config, self.networks
        obs_n = self._normalize(ts.obs_stats, train.obs)
        next_obs_n = self._normalize(ts.obs_stats, train.final_obs)
        next_values = net.value_apply(ts.params["value"], next_obs_n)
        terminations = train.done * (1.0 - train.truncation)  # truncation bootstraps from the pre-reset obs
        reward, metrics = train.reward, self._input_metrics(obs_n)
        if cfg.reward_scaling != 1.0:  # brax's `reward_scaling`: the env's reward only, before GAE
            reward = reward * cfg.reward_scaling
        if cfg.diversity_reward != 0:  # beyond the paper: the actor is paid for context-typical states
            _, step_logits = self.discriminator.apply(ts.disc_params, d_batch.real,
                                                      method=TrajectoryDiscriminator.per_step)
            r_div = cdan_losses.diversity_reward(step_logits, d_batch.labels, d_batch.mask)  # [B, L]
            metrics["reward/diversity"] = jnp.mean(r_div)  # before centring: how well D tells the contexts
            if cfg.diversity_reward_center == "context_step_mean":  # B: this seed's windows (vmapped per seed)
                r_div = cdan_losses.center_per_context_step(r_div, d_batch.mask, d_batch.labels,
                                                            step_logits.shape[-1])
            reward = reward + cfg.diversity_reward * r_div.T
        advantages, returns = compute_gae(reward, train.value, next_values, terminations,
                                          train.done, cfg.gamma, cfg.gae_lambda)
        # target: s_t, the real next state of eq. 4
        data = dict(obs=obs_n, action=train.action, log_prob=train.log_prob, value=train.value,
                    adv=advantages, ret=returns, target=next_obs_n[..., : self.state_size])
        return data, metrics

    def _replay_batch(self, ts: TrainState, replay: sc_lib.Replay, rep_windows: Transition, stage: StageData):
        """The replay envs' rollout [R, L] -> (its memory windows, self-correction's `ReplayBatch`)."""
        replayed = sc_lib.replayed_windows(replay, rep_windows, self.state_size, self.config.gamma)
        better = cdan_losses.self_correction_mask(
            replay.stored.discounted_return, replayed.discounted_return, replay.valid)
        imitation = {}
        cfg = self.config
        if cfg.sc_imitation != 0:
            stored_obs = self._normalize(ts.obs_stats, sc_lib.stored_observations(rep_windows.obs[:, 0], replay.stored))
            gate = better
            if cfg.sc_imitation_gate == "value":  # Oh et al.'s R > V(s), with the rollout-time critic
                # V(start) is the rollout's own value of the replay's first step (same critic, same
                # statistics, the stored start's observation); only the end needs a pass
                end_obs = self._normalize(ts.obs_stats, sc_lib.window_end_observations(replay.stored))
                end_value = self.networks.value_apply(ts.params["value"], end_obs)
                scale = 1.0 / cfg.reward_scaling  # the critic learns the scaled reward's returns
                gate = sc_lib.value_gate(replay.stored, rep_windows.value[:, 0] * scale, end_value * scale,
                                         replay.valid, cfg.gamma, self.env_config.episode_length)
            imitate = sc_lib.imitation_mask(gate, replay.stored.window_id, stage.first_window_id,
                                            cfg.sc_imitation_scope)
            imitation = dict(stored_obs=stored_obs, stored_actions=replay.stored.actions, imitate=imitate, gate=gate)
        return replayed, ReplayBatch(
            obs=self._normalize(ts.obs_stats, rep_windows.obs), mask=replayed.mask,
            stored_real=self._normalize_states(ts.obs_stats, replay.stored.real_states),
            stored_mask=replay.stored.mask, better=better, valid=replay.valid, **imitation)

    def ppo_update(self, params, opt_state, data: dict, stage: StageData, key):
        """``update_epochs`` x ``num_minibatches`` PPO steps; a minibatch is M whole envs [L, M]
        of ``data`` [L, B, ...]. With a state head the L1 loss of eq. 4 joins each minibatch's loss.
        -> (params, opt_state, metrics)."""
        cfg, net = self.config, self.networks

        def minibatch_loss(p, mb):
            batch = PPOBatch(obs=mb["obs"].reshape(-1, mb["obs"].shape[-1]),
                             actions=mb["action"].reshape(-1, mb["action"].shape[-1]),
                             log_probs=mb["log_prob"].reshape(-1), values=mb["value"].reshape(-1),
                             advantages=mb["adv"].reshape(-1), returns=mb["ret"].reshape(-1))
            loss, metrics = ppo_loss(p["policy"], p["value"], net, batch, clip_eps=cfg.clip_eps,
                                     value_coef=cfg.value_coef, entropy_coef=stage.entropy_coef)
            if self._has_head:
                pred = net.state_apply(p, mb["obs"])
                l1 = cdan_losses.state_prediction_loss(pred, mb["target"], jnp.ones(pred.shape[:-1]),
                                                       cfg.state_loss_reduction)
                loss = loss + stage.state_loss_weight * l1
                metrics = {**metrics, "state_l1": l1}
            return loss, metrics

        def minibatch_step(carry, idx):
            params, opt_state = carry
            mb = jax.tree.map(lambda x: x[:, idx], data)
            grads, metrics = jax.grad(minibatch_loss, has_aux=True)(params, mb)
            metrics = {**metrics, **self._clip_metrics(grads)}
            updates, opt_state = self.optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), metrics

        def epoch(carry, k):
            perm = jax.random.permutation(k, cfg.num_envs).reshape(cfg.num_minibatches, cfg.minibatch_windows)
            return jax.lax.scan(minibatch_step, carry, perm)

        (params, opt_state), metrics = jax.lax.scan(
            epoch, (params, opt_state), jax.random.split(key, cfg.update_epochs))
        return params, opt_state, {f"ppo/{k}": v.mean() for k, v in metrics.items()}

    def self_imitation_update(self, params, opt_state, r_batch: ReplayBatch, stage: StageData):
        """Beyond the paper (self-imitation): ``sc_imitation_steps`` steps of the actor alone, with
        PPO's Adam, on `cdan_losses.self_imitation_loss` over the replayed windows [R, L] of
        ``r_batch.imitate``: the gate takes it (``sc_imitation_gate``: the stored return beats the
        new one, or its bootstrapped return beats the critic's value of its start), and (scope
        ``past_stages``) the window was stored before this stage. ``sc_imitation_target`` "mean"
        holds the spread out of the gradient. Unlike eq. 5 through the state head, this acts on the
        policy directly. An iteration with no such window takes no step. -> (params, opt_state, metrics)."""
        net = self.networks

        hold_spread = self.config.sc_imitation_target == "mean"

        def loss(p):
            out = net.policy_apply(p["policy"], r_batch.stored_obs)
            # "mean": the spread enters as a constant, so only the mean action is pulled
            log_std = jax.lax.stop_gradient(out.log_std) if hold_spread else out.log_std
            log_probs = gaussian_log_prob(out.mean, log_std, r_batch.stored_actions)  # [R, L]
            nll, metrics = cdan_losses.self_imitation_loss(log_probs, r_batch.stored_mask, r_batch.imitate)
            return stage.sc_imitation * nll, metrics

        any_imitated = jnp.any(r_batch.imitate)

        def step(carry, _):
            grads, metrics = jax.grad(loss, has_aux=True)(carry[0])
            new = _subtree_update(self.optimizer, grads, carry[1], carry[0], "policy")
            # nothing to imitate: no step, or Adam's momentum alone would move the actor
            carry = jax.tree.map(lambda n, o: jnp.where(any_imitated, n, o), new, carry)
            return carry, {**metrics, "imitation_grad_norm": optax.tree_utils.tree_norm(grads["policy"])}

        (params, opt_state), metrics = jax.lax.scan(step, (params, opt_state), None,
                                                    length=self.config.sc_imitation_steps)
        metrics = {k: v.mean() for k, v in metrics.items()}
        if r_batch.gate is not None:  # the gate's share of the filled slots, before the scope
            metrics["imitation_gate_rate"] = cdan_losses._masked_mean(r_batch.gate.astype(jnp.float32), r_batch.valid)
        return params, opt_state, {f"sc/{k}": v for k, v in metrics.items()}

    def _clip_metrics(self, grads: dict) -> dict:
        """Gradient norms of one PPO minibatch step per network (``grad_norm_<net>``, before the
        clip) and ``clip_scale_policy``: the factor the clip multiplies the actor's gradient by
        (1 = unclipped). With the global clip a large critic / L1 gradient shrinks it too."""
        cfg = self.config
        norms = {k: optax.tree_utils.tree_norm(g) for k, g in grads.items()}
        total = optax.tree_utils.tree_norm(grads)
        scope = norms["policy"] if cfg.grad_clip_scope == "per_network" else total
        return {**{f"grad_norm_{k}": v for k, v in norms.items()}, "grad_norm_total": total,
                "clip_scale_policy": jnp.minimum(1.0, cfg.max_grad_norm / jnp.maximum(scope, 1e-12))}

    def discriminator_update(self, carry, d_batch: WindowBatch, r_batch: ReplayBatch | None,
                             stage: StageData, key):
        """``de_updates`` steps, each on ``de_windows`` windows [W, L] of the training envs.

        The discriminator minimises the cross entropy of the maze label; with DE the state head
        minimises it too through its predicted states (eq. 3). With replays (``r_batch``),
        eq. 5 where the stored return beats the new one: ``sc_loss`` hidden_l2 pulls D's LSTM
        states on the new predicted window toward those on the stored real one; soft_label is
        the soft cross entropy to D(stored real states), which D maximises.

        carry: (params, opt_state, aux_opt_state, disc_params, disc_opt_state) -> (carry, metrics).
        """
        cfg, net, D = self.config, self.networks, self.discriminator
        owner = net.state_owner
        per_step = cfg.disc_loss == "per_step"

        def class_loss(dp, states, mask, labels):
            """D's classification loss on windows [W, L, S] (the disc_loss variant)."""
            if per_step:
                _, logits = D.apply(dp, states, method=TrajectoryDiscriminator.per_step)
                return cdan_losses.per_step_diversity_loss(logits, labels, mask, clip=cfg.disc_loss_clip)
            return cdan_losses.diversity_loss(D.apply(dp, states, mask), labels, clip=cfg.disc_loss_clip)

        def correction_loss(p, dp, dp_sg):
            """Eq. 5 on the replayed windows -> (policy-side term, discriminator-side term, metrics)."""
            new_pred = net.state_apply(p, r_batch.obs)  # [R, L, S]
            if cfg.sc_loss == "hidden_l2":  # authors: pull D's LSTM states toward the stored window's
                h_stored, _ = D.apply(dp_sg, r_batch.stored_real, method=TrajectoryDiscriminator.per_step)
                h_new, _ = D.apply(dp_sg, new_pred, method=TrajectoryDiscriminator.per_step)
                term, metrics = cdan_losses.hidden_state_correction_loss(
                    h_stored, h_new, r_batch.stored_mask, r_batch.mask, r_batch.better & r_batch.valid,
                    reduction=cfg.sc_reduction)
                return term, jnp.zeros(()), metrics
            # the paper's eq. 5: D(tau') as a soft label; D maximises what the policy minimises
            p_label = D.apply(dp_sg, r_batch.stored_real, r_batch.stored_mask)
            term, metrics = cdan_losses.self_correction_loss(
                p_label, D.apply(dp_sg, new_pred, r_batch.mask), r_batch.better, r_batch.valid)
            soft_disc, _ = cdan_losses.self_correction_loss(
                p_label, D.apply(dp, jax.lax.stop_gradient(new_pred), r_batch.mask), r_batch.better, r_batch.valid)
            return term, soft_disc, metrics

        def loss(p, dp, idx):
            mask, labels = d_batch.mask[idx], d_batch.labels[idx]
            pred = net.state_apply(p, d_batch.obs[idx])  # predicted states of W windows: [W, L, S]
            # the discriminator's own loss, on real or (held fixed) predicted windows
            d_in = d_batch.real[idx] if cfg.disc_input == "real" else jax.lax.stop_gradient(pred)
            d_loss, metrics = class_loss(dp, d_in, mask, labels)
            dp_sg = jax.lax.stop_gradient(dp)
            pol_loss = jnp.zeros(())
            if cfg.uses_de:  # the state head maximises log D too, through its predicted states
                pol_de, _ = class_loss(dp_sg, pred, mask, labels)
                pol_loss = pol_loss + stage.de_weight * pol_de
            if r_batch is not None:
                sc_term, soft_disc, sc_metrics = correction_loss(p, dp, dp_sg)
                if cfg.sc_loss != "hidden_l2":
                    d_loss = d_loss - stage.sc_disc_weight * soft_disc  # min over phi of eq. 5
                pol_loss = pol_loss + stage.sc_weight * sc_term
                metrics = {**metrics, **sc_metrics}
            return pol_loss + d_loss, metrics

        def step(carry, k):
            params, opt_state, aux, dp, dopt = carry
            idx = jax.random.choice(k, cfg.num_envs, (cfg.de_windows,), replace=False)
            (g_pol, g_disc), m = jax.grad(loss, argnums=(0, 1), has_aux=True)(params, dp, idx)
            # only the state head's network has a policy-side gradient here
            if cfg.aux_optimizer == "shared":
                params, opt_state = _subtree_update(self.optimizer, g_pol, opt_state, params, owner)
            else:
                upd, aux = self.aux_optimizer.update(g_pol[owner], aux, params[owner])
                params = {**params, owner: optax.apply_updates(params[owner], upd)}
            m = {**m, "aux_grad_norm": optax.tree_utils.tree_norm(g_pol[owner])}
            dupd, dopt = self.disc_optimizer.update(g_disc, dopt, dp)
            return (params, opt_state, aux, optax.apply_updates(dp, dupd), dopt), m

        carry, metrics = jax.lax.scan(step, carry, jax.random.split(key, cfg.de_updates))
        return carry, {f"disc/{k}": v.mean() for k, v in metrics.items()}

    def _normalize_states(self, stats, states):
        """Normalise raw discriminator states [..., S] with the obs statistics' first S entries, leaving
        raw what `_normalize` leaves raw (the x-y with ``normalize_position`` false), so the memory's
        stored states and the rollout's match."""
        if not self.config.normalize_observations:
            return states
        S = self.state_size
        sub = running_statistics.NestedMeanStd(mean=stats.mean[:S], std=stats.std[:S])
        out = running_statistics.normalize(states, sub)
        raw = self._raw_inputs(stats.mean.shape[-1])  # as `_normalize`: the same entries stay raw
        return out if raw is None else jnp.where(raw[:S], states, out)

    # ------------------------------------------------------------------ env-only reference
    def make_env_only_rollout(self):
        """The same (B + R) vmapped env stepping with random actions, no learning: the
        benchmark's reference for the trainer's overhead. Returns jitted f(env_state, key)."""
        L = self.config.unroll_length

        def f(env_state, key):
            def step(s, k):
                a = jax.random.normal(k, (s.obs.shape[0], self.env.action_size))
                s = jax.vmap(self.env.step)(s, a)
                return s, s.reward

            return jax.lax.scan(step, env_state, jax.random.split(key, L))

        return jax.jit(f)
