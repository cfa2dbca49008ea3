"""What the four SQT scripts share, and nothing algorithm-specific. Two parts, in this order:

1. The field's common ground: the paper's tables (alpha, t_switch) and SAC's target entropy, seeding,
   environments and evaluation with the Q-bias, D4RL scores and offline datasets: a copier who wants
   only these takes the lines above the `# === The run toolbox` marker.
2. The run toolbox each script's train() calls, one thing per call: the flags and their checks; the
   run (its schedule calls, with progress, header and footer); the run directory and its outputs;
   checkpoints and exact --resume; the stops on signals and on NaN; the step every update goes through
   (Step, minimize, host transfers); the command line. Last, two optional sections, each deletable with
   everything below it: the speed flags, then --alpha auto; a copy without one refuses its flag in one line.
"""

from __future__ import annotations

import math
import os
import random
import re
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

ALGORITHMS = ("TD3", "TD7", "MaxMin", "REDQ")


class ConfigError(Exception):
    """Bad input from the user: one line on stderr and exit 2, before the run writes anything."""


# --- The paper's Appendix: Table 5 (t_switch) and Table 6 (alpha), "otherwise" rows as defaults ---
ALPHA_DEFAULT = 1.0
ALPHA_TABLE: dict[str, tuple[frozenset[str], float]] = {
    "Hopper": (frozenset(ALGORITHMS), 0.01),
    "Ant": (frozenset({"TD3", "MaxMin", "REDQ"}), 0.1),
}
T_SWITCH_DEFAULT = 100_000
T_SWITCH_TABLE: list[tuple[frozenset[str], frozenset[str], int]] = [
    (frozenset({"TD3", "MaxMin", "REDQ"}), frozenset({"Ant", "Hopper"}), 500_000),
    (frozenset({"TD3", "MaxMin", "REDQ"}), frozenset({"Humanoid"}), 200_000),
    (frozenset(ALGORITHMS), frozenset({"HumanoidStandup", "Swimmer"}), 200_000),
]


def env_family(env_id: str) -> str:
    """`Hopper-v5` -> `Hopper`, `gymnasium/Ant-v4` -> `Ant`: the name the paper's tables use."""
    return re.sub(r"-v\d+$", "", env_id.split("/")[-1])


def paper_alpha(algorithm: str, env_id: str) -> tuple[float, str]:
    """SQT's alpha from the paper's Table 6, and where the value came from."""
    family = env_family(env_id)
    algos, value = ALPHA_TABLE.get(family, (frozenset(), ALPHA_DEFAULT))
    if algorithm in algos:
        return value, f"paper Table 6 ({algorithm}, {family})"
    return ALPHA_DEFAULT, "paper Appendix default (alpha = 1)"


def paper_t_switch(algorithm: str, env_id: str) -> tuple[int, str]:
    """SQT's t_switch from the paper's Table 5, and where the value came from."""
    family = env_family(env_id)
    for algos, families, value in T_SWITCH_TABLE:
        if algorithm in algos and family in families:
            return value, f"paper Table 5 ({algorithm}, {family})"
    return T_SWITCH_DEFAULT, "paper Appendix default (t_switch = 100,000)"


# SAC's target entropy (MaxMin, REDQ): REDQ's code's table (from MBPO), else -action_dim, SAC's heuristic.
SAC_TARGET_ENTROPY = {"Hopper": -1.0, "HalfCheetah": -3.0, "Walker2d": -3.0, "Ant": -4.0, "Humanoid": -2.0}


def target_entropy(env_id: str, act_dim: int) -> tuple[float, str]:
    """SAC's target entropy for this environment, and where it came from."""
    if (family := env_family(env_id)) in SAC_TARGET_ENTROPY:
        return SAC_TARGET_ENTROPY[family], "REDQ's table"
    return -float(act_dim), "-action_dim (SAC's heuristic; not in REDQ's table)"


# --- Seeding and devices ---
def seed_everything(seed: int, torch_deterministic: bool = True, torch_threads: int = 1) -> None:
    """Seed python, numpy and torch; pin torch's CPU threads (one is fastest when runs share a machine)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(torch_threads)
    torch.backends.cudnn.deterministic = torch_deterministic


def pick_device(cuda: bool) -> torch.device:
    return torch.device("cuda" if cuda and torch.cuda.is_available() else "cpu")


def deterministic_cuda() -> None:
    """--torch-deterministic on CUDA, before the first cuBLAS call (docs/long-runs.md)."""
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch._inductor.config.deterministic = True


# --- Environments and evaluation ---
def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """`gym.make`, checked: a known id (a removed version names the current one), a flat Box
    observation and a bounded Box action space."""
    try:
        with warnings.catch_warnings():  # a removed version: our one line, not gymnasium's warning first
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.filterwarnings("ignore", ".*latest versioned environment")  # `Pendulum`: the header names v1
            env = gym.make(env_id, **kwargs)
    except (gym.error.Error, ImportError) as err:  # gymnasium 1.x raises ImportError for Hopper-v3
        name, _, version = env_id.rpartition("-v")  # a version that is no number ('5 '): not a removed version
        versions = [s.version for s in gym.registry.values() if s.name == name.split("/")[-1] and s.version]
        missing = isinstance(err, gym.error.DependencyNotInstalled)  # Hopper-v4 without MuJoCo: not removed
        if versions and version.isdigit() and f"{name}-v{max(versions)}" != env_id and not missing:
            major = gym.__version__.split(".")[0]
            raise ConfigError(
                f"{env_id} is not available in gymnasium {major}.x: use {name}-v{max(versions)}"
            ) from None
        if isinstance(err, (ImportError, gym.error.DependencyNotInstalled)):  # Box2D's, MuJoCo's: not unknown
            raise ConfigError(f"environment {env_id!r} cannot be made: {err}") from None
        raise ConfigError(f"unknown environment id {env_id!r} ({err})") from None
    except TypeError as err:  # a keyword this version of the environment does not take
        raise ConfigError(f"environment {env_id!r} rejects the keywords {kwargs}: {err}") from None
    space, obs_space = env.action_space, env.observation_space
    if not isinstance(space, gym.spaces.Box):
        problem = (
            f"{env_id} has a {type(space).__name__} action space; these algorithms need a continuous Box action space"
        )
    elif len(space.shape) != 1 or not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
        problem = f"{env_id} has the action space {space}; these algorithms need a flat Box with finite low and high"
    elif not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        problem = f"{env_id} needs a flat Box observation, got {obs_space}: wrap it in gymnasium's FlattenObservation"
    else:
        return env
    env.close()
    raise ConfigError(problem)


@dataclass
class Evaluation:
    """One row of evaluations.csv; `q_estimate` and `mc_return` are None when no state has a nearly
    complete Monte Carlo return (`evaluate`), `bias_states` counts the states they average."""

    return_mean: float
    return_std: float
    normalized_score: float | None
    q_estimate: float | None
    mc_return: float | None
    bias_states: int


def complete_return_horizon(gamma: float, tail: float = 0.01) -> int | None:
    """The smallest H with gamma^H <= tail (459 at gamma 0.99): a return of H rewards misses at most
    `tail` of the discounted weight. None when gamma is 1."""
    if gamma >= 1.0:
        return None
    horizon = max(1, math.ceil(math.log(tail) / math.log(gamma))) if gamma > 0 else 1
    while horizon > 1 and gamma ** (horizon - 1) <= tail:  # checked both ways: the logarithm's round-off
        horizon -= 1
    while gamma**horizon > tail:
        horizon += 1
    return horizon


def complete_returns(
    rewards: Sequence[float],
    terminated: bool,
    gamma: float,
    horizon: int | None,
    entropy: Sequence[float] | None = None,
) -> np.ndarray:
    """The discounted returns of the states whose return is nearly complete (all if it terminated, else `horizon`
    or more rewards before the cut); with SAC's `entropy`: G_t = r_t + sum_k>=1 gamma^k (r_t+k + entropy_t+k)."""
    returns = np.zeros(len(rewards))
    running = 0.0  # the return from step t + 1 on, its entropy terms included
    for t in reversed(range(len(rewards))):
        returns[t] = rewards[t] + gamma * running
        running = returns[t] if entropy is None else returns[t] + entropy[t]
    needed = 1 if terminated else math.inf if horizon is None else horizon
    return returns[: max(0, len(rewards) - needed + 1)]


