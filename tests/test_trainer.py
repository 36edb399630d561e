"""The fused trainer, its sharded step on two emulated devices, the curriculum loop, resume and
train.py's configuration errors.

Compiles are the cost here (~30-50 s each on a 2-core CPU), so the tests share a
few tiny trainers through module fixtures, on a two-maze curriculum.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train as train_cli
from cdan_jax.agent.discriminator import TrajectoryDiscriminator
from cdan_jax.agent.networks import gaussian_log_prob, make_networks
from cdan_jax.algo import buffer as buffer_lib
from cdan_jax.algo import cdan_losses
from cdan_jax.algo.ppo_losses import compute_gae
from cdan_jax.algo import rollout as rollout_lib
from cdan_jax.algo.rollout import Transition
from cdan_jax.algo import self_correction as sc_lib
from cdan_jax.algo.self_correction import Replay, update_memory
from cdan_jax.algo.trainer import ReplayBatch, Trainer, WindowBatch, adaptive_learning_rate, stage_weights
from cdan_jax.config import TrainConfig, apply_preset, flag_fields
from cdan_jax.env.cam import REWARD_PREFIX, REWARD_TERMS
from cdan_jax.env.mazes import MAZES_DIR
from cdan_jax.run.results import continual_metrics

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def curriculum(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cur")
    p = d / "two.curriculum"
    p.write_text(f"{MAZES_DIR / 'line.maze'}\n{MAZES_DIR / 'corner1.maze'}\n")
    return p


def tiny(curriculum, **kw) -> TrainConfig:
    base = apply_preset("smoke").replace(
        curriculum=str(curriculum), num_envs=8, unroll_length=10,
        num_minibatches=2, update_epochs=1, stage_steps=160, episode_length=40, eval_episodes=2,
        eval_steps=15, iterations_per_call=1, checkpoint_every=1, hidden_sizes=(16,), disc_hidden=8,
        de_windows=4, buffer_capacity=16, replay_batch=4, buffer_insert=4)
    return base.replace(**kw).validate()


# ---------------------------------------------------------------------- pure pieces
def test_stage_weights():
    np.testing.assert_allclose(stage_weights(4, 2, "current"), [0, 0, 1, 0])
    np.testing.assert_allclose(stage_weights(4, 2, "seen"), [1 / 3, 1 / 3, 1 / 3, 0])
    np.testing.assert_allclose(stage_weights(4, 2, "mix", 0.5), [0.25, 0.25, 0.5, 0])
    np.testing.assert_allclose(stage_weights(4, 0, "mix", 0.5), [1, 0, 0, 0])


def test_continual_metrics_by_hand():
    # rows: after stage 0, 1, 2; cols: mazes 0, 1, 2
    nsd = np.array([[0.5, 0.1, 0.0],
                    [0.8, 0.6, 0.2],
                    [0.3, 0.7, 0.9]])
    cm = continual_metrics(nsd)
    np.testing.assert_allclose(cm["final_nsd"], [0.3, 0.7, 0.9])
    assert cm["average_nsd"] == pytest.approx(np.mean([0.3, 0.7, 0.9]))
    # forgetting: best before the end (stages >= the maze's own, before the last) minus final
    np.testing.assert_allclose(cm["forgetting"][:2], [0.8 - 0.3, 0.6 - 0.7])
    assert np.isnan(cm["forgetting"][2])
    # zero-shot: NSD on maze i just before stage i
    np.testing.assert_allclose(cm["zero_shot"][1:], [0.1, 0.2])
    assert np.isnan(cm["zero_shot"][0])


def test_de_gradient_reaches_policy_through_predicted_states():
    S, L, K = 5, 6, 3
    net = make_networks(obs_size=7, action_size=2, state_pred_size=S, hidden_sizes=(8,))
    disc = TrajectoryDiscriminator(num_classes=K, hidden_size=8)
    p = net.init(jax.random.PRNGKey(0))["policy"]
    dp = disc.init(jax.random.PRNGKey(1), jnp.zeros((1, L, S)))
    obs = jax.random.normal(jax.random.PRNGKey(2), (4, L, 7))
    labels = jnp.array([0, 1, 2, 0])

    def de_loss(p, cut):
        pred = net.policy_apply(p, obs).state_pred
        if cut:  # the state head cut off from the policy
            pred = jax.lax.stop_gradient(pred)
        loss, _ = cdan_losses.diversity_loss(disc.apply(jax.lax.stop_gradient(dp), pred), labels)
        return loss

    g = jax.grad(de_loss)(p, False)["params"]
    assert float(jnp.abs(g["state_pred"]["kernel"]).sum()) > 0
    assert float(jnp.abs(g["trunk"]["hidden_0"]["kernel"]).sum()) > 0
    assert float(jnp.abs(g["mean"]["kernel"]).sum()) == 0  # the action head does not feed D
    g_cut = jax.grad(de_loss)(p, True)["params"]
    assert all(float(jnp.abs(x).sum()) == 0 for x in jax.tree.leaves(g_cut))


def test_self_correction_mask_and_replacement_on_hand_made_returns():
    """Stored better -> keep and pull (mask); new better or equal -> replace; invalid -> untouched."""
    L = 3
    ex = buffer_lib.Window(
        qpos=jnp.zeros(2), qvel=jnp.zeros(2), maze_index=jnp.int32(0), context=jnp.zeros(2),
        step_count=jnp.int32(0), real_states=jnp.zeros((L, 1)),
        actions=jnp.zeros((L, 1)), rewards=jnp.zeros(L), mask=jnp.ones(L),
        discounted_return=jnp.zeros(()), window_id=jnp.int32(0), qacc_warmstart=jnp.zeros(2))
    buf = buffer_lib.buffer_init(ex, 4)
    stored_ret = jnp.array([5.0, 1.0, 3.0, 2.0])
    batch = jax.tree.map(lambda x: jnp.stack([x] * 4), ex).replace(
        discounted_return=stored_ret, window_id=jnp.arange(4, dtype=jnp.int32))
    buf = buffer_lib.buffer_insert(buf, batch)
    new_ret = jnp.array([4.0, 2.0, 3.0, 9.0])
    valid = jnp.array([True, True, True, False])
    better = cdan_losses.self_correction_mask(stored_ret, new_ret, valid)
    np.testing.assert_array_equal(better, [True, False, False, False])
    new = batch.replace(discounted_return=new_ret, window_id=jnp.arange(4, dtype=jnp.int32) + 100)
    replay = Replay(slots=jnp.arange(4), stored=batch, valid=valid, env_state=None)
    buf, m_sc = update_memory(buf, replay, new, jnp.zeros((4, L)), better, jax.tree.map(lambda x: x[:0], batch),
                              "beaten", eviction="ring")
    assert float(m_sc["sc/replaced"]) == 2
    np.testing.assert_array_equal(buf.data.window_id, [0, 101, 102, 3])
    np.testing.assert_allclose(buf.data.discounted_return, [5.0, 2.0, 3.0, 2.0])
    # the policy-side loss only sees the "stored better" window
    logits_new = jnp.array([[2.0, 0.0]] * 4)
    stored_logits = jnp.array([[0.0, 3.0], [9.0, 0.0], [9.0, 0.0], [9.0, 0.0]])
    loss, m = cdan_losses.self_correction_loss(stored_logits, logits_new, better, valid)
    p = jax.nn.softmax(stored_logits[0])
    expected = -jnp.sum(p * jax.nn.log_softmax(logits_new[0]))
    assert float(loss) == pytest.approx(float(expected), rel=1e-5)
    assert float(m["sc_rate"]) == pytest.approx(1 / 3)


# ---------------------------------------------------------------------- configuration errors
@pytest.mark.parametrize("args, message", [
    (["--num-envs", "10", "--num-minibatches", "4"], "not divisible"),
    (["--stage-steps", "10"], "below one iteration"),
    (["--algo", "ppo"], "--algo must be one of"),
    (["--curriculum", "/nonexistent/x.curriculum"], "no such file"),
    (["--seeds", "1,1"], "duplicates"),
    (["--algo", "de", "--sc-imitation", "1"], "needs self-correction's memory"),
    (["--algo", "sc", "--sc-imitation-gate", "value"], "act only with --sc-imitation > 0"),
    (["--algo", "de", "--diversity-reward-center", "context_step_mean"], "acts only with --diversity-reward > 0"),
    (["--algo", "de", "--diversity-reward", "0.3", "--diversity-reward-center", "mean"],
     "--diversity-reward-center must be one of"),
    (["--algo", "sc", "--sc-imitation", "1", "--sc-imitation-target", "mode"], "--sc-imitation-target must be one of"),
])
def test_config_errors_are_one_line_before_compiling(args, message, capsys, tmp_path):
    rc = train_cli.main(["--preset", "smoke", "--run-dir", str(tmp_path / "r")] + args)
    err = capsys.readouterr().err
    assert rc == 2 and message in err and err.count("\n") == 1 and "Traceback" not in err


def test_unknown_maze_in_curriculum_and_existing_run_dir(capsys, tmp_path):
    bad = tmp_path / "bad.curriculum"
    bad.write_text(f"{MAZES_DIR / 'line.maze'}\nno_such_maze\n")
    assert train_cli.main(["--preset", "smoke", "--curriculum", str(bad), "--run-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "no_such_maze" in err and "line 2" in err
    run = tmp_path / "exists"
    run.mkdir()
    (run / "config.json").write_text("{}")
    assert train_cli.main(["--preset", "smoke", "--run-dir", str(run)]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_help_explains_every_field(capsys):
    assert train_cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name, f in flag_fields().items():  # TrainConfig's own settings and the env's ENV_FLAGS
        assert "--" + name.replace("_", "-") in out
        if name != "preset":
            assert " ".join(f.metadata["help"].split()[:3]) in " ".join(out.split()), name


def test_maze_metrics_by_hand():
    # L = 2 steps of N = 3 envs; env 2 moves from maze 0 to maze 1 after an episode end
    maze = jnp.array([[0, 0, 0], [0, 0, 1]], jnp.int32)
    progress = jnp.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    done = jnp.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    success = jnp.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    z = jnp.zeros((2, 3))
    tr = Transition(obs=z, action=z, log_prob=z, value=z, reward=z, done=done, truncation=z, final_obs=z,
                    success=success, fell=z, nan=z, overflow=z, maze=maze,
                    reward_terms={"reward/progress": progress})
    m = jax.device_get(rollout_lib.maze_metrics(tr, ["line", "corner1", "maze2"]))
    assert m["maze/line/progress_per_step"] == pytest.approx((1 + 2 + 3 + 4 + 5) / 5)
    assert m["maze/line/success"] == pytest.approx(1 / 2)  # 2 episodes ended in line, 1 by success
    assert m["maze/corner1/progress_per_step"] == pytest.approx(6.0)
    assert np.isnan(m["maze/corner1/success"])  # no episode ended there
    assert np.isnan(m["maze/maze2/progress_per_step"]) and np.isnan(m["maze/maze2/success"])  # not in the stage
    # a maze listed twice keeps one curve per entry
    assert set(rollout_lib.maze_metrics(tr, ["line", "line", "maze2"])) >= {"maze/line_1/success", "maze/line_2/success"}


def test_episode_metrics_log_missed_contacts_only_where_counted():
    # L = 2 steps of N = 2 envs: 3 sphere-steps on a wall box no slot held, over 4 env steps
    z = jnp.zeros((2, 2))
    base = dict(obs=z, action=z, log_prob=z, value=z, reward=z, done=z, truncation=z, final_obs=z,
                success=z, fell=z, nan=z, overflow=z, reward_terms={"reward/progress": z})
    _, m = rollout_lib.episode_metrics(Transition(**base, missed_contact=jnp.array([[0.0, 2.0], [1.0, 0.0]]),
                                                  missed_depth=jnp.array([[0.0, 0.01], [0.03, 0.0]])),
                                       jnp.zeros(2))
    assert float(m["env/missed_contact"]) == pytest.approx(0.75)
    assert float(m["env/missed_depth_max"]) == pytest.approx(0.03)
    _, m = rollout_lib.episode_metrics(Transition(**base), jnp.zeros(2))  # a two-slot layout: no such key
    assert "env/missed_contact" not in m and "env/missed_depth_max" not in m and "env/slot_overflow" in m


# ---------------------------------------------------------------------- the compiled step
@pytest.fixture(scope="module")
def sc_run(curriculum):
    """A de+sc trainer (two seeds, two iterations per compiled call) driven through two stages, one
    call each. The two-device test below compares its sharded step with this trainer's program."""
    tr = Trainer(tiny(curriculum, algo="de+sc", seeds=(0, 1), iterations_per_call=2))
    ts = tr.init()
    metrics = []
    for stage in (0, 1):
        ts, m = tr.run_chunk(ts, tr.stage_data(stage))
        metrics.append(jax.device_get(m))
    return tr, ts, metrics


