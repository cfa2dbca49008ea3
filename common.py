"""What the four SQT scripts share, and nothing algorithm-specific: each `*_sqt.py` reads top to
bottom with this file as its only companion. First what every script needs, in the order a run uses
it: bad input (ConfigError, Range, `optional`); the generic flags (RunArgs, `check_args`); the paper's
tables (alpha, t_switch), --sqt-form, SAC's target entropy; seeding and devices; environments and
evaluation (`make_env`, `ReplayableEpisode`, `evaluate`: return and Q-bias; videos); D4RL scores and
offline datasets; the run (`Run`, a script's train() around its algorithm, and `Progress`); the run
directory and its outputs; checkpoints and --resume of this version's runs; signals and the stop on
divergence; the speed plumbing every run goes through (the denormal flush, --compile's default,
`float32_layer`, `minimize`, `Step`, `HostTransfers`, `DeviceScalar`); the command line (`main`,
`check_numbers`, --help in boxes: `parse_args`).

Then the optional sections: (a) the speed flags --compile, --cuda-graphs, --bf16; (b) --alpha auto;
(c) --resume of run directories that older versions wrote. A copy deletes one with everything below
it, from its `# === optional: ... ===` line (its header says what that costs). Each ends by
registering its entry points in OPTIONAL; the rest reaches them only through `optional`: None in a
copy without the section (--compile's default is then eager), or for what needs it the one-line error.
"""

from __future__ import annotations

import ast
import contextlib
import copy
import csv
import dataclasses
import functools
import hashlib
import inspect
import json
import math
import os
import platform
import random
import re
import signal
import sys
import textwrap
import threading
import time
import types
import typing
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import gymnasium as gym
import numpy as np
import torch
import tyro
from tqdm import tqdm

ALGORITHMS = ("TD3", "TD7", "MaxMin", "REDQ")


# ---------------------------------------------------------------------------------------------
# Bad input: one line on stderr, exit 2. Valid values of numeric flags: each numeric Args field is
# `Annotated[type, Range(...)]` (tests/test_flag_ranges.py walks them all, so a new flag without a
# range fails CI).
# ---------------------------------------------------------------------------------------------
class ConfigError(Exception):
    """Bad input from the user. The scripts print it as one line on stderr and exit 2, before any
    run directory exists."""


def fail(err: ConfigError) -> None:
    """Report a ConfigError the way every script does: one line on stderr, exit code 2."""
    print(f"error: {err}", file=sys.stderr)
    raise SystemExit(2)


OPTIONAL: dict[str, types.SimpleNamespace] = {}  # filled by the last line of each optional section


def optional(section: str, needed_by: str | None = None) -> Any:
    """The entry points of an optional section (`# === optional: <section> ... ===`); where this copy
    of common.py was cut before it, None, or for `needed_by` (what needs it) the one-line error."""
    if section in OPTIONAL or needed_by is None:
        return OPTIONAL.get(section)
    raise ConfigError(f"{needed_by} needs the {section} section of common.py, which this copy does not have")


def _number(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else str(x)


@dataclass(frozen=True)
class Range:
    """The valid values of a numeric flag: `low <= x <= high` (either end open, or None for none),
    and finite. `why` is said in the error."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    why: str | None = None

    def __contains__(self, value: float) -> bool:
        # Written as `not (x >= low)` so that NaN, which compares False, is outside every range.
        if self.low is not None and not (value > self.low if self.low_open else value >= self.low):
            return False
        if self.high is not None and not (value < self.high if self.high_open else value <= self.high):
            return False
        return math.isfinite(value)

    def describe(self, value: float) -> str:
        if self.low is not None and self.high is not None:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            text = f"in {left}{_number(self.low)}, {_number(self.high)}{right}"
        elif self.low is not None:
            text = f"{'>' if self.low_open else '>='} {_number(self.low)}"
        elif self.high is not None:
            text = f"{'<' if self.high_open else '<='} {_number(self.high)}"
        else:
            text = "finite"
        if math.isinf(value) and text != "finite":
            text = f"finite and {text}"
        return text + (f" ({self.why})" if self.why else "")


def flag(name: str) -> str:
    """The command-line flag of an Args field: `total_timesteps` -> `--total-timesteps`."""
    return "--" + name.replace("_", "-")


def arg_ranges(args_cls: type) -> dict[str, Range]:
    """Each field's Range, from its `Annotated[type, Range(...)]` (a subclass that declares a field
    again without one keeps its base class's)."""
    classes = reversed([c for c in args_cls.__mro__ if dataclasses.is_dataclass(c)])
    hints = [(name, hint) for c in classes for name, hint in typing.get_type_hints(c, include_extras=True).items()]
    return {name: m for name, hint in hints for m in getattr(hint, "__metadata__", ()) if isinstance(m, Range)}


# ---------------------------------------------------------------------------------------------
# The flags every script shares, and the checks made before anything starts
# ---------------------------------------------------------------------------------------------
# --compile's default: on from this many critic updates in the run (`choose_compile`). Compiling takes up
# to a minute at the first updates and saves a few ms on every one after: paid back several times over from
# here by each script (docs/speed.md, "--compile by default"); every test and the quickstart stay below it.
COMPILE_FROM_UPDATES = 100_000


@dataclass
class RunArgs:
    """The generic flags: seeding, device, speed, tracking, outputs, checkpoints and evaluation.
    Each script's `Args(RunArgs)` adds its algorithm's hyperparameters, SQT's and offline's (and
    sets its own `exp_name`, and where it needs another, a default of these). Each `# --- label ---`
    line starts a box of --help (`help_groups`)."""

    # --- run: seeding, device, speed, tracking, outputs, checkpoints, evaluation ---
    exp_name: str = "sqt"
    """the name of this experiment, part of the run directory's name"""
    seed: Annotated[int, Range(0, 2**32 - 1, why="numpy's seed range")] = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, deterministic CUDA kernels (torch.use_deterministic_algorithms, cuBLAS's fixed workspace,
    inductor's deterministic mode; docs/long-runs.md); a CPU run is deterministic either way"""
    cuda: bool = True
    """if toggled, cuda is used when available"""
    torch_threads: Annotated[int, Range(1)] = 1
    """torch CPU threads; 1 is fastest when several runs share a machine"""
    compile: Annotated[bool | None, tyro.conf.DisallowNone, tyro.conf.arg(help_behavior_hint=(
        f"(default: on for runs of {COMPILE_FROM_UPDATES:,} critic updates or more, where compiling pays, "
        "if this machine has the compiler it needs; eager below)"))] = None  # fmt: skip
    """torch.compile each whole step of the update (loss, gradients, Adam, target update) into one graph: eager's
    update to float round-off, not bit for bit (docs/speed.md); --no-compile: eager"""
    bf16: bool = False
    """bfloat16 matmuls in the updates (float32 weights, outputs, targets, losses): other numerics (docs/speed.md)"""
    cuda_graphs: bool = False
    """with --compile on CUDA, replay each compiled step as a CUDA graph (inductor's reduce-overhead; docs/speed.md)"""
    track: bool = False
    """if toggled, the run is tracked with Weights and Biases"""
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
    # At this default a checkpoint of 1e6 Hopper transitions costs under 1% of a run (docs/long-runs.md,
    # measured); a Humanoid-sized buffer takes longer to write: raise it there.
    checkpoint_freq: Annotated[int, Range(0)] = 10_000
    """steps between full-state checkpoints (checkpoint.pt, also at the end and on SIGTERM/Ctrl-C); 0: none"""
    resume: str | None = None
    """continue the run in this directory from its checkpoint.pt, exactly, with its config.json's settings"""
    eval_freq: Annotated[int, Range(1)] = 5000
    """steps between evaluations (and one at step 0)"""
    eval_episodes: Annotated[int, Range(1)] = 10
    """deterministic episodes per evaluation"""
    # --- auto alpha: the constants of --alpha auto's controller (common.AlphaController, docs/auto-alpha.md) ---
    auto_step: Annotated[float, Range(0, low_open=True)] = 0.2
    """alpha's step per update, alpha *= exp(auto_step * clip(bias / mean |bias|, -1, 1))"""
    auto_floor: Annotated[float, Range(0, low_open=True)] = 0.001
    """alpha's least value but 0; below it alpha is 0 (the base algorithm)"""
    auto_max: Annotated[float, Range(0, low_open=True)] = 10.0
    """alpha's largest value"""
    auto_interval: Annotated[int, Range(1)] = 1000
    """environment steps between updates (each at an episode's end)"""
    auto_window: Annotated[int, Range(1)] = 5000
    """the most recent states of finished training episodes the critic's bias is measured on"""
    auto_min_states: Annotated[int, Range(1)] = 500
    """an update with fewer states (with a nearly complete return) is skipped"""


def check_args(args: Any) -> None:
    """Bad input that needs no environment or dataset to see: each numeric field inside its Range
    (None and --alpha auto's word are resolved later), and the generic flags' rules."""
    for name, valid in arg_ranges(type(args)).items():
        value = getattr(args, name)
        if value is not None and not isinstance(value, str) and value not in valid:  # str: --alpha auto
            raise ConfigError(f"{flag(name)} must be {valid.describe(value)}, got {value}")
    if args.run_dir is not None and args.resume is None:
        check_new_run_dir(args.run_dir)
    if args.offline and args.dataset is None:
        raise ConfigError("--offline needs --dataset (a D4RL HDF5 file or a Minari dataset)")
    if args.dataset is not None and not args.offline:
        raise ConfigError("--dataset is only used with --offline")
    if asked := [flag(name) for name in ("compile", "bf16", "cuda_graphs") if getattr(args, name)]:  # None: Run's
        optional("speed flags", asked[0]).check_speed_flags(args.compile, args.bf16, args.cuda_graphs, args.cuda)
    if args.sqt_form not in SQT_FORMS:  # the command line's tyro checks it; train(Args(...)) does not
        raise ConfigError(f"--sqt-form takes {' or '.join(SQT_FORMS)}, got {args.sqt_form!r}")
    if args.alpha == "auto":
        optional("--alpha auto", "--alpha auto")
        if args.offline:
            raise ConfigError("--alpha auto is online only: a dataset's returns are its behavior policy's, not the "
                              "learned policy's, so they measure no bias of the critic")  # fmt: skip
        if args.alpha_ramp_steps:
            raise ConfigError("--alpha-ramp-steps does not apply to --alpha auto, which moves alpha gradually itself")
        if args.auto_floor >= args.auto_max:
            raise ConfigError(f"--auto-floor {args.auto_floor} must be below --auto-max {args.auto_max}")
    if args.capture_video:
        try:
            import moviepy  # noqa: F401
        except ImportError:
            raise ConfigError("--capture-video needs moviepy: pip install moviepy") from None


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


# --sqt-form, where SQT's penalty enters the target: the SQT authors' code and eq. 11 differ there (docs/fidelity.md).
SQT_FORMS = {
    "bootstrap": "the authors' code: penalty inside gamma * (1 - done)",
    "eq11": "the paper's eq. 11: penalty outside",
}


def resolve_sqt(algorithm: str, env_id: str, alpha: float | str | None,
                t_switch: int | None) -> tuple[float | str, int, dict[str, str]]:  # fmt: skip
    """The (alpha, t_switch) a run uses: the user's values, else the paper's, with their sources;
    --alpha auto has a t_switch of its own (AUTO_T_SWITCH)."""
    if alpha is None:
        alpha, alpha_source = paper_alpha(algorithm, env_id)
    else:
        alpha_source = "command line"
    if t_switch is None and alpha == "auto":
        t_switch = optional("--alpha auto", "--alpha auto").AUTO_T_SWITCH
        t_switch_source = "--alpha auto's default: the controller decides when alpha leaves 0"
    elif t_switch is None:
        t_switch, t_switch_source = paper_t_switch(algorithm, env_id)
    else:
        t_switch_source = "command line"
    return alpha, t_switch, {"alpha": alpha_source, "t_switch": t_switch_source}


# ---------------------------------------------------------------------------------------------
# SAC's target entropy (MaxMin, REDQ): the per-environment table of REDQ's code (from MBPO),
# matched by family; -action_dim, SAC's usual heuristic, for any other environment.
# ---------------------------------------------------------------------------------------------
SAC_TARGET_ENTROPY: dict[str, float] = {"Hopper": -1.0, "HalfCheetah": -3.0, "Walker2d": -3.0, "Ant": -4.0,
                                        "Humanoid": -2.0}  # fmt: skip


def target_entropy(env_id: str, act_dim: int) -> float:
    """SAC's target entropy for `env_id`: the table's value, else -act_dim."""
    return SAC_TARGET_ENTROPY.get(env_family(env_id), -float(act_dim))


# ---------------------------------------------------------------------------------------------
# Seeding and devices
# ---------------------------------------------------------------------------------------------
def seed_everything(seed: int, torch_deterministic: bool = True, torch_threads: int = 1) -> None:
    """Seed python, numpy and torch, and pin torch's CPU threads (one thread is fastest on a shared
    machine, where several OpenMP threads per run contend with the other runs: docs/speed.md)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(torch_threads)
    torch.backends.cudnn.deterministic = torch_deterministic


def pick_device(cuda: bool) -> torch.device:
    return torch.device("cuda" if cuda and torch.cuda.is_available() else "cpu")


def deterministic_cuda() -> None:
    """--torch-deterministic on CUDA (before the first cuBLAS call): deterministic kernels where
    torch has them (a warning names an op that has none), cuBLAS's fixed workspace (its split
    reductions otherwise depend on the stream), inductor's mode that picks no kernel by timing.
    A CPU run is deterministic without any of this (docs/long-runs.md)."""
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch._inductor.config.deterministic = True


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
    except TypeError as err:  # a keyword this version of the environment does not take
        raise ConfigError(f"environment {env_id!r} rejects the keywords {kwargs}: {err}") from None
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
    """One row of evaluations.csv. `q_estimate` and `mc_return` are None when no visited state has a
    nearly complete Monte Carlo return (see `evaluate`); `bias_states` counts the states they average."""

    return_mean: float
    return_std: float
    normalized_score: float | None
    q_estimate: float | None
    mc_return: float | None
    bias_states: int


def complete_return_horizon(gamma: float, tail: float = 0.01) -> int | None:
    """The smallest H with gamma^H <= tail (459 at gamma 0.99): a Monte Carlo return of H or more
    rewards misses at most `tail` of the discounted weight. None when gamma is 1 (no horizon does)."""
    if gamma >= 1.0:
        return None
    if gamma <= 0.0:
        return 1
    horizon = math.ceil(math.log(tail) / math.log(gamma))
    while gamma**horizon > tail:  # the logarithms' round-off, either way
        horizon += 1
    while horizon > 1 and gamma ** (horizon - 1) <= tail:
        horizon -= 1
    return horizon


def complete_returns(rewards: Sequence[float], terminated: bool, gamma: float, horizon: int | None,
                     entropy: Sequence[float] | None = None) -> np.ndarray:  # fmt: skip
    """The discounted returns of an episode's first states, those whose return is nearly complete
    (see `evaluate`): all of a terminated episode's, and those with at least `horizon` rewards to go
    before a truncation (`complete_return_horizon(gamma)`; None: none). With `entropy` (SAC's
    -ent_coef * log pi of each step's action), the soft return SAC's critics estimate: the entropy
    terms of the steps after the first, G_t = r_t + sum_k>=1 gamma^k (r_t+k + entropy_t+k)."""
    returns = np.zeros(len(rewards))
    running = 0.0  # the return from step t + 1 on, its entropy terms included
    for t in reversed(range(len(rewards))):
        returns[t] = rewards[t] + gamma * running
        running = returns[t] if entropy is None else returns[t] + entropy[t]
    # State t has len(rewards) - t rewards to go; a terminated episode's returns are all complete.
    needed = 1 if terminated else math.inf if horizon is None else horizon
    return returns[: max(0, len(rewards) - needed + 1)]


def evaluate(env: gym.Env, policy: Callable[[np.ndarray], np.ndarray], q_value: Callable[[np.ndarray], np.ndarray],
             seed: int, episodes: int, gamma: float, score_env_id: str | None) -> Evaluation:  # fmt: skip
    """Run `episodes` deterministic episodes on `env`, seeded `seed` once per evaluation (TD3's
    authors re-seed a fresh env with seed + 100 each time). The env is reset exactly `episodes`
    times, once before each episode, so a video trigger counting resets sees every evaluation's
    first episode at a multiple of `episodes`.

    Q-bias: `q_value(states)` returns the critic's estimate Q(s, pi(s)) for a batch of raw
    observations; its mean against the mean discounted return actually collected from the same
    states is the TD3 paper's overestimation measurement. The critic bootstraps through time limits
    (it estimates the infinite-horizon value), so a state t steps before a truncation has a Monte
    Carlo return cut at t rewards, and averaging every state of a 1,000-step episode would read
    about +10% of V (at gamma 0.99) for an exact critic. Only states whose return is nearly complete
    count: every state of an episode that terminated, and states of a truncated episode with at
    least H rewards to go, gamma^H <= 0.01 (`complete_return_horizon`; H = 459 at gamma 0.99), where
    the missing tail weighs at most 1% of V. With none, `q_estimate` and `mc_return` are None.
    `score_env_id` names the environment whose D4RL reference returns normalize the score (offline
    runs); None leaves the score empty (online runs).
    """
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
        q_estimate = float(np.mean(q_value(np.asarray(states, dtype=np.float32))))
        mc_return = float(np.mean(np.concatenate(mc_returns)))
    score = None if score_env_id is None else d4rl_normalized_score(score_env_id, return_mean)
    return Evaluation(return_mean=return_mean, return_std=float(np.std(returns)), normalized_score=score,
                      q_estimate=q_estimate, mc_return=mc_return, bias_states=len(states))  # fmt: skip


def record_first_episodes(env: gym.Env, video_dir: Path, eval_episodes: int) -> gym.Env:
    """`--capture-video`: record the first episode of every evaluation. `evaluate` resets the env
    once per episode, so those are the episodes whose index is a multiple of `eval_episodes`.
    Rendering needs MuJoCo's OpenGL: `MUJOCO_GL=egl` (GPU) or `MUJOCO_GL=osmesa` on a headless machine."""
    return gym.wrappers.RecordVideo(env, str(video_dir), episode_trigger=lambda ep: ep % eval_episodes == 0)


class ReplayableEpisode(gym.Wrapper):
    """The training environment, keeping what recreates the episode in progress: how it was reset
    (the seed, or the env's RNG state just before) and the actions taken since; and the episode's
    return and length so far, for the logs (and TD7's policy checkpoints).

    `load_state_dict` replays that on a freshly made env, which puts any deterministic environment
    back exactly where it was (physics, time limit, RNG) without knowing its internals. Restoring
    MuJoCo's integration state instead is exact for Hopper but not for Humanoid, whose reward
    reads body positions MuJoCo derived before the last substep. Cost: one list append per step;
    on resume, replaying at most one episode."""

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
            # Each action as it was passed, dtype included: a reward may depend on it (Hopper's
            # control cost squares a float32 action in float32).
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
            print("warning: replaying the episode in progress gave another observation (is the environment "
                  "deterministic?); the run goes on from the replayed state, not bit for bit", file=sys.stderr)
        return self.obs


# ---------------------------------------------------------------------------------------------
# D4RL score normalization (D4RL's reference returns: random policy, expert policy)
# ---------------------------------------------------------------------------------------------
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0), "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7)}  # fmt: skip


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

    def normalize_states(self, *policies: torch.nn.Module) -> None:
        """TD3+BC's state normalization, in place: states and next states by the per-dimension mean
        and std + 1e-3 of the states. Each policy keeps both in its `obs_mean` and `obs_std` buffers,
        so that it acts on raw observations."""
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
                raise ConfigError(f"dataset {path}: needs 'timeouts' (or 'next_observations') to find episode ends")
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
    return OfflineDataset(observations=obs[keep], actions=data["actions"][keep], rewards=data["rewards"][keep],
                          next_observations=next_obs[keep], terminals=terminals[keep],
                          source=f"D4RL HDF5 file {path}")  # fmt: skip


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
            f"dataset {dataset!r} is neither a file, a directory, nor a Minari dataset under {root}: fetch it on a "
            f"machine with internet with `minari download {dataset}` and copy it there (MINARI_DATASETS_PATH moves "
            "where it is looked for), or see docs/offline.md"
        ) from None
    except (ValueError, KeyError, OSError) as err:
        raise ConfigError(f"dataset {dataset!r}: not a readable Minari dataset ({err})") from None
    parts: dict[str, list[np.ndarray]] = {key: [] for key in ("observations", "actions", "rewards",
                                                              "next_observations", "terminals")}  # fmt: skip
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
# D4RL's v2 datasets were recorded on the mujoco-py v2/v3 environments; gymnasium's v4 runs the same
# model files on the new bindings, while v5 changed some (Walker2d-v5's right foot friction 1.9, not
# 0.9; Ant-v5 always charges the contact cost and pays the healthy reward only when healthy). A D4RL
# score is only the paper's D4RL score on the dynamics the data came from.
D4RL_ENV_VERSION = "v4"


