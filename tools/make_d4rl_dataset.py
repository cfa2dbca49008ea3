"""A small offline dataset in D4RL's HDF5 layout, from a random policy: to try the scripts' offline
path (`--offline --dataset FILE`) in a minute, without D4RL's archived package or its data.

    python tools/make_d4rl_dataset.py          # 10,000 Hopper-v4 steps -> data/hopper_random-small.hdf5
    python td3_sqt.py --offline --dataset data/hopper_random-small.hdf5 --total-timesteps 2000 \\
        --t-switch 1000 --eval-freq 1000 --eval-episodes 2    # the command it prints
    python tools/make_d4rl_dataset.py --env-id Walker2d-v4 --steps 5000 --out ~/d4rl/walker2d_random-small.hdf5
    python tools/make_d4rl_dataset.py --env-id Pendulum-v1   # then pass the script --env-id Pendulum-v1 too

The file holds D4RL's keys, one row per environment step: `observations` (the state the action was
taken in), `actions`, `rewards` (float32), `terminals` (a true termination after the step) and
`timeouts` (a time limit after it, or the rollout's end), as bools like D4RL's own files. Actions are
drawn uniformly from the action space; the first reset is seeded with --seed, later resets continue
its generator, so the same flags write the same file. The default name starts with the family
(`hopper_`, `walker2d_`, ...) so the scripts infer the environment from it, on its v4 version (see
docs/offline.md); for another environment or version give the script `--env-id`, as the tool's last
line says. The file goes where --out says; by default into data/ under the current directory (from
the repository's root, as the commands above run, a folder its .gitignore leaves out). It is random
data: a policy trained on it learns next to nothing. docs/offline.md says how to get D4RL's real
datasets.
"""

from __future__ import annotations

import re
import shlex
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import cli
import gymnasium as gym
import h5py
import numpy as np
import tyro

# The families whose D4RL file names the scripts read (common.make_offline_env's rule), and the
# environment version they then evaluate on; duplicated here because a tool never imports the scripts.
D4RL_FILE_NAME = re.compile(r"(hopper|halfcheetah|walker2d|ant)[_-]")
D4RL_FAMILIES = {"hopper": "Hopper", "halfcheetah": "HalfCheetah", "walker2d": "Walker2d", "ant": "Ant"}
D4RL_ENV_VERSION = "v4"
ROOT = Path(__file__).resolve().parents[1]  # where td3_sqt.py is, for the command to try


class DatasetError(Exception):
    """Bad input: one line on stderr, exit code 2, nothing written."""


@dataclass
class Args:
    env_id: str = "Hopper-v4"
    """a Gymnasium environment with a flat Box observation and a bounded Box action space; v4 is
    the version the scripts evaluate a D4RL-named file on"""
    steps: int = 10_000
    """environment steps, one row each"""
    max_episode_steps: int | None = None
    """time limit of an episode (a `timeouts` row); None: the environment's own (Hopper: 1000)"""
    seed: int = 0
    """seed of the first reset and of the action sampler"""
    out: str | None = None
    """the file to write (.hdf5; its folder is made); None: data/<family>_random-small.hdf5 under the current
    directory (the repository's .gitignore leaves out its root's data/), e.g. data/hopper_random-small.hdf5"""
    overwrite: bool = False
    """replace --out if it exists"""


def env_family(env_id: str) -> str:
    """`Hopper-v4` -> `Hopper`, `gymnasium/Ant-v4` -> `Ant`."""
    return re.sub(r"-v\d+$", "", env_id.split("/")[-1])


DEFAULT_DIR = "data"  # in .gitignore: a generated file is no change to the repository
# The first offline run the tool suggests: short, with SQT acting for its second half.
TRY_STEPS, TRY_T_SWITCH = 2000, 1000


def default_out(env_id: str) -> str:
    # Not D4RL's own names (hopper_random-v2.hdf5 is a real D4RL dataset): this file is not that one.
    return f"{DEFAULT_DIR}/{env_family(env_id).lower()}_random-small.hdf5"


def inferred_env_id(path: str) -> str | None:
    """The environment a script evaluates this file on without --env-id (None: it asks for one)."""
    match = D4RL_FILE_NAME.match(Path(path).name.lower())
    return f"{D4RL_FAMILIES[match.group(1)]}-{D4RL_ENV_VERSION}" if match else None


def try_command(path: str, env_id: str) -> str:
    """The script command to try the file with (--env-id only where the file name would not give it):
    a short run whose t_switch is inside it, so that SQT acts (the paper's Table 5 t_switch, 100,000
    steps or more, is far beyond it)."""
    script = ROOT / "td3_sqt.py"  # as typed from here: from another folder, its whole path
    command = ["python", "td3_sqt.py" if Path.cwd() == ROOT else str(script), "--offline", "--dataset", path]
    if inferred_env_id(path) != env_id:
        command += ["--env-id", env_id]
    return shlex.join(command + ["--total-timesteps", str(TRY_STEPS), "--t-switch", str(TRY_T_SWITCH),
                                 "--eval-freq", "1000", "--eval-episodes", "2"])  # fmt: skip