def evaluate(
    env: gym.Env,
    policy: Callable,
    q_value: Callable | None,
    seed: int,
    episodes: int,
    gamma: float,
    score_env_id: str | None = None,
) -> Evaluation:
    """`episodes` deterministic episodes and the Q-bias (TD3's; None: none): mean Q(s, pi(s)) against the discounted
    return that followed, on states whose return is nearly complete; `score_env_id`'s D4RL returns give the score."""
    horizon = complete_return_horizon(gamma)
    returns, states, mc_returns = [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        episode_states, rewards, terminated, truncated = [], [], False, False
        while not (terminated or truncated):
            episode_states.append(obs)
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            rewards.append(float(reward))
        returns.append(sum(rewards))
        mc = complete_returns(rewards, terminated, gamma, horizon)
        states.extend(episode_states[: len(mc)])
        mc_returns.append(mc)
    return_mean = float(np.mean(returns))
    q_estimate = mc_return = None
    if states:
        mc_return = float(np.mean(np.concatenate(mc_returns)))
        if q_value is not None:
            q_estimate = float(np.mean(q_value(np.asarray(states, dtype=np.float32))))
    score = None if score_env_id is None else d4rl_normalized_score(score_env_id, return_mean)
    return Evaluation(return_mean, float(np.std(returns)), score, q_estimate, mc_return, len(states))


def record_first_episodes(env: gym.Env, video_dir: Path, eval_episodes: int) -> gym.Env:
    """--capture-video: each evaluation's first episode (headless: MUJOCO_GL=egl or osmesa)."""
    return gym.wrappers.RecordVideo(env, str(video_dir), episode_trigger=lambda ep: ep % eval_episodes == 0)


class ReplayableEpisode(gym.Wrapper):
    """The training env, keeping the episode's reset (seed or RNG state) and actions so that `load_state_dict`
    replays it exactly (MuJoCo's saved state is not exact for Humanoid), and its return and length so far."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self.reset_seed = seed
        self.reset_rng = None if seed is not None else self.env.unwrapped.np_random.bit_generator.state
        self.actions: list[np.ndarray] = []
        self.episode_return, self.episode_length = 0.0, 0
        out = self.env.reset(seed=seed, options=options)
        self.obs = out[0]
        return out

    def step(self, action):
        self.actions.append(action)
        out = self.env.step(action)
        self.obs = out[0]
        self.episode_return += float(out[1])
        self.episode_length += 1
        return out

    def state_dict(self) -> dict[str, Any]:
        return {
            "reset_seed": self.reset_seed,
            "reset_rng": self.reset_rng,
            # Each action as it was passed, dtype included: Hopper's control cost squares it in float32.
            "actions": [torch.from_numpy(np.asarray(a)) for a in self.actions],
            "np_random": self.env.unwrapped.np_random.bit_generator.state,
            "action_space": self.action_space.np_random.bit_generator.state,
            "obs": torch.from_numpy(np.asarray(self.obs)),
        }

    def load_state_dict(self, state: dict[str, Any]) -> np.ndarray:
        """Replay the saved episode; returns its current observation."""
        if state["reset_seed"] is None:
            self.env.unwrapped.np_random.bit_generator.state = state["reset_rng"]
        self.reset(seed=state["reset_seed"])
        for action in state["actions"]:
            self.step(action.numpy())
        self.env.unwrapped.np_random.bit_generator.state = state["np_random"]
        self.action_space.np_random.bit_generator.state = state["action_space"]
        if not np.array_equal(self.obs, state["obs"].numpy()):
            print(
                "warning: replaying the episode in progress gave another observation (is the environment "
                "deterministic?); the run goes on from the replayed state, not bit for bit",
                file=sys.stderr,
            )
        return self.obs


# --- D4RL scores and offline datasets (D4RL HDF5 files, Minari datasets) ---
D4RL_REF_SCORES = {  # D4RL's reference returns: (random policy, expert policy)
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7),
}


def d4rl_normalized_score(env_id: str, episode_return: float) -> float | None:
    """`100 * (R - R_random) / (R_expert - R_random)`; None for environments D4RL has no scores for."""
    ref = D4RL_REF_SCORES.get(env_family(env_id).lower())
    if ref is None:
        return None
    return 100.0 * (episode_return - ref[0]) / (ref[1] - ref[0])


@dataclass
class OfflineDataset:
    """Transitions as float32 arrays, `terminals` the true terminations (time limits are not)."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    source: str
    env_spec: gym.envs.registration.EnvSpec | None = None  # Minari datasets carry their env

    def __len__(self) -> int:
        return len(self.observations)

    def normalize_states(self, *policies: torch.nn.Module) -> None:
        """TD3+BC's state normalization in place, by the states' mean and std + 1e-3; each policy keeps
        both (`obs_mean`, `obs_std`) to act on raw observations."""
        mean, std = self.observations.mean(0), self.observations.std(0) + 1e-3
        self.observations = (self.observations - mean) / std
        self.next_observations = (self.next_observations - mean) / std
        for policy in policies:
            policy.obs_mean.copy_(torch.from_numpy(mean))
            policy.obs_std.copy_(torch.from_numpy(std))


def _checked(arrays: dict[str, np.ndarray], source: str) -> dict[str, np.ndarray]:
    """Same length, right rank, all finite; float32 from here on."""
    lengths = {key: len(value) for key, value in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise ConfigError(f"dataset {source}: arrays have different lengths {lengths}")
    if lengths["observations"] == 0:
        raise ConfigError(f"dataset {source}: holds no transitions")
    out = {}
    for key, value in arrays.items():
        value = np.asarray(value)
        if key in ("rewards", "terminals", "timeouts"):
            value = value.reshape(len(value), -1)
            if value.shape[1] != 1:
                raise ConfigError(f"dataset {source}: {key!r} must hold one value per transition")
            value = value[:, 0]
        elif value.ndim != 2:
            raise ConfigError(f"dataset {source}: {key!r} must be 2-D, got shape {value.shape}")
        out[key] = value.astype(np.float32)
        if not np.isfinite(out[key]).all():
            raise ConfigError(f"dataset {source}: {key!r} holds NaN or inf")
    return out


def _load_d4rl_hdf5(path: Path) -> OfflineDataset:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            required = ["observations", "actions", "rewards", "terminals"]
            if missing := [key for key in required if key not in f]:
                minari = "; a Minari dataset's file? give its directory" if "episode_0" in f else ""
                raise ConfigError(f"dataset {path}: missing required key(s) {missing}{minari}")
            if "next_observations" not in f and "timeouts" not in f:
                raise ConfigError(f"dataset {path}: needs 'timeouts' (or 'next_observations') to find episode ends")
            names = required + [k for k in ("timeouts", "next_observations") if k in f]
            data = _checked({key: f[key][()] for key in names}, str(path))
    except OSError as err:
        raise ConfigError(f"dataset {path}: not a readable HDF5 file ({err})") from None
    obs = data["observations"]
    # The rows of D4RL's qlearning_dataset (TD3+BC's and the SQT authors'): all but the last and those at
    # a time limit (no timeouts: all). Next state: the file's, else obs[i + 1] (masked by done after a termination).
    keep = np.ones(len(obs), dtype=bool)
    if "timeouts" in data:
        keep = data["timeouts"] < 0.5
        keep[-1] = False
    if not keep.any():
        raise ConfigError(f"dataset {path}: no transition has a valid next observation")
    next_obs = data["next_observations"] if "next_observations" in data else np.concatenate([obs[1:], obs[-1:]])
    arrays = (obs, data["actions"], data["rewards"], next_obs, data["terminals"])
    return OfflineDataset(*(x[keep] for x in arrays), source=f"D4RL HDF5 file {path}")


def _load_minari(dataset: str) -> OfflineDataset:
    try:
        import minari
    except ImportError as err:
        raise ConfigError(f"Minari dataset {dataset!r} needs `pip install minari[hdf5]` ({err})") from None
    path = Path(dataset).expanduser()
    try:
        if path.is_dir():
            data_path = path / "data" if (path / "data").is_dir() else path
            ds, source = minari.MinariDataset(str(data_path)), f"Minari dataset directory {path}"  # as given
        else:
            ds, source = minari.load_dataset(dataset, download=False), f"Minari dataset {dataset}"
    except FileNotFoundError:
        root = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")
        raise ConfigError(
            f"dataset {dataset!r} is neither a file, a directory, nor a Minari dataset under {root}: fetch it on a "
            f"machine with internet with `minari download {dataset}` and copy it there (MINARI_DATASETS_PATH moves "
            "where it is looked for), or see docs/offline.md"
        ) from None
    except (ValueError, KeyError, OSError) as err:
        files = sorted(p for p in path.glob("*.h*5") if p.suffix in (".hdf5", ".h5"))  # glob: none if unreadable
        hint = f"; a D4RL file is given itself: --dataset {files[0]}" if files else ""  # `--dataset data/`
        raise ConfigError(f"dataset {dataset!r}: not a readable Minari dataset ({err}){hint}") from None
    episodes = list(ds.iterate_episodes())
    if not episodes:
        raise ConfigError(f"{source}: holds no episodes")
    for e in episodes:
        if not isinstance(e.observations, np.ndarray):
            raise ConfigError(f"{source}: observations must be flat arrays, not {type(e.observations)}")
    parts = {
        "observations": [e.observations[:-1] for e in episodes],
        "actions": [e.actions for e in episodes],
        "rewards": [e.rewards for e in episodes],
        "next_observations": [e.observations[1:] for e in episodes],
        "terminals": [e.terminations for e in episodes],
    }
    data = _checked({key: np.concatenate(value) for key, value in parts.items()}, source)
    return OfflineDataset(**data, source=source, env_spec=ds.env_spec)


def load_offline_dataset(dataset: str) -> OfflineDataset:
    """A D4RL-style HDF5 file, a Minari dataset id (under $MINARI_DATASETS_PATH or ~/.minari/datasets,
    never downloaded), or a local Minari dataset directory."""
    path = Path(dataset).expanduser()  # `--dataset=~/d4rl/...`: no shell expands that `~`
    if path.is_file():
        return _load_d4rl_hdf5(path)
    if path.suffix in (".hdf5", ".h5"):
        where = "" if path.is_absolute() else f" in {Path.cwd()}"
        raise ConfigError(
            f"dataset file {dataset} does not exist{where} (none is downloaded at run time: docs/offline.md, "
            "Getting the data; tools/make_d4rl_dataset.py writes a small one to try)"
        )
    return _load_minari(dataset)


D4RL_FILE_FAMILIES = {"hopper": "Hopper", "halfcheetah": "HalfCheetah", "walker2d": "Walker2d", "ant": "Ant"}
# D4RL's v2 data was recorded on mujoco-py's v2/v3 environments; gymnasium's v4 runs the same model files,
# v5 changed some (Walker2d's friction, Ant's contact cost): a D4RL score is the paper's only on those dynamics.
D4RL_ENV_VERSION = "v4"


def make_offline_env(
    env_id: str | None, data: OfflineDataset, dataset: str
) -> tuple[gym.Env, str, dict[str, Any], str]:
    """An offline run's evaluation (env, env_id, env_kwargs, the id's source): --env-id, else the Minari spec, else
    the D4RL file's family on v4 (hopper_medium-v2.hdf5 -> Hopper-v4), sizes checked against the data."""
    env_kwargs: dict[str, Any] = {}
    match = re.match(r"(hopper|halfcheetah|walker2d|ant)[_-]", Path(dataset).name.lower())
    recorded_on = data.env_spec.id if data.env_spec is not None else match and D4RL_FILE_FAMILIES[match.group(1)]
    if env_id is not None:
        env_source = "command line"
        if data.env_spec is not None and data.env_spec.kwargs:  # the data's dynamics may not be the defaults'
            print(
                f"warning: --env-id {env_id} runs with its defaults, not the dataset's {data.env_spec.kwargs}",
                file=sys.stderr,
            )
    elif data.env_spec is not None:
        env_id, env_kwargs, env_source = data.env_spec.id, dict(data.env_spec.kwargs), "Minari dataset spec"
        limit, registered = data.env_spec.max_episode_steps, gym.registry.get(env_id)
        if registered is not None and limit not in (None, registered.max_episode_steps):  # the data's time limit
            env_kwargs["max_episode_steps"] = limit
    elif match is None:
        raise ConfigError(
            f"cannot tell the environment of {dataset} (a D4RL file's name starts hopper_, halfcheetah_, walker2d_ "
            "or ant_); pass --env-id"
        )
    else:
        env_id = f"{recorded_on}-{D4RL_ENV_VERSION}"
        env_source = f"D4RL file name ({D4RL_ENV_VERSION}: the dynamics D4RL was recorded on)"
    if env_family(env_id) == "Ant" and data.observations.shape[1] in (111, 27):
        if data.observations.shape[1] == 111:  # D4RL's Ant: 27 real dimensions, then 84 zeros (cfrc_ext)
            if np.abs(data.observations[:, 27:]).max() > 0 or np.abs(data.next_observations[:, 27:]).max() > 0:
                raise ConfigError(f"{data.source}: 111-dim Ant data with non-zero dims past 27")
            data.observations = np.ascontiguousarray(data.observations[:, :27])
            data.next_observations = np.ascontiguousarray(data.next_observations[:, :27])
        if not env_id.endswith("-v4"):  # v5's 27-dim observation; v4's default is already 27
            env_kwargs.setdefault("include_cfrc_ext_in_observation", False)
    env = make_env(env_id, **env_kwargs)
    sizes = (data.observations.shape[1], data.actions.shape[1])
    env_sizes = (env.observation_space.shape[0], env.action_space.shape[0])
    if sizes != env_sizes:
        env.close()
        raise ConfigError(
            f"{data.source}: observation/action sizes {sizes[0]}/{sizes[1]} do not match "
            f"{env_id}'s {env_sizes[0]}/{env_sizes[1]}"
        )
    low, high = env.action_space.low - 1e-3, env.action_space.high + 1e-3
    if ((data.actions < low) | (data.actions > high)).any():  # a policy bounded by the Box never reaches them
        print(
            f"warning: {data.source}: actions outside {env_id}'s bounds (the data scaled otherwise?)", file=sys.stderr
        )
    if recorded_on and env_family(recorded_on) != env_family(env_id):  # sizes can match (Walker2d's, HalfCheetah's)
        print(f"warning: --env-id {env_id} is not the dataset's task ({recorded_on})", file=sys.stderr)
    return env, env_id, env_kwargs, env_source


# === The run toolbox: what each script's train() calls, one thing per call ===
# (Its own imports here, so that the part above stands alone.)
import contextlib  # noqa: E402
import copy  # noqa: E402
import csv  # noqa: E402
import dataclasses  # noqa: E402
import difflib  # noqa: E402
import errno  # noqa: E402
import functools  # noqa: E402
import hashlib  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shlex  # noqa: E402
import signal  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
import typing  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from typing import Annotated  # noqa: E402

import tyro  # noqa: E402
from tqdm import tqdm  # noqa: E402

fcntl = importlib.import_module("fcntl") if os.name == "posix" else None  # the run directory's lock (hold_run_dir)


def optional(section: str, name: str, needed_by: str | None = None) -> Any:
    """`name` from an optional section at the end of this file. A copy cut before it has none: None,
    or for `needed_by` (what needs it) the one-line error."""
    found = globals().get(name)
    if found is None and needed_by is not None:
        raise ConfigError(f"{needed_by} needs the {section} section of common.py, which this copy does not have")
    return found


# --- The flags every script shares, and the checks made before anything starts ---
@dataclass(frozen=True)
class Range:
    """A numeric flag's valid values: finite, `low <= x` (`low < x` if `low_open`) and `x <= high` (None: no
    bound, but a `high` needs a `low`); `why` is said in the error. Used as `Annotated[type, Range(...)]`."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    why: str | None = None

    def __contains__(self, x: float) -> bool:
        # NaN compares False with every bound, and is not finite: outside every range. An int is finite, however long.
        above = self.low is None or (x > self.low if self.low_open else x >= self.low)
        return above and (self.high is None or x <= self.high) and (isinstance(x, int) or math.isfinite(x))

    def describe(self, value: float) -> str:
        low, high = (int(x) if x is not None and float(x).is_integer() else x for x in (self.low, self.high))
        if high is not None:
            text = f"in {'(' if self.low_open else '['}{low}, {high}]"
        else:
            text = "finite" if low is None else f"{'>' if self.low_open else '>='} {low}"
        if not isinstance(value, int) and not math.isfinite(value) and low is not None:
            text = f"finite and {text}"
        return text + (f" ({self.why})" if self.why else "")


def flag(name: str) -> str:
    """The command-line flag of an Args field: `total_timesteps` -> `--total-timesteps`."""
    return "--" + name.replace("_", "-")


def arg_ranges(args_cls: type) -> dict[str, Range]:
    """Each field's Range (a subclass that declares a field again without one keeps its base class's)."""
    classes = reversed([c for c in args_cls.__mro__ if dataclasses.is_dataclass(c)])
    hints = [(name, hint) for c in classes for name, hint in typing.get_type_hints(c, include_extras=True).items()]
    return {name: m for name, hint in hints for m in getattr(hint, "__metadata__", ()) if isinstance(m, Range)}


# --compile's default: on from this many critic updates, where compiling pays back its cost (docs/speed.md);
# every test and the quickstart stay below it.
COMPILE_FROM_UPDATES = 100_000
COMPILE_DEFAULT = (
    f"(default: on from {COMPILE_FROM_UPDATES:,} critic updates, where compiling pays, if this machine can)"
)


@dataclass
class RunArgs:
    """The generic flags. Each script's `Args(RunArgs)` adds its algorithm's, SQT's and offline's."""

    # The basic flags, declared here so that --help lists them first (a field keeps the place where a
    # base class declared it); each script declares them again (all but seed), with its default and help.
    env_id: str | None = None
    total_timesteps: int = 1_000_000
    seed: Annotated[int, Range(0, 2**32 - 1, why="numpy's seed range")] = 1
    """seed of the experiment"""
    alpha: float | str | None = None
    t_switch: int | None = None
    offline: bool = False
    dataset: str | None = None

    # The run: name, device, speed, tracking, outputs, checkpoints, evaluation.
    exp_name: str = "sqt"
    """the name of this experiment, part of the run directory's name"""
    torch_deterministic: bool = True
    """deterministic CUDA kernels (docs/long-runs.md; --no-torch-deterministic: off); a CPU run is so either way"""
    cuda: bool = True
    """use CUDA when available (--no-cuda: the CPU)"""
    torch_threads: Annotated[int, Range(1)] = 1
    """torch CPU threads; 1 is fastest when several runs share a machine"""
    compile: Annotated[bool | None, tyro.conf.DisallowNone, tyro.conf.arg(help_behavior_hint=COMPILE_DEFAULT)] = None
    """torch.compile each whole update step into one graph: eager's to float round-off (docs/speed.md)"""
    bf16: bool = False
    """bfloat16 matmuls in updates: other numerics (float32 weights, output layers, targets, losses; docs/speed.md)"""
    cuda_graphs: bool = False
    """with --compile on CUDA, replay each compiled step as a CUDA graph (inductor's reduce-overhead; docs/speed.md)"""
    track: bool = False
    """if toggled, the run is tracked with Weights and Biases (needs wandb)"""
    wandb_project_name: str = "sqt"
    """the wandb project name"""
    wandb_entity: str | None = None
    """the wandb entity (team)"""
    capture_video: bool = False
    """if toggled, the first episode of each evaluation is recorded to `videos/` (needs moviepy)"""
    save_model: bool = False
    """if toggled, the whole agent and the evaluated policy are saved to `model.pt` in the run directory at the end"""
    run_dir: str | None = None
    """write the run into this new or empty directory; None: runs/{env_id}__{exp_name}__{seed}__{time}/"""
    checkpoint_freq: Annotated[int, Range(0)] = 10_000
    """steps between full-state checkpoints (checkpoint.pt, also at the end and on SIGTERM/Ctrl-C); 0: none"""
    resume: str | None = None
    """continue the run in this directory from its checkpoint.pt, exactly, with its config.json's settings"""
    eval_freq: Annotated[int, Range(1)] = 5000
    """steps between evaluations (and one at step 0 and at the last step)"""
    eval_episodes: Annotated[int, Range(1)] = 10
    """deterministic episodes per evaluation"""

    # --alpha auto's controller (AlphaController, docs/auto-alpha.md).
    auto_step: Annotated[float, Range(0, low_open=True)] = 0.2
    """--alpha auto: alpha's step per update, alpha *= exp(auto_step * clip(bias / m, -1, 1)), m: running mean |bias|"""
    auto_floor: Annotated[float, Range(0, low_open=True)] = 0.001
    """--alpha auto: alpha's least value but 0; below it alpha is 0 (the base algorithm)"""
    auto_max: Annotated[float, Range(0, low_open=True)] = 10.0
    """--alpha auto: alpha's largest value"""
    auto_interval: Annotated[int, Range(1)] = 1000
    """--alpha auto: environment steps between updates (each at an episode's end)"""
    auto_window: Annotated[int, Range(1)] = 5000
    """--alpha auto: the most recent states with a nearly complete return the critic's bias is measured on"""
    auto_min_states: Annotated[int, Range(1)] = 500
    """--alpha auto: an update with fewer states (with a nearly complete return) is skipped"""


def check_args(args: Any) -> None:
    """Bad input that needs no environment or dataset to see: each field of its type (the command line's
    tyro checks that; train(Args(...)) does not), each number inside its Range, the generic flags' rules."""
    for name, hint in typing.get_type_hints(type(args)).items():
        if not _fits(value := getattr(args, name), kinds := _kinds(hint)):
            text = f" (a string: give {value} unquoted)" if isinstance(value, str) and _is_number(value, False) else ""
            raise ConfigError(f"{flag(name)} takes {_said(kinds)}, got {value!r}{text}")
    numbers = {name: Range() for name, hint in typing.get_type_hints(type(args)).items() if _kinds(hint) & {int, float}}
    for name, valid in (numbers | arg_ranges(type(args))).items():  # a number without a Range: finite
        value = getattr(args, name)
        if value is not None and not isinstance(value, str) and value not in valid:  # str: --alpha auto
            raise ConfigError(f"{flag(name)} must be {valid.describe(value)}, got {value}")
    if args.run_dir is not None and args.resume is None:  # new or empty: a run never writes into another's
        check_new_run_dir(args.run_dir)
    if args.offline and args.dataset is None:
        raise ConfigError("--offline needs --dataset (a D4RL HDF5 file or a Minari dataset)")
    if args.dataset is not None and not args.offline:
        raise ConfigError("--dataset is only used with --offline")
    if asked := [flag(name) for name in ("compile", "bf16", "cuda_graphs") if getattr(args, name)]:
        needed_by = f"--resume of a run made with {asked[0]}" if args.resume else asked[0]
        optional("speed flags", "check_speed_flags", needed_by)(args.compile, args.bf16, args.cuda_graphs, args.cuda)
    if args.alpha == "auto":
        optional("--alpha auto", "AlphaController", "--alpha auto")
        if args.offline:
            raise ConfigError(
                "--alpha auto is online only: a dataset's returns are its behavior policy's, not the "
                "learned policy's, so they measure no bias of the critic"
            )
        if args.alpha_ramp_steps:
            raise ConfigError("--alpha-ramp-steps does not apply to --alpha auto, which moves alpha gradually itself")
        if args.auto_floor >= args.auto_max:
            raise ConfigError(f"--auto-floor {args.auto_floor} must be below --auto-max {args.auto_max}")
    elif given := [
        f.name for f in dataclasses.fields(RunArgs) if f.name[:5] == "auto_" and getattr(args, f.name) != f.default
    ]:
        raise ConfigError(f"{flag(given[0])} applies only with --alpha auto, which this run does not use")
    for name, module in (("capture_video", "moviepy"), ("track", "wandb")):  # neither is in requirements.txt
        try:
            getattr(args, name) and importlib.import_module(module)
        except ImportError:
            raise ConfigError(f"{flag(name)} needs {module}: pip install {module}") from None


def plain_values(args: Any) -> dict[str, Any]:
    """The fields a driver gave as numpy scalars or paths (np.linspace's alphas, a Path), as the Python numbers and
    strings config.json and checkpoint.pt hold (json would write "0.1", torch.load's weights_only refuses them)."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(args)}
    paths = {name: os.fspath(value) for name, value in given.items() if isinstance(value, os.PathLike)}
    return {**paths, **{name: value.item() for name, value in given.items() if isinstance(value, np.generic)}}


def check_new_run_dir(run_dir: str | Path) -> None:
    """--run-dir, before anything is made: a new or empty directory that this process can make and write into."""
    if not str(run_dir).isprintable():  # a newline: every line that names the directory would break
        raise ConfigError(f"--run-dir {str(run_dir)!r}: the name has a newline or another control character")
    if not str(run_dir).strip():  # "" is the working directory itself
        raise ConfigError(f"--run-dir {str(run_dir)!r}: no directory named; give a new or empty one")
    path = Path(run_dir).absolute()
    try:
        if path.is_dir() and any(path.iterdir()):
            raise ConfigError(f"--run-dir {run_dir} already holds files; give a new or empty directory")
        there = next(p for p in (path, *path.parents) if p.exists())  # what exists of it: the rest is to be made
        if not there.is_dir():
            raise ConfigError(f"--run-dir {run_dir}{'' if there == path else f': {there}'} is a file, not a directory")
        longest = os.pathconf(there, "PC_NAME_MAX") if hasattr(os, "pathconf") else math.inf  # Windows: no query
    except OSError as err:  # a name too long, a directory that cannot be read
        raise ConfigError(f"--run-dir {run_dir}: {err.strerror}") from None
    if not os.access(there, os.W_OK | os.X_OK):
        raise ConfigError(f"--run-dir {run_dir}: {there} is not writable (its permissions, or a read-only filesystem)")
    if any(len(os.fsencode(name)) > longest for name in path.relative_to(there).parts):
        raise ConfigError(f"--run-dir {run_dir}: a name in it is longer than this filesystem's {longest} bytes")


# --sqt-form, where SQT's penalty enters the target: the SQT authors' code and eq. 11 differ there (docs/fidelity.md).
SQT_FORMS = {
    "bootstrap": "the authors' code: penalty inside gamma * (1 - done)",
    "eq11": "the paper's eq. 11: penalty outside",
}


def resolve_sqt(
    algorithm: str, env_id: str, alpha: float | str | None, t_switch: int | None
) -> tuple[float | str, int, dict[str, str]]:
    """The (alpha, t_switch) a run uses: the user's values, else the paper's, with their sources;
    --alpha auto's controller starts at step 0 (AUTO_T_SWITCH)."""
    alpha_source = t_switch_source = "command line"
    if alpha is None:
        alpha, alpha_source = paper_alpha(algorithm, env_id)
    if t_switch is None and alpha == "auto":
        t_switch = optional("--alpha auto", "AUTO_T_SWITCH", "--alpha auto")
        t_switch_source = "--alpha auto's default: the controller decides when alpha leaves 0"
    elif t_switch is None:
        t_switch, t_switch_source = paper_t_switch(algorithm, env_id)
    return alpha, t_switch, {"alpha": alpha_source, "t_switch": t_switch_source}


def compile_choice(args: Any, resumed: Resumed | None, updates_per_step: int) -> tuple[bool, str, str]:
    """Whether the run compiles its steps, why (the header's words), and the setting's source: a resumed
    run as it started; a new one by --compile, else by `choose_compile`'s default."""
    toolchain = optional("speed flags", "compile_toolchain_missing")
    lacking = toolchain and toolchain(args.cuda and torch.cuda.is_available())
    if resumed is not None:
        use = bool(resumed.config["args"].get("compile"))
        if use:  # the run compiled where it started: so must this machine
            optional("speed flags", "compile_toolchain_missing", "--resume of a run made with --compile")
            if lacking:
                raise ConfigError(f"--compile: {lacking}")
        return use, "as the run started", resumed.config.get("sources", {}).get("compile", "command line")
    updates = expected_updates(args.total_timesteps, 0 if args.offline else args.learning_starts, updates_per_step)
    use, reason = choose_compile(
        args.compile, updates, lacking if toolchain else "this copy of common.py has no speed flags section"
    )
    return use, reason, "command line" if args.compile is not None else f"default: {reason}"


# --- The run: its settings, outputs, schedule calls and state, in one object a script's train() drives ---
DEFAULT_ENV_ID = "Hopper-v5"
LOG_EVERY = 1000  # steps between loss/SPS logs (and the last step); each log calls .item(), a GPU sync


class Run:
    """One training run (the README walks through one): `Run(args, ...)` checks the flags, opens --resume,
    seeds, makes the envs or loads the dataset; `start` opens the outputs; the loop calls the rest."""

    def __init__(self, args: Any, algorithm: str, script: str, check: Callable | None = None, *, updates_per_step=1):
        check_args(args)
        if check is not None:
            check(args)
        self.args, self.algorithm, self.script = args, algorithm, script
        self.resumed = open_resume(args, script) if args.resume else None
        self.finished = self.resumed is not None and self.resumed.step == args.total_timesteps
        if self.finished:
            return
        use, self.compile_reason, compile_source = compile_choice(args, self.resumed, updates_per_step)
        args = self.args = dataclasses.replace(args, compile=use, **plain_values(args))
        seed_everything(args.seed, args.torch_deterministic, args.torch_threads)
        self.device = pick_device(args.cuda)
        if args.torch_deterministic and self.device.type == "cuda":
            deterministic_cuda()
        self.transfers = HostTransfers(self.device)  # the loop's copies: one host sync per step on CUDA
        self.env, self.eval_env, self.data, self.env_id, self.env_kwargs, env_source = make_envs(args)
        self.fingerprint = None if self.data is None else dataset_fingerprint(self.data)
        alpha, self.t_switch, sources = resolve_sqt(algorithm, self.env_id, args.alpha, args.t_switch)
        self.sources = {name: self._source(name, source) for name, source in sources.items()}
        self.sources["compile"], self.env_source = compile_source, self._source("env_id", env_source)
        self.resolved: dict[str, Any] = {"env_id": self.env_id, "alpha": alpha, "t_switch": self.t_switch}
        self.learning_starts = 0 if args.offline else args.learning_starts
        auto = optional("--alpha auto", "AlphaController", "--alpha auto") if alpha == "auto" else None
        self.controller = auto and auto(args, self.t_switch)

    @property
    def alpha(self) -> float:
        """SQT's alpha: the resolved one, or --alpha auto's controller's at this moment."""
        return self.controller.alpha if self.controller is not None else self.resolved["alpha"]

    @property
    def name(self) -> str:
        """What runs, as config.json names it: `TD3+SQT`, `TD3+BC+SQT` (offline), `TD3` (--alpha 0)."""
        sqt = self.controller is not None or self.resolved["alpha"] > 0
        return self.algorithm + ("+BC" if self.args.offline else "") + ("+SQT" if sqt else "")

    @property
    def label(self) -> str:
        """The name in the header, the bar and the footer, saying so where SQT never acts."""
        if not self.name.endswith("+SQT") or self.t_switch < self.args.total_timesteps:
            return self.name
        return f"{self.name[:-4]} (SQT never acts: t_switch {self.t_switch:,} ≥ {self.args.total_timesteps:,} steps)"

    def resolve(self, name: str, default: Any, source: str) -> Any:
        """A flag whose None means a value the run works out (SAC's target entropy, REDQ's utd_ratio):
        the command line's, else `default`, recorded in config.json with its source."""
        given = getattr(self.args, name)
        value, source = (default, source) if given is None else (given, "command line")
        self.sources[name], self.resolved[name] = self._source(name, source), value
        return value

    def _source(self, name: str, source: str) -> str:
        """`source`, or on --resume the run's own (its args hold its resolved values as if typed)."""
        return source if self.resumed is None else self.resumed.config.get("sources", {}).get(name, source)

    def start(
        self,
        agent: Any,
        buffer: Any,
        act: Callable,
        q_value: Callable,
        *,
        rngs: dict | None = None,
        model: dict | None = None,
        loop_state: Any = None,
        notes: Sequence[str] = (),
    ) -> np.ndarray | None:
        """Open the outputs, on --resume put every state back; returns the first observation (None offline). `act`
        and `q_value(states, actions=None)` take device tensors; `model`: model.pt's extras."""
        args, resumed = self.args, self.resumed
        self.agent, self.buffer, self._act, self._q_value = agent, buffer, act, q_value
        self.rngs, self.model, self.loop_state, self.notes = rngs or {}, model or {}, loop_state, list(notes)
        if resumed is not None:
            with loading_checkpoint(resumed, self.fingerprint):
                agent.load_state_dict(resumed.state["agent"])
                if buffer is not None:
                    buffer.load_state_dict(resumed.state.pop("buffer"))  # popped: the file's mapping goes
        self.run_dir = resumed.run_dir if resumed else make_run_dir(self.env_id, args.exp_name, args.seed, args.run_dir)
        self.settings = {**dataclasses.asdict(args), "run_dir": str(self.run_dir), **self.resolved}
        self.out = Outputs(self, resumed)
        obs, _ = self.env.reset(seed=args.seed)
        self.env.action_space.seed(args.seed)
        self.metrics: dict[str, torch.Tensor] = {}
        self.trained_alpha = 0.0  # the alpha of the latest update, the one its logged metrics used
        self.evaluations: list[dict[str, Any]] = []
        self.eval_time, self.start_time, self.start_step, self.trained_from = 0.0, time.time(), 0, None
        self.compiling = self.updated = False  # the bar's: a compile note, an update in this step
        self.process_start = self.start_time  # start_time is the whole run's: set back on --resume
        if resumed is not None:
            obs = restore_state(self, resumed.state)
        self.global_step = self.start_step - 1
        self.guard = DivergenceGuard(self.start_step, None if resumed is None else self.start_step)
        self.next_checkpoint = next_checkpoint_step(self.start_step, args.checkpoint_freq, args.total_timesteps)
        return None if args.offline else obs

    @torch.no_grad()
    def policy(self, obs: np.ndarray) -> np.ndarray:
        """The script's `act` on a host observation (one host sync per step on CUDA)."""
        return self.transfers.to_host(self._act(self.transfers.to_device(obs)))

    @torch.no_grad()
    def q_value(self, states: np.ndarray, actions: np.ndarray | None = None) -> np.ndarray:
        """The script's `q_value` on host arrays: Q(s, pi(s)), or Q(s, a)."""
        as_tensor = functools.partial(torch.as_tensor, dtype=torch.float32, device=self.device)
        return self._q_value(as_tensor(states), None if actions is None else as_tensor(actions)).cpu().numpy()

    def __enter__(self) -> Run:
        print(header(self), flush=True)
        if self.label != self.name:
            print(never_acts_warning(self), file=sys.stderr, flush=True)
        total = self.args.total_timesteps
        self.pbar = Progress(self.start_step, f"{self.label} {self.env_id}", total)
        self.pbar.set_postfix_str(self._postfix(), refresh=False)
        self.signals = StopSignals().install()  # SIGTERM, Ctrl-C: recorded; the loop stops at a step's end
        return self

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: Any) -> None:
        """However the run ends: the signal handlers back, model.pt (unless it diverged), the footer (if it
        finished), every output and environment closed (a second Ctrl-C in model.pt's write too)."""
        self.signals.restore()
        self.pbar.close()
        try:
            if self.args.save_model and not isinstance(exc, Diverged):
                save_model(self)
            if exc is None:
                print(footer(self), flush=True)
        finally:
            self.out.close()
            self.env.close()
            self.eval_env.close()

    def steps(self) -> Iterator[int]:
        """The steps still to run, under the progress bar; a new run is first evaluated at step 0."""
        if self.resumed is None:
            self.evaluate(0)
        for global_step in range(self.start_step, self.args.total_timesteps):
            if self.trained_from is None and global_step >= self.learning_starts:
                self.trained_from, self.compiling = (time.time(), self.eval_time), self.args.compile
                self.pbar.set_postfix_str(self._postfix(), refresh=self.compiling)  # a pause, not a hang
            self.global_step = global_step
            yield global_step
            if self.updated and not self.compiling:  # the bar's clock: ends of steps that trained (TD7's bursts)
                self.pbar.step_trained(global_step + 1)
            self.updated = False
            self.pbar.update()
        self.guard.check(self.args.total_timesteps)

    def record(self, obs: np.ndarray, action: np.ndarray, reward: float, entropy: float = 0.0) -> None:
        """--alpha auto's signal, a step the agent acted in (SAC: with -ent_coef * log pi(a|s)); else nothing."""
        if self.controller is not None and self.global_step >= self.learning_starts:
            self.controller.record(obs, action, reward, entropy)

    def end_episode(self, terminated: bool) -> None:
        """A training episode ended: its return and length to TensorBoard; --alpha auto's update when due."""
        step, writer = self.global_step + 1, self.out.writer
        writer.add_scalar("charts/episodic_return", self.env.episode_return, step)
        writer.add_scalar("charts/episodic_length", self.env.episode_length, step)
        if self.controller is not None:
            self.controller.end_episode(self.env.episode_length, terminated)
            if self.controller.due(step):
                for key, value in self.controller.update(step, self.q_value).items():
                    writer.add_scalar(f"auto_alpha/{key}", value, step)

    def observe(self, metrics: dict[str, torch.Tensor]) -> None:
        """An update's detached metrics (no host sync): summed by the NaN stop, the latest kept for the logs.
        Under --compile, the first after every Step of the agent has returned ends the bar's compile note."""
        self.guard.observe(metrics)
        self.metrics.update(metrics)
        self.trained_alpha, self.updated = self.agent.sqt_alpha.value, True
        if self.compiling and all(s.returned for s in vars(self.agent).values() if isinstance(s, Step)):
            self.compiling = False
            self.pbar.set_postfix_str(self._postfix(), refresh=False)

    def log_due(self, step: int) -> bool:
        return step % LOG_EVERY == 0 or step == self.args.total_timesteps  # a short run's losses too

    def log(self, step: int) -> None:
        """Steps per second, SQT's alpha and the latest metrics to TensorBoard, after the NaN check."""
        self.guard.check(step)
        self.out.writer.add_scalar("charts/SPS", step / (time.time() - self.start_time), step)
        if self.metrics:
            self.out.writer.add_scalar("charts/sqt_alpha", self.trained_alpha, step)
            for key, value in self.metrics.items():
                self.out.writer.add_scalar(key, value.item(), step)

    def evaluation_due(self, step: int) -> bool:
        return step % self.args.eval_freq == 0 or step == self.args.total_timesteps

    def evaluate(self, step: int) -> None:
        """`evaluate` the policy (never a diverged one) into evaluations.csv, TensorBoard and the bar."""
        args = self.args
        self.guard.check(step)
        t0 = time.time()
        score_env_id = self.env_id if args.offline else None  # D4RL scores are for offline runs
        ev = evaluate(
            self.eval_env, self.policy, self.q_value, args.seed + 100, args.eval_episodes, args.gamma, score_env_id
        )
        self.eval_time += time.time() - t0
        self.evaluations.append({"step": step, **dataclasses.asdict(ev)})
        self.out.evaluation(step, ev, time.time() - self.start_time, self.trained_alpha)
        if hasattr(self, "pbar"):
            self.pbar.set_postfix_str(self._postfix(), refresh=False)

    def _postfix(self) -> str:
        """The bar's note: the last evaluation's return, SQT's alpha once it acts, and under --compile, from the
        first step that may update until each compiled Step has returned once, that it compiles."""
        notes = [f"eval {self.evaluations[-1]['return_mean']:.1f}"] if self.evaluations else []
        notes += [f"alpha {self.trained_alpha:.3g}"] if self.trained_alpha else []
        return ", ".join(notes + ["compiling the update"] * self.compiling)

    @property
    def stopping(self) -> bool:
        """A SIGTERM or Ctrl-C came: stop at the end of this step (TD7: inside a burst)."""
        return bool(self.signals.signum)

    def stop(self, step: int) -> None:
        """Stop for the signal: a checkpoint of `step` if checkpoints are on (in TD7's burst it holds what the
        step still owes), then Interrupted."""
        if self.args.checkpoint_freq:
            self.save_checkpoint(step)
        raise Interrupted(self.signals.signum, step, self.run_dir, self.script, self.args.checkpoint_freq > 0)

    def checkpoint_due(self, step: int) -> bool:
        return step == self.next_checkpoint

    def save_checkpoint(self, step: int) -> None:
        """checkpoint.pt: everything the loop needs to go on from `step` exactly (never a diverged state)."""
        self.guard.check(step, trained_state(self.agent))
        save_checkpoint(self.run_dir, self.script, step, self.settings, checkpoint_state(self))
        self.guard.checkpoint_step = step
        self.next_checkpoint = next_checkpoint_step(step, self.args.checkpoint_freq, self.args.total_timesteps)

    def result(self) -> dict[str, Any]:
        """The run's directory, evaluations, last metrics, alpha, t_switch, and the training phase's steps
        per second (evaluations not counted; None without training)."""
        if self.finished:
            return finished_run(self.resumed)
        train_sps = None
        if self.trained_from is not None:
            trained = self.args.total_timesteps - max(self.learning_starts, self.start_step)
            seconds = time.time() - self.trained_from[0] - (self.eval_time - self.trained_from[1])
            train_sps = trained / (seconds + 1e-9)
        metrics = {key: value.item() for key, value in self.metrics.items()}
        done = {"run_dir": self.run_dir, "evaluations": self.evaluations, "metrics": metrics}
        return {**done, "alpha": self.resolved["alpha"], "t_switch": self.t_switch, "train_sps": train_sps}


