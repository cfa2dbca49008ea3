"""What common.py measures and chooses for every script: the paper's alpha and t_switch tables, the
Q-bias over states with a nearly complete Monte Carlo return (and the returns it compares with, by
hand), D4RL's normalized score, SAC's target-entropy table, TD3+BC's state normalization, the
offline loaders (D4RL files, Minari datasets), the v4 environment for D4RL files, environment keywords as
bad input, and the video trigger of --capture-video."""

from __future__ import annotations

import csv
import dataclasses
import json
import random
import signal
import subprocess
import sys
import threading
import types
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch
from conftest import ROOT, assert_cli_error, read_csv

import common
import td3_sqt

GAMMA = 0.99
V = 1.0 / (1.0 - GAMMA)  # the infinite-horizon value of a reward of 1 per step


class ConstantRewardEnv(gym.Env):
    """Reward 1 on every step; the observation is the time step t, so a critic can be exact.
    `terminate_at`: the step count at which the episode terminates (None: never)."""

    def __init__(self, terminate_at: int | None = None):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.terminate_at = terminate_at
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        terminated = self.terminate_at is not None and self.t >= self.terminate_at
        return np.array([self.t], np.float32), 1.0, terminated, False, {}


def zero_policy(obs: np.ndarray) -> np.ndarray:
    return np.zeros(1, np.float32)


def test_complete_return_horizon():
    assert common.complete_return_horizon(0.99) == 459  # 0.99^459 = 0.00995, 0.99^458 = 0.01005
    assert 0.99**459 <= 0.01 < 0.99**458
    assert common.complete_return_horizon(0.9) == 44  # 0.9^44 = 0.0097, 0.9^43 = 0.0108
    assert common.complete_return_horizon(0.0) == 1
    assert common.complete_return_horizon(1.0) is None
    # A gamma near 1 was counted up one power at a time: 4.6e12 steps at 1 - 1e-12, a run that never evaluated.
    for gamma in (0.5, 0.95, 0.999, 0.999999, 1 - 1e-12, 0.01, 0.011):
        h = common.complete_return_horizon(gamma)
        assert gamma**h <= 0.01 and (h == 1 or gamma ** (h - 1) > 0.01), gamma  # the smallest such h


def test_a_run_directory_s_name_has_no_subdirectory(in_tmp, monkeypatch):
    """`--exp-name a/b` as `--env-id gymnasium/X` already was: one directory under runs/, not a nested one; a
    module's `:` (`--env-id mymodule:X`) goes too, as Windows refuses it in a name."""
    monkeypatch.setattr(common.time, "time", lambda: 1700000000.5)
    made = common.make_run_dir("gymnasium/Hopper-v5", "sweep/a", 3)
    assert made == Path("runs").resolve() / "gymnasium_Hopper-v5__sweep_a__3__1700000000" and made.is_dir()
    assert common.make_run_dir("gymnasium/Hopper-v5", "sweep/a", 3).name.endswith("__1700000000-2")
    assert (
        common.make_run_dir("sqt_test_envs:RecordingBox-v0", "a:b", 3).name
        == "sqt_test_envs_RecordingBox-v0__a_b__3__1700000000"
    )


def test_durations_as_the_footer_writes_them():
    assert [common._duration(s) for s in (12.34, 59.94, 59.97, 61.7, 3 * 3600 + 12 * 60 + 5)] == [
        "12.3s", "59.9s", "1m00s", "1m02s", "3h12m"
    ]  # fmt: skip


def test_q_bias_of_an_exact_critic_is_near_zero_under_a_time_limit():
    """A never-terminating env with a 1,000-step limit and a critic returning exactly V = 1/(1-gamma):
    averaged over every state the cut Monte Carlo returns would read about +10% of V; over the kept
    states the bias is within 1% of V."""
    env = gym.wrappers.TimeLimit(ConstantRewardEnv(), max_episode_steps=1000)
    ev = common.evaluate(env, zero_policy, lambda s: np.full((len(s), 1), V), seed=0, episodes=2,
                         gamma=GAMMA, score_env_id=None)  # fmt: skip
    assert ev.return_mean == 1000.0
    assert ev.bias_states == 2 * (1000 - 459 + 1)  # states with at least 459 rewards to go
    assert ev.q_estimate == pytest.approx(V)
    assert abs(ev.q_estimate - ev.mc_return) < 0.01 * V
    # The old rule, every state of the episode, is what the threshold rules out: +9.9% of V.
    to_go = 1000 - np.arange(1000)
    all_states_mc = (1.0 - GAMMA**to_go) / (1.0 - GAMMA)
    assert V - all_states_mc.mean() > 0.09 * V
    assert V - all_states_mc.mean() > 0.01 * V  # would fail the assertion above


def test_q_bias_of_a_terminating_episode_uses_every_state():
    """Episodes that terminate have complete returns from every state: all are kept, and an exact
    critic (the finite-horizon value (1 - gamma^(T - t)) / (1 - gamma)) has zero bias."""
    env = ConstantRewardEnv(terminate_at=50)

    def exact(states: np.ndarray) -> np.ndarray:
        return (1.0 - GAMMA ** (50 - states)) / (1.0 - GAMMA)

    ev = common.evaluate(env, zero_policy, exact, seed=0, episodes=3, gamma=GAMMA, score_env_id=None)
    assert ev.bias_states == 3 * 50
    assert ev.q_estimate == pytest.approx(ev.mc_return, rel=1e-6)  # float32 states
    assert ev.mc_return == pytest.approx(np.mean((1.0 - GAMMA ** (50 - np.arange(50))) / (1.0 - GAMMA)))


def test_no_complete_return_leaves_the_bias_empty(tmp_path):
    env = gym.wrappers.TimeLimit(ConstantRewardEnv(), max_episode_steps=100)  # 100 < 459 steps
    ev = common.evaluate(env, zero_policy, lambda s: np.full((len(s), 1), V), seed=0, episodes=1,
                         gamma=GAMMA, score_env_id=None)  # fmt: skip
    assert (ev.q_estimate, ev.mc_return, ev.bias_states) == (None, None, 0)
    with open(tmp_path / "evaluations.csv", "w", newline="") as f:
        csv.writer(f).writerows([common.EVAL_COLUMNS, common.eval_row(0, ev, 1.0, 0.25)])
    (row,) = read_csv(tmp_path / "evaluations.csv")
    # The columns added since the first ones come last, so old readers keep working.
    assert list(row) == common.EVAL_COLUMNS and common.EVAL_COLUMNS[-2:] == ["bias_states", "alpha"]
    assert (row["q_estimate"], row["mc_return"], row["bias_states"], row["alpha"]) == ("", "", "0", "0.25")
    assert float(row["return_mean"]) == 100.0