def make_offline_env(
    env_id: str | None, data: OfflineDataset, dataset: str
) -> tuple[gym.Env, str, dict[str, Any], str]:
    """The evaluation env of an offline run: (env, env_id, env_kwargs, where the id came from).

    The id is --env-id, else the Minari dataset's own spec (recorded on v5), else the D4RL file
    name on the v4 environment of its family (`hopper_medium-v2.hdf5` -> Hopper-v4, see
    D4RL_ENV_VERSION). Sizes are checked against the data. D4RL's 111-dim Ant data (zeros past 27)
    is cut to the 27 dims of Ant-v4's default observation; on Ant-v5 those 27 dims need
    include_cfrc_ext_in_observation=False, a keyword v4 does not take.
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
        env_id = f"{D4RL_FILE_FAMILIES[match.group(1)]}-{D4RL_ENV_VERSION}"
        env_source = f"D4RL file name ({D4RL_ENV_VERSION}: the dynamics D4RL was recorded on)"
        # A deliberate choice, so gymnasium's "out of date, upgrade to v5" notice for it is noise.
        warnings.filterwarnings("ignore", message=rf".*The environment {re.escape(env_id)} is out of date",
                                category=DeprecationWarning)  # fmt: skip
    if env_family(env_id) == "Ant" and data.observations.shape[1] in (D4RL_ANT_OBS_DIM, 27):
        if data.observations.shape[1] == D4RL_ANT_OBS_DIM:
            tail = max(np.abs(data.observations[:, 27:]).max(), np.abs(data.next_observations[:, 27:]).max())
            if tail > 0:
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
    return env, env_id, env_kwargs, env_source


# ---------------------------------------------------------------------------------------------
# The run: what every script's train() does around its algorithm, in one object
# ---------------------------------------------------------------------------------------------
DEFAULT_ENV_ID = "Hopper-v5"
LOG_EVERY = 1000  # steps between loss/SPS logs; each log calls .item(), a GPU sync


class Run:
    """A run's lifecycle: checks and --resume, seeding and device, environments or dataset, the run
    directory and config.json, TensorBoard / W&B / videos / evaluations.csv, the progress bar,
    the evaluation and checkpoint schedules, the divergence guard, SIGTERM and Ctrl-C, clean-up and
    the result. A script's train() hands it only what the script alone knows, and reads:

        run = common.Run(args, ALGORITHM, SCRIPT)             # checks, --resume, seeds; envs or dataset
        if run.finished:                                      # --resume of a finished run: nothing to do
            return run.result()
        ...                                                   # the agent, its buffer, act(), q_value()
        obs = run.start(agent, buffer, act, q_value, ...)     # outputs opened; --resume: every state back
        with run:                                             # signals; everything closed however it ends
            for global_step in run.steps():                   # progress bar; a new run evaluates step 0
                ...                                           # act, env.step, rb.add; at an episode's end
                run.end_episode(terminated)                   #   its return and length to TensorBoard
                run.observe(agent.update(batch, alpha))       # metrics for the logs and the guard
                run.end_step()                                # logs, evaluation, checkpoint, signals
        return run.result()

    After __init__: `env` (online: the training env, a ReplayableEpisode; offline: the dataset's
    env, for its spaces), `eval_env`, `data` (the OfflineDataset, None online), `device`, `env_id`,
    `alpha` and `t_switch` (resolved: the command line's or the paper's), `learning_starts` (0
    offline), `resumed` (the checked Resumed, or None). `resolve` and `resolved` add a script's own
    resolved settings to config.json before `start`. After `start`: `run_dir`, `writer`
    (TensorBoard), `start_step`, `global_step` (the step in progress; start_step - 1 before the
    loop), `metrics` (the latest update's), `stopping` (a signal came)."""

    def __init__(self, args: Any, algorithm: str, script: str, check: Callable[[Any], None] | None = None,
                 *, updates_per_step: int = 1):  # fmt: skip
        """`check(args)`: the script's own checks beyond its flags' Ranges; `updates_per_step`: the
        critic updates of a training step (MaxMin's, REDQ's utd_ratio), for --compile's default.
        `args` stays as given; `run.args` is it with --compile decided."""
        check_args(args)
        if check is not None:
            check(args)
        self.args, self.algorithm, self.script = args, algorithm, script
        self.resumed = open_resume(args, script) if args.resume else None
        self.finished = self.resumed is not None and self.resumed.step == args.total_timesteps
        if self.finished:
            return
        try:
            speed = optional("speed flags", "--compile")
            missing = speed.compile_toolchain_missing(args.cuda and torch.cuda.is_available())
        except ConfigError as lacking:  # a copy without the speed flags section: eager, as its header says
            missing = ("this copy of common.py has no speed flags section", str(lacking))
        if self.resumed is not None:  # as the run started (one from before this default: its flag, no source)
            use, self.compile_reason = bool(self.resumed.config["args"].get("compile")), "as the run started"
            compile_source = self._source("compile", "command line")
            if use and missing is not None:  # the run compiled where it started; this machine cannot
                raise ConfigError(missing[1])
        else:
            updates = expected_updates(args.total_timesteps, 0 if args.offline else args.learning_starts,
                                       updates_per_step)  # fmt: skip
            use, self.compile_reason = choose_compile(args.compile, updates, missing and missing[0])
            compile_source = "command line" if args.compile is not None else f"default: {self.compile_reason}"
        args = self.args = dataclasses.replace(args, compile=use)
        seed_everything(args.seed, args.torch_deterministic, args.torch_threads)
        self.device = pick_device(args.cuda)
        if args.torch_deterministic and self.device.type == "cuda":
            deterministic_cuda()
        self.transfers = HostTransfers(self.device)  # the loop's copies: one host sync per step on CUDA
        # Every bad input is found here, before the run directory exists (resuming: is changed).
        self.data, self.fingerprint = None, None
        if args.offline:
            self.data = load_offline_dataset(args.dataset)
            self.fingerprint = dataset_fingerprint(self.data)
            self.env, self.env_id, self.env_kwargs, env_source = make_offline_env(args.env_id, self.data, args.dataset)
        else:
            self.env_id, self.env_kwargs = args.env_id or DEFAULT_ENV_ID, {}
            env_source = "command line" if args.env_id else "default"
            self.env = ReplayableEpisode(make_env(self.env_id))
        render = {"render_mode": "rgb_array"} if args.capture_video else {}
        self.eval_env = make_env(self.env_id, **self.env_kwargs, **render)
        alpha, self.t_switch, self.sources = resolve_sqt(algorithm, self.env_id, args.alpha, args.t_switch)
        self.sources = {name: self._source(name, source) for name, source in self.sources.items()}
        self.env_source = self._source("env_id", env_source)
        self.sources["compile"] = compile_source  # (on --resume already the run's own)
        self.resolved: dict[str, Any] = {"env_id": self.env_id, "alpha": alpha, "t_switch": self.t_switch}
        self.learning_starts = 0 if args.offline else args.learning_starts
        self.controller = None  # --alpha auto's
        if alpha == "auto":
            auto = optional("--alpha auto", "--alpha auto")
            self.controller = auto.AlphaController(args.auto_step, args.auto_floor, args.auto_max, args.auto_interval,
                                                   args.auto_window, args.auto_min_states, args.gamma,
                                                   self.t_switch)  # fmt: skip

    @property
    def alpha(self) -> float:
        """SQT's alpha: the resolved one, or with --alpha auto the controller's at this moment
        (before t_switch the scripts' sqt_coefficient makes it 0 either way)."""
        return self.controller.alpha if self.controller is not None else self.resolved["alpha"]

    @property
    def sqt(self) -> bool:
        """Whether SQT acts in this run at all (alpha > 0, or --alpha auto)."""
        return self.controller is not None or self.resolved["alpha"] > 0

    @property
    def label(self) -> str:
        """What runs, as config.json, the header and the progress bar name it: `TD3+SQT`, `TD3+BC+SQT`
        (offline), `TD3` (--alpha 0)."""
        return self.algorithm + ("+BC" if self.args.offline else "") + ("+SQT" if self.sqt else "")

    def resolve(self, name: str, default: Any, source: str) -> Any:
        """A flag whose None means a value the run works out (SAC's target entropy, REDQ's
        utd_ratio): the command line's, else `default`, recorded in config.json with its source."""
        given = getattr(self.args, name)
        value, source = (default, source) if given is None else (given, "command line")
        self.sources[name], self.resolved[name] = self._source(name, source), value
        return value

    def _source(self, name: str, source: str) -> str:
        """Where a resolved setting came from: `source`, or on --resume the run's own (config.json's
        `sources`). A resumed run's args hold its resolved values as if typed (resume_args), so resolving
        them again would say "command line" of the paper's alpha; only --total-timesteps may change, so they hold."""
        if self.resumed is None:
            return source
        return self.resumed.config.get("sources", {}).get(name, source)

    def start(self, agent: Any, buffer: Any, act: Callable[[torch.Tensor], torch.Tensor],
              q_value: Callable[..., torch.Tensor], *, rngs: dict[str, np.random.Generator] | None = None,
              model: dict[str, Any] | None = None, loop_state: Any = None,
              notes: Sequence[str] = ()) -> np.ndarray | None:  # fmt: skip
        """Open the run's outputs and, on --resume, put every state back; returns the observation
        the loop acts on first (None offline).

        `agent`, `buffer` (None: the dataset, nothing to save) and `loop_state` (what the script's
        loop carries, or None; its state dict goes into the checkpoint's loop section) have
        `state_dict`/`load_state_dict`; `agent.sqt_alpha.value` is its latest update's SQT
        coefficient (for the logs and evaluations.csv). `act(obs)` (a raw observation -> the
        evaluated policy's action) and `q_value(states)` (raw states -> the critics' Q(s, pi(s)))
        are what `evaluate` calls, `q_value(states, actions)`, Q(s, a), --alpha auto's controller:
        tensors on the device, called without gradients (`policy`, `q_value` take host arrays);
        `rngs` the script's numpy generators; `model` what model.pt adds to the agent's state (a
        module as its state_dict); `notes` lines the header adds."""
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
        self._open_outputs()
        obs, _ = self.env.reset(seed=args.seed)
        self.env.action_space.seed(args.seed)
        self.metrics: dict[str, torch.Tensor] = {}
        self.trained_alpha = 0.0  # the alpha of the latest update, the one its logged metrics used
        self.evaluations: list[dict[str, Any]] = []
        self.eval_time, self.train_start, self.start_time, self.start_step = 0.0, None, time.time(), 0
        self.process_start = self.start_time  # start_time is the whole run's: set back on --resume
        if resumed is not None:
            obs = self._restore(resumed.state)
        self.global_step = self.start_step - 1
        self.guard = DivergenceGuard(self.start_step, None if resumed is None else self.start_step)
        self.next_checkpoint = next_checkpoint_step(self.start_step, args.checkpoint_freq, args.total_timesteps)
        return None if args.offline else obs

    @torch.no_grad()
    def policy(self, obs: np.ndarray) -> np.ndarray:
        """The script's `act` on a host observation: one host sync per step on CUDA, the action."""
        return self.transfers.to_host(self._act(self.transfers.to_device(obs)))

    @torch.no_grad()
    def q_value(self, states: np.ndarray, actions: np.ndarray | None = None) -> np.ndarray:
        """The script's `q_value` on host arrays: Q(s, pi(s)), or Q(s, a)."""
        as_tensor = functools.partial(torch.as_tensor, dtype=torch.float32, device=self.device)
        return self._q_value(as_tensor(states), None if actions is None else as_tensor(actions)).cpu().numpy()

    def _open_outputs(self) -> None:
        args, resumed, run_dir = self.args, self.resumed, self.run_dir
        if resumed is None:
            data = self.data
            write_config(run_dir, {
                "algorithm": self.label,
                "script": self.script,
                "args": self.settings,
                "sources": {**self.sources, "env_id": self.env_source},
                "env_kwargs": self.env_kwargs,
                "dataset": None if data is None else {"source": data.source, "transitions": len(data)},
                "device": str(self.device),
            })  # fmt: skip
        else:
            continue_run(resumed, args.total_timesteps, self.device)
        from torch.utils.tensorboard import SummaryWriter

        # Resuming, TensorBoard drops what the run logged after its checkpoint (steps > the checkpoint's).
        self.writer = SummaryWriter(str(run_dir), purge_step=None if resumed is None else resumed.step + 1)
        if resumed is None:
            table = "\n".join(f"|{k}|{v}|" for k, v in self.settings.items())
            self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
        if args.track:
            import wandb

            wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                       config=self.settings, name=run_dir.name, save_code=True)  # fmt: skip
        if args.capture_video:
            self.eval_env = record_first_episodes(self.eval_env, run_dir / "videos", args.eval_episodes)
        self.eval_log = EvalLog(run_dir / "evaluations.csv", append=resumed is not None)

    def _restore(self, state: dict[str, Any]) -> np.ndarray | None:
        """The loop's state at the checkpoint: the episode in progress (replayed), the latest
        metrics, the evaluations so far, the clocks and every random stream."""
        loop, log, obs = state["loop"], state["log"], None
        if not self.args.offline:
            obs = self.env.load_state_dict(loop["episode"])
            self.env.episode_return, self.env.episode_length = loop["episode_return"], loop["episode_length"]
        self.metrics = loop["metrics"]
        self.trained_alpha = loop["trained_alpha"] if "trained_alpha" in loop else optional("older run directories",
            f"--resume {self.run_dir} of a checkpoint without trained_alpha").TRAINED_ALPHA_BEFORE  # fmt: skip
        if self.controller is not None:
            self.controller.load_state_dict(loop["alpha_controller"])
        if self.loop_state is not None:
            self.loop_state.load_state_dict(loop)
        self.evaluations, self.eval_time = log["evaluations"], log["eval_time_s"]
        self.start_time = time.time() - log["elapsed_s"]
        set_rng_state(state["rng"], self.rngs, self.device)
        self.start_step = state["step"]
        return obs

    def __enter__(self) -> Run:
        args = self.args
        print(self.header(), flush=True)
        if self.sqt and self.t_switch >= args.total_timesteps:
            print(f"warning: t_switch {self.t_switch:,} ({self.sources['t_switch']}) is not before --total-timesteps "
                  f"{args.total_timesteps:,}: SQT never acts in this run (give --t-switch to start it earlier)",
                  file=sys.stderr, flush=True)  # fmt: skip
        self.pbar = Progress(range(self.start_step, args.total_timesteps), desc=f"{self.label} {self.env_id}",
                             initial=self.start_step, total=args.total_timesteps, dynamic_ncols=True,
                             mininterval=1.0 if sys.stderr.isatty() else 30.0)  # fmt: skip
        if self.evaluations:  # resumed: the last evaluation stays in view
            self.pbar.set_postfix_str(f"eval {self.evaluations[-1]['return_mean']:.1f}", refresh=False)
        self.signals = StopSignals().install()  # SIGTERM, Ctrl-C: a checkpoint at the end of the step, then exit
        return self

    def header(self) -> str:
        """What the run is, printed at its start: the algorithm on what, the device, SQT's alpha and
        t_switch with their sources (and where SQT acts, its target's form), whether it compiles and
        why, where the outputs go (and on --resume, from which step)."""
        args, label = self.args, self.label
        what = self.env_id
        if self.data is not None:
            what = f"{self.data.source} ({len(self.data):,} transitions), evaluated on {self.env_id}"
        speed = [flag for flag in ("bf16", "cuda_graphs") if getattr(args, flag)]  # --compile: its own line
        lines = [f"{label} on {what}, {args.total_timesteps:,} {'gradient' if args.offline else 'environment'} steps"
                 f" on {self.device}" + "".join(f", --{flag.replace('_', '-')}" for flag in speed)]  # fmt: skip
        alpha = self.resolved["alpha"]
        if self.controller is not None:
            alpha_text = "auto (set online from the critic's measured bias, from 0)"
        else:
            alpha_text = f"{alpha:g} ({self.sources['alpha']})" + (": the base algorithm" if alpha == 0 else "")
        lines.append(f"  alpha {alpha_text}; t_switch {self.t_switch:,} ({self.sources['t_switch']})")
        if self.sqt:
            lines.append(f"  SQT target: {args.sqt_form} ({SQT_FORMS[args.sqt_form]})")
        lines.append(f"  --compile: {'on' if args.compile else 'off'} ({self.compile_reason})")
        if self.resumed is not None:
            lines.append(f"  resumed at step {self.start_step:,} from {self.run_dir / CHECKPOINT}")
        lines.append(f"  outputs: {self.run_dir}")
        return "\n".join(lines + [f"  {note}" for note in self.notes])

    def footer(self) -> str:
        """What the run did, printed at its end: the wall time (resumed: the whole run's and this
        process's), the last evaluation, the outputs."""
        now, args = time.time(), self.args
        done = f"done: step {args.total_timesteps:,} in {_duration(now - self.start_time)}"
        if self.resumed is not None:
            done += (f" over the whole run; this process ran {_duration(now - self.process_start)}, from step "
                     f"{self.start_step:,}")  # fmt: skip
        lines = [done]
        if self.evaluations:
            ev = self.evaluations[-1]
            episodes = f"{args.eval_episodes} episode{'s' * (args.eval_episodes != 1)}"
            text = (f"  last evaluation (step {ev['step']:,}): return {ev['return_mean']:.1f} +- "
                    f"{ev['return_std']:.1f} (mean of {episodes})")  # fmt: skip
            if ev["normalized_score"] is not None:
                text += f", D4RL score {ev['normalized_score']:.1f}"
            if ev["q_estimate"] is not None:
                text += (f", Q-bias {ev['q_estimate'] - ev['mc_return']:+.1f} (Q {ev['q_estimate']:.1f} vs the "
                         f"discounted MC return {ev['mc_return']:.1f} over {ev['bias_states']:,} states)")  # fmt: skip
            lines.append(text)
        files = ["evaluations.csv", "config.json", "TensorBoard events"]
        files += [name for name in (CHECKPOINT, "model.pt") if (self.run_dir / name).exists()]
        lines.append(f"  outputs in {self.run_dir}: {', '.join(files)} (tensorboard --logdir {self.run_dir})")
        return "\n".join(lines)

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: Any) -> None:
        """However the run ends: the signal handlers back, model.pt (unless it diverged), every
        output and environment closed."""
        self.signals.restore()
        self.pbar.close()
        if self.args.save_model and not isinstance(exc, Diverged):
            model = {name: v.state_dict() if isinstance(v, torch.nn.Module) else v for name, v in self.model.items()}
            torch.save({**self.agent.state_dict(), **model, "args": self.settings}, self.run_dir / "model.pt")
        if exc is None:
            print(self.footer(), flush=True)
        self.eval_log.close()
        self.writer.close()
        self.env.close()
        self.eval_env.close()
        if self.args.track:
            import wandb

            wandb.finish()

    def steps(self) -> Iterator[int]:
        """The steps still to run (`global_step`, from the checkpoint's on --resume) under the
        progress bar; a new run is first evaluated at step 0."""
        if self.resumed is None:
            self.evaluate(0)
        for global_step in self.pbar:
            if self.train_start is None and global_step >= self.learning_starts:
                self.train_start = (time.time(), self.eval_time)
                self.pbar.training_from(global_step)
            self.global_step = global_step
            yield global_step
        self.guard.check(self.args.total_timesteps)

    def record(self, obs: np.ndarray, action: np.ndarray, reward: float, entropy: float = 0.0) -> None:
        """A step of a training episode, its action the agent's (SAC: with its entropy term -ent_coef
        * log pi(a|s)): the signal of --alpha auto's controller, which keeps the steps from
        learning_starts on. Nothing without --alpha auto."""
        if self.controller is not None and self.global_step >= self.learning_starts:
            self.controller.record(obs, action, reward, entropy)

    def end_episode(self, terminated: bool) -> None:
        """The training episode ended with this step: its return and length to TensorBoard; with
        --alpha auto, the controller's update when one is due."""
        step = self.global_step + 1  # the count of steps done
        self.writer.add_scalar("charts/episodic_return", self.env.episode_return, step)
        self.writer.add_scalar("charts/episodic_length", self.env.episode_length, step)
        controller = self.controller
        if controller is None:
            return
        controller.end_episode(self.env.episode_length, terminated)
        if controller.due(step):
            for key, value in controller.update(step, self.q_value).items():
                self.writer.add_scalar(f"auto_alpha/{key}", value, step)

    def observe(self, metrics: dict[str, torch.Tensor]) -> None:
        """One update's metrics (detached tensors: no host sync here): summed by the divergence
        guard, the latest kept for the logs with the SQT coefficient the update used."""
        self.guard.observe(metrics)
        self.metrics.update(metrics)
        self.trained_alpha = self.agent.sqt_alpha.value

    @property
    def stopping(self) -> bool:
        """A SIGTERM or Ctrl-C came: the run stops at the end of this step (or with `interrupt`)."""
        return bool(self.signals.signum)

    def status(self, text: str) -> None:
        """A note in the progress bar, shown at once (e.g. a pause that is not a hang)."""
        self.pbar.set_postfix_str(text, refresh=True)

    def end_step(self, unfinished: bool = False) -> None:
        """What closes a step: the logs every LOG_EVERY steps, the evaluation every eval_freq steps
        and at the end, the stop when a signal came (with its checkpoint), and the checkpoint every
        checkpoint_freq steps and at the end. `unfinished`: a signal cut the step short (TD7's
        bursts): the stop at once, the step's end on resume, after what it still owed."""
        if unfinished:
            self.interrupt()
        args, step = self.args, self.global_step + 1  # the count of steps done
        if step % LOG_EVERY == 0:
            self.guard.check(step)
            self.writer.add_scalar("charts/SPS", step / (time.time() - self.start_time), step)
            if self.metrics:
                self.writer.add_scalar("charts/sqt_alpha", self.trained_alpha, step)
                for key, value in self.metrics.items():
                    self.writer.add_scalar(key, value.item(), step)
        if step % args.eval_freq == 0 or step == args.total_timesteps:
            self.evaluate(step)
        # The one per-step cost of checkpoints and signals: these comparisons.
        if self.signals.signum:
            self.interrupt()
        if step == self.next_checkpoint:
            self.save_checkpoint(step)
            self.next_checkpoint = next_checkpoint_step(step, args.checkpoint_freq, args.total_timesteps)

    def interrupt(self) -> None:
        """Stop for the signal that came, at the end of this step: its checkpoint (when checkpoints are
        on), then Interrupted. Inside a step (TD7's bursts) the checkpoint holds what the step still owes."""
        step = self.global_step + 1
        if self.args.checkpoint_freq:
            self.save_checkpoint(step)
        raise Interrupted(self.signals.signum, step, self.run_dir, self.script, self.args.checkpoint_freq > 0)

    def evaluate(self, step: int) -> None:
        """`common.evaluate` of the policy at `step`, into evaluations.csv, TensorBoard and the bar."""
        args = self.args
        self.guard.check(step)  # no evaluation of a diverged state
        t0 = time.time()
        score_env_id = self.env_id if args.offline else None  # D4RL scores are for offline runs
        ev = evaluate(self.eval_env, self.policy, self.q_value, args.seed + 100, args.eval_episodes, args.gamma,
                      score_env_id)  # fmt: skip
        self.eval_time += time.time() - t0
        self.eval_log.write(step, ev, time.time() - self.start_time, self.trained_alpha)
        self.evaluations.append({"step": step, **dataclasses.asdict(ev)})
        self.writer.add_scalar("charts/eval_return", ev.return_mean, step)
        if ev.q_estimate is not None:  # None: no state with a nearly complete return (`evaluate`)
            self.writer.add_scalar("charts/q_bias", ev.q_estimate - ev.mc_return, step)
        if ev.normalized_score is not None:
            self.writer.add_scalar("charts/normalized_score", ev.normalized_score, step)
        self.pbar.set_postfix_str(f"eval {ev.return_mean:.1f}", refresh=False)

    def save_checkpoint(self, step: int) -> None:
        """checkpoint.pt: everything the loop needs to go on from `step` exactly."""
        args = self.args
        self.guard.check(step, trained_state(self.agent))  # never a checkpoint of a diverged state
        online = not args.offline
        save_checkpoint(self.run_dir, self.script, step, self.settings, {
            "agent": self.agent.state_dict(),
            "buffer": None if self.buffer is None else self.buffer.state_dict(),
            "dataset": self.fingerprint,
            "loop": {"episode": self.env.state_dict() if online else None,
                     "episode_return": self.env.episode_return if online else 0.0,
                     "episode_length": self.env.episode_length if online else 0,
                     "metrics": self.metrics, "trained_alpha": self.trained_alpha,
                     **({} if self.loop_state is None else self.loop_state.state_dict()),
                     **({} if self.controller is None else {"alpha_controller": self.controller.state_dict()})},
            "rng": rng_state(self.rngs, self.device),
            "log": {"evaluations": self.evaluations, "elapsed_s": time.time() - self.start_time,
                    "eval_time_s": self.eval_time},
        })  # fmt: skip
        self.guard.checkpoint_step = step

    def result(self) -> dict[str, Any]:
        """The run's directory, evaluations, last metrics, resolved alpha and t_switch, and the
        training phase's steps per second (evaluations not counted; None without training)."""
        if self.finished:
            return finished_run(self.resumed)
        train_sps = None
        if self.train_start is not None:
            trained = self.args.total_timesteps - max(self.learning_starts, self.start_step)
            seconds = time.time() - self.train_start[0] - (self.eval_time - self.train_start[1])
            train_sps = trained / (seconds + 1e-9)
        return {"run_dir": self.run_dir, "evaluations": self.evaluations,
                "metrics": {key: value.item() for key, value in self.metrics.items()},
                "alpha": self.resolved["alpha"], "t_switch": self.t_switch, "train_sps": train_sps}  # fmt: skip


