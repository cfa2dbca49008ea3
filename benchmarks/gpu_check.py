"""The device check: does the GPU path work on this machine, and how fast? From the repository root
after `pip install -r requirements.txt`, in about 8 minutes on one GPU:

    python benchmarks/gpu_check.py                           # everything below, all four scripts
    python benchmarks/gpu_check.py --scripts td3 --steps 2000
    python benchmarks/gpu_check.py --out gpu_check.md        # the table also into a file

1. Runs: each script for a few thousand Hopper-v5 steps (REDQ a third of them), eager, `--compile`
   and `--compile --cuda-graphs`, as subprocesses (`--jobs` at once: compiling is CPU work), with
   training from a third of the run and SQT switched on at two thirds (alpha changes mid-run). Each
   must finish, and a `--cuda-graphs` run must not say that inductor replays no graph. Its rate is
   the last third's steps per second, wall clock (compilation and the switch behind it).
2. In-process, TD3's compiled update (with CUDA graphs where there is CUDA) against eager's, from
   the same states and random streams while alpha changes: metrics and parameters to round-off.
3. A run stopped by SIGTERM at half its steps and resumed with `--resume` finishes, and its
   evaluations are compared with a straight run's (bit for bit on a CPU; on a GPU as far as its
   kernels are deterministic: said, not failed).

Exit 1 on any failure or skipped graph. Without CUDA the CUDA parts are skipped, saying so, and the
rest runs on the CPU (tests/test_device_check.py runs that mode, small, so this script cannot rot).
"""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import td3_sqt  # noqa: E402

Script = Literal["td3", "td7", "maxmin", "redq"]
Variant = Literal["eager", "compile", "cuda_graphs"]
FLAGS = {"eager": ["--no-compile"], "compile": ["--compile"], "cuda_graphs": ["--compile", "--cuda-graphs"]}
SKIPPED = "skipping cudagraph"  # inductor's log of a CUDA graph it skips, which --cuda-graphs turns on


@dataclass
class Config:
    scripts: tuple[Script, ...] = ("td3", "td7", "maxmin", "redq")
    """the scripts run"""
    variants: tuple[Variant, ...] = ("eager", "compile", "cuda_graphs")
    """eager, --compile, --compile --cuda-graphs (CUDA only)"""
    steps: int = 3000
    """environment steps of each run (REDQ: a third of them: its 20 updates per step)"""
    jobs: int = 4
    """runs at once"""
    equality: bool = True
    """the in-process check of TD3's compiled update against eager's"""
    resume: bool = True
    """the SIGTERM + --resume round trip"""
    resume_steps: int = 1200
    """steps of the round trip's runs"""
    out: str | None = None
    """also write the table into this file"""


def run_script(script: str, variant: str, steps: int, device_flag: list[str], folder: Path) -> dict:
    """One run as a subprocess; its rate over the last third, or what went wrong."""
    steps = steps // 3 if script == "redq" else steps
    third = steps // 3
    run_dir = folder / f"{script}_{variant}"
    argv = [sys.executable, str(ROOT / f"{script}_sqt.py"), "--env-id", "Hopper-v5", "--total-timesteps", str(steps),
            "--learning-starts", str(third), "--t-switch", str(2 * third), "--alpha", "0.5", "--eval-freq", str(third),
            "--eval-episodes", "1", "--checkpoint-freq", "0", "--run-dir", str(run_dir), *FLAGS[variant],
            *device_flag]  # fmt: skip
    t0 = time.time()
    done = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT)
    out = {"script": script, "variant": variant, "steps": steps, "wall_s": time.time() - t0, "ok": done.returncode == 0}
    if done.returncode != 0:
        out["error"] = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return out
    if SKIPPED in done.stderr:
        out["ok"], out["error"] = False, next(line for line in done.stderr.splitlines() if SKIPPED in line)
    rows = list(csv.DictReader((run_dir / "evaluations.csv").open()))
    (start,), (end,) = [[float(r["wall_time_s"]) for r in rows if int(r["step"]) == s] for s in (2 * third, steps)]
    out["rate"] = (steps - 2 * third) / max(end - start, 1e-9)
    return out