def test_one_compilation_for_every_stage_and_cdan_metrics(sc_run):
    tr, ts, metrics = sc_run
    assert tr.run_chunk._cache_size() == 1
    last = metrics[-1]
    assert last["episode/return"].shape == (2, 2)  # [seeds, iterations]
    for k in ("disc/disc_loss", "disc/sc_hidden_l2", "disc/aux_grad_norm", "sc/rate", "ppo/state_l1", "ppo/policy_loss"):
        assert np.isfinite(last[k]).all(), k
    assert float(last["sc/buffer_size"][0, -1]) == 16  # 4 inserts of 4 windows fill capacity 16
    # every env reward term is logged as reward/<term>, and the terms sum to the reward per step
    terms = [f"{REWARD_PREFIX}{t}" for t in REWARD_TERMS]
    for m in metrics:
        assert all(np.isfinite(m[k]).all() for k in terms), {k: m[k] for k in terms}
        np.testing.assert_allclose(sum(m[k] for k in terms), m["env/reward_per_step"], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(m["reward/progress"], m["env/progress_per_step"])
        assert (m["reward/healthy"] > 0).all() and (m["reward/ctrl"] < 0).all()  # the defaults' signs
    # per-maze curves: only line in stage 1; in stage 2 corner1 appears as episodes end and reset
    # into it (a seed whose 8 envs have not reset yet has none there: NaN)
    assert np.isfinite(metrics[0]["maze/line/progress_per_step"]).all()
    assert np.isnan(metrics[0]["maze/corner1/progress_per_step"]).all()
    assert np.isfinite(last["maze/corner1/progress_per_step"]).any()
    assert int(ts.window_counter[0]) == 16
    # seeds are independent runs: different parameters
    w = ts.params["policy"]["params"]["mean"]["kernel"]
    assert not np.allclose(w[0], w[1])


# Several devices: the sharded step gives the parameters of the one-device step on the same global
# batch. The emulated CPU devices must be set before JAX starts, so the two-device trainer runs in a
# subprocess (XLA_FLAGS=--xla_force_host_platform_device_count=2) on `sc_run`'s config; the
# one-device side is `sc_run`'s own compiled program, so the test compiles one trainer, not two.
SHARDED_SCRIPT = textwrap.dedent("""
    import dataclasses, json, sys, jax, numpy as np
    from cdan_jax.algo.trainer import Trainer
    from cdan_jax.config import TrainConfig
    assert jax.device_count() == 2, jax.devices()
    config_path, out_path = sys.argv[1:]
    tr = Trainer(dataclasses.replace(TrainConfig.from_dict(json.load(open(config_path))), devices=2))
    ts = tr.init()
    assert len(ts.env_state.obs.sharding.device_set) == 2
    # one iteration from init, the call's second skipped (a stage's iterations not a multiple of
    # iterations_per_call): one iteration's step, NaN metrics for the other. Both sides roll out
    # under the same parameters, so its parameters are the sharded update alone
    iteration0 = np.asarray(ts.iteration)
    ts1, m1 = tr.run_chunk(jax.tree.map(lambda x: x.copy(), ts), tr.stage_data(1, active=1))
    np.testing.assert_array_equal(np.asarray(ts1.iteration), iteration0 + 1)
    loss1 = np.asarray(m1["ppo/total_loss"])  # [seeds, iterations]
    assert loss1.shape == (2, 2) and np.isfinite(loss1[:, 0]).all() and np.isnan(loss1[:, 1]).all(), loss1
    ts, m = tr.run_chunk(ts, tr.stage_data(1))
    assert len(ts.env_state.obs.sharding.device_set) == 2, "env axis not sharded after the step"
    # a later call must not recompile (shardings in == shardings out), skipped iteration or not
    tr.run_chunk(jax.tree.map(lambda x: x.copy(), ts), tr.stage_data(1))
    assert tr.run_chunk._cache_size() == 1, tr.run_chunk._cache_size()
    leaves = jax.tree.leaves(jax.device_get(ts.params))
    leaves1 = jax.tree.leaves(jax.device_get(ts1.params))
    np.savez(out_path, loss=np.asarray(m["ppo/total_loss"]), loss1=loss1[:, 0],
             **{f"p{i}": x for i, x in enumerate(leaves)}, **{f"q{i}": x for i, x in enumerate(leaves1)})
    print("SHARDED_OK")
""")


def test_two_device_step_matches_one_device(sc_run, tmp_path):
    tr = sc_run[0]
    assert tr.config.iterations_per_call == 2 and tr.config.num_envs % 2 == 0
    (tmp_path / "config.json").write_text(tr.config.to_json())
    env = dict(os.environ, JAX_PLATFORMS="cpu",  # the suite's XLA flags (conftest) and two host devices
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip())
    r = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT, str(tmp_path / "config.json"), str(tmp_path / "two.npz")],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0 and "SHARDED_OK" in r.stdout, r.stdout[-2000:] + r.stderr[-4000:]
    compiled = tr.run_chunk._cache_size()
    ts0 = tr.init()
    init = jax.tree.leaves(jax.device_get(ts0.params))
    ts1, m1 = tr.run_chunk(jax.tree.map(lambda x: x.copy(), ts0), tr.stage_data(1, active=1))
    ts, m = tr.run_chunk(ts0, tr.stage_data(1))  # the same calls on one device
    assert tr.run_chunk._cache_size() == compiled
    one, one1 = (jax.tree.leaves(jax.device_get(t.params)) for t in (ts, ts1))

    def relative_update_gap(i, a, b):  # [seeds]: |update_a - update_b| / |update_a| of leaf i
        d1, d2 = (a - init[i]).reshape(len(a), -1), (b - init[i]).reshape(len(a), -1)
        assert (np.linalg.norm(d1, axis=1) > 0).all(), i  # every leaf moves in every seed
        return np.linalg.norm(d1 - d2, axis=1) / np.linalg.norm(d1, axis=1)

    with np.load(tmp_path / "two.npz") as two:
        assert len(two.files) == 2 * len(one) + 2
        # GSPMD partitions the same program, so only float reduction order differs. Compared per
        # leaf and seed, as the norm of the difference of the two sides' updates against the
        # update's norm: elementwise, Adam's normalised step lets a few weights carry the whole
        # difference. A sharding that mixed seeds or envs moves whole updates: one wrong seed on
        # two devices does. Measured on this suite's CPU (mujoco-mjx 4.2.0, raw context and
        # x-y), one iteration from init, where both sides roll out under the same parameters: the
        # losses 2e-5 apart, the policy's first layer 0.56% in seed 0, every other leaf 0.03% or less
        # (with seed 2 in place of seed 1 on two devices, that seed's gap is 1.8)
        for i, a in enumerate(one1):
            gap = relative_update_gap(i, a, two[f"q{i}"])
            assert (gap < 0.05).all(), (i, gap)
        np.testing.assert_allclose(np.asarray(m1["ppo/total_loss"][:, 0]), two["loss1"], rtol=1e-3)
        # two iterations: the second rolls out under parameters that already differ, and contacts
        # amplify that (measured: seed 0's updates 0.3-1.8% apart in every leaf, its second loss
        # 0.11%), so these bounds are looser; they catch an iteration-to-iteration carry that
        # breaks under sharding
        for i, a in enumerate(one):
            gap = relative_update_gap(i, a, two[f"p{i}"])
            assert (gap < 0.2).all(), (i, gap)
        np.testing.assert_allclose(np.asarray(m["ppo/total_loss"]), two["loss"], rtol=5e-2)


