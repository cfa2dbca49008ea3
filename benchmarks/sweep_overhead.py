"""What tools/sweep.py costs over a shell loop: the wall time of a grid run by the sweep (a local
Ray started and stopped, one task per run, sweep.json, logs) against the same commands launched by
`xargs -P N` with the same parallelism, in rounds of loop-sweep then sweep-loop so both see the same
machine on average. The sweep's own time splits into the runs' phase (its "in N s") and the rest:
importing Ray, starting and stopping the local Ray.

    python benchmarks/sweep_overhead.py                    # the smoke preset (16 runs), 2 at once, 4 rounds
    python benchmarks/sweep_overhead.py --scripts td3 --rounds 2

Run it on an otherwise idle machine: the figures are wall-clock times.
"""

from __future__ import annotations

import re
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))  # sweep.py imports its neighbour cli.py

import sweep  # noqa: E402


@dataclass
class Config:
    preset: str = "smoke"
    """the grid (its defaults: every script on Hopper-v5, 2 seeds, {paper, 0}, 300 steps)"""
    scripts: tuple[str, ...] | None = None
    """only these scripts of the preset"""
    parallel: int = 2
    """runs at once, for both (this machine's cores)"""
    rounds: int = 4
    """rounds of one shell loop and one sweep (alternating which goes first)"""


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


def with_sweep(cfg: Config, out: Path) -> tuple[float, float]:
    """(wall time, the runs' phase as the sweep reports it)."""
    start = time.time()
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "sweep.py"), *sweep_argv(cfg, out)], check=True,
                          capture_output=True, text=True)  # fmt: skip
    wall = time.time() - start
    phase = re.search(r", in (\d+) s; record", proc.stdout)
    return wall, float(phase.group(1)) if phase else float("nan")


def main(cfg: Config) -> None:
    if cfg.rounds < 1 or cfg.parallel < 1:  # the one-line error, as the other benchmarks' (not importing torch here)
        print(f"error: --rounds and --parallel must be at least 1, got {cfg.rounds}, {cfg.parallel}", file=sys.stderr)
        raise SystemExit(2)
    loops, sweeps, phases = [], [], []
    with tempfile.TemporaryDirectory() as scratch:
        for r in range(cfg.rounds):
            for which in ("loop", "sweep") if r % 2 == 0 else ("sweep", "loop"):
                if which == "loop":
                    loops.append(shell_loop(cfg, Path(scratch) / f"loop{r}"))
                else:
                    wall, phase = with_sweep(cfg, Path(scratch) / f"sweep{r}")
                    sweeps.append(wall)
                    phases.append(phase)
            print(f"round {r + 1}: shell loop {loops[-1]:.1f} s, sweep {sweeps[-1]:.1f} s (runs {phases[-1]:.0f} s), "
                  f"difference {sweeps[-1] - loops[-1]:+.1f} s", flush=True)  # fmt: skip
        n = len(sweep.expand(*sweep.parse(sweep_argv(cfg, Path(scratch)))).runs)
    diff = statistics.median(s - lo for s, lo in zip(sweeps, loops, strict=True))
    fixed = statistics.median(s - p for s, p in zip(sweeps, phases, strict=True))
    print(f"{n} runs, {cfg.parallel} at once, {cfg.rounds} rounds: shell loop {min(loops):.1f}-{max(loops):.1f} s, "
          f"sweep {min(sweeps):.1f}-{max(sweeps):.1f} s; median difference {diff:+.1f} s "
          f"({diff / statistics.median(loops):+.0%} of the loop's median); the sweep outside its runs' phase "
          f"(Ray import, start, stop) {fixed:.1f} s (median)")  # fmt: skip


if __name__ == "__main__":
    main(tyro.cli(Config))
