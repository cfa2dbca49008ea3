"""td3_sqt.py: TD3's target with SQT against hand computations, the critic loss, the actor loss and
TD3+BC's (lambda and the behavior-cloning term), the Polyak update and when in the policy delay it
moves the targets, the actor's action scaling and state normalization, the critic's members and
init, the exploration noise of a tiny run, and a learning check. What every script promises is in
test_contract.py; common.py's own parts (the paper's tables, D4RL scores, the offline loaders) are
in test_common.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sqt_test_envs
import torch
from conftest import last_evaluation_normalized

import td3_sqt


# --- the target ------------------------------------------------------------------------------
@pytest.fixture
def agent_and_batch():
    torch.manual_seed(0)
    obs_dim, act_dim, batch = 5, 2, 32
    low, high = np.array([-1.0, -2.0]), np.array([1.0, 3.0])  # asymmetric bounds on purpose
    agent = td3_sqt.TD3(obs_dim, act_dim, low, high, td3_sqt.Args(sqt_form="eq11"), torch.device("cpu"))
    rewards = torch.randn(batch, 1)
    next_obs = torch.randn(batch, obs_dim)
    dones = (torch.rand(batch, 1) < 0.3).float()
    return agent, rewards, next_obs, dones


def target_q_by_hand(agent: td3_sqt.TD3, next_obs: torch.Tensor) -> torch.Tensor:
    """Both target critics at TD3's smoothed next action, written out independently: noise
    0.2 * scale clipped to 0.5 * scale (scale = (high - low) / 2 = [1, 2.5]), then the bounds."""
    scale = torch.tensor([1.0, 2.5])
    noise = (torch.randn(len(next_obs), 2) * 0.2).clamp(-0.5, 0.5) * scale
    with torch.no_grad():
        a2 = (agent.actor_target(next_obs) + noise).clamp(torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 3.0]))
        return agent.qf_target(next_obs, a2)  # (2, B, 1)


def test_target_below_t_switch_is_td3_exactly(agent_and_batch):
    agent, rewards, next_obs, dones = agent_and_batch
    alpha = td3_sqt.sqt_coefficient(step=499, alpha=0.7, t_switch=500, ramp_steps=0)
    torch.manual_seed(1)
    y, _ = agent.target(rewards, next_obs, dones, alpha)
    torch.manual_seed(1)
    q = target_q_by_hand(agent, next_obs)
    assert torch.equal(y, rewards + (1 - dones) * 0.99 * torch.min(q[0], q[1]))


def test_target_from_t_switch_subtracts_exactly_the_penalty(agent_and_batch):
    agent, rewards, next_obs, dones = agent_and_batch
    torch.manual_seed(2)
    y0, std0 = agent.target(rewards, next_obs, dones, 0.0)
    alpha = td3_sqt.sqt_coefficient(step=500, alpha=0.7, t_switch=500, ramp_steps=0)
    torch.manual_seed(2)
    y1, std1 = agent.target(rewards, next_obs, dones, alpha)
    assert torch.equal(std0, std1) and std0.item() > 0
    # One scalar for the whole batch, not multiplied by gamma or (1 - done): eq. 11 (--sqt-form eq11).
    assert torch.equal(y1, y0 - 0.7 * std0)
    torch.manual_seed(2)
    q = target_q_by_hand(agent, next_obs)
    assert std0.item() == pytest.approx(((q[0] - q[1]).abs() / math.sqrt(2)).mean().item(), rel=1e-6)


def perturbed(*modules: torch.nn.Module) -> None:
    with torch.no_grad():
        for module in modules:
            for p in module.parameters():
                p.add_(0.2 * torch.randn_like(p))


def test_target_reads_only_the_target_networks(agent_and_batch):
    """Moving the online actor and critics leaves the target as it was, bit for bit; moving the
    target actor or the target critics changes it."""
    agent, rewards, next_obs, dones = agent_and_batch

    def target() -> torch.Tensor:
        torch.manual_seed(5)
        return agent.target(rewards, next_obs, dones, 0.3)[0]

    y = target()
    perturbed(agent.actor, agent.qf)
    assert torch.equal(target(), y)
    perturbed(agent.actor_target)
    y_actor = target()
    assert not torch.allclose(y_actor, y, atol=1e-4)
    perturbed(agent.qf_target)
    assert not torch.allclose(target(), y_actor, atol=1e-4)


def test_update_reports_penalty_and_delays_actor(agent_and_batch):
    agent, rewards, next_obs, dones = agent_and_batch
    obs, actions = torch.randn_like(next_obs), torch.rand(len(next_obs), 2) * 2 - 1
    batch = (obs, actions, rewards, next_obs, dones)
    m1 = agent.update(batch, 0.0)
    assert m1["losses/sqt_penalty"].item() == 0.0 and m1["losses/sqt_std"].item() > 0
    assert "losses/actor_loss" not in m1  # the actor and targets move every 2nd update
    target_before = [p.clone() for p in agent.qf_target.parameters()]
    m2 = agent.update(batch, 0.3)
    assert m2["losses/sqt_penalty"].item() == pytest.approx(0.3 * m2["losses/sqt_std"].item())
    assert "losses/actor_loss" in m2
    assert not all(torch.equal(a, b) for a, b in zip(target_before, agent.qf_target.parameters(), strict=True))


def test_critic_shapes_and_per_member_init():
    critic = td3_sqt.Critic(obs_dim=11, act_dim=3)
    qs = critic(torch.randn(7, 11), torch.randn(7, 3))
    assert qs.shape == (2, 7, 1)
    assert critic(torch.randn(7, 11), torch.randn(7, 3), members=slice(0, 1)).shape == (1, 7, 1)
    first = critic.layers[0].weight  # (2, 14, 256): fan-in 14 per member, as nn.Linear(14, 256)
    bound = 1 / math.sqrt(14)
    assert first.abs().max().item() <= bound
    assert first[0].std().item() == pytest.approx(bound / math.sqrt(3), rel=0.05)
    assert not torch.equal(first[0], first[1])  # independent members


# --- the losses ------------------------------------------------------------------------------
LOW, HIGH = np.array([-1.0, -2.0]), np.array([1.0, 3.0])  # scale [1, 2.5], bias [0, 0.5]


def make_td3(**changes) -> td3_sqt.TD3:
    torch.manual_seed(0)
    return td3_sqt.TD3(5, 2, LOW, HIGH, td3_sqt.Args(**changes), torch.device("cpu"))


def random_batch(n: int = 16, seed: int = 1) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, 5, generator=g), torch.rand(n, 2, generator=g) * 2 - 1, torch.randn(n, 1, generator=g),
            torch.randn(n, 5, generator=g), (torch.rand(n, 1, generator=g) < 0.3).float())  # fmt: skip


def actor_grads(loss: torch.Tensor, agent: td3_sqt.TD3) -> list[torch.Tensor]:
    return torch.autograd.grad(loss, list(agent.actor.parameters()), retain_graph=True)


def test_critic_loss_is_each_critics_mse_to_the_target_summed():
    agent = make_td3()
    obs, actions, rewards, next_obs, dones = random_batch()
    torch.manual_seed(3)
    loss, qs, std = agent.critic_loss(obs, actions, rewards, next_obs, dones, 0.4)
    torch.manual_seed(3)  # the same smoothing noise
    y, hand_std = agent.target(rewards, next_obs, dones, 0.4)
    with torch.no_grad():
        q = agent.qf(obs, actions)
    expected = ((q[0] - y) ** 2).mean() + ((q[1] - y) ** 2).mean()  # summed over critics, averaged over the batch
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)
    assert torch.equal(qs.detach(), q) and torch.equal(std, hand_std)


def test_actor_loss_is_minus_q1_of_the_policy():
    agent = make_td3()
    obs, actions = random_batch()[:2]
    loss = agent.actor_loss(obs, actions)
    with torch.no_grad():
        q = agent.qf(obs, agent.actor(obs))
    assert loss.item() == pytest.approx(-q[0].mean().item(), rel=1e-6)
    assert abs(q[0].mean() - q[1].mean()) > 1e-3 * abs(q[0].mean())  # Q1, not Q2 or their mean, is the loss


def test_td3_bc_actor_loss_by_hand():
    """TD3+BC (Fujimoto & Gu 2021): -lambda * mean Q1(s, pi(s)) + MSE(pi(s), a), lambda = bc_alpha /
    mean |Q1| with no gradient through lambda. The critic's Q has both signs on this batch, so
    mean |Q1| is not |mean Q1|."""
    agent = make_td3(offline=True, dataset="unused", bc_alpha=2.5)
    obs, actions = random_batch()[:2]
    pi = agent.actor(obs)
    with torch.no_grad():  # Q1's output bias shifted to put Q1 on both sides of 0 on this batch
        agent.qf.layers[-1].bias[0] -= agent.qf(obs, pi)[0].median() - 0.01
    q1 = agent.qf(obs, pi)[0]
    assert (q1 > 0).any() and (q1 < 0).any()
    lmbda = 2.5 / q1.abs().mean().item()  # a float: no gradient through it
    expected = -lmbda * q1.mean() + ((pi - actions) ** 2).mean()
    loss = agent.actor_loss(obs, actions)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)
    for got, want in zip(actor_grads(loss, agent), actor_grads(expected, agent), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-8)
    # bc_alpha 0: behavior cloning alone.
    agent.bc_alpha = 0.0
    assert agent.actor_loss(obs, actions).item() == pytest.approx(((pi - actions) ** 2).mean().item(), rel=1e-6)


# --- the Polyak update and the policy delay --------------------------------------------------
def clones(params) -> list[torch.Tensor]:
    return [p.detach().clone() for p in params]


def equal(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("policy_frequency", [2, 3])
def test_polyak_update_moves_every_target_by_tau_on_actor_steps_only(policy_frequency):
    """Over 2 policy delays: on update k with k % policy_frequency == 0, after the actor's step,
    every target parameter (actor and both critics) moves to target + tau * (online - target), with
    the online networks as that update left them; on the other updates the critic moves, the actor
    and every target stay exactly. Targets start away from the online networks, so each Polyak step
    is a visible move (round-off: float32, a lerp may fuse its multiply-add)."""
    tau = 0.05
    agent = make_td3(tau=tau, policy_frequency=policy_frequency)
    targets = list(agent.actor_target.parameters()) + list(agent.qf_target.parameters())
    actor = list(agent.actor.parameters())
    online = actor + list(agent.qf.parameters())
    assert len(targets) == len(online) == 6 + 6
    with torch.no_grad():
        for p in targets:
            p.add_(0.1 * torch.randn_like(p))
    batch = random_batch()
    for k in range(1, 2 * policy_frequency + 1):
        targets_before, actor_before, critic_before = clones(targets), clones(actor), clones(agent.qf.parameters())
        metrics = agent.update(batch, 0.1)
        assert not equal(clones(agent.qf.parameters()), critic_before), k  # the critic steps every update
        if k % policy_frequency:
            assert "losses/actor_loss" not in metrics, k
            assert equal(clones(actor), actor_before), k
            assert equal(clones(targets), targets_before), k
            continue
        assert "losses/actor_loss" in metrics, k
        assert not equal(clones(actor), actor_before), k
        for before, target, source in zip(targets_before, targets, online, strict=True):
            moved = before + tau * (source.detach() - before)
            torch.testing.assert_close(target.detach(), moved, rtol=1e-6, atol=1e-7)
            assert (target - source).abs().max() > 10 * tau * 1e-3  # not a copy (tau 1)


def test_polyak_update_function_by_hand():
    targets = [torch.tensor([0.0, 1.0]), torch.tensor([[2.0]])]
    sources = [torch.tensor([1.0, -1.0]), torch.tensor([[4.0]])]
    td3_sqt.polyak_update(targets, sources, 0.25)
    assert torch.equal(targets[0], torch.tensor([0.25, 0.5])) and torch.equal(targets[1], torch.tensor([[2.5]]))
    assert torch.equal(sources[0], torch.tensor([1.0, -1.0]))  # the online side is left alone


# --- the networks ----------------------------------------------------------------------------
def test_actor_scales_tanh_to_the_bounds_and_act_normalizes_raw_states():
    torch.manual_seed(0)
    actor = td3_sqt.Actor(5, 2, LOW, HIGH)
    obs = torch.randn(7, 5)
    with torch.no_grad():
        pre = actor.net[:5](obs)  # the trunk and the output layer, before the tanh
        assert torch.allclose(actor(obs), torch.tanh(pre) * torch.tensor([1.0, 2.5]) + torch.tensor([0.0, 0.5]))
        actor.obs_mean.copy_(torch.arange(5.0))
        actor.obs_std.copy_(torch.tensor([1.0, 2.0, 0.5, 4.0, 3.0]))
        raw = torch.randn(7, 5) * 3
        assert torch.equal(actor.act(raw), actor((raw - actor.obs_mean) / actor.obs_std))
        actor.net[4].bias.copy_(torch.tensor([100.0, -100.0]))  # saturate the tanh: the bounds exactly
        actor.net[4].weight.zero_()
        assert torch.equal(actor(obs), torch.tensor([[1.0, -2.0]]).expand(7, 2))


def test_critic_members_are_separate_mlps():
    torch.manual_seed(0)
    critic = td3_sqt.Critic(5, 2)
    obs, actions = random_batch()[:2]
    x = torch.cat([obs, actions], dim=-1)
    with torch.no_grad():
        qs = critic(obs, actions)
        for i in range(2):
            h = x
            for j, layer in enumerate(critic.layers):
                h = h @ layer.weight[i] + layer.bias[i]
                h = h.relu() if j < 2 else h
            torch.testing.assert_close(qs[i], h, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(critic(obs, actions, members=slice(0, 1))[0], qs[0], rtol=1e-6, atol=1e-7)


# --- exploration and evaluation on a tiny run ------------------------------------------------
# No actor step happens in this run (policy_frequency above its 12 updates): the saved actor is the
# one that acted. An exploration noise of 1 makes the clip bind on some steps.
RECORDING = dict(policy_frequency=100, exploration_noise=1.0)
SCALE = np.array([1.0, 2.5])  # RecordingBox's (high - low) / 2


def test_exploration_noise_is_gaussian_in_units_of_max_action_then_clipped(recording_run):
    """From learning_starts each action is clip(pi(s) + N(0, exploration_noise) * (high - low) / 2,
    low, high), the noise drawn from default_rng(seed); before it, random actions in the bounds."""
    result, steps, _ = recording_run("td3_sqt", **RECORDING)
    assert len(steps) == 20
    actor = td3_sqt.load_actor(result["run_dir"] / "model.pt")
    rng = np.random.default_rng(3)
    low, high = sqt_test_envs.RecordingBox.LOW, sqt_test_envs.RecordingBox.HIGH
    clipped = 0
    for obs, action, _ in steps[8:]:
        with torch.no_grad():
            mean = actor.act(torch.as_tensor(obs)).numpy()
        unclipped = mean + rng.normal(0.0, 1.0, size=2) * SCALE
        np.testing.assert_allclose(action, unclipped.clip(low, high), rtol=0, atol=1e-6)
        clipped += int(((unclipped < low) | (unclipped > high)).any())
    assert 0 < clipped < 12
    for _, action, _ in steps[:8]:
        assert ((low <= action) & (action <= high)).all()


def test_evaluation_acts_deterministically_and_its_q_estimate_is_the_critics_mean(recording_run):
    """The evaluation's actions are pi(s) without noise; the last evaluation's Q estimate is the
    mean over its 5 states (a terminated episode: all count) of the mean of both critics at
    (s, pi(s)), with the critics the run ended with; its Monte Carlo return is 0 (rewards 0)."""
    result, _, eval_steps = recording_run("td3_sqt", **RECORDING)
    assert len(eval_steps) == 10  # steps 0 and 20, one episode of 5 each
    ckpt = torch.load(result["run_dir"] / "model.pt", weights_only=False)
    actor = td3_sqt.load_actor(result["run_dir"] / "model.pt")
    critic = td3_sqt.Critic(3, 2)
    critic.load_state_dict(ckpt["qf"])
    states = torch.as_tensor(np.array([obs for obs, _, _ in eval_steps[5:]]))
    with torch.no_grad():
        for obs, action, _ in eval_steps:
            np.testing.assert_allclose(action, actor.act(torch.as_tensor(obs)).numpy(), rtol=0, atol=1e-6)
        q = critic(states, actor.act(states)).mean(dim=0).mean().item()
    last = result["evaluations"][-1]
    assert (last["step"], last["bias_states"], last["mc_return"]) == (20, 5, 0.0)
    assert last["q_estimate"] == pytest.approx(q, rel=1e-5, abs=1e-7)


def test_offline_evaluation_and_q_estimate_normalize_the_raw_states(offline_recording_run, box_hdf5):
    """Offline TD3+BC trains on states normalized by the dataset's mean and std (+ 1e-3): the last
    evaluation acts with pi((s - mean) / std) on the raw states the env gives, and its Q estimate is
    the critics' mean at ((s - mean) / std, that action), with the critics the run ended with."""
    result, eval_steps = offline_recording_run("td3_sqt")
    ckpt = torch.load(result["run_dir"] / "model.pt", weights_only=False)
    actor, critic = td3_sqt.load_actor(result["run_dir"] / "model.pt"), td3_sqt.Critic(3, 2)
    critic.load_state_dict(ckpt["qf"])
    normalized, played = last_evaluation_normalized(actor, eval_steps, box_hdf5[0])
    with torch.no_grad():
        actions = actor(normalized)
        np.testing.assert_allclose(played, actions.numpy(), rtol=0, atol=1e-6)
        q = critic(normalized, actions).mean(dim=0).mean().item()
    last = result["evaluations"][-1]
    assert (last["step"], last["bias_states"]) == (10, 5)
    assert last["q_estimate"] == pytest.approx(q, rel=1e-5, abs=1e-7)