def test_complete_returns_by_hand():
    """gamma 0.5, rewards 1, 2, 3, 4: G3 = 4, G2 = 3 + 2 = 5, G1 = 2 + 2.5 = 4.5, G0 = 1 + 2.25 = 3.25.
    Terminated: all four; truncated with a horizon of 3: the states with 3 or more rewards to go;
    with SAC's entropy terms, those of the steps after the first: G2 = 3 + 0.5 (4 + 0.4)."""
    rewards, entropy = [1.0, 2.0, 3.0, 4.0], [0.1, 0.2, 0.3, 0.4]
    np.testing.assert_allclose(common.complete_returns(rewards, True, 0.5, 3), [3.25, 4.5, 5.0, 4.0], rtol=0, atol=0)
    np.testing.assert_allclose(common.complete_returns(rewards, False, 0.5, 3), [3.25, 4.5], rtol=0, atol=0)
    assert len(common.complete_returns(rewards, False, 0.5, None)) == 0
    g2 = 3 + 0.5 * (4 + 0.4)
    g1 = 2 + 0.5 * (g2 + 0.3)
    g0 = 1 + 0.5 * (g1 + 0.2)
    np.testing.assert_allclose(common.complete_returns(rewards, True, 0.5, 3, entropy), [g0, g1, g2, 4.0], rtol=1e-15)


def test_q_bias_is_the_mean_q_minus_the_mean_discounted_return_of_the_same_states():
    """A critic reading Q(s) = 10 t at step t of 3-step terminated episodes with rewards 1: the
    estimate is the mean of 0, 10, 20 and the return the mean of 1 + 0.99 + 0.99^2, 1 + 0.99, 1."""
    env = ConstantRewardEnv(terminate_at=3)
    ev = common.evaluate(env, zero_policy, lambda s: 10.0 * s, seed=0, episodes=2, gamma=GAMMA, score_env_id=None)
    assert (ev.return_mean, ev.return_std, ev.bias_states) == (3.0, 0.0, 6)
    assert ev.q_estimate == pytest.approx(10.0, rel=1e-6)
    assert ev.mc_return == pytest.approx(((1 + GAMMA + GAMMA**2) + (1 + GAMMA) + 1) / 3, rel=1e-12)
    scored = common.evaluate(env, zero_policy, lambda s: 10.0 * s, 0, 1, GAMMA, "Hopper-v5")
    assert scored.normalized_score == pytest.approx(100 * (3 + 20.272305) / (3234.3 + 20.272305), rel=1e-12)


class EpisodesOfLengths(ConstantRewardEnv):
    """ConstantRewardEnv whose k-th episode (from 0) terminates after lengths[k % len(lengths)] steps; it records
    the seed of every reset."""

    def __init__(self, lengths: list[int]):
        super().__init__()
        self.lengths, self.seeds = lengths, []

    def reset(self, *, seed=None, options=None):
        self.terminate_at = self.lengths[len(self.seeds) % len(self.lengths)]
        self.seeds.append(seed)
        return super().reset(seed=seed, options=options)


def test_only_each_evaluation_s_first_episode_is_seeded():
    """The first episode takes the seed (every evaluation starts alike), the others go on from its random stream
    (seeded alike, every episode would start from the same state)."""
    env = EpisodesOfLengths([3])
    for _ in range(2):
        common.evaluate(env, zero_policy, None, seed=5, episodes=3, gamma=GAMMA, score_env_id=None)
    assert env.seeds == [5, None, None, 5, None, None]


def test_evaluation_of_episodes_of_unequal_length_weighs_states_alike():
    """Terminated episodes of 1, 2 and 6 rewards of 1 and a critic Q(s) = t: the return's mean 3 and std
    (ddof 0) sqrt(14/3); Q's mean over the 9 states (0; 0, 1; 0..5) is 16/9, and the Monte Carlo return's
    mean is over the same 9 states, (1 - gamma^(T - t)) / (1 - gamma) each, not the mean of the episodes' means."""
    ev = common.evaluate(EpisodesOfLengths([1, 2, 6]), zero_policy, lambda s: s, 0, 3, GAMMA, None)
    assert (ev.return_mean, ev.bias_states) == (3.0, 9)
    assert ev.return_std == pytest.approx(np.sqrt(14 / 3), rel=1e-12)
    assert ev.q_estimate == pytest.approx(16 / 9, rel=1e-6)
    to_go = np.array([1, 2, 1, 6, 5, 4, 3, 2, 1])
    assert ev.mc_return == pytest.approx(np.mean((1 - GAMMA**to_go) / (1 - GAMMA)), rel=1e-12)


def test_q_bias_under_a_time_limit_reads_the_first_states():
    """A 460-step limit at gamma 0.99 (horizon 459): the states at t = 0 and 1 have 460 and 459 rewards to go,
    the only complete returns; Q(s) = t reads exactly those, mean 0.5."""
    env = gym.wrappers.TimeLimit(ConstantRewardEnv(), max_episode_steps=460)
    ev = common.evaluate(env, zero_policy, lambda s: s, seed=0, episodes=1, gamma=GAMMA, score_env_id=None)
    assert (ev.bias_states, ev.q_estimate) == (2, 0.5)
    assert ev.mc_return == pytest.approx(((1 - GAMMA**460) + (1 - GAMMA**459)) / 2 / (1 - GAMMA), rel=1e-12)


class RecordingStandIn(gym.Wrapper):
    """Counts episodes the way gymnasium's RecordVideo does (one per reset, from 0) and keeps, for
    each episode the trigger picked, how many frames it would hold (the reset's frame + one per
    step until the next reset)."""

    def __init__(self, env, video_folder, episode_trigger):
        super().__init__(env)
        self.trigger, self.episode_id, self.recorded = episode_trigger, -1, {}

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.episode_id += 1
        if self.trigger(self.episode_id):
            self.recorded[self.episode_id] = 1
        return out

    def step(self, action):
        out = self.env.step(action)
        if self.episode_id in self.recorded:
            self.recorded[self.episode_id] += 1
        return out


def test_capture_video_records_the_first_episode_of_each_evaluation(monkeypatch, tmp_path):
    monkeypatch.setattr(gym.wrappers, "RecordVideo", RecordingStandIn)
    env = common.record_first_episodes(ConstantRewardEnv(terminate_at=7), tmp_path, eval_episodes=3)
    for _ in range(4):  # four evaluations of three episodes
        common.evaluate(env, zero_policy, lambda s: np.zeros((len(s), 1)), 0, 3, GAMMA, None)
    assert env.episode_id == 4 * 3 - 1  # one reset per episode, none after the last
    assert env.recorded == {0: 8, 3: 8, 6: 8, 9: 8}  # every evaluation's first episode, whole


class RandomStartEnv(ConstantRewardEnv):
    """ConstantRewardEnv whose reset draws its start from np_random; each state is start + t + the actions so far
    + `offset`, and it keeps the dtype of every action it was given."""

    def __init__(self, offset: float = 0.0):
        super().__init__()
        self.offset, self.dtypes = offset, []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.start = float(self.np_random.uniform())
        return np.array([self.start + self.offset], np.float32), {}

    def step(self, action):
        self.dtypes.append(np.asarray(action).dtype)
        self.start += float(action[0])
        obs, *rest = super().step(action)
        return obs + self.start + self.offset, *rest


