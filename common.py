"""What the four SQT scripts truly share: environments, evaluation, offline data, seeding and the
paper's Appendix tables. Nothing algorithm-specific lives here; each `*_sqt.py` reads top to bottom
with this file as its only companion."""

from __future__ import annotations

import csv
import json
import os
import platform
import random
import re
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

ALGORITHMS = ("TD3", "TD7", "MaxMin", "REDQ")


class ConfigError(Exception):
    """Bad input from the user. The scripts print it as one line on stderr and exit 2, before any
    run directory exists."""


def fail(err: ConfigError) -> None:
    """Report a ConfigError the way every script does: one line on stderr, exit code 2."""
    print(f"error: {err}", file=sys.stderr)
    raise SystemExit(2)


# ---------------------------------------------------------------------------------------------
# The paper's Appendix: Table 5 (t_switch) and Table 6 (alpha), "otherwise" rows as defaults.
# ---------------------------------------------------------------------------------------------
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


def resolve_sqt(
    algorithm: str, env_id: str, alpha: float | None, t_switch: int | None
) -> tuple[float, int, dict[str, str]]:
    """The (alpha, t_switch) a run uses: the user's values, else the paper's, with their sources."""
    if alpha is None:
        alpha, alpha_source = paper_alpha(algorithm, env_id)
    else:
        alpha_source = "command line"
    if t_switch is None:
        t_switch, t_switch_source = paper_t_switch(algorithm, env_id)
    else:
        t_switch_source = "command line"
    return alpha, t_switch, {"alpha": alpha_source, "t_switch": t_switch_source}


# ---------------------------------------------------------------------------------------------
# SAC's target entropy (MaxMin, REDQ): the per-environment table of REDQ's code (from MBPO),
# matched by family; -action_dim, SAC's usual heuristic, for any other environment.
# ---------------------------------------------------------------------------------------------
SAC_TARGET_ENTROPY: dict[str, float] = {
    "Hopper": -1.0,
    "HalfCheetah": -3.0,
    "Walker2d": -3.0,
    "Ant": -4.0,
    "Humanoid": -2.0,
}


def target_entropy(env_id: str, act_dim: int) -> float:
    """SAC's target entropy for `env_id`: the table's value, else -act_dim."""
    return SAC_TARGET_ENTROPY.get(env_family(env_id), -float(act_dim))


# ---------------------------------------------------------------------------------------------
# Seeding and devices
# ---------------------------------------------------------------------------------------------
def seed_everything(seed: int, torch_deterministic: bool = True, torch_threads: int = 1) -> None:
    """Seed python, numpy and torch, flush denormal floats to zero, and pin torch's CPU threads (one
    thread is fastest on a shared machine: two OpenMP threads ran 15x slower than one when another
    process was busy).

    Denormals: Adam's first moment of a weight behind a dead ReLU unit decays through float32's
    denormal range (below 1.2e-38), where x86 CPUs take microcode assists on every operation; in a
    long TD7 run they made the actor's Adam step several times slower. Flushed to zero they move
    no weight (lr * 1e-38 / eps is below any weight's resolution): the same parameters, faster.
    Set before the thread pool starts, so its threads inherit it."""
    torch.set_flush_denormal(True)
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(torch_threads)
    torch.backends.cudnn.deterministic = torch_deterministic


def pick_device(cuda: bool) -> torch.device:
    return torch.device("cuda" if cuda and torch.cuda.is_available() else "cpu")


def check_speed_flags(compile_: bool, bf16: bool, cuda_graphs: bool, cuda: bool) -> None:
    """--compile, --bf16 and --cuda-graphs as far as they can be checked before a run: what each
    needs of this machine (a C++ compiler for inductor on the CPU, bfloat16 on the GPU, a GPU for
    CUDA graphs)."""
    on_gpu = cuda and torch.cuda.is_available()
    if compile_ and not on_gpu:
        cxx = os.environ.get("CXX", "clang++" if sys.platform == "darwin" else "g++")  # what inductor calls
        if shutil.which(cxx) is None:
            raise ConfigError(f"--compile on the CPU needs a C++ compiler: {cxx} not found (or set CXX)")
    if bf16 and on_gpu and not torch.cuda.is_bf16_supported():
        raise ConfigError(f"--bf16: this GPU ({torch.cuda.get_device_name()}) has no bfloat16 support")
    if cuda_graphs and not (compile_ and on_gpu):
        raise ConfigError("--cuda-graphs needs --compile and a CUDA device (it replays the compiled update)")


