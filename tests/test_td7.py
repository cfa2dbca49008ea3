"""td7_sqt.py: TD7's parts (AvgL1Norm, SALE's encoders and loss, the critic's LAP loss on the fixed
encoder, priorities and sampling, value clipping, the policy delay, the 250-step copies,
checkpoints, PartsLinear, the critic and actor layers, the policy's action and state maps, the
exploration noise of a tiny run) and its SQT target against hand computations, what only TD7's
smoke run shows, a run without checkpoints, and the bad input only TD7 takes. What every script
promises is in test_contract.py."""

from __future__ import annotations

import copy
import io
import math
import types
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import sqt_test_envs
import torch
import torch.nn.functional as F
from conftest import assert_cli_error, last_evaluation_normalized, read_csv, read_scalars, saved_buffer

import common
import td7_sqt


def random_buffer(obs_dim: int = 5, act_dim: int = 2, size: int = 500, seed: int = 0) -> td7_sqt.LAPBuffer:
    rng = np.random.default_rng(seed)
    rb = td7_sqt.LAPBuffer(obs_dim, act_dim, size, torch.device("cpu"))
    for _ in range(size):
        rb.add(rng.normal(size=obs_dim), rng.uniform(-1, 1, act_dim), rng.normal(), rng.normal(size=obs_dim),
               rng.random() < 0.1)  # fmt: skip
    return rb


def tiny_agent(rb: td7_sqt.LAPBuffer, **overrides) -> td7_sqt.TD7:
    torch.manual_seed(0)
    args = td7_sqt.Args(hidden_dim=16, zs_dim=8, batch_size=16, **overrides)
    obs_dim, act_dim = rb.obs.shape[1], rb.actions.shape[1]
    return td7_sqt.TD7(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), rb, args, torch.device("cpu"))


# --- TD7's small functions -------------------------------------------------------------------
def test_avg_l1_norm():
    x = torch.tensor([[1.0, -2.0, 3.0, -6.0], [0.0, 0.0, 0.0, 0.0]])
    out = td7_sqt.avg_l1_norm(x)
    # Row 1: mean |x| = 3. Row 2: the 1e-8 floor keeps zeros zero instead of NaN.
    assert torch.equal(out[0], torch.tensor([1 / 3, -2 / 3, 1.0, -2.0]))
    assert torch.equal(out[1], torch.zeros(4))
    assert td7_sqt.avg_l1_norm(torch.randn(3, 2, 7)).abs().mean(-1).allclose(torch.ones(3, 2))


def test_lap_huber_by_hand():
    td = torch.tensor([[[0.5], [2.0]], [[1.0], [0.2]]])  # (2 heads, B=2, 1), already |td|
    # Sample 1: 0.5 * 0.25 + 1.0 (td = 1 is not < 1) = 1.125. Sample 2: 2.0 + 0.5 * 0.04 = 2.02.
    assert td7_sqt.lap_huber(td).item() == pytest.approx((1.125 + 2.02) / 2)


def test_lap_priority_by_hand():
    td = torch.tensor([[[0.5], [2.0], [3.0]], [[0.9], [0.2], [5.0]]])
    # max over heads: 0.9, 2.0, 5.0; floored at 1: 1, 2, 5; to the 0.4.
    expected = torch.tensor([1.0, 2.0**0.4, 5.0**0.4])
    assert torch.allclose(td7_sqt.lap_priority(td, 1.0, 0.4), expected)


def test_priority_update_max_priority_and_reset():
    rb = td7_sqt.LAPBuffer(3, 1, 10, torch.device("cpu"))
    for _ in range(4):
        rb.add(np.zeros(3), np.zeros(1), 0.0, np.zeros(3), False)
    assert torch.equal(rb.priority, torch.ones(4))  # new transitions: the max priority, 1 at first
    rb.update_priority(torch.tensor([1, 3]), torch.tensor([2.0, 4.0]))
    assert torch.equal(rb.priority, torch.tensor([1.0, 2.0, 1.0, 4.0]))
    assert rb.max_priority.item() == 4.0
    rb.add(np.zeros(3), np.zeros(1), 0.0, np.zeros(3), False)
    assert rb.priority[4].item() == 4.0  # at the current max
    rb.update_priority(torch.tensor([3, 4]), torch.tensor([1.5, 1.0]))
    assert rb.max_priority.item() == 4.0  # only ever raised between resets
    rb.reset_max_priority()
    assert rb.max_priority.item() == 2.0
    assert rb.tree.levels[0].item() == pytest.approx(1 + 2 + 1 + 1.5 + 1)


def test_sum_tree_parents_are_sums_after_duplicate_writes():
    tree = td7_sqt.SumTree(capacity=300, device=torch.device("cpu"), branching=4)  # 5 levels below the root
    tree.update(torch.arange(300), torch.ones(300))
    tree.update(torch.tensor([7, 7, 299, 0]), torch.tensor([3.0, 5.0, 2.0, 9.0]))  # last write wins
    assert tree.leaves[7].item() == 5.0
    for upper, lower in zip(tree.levels[:-1], tree.levels[1:], strict=True):
        assert torch.allclose(upper, lower.view(-1, 4).sum(1))
    assert tree.levels[0].item() == 300 - 3 + 5 + 2 + 9


def test_a_buffer_resumed_into_a_deeper_tree_samples_as_if_it_had_been_that_size():
    """An extended run's buffer (capacity min(buffer_size, total_timesteps)) can need a deeper sum
    tree than the checkpoint's: 100 transitions of a buffer of 100 (one level of 128 leaves) loaded
    into one of 200 (two levels) give the tree, write position, max priority and samples of a buffer
    of 200 that took the same transitions and priorities."""
    rng = np.random.default_rng(0)
    rows = [(rng.normal(size=3), rng.uniform(-1, 1, 2), rng.normal(), rng.normal(size=3), False) for _ in range(100)]
    idx, priority = torch.arange(0, 100, 3), torch.from_numpy(rng.uniform(0.5, 4.0, 34).astype(np.float32))
    small, large = (td7_sqt.LAPBuffer(3, 2, n, torch.device("cpu")) for n in (100, 200))
    for rb in (small, large):
        for row in rows:
            rb.add(*row)
        rb.update_priority(idx, priority)
    assert [len(level) for level in small.tree.levels] == [1, 128]
    resumed = td7_sqt.LAPBuffer(3, 2, 200, torch.device("cpu"))
    resumed.load_state_dict(small.state_dict())
    assert [len(level) for level in resumed.tree.levels] == [1, 128, 16384]
    assert all(torch.equal(a, b) for a, b in zip(resumed.tree.levels, large.tree.levels, strict=True))
    assert (resumed.size, resumed.ptr, resumed.max_priority.item()) == (100, 100, large.max_priority.item())
    torch.manual_seed(5)
    got = resumed.sample(64)[-1]
    torch.manual_seed(5)
    assert torch.equal(got, large.sample(64)[-1])


