"""td3_sqt.py: the SQT target against hand computations, the schedule, the paper's tables, offline
data, the outputs of a run, determinism, a learning check, and every bad input."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from conftest import ROOT, assert_cli_error, hopper_episodes, write_d4rl_hdf5

import common
import td3_sqt


def smoke_args(**overrides) -> td3_sqt.Args:
    """The issue's smoke run: 2,000 steps, learning from 500, t_switch 1,000, two evaluations."""
    base = dict(total_timesteps=2000, learning_starts=500, t_switch=1000, eval_freq=1000, eval_episodes=2)
    return td3_sqt.Args(**{**base, **overrides})


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


def read_scalars(run_dir: Path) -> dict[str, dict[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return {tag: {e.step: e.value for e in acc.Scalars(tag)} for tag in acc.Tags()["scalars"]}


# --- sqt_penalty and the schedule ------------------------------------------------------------
def test_sqt_penalty_two_critics():
    # std over two values is |q1 - q2| / sqrt(2) (Bessel-corrected): samples give sqrt(2) and 0.
    next_qs = torch.tensor([[[1.0], [2.0]], [[3.0], [2.0]]])  # (N=2, B=2, 1)
    assert next_qs.shape == (2, 2, 1)
    assert td3_sqt.sqt_penalty(next_qs, 0.5).item() == pytest.approx(0.5 * (math.sqrt(2) + 0) / 2)


def test_sqt_penalty_three_critics():
    # (1, 2, 3): std 1. (0, 0, 6): mean 2, var (4 + 4 + 16) / 2 = 12, std sqrt(12).
    next_qs = torch.tensor([[[1.0], [0.0]], [[2.0], [0.0]], [[3.0], [6.0]]])  # (N=3, B=2, 1)
    penalty = td3_sqt.sqt_penalty(next_qs, 2.0)
    assert penalty.shape == ()
    assert penalty.item() == pytest.approx(2.0 * (1.0 + math.sqrt(12)) / 2)


def test_sqt_penalty_has_no_gradient():
    next_qs = torch.randn(2, 8, 1, requires_grad=True)
    assert not td3_sqt.sqt_penalty(next_qs, 1.0).requires_grad


def test_sqt_coefficient_switch_and_ramp():
    coef = td3_sqt.sqt_coefficient
    assert coef(999, 0.5, 1000, 0) == 0.0
    assert coef(1000, 0.5, 1000, 0) == 0.5
    assert coef(10**6, 0.5, 1000, 0) == 0.5
    # Ramp: 0 at t_switch, linear, alpha from t_switch + ramp_steps on.
    assert coef(999, 0.5, 1000, 100) == 0.0
    assert coef(1000, 0.5, 1000, 100) == 0.0
    assert coef(1025, 0.5, 1000, 100) == pytest.approx(0.125)
    assert coef(1050, 0.5, 1000, 100) == pytest.approx(0.25)
    assert coef(1100, 0.5, 1000, 100) == 0.5
    assert coef(5000, 0.5, 1000, 100) == 0.5


# --- the target ------------------------------------------------------------------------------
@pytest.fixture
def agent_and_batch():
    torch.manual_seed(0)
    obs_dim, act_dim, batch = 5, 2, 32
    low, high = np.array([-1.0, -2.0]), np.array([1.0, 3.0])  # asymmetric bounds on purpose
    agent = td3_sqt.TD3(obs_dim, act_dim, low, high, td3_sqt.Args(), torch.device("cpu"))
    rewards = torch.randn(batch, 1)
    next_obs = torch.randn(batch, obs_dim)
    dones = (torch.rand(batch, 1) < 0.3).float()
    return agent, rewards, next_obs, dones


def test_target_below_t_switch_is_td3_exactly(agent_and_batch):
    agent, rewards, next_obs, dones = agent_and_batch
    alpha = td3_sqt.sqt_coefficient(step=499, alpha=0.7, t_switch=500, ramp_steps=0)
    torch.manual_seed(1)
    y, _ = agent.target(rewards, next_obs, dones, alpha)

    # TD3's target written out independently: smoothing noise 0.2 * scale clipped to 0.5 * scale.
    torch.manual_seed(1)
    scale = torch.tensor([1.0, 2.5])
    eps = torch.randn(len(next_obs), 2)
    noise = (eps * 0.2).clamp(-0.5, 0.5) * scale
    with torch.no_grad():
        a2 = (agent.actor_target(next_obs) + noise).clamp(torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 3.0]))
        q = agent.qf_target(next_obs, a2)
        expected = rewards + (1 - dones) * 0.99 * torch.min(q[0], q[1])
    assert torch.equal(y, expected)


