"""What a long run's checkpoints cost: the size of checkpoint.pt and the time to write it (atomic:
temporary file, fsync, rename) and to read it back, for each script's agent with a replay buffer
of `--transitions` random transitions of the environment's sizes; and the per-step cost of the
feature when no checkpoint is due (the divergence guard's `observe`, the episode recorder's
`step`), each as a ratio against the work it rides on, timed back to back.

    python benchmarks/checkpoint.py                                        # Hopper, 1e6 transitions
    python benchmarks/checkpoint.py --env-id Humanoid-v5 --transitions 250000 --scripts td3

A checkpoint every N steps costs (write time) / (N * seconds per step) of the run.
"""

from __future__ import annotations

import importlib
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import run_state  # noqa: E402

import common  # noqa: E402


@dataclass
class Config:
    scripts: list[Literal["td3", "td7", "maxmin", "redq"]] = field(
        default_factory=lambda: ["td3", "td7", "maxmin", "redq"]
    )
    """which scripts' agents to checkpoint"""
    env_id: str = "Hopper-v5"
    """environment whose observation and action sizes the buffer has"""
    transitions: int = 1_000_000
    """filled part of the replay buffer (the paper's buffer is 1e6)"""
    repeats: int = 3
    """writes (and reads) timed per script; the median is reported"""
    folder: str | None = None
    """where to write (default: a temporary directory); use the file system runs go to"""
    overhead_blocks: int = 30
    """alternated blocks timed for the per-step overhead ratios"""


def make(name: str, obs_dim: int, act_dim: int, capacity: int):
    """The script's agent and an empty buffer of `capacity`, as its train() makes them."""
    algo = importlib.import_module(f"{name}_sqt")
    args = algo.Args(buffer_size=capacity)
    cpu, low, high = torch.device("cpu"), -np.ones(act_dim), np.ones(act_dim)
    if name == "td7":
        rb = algo.LAPBuffer(obs_dim, act_dim, capacity, cpu)
        return algo.TD7(obs_dim, act_dim, low, high, rb, args, cpu), rb
    rb = algo.ReplayBuffer(obs_dim, act_dim, capacity, cpu)
    agent = {"td3": lambda: algo.TD3(obs_dim, act_dim, low, high, args, cpu),
             "maxmin": lambda: algo.MaxMin(obs_dim, act_dim, low, high, args, cpu, -float(act_dim)),
             "redq": lambda: algo.REDQ(obs_dim, act_dim, low, high, args, cpu, -float(act_dim))}[name]()  # fmt: skip
    return agent, rb


def fill(rb, n: int) -> None:
    g = torch.Generator().manual_seed(0)
    for name in ("obs", "actions", "rewards", "next_obs", "dones"):
        x = getattr(rb, name)
        x[:n] = torch.randn(x[:n].shape, generator=g)
    rb.size, rb.ptr = n, n % rb.capacity
    if hasattr(rb, "tree"):  # TD7: priorities as LAP leaves them, all written
        rb.tree.update(torch.arange(n), torch.rand(n, generator=g) + 1)


def checkpoint_cost(name: str, obs_dim: int, act_dim: int, cfg: Config, folder: Path) -> None:
    agent, rb = make(name, obs_dim, act_dim, cfg.transitions)
    fill(rb, cfg.transitions)
    if name != "td7":  # a few updates, so that the optimizers hold their state
        for _ in range(2):
            agent.update(rb.sample(256 * getattr(agent.args, "utd_ratio", 1)), 0.0)
    writes, reads = [], []
    for _ in range(cfg.repeats):
        t0 = time.perf_counter()
        rng = common.rng_state({}, torch.device("cpu"))
        state = {"agent": agent.state_dict(), "buffer": rb.state_dict(), "rng": rng}
        common.save_checkpoint(folder, f"{name}_sqt.py", cfg.transitions, {}, state)
        writes.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        loaded = torch.load(folder / common.CHECKPOINT, map_location="cpu", weights_only=True, mmap=True)
        agent.load_state_dict(loaded["agent"])
        rb.load_state_dict(loaded.pop("buffer"))
        reads.append(time.perf_counter() - t0)
        del loaded
    size = (folder / common.CHECKPOINT).stat().st_size
    agent_mb = sum(t.numel() * t.element_size() for t in tensors(agent.state_dict())) / 1e6
    print(f"{name:7s} {size / 1e6:9.1f} MB (agent {agent_mb:5.1f} MB)   write {np.median(writes):6.2f} s "
          f"({size / 1e6 / np.median(writes):5.0f} MB/s)   read {np.median(reads):6.2f} s")  # fmt: skip