def test_adaptive_learning_rate_rule_by_hand():
    """rsl_rl's rule at a KL target of 0.01: / 1.5 above 0.02, x 1.5 below 0.005 (not at KL 0),
    unchanged between, and never outside [1e-5, 1e-2]."""
    lr = jnp.array([1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-2, 1.2e-5])
    kl = jnp.array([0.03, 0.004, 0.01, 0.0, 0.02, 0.001, 0.5])
    np.testing.assert_allclose(np.asarray(adaptive_learning_rate(lr, kl, 0.01)),
                               [1e-3 / 1.5, 1.5e-3, 1e-3, 1e-3, 1e-3, 1e-2, 1e-5], rtol=1e-6)


def test_adaptive_learning_rate_in_the_trainer_follows_the_kl_without_recompiling(sc_run):
    """Per seed, the rate is what Adam's state holds; each iteration's PPO KL moves it by the rule
    (a target far below any KL: down 1.5x; far above: up 1.5x), and `desired_kl` is traced data."""
    tr, ts, _ = sc_run
    compiled = tr.run_chunk._cache_size()
    held = np.asarray(ts.opt_state[1].hyperparams["learning_rate"])  # [seeds] the last scheduled rate
    assert (held > 1e-5).all(), held  # inside the bounds, so both directions show
    for target, factor in ((1e-12, 1 / 1.5), (1e3, 1.5)):  # one iteration of the call's two
        stage = tr.stage_data(1, 2, active=1).replace(desired_kl=jnp.float32(target))
        out, m = tr.run_chunk(jax.tree.map(jnp.array, ts), stage)  # a copy: the fixture's state stays
        m = jax.device_get(m)
        np.testing.assert_allclose(m["train/learning_rate"][:, 0], held, rtol=1e-6)  # this iteration's rate
        kl = m["ppo/approx_kl"][:, 0]
        assert (kl > 0).all() and (kl > 2 * target).all() == (factor < 1), kl
        np.testing.assert_allclose(np.asarray(out.opt_state[1].hyperparams["learning_rate"]), held * factor, rtol=1e-6)
    assert tr.run_chunk._cache_size() == compiled
    # the schedule (desired_kl 0) leaves the rate it used in the state, as before
    out, m = tr.run_chunk(jax.tree.map(jnp.array, ts), tr.stage_data(1, 2, active=1))
    np.testing.assert_allclose(np.asarray(out.opt_state[1].hyperparams["learning_rate"]),
                               jax.device_get(m)["train/learning_rate"][:, 0], rtol=1e-6)


