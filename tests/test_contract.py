"""What every script promises, checked on all four: SQT's penalty and schedule, the published
hyperparameters as defaults, the uniform replay buffer (TD3, MaxMin, REDQ), time limits that are
not terminal, SQT's clock in each loop, the outputs of an online smoke run and of offline runs on
D4RL and Minari data, the one-line actor loader, determinism, and every bad input (in-process and
from a real command line).

Where the scripts legitimately differ, the difference is a field of SCRIPTS, not a branch."""

from __future__ import annotations

import importlib
import json
import math
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import sqt_test_envs
import torch
from conftest import (
    BAD_DATASETS,
    ROOT,
    SMOKE,
    SMOKE_OVERRIDES,
    assert_cli_error,
    read_csv,
    read_scalars,
    saved_buffer,
)

import common

SAC_KEYS = ("losses/ent_coef", "losses/ent_coef_loss", "losses/q_ensemble_mean", "losses/q_ensemble_std")
TINY_TD7 = dict(hidden_dim=32, zs_dim=32, batch_size=32)


@dataclass(frozen=True)
class Script:
    name: str
    algorithm: str
    # The smoke run (conftest.SMOKE + SMOKE_OVERRIDES): its alpha and where that came from, the
    # other sources and config args it records, the TensorBoard keys only it logs, and what its
    # model.pt holds.
    smoke_alpha: float
    alpha_source: str
    ckpt_keys: frozenset[str]
    extra_sources: dict = field(default_factory=dict)
    config_args: dict = field(default_factory=dict)
    extra_keys: tuple[str, ...] = ()
    ckpt_values: dict = field(default_factory=dict)
    # Offline runs: the small sizes they use, the config args they record, whether the saved actor
    # carries the dataset's state mean (else raw states: mean 0), and the paper's (alpha, t_switch)
    # for Hopper that a run without --alpha/--t-switch resolves.
    small: dict = field(default_factory=dict)
    offline_config_args: dict = field(default_factory=dict)
    offline_normalizes: bool = True
    paper_hopper: tuple[float, int] = (0.01, 500_000)
    # The determinism runs (each script's own, sized to its speed).
    determinism: dict = field(default_factory=dict)


SCRIPTS = {
    s.name: s
    for s in [
        Script(
            "td3_sqt", "TD3", smoke_alpha=0.3, alpha_source="command line",
            ckpt_keys=frozenset({"qf", "qf_target", "actor_target", "actor_optimizer", "q_optimizer"}),
            ckpt_values={"num_updates": 300},  # one update per env step 900..1199
            determinism=dict(total_timesteps=400, learning_starts=200, t_switch=300, alpha=0.5, eval_freq=200,
                             eval_episodes=2, batch_size=64),
        ),
        Script(
            "td7_sqt", "TD7", smoke_alpha=0.3, alpha_source="command line",
            config_args={"use_checkpoints": True},
            extra_keys=("losses/encoder_loss", "charts/checkpoint_return", "charts/value_min", "charts/value_max"),
            ckpt_keys=frozenset({"encoder", "fixed_encoder", "fixed_encoder_target", "qf_target", "checkpoint",
                                 "q_optimizer", "training_steps"}),
            small=TINY_TD7,
            # TD7's authors: no checkpoints offline, their lambda 0.1, raw states.
            offline_config_args={"use_checkpoints": False, "bc_alpha": 0.1, "normalize_states": False},
            offline_normalizes=False,
            paper_hopper=(0.01, 100_000),
            determinism=dict(total_timesteps=700, learning_starts=300, t_switch=500, alpha=0.5, eval_freq=350,
                             eval_episodes=2, **TINY_TD7),  # past TD7's first 250-step target copy
        ),
        Script(
            "maxmin_sqt", "MaxMin", smoke_alpha=0.01, alpha_source="paper Table 6 (MaxMin, Hopper)",
            extra_sources={"target_entropy": "REDQ's table"},
            config_args={"target_entropy": -1.0},  # REDQ's table, Hopper
            extra_keys=SAC_KEYS,
            ckpt_keys=frozenset({"qf", "qf_target", "log_ent_coef", "q_optimizer", "num_updates"}),
            ckpt_values={"num_updates": 300 * 2},  # steps 900..1199, utd_ratio 2
            small=dict(batch_size=32),
            determinism=dict(total_timesteps=400, learning_starts=200, eval_freq=200, eval_episodes=1,
                             batch_size=16, t_switch=300),
        ),
        Script(
            "redq_sqt", "REDQ", smoke_alpha=0.01, alpha_source="paper Table 6 (REDQ, Hopper)",
            extra_sources={"target_entropy": "REDQ's table", "utd_ratio": "command line"},
            config_args={"target_entropy": -1.0},
            extra_keys=SAC_KEYS,
            ckpt_keys=frozenset({"qf", "qf_target", "log_ent_coef", "q_optimizer", "num_updates"}),
            ckpt_values={"num_updates": 300 * 2},
            small=dict(batch_size=32, num_q=5, utd_ratio=2),
            determinism=dict(total_timesteps=400, learning_starts=200, eval_freq=200, eval_episodes=1,
                             batch_size=16, num_q=4, utd_ratio=2, t_switch=300),
        ),
    ]
}  # fmt: skip
assert list(SCRIPTS) == list(SMOKE_OVERRIDES)