def test_a_replayed_episode_is_the_episode_and_its_random_streams_go_on_as_they_would_have(capsys):
    """--resume's replay of an episode whose reset took no seed (the second): the reset's random state, every
    action with its dtype, the observation, return and length, and both random streams as they were saved, so the
    next random action is the one the run would have taken; an environment that replays otherwise is warned of."""
    env = common.ReplayableEpisode(RandomStartEnv())
    env.action_space.seed(0)
    env.reset(seed=3)
    env.step(np.ones(1, np.float32))
    env.reset()  # the second episode: np_random's state goes on from the first
    for _ in range(2):
        env.step(env.action_space.sample())
    saved = env.state_dict()
    next_action = env.action_space.sample()
    replay = common.ReplayableEpisode(RandomStartEnv())
    replay.reset(seed=99)
    obs = replay.load_state_dict(saved)
    np.testing.assert_array_equal(obs, env.obs)
    assert (env.episode_return, env.episode_length) == (replay.episode_return, replay.episode_length) == (2.0, 2)
    assert replay.unwrapped.dtypes[-2:] == [np.dtype(np.float32)] * 2  # each action as it was passed
    np.testing.assert_array_equal(replay.action_space.sample(), next_action)
    assert replay.unwrapped.np_random.bit_generator.state == env.unwrapped.np_random.bit_generator.state
    assert capsys.readouterr().err == ""
    other = common.ReplayableEpisode(RandomStartEnv(offset=1.0))  # not the environment the episode ran on
    np.testing.assert_array_equal(other.load_state_dict(saved), env.obs + 1)  # goes on from its own state
    assert capsys.readouterr().err == (
        "warning: replaying the episode in progress gave another observation (is the environment deterministic?); "
        "the run goes on from the replayed state, not bit for bit\n"
    )


# --- D4RL files on the dynamics they were recorded on --------------------------------------------
def test_d4rl_file_name_gives_the_v4_environment(d4rl_hdf5, recwarn):
    data = common.load_offline_dataset(str(d4rl_hdf5))
    env, env_id, env_kwargs, source = common.make_offline_env(None, data, str(d4rl_hdf5))
    assert (env_id, env_kwargs) == ("Hopper-v4", {})
    assert source == "D4RL file name (v4: the dynamics D4RL was recorded on)"
    assert env.spec.id == "Hopper-v4"
    common.make_env(env_id)  # the scripts' evaluation env: no "out of date" notice either
    assert not [w for w in recwarn if "out of date" in str(w.message)]


def test_explicit_env_id_wins_over_the_file_name(in_tmp, d4rl_hdf5):
    result = td3_sqt.train(td3_sqt.Args(offline=True, dataset=str(d4rl_hdf5), env_id="Hopper-v5",
                                        total_timesteps=20, eval_freq=20, eval_episodes=1, batch_size=16))  # fmt: skip
    config = json.loads((result["run_dir"] / "config.json").read_text())
    assert (config["args"]["env_id"], config["sources"]["env_id"]) == ("Hopper-v5", "command line")


def test_a_dataset_spec_s_keywords_apply_without_env_id_and_are_named_when_dropped(d4rl_hdf5, capsys):
    data = common.load_offline_dataset(str(d4rl_hdf5))
    data.env_spec = dataclasses.replace(gym.spec("Hopper-v5"), kwargs={"frame_skip": 2})  # as a Minari spec
    env, env_id, env_kwargs, source = common.make_offline_env(None, data, "x")
    assert (env_id, env_kwargs, source) == ("Hopper-v5", {"frame_skip": 2}, "Minari dataset spec")
    assert env.unwrapped.frame_skip == 2 and capsys.readouterr().err == ""
    env, env_id, env_kwargs, source = common.make_offline_env("Hopper-v5", data, "x")
    assert (env_kwargs, source, env.unwrapped.frame_skip) == ({}, "command line", 4)  # Hopper's own
    expected = "warning: --env-id Hopper-v5 runs with its defaults, not the dataset's {'frame_skip': 2}\n"
    assert capsys.readouterr().err == expected


def test_a_dataset_spec_s_time_limit_applies_and_actions_beyond_the_box_are_named(d4rl_hdf5, capsys):
    """A Minari spec's max_episode_steps was dropped (evaluated with the registry's 1,000); actions the policy's Box
    cannot reach (data scaled otherwise) trained without a word."""
    data = common.load_offline_dataset(str(d4rl_hdf5))
    data.env_spec = dataclasses.replace(gym.spec("Hopper-v5"), max_episode_steps=100)  # as a Minari spec
    env, _, env_kwargs, _ = common.make_offline_env(None, data, "x")
    assert env_kwargs == {"max_episode_steps": 100} and env.spec.max_episode_steps == 100
    data.env_spec = gym.spec("Hopper-v5")  # the registry's own limit: nothing to pass
    assert common.make_offline_env(None, data, "x")[2] == {} and capsys.readouterr().err == ""
    data.actions = data.actions * 5
    common.make_offline_env(None, data, "x")
    assert (
        capsys.readouterr().err
        == f"warning: {data.source}: actions outside Hopper-v5's bounds (the data scaled otherwise?)\n"
    )


def test_an_env_id_of_another_task_than_the_dataset_s_is_named(d4rl_hdf5, capsys):
    """Sizes alone let Walker2d data run on HalfCheetah (17/6 both): a family other than the file
    name's or the Minari spec's is one warning line (before: silent); the same family is not."""
    data = common.load_offline_dataset(str(d4rl_hdf5))
    common.make_offline_env("Hopper-v5", data, "data/hopper_medium-v2.hdf5")
    common.make_offline_env("Hopper-v5", data, "data/my_own.hdf5")  # a name that names no family
    assert capsys.readouterr().err == ""
    env, env_id, _, source = common.make_offline_env("Hopper-v5", data, "data/walker2d_medium-v2.hdf5")
    assert (env_id, source) == ("Hopper-v5", "command line")
    assert capsys.readouterr().err == "warning: --env-id Hopper-v5 is not the dataset's task (Walker2d)\n"
    data.env_spec = gym.spec("Walker2d-v5")  # as a Minari spec
    common.make_offline_env("Hopper-v4", data, "x")
    assert capsys.readouterr().err == "warning: --env-id Hopper-v4 is not the dataset's task (Walker2d-v5)\n"


def _zeros_data(obs_dim: int, act_dim: int, actions: np.ndarray | None = None) -> common.OfflineDataset:
    obs, n = np.zeros((4, obs_dim), np.float32), 4
    actions = np.zeros((n, act_dim), np.float32) if actions is None else np.asarray(actions, np.float32)
    rewards, terminals = np.zeros(n, np.float32), np.zeros(n, np.float32)
    return common.OfflineDataset(obs, actions, rewards, obs.copy(), terminals, "test data")