# --- a learning check ----------------------------------------------------------------------
@pytest.mark.slow
def test_learning_check_pendulum(in_tmp):
    """TD3+SQT swings up and holds Pendulum-v1 within 10,000 steps. A random policy returns about
    -1,200 to -1,500 per episode, a solved one about -150 to -200; we ask for better than -400 at
    one of the last two evaluations. (InvertedPendulum-v5 needs ~50,000 TD3 steps: too long for CI.)
    Batch 128 instead of 256 halves the run time; SQT is on from step 2,000 with the paper's
    default alpha of 1."""
    args = td3_sqt.Args(env_id="Pendulum-v1", total_timesteps=10_000, learning_starts=1000, t_switch=2000,
                        alpha=1.0, batch_size=128, eval_freq=1000, eval_episodes=5)  # fmt: skip
    result = td3_sqt.train(args)
    assert result["evaluations"][0]["return_mean"] < -1000
    assert result["metrics"]["losses/sqt_penalty"] > 0
    assert max(e["return_mean"] for e in result["evaluations"][-2:]) > -400


def test_td3_target_clips_the_smoothed_action_to_the_bounds():
    """TD3's a' = clip(pi'(s') + noise, low, high): with the target actor saturated at a corner of
    asymmetric bounds, half the noise points outside, and the critics must see the clipped action."""
    torch.manual_seed(0)
    low, high = np.array([-1.0, -2.0]), np.array([1.0, 3.0])
    agent = td3_sqt.TD3(5, 2, low, high, td3_sqt.Args(), torch.device("cpu"))
    with torch.no_grad():  # tanh saturates: a = (high[0], low[1]) = (1, -2) for every state
        agent.actor_target.net[4].weight.zero_()
        agent.actor_target.net[4].bias.copy_(torch.tensor([20.0, -20.0]))
    rewards, next_obs, dones = torch.zeros(64, 1), torch.randn(64, 5), torch.zeros(64, 1)
    torch.manual_seed(1)
    y, _ = agent.target(rewards, next_obs, dones, 0.0)
    torch.manual_seed(1)
    noise = (torch.randn(64, 2) * 0.2).clamp(-0.5, 0.5) * torch.tensor([1.0, 2.5])
    raw = torch.tensor([1.0, -2.0]) + noise
    clipped = raw.clamp(torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 3.0]))
    assert (raw != clipped).any(dim=1).float().mean() > 0.5  # the clip binds on most rows
    with torch.no_grad():
        q_clipped = agent.qf_target(next_obs, clipped).min(dim=0).values
        q_raw = agent.qf_target(next_obs, raw).min(dim=0).values
    assert torch.equal(y, 0.99 * q_clipped)
    assert not torch.allclose(y, 0.99 * q_raw, atol=1e-5)