def test_target_from_t_switch_subtracts_exactly_the_penalty(agent_and_batch):
    agent, rewards, next_obs, dones = agent_and_batch
    torch.manual_seed(2)
    y0, std0 = agent.target(rewards, next_obs, dones, 0.0)
    alpha = td3_sqt.sqt_coefficient(step=500, alpha=0.7, t_switch=500, ramp_steps=0)
    torch.manual_seed(2)
    y1, std1 = agent.target(rewards, next_obs, dones, alpha)
    assert torch.equal(std0, std1) and std0.item() > 0
    # One scalar for the whole batch, not multiplied by gamma or (1 - done): eq. 11.
    assert torch.equal(y1, y0 - 0.7 * std0)
    torch.manual_seed(2)
    scale = torch.tensor([1.0, 2.5])
    noise = (torch.randn(len(next_obs), 2) * 0.2).clamp(-0.5, 0.5) * scale
    with torch.no_grad():
        a2 = (agent.actor_target(next_obs) + noise).clamp(torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 3.0]))
        q = agent.qf_target(next_obs, a2)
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


def test_d4rl_ant_111_dims_match_ant_v5(tmp_path):
    env = gym.make("Ant-v5", include_cfrc_ext_in_observation=False)
    obs, _ = env.reset(seed=0)
    rows, acts = [], []
    for _ in range(20):
        a = env.action_space.sample()
        rows.append(obs)
        acts.append(a)
        obs, *_ = env.step(a)
    padded = np.concatenate([np.asarray(rows), np.zeros((20, 84))], axis=1)  # D4RL's 111 dims
    path = tmp_path / "ant_medium-v2.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"], f["actions"] = padded, np.asarray(acts)
        f["rewards"], f["terminals"], f["timeouts"] = np.zeros(20), np.zeros(20), np.eye(1, 20, 19)[0]
    data = common.load_offline_dataset(str(path))
    eval_env, env_id, env_kwargs, source = common.make_offline_env(None, data, str(path))
    assert (env_id, source) == ("Ant-v5", "D4RL file name")
    assert env_kwargs == {"include_cfrc_ext_in_observation": False}
    assert eval_env.observation_space.shape == (27,) and data.observations.shape == (19, 27)
    np.testing.assert_allclose(data.observations, np.asarray(rows[:19]), rtol=1e-6)


# --- whole runs ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def online_run(tmp_path_factory):
    import os

    cwd = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("online"))
    try:
        result = td3_sqt.train(smoke_args(save_model=True, alpha=0.3))
    finally:
        os.chdir(cwd)
    return result


def test_online_run_writes_every_output(online_run):
    run_dir = online_run["run_dir"]
    assert run_dir.parent.name == "runs" and run_dir.name.startswith("Hopper-v5__td3_sqt__1__")
    config = json.loads((run_dir / "config.json").read_text())
    assert config["algorithm"] == "TD3+SQT"
    assert config["args"]["alpha"] == 0.3 and config["args"]["t_switch"] == 1000
    assert config["sources"] == {"alpha": "command line", "t_switch": "command line", "env_id": "default"}
    assert set(config["versions"]) >= {"python", "torch", "gymnasium", "mujoco"}
    rows = read_csv(run_dir / "evaluations.csv")
    assert list(rows[0]) == common.EVAL_COLUMNS
    assert [int(r["step"]) for r in rows] == [0, 1000, 2000]
    assert all(r["normalized_score"] == "" for r in rows)  # online: no D4RL score
    for r in rows:
        for key in ("return_mean", "return_std", "q_estimate", "mc_return", "wall_time_s"):
            assert math.isfinite(float(r[key]))


def test_online_run_logs_losses_and_penalty_switch(online_run):
    scalars = read_scalars(online_run["run_dir"])
    for key in ("charts/episodic_return", "charts/episodic_length", "charts/SPS", "losses/qf1_values",
                "losses/qf2_values", "losses/qf_loss", "losses/actor_loss", "charts/eval_return",
                "charts/q_bias", "losses/sqt_std", "losses/sqt_penalty"):  # fmt: skip
        assert key in scalars, key
        assert all(math.isfinite(v) for v in scalars[key].values()), key
    # Logged at step 1000 from the update at env step 999 (< t_switch), at 2000 from step 1999.
    assert scalars["losses/sqt_penalty"][1000] == 0.0
    assert scalars["losses/sqt_std"][1000] > 0.0
    assert scalars["losses/sqt_penalty"][2000] == pytest.approx(0.3 * scalars["losses/sqt_std"][2000], rel=1e-5)
    assert scalars["losses/sqt_penalty"][2000] > 0.0
    assert "charts/normalized_score" not in scalars


def test_saved_model_loads_with_one_line(online_run):
    actor = td3_sqt.load_actor(online_run["run_dir"] / "model.pt")
    obs = torch.randn(4, 11)
    action = actor.act(obs)
    assert action.shape == (4, 3) and action.abs().max() <= 1.0
    ckpt = torch.load(online_run["run_dir"] / "model.pt", weights_only=False)
    assert {"qf", "qf_target", "actor_target", "actor_optimizer", "q_optimizer"} <= set(ckpt)