def test_the_environment_of_a_d4rl_file_is_its_name_s_first_word_else_asked_for():
    """hopper_medium-v2.hdf5 and hopper-medium-v2.hdf5 are Hopper's; a name that does not start with a family is
    not guessed at, even one that holds a family's name later."""
    for name in ("data/hopper_medium-v2.hdf5", "data/Hopper-medium-v2.hdf5"):
        assert common.make_offline_env(None, _zeros_data(11, 3), name)[1] == "Hopper-v4"
    for name in ("data/my_own.hdf5", "data/my_hopper_medium-v2.hdf5"):
        with pytest.raises(common.ConfigError) as err:
            common.make_offline_env(None, _zeros_data(11, 3), name)
        rule = "a D4RL file's name starts hopper_, halfcheetah_, walker2d_ or ant_"
        assert str(err.value) == f"cannot tell the environment of {name} ({rule}); pass --env-id"


def test_data_the_environment_cannot_take_is_refused_and_actions_beyond_its_box_are_named(capsys):
    """An action size of its own (the observation's matching) is refused like an observation size; actions
    within 1e-3 of the Box are rounding, not warned of; below the low bound, as above the high one, they are."""
    with pytest.raises(common.ConfigError) as err:
        common.make_offline_env("Hopper-v4", _zeros_data(11, 2), "x")
    assert str(err.value) == "test data: observation/action sizes 11/2 do not match Hopper-v4's 11/3"
    common.make_offline_env("Hopper-v4", _zeros_data(11, 3, actions=np.full((4, 3), 1.0005)), "x")
    common.make_offline_env("Hopper-v4", _zeros_data(11, 3, actions=np.full((4, 3), -1.0005)), "x")
    assert capsys.readouterr().err == ""
    common.make_offline_env("Hopper-v4", _zeros_data(11, 3, actions=np.full((4, 3), -1.5)), "x")
    said = "warning: test data: actions outside Hopper-v4's bounds (the data scaled otherwise?)\n"
    assert capsys.readouterr().err == said


@pytest.mark.parametrize("array", ["observations", "next_observations"])
def test_111_dim_ant_data_with_a_non_zero_dimension_past_27_is_refused(array):
    """D4RL's 111-dim Ant rows are 27 real dimensions and 84 zeros; a non-zero one past 27 is other data, not
    cut to 27 dimensions without a word."""
    data = _zeros_data(111, 8)
    getattr(data, array)[2, 60] = 0.5
    with pytest.raises(common.ConfigError) as err:
        common.make_offline_env(None, data, "ant_medium-v2.hdf5")
    assert str(err.value) == "test data: 111-dim Ant data with non-zero dims past 27"


def test_27_dim_ant_data_on_ant_v5_takes_v5_s_27_dim_observation():
    """Ant data already cut to its 27 real dimensions: Ant-v5 evaluates it without cfrc_ext (v5's default is 105)."""
    env, env_id, env_kwargs, _ = common.make_offline_env("Ant-v5", _zeros_data(27, 8), "ant_medium-v2.hdf5")
    assert (env_id, env_kwargs) == ("Ant-v5", {"include_cfrc_ext_in_observation": False})
    assert env.observation_space.shape == (27,)


def ant_v4_rows(n: int) -> tuple[np.ndarray, np.ndarray]:
    env = gym.make("Ant-v4")
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    rows, acts = [], []
    for _ in range(n):
        a = env.action_space.sample()
        rows.append(obs)
        acts.append(a)
        obs, *_ = env.step(a)
    return np.asarray(rows), np.asarray(acts)


@pytest.fixture(scope="module")
def d4rl_ant(tmp_path_factory) -> tuple[str, np.ndarray]:
    """`ant_medium-v2.hdf5` in D4RL's layout: 111 dims, Ant-v4's 27 (qpos[2:], qvel), then 84 zeros."""
    rows, acts = ant_v4_rows(40)
    path = tmp_path_factory.mktemp("ant") / "ant_medium-v2.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"], f["actions"] = np.concatenate([rows, np.zeros((40, 84))], axis=1), acts
        f["rewards"], f["terminals"], f["timeouts"] = np.zeros(40), np.zeros(40), np.eye(1, 40, 39)[0]
    return str(path), rows


def test_d4rl_ant_111_dims_evaluate_on_ant_v4(d4rl_ant):
    path, rows = d4rl_ant
    data = common.load_offline_dataset(path)
    env, env_id, env_kwargs, _ = common.make_offline_env(None, data, path)
    assert (env_id, env_kwargs) == ("Ant-v4", {})  # v4's default observation is the 27 dims
    assert env.observation_space.shape == (27,) and data.observations.shape == (39, 27)
    np.testing.assert_allclose(data.observations, rows[:39], rtol=1e-6)
    data = common.load_offline_dataset(path)
    assert common.make_offline_env("Ant-v4", data, path)[1:3] == ("Ant-v4", {})  # crashed with v5's keyword
    # On Ant-v5 the same 27 dims need v5's keyword.
    data = common.load_offline_dataset(path)
    env, env_id, env_kwargs, _ = common.make_offline_env("Ant-v5", data, path)
    assert env_kwargs == {"include_cfrc_ext_in_observation": False} and env.observation_space.shape == (27,)


def test_d4rl_ant_trains_and_evaluates_on_ant_v4(in_tmp, d4rl_ant, capsys):
    result = td3_sqt.train(td3_sqt.Args(offline=True, dataset=d4rl_ant[0], total_timesteps=20, eval_freq=20,
                                        eval_episodes=1, batch_size=16))  # fmt: skip
    config = json.loads((result["run_dir"] / "config.json").read_text())
    assert config["args"]["env_id"] == "Ant-v4" and config["env_kwargs"] == {}
    assert [int(r["step"]) for r in read_csv(result["run_dir"] / "evaluations.csv")] == [0, 20]
    capsys.readouterr()
    td3_sqt.train(td3_sqt.Args(offline=True, dataset=d4rl_ant[0], env_id="Ant-v5", total_timesteps=20, eval_freq=20,
                               eval_episodes=1, batch_size=16))  # fmt: skip
    header = capsys.readouterr().out.splitlines()[0]  # the keyword the evaluation runs with, as config.json has it
    assert header.endswith("evaluated on Ant-v5(include_cfrc_ext_in_observation=False), 20 gradient steps on cpu")


def test_an_environment_keyword_it_rejects_is_bad_input():
    with pytest.raises(common.ConfigError, match="environment 'Hopper-v4' rejects the keywords"):
        common.make_env("Hopper-v4", include_cfrc_ext_in_observation=False)


def test_a_rejected_keyword_from_the_command_line_is_the_one_line_error(in_tmp, capsys, d4rl_hdf5, monkeypatch):
    """A Minari spec or a data shape that asks for a keyword the chosen env does not take: today's
    D4RL Ant data with --env-id Ant-v4 took v5's keyword and crashed with a TypeError."""
    original = common.make_env
    monkeypatch.setattr(common, "make_env", lambda env_id, **kw: original(env_id, **kw, bogus_keyword=1))
    assert_cli_error(td3_sqt.main, ["--offline", "--dataset", str(d4rl_hdf5)], capsys,
                     "environment 'Hopper-v4' rejects the keywords {'bogus_keyword': 1}")  # fmt: skip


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