@pytest.mark.parametrize("branching", [128, 3])
def test_lap_sampling_follows_priorities(branching):
    """300k draws from 300 transitions with priorities from 1 to 5 (several tree levels with
    branching 3): a chi-square statistic with 299 degrees of freedom has mean 299 and std 24.5;
    6 std above is far out for a fair sampler and small against any real bias."""
    torch.manual_seed(0)
    size = 300
    rb = td7_sqt.LAPBuffer(1, 1, 1000, torch.device("cpu"))  # capacity > size: empty leaves exist
    rb.tree = td7_sqt.SumTree(1000, torch.device("cpu"), branching)
    for _ in range(size):
        rb.add(np.zeros(1), np.zeros(1), 0.0, np.zeros(1), False)
    priority = 1 + 4 * torch.rand(size)
    rb.update_priority(torch.arange(size), priority)
    n = 300_000
    counts = torch.zeros(size)
    for _ in range(n // 1000):
        idx = rb.sample(1000)[-1]
        assert idx.max().item() < size
        counts += torch.bincount(idx, minlength=size)
    expected = n * priority / priority.sum()
    chi2 = ((counts - expected) ** 2 / expected).sum().item()
    assert chi2 < 299 + 6 * math.sqrt(2 * 299), chi2
    # The most and least likely transitions by a factor of about 5, as their priorities say.
    hi, lo = priority.argmax(), priority.argmin()
    assert counts[hi] / counts[lo] == pytest.approx((priority[hi] / priority[lo]).item(), rel=0.2)


# --- value clipping and the 250-step copies --------------------------------------------------
def test_clip_bounds_start_at_zero_then_track_all_targets():
    rb = random_buffer()
    agent = tiny_agent(rb)
    seen_min, seen_max = [], []
    target = agent.target

    def recording_target(*a, **kw):
        y, std = target(*a, **kw)
        seen_min.append(y.min().item())
        seen_max.append(y.max().item())
        return y, std

    agent.target = recording_target
    for step in range(1, 751):
        metrics = agent.update(rb.sample(16), 0.1)
        lo, hi = metrics["charts/value_min"].item(), metrics["charts/value_max"].item()
        if step <= 250:
            assert (lo, hi) == (0.0, 0.0), step  # TD7 starts with [0, 0]
        else:  # refreshed at steps 250 and 500 from every target so far (penalty included)
            last = (step - 1) // 250 * 250
            assert (lo, hi) == (min(seen_min[:last]), max(seen_max[:last])), step


def test_clip_bounds_apply_before_the_penalty():
    rb = random_buffer()
    agent = tiny_agent(rb, sqt_form="eq11")
    obs, actions, rewards, next_obs, dones, _ = rb.sample(16)
    # With [0, 0], the bootstrap is 0 whatever the critic says: y = r - alpha * std exactly (eq. 11).
    y, std = agent.target(rewards, next_obs, dones, 0.5)
    assert std.item() > 0
    assert torch.equal(y, rewards - 0.5 * std)


def snapshot(module: torch.nn.Module) -> list[torch.Tensor]:
    return [t.detach().clone() for t in module.state_dict().values()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_targets_and_fixed_encoders_change_only_every_250_steps_in_order():
    rb = random_buffer()
    agent = tiny_agent(rb)
    enc = {0: snapshot(agent.encoder)}
    assert same(snapshot(agent.fixed_encoder), enc[0]) and same(snapshot(agent.fixed_encoder_target), enc[0])
    actor_target, qf_target = snapshot(agent.actor_target), snapshot(agent.qf_target)
    for step in range(1, 501):
        agent.update(rb.sample(16), 0.0)
        enc[step] = snapshot(agent.encoder)
        assert not same(enc[step], enc[step - 1])  # the encoder itself learns every step
        boundary = step // 250 * 250
        if step % 250 == 0:
            assert same(snapshot(agent.actor_target), snapshot(agent.actor))
            assert same(snapshot(agent.qf_target), snapshot(agent.qf))
            actor_target, qf_target = snapshot(agent.actor_target), snapshot(agent.qf_target)
            assert rb.max_priority.item() == rb.priority.max().item()  # reset with the copies
        assert same(snapshot(agent.actor_target), actor_target), step
        assert same(snapshot(agent.qf_target), qf_target), step
        # The chain: fixed = encoder at the last boundary; fixed target = encoder one boundary before.
        assert same(snapshot(agent.fixed_encoder), enc[boundary]), step
        assert same(snapshot(agent.fixed_encoder_target), enc[max(boundary - 250, 0)]), step


@pytest.mark.parametrize("offline", [False, True])
def test_actor_loss_mean_of_both_heads_and_offline_bc_term(offline):
    rb = random_buffer()
    agent = tiny_agent(rb, offline=offline, dataset="unused" if offline else None)
    batch = rb.sample(16)
    assert "losses/actor_loss" not in agent.update(batch, 0.0)  # the actor steps every 2nd update
    agent.actor_optimizer.param_groups[0]["lr"] = 0.0  # keep the actor as its loss saw it
    loss = agent.update(batch, 0.0)["losses/actor_loss"]
    obs, actions = batch[0], batch[1]
    with torch.no_grad():
        zs = agent.fixed_encoder.zs(obs)
        pi = agent.actor(obs, zs)
        q = agent.qf(obs, pi, agent.fixed_encoder.zsa(zs, pi), zs)  # (2, B, 1): both heads
        expected = -q.mean()
        if offline:  # TD7's lambda 0.1 * mean|Q| (detached) * MSE(pi(s), a)
            expected = expected + 0.1 * q.abs().mean() * ((pi - actions) ** 2).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)


# --- SALE, the critic's loss, priorities and the policy delay ---------------------------------
def zs_by_hand(enc: td7_sqt.Encoder, obs: torch.Tensor) -> torch.Tensor:
    """f(s): 3 layers with ELU between, AvgL1Norm on the output (the layers' own weights)."""
    h = F.elu(obs @ enc.zs1.weight.T + enc.zs1.bias)
    h = F.elu(h @ enc.zs2.weight.T + enc.zs2.bias)
    z = h @ enc.zs3.weight.T + enc.zs3.bias
    return z / z.abs().mean(-1, keepdim=True)


def zsa_by_hand(enc: td7_sqt.Encoder, zs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """g(zs, a): a linear layer on [zs, a], then 2 more with ELU between; not normalized."""
    h = F.elu(torch.cat([zs, actions], -1) @ torch.cat(list(enc.zsa1.weights), 0) + enc.zsa1.bias)
    h = F.elu(h @ enc.zsa2.weight.T + enc.zsa2.bias)
    return h @ enc.zsa3.weight.T + enc.zsa3.bias


def moved_encoder(agent: td7_sqt.TD7) -> None:
    """The current encoder away from the fixed ones, as between two 250-step copies."""
    with torch.no_grad():
        for p in agent.encoder.parameters():
            p.add_(0.3 * torch.randn_like(p))


def test_encoder_loss_is_sales_mse_to_the_next_states_embedding():
    """MSE(g(f(s), a), f(s')), f(s') of the current encoder (not the fixed one) without gradient."""
    rb = random_buffer()
    agent = tiny_agent(rb)
    moved_encoder(agent)
    obs, actions, _, next_obs, _, _ = rb.sample(16)
    loss = agent.encoder_loss(obs, actions, next_obs)
    enc = agent.encoder
    next_zs = zs_by_hand(enc, next_obs).detach()
    expected = ((zsa_by_hand(enc, zs_by_hand(enc, obs), actions) - next_zs) ** 2).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-5)
    params = list(enc.parameters())
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    hand = torch.autograd.grad(expected, params, allow_unused=True)
    for got, want in zip(grads, hand, strict=True):
        if want is None:
            assert got is None or not got.any()
        else:
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-7)