@pytest.fixture(params=list(SCRIPTS), scope="module")
def script(request) -> Script:
    return SCRIPTS[request.param]


@pytest.fixture(scope="module")
def algo(script):
    return importlib.import_module(script.name)


def hopper_score(episode_return: float) -> float:
    """D4RL's normalization with Hopper's reference returns (random -20.272305, expert 3234.3)."""
    return 100 * (episode_return + 20.272305) / (3234.3 + 20.272305)


# --- sqt_std and the schedule ----------------------------------------------------------------
@pytest.mark.parametrize(
    ("next_qs", "expected"),
    [
        # N = 2: the Bessel-corrected std of two values is |q1 - q2| / sqrt(2): sqrt(2) and 0 here,
        (torch.tensor([[[1.0], [2.0]], [[3.0], [2.0]]]), (math.sqrt(2) + 0) / 2),
        # and 3 / sqrt(2) and 0 here.
        (torch.tensor([[[1.0], [2.0]], [[4.0], [2.0]]]), (3 / math.sqrt(2) + 0) / 2),
        # N = 3: std(1, 2, 3) = 1; (0, 0, 6): mean 2, var (4 + 4 + 16) / 2 = 12, std sqrt(12).
        (torch.tensor([[[1.0], [0.0]], [[2.0], [0.0]], [[3.0], [6.0]]]), (1.0 + math.sqrt(12)) / 2),
    ],
)
def test_sqt_std_hand_values(algo, next_qs, expected):
    std = algo.sqt_std(next_qs)
    assert std.shape == ()
    assert std.item() == pytest.approx(expected, rel=1e-6)


def test_sqt_std_has_no_gradient(algo):
    assert not algo.sqt_std(torch.randn(2, 8, 1, requires_grad=True)).requires_grad
    qs = torch.tensor([[[1.0], [0.0]], [[2.0], [0.0]], [[3.0], [6.0]]], requires_grad=True)
    assert not algo.sqt_std(qs).requires_grad


# (step, alpha, t_switch, ramp_steps) -> coefficient
COEFFICIENTS = [
    ((999, 0.5, 1000, 0), 0.0),
    ((1000, 0.5, 1000, 0), 0.5),
    ((10**6, 0.5, 1000, 0), 0.5),
    # Ramp: 0 at t_switch, linear, alpha from t_switch + ramp_steps on.
    ((999, 0.5, 1000, 100), 0.0),
    ((1000, 0.5, 1000, 100), 0.0),
    ((1025, 0.5, 1000, 100), 0.125),
    ((1050, 0.5, 1000, 100), 0.25),
    ((1100, 0.5, 1000, 100), 0.5),
    ((5000, 0.5, 1000, 100), 0.5),
    ((100, 0.5, 100, 10), 0.0),
    ((105, 0.5, 100, 10), 0.25),
    ((150, 0.5, 100, 10), 0.5),
]


def test_sqt_coefficient_switch_and_ramp(algo):
    for call, expected in COEFFICIENTS:
        # abs=0: the zeros must be exactly 0 (before the switch SQT is off, not nearly off).
        assert algo.sqt_coefficient(*call) == pytest.approx(expected, abs=0), call