class Progress(tqdm):
    """The run's progress bar. From `training_from(step)` on, its rate and ETA are the training
    phase's, over all of it so far (TD7's: whole cycles of an episode and its training burst), not
    tqdm's smoothed rate, which the fast random-action steps before training would inflate."""

    train_from: tuple[int, float] | None = None

    def training_from(self, step: int) -> None:
        self.train_from = (step, self._time())

    @property
    def format_dict(self) -> dict[str, Any]:
        fields = super().format_dict
        if self.train_from is not None:
            step, since = self.train_from
            seconds = self._time() - since
            if self.n > step and seconds > 0:
                fields["rate"] = (self.n - step) / seconds
        return fields


def _duration(seconds: float) -> str:
    """`3h12m`, `4m05s`, `12.3s`."""
    if seconds < 60:
        return f"{seconds:.1f}s"
    minutes, secs = divmod(int(seconds), 60)
    return f"{minutes}m{secs:02d}s" if minutes < 60 else f"{minutes // 60}h{minutes % 60:02d}m"


def trained_state(agent: Any) -> dict[str, Any]:
    """What the divergence guard checks before a checkpoint: the agent's networks, optimizers and
    trained tensors (SAC's log entropy coefficient). Untrained tensors may be infinite on purpose
    (TD7's running target bounds start at -inf and +inf)."""
    state: dict[str, Any] = {}
    for name, value in vars(agent).items():
        if isinstance(value, torch.nn.Module | torch.optim.Optimizer):
            state[name] = value.state_dict()
        elif isinstance(value, torch.Tensor) and value.requires_grad:
            state[name] = value
    return state