# ---------------------------------------------------------------------------------------------
# Environments and evaluation
# ---------------------------------------------------------------------------------------------
def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """`gym.make` with the checks every script needs: a known id, a flat Box observation and a
    bounded Box action space."""
    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as err:
        raise ConfigError(f"unknown environment id {env_id!r} ({err})") from None
    except ImportError as err:
        raise ConfigError(f"environment {env_id!r} cannot be made: {err}") from None
    if not isinstance(env.action_space, gym.spaces.Box):
        env.close()
        raise ConfigError(
            f"{env_id} has a {type(env.action_space).__name__} action space; "
            "these algorithms need a continuous Box action space"
        )
    if not (np.isfinite(env.action_space.low).all() and np.isfinite(env.action_space.high).all()):
        env.close()
        raise ConfigError(f"{env_id} has an unbounded action space; a bounded Box is needed")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        env.close()
        raise ConfigError(f"{env_id} needs a flat Box observation space, got {env.observation_space}")
    return env


@dataclass
class Evaluation:
    """One row of evaluations.csv."""

    return_mean: float
    return_std: float
    normalized_score: float | None
    q_estimate: float
    mc_return: float


def evaluate(
    env: gym.Env,
    policy: Callable[[np.ndarray], np.ndarray],
    q_value: Callable[[np.ndarray], np.ndarray],
    seed: int,
    episodes: int,
    gamma: float,
    score_env_id: str | None,
) -> Evaluation:
    """Run `episodes` deterministic episodes on `env`, seeded `seed` once per evaluation (TD3's
    authors re-seed a fresh env with seed + 100 each time).

    `q_value(states)` returns the critic's estimate Q(s, pi(s)) for a batch of raw observations;
    its mean over the visited states against the mean discounted return actually collected from
    those states is the TD3 paper's overestimation measurement. Time-limit truncation cuts off the
    tail of the Monte Carlo return, as in that paper, so compare runs with the same limit.
    `score_env_id` names the environment whose D4RL reference returns normalize the score (offline
    runs); None leaves the score empty (online runs).
    """
    returns, states, mc_returns = [], [], []
    obs, _ = env.reset(seed=seed)
    for _ in range(episodes):
        rewards, done = [], False
        while not done:
            states.append(obs)
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            rewards.append(float(reward))
            done = terminated or truncated
        returns.append(sum(rewards))
        mc = np.zeros(len(rewards))
        running = 0.0
        for t in reversed(range(len(rewards))):
            running = rewards[t] + gamma * running
            mc[t] = running
        mc_returns.append(mc)
        obs, _ = env.reset()
    return_mean = float(np.mean(returns))
    return Evaluation(
        return_mean=return_mean,
        return_std=float(np.std(returns)),
        normalized_score=None if score_env_id is None else d4rl_normalized_score(score_env_id, return_mean),
        q_estimate=float(np.mean(q_value(np.asarray(states, dtype=np.float32)))),
        mc_return=float(np.mean(np.concatenate(mc_returns))),
    )


# ---------------------------------------------------------------------------------------------
# D4RL score normalization (D4RL's reference returns: random policy, expert policy)
# ---------------------------------------------------------------------------------------------
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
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
    random_return, expert_return = ref
    return 100.0 * (episode_return - random_return) / (expert_return - random_return)


# ---------------------------------------------------------------------------------------------
# Offline datasets: D4RL HDF5 files and Minari datasets
# ---------------------------------------------------------------------------------------------
D4RL_ANT_OBS_DIM = 111  # D4RL's Ant observations: 27 real dimensions, then 84 zeros (cfrc_ext)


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
        value = value.astype(np.float32)
        if not np.isfinite(value).all():
            raise ConfigError(f"dataset {source}: {key!r} holds NaN or inf")
        out[key] = value
    return out


