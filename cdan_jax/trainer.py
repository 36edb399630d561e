"""The fused trainer: rollout, GAE, PPO, diversity exploration and self-correction in one jitted step.

`Trainer.run_chunk` is ONE compiled program for every curriculum stage: it runs
``iterations_per_call`` training iterations under `lax.scan`, vmapped over seeds,
with the stage entering as data (`StageData`: maze sampling weights, learning
rate schedule, loss weights). The host calls it, then syncs to log, evaluate and
checkpoint.

One iteration (shapes for one seed; B envs, R replay envs, L = unroll_length):
 1. (sc) sample R stored windows from the ring buffer; reset R *replay envs* to
    their stored physics states (same maze and context). The replay envs step in
    the SAME vmapped batch as the B training envs, so self-correction adds R/B
    of env work and no sequential latency.
 2. rollout L steps of B + R envs (`lax.scan`, auto-reset): obs [L, B, O] ...
 3. GAE on the B training envs (truncation bootstraps from the pre-reset obs).
 4. PPO: ``update_epochs`` x ``num_minibatches``; a minibatch is B / num_minibatches
    whole envs ([L, M] transitions). With a state head the L1 loss of equation 4
    joins each minibatch loss.
 5. (de / sc) ``de_updates`` discriminator updates on ``de_windows`` rollout
    windows [W, L, S] of predicted states: the discriminator minimises the cross
    entropy of the maze label; with DE the policy minimises it too through its
    predicted states (equation 3). With SC, equation 5 on the replayed windows
    where the stored return beats the new one: the policy minimises the soft
    cross-entropy to D(stored real states), the discriminator maximises it.
 6. (sc) replace the stored windows that the new rollout beat; insert
    ``buffer_insert`` new windows from the training envs.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.training.acme import running_statistics

from cdan_jax import buffer as buffer_lib
from cdan_jax import cdan_losses, mazes as mazes_lib
from cdan_jax.config import TrainConfig
from cdan_jax.discriminator import TrajectoryDiscriminator
from cdan_jax.env import ContinualAntMaze, EnvConfig
from cdan_jax.losses import PPOBatch, compute_gae, ppo_loss
from cdan_jax.networks import gaussian_log_prob, make_networks, sample_action


@flax.struct.dataclass
class StageData:
    """Everything a stage changes, as traced values (no recompilation between stages)."""

    maze_weights: jax.Array  # [n_mazes] p(T_i): sampling weights of each new episode's maze
    stage_iteration: jax.Array  # [] int32, iterations already done in this stage
    stage_iterations: jax.Array  # [] int32, iterations in this stage (learning-rate schedule)
    active_iterations: jax.Array  # [] int32, how many of this call's iterations run (the rest are skipped)
    learning_rate: jax.Array  # [] base learning rate
    entropy_coef: jax.Array
    state_loss_weight: jax.Array
    de_weight: jax.Array
    sc_weight: jax.Array
    sc_disc_weight: jax.Array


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


def _set_lr(opt_state, lr):
    """optax.inject_hyperparams keeps the learning rate in the state: set it as traced data."""
    inner = opt_state[1]
    hp = dict(inner.hyperparams)
    hp["learning_rate"] = jnp.asarray(lr, jnp.float32)
    return (opt_state[0], inner._replace(hyperparams=hp)) + tuple(opt_state[2:])


def memory_replacement(better: jax.Array, valid: jax.Array, done: jax.Array, rule: str) -> jax.Array:
    """Which replayed memory windows the new rollout replaces -> [R] bool.

    Args:
      better: [R] bool, the stored window's return beats the new rollout's (eq. 5's condition).
      valid: [R] bool, the sampled slot was filled.
      done: [R, L] the new rollout's episode-end flags.
      rule: "beaten" (whenever the new rollout is at least as good) | "ended" (the authors' code:
        also only where the new rollout's episode ended inside the window).
    """
    replace = valid & ~better
    if rule == "ended":
        replace = replace & jnp.any(done > 0, axis=1)
    elif rule != "beaten":
        raise ValueError(f"unknown memory replacement rule {rule!r}")
    return replace


class Trainer:
    """Builds the env, networks and the compiled per-stage step for one `TrainConfig`.

    Nothing is compiled at construction; `run_chunk` and `evaluate` compile on
    first call (once for all stages).
    """

    def __init__(self, config: TrainConfig, maze_list: Sequence[mazes_lib.Maze] | None = None):
        self.config = cfg = config.validate()
        if maze_list is None:
            maze_list = mazes_lib.load_curriculum(cfg.curriculum or mazes_lib.DEFAULT_CURRICULUM)
        self.maze_list = tuple(maze_list)
        self.env_config = EnvConfig(
            wall_mode=cfg.wall_mode, episode_length=cfg.episode_length,
            context_random_size=cfg.context_random_size, wall_rays=cfg.wall_rays,
            progress_scale=cfg.progress_scale, time_penalty=cfg.time_penalty,
            ctrl_cost=cfg.ctrl_cost, goal_bonus=cfg.goal_bonus, healthy_reward=cfg.healthy_reward,
            auto_reset=True)
        self.env = ContinualAntMaze(self.maze_list, self.env_config)
        self.num_mazes = self.env.num_mazes
        self.num_stages = self.num_mazes
        self.state_size = self.env.disc_observation_size
        self.networks = make_networks(
            self.env.observation_size, self.env.action_size,
            state_pred_size=self.state_size if cfg.uses_state_head else 0,
            hidden_sizes=cfg.hidden_sizes, activation=cfg.activation, init_log_std=cfg.init_log_std,
            state_head=cfg.state_head)
        self.discriminator = TrajectoryDiscriminator(num_classes=self.num_mazes, hidden_size=cfg.disc_hidden)
        self.optimizer = _adam(cfg.max_grad_norm, per_subtree=cfg.grad_clip_scope == "per_network")
        self.disc_optimizer = _adam(cfg.disc_grad_clip)
        # aux_optimizer="separate": the policy-side DE / self-correction steps on the state head's
        # network get an Adam state of their own; "shared" (authors) steps PPO's (`_subtree_update`)
        self.aux_optimizer = _adam(cfg.max_grad_norm)
        self.num_replay = cfg.replay_batch if cfg.uses_sc else 0
        self._eval_steps = cfg.eval_steps or cfg.episode_length
        self._eval_programs = {}  # (episodes, steps, layout maze) -> jitted evaluation, built on first use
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

        from cdan_jax.config import ConfigError

        # one process: its local devices; several processes (after jax.distributed.initialize,
        # `train.py --distributed`): every device of every host, one global mesh
        local = jax.devices() if jax.process_count() > 1 else jax.local_devices()
        n = self.config.devices or len(local)
        if n > len(local):
            raise ConfigError(f"--devices {n} but only {len(local)} devices are present")
        if self.config.num_envs % n:
            raise ConfigError(f"--num-envs {self.config.num_envs} is not divisible by the {n} devices in use")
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
            entropy_coef=jnp.float32(cfg.entropy_coef),
            state_loss_weight=jnp.float32(cfg.state_loss_weight),
            de_weight=jnp.float32(cfg.de_weight),
            sc_weight=jnp.float32(cfg.sc_weight),
            sc_disc_weight=jnp.float32(cfg.sc_disc_weight),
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
        L, S, A = self.config.unroll_length, self.state_size, self.env.action_size
        nq, nv = self.env.mj_model.nq, self.env.mj_model.nv
        z = jnp.zeros
        return buffer_lib.Window(
            qpos=z(nq), qvel=z(nv), maze_index=jnp.int32(0), context=z(self.env.context_size),
            step_count=jnp.int32(0), real_states=z((L, S)), pred_states=z((L, S)), actions=z((L, A)),
            rewards=z(L), mask=z(L), discounted_return=z(()), window_id=jnp.int32(0),
            qacc_warmstart=z(nv))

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
        capacity = cfg.buffer_capacity if cfg.uses_sc else 1
        return TrainState(
            params=params, opt_state=self.optimizer.init(params),
            disc_params=disc_params, disc_opt_state=self.disc_optimizer.init(disc_params),
            aux_opt_state=self.aux_optimizer.init(params[self.networks.state_owner or "policy"]),
            obs_stats=running_statistics.init_state(jnp.zeros(self.env.observation_size)),
            env_state=env_state,
            buffer=buffer_lib.buffer_init(self._example_window(), capacity),
            episode_return=jnp.zeros(cfg.num_envs), key=key,
            iteration=jnp.int32(0), window_counter=jnp.int32(0))

    # ------------------------------------------------------------------ policy
    def _normalize(self, stats, obs):
        if not self.config.normalize_observations:
            return obs
        return running_statistics.normalize(obs, stats)

    def _eval_policy(self, eval_params, obs, key):
        """Deterministic evaluation policy: the Gaussian's mean, clipped by the env."""
        policy_params, stats = eval_params
        return self.networks.policy_apply(policy_params, self._normalize(stats, obs)).mean

    def _eval_policy_sampled(self, eval_params, obs, key):
        """The authors' evaluation policy: an action sampled from the Gaussian."""
        policy_params, stats = eval_params
        return sample_action(key, self.networks.policy_apply(policy_params, self._normalize(stats, obs)))

    def open_room_index(self) -> int:
        """The curriculum maze with the most free cells (square2 in CAM): the diversity plot's room."""
        return int(np.argmax([(~m.walls).sum() for m in self.maze_list]))

    def _rollout_eval(self, ts: TrainState, key: jax.Array, episodes: int, steps: int,
                      layout_maze: int | None = None, sampled: bool = False):
        """Runs (building and caching on first use) a seed-vmapped `make_evaluate` program."""
        spec = (episodes, steps, layout_maze, sampled)
        if spec not in self._eval_programs:
            from cdan_jax.evaluation import make_evaluate

            policy = self._eval_policy_sampled if sampled else self._eval_policy
            self._eval_programs[spec] = jax.jit(jax.vmap(make_evaluate(
                self.env, policy, episodes, steps, layout_maze=layout_maze), in_axes=(0, 0)))
        keys = jax.random.split(key, ts.iteration.shape[0])
        return self._eval_programs[spec](self.eval_params(ts), keys)

    def diversity(self, ts: TrainState, key: jax.Array, episodes: int = 10, steps: int | None = None):
        """Trajectories in the open room under each maze's context -> EvalResult [S, ...]
        (its per-maze axis is the context's maze)."""
        return self._rollout_eval(ts, key, episodes, steps or self._eval_steps, self.open_room_index())

    def eval_params(self, ts: TrainState):
        return (ts.params["policy"], ts.obs_stats)

    def evaluate(self, ts: TrainState, key: jax.Array, sampled: bool = False):
        """EvalResult with a leading [S] seed axis: every maze of the curriculum; the mean
        action, or with ``sampled`` an action drawn from the policy (the authors' evaluation)."""
        return self._rollout_eval(ts, key, self.config.eval_episodes, self._eval_steps, sampled=sampled)

    # ------------------------------------------------------------------ one iteration
    def _chunk(self, ts: TrainState, stage: StageData):
        """`iterations_per_call` iterations (the inactive tail is skipped by an unbatched cond)."""

        def body(ts, k):
            return jax.lax.cond(
                k < stage.active_iterations,
                lambda t: self._iteration(t, stage.replace(stage_iteration=stage.stage_iteration + k)),
                lambda t: (t, self._zero_metrics(t, stage)),
                ts)

        return jax.lax.scan(body, ts, jnp.arange(self.config.iterations_per_call))

    def _zero_metrics(self, ts, stage):
        shapes = jax.eval_shape(lambda t: self._iteration(t, stage)[1], ts)
        return jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shapes)

    def _rollout(self, ts: TrainState, env_state, key):
        """L steps of the (B + R) envs -> final env state and a time-major trajectory dict."""
        net, env = self.networks, self.env

        def step(carry, k):
            state = carry
            obs_n = self._normalize(ts.obs_stats, state.obs)
            out = net.policy_apply(ts.params["policy"], obs_n)
            action = sample_action(k, out)
            log_prob = gaussian_log_prob(out.mean, out.log_std, action)
            value = net.value_apply(ts.params["value"], obs_n)
            nxt = jax.vmap(env.step)(state, action)
            tr = dict(
                obs=state.obs, action=action, log_prob=log_prob, value=value,
                reward=nxt.reward, done=nxt.done, truncation=nxt.info["truncation"],
                final_obs=nxt.info["final_obs"],
                success=nxt.metrics["success"], fell=nxt.metrics["fell"], nan=nxt.metrics["nan"],
                overflow=nxt.metrics["wall/slot_overflow"],
                progress=nxt.metrics["reward/progress"], ctrl=nxt.metrics["reward/ctrl"],
            )
            if net.state_owner is not None:
                tr["state_pred"] = net.state_apply(ts.params, obs_n)
            return nxt, tr

        keys = jax.random.split(key, self.config.unroll_length)
        return jax.lax.scan(step, env_state, keys)

    def _iteration(self, ts: TrainState, stage: StageData):
        cfg, net, env = self.config, self.networks, self.env
        B, R = cfg.num_envs, self.num_replay
        key, k_roll, k_perm, k_de, k_ins, k_rep, k_rep_env = jax.random.split(ts.key, 7)
        frac = jnp.clip(stage.stage_iteration / jnp.maximum(stage.stage_iterations, 1), 0.0, 1.0)
        lr = stage.learning_rate * jnp.where(cfg.lr_decay, 1.0 - frac, 1.0)

        # ---- training envs sample new episodes from this stage's p(T_i)
        env_state = ts.env_state
        env_state = env_state.replace(info={**env_state.info, "maze_weights": jnp.broadcast_to(
            stage.maze_weights, env_state.info["maze_weights"].shape)})
        start = env_state  # the windows' start states
        if R:
            rep_idx, stored, rep_valid = buffer_lib.buffer_sample(ts.buffer, k_rep, R)
            # an empty buffer returns zero rows (qpos with a zero quaternion): replay a
            # training env's start instead, and keep those rows out of every loss (rep_valid)
            ps0, info0 = start.pipeline_state, start.info
            fill = lambda a, b: jnp.where(rep_valid.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
            src = jnp.arange(R) % B  # R may exceed B (e.g. the paper preset's 8 envs, 64 replays)
            stored = stored.replace(
                qpos=fill(stored.qpos, ps0.qpos[src]), qvel=fill(stored.qvel, ps0.qvel[src]),
                maze_index=fill(stored.maze_index, info0["maze_index"][src]),
                context=fill(stored.context, info0["context"][src]),
                step_count=fill(stored.step_count, info0["steps"][src]),
                qacc_warmstart=fill(stored.qacc_warmstart, ps0.qacc_warmstart[src]))
            replay_state = jax.vmap(env.reset_from_physics)(
                stored.qpos, stored.qvel, stored.maze_index, stored.context,
                jax.random.split(k_rep_env, R), stored.step_count, stored.qacc_warmstart,
                jnp.broadcast_to(stage.maze_weights, (R, self.num_mazes)))
            env_state = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), env_state, replay_state)
        final_state, tr = self._rollout(ts, env_state, k_roll)
        main = jax.tree.map(lambda x: x[:, :B], tr)
        new_env_state = jax.tree.map(lambda x: x[:B], final_state) if R else final_state

        # ---- values, GAE (rollout-time normalisation, as the log-probs were)
        obs_n = self._normalize(ts.obs_stats, main["obs"])
        next_obs_n = self._normalize(ts.obs_stats, main["final_obs"])
        next_values = net.value_apply(ts.params["value"], next_obs_n)
        terminations = main["done"] * (1.0 - main["truncation"])
        state_target = next_obs_n[..., : self.state_size]  # s_t, the real next state (eq. 4)
        window_mask_main = buffer_lib.window_mask(main["done"].T)  # [B, L]
        labels_main = start.info["maze_index"]  # [B]
        real_windows = jnp.swapaxes(state_target, 0, 1)  # [B, L, S]
        reward = main["reward"]
        metrics_div = {}
        if cfg.diversity_reward != 0:  # beyond the paper: the actor is paid for context-typical states
            _, step_logits = self.discriminator.apply(ts.disc_params, real_windows,
                                                      method=TrajectoryDiscriminator.per_step)
            r_div = cdan_losses.diversity_reward(step_logits, labels_main, window_mask_main)  # [B, L]
            reward = reward + cfg.diversity_reward * r_div.T
            metrics_div = {"reward/diversity": jnp.mean(r_div)}
        advantages, returns = compute_gae(reward, main["value"], next_values, terminations,
                                          main["done"], cfg.gamma, cfg.gae_lambda)
        obs_stats = running_statistics.update(ts.obs_stats, main["obs"].reshape(-1, main["obs"].shape[-1])) \
            if cfg.normalize_observations else ts.obs_stats

        # ---- PPO epochs x minibatches over whole envs
        params, opt_state = ts.params, _set_lr(ts.opt_state, lr)
        M = cfg.minibatch_windows

        def minibatch_loss(p, mb):
            batch = PPOBatch(obs=mb["obs"].reshape(-1, mb["obs"].shape[-1]),
                             actions=mb["action"].reshape(-1, mb["action"].shape[-1]),
                             log_probs=mb["log_prob"].reshape(-1), values=mb["value"].reshape(-1),
                             advantages=mb["adv"].reshape(-1), returns=mb["ret"].reshape(-1))
            loss, metrics = ppo_loss(p["policy"], p["value"], net, batch, clip_eps=cfg.clip_eps,
                                     value_coef=cfg.value_coef, entropy_coef=stage.entropy_coef)
            if cfg.uses_state_head:
                pred = net.state_apply(p, mb["obs"])
                l1 = cdan_losses.state_prediction_loss(pred, mb["target"], jnp.ones(pred.shape[:-1]),
                                                       cfg.state_loss_reduction)
                loss = loss + stage.state_loss_weight * l1
                metrics = {**metrics, "state_l1": l1}
            return loss, metrics

        data = dict(obs=obs_n, action=main["action"], log_prob=main["log_prob"], value=main["value"],
                    adv=advantages, ret=returns, target=state_target)

        def epoch(carry, k):
            params, opt_state = carry
            perm = jax.random.permutation(k, B).reshape(cfg.num_minibatches, M)

            def mb_step(carry, idx):
                params, opt_state = carry
                mb = jax.tree.map(lambda x: x[:, idx], data)
                grads, metrics = jax.grad(minibatch_loss, has_aux=True)(params, mb)
                updates, opt_state = self.optimizer.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), metrics

            return jax.lax.scan(mb_step, (params, opt_state), perm)

        (params, opt_state), ppo_metrics = jax.lax.scan(
            epoch, (params, opt_state), jax.random.split(k_perm, cfg.update_epochs))
        metrics = {f"ppo/{k}": v.mean() for k, v in ppo_metrics.items()}
        metrics.update(metrics_div)

        # ---- discriminator, DE (eq. 3) and self-correction (eq. 5)
        disc_params, disc_opt_state, buf = ts.disc_params, ts.disc_opt_state, ts.buffer
        aux_opt_state = _set_lr(ts.aux_opt_state, lr)
        if R:
            rep = jax.tree.map(lambda x: jnp.swapaxes(x[:, B:], 0, 1), tr)  # [R, L, ...]
            rep_mask = buffer_lib.window_mask(rep["done"])
            new_return = buffer_lib.discounted_return(rep["reward"], rep_mask, cfg.gamma)
            better = cdan_losses.self_correction_mask(stored.discounted_return, new_return, rep_valid)
            replaced = memory_replacement(better, rep_valid, rep["done"], cfg.sc_replace)
            rep_obs_n = self._normalize(ts.obs_stats, rep["obs"])
            stored_real_n = self._normalize_states(ts.obs_stats, stored.real_states)
        if cfg.uses_discriminator:
            disc_opt_state = _set_lr(disc_opt_state, cfg.disc_learning_rate)
            D = self.discriminator
            per_step = cfg.disc_loss == "per_step"

            def class_loss(dp, states, mask, labels):
                """D's classification loss on windows [W, L, S] (the disc_loss variant)."""
                if per_step:
                    _, logits = D.apply(dp, states, method=TrajectoryDiscriminator.per_step)
                    return cdan_losses.per_step_diversity_loss(logits, labels, mask, clip=cfg.disc_loss_clip)
                return cdan_losses.diversity_loss(D.apply(dp, states, mask), labels, clip=cfg.disc_loss_clip)

            def de_losses(p, dp, idx):
                mask, labels = window_mask_main[idx], labels_main[idx]
                # predicted states of W windows under the current state head: [W, L, S]
                pred = net.state_apply(p, jnp.swapaxes(obs_n[:, idx], 0, 1))
                # the discriminator's own loss, on real or (held fixed) predicted windows
                d_in = real_windows[idx] if cfg.disc_input == "real" else jax.lax.stop_gradient(pred)
                d_loss, d_metrics = class_loss(dp, d_in, mask, labels)
                dp_sg = jax.lax.stop_gradient(dp)
                pol_loss = jnp.zeros(())
                if cfg.uses_de:  # the state head maximises log D too, through its predicted states
                    pol_de, _ = class_loss(dp_sg, pred, mask, labels)
                    pol_loss = pol_loss + stage.de_weight * pol_de
                sc_metrics = {}
                if R:
                    new_pred = net.state_apply(p, rep_obs_n)  # [R, L, S]
                    if cfg.sc_loss == "hidden_l2":  # authors: pull D's LSTM states toward the stored window's
                        h_stored, _ = D.apply(dp_sg, stored_real_n, method=TrajectoryDiscriminator.per_step)
                        h_new, _ = D.apply(dp_sg, new_pred, method=TrajectoryDiscriminator.per_step)
                        sc_term, sc_metrics = cdan_losses.hidden_state_correction_loss(
                            h_stored, h_new, stored.mask, rep_mask, better & rep_valid)
                    else:  # the paper's eq. 5: D(tau') as a soft label; D maximises what the policy minimises
                        p_label = D.apply(dp_sg, stored_real_n, stored.mask)
                        sc_term, sc_metrics = cdan_losses.self_correction_loss(
                            p_label, D.apply(dp_sg, new_pred, rep_mask), better, rep_valid)
                        soft_disc, _ = cdan_losses.self_correction_loss(
                            p_label, D.apply(dp, jax.lax.stop_gradient(new_pred), rep_mask), better, rep_valid)
                        d_loss = d_loss - stage.sc_disc_weight * soft_disc  # min over phi of eq. 5
                    pol_loss = pol_loss + stage.sc_weight * sc_term
                return pol_loss + d_loss, {**d_metrics, **sc_metrics}

            owner = net.state_owner
            touches_head = cfg.uses_de or bool(R)

            def de_step(carry, k):
                params, opt_state, aux, dp, dopt = carry
                idx = jax.random.choice(k, B, (cfg.de_windows,), replace=False)
                (g_pol, g_disc), m = jax.grad(de_losses, argnums=(0, 1), has_aux=True)(params, dp, idx)
                if touches_head:  # only the state head's network has a gradient here
                    if cfg.aux_optimizer == "shared":
                        params, opt_state = _subtree_update(self.optimizer, g_pol, opt_state, params, owner)
                    else:
                        upd, aux = self.aux_optimizer.update(g_pol[owner], aux, params[owner])
                        params = {**params, owner: optax.apply_updates(params[owner], upd)}
                    m = {**m, "aux_grad_norm": optax.tree_utils.tree_norm(g_pol[owner])}
                dupd, dopt = self.disc_optimizer.update(g_disc, dopt, dp)
                return (params, opt_state, aux, optax.apply_updates(dp, dupd), dopt), m

            (params, opt_state, aux_opt_state, disc_params, disc_opt_state), de_metrics = jax.lax.scan(
                de_step, (params, opt_state, aux_opt_state, disc_params, disc_opt_state),
                jax.random.split(k_de, cfg.de_updates))
            metrics.update({f"disc/{k}": v.mean() for k, v in de_metrics.items()})

        # ---- ring buffer: replace beaten entries, insert new windows
        counter = ts.window_counter
        if R:
            new_windows = stored.replace(
                real_states=rep["final_obs"][..., : self.state_size],
                pred_states=rep["state_pred"], actions=rep["action"], rewards=rep["reward"],
                mask=rep_mask, discounted_return=new_return)
            buf = buffer_lib.buffer_replace(buf, rep_idx, new_windows, replaced)
            ins = jax.random.choice(k_ins, B, (cfg.buffer_insert,), replace=False)
            ps = start.pipeline_state
            fresh = buffer_lib.Window(
                qpos=ps.qpos[ins], qvel=ps.qvel[ins], maze_index=start.info["maze_index"][ins],
                context=start.info["context"][ins], step_count=start.info["steps"][ins],
                real_states=jnp.swapaxes(main["final_obs"][:, ins, : self.state_size], 0, 1),
                pred_states=jnp.swapaxes(main["state_pred"][:, ins], 0, 1),
                actions=jnp.swapaxes(main["action"][:, ins], 0, 1),
                rewards=jnp.swapaxes(main["reward"][:, ins], 0, 1),
                mask=window_mask_main[ins],
                discounted_return=buffer_lib.discounted_return(
                    jnp.swapaxes(main["reward"][:, ins], 0, 1), window_mask_main[ins], cfg.gamma),
                window_id=counter + jnp.arange(cfg.buffer_insert, dtype=jnp.int32),
                qacc_warmstart=ps.qacc_warmstart[ins])
            buf = buffer_lib.buffer_insert(buf, fresh)
            counter = counter + cfg.buffer_insert
            metrics.update({"sc/rate": jnp.sum(better) / jnp.maximum(jnp.sum(rep_valid), 1),
                            "sc/replaced": jnp.sum(replaced).astype(jnp.float32),
                            "sc/buffer_size": buf.size.astype(jnp.float32),
                            "sc/new_return": jnp.mean(new_return),
                            "sc/stored_return": jnp.mean(stored.discounted_return)})

        # ---- episode statistics of the training envs
        def ep_step(acc, x):
            r, d = x
            acc = acc + r
            return acc * (1.0 - d), acc * d

        ep_return, finished = jax.lax.scan(ep_step, ts.episode_return, (main["reward"], main["done"]))
        n_done = jnp.sum(main["done"])
        metrics.update({
            "episode/return": jnp.sum(finished) / jnp.maximum(n_done, 1.0),
            "episode/count": n_done,
            "episode/success": jnp.sum(main["success"]) / jnp.maximum(n_done, 1.0),
            "episode/fell": jnp.sum(main["fell"]) / jnp.maximum(n_done, 1.0),
            "env/nan_steps": jnp.sum(main["nan"]),
            "env/slot_overflow": jnp.mean(main["overflow"]),
            "env/reward_per_step": jnp.mean(main["reward"]),
            "env/progress_per_step": jnp.mean(main["progress"]),
            "train/learning_rate": lr,
            "train/policy_log_std": jnp.mean(params["policy"]["params"]["log_std"]),
        })
        ts = ts.replace(params=params, opt_state=opt_state, disc_params=disc_params,
                        disc_opt_state=disc_opt_state, aux_opt_state=aux_opt_state, obs_stats=obs_stats, env_state=new_env_state,
                        buffer=buf, episode_return=ep_return, key=key,
                        iteration=ts.iteration + 1, window_counter=counter)
        return ts, metrics

    def _normalize_states(self, stats, states):
        """Normalise raw discriminator states [..., S] with the obs statistics' first S entries."""
        if not self.config.normalize_observations:
            return states
        S = self.state_size
        sub = running_statistics.NestedMeanStd(mean=stats.mean[:S], std=stats.std[:S])
        return running_statistics.normalize(states, sub)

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