def test_replay_from_stored_window_reproduces_its_real_states(sc_run):
    """Reset to a buffered window's physics state, re-apply its stored actions: same states."""
    tr, ts, _ = sc_run
    env = tr.env
    data = jax.tree.map(lambda x: x[0], ts.buffer.data)  # seed 0: [capacity, ...]
    j = int(np.argmax(np.asarray(data.mask).sum(-1)))  # the longest-lived window
    w = jax.tree.map(lambda x: x[j], data)
    # jitted: run eagerly, the reset's MJX kinematics dispatches op by op (about 20 s on a CPU), and
    # its uncommitted outputs would make the jitted step compile a second time on its next call
    state = jax.jit(env.reset_from_physics)(w.qpos, w.qvel, w.maze_index, w.context, jax.random.PRNGKey(0),
                                            w.step_count, w.qacc_warmstart)
    step = jax.jit(env.step)
    n = int(np.asarray(w.mask).sum())
    # self-imitation's inputs, rebuilt from the window alone (obs 0 is the reset env's)
    stored_obs = sc_lib.stored_observations(state.obs[None], jax.tree.map(lambda x: x[None], w))[0]
    replayed, seen = [], []
    for t in range(n):
        seen.append(state.obs)
        state = step(state, w.actions[t])
        replayed.append(env.disc_observation(state.info["final_obs"]))
    # stored windows come from a batched rollout: allow float noise of a different batch shape
    np.testing.assert_allclose(np.stack(replayed), np.asarray(w.real_states[:n]), atol=2e-4, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(stored_obs[:n]), np.stack(seen), atol=2e-4, rtol=1e-4)
    assert n > 1  # more than the reset obs was checked
    assert step._cache_size() == 1  # one compile for every step