# --- the published hyperparameters are the defaults ------------------------------------------
# What the published implementations use (shared/REFERENCE.md), per script, with the evaluation
# protocol of TD3's authors and SQT's defaults (None: the paper's tables); REDQ's utd_ratio None is
# 20 online and 1 offline (test_sac.py::test_redq_utd_ratio_is_one_offline_unless_given).
EVALUATION = dict(eval_freq=5000, eval_episodes=10, total_timesteps=1_000_000, buffer_size=1_000_000)
SQT_DEFAULTS = dict(alpha=None, t_switch=None, alpha_ramp_steps=0, sqt_form="bootstrap")
SAC_DEFAULTS = dict(learning_rate=3e-4, gamma=0.99, tau=0.005, batch_size=256, learning_starts=5000, ent_coef=None,
                    target_entropy=None, bc_alpha=2.5, normalize_states=True)  # fmt: skip
PUBLISHED = {
    "td3_sqt": dict(learning_rate=3e-4, gamma=0.99, tau=0.005, batch_size=256, learning_starts=25_000,
                    exploration_noise=0.1, policy_noise=0.2, noise_clip=0.5, policy_frequency=2, bc_alpha=2.5,
                    normalize_states=True),
    "td7_sqt": dict(learning_rate=3e-4, gamma=0.99, batch_size=256, learning_starts=25_000, exploration_noise=0.1,
                    policy_noise=0.2, noise_clip=0.5, policy_frequency=2, target_update_rate=250, lap_alpha=0.4,
                    min_priority=1.0, zs_dim=256, hidden_dim=256, use_checkpoints=True, max_eps_when_checkpointing=20,
                    steps_before_checkpointing=750_000, reset_weight=0.9, bc_alpha=0.1, normalize_states=False),
    "maxmin_sqt": dict(SAC_DEFAULTS, num_q=3, utd_ratio=1),
    "redq_sqt": dict(SAC_DEFAULTS, num_q=10, num_min=2, utd_ratio=None),
}  # fmt: skip


def test_published_hyperparameters_are_the_defaults(script, algo):
    args = algo.Args()
    expected = {**PUBLISHED[script.name], **EVALUATION, **SQT_DEFAULTS}
    assert {name: getattr(args, name) for name in expected} == expected


# checkpoint.pt's default interval in steps: common.RunArgs' 10,000, sooner where a step costs more (a TD7
# step, REDQ's 20 critic updates): the defaults docs/long-runs.md gives and prices.
CHECKPOINT_FREQ = {"td3_sqt": 10_000, "td7_sqt": 5_000, "maxmin_sqt": 10_000, "redq_sqt": 1_000}


def test_each_scripts_checkpoint_interval_default(script, algo):
    assert algo.Args().checkpoint_freq == CHECKPOINT_FREQ[script.name]


# --- the uniform replay buffer (TD3, MaxMin, REDQ; TD7's LAP buffer is in test_td7.py) ---------
@pytest.mark.parametrize("name", ["td3_sqt", "maxmin_sqt", "redq_sqt"])
def test_replay_buffer_rows_ring_and_uniform_sample(name):
    """Transition k is obs = k, action = -k, reward = 10 k, next_obs = k + 0.5, done = k odd. A
    buffer of 4 holds the first 3 in rows 0-2, then after 6 the ring's 4, 5, 2, 3; a sample is the
    rows at torch.randint(0, size) (uniform over the filled part): replayed from the same seed."""
    algo = importlib.import_module(name)
    rb = algo.ReplayBuffer(2, 1, 4, torch.device("cpu"))

    def add(k: int) -> None:
        rb.add(np.full(2, float(k)), np.array([-float(k)]), 10.0 * k, np.full(2, k + 0.5), bool(k % 2))

    for k in range(3):
        add(k)
    torch.manual_seed(7)
    obs, actions, rewards, next_obs, dones = rb.sample(50)
    torch.manual_seed(7)
    rows = torch.randint(0, 3, (50,)).float()
    assert torch.equal(obs[:, 0], rows) and torch.equal(actions[:, 0], -rows) and torch.equal(rewards[:, 0], 10 * rows)
    assert torch.equal(next_obs[:, 1], rows + 0.5) and torch.equal(dones[:, 0], rows % 2)
    assert set(rows.tolist()) == {0.0, 1.0, 2.0}
    for k in range(3, 6):
        add(k)
    assert (rb.size, rb.ptr) == (4, 2)
    assert rb.obs[:, 0].tolist() == [4.0, 5.0, 2.0, 3.0] and rb.dones[:, 0].tolist() == [0.0, 1.0, 0.0, 1.0]
    torch.manual_seed(8)
    obs = rb.sample(50)[0]
    torch.manual_seed(8)
    assert torch.equal(obs[:, 0], rb.obs[torch.randint(0, 4, (50,)), 0])
    # Offline: the dataset's columns, terminals as done.
    states = np.arange(12.0, dtype=np.float32).reshape(6, 2)
    data = common.OfflineDataset(observations=states, actions=-np.arange(6.0, dtype=np.float32)[:, None],
                                 rewards=10 * np.arange(6.0, dtype=np.float32), next_observations=states + 0.5,
                                 terminals=np.array([0, 0, 1, 0, 0, 1], np.float32), source="test")  # fmt: skip
    rb = algo.ReplayBuffer.from_dataset(data, torch.device("cpu"))
    assert (rb.size, rb.capacity) == (6, 6)
    for name, column in zip(rb.FIELDS, (states, data.actions, data.rewards[:, None], states + 0.5,
                                         data.terminals[:, None]), strict=True):  # fmt: skip
        assert torch.equal(getattr(rb, name), torch.from_numpy(column)), name