# ---------------------------------------------------------------------------------------------
# Run directory and outputs
# ---------------------------------------------------------------------------------------------
EVAL_COLUMNS = [
    "step", "return_mean", "return_std", "normalized_score", "q_estimate", "mc_return", "wall_time_s",
    "bias_states",  # states behind q_estimate / mc_return (see `evaluate`); last, so old readers keep working
    "alpha",  # SQT's alpha of the latest update (--alpha auto: the controller's); after bias_states likewise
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

    return {"python": platform.python_version(), "torch": torch.__version__, "gymnasium": gym.__version__,
            "mujoco": mujoco.__version__, "numpy": np.__version__}  # fmt: skip


def write_config(run_dir: Path, config: dict[str, Any]) -> None:
    with atomic_open(run_dir / "config.json", "w") as f:
        json.dump({**config, "versions": versions()}, f, indent=2, default=str)


class EvalLog:
    """evaluations.csv, one row per evaluation, flushed as it is written so an interrupted run
    keeps every evaluation it made."""

    def __init__(self, path: Path, append: bool = False):
        self.file = open(path, "a" if append else "w", newline="")  # append: a resumed run goes on
        self.writer = csv.writer(self.file)
        if not append:
            self.writer.writerow(EVAL_COLUMNS)
        self.file.flush()

    def write(self, step: int, ev: Evaluation, wall_time_s: float, alpha: float) -> None:
        def cell(value: float | None) -> str:
            return "" if value is None else f"{value:.4f}"

        self.writer.writerow([step, cell(ev.return_mean), cell(ev.return_std), cell(ev.normalized_score),
                              cell(ev.q_estimate), cell(ev.mc_return), f"{wall_time_s:.2f}", ev.bias_states,
                              f"{alpha:.6g}"])  # fmt: skip
        self.file.flush()

    def close(self) -> None:
        self.file.close()


# ---------------------------------------------------------------------------------------------
# Checkpoints and --resume (docs/long-runs.md)
# ---------------------------------------------------------------------------------------------
CHECKPOINT = "checkpoint.pt"
CHECKPOINT_FORMAT = "sqt checkpoint"
CHECKPOINT_VERSION = 1


@contextlib.contextmanager
def atomic_open(path: Path, mode: str = "wb") -> Iterator[Any]:
    """A file that replaces `path` only once written whole: a temporary file beside it, fsync'd,
    renamed over `path` (atomic on POSIX), then the directory fsync'd so the rename itself
    survives a crash. A kill at any moment leaves the previous `path` intact."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def filled(x: torch.Tensor, n: int) -> torch.Tensor:
    """The first `n` rows of a buffer tensor, as a tensor that torch.save writes alone: a view
    would write its whole storage (the empty part of the buffer too). No copy when full on CPU."""
    return x if n == len(x) and x.device.type == "cpu" else x[:n].to("cpu", copy=True)


def rng_state(generators: dict[str, np.random.Generator], device: torch.device) -> dict[str, Any]:
    """Every random stream a run draws from besides its environment's: python's, numpy's global
    one, the script's numpy `generators`, torch's CPU generator and, on CUDA, the training device's
    (only it: a run resumed with fewer GPUs visible, as a sweep's one per run, restores the same)."""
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
        saved = state["cuda"][0] if len(state["cuda"]) == 1 else optional("older run directories",
            "a checkpoint with every GPU's CUDA random state").cuda_rng_state(state["cuda"], device)  # fmt: skip
        torch.cuda.set_rng_state(saved, device)
    for name, g in generators.items():
        g.bit_generator.state = state["generators"][name]


def next_checkpoint_step(step: int, checkpoint_freq: int, total_timesteps: int) -> int:
    """The step of the next checkpoint after `step`: every checkpoint_freq steps and at the end
    (so a finished run can be extended); -1 (never) when checkpoints are off."""
    if checkpoint_freq == 0:
        return -1
    return min((step // checkpoint_freq + 1) * checkpoint_freq, total_timesteps)


def save_checkpoint(run_dir: Path, script: str, step: int, args: dict[str, Any], state: dict[str, Any]) -> None:
    """checkpoint.pt: `state` (what the script needs to continue) in an envelope naming the format,
    the script and the run's settings, so that --resume can tell a foreign file. Atomic."""
    with atomic_open(run_dir / CHECKPOINT) as f:
        torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "script": script, "step": step,
                    "args": args, **state}, f)  # fmt: skip


def dataset_fingerprint(data: OfflineDataset) -> str:
    """A hash of an offline dataset's arrays: a resumed run must train on the same data."""
    h = hashlib.blake2b(digest_size=16)
    for x in (data.observations, data.actions, data.rewards, data.next_observations, data.terminals):
        h.update(np.ascontiguousarray(x).view(np.uint8))
    return h.hexdigest()


def _reason(err: BaseException) -> str:
    """An exception's first sentence, for a one-line error (torch's load errors run to paragraphs)."""
    text = (str(err).strip().splitlines() or [""])[0].split(". ")[0]
    return text[:150] or type(err).__name__


def _flag_value(argv: Sequence[str], name: str) -> str | None:
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(name + "="):
            return arg[len(name) + 1 :]
    return None



def read_run_config(run_dir: str | Path, script: str) -> dict[str, Any]:
    """config.json of the run in `run_dir`, made by `script`; a setting it lacks that is in
    SETTINGS_BEFORE (older run directories) has the value the run had."""
    path = Path(run_dir) / "config.json"
    if not Path(run_dir).is_dir():
        raise ConfigError(f"--resume {run_dir}: no such directory")
    try:
        config = json.loads(path.read_text())
        config["script"]  # noqa: B018 -- it must be there
        older = optional("older run directories")
        config["args"] = {**(older.SETTINGS_BEFORE if older else {}), **config["args"]}
    except FileNotFoundError:
        raise ConfigError(f"--resume {run_dir}: no config.json there, not a run directory") from None
    except (ValueError, KeyError, TypeError):
        raise ConfigError(f"--resume {run_dir}: config.json is not a run's config") from None
    if config["script"] != script:
        raise ConfigError(f"--resume {run_dir}: the run was made by {config['script']}, not {script}")
    return config


def resume_args(args_cls: type, run_dir: str | Path, script: str, **changes: Any) -> Any:
    """The settings of the run in `run_dir` (its config.json) as an `args_cls`, with `changes`
    (only total_timesteps may change) and resume=run_dir: what `train` takes to continue it.
    Settings newer than the run take the value it had (SETTINGS_BEFORE), else their defaults."""
    stored = read_run_config(run_dir, script)["args"]
    names = {f.name for f in dataclasses.fields(args_cls)}
    unknown = sorted(set(stored) - names)
    if unknown:
        raise ConfigError(f"--resume {run_dir}: config.json has settings this {script} does not know: {unknown}")
    return args_cls(**{**stored, **changes, "resume": str(run_dir)})


def resume_default(args_cls: type, argv: Sequence[str], script: str) -> Any:
    """tyro's `default`: with `--resume DIR` in argv the run's settings, so that the flags then given
    are exactly those that change them; else `args_cls()`."""
    run_dir = _flag_value(argv, "--resume")
    return args_cls() if run_dir is None else resume_args(args_cls, run_dir, script)


@dataclass
class Resumed:
    """A checked --resume: the run's directory, config and checkpoint, and what is to be kept of
    its evaluations.csv."""

    run_dir: Path
    config: dict[str, Any]
    state: dict[str, Any]
    eval_lines: list[str]
    dropped_rows: int
    upgraded_csv: bool = False  # evaluations.csv is rewritten with the alpha column

    @property
    def step(self) -> int:
        return self.state["step"]


def open_resume(args: Any, script: str) -> Resumed:
    """Everything --resume reads, checked before anything is changed: the run's config.json, the
    flags given with --resume against it, its checkpoint.pt (readable, an sqt checkpoint, of this
    script and this run) and its evaluations.csv. Any problem is a ConfigError."""
    run_dir = Path(args.resume)
    config = read_run_config(run_dir, script)
    stored = config["args"]
    newer = [f.name for f in dataclasses.fields(args) if f.name not in stored]  # settings added since the run
    if newer:  # a run of an older version
        optional("older run directories", f"--resume {run_dir} of a run without the setting {newer[0]}")
    for f in dataclasses.fields(args):
        value, before = getattr(args, f.name), stored.get(f.name, f.default)
        if f.name == "resume" or value == before:
            continue
        if f.name == "compile" and value is None:  # the default: what the run started with
            continue
        if f.name == "run_dir" and value is not None and Path(value).resolve() == run_dir.resolve():
            continue
        if f.name == "total_timesteps" and value > before:
            continue  # extending the run
        if f.name == "total_timesteps":
            raise ConfigError(f"--total-timesteps {value}: with --resume it can only be raised (the run's is {before})")
        raise ConfigError(f"{flag(f.name)} {value} contradicts the run's {f.name} = {before} (config.json of "
                          f"{run_dir}); only --total-timesteps can change with --resume")  # fmt: skip

    path = run_dir / CHECKPOINT
    if not path.is_file():
        raise ConfigError(f"--resume {run_dir}: no {CHECKPOINT} there (run with --checkpoint-freq > 0 to write one)")
    try:
        # weights_only: a checkpoint holds only tensors and plain values, so loading runs no code;
        # mmap: the buffer is read into place from the file, not copied into memory first.
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as err:  # a truncated zip, a pickle of other objects, any other file
        raise ConfigError(f"--resume {run_dir}: {CHECKPOINT} is not a readable checkpoint ({_reason(err)})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"--resume {run_dir}: {CHECKPOINT} is not an sqt checkpoint")
    if state.get("version") != CHECKPOINT_VERSION:
        raise ConfigError(f"--resume {run_dir}: {CHECKPOINT} has format version {state.get('version')}, "
                          f"this script reads {CHECKPOINT_VERSION}")  # fmt: skip
    if state["script"] != script:
        raise ConfigError(f"--resume {run_dir}: {CHECKPOINT} was written by {state['script']}, not {script}")
    # Only the buffer stays mapped from the file, until copied into place; the rest is cloned, so
    # that nothing keeps the old file mapped (and on disk) once the run writes its next checkpoint.
    state = {key: value if key == "buffer" else copy.deepcopy(value) for key, value in state.items()}
    for name, value in state["args"].items():
        if name not in ("total_timesteps", "resume", "run_dir") and stored.get(name) != value:  # a run may move
            raise ConfigError(f"--resume {run_dir}: {CHECKPOINT} is of another run ({name} = {value}, "
                              f"config.json says {stored.get(name)})")  # fmt: skip

    return Resumed(run_dir, config, state, *_kept_eval_rows(run_dir, state))


def _kept_eval_rows(run_dir: Path, state: dict[str, Any]) -> tuple[list[str], int, bool]:
    """evaluations.csv on --resume: the rows up to the checkpoint's step stay (with the header),
    those written after it go; returns the kept lines, the number dropped, and whether the file
    gains the alpha column (a run from before it)."""
    try:
        lines = (run_dir / "evaluations.csv").read_text().splitlines(keepends=True)
    except FileNotFoundError:
        raise ConfigError(f"--resume {run_dir}: evaluations.csv is missing") from None
    header = next(csv.reader(lines[:1]), None)
    older = optional("older run directories")
    upgrade = older is not None and header == older.EVAL_COLUMNS_BEFORE_ALPHA
    if header != EVAL_COLUMNS and not upgrade:
        raise ConfigError(f"--resume {run_dir}: evaluations.csv has columns {header}, this script's are {EVAL_COLUMNS}")
    if lines[-1:] and not lines[-1].endswith("\n"):
        lines = lines[:-1]  # a row cut off by the kill: written after the checkpoint
    if upgrade:
        lines = older.with_alpha_column(lines)
    try:
        rows = [(int(line.split(",", 1)[0]), line) for line in lines[1:]]
    except ValueError:
        raise ConfigError(f"--resume {run_dir}: evaluations.csv has a row whose step is not a number") from None
    kept = [line for step, line in rows if step <= state["step"]]
    steps = [step for step, _ in rows if step <= state["step"]]
    expected = [e["step"] for e in state["log"]["evaluations"]]
    if steps != expected:
        raise ConfigError(f"--resume {run_dir}: evaluations.csv has rows at steps {steps[-3:]}..., "
                          f"{CHECKPOINT} expects {expected[-3:]}...")  # fmt: skip
    return lines[:1] + kept, len(lines) - 1 - len(kept), upgrade


def continue_run(resumed: Resumed, total_timesteps: int, device: torch.device) -> None:
    """What --resume changes, once every check has passed: evaluations.csv drops the rows written
    after the checkpoint (they are written again), and a raised --total-timesteps goes into
    config.json with a record of the extension (a run is finished when evaluations.csv's last
    row is at config.json's total_timesteps; tools/ rely on that)."""
    if str(device) != resumed.config.get("device", str(device)):
        print(f"warning: the run trained on {resumed.config['device']} and goes on on {device}: it continues "
              "from the same state, but not bit for bit as it would have there", file=sys.stderr)  # fmt: skip
    if resumed.dropped_rows or resumed.upgraded_csv:
        with atomic_open(resumed.run_dir / "evaluations.csv", "w") as f:
            f.writelines(resumed.eval_lines)
    before = resumed.config["args"]["total_timesteps"]
    if total_timesteps != before:
        config = resumed.config
        config["args"]["total_timesteps"] = total_timesteps
        config.setdefault("extensions", []).append(
            {"from_total_timesteps": before, "to_total_timesteps": total_timesteps, "at_step": resumed.step,
             "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        )  # fmt: skip
        with atomic_open(resumed.run_dir / "config.json", "w") as f:
            json.dump(config, f, indent=2, default=str)


def finished_run(resumed: Resumed) -> dict[str, Any]:
    """--resume of a finished run without a larger --total-timesteps: nothing to do, nothing changed."""
    print(f"{resumed.run_dir} is finished (step {resumed.step}); raise --total-timesteps to extend it",
          file=sys.stderr)  # fmt: skip
    args = resumed.config["args"]
    return {"run_dir": resumed.run_dir, "evaluations": resumed.state["log"]["evaluations"],
            "metrics": {key: value.item() for key, value in resumed.state["loop"]["metrics"].items()},
            "alpha": args["alpha"], "t_switch": args["t_switch"], "train_sps": None}  # fmt: skip


@contextlib.contextmanager
def loading_checkpoint(resumed: Resumed, dataset: str | None) -> Iterator[None]:
    """Loading a checkpoint into the agent, `dataset` the fingerprint of the offline data (None
    online): a mismatch is the one-line error, not a traceback."""
    if resumed.state["dataset"] != dataset:
        raise ConfigError(f"--resume {resumed.run_dir}: the dataset is not the one the run trained on")
    try:
        yield
    except (KeyError, RuntimeError, ValueError, IndexError) as err:
        raise ConfigError(f"--resume {resumed.run_dir}: {CHECKPOINT} does not fit this run ({_reason(err)})") from None


# ---------------------------------------------------------------------------------------------
# Signals and the stop on divergence
# ---------------------------------------------------------------------------------------------
class Interrupted(Exception):
    """SIGTERM or SIGINT arrived: the run stopped at the end of a step, after writing its
    checkpoint (when checkpoints are on). The scripts exit with 128 + signum: 143, 130."""

    def __init__(self, signum: int, step: int, run_dir: Path, script: str, checkpointed: bool):
        self.signum = signum
        name = signal.Signals(signum).name
        if checkpointed:
            text = (f"interrupted by {name} at step {step}: checkpoint written; continue with "
                    f"`python {script} --resume {run_dir}`")  # fmt: skip
        else:
            text = f"interrupted by {name} at step {step} (--checkpoint-freq 0: no checkpoint); the outputs are kept"
        super().__init__(text)


class Diverged(Exception):
    """A loss, a target or a parameter became NaN or inf. The scripts exit 3."""


class StopSignals:
    """SIGTERM (a cluster's preemption) and SIGINT (Ctrl-C) only record the signal: the loop looks
    at `signum` once per step, at its end, where the state is whole, and stops there with a
    checkpoint. A second Ctrl-C stops at once, without one. Outside the main thread (signals
    cannot be caught there) it does nothing."""

    def __init__(self) -> None:
        self.signum = 0
        self.previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum

    def install(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def restore(self) -> None:
        """The handlers from before `install`."""
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        self.previous = {}


def _nonfinite(tree: Any, prefix: str = "") -> list[tuple[str, torch.Tensor]]:
    """(name, is-finite flag) of every floating tensor in nested dicts and lists."""
    if isinstance(tree, torch.Tensor):
        return [(prefix, torch.isfinite(tree).all())] if tree.is_floating_point() else []
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list | tuple) else ()
    return [pair for key, value in items for pair in _nonfinite(value, f"{prefix}.{key}" if prefix else str(key))]


class DivergenceGuard:
    """The stop on NaN or inf. `observe` adds, on the device, each metric an update returned into a
    float64 running sum (NaN and inf carry through a sum; finite float32 values cannot overflow it):
    two tensor ops, no host sync (docs/long-runs.md). `check` reads the sums where the scripts sync
    anyway: every LOG_EVERY steps, before each evaluation and before each checkpoint (there with every
    parameter and optimizer state too), so a NaN never reaches an evaluation or a checkpoint."""

    def __init__(self, step: int, checkpoint_step: int | None):
        self.sums: dict[tuple[str, ...], torch.Tensor] = {}
        self.checked_step = step
        self.checkpoint_step = checkpoint_step

    def observe(self, metrics: dict[str, torch.Tensor]) -> None:
        keys = tuple(metrics)
        values = torch.stack(tuple(metrics.values()))
        total = self.sums.get(keys)
        if total is None:
            self.sums[keys] = values.double()
        else:
            total.add_(values)

    def check(self, step: int, tensors: Any = None) -> None:
        """Raise Diverged naming what went non-finite since the last check."""
        bad = [key for keys, total in self.sums.items()
               for key, ok in zip(keys, total.isfinite().tolist(), strict=True) if not ok]  # fmt: skip
        if tensors is not None:
            named = _nonfinite(tensors)
            if named and not torch.stack([ok for _, ok in named]).all():
                bad += [name for name, ok in named if not ok]
        if bad:
            bad = list(dict.fromkeys(bad))  # a metric can be in several key sets (TD3's actor step)
            names = ", ".join(bad[:4]) + (f" and {len(bad) - 4} more" if len(bad) > 4 else "")
            kept = "no checkpoint" if self.checkpoint_step is None else f"the checkpoint of step {self.checkpoint_step}"
            raise Diverged(f"{names} became NaN or inf between steps {self.checked_step + 1} and {step}; "
                           f"stopped at step {step}, keeping {kept} and every output written so far")  # fmt: skip
        self.checked_step = step


# ---------------------------------------------------------------------------------------------
# Speed every run goes through: each optimizer step (`Step`, `minimize`), the host transfers of an environment
# step; the speed flags wrap around them, in their section at the end (LeanRL's rule: speed wraps, never forks)
# ---------------------------------------------------------------------------------------------
@contextlib.contextmanager
def denormals_flushed() -> Iterator[None]:
    """Flush denormal floats to zero inside, gradual underflow (the IEEE default) again after.

    Adam's first moment of a weight behind a dead ReLU unit decays through float32's denormal range,
    where x86 CPUs take microcode assists on every operation (a long TD7 run's actor step was several
    times slower: docs/speed.md); flushed, it moves its weight by less than lr * 1.2e-38 / eps = 4e-34
    per update. The flag is the CPU thread's floating-point mode: left on, it would change every float
    of the process, MuJoCo's too (`5e-324 > 0` reads False), so `Step` enters it around each optimizer
    step only (the calling thread does all of a step at the default --torch-threads 1)."""
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def expected_updates(total_timesteps: int, learning_starts: int, updates_per_step: int = 1) -> int:
    """The critic updates a run will make: `updates_per_step` (MaxMin's and REDQ's utd_ratio; TD3
    and TD7 make one, TD7 in bursts at episode ends) on every step from `learning_starts` (0
    offline, where a step is a gradient step) to `total_timesteps`."""
    return max(0, total_timesteps - learning_starts) * updates_per_step


def choose_compile(asked: bool | None, updates: int, missing: str | None) -> tuple[bool, str]:
    """Whether a run compiles its steps, and why, in a few words. `asked`: --compile (True),
    --no-compile (False), or None: the default, on where the run makes `COMPILE_FROM_UPDATES`
    critic updates or more and the toolchain is there (`missing`: what of it is not, or None)."""
    if asked is not None:
        return asked, "--compile" if asked else "--no-compile"
    if missing is not None:
        return False, missing
    if updates < COMPILE_FROM_UPDATES:
        return False, f"{updates:,} critic updates, fewer than the {COMPILE_FROM_UPDATES:,} from which compiling pays"
    return True, f"{updates:,} critic updates; compiling takes up to a minute at the first ones"


def float32_layer(layer: torch.nn.Module, x: torch.Tensor, *args: Any) -> torch.Tensor:
    """`layer(x, *args)`, in float32 also inside --bf16's autocast (which `Step` enters): the output
    layers (Q values, actions, the policy's mean and log-std) are a sliver of the FLOPs and need
    more than bfloat16's 8 significant bits."""
    if not torch.is_autocast_enabled(x.device.type):
        return layer(x, *args)
    with torch.autocast(x.device.type, enabled=False):
        return layer(x.float(), *args)


AdamState = tuple[list[list[torch.Tensor]], dict[str, Any]]

def minimize(loss: torch.Tensor, optimizer: torch.optim.Adam | AdamState) -> None:
    """One Adam step on `loss` for the optimizer's parameters only (no other tensor's gradients are
    computed: what freezing the rest would give), inside a Step's function: eager, the torch optimizer's
    fused Adam; compiled, torch.autograd.grad and adam_step on its adam_state, inside the graph
    (torch.compile breaks a graph at Optimizer.step, fused Adam, zero_grad and requires_grad_)."""
    if torch.is_autocast_enabled(loss.device.type):  # --bf16: the gradients in their forwards' dtypes
        with torch.autocast(loss.device.type, enabled=False):
            return minimize(loss, optimizer)
    if isinstance(optimizer, torch.optim.Optimizer):
        optimizer.zero_grad()
        loss.backward(inputs=optimizer.param_groups[0]["params"])
        optimizer.step()
    else:
        optional("speed flags", "--compile").adam_step(torch.autograd.grad(loss, optimizer[0][0]), optimizer)


class Step:
    """One optimizer step of an agent, written once as `fn(*inputs, *optimizers)` (the loss, then
    `minimize` per optimizer, then e.g. the Polyak update), and what the speed flags wrap around it:
    each call flushes denormals (`denormals_flushed`), and with --bf16 runs in autocast to bfloat16
    (`float32_layer`s and `minimize`'s gradients excepted; a step's forwards come before its Adam
    steps, so autocast's cached bfloat16 weights are never stale). Eager (`args.compile` False, or None
    as in an agent built outside a Run), `fn` runs as written; --compile: `compile_for`, `call_compiled`.
    `static`: the persistent tensors it updates in place besides the optimizers' (a DeviceScalar's, TD7's
    running target bounds), for --cuda-graphs."""

    def __init__(self, fn: Callable[..., Any], optimizers: Sequence[torch.optim.Adam], args: Any,
                 static: Sequence[torch.Tensor] = ()):  # fmt: skip
        self.fn, self.optimizers, self.cuda_graphs = fn, list(optimizers), args.cuda_graphs
        self.compiled, self.checked, self.speed = None, not args.cuda_graphs, None
        device = self.optimizers[0].param_groups[0]["params"][0].device
        self.autocast = torch.autocast(device.type, torch.bfloat16) if args.bf16 else contextlib.nullcontext()
        if args.compile:  # the speed section looked up once here, not at every call
            self.speed = optional("speed flags", "--compile")
            self.speed.compile_for(self, device, static)

    def __call__(self, *inputs: Any) -> Any:
        with denormals_flushed(), self.autocast:
            if self.compiled is None:
                return self.fn(*inputs, *self.optimizers)
            return self.speed.call_compiled(self, inputs)


class HostTransfers:
    """The copies between the host and the training device that an environment step needs: the
    observation and the transition to the device, the action back. On CUDA through pinned memory
    without waiting, but for the action, the step's one host sync (the environment needs it anyway;
    the update queued before runs on meanwhile); on a CPU the plain conversions (the same values)."""

    SLOTS = 2  # pinned buffers per shape, used in turn: one is written again only once its copy is done

    def __init__(self, device: torch.device | str):
        self.device = torch.device(device)
        self.cuda = self.device.type == "cuda"
        self.slots: dict[tuple[str, tuple[int, ...]], list[tuple[torch.Tensor, Any]]] = {}
        self.turns: dict[tuple[str, tuple[int, ...]], int] = {}

    def _slot(self, kind: str, shape: tuple[int, ...]) -> tuple[torch.Tensor, Any]:
        key = (kind, shape)
        if key not in self.slots:
            self.slots[key] = [(torch.empty(shape, pin_memory=True), torch.cuda.Event()) for _ in range(self.SLOTS)]
            self.turns[key] = 0
        self.turns[key] = (self.turns[key] + 1) % self.SLOTS
        return self.slots[key][self.turns[key]]

    def to_device(self, array: np.ndarray | Sequence[float]) -> torch.Tensor:
        """`array` as float32 on the training device (on CUDA: not waited for)."""
        if not self.cuda:
            return torch.as_tensor(array, dtype=torch.float32)
        array = np.asarray(array)
        pinned, event = self._slot("in", array.shape)
        event.synchronize()  # the copy from this buffer, SLOTS calls ago: done long since
        pinned.numpy()[...] = array  # float64 to float32 in numpy: rounded to nearest, as torch rounds
        out = pinned.to(self.device, non_blocking=True)
        event.record()
        return out

    def to_host(self, tensor: torch.Tensor) -> np.ndarray:
        """`tensor` on the host: on CUDA the step's one wait."""
        if not self.cuda:
            return tensor.numpy()
        pinned, event = self._slot("out", tuple(tensor.shape))
        pinned.copy_(tensor, non_blocking=True)
        event.record()
        event.synchronize()
        return pinned.numpy().copy()


class DeviceScalar:
    """A float the steps read from a persistent 0-dim tensor on the training device, set with fill_
    outside the graph when it changes: a compiled step is not recompiled when it moves (SQT's alpha
    at t_switch, every step of a ramp, --alpha auto's updates), and under CUDA graphs nothing runs
    outside the graph for it (a Python float becomes a CPU tensor copied to the device per call)."""

    def __init__(self, device: torch.device | str):
        self.tensor, self.value = torch.zeros((), device=device), 0.0

    def set(self, value: float) -> torch.Tensor:
        if value != self.value:
            self.tensor.fill_(value)
            self.value = value
        return self.tensor


# ---------------------------------------------------------------------------------------------
# The command line
# ---------------------------------------------------------------------------------------------
def check_numbers(args_cls: type, argv: Sequence[str]) -> None:
    """A value that is no number where a flag takes one, or none of the words a flag takes, is the
    one-line error (tyro's own message is a box of several lines): `--alpha 0.1x`,
    `--total-timesteps 1e6` (an integer flag), `--sqt-form foo`."""
    for name, hint in typing.get_type_hints(args_cls).items():
        union = typing.get_origin(hint) in (typing.Union, types.UnionType)  # `float | Literal[...]` is a typing.Union
        kinds = set(typing.get_args(hint)) if union else {hint}
        numbers = kinds & {int, float}
        value = _flag_value(argv, flag(name))
        words = [str(w) for kind in kinds if typing.get_origin(kind) is typing.Literal for w in typing.get_args(kind)]
        if not (numbers or words) or value is None:
            continue
        words += ["None"] if type(None) in kinds else []
        if value in words or (numbers and _is_number(value, integer=numbers == {int})):
            continue
        choices = (["an integer" if numbers == {int} else "a number"] if numbers else []) + words
        said = choices[0] if len(choices) == 1 else ", ".join(choices[:-1]) + " or " + choices[-1]
        raise ConfigError(f"{flag(name)} takes {said}, got {value!r}")


def _is_number(text: str, integer: bool) -> bool:
    try:
        int(text) if integer else float(text)
    except ValueError:
        return False
    return True


HELP_MARK = re.compile(r"#\s*---\s*(.+?)\s*---$")  # `# --- label: description ---` over a block of Args fields
HELP_LABEL = re.compile(r"(?P<label>[^(:]+?)(?:: (?P<colon>.+)| \((?P<paren>.+)\))?")
# --help's boxes in this order; any other label (the algorithm's) comes between auto alpha's and offline's.
HELP_ORDER = {"SQT": 0, "auto alpha": 1, "offline": 3, "run": 4}


@dataclass
class HelpGroup:
    """One box of --help: `label` (its title, "SQT", "TD3", ...), `description` (its first line) and
    the Args fields it holds, in their declaration order."""

    label: str
    description: str
    names: list[str]


def _declared_fields(cls: type) -> dict[str, tuple[str | None, str | None]]:
    """The fields `cls` itself declares: name -> (the `# --- ... ---` text above it, its docstring)."""
    lines, _ = inspect.getsourcelines(cls)
    body = ast.parse(textwrap.dedent("".join(lines))).body[0].body
    marks = [(i + 1, m.group(1)) for i, line in enumerate(lines) if (m := HELP_MARK.match(line.strip()))]
    fields = {}
    for node, after in zip(body, [*body[1:], None], strict=True):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            mark = next((text for line, text in reversed(marks) if line < node.lineno), None)
            doc = after.value.value if isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) else None
            fields[node.target.id] = (mark, doc if isinstance(doc, str) else None)
    return fields


def help_groups(args_cls: type) -> tuple[list[HelpGroup], dict[str, str]]:
    """--help's boxes of a script's Args, and each field's help text (its docstring on one line: the
    terminal's width wraps it). A `# --- label: description ---` (or `# --- label (description) ---`)
    line in the class starts a block of fields; a field stays in the block of the class that first
    declares it (a script's own default of exp_name is still a run flag). The boxes come in
    HELP_ORDER: SQT's first, then --alpha auto's, the algorithm's, offline's, the run's."""
    marks: dict[str, str] = {}
    docs: dict[str, str] = {}
    for cls in reversed(args_cls.__mro__):
        if not dataclasses.is_dataclass(cls):
            continue
        for name, (mark, doc) in _declared_fields(cls).items():
            marks.setdefault(name, mark or "other")
            if doc:
                docs[name] = " ".join(doc.split())
    groups: dict[str, HelpGroup] = {}
    for f in dataclasses.fields(args_cls):
        match = HELP_LABEL.fullmatch(marks[f.name])
        label = match.group("label")
        if label not in groups:
            groups[label] = HelpGroup(label, match.group("colon") or match.group("paren") or "", [])
        groups[label].names.append(f.name)
    return sorted(groups.values(), key=lambda g: HELP_ORDER.get(g.label, 2)), docs


def parse_args(args_cls: type, argv: Sequence[str], default: Any) -> Any:
    """`args_cls` from the command line, `default` giving each flag's default. The flags keep their
    names and Args stays flat (`args.alpha`, config.json's keys); only --help is grouped: tyro parses
    a view of Args with one nested dataclass per help_groups box, whose prefix it omits (`--alpha`,
    not `--sqt.alpha`), and the result is flattened back. Without the class's source (help_groups
    reads its blocks there, as tyro reads docstrings) it is tyro on Args itself, in one box."""
    import tyro

    try:
        groups, docs = help_groups(args_cls)
    except (OSError, TypeError):  # no source to read
        return tyro.cli(args_cls, args=list(argv), default=default)
    hints = typing.get_type_hints(args_cls, include_extras=True)
    boxes = []
    for i, group in enumerate(groups):
        fields = [(name, typing.Annotated[hints[name], tyro.conf.arg(help=docs.get(name))],
                   dataclasses.field(default=getattr(default, name))) for name in group.names]  # fmt: skip
        box = dataclasses.make_dataclass(f"Box{i}", fields)
        box.__doc__ = ""  # not make_dataclass's signature
        named = tyro.conf.arg(name=group.label, help=group.description)
        boxes.append((f"box{i}", typing.Annotated[box, tyro.conf.OmitArgPrefixes, named],
                      dataclasses.field(default_factory=box)))  # fmt: skip
    view = dataclasses.make_dataclass(args_cls.__name__, boxes)
    view.__doc__ = ""
    parsed = tyro.cli(view, args=list(argv))
    return args_cls(**{name: getattr(getattr(parsed, f"box{i}"), name)
                       for i, group in enumerate(groups) for name in group.names})  # fmt: skip


def main(train: Callable[[Any], dict[str, Any]], args_cls: type, script: str, argv: Sequence[str] | None) -> None:
    """A script's `main`: its Args from the command line (with --resume, the run's settings as the
    defaults, so that a flag given is a change), then `train`. Each way a run ends early is one line
    on stderr and an exit code: 2 bad input, 3 diverged, 128 + the signal's number when stopped."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        check_numbers(args_cls, argv)
    except ConfigError as err:
        fail(err)
    # Until the run takes over SIGTERM (stopping at the end of a step, with a checkpoint), a kill
    # unwinds like Ctrl-C.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        train(parse_args(args_cls, argv, resume_default(args_cls, argv, script)))
    except ConfigError as err:
        fail(err)
    except Interrupted as stop:
        print(stop, file=sys.stderr)
        raise SystemExit(128 + stop.signum) from None
    except Diverged as err:
        print(f"diverged: {err}", file=sys.stderr)
        raise SystemExit(3) from None
    except KeyboardInterrupt:
        print("interrupted: the outputs written so far are kept", file=sys.stderr)
        raise SystemExit(130) from None


# === optional: speed flags (--compile, --cuda-graphs, --bf16) ===
# Their checks of this machine, each step compiled whole with Adam written out, its CUDA-graph replays
# (docs/speed.md). Deleted with everything below it: every run is eager (its header: `--compile: off (this
# copy of common.py has no speed flags section)`), and --compile, --cuda-graphs, --bf16 or --resume of a
# run that compiled is the one-line error (exit 2) naming this section. (--help still tells --compile's
# default as this file has it: edit RunArgs' compile hint too, if the copy's users read it.)
import logging  # noqa: E402 -- (these three: this section's alone)
import shutil  # noqa: E402
import sysconfig  # noqa: E402

# --compile: a step's compiled variants (dynamo's cache entries, shared by the process's agents) are 2-3
# per configuration, 1 more at the first change of the batch size or a float hyperparameter. Past dynamo's
# default limit of 8 (a sweep building several configurations in one process) the step would run eagerly,
# unannounced; 64 holds ~20-60 configurations, and fullgraph makes passing it an error (docs/speed.md).
RECOMPILE_LIMIT = 64


FORCE_BF16 = "SQT_FORCE_BF16"  # set to 1: --bf16 on a CPU without native bfloat16 matmuls, slow as it is


def compile_toolchain_missing(on_gpu: bool) -> tuple[str, str] | None:
    """What --compile needs of this machine and it lacks, or None: (the reason in a few words, for the
    header of a run whose default stays eager; the error, where --compile was asked for). On the CPU a
    C++ compiler for inductor's kernels, on a GPU a C compiler for Triton's launchers; Python's headers."""
    if on_gpu:
        cc = os.environ.get("CC") or next((c for c in ("cc", "gcc", "clang") if shutil.which(c)), None)
        if cc is None or shutil.which(cc) is None:
            return (f"no C compiler for Triton: {cc or 'cc, gcc, clang'} not found; or set CC",
                    f"--compile on a GPU needs a C compiler for Triton: {cc or 'cc, gcc, clang'} not found "
                    "(or set CC)")  # fmt: skip
    else:
        cxx = os.environ.get("CXX", "clang++" if sys.platform == "darwin" else "g++")  # what inductor calls
        if shutil.which(cxx) is None:
            return (f"no C++ compiler: {cxx} not found; or set CXX",
                    f"--compile on the CPU needs a C++ compiler: {cxx} not found (or set CXX)")
    headers = Path(sysconfig.get_paths()["include"]) / "Python.h"
    if not headers.is_file():
        return (f"no Python headers: {headers} not found; Debian, Ubuntu: apt install python3-dev",
                f"--compile needs Python's headers to build its kernels: {headers} not found (Debian, Ubuntu: apt "
                "install python3-dev)")  # fmt: skip
    return None


def check_speed_flags(compile_: bool | None, bf16: bool, cuda_graphs: bool, cuda: bool) -> None:
    """What --compile (asked for: True), --bf16 and --cuda-graphs need of this machine: its toolchain;
    native bfloat16 matmuls (a CPU's AMX or AVX512-BF16, else oneDNN emulates them, several times slower
    than float32: docs/speed.md) or a GPU's bfloat16 support; --compile asked for and a GPU."""
    on_gpu = cuda and torch.cuda.is_available()
    missing = compile_toolchain_missing(on_gpu) if compile_ else None
    if missing is not None:
        raise ConfigError(missing[1])
    if bf16 and on_gpu and not torch.cuda.is_bf16_supported():
        raise ConfigError(f"--bf16: this GPU ({torch.cuda.get_device_name()}) has no bfloat16 support")
    if bf16 and not on_gpu and os.environ.get(FORCE_BF16) != "1":
        missing_bf16 = cpu_bf16_missing()
        if missing_bf16:
            raise ConfigError(f"--bf16 on this CPU would be slower than float32: it has no native bfloat16 matmuls "
                              f"({missing_bf16}); {FORCE_BF16}=1 runs it anyway")  # fmt: skip
    if cuda_graphs and not (compile_ and on_gpu):
        raise ConfigError("--cuda-graphs needs --compile and a CUDA device (it replays the compiled update)")


def cpu_bf16_missing(cpuinfo: str | None = None) -> str | None:
    """What this CPU lacks for native bfloat16 matmuls, or None when it has them (or cannot tell):
    x86 needs AMX (amx_bf16) or AVX512-BF16 (avx512_bf16), ARM the BF16 extension (bf16); Linux's
    /proc/cpuinfo says which it has."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return None  # not Linux: nothing to read, no refusal
    flags = set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            flags |= set(value.split())
    if not flags:
        return None
    if "avx2" in flags or "sse2" in flags:  # x86
        return None if flags & {"amx_bf16", "avx512_bf16"} else "neither AMX (amx_bf16) nor AVX512-BF16 (avx512_bf16)"
    return None if "bf16" in flags else "no BF16 extension (bf16)"



def adam_state(optimizer: torch.optim.Adam, static: bool = False) -> AdamState:
    """What `optimizer.step()` reads, for adam_step: parameters, state tensors (exp_avg, exp_avg_sq and
    step, created as Adam creates them before its first step) and hyperparameters. Read at every update,
    outside the graph: load_state_dict (--resume) replaces the state tensors, and a graph that read the
    optimizer would be tied to that object (a guard on its id). `static` (--cuda-graphs): the moments and
    step counts marked static too, as parameters are (else inductor skips the graphs: "mutated inputs")."""
    group = optimizer.param_groups[0]
    if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
        raise ValueError("adam_step is Adam without weight decay, amsgrad or maximize (the agent's optimizers)")
    for p in group["params"]:
        if not optimizer.state[p]:
            optimizer.state[p] = {"step": torch.zeros((), device=p.device), "exp_avg": torch.zeros_like(p),
                                  "exp_avg_sq": torch.zeros_like(p)}  # fmt: skip
    tensors = [[optimizer.state[p][key] for p in group["params"]] for key in ("exp_avg", "exp_avg_sq", "step")]
    if static:
        for tensor in (t for ts in (group["params"], *tensors) for t in ts):
            torch._dynamo.mark_static_address(tensor)
    return [group["params"], *tensors], {"lr": group["lr"], "betas": group["betas"], "eps": group["eps"]}


@torch.no_grad()
def adam_step(grads: Sequence[torch.Tensor], adam: AdamState) -> None:
    """`optimizer.step()` with these gradients, traceable: Adam (Kingma & Ba, 2015, Algorithm 1, as
    torch.optim.Adam computes it) on the optimizer's own parameters and state (it stays their owner,
    for checkpoints), in foreach ops inductor fuses. Not torch.optim.adam.adam, whose per-parameter
    bias corrections inductor computes again for every 16-float vector: the group steps together, so
    here they are computed once, as exp(step * log(beta)) (docs/speed.md). Equal to torch's Adam to
    float32 round-off: tests/test_speed.py."""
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
    """`fn` compiled whole (fullgraph: a graph break is an error, not a slow step). trace_autograd_ops:
    the graph holds the backward; fallback_random: eager mode's stream of random draws (policy noise,
    SAC's actions, REDQ's subsets); cpp_wrapper: the CPU kernels are called from C++, not Python.
    Compiling only the losses was no faster than eager (docs/speed.md)."""
    torch._inductor.config.fallback_random = True
    torch._dynamo.config.trace_autograd_ops = True
    options = {"triton.cudagraphs": cuda_graphs, "cpp_wrapper": device.type == "cpu"}
    limit = max(RECOMPILE_LIMIT, torch._dynamo.config.recompile_limit)  # or a higher one dynamo was given
    return torch.compile(fn, fullgraph=True, recompile_limit=limit, options=options)


def compile_for(step: Step, device: torch.device, static: Sequence[torch.Tensor]) -> None:
    """A Step under --compile: its `fn` compiled; with --cuda-graphs its `static` tensors marked (CUDA-graph
    trees replay a graph that updates an input in place only where it is static)."""
    step.compiled = compile_step(step.fn, step.cuda_graphs, device)
    if step.cuda_graphs:
        for tensor in static:
            torch._dynamo.mark_static_address(tensor)
        GRAPH_SKIPS.install()


def call_compiled(step: Step, inputs: tuple[Any, ...]) -> Any:
    """A compiled Step's call, the optimizers as their adam_state; --cuda-graphs marks each call a new
    CUDA-graph step and copies its outputs out of the graphs' memory, which the next replay overwrites."""
    adams = [adam_state(optimizer, step.cuda_graphs) for optimizer in step.optimizers]
    if not step.cuda_graphs:
        return step.compiled(*inputs, *adams)
    torch.compiler.cudagraph_mark_step_begin()  # the previous step's graph outputs are consumed
    out = _copied(step.compiled(*inputs, *adams))
    if not step.checked:  # after the first call: compiled, and replayed or skipped
        step.checked = True
        GRAPH_SKIPS.warn(getattr(step.fn, "__name__", "a step"))
    return out


def _copied(out: Any) -> Any:
    if isinstance(out, torch.Tensor):
        return out.clone()
    return tuple(_copied(x) for x in out) if isinstance(out, tuple) else out


class _GraphSkips(logging.Handler):
    """--cuda-graphs can do nothing without a word: inductor logs why it skips a graph on a log
    channel that is off by default (and counts it). This catches those messages, and `warn` says
    once per process, after a step's first call, that graphs were skipped, and why."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.reasons: list[str] = []
        self.installed = self.warned = False

    def emit(self, record: logging.LogRecord) -> None:
        self.reasons.append(record.getMessage())

    def install(self) -> None:
        if not self.installed:
            from torch._inductor import cudagraph_utils

            cudagraph_utils.cudagraphs_log.addHandler(self)
            self.installed = True

    def warn(self, step: str) -> None:
        if self.reasons and not self.warned:
            self.warned = True
            print(f"warning: --cuda-graphs: inductor replays no CUDA graph of {step} ({self.reasons[0]}); "
                  "it runs compiled, without graphs", file=sys.stderr)  # fmt: skip


GRAPH_SKIPS = _GraphSkips()
OPTIONAL["speed flags"] = types.SimpleNamespace(check_speed_flags=check_speed_flags, adam_step=adam_step,
    compile_toolchain_missing=compile_toolchain_missing, compile_for=compile_for, call_compiled=call_compiled)


# === optional: --alpha auto ===
# SQT's coefficient set online from the critic's measured bias (docs/auto-alpha.md). Deleted with everything
# below it: --alpha auto (or --resume of a run that used it) is the one-line error (exit 2) naming this section.
AUTO_T_SWITCH = 0  # --alpha auto's own t_switch: the controller starts at 0, so none needs setting by hand
NORMALIZER_DECAY = 0.95  # ACC's running mean of |bias| (Dorka et al., 2021)


class AlphaController:
    """SQT's alpha, moved every `interval` steps from the online critics' measured bias (docs/auto-alpha.md).

    The signal: over the most recent `window` states of finished training episodes (every step of
    which was recorded), the mean of Q(s, a) at the action taken (`q_taken`) minus the mean discounted
    return that followed (SAC's: the soft return), counting only states whose return is nearly
    complete (`complete_returns`), so that time limits do not read as overestimation (ACC's flaw).
    The rule, from ACC's normalized step: m <- 0.95 m + 0.05 |bias|, u = clip(bias / m, -1, 1), alpha
    <- alpha * exp(step * u); below `floor` alpha is exactly 0, from 0 an overestimation (u > 0) sets
    it to `floor`; at most `maximum`. With fewer than `min_states` states the update is skipped. The
    first update is due at `start` (t_switch), each at an episode's end."""

    def __init__(self, step: float, floor: float, maximum: float, interval: int, window: int, min_states: int,
                 gamma: float, start: int):  # fmt: skip
        self.step, self.floor, self.maximum = step, floor, maximum
        self.interval, self.window, self.min_states = interval, window, min_states
        self.gamma, self.horizon = gamma, complete_return_horizon(gamma)
        self.alpha, self.normalizer, self.next_update = 0.0, 0.0, start
        self.episode: dict[str, list[Any]] = {"obs": [], "actions": [], "rewards": [], "entropy": []}
        self.samples: dict[str, np.ndarray] | None = None  # obs, actions, returns of the window

    def record(self, obs: np.ndarray, action: np.ndarray, reward: float, entropy: float) -> None:
        for key, value in zip(self.episode, (obs, action, float(reward), float(entropy)), strict=True):
            self.episode[key].append(value)

    def end_episode(self, length: int, terminated: bool) -> None:
        """The episode of `length` steps ended: its states with a nearly complete return join the window."""
        ep = self.episode
        if len(ep["rewards"]) == length:  # recorded throughout
            returns = complete_returns(ep["rewards"], terminated, self.gamma, self.horizon, ep["entropy"])
            new = {"obs": np.asarray(ep["obs"][: len(returns)]), "actions": np.asarray(ep["actions"][: len(returns)]),
                   "returns": returns}  # fmt: skip
            if len(returns):
                old = self.samples or {key: value[:0] for key, value in new.items()}
                self.samples = {key: np.concatenate([old[key], new[key]])[-self.window :] for key in new}
        self.episode = {key: [] for key in ep}

    def due(self, step: int) -> bool:
        return step >= self.next_update

    def update(self, step: int, q_taken: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> dict[str, float]:
        """The controller's update at `step`: what it measured and set, for the logs."""
        self.next_update = step + self.interval
        states = 0 if self.samples is None else len(self.samples["returns"])
        if states < self.min_states:
            return {"states": states}
        bias = float(np.mean(q_taken(self.samples["obs"], self.samples["actions"])) - np.mean(self.samples["returns"]))
        if self.normalizer == 0.0:
            self.normalizer = abs(bias)
        else:
            self.normalizer = NORMALIZER_DECAY * self.normalizer + (1 - NORMALIZER_DECAY) * abs(bias)
        u = min(1.0, max(-1.0, bias / self.normalizer)) if self.normalizer > 0 else 0.0
        if self.alpha == 0.0:
            self.alpha = self.floor if u > 0 else 0.0
        else:
            self.alpha = min(self.maximum, self.alpha * math.exp(self.step * u))
            if self.alpha < self.floor:
                self.alpha = 0.0
        return {"alpha": self.alpha, "bias": bias, "normalizer": self.normalizer, "states": states}

    def state_dict(self) -> dict[str, Any]:
        """Everything, the episode in progress and the window's samples included: a resumed run's
        controller makes the straight run's updates."""
        episode = {key: torch.from_numpy(np.asarray(values)) for key, values in self.episode.items()}
        samples = None if self.samples is None else {k: torch.from_numpy(v) for k, v in self.samples.items()}
        return {"alpha": self.alpha, "normalizer": self.normalizer, "next_update": self.next_update,
                "episode": episode, "samples": samples}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.alpha, self.normalizer, self.next_update = state["alpha"], state["normalizer"], state["next_update"]
        episode = {key: value.numpy() for key, value in state["episode"].items()}
        self.episode = {key: list(value) if value.ndim > 1 else value.tolist() for key, value in episode.items()}
        self.samples = None if state["samples"] is None else {k: v.numpy() for k, v in state["samples"].items()}


OPTIONAL["--alpha auto"] = types.SimpleNamespace(AUTO_T_SWITCH=AUTO_T_SWITCH, AlphaController=AlphaController)


# === optional: older run directories (--resume of a run that an older version of this project wrote) ===
# What older versions wrote and this one does not: config.json without a setting added since, evaluations.csv
# without the alpha column, a checkpoint without trained_alpha or with every GPU's CUDA random state. Deleted
# (the end of the file): --resume of such a run is the one-line error (exit 2) naming this section, before
# training; this version's runs resume as before.
SETTINGS_BEFORE = {"sqt_form": "eq11"}  # settings added since runs were made: the value such a run had, not the default
EVAL_COLUMNS_BEFORE_ALPHA = EVAL_COLUMNS[:-1]  # the files of runs made before the alpha column
TRAINED_ALPHA_BEFORE = 0.0  # a checkpoint's from before trained_alpha: set by the next update


def with_alpha_column(lines: list[str]) -> list[str]:
    """evaluations.csv of a run from before the alpha column, with it: its rows get an empty cell."""
    return [",".join(EVAL_COLUMNS) + "\n"] + [line[:-1] + ",\n" for line in lines[1:]]


def cuda_rng_state(saved: list[torch.Tensor], device: torch.device) -> torch.Tensor:
    """The training device's CUDA random state from a checkpoint of before it was kept alone: every
    visible GPU's, the device's at its index (the first when that index is gone)."""
    index = device.index if device.index is not None else torch.cuda.current_device()
    return saved[index] if index < len(saved) else saved[0]


OPTIONAL["older run directories"] = types.SimpleNamespace(
    SETTINGS_BEFORE=SETTINGS_BEFORE, EVAL_COLUMNS_BEFORE_ALPHA=EVAL_COLUMNS_BEFORE_ALPHA,
    TRAINED_ALPHA_BEFORE=TRAINED_ALPHA_BEFORE, with_alpha_column=with_alpha_column, cuda_rng_state=cuda_rng_state)