def save_model(run: Run) -> None:
    """model.pt: the agent, the script's extras (`model`) and the settings, written whole or not at all."""
    model = {name: v.state_dict() if isinstance(v, torch.nn.Module) else v for name, v in run.model.items()}
    with atomic_open(run.run_dir / "model.pt") as f:
        torch.save({**run.agent.state_dict(), **model, "args": run.settings}, f)


def load_model(path: str | Path) -> dict[str, Any]:
    """model.pt as a script's `load_actor` reads it (weights only: loading runs no code); a checkpoint.pt is refused."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and state.get("format") == CHECKPOINT_FORMAT:  # the run's whole state
        raise ValueError(f"{path} is a run's checkpoint.pt (for --resume), not the model.pt of --save-model")
    return state


def make_envs(args: Any) -> tuple[gym.Env, gym.Env, OfflineDataset | None, str, dict[str, Any], str]:
    """(training env, evaluation env, dataset, env_id, env_kwargs, the id's source). Online the training
    env is a ReplayableEpisode; offline it only gives the spaces."""
    data = None
    if args.offline:
        try:
            data = load_offline_dataset(args.dataset)
        except ConfigError as err:  # config.json holds the path as given, from where the run started
            moved = args.resume and Path(args.dataset).suffix in (".hdf5", ".h5") and not os.path.isabs(args.dataset)
            raise ConfigError(f"{err}{'; give --dataset its path from here' if moved else ''}") from None
        env, env_id, env_kwargs, env_source = make_offline_env(args.env_id, data, args.dataset)
    else:
        env_kwargs, env_source = {}, "default" if args.env_id is None else "command line"
        env_id = DEFAULT_ENV_ID if args.env_id is None else args.env_id  # "" (an unset shell variable): not Hopper-v5
        env = ReplayableEpisode(make_env(env_id))
        if env.spec is not None and not re.search(r"-v\d+$", env_id):  # `Hopper`: record the version gymnasium took
            module, colon, _ = env_id.rpartition(":")  # `mymodule:MyEnv`: the module too, which --resume imports
            env_id = f"{module}{colon}{env.spec.id}"
        if not env.has_wrapper_attr("_max_episode_steps"):  # no TimeLimit: one that never ends hangs the evaluation
            print(f"warning: {env_id} has no time limit: episodes end only when it ends them", file=sys.stderr)
    eval_env = make_env(env_id, **env_kwargs, **({"render_mode": "rgb_array"} if args.capture_video else {}))
    if args.capture_video:  # its first frame now, not at the first evaluation, with the run directory made
        try:
            with warnings.catch_warnings(action="ignore"):  # GLFW's warnings before its error
                eval_env.reset(seed=args.seed)
                eval_env.render()
        except Exception as err:
            eval_env.close()
            raise ConfigError(
                f"--capture-video: {env_id} cannot render here ({_reason(err)}); on a machine without a display "
                "set MUJOCO_GL=egl or MUJOCO_GL=osmesa (docs/usage.md, Videos)"
            ) from None
    return env, eval_env, data, env_id, env_kwargs, env_source


def checkpoint_state(run: Run) -> dict[str, Any]:
    """checkpoint.pt's contents: the agent, the buffer, the loop's state, every random stream, the log."""
    loop = {"episode": None, "episode_return": 0.0, "episode_length": 0}
    if not run.args.offline:
        loop = {"episode": run.env.state_dict(), "episode_return": run.env.episode_return}
        loop["episode_length"] = run.env.episode_length
    loop.update(metrics=run.metrics, trained_alpha=run.trained_alpha)
    loop.update({} if run.loop_state is None else run.loop_state.state_dict())
    if run.controller is not None:
        loop["alpha_controller"] = run.controller.state_dict()
    log = {"evaluations": run.evaluations, "elapsed_s": time.time() - run.start_time, "eval_time_s": run.eval_time}
    buffer = None if run.buffer is None else run.buffer.state_dict()
    state = {"agent": run.agent.state_dict(), "buffer": buffer, "dataset": run.fingerprint, "loop": loop}
    return {**state, "rng": rng_state(run.rngs, run.device), "log": log}


def restore_state(run: Run, state: dict[str, Any]) -> np.ndarray | None:
    """The checkpoint's loop state back into `run`; returns the replayed episode's observation (None offline)."""
    loop, log, obs = state["loop"], state["log"], None
    if not run.args.offline:
        obs = run.env.load_state_dict(loop["episode"])
        run.env.episode_return, run.env.episode_length = loop["episode_return"], loop["episode_length"]
    run.metrics, run.trained_alpha = loop["metrics"], loop["trained_alpha"]
    if run.controller is not None:
        run.controller.load_state_dict(loop["alpha_controller"])
    if run.loop_state is not None:
        run.loop_state.load_state_dict(loop)
    run.evaluations, run.eval_time = log["evaluations"], log["eval_time_s"]
    run.start_time = time.time() - log["elapsed_s"]
    set_rng_state(state["rng"], run.rngs, run.device)
    run.start_step = state["step"]
    return obs


class Progress(tqdm):
    """tqdm with the training phase's rate, from the end of the first step that trained (compiling done) to the end
    of the latest (TD7's bursts then count whole); no rate or ETA before two (random-action steps would mislead).
    miniters 1: tqdm's adaptive count, learnt on the fast random steps, would leave slow training steps unshown."""

    trained: tuple[tuple[int, float], ...] = ()  # (steps done, time) at the first and the latest such end
    UNTIMED = "{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]"

    def __init__(self, start: int, desc: str, total: int, **kwargs: Any):
        kwargs = {"mininterval": 1.0 if sys.stderr.isatty() else 30.0, "miniters": 1, "dynamic_ncols": True, **kwargs}
        super().__init__(desc=desc, initial=start, total=total, **kwargs)

    def step_trained(self, steps_done: int) -> None:
        self.trained = (*self.trained[:1], (steps_done, self._time()))

    @property
    def format_dict(self) -> dict[str, Any]:
        fields = super().format_dict
        if len(self.trained) == 2 and self.trained[1][1] > self.trained[0][1]:
            (first, since), (last, now) = self.trained
            fields["rate"] = (last - first) / (now - since)
        else:
            fields["bar_format"] = self.UNTIMED
        return fields


def _duration(seconds: float) -> str:
    """`3h12m`, `4m05s`, `12.3s`."""
    if seconds < 59.95:  # not "60.0s"
        return f"{seconds:.1f}s"
    minutes, secs = divmod(round(seconds), 60)
    return f"{minutes}m{secs:02d}s" if minutes < 60 else f"{minutes // 60}h{minutes % 60:02d}m"


def header(run: Run) -> str:
    """The run's start: the algorithm on what, the device, alpha and t_switch with their sources (and the
    target's form), whether it trains and compiles, where the outputs go."""
    args, alpha = run.args, run.resolved["alpha"]
    kwargs = ", ".join(f"{key}={value!r}" for key, value in run.env_kwargs.items())  # as gym.make takes them
    what = run.env_id + (f"({kwargs})" if kwargs else "")
    if run.data is not None:
        what = f"{run.data.source} ({len(run.data):,} transitions), evaluated on {what}"
    unit = "gradient" if args.offline else "environment"
    speed = "".join(f", {flag(name)}" for name in ("bf16", "cuda_graphs") if getattr(args, name))
    lines = [f"{run.label} on {what}, {args.total_timesteps:,} {unit} steps on {run.device}{speed}"]
    if run.controller is not None:
        alpha_text = "auto (set online from the critic's measured bias, from 0)"
    else:
        alpha_text = f"{alpha:g} ({run.sources['alpha']})" + (": the base algorithm" if alpha == 0 else "")
    t_switch = "" if alpha == 0 else f"; t_switch {run.t_switch:,} ({run.sources['t_switch']})"
    lines.append(f"  alpha {alpha_text}{t_switch}")
    if worked_out := [name for name in run.resolved if name in run.sources and name not in ("alpha", "t_switch")]:
        lines.append("  " + "; ".join(f"{flag(n)} {run.resolved[n]} ({run.sources[n]})" for n in worked_out))
    if run.name.endswith("+SQT"):
        lines.append(f"  SQT target: {args.sqt_form} ({SQT_FORMS[args.sqt_form]})")
    if run.learning_starts >= args.total_timesteps:
        lines.append(
            f"  no update: --learning-starts {run.learning_starts:,} is not below --total-timesteps "
            f"{args.total_timesteps:,}, so this run never trains"
        )
    lines.append(f"  --compile: {'on' if args.compile else 'off'} ({run.compile_reason})")
    if run.resumed is not None:
        lines.append(f"  resumed at step {run.start_step:,} from {run.run_dir / CHECKPOINT}")
    lines.append(f"  outputs: {run.run_dir}")
    return "\n".join(lines + [f"  {note}" for note in run.notes])


def never_acts_warning(run: Run) -> str:
    """The warning of a run with alpha > 0 whose t_switch comes too late for SQT to act."""
    return (
        f"warning: t_switch {run.t_switch:,} ({run.sources['t_switch']}) is not before --total-timesteps "
        f"{run.args.total_timesteps:,}: SQT never acts in this run (a smaller --t-switch starts it)"
    )


def footer(run: Run) -> str:
    """The run's end: the wall time (resumed: the whole run's and this process's), SQT's alpha at the end,
    the last evaluation, the outputs."""
    now, args = time.time(), run.args
    done = f"done: {run.label}, step {args.total_timesteps:,} in {_duration(now - run.start_time)}"
    if run.resumed is not None:
        done += (
            f" over the whole run; this process ran {_duration(now - run.process_start)}, from step {run.start_step:,}"
        )
    lines = [done]
    if run.controller is not None:
        lines.append(f"  --alpha auto: alpha {run.trained_alpha:.3g} at the last update")
    elif run.trained_alpha:
        lines.append(f"  SQT acted after step {run.t_switch:,}: alpha {run.trained_alpha:.3g} at the last update")
    if run.evaluations:
        ev = run.evaluations[-1]
        episodes = f"{args.eval_episodes} episode{'s' * (args.eval_episodes != 1)}"
        text = f"  last evaluation (step {ev['step']:,}): return {ev['return_mean']:.1f} +- {ev['return_std']:.1f}"
        text += f" (mean of {episodes})"
        if ev["normalized_score"] is not None:
            text += f", D4RL score {ev['normalized_score']:.1f}"
        if ev["q_estimate"] is not None:
            text += (
                f", Q-bias {ev['q_estimate'] - ev['mc_return']:+.1f} (Q {ev['q_estimate']:.1f} vs the "
                f"discounted MC return {ev['mc_return']:.1f} over {ev['bias_states']:,} states)"
            )
        elif not ev["bias_states"]:  # `evaluate`'s rule: H more rewards before a time limit, or a termination
            text += ", no Q-bias: no evaluated state had a nearly complete return (docs/usage.md, the Q-bias rule)"
        lines.append(text)
    files = ["evaluations.csv", "config.json", "TensorBoard events"]
    files += [name for name in (CHECKPOINT, "model.pt", "videos/") if (run.run_dir / name).exists()]
    lines.append(
        f"  outputs in {run.run_dir}: {', '.join(files)} (tensorboard --logdir {shlex.quote(str(run.run_dir))})"
    )
    return "\n".join(lines)


def trained_state(agent: Any) -> dict[str, Any]:
    """What the NaN stop checks before a checkpoint: the agent's networks, optimizers and trained tensors
    (untrained ones may be infinite on purpose: TD7's running target min and max start at ±inf)."""
    state: dict[str, Any] = {}
    for name, value in vars(agent).items():
        if isinstance(value, torch.nn.Module | torch.optim.Optimizer):
            state[name] = value.state_dict()
        elif isinstance(value, torch.Tensor) and value.requires_grad:
            state[name] = value
    return state


# --- The run directory and its outputs ---
# bias_states: the states behind q_estimate and mc_return (`evaluate`); alpha: SQT's of the latest update.
EVAL_COLUMNS = ["step", "return_mean", "return_std", "normalized_score", "q_estimate", "mc_return", "wall_time_s",
                "bias_states", "alpha"]  # fmt: skip


def make_run_dir(env_id: str, exp_name: str, seed: int, run_dir: str | Path | None = None) -> Path:
    """`run_dir` if given (made if missing), else a new `runs/{env_id}__{exp_name}__{seed}__{unix time}[-n]/`."""
    name = re.sub(r"[/:]", "_", f"{env_id}__{exp_name}")  # `gymnasium/X`, `mymodule:X` (a colon Windows refuses)
    base = Path("runs").resolve() / f"{name}__{seed}__{int(time.time())}"
    path, n = base if run_dir is None else Path(run_dir).resolve(), 1
    while True:
        try:
            path.mkdir(parents=True, exist_ok=run_dir is not None)
            return path
        except OSError as err:  # where check_new_run_dir could not tell (/proc, a read-only working directory)
            if not isinstance(err, FileExistsError) or run_dir is not None:
                raise ConfigError(f"cannot make the run directory {path}: {err.strerror}") from None
            n += 1
            path = base.with_name(f"{base.name}-{n}")


def versions() -> dict[str, str]:
    """The versions a run records; MuJoCo's only where the run imported it (its environment uses it)."""
    found = {"python": platform.python_version(), "torch": torch.__version__, "gymnasium": gym.__version__}
    if "mujoco" in sys.modules:
        found["mujoco"] = sys.modules["mujoco"].__version__
    return {**found, "numpy": np.__version__}


def eval_row(step: int, ev: Evaluation, wall_time_s: float, alpha: float) -> list[Any]:
    """An evaluation's row of evaluations.csv, in EVAL_COLUMNS' order; an empty cell for None."""
    values = (ev.return_mean, ev.return_std, ev.normalized_score, ev.q_estimate, ev.mc_return)
    cells = ["" if value is None else f"{value:.4f}" for value in values]
    return [step, *cells, f"{wall_time_s:.2f}", ev.bias_states, f"{alpha:.6g}"]


class Outputs:
    """config.json (a new run's; --resume updates the run's), TensorBoard, W&B, videos, and evaluations.csv,
    each row flushed as written so an interrupted run keeps them all."""

    def __init__(self, run: Run, resumed: Resumed | None):
        args, run_dir, data = run.args, run.run_dir, run.data
        self.track, self.lock = args.track, hold_run_dir(run_dir, resumed is None)  # before any file changes
        if resumed is None:
            dataset = None if data is None else {"source": data.source, "transitions": len(data)}
            config = {"algorithm": run.name, "script": run.script, "args": run.settings}
            config["sources"], config["env_kwargs"] = {**run.sources, "env_id": run.env_source}, run.env_kwargs
            config.update(dataset=dataset, device=str(run.device), versions=versions())
            with atomic_open(run_dir / "config.json", "w") as f:
                json.dump(config, f, indent=2, default=str)
        else:
            continue_run(resumed, args.total_timesteps, run.device)
        from torch.utils.tensorboard import SummaryWriter

        # Resuming, TensorBoard drops what the run logged after its checkpoint (steps > the checkpoint's).
        self.writer = SummaryWriter(str(run_dir), purge_step=None if resumed is None else resumed.step + 1)
        if resumed is None:
            table = "\n".join(f"|{k}|{v}|" for k, v in run.settings.items())
            self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
        if args.track:
            import wandb

            where = {"project": args.wandb_project_name, "entity": args.wandb_entity, "name": run_dir.name}
            wandb.init(**where, config=run.settings, sync_tensorboard=True, save_code=True)
        if args.capture_video:
            run.eval_env = record_first_episodes(run.eval_env, run_dir / "videos", args.eval_episodes)
        self.file = open(run_dir / "evaluations.csv", "a" if resumed else "w", newline="")  # a resumed run goes on
        self.csv = csv.writer(self.file)
        if resumed is None:
            self.csv.writerow(EVAL_COLUMNS)
        self.file.flush()

    def evaluation(self, step: int, ev: Evaluation, wall_time_s: float, alpha: float) -> None:
        """An evaluation's row of evaluations.csv and its TensorBoard scalars."""
        self.csv.writerow(eval_row(step, ev, wall_time_s, alpha))
        self.file.flush()
        self.writer.add_scalar("charts/eval_return", ev.return_mean, step)
        if ev.q_estimate is not None:  # None: no state with a nearly complete return (`evaluate`)
            self.writer.add_scalar("charts/q_bias", ev.q_estimate - ev.mc_return, step)
        if ev.normalized_score is not None:
            self.writer.add_scalar("charts/normalized_score", ev.normalized_score, step)

    def close(self) -> None:
        self.file.close()
        self.writer.close()
        if self.track:
            import wandb

            wandb.finish()
        if self.lock is not None:
            os.close(self.lock)


# --- Checkpoints and exact --resume (docs/long-runs.md) ---
CHECKPOINT = "checkpoint.pt"
CHECKPOINT_FORMAT = "sqt checkpoint"
CHECKPOINT_VERSION = 1


@contextlib.contextmanager
def atomic_open(path: Path, mode: str = "wb") -> Iterator[Any]:
    """A file that replaces `path` only once written whole and fsync'd: a kill leaves the old one intact."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        cause = err.__context__ if isinstance(err, RuntimeError) else err  # torch.save's error around a write's
        if isinstance(cause, OSError) and cause.filename is None:  # a full disk: name the file
            raise OSError(cause.errno, cause.strerror, str(path)) from None
        raise
    os.replace(tmp, path)
    try:
        fd = os.open(path.parent, os.O_RDONLY)  # the rename too survives a power cut
    except PermissionError:  # Windows opens no directory (NTFS journals the rename)
        return
    os.fsync(fd)
    os.close(fd)


def filled(x: torch.Tensor, n: int) -> torch.Tensor:
    """The first `n` rows, not a view (torch.save writes a view's whole storage); no copy when full on CPU."""
    return x if n == len(x) and x.device.type == "cpu" else x[:n].to("cpu", copy=True)


def rng_state(generators: dict[str, np.random.Generator], device: torch.device) -> dict[str, Any]:
    """Every random stream but the environment's: python's, numpy's, the script's, torch's CPU and CUDA device's."""
    np_state = np.random.get_state(legacy=False)
    np_state["state"]["key"] = np_state["state"]["key"].astype(np.int64).tolist()
    return {
        "python": random.getstate(),
        "numpy": np_state,
        "torch": torch.get_rng_state(),
        "cuda": [torch.cuda.get_rng_state(device)] if device.type == "cuda" else [],
        "generators": {name: g.bit_generator.state for name, g in generators.items()},
    }


def set_rng_state(state: dict[str, Any], generators: dict[str, np.random.Generator], device: torch.device) -> None:
    random.setstate(state["python"])
    np_state = state["numpy"]
    np_state["state"]["key"] = np.asarray(np_state["state"]["key"], dtype=np.uint32)
    np.random.set_state(np_state)
    torch.set_rng_state(state["torch"])
    if state["cuda"] and device.type == "cuda":  # a GPU run resumed on a CPU has none to restore
        torch.cuda.set_rng_state(state["cuda"][0], device)
    for name, g in generators.items():
        g.bit_generator.state = state["generators"][name]


def next_checkpoint_step(step: int, checkpoint_freq: int, total_timesteps: int) -> int:
    """The next checkpoint's step: every checkpoint_freq steps and at the end (to extend a finished run); -1: off."""
    return min((step // checkpoint_freq + 1) * checkpoint_freq, total_timesteps) if checkpoint_freq else -1


def save_checkpoint(run_dir: Path, script: str, step: int, args: dict[str, Any], state: dict[str, Any]) -> None:
    """checkpoint.pt, atomically: `state` in an envelope that lets --resume tell a foreign file."""
    envelope = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "script": script, "step": step}
    with atomic_open(run_dir / CHECKPOINT) as f:
        torch.save({**envelope, "args": args, **state}, f)


def dataset_fingerprint(data: OfflineDataset) -> str:
    """A hash of an offline dataset's arrays: a resumed run must train on the same data."""
    h = hashlib.blake2b(digest_size=16)
    for x in (data.observations, data.actions, data.rewards, data.next_observations, data.terminals):
        h.update(np.ascontiguousarray(x).view(np.uint8))
    return h.hexdigest()


def _reason(err: BaseException) -> str:
    """An exception's first sentence, for a one-line error (torch's load errors run to paragraphs), with the line
    after a colon (load_state_dict's: which tensor does not fit), cut at a word."""
    lines = [line.strip() for line in str(err).strip().splitlines()] or [""]
    text = (f"{lines[0]} {lines[1]}" if lines[0].endswith(":") and len(lines) > 1 else lines[0]).split(". ")[0]
    return (text if len(text) <= 200 else text[:200].rsplit(" ", 1)[0] + " ...") or type(err).__name__


def _flag_values(argv: Sequence[str], name: str) -> list[str]:
    """Every value given to the flag `name` (tyro takes the last): `--a-b x`, `--a-b=x`, `--a_b x`."""
    values = []
    for i, arg in enumerate(argv):
        given, equals, value = arg.partition("=")
        if given.replace("_", "-") == name and (equals or i + 1 < len(argv)):
            values.append(value if equals else argv[i + 1])
    return values


def read_run_config(run_dir: str | Path, script: str, args: Any) -> dict[str, Any]:
    """config.json in `run_dir`, of a run of `script` with the settings of `args` (an Args class or instance)."""
    try:
        config = json.loads((Path(run_dir) / "config.json").read_text())
        made_by, stored = config["script"], config["args"]
    except OSError:
        what = "no config.json there, not a run directory" if Path(run_dir).is_dir() else "no such directory"
        if Path(run_dir).is_file():  # its checkpoint.pt or config.json given for the run: name the run
            run = Path(run_dir).parent
            what = "a file, not a run directory" + (f"; its run is {run}" if (run / "config.json").is_file() else "")
        raise ConfigError(f"--resume {run_dir}: {what}") from None
    except (ValueError, KeyError, TypeError):
        raise ConfigError(f"--resume {run_dir}: config.json is not a run's config") from None
    if made_by != script:
        raise ConfigError(f"--resume {run_dir}: the run was made by {made_by}, not {script}")
    # A setting this version has that the run's config.json lacks (e.g. sqt_form, before 8754bd8), or the reverse.
    if differ := sorted(set(stored) ^ {f.name for f in dataclasses.fields(args)}):
        raise ConfigError(
            f"--resume {run_dir}: the run was made by another version of this project (settings differ: {differ}), "
            "or by this script before a flag was added or removed"
        )
    hints = typing.get_type_hints(args if isinstance(args, type) else type(args))  # json made the tuples lists:
    stored.update(
        {k: tuple(v) for k, v in stored.items() if isinstance(v, list) and typing.get_origin(hints[k]) is tuple}
    )
    return config


def resume_args(args_cls: type, run_dir: str | Path, script: str, **changes: Any) -> Any:
    """The run's settings from its config.json, with `changes` and resume=run_dir: what `train` continues."""
    return args_cls(**{**read_run_config(run_dir, script, args_cls)["args"], **changes, "resume": str(run_dir)})


@dataclass
class Resumed:
    """A checked --resume: the run's directory, config and checkpoint, and evaluations.csv's lines to keep."""

    run_dir: Path
    config: dict[str, Any]
    state: dict[str, Any]
    step: int
    eval_lines: list[bytes]


def hold_run_dir(run_dir: Path, new: bool = False) -> int | None:
    """An exclusive flock on the run directory, held while a run writes it (None without locks), so that --resume of
    a run still going in another process is refused: both would write its files, each over the other's. A `new` run
    holding it finds the directory still empty, or another run started in it at the same time."""
    if fcntl is None:
        return None
    fd = os.open(run_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:  # another process holds it
        pass
    except OSError:  # a filesystem without locks
        os.close(fd)
        return None
    else:
        if not (new and any(run_dir.iterdir())):  # a new run's, held: still empty
            return fd
    os.close(fd)
    if new:
        raise ConfigError(f"--run-dir {run_dir}: another run started in it at the same time; give each its own")
    raise ConfigError(f"--resume {run_dir}: the run is still going in another process; stop it first")


def open_resume(args: Any, script: str) -> Resumed:
    """What --resume reads, checked before anything changes: config.json, the flags, checkpoint.pt, evaluations.csv."""
    run_dir = Path(args.resume)
    config = read_run_config(run_dir, script, args)
    if (fd := hold_run_dir(run_dir)) is not None:  # free: this process takes it in Outputs
        os.close(fd)
    stored = config["args"]
    for f in dataclasses.fields(args):
        value, before = getattr(args, f.name), stored[f.name]
        if f.name == "total_timesteps" and value < before:
            raise ConfigError(f"--total-timesteps {value}: with --resume it can only be raised (the run's is {before})")
        same_dir = f.name == "run_dir" and value is not None and Path(value).resolve() == run_dir.resolve()
        moved_data = f.name == "dataset" and None not in (value, before)  # the same data elsewhere: its hash decides
        default = f.name == "compile" and value is None  # --compile's default: as the run started
        if value != before and f.name not in ("resume", "total_timesteps") and not (same_dir or moved_data or default):
            given = f"{flag(f.name)} {value}" if not isinstance(value, bool) else flag(f.name)
            given = "--no-" + given[2:] if value is False else given
            raise ConfigError(
                f"{given} contradicts the run's {f.name} = {before} (config.json of "
                f"{run_dir}); only --total-timesteps can change with --resume"
            )
    if not (run_dir / CHECKPOINT).exists():  # a directory there: torch.load says so
        why = "it ran with --checkpoint-freq 0: start it again in a new directory to have them"
        if (first := next_checkpoint_step(0, stored["checkpoint_freq"], stored["total_timesteps"])) > 0:
            why = f"stopped or diverged before its first, due at step {first:,}; start it again in a new directory"
        raise ConfigError(f"--resume {run_dir}: no checkpoint.pt there ({why})")
    try:  # weights_only: loading runs no code; mmap: the buffer is read in place, not copied into memory first
        state = torch.load(run_dir / CHECKPOINT, map_location="cpu", weights_only=True, mmap=True)
    except Exception as err:  # a truncated zip, a pickle of other objects, any other file
        raise ConfigError(f"--resume {run_dir}: checkpoint.pt is not a readable checkpoint ({_reason(err)})") from None
    found = tuple(state.get(key) for key in ("format", "version", "script")) if isinstance(state, dict) else None
    if found != (CHECKPOINT_FORMAT, CHECKPOINT_VERSION, script):
        raise ConfigError(
            f"--resume {run_dir}: checkpoint.pt is not a version {CHECKPOINT_VERSION} sqt checkpoint of {script}: "
            f"it says {found}"
        )
    # Only the buffer stays mapped from the file: nothing else keeps it (and its disk space) once replaced.
    state = {key: value if key == "buffer" else copy.deepcopy(value) for key, value in state.items()}
    for name, value in state["args"].items():
        if name not in ("total_timesteps", "resume", "run_dir", "dataset") and stored.get(name) != value:  # may move
            raise ConfigError(
                f"--resume {run_dir}: checkpoint.pt is of another run ({name} = {value}, "
                f"config.json says {stored.get(name)})"
            )
    try:  # the rows up to the checkpoint stay; those after it (and one cut off by a kill) go
        lines = [ln for ln in (run_dir / "evaluations.csv").read_bytes().splitlines(keepends=True) if ln.strip()]
        header = next(csv.reader(line.decode() for line in lines[:1]), None)
        kept = [line for line in lines[1:] if line.endswith(b"\n") and int(line.split(b",")[0]) <= state["step"]]
    except (OSError, ValueError) as err:  # missing, or a row whose step is no number
        raise ConfigError(f"--resume {run_dir}: evaluations.csv is not readable ({_reason(err)})") from None
    if header != EVAL_COLUMNS:
        raise ConfigError(f"--resume {run_dir}: evaluations.csv has columns {header}, this script's are {EVAL_COLUMNS}")
    steps, expected = [int(line.split(b",")[0]) for line in kept], [e["step"] for e in state["log"]["evaluations"]]
    if steps != expected:  # the first evaluation that differs, or is missing from one
        i = next(i for i in range(len(steps) + 1) if steps[i : i + 1] != expected[i : i + 1])
        at = [f"is at step {x[i]:,}" if i < len(x) else "is missing" for x in (steps, expected)]
        raise ConfigError(f"--resume {run_dir}: evaluations.csv's evaluation {i + 1} {at[0]}, checkpoint.pt's {at[1]}")
    return Resumed(run_dir.resolve(), config, state, state["step"], lines[:1] + kept)


def continue_run(resumed: Resumed, total_timesteps: int, device: torch.device) -> None:
    """What --resume changes once all is checked: evaluations.csv loses its rows after the checkpoint, config.json
    records a raised --total-timesteps (a run is finished at its total_timesteps there, for tools/ too)."""
    if (trained_on := resumed.config.get("device", str(device))) != str(device):
        print(f"warning: the run trained on {trained_on}; on {device} it goes on, but not bit for bit", file=sys.stderr)
    with atomic_open(resumed.run_dir / "evaluations.csv") as f:
        f.writelines(resumed.eval_lines)
    config, before = resumed.config, resumed.config["args"]["total_timesteps"]
    if total_timesteps != before:
        config["args"]["total_timesteps"] = total_timesteps
        extension = {"from_total_timesteps": before, "to_total_timesteps": total_timesteps, "at_step": resumed.step}
        config.setdefault("extensions", []).append({**extension, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        with atomic_open(resumed.run_dir / "config.json", "w") as f:
            json.dump(config, f, indent=2, default=str)


def finished_run(resumed: Resumed) -> dict[str, Any]:
    """--resume of a finished run without a larger --total-timesteps: nothing to do, nothing changed."""
    print(
        f"{resumed.run_dir} is finished (step {resumed.step:,}); raise --total-timesteps to extend it", file=sys.stderr
    )
    args = resumed.config["args"]
    metrics = {key: value.item() for key, value in resumed.state["loop"]["metrics"].items()}
    done = {"run_dir": resumed.run_dir, "evaluations": resumed.state["log"]["evaluations"], "metrics": metrics}
    return {**done, "alpha": args["alpha"], "t_switch": args["t_switch"], "train_sps": None}


@contextlib.contextmanager
def loading_checkpoint(resumed: Resumed, dataset: str | None) -> Iterator[None]:
    """Loading the checkpoint into the agent (`dataset`: the data's fingerprint, None online): a misfit is one line."""
    if resumed.state["dataset"] != dataset:
        raise ConfigError(f"--resume {resumed.run_dir}: the dataset is not the one the run trained on")
    try:
        yield
    except (KeyError, RuntimeError, ValueError, IndexError) as err:
        raise ConfigError(f"--resume {resumed.run_dir}: checkpoint.pt does not fit this run ({_reason(err)})") from None


# --- The stops: on signals, and on NaN ---
class Interrupted(Exception):
    """SIGTERM or SIGINT stopped the run at a step's end (after a checkpoint when on): exit 128 + signum."""

    def __init__(self, signum: int, step: int, run_dir: Path, script: str, checkpointed: bool):
        self.signum = signum
        files = [sys.argv[0], *(getattr(m, "__file__", None) or "" for m in list(sys.modules.values()))]
        started = shlex.quote(next((f for f in files if Path(f).name == script), script))  # as started, or its module
        then = f": checkpoint written; continue with `python {started} --resume {shlex.quote(str(run_dir))}`"
        if not checkpointed:
            then = " (--checkpoint-freq 0: no checkpoint); the outputs are kept"
        super().__init__(f"interrupted by {signal.Signals(signum).name} at step {step:,}{then}")


class Diverged(Exception):
    """A loss, a target or a parameter became NaN or inf. The scripts exit 3."""


class StopSignals:
    """SIGTERM and SIGINT only set `signum`, for the loop to stop at a step's end; a second Ctrl-C stops at once."""

    def __init__(self) -> None:
        self.signum, self.previous = 0, {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum

    def install(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():  # signals reach the main thread alone
            self.previous = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGTERM, signal.SIGINT)}
        return self

    def restore(self) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        self.previous = {}


class DivergenceGuard:
    """The NaN stop: `observe` sums metrics on the device (no host sync); `check` reads them where the run syncs."""

    def __init__(self, step: int, checkpoint_step: int | None):
        self.sums: dict[tuple[str, ...], torch.Tensor] = {}
        self.checked_step, self.checkpoint_step = step, checkpoint_step

    def observe(self, metrics: dict[str, torch.Tensor]) -> None:
        if not metrics:
            return
        if (keys := tuple(metrics)) in self.sums:
            self.sums[keys].add_(torch.stack(tuple(metrics.values())))
        elif shapes := {key: tuple(value.shape) for key, value in metrics.items() if value.dim()}:  # a per-sample one
            raise ValueError(f"an update's metrics must be 0-dim tensors, one number each: {shapes}")
        else:  # NaN and inf carry through; finite float32 values cannot overflow
            self.sums[keys] = torch.stack(tuple(metrics.values())).double()

    def check(self, step: int, tensors: Any = None) -> None:
        """Raise Diverged naming what went non-finite since the last check."""
        bad = [k for ks, s in self.sums.items() for k, ok in zip(ks, s.isfinite().tolist(), strict=True) if not ok]
        named = self._finite(tensors)
        if named and not torch.stack([ok for _, ok in named]).all():
            bad += [name for name, ok in named if not ok]
        if bad:
            bad = list(dict.fromkeys(bad))  # a metric can be in several key sets (TD3's actor step)
            names = ", ".join(bad[:4]) + (f" and {len(bad) - 4} more" if len(bad) > 4 else "")
            kept = "no checkpoint" if self.checkpoint_step is None else f"the checkpoint of step {self.checkpoint_step}"
            raise Diverged(
                f"{names} became NaN or inf between steps {self.checked_step + 1} and {step}; "
                f"stopped at step {step}, keeping {kept} and every output written so far"
            )
        self.checked_step = step

    def _finite(self, tree: Any, prefix: str = "") -> list[tuple[str, torch.Tensor]]:
        """(name, is-finite flag) of every floating tensor in nested dicts and lists."""
        if isinstance(tree, torch.Tensor):
            return [(prefix, torch.isfinite(tree).all())] if tree.is_floating_point() else []
        items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list | tuple) else ()
        return [pair for key, value in items for pair in self._finite(value, f"{prefix}.{key}" if prefix else str(key))]


# --- The speed every step goes through: Step, minimize, the host transfers (the speed flags wrap them) ---
@contextlib.contextmanager
def denormals_flushed() -> Iterator[None]:
    """Denormal floats flushed to zero inside: Adam's moments behind a dead ReLU decay through them, each op a
    microcode assist on x86 (docs/speed.md). It is the thread's mode, MuJoCo's too: Step sets it per step."""
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def expected_updates(total_timesteps: int, learning_starts: int, updates_per_step: int = 1) -> int:
    """The critic updates of a run: `updates_per_step` (utd_ratio) per step from `learning_starts` on."""
    return max(0, total_timesteps - learning_starts) * updates_per_step


def choose_compile(asked: bool | None, updates: int, missing: str | None) -> tuple[bool, str]:
    """Whether a run compiles, and why: as `asked`, else from COMPILE_FROM_UPDATES updates if nothing is `missing`."""
    if asked is not None:
        return asked, "--compile" if asked else "--no-compile"
    if missing is not None:
        return False, missing
    if updates < COMPILE_FROM_UPDATES:
        return False, f"{updates:,} critic updates, fewer than the {COMPILE_FROM_UPDATES:,} from which compiling pays"
    return True, f"{updates:,} critic updates; compiling takes up to a minute at the first ones"


def float32_layer(layer: torch.nn.Module, x: torch.Tensor, *args: Any) -> torch.Tensor:
    """`layer(x, *args)` in float32 also in --bf16's autocast: output layers need more than bfloat16's 8 bits."""
    if not torch.is_autocast_enabled(x.device.type):
        return layer(x, *args)
    with torch.autocast(x.device.type, enabled=False):
        return layer(x.float(), *args)


def minimize(loss: torch.Tensor, optimizer: torch.optim.Adam | tuple) -> None:
    """One Adam step on `loss` for the optimizer's parameters only: eager zero_grad, backward, step;
    compiled (--compile passes `adam_state`s) the gradients and `adam_step`, inside the graph."""
    if torch.is_autocast_enabled(loss.device.type):  # --bf16: the gradients in their forwards' dtypes
        with torch.autocast(loss.device.type, enabled=False):
            return minimize(loss, optimizer)
    if isinstance(optimizer, torch.optim.Optimizer):
        optimizer.zero_grad()
        loss.backward(inputs=[p for group in optimizer.param_groups for p in group["params"]])
        optimizer.step()
    else:
        adam_step(torch.autograd.grad(loss, optimizer[0][0]), optimizer)  # noqa: F821 -- the speed section's


class Step:
    """An optimizer step `fn(*inputs, *optimizers)`, run with denormals flushed, in --bf16's autocast, or
    compiled by --compile. `static`: what `fn` reads or updates in place at a fixed address besides the
    optimizers' tensors (SQT's alpha, TD7's running min and max), marked static for --cuda-graphs."""

    def __init__(self, fn: Callable, optimizers: Sequence[torch.optim.Adam], args: Any, static: Sequence = ()):
        self.fn, self.optimizers, self.cuda_graphs, self.compiled = fn, list(optimizers), args.cuda_graphs, None
        self.returned = False  # compiled: whether a call has returned, so compiling it is over (the bar's note)
        device = self.optimizers[0].param_groups[0]["params"][0].device
        # Forwards come before a step's Adam steps, so autocast's cached bfloat16 weights are never stale.
        self.autocast = torch.autocast(device.type, torch.bfloat16) if args.bf16 else contextlib.nullcontext()
        if args.compile:  # the speed section's compile_for sets self.compiled and returns its call
            self.call_compiled = optional("speed flags", "compile_for", "--compile")(self, device, static)

    def __call__(self, *inputs: Any) -> Any:
        with denormals_flushed(), self.autocast:
            return self.fn(*inputs, *self.optimizers) if self.compiled is None else self.call_compiled(self, inputs)


class HostTransfers:
    """An environment step's copies between the host and the training device: on CUDA through pinned memory,
    not waited for (torch's host allocator reuses a block once its copy is done), but for the action back."""

    def __init__(self, device: torch.device | str):
        self.device = torch.device(device)

    def to_device(self, array: np.ndarray | Sequence[float]) -> torch.Tensor:
        x = torch.as_tensor(array, dtype=torch.float32)  # float64 rounded to nearest on the host
        return x.pin_memory().to(self.device, non_blocking=True) if self.device.type == "cuda" else x

    def to_host(self, tensor: torch.Tensor) -> np.ndarray:
        return tensor.cpu().numpy()  # on CUDA the step's one wait


class DeviceScalar:
    """A float the steps read from a persistent 0-dim device tensor, set outside the graph when it changes:
    a compiled step is not recompiled when SQT's alpha moves, and a CUDA graph reads it in place."""

    def __init__(self, device: torch.device | str):
        self.tensor, self.value = torch.zeros((), device=device), 0.0

    def set(self, value: float) -> torch.Tensor:
        if value != self.value:
            self.tensor.fill_(value)
            self.value = value
        return self.tensor


# --- The command line: every bad input one line, then tyro's flat --help and parsing, then train() ---
def _is_number(text: str, integer: bool) -> bool:
    try:
        int(text) if integer else float(text)
    except ValueError:
        return False
    return True


def _kinds(hint: Any) -> set[Any]:
    """The types a field's hint allows: `float | str | None` -> {float, str, NoneType}."""
    return set(typing.get_args(hint)) if typing.get_origin(hint) in (typing.Union, types.UnionType) else {hint}


def _words(kinds: set[Any]) -> list[Any]:
    return [word for kind in kinds if typing.get_origin(kind) is typing.Literal for word in typing.get_args(kind)]


def _fits(value: Any, kinds: set[Any]) -> bool:
    """Whether `value` is of a field's kinds: an int for int (not a bool), any real number for float, a path
    for str, a word."""
    integer = isinstance(value, int | np.integer) and not isinstance(value, bool)
    real = integer or isinstance(value, float | np.floating)
    alike = {str: (str, os.PathLike), bool: (bool, np.bool_)}  # a Path for a str, numpy's bool (`x > 0`) for a bool
    types_ = [alike.get(kind) or typing.get_origin(kind) or kind for kind in kinds - {int, float}]
    other = any(isinstance(value, kind) for kind in types_ if isinstance(kind, type | tuple))  # list[str]: list
    return (integer and int in kinds) or (real and float in kinds) or other or value in _words(kinds)


def _said(kinds: set[Any]) -> str:
    """What a field of these kinds takes, in words: `an integer`, `a number, auto or None`."""
    numbers = ["an integer" if int in kinds and float not in kinds else "a number"] if kinds & {int, float} else []
    more = ["a string"] * (str in kinds) + ["True or False"] * (bool in kinds) + ["None"] * (type(None) in kinds)
    choices = numbers + [str(word) for word in _words(kinds)] + more or [" or ".join(sorted(map(str, kinds)))]
    return choices[0] if len(choices) == 1 else ", ".join(choices[:-1]) + " or " + choices[-1]


def check_flags(args_cls: type, argv: Sequence[str]) -> None:
    """A flag no field has (`--total-timestep`, with the closest name), a flag without its value, or a word
    where a flag belongs is the one-line error (tyro's is a box)."""
    hints = {flag(name): hint for name, hint in typing.get_type_hints(args_cls).items()}
    bools = [name for name, hint in hints.items() if bool in _kinds(hint)]
    choice = {p + n[2:]: f"give {n} or --no-{n[2:]}" for n in bools for p in ("--", "--no-")}  # a switch's two forms
    switches = set(choice) | {"-h", "--help"}
    lists = {name for name, hint in hints.items() if {typing.get_origin(k) for k in _kinds(hint)} & {list, tuple}}
    wants, more, switch = None, False, None  # the flag whose value comes next; a list flag's; the switch just given
    for arg in argv:
        if (wants is not None or more) and (not arg.startswith("-") or _is_number(arg, integer=False)):
            wants = None
            continue
        if wants is not None:
            raise ConfigError(f"{wants} needs a value")
        given = arg.split("=", 1)[0]
        name = given[:2] + given[2:].replace("_", "-")  # tyro takes --total_timesteps too
        if not given.startswith("-") or _is_number(given, integer=False):
            if switch is not None:  # `--compile False`, as argparse's type=bool takes it
                raise ConfigError(f"{switch} takes no value, got {arg!r}: {choice[switch]}")
            raise ConfigError(f"unexpected argument {arg!r}: the scripts take flags only (--help lists them)")
        if name not in hints and name not in switches:  # the one flag it begins, else the closest beyond the "--"
            known = [*hints, *sorted(set(choice) - set(hints))]
            close = [k for k in known if k.startswith(name)]
            close = close if len(close) == 1 else difflib.get_close_matches(name[2:], [k[2:] for k in known], n=1)
            raise ConfigError(f"unknown flag {given}" + (f" (did you mean --{close[0].lstrip('-')}?)" if close else ""))
        if "=" in arg and name in choice:  # `--compile=False`: a switch takes no value
            raise ConfigError(f"{given} takes no value: {choice[name]}")
        wants, more = None if "=" in arg or name in switches else given, name in lists
        switch = name if name in choice else None
    if wants is not None:
        raise ConfigError(f"{wants} needs a value")


def check_numbers(args_cls: type, argv: Sequence[str]) -> None:
    """A value that is no number where a flag takes one, or none of its words, is the one-line error
    (tyro's is a box): `--alpha 0.1x`, `--total-timesteps 1e6` (an integer flag), `--sqt-form foo`."""
    for name, hint in typing.get_type_hints(args_cls).items():
        kinds = _kinds(hint)
        numbers, words = kinds & {int, float}, [str(word) for word in _words(kinds)]
        if not (numbers or words):  # a string or a switch: anything goes, or check_flags said
            continue
        words += ["None"] if type(None) in kinds else []
        for value in _flag_values(argv, flag(name)):
            if value not in words and not (numbers and _is_number(value, integer=numbers == {int})):
                whole = numbers and _is_number(value, integer=False) and float(value).is_integer()  # `1e6`
                hint = f" (write {float(value):.0f})" if whole else ""
                raise ConfigError(f"{flag(name)} takes {_said(kinds)}, got {value!r}{hint}")


def parse_args(args_cls: type, argv: Sequence[str], default: Any) -> Any:
    """`args_cls` from the command line with tyro's flat --help, `default` giving each flag's default."""
    description = (sys.modules[args_cls.__module__].__doc__ or "").split("\n\n")[0]
    return tyro.cli(args_cls, args=list(argv), default=default, description=description)


def main(train: Callable[[Any], dict[str, Any]], args_cls: type, script: str, argv: Sequence[str] | None) -> None:
    """A script's `main`: its Args from the command line (with --resume, the run's settings as defaults, so
    that a flag given is a change), then `train`. Exit codes: 1 a full disk or a closed pipe, 2 bad input,
    3 diverged, 128 + signal."""
    argv = sys.argv[1:] if argv is None else list(argv)
    # Until the run takes SIGTERM over (a checkpoint at the end of a step), a kill unwinds like Ctrl-C.
    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        check_flags(args_cls, argv)
        check_numbers(args_cls, argv)
        run_dir = _flag_values(argv, "--resume")[-1:]  # its run's settings are the defaults: a flag given is a change
        train(parse_args(args_cls, argv, resume_args(args_cls, run_dir[0], script) if run_dir else args_cls()))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    except Interrupted as stop:
        print(stop, file=sys.stderr)
        raise SystemExit(128 + stop.signum) from None
    except Diverged as err:
        print(f"diverged: {err}", file=sys.stderr)
        raise SystemExit(3) from None
    except KeyboardInterrupt:
        print("interrupted at once: the outputs and the last checkpoint, if any, are kept", file=sys.stderr)
        raise SystemExit(130) from None
    except BrokenPipeError:  # `--help | head`: the reader has gone, and so goes the rest of the output
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # else the exit's flush fails again
        raise SystemExit(1) from None
    except OSError as err:  # a write the disk refused: the files stay as last written whole (atomic_open)
        if err.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            raise
        print(f"error: {err}; the run stopped, its files kept as last written whole", file=sys.stderr)
        raise SystemExit(1) from None
    finally:
        signal.signal(signal.SIGTERM, previous)


# === optional: speed flags (--compile, --cuda-graphs, --bf16) ===
# Cut with everything below: runs are eager (the header says why); these flags, --resume of a compiled run, refused.
import shutil  # noqa: E402 -- (these two: this section's alone)
import sysconfig  # noqa: E402

RECOMPILE_LIMIT = 64  # a step's variants (dynamo's default 8): a sweep's sizes in one process; past it, an error
FORCE_BF16 = "SQT_FORCE_BF16"  # set to 1: --bf16 on a CPU without native bfloat16 matmuls, slow as it is
AdamState = tuple[list[list[torch.Tensor]], dict[str, Any]]  # adam_step's: parameters, moments, steps; lr, betas, eps


def compile_toolchain_missing(on_gpu: bool) -> str | None:
    """What --compile needs and this machine lacks, in a phrase, or None: Python's headers, and a C compiler
    for Triton's launchers on a GPU, a C++ compiler for inductor's kernels on the CPU."""
    if on_gpu:
        cc = os.environ.get("CC") or next((c for c in ("cc", "gcc", "clang") if shutil.which(c)), None)
        if cc is None or shutil.which(cc) is None:
            return f"no C compiler for Triton: {cc or 'cc, gcc, clang'} not found; or set CC"
    else:
        cxx = os.environ.get("CXX", {"darwin": "clang++", "win32": "cl"}.get(sys.platform, "g++"))  # inductor's
        if shutil.which(cxx) is None:
            return f"no C++ compiler: {cxx} not found; or set CXX"
    headers = Path(sysconfig.get_paths()["include"]) / "Python.h"
    if not headers.is_file():
        return f"no Python headers: {headers} not found; Debian, Ubuntu: apt install python3-dev"
    return None


def check_speed_flags(compile_: bool | None, bf16: bool, cuda_graphs: bool, cuda: bool) -> None:
    """What --compile (asked for: True), --bf16 and --cuda-graphs need of this machine, or the one-line error."""
    on_gpu = cuda and torch.cuda.is_available()
    if compile_ and (missing := compile_toolchain_missing(on_gpu)):
        raise ConfigError(f"--compile: {missing}")
    if bf16 and on_gpu and not torch.cuda.is_bf16_supported():
        raise ConfigError(f"--bf16: this GPU ({torch.cuda.get_device_name()}) has no bfloat16 support")
    if bf16 and not on_gpu and os.environ.get(FORCE_BF16) != "1" and (missing := cpu_bf16_missing()):
        raise ConfigError(
            f"--bf16 on this CPU would be slower than float32: it has no native bfloat16 matmuls ({missing}); "
            f"{FORCE_BF16}=1 runs it anyway"
        )
    if cuda_graphs and not (compile_ and on_gpu):
        raise ConfigError("--cuda-graphs needs --compile and a CUDA device (it replays the compiled update)")


def cpu_bf16_missing() -> str | None:
    """What this CPU lacks for native bfloat16 matmuls (else oneDNN emulates them, slower than float32:
    docs/speed.md), or None when it has them or is neither x86 nor ARM."""
    cpu = torch.cpu.get_capabilities()
    if cpu.get("sse2"):  # x86
        missing = not (cpu.get("amx_bf16") or cpu.get("avx512_bf16"))
        return "neither AMX (amx_bf16) nor AVX512-BF16 (avx512_bf16)" if missing else None
    return None if cpu.get("bf16", True) else "no BF16 extension (bf16)"


def check_adam(optimizer: torch.optim.Optimizer) -> None:
    """What adam_step computes, else the one-line error: torch's Adam, one parameter group, none of its options."""
    groups = optimizer.param_groups
    given = [key for key in ("weight_decay", "amsgrad", "maximize") if groups[0].get(key)]
    given += [f"{len(groups)} parameter groups"] if len(groups) > 1 else []
    if type(optimizer) is not torch.optim.Adam or given:
        got = type(optimizer).__name__ + (f" with {', '.join(given)}" if given else "")
        raise ConfigError(
            "--compile's steps take torch.optim.Adam with one parameter group and no weight_decay, amsgrad or "
            f"maximize, not {got}; --no-compile runs it eagerly"
        )


def adam_state(optimizer: torch.optim.Adam, static: bool = False) -> AdamState:
    """What `optimizer.step()` reads, for adam_step, read at each update (--resume replaces the state tensors);
    `static` (--cuda-graphs): the state marked static as parameters are, else inductor skips the graphs."""
    group = optimizer.param_groups[0]
    for p in group["params"]:
        if not optimizer.state[p]:  # made as Adam makes them
            optimizer.state[p] = {"step": torch.zeros((), device=p.device)}
            optimizer.state[p] |= {key: torch.zeros_like(p) for key in ("exp_avg", "exp_avg_sq")}
    tensors = [[optimizer.state[p][key] for p in group["params"]] for key in ("exp_avg", "exp_avg_sq", "step")]
    if static:
        for tensor in (t for ts in (group["params"], *tensors) for t in ts):
            torch._dynamo.mark_static_address(tensor)
    return [group["params"], *tensors], {"lr": group["lr"], "betas": group["betas"], "eps": group["eps"]}


@torch.no_grad()
def adam_step(grads: Sequence[torch.Tensor], adam: AdamState) -> None:
    """`optimizer.step()` with these gradients, traceable, bias corrections once per group. torch's own Adam
    under --compile is slower per update: 1.06x fullgraph, 1.26-1.34x via optimizer.step() (docs/speed.md)."""
    (params, exp_avgs, exp_avg_sqs, steps), hyper = adam
    (beta1, beta2), eps = hyper["betas"], hyper["eps"]
    torch._foreach_add_(steps, 1)
    step = steps[0]
    step_size = -hyper["lr"] / (1 - torch.exp(step * math.log(beta1)))
    bias_correction2_sqrt = (1 - torch.exp(step * math.log(beta2))).sqrt()
    torch._foreach_lerp_(exp_avgs, grads, 1 - beta1)
    torch._foreach_mul_(exp_avg_sqs, beta2)
    torch._foreach_addcmul_(exp_avg_sqs, grads, grads, value=1 - beta2)
    denom = torch._foreach_div(torch._foreach_sqrt(exp_avg_sqs), bias_correction2_sqrt)
    torch._foreach_add_(denom, eps)
    torch._foreach_div_(denom, step_size)
    torch._foreach_addcdiv_(params, exp_avgs, denom)


def compile_step(fn: Callable[..., Any], cuda_graphs: bool, device: torch.device) -> Callable[..., Any]:
    """`fn` compiled whole (fullgraph: a graph break is an error, not a slow step), its backward in the graph
    (trace_autograd_ops), eager's random draws (fallback_random), C++ calling the CPU kernels."""
    torch._inductor.config.fallback_random = True
    torch._dynamo.config.trace_autograd_ops = True
    options = {"triton.cudagraphs": cuda_graphs, "cpp_wrapper": device.type == "cpu"}
    limit = max(RECOMPILE_LIMIT, torch._dynamo.config.recompile_limit)  # or a higher one dynamo was given
    return torch.compile(fn, fullgraph=True, recompile_limit=limit, options=options)


def compile_for(step: Step, device: torch.device, static: Sequence[torch.Tensor]) -> Callable[..., Any]:
    """Compiles a Step and returns its call; --cuda-graphs marks `static` (graph trees replay in-place updates of
    static inputs only). Where inductor still skips a graph, torch's own log says why (on by default)."""
    for optimizer in step.optimizers:  # before any run directory, not at the first update
        check_adam(optimizer)
    step.compiled = compile_step(step.fn, step.cuda_graphs, device)
    if step.cuda_graphs:
        for tensor in static:
            torch._dynamo.mark_static_address(tensor)
    return call_compiled


def call_compiled(step: Step, inputs: tuple[Any, ...]) -> Any:
    """A compiled Step's call, its optimizers as adam_states; under --cuda-graphs each call a new graph step,
    its outputs copied out of the graphs' memory, which the next replay overwrites."""
    adams = [adam_state(optimizer, step.cuda_graphs) for optimizer in step.optimizers]
    if step.cuda_graphs:
        torch.compiler.cudagraph_mark_step_begin()  # the previous step's graph outputs are consumed
        out = torch.utils._pytree.tree_map_only(torch.Tensor, torch.clone, step.compiled(*inputs, *adams))
    else:
        out = step.compiled(*inputs, *adams)
    step.returned = True
    return out


# === optional: --alpha auto ===
# SQT's alpha set from the critic's measured bias (docs/auto-alpha.md); cut, --alpha auto is the one-line error.
AUTO_T_SWITCH = 0  # --alpha auto's own t_switch: the controller starts at 0, so none needs setting by hand
NORMALIZER_DECAY = 0.95  # ACC's running mean of |bias| (Dorka et al., 2021)


class AlphaController:
    """SQT's alpha, moved every --auto-interval steps from `start` on by ACC's normalized rule, from the critics'
    bias on recent training states with a nearly complete return (docs/auto-alpha.md), set by the run's flags."""

    def __init__(self, args: Any, start: int):
        self.args, self.horizon = args, complete_return_horizon(args.gamma)
        self.alpha, self.normalizer, self.next_update = 0.0, 0.0, start
        self.episode: dict[str, list[Any]] = {"obs": [], "actions": [], "rewards": [], "entropy": []}
        self.samples: dict[str, np.ndarray] | None = None  # obs, actions, returns of the window

    def record(self, obs: np.ndarray, action: np.ndarray, reward: float, entropy: float) -> None:
        for key, value in zip(self.episode, (obs, action, float(reward), float(entropy)), strict=True):
            self.episode[key].append(value)

    def end_episode(self, length: int, terminated: bool) -> None:
        """The episode of `length` steps ended: if recorded throughout, its nearly complete returns join the window."""
        ep, self.episode = self.episode, {key: [] for key in self.episode}
        if len(ep["rewards"]) != length:
            return
        returns = complete_returns(ep["rewards"], terminated, self.args.gamma, self.horizon, ep["entropy"])
        if n := len(returns):
            new = {"obs": np.asarray(ep["obs"][:n]), "actions": np.asarray(ep["actions"][:n]), "returns": returns}
            old = self.samples or {key: value[:0] for key, value in new.items()}
            self.samples = {key: np.concatenate([old[key], new[key]])[-self.args.auto_window :] for key in new}

    def due(self, step: int) -> bool:
        return step >= self.next_update

    def update(self, step: int, q_taken: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> dict[str, float]:
        """The controller's update at `step`: what it measured and set, for the logs."""
        a, self.next_update = self.args, step + self.args.auto_interval
        states = 0 if self.samples is None else len(self.samples["returns"])
        if states < a.auto_min_states:
            return {"states": states}
        bias = float(np.mean(q_taken(self.samples["obs"], self.samples["actions"])) - np.mean(self.samples["returns"]))
        if self.normalizer == 0.0:
            self.normalizer = abs(bias)
        else:
            self.normalizer = NORMALIZER_DECAY * self.normalizer + (1 - NORMALIZER_DECAY) * abs(bias)
        u = min(1.0, max(-1.0, bias / self.normalizer)) if self.normalizer > 0 else 0.0
        if self.alpha == 0.0:
            self.alpha = a.auto_floor if u > 0 else 0.0
        else:
            alpha = min(a.auto_max, self.alpha * math.exp(a.auto_step * u))
            self.alpha = 0.0 if alpha < a.auto_floor else alpha
        return {"alpha": self.alpha, "bias": bias, "normalizer": self.normalizer, "states": states}

    def state_dict(self) -> dict[str, Any]:
        """Everything, the episode in progress and the window too: a resumed run makes the straight run's updates."""
        state = {key: getattr(self, key) for key in ("alpha", "normalizer", "next_update")}
        episode = {key: torch.from_numpy(np.asarray(values)) for key, values in self.episode.items()}
        samples = None if self.samples is None else {k: torch.from_numpy(v) for k, v in self.samples.items()}
        return {**state, "episode": episode, "samples": samples}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.alpha, self.normalizer, self.next_update = state["alpha"], state["normalizer"], state["next_update"]
        episode = {key: value.numpy() for key, value in state["episode"].items()}
        self.episode = {key: list(value) if value.ndim > 1 else value.tolist() for key, value in episode.items()}
        self.samples = None if state["samples"] is None else {k: v.numpy() for k, v in state["samples"].items()}