# --- time limits are not terminal ------------------------------------------------------------
TIME_LIMIT_RUN = {
    "td3_sqt": {},
    "td7_sqt": dict(hidden_dim=16, zs_dim=8),
    "maxmin_sqt": dict(num_q=3),
    "redq_sqt": dict(num_q=3, utd_ratio=1),
}


def test_time_limits_are_not_terminal_and_keep_the_true_final_state(script, recording_run):
    """On RecordingBoxTimeLimit (even episodes terminate after 5 steps, odd ones run into the limit
    of 7): the buffer's done is 1 exactly on the terminating steps, 0 on the truncated ones, and
    every transition's next state is the env's true next observation (t + 1 of its episode), the
    final one of a truncated episode included, not the next episode's first."""
    result, steps, _ = recording_run(script.name, env_id="sqt_test_envs:RecordingBoxTimeLimit-v0",
                                     **TIME_LIMIT_RUN[script.name])  # fmt: skip
    buffer = saved_buffer(result["run_dir"])
    assert len(steps) == 20 and buffer["dones"].shape == (20, 1)
    np.testing.assert_array_equal(buffer["dones"][:, 0].numpy(), [float(end) for _, _, end in steps])
    ends = [4, 11, 16]  # episodes: 5 steps terminated, 7 truncated, 5 terminated, then 3 of the next
    assert [t for t, (_, _, end) in enumerate(steps) if end] == [4, 16]
    for t, (obs, _, _) in enumerate(steps):
        k = round((obs[0] + 1) / 0.3)  # the step within its episode
        true_next = np.array([0.3 * (k + 1) - 1, 0.5 * (-1) ** (k + 1), 1.0], np.float32)
        np.testing.assert_allclose(buffer["obs"][t].numpy(), obs, rtol=0, atol=1e-7)
        np.testing.assert_allclose(buffer["next_obs"][t].numpy(), true_next, rtol=0, atol=1e-6)
        assert (k == 0) == (t == 0 or t - 1 in ends)


def test_an_online_buffer_holds_at_most_total_timesteps_transitions(script, recording_run):
    """The replay buffer's capacity is min(--buffer-size, --total-timesteps): a 20-step run allocates its 20
    rows, not the default 1,000,000 (on a GPU, memory the run never uses)."""
    result, _, _ = recording_run(script.name, **TIME_LIMIT_RUN[script.name])
    assert saved_buffer(result["run_dir"])["capacity"] == 20


# The first step the policy acts in (online): learning_starts; TD7 the step after the first episode
# end at or after it (episodes of 5 steps: the end at step 9).
POLICY_FROM = {"td7_sqt": 10}