def critic_loss_by_hand(agent: td7_sqt.TD7, obs, actions, rewards, next_obs, dones, alpha, seed):
    """|Q - y| of both heads on the fixed encoder's zs and zsa, and LAP's Huber loss of it (the
    target drawn with `seed`)."""
    torch.manual_seed(seed)
    y, _ = agent.target(rewards, next_obs, dones, alpha)
    with torch.no_grad():
        zs = agent.fixed_encoder.zs(obs)
        qs = agent.qf(obs, actions, agent.fixed_encoder.zsa(zs, actions), zs)
    td = (qs - y).abs()
    huber = torch.where(td < 1.0, 0.5 * td**2, td).sum(0).mean()  # min_priority 1
    return td, huber


def test_critic_loss_is_lap_huber_on_the_fixed_encoder():
    rb = random_buffer()
    agent = tiny_agent(rb)
    moved_encoder(agent)
    obs, actions, rewards, next_obs, dones, _ = rb.sample(16)
    torch.manual_seed(4)
    c = agent.critic_loss(obs, actions, rewards, next_obs, dones, 0.3)
    td, huber = critic_loss_by_hand(agent, obs, actions, rewards, next_obs, dones, 0.3, seed=4)
    torch.testing.assert_close(c.td.detach(), td, rtol=1e-6, atol=1e-7)
    assert c.loss.item() == pytest.approx(huber.item(), rel=1e-6)
    assert (td < 1).any() and (td >= 1).any()  # both branches of the Huber loss
    with torch.no_grad():  # the current encoder would give another loss
        zs = agent.encoder.zs(obs)
        qs = agent.qf(obs, actions, agent.encoder.zsa(zs, actions), zs)
    assert not torch.allclose(qs, c.qs.detach(), atol=1e-4)


def test_update_sets_the_batchs_lap_priorities_from_its_td():
    rb = random_buffer()
    agent = tiny_agent(rb)
    for _ in range(3):  # priorities away from 1
        agent.update(rb.sample(16), 0.0)
    idx = torch.arange(20, 36)  # 16 distinct rows
    batch = (rb.obs[idx], rb.actions[idx], rb.rewards[idx], rb.next_obs[idx], rb.dones[idx], idx)
    td, _ = critic_loss_by_hand(agent, *batch[:5], 0.2, seed=6)
    others = rb.priority.clone()
    max_before = rb.max_priority.clone()
    torch.manual_seed(6)  # the same target noise: the encoder step before the critic's draws nothing
    agent.update(batch, 0.2)
    expected = td.max(dim=0).values.clamp(min=1.0).pow(0.4).view(-1)
    torch.testing.assert_close(rb.priority[idx], expected, rtol=1e-6, atol=1e-7)
    assert (expected > 1).any()
    rest = torch.ones(len(others), dtype=torch.bool)
    rest[idx] = False
    assert torch.equal(rb.priority[rest], others[rest])
    assert rb.max_priority.item() == max(max_before.item(), expected.max().item())


def test_actor_steps_every_policy_frequency_updates_only():
    rb = random_buffer()
    agent = tiny_agent(rb, policy_frequency=3)
    for k in range(1, 7):
        actor, critic, encoder = snapshot(agent.actor), snapshot(agent.qf), snapshot(agent.encoder)
        metrics = agent.update(rb.sample(16), 0.0)
        assert not same(snapshot(agent.qf), critic) and not same(snapshot(agent.encoder), encoder), k
        assert same(snapshot(agent.actor), actor) == (k % 3 != 0), k
        assert ("losses/actor_loss" in metrics) == (k % 3 == 0), k


def test_critic_and_actor_layers_by_hand():
    """Critic head i: Linear(s, a) -> AvgL1Norm, concat [that, zsa, zs], ELU, Linear, ELU, Linear.
    Actor: Linear(s) -> AvgL1Norm, concat [that, zs], ReLU, Linear, ReLU, Linear, tanh."""
    torch.manual_seed(0)
    critic, actor = td7_sqt.Critic(5, 2, 8, 16), td7_sqt.Actor(5, 2, 8, 16)
    obs, actions, zsa, zs = torch.randn(6, 5), torch.rand(6, 2) * 2 - 1, torch.randn(6, 8), torch.randn(6, 8)

    def layer(lin, *parts, i=None):
        weights = [w if i is None else w[i] for w in lin.weights]
        return torch.cat(parts, -1) @ torch.cat(weights, 0) + (lin.bias if i is None else lin.bias[i])

    def norm(x):
        return x / x.abs().mean(-1, keepdim=True)

    with torch.no_grad():
        qs = critic(obs, actions, zsa, zs)
        for i in range(2):
            h = F.elu(layer(critic.q1, norm(layer(critic.q0, obs, actions, i=i)), zsa, zs, i=i))
            q = layer(critic.q3, F.elu(layer(critic.q2, h, i=i)), i=i)
            torch.testing.assert_close(qs[i], q, rtol=1e-5, atol=1e-6)
        h = F.relu(layer(actor.l1, norm(obs @ actor.l0.weight.T + actor.l0.bias), zs))
        h = F.relu(h @ actor.l2.weight.T + actor.l2.bias)
        torch.testing.assert_close(
            actor(obs, zs), torch.tanh(h @ actor.l3.weight.T + actor.l3.bias), rtol=1e-5, atol=1e-6
        )


