"""Fixtures every algorithm's tests share: tiny offline datasets the tests write themselves (no
download is possible here), a scratch working directory, and the bad-input check."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MINARI_ID = "sqttest/hopper/tiny-v0"


def hopper_episodes(num_steps: int = 1500, max_len: int = 100, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Random-policy Hopper-v5 episodes, cut at `max_len` steps so the data holds both
    terminations and time-limit truncations."""
    env = gym.make("Hopper-v5")
    env.action_space.seed(seed)
    episodes, steps = [], 0
    while steps < num_steps:
        obs, _ = env.reset(seed=seed + len(episodes))
        ep = {"observations": [obs], "actions": [], "rewards": [], "terminations": [], "truncations": []}
        for t in range(max_len):
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            truncated = truncated or t == max_len - 1
            for key, value in zip(
                ("observations", "actions", "rewards", "terminations", "truncations"),
                (obs, action, reward, terminated, truncated and not terminated),
                strict=True,
            ):
                ep[key].append(value)
            if terminated or truncated:
                break
        episodes.append({key: np.asarray(value) for key, value in ep.items()})
        steps += len(ep["actions"])
    env.close()
    return episodes


def write_d4rl_hdf5(path: Path, episodes: list[dict[str, np.ndarray]], **replace: np.ndarray) -> Path:
    """D4RL's layout: one row per step, `terminals` and `timeouts` flags, no next_observations.
    `replace` swaps or (with None) drops a key, to make malformed files."""
    data = {
        "observations": np.concatenate([ep["observations"][:-1] for ep in episodes]),
        "actions": np.concatenate([ep["actions"] for ep in episodes]),
        "rewards": np.concatenate([ep["rewards"] for ep in episodes]),
        "terminals": np.concatenate([ep["terminations"] for ep in episodes]),
        "timeouts": np.concatenate([ep["truncations"] for ep in episodes]),
    }
    data.update(replace)
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            if value is not None:
                f[key] = value
    return path


@pytest.fixture(scope="session")
def episodes() -> list[dict[str, np.ndarray]]:
    return hopper_episodes()


@pytest.fixture(scope="session")
def d4rl_hdf5(tmp_path_factory, episodes) -> Path:
    """A tiny `hopper_medium-v2.hdf5` in D4RL's format (the name lets scripts infer Hopper-v5)."""
    return write_d4rl_hdf5(tmp_path_factory.mktemp("d4rl") / "hopper_medium-v2.hdf5", episodes)


@pytest.fixture(scope="session")
def minari_root(tmp_path_factory, episodes) -> Path:
    """A tiny Minari dataset `sqttest/hopper/tiny-v0`, written with create_dataset_from_buffers
    (no jax needed), under its own MINARI_DATASETS_PATH."""
    import os
    import warnings

    import minari
    from minari.data_collector import EpisodeBuffer

    root = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        buffers = [
            EpisodeBuffer(id=i, **{key: ep[key] for key in ep}) for i, ep in enumerate(episodes)
        ]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # minari warns about missing author/description metadata
            minari.create_dataset_from_buffers(MINARI_ID, buffers, env="Hopper-v5", algorithm_name="random")
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
    return root


@pytest.fixture
def minari_id(minari_root, monkeypatch) -> str:
    """The id of the tiny Minari dataset, with MINARI_DATASETS_PATH pointing at it."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    return MINARI_ID


@pytest.fixture
def in_tmp(tmp_path, monkeypatch) -> Path:
    """Run in a scratch directory, so `runs/` lands there."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def assert_cli_error(main, argv: list[str], capsys, expected: str) -> None:
    """Bad input: exit code 2, one line on stderr naming the problem, no traceback, no run dir."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert expected in lines[0], err
    assert "Traceback" not in err
    assert not Path("runs").exists()
