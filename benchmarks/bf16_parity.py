"""Does --bf16 learn like float32? Short runs of one script (td3_sqt.py unless --script), the same
seeds both ways, on Pendulum-v1 and Hopper-v5: the return of the last evaluations and the Q bias
(critic estimate minus the discounted return actually collected) at the end, per seed and on
average.

    nice -n 10 python benchmarks/bf16_parity.py                 # TD3, 3 seeds, ~40 minutes on one core
    python benchmarks/bf16_parity.py --envs Pendulum-v1 --seeds 1 2
    nice -n 10 python benchmarks/bf16_parity.py --script maxmin --envs Pendulum-v1 --compile
    # REDQ, shorter runs, the two precisions on the two cores, then the table:
    a="--script redq --envs Pendulum-v1 --compile --total-timesteps 5000"
    python benchmarks/bf16_parity.py $a --precisions fp32 & python benchmarks/bf16_parity.py $a --precisions bf16; wait
    python benchmarks/bf16_parity.py $a

SQT is on from early in the run (t_switch below), so the penalty's std is computed under bf16 too.
Runs go to runs/bf16_parity/ (kept: evaluations.csv of each run); the table is printed at the end.
"""

from __future__ import annotations

import csv
import importlib
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import run_state  # noqa: E402

import common  # noqa: E402

# Per environment: steps, random steps first, evaluation interval, SQT's alpha and t_switch.
SETTINGS = {
    "Pendulum-v1": dict(total_timesteps=15_000, learning_starts=1_000, eval_freq=1_000, alpha=1.0, t_switch=2_000),
    "Hopper-v5": dict(total_timesteps=40_000, learning_starts=5_000, eval_freq=5_000, alpha=0.01, t_switch=10_000),
}


@dataclass
class Config:
    script: Literal["td3", "td7", "maxmin", "redq"] = "td3"
    """the script run (its own defaults otherwise: TD7 trains in its checkpoint bursts, REDQ at 20 updates per step)"""
    envs: list[str] = field(default_factory=lambda: list(SETTINGS))
    """environments (keys of SETTINGS)"""
    seeds: list[int] = field(default_factory=lambda: [1, 2, 3])
    """seeds, each run once in float32 and once with --bf16"""
    compile: bool = False
    """run both with --compile"""
    total_timesteps: int | None = None
    """steps per run instead of SETTINGS' (REDQ: 5,000 on Pendulum, ~25 min with --compile); such
    runs get their own directories"""
    precisions: list[Literal["fp32", "bf16"]] = field(default_factory=lambda: ["fp32", "bf16"])
    """the runs this invocation makes: two invocations, one per core, can split them; a third with
    both prints the table from the finished runs"""
    out: Path = ROOT / "runs" / "bf16_parity"
    """where the runs go (TD3's directly, the others' in a folder per script)"""


def last_evaluations(run_dir: Path, n: int = 3) -> tuple[float, float]:
    """(mean return of the last n evaluations, Q bias of the last one)."""
    with open(run_dir / "evaluations.csv") as f:
        rows = list(csv.DictReader(f))
    returns = [float(r["return_mean"]) for r in rows[-n:]]
    q, mc = rows[-1]["q_estimate"], rows[-1]["mc_return"]
    # Empty where no state had a nearly complete return (common.evaluate): Pendulum's 200-step
    # episodes are shorter than the discount's horizon.
    return float(np.mean(returns)), float(q) - float(mc) if q and mc else float("nan")


def main(cfg: Config) -> None:
    if unknown := [env_id for env_id in cfg.envs if env_id not in SETTINGS]:
        raise common.ConfigError(f"--envs {' '.join(unknown)}: not in SETTINGS ({', '.join(SETTINGS)})")
    # Before any run: a refused --bf16 would otherwise end the sweep at its first bf16 run, in a traceback.
    common.check_speed_flags(cfg.compile, "bf16" in cfg.precisions, False, False)
    module = importlib.import_module(f"{cfg.script}_sqt")
    out = cfg.out if cfg.script == "td3" else cfg.out / cfg.script  # TD3's runs where they always were
    out.mkdir(parents=True, exist_ok=True)
    results: dict[tuple[str, bool], list[tuple[int, float, float, float]]] = {}
    for env_id in cfg.envs:
        for seed in cfg.seeds:
            for bf16 in (precision == "bf16" for precision in cfg.precisions):
                settings, suffix = SETTINGS[env_id], ""
                if cfg.total_timesteps:
                    settings = {**settings, "total_timesteps": cfg.total_timesteps}
                    suffix = f"__{cfg.total_timesteps}steps"
                run_dir = out / f"{env_id}__{'bf16' if bf16 else 'fp32'}__{seed}{suffix}"
                if not (run_dir / "done").exists():  # finished runs are reused: the script can resume a sweep
                    shutil.rmtree(run_dir, ignore_errors=True)
                    args = module.Args(env_id=env_id, seed=seed, bf16=bf16, compile=cfg.compile, run_dir=str(run_dir),
                                       **settings)  # fmt: skip
                    (run_dir / "done").write_text(f"{module.train(args)['train_sps']}\n")
                sps = float((run_dir / "done").read_text())
                ret, bias = last_evaluations(run_dir)
                results.setdefault((env_id, bf16), []).append((seed, ret, bias, sps))
                print(f"{env_id} seed {seed} {'bf16' if bf16 else 'fp32'}: return (last 3 evals) {ret:.1f}, "
                      f"q_bias {bias:.2f}, train {sps:.0f} steps/s", flush=True)  # fmt: skip
    print(f"\n{cfg.script}_sqt.py{' --compile' if cfg.compile else ''}; load: "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")  # fmt: skip
    print("| environment (steps) | precision | return, last 3 evaluations, per seed | mean | q_bias at the end, "
          "per seed | mean |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for (env_id, bf16), rows in results.items():
        rets, biases = [r[1] for r in rows], [r[2] for r in rows]
        steps = cfg.total_timesteps or SETTINGS[env_id]["total_timesteps"]
        print(f"| {env_id} ({steps:,}) | {'bf16' if bf16 else 'fp32'} | "
              f"{', '.join(f'{x:.0f}' for x in rets)} | {np.mean(rets):.0f} | "
              f"{', '.join(f'{x:.1f}' for x in biases)} | {np.mean(biases):.1f} |")  # fmt: skip


if __name__ == "__main__":
    run_state.cli(main, Config)