# --- the policy's maps, the offline buffer, exploration ----------------------------------------
def test_policy_maps_raw_states_in_and_actions_out_to_the_bounds():
    """Policy.act: (raw - mean) / std in, the actor's [-1, 1] action times (high - low) / 2 plus
    (high + low) / 2 out."""
    torch.manual_seed(0)
    enc, actor = td7_sqt.Encoder(3, 2, 8, 16), td7_sqt.Actor(3, 2, 8, 16)
    policy = td7_sqt.Policy(enc, actor, 3, np.array([-1.0, -2.0]), np.array([1.0, 3.0]))
    with torch.no_grad():
        policy.obs_mean.copy_(torch.tensor([1.0, -2.0, 0.5]))
        policy.obs_std.copy_(torch.tensor([2.0, 0.5, 4.0]))
        raw = torch.randn(6, 3) * 3
        s = (raw - policy.obs_mean) / policy.obs_std
        a = actor(s, enc.zs(s))
        assert a.abs().max() <= 1
        expected = a * torch.tensor([1.0, 2.5]) + torch.tensor([0.0, 0.5])
        torch.testing.assert_close(policy.act(raw), expected, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(policy(s), a, rtol=0, atol=0)


def test_offline_buffer_starts_every_priority_at_one():
    n = 40
    rng = np.random.default_rng(0)
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    data = common.OfflineDataset(f32(n, 3), f32(n, 2), f32(n), f32(n, 3), (rng.random(n) < 0.1).astype(np.float32),
                                 source="test")  # fmt: skip
    rb = td7_sqt.LAPBuffer(3, 2, n, torch.device("cpu"))
    actions = data.actions * 0.5
    rb.fill(data, actions)
    assert torch.equal(rb.priority, torch.ones(n)) and rb.tree.levels[0].item() == n
    assert torch.equal(rb.actions, torch.from_numpy(actions)) and torch.equal(
        rb.obs, torch.from_numpy(data.observations)
    )
    assert torch.equal(rb.dones[:, 0], torch.from_numpy(data.terminals))


# No actor step and no encoder copy happen in this run (policy_frequency and target_update_rate
# above its updates): the saved policy is the one that acted. Policy checkpoints on (the default).
RECORDING = dict(hidden_dim=16, zs_dim=8, policy_frequency=100, target_update_rate=1000, exploration_noise=0.8)
SCALE, BIAS = np.array([1.0, 2.5]), np.array([0.0, 0.5])  # RecordingBox's bounds
SCALE_T, BIAS_T = torch.tensor([1.0, 2.5]), torch.tensor([0.0, 0.5])


def test_exploration_noise_in_the_agents_action_space_then_mapped_to_the_bounds(recording_run):
    """On RecordingBox (actions [-1, 1] x [-2, 3], episodes of 5): once the policy acts (from the
    first episode end at or after learning_starts, step 10), each action the env gets is clip(pi(s)
    + N(0, exploration_noise), -1, 1) * (high - low) / 2 + (high + low) / 2, the noise from
    default_rng(seed), and the buffer keeps the [-1, 1] action; random actions are mapped back to
    [-1, 1] for the buffer. Training runs in bursts at episode ends, one update per step played
    since the last burst: 5 at step 14's end and 5 at step 19's."""
    result, steps, _ = recording_run("td7_sqt", **RECORDING)
    assert len(steps) == 20
    first = next(t for t, (_, _, end) in enumerate(steps) if end and t >= 8) + 1
    assert first == 10
    ckpt = torch.load(result["run_dir"] / "model.pt", weights_only=False)
    assert ckpt["training_steps"] == 10
    policy = td7_sqt.load_actor(result["run_dir"] / "model.pt")
    rng = np.random.default_rng(3)
    stored = saved_buffer(result["run_dir"])["actions"].numpy()
    clipped = 0
    for t, (obs, env_action, _) in enumerate(steps):
        if t < first:  # random: inside the bounds, kept in [-1, 1]
            np.testing.assert_allclose(stored[t], (env_action - BIAS) / SCALE, rtol=0, atol=1e-6)
            continue
        with torch.no_grad():
            s = (torch.as_tensor(obs) - policy.obs_mean) / policy.obs_std
            mean = policy(s[None])[0].numpy()
        unclipped = mean + rng.normal(0.0, 0.8, size=2)
        action = unclipped.clip(-1.0, 1.0)
        np.testing.assert_allclose(env_action, action * SCALE + BIAS, rtol=0, atol=1e-6)
        np.testing.assert_allclose(stored[t], action, rtol=0, atol=1e-6)
        clipped += int((np.abs(unclipped) > 1).any())
    assert 0 < clipped < 10


@pytest.mark.parametrize("learning_starts, first", [(9, 10), (10, 15)])
def test_the_policy_acts_from_the_first_episode_end_at_or_after_learning_starts(recording_run, learning_starts,
                                                                                first):  # fmt: skip
    """Episodes of 5 steps end at steps 4, 9, 14, 19 (counted from 0): with learning_starts 9 the end at
    step 9 is the first at or after it, with 10 the end at step 14; until then every action is the env's
    action space's sample (seeded with the run's seed), from the next step the policy's. Training then
    runs a burst at each later episode end, one update per step played: 20 - first updates in all."""
    result, steps, _ = recording_run("td7_sqt", **RECORDING, learning_starts=learning_starts)
    space = gym.spaces.Box(sqt_test_envs.RecordingBox.LOW.astype(np.float32),
                           sqt_test_envs.RecordingBox.HIGH.astype(np.float32))  # fmt: skip
    space.seed(3)
    samples = [space.sample().astype(np.float64) for _ in range(20)]
    assert all(np.array_equal(steps[t][1], samples[t]) for t in range(first))
    assert not np.array_equal(steps[first][1], samples[first])
    assert torch.load(result["run_dir"] / "model.pt", weights_only=False)["training_steps"] == 20 - first


# Policy checkpoints on, and a policy that changes with every update (an actor step each update, the
# fixed encoder copied every 2): what the checkpoint holds is visible.
CHANGING = dict(hidden_dim=16, zs_dim=8, policy_frequency=1, target_update_rate=2)


def policy_state(ckpt: dict) -> dict:
    """model.pt's actor and fixed encoder, under the names of a Policy's state dict."""
    return {**{f"actor.{k}": v for k, v in ckpt["actor"].items()},
            **{f"encoder.{k}": v for k, v in ckpt["fixed_encoder"].items()}}  # fmt: skip


def test_the_checkpoint_is_the_policy_of_the_last_assessment_that_held(recording_run):
    """RecordingBox's returns are all 0: each assessment (one episode) ties the checkpoint's minimum
    return, which keeps the assessed policy (TD7 ends an assessment early only below it). So the
    20-step run's checkpoint, which model.pt saves and the evaluation acts with, is the policy as it
    was at step 19's episode end, before its burst: the final policy of the same run stopped at 15
    steps (bursts at the ends of steps 14 and 19, 5 updates each)."""
    result, _, _ = recording_run("td7_sqt", **CHANGING)
    shorter, _, _ = recording_run("td7_sqt", **CHANGING, total_timesteps=15)
    ckpt = torch.load(result["run_dir"] / "model.pt", weights_only=False)
    at_15 = torch.load(shorter["run_dir"] / "model.pt", weights_only=False)
    assert (ckpt["training_steps"], at_15["training_steps"]) == (10, 5)
    expected = policy_state(at_15)
    assert all(torch.equal(ckpt["policy"][k], v) for k, v in expected.items())
    assert not all(torch.equal(policy_state(ckpt)[k], v) for k, v in expected.items())  # the last burst moved it


def test_without_checkpoints_the_policy_trains_every_step_and_is_evaluated_and_saved(recording_run):
    """--no-use-checkpoints: one update per environment step from the step after the first episode end
    at or after learning_starts (steps 10-19: 10 updates), and the evaluated and saved policy is the
    current actor with the fixed encoder, not the (never updated) checkpoint."""
    result, _, eval_steps = recording_run("td7_sqt", **CHANGING, use_checkpoints=False)
    ckpt = torch.load(result["run_dir"] / "model.pt", weights_only=False)
    assert ckpt["training_steps"] == 10
    assert all(torch.equal(ckpt["policy"][k], v) for k, v in policy_state(ckpt).items())
    policy = td7_sqt.load_actor(result["run_dir"] / "model.pt")
    with torch.no_grad():
        for obs, action, _ in eval_steps[5:]:  # the evaluation at step 20
            np.testing.assert_allclose(action, policy.act(torch.as_tensor(obs)).numpy(), rtol=0, atol=1e-6)


def test_each_checkpoint_is_charted_with_its_minimum_return_at_its_episodes_end(recording_run):
    """charts/checkpoint_return: each time an assessed policy becomes the checkpoint, its minimum return (all
    of RecordingBox's are 0), at the step its assessment's episode ended: steps 15 and 20 (ends of 14, 19)."""
    result, _, _ = recording_run("td7_sqt", **RECORDING)
    assert read_scalars(result["run_dir"])["charts/checkpoint_return"] == {15: 0.0, 20: 0.0}


def test_longer_assessments_start_from_the_burst_that_passes_steps_before_checkpointing(recording_run):
    """The switch to max_eps_when_checkpointing (20) episodes per assessment counts training steps, not
    environment steps: with steps_before_checkpointing 3 the first burst (training steps 0 -> 5, at step
    14's end) passes it, so step 19's episode is the first of 20 and no burst follows: 5 updates in all."""
    result, _, _ = recording_run("td7_sqt", **RECORDING, steps_before_checkpointing=3)
    assert torch.load(result["run_dir"] / "model.pt", weights_only=False)["training_steps"] == 5
    loop = torch.load(result["run_dir"] / "checkpoint.pt", weights_only=False)["loop"]
    assert (loop["checkpointer"]["max_eps_before_update"], loop["checkpointer"]["eps_since_update"]) == (20, 1)


def test_a_runs_checkpoint_schedule_takes_its_three_flags(in_tmp, monkeypatch):
    """--max-eps-when-checkpointing, --steps-before-checkpointing and --reset-weight reach the run's
    Checkpointer, whose defaults (20, 750,000, 0.9) they would otherwise silently be."""
    made = []

    class Recording(td7_sqt.Checkpointer):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(td7_sqt, "Checkpointer", Recording)
    flags = dict(max_eps_when_checkpointing=3, steps_before_checkpointing=7, reset_weight=0.5)
    tiny = dict(
        total_timesteps=2, learning_starts=1, hidden_dim=16, zs_dim=8, batch_size=4, eval_freq=2, eval_episodes=1
    )
    td7_sqt.train(td7_sqt.Args(env_id="sqt_test_envs:RecordingBox-v0", **tiny, **flags))
    (ckpt,) = made
    assert (ckpt.max_eps_when_checkpointing, ckpt.steps_before_checkpointing, ckpt.reset_weight) == (3, 7, 0.5)


def test_evaluation_acts_with_the_checkpoint_and_its_q_estimate_is_the_critics_mean(recording_run):
    """The evaluation's actions are the checkpoint policy's, mapped to the bounds, without noise;
    the last evaluation's Q estimate is the mean over its 5 states of the mean of both heads at
    (s, pi_checkpoint(s)) on the fixed encoder's zs and zsa, with the critic the run ended with."""
    result, _, eval_steps = recording_run("td7_sqt", **RECORDING)
    assert len(eval_steps) == 10
    ckpt = torch.load(result["run_dir"] / "model.pt", weights_only=False)
    assert all(torch.equal(ckpt["policy"][k], v) for k, v in ckpt["checkpoint"].items())
    policy = td7_sqt.load_actor(result["run_dir"] / "model.pt")
    critic, fixed = td7_sqt.Critic(3, 2, 8, 16), td7_sqt.Encoder(3, 2, 8, 16)
    critic.load_state_dict(ckpt["qf"])
    fixed.load_state_dict(ckpt["fixed_encoder"])
    states = torch.as_tensor(np.array([obs for obs, _, _ in eval_steps[5:]]))
    with torch.no_grad():
        for obs, action, _ in eval_steps:
            np.testing.assert_allclose(action, policy.act(torch.as_tensor(obs)[None])[0].numpy(), rtol=0, atol=1e-6)
        a = policy(states)
        zs = fixed.zs(states)
        q = critic(states, a, fixed.zsa(zs, a), zs).mean(dim=0).mean().item()
    last = result["evaluations"][-1]
    assert (last["step"], last["bias_states"], last["mc_return"]) == (20, 5, 0.0)
    assert last["q_estimate"] == pytest.approx(q, rel=1e-5, abs=1e-7)


def test_offline_evaluation_and_q_estimate_normalize_the_raw_states(offline_recording_run, box_hdf5):
    """Offline with --normalize-states (no policy checkpoints offline): the last evaluation acts with
    the current actor and fixed encoder at (s - mean) / std (mean and std + 1e-3 of the dataset's
    states), mapped to the bounds, on the raw states the env gives; its Q estimate is the mean of both
    heads at ((s - mean) / std, that [-1, 1] action) on the fixed encoder's zs and zsa."""
    result, eval_steps = offline_recording_run("td7_sqt", hidden_dim=16, zs_dim=8)
    ckpt = torch.load(result["run_dir"] / "model.pt", weights_only=False)
    actor, critic, fixed = td7_sqt.Actor(3, 2, 8, 16), td7_sqt.Critic(3, 2, 8, 16), td7_sqt.Encoder(3, 2, 8, 16)
    for module, key in ((actor, "actor"), (critic, "qf"), (fixed, "fixed_encoder")):
        module.load_state_dict(ckpt[key])
    policy = td7_sqt.load_actor(result["run_dir"] / "model.pt")
    s, played = last_evaluation_normalized(policy, eval_steps, box_hdf5[0])
    with torch.no_grad():
        zs = fixed.zs(s)
        a = actor(s, zs)
        np.testing.assert_allclose(played, (a * SCALE_T + BIAS_T).numpy(), rtol=0, atol=1e-6)
        q = critic(s, a, fixed.zsa(zs, a), zs).mean(dim=0).mean().item()
    last = result["evaluations"][-1]
    assert (last["step"], last["bias_states"]) == (10, 5)
    assert last["q_estimate"] == pytest.approx(q, rel=1e-5, abs=1e-7)


def test_offline_td7_makes_one_training_step_per_step(offline_recording_run):
    """Offline --total-timesteps counts gradient steps (as --t-switch does): the 10-step run trained 10 times,
    one TD7 update a step, never in bursts (no policy checkpoints offline)."""
    result, _ = offline_recording_run("td7_sqt", hidden_dim=16, zs_dim=8)
    assert torch.load(result["run_dir"] / "model.pt", weights_only=False)["training_steps"] == 10


def test_offline_actions_are_mapped_to_the_agents_action_space(in_tmp, monkeypatch, box_hdf5):
    """Offline on RecordingBox's bounds ([-1, 1] x [-2, 3]; D4RL's Hopper, HalfCheetah, Walker2d
    and Ant are [-1, 1], Minari's Humanoid is [-0.4, 0.4]): the buffer is filled with the dataset's
    actions minus (high + low) / 2, over (high - low) / 2."""
    path, episode = box_hdf5
    filled = []
    fill = td7_sqt.LAPBuffer.fill

    def recording_fill(rb, data, actions):
        filled.append(actions.copy())
        return fill(rb, data, actions)

    monkeypatch.setattr(td7_sqt.LAPBuffer, "fill", recording_fill)
    td7_sqt.train(td7_sqt.Args(offline=True, dataset=str(path), env_id="sqt_test_envs:RecordingBox-v0",
                               total_timesteps=4, eval_freq=4, eval_episodes=1, batch_size=4, hidden_dim=16,
                               zs_dim=8))  # fmt: skip
    (actions,) = filled
    kept = episode["actions"][:-1]  # qlearning_dataset's rows: the file's last goes
    np.testing.assert_allclose(actions, (kept - [0.0, 0.5]) / [1.0, 2.5], rtol=1e-6)
    assert actions.dtype == np.float32 and np.abs(actions).max() <= 1


# --- checkpoints -----------------------------------------------------------------------------
def test_checkpoint_schedule_on_scripted_returns():
    ckpt = td7_sqt.Checkpointer(max_eps_when_checkpointing=3, steps_before_checkpointing=1000, reset_weight=0.9)
    # First assessed episode: nothing to beat, one episode suffices: save, train its 50 steps.
    assert ckpt.end_episode(50, 10.0, training_steps=0) == (True, 50)
    assert ckpt.best_min_return == 10.0
    # Below the checkpoint's 10: stop, keep the checkpoint, train 30.
    assert ckpt.end_episode(30, 5.0, training_steps=50) == (False, 30)
    assert ckpt.best_min_return == 10.0
    assert ckpt.end_episode(40, 12.0, training_steps=80) == (True, 40)
    # This burst (120 -> 1070) passes 1,000 training steps: 20 assessment episodes (here 3) from now,
    # and the bar drops to 0.9 of the checkpoint's minimum: 20 * 0.9 = 18.
    assert ckpt.end_episode(950, 20.0, training_steps=120) == (True, 950)
    assert ckpt.best_min_return == pytest.approx(18.0)
    assert ckpt.max_eps_before_update == 3
    # Three episodes per assessment now; no training until it ends.
    assert ckpt.end_episode(10, 19.0, training_steps=1070) == (False, 0)
    assert ckpt.end_episode(12, 25.0, training_steps=1070) == (False, 0)
    assert ckpt.end_episode(14, 18.5, training_steps=1070) == (True, 36)  # min 18.5 >= 18: saved
    assert ckpt.best_min_return == 18.5
    # Early stop on the second episode: both episodes' steps are trained.
    assert ckpt.end_episode(10, 30.0, training_steps=1106) == (False, 0)
    assert ckpt.end_episode(7, 17.0, training_steps=1106) == (False, 17)
    assert ckpt.best_min_return == 18.5
    assert ckpt.end_episode(5, 40.0, training_steps=1123) == (False, 0)  # a fresh assessment


def test_the_first_assessed_policy_becomes_the_checkpoint_whatever_its_return():
    """Before any checkpoint there is no minimum to beat (-inf): the first assessment saves its policy even
    with a negative return (a fresh bar of 0 would keep the untrained initial policy instead)."""
    ckpt = td7_sqt.Checkpointer()
    assert ckpt.end_episode(5, -100.0, training_steps=0) == (True, 5)
    assert ckpt.best_min_return == -100.0


def test_the_loop_state_brings_back_whether_the_policy_acts_the_burst_and_the_checkpointer():
    """Training's part of checkpoint.pt: a run resumed before its policy acts goes on with random actions,
    the rest of a cut burst and its alpha come back, and so do the Checkpointer's counters."""
    run = types.SimpleNamespace(args=types.SimpleNamespace(offline=False))
    saved = td7_sqt.Training(None, run, td7_sqt.Checkpointer())
    saved.left, saved.alpha = 7, 0.25
    saved.checkpointer.end_episode(5, 3.0, training_steps=0)
    state = copy.deepcopy(saved.state_dict())
    resumed = td7_sqt.Training(None, run, td7_sqt.Checkpointer())
    resumed.allow_train = True
    resumed.load_state_dict(state)
    assert (resumed.allow_train, resumed.left, resumed.alpha) == (False, 7, 0.25)
    assert resumed.checkpointer.state_dict() == saved.checkpointer.state_dict()
    assert resumed.checkpointer.best_min_return == 3.0


def test_checkpoint_switch_happens_at_the_exact_training_step():
    # TD7 checks `training_steps == 750k` before each update of a burst: a burst that ends at 750k
    # does not switch, the next one (starting at 750k) does.
    ckpt = td7_sqt.Checkpointer(max_eps_when_checkpointing=20, steps_before_checkpointing=100, reset_weight=0.5)
    assert ckpt.end_episode(100, 8.0, training_steps=0) == (True, 100)
    assert (ckpt.max_eps_before_update, ckpt.best_min_return) == (1, 8.0)
    assert ckpt.end_episode(5, 10.0, training_steps=100) == (True, 5)
    assert (ckpt.max_eps_before_update, ckpt.best_min_return) == (20, 5.0)


def test_checkpoint_saves_actor_and_fixed_encoder():
    rb = random_buffer()
    agent = tiny_agent(rb)
    for _ in range(260):
        agent.update(rb.sample(16), 0.0)
    assert not same(snapshot(agent.checkpoint.actor), snapshot(agent.actor))
    td7_sqt.hard_update(agent.checkpoint, agent.policy)  # what train() does when a policy is kept
    assert same(snapshot(agent.checkpoint.actor), snapshot(agent.actor))
    assert same(snapshot(agent.checkpoint.encoder), snapshot(agent.fixed_encoder))  # not the current one
    assert not same(snapshot(agent.checkpoint.encoder), snapshot(agent.encoder))


# --- the SQT target --------------------------------------------------------------------------
def td7_target_by_hand(agent: td7_sqt.TD7, rewards, next_obs, dones):
    """TD7's target (eq. 7) written out: fixed target encoder, smoothing noise 0.2 clipped to 0.5 in
    [-1, 1] space, min of the two target heads clipped to the value bounds."""
    with torch.no_grad():
        enc = agent.fixed_encoder_target
        zs = enc.zs(next_obs)
        noise = (torch.randn(len(next_obs), 2) * 0.2).clamp(-0.5, 0.5)
        a2 = (agent.actor_target(next_obs, zs) + noise).clamp(-1.0, 1.0)
        q = agent.qf_target(next_obs, a2, enc.zsa(zs, a2), zs)
        clipped = torch.min(q[0], q[1]).clamp(agent.value_min, agent.value_max)
        return rewards + (1 - dones) * 0.99 * clipped, q


@pytest.fixture
def agent_with_wide_bounds():
    rb = random_buffer()
    agent = tiny_agent(rb, sqt_form="eq11")
    agent.value_min, agent.value_max = torch.tensor(-0.05), torch.tensor(0.05)  # clips some, not all
    _, _, rewards, next_obs, dones, _ = rb.sample(16)
    return agent, rewards, next_obs, dones


def target_and_hand(batch, step: int, seed: int):
    """The agent's target at env `step` (alpha 0.7, t_switch 1000) and the hand-written TD7
    target (no penalty) with the same smoothing noise."""
    agent, rewards, next_obs, dones = batch
    alpha = td7_sqt.sqt_coefficient(step=step, alpha=0.7, t_switch=1000, ramp_steps=0)
    torch.manual_seed(seed)
    y, std = agent.target(rewards, next_obs, dones, alpha)
    torch.manual_seed(seed)
    return (y, std, *td7_target_by_hand(agent, rewards, next_obs, dones))


def test_target_below_t_switch_is_td7_exactly(agent_with_wide_bounds):
    y, _, expected, q = target_and_hand(agent_with_wide_bounds, step=999, seed=1)
    assert torch.equal(y, expected)
    qmin = torch.min(q[0], q[1])
    assert (qmin < -0.05).any() or (qmin > 0.05).any()  # the clip is exercised


def test_target_from_t_switch_subtracts_exactly_the_penalty(agent_with_wide_bounds):
    y1, std1, base, q = target_and_hand(agent_with_wide_bounds, step=1000, seed=2)
    # One scalar for the batch, after the clip, not multiplied by gamma or (1 - done): eq. 11 (--sqt-form eq11).
    assert torch.equal(y1, base - 0.7 * std1)
    assert std1.item() == pytest.approx(((q[0] - q[1]).abs() / math.sqrt(2)).mean().item(), rel=1e-5)
    assert std1.item() > 0


def test_target_reads_only_the_target_networks_and_the_fixed_target_encoder():
    """Moving the online actor, critic, encoder and fixed encoder leaves the target as it was, bit
    for bit; moving the target actor, the target critic or the fixed target encoder changes it."""
    rb = random_buffer()
    agent = tiny_agent(rb)
    agent.value_min, agent.value_max = torch.tensor(-100.0), torch.tensor(100.0)  # TD7's [0, 0] would hide Q'
    _, _, rewards, next_obs, dones, _ = rb.sample(16)

    def target() -> torch.Tensor:
        torch.manual_seed(5)
        return agent.target(rewards, next_obs, dones, 0.3)[0]

    def perturb(module: torch.nn.Module) -> None:
        with torch.no_grad():
            for p in module.parameters():
                p.add_(0.2 * torch.randn_like(p))

    y = target()
    for module in (agent.actor, agent.qf, agent.encoder, agent.fixed_encoder):
        perturb(module)
    assert torch.equal(target(), y)
    for module in (agent.actor_target, agent.qf_target, agent.fixed_encoder_target):
        perturb(module)
        moved = target()
        assert not torch.allclose(moved, y, atol=1e-5)
        y = moved


# --- PartsLinear ---------------------------------------------------------------------------
def test_parts_linear_equals_one_linear_on_the_concatenation():
    torch.manual_seed(0)
    layer = td7_sqt.PartsLinear((5, 3), 4)
    x, y = torch.randn(6, 5), torch.randn(6, 3)
    w = torch.cat(list(layer.weights), 0)  # (8, 4)
    assert torch.allclose(layer(x, y), torch.cat([x, y], 1) @ w + layer.bias, atol=1e-6)
    assert torch.allclose(layer(y, partial=layer(x)), layer(x, y), atol=1e-6)
    heads = td7_sqt.PartsLinear((5, 3), 4, num_q=2)
    out = heads(x, y)
    assert out.shape == (2, 6, 4)
    for i in range(2):
        wi = torch.cat([p[i] for p in heads.weights], 0)
        assert torch.allclose(out[i], torch.cat([x, y], 1) @ wi + heads.bias[i], atol=1e-6)
    assert max(p.abs().max().item() for p in heads.weights) <= 8**-0.5  # nn.Linear(8, 4)'s bound


# --- runs ------------------------------------------------------------------------------------
@pytest.mark.xdist_group("td7_sqt")  # on the worker that trains TD7's smoke run for test_contract.py, not again
def test_smoke_run_evaluates_the_checkpoint_and_leaves_the_zero_bounds(smoke_run):
    """What TD7's smoke run (test_contract.py checks its outputs) shows beyond the contract."""
    run_dir = smoke_run("td7_sqt")["run_dir"]
    ckpt = torch.load(run_dir / "model.pt", weights_only=False)
    # The saved policy is the checkpoint, TD7's evaluated policy.
    assert all(torch.equal(ckpt["policy"][k], v) for k, v in ckpt["checkpoint"].items())
    scalars = read_scalars(run_dir)
    assert scalars["charts/value_max"][1200] > scalars["charts/value_min"][1200]  # bounds left [0, 0]


def test_online_run_without_checkpoints(in_tmp, capsys):
    td7_sqt.main(["--total-timesteps", "600", "--learning-starts", "300", "--t-switch", "500",
                  "--eval-freq", "300", "--eval-episodes", "1", "--no-use-checkpoints", "--hidden-dim", "16",
                  "--zs-dim", "16", "--batch-size", "16"])  # fmt: skip
    (run_dir,) = Path("runs").iterdir()
    scalars = read_scalars(run_dir)
    assert "charts/checkpoint_return" not in scalars
    assert math.isfinite(scalars["losses/qf_loss"][600])
    assert [int(r["step"]) for r in read_csv(run_dir / "evaluations.csv")] == [0, 300, 600]


# --- bad input only TD7 takes ----------------------------------------------------------------
def test_bad_target_update_rate(in_tmp, capsys):
    assert_cli_error(td7_sqt.main, ["--target-update-rate", "0"], capsys, "--target-update-rate must be >= 1, got 0")


def test_avg_l1_norm_floor_is_1e_minus_8():
    """TD7's AvgL1Norm floors the mean |x| at 1e-8 exactly: a row whose mean |x| is 2e-3 is divided
    by it; one whose mean |x| is 2e-9 is divided by 1e-8."""
    x = torch.tensor([[1e-3, -3e-3], [1e-9, -3e-9]], dtype=torch.float64)
    out = td7_sqt.avg_l1_norm(x)
    assert torch.allclose(out[0], torch.tensor([0.5, -1.5], dtype=torch.float64), rtol=1e-12, atol=0)
    assert torch.allclose(out[1], torch.tensor([0.1, -0.3], dtype=torch.float64), rtol=1e-12, atol=0)


@pytest.mark.parametrize("branching", [2, 128])
def test_sum_tree_find_takes_the_leaf_whose_prefix_is_the_mass(branching):
    """find(mass) is the leaf i with prefix(i) <= mass < prefix(i) + p_i, boundaries included: a mass
    equal to a prefix sum belongs to the leaf that starts there, and a leaf of priority 0 is never hit."""
    tree = td7_sqt.SumTree(6, torch.device("cpu"), branching=branching)
    tree.update(torch.arange(6), torch.tensor([1.0, 2.0, 0.0, 3.0, 4.0, 0.5]))  # prefixes 0, 1, 3, 3, 6, 10
    mass = torch.tensor([0.0, 0.5, 1.0, 2.999, 3.0, 5.0, 6.0, 9.0, 10.0, 10.25])
    assert tree.find(mass).tolist() == [0, 0, 1, 1, 3, 3, 4, 4, 5, 5]


def tiny_td7(**overrides) -> td7_sqt.TD7:
    torch.manual_seed(0)
    rb = td7_sqt.LAPBuffer(5, 2, 64, torch.device("cpu"))
    args = td7_sqt.Args(hidden_dim=16, zs_dim=8, batch_size=16, **overrides)
    return td7_sqt.TD7(5, 2, -np.ones(2), np.ones(2), rb, args, torch.device("cpu"))


def test_td7_target_clips_the_smoothed_action_to_minus_one_one():
    """TD7's a' = clip(pi'(s', zs') + noise, -1, 1): with the target actor saturated at (1, -1), about
    half the noise points outside, and the target critic must see the clipped action."""
    agent = tiny_td7()
    agent.value_min.fill_(-1e9)  # a value clip that never binds: only the action clip is under test
    agent.value_max.fill_(1e9)
    with torch.no_grad():
        agent.actor_target.l3.weight.zero_()
        agent.actor_target.l3.bias.copy_(torch.tensor([20.0, -20.0]))
    rewards, next_obs, dones = torch.zeros(64, 1), torch.randn(64, 5), torch.zeros(64, 1)
    torch.manual_seed(1)
    y, _ = agent.target(rewards, next_obs, dones, 0.0)
    torch.manual_seed(1)
    raw = torch.tensor([1.0, -1.0]) + (torch.randn(64, 2) * 0.2).clamp(-0.5, 0.5)
    clipped = raw.clamp(-1.0, 1.0)
    assert (raw != clipped).any(dim=1).float().mean() > 0.5

    def q_min(a):
        with torch.no_grad():
            enc = agent.fixed_encoder_target
            zs = enc.zs(next_obs)
            return agent.qf_target(next_obs, a, enc.zsa(zs, a), zs).min(dim=0).values

    assert torch.equal(y, 0.99 * q_min(clipped))
    assert not torch.allclose(y, 0.99 * q_min(raw), atol=1e-5)


def test_td7_offline_actor_loss_gradient_has_no_gradient_through_mean_abs_q():
    """Offline TD7's actor loss -mean Q + bc_alpha * mean|Q| * MSE(pi(s), a) with mean|Q| detached:
    its gradient is that of the same loss with mean|Q| a float, and differs from the undetached one."""
    agent = tiny_td7(offline=True, dataset="unused")
    torch.manual_seed(3)
    obs, actions = torch.randn(16, 5), torch.rand(16, 2) * 2 - 1
    with torch.no_grad():
        zs = agent.fixed_encoder.zs(obs)
        zs_term = agent.fixed_encoder.zsa1(zs)

    def grads(loss):
        return torch.autograd.grad(loss, list(agent.actor.parameters()), retain_graph=True)

    loss = agent.actor_loss(obs, actions, zs, zs_term)
    pi = agent.actor(obs, zs)
    q = agent.qf(obs, pi, agent.fixed_encoder.zsa(zs, pi), zs)
    mse = ((pi - actions) ** 2).mean()
    detached = -q.mean() + 0.1 * q.abs().mean().item() * mse
    undetached = -q.mean() + 0.1 * q.abs().mean() * mse
    assert loss.item() == pytest.approx(detached.item(), rel=1e-6)
    got, want, wrong = grads(loss), grads(detached), grads(undetached)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-8)
    assert any(not torch.allclose(g, x, rtol=1e-3, atol=1e-6) for g, x in zip(got, wrong, strict=True))