def test_random_actions_until_the_policy_acts_are_the_seeded_action_spaces_samples(script, recording_run):
    """Before the policy acts (learning_starts 8) each action is the training env's action space's
    next sample, that space seeded with the run's seed (3); the step the policy takes over is not."""
    _, steps, _ = recording_run(script.name, **TIME_LIMIT_RUN[script.name])
    space = gymnasium.spaces.Box(sqt_test_envs.RecordingBox.LOW.astype(np.float32),
                                 sqt_test_envs.RecordingBox.HIGH.astype(np.float32))  # fmt: skip
    space.seed(3)
    samples = [space.sample() for _ in range(len(steps))]
    first = POLICY_FROM.get(script.name, 8)
    for t in range(first):
        np.testing.assert_array_equal(steps[t][1], samples[t].astype(np.float64))
    assert not np.array_equal(steps[first][1], samples[first].astype(np.float64))


# Steps whose end trains (online): every step from learning_starts; TD7 (policy checkpoints) in
# bursts at the episode ends after its policy starts acting (step 10: episodes of 5 steps).
TRAINING_STEPS = {"td7_sqt": [14, 19]}


def test_sqt_clock_is_the_environment_step_at_which_an_update_runs(script, algo, recording_run):
    """t_switch 12, alpha 0.5 ramped over 4 steps, an evaluation after every step: each evaluation's
    alpha (the latest update's) is sqt_coefficient at the environment step that update ran in,
    0 before any update; all utd_ratio updates of a step, and all of a TD7 burst, share it."""
    result, _, _ = recording_run(script.name, t_switch=12, alpha=0.5, alpha_ramp_steps=4, eval_freq=1,
                                 **TIME_LIMIT_RUN[script.name])  # fmt: skip
    rows = read_csv(result["run_dir"] / "evaluations.csv")
    assert [int(r["step"]) for r in rows] == list(range(21))
    trained = TRAINING_STEPS.get(script.name, list(range(8, 20)))
    for r in rows:
        done = [g for g in trained if g < int(r["step"])]
        expected = algo.sqt_coefficient(done[-1], 0.5, 12, 4) if done else 0.0
        assert float(r["alpha"]) == expected, r["step"]
    assert {float(r["alpha"]) for r in rows} >= {0.0, 0.5}


def test_sqt_clock_offline_is_the_gradient_step(script, algo, in_tmp, box_hdf5):
    """Offline (one gradient step per step, from step 0), t_switch 0, alpha 0.5 ramped over 4
    steps, an evaluation after every step: each evaluation's alpha is sqt_coefficient at the
    gradient step just made (0.125 after step 1: the updates start at step 0)."""
    algo.train(algo.Args(offline=True, dataset=str(box_hdf5[0]), env_id="sqt_test_envs:RecordingBox-v0",
                         total_timesteps=10, t_switch=0, alpha=0.5, alpha_ramp_steps=4, eval_freq=1, eval_episodes=1,
                         batch_size=4, run_dir="run", **TIME_LIMIT_RUN[script.name]))  # fmt: skip
    rows = read_csv(Path("run") / "evaluations.csv")
    assert [int(r["step"]) for r in rows] == list(range(11))
    for r in rows:
        k = int(r["step"])
        assert float(r["alpha"]) == (algo.sqt_coefficient(k - 1, 0.5, 0, 4) if k else 0.0), k


# --- the online smoke run --------------------------------------------------------------------
@pytest.fixture(scope="module")
def online_run(script, smoke_run) -> dict:
    return smoke_run(script.name)


def test_online_run_writes_every_output(script, online_run):
    run_dir = online_run["run_dir"]
    assert run_dir.parent.name == "runs" and run_dir.name.startswith(f"Hopper-v5__{script.name}__1__")
    assert {"config.json", "evaluations.csv", "model.pt"} <= {p.name for p in run_dir.iterdir()}
    assert any(p.name.startswith("events.out.tfevents") for p in run_dir.iterdir())
    config = json.loads((run_dir / "config.json").read_text())
    assert config["algorithm"] == f"{script.algorithm}+SQT"
    assert config["args"]["alpha"] == script.smoke_alpha and config["args"]["t_switch"] == SMOKE["t_switch"]
    assert {k: config["args"][k] for k in script.config_args} == script.config_args
    updates = (SMOKE["total_timesteps"] - SMOKE["learning_starts"]) * SMOKE_OVERRIDES[script.name].get("utd_ratio", 1)
    eager = (
        f"default: {updates:,} critic updates, fewer than the {common.COMPILE_FROM_UPDATES:,} from which compiling pays"
    )
    assert config["sources"] == {"alpha": script.alpha_source, "t_switch": "command line", "env_id": "default",
                                 "compile": eager, **script.extra_sources}  # fmt: skip
    assert config["args"]["compile"] is False
    assert set(config["versions"]) >= {"python", "torch", "gymnasium", "mujoco"}
    rows = read_csv(run_dir / "evaluations.csv")
    assert list(rows[0]) == common.EVAL_COLUMNS
    assert [int(r["step"]) for r in rows] == [0, 1000, 1200]
    assert len(online_run["evaluations"]) == 3
    for r in rows:
        for key in ("return_mean", "return_std", "q_estimate", "mc_return", "wall_time_s"):
            assert math.isfinite(float(r[key]))
        assert r["normalized_score"] == ""  # D4RL scores are for offline runs
    assert all(math.isfinite(v) for v in online_run["metrics"].values())
    assert online_run["train_sps"] > 0