def tensors(tree):
    if isinstance(tree, torch.Tensor):
        yield tree
    elif isinstance(tree, dict):
        for value in tree.values():
            yield from tensors(value)
    elif isinstance(tree, list | tuple):
        for value in tree:
            yield from tensors(value)


def per_step_overhead(cfg: Config) -> None:
    """TD3 at the paper's batch: an update, and the guard's observe on its metrics; a bare env.step,
    and the same through ReplayableEpisode. Each timed in blocks of 20, the blocks alternated and
    the fastest of each kept, so that another process's load hits neither figure."""
    env = gym.make(cfg.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent, rb = make("td3", obs_dim, act_dim, 10_000)
    fill(rb, 10_000)
    guard = common.DivergenceGuard(0, None)
    wrapped = common.ReplayableEpisode(gym.make(cfg.env_id))
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(20)]
    metrics = agent.update(rb.sample(256), 0.0)

    def update():
        agent.update(rb.sample(256), 0.0)

    def observe():
        guard.observe(metrics)

    def stepper(e):
        def run():
            e.reset(seed=0)
            for action in actions:  # 20 random steps: no Hopper episode ends sooner
                e.step(action)

        return run

    def block(fn, calls=20) -> float:
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        return (time.perf_counter() - t0) / calls

    pieces = {"update": update, "observe": observe, "env": stepper(env), "wrapped": stepper(wrapped)}
    best = {key: block(fn) for key, fn in pieces.items()}  # also the warm-up
    for _ in range(cfg.overhead_blocks):
        for key, fn in pieces.items():
            best[key] = min(best[key], block(fn))
    per_step = {"env": best["env"] / 20, "wrapped": best["wrapped"] / 20}  # 20 steps (and a reset) a call
    print(
        f"TD3 update {1e3 * best['update']:.2f} ms, guard.observe {1e6 * best['observe']:.1f} us "
        f"({100 * best['observe'] / best['update']:.2f}% of the update)"
    )
    extra = per_step["wrapped"] - per_step["env"]
    print(
        f"env.step {1e6 * per_step['env']:.1f} us, through ReplayableEpisode {1e6 * per_step['wrapped']:.1f} us "
        f"(+{1e6 * extra:.1f} us a step, {100 * extra / best['update']:.2f}% of an update)"
    )


def main(cfg: Config) -> None:
    run_state.at_least_one(cfg, "repeats", "transitions", "overhead_blocks")
    if cfg.folder is not None and not Path(cfg.folder).is_dir():
        raise common.ConfigError(f"--folder {cfg.folder}: not a directory")
    torch.set_num_threads(1)
    env = gym.make(cfg.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    print(
        f"{cfg.env_id}: obs {obs_dim}, act {act_dim}, {cfg.transitions:,} transitions "
        f"({cfg.transitions * (2 * obs_dim + act_dim + 2) * 4 / 1e6:.0f} MB of buffer)"
    )
    with tempfile.TemporaryDirectory(dir=cfg.folder) as folder:
        for name in cfg.scripts:
            checkpoint_cost(name, obs_dim, act_dim, cfg, Path(folder))
    per_step_overhead(cfg)


if __name__ == "__main__":
    run_state.cli(main, Config)