def _load_d4rl_hdf5(path: Path) -> OfflineDataset:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            keys = set(f.keys())
            required = ["observations", "actions", "rewards", "terminals"]
            missing = [key for key in required if key not in keys]
            if missing:
                raise ConfigError(f"dataset {path}: missing required key(s) {missing}")
            if "next_observations" not in keys and "timeouts" not in keys:
                raise ConfigError(
                    f"dataset {path}: needs 'timeouts' (or 'next_observations') to find episode ends"
                )
            names = required + [k for k in ("timeouts", "next_observations") if k in keys]
            data = _checked({key: f[key][()] for key in names}, str(path))
    except OSError as err:
        raise ConfigError(f"dataset {path}: not a readable HDF5 file ({err})") from None
    obs, terminals = data["observations"], data["terminals"]
    if "next_observations" in data:
        keep = np.ones(len(obs), dtype=bool)
        next_obs = data["next_observations"]
    else:
        # D4RL's qlearning_dataset: obs[i + 1] is the next state except after a time limit (and
        # after the final transition), where the next state was never recorded; drop those.
        # After a termination obs[i + 1] is the next episode's start, masked out by done = 1.
        keep = data["timeouts"] < 0.5
        keep[-1] = terminals[-1] > 0.5
        next_obs = np.concatenate([obs[1:], obs[-1:]])
    if not keep.any():
        raise ConfigError(f"dataset {path}: no transition has a valid next observation")
    return OfflineDataset(
        observations=obs[keep],
        actions=data["actions"][keep],
        rewards=data["rewards"][keep],
        next_observations=next_obs[keep],
        terminals=terminals[keep],
        source=f"D4RL HDF5 file {path}",
    )


def _load_minari(dataset: str) -> OfflineDataset:
    try:
        import minari
    except ImportError as err:
        raise ConfigError(f"Minari dataset {dataset!r} needs `pip install minari[hdf5]` ({err})") from None
    path = Path(dataset)
    try:
        if path.is_dir():
            data_path = path / "data" if (path / "data").is_dir() else path
            ds = minari.MinariDataset(str(data_path))
            source = f"Minari dataset directory {data_path}"
        else:
            ds = minari.load_dataset(dataset, download=False)
            source = f"Minari dataset {dataset}"
    except FileNotFoundError:
        root = os.environ.get("MINARI_DATASETS_PATH", "~/.minari/datasets")
        raise ConfigError(
            f"dataset {dataset!r} is neither a file, a directory, nor a Minari dataset under {root}"
        ) from None
    except (ValueError, KeyError, OSError) as err:
        raise ConfigError(f"dataset {dataset!r}: not a readable Minari dataset ({err})") from None
    parts: dict[str, list[np.ndarray]] = {
        "observations": [],
        "actions": [],
        "rewards": [],
        "next_observations": [],
        "terminals": [],
    }
    for episode in ds.iterate_episodes():
        if not isinstance(episode.observations, np.ndarray):
            raise ConfigError(f"{source}: observations must be flat arrays, not {type(episode.observations)}")
        parts["observations"].append(episode.observations[:-1])
        parts["next_observations"].append(episode.observations[1:])
        parts["actions"].append(episode.actions)
        parts["rewards"].append(episode.rewards)
        parts["terminals"].append(episode.terminations)
    if not parts["observations"]:
        raise ConfigError(f"{source}: holds no episodes")
    data = _checked({key: np.concatenate(value) for key, value in parts.items()}, source)
    return OfflineDataset(**data, source=source, env_spec=ds.env_spec)


def load_offline_dataset(dataset: str) -> OfflineDataset:
    """A D4RL-style HDF5 file path, a Minari dataset id (under $MINARI_DATASETS_PATH or
    ~/.minari/datasets, never downloaded), or a local Minari dataset directory."""
    path = Path(dataset)
    if path.is_file():
        return _load_d4rl_hdf5(path)
    if path.suffix in (".hdf5", ".h5"):
        raise ConfigError(f"dataset file {dataset} does not exist")
    return _load_minari(dataset)


D4RL_FILE_FAMILIES = {"hopper": "Hopper", "halfcheetah": "HalfCheetah", "walker2d": "Walker2d", "ant": "Ant"}