def equality_check(device: torch.device, updates: int = 24) -> list[str]:
    """TD3's compiled update (CUDA graphs on CUDA) from eager's state at every update, the same batch
    and random draws, alpha 0 then 0.3 and 0.7: its metrics and parameters against eager's."""
    problems = []
    graphs = device.type == "cuda"
    args = dict(batch_size=256)
    eager = td3_sqt.TD3(11, 3, -np.ones(3), np.ones(3), td3_sqt.Args(**args), device)
    fast = td3_sqt.TD3(11, 3, -np.ones(3), np.ones(3), td3_sqt.Args(**args, compile=True, cuda_graphs=graphs), device)
    rb = td3_sqt.ReplayBuffer(11, 3, 2000, device)
    rng = np.random.default_rng(0)
    for _ in range(2000):
        rb.add(rng.normal(size=11), rng.uniform(-1, 1, 3), rng.normal(), rng.normal(size=11), rng.random() < 0.05)
    for i in range(updates):
        fast.load_state_dict({k: v for k, v in eager.state_dict().items()})  # networks, optimizers, counter
        for opt in ("actor_optimizer", "q_optimizer"):  # own moments, not eager's (load_state_dict shares them)
            for state in getattr(fast, opt).state.values():
                for key in ("exp_avg", "exp_avg_sq", "step"):
                    state[key] = state[key].clone()
        alpha = 0.0 if i < updates // 3 else 0.3 if i < 2 * updates // 3 else 0.7
        batch = rb.sample(256)
        cpu, cuda = torch.get_rng_state(), torch.cuda.get_rng_state(device) if graphs else None
        expected = {k: v.item() for k, v in eager.update(batch, alpha).items()}
        torch.set_rng_state(cpu)
        if graphs:
            torch.cuda.set_rng_state(cuda, device)
        got = {k: v.item() for k, v in fast.update(batch, alpha).items()}
        for key, value in expected.items():
            if abs(got[key] - value) > 1e-4 * max(1.0, abs(value)):
                problems.append(f"update {i}: {key} {got[key]:.6g} against eager's {value:.6g}")
        for name in ("actor", "qf", "actor_target", "qf_target"):
            for (key, x), y in zip(getattr(eager, name).state_dict().items(), getattr(fast, name).state_dict().values(),
                                   strict=True):  # fmt: skip
                if not torch.allclose(x, y, rtol=1e-4, atol=1e-5):
                    problems.append(f"update {i}: {name}.{key} apart by {(x - y).abs().max().item():.3g}")
    return problems[:5]