def test_td7_state_dict_round_trips_each_value_clip_bound():
    """The value clip's four bounds (in use and running) come back from a checkpoint each in its
    place: the running ones set the next [lo, hi] at the next 250-step refresh after a resume."""
    a = tiny_td7()
    for tensor, value in zip(
        (a.value_min, a.value_max, a.running_min, a.running_max), (-1.0, 2.0, -3.0, 4.0), strict=True
    ):
        tensor.fill_(value)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = tiny_td7()
    b.load_state_dict(torch.load(buf, weights_only=False))
    assert [b.value_min.item(), b.value_max.item(), b.running_min.item(), b.running_max.item()] == [-1, 2, -3, 4]


def test_td7_offline_buffer_checkpoint_holds_only_priorities_and_resumes_them():
    """An offline LAP buffer's checkpoint holds its priorities, tree and max priority but not the
    dataset's transitions (read again from the dataset on resume); loaded into a buffer filled from
    the same data it gives back the priorities and the transitions exactly."""
    rng = np.random.default_rng(0)
    n = 40
    data = common.OfflineDataset(
        observations=rng.normal(size=(n, 5)).astype(np.float32),
        actions=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        next_observations=rng.normal(size=(n, 5)).astype(np.float32),
        terminals=(rng.random(n) < 0.1).astype(np.float32),
        source="test",
    )
    rb = td7_sqt.LAPBuffer(5, 2, n, torch.device("cpu"))
    rb.fill(data, data.actions)
    rb.update_priority(torch.tensor([3, 7]), torch.tensor([2.5, 4.0]))
    state = rb.state_dict()
    assert not set(td7_sqt.LAPBuffer.FIELDS) & set(state)
    again = td7_sqt.LAPBuffer(5, 2, n, torch.device("cpu"))
    again.fill(data, data.actions)
    again.load_state_dict(state)
    assert torch.equal(again.priority, rb.priority) and again.max_priority.item() == 4.0
    assert all(torch.equal(getattr(again, name), getattr(rb, name)) for name in td7_sqt.LAPBuffer.FIELDS)


