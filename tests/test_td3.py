"""td3_sqt.py: TD3's target with SQT against hand computations, the actor delay, the critic's
init, and a learning check. What every script promises is in test_contract.py; common.py's own
parts (the paper's tables, D4RL scores, the offline loaders) are in test_common.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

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