def test_offline_run_on_d4rl_file(in_tmp, d4rl_hdf5):
    args = td3_sqt.Args(offline=True, dataset=str(d4rl_hdf5), total_timesteps=300, eval_freq=150,
                        eval_episodes=1, t_switch=150)  # fmt: skip
    result = td3_sqt.train(args)
    config = json.loads((result["run_dir"] / "config.json").read_text())
    assert config["algorithm"] == "TD3+BC+SQT"
    assert config["args"]["env_id"] == "Hopper-v5" and config["sources"]["env_id"] == "D4RL file name"
    rows = read_csv(result["run_dir"] / "evaluations.csv")
    assert [int(r["step"]) for r in rows] == [0, 150, 300]
    for r in rows:  # normalized with D4RL's Hopper reference returns
        expected = 100 * (float(r["return_mean"]) + 20.272305) / (3234.3 + 20.272305)
        assert float(r["normalized_score"]) == pytest.approx(expected, abs=1e-3)
    assert math.isfinite(result["metrics"]["losses/actor_loss"])
    assert result["metrics"]["losses/sqt_penalty"] > 0  # gradient step 299 >= t_switch 150


def test_offline_run_on_minari_dataset(in_tmp, minari_id):
    args = td3_sqt.Args(offline=True, dataset=minari_id, total_timesteps=200, eval_freq=100,
                        eval_episodes=1, save_model=True)  # fmt: skip
    result = td3_sqt.train(args)
    config = json.loads((result["run_dir"] / "config.json").read_text())
    assert config["sources"]["env_id"] == "Minari dataset spec"
    assert config["dataset"]["source"] == f"Minari dataset {minari_id}"
    assert result["metrics"]["losses/sqt_penalty"] == 0.0  # paper t_switch 500,000 not reached
    # The saved actor carries the dataset's state normalization.
    actor = td3_sqt.load_actor(result["run_dir"] / "model.pt")
    data = common.load_offline_dataset(minari_id)
    np.testing.assert_allclose(actor.obs_mean.numpy(), data.observations.mean(0), rtol=1e-5, atol=1e-6)


def test_same_seed_gives_identical_evaluations(in_tmp):
    args = dict(total_timesteps=600, learning_starts=200, t_switch=400, alpha=0.5, eval_freq=300, eval_episodes=2,
                batch_size=64)  # fmt: skip
    first = td3_sqt.train(td3_sqt.Args(**args))
    second = td3_sqt.train(td3_sqt.Args(**args))
    returns = [[r["return_mean"] for r in read_csv(res["run_dir"] / "evaluations.csv")] for res in (first, second)]
    assert returns[0] == returns[1]
    assert first["metrics"] == second["metrics"]
    other = td3_sqt.train(td3_sqt.Args(**{**args, "seed": 2}))
    assert other["metrics"] != first["metrics"]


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


# --- bad input -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bad_datasets(tmp_path_factory):
    eps = hopper_episodes(num_steps=200)
    d = tmp_path_factory.mktemp("bad")
    obs = np.concatenate([ep["observations"][:-1] for ep in eps])
    nan_rewards = np.concatenate([ep["rewards"] for ep in eps])
    nan_rewards[3] = np.nan
    return {
        "missing_key": write_d4rl_hdf5(d / "hopper_nokey.hdf5", eps, actions=None),
        "lengths": write_d4rl_hdf5(d / "hopper_len.hdf5", eps, observations=obs[:-5]),
        "nan": write_d4rl_hdf5(d / "hopper_nan.hdf5", eps, rewards=nan_rewards),
        "good": write_d4rl_hdf5(d / "hopper_good.hdf5", eps),
    }


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--env-id", "NoSuchEnv-v0"], "unknown environment id 'NoSuchEnv-v0'"),
        (["--env-id", "CartPole-v1"], "Discrete action space"),
        (["--alpha", "-0.1"], "--alpha must be >= 0"),
        (["--t-switch", "-5"], "--t-switch must be >= 0"),
        (["--total-timesteps", "0"], "--total-timesteps must be >= 1"),
        (["--offline"], "--offline needs --dataset"),
        (["--offline", "--dataset", "no/such/file.hdf5"], "does not exist"),
        (["--offline", "--dataset", "nobody/nothing-v0"], "neither a file, a directory, nor a Minari dataset"),
    ],
)
def test_bad_input(in_tmp, capsys, argv, expected):
    assert_cli_error(td3_sqt.main, argv, capsys, expected)


@pytest.mark.parametrize(
    ("name", "extra", "expected"),
    [
        ("missing_key", [], "missing required key(s) ['actions']"),
        ("lengths", [], "arrays have different lengths"),
        ("nan", [], "'rewards' holds NaN or inf"),
        ("good", ["--env-id", "Walker2d-v5"], "observation/action sizes 11/3 do not match Walker2d-v5's 17/6"),
    ],
)
def test_bad_dataset(in_tmp, capsys, bad_datasets, name, extra, expected):
    assert_cli_error(td3_sqt.main, ["--offline", "--dataset", str(bad_datasets[name]), *extra], capsys, expected)


def test_bad_input_from_the_real_command_line(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "td3_sqt.py"), "--alpha", "-1"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip() == "error: --alpha must be >= 0, got -1.0"
    assert not (tmp_path / "runs").exists()