def test_self_imitation_update_moves_the_actor_alone(sc_run):
    """Hand-made replay batch [R=4, L]: the actor's NLL of the imitated windows' actions falls, the
    critic and its Adam moments stay as they were, and a batch with nothing to imitate moves nothing."""
    tr, ts, _ = sc_run
    seed0 = jax.tree.map(lambda x: x[0], ts)
    R, L, O, A = 4, tr.config.unroll_length, tr.env.observation_size, tr.env.action_size
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    r_batch = ReplayBatch(obs=None, mask=None, stored_real=None, stored_mask=jnp.ones((R, L)),
                          better=jnp.array([True, False, True, False]), valid=jnp.ones(R, bool),
                          stored_obs=jax.random.normal(k1, (R, L, O)), stored_actions=jax.random.normal(k2, (R, L, A)),
                          imitate=jnp.array([True, False, True, False]))
    stage = tr.stage_data(1).replace(sc_imitation=jnp.float32(1.0))
    update = jax.jit(tr.self_imitation_update)

    def nll(params):
        out = tr.networks.policy_apply(params["policy"], r_batch.stored_obs[::2])
        return -float(jnp.mean(gaussian_log_prob(out.mean, out.log_std, r_batch.stored_actions[::2])))

    params, opt_state, m = update(seed0.params, seed0.opt_state, r_batch, stage)
    assert float(m["sc/imitation_windows"]) == 2
    # the logged NLL is the mean over the steps: between the first step's and the result's
    assert nll(params) < float(m["sc/imitation_nll"]) < nll(seed0.params)
    for a, b in zip(jax.tree.leaves(params["value"]), jax.tree.leaves(seed0.params["value"])):
        np.testing.assert_array_equal(a, b)
    moved = [not np.allclose(a, b) for a, b in zip(jax.tree.leaves(params["policy"]),
                                                   jax.tree.leaves(seed0.params["policy"]))]
    assert all(moved)
    # the critic's Adam moments are untouched (only the step count is shared)
    value_leaves = 0
    for (path, new), old in zip(jax.tree_util.tree_leaves_with_path(opt_state), jax.tree.leaves(seed0.opt_state)):
        if "'value'" in jax.tree_util.keystr(path):
            np.testing.assert_array_equal(new, old)
            value_leaves += 1
    assert value_leaves >= 4  # Adam's mu and nu of the critic's kernels and biases
    none = r_batch.replace(imitate=jnp.zeros(R, bool))
    params0, opt0, _ = update(seed0.params, seed0.opt_state, none, stage)
    for a, b in zip(jax.tree.leaves((params0, opt0)), jax.tree.leaves((seed0.params, seed0.opt_state))):
        np.testing.assert_array_equal(a, b)



def _tree_equal(a, b) -> bool:
    """The two pytrees have one structure and bit-equal leaves."""
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_self_correction_minimax_signs_and_gradient_routing(sc_run):
    """`discriminator_update` on hand-made windows, DE off (de_weight 0), one step, from the same
    state with the self-correction weights set one at a time. With the paper's eq. 5 (soft_label):
    the policy-side weight lowers the soft cross entropy of D(new predicted window) to D(stored real
    window) and leaves D exactly where the zero-weight step leaves it; the discriminator-side weight
    raises it (D maximises) and leaves the state head's network exactly there. With the authors'
    hidden_l2 the discriminator-side weight changes nothing."""
    tr0, ts, _ = sc_run
    seed0 = jax.tree.map(lambda x: x[0], ts)
    B, R, L = tr0.config.num_envs, 4, tr0.config.unroll_length
    O, S = tr0.env.observation_size, tr0.state_size
    ks = jax.random.split(jax.random.PRNGKey(5), 4)
    d_batch = WindowBatch(obs=jax.random.normal(ks[0], (B, L, O)), real=jax.random.normal(ks[1], (B, L, S)),
                          mask=jnp.ones((B, L)), labels=jnp.arange(B, dtype=jnp.int32) % 2)
    r_batch = ReplayBatch(obs=jax.random.normal(ks[2], (R, L, O)), mask=jnp.ones((R, L)),
                          stored_real=jax.random.normal(ks[3], (R, L, S)), stored_mask=jnp.ones((R, L)),
                          better=jnp.ones(R, bool), valid=jnp.ones(R, bool))
    carry = (seed0.params, seed0.opt_state, seed0.aux_opt_state, seed0.disc_params, seed0.disc_opt_state)
    for sc_loss in ("soft_label", "hidden_l2"):
        tr = Trainer(tr0.config.replace(sc_loss=sc_loss, de_updates=1))
        owner, D = tr.networks.state_owner, tr.discriminator
        update = jax.jit(tr.discriminator_update)

        def step(w_pol, w_disc):
            stage = tr.stage_data(1).replace(de_weight=jnp.float32(0.0), sc_weight=jnp.float32(w_pol),
                                             sc_disc_weight=jnp.float32(w_disc))
            (params, _, _, dp, _), _ = update(carry, d_batch, r_batch, stage, jax.random.PRNGKey(0))
            return params[owner], dp

        def soft_ce(head_params, dp):  # eq. 5's term, the label from the starting D
            label = D.apply(seed0.disc_params, r_batch.stored_real, r_batch.stored_mask)
            pred = tr.networks.state_apply({**seed0.params, owner: head_params}, r_batch.obs)
            return float(cdan_losses.self_correction_loss(label, D.apply(dp, pred, r_batch.mask),
                                                          r_batch.better, r_batch.valid)[0])

        head0, dp0 = step(0.0, 0.0)
        head_pol, dp_pol = step(100.0, 0.0)
        head_disc, dp_disc = step(0.0, 100.0)
        assert _tree_equal(dp_pol, dp0)  # the policy-side term never trains D
        assert not _tree_equal(head_pol, head0)
        assert _tree_equal(head_disc, head0)  # nor the discriminator-side term the state head
        if sc_loss == "soft_label":
            assert soft_ce(head_pol, dp0) < soft_ce(head0, dp0)  # the policy minimises eq. 5
            assert not _tree_equal(dp_disc, dp0) and soft_ce(head0, dp_disc) > soft_ce(head0, dp0)  # D maximises it
        else:
            assert _tree_equal(dp_disc, dp0)  # hidden_l2: sc_disc_weight acts on nothing


