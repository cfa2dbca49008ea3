"""Time one update of a script whose --compile compiles each whole step into one graph (TD3: a
critic step, and an actor step with Polyak every 2nd; TD7: an encoder step, a critic step with its
LAP priorities, an actor step every 2nd; MaxMin: a critic step with its Polyak update, an actor
step and an entropy step; REDQ: the same with 20 critic steps, --utd-ratio),
eager against --compile, back to back in one process:
alternating blocks of updates, CPU time (time.process_time: other processes' use of a shared core
is not counted), the median and range over rounds of ms per update, and the median of the
per-round ratios.

Before timing it reports what compiling costs: the wall time of the first two updates at alpha 0,
of the first two after alpha changes (alpha reaches the steps as a tensor, so nothing should
recompile there), and the graphs compiled (REDQ: one more, its alpha-0 critic step on the
subset's target critics only). With inductor's disk cache warm that is seconds; for the cold
figure give it an empty cache. At the end, what --compile's default weighs
(common.COMPILE_FROM_UPDATES): compiling's wall time less the four compiling updates' compiled
time, the CPU time saved per critic update, the critic updates that pay compiling back, and those
from which it is 2% of eager's update time.

    python benchmarks/compile_update.py --script td3         # Hopper-v5 sizes, batch 256, 1 thread
    python benchmarks/compile_update.py --script td7 --block-updates 40
    python benchmarks/compile_update.py --script maxmin --block-updates 100
    python benchmarks/compile_update.py --script redq --block-updates 10     # 10 critics, 20 critic steps
    TORCHINDUCTOR_CACHE_DIR=$(mktemp -d) python benchmarks/compile_update.py --script td3 --rounds 3
"""

from __future__ import annotations

import importlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import run_state  # noqa: E402

import common  # noqa: E402


@dataclass
class Config:
    script: Literal["td3", "td7", "maxmin", "redq"] = "td3"
    """the script timed"""
    obs_dim: int = 11
    """Hopper-v5's observation size"""
    act_dim: int = 3
    """Hopper-v5's action size"""
    buffer: int = 5000
    """random transitions stored"""
    rounds: int = 7
    """timed rounds (one block per variant each)"""
    block_updates: int = 200
    """updates per block"""
    bf16: bool = False
    """time both with --bf16"""
    torch_threads: int = 1
    """torch CPU threads"""
    utd_ratio: int = 20
    """REDQ's critic steps per update (its online default); TD3 and MaxMin make one"""


def make(cfg: Config, compile_: bool):
    module = importlib.import_module(f"{cfg.script}_sqt")
    rng = np.random.default_rng(0)
    rb = getattr(module, "LAPBuffer" if cfg.script == "td7" else "ReplayBuffer")(cfg.obs_dim, cfg.act_dim, cfg.buffer,
                                                                              torch.device("cpu"))  # fmt: skip
    for _ in range(cfg.buffer):
        rb.add(rng.normal(size=cfg.obs_dim), rng.uniform(-1, 1, cfg.act_dim), rng.normal(),
               rng.normal(size=cfg.obs_dim), rng.random() < 0.05)  # fmt: skip
    extra = {"utd_ratio": cfg.utd_ratio} if cfg.script == "redq" else {}
    args = module.Args(compile=compile_, bf16=cfg.bf16, alpha=0.01, **extra)
    low, high, device = -np.ones(cfg.act_dim), np.ones(cfg.act_dim), torch.device("cpu")
    if cfg.script == "td3":
        agent = module.TD3(cfg.obs_dim, cfg.act_dim, low, high, args, device)
    elif cfg.script == "td7":
        agent = module.TD7(cfg.obs_dim, cfg.act_dim, low, high, rb, args, device)
    else:  # SAC's target entropy -act_dim
        agent_cls = getattr(module, module.ALGORITHM)  # MaxMin, REDQ
        agent = agent_cls(cfg.obs_dim, cfg.act_dim, low, high, args, device, -float(cfg.act_dim))
    return agent, rb


def rows(agent) -> int:
    """The rows one update samples: one minibatch per critic step."""
    return agent.args.batch_size * getattr(agent.args, "utd_ratio", 1)


def main(cfg: Config) -> None:
    common.check_speed_flags(True, cfg.bf16, False, False)  # what the scripts refuse, in their words
    if cfg.rounds < 1 or cfg.block_updates < 1:
        raise common.ConfigError(
            f"--rounds and --block-updates must be at least 1, got {cfg.rounds}, {cfg.block_updates}"
        )
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(0)
    variants = {"eager": make(cfg, False), "--compile": make(cfg, True)}
    agent, rb = variants["--compile"]
    first = 0.0  # wall time of the four updates that compile
    for alpha in (0.0, 0.01):
        t0 = time.perf_counter()
        for _ in range(2):
            agent.update(rb.sample(rows(agent)), alpha)
        first += time.perf_counter() - t0
        print(f"--compile: first two updates at alpha {alpha}: {time.perf_counter() - t0:.1f} s", flush=True)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    subset = " (at alpha 0: subset-only and all-N)" if cfg.script == "redq" else ""
    encoder = "encoder step, " if cfg.script == "td7" else ""
    print(f"--compile: {graphs} graphs compiled ({encoder}critic step{subset}, actor step)")
    times: dict[str, list[float]] = {name: [] for name in variants}
    for agent, rb in variants.values():  # warm-up, not timed
        for _ in range(cfg.block_updates // 4):
            agent.update(rb.sample(rows(agent)), 0.01)
    for _ in range(cfg.rounds):
        for name, (agent, rb) in variants.items():
            t0 = time.process_time()
            for _ in range(cfg.block_updates):
                agent.update(rb.sample(rows(agent)), 0.01)
            times[name].append((time.process_time() - t0) / cfg.block_updates * 1e3)
    ratios = np.array(times["eager"]) / np.array(times["--compile"])
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"{cfg.script}_sqt.py; load {load}; torch {torch.__version__}, {cfg.torch_threads} thread(s), "
          f"{cfg.rounds} rounds of {cfg.block_updates} updates of {getattr(variants['eager'][0].args, 'utd_ratio', 1)} "
          f"critic step(s){', --bf16' if cfg.bf16 else ''}")  # fmt: skip
    print("| variant | CPU ms/update, median (range) | eager / variant, median of rounds (range) |")
    print("|---|---|---|")
    for name, ts in times.items():
        r = ratios if name != "eager" else np.ones(1)
        print(
            f"| {name} | {np.median(ts):.2f} ({min(ts):.2f}-{max(ts):.2f}) | "
            f"{np.median(r):.2f}x ({r.min():.2f}-{r.max():.2f}) |"
        )
    # What --compile's default weighs (common.COMPILE_FROM_UPDATES): compiling's cost against the
    # time it saves per critic update.
    eager_ms, compiled_ms = np.median(times["eager"]), np.median(times["--compile"])
    cost = first - 4 * compiled_ms / 1e3  # the four compiling updates, less what they take compiled
    critic = getattr(variants["eager"][0].args, "utd_ratio", 1)
    gain = (eager_ms - compiled_ms) / critic  # ms per critic update
    even = cost / gain * 1e3 if gain > 0 else float("inf")
    print(f"compiling: {cost:.1f} s (wall); saved per critic update: {gain:.2f} ms "
          f"(eager {eager_ms / critic:.2f} ms); break-even: {even:,.0f} critic updates; "
          f"compiling is 2% of eager's time from {cost / (0.02 * eager_ms / critic) * 1e3:,.0f}")  # fmt: skip


if __name__ == "__main__":
    run_state.cli(main, Config)
