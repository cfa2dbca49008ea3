"""What tools/sweep.py costs over a shell loop: the wall time of a grid run by the sweep (a local
Ray started and stopped, one task per run, sweep.json, logs) against the same commands launched by
`xargs -P N` with the same parallelism, alternated so both see the same machine.

    python benchmarks/sweep_overhead.py                    # the smoke preset (16 runs), 2 at once, 2 rounds
    python benchmarks/sweep_overhead.py --scripts td3 --rounds 3

Run it on an otherwise idle machine: the figures are wall-clock times.
"""

from __future__ import annotations

import importlib.util
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parents[1]
SPEC = importlib.util.spec_from_file_location("sweep", ROOT / "tools" / "sweep.py")
sweep = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(sweep)


@dataclass
class Config:
    preset: str = "smoke"
    """the grid (its defaults: every script on Hopper-v5, 2 seeds, {paper, 0}, 300 steps)"""
    scripts: tuple[str, ...] | None = None
    """only these scripts of the preset"""
    parallel: int = 2
    """runs at once, for both (this machine's cores)"""
    rounds: int = 2
    """shell loop, sweep, shell loop, sweep, ..."""


def sweep_argv(cfg: Config, out: Path) -> list[str]:
    scripts = ["--scripts", *cfg.scripts] if cfg.scripts else []
    return ["--preset", cfg.preset, *scripts, "--max-parallel", str(cfg.parallel), "--out", str(out)]


def shell_loop(cfg: Config, out: Path) -> float:
    """The sweep's own commands (its --dry-run), as `xargs -P` runs them, output to a log each."""
    args, extra = sweep.parse(sweep_argv(cfg, out))
    grid = sweep.expand(args, extra)
    lines = []
    for run in grid.runs:
        log = out / "logs" / f"{run.name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, *sweep.command(run, out / run.name, "new", sweep.read_status(out / run.name))]
        lines.append(f"cd {shlex.quote(str(ROOT))} && {shlex.join(cmd)} > {shlex.quote(str(log))} 2>&1")
    start = time.time()
    subprocess.run(["xargs", "-P", str(cfg.parallel), "-d", "\n", "-I", "{}", "sh", "-c", "{}"],
                   input="\n".join(lines), text=True, check=True)  # fmt: skip
    return time.time() - start


def with_sweep(cfg: Config, out: Path) -> float:
    start = time.time()
    subprocess.run([sys.executable, str(ROOT / "tools" / "sweep.py"), *sweep_argv(cfg, out)], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    return time.time() - start


def main(cfg: Config) -> None:
    loops, sweeps = [], []
    with tempfile.TemporaryDirectory() as scratch:
        for r in range(cfg.rounds):
            loops.append(shell_loop(cfg, Path(scratch) / f"loop{r}"))
            sweeps.append(with_sweep(cfg, Path(scratch) / f"sweep{r}"))
            print(f"round {r + 1}: shell loop {loops[-1]:.1f} s, sweep {sweeps[-1]:.1f} s "
                  f"(+{sweeps[-1] - loops[-1]:.1f} s, {sweeps[-1] / loops[-1]:.2f}x)", flush=True)  # fmt: skip
    n = len(sweep.expand(*sweep.parse(sweep_argv(cfg, Path(scratch)))).runs)
    loop, swept = sum(loops) / len(loops), sum(sweeps) / len(sweeps)
    print(f"{n} runs, {cfg.parallel} at once: shell loop {loop:.1f} s, sweep {swept:.1f} s on average: "
          f"+{swept - loop:.1f} s ({swept / loop:.2f}x), {(swept - loop) / n:.2f} s per run")


if __name__ == "__main__":
    main(tyro.cli(Config))
