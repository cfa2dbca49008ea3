"""Train-phase throughput of each algorithm script: environment steps per second, timed from
`learning_starts` (the random warm-up and evaluations are not counted), on Hopper-v5 with one
torch thread, with SQT on (alpha = 0.01 from step 0) and off (--alpha 0).

    python benchmarks/throughput.py                       # every script, the default budgets
    python benchmarks/throughput.py --algos td3 --steps 3000
    python benchmarks/throughput.py --algos td7 --compile  # compiled in a short untimed run first

Run it on an otherwise idle machine: the figures are wall-clock rates.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# Training steps timed per algorithm: REDQ makes 20 critic updates per step, so it gets fewer.
DEFAULT_STEPS = {"td3": 2000, "td7": 2000, "maxmin": 2000, "redq": 300}


@dataclass
class Config:
    algos: list[str] = field(default_factory=lambda: list(DEFAULT_STEPS))
    """which scripts to time: td3, td7, maxmin, redq"""
    steps: int | None = None
    """training steps timed per run (default: per algorithm, see DEFAULT_STEPS)"""
    learning_starts: int = 1000
    """random warm-up steps before timing starts"""
    env_id: str = "Hopper-v5"
    """environment"""
    torch_threads: int = 1
    """torch CPU threads"""
    cuda: bool = False
    """time on the GPU when there is one"""
    compile: bool = False
    """run the scripts that have it (td7) with --compile; the others are skipped"""


def measure(algo: str, cfg: Config, alpha: float) -> float:
    module = importlib.import_module(f"{algo}_sqt")
    steps = cfg.steps or DEFAULT_STEPS[algo]
    args = module.Args(
        env_id=cfg.env_id,
        total_timesteps=cfg.learning_starts + steps,
        learning_starts=cfg.learning_starts,
        alpha=alpha,
        t_switch=0,
        eval_freq=10**9,
        eval_episodes=1,
        torch_threads=cfg.torch_threads,
        cuda=cfg.cuda,
        **({"compile": True} if cfg.compile else {}),
    )
    if cfg.compile:  # compile in a short run first: the timed run reuses the compiled code
        module.train(dataclasses.replace(args, total_timesteps=cfg.learning_starts + 300))
    return module.train(args)["train_sps"]


def main(cfg: Config) -> None:
    print(f"| script | {cfg.env_id} steps/s, SQT (alpha 0.01) | steps/s, --alpha 0 |")
    print("|---|---|---|")
    with tempfile.TemporaryDirectory() as scratch:
        os.chdir(scratch)  # the runs' outputs are not kept
        for algo in cfg.algos:
            try:
                module = importlib.import_module(f"{algo}_sqt")
            except ModuleNotFoundError:
                print(f"| {algo}_sqt.py | (not present) | |")
                continue
            if cfg.compile and "compile" not in module.Args.__dataclass_fields__:
                print(f"| {algo}_sqt.py | (no --compile) | |")
                continue
            sqt, base = measure(algo, cfg, 0.01), measure(algo, cfg, 0.0)
            print(f"| {algo}_sqt.py | {sqt:.1f} | {base:.1f} |", flush=True)


if __name__ == "__main__":
    main(tyro.cli(Config))
