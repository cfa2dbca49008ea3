"""What the sweep presets cost: train steps per second of every (script, setting) of the paper's
grids (tools/sweep.py paper-online and paper-offline), each as a ratio to the same script on
Hopper-v5 timed in the same invocation (before and after, averaged), and the core-hours of each
preset at 1e6 steps a run, from this invocation's rates and from reference Hopper-v5 rates scaled
by the ratios (the README's Speed table, measured on an idle machine).

    python benchmarks/sweep_cost.py                  # all four scripts; ~45 minutes on one core
    python benchmarks/sweep_cost.py --scripts td3 td7

Offline rates are timed on random datasets of each D4RL file's sizes (a gradient step's cost does
not depend on the data). One process, one torch thread, as a sweep runs each run.
"""

from __future__ import annotations

import importlib
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import h5py
import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tools"))

import sweep  # noqa: E402

# Timed steps per run: about 10 seconds each at the README's rates (REDQ makes 20 updates a step), but
# TD7 trains in bursts at episode ends (its checkpoints), so its window holds two whole 1000-step
# episodes of the tasks that rarely terminate (HalfCheetah, Swimmer, HumanoidStandup, Ant).
STEPS = {"td3": 1000, "td7": 2001, "maxmin": 500, "redq": 40}
# TD7 allows training at the first episode end at or past learning_starts: 999 makes that the end of the
# first 1000-step episode, and 999 + 2001 steps end the third, so both timed episodes train.
LEARNING_STARTS = {"td7": 999}
# The README's Speed table (Hopper-v5, SQT on, one thread, idle 2-core Xeon, 2026-12-14): mid-range.
README_HOPPER_SPS = {"td3": 125.0, "td7": 25.0, "maxmin": 52.6, "redq": 1.4}
# D4RL files' observation / action sizes (Ant: 111 dims, zeros past 27, as D4RL stores it).
D4RL_SIZES = {"walker2d": (17, 6), "ant": (111, 8), "halfcheetah": (17, 6), "hopper": (11, 3)}


@dataclass
class Config:
    scripts: list[Literal["td3", "td7", "maxmin", "redq"]] = field(default_factory=lambda: list(STEPS))
    """which scripts to time"""
    learning_starts: int = 1000
    """online: random warm-up steps before timing starts"""
    offline: bool = True
    """time the paper-offline settings too"""


def random_d4rl_file(path: Path, obs_dim: int, act_dim: int, n: int = 20_000) -> Path:
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((n, obs_dim)).astype(np.float32)
    if obs_dim == 111:
        obs[:, 27:] = 0.0
    timeouts = np.zeros(n, dtype=bool)
    timeouts[999::1000] = True
    with h5py.File(path, "w") as f:
        f["observations"] = obs
        f["actions"] = rng.uniform(-1, 1, (n, act_dim)).astype(np.float32)
        f["rewards"] = rng.standard_normal(n).astype(np.float32)
        f["terminals"] = np.zeros(n, dtype=bool)
        f["timeouts"] = timeouts
    return path


def online_sps(script: str, env_id: str, steps: int, learning_starts: int) -> float:
    """Train steps per second of a short online run, eager on the CPU, SQT on from the first update:
    `learning_starts` random steps, then `steps` timed ones (train's own train_sps)."""
    module = importlib.import_module(f"{script}_sqt")
    args = module.Args(env_id=env_id, total_timesteps=learning_starts + steps, learning_starts=learning_starts,
                       alpha=0.01, t_switch=0, eval_freq=10**9, eval_episodes=1, torch_threads=1, cuda=False,
                       compile=False)  # fmt: skip
    return module.train(args)["train_sps"]


def offline_sps(script: str, dataset: Path, steps: int) -> float:
    module = importlib.import_module(f"{script}_sqt")
    args = module.Args(offline=True, dataset=str(dataset), total_timesteps=steps, alpha=0.01, t_switch=0,
                       eval_freq=10**9, eval_episodes=1)  # fmt: skip
    return module.train(args)["train_sps"]


def main(cfg: Config) -> None:
    rows = []  # (script, setting, sps, ratio to Hopper-v5)
    with tempfile.TemporaryDirectory() as scratch:
        os.chdir(scratch)  # the runs' outputs are not kept
        for script in cfg.scripts:
            starts = LEARNING_STARTS.get(script, cfg.learning_starts)
            first = online_sps(script, "Hopper-v5", STEPS[script], starts)
            rates = {env: online_sps(script, env, STEPS[script], starts)
                     for env in sweep.PAPER_ONLINE[script] if env != "Hopper-v5"}  # fmt: skip
            if cfg.offline:
                for family, (obs_dim, act_dim) in D4RL_SIZES.items():
                    path = random_d4rl_file(Path(scratch) / sweep.D4RL_FILE.format(family), obs_dim, act_dim)
                    rates[path.stem] = offline_sps(script, path, STEPS[script])
            last = online_sps(script, "Hopper-v5", STEPS[script], starts)
            hopper = (first + last) / 2
            print(f"{script}: Hopper-v5 {first:.1f} then {last:.1f} steps/s", flush=True)
            rows.append((script, "Hopper-v5", hopper, 1.0))
            rows += [(script, name, sps, sps / hopper) for name, sps in rates.items()]
    print("\n| script | setting | steps/s here | ratio to Hopper-v5 | core-hours per run (README rate x ratio) |")
    print("|---|---|---|---|---|")
    for script, name, sps, ratio in rows:
        hours = 1e6 / (README_HOPPER_SPS[script] * ratio) / 3600
        print(f"| {script} | {name} | {sps:.1f} | {ratio:.2f} | {hours:.1f} |")
    presets = {"paper-online": [(s, e) for s in cfg.scripts for e in sweep.PAPER_ONLINE[s]]}
    if cfg.offline:
        presets["paper-offline"] = [(s, sweep.D4RL_FILE.format(f).removesuffix(".hdf5"))
                                    for s in cfg.scripts for f in sweep.PAPER_OFFLINE]  # fmt: skip
    table = {(s, n): (sps, ratio) for s, n, sps, ratio in rows}
    runs_per_setting = len(sweep.BASE_AND_SQT) * len(sweep.PAPER_SEEDS)
    print(f"\ncore-hours at 1e6 steps a run, {runs_per_setting} runs per setting (alphas paper and 0, 5 seeds):")
    for preset, settings in presets.items():
        for script in cfg.scripts:
            mine = [table[(s, n)] for s, n in settings if s == script]
            here = sum(1e6 / sps for sps, _ in mine) / 3600 * runs_per_setting
            ref = sum(1e6 / (README_HOPPER_SPS[script] * ratio) for _, ratio in mine) / 3600 * runs_per_setting
            print(f"  {preset} {script}: {len(mine)} settings, {here:,.0f} core-hours at this invocation's rates, "
                  f"{ref:,.0f} at the README's Hopper rate x ratio")  # fmt: skip


if __name__ == "__main__":
    main(tyro.cli(Config))