def test_the_tables_read_the_family_of_a_namespaced_or_many_digit_id_and_name_their_source():
    """`gymnasium/Ant-v4` is Ant, `Hopper-v10` Hopper (env_family's docstring); each value names its row."""
    assert [common.env_family(e) for e in ("gymnasium/Ant-v4", "Hopper-v10", "Swimmer")] == ["Ant", "Hopper", "Swimmer"]
    assert common.paper_alpha("REDQ", "gymnasium/Ant-v4") == (0.1, "paper Table 6 (REDQ, Ant)")
    assert common.paper_t_switch("MaxMin", "gymnasium/Humanoid-v5") == (200_000, "paper Table 5 (MaxMin, Humanoid)")
    assert common.paper_alpha("TD7", "Ant-v5") == (1.0, "paper Appendix default (alpha = 1)")
    assert common.paper_t_switch("TD7", "Hopper-v5") == (100_000, "paper Appendix default (t_switch = 100,000)")
    assert common.target_entropy("gymnasium/Ant-v4", 8) == (-4.0, "REDQ's table")


def test_seed_everything_seeds_python_numpy_and_torch_and_sets_torch_s_cpu_options():
    saved = (random.getstate(), np.random.get_state(), torch.get_rng_state())
    threads, cudnn = torch.get_num_threads(), torch.backends.cudnn.deterministic
    try:
        common.seed_everything(7, torch_deterministic=False, torch_threads=2)
        drawn = (random.random(), np.random.rand(), torch.rand(1).item())
        assert (torch.get_num_threads(), torch.backends.cudnn.deterministic) == (2, False)
        random.seed(7), np.random.seed(7), torch.manual_seed(7)
        assert drawn == (random.random(), np.random.rand(), torch.rand(1).item())
        common.seed_everything(7)  # the defaults: deterministic cuDNN, one thread
        assert (torch.get_num_threads(), torch.backends.cudnn.deterministic) == (1, True)
    finally:
        random.setstate(saved[0]), np.random.set_state(saved[1]), torch.set_rng_state(saved[2])
        torch.set_num_threads(threads)
        torch.backends.cudnn.deterministic = cudnn


# --- D4RL score normalization ----------------------------------------------------------------
def test_d4rl_normalized_score():
    assert common.d4rl_normalized_score("Hopper-v5", 3234.3) == pytest.approx(100.0)
    assert common.d4rl_normalized_score("Hopper-v5", -20.272305) == pytest.approx(0.0)
    mid = (-280.178953 + 12135.0) / 2
    assert common.d4rl_normalized_score("HalfCheetah-v5", mid) == pytest.approx(50.0)
    assert common.d4rl_normalized_score("Walker2d-v5", 4592.3) == pytest.approx(100.0)
    assert common.d4rl_normalized_score("Ant-v5", 1777.05) == pytest.approx(50.0)
    assert common.d4rl_normalized_score("Swimmer-v5", 100.0) is None


# D4RL's reference returns (d4rl/infos.py, REF_MIN_SCORE and REF_MAX_SCORE): the random and the expert policy's.
D4RL_REFERENCE = {"Hopper": (-20.272305, 3234.3), "HalfCheetah": (-280.178953, 12135.0),
                  "Walker2d": (1.629008, 4592.3), "Ant": (-325.6, 3879.7)}  # fmt: skip


@pytest.mark.parametrize("family", list(D4RL_REFERENCE))
def test_d4rl_score_is_0_at_d4rl_s_random_return_and_100_at_its_expert_s(family):
    """Each of D4RL's two reference returns, for each family: 0 and 100 to 1e-9 (the midpoint
    above checks only their sum)."""
    random_return, expert_return = D4RL_REFERENCE[family]
    assert common.d4rl_normalized_score(f"{family}-v4", random_return) == pytest.approx(0.0, abs=1e-9)
    assert common.d4rl_normalized_score(f"{family}-v2", expert_return) == pytest.approx(100.0, abs=1e-9)
    assert common.d4rl_normalized_score(f"{family}-v5", 0.0) == pytest.approx(
        -100 * random_return / (expert_return - random_return), rel=1e-12
    )


# --- SAC's target entropy --------------------------------------------------------------------
@pytest.mark.parametrize(
    ("env_id", "act_dim", "expected"),
    [("Hopper-v5", 3, -1.0), ("HalfCheetah-v5", 6, -3.0), ("Walker2d-v4", 6, -3.0), ("Ant-v5", 8, -4.0),
     ("Humanoid-v5", 17, -2.0), ("HumanoidStandup-v5", 17, -17.0), ("Swimmer-v5", 2, -2.0),
     ("sqt_test_envs:RecordingBox-v0", 2, -2.0)],
)  # fmt: skip
def test_target_entropy_is_redqs_table_else_minus_the_action_dimension(env_id, act_dim, expected):
    in_table = common.env_family(env_id) in ("Hopper", "HalfCheetah", "Walker2d", "Ant", "Humanoid")
    source = "REDQ's table" if in_table else "-action_dim (SAC's heuristic; not in REDQ's table)"
    assert common.target_entropy(env_id, act_dim) == (expected, source)


# --- TD3+BC's state normalization ------------------------------------------------------------
def test_normalize_states_by_hand():
    """States and next states minus the states' per-dimension mean, over their std (ddof 0) + 1e-3;
    every policy given keeps both, so that it acts on raw observations."""
    obs = np.array([[0.0, 1.0], [2.0, 1.0], [4.0, 1.0]], np.float32)  # mean (2, 1), std (sqrt(8/3), 0)
    next_obs = np.array([[1.0, 2.0], [3.0, 0.0], [5.0, 1.0]], np.float32)
    data = common.OfflineDataset(obs, np.zeros((3, 1), np.float32), np.zeros(3, np.float32), next_obs,
                                 np.zeros(3, np.float32), source="test")  # fmt: skip
    actors = [td3_sqt.Actor(2, 1), td3_sqt.Actor(2, 1)]
    data.normalize_states(*actors)
    std = np.array([np.sqrt(8 / 3) + 1e-3, 1e-3])
    np.testing.assert_allclose(data.observations, (obs - [2.0, 1.0]) / std, rtol=1e-6)
    np.testing.assert_allclose(data.next_observations, (next_obs - [2.0, 1.0]) / std, rtol=1e-6)
    assert data.next_observations[1, 1] == pytest.approx(-1000.0, rel=1e-4)  # a constant dimension: / 1e-3
    for actor in actors:
        np.testing.assert_allclose(actor.obs_mean.numpy(), [2.0, 1.0], rtol=1e-6)
        np.testing.assert_allclose(actor.obs_std.numpy(), std, rtol=1e-6)
        raw = torch.as_tensor(next_obs)
        torch.testing.assert_close(actor.act(raw), actor(torch.as_tensor(data.next_observations)), rtol=1e-5, atol=1e-6)