def test_online_run_logs_losses_and_penalty_switch(script, online_run):
    scalars = read_scalars(online_run["run_dir"])
    keys = ("charts/episodic_return", "charts/episodic_length", "charts/SPS", "charts/eval_return", "charts/q_bias",
            "charts/sqt_alpha", "losses/qf1_values", "losses/qf2_values", "losses/qf_loss", "losses/actor_loss",
            "losses/sqt_std", "losses/sqt_penalty", *script.extra_keys)  # fmt: skip
    for key in keys:
        assert key in scalars, key
    assert "charts/normalized_score" not in scalars
    for key, values in scalars.items():
        assert all(math.isfinite(v) for v in values.values()), key
    # Logged at step 1000 from updates before env step 1000 (< t_switch), at the last step, 1200, from later ones.
    alpha = script.smoke_alpha
    assert scalars["losses/sqt_penalty"][1000] == 0.0 and scalars["charts/sqt_alpha"][1000] == 0.0
    assert scalars["losses/sqt_std"][1000] > 0.0
    assert scalars["charts/sqt_alpha"][1200] == pytest.approx(alpha)
    assert scalars["losses/sqt_penalty"][1200] == pytest.approx(alpha * scalars["losses/sqt_std"][1200], rel=1e-5)
    assert scalars["losses/sqt_penalty"][1200] > 0.0
    assert online_run["metrics"]["losses/sqt_penalty"] > 0.0


def test_saved_model_loads_with_one_line(script, algo, online_run):
    actor = algo.load_actor(online_run["run_dir"] / "model.pt")
    with pytest.raises(
        ValueError, match=r"is a run's checkpoint.pt \(for --resume\), not the model.pt of --save-model"
    ):
        algo.load_actor(online_run["run_dir"] / "checkpoint.pt")  # KeyError: 'obs_dim' before
    action = actor.act(torch.randn(4, 11))
    assert action.shape == (4, 3) and action.abs().max() <= 1.0
    obs = np.random.default_rng(0).normal(size=(4, 11))  # float64, as a MuJoCo environment gives it
    assert torch.equal(actor.act(obs), actor.act(torch.as_tensor(obs, dtype=torch.float32)))
    # One observation as the environment gives it, straight back into env.step: no batch axis, no gradient.
    env = gymnasium.make("Hopper-v5")
    single = actor.act(env.reset(seed=0)[0])
    assert single.shape == (3,) and not single.requires_grad
    env.step(single.numpy())
    torch.testing.assert_close(actor.act(obs[0]), actor.act(obs)[0], rtol=1e-6, atol=1e-6)
    ckpt = torch.load(online_run["run_dir"] / "model.pt", weights_only=True)
    assert script.ckpt_keys <= set(ckpt)
    assert {k: ckpt[k] for k in script.ckpt_values} == script.ckpt_values


# --- offline runs ----------------------------------------------------------------------------
def offline_run(script, algo, dataset: str, **overrides) -> dict:
    args = algo.Args(offline=True, dataset=dataset, total_timesteps=200, eval_freq=100, eval_episodes=1,
                     save_model=True, **script.small, **overrides)  # fmt: skip
    return algo.train(args)


