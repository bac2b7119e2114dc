"""TD3 learner and portfolio: targets and losses against numpy, delays, soft updates, vmap equals separate updates."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cerl_jax import portfolio as pf
from cerl_jax.config import CERLConfig
from cerl_jax.networks import make_networks
from cerl_jax.replay import Transition

OBS, ACT, B = 5, 2, 16
LOW, HIGH = np.array([-0.4, -1.0]), np.array([0.4, 2.0])
CONFIG = CERLConfig(hidden_sizes=(8, 6), batch_size=B, buffer_capacity=1000, learning_starts_batches=1)
NETS = make_networks(ACT, LOW, HIGH, CONFIG.hidden_sizes)
td3_update = jax.jit(pf.td3_update, static_argnums=(3, 4))


def np_mlp(params, x):
    """Reference forward pass: LayerNorm -> Dense -> ELU per hidden layer, LayerNorm -> Dense out."""
    p = jax.tree.map(np.asarray, params["params"])
    layers = sorted(k for k in p if k.startswith("Dense"))
    norms = sorted(k for k in p if k.startswith("LayerNorm"))
    x = np.asarray(x, np.float64)
    for i, (d, n) in enumerate(zip(layers, norms)):
        mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
        x = (x - mu) / np.sqrt(var + 1e-6) * p[n]["scale"] + p[n]["bias"]
        x = x @ p[d]["kernel"] + p[d]["bias"]
        if i < len(layers) - 1:
            x = np.where(x > 0, x, np.expm1(np.minimum(x, 0)))
    return x


def np_act(params, obs):
    return LOW + (np.tanh(np_mlp(params, obs)) + 1) / 2 * (HIGH - LOW)


def np_q(twin, obs, act, j):
    return np_mlp(jax.tree.map(lambda x: x[j], twin), np.concatenate([obs, act], -1))[..., 0]


def make_batch(key, n=B):
    ks = jax.random.split(key, 5)
    return Transition(
        obs=jax.random.normal(ks[0], (n, OBS)), action=jax.random.uniform(ks[1], (n, ACT), minval=LOW, maxval=HIGH),
        reward=jax.random.normal(ks[2], (n,)), next_obs=jax.random.normal(ks[3], (n, OBS)),
        terminated=jax.random.bernoulli(ks[4], 0.3, (n,)), truncated=jax.random.bernoulli(ks[4], 0.2, (n,)))


def learner(gamma=0.99, seed=0):
    return pf.init_learner(jax.random.PRNGKey(seed), gamma, NETS, OBS, CONFIG)


def test_actor_outputs_lie_in_bounds_and_match_numpy():
    st = learner()
    obs = 10 * jax.random.normal(jax.random.PRNGKey(3), (64, OBS))
    a = np.asarray(NETS.act(st.actor, obs))
    assert np.all(a >= LOW - 1e-6) and np.all(a <= HIGH + 1e-6)
    np.testing.assert_allclose(a, np_act(st.actor, obs), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("bootstrap_truncation", [True, False])
def test_td3_target_and_critic_loss_match_numpy(bootstrap_truncation):
    config = CONFIG.replace(bootstrap_truncation=bootstrap_truncation)
    st, batch, key = learner(0.97), make_batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2)
    y = np.asarray(pf.td3_target(st, batch, key, NETS, config))

    eps = np.clip(0.2 * np.asarray(jax.random.normal(key, batch.action.shape)), -0.5, 0.5) * (HIGH - LOW) / 2
    a2 = np.clip(np_act(st.target_actor, batch.next_obs) + eps, LOW, HIGH)
    q2 = np.minimum(np_q(st.target_critic, batch.next_obs, a2, 0), np_q(st.target_critic, batch.next_obs, a2, 1))
    end = np.asarray(batch.terminated) | (np.asarray(batch.truncated) & (not bootstrap_truncation))
    y_ref = np.asarray(batch.reward) + 0.97 * (1 - end) * q2
    np.testing.assert_allclose(y, y_ref, rtol=1e-4, atol=1e-5)

    loss = pf.critic_loss(st.critic, batch, jnp.asarray(y), NETS)
    loss_ref = sum(np.mean((np_q(st.critic, batch.obs, batch.action, j) - y_ref) ** 2) for j in (0, 1))
    np.testing.assert_allclose(loss, loss_ref, rtol=1e-4)

    actor_loss = pf.actor_loss(st.actor, st.critic, batch, NETS)
    np.testing.assert_allclose(actor_loss, -np.mean(np_q(st.critic, batch.obs, np_act(st.actor, batch.obs), 0)),
                               rtol=1e-4, atol=1e-6)


def test_truncated_transitions_bootstrap_only_when_switched_on():
    st, key = learner(0.9), jax.random.PRNGKey(2)
    batch = make_batch(jax.random.PRNGKey(1)).replace(terminated=jnp.zeros(B, bool), truncated=jnp.ones(B, bool))
    y_boot = pf.td3_target(st, batch, key, NETS, CONFIG)
    y_term = pf.td3_target(st, batch, key, NETS, CONFIG.replace(bootstrap_truncation=False))
    np.testing.assert_allclose(y_term, batch.reward, rtol=1e-6)
    assert not np.allclose(y_boot, batch.reward)


def test_policy_delay_and_soft_targets():
    st, batch = learner(), make_batch(jax.random.PRNGKey(1))
    s1, info1 = td3_update(st, batch, jax.random.PRNGKey(5), NETS, CONFIG)
    tau = CONFIG.tau
    assert int(s1.steps) == 1 and float(info1.actor_loss) == 0.0
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(s1.actor), jax.tree.leaves(st.actor)))
    for t, old, new in zip(*(jax.tree.leaves(x) for x in (s1.target_critic, st.target_critic, s1.critic))):
        np.testing.assert_allclose(t, (1 - tau) * old + tau * new, rtol=1e-5, atol=1e-7)
    assert not all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(s1.critic), jax.tree.leaves(st.critic)))

    s2, info2 = td3_update(s1, batch, jax.random.PRNGKey(6), NETS, CONFIG)
    assert int(s2.steps) == 2 and float(info2.actor_loss) != 0.0
    assert not all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(s2.actor), jax.tree.leaves(s1.actor)))
    for t, old, new in zip(*(jax.tree.leaves(x) for x in (s2.target_actor, s1.target_actor, s2.actor))):
        np.testing.assert_allclose(t, (1 - tau) * old + tau * new, rtol=1e-5, atol=1e-7)


def test_actor_step_increases_q():
    st, batch = learner(), make_batch(jax.random.PRNGKey(1))
    config = CONFIG.replace(actor_lr=1e-3)
    before = pf.actor_loss(st.actor, st.critic, batch, NETS)
    st2, _ = pf.actor_step(st, batch, NETS, config)
    assert pf.actor_loss(st2.actor, st.critic, batch, NETS) < before


def test_cycle_equals_successive_updates():
    st, key = learner(), jax.random.PRNGKey(9)
    batches = jax.vmap(make_batch)(jax.random.split(jax.random.PRNGKey(4), CONFIG.policy_delay))
    cyc, _ = pf.td3_cycle(st, batches, key, NETS, CONFIG)
    seq = st
    for i, k in enumerate(jax.random.split(key, CONFIG.policy_delay)):
        seq, _ = td3_update(seq, jax.tree.map(lambda x: x[i], batches), k, NETS, CONFIG)
    for a, b in zip(jax.tree.leaves(cyc), jax.tree.leaves(seq)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_vmapped_portfolio_equals_separate_updates():
    gammas = (0.0, 0.9, 0.99, 1.0)
    port = pf.init_portfolio(jax.random.PRNGKey(0), NETS, OBS, CONFIG, gammas)
    np.testing.assert_allclose(port.gamma, gammas)
    batches = jax.vmap(make_batch)(jax.random.split(jax.random.PRNGKey(1), 4))
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    update = jax.jit(lambda p, b, k: pf.portfolio_update(p, b, k, NETS, CONFIG))
    for _ in range(2):  # second call includes the delayed actor step
        new, info = update(port, batches, keys)
        for i in range(4):
            one = jax.tree.map(lambda x: x[i], port)
            sep, sep_info = td3_update(one, jax.tree.map(lambda x: x[i], batches), keys[i], NETS, CONFIG)
            for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[i], new)), jax.tree.leaves(sep)):
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(info.critic_loss[i], sep_info.critic_loss, rtol=1e-5)
        port = new
    # different gammas really give different learners
    assert not np.allclose(jax.tree.leaves(port.critic)[0][0], jax.tree.leaves(port.critic)[0][3])


def test_train_runs_traced_number_of_cycles_and_vmaps_over_seeds():
    from cerl_jax import replay
    buf = replay.init(jax.tree.map(lambda x: x[0], make_batch(jax.random.PRNGKey(0), 1)), 100)
    buf = replay.add(buf, make_batch(jax.random.PRNGKey(1), 64), jnp.ones(64, bool))
    port = pf.init_portfolio(jax.random.PRNGKey(0), NETS, OBS, CONFIG, (0.9, 0.99))
    run = jax.jit(lambda p, k, n: pf.train(p, buf, k, n, NETS, CONFIG)[0])
    for n in (0, 3):
        out = run(port, jax.random.PRNGKey(3), n)
        np.testing.assert_array_equal(out.steps, [n * CONFIG.policy_delay] * 2)
    # A traced count runs in chunks whose trip count the compiler knows, then the rest: the same cycles.
    n = pf.CYCLES_PER_CHUNK + 3
    static = jax.jit(lambda p, k: pf.train(p, buf, k, n, NETS, CONFIG)[0])(port, jax.random.PRNGKey(3))
    for a, b in zip(jax.tree.leaves(run(port, jax.random.PRNGKey(3), n)), jax.tree.leaves(static)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # Split at any cycle, the second part counted from first_cycle: the same cycles again.
    first = jax.jit(lambda p, k: pf.train(p, buf, k, 4, NETS, CONFIG)[0])(port, jax.random.PRNGKey(3))
    split = jax.jit(lambda p, k, n, at: pf.train(p, buf, k, n, NETS, CONFIG, first_cycle=at)[0])(
        first, jax.random.PRNGKey(3), n - 4, 4)
    for a, b in zip(jax.tree.leaves(split), jax.tree.leaves(static)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # Spread over a loop of 2 steps at 3 cycles per step, then the rest: the same cycles and the last one's info.
    step, carry = pf.interleaved_train(port, buf, jax.random.PRNGKey(3), n, 3, NETS, CONFIG)
    carry = jax.jit(lambda c: step(step(c)))(carry)
    assert int(carry[2]) == 6
    spread, info = pf.finish_interleaved_train(carry, buf, jax.random.PRNGKey(3), n, NETS, CONFIG)
    whole, whole_info = pf.train(port, buf, jax.random.PRNGKey(3), n, NETS, CONFIG)
    for a, b in zip(jax.tree.leaves((spread, info)), jax.tree.leaves((whole, whole_info))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    step, carry = pf.interleaved_train(port, buf, jax.random.PRNGKey(3), 2, 3, NETS, CONFIG)
    assert int(step(carry)[2]) == 0  # fewer left than one step runs: the loop leaves them to the finish
    seeds = jax.vmap(lambda k: pf.init_portfolio(k, NETS, OBS, CONFIG, (0.9, 0.99)))(
        jax.random.split(jax.random.PRNGKey(7), 3))
    keys = jax.random.split(jax.random.PRNGKey(8), 3)
    swept = jax.jit(jax.vmap(lambda p, k: pf.train(p, buf, k, 2, NETS, CONFIG)[0]))(seeds, keys)
    one = run(jax.tree.map(lambda x: x[1], seeds), keys[1], 2)
    for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[1], swept)), jax.tree.leaves(one)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def plain_td3_step(p, batch, noise_key, gamma, do_actor, config):
    """Straightforward TD3 step on unstacked networks: separate critics, one optax Adam per network."""
    import optax
    critic_m = NETS.critic
    act = lambda params, s: NETS.act(params, s)
    q = lambda params, s, a: critic_m.apply(params, jnp.concatenate([s, a], -1))[..., 0]
    half = (HIGH - LOW) / 2
    eps = jnp.clip(config.target_noise * jax.random.normal(noise_key, batch.action.shape),
                   -config.target_noise_clip, config.target_noise_clip) * half
    a2 = jnp.clip(act(p["ta"], batch.next_obs) + eps, LOW, HIGH)
    y = batch.reward + gamma * (1.0 - batch.terminated) * jnp.minimum(q(p["tq1"], batch.next_obs, a2),
                                                                     q(p["tq2"], batch.next_obs, a2))
    adam = optax.adam(config.critic_lr)
    for name in ("q1", "q2"):
        grads = jax.grad(lambda w: jnp.mean((q(w, batch.obs, batch.action) - y) ** 2))(p[name])
        updates, p["o" + name] = adam.update(grads, p["o" + name], p[name])
        p[name] = optax.apply_updates(p[name], updates)
    soft = lambda t, o: jax.tree.map(lambda t, o: (1 - config.tau) * t + config.tau * o, t, o)
    p["tq1"], p["tq2"] = soft(p["tq1"], p["q1"]), soft(p["tq2"], p["q2"])
    if do_actor:
        grads = jax.grad(lambda w: -jnp.mean(q(p["q1"], batch.obs, act(w, batch.obs))))(p["actor"])
        updates, p["oa"] = optax.adam(config.actor_lr).update(grads, p["oa"], p["actor"])
        p["actor"] = optax.apply_updates(p["actor"], updates)
        p["ta"] = soft(p["ta"], p["actor"])
    return p


def test_train_equals_a_straightforward_td3():
    """portfolio.train (stacked twins, vmapped learners, fused cycles) computes plain TD3 step by step."""
    from cerl_jax import replay
    import optax
    config = CONFIG.replace(bootstrap_truncation=False)
    buf = replay.init(jax.tree.map(lambda x: x[0], make_batch(jax.random.PRNGKey(0), 1)), 100)
    buf = replay.add(buf, make_batch(jax.random.PRNGKey(1), 80), jnp.ones(80, bool))
    gammas, cycles, key = (0.9, 0.99), 3, jax.random.PRNGKey(5)
    port = pf.init_portfolio(jax.random.PRNGKey(0), NETS, OBS, config, gammas)
    out, _ = jax.jit(lambda p: pf.train(p, buf, key, cycles, NETS, config))(port)

    num, pd = len(gammas), config.policy_delay
    for i in range(num):
        one = jax.tree.map(lambda x: x[i], port)
        twin = lambda t, j: jax.tree.map(lambda x: x[j], t)
        p = dict(actor=one.actor, ta=one.target_actor, q1=twin(one.critic, 0), q2=twin(one.critic, 1),
                 tq1=twin(one.target_critic, 0), tq2=twin(one.target_critic, 1))
        p.update(oa=optax.adam(1.0).init(p["actor"]), oq1=optax.adam(1.0).init(p["q1"]),
                 oq2=optax.adam(1.0).init(p["q2"]))
        batch_data = buf.data.replace(terminated=buf.data.terminated | buf.data.truncated)
        buf_t = buf.replace(data=batch_data)
        for c in range(cycles):
            sample_key, update_key = jax.random.split(jax.random.fold_in(key, c))
            sample_keys = jax.random.split(sample_key, num * pd)
            noise_keys = jax.random.split(jax.random.split(update_key, num)[i], pd)
            for j in range(pd):
                batch = replay.sample(buf_t, sample_keys[i * pd + j], config.batch_size)
                p = plain_td3_step(p, batch, noise_keys[j], gammas[i], j == pd - 1, config)
        got = jax.tree.map(lambda x: x[i], out)
        pairs = [(got.actor, p["actor"]), (got.target_actor, p["ta"]), (twin(got.critic, 0), p["q1"]),
                 (twin(got.critic, 1), p["q2"]), (twin(got.target_critic, 1), p["tq2"])]
        for ours, plain in pairs:
            for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(plain)):
                np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
        assert int(got.steps) == cycles * pd