# --- offline data ----------------------------------------------------------------------------
def test_d4rl_loader_drops_transitions_after_time_limits(d4rl_hdf5, episodes):
    data = common.load_offline_dataset(str(d4rl_hdf5))
    total = sum(len(ep["actions"]) for ep in episodes)
    timeouts = sum(int(ep["truncations"].sum()) for ep in episodes)
    # qlearning_dataset's rows: a time limit's next state was never recorded, and the file's last row goes.
    assert len(data) == total - timeouts - (not episodes[-1]["truncations"][-1])
    assert data.observations.dtype == np.float32 and data.observations.shape[1] == 11
    # Non-terminal transitions have the true next state (after a termination, obs[i + 1] is the
    # next episode's start, masked by done = 1); terminal ones are flagged.
    first = episodes[0]
    keep = len(first["actions"]) - int(first["truncations"].sum())
    live = ~first["terminations"][:keep]
    expected = first["observations"][1 : keep + 1][live]
    np.testing.assert_allclose(data.next_observations[:keep][live], expected, rtol=1e-6)
    np.testing.assert_array_equal(data.terminals[:keep], first["terminations"][:keep].astype(np.float32))


def test_d4rl_loader_keeps_qlearning_dataset_s_rows_with_next_observations_too(tmp_path):
    """A file with next_observations and timeouts: D4RL's qlearning_dataset's rows (not those at a time
    limit, not the last), each with the file's own next state."""
    obs = np.arange(15, dtype=np.float32).reshape(5, 3)
    path = tmp_path / "hopper_tiny.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"], f["next_observations"] = obs, obs + 100
        f["actions"], f["rewards"] = np.zeros((5, 1)), np.arange(5.0)
        f["terminals"], f["timeouts"] = np.array([0, 1, 0, 0, 0]), np.array([0, 0, 1, 0, 0])
    data = common.load_offline_dataset(str(path))
    np.testing.assert_array_equal(data.rewards, [0.0, 1.0, 3.0])
    np.testing.assert_array_equal(data.next_observations, obs[[0, 1, 3]] + 100)
    np.testing.assert_array_equal(data.terminals, [0.0, 1.0, 0.0])
    with h5py.File(path, "a") as f:  # without timeouts every row has its next state, the last one too
        del f["timeouts"]
    data = common.load_offline_dataset(str(path))
    np.testing.assert_array_equal(data.rewards, np.arange(5.0))
    np.testing.assert_array_equal(data.next_observations, obs + 100)


def _tiny_file(path: Path, **replace) -> Path:
    """Three rows (2-dim states, 1-dim actions), the last at a time limit; `replace` swaps or (None) drops a key,
    or (a group's name mapped to "group") adds an HDF5 group."""
    data = {"observations": np.zeros((3, 2)), "actions": np.zeros((3, 1)), "rewards": np.zeros(3),
            "terminals": np.zeros(3), "timeouts": np.array([0.0, 0.0, 1.0])}  # fmt: skip
    data.update(replace)
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            if isinstance(value, str):
                f.create_group(key)
            elif value is not None:
                f[key] = value
    return path


NAN_OBSERVATIONS = np.array([[0.0, 0.0], [np.nan, 0.0], [0.0, 0.0]])
BAD_FILES = {  # what `replace` makes of the tiny file, and the message after "dataset <path>: "
    "two_rewards_a_row": ({"rewards": np.zeros((3, 2))}, "'rewards' must hold one value per transition"),
    "flat_observations": ({"observations": np.zeros(3)}, "'observations' must be 2-D, got shape (3,)"),
    "empty": ({k: np.zeros((0, 1)) for k in ("observations", "actions", "rewards", "terminals", "timeouts")},
              "holds no transitions"),
    "nan_observation": ({"observations": NAN_OBSERVATIONS}, "'observations' holds NaN or inf"),
    "short_rewards": ({"rewards": np.zeros(2)}, "arrays have different lengths "
                      "{'observations': 3, 'actions': 3, 'rewards': 2, 'terminals': 3, 'timeouts': 3}"),
    "no_episode_ends": ({"timeouts": None}, "needs 'timeouts' (or 'next_observations') to find episode ends"),
    "all_time_limits": ({"timeouts": np.ones(3)}, "no transition has a valid next observation"),
    "minari_file": ({"actions": None, "rewards": None, "episode_0": "group"},
                    "missing required key(s) ['actions', 'rewards']; a Minari dataset's file? give its directory"),
}  # fmt: skip


@pytest.mark.parametrize("name", list(BAD_FILES))
def test_a_d4rl_file_the_loader_cannot_use_is_one_line_naming_why(name, tmp_path):
    replace, said = BAD_FILES[name]
    path = _tiny_file(tmp_path / f"hopper_{name}.hdf5", **replace)
    with pytest.raises(common.ConfigError) as err:
        common.load_offline_dataset(str(path))
    assert str(err.value) == f"dataset {path}: {said}"


def test_a_file_that_is_not_hdf5_is_one_line(tmp_path):
    (path := tmp_path / "hopper_text.hdf5").write_text("not HDF5")
    with pytest.raises(common.ConfigError, match=r"^dataset .*hopper_text.hdf5: not a readable HDF5 file \("):
        common.load_offline_dataset(str(path))


def test_a_folder_of_d4rl_files_is_one_line_naming_one(tmp_path):
    """`--dataset data/`, the folder a D4RL file is in, is read as a Minari dataset's directory, which it is not:
    the line names a file in it to give instead."""
    (tmp_path / "data").mkdir()
    _tiny_file(tmp_path / "data" / "walker2d_medium-v2.hdf5")
    _tiny_file(tmp_path / "data" / "hopper_medium-v2.hdf5")
    with pytest.raises(common.ConfigError) as err:
        common.load_offline_dataset(f"{tmp_path}/data/")
    said = f"dataset '{tmp_path}/data/': not a readable Minari dataset (No data found in data path {tmp_path}/data)"
    assert str(err.value) == f"{said}; a D4RL file is given itself: --dataset {tmp_path}/data/hopper_medium-v2.hdf5"


def test_a_folder_holding_only_an_h5_d4rl_file_names_it(tmp_path):
    """`.h5` is a D4RL file's other suffix (load_offline_dataset takes it): a folder holding only one names it."""
    (tmp_path / "data").mkdir()
    _tiny_file(tmp_path / "data" / "hopper_medium-v2.h5")
    with pytest.raises(common.ConfigError) as err:
        common.load_offline_dataset(f"{tmp_path}/data/")
    assert str(err.value).endswith(f"; a D4RL file is given itself: --dataset {tmp_path}/data/hopper_medium-v2.h5")


def test_capture_video_renders_one_rgb_array_frame_of_the_evaluation_env_only(monkeypatch):
    """--capture-video's first frame when the environments are made: the evaluation env's alone, in rgb_array."""
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

    rendered = []
    monkeypatch.setattr(MujocoEnv, "render", lambda self: rendered.append(self.render_mode) or np.zeros((4, 4, 3)))
    env, eval_env, *_ = common.make_envs(td3_sqt.Args(capture_video=True))
    assert (env.unwrapped.render_mode, eval_env.unwrapped.render_mode, rendered) == (None, "rgb_array", ["rgb_array"])
    env.close(), eval_env.close()
    env, eval_env, *_ = common.make_envs(td3_sqt.Args())
    assert (eval_env.unwrapped.render_mode, rendered) == (None, ["rgb_array"])  # no --capture-video: no frame
    env.close(), eval_env.close()


