"""What --alpha auto's controller costs a run: per environment step, `Run.record` (one list append per
field), per episode `end_episode` (its returns and the window's trim), and per `--auto-interval`
steps one `update` (the critics' mean Q over the window's states: one batched forward). Timed here,
CPU time, against one update of the script's agent at Hopper-v5's sizes timed alike:

    python benchmarks/auto_alpha_cost.py                  # TD3 (and --script td7, maxmin, redq)
    python benchmarks/auto_alpha_cost.py --script redq --episode-length 200

The share of a run is (steps * record + episodes * end_episode + updates * update) / (steps * one
agent update and one environment step); the environment step is left out of the denominator, so
the share is an upper bound.
"""

from __future__ import annotations

import importlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import run_state  # noqa: E402

import common  # noqa: E402


@dataclass
class Config:
    script: Literal["td3", "td7", "maxmin", "redq"] = "td3"
    """the script whose critic the controller queries"""
    episode_length: int = 1000
    """steps per training episode (Hopper's reach 1000 once it hops; shorter ones cost more per step)"""
    repeats: int = 20
    """timed repeats of each part"""


def cpu_seconds(fn, repeats: int) -> float:
    """Median CPU seconds of one call."""
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return float(np.median(times))


def main(cfg: Config) -> None:
    run_state.at_least_one(cfg, "repeats", "episode_length")
    torch.set_num_threads(1)
    module = importlib.import_module(f"{cfg.script}_sqt")
    obs_dim, act_dim, cpu = 11, 3, torch.device("cpu")
    low, high = -np.ones(act_dim), np.ones(act_dim)
    args = module.Args(alpha="auto")
    rng = np.random.default_rng(0)
    if cfg.script == "td7":
        rb = module.LAPBuffer(obs_dim, act_dim, 10_000, cpu)
        agent = module.TD7(obs_dim, act_dim, low, high, rb, args, cpu)
    else:
        rb = module.ReplayBuffer(obs_dim, act_dim, 10_000, cpu)
        if cfg.script == "td3":
            agent = module.TD3(obs_dim, act_dim, low, high, args, cpu)
        else:
            agent = getattr(module, module.ALGORITHM)(obs_dim, act_dim, low, high, args, cpu, -1.0)

    @torch.no_grad()
    def q_taken(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """What the scripts' q_value(states, actions) computes: the critics' mean Q(s, a)."""
        s, a = torch.as_tensor(states, dtype=torch.float32), torch.as_tensor(actions, dtype=torch.float32)
        if cfg.script == "td7":
            zs = agent.fixed_encoder.zs(s)
            return agent.qf(s, a, agent.fixed_encoder.zsa(zs, a), zs).mean(0).numpy()
        return agent.qf(s, a).mean(0).numpy()

    for _ in range(10_000):
        rb.add(rng.normal(size=obs_dim), rng.uniform(-1, 1, act_dim), rng.normal(), rng.normal(size=obs_dim), False)
    rows = args.batch_size * (20 if cfg.script == "redq" else getattr(args, "utd_ratio", 1))
    if cfg.script == "redq":
        agent.args.utd_ratio = 20
    update = cpu_seconds(
        lambda: agent.update(rb.sample(rows), 0.01), max(3, cfg.repeats // (20 if cfg.script == "redq" else 1))
    )

    ctrl = common.AlphaController(args, 0)
    obs, action = rng.normal(size=obs_dim), rng.uniform(-1, 1, act_dim).astype(np.float32)

    def one_episode() -> None:
        for _ in range(cfg.episode_length):
            ctrl.record(obs, action, 1.0, 0.0)
        ctrl.end_episode(cfg.episode_length, True)

    per_episode = cpu_seconds(one_episode, cfg.repeats)  # records and the episode's end
    while ctrl.samples is None or len(ctrl.samples["returns"]) < args.auto_window:
        one_episode()
    controller_update = cpu_seconds(lambda: ctrl.update(0, q_taken), cfg.repeats)
    steps = args.auto_interval
    overhead = steps / cfg.episode_length * per_episode + controller_update
    share = overhead / (steps * update)
    print(
        f"{cfg.script}: one agent update {1e3 * update:.2f} ms; per step of a {cfg.episode_length}-step episode "
        f"{1e6 * per_episode / cfg.episode_length:.2f} us (record and the episode's end); one controller update "
        f"over {args.auto_window} states {1e3 * controller_update:.2f} ms every {steps} steps: "
        f"{100 * share:.3f}% of the updates' time (CPU: {platform_cpu()})"
    )


def platform_cpu() -> str:
    try:
        return next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                    if line.startswith("model name"))  # fmt: skip
    except (OSError, StopIteration):
        import platform

        return platform.processor() or "unknown"


if __name__ == "__main__":
    run_state.cli(main, Config)