def test_lap_buffer_is_a_ring_that_overwrites_the_oldest_row_at_the_max_priority():
    """A full LAP buffer writes over its oldest transition, in a ring, each new one at the max priority."""
    rb = td7_sqt.LAPBuffer(1, 1, 3, torch.device("cpu"))
    rb.add([0.0], [0.0], 0.0, [0.0], False)
    rb.update_priority(torch.tensor([0]), torch.tensor([2.0]))  # max priority 2 from now on
    for i in range(1, 5):
        rb.add([float(i)], [0.0], float(i), [0.0], False)
    assert rb.obs.view(-1).tolist() == [3.0, 4.0, 2.0] and (rb.size, rb.ptr) == (3, 2)
    assert rb.priority.tolist() == [2.0, 2.0, 2.0] and rb.tree.levels[0].item() == 6.0


def test_lap_sample_keeps_a_draw_at_the_total_mass_on_the_last_stored_row(monkeypatch):
    """A draw at the top of the mass (what float32 round-off can give) belongs to the last stored
    transition, not to an empty leaf past it."""
    rb = td7_sqt.LAPBuffer(1, 1, 200, torch.device("cpu"))
    for i in range(5):
        rb.add([float(i + 1)], [0.0], 0.0, [0.0], False)
    rand = torch.rand
    monkeypatch.setattr(torch, "rand", lambda n, device=None: torch.ones(n, device=device))
    obs, *_, idx = rb.sample(3)
    monkeypatch.setattr(torch, "rand", rand)
    assert idx.tolist() == [4, 4, 4] and obs.view(-1).tolist() == [5.0, 5.0, 5.0]