def resume_check(device_flag: list[str], folder: Path, steps: int = 1200) -> tuple[bool, str]:
    """TD3: SIGTERM at half the steps (the test env's hook), --resume to the end, against a straight run."""
    env = {**os.environ, "PYTHONPATH": str(ROOT / "tests")}
    common_flags = ["--env-id", "sqt_test_envs:HookedHopper-v0", "--total-timesteps", str(steps), "--learning-starts",
                    str(steps // 4), "--t-switch", str(steps // 2 + 100), "--alpha", "0.5", "--eval-freq",
                    str(steps // 4), "--eval-episodes", "1", "--checkpoint-freq", str(steps), *device_flag]  # fmt: skip
    script = [sys.executable, str(ROOT / "td3_sqt.py")]
    straight, stopped = folder / "straight", folder / "stopped"
    quiet = dict(capture_output=True, text=True)
    one = subprocess.run([*script, *common_flags, "--run-dir", str(straight)], **quiet, env=env)
    hooked = {**env, "SQT_TEST_HOOK": f"signal:{steps // 2 + 7}:SIGTERM"}
    two = subprocess.run([*script, *common_flags, "--run-dir", str(stopped)], **quiet, env=hooked)
    if one.returncode != 0 or two.returncode != 143:
        return False, f"straight run exit {one.returncode}, stopped run exit {two.returncode} (expected 0, 143)"
    three = subprocess.run([*script, "--resume", str(stopped)], capture_output=True, text=True, env=env)
    if three.returncode != 0:
        return False, f"--resume exit {three.returncode}: {(three.stderr.strip().splitlines() or [''])[-1]}"

    def rows(d: Path) -> list[dict]:
        reader = csv.DictReader((d / "evaluations.csv").open())
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in reader]

    if rows(stopped) == rows(straight):
        return True, "resumed run equal to the straight one"
    return True, "resumed run finished; its evaluations differ from the straight run's"


def main(cfg: Config) -> int:
    cuda = torch.cuda.is_available()
    device = torch.device("cuda" if cuda else "cpu")
    device_flag = [] if cuda else ["--no-cuda"]
    name = torch.cuda.get_device_name() if cuda else "no CUDA device: the CPU"
    print(f"device check on {name}; torch {torch.__version__}", flush=True)
    variants = [v for v in cfg.variants if cuda or v != "cuda_graphs"]
    if cfg.jobs < 1 or cfg.steps < 9 or cfg.resume_steps < 16:
        print(f"error: --jobs must be at least 1, --steps 9, --resume-steps 16; got {cfg.jobs}, {cfg.steps}, "
              f"{cfg.resume_steps}", file=sys.stderr)  # fmt: skip
        return 2
    if not variants and not cfg.resume:
        print(
            f"error: nothing to check: --variants {' '.join(cfg.variants)} needs CUDA, and --no-resume", file=sys.stderr
        )
        return 2
    if not cuda:
        print("  no CUDA device: the CUDA parts are skipped (--cuda-graphs runs, the graphs in the equality "
              "check); the rest runs on the CPU", flush=True)  # fmt: skip
    failures, lines = 0, []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        jobs = [(s, v) for s in cfg.scripts for v in variants]
        with ThreadPoolExecutor(cfg.jobs) as pool:
            results = list(pool.map(lambda job: run_script(*job, cfg.steps, device_flag, folder), jobs))
        lines += ["| script | variant | steps | steps/s (last third) | wall s | result |",
                  "|---|---|---:|---:|---:|---|"]  # fmt: skip
        if not jobs:
            lines.append(f"| (none: --variants {' '.join(cfg.variants)} needs CUDA) | | | | | |")
        for r in results:
            rate = f"{r['rate']:.1f}" if "rate" in r else ""
            lines.append(f"| {r['script']}_sqt.py | {r['variant']} | {r['steps']} | {rate} | {r['wall_s']:.0f} | "
                         f"{'ok' if r['ok'] else 'FAILED: ' + r.get('error', '')} |")  # fmt: skip
            failures += not r["ok"]
        if cfg.equality and "compile" not in cfg.variants:
            lines.append("\nTD3 compiled against eager: skipped (no --compile variant asked for)")
        if cfg.equality and "compile" in cfg.variants:
            problems = equality_check(device)
            what = "--compile --cuda-graphs" if cuda else "--compile (no CUDA: without graphs)"
            lines.append(f"\nTD3 {what} update against eager's, alpha changing: "
                         + ("equal to round-off" if not problems else "FAILED: " + "; ".join(problems)))  # fmt: skip
            failures += bool(problems)
        if cfg.resume:
            ok, text = resume_check(device_flag, folder / "resume", cfg.resume_steps)
            lines.append(f"\nSIGTERM + --resume on {device.type}: " + ("ok, " if ok else "FAILED: ") + text)
            failures += not ok
        shutil.rmtree(folder, ignore_errors=True)
    text = "\n".join(lines)
    print(text, flush=True)
    if cfg.out:
        Path(cfg.out).write_text(f"device check on {name}; torch {torch.__version__}\n\n{text}\n")
    print(f"{'all checks passed' if not failures else f'{failures} check(s) FAILED'}", flush=True)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(Config)))