def _adam_moments(opt_state):
    """The (mu, nu) of `trainer._adam`'s state: chain(clip, inject_hyperparams(adam))."""
    adam = opt_state[1].inner_state[0]  # ScaleByAdamState
    return adam.mu, adam.nu


def test_de_weight_zero_with_its_own_adam_leaves_every_network_but_d_where_it_was(sc_run):
    """`de --set de_weight=0 --set aux_optimizer=separate` is the head-only control (the next-state
    head's L1 on the critic's trunk and a discriminator that trains but acts on nothing): its DE
    steps leave the actor, the critic, the head, PPO's Adam state and the float leaves of its own
    Adam exactly as they were (its step count rises), while D trains. That holds because the own
    Adam's moments start at zero and only zero gradients reach them: a run with `de_weight` 0 from
    its start, algo `de` (no self-correction steps share that Adam). With PPO's shared Adam (the
    default) a zero DE gradient is not a no-op: the critic's moments from PPO's last steps move it."""
    tr0, ts, _ = sc_run
    seed0 = jax.tree.map(lambda x: x[0], ts)
    B, L, O, S = tr0.config.num_envs, tr0.config.unroll_length, tr0.env.observation_size, tr0.state_size
    ks = jax.random.split(jax.random.PRNGKey(11), 2)
    d_batch = WindowBatch(obs=jax.random.normal(ks[0], (B, L, O)), real=jax.random.normal(ks[1], (B, L, S)),
                          mask=jnp.ones((B, L)), labels=jnp.arange(B, dtype=jnp.int32) % 2)
    carry = (seed0.params, seed0.opt_state, seed0.aux_opt_state, seed0.disc_params, seed0.disc_opt_state)
    # the precondition: the own Adam has never stepped (sc_run trains with the shared one)
    assert all(float(jnp.abs(x).max()) == 0 for x in jax.tree.leaves(_adam_moments(seed0.aux_opt_state)))
    updates = 2
    for aux in ("separate", "shared"):
        tr = Trainer(tr0.config.replace(algo="de", aux_optimizer=aux, de_updates=updates))
        stage = tr.stage_data(1).replace(de_weight=jnp.float32(0.0))
        (params, opt, aux_opt, dp, _), m = jax.jit(tr.discriminator_update)(carry, d_batch, None, stage,
                                                                            jax.random.PRNGKey(0))
        assert float(m["disc/aux_grad_norm"]) == 0.0
        assert not _tree_equal(dp, seed0.disc_params)  # D still learns
        owner = tr.networks.state_owner
        assert owner == "value"  # the default state_head, critic
        assert _tree_equal(params["policy"], seed0.params["policy"])
        if aux == "separate":
            assert _tree_equal(params, seed0.params) and _tree_equal(opt, seed0.opt_state)
            assert _tree_equal(_adam_moments(aux_opt), _adam_moments(seed0.aux_opt_state))  # still all zero
            assert int(aux_opt[1].count) == int(seed0.aux_opt_state[1].count) + updates
        else:
            assert not _tree_equal(params[owner], seed0.params[owner])  # moved by PPO's momentum alone
            (mu, nu), (mu0, nu0) = _adam_moments(opt), _adam_moments(seed0.opt_state)
            assert not _tree_equal(mu[owner], mu0[owner]) and not _tree_equal(nu[owner], nu0[owner])  # decayed
            assert _tree_equal(mu["policy"], mu0["policy"]) and _tree_equal(nu["policy"], nu0["policy"])
            assert int(opt[1].count) == int(seed0.opt_state[1].count) + updates  # the shared step count
            assert _tree_equal(aux_opt, seed0.aux_opt_state)  # the own Adam is not used


def test_diversity_reward_enters_gae_as_the_weighted_log_q_of_each_step(sc_run):
    """`_ppo_data` on a hand-made rollout [L, B]: with ``diversity_reward`` w the advantages move by
    exactly GAE(w * r_div) with zero values (GAE is linear in the reward), r_div being
    `cdan_losses.diversity_reward` of D's per-step logits on the windows [B, L] (with
    ``diversity_reward_center`` context_step_mean, `center_per_context_step` of it), transposed to the
    rollout's time-major layout; ``reward/diversity`` logs the uncentred mean in both modes."""
    tr0, ts, _ = sc_run
    seed0 = jax.tree.map(lambda x: x[0], ts)
    cfg = tr0.config
    B, L, O, S, A = cfg.num_envs, cfg.unroll_length, tr0.env.observation_size, tr0.state_size, tr0.env.action_size
    ks = jax.random.split(jax.random.PRNGKey(7), 6)
    done = (jax.random.uniform(ks[0], (L, B)) < 0.15).astype(jnp.float32)
    z = jnp.zeros((L, B))
    train = Transition(obs=jax.random.normal(ks[1], (L, B, O)), action=jax.random.normal(ks[2], (L, B, A)),
                       log_prob=z, value=jax.random.normal(ks[3], (L, B)), reward=jax.random.normal(ks[4], (L, B)),
                       done=done, truncation=z, final_obs=jax.random.normal(ks[5], (L, B, O)), success=z,
                       fell=z, nan=z, overflow=z)
    mask = jnp.asarray(np.tril(np.ones((L, L)))[np.arange(B) % L], jnp.float32)  # window b: its first b + 1 steps
    d_batch = WindowBatch(obs=jnp.swapaxes(train.obs, 0, 1), real=jax.random.normal(ks[0], (B, L, S)),
                          mask=mask, labels=jnp.arange(B, dtype=jnp.int32) % 2)
    w = 0.5
    data_0, m0 = jax.jit(tr0._ppo_data)(seed0, train, d_batch)
    assert "reward/diversity" not in m0
    for center in ("prior", "context_step_mean"):
        tr = Trainer(cfg.replace(diversity_reward=w, diversity_reward_center=center))
        data_w, m = jax.jit(tr._ppo_data)(seed0, train, d_batch)
        _, logits = tr.discriminator.apply(seed0.disc_params, d_batch.real, method=TrajectoryDiscriminator.per_step)
        r_prior = cdan_losses.diversity_reward(logits, d_batch.labels, d_batch.mask)  # [B, L]
        r_div = r_prior if center == "prior" else cdan_losses.center_per_context_step(
            r_prior, d_batch.mask, d_batch.labels, logits.shape[-1])
        assert float(jnp.abs(r_div).max()) > 0.01  # a reward that moves something
        delta, _ = compute_gae(w * r_div.T, z, z, done, done, cfg.gamma, cfg.gae_lambda)
        np.testing.assert_allclose(data_w["adv"] - data_0["adv"], delta, atol=2e-5)
        np.testing.assert_allclose(data_w["ret"] - data_0["ret"], delta, atol=2e-5)
        # logged before centring in both modes: how well D tells the contexts apart
        np.testing.assert_allclose(float(m["reward/diversity"]), float(jnp.mean(r_prior)), rtol=1e-5)
    # the two modes differ here, so the trainer passed the option through, not its default; and
    # one mean per step over both contexts would differ too, so the trainer centred per context
    assert float(jnp.abs(r_div - r_prior).max()) > 1e-3
    pooled = cdan_losses.center_per_context_step(r_prior, d_batch.mask, jnp.zeros_like(d_batch.labels), 1)
    assert float(jnp.abs(r_div - pooled).max()) > 1e-3


