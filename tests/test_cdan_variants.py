"""CDAN's placement and loss variants (issue 10): hand-derived values and the mechanisms behind
each default (where the state head's gradient goes, the shared Adam step, the CE clip)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cdan_jax.agent.discriminator import TrajectoryDiscriminator
from cdan_jax.agent.networks import make_networks
from cdan_jax.algo import cdan_losses
from cdan_jax.algo.trainer import _adam, _subtree_update, clip_by_subtree_norm, memory_replacement

OBS, ACT, S = 7, 2, 5


@pytest.mark.parametrize("head, owner", [("actor", "policy"), ("critic", "value"), ("separate", "state")])
def test_state_head_placement_decides_which_network_the_l1_gradient_trains(head, owner):
    net = make_networks(OBS, ACT, state_pred_size=S, hidden_sizes=(8,), state_head=head)
    assert net.state_owner == owner
    p = net.init(jax.random.PRNGKey(0))
    assert ("state" in p) == (head == "separate")
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, 4, OBS))
    pred = net.state_apply(p, obs)
    assert pred.shape == (3, 4, S)
    v, pred2 = net.value_and_state_apply(p, obs)  # the rollout's one-pass form gives the same numbers
    np.testing.assert_array_equal(pred2, pred)
    np.testing.assert_array_equal(v, net.value_apply(p["value"], obs))
    g = jax.grad(lambda p: jnp.sum(jnp.abs(net.state_apply(p, obs) - 1.0)))(p)
    for k, sub in g.items():
        n = float(optax.tree_utils.tree_norm(sub))
        assert (n > 0) == (k == owner), (k, n)
    # the action distribution and the value are those of networks without a head
    plain = make_networks(OBS, ACT, hidden_sizes=(8,))
    pp = plain.init(jax.random.PRNGKey(0))
    if head != "actor":
        np.testing.assert_allclose(net.policy_apply(p["policy"], obs).mean, plain.policy_apply(pp["policy"], obs).mean)
    if head != "critic":
        np.testing.assert_allclose(net.value_apply(p["value"], obs), plain.value_apply(pp["value"], obs))


def test_subtree_update_moves_only_the_owner_and_keeps_the_others_moments():
    net = make_networks(OBS, ACT, state_pred_size=S, hidden_sizes=(8,), state_head="critic")
    p = net.init(jax.random.PRNGKey(0))
    opt = _adam(0.5)
    st = opt.init(p)
    # one PPO-like step on everything, so every network has non-zero moments
    g1 = jax.tree.map(lambda x: jnp.full_like(x, 0.01), p)
    upd, st = opt.update(g1, st, p)
    p = optax.apply_updates(p, upd)
    g2 = jax.tree.map(lambda x: jnp.full_like(x, 0.02), p)
    p2, st2 = _subtree_update(opt, g2, st, p, "value")
    for a, b in zip(jax.tree.leaves(p["policy"]), jax.tree.leaves(p2["policy"])):
        np.testing.assert_array_equal(a, b)
    assert any(not np.allclose(a, b) for a, b in zip(jax.tree.leaves(p["value"]), jax.tree.leaves(p2["value"])))
    mu_old, mu_new = st[1].inner_state[0].mu, st2[1].inner_state[0].mu
    for a, b in zip(jax.tree.leaves(mu_old["policy"]), jax.tree.leaves(mu_new["policy"])):
        np.testing.assert_array_equal(a, b)
    # the owner's first moment follows Adam: 0.9 * 0.001 + 0.1 * clipped g2 (the clip sees the owner only)
    n_owner = float(optax.tree_utils.tree_norm(g2["value"]))
    scale = min(1.0, 0.5 / n_owner)
    leaf_old = jax.tree.leaves(mu_old["value"])[0]
    leaf_new = jax.tree.leaves(mu_new["value"])[0]
    np.testing.assert_allclose(leaf_new, 0.9 * leaf_old + 0.1 * 0.02 * scale, rtol=1e-5)


def test_per_network_clip_keeps_a_large_critic_gradient_from_shrinking_the_actor_step():
    g = {"policy": {"w": jnp.array([0.3, 0.4])}, "value": {"w": jnp.array([300.0, 400.0])}}
    glob, _ = optax.clip_by_global_norm(0.5).update(g, optax.EmptyState())
    per, _ = clip_by_subtree_norm(0.5).update(g, optax.EmptyState())
    np.testing.assert_allclose(glob["policy"]["w"], [0.3e-3, 0.4e-3], rtol=1e-5)  # shrunk 1000x
    np.testing.assert_allclose(per["policy"]["w"], [0.3, 0.4], rtol=1e-6)  # norm 0.5: untouched
    np.testing.assert_allclose(per["value"]["w"], [0.3, 0.4], rtol=1e-5)


@pytest.mark.parametrize("scope, expected_scale", [("global", 0.5 / math.hypot(0.5, 500.0)), ("per_network", 1.0)])
def test_clip_metrics_report_norms_and_the_actors_clip_scale(scope, expected_scale):
    from types import SimpleNamespace

    from cdan_jax.algo.trainer import Trainer
    from cdan_jax.config import TrainConfig

    g = {"policy": {"w": jnp.array([0.3, 0.4])}, "value": {"w": jnp.array([300.0, 400.0])}}
    cfg = TrainConfig(grad_clip_scope=scope, max_grad_norm=0.5)
    m = Trainer._clip_metrics(SimpleNamespace(config=cfg), g)
    np.testing.assert_allclose(m["grad_norm_policy"], 0.5, rtol=1e-6)
    np.testing.assert_allclose(m["grad_norm_value"], 500.0, rtol=1e-6)
    np.testing.assert_allclose(m["grad_norm_total"], math.hypot(0.5, 500.0), rtol=1e-6)
    np.testing.assert_allclose(m["clip_scale_policy"], expected_scale, rtol=1e-5)
    # the scale is what the optimizer's own clip does to the actor's gradient
    clip = clip_by_subtree_norm(0.5) if scope == "per_network" else optax.clip_by_global_norm(0.5)
    clipped, _ = clip.update(g, clip.init(g))
    np.testing.assert_allclose(clipped["policy"]["w"], expected_scale * np.array([0.3, 0.4]), rtol=1e-5)


def test_per_step_diversity_loss_hand_values():
    # one window of 3 steps, 2 classes, label 1; the last step is masked out
    logits = jnp.array([[[0.0, 0.0], [0.0, 2.0], [5.0, 0.0]]])
    labels = jnp.array([1])
    mask = jnp.array([[1.0, 1.0, 0.0]])
    loss, m = cdan_losses.per_step_diversity_loss(logits, labels, mask)
    ce = [math.log(2.0), math.log(1 + math.exp(-2.0))]
    np.testing.assert_allclose(float(loss), np.mean(ce), rtol=1e-6)
    np.testing.assert_allclose(float(m["disc_accuracy"]), 0.5)  # step 0 is a tie: argmax picks class 0
    clipped, mc = cdan_losses.per_step_diversity_loss(logits, labels, jnp.ones((1, 3)), clip=1.0)
    np.testing.assert_allclose(float(clipped), (ce[0] + ce[1] + 1.0) / 3, rtol=1e-6)
    np.testing.assert_allclose(float(mc["disc_clip_frac"]), 1 / 3, rtol=1e-6)


def test_diversity_reward_is_log_q_minus_log_batch_prior():
    # K = 3 outputs; contexts 0, 0, 1 in the batch: p(0) = 2/3, p(1) = 1/3, context 2 unseen
    logits = jnp.array([[[0.0, 0.0, 0.0], [math.log(4.0), 0.0, 0.0]],
                        [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
                        [[0.0, math.log(2.0), -1e9], [0.0, 0.0, 0.0]]])
    labels = jnp.array([0, 0, 1])
    ones = jnp.ones((3, 2))
    r = cdan_losses.diversity_reward(logits, labels, ones)
    np.testing.assert_allclose(r[0, 0], math.log(1 / 3) - math.log(2 / 3), rtol=1e-6)
    np.testing.assert_allclose(r[0, 1], math.log(4 / 6) - math.log(2 / 3), atol=1e-6)  # q = prior: 0
    np.testing.assert_allclose(r[2, 0], math.log(2 / 3) - math.log(1 / 3), rtol=1e-6)
    # a discriminator that says the seen prior exactly pays 0 everywhere
    prior_logits = jnp.broadcast_to(jnp.log(jnp.array([2 / 3, 1 / 3, 1e-30])), (3, 2, 3))
    np.testing.assert_allclose(cdan_losses.diversity_reward(prior_logits, labels, ones), 0.0, atol=1e-5)
    r_m = cdan_losses.diversity_reward(logits, labels, jnp.array([[1.0, 0.0]] * 3))
    assert float(r_m[0, 1]) == 0.0 and float(r_m[2, 1]) == 0.0


def test_center_per_context_step_subtracts_the_mean_of_each_context_at_each_step():
    # 4 windows x 2 steps, contexts 0, 0, 1, 1; window 1's step 2 masked (its 9.0 must not count)
    r = jnp.array([[1.0, 2.0], [3.0, 9.0], [-1.0, 4.0], [7.0, 0.0]])
    mask = jnp.array([[1.0, 1.0], [1.0, 0.0], [1.0, 1.0], [1.0, 1.0]])
    labels = jnp.array([0, 0, 1, 1])
    # context 0: step 1 mean (1 + 3) / 2 = 2, step 2 only window 0 (2); context 1: (-1 + 7) / 2 = 3,
    # then (4 + 0) / 2 = 2. One mean per step over all windows would give 2.5 at step 1 instead.
    expected = np.array([[-1.0, 0.0], [1.0, 0.0], [-4.0, 2.0], [4.0, -2.0]])
    c = cdan_losses.center_per_context_step(r, mask, labels, 3)  # context 2 has no window
    np.testing.assert_allclose(c, expected, atol=1e-6)
    for k in (0, 1):  # each context's reward at each step averages 0 where its windows are alive
        np.testing.assert_allclose(jnp.sum(c[labels == k], axis=0), 0.0, atol=1e-6)
    # what remains from each step, summed over the windows alive there, is 0 too
    alive_rest = [float(jnp.sum(jnp.where(mask[:, t:t + 1] > 0, c[:, t:], 0.0))) for t in range(2)]
    np.testing.assert_allclose(alive_rest, 0.0, atol=1e-6)
    # a step no window reaches stays 0 (no division by zero)
    c0 = cdan_losses.center_per_context_step(r, jnp.array([[1.0, 0.0]] * 4), labels, 3)
    assert float(jnp.abs(c0[:, 1]).max()) == 0.0


def test_hidden_state_correction_loss_hand_values_and_gradient_side():
    hs = jnp.zeros((2, 2, 2))
    hn = jnp.array([[[3.0, 4.0], [0.0, 1.0]], [[1.0, 0.0], [1.0, 0.0]]])
    ones = jnp.ones((2, 2))
    better = jnp.array([True, False])
    loss, _ = cdan_losses.hidden_state_correction_loss(hs, hn, ones, ones, better)
    np.testing.assert_allclose(float(loss), (5.0 + 1.0) / 2, rtol=1e-5)  # only window 0, steps 0 and 1
    masked, _ = cdan_losses.hidden_state_correction_loss(hs, hn, jnp.array([[1.0, 0.0], [1.0, 1.0]]), ones, better)
    np.testing.assert_allclose(float(masked), 5.0, rtol=1e-5)
    g_s, g_n = jax.grad(lambda a, b: cdan_losses.hidden_state_correction_loss(a, b, ones, ones, better)[0],
                        argnums=(0, 1))(hs, hn)
    assert float(jnp.abs(g_s).sum()) == 0.0  # the stored window is the target, not trained
    np.testing.assert_allclose(g_n[0, 0], jnp.array([3.0, 4.0]) / 5.0 / 2, rtol=1e-5)
    # the authors' sum: 5 + 1 over the two counted steps; the logged mean stays the mean
    total, m = cdan_losses.hidden_state_correction_loss(hs, hn, ones, ones, better, reduction="sum")
    np.testing.assert_allclose(float(total), 6.0, rtol=1e-5)
    np.testing.assert_allclose(float(m["sc_hidden_l2"]), 3.0, rtol=1e-5)
    assert float(m["sc_counted_steps"]) == 2.0
    g_sum = jax.grad(lambda b: cdan_losses.hidden_state_correction_loss(hs, b, ones, ones, better, "sum")[0])(hn)
    np.testing.assert_allclose(g_sum[0, 0], jnp.array([3.0, 4.0]) / 5.0, rtol=1e-5)
    assert float(jnp.abs(g_sum[1]).sum()) == 0.0  # window 1 was not beaten: no pull
    with pytest.raises(ValueError, match="reduction must be 'mean' or 'sum'; got 'max'"):
        cdan_losses.hidden_state_correction_loss(hs, hn, ones, ones, better, reduction="max")


def test_memory_replacement_rules():
    better = jnp.array([True, False, False, False])
    valid = jnp.array([True, True, True, False])
    done = jnp.array([[0, 0, 1], [0, 0, 0], [1, 0, 0], [1, 1, 1]], jnp.float32)
    np.testing.assert_array_equal(memory_replacement(better, valid, done, "beaten"), [False, True, True, False])
    np.testing.assert_array_equal(memory_replacement(better, valid, done, "ended"), [False, False, True, False])


def test_discriminator_stuck_on_a_new_class_when_its_cross_entropy_is_clipped():
    """The mechanism behind disc_loss_clip=0. After a stage of class 0 only, D can be confidently
    wrong about the next stage's class (seen on the H100: at the start of stage 2, 30-60% of
    windows clipped for 35 iterations). With the authors' clip at 5 those windows give no
    gradient, so D never learns the new class; unclipped, it does."""
    D = TrajectoryDiscriminator(num_classes=2, hidden_size=8)
    x0 = jax.random.normal(jax.random.PRNGKey(0), (16, 6, 3)) + 1.0  # class 0 windows
    x1 = jax.random.normal(jax.random.PRNGKey(1), (16, 6, 3)) - 1.0  # class 1 windows
    p = D.init(jax.random.PRNGKey(2), x0)
    # confidently "class 0" on every window: a large bias on the head's class-0 logit
    p = jax.tree_util.tree_map_with_path(
        lambda path, x: x.at[0].add(12.0) if "head" in str(path) and "bias" in str(path) else x, p)
    xs = jnp.concatenate([x0, x1])
    ys = jnp.concatenate([jnp.zeros(16, jnp.int32), jnp.ones(16, jnp.int32)])
    m0 = cdan_losses.diversity_loss(D.apply(p, xs), ys, clip=5.0)[1]
    assert float(m0["disc_clip_frac"]) == pytest.approx(0.5)  # every class-1 window is clipped
    opt = optax.adam(1e-2)

    def train(p, clip, steps=100):
        st = opt.init(p)

        def step(carry, _):
            p, st = carry
            g = jax.grad(lambda p: cdan_losses.diversity_loss(D.apply(p, xs), ys, clip=clip)[0])(p)
            u, st = opt.update(g, st, p)
            return (optax.apply_updates(p, u), st), None

        return jax.lax.scan(step, (p, st), None, length=steps)[0][0]

    acc = lambda p: float(cdan_losses.diversity_loss(D.apply(p, xs), ys)[1]["disc_accuracy"])
    assert acc(train(p, 5.0)) == pytest.approx(0.5)  # clipped: class 1 never learnt
    assert acc(train(p, 0.0)) > 0.95  # unclipped: both classes


def _fake_ppo_data(reward_scaling: float, reward: jax.Array):
    """`Trainer._ppo_data` on a hand-made rollout [L=6, B=3] (no env, no jit)."""
    from types import SimpleNamespace

    from cdan_jax.algo.trainer import Trainer
    from cdan_jax.config import TrainConfig

    L, B = 6, 3
    net = make_networks(OBS, ACT, hidden_sizes=(8,))
    fake = SimpleNamespace(config=TrainConfig(reward_scaling=reward_scaling, normalize_observations=False),
                           networks=net, state_size=S, _normalize=lambda stats, obs: obs,
                           _input_metrics=lambda obs: {})
    ks = jax.random.split(jax.random.PRNGKey(3), 3)
    done = jnp.zeros((L, B)).at[3, 1].set(1.0)
    train = SimpleNamespace(obs=jax.random.normal(ks[0], (L, B, OBS)), final_obs=jax.random.normal(ks[1], (L, B, OBS)),
                            reward=reward, value=jax.random.normal(ks[2], (L, B)), done=done,
                            truncation=jnp.zeros((L, B)), action=jnp.zeros((L, B, ACT)), log_prob=jnp.zeros((L, B)))
    ts = SimpleNamespace(params=net.init(jax.random.PRNGKey(0)), obs_stats=None)
    data, _ = Trainer._ppo_data(fake, ts, train, None)
    return data


def test_reward_scaling_multiplies_the_reward_part_of_gae():
    # GAE is linear in (reward, values): A(s r) - A(r) = (s - 1) (A(r) - A(0)), values held fixed
    r = jax.random.normal(jax.random.PRNGKey(5), (6, 3))
    a1, a10 = _fake_ppo_data(1.0, r)["adv"], _fake_ppo_data(10.0, r)["adv"]
    a0 = _fake_ppo_data(10.0, jnp.zeros_like(r))["adv"]  # the values' part alone
    np.testing.assert_allclose(a10 - a1, 9.0 * (a1 - a0), rtol=1e-4, atol=1e-5)
    assert float(jnp.max(jnp.abs(a1 - a0))) > 0.1  # the reward part is not trivially zero


def test_value_hidden_sizes_give_the_value_mlp_its_own_widths():
    net = make_networks(OBS, ACT, hidden_sizes=(8,), value_hidden_sizes=(16, 4))
    p = net.init(jax.random.PRNGKey(0))
    shapes = lambda sub: [tuple(x.shape) for x in jax.tree.leaves(sub["params"]["trunk"])]  # noqa: E731
    assert sorted(shapes(p["value"])) == sorted([(16,), (OBS, 16), (4,), (16, 4)])
    assert sorted(shapes(p["policy"])) == sorted([(8,), (OBS, 8)])
    same = make_networks(OBS, ACT, hidden_sizes=(8,))  # empty: the policy's widths
    assert sorted(shapes(same.init(jax.random.PRNGKey(0))["value"])) == sorted([(8,), (OBS, 8)])