def check_args(args: Args) -> Path:
    if args.steps < 2:
        raise DatasetError(f"--steps must be >= 2 (a transition needs the step after it), got {args.steps}")
    if args.max_episode_steps is not None and args.max_episode_steps < 2:
        raise DatasetError(f"--max-episode-steps must be >= 2 or None, got {args.max_episode_steps}")
    out = Path(args.out or default_out(args.env_id)).expanduser()  # `--out=~/d4rl/...`: no shell expands it
    if out.suffix not in (".hdf5", ".h5"):
        raise DatasetError(f"--out {out}: give a file name ending in .hdf5 (as D4RL's files) or .h5")
    if out.is_dir():
        raise DatasetError(f"--out {out} is a directory; give a file name")
    if out.exists() and not args.overwrite:
        raise DatasetError(f"--out {out} exists; --overwrite replaces it")
    return out


def make_env(env_id: str, max_episode_steps: int | None) -> gym.Env:
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    if env_family(env_id).lower() in D4RL_FAMILIES and env_id.endswith(f"-{D4RL_ENV_VERSION}"):
        # The v4 the scripts evaluate D4RL files on is a deliberate choice: its "out of date" notice is noise.
        warnings.filterwarnings("ignore", message=rf".*The environment {re.escape(env_id)} is out of date")
    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as err:
        raise DatasetError(f"--env-id {env_id}: unknown or unavailable environment ({err})") from None
    except ImportError as err:
        raise DatasetError(f"--env-id {env_id} cannot be made: {err}") from None
    action, observation = env.action_space, env.observation_space
    if not isinstance(action, gym.spaces.Box) or not (np.isfinite(action.low).all() and np.isfinite(action.high).all()):
        env.close()
        raise DatasetError(f"--env-id {env_id} has action space {action}; the scripts need a bounded Box")
    if not isinstance(observation, gym.spaces.Box) or len(observation.shape) != 1:
        env.close()
        raise DatasetError(f"--env-id {env_id} has observation space {observation}; the scripts need a flat Box")
    return env


def rollout(env: gym.Env, steps: int, seed: int) -> dict[str, np.ndarray]:
    """`steps` rows of uniformly random actions in D4RL's layout."""
    env.action_space.seed(seed)
    rows: dict[str, list] = {"observations": [], "actions": [], "rewards": [], "terminals": [], "timeouts": []}
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, action, reward, terminated, truncated and not terminated), strict=True):
            rows[key].append(value)
        obs = env.reset()[0] if terminated or truncated else next_obs
    data = {key: np.asarray(value, dtype=bool if key in ("terminals", "timeouts") else np.float32)
            for key, value in rows.items()}  # fmt: skip
    # The rollout stops mid-episode: its last row's next state is not in the file, as after a time limit.
    data["timeouts"][-1] = not data["terminals"][-1]
    return data


def write(path: Path, data: dict[str, np.ndarray], args: Args, env_id: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            f[key] = value
        # Attributes, not keys: readers of D4RL's layout see only its five arrays.
        f.attrs.update({"env_id": env_id, "policy": "uniform random actions", "seed": args.seed,
                        "max_episode_steps": args.max_episode_steps or 0,  # 0: the environment's own
                        "tool": "tools/make_d4rl_dataset.py"})  # fmt: skip


def summary(data: dict[str, np.ndarray], env_id: str, seed: int, path: Path) -> str:
    ends = np.flatnonzero(data["terminals"] | data["timeouts"]) + 1  # the last row always ends one
    returns = [float(part.sum()) for part in np.split(data["rewards"], ends[:-1])]
    terminations, limits = int(data["terminals"].sum()), int(data["timeouts"][:-1].sum())
    cut = "" if data["terminals"][-1] else ", the last cut by --steps"
    whole = returns[:-1] if cut else returns  # a cut episode's return is not an episode's
    episodes = f"{len(returns)} episode{'s' * (len(returns) != 1)}"
    mean = f"mean return of the whole episodes {np.mean(whole):.1f}" if whole else "no episode ended"
    return (f"wrote {len(data['rewards'])} steps of {env_id} (uniform random actions, seed {seed}): {episodes}, "
            f"{terminations} ended by termination, {limits} by the time limit{cut}; {mean} -> {path}")  # fmt: skip


def make_dataset(args: Args) -> Path:
    """Everything the command does; returns the file written."""
    out = check_args(args)
    env = make_env(args.env_id, args.max_episode_steps)
    try:
        data = rollout(env, args.steps, args.seed)
    finally:
        env.close()
    if not all(np.isfinite(value).all() for value in data.values()):
        raise DatasetError(f"--env-id {args.env_id} returned NaN or inf values; nothing written")
    write(out, data, args, args.env_id)
    print(summary(data, args.env_id, args.seed, out))
    print(f"try: {try_command(str(out), args.env_id)}")
    return out


def main(argv: list[str] | None = None) -> None:
    try:
        if bad := cli.bad_number(Args, sys.argv[1:] if argv is None else argv):  # one line, not tyro's box
            raise DatasetError(bad)
        args, unknown = tyro.cli(Args, args=argv, return_unknown_args=True)
        if unknown:
            raise DatasetError(cli.unknown_flag(unknown[0], Args))
        make_dataset(args)
    except DatasetError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