@pytest.mark.parametrize("algo, extra", [
    ("de", {}), ("sc", {"sc_imitation": 0.5}),
    ("sc", {"sc_imitation": 0.5, "sc_imitation_gate": "value", "sc_imitation_target": "mean"})])
def test_ablation_modes_run(curriculum, algo, extra):
    tr = Trainer(tiny(curriculum, algo=algo, **extra))
    ts = tr.init()
    if extra:  # stage 1 first: with the default scope (past_stages) there is nothing to imitate
        for it in range(tr.config.iterations_per_stage):
            ts, m0 = tr.run_chunk(ts, tr.stage_data(0, it))
            m0 = jax.device_get(m0)
            assert (m0["sc/imitation_windows"] == 0).all() and (m0["sc/buffer_size"] > 0).all()
            assert (m0["sc/past_stage_share"] == 0).all()
        # the stage boundary StageData names is the trainer's own window counter after stage 1
        np.testing.assert_array_equal(np.asarray(ts.window_counter), int(tr.stage_data(1).first_window_id))
        assert int(tr.stage_data(2).first_window_id) == 2 * int(tr.stage_data(1).first_window_id) > 0
    ts, m = tr.run_chunk(ts, tr.stage_data(1))
    m = jax.device_get(m)
    assert np.isfinite(m["ppo/total_loss"]).all() and np.isfinite(m["disc/disc_loss"]).all()
    assert ("sc/rate" in m) == (algo == "sc")
    assert ("sc/imitation_nll" in m) == ("sc_imitation" in extra)
    if extra:
        assert np.isfinite(m["sc/imitation_nll"]).all() and np.isfinite(m["sc/imitation_grad_norm"]).all()
        assert ((0 <= m["sc/imitation_gate_rate"]) & (m["sc/imitation_gate_rate"] <= 1)).all()
        if extra.get("sc_imitation_gate") != "value":  # the replay gate is eq. 5's condition itself
            np.testing.assert_allclose(m["sc/imitation_gate_rate"], m["sc/rate"])
        # 2 iterations x 4 windows stored in stage 1, then 4 more: 8 of the 12 are from before stage 2
        np.testing.assert_allclose(m["sc/past_stage_share"], 8 / 12)


def test_imitation_mask_scopes():
    """Self-imitation's window choice: `better`, and with past_stages only ids before the stage's first."""
    from cdan_jax.algo.self_correction import imitation_mask

    better = jnp.array([True, True, False, True, True])
    ids = jnp.array([0, 99, 5, 100, 250], jnp.int32)
    np.testing.assert_array_equal(imitation_mask(better, ids, jnp.int32(100), "all"), better)
    np.testing.assert_array_equal(imitation_mask(better, ids, jnp.int32(100), "past_stages"),
                                  [True, True, False, False, False])
    # stage 1 (first id 0): nothing was stored before it
    assert not imitation_mask(better, ids, jnp.int32(0), "past_stages").any()
    with pytest.raises(ValueError, match="scope"):
        imitation_mask(better, ids, jnp.int32(0), "recent")


def _windows(mask, step_count, discounted_return, real_states, context):
    """A [R, L] batch of memory windows with only the fields the value gate reads."""
    R, L, S = np.shape(real_states)
    z = jnp.zeros
    return buffer_lib.Window(
        qpos=z((R, 1)), qvel=z((R, 1)), maze_index=z(R, jnp.int32), context=jnp.asarray(context, jnp.float32),
        step_count=jnp.asarray(step_count, jnp.int32), real_states=jnp.asarray(real_states, jnp.float32),
        actions=z((R, L, 1)), rewards=z((R, L)), mask=jnp.asarray(mask, jnp.float32),
        discounted_return=jnp.asarray(discounted_return, jnp.float32), window_id=z(R, jnp.int32))