def test_a_new_run_s_outputs_its_settings_table_and_with_track_one_wandb_run_named_as_its_directory(
    in_tmp, monkeypatch
):
    """TensorBoard (stood in for) gets the settings as a table; --track (wandb stood in for: it is not in
    requirements.txt) makes wandb.init with the project, entity, the run directory's name, the settings and
    TensorBoard synced; --capture-video (moviepy neither) records the evaluation env into videos/. Closing closes
    TensorBoard and wandb, and lets the run's lock on its directory go, so the same process may take it again
    (as --resume does)."""
    calls = []

    class Writer:
        def __init__(self, log_dir, purge_step):
            calls.append(("writer", log_dir, purge_step))

        def add_text(self, tag, text):
            calls.append(("text", tag, text))

        def close(self):
            calls.append(("close",))

    monkeypatch.setattr("torch.utils.tensorboard.SummaryWriter", Writer)
    wandb = types.ModuleType("wandb")
    wandb.init, wandb.finish = lambda **kw: calls.append(("init", kw)), lambda: calls.append(("finish",))
    monkeypatch.setitem(sys.modules, "wandb", wandb)
    monkeypatch.setattr(common, "record_first_episodes", lambda *given: calls.append(("videos", *given)) or "recorded")
    args = td3_sqt.Args(track=True, wandb_project_name="proj", wandb_entity="team", capture_video=True, eval_episodes=3)
    settings = {"seed": 1, "env_id": "Hopper-v5"}
    run = types.SimpleNamespace(args=args, run_dir=in_tmp / "run", data=None, name="TD3+SQT", script="td3_sqt.py",
                                settings=settings, sources={}, env_source="", env_kwargs={}, device="cpu",
                                eval_env="eval env")  # fmt: skip
    run.run_dir.mkdir()
    outputs = common.Outputs(run, None)
    assert calls == [
        ("writer", str(run.run_dir), None),
        ("text", "hyperparameters", "|param|value|\n|-|-|\n|seed|1|\n|env_id|Hopper-v5|"),
        ("init", {"project": "proj", "entity": "team", "name": "run", "config": settings, "sync_tensorboard": True,
                  "save_code": True}),
        ("videos", "eval env", run.run_dir / "videos", 3),  # --capture-video: each evaluation's first episode
    ]  # fmt: skip
    assert run.eval_env == "recorded"
    outputs.close()
    assert calls[4:] == [("close",), ("finish",)]
    common.os.close(common.hold_run_dir(run.run_dir))  # no lock left held: not "still going"


def test_a_dataset_path_s_tilde_is_home_and_a_missing_file_is_named_whatever_its_suffix(tmp_path, monkeypatch):
    """`--dataset=~/d4rl/...` (no shell expands that `~`) is under $HOME; a missing .hdf5 or .h5 file is one
    line, naming the working directory only for a relative path (not a Minari id's message)."""
    monkeypatch.setenv("HOME", str(tmp_path))
    _tiny_file(tmp_path / "hopper_tiny.hdf5")
    assert len(common.load_offline_dataset("~/hopper_tiny.hdf5")) == 2  # the last row, at a time limit, dropped
    absolute = tmp_path / "gone.hdf5"
    hint = " (none is downloaded at run time: docs/offline.md, Getting the data; tools/make_d4rl_dataset.py writes"
    hint += " a small one to try)"
    for given, said in (("gone.h5", f"dataset file gone.h5 does not exist in {Path.cwd()}"),
                        (str(absolute), f"dataset file {absolute} does not exist")):  # fmt: skip
        with pytest.raises(common.ConfigError) as err:
            common.load_offline_dataset(given)
        assert str(err.value) == said + hint


def test_minari_loader_reads_episodes(minari_id, episodes):
    data = common.load_offline_dataset(minari_id)
    assert len(data) == sum(len(ep["actions"]) for ep in episodes)
    assert data.env_spec.id == "Hopper-v5"
    n = len(episodes[0]["actions"])
    np.testing.assert_allclose(data.observations[:n], episodes[0]["observations"][:-1], rtol=1e-6)
    np.testing.assert_allclose(data.next_observations[:n], episodes[0]["observations"][1:], rtol=1e-6)
    np.testing.assert_array_equal(data.rewards, np.concatenate([ep["rewards"] for ep in episodes]).astype(np.float32))
    np.testing.assert_array_equal(data.terminals[:n], episodes[0]["terminations"].astype(np.float32))


def test_minari_dataset_directory_is_accepted(minari_root, episodes):
    directory = minari_root / "sqttest" / "hopper" / "tiny-v0"  # the folder holding data/
    data = common.load_offline_dataset(str(directory))
    assert len(data) == sum(len(ep["actions"]) for ep in episodes)
    assert data.source == f"Minari dataset directory {directory}"  # the header's: as given, not its data/ inside


def test_a_minari_id_found_nowhere_names_where_it_was_looked_for_and_how_to_get_it(monkeypatch, tmp_path):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    with pytest.raises(common.ConfigError) as err:
        common.load_offline_dataset("mujoco/hopper/medium-v0")
    assert str(err.value) == (
        f"dataset 'mujoco/hopper/medium-v0' is neither a file, a directory, nor a Minari dataset under {tmp_path}/"
        "minari: fetch it on a machine with internet with `minari download mujoco/hopper/medium-v0` and copy it there "
        "(MINARI_DATASETS_PATH moves where it is looked for), or see docs/offline.md"
    )


@pytest.mark.parametrize(
    "episodes, said",
    [([], "holds no episodes"),
     ([types.SimpleNamespace(observations={"observation": np.zeros((2, 3))})],
      "observations must be flat arrays, not <class 'dict'>")],
    ids=["no_episodes", "dict_observations"],
)  # fmt: skip
def test_a_minari_dataset_the_loader_cannot_use_is_one_line_naming_why(episodes, said, monkeypatch):
    """A Minari dataset without episodes, or with a dict observation space (goal-conditioned ones)."""
    import minari

    dataset = types.SimpleNamespace(iterate_episodes=lambda: iter(episodes), env_spec=None)
    monkeypatch.setattr(minari, "load_dataset", lambda name, download: dataset)
    with pytest.raises(common.ConfigError) as err:
        common.load_offline_dataset("sqttest/none/made-v0")
    assert str(err.value) == f"Minari dataset sqttest/none/made-v0: {said}"


# --- no process-wide surprise --------------------------------------------------------------------
IMPORT_STATE = """
import signal, sys, warnings
import gymnasium, numpy, torch, tqdm, tyro  # what the libraries do at import is theirs

def state():
    handlers = [signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)]
    return handlers, torch.get_num_threads(), torch.are_deterministic_algorithms_enabled(), len(warnings.filters)

before = state()
import common, td3_sqt, td7_sqt, maxmin_sqt, redq_sqt
assert state() == before, (state(), before)
print("ok")
"""


