"""td3_sqt.py: TD3's target with SQT against hand computations, the actor delay, the critic's
init; and, with TD3 as the first script, common.py's paper tables, D4RL normalization and offline
loaders; and a learning check. What every script promises is in test_contract.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import common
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


# --- the paper's tables ----------------------------------------------------------------------
# Every row of the Appendix's Table 6 (alpha) and Table 5 (t_switch), and the "otherwise" rows.
ALPHA_ROWS = [(algo, "Hopper-v5", 0.01) for algo in common.ALGORITHMS] + [
    ("TD3", "Ant-v5", 0.1), ("MaxMin", "Ant-v5", 0.1), ("REDQ", "Ant-v5", 0.1), ("TD7", "Ant-v5", 1.0),
    ("TD3", "Walker2d-v5", 1.0), ("TD7", "Humanoid-v5", 1.0), ("REDQ", "HalfCheetah-v5", 1.0),
]  # fmt: skip
T_SWITCH_ROWS = (
    [(algo, env, 500_000) for algo in ("TD3", "MaxMin", "REDQ") for env in ("Ant-v5", "Hopper-v5")]
    + [(algo, "Humanoid-v5", 200_000) for algo in ("TD3", "MaxMin", "REDQ")]
    + [(algo, env, 200_000) for algo in common.ALGORITHMS for env in ("HumanoidStandup-v5", "Swimmer-v5")]
    + [("TD7", "Ant-v5", 100_000), ("TD7", "Hopper-v5", 100_000), ("TD7", "Humanoid-v5", 100_000)]
    + [(algo, "Walker2d-v5", 100_000) for algo in common.ALGORITHMS]
    + [("TD3", "HalfCheetah-v5", 100_000)]
)


@pytest.mark.parametrize(("algo", "env_id", "expected"), ALPHA_ROWS)
def test_paper_alpha_table(algo, env_id, expected):
    assert common.paper_alpha(algo, env_id)[0] == expected


@pytest.mark.parametrize(("algo", "env_id", "expected"), T_SWITCH_ROWS)
def test_paper_t_switch_table(algo, env_id, expected):
    assert common.paper_t_switch(algo, env_id)[0] == expected


def test_command_line_values_override_the_tables():
    assert common.resolve_sqt("TD3", "Hopper-v5", None, None)[:2] == (0.01, 500_000)
    alpha, t_switch, sources = common.resolve_sqt("TD3", "Hopper-v5", 0.0, 7)
    assert (alpha, t_switch) == (0.0, 7)
    assert sources == {"alpha": "command line", "t_switch": "command line"}
    assert common.env_family("Hopper-v5") == "Hopper"
    assert common.env_family("HumanoidStandup-v5") == "HumanoidStandup"


# --- D4RL score normalization ----------------------------------------------------------------
def test_d4rl_normalized_score():
    assert common.d4rl_normalized_score("Hopper-v5", 3234.3) == pytest.approx(100.0)
    assert common.d4rl_normalized_score("Hopper-v5", -20.272305) == pytest.approx(0.0)
    mid = (-280.178953 + 12135.0) / 2
    assert common.d4rl_normalized_score("HalfCheetah-v5", mid) == pytest.approx(50.0)
    assert common.d4rl_normalized_score("Walker2d-v5", 4592.3) == pytest.approx(100.0)
    assert common.d4rl_normalized_score("Ant-v5", 1777.05) == pytest.approx(50.0)
    assert common.d4rl_normalized_score("Swimmer-v5", 100.0) is None


# --- offline data ----------------------------------------------------------------------------
def test_d4rl_loader_drops_transitions_after_time_limits(d4rl_hdf5, episodes):
    data = common.load_offline_dataset(str(d4rl_hdf5))
    total = sum(len(ep["actions"]) for ep in episodes)
    timeouts = sum(int(ep["truncations"].sum()) for ep in episodes)
    assert len(data) == total - timeouts  # a time limit's next state was never recorded
    assert data.observations.dtype == np.float32 and data.observations.shape[1] == 11
    # Non-terminal transitions have the true next state (after a termination, obs[i + 1] is the
    # next episode's start, masked by done = 1); terminal ones are flagged.
    first = episodes[0]
    keep = len(first["actions"]) - int(first["truncations"].sum())
    live = ~first["terminations"][:keep]
    expected = first["observations"][1 : keep + 1][live]
    np.testing.assert_allclose(data.next_observations[:keep][live], expected, rtol=1e-6)
    np.testing.assert_array_equal(data.terminals[:keep], first["terminations"][:keep].astype(np.float32))


def test_minari_loader_reads_episodes(minari_id, episodes):
    data = common.load_offline_dataset(minari_id)
    assert len(data) == sum(len(ep["actions"]) for ep in episodes)
    assert data.env_spec.id == "Hopper-v5"
    n = len(episodes[0]["actions"])
    np.testing.assert_allclose(data.next_observations[:n], episodes[0]["observations"][1:], rtol=1e-6)
    np.testing.assert_array_equal(data.terminals[:n], episodes[0]["terminations"].astype(np.float32))


def test_minari_dataset_directory_is_accepted(minari_root, episodes):
    data = common.load_offline_dataset(str(minari_root / "sqttest" / "hopper" / "tiny-v0"))
    assert len(data) == sum(len(ep["actions"]) for ep in episodes)


# --- a learning check ----------------------------------------------------------------------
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
