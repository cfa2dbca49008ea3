"""redq_sqt.py: the batched critic ensemble, REDQ's random-subset target with SQT, the tanh-Gaussian
actor, entropy tuning, online and offline runs, determinism and every bad input."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn
from conftest import ROOT, assert_cli_error, write_d4rl_hdf5
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import redq_sqt as algo

OBS_DIM, ACT_DIM = 11, 3  # Hopper-v5


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


def make_agent(num_q: int = 5, target_entropy: float = -1.0, **kwargs) -> algo.REDQ:
    torch.manual_seed(0)
    args = algo.Args(num_q=num_q, **kwargs)
    return algo.REDQ(OBS_DIM, ACT_DIM, -1.0, 1.0, args, torch.device("cpu"), target_entropy)


def make_batch(n: int = 32, seed: int = 1) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(n, OBS_DIM, generator=g),
        torch.rand(n, ACT_DIM, generator=g) * 2 - 1,
        torch.randn(n, 1, generator=g),
        torch.randn(n, OBS_DIM, generator=g),
        (torch.rand(n, 1, generator=g) < 0.25).float(),
    )


def member_mlp(critic: algo.Critic, i: int) -> nn.Sequential:
    """Critic member `i` as an ordinary nn.Linear/ReLU stack with the same weights."""
    layers: list[nn.Module] = []
    for layer in critic.layers:
        linear = nn.Linear(layer.weight.shape[1], layer.weight.shape[2])
        with torch.no_grad():
            linear.weight.copy_(layer.weight[i].T)
            linear.bias.copy_(layer.bias[i, 0])
        layers += [linear, nn.ReLU()]
    return nn.Sequential(*layers[:-1])


# ---------------------------------------------------------------------------------------------
# The batched critic ensemble
# ---------------------------------------------------------------------------------------------
def test_ensemble_equals_separate_mlps():
    torch.manual_seed(0)
    critic = algo.Critic(OBS_DIM, ACT_DIM, num_q=10)
    mlps = [member_mlp(critic, i) for i in range(10)]
    obs, actions, *_ = make_batch()
    target = torch.randn(len(obs), 1)

    qs = critic(obs, actions)
    assert qs.shape == (10, len(obs), 1)
    ((qs - target) ** 2).mean(dim=(1, 2)).sum().backward()
    for i, mlp in enumerate(mlps):
        q = mlp(torch.cat([obs, actions], dim=-1))
        torch.testing.assert_close(qs[i], q, rtol=1e-5, atol=1e-5)
        ((q - target) ** 2).mean().backward()
        for layer, linear in zip(critic.layers, mlp[::2], strict=True):
            torch.testing.assert_close(layer.weight.grad[i], linear.weight.grad.T, rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(layer.bias.grad[i, 0], linear.bias.grad, rtol=1e-4, atol=1e-6)

    # The gradient with respect to the actions (the actor's path) also matches.
    a = actions.clone().requires_grad_(True)
    critic(obs, a).mean(dim=0).sum().backward()
    a_ref = actions.clone().requires_grad_(True)
    torch.stack([mlp(torch.cat([obs, a_ref], dim=-1)) for mlp in mlps]).mean(dim=0).sum().backward()
    torch.testing.assert_close(a.grad, a_ref.grad, rtol=1e-4, atol=1e-6)


def test_ensemble_init_matches_nn_linear_per_member():
    torch.manual_seed(0)
    num_q = 10
    critic = algo.Critic(OBS_DIM, ACT_DIM, num_q=num_q)
    for layer in critic.layers:
        fan_in, fan_out = layer.weight.shape[1:]
        # nn.Linear draws weight and bias from U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
        bound = 1 / math.sqrt(fan_in)
        assert nn.Linear(fan_in, fan_out).weight.abs().max() <= bound
        for i in range(num_q):
            w = layer.weight[i].detach()
            assert w.abs().max() <= bound
            # U(-b, b) has std b / sqrt(3); with n draws the relative standard error of the
            # empirical std is about 0.45 / sqrt(n): 5 standard errors is the tolerance.
            rel_tol = 5 * 0.45 / math.sqrt(w.numel())
            assert abs(w.std().item() / (bound / math.sqrt(3)) - 1) < rel_tol
            assert w.abs().max() > 0.95 * bound  # fills its range: not a smaller (wrong fan-in) bound
            assert layer.bias[i].abs().max() <= bound
        b = layer.bias.detach()
        assert abs(b.std().item() / (bound / math.sqrt(3)) - 1) < 5 * 0.45 / math.sqrt(b.numel())
        # Independent members, not copies of one draw.
        assert not torch.equal(layer.weight[0], layer.weight[1])


# ---------------------------------------------------------------------------------------------
# SQT and REDQ's target
# ---------------------------------------------------------------------------------------------
def test_sqt_penalty_hand_values():
    # N = 2: the Bessel-corrected std of two values is |q1 - q2| / sqrt(2).
    qs = torch.tensor([[[1.0], [2.0]], [[4.0], [2.0]]])  # (2, B=2, 1)
    expected = 2.0 * (3 / math.sqrt(2) + 0.0) / 2
    assert algo.sqt_penalty(qs, 2.0).item() == pytest.approx(expected, rel=1e-6)
    # N = 3: std(1, 2, 3) = 1 and std(0, 0, 6) = sqrt(((-2)^2 + (-2)^2 + 4^2) / 2) = sqrt(12).
    qs = torch.tensor([[[1.0], [0.0]], [[2.0], [0.0]], [[3.0], [6.0]]], requires_grad=True)
    penalty = algo.sqt_penalty(qs, 0.5)
    assert penalty.item() == pytest.approx(0.5 * (1.0 + math.sqrt(12)) / 2, rel=1e-6)
    assert penalty.shape == () and not penalty.requires_grad


def hand_target(agent, rewards, next_obs, dones, subset, alpha, seed):
    """The target written out: a' ~ pi(s') from `seed`, each critic as its own MLP in float64."""
    torch.manual_seed(seed)
    with torch.no_grad():
        next_actions, next_log_pi, _ = agent.actor.sample(next_obs)
        x = torch.cat([next_obs, next_actions], dim=-1).double()
        qs = torch.stack([member_mlp(agent.qf_target, i).double()(x) for i in range(agent.args.num_q)])
    min_q = qs[int(subset[0])]
    for i in subset[1:]:
        min_q = torch.minimum(min_q, qs[int(i)])
    n = agent.args.num_q
    hand_std = (((qs - qs.mean(dim=0)) ** 2).sum(dim=0) / (n - 1)).sqrt().mean()  # over all N
    y = rewards + 0.99 * (1 - dones) * (min_q - agent.ent_coef * next_log_pi) - alpha * hand_std
    return y, hand_std, min_q, qs


def test_target_is_min_over_the_given_subset():
    agent = make_agent(num_q=5, num_min=2)
    agent.ent_coef = torch.tensor(0.3)
    _, _, rewards, next_obs, dones = make_batch()
    subset = torch.tensor([1, 3])
    torch.manual_seed(5)
    y, std = agent.target(rewards, next_obs, dones, alpha=0.7, subset=subset)
    hand_y, hand_std, min_q, qs = hand_target(agent, rewards, next_obs, dones, [1, 3], 0.7, seed=5)
    assert std.item() == pytest.approx(hand_std.item(), rel=1e-5)
    torch.testing.assert_close(y.double(), hand_y, rtol=1e-5, atol=1e-5)
    # The subset matters: the min over all five critics is lower somewhere in the batch.
    assert (qs.min(dim=0).values < min_q).any()


def test_target_uses_the_sampled_subset():
    agent = make_agent(num_q=10, num_min=2)
    _, _, rewards, next_obs, dones = make_batch()
    torch.manual_seed(11)
    y, _ = agent.target(rewards, next_obs, dones, alpha=0.2)
    # Replay the random stream: first a' ~ pi(s'), then the subset.
    torch.manual_seed(11)
    with torch.no_grad():
        agent.actor.sample(next_obs)
    subset = torch.randperm(10)[:2].tolist()
    assert len(set(subset)) == 2
    hand_y, *_ = hand_target(agent, rewards, next_obs, dones, subset, 0.2, seed=11)
    torch.testing.assert_close(y.double(), hand_y, rtol=1e-5, atol=1e-5)


def test_sample_subset_draws_distinct_uniform_indices():
    agent = make_agent(num_q=10, num_min=2)
    torch.manual_seed(0)
    draws = torch.stack([agent.sample_subset() for _ in range(2000)])
    assert draws.shape == (2000, 2)
    assert (draws[:, 0] != draws[:, 1]).all() and draws.min() >= 0 and draws.max() < 10
    # Each index is in a subset with probability M / N = 0.2: 400 of 2000 draws, binomial std 17.9.
    counts = torch.bincount(draws.flatten(), minlength=10)
    assert ((counts - 400).abs() < 5 * 17.9).all()


def test_target_below_and_from_t_switch():
    agent = make_agent()
    _, _, rewards, next_obs, dones = make_batch()
    alpha, t_switch = 0.5, 100

    def target_at(step: int) -> tuple[torch.Tensor, torch.Tensor]:
        torch.manual_seed(3)
        return agent.target(rewards, next_obs, dones, algo.sqt_coefficient(step, alpha, t_switch, 0))

    torch.manual_seed(3)
    base, std = agent.target(rewards, next_obs, dones, 0.0)
    assert torch.equal(target_at(t_switch - 1)[0], base)  # plain REDQ, bit for bit
    y, _ = target_at(t_switch)
    assert std.item() > 0
    assert torch.equal(y, base - alpha * std)  # exactly the penalty, the same for every row
    # The ramp: 0 at t_switch, alpha / 2 half way, alpha from t_switch + ramp on.
    assert algo.sqt_coefficient(t_switch, alpha, t_switch, 10) == 0.0
    assert algo.sqt_coefficient(t_switch + 5, alpha, t_switch, 10) == pytest.approx(alpha / 2)
    assert algo.sqt_coefficient(t_switch + 50, alpha, t_switch, 10) == alpha


# ---------------------------------------------------------------------------------------------
# SAC: tanh-Gaussian actor and entropy tuning
# ---------------------------------------------------------------------------------------------
def test_tanh_gaussian_log_prob_against_hand_computation():
    torch.manual_seed(0)
    actor = algo.Actor(OBS_DIM, ACT_DIM, -2.0, 2.0)
    obs = make_batch()[0]
    torch.manual_seed(9)
    action, log_prob, mode = actor.sample(obs)

    torch.manual_seed(9)
    with torch.no_grad():
        mean, log_std = actor(obs)
        eps = torch.randn_like(mean)
    mean, std = mean.double(), log_std.double().exp()
    u = mean + std * eps.double()
    gauss = torch.distributions.Normal(mean, std).log_prob(u)
    hand = (gauss - torch.log(1 - torch.tanh(u) ** 2)).sum(dim=-1, keepdim=True)
    torch.testing.assert_close(log_prob.double(), hand, rtol=1e-5, atol=1e-4)
    # Actions are scaled to [-2, 2]; the log-probability is that of tanh(u) (REDQ's convention).
    torch.testing.assert_close(action.double(), 2 * torch.tanh(u), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(mode.double(), 2 * torch.tanh(mean), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(actor.act(obs), mode)
    # Log-std is clamped to [-20, 2].
    with torch.no_grad():
        actor.fc_logstd.bias.fill_(100.0)
    assert torch.equal(actor(obs)[1], torch.full_like(log_std, 2.0))


@pytest.mark.parametrize("target_entropy, direction", [(50.0, 1), (-50.0, -1)])
def test_entropy_tuning_moves_ent_coef(target_entropy, direction):
    agent = make_agent(target_entropy=target_entropy, batch_size=32)
    assert agent.ent_coef.item() == 1.0  # log_ent_coef starts at 0
    metrics = agent.update(make_batch(), alpha=0.0)
    # An unreachable target entropy raises ent_coef (more exploration); a trivial one lowers it.
    assert direction * (agent.ent_coef.item() - 1.0) > 0
    assert metrics["losses/ent_coef"].item() == agent.ent_coef.item()


def test_fixed_ent_coef_is_not_tuned():
    agent = make_agent(ent_coef=0.2, batch_size=32)
    metrics = agent.update(make_batch(), alpha=0.0)
    assert agent.ent_coef.item() == pytest.approx(0.2)
    assert "losses/ent_coef_loss" not in metrics


@pytest.mark.parametrize("bc_alpha", [0.0, 2.5])
def test_offline_actor_loss_adds_behavior_cloning(bc_alpha):
    agent = make_agent(offline=True, dataset="unused", bc_alpha=bc_alpha, batch_size=32)
    batch = make_batch()
    obs, actions = batch[:2]
    with torch.no_grad():  # the actor does not change during the critic updates
        bc = ((agent.actor.mode(obs) - actions) ** 2).mean().item()
    actor_loss = agent.update(batch, alpha=0.0)["losses/actor_loss"].item()
    if bc_alpha == 0.0:  # lambda = 0: the loss is exactly MSE(pi_mean(s), a)
        assert actor_loss == pytest.approx(bc, rel=1e-6)
    else:  # lambda * SAC loss, with lambda = 2.5 / mean|Q|, is added to it
        assert actor_loss != pytest.approx(bc, rel=1e-3)


def test_update_runs_utd_ratio_critic_steps_each_with_polyak():
    # With lr 0 the critics stay put, so each Polyak step shrinks target - critic by (1 - tau).
    agent = make_agent(batch_size=16, utd_ratio=4, tau=0.1, learning_rate=0.0)
    with torch.no_grad():
        for param in agent.qf_target.parameters():
            param.add_(torch.randn_like(param))
    gap = [t - q for t, q in zip(agent.qf_target.parameters(), agent.qf.parameters(), strict=True)]
    metrics = agent.update(make_batch(64), alpha=0.1)
    assert agent.num_updates == 4
    for before, t, q in zip(gap, agent.qf_target.parameters(), agent.qf.parameters(), strict=True):
        torch.testing.assert_close(t - q, before * 0.9**4, rtol=1e-4, atol=1e-6)
    assert all(torch.isfinite(value) for value in metrics.values())
    assert not any(value.requires_grad for value in metrics.values())


# ---------------------------------------------------------------------------------------------
# Runs
# ---------------------------------------------------------------------------------------------
def read_evaluations(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "evaluations.csv") as f:
        return list(csv.DictReader(f))


def scalars(run_dir: Path) -> dict[str, dict[int, float]]:
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return {tag: {e.step: e.value for e in acc.Scalars(tag)} for tag in acc.Tags()["scalars"]}


@pytest.fixture(scope="module")
def online_run(tmp_path_factory):
    """One 2,000-step online run (5 critics, utd_ratio 2 to fit CI) that several tests inspect."""
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path_factory.mktemp("online"))
        args = algo.Args(
            total_timesteps=2000, learning_starts=500, t_switch=1000, eval_freq=1000, eval_episodes=2,
            batch_size=32, num_q=5, utd_ratio=2, save_model=True,
        )  # fmt: skip
        return algo.train(args)


def test_online_run_writes_everything(online_run):
    run_dir = online_run["run_dir"]
    assert {"config.json", "evaluations.csv", "model.pt"} <= {p.name for p in run_dir.iterdir()}
    assert any(p.name.startswith("events.out.tfevents") for p in run_dir.iterdir())
    config = json.loads((run_dir / "config.json").read_text())
    assert config["algorithm"] == "REDQ+SQT"
    assert config["args"]["alpha"] == 0.01  # paper Table 6, REDQ on Hopper
    assert config["args"]["target_entropy"] == -1.0  # REDQ's table, Hopper
    assert config["sources"]["t_switch"] == "command line"
    rows = read_evaluations(run_dir)
    assert [int(row["step"]) for row in rows] == [0, 1000, 2000]
    assert len(online_run["evaluations"]) == 3
    assert all(math.isfinite(value) for value in online_run["metrics"].values())
    assert online_run["train_sps"] > 0


def test_online_run_logs_and_switches_sqt_on(online_run):
    tags = scalars(online_run["run_dir"])
    for key in ("charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/eval_return",
                "charts/normalized_score", "charts/q_bias", "charts/sqt_alpha", "losses/qf1_values",
                "losses/qf2_values", "losses/qf_loss", "losses/actor_loss", "losses/sqt_std",
                "losses/sqt_penalty", "losses/ent_coef", "losses/ent_coef_loss",
                "losses/q_ensemble_mean", "losses/q_ensemble_std"):  # fmt: skip
        assert key in tags, key
    for key, values in tags.items():
        assert all(math.isfinite(v) for v in values.values()), key
    # Logged at steps 1000 (last update at step 999 < t_switch) and 2000 (after it).
    assert tags["losses/sqt_penalty"][1000] == 0.0 and tags["charts/sqt_alpha"][1000] == 0.0
    assert tags["losses/sqt_penalty"][2000] > 0.0 and tags["charts/sqt_alpha"][2000] == pytest.approx(0.01)
    assert tags["losses/sqt_std"][1000] > 0.0


def test_saved_actor_loads(online_run):
    actor = algo.load_actor(online_run["run_dir"] / "model.pt")
    obs = torch.randn(5, OBS_DIM)
    action = actor.act(obs)
    assert action.shape == (5, ACT_DIM) and action.abs().max() <= 1.0
    ckpt = torch.load(online_run["run_dir"] / "model.pt", weights_only=False)
    assert {"qf", "qf_target", "log_ent_coef", "q_optimizer", "num_updates"} <= set(ckpt)
    assert ckpt["num_updates"] == 1500 * 2  # steps 500..1999, utd_ratio 2


def test_same_seed_same_returns(in_tmp):
    def run() -> list[str]:
        args = algo.Args(total_timesteps=400, learning_starts=200, eval_freq=200, eval_episodes=1,
                         batch_size=16, num_q=4, utd_ratio=2, t_switch=300)  # fmt: skip
        return [row["return_mean"] for row in read_evaluations(algo.train(args)["run_dir"])]

    first = run()
    assert len(first) == 3 and first == run()


@pytest.mark.parametrize("source", ["d4rl", "minari"])
def test_offline_smoke(source, in_tmp, request):
    dataset = str(request.getfixturevalue("d4rl_hdf5" if source == "d4rl" else "minari_id"))
    args = algo.Args(offline=True, dataset=dataset, total_timesteps=200, eval_freq=100, eval_episodes=1,
                     batch_size=32, num_q=5, utd_ratio=2, t_switch=100, save_model=True)  # fmt: skip
    result = algo.train(args)
    config = json.loads((result["run_dir"] / "config.json").read_text())
    assert config["algorithm"] == "REDQ+BC+SQT" and config["args"]["env_id"] == "Hopper-v5"
    assert [e["step"] for e in result["evaluations"]] == [0, 100, 200]
    assert all(e["normalized_score"] is not None for e in result["evaluations"])
    assert all(math.isfinite(value) for value in result["metrics"].values())
    assert result["metrics"]["losses/sqt_penalty"] > 0  # gradient steps 100..199 are past t_switch
    actor = algo.load_actor(result["run_dir"] / "model.pt")
    assert not torch.equal(actor.obs_mean, torch.zeros(OBS_DIM))  # normalization travels with it


# ---------------------------------------------------------------------------------------------
# Bad input: one line on stderr, exit 2, no run directory
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--env-id", "NoSuchEnv-v0"], "unknown environment id"),
        (["--env-id", "CartPole-v1"], "Discrete action space"),
        (["--alpha", "-1"], "--alpha must be >= 0"),
        (["--alpha", "nan"], "--alpha must be >= 0"),
        (["--t-switch", "-1"], "--t-switch must be >= 0"),
        (["--total-timesteps", "0"], "--total-timesteps must be >= 1"),
        (["--num-q", "1", "--num-min", "1"], "--num-q must be >= 2"),
        (["--num-min", "0"], "--num-min must be in [1, --num-q = 10]"),
        (["--num-q", "3", "--num-min", "4"], "--num-min must be in [1, --num-q = 3]"),
        (["--utd-ratio", "0"], "--utd-ratio must be >= 1"),
        (["--ent-coef", "-0.1"], "--ent-coef must be"),
        (["--offline"], "--offline needs --dataset"),
        (["--dataset", "x.hdf5"], "--dataset is only used with --offline"),
        (["--offline", "--dataset", "missing_medium-v2.hdf5"], "does not exist"),
    ],
)
def test_bad_input(argv, expected, in_tmp, capsys):
    assert_cli_error(algo.main, argv, capsys, expected)


@pytest.mark.parametrize(
    "name, expected",
    [
        ("missing_key", "missing required key"),
        ("length_mismatch", "different lengths"),
        ("nan", "NaN or inf"),
        ("size_mismatch", "do not match"),
    ],
)
def test_bad_dataset(name, expected, episodes, in_tmp, capsys):
    obs = np.concatenate([ep["observations"][:-1] for ep in episodes])
    rewards = np.concatenate([ep["rewards"] for ep in episodes])
    replace = {
        "missing_key": {"rewards": None},
        "length_mismatch": {"rewards": rewards[:-1]},
        "nan": {"rewards": np.where(np.arange(len(rewards)) == 7, np.nan, rewards)},
        "size_mismatch": {"observations": obs[:, :5]},
    }[name]
    path = write_d4rl_hdf5(in_tmp / f"hopper_{name}-v2.hdf5", episodes, **replace)
    assert_cli_error(algo.main, ["--offline", "--dataset", str(path)], capsys, expected)


def test_cli_subprocess_exit_code(in_tmp):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "redq_sqt.py"), "--alpha", "-1"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: --alpha must be >= 0, got -1.0"]
    assert "Traceback" not in proc.stderr
    assert not Path("runs").exists()