def assert_offline_outputs(script, algo, result, dataset: str, env_id: str, env_source: str, data_source: str) -> None:
    config = json.loads((result["run_dir"] / "config.json").read_text())
    assert config["algorithm"] == f"{script.algorithm}+BC+SQT"
    assert config["args"]["env_id"] == env_id and config["sources"]["env_id"] == env_source
    assert config["dataset"]["source"] == data_source
    assert {k: config["args"][k] for k in script.offline_config_args} == script.offline_config_args
    rows = read_csv(result["run_dir"] / "evaluations.csv")
    assert [int(r["step"]) for r in rows] == [0, 100, 200]
    for r in rows:  # normalized with D4RL's Hopper reference returns
        assert float(r["normalized_score"]) == pytest.approx(hopper_score(float(r["return_mean"])), abs=1e-3)
    assert all(math.isfinite(v) for v in result["metrics"].values())
    assert "losses/actor_loss" in result["metrics"]
    # The saved actor carries the state normalization the run trained with.
    actor = algo.load_actor(result["run_dir"] / "model.pt")
    data = common.load_offline_dataset(dataset)
    expected_mean = data.observations.mean(0) if script.offline_normalizes else np.zeros(11)
    np.testing.assert_allclose(actor.obs_mean.numpy(), expected_mean, rtol=1e-5, atol=1e-6)


def test_offline_run_on_d4rl_file(script, algo, in_tmp, d4rl_hdf5):
    result = offline_run(script, algo, str(d4rl_hdf5), t_switch=100)
    # D4RL data is evaluated on the v4 environment it was recorded on (common.D4RL_ENV_VERSION).
    assert_offline_outputs(
        script,
        algo,
        result,
        str(d4rl_hdf5),
        "Hopper-v4",
        "D4RL file name (v4: the dynamics D4RL was recorded on)",
        f"D4RL HDF5 file {d4rl_hdf5}",
    )
    assert result["metrics"]["losses/sqt_penalty"] > 0  # gradient step 199 >= t_switch 100


def test_offline_run_on_minari_dataset(script, algo, in_tmp, minari_id):
    result = offline_run(script, algo, minari_id)
    assert_offline_outputs(
        script, algo, result, minari_id, "Hopper-v5", "Minari dataset spec", f"Minari dataset {minari_id}"
    )
    # The paper's Hopper values (Tables 5 and 6); its t_switch is not reached in 200 steps.
    assert (result["alpha"], result["t_switch"]) == script.paper_hopper
    assert result["metrics"]["losses/sqt_penalty"] == 0.0


def test_offline_without_normalize_states_leaves_the_states_raw(script, algo, offline_recording_run):
    """--no-normalize-states: the saved policy's state map is the identity (mean 0, std 1), so it trains and
    acts on the raw states, whatever the script's default (on for TD3, MaxMin and REDQ, off for TD7)."""
    small = {
        "td3_sqt": {},
        "td7_sqt": {"hidden_dim": 16, "zs_dim": 8},
        "maxmin_sqt": {"num_q": 3},
        "redq_sqt": {"num_q": 3},
    }
    result, _ = offline_recording_run(script.name, normalize_states=False, **small[script.name])
    actor = algo.load_actor(result["run_dir"] / "model.pt")
    assert torch.equal(actor.obs_mean, torch.zeros(3)) and torch.equal(actor.obs_std, torch.ones(3))


# --- --run-dir -------------------------------------------------------------------------------
def test_run_dir_flag_puts_the_run_there(script, algo, in_tmp):
    run_dir = in_tmp / "sweep" / "seed_1"  # parents made as needed
    result = algo.train(algo.Args(total_timesteps=60, learning_starts=20, eval_freq=30, eval_episodes=1,
                                  run_dir="sweep/seed_1", **script.small))  # fmt: skip
    assert result["run_dir"] == run_dir
    # config.json records where the run is, not the relative path it was given as.
    assert json.loads((run_dir / "config.json").read_text())["args"]["run_dir"] == str(run_dir)
    assert {"config.json", "evaluations.csv"} <= {p.name for p in run_dir.iterdir()}
    assert [int(r["step"]) for r in read_csv(run_dir / "evaluations.csv")] == [0, 30, 60]
    assert not (in_tmp / "runs").exists()