def test_importing_common_or_a_script_changes_no_process_state():
    """No signal handler, no torch setting, no warnings filter at import: only a run sets them."""
    done = subprocess.run([sys.executable, "-c", IMPORT_STATE], cwd=ROOT, capture_output=True, text=True)
    assert (done.returncode, done.stdout) == (0, "ok\n"), done.stderr[-2000:]


def handlers() -> list:
    return [signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)]


@pytest.mark.parametrize("argv", [["--total-timesteps", "30"], ["--gamma", "2"], ["--env-id", "Hopper-v3"]])
def test_a_run_puts_back_the_signal_handlers_it_replaced_however_it_ends(argv, in_tmp, capsys):
    """A finished run, and bad input before it starts: the handlers from before main()."""
    before = handlers()
    try:
        td3_sqt.main([*argv, "--learning-starts", "10", "--eval-freq", "30", "--eval-episodes", "1"])
    except SystemExit as stop:
        assert stop.code == 2
    assert handlers() == before


def test_a_run_in_another_thread_installs_no_handlers_and_trains(in_tmp):
    """signal.signal works in the main thread only (a ValueError elsewhere): a run a driver starts in a thread
    leaves the process's handlers alone and trains to its end."""
    before, results = handlers(), []
    small = dict(env_id="sqt_test_envs:RecordingBox-v0", total_timesteps=20, learning_starts=8, batch_size=4,
                 alpha=0.0, eval_freq=10, eval_episodes=1)  # fmt: skip
    thread = threading.Thread(target=lambda: results.append(td3_sqt.train(td3_sqt.Args(**small))))
    thread.start()
    thread.join()
    assert [e["step"] for e in results[0]["evaluations"]] == [0, 10, 20]
    assert handlers() == before


def test_the_training_phase_s_steps_per_second(monkeypatch):
    """train_sps: the steps from learning_starts (a resumed run: from its checkpoint's step) over the time since the
    first of them, less the evaluations' time since then."""
    monkeypatch.setattr(common.time, "time", lambda: 1035.0)
    run = types.SimpleNamespace(finished=False, args=types.SimpleNamespace(total_timesteps=450), learning_starts=100,
                                trained_from=(1000.0, 2.0), eval_time=7.0, metrics={}, run_dir=Path("r"),
                                evaluations=[], resolved={"alpha": 0.5}, t_switch=200)  # fmt: skip
    for start_step, trained in ((0, 350), (60, 350), (300, 150)):  # new; resumed before learning starts; after
        run.start_step = start_step
        result = common.Run.result(run)
        assert result["train_sps"] == pytest.approx(trained / 30.0, rel=1e-9)  # 35 s less 5 s of evaluations
        assert (result["alpha"], result["t_switch"], result["metrics"]) == (0.5, 200, {})
    run.trained_from = None  # no step trained
    assert common.Run.result(run)["train_sps"] is None


def test_versions_record_mujoco_only_where_the_run_imported_it(monkeypatch):
    monkeypatch.delitem(sys.modules, "mujoco", raising=False)
    found = common.versions()
    assert "mujoco" not in found and "mujoco" not in sys.modules and found["torch"] == common.torch.__version__
    monkeypatch.setitem(sys.modules, "mujoco", type(sys)("mujoco"))
    sys.modules["mujoco"].__version__ = "3.9.9"
    assert common.versions()["mujoco"] == "3.9.9"


def test_the_horizon_is_the_smallest_when_the_logarithm_overshoots_onto_a_tie():
    """tail = gamma^k itself: log(tail) / log(gamma) rounds to just above k, so its ceiling is k + 1; gamma^k <= tail
    holds with equality, so k is the smallest horizon (the downward check, and its `<=`)."""
    for gamma, k in ((0.9, 4), (0.99, 2), (0.95, 5)):
        assert np.ceil(np.log(gamma**k) / np.log(gamma)) == k + 1  # the overshoot this test needs
        assert common.complete_return_horizon(gamma, gamma**k) == k


def test_the_d4rl_score_is_of_the_mean_return_over_the_episodes():
    """Terminated episodes of 1 and 3 rewards of 1: the score is of their mean return, 2, not the first's."""
    ev = common.evaluate(EpisodesOfLengths([1, 3]), zero_policy, None, 0, 2, GAMMA, "Hopper-v5")
    assert ev.return_mean == 2.0
    assert ev.normalized_score == pytest.approx(100 * (2 + 20.272305) / (3234.3 + 20.272305), rel=1e-12)


@pytest.mark.parametrize("array", ["observations", "next_observations"])
def test_111_dim_ant_data_non_zero_at_dim_27_is_refused(array):
    """Dimension 27 (0-based) is the first of D4RL's 84 cfrc_ext zeros: non-zero there is other data."""
    data = _zeros_data(111, 8)
    getattr(data, array)[1, 27] = 0.25
    with pytest.raises(common.ConfigError) as err:
        common.make_offline_env(None, data, "ant_medium-v2.hdf5")
    assert str(err.value) == "test data: 111-dim Ant data with non-zero dims past 27"


def test_actions_just_past_the_1e_3_rounding_margin_are_warned_of(capsys):
    """The margin is 1e-3: 1.002 and -1.002 on Hopper's [-1, 1] Box are outside it, each warned of."""
    for value in (1.002, -1.002):
        common.make_offline_env("Hopper-v4", _zeros_data(11, 3, actions=np.full((4, 3), value)), "x")
        said = "warning: test data: actions outside Hopper-v4's bounds (the data scaled otherwise?)\n"
        assert capsys.readouterr().err == said


def test_a_replayed_episode_s_env_stream_is_the_saved_one_after_a_draw_outside_reset_and_step():
    """The environment's np_random as saved, not as the replay of reset and steps leaves it: a draw from it between
    steps (a wrapper's, a callback's) is in the saved state, so the next draw after the replay is the run's."""
    env = common.ReplayableEpisode(RandomStartEnv())
    env.reset(seed=3)
    env.step(np.ones(1, np.float32))
    env.unwrapped.np_random.uniform()  # outside reset and step
    saved = env.state_dict()
    expected = env.unwrapped.np_random.uniform()
    replay = common.ReplayableEpisode(RandomStartEnv())
    replay.reset(seed=99)
    replay.load_state_dict(saved)
    assert replay.unwrapped.np_random.uniform() == expected


def test_an_evaluation_row_s_cells_by_hand():
    """evaluations.csv's row: the step, returns, score and Q-bias parts to 4 decimals (an empty cell for None), wall
    time to 2, the state count, alpha to 6 significant digits."""
    ev = common.Evaluation(1234.56789, 0.5, None, -2.0, 1.23456, 3)
    assert common.eval_row(7, ev, 12.3456, 0.123456789) == [
        7, "1234.5679", "0.5000", "", "-2.0000", "1.2346", "12.35", 3, "0.123457"
    ]  # fmt: skip


def test_flag_values_takes_every_spelling_and_skips_a_last_flag_without_value():
    argv = ["--a-b", "x", "--a_b=y", "--a_b", "z", "--other", "w", "--a-b"]
    assert common._flag_values(argv, "--a-b") == ["x", "y", "z"]
    assert common._flag_values(["--a-b="], "--a-b") == [""]
