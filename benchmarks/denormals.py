"""What denormal floats cost a long run: for each snapshot benchmarks/run_state.py saved, the share
of denormal values in the agent's parameters, gradients and Adam moments, and the time of an update
with gradual underflow (the IEEE default, torch's default) against one with denormals flushed to
zero (what `common.denormals_flushed` sets around the scripts' updates), alternating blocks of
updates from the same state.

    python benchmarks/denormals.py --script td7                 # every snapshot of runs/bench_state/td7
    python benchmarks/denormals.py --script td7 --snapshots state_0010000.pt state_final.pt --rounds 7

The updates are the script's own (as it is now), on copies of the snapshot, with CPU time
(time.process_time) so that other processes on a shared core do not count.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import run_state  # noqa: E402

import common  # noqa: E402  (run_state puts the repository on the path)

FLUSHED = common.denormals_flushed  # what common.Step enters around each step


@dataclass
class Config:
    script: Literal["td3", "td7", "maxmin", "redq"] = "td7"
    """the script whose snapshots are timed: td3, td7, maxmin or redq"""
    snapshots: list[str] = field(default_factory=list)
    """snapshot file names in runs/bench_state/<script>/; empty: all of them"""
    rounds: int = 7
    """alternating rounds (one block each way per round)"""
    block: int = 20
    """updates per block"""
    utd_ratio: int | None = None
    """maxmin/redq: time this many critic updates per step (REDQ's state is built at 1)"""


def main(cfg: Config) -> None:
    run_state.at_least_one(cfg, "rounds", "block")
    torch.set_num_threads(1)
    directory = run_state.STATE_DIR / cfg.script
    names = cfg.snapshots or sorted(p.name for p in directory.glob("state_*.pt"))
    if not names or (missing := [n for n in names if not (directory / n).is_file()]):
        what = f"{', '.join(missing)} not in {directory}" if names else f"no snapshots in {directory}"
        raise common.ConfigError(f"{what}: benchmarks/run_state.py --script {cfg.script} makes them")
    print(f"load: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; {cfg.script}, {cfg.rounds} rounds of {cfg.block}")
    print("| snapshot | updates | denormal share: params / grads / exp_avg / exp_avg_sq | ms/update, IEEE "
          "| ms/update, flushed | IEEE / flushed, median (range) |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    overrides = {} if cfg.utd_ratio is None else {"utd_ratio": cfg.utd_ratio}
    for name in names:
        _, slow, slow_rb, args = run_state.load_state(directory / name, **overrides)
        _, fast, fast_rb, _ = run_state.load_state(directory / name, **overrides)
        updates = getattr(slow, "training_steps", getattr(slow, "num_updates", 0))  # at the snapshot
        # Gradients as the last update left them (the snapshot has none): one update each way first.
        common.denormals_flushed = contextlib.nullcontext  # gradual underflow inside the steps too
        slow.update(slow_rb.sample(args.batch_size * getattr(args, "utd_ratio", 1)), 0.01)
        shares = {k: run_state.denormal_share(v) for k, v in run_state.float_groups(slow).items()}
        rows = args.batch_size * getattr(args, "utd_ratio", 1)
        times: dict[bool, list[float]] = {False: [], True: []}
        for _ in range(cfg.rounds):
            for flush, agent, rb in ((False, slow, slow_rb), (True, fast, fast_rb)):
                common.denormals_flushed = FLUSHED if flush else contextlib.nullcontext
                t0 = time.process_time()
                for _ in range(cfg.block):
                    agent.update(rb.sample(rows), 0.01)
                times[flush].append((time.process_time() - t0) / cfg.block * 1e3)
        common.denormals_flushed = FLUSHED
        ratio = np.array(times[False]) / np.array(times[True])
        print(f"| {name} | {updates} | " + " / ".join(f"{shares[k]:.2%}" for k in shares)
              + f" | {np.median(times[False]):.1f} | {np.median(times[True]):.1f} "
              f"| {np.median(ratio):.2f}x ({ratio.min():.2f}-{ratio.max():.2f}) |", flush=True)  # fmt: skip
    print(f"load after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    run_state.cli(main, Config)