def test_run_dir_flag_refuses_a_used_directory(algo, in_tmp, capsys):
    used = in_tmp / "used"
    used.mkdir()
    (used / "evaluations.csv").write_text("step\n")
    assert_cli_error(algo.main, ["--run-dir", str(used)], capsys, f"--run-dir {used} already holds files")
    assert [p.name for p in used.iterdir()] == ["evaluations.csv"]
    (in_tmp / "afile").write_text("")
    assert_cli_error(algo.main, ["--run-dir", "afile"], capsys, "--run-dir afile is a file, not a directory")


# --- determinism -----------------------------------------------------------------------------
def test_same_seed_gives_identical_evaluations(script, algo, in_tmp):
    first = algo.train(algo.Args(**script.determinism))
    second = algo.train(algo.Args(**script.determinism))
    returns = [[r["return_mean"] for r in read_csv(res["run_dir"] / "evaluations.csv")] for res in (first, second)]
    # One evaluation at step 0 and one every eval_freq steps.
    assert len(returns[0]) == script.determinism["total_timesteps"] // script.determinism["eval_freq"] + 1
    assert returns[0] == returns[1]
    assert first["metrics"] == second["metrics"]
    other = algo.train(algo.Args(**{**script.determinism, "seed": 2}))
    assert other["metrics"] != first["metrics"]


def test_the_last_step_is_evaluated_whatever_the_eval_freq(script, algo, in_tmp):
    """An evaluation at step 0, every eval_freq steps, and at the end when eval_freq does not divide the run: the
    footer's and a report's last evaluation is of the final policy."""
    result = algo.train(algo.Args(env_id="sqt_test_envs:RecordingBox-v0", total_timesteps=20, learning_starts=8,
                                  batch_size=4, eval_freq=15, eval_episodes=1, run_dir="run",
                                  **TIME_LIMIT_RUN[script.name]))  # fmt: skip
    assert [int(r["step"]) for r in read_csv(Path("run") / "evaluations.csv")] == [0, 15, 20]
    assert [e["step"] for e in result["evaluations"]] == [0, 15, 20]


# --- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--env-id", "NoSuchEnv-v0"], "unknown environment id 'NoSuchEnv-v0'"),
        (["--env-id", "CartPole-v1"], "Discrete action space"),
        (["--alpha", "-0.1"], "--alpha must be >= 0, got -0.1"),
        (["--alpha", "-1"], "--alpha must be >= 0, got -1.0"),
        (["--alpha", "nan"], "--alpha must be finite and >= 0, got nan"),
        (["--t-switch", "-5"], "--t-switch must be >= 0, got -5"),
        (["--total-timesteps", "0"], "--total-timesteps must be >= 1, got 0"),
        (["--offline"], "--offline needs --dataset"),
        (["--dataset", "x.hdf5"], "--dataset is only used with --offline"),
        (["--offline", "--dataset", "no/such/file.hdf5"], "does not exist"),
        (["--offline", "--dataset", "missing_medium-v2.hdf5"], "does not exist"),
        (["--offline", "--dataset", "nobody/nothing-v0"], "neither a file, a directory, nor a Minari dataset"),
    ],
)
def test_bad_input(algo, in_tmp, capsys, argv, expected):
    assert_cli_error(algo.main, argv, capsys, expected)


@pytest.mark.parametrize("name", list(BAD_DATASETS))
def test_bad_dataset(algo, in_tmp, capsys, bad_datasets, name):
    extra, expected = BAD_DATASETS[name]
    assert_cli_error(algo.main, ["--offline", "--dataset", str(bad_datasets[name]), *extra], capsys, expected)


@pytest.fixture(scope="module", autouse=True)
def cli_runs(tmp_path_factory):
    """`python X.py --alpha -1` for all four scripts, started together before this module's first
    test: each is mostly interpreter start-up and imports, and the tests pin torch to one thread,
    so they run on the otherwise idle core instead of one after another."""
    runs = {}
    for name in SCRIPTS:
        cwd = tmp_path_factory.mktemp(f"cli_{name}")
        proc = subprocess.Popen([sys.executable, str(ROOT / f"{name}.py"), "--alpha", "-1"], cwd=cwd,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
        runs[name] = (cwd, proc)
    yield runs
    for _, proc in runs.values():
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def test_bad_input_from_the_real_command_line(script, cli_runs):
    cwd, proc = cli_runs[script.name]
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert stderr.strip().splitlines() == ["error: --alpha must be >= 0, got -1.0"]
    assert "Traceback" not in stderr
    assert not (cwd / "runs").exists()