def test_value_gate_bootstraps_all_but_terminated_windows():
    """Self-imitation's gate "value": the n-step return R + gamma^n V(s_n) against V(s_0), with the
    bootstrap dropped only where the episode terminated inside the window (hand values, L = 3,
    time limit 10, gamma 0.5)."""
    mask = [[1, 1, 1],   # went on past the window: bootstrap gamma^3
            [1, 1, 0],   # ended at step 2 with 2 of 10 steps gone: terminated, no bootstrap
            [1, 1, 0],   # ended at step 2 at the time limit (8 + 2): truncated, bootstrap gamma^2
            [1, 0, 0],   # ended at step 1 with 5 + 1 of 10: terminated
            [1, 1, 0]]   # ended at step 2 one step short of the limit (7 + 2 = 9): terminated
    real = np.arange(5 * 3 * 2, dtype=np.float32).reshape(5, 3, 2)  # [R, L, S], each entry its own id
    w = _windows(mask, [0, 0, 8, 5, 7], [1.0, 1.0, 1.0, 2.0, 1.0], real, np.eye(5, 2))
    end_obs = sc_lib.window_end_observations(w)
    # the state after the last masked step (index n - 1), then the context
    np.testing.assert_array_equal(end_obs, [[4, 5, 1, 0], [8, 9, 0, 1], [14, 15, 0, 0], [18, 19, 0, 0],
                                            [26, 27, 0, 0]])
    end_v = jnp.full(5, 8.0)
    ret = sc_lib.bootstrapped_window_return(w, end_v, 0.5, 10)
    np.testing.assert_allclose(ret, [1 + 0.125 * 8, 1.0, 1 + 0.25 * 8, 2.0, 1.0])
    # no time limit: an ended window always terminated
    np.testing.assert_allclose(sc_lib.bootstrapped_window_return(w, end_v, 0.5, 0), [2.0, 1.0, 1.0, 2.0, 1.0])
    start_v = jnp.array([1.5, 0.5, 3.5, 1.0, 0.5])
    valid = jnp.array([True, True, True, False, True])
    np.testing.assert_array_equal(sc_lib.value_gate(w, start_v, end_v, valid, 0.5, 10),
                                  [True, True, False, False, True])


def test_value_gate_in_the_trainer_reads_the_normalised_critic(sc_run):
    """`_replay_batch` with ``sc_imitation_gate="value"`` and ``reward_scaling`` 10, on trained
    observation statistics: its gate is `value_gate` fed the critic's values of the normalised start
    (the rollout's own value there) and end observations divided by 10. The stored returns sit just above / below the threshold
    those values set, so a raw observation, a missing / 10 or a swapped pair would change the gate."""
    tr0, ts, _ = sc_run
    tr = Trainer(tr0.config.replace(sc_imitation=0.5, sc_imitation_gate="value", reward_scaling=10.0))
    seed0 = jax.tree.map(lambda x: x[0], ts)
    R, L, O, A, S = 4, tr.config.unroll_length, tr.env.observation_size, tr.env.action_size, tr.state_size
    C = O - S
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(5), 3)
    obs = 2.0 + 3.0 * jax.random.normal(k1, (R, L, O))  # the replay's rollout; step 0 is the stored start
    real = 2.0 + 3.0 * jax.random.normal(k2, (R, L, S))
    context = jnp.eye(R, C)
    norm = lambda o: tr._normalize(seed0.obs_stats, o)  # noqa: E731
    v_start = tr.networks.value_apply(seed0.params["value"], norm(obs[:, 0])) / 10
    v_end = tr.networks.value_apply(seed0.params["value"], norm(jnp.concatenate([real[:, -1], context], -1))) / 10
    threshold = v_start - tr.config.gamma ** L * v_end  # every mask is full: bootstrap gamma^L
    delta = 1e-3 * (1.0 + jnp.abs(threshold))
    stored = _windows(np.ones((R, L)), np.zeros(R), threshold + delta * jnp.array([1, -1, 1, -1]), real, context)
    stored = stored.replace(actions=jax.random.normal(k3, (R, L, A)),
                            qacc_warmstart=jnp.zeros((R, 1)))
    replay = sc_lib.Replay(slots=jnp.arange(R), stored=stored, valid=jnp.ones(R, bool), env_state=None)
    z = jnp.zeros((R, L))
    value = z.at[:, 0].set(v_start * 10)  # the rollout's own critic value at the stored start
    rep = Transition(obs=obs, action=stored.actions, log_prob=z, value=value, reward=z, done=z, truncation=z,
                     final_obs=obs, success=z, fell=z, nan=z, overflow=z, state_pred=jnp.zeros((R, L, S)))
    _, r_batch = tr._replay_batch(seed0, replay, rep, tr.stage_data(1))
    np.testing.assert_array_equal(r_batch.gate, [True, False, True, False])
    np.testing.assert_array_equal(r_batch.imitate, r_batch.gate)  # ids 0 are all from before stage 2
    # the raw observations would give another gate: the statistics are not the identity here
    assert not np.allclose(norm(obs[:, 0]), obs[:, 0], atol=0.1)


def test_self_imitation_mean_target_holds_the_spread(sc_run):
    """``sc_imitation_target="mean"``: the imitation gradient reaches the mean's weights and not
    ``log_std`` (from Adam moments at zero, so a zero gradient means no step); "nll" moves both."""
    tr, ts, _ = sc_run
    seed0 = jax.tree.map(lambda x: x[0], ts)
    R, L, O, A = 4, tr.config.unroll_length, tr.env.observation_size, tr.env.action_size
    k1, k2 = jax.random.split(jax.random.PRNGKey(4))
    r_batch = ReplayBatch(obs=None, mask=None, stored_real=None, stored_mask=jnp.ones((R, L)),
                          better=jnp.ones(R, bool), valid=jnp.ones(R, bool),
                          stored_obs=jax.random.normal(k1, (R, L, O)), stored_actions=3 * jax.random.normal(k2, (R, L, A)),
                          imitate=jnp.array([True, True, False, False]), gate=jnp.array([True, True, False, True]))
    fresh = tr.optimizer.init(seed0.params)
    for target in ("mean", "nll"):
        t = Trainer(tr.config.replace(sc_imitation=1.0, sc_imitation_target=target))
        stage = t.stage_data(1)
        params, _, m = jax.jit(t.self_imitation_update)(seed0.params, fresh, r_batch, stage)
        assert float(m["sc/imitation_gate_rate"]) == 0.75  # 3 of 4 filled slots, before the scope
        moved_std = not np.array_equal(params["policy"]["params"]["log_std"], seed0.params["policy"]["params"]["log_std"])
        assert moved_std == (target == "nll"), target
        kernels = [k for path, k in jax.tree_util.tree_leaves_with_path(params["policy"]) if "kernel" in jax.tree_util.keystr(path)]
        olds = [k for path, k in jax.tree_util.tree_leaves_with_path(seed0.params["policy"]) if "kernel" in jax.tree_util.keystr(path)]
        assert all(not np.allclose(a, b) for a, b in zip(kernels, olds))