def make_offline_env(
    env_id: str | None, data: OfflineDataset, dataset: str
) -> tuple[gym.Env, str, dict[str, Any], str]:
    """The evaluation env of an offline run: (env, env_id, env_kwargs, where the id came from).

    The id is --env-id, else the Minari dataset's own spec, else the D4RL file name
    (`hopper_medium-v2.hdf5` -> Hopper-v5). Sizes are checked against the data. D4RL's 111-dim
    Ant data (zeros past 27) is cut to the 27 dims of Ant-v5 with
    include_cfrc_ext_in_observation=False.
    """
    env_kwargs: dict[str, Any] = {}
    if env_id is not None:
        env_source = "command line"
    elif data.env_spec is not None:
        env_id, env_kwargs, env_source = data.env_spec.id, dict(data.env_spec.kwargs), "Minari dataset spec"
    else:
        match = re.match(r"(hopper|halfcheetah|walker2d|ant)[_-]", Path(dataset).name.lower())
        if match is None:
            raise ConfigError(f"cannot tell the environment of {dataset}; pass --env-id")
        env_id, env_source = f"{D4RL_FILE_FAMILIES[match.group(1)]}-v5", "D4RL file name"
    if env_family(env_id) == "Ant" and data.observations.shape[1] in (D4RL_ANT_OBS_DIM, 27):
        if data.observations.shape[1] == D4RL_ANT_OBS_DIM:
            tail = max(np.abs(data.observations[:, 27:]).max(), np.abs(data.next_observations[:, 27:]).max())
            if tail > 0:
                raise ConfigError(f"{data.source}: 111-dim Ant data with non-zero dims past 27")
            data.observations = np.ascontiguousarray(data.observations[:, :27])
            data.next_observations = np.ascontiguousarray(data.next_observations[:, :27])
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
    return env, env_id, env_kwargs, env_source


# ---------------------------------------------------------------------------------------------
# Run directory and outputs
# ---------------------------------------------------------------------------------------------
EVAL_COLUMNS = [
    "step",
    "return_mean",
    "return_std",
    "normalized_score",
    "q_estimate",
    "mc_return",
    "wall_time_s",
]


def check_new_run_dir(run_dir: str | Path) -> None:
    """`--run-dir` names a directory that is new or empty: a run never writes into another's outputs."""
    path = Path(run_dir)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--run-dir {run_dir} is a file, not a directory")
    if path.is_dir() and any(path.iterdir()):
        raise ConfigError(f"--run-dir {run_dir} already holds files; give a new or empty directory")


def make_run_dir(env_id: str, exp_name: str, seed: int, run_dir: str | Path | None = None) -> Path:
    """`run_dir` if given (made if missing), else `runs/{env_id}__{exp_name}__{seed}__{unix time}/`,
    made new (a suffix if that name is taken)."""
    if run_dir is not None:
        path = Path(run_dir).resolve()
        path.mkdir(parents=True, exist_ok=True)
        return path
    base = Path("runs").resolve() / f"{env_id.replace('/', '_')}__{exp_name}__{seed}__{int(time.time())}"
    path, n = base, 1
    while True:
        try:
            path.mkdir(parents=True)
            return path
        except FileExistsError:
            n += 1
            path = base.with_name(f"{base.name}-{n}")


def versions() -> dict[str, str]:
    import mujoco

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "gymnasium": gym.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
    }


def write_config(run_dir: Path, config: dict[str, Any]) -> None:
    with open(run_dir / "config.json", "w") as f:
        json.dump({**config, "versions": versions()}, f, indent=2, default=str)


class EvalLog:
    """evaluations.csv, one row per evaluation, flushed as it is written so an interrupted run
    keeps every evaluation it made."""

    def __init__(self, path: Path):
        self.file = open(path, "w", newline="")
        self.writer = csv.writer(self.file)
        self.writer.writerow(EVAL_COLUMNS)
        self.file.flush()

    def write(self, step: int, ev: Evaluation, wall_time_s: float) -> None:
        score = "" if ev.normalized_score is None else f"{ev.normalized_score:.4f}"
        self.writer.writerow(
            [
                step,
                f"{ev.return_mean:.4f}",
                f"{ev.return_std:.4f}",
                score,
                f"{ev.q_estimate:.4f}",
                f"{ev.mc_return:.4f}",
                f"{wall_time_s:.2f}",
            ]
        )
        self.file.flush()

    def close(self) -> None:
        self.file.close()
