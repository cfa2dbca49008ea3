"""Training throughput of each script against its reference (benchmarks/references.py: ports of the
authors' code), timed back to back in one process: environment steps per second of the training
phase (act, step Hopper-v5, store, train), one torch thread.

Every variant runs from the same start, in blocks that alternate (script, reference, script
--alpha 0, script --compile, ...), `--pairs` rounds of them, so the machine's drift hits all
alike; the table gives medians and ranges over the rounds, and each ratio is the median of the
per-round ratios. Two starts per script:

- `fresh`: a new agent, a buffer of `learning_starts` random transitions (the first steps of a run);
- `state`: a real run's state from benchmarks/run_state.py (trained networks and Adam states, a
  buffer of real transitions, LAP priorities), when `runs/bench_state/<script>/state_final.pt` exists.

`% roofline` is the script's FLOPs per environment step (torch.utils.flop_counter, matmuls) at
its measured steps/s, over the single-thread sgemm rate of this core (256x256x256 float32
matmuls, measured in the same run before each script): the share of the time the work could take
at the core's peak.

    python benchmarks/throughput.py                          # docs/speed.md's tables (about an hour)
    python benchmarks/throughput.py --scripts td3 --pairs 3 --starts fresh
    python benchmarks/throughput.py --scripts td7 --variants eager compile

SQT is on in every variant (alpha 0.01 from step 0) except `alpha0` (SQT's overhead: alpha 0 vs
0.01). Run it on an otherwise idle machine, and read ratios, not absolute figures.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import references  # noqa: E402
import run_state  # noqa: E402

import common  # noqa: E402

# Environment steps per timed block: about 3-6 s each at this machine's speed.
BLOCK_STEPS = {"td3": 600, "td7": 100, "maxmin": 300, "redq": 8}
SCRIPTS = list(BLOCK_STEPS)


@dataclass
class Config:
    scripts: list[Literal["td3", "td7", "maxmin", "redq"]] = field(default_factory=lambda: list(SCRIPTS))
    """which scripts to time: td3, td7, maxmin, redq"""
    variants: list[Literal["eager", "alpha0", "compile", "bf16", "bf16_compile"]] = field(
        default_factory=lambda: ["eager", "alpha0", "compile", "bf16", "bf16_compile"]
    )
    """script variants timed beside the reference: eager (the default), alpha0 (--alpha 0), compile
    (--compile), bf16 (--bf16), bf16_compile (--bf16 --compile); those a script lacks are skipped, and
    the bf16 ones where the scripts refuse --bf16 (a CPU without native bfloat16: SQT_FORCE_BF16=1 times them)"""
    starts: list[Literal["fresh", "state"]] = field(default_factory=lambda: ["fresh", "state"])
    """fresh (a new agent) and/or state (runs/bench_state/<script>/state_final.pt)"""
    pairs: int = 5
    """rounds of alternating blocks"""
    block_scale: float = 1.0
    """multiplies the steps per block (BLOCK_STEPS)"""
    learning_starts: int = 5000
    """random transitions in the fresh start's buffer"""
    env_id: str = "Hopper-v5"
    """environment"""
    torch_threads: int = 1
    """torch CPU threads"""
    state_dir: Path = run_state.STATE_DIR
    """where benchmarks/run_state.py saved the run states"""
    device: Literal["cpu", "cuda"] = "cpu"
    """the training device of scripts and references; cuda: blocks timed by the wall clock, each ended
    by a synchronize (CPU time leaves out the GPU's)"""


DEVICE = torch.device("cpu")  # main() sets it from --device


def clock() -> float:
    """CPU time on the CPU (with one thread the same as wall time on an idle core; on a shared one it
    leaves out the time others held it); on CUDA the wall clock after the device's queued work."""
    if DEVICE.type == "cuda":
        torch.cuda.synchronize()
        return time.perf_counter()
    return time.process_time()


def sgemm_gflops(reps: int = 300) -> float:
    """The device's float32 matmul rate at the scripts' layer size (256 x 256 x 256), best of 5."""
    a, b = torch.randn(256, 256, device=DEVICE), torch.randn(256, 256, device=DEVICE)
    best = 0.0
    for _ in range(5):
        t0 = clock()  # as the blocks
        for _ in range(reps):
            torch.mm(a, b)
        best = max(best, 2 * 256**3 * reps / (clock() - t0) / 1e9)
    return best


class Runner:
    """One variant: an agent, its own copy of the environment and its observation; `block(n)` plays
    and trains n steps and returns the CPU seconds they took (time.process_time: with one thread the
    same as wall time on an idle core; on a shared one it leaves out the time others held it)."""

    def __init__(self, env_id: str, act, train_step, seed: int):
        self.env = common.make_env(env_id)
        self.obs, _ = self.env.reset(seed=seed)
        self.act, self.train_step = act, train_step

    def one_step(self) -> None:
        action = self.act(self.obs)
        next_obs, reward, terminated, truncated, _ = self.env.step(action)
        self.train_step(self.obs, action, reward, next_obs, terminated)
        self.obs = next_obs
        if terminated or truncated:
            self.obs, _ = self.env.reset()

    def block(self, n: int) -> float:
        t0 = clock()
        for _ in range(n):
            self.one_step()
        return clock() - t0


def script_runner(algo: str, module, agent, rb, args, env_id: str, seed: int) -> Runner:
    """The script's own agent and buffer, acting and storing as its `train` loop does (one update
    per step for TD3, TD7, MaxMin; REDQ's utd_ratio updates from one sample)."""
    rng = np.random.default_rng(seed)
    device = DEVICE
    alpha = args.alpha
    if algo == "td3":
        low, high = agent.action_low.cpu().numpy(), agent.action_high.cpu().numpy()
        scale = (high - low) / 2

        @torch.no_grad()
        def act(obs):
            noise = rng.normal(0.0, args.exploration_noise, size=len(low)) * scale
            action = agent.actor.act(torch.as_tensor(obs, dtype=torch.float32, device=device)).cpu().numpy()
            return (action + noise).clip(low, high)

        def train_step(obs, action, reward, next_obs, terminated):
            rb.add(obs, action, reward, next_obs, terminated)
            agent.update(rb.sample(args.batch_size), alpha)

    elif algo == "td7":
        policy = agent.policy

        @torch.no_grad()
        def act(obs):
            s = (torch.as_tensor(obs, dtype=torch.float32, device=device)[None] - policy.obs_mean) / policy.obs_std
            action = policy(s)[0].cpu().numpy()
            return (action + rng.normal(0.0, args.exploration_noise, size=len(action))).clip(-1.0, 1.0)

        def train_step(obs, action, reward, next_obs, terminated):
            rb.add(obs, action, reward, next_obs, terminated)
            agent.update(rb.sample(args.batch_size), alpha)

    else:

        @torch.no_grad()
        def act(obs):
            return agent.actor.act(torch.as_tensor(obs, dtype=torch.float32, device=device), False).cpu().numpy()

        def train_step(obs, action, reward, next_obs, terminated):
            rb.add(obs, action, reward, next_obs, terminated)
            agent.update(rb.sample(args.batch_size * args.utd_ratio), alpha)

    return Runner(env_id, act, train_step, seed)


def reference_for(algo: str, agent, rb, args, obs_dim: int, act_dim: int, capacity: int):
    alpha = args.alpha
    if algo == "td3":
        ref = references.TD3Reference(obs_dim, act_dim, 1.0, capacity, alpha)
    elif algo == "td7":
        ref = references.TD7Reference(obs_dim, act_dim, capacity, alpha)
    else:
        num_min = args.num_q if algo == "maxmin" else args.num_min
        ref = references.REDQReference(obs_dim, act_dim, 1.0, capacity, args.num_q, num_min, args.utd_ratio,
                                       agent.target_entropy, alpha)  # fmt: skip
    ref.load_from(agent, rb)
    return ref


def build_start(algo: str, start: str, cfg: Config, overrides: dict):
    """(module, agent, rb, args) of the start, the Args replaced by `overrides`."""
    if algo == "redq":  # REDQ's online 20 (the script resolves its default None so); its state is built at 1
        overrides = {"utd_ratio": 20, **overrides}
    if start == "state":
        path = cfg.state_dir / algo / "state_final.pt"
        module, agent, rb, args = run_state.load_state(path, DEVICE, **overrides)
        return module, agent, rb, args
    module = importlib.import_module(f"{algo}_sqt")
    fields = {f.name for f in dataclasses.fields(module.Args)}
    args = module.Args(env_id=cfg.env_id, **{k: v for k, v in overrides.items() if k in fields})
    env = common.make_env(cfg.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    device = DEVICE
    capacity = cfg.learning_starts + 200_000
    if algo == "td7":
        rb = module.LAPBuffer(obs_dim, act_dim, capacity, device)
        agent = module.TD7(obs_dim, act_dim, low, high, rb, args, device)
    else:
        rb = module.ReplayBuffer(obs_dim, act_dim, capacity, device)
        if algo == "td3":
            agent = module.TD3(obs_dim, act_dim, low, high, args, device)
        else:
            cls = module.MaxMin if algo == "maxmin" else module.REDQ
            agent = cls(obs_dim, act_dim, low, high, args, device, common.target_entropy(cfg.env_id, act_dim)[0])
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(cfg.learning_starts):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rb.add(obs, action, reward, next_obs, terminated)
        obs = next_obs if not (terminated or truncated) else env.reset()[0]
    return module, agent, rb, args


VARIANT_ARGS = {
    "eager": {"alpha": 0.01},
    "alpha0": {"alpha": 0.0},
    "compile": {"alpha": 0.01, "compile": True},
    "bf16": {"alpha": 0.01, "bf16": True},
    "bf16_compile": {"alpha": 0.01, "bf16": True, "compile": True},
}


def flops_per_step(runner: Runner, steps: int) -> float:
    with FlopCounterMode(display=False) as counter:
        runner.block(steps)
    return counter.get_total_flops() / steps


def time_algo(algo: str, start: str, cfg: Config) -> list[str]:
    module = importlib.import_module(f"{algo}_sqt")
    fields = {f.name for f in dataclasses.fields(module.Args)}
    variants = [v for v in cfg.variants if all(k in fields for k in VARIANT_ARGS[v])]
    runners: dict[str, Runner] = {}
    flops = None
    for variant in ["eager", *[v for v in variants if v != "eager"]]:
        overrides = {**VARIANT_ARGS[variant], "torch_threads": cfg.torch_threads}
        overrides = {k: v for k, v in overrides.items() if k in fields}
        _, agent, rb, args = build_start(algo, start, cfg, overrides)
        runners[variant] = script_runner(algo, module, agent, rb, args, cfg.env_id, seed=1)
        if variant == "eager":
            ref = reference_for(algo, agent, rb, args, rb.obs.shape[1], rb.actions.shape[1],
                                rb.capacity + 200_000)  # fmt: skip
            runners["reference"] = Runner(cfg.env_id, ref.act, ref.step, seed=1)
            # FLOPs of one step (TD3/TD7: two, for the actor step every second update), on a copy
            counted = script_runner(algo, module, copy.deepcopy(agent), copy.deepcopy(rb), args, cfg.env_id, 1)
            flops = flops_per_step(counted, 1 if algo in ("maxmin", "redq") else 2)
    n = max(2, int(BLOCK_STEPS[algo] * cfg.block_scale) // 2 * 2)
    order = ["eager", "reference", *[v for v in runners if v not in ("eager", "reference")]]
    for name in order:  # warm-up (and compilation), not timed
        t0 = time.perf_counter()
        runners[name].block(max(2, n // 4) if "compile" not in name else max(4, n // 2))
        print(f"  {algo}/{start} {name}: warm-up {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    rates: dict[str, list[float]] = {name: [] for name in order}
    gflops = [sgemm_gflops()]
    for _ in range(cfg.pairs):
        for name in order:
            rates[name].append(n / runners[name].block(n))
        gflops.append(sgemm_gflops(100))
    peak = float(np.median(gflops))
    rows = []
    ref_rates = np.array(rates["reference"])
    for name in order:
        r = np.array(rates[name])
        ratio = r / ref_rates
        label = {"eager": f"{algo}_sqt.py", "reference": "reference"}.get(name, f"{algo}_sqt.py {name}")
        roof = "" if name == "reference" or flops is None else f"{100 * np.median(r) * flops / (peak * 1e9):.0f}%"
        ratio_txt = f"{np.median(ratio):.2f}x ({ratio.min():.2f}-{ratio.max():.2f})"
        if name in ("reference", "alpha0"):  # the reference runs SQT: alpha0 is compared in the overhead row
            ratio_txt = "1" if name == "reference" else "(see SQT overhead)"
        rows.append(f"| {label} | {start} | {np.median(r):.1f} ({r.min():.1f}-{r.max():.1f}) | {ratio_txt} | {roof} |")
    if "alpha0" in rates:
        overhead = np.array(rates["alpha0"]) / np.array(rates["eager"]) - 1
        rows.append(f"| SQT overhead ({algo}, alpha 0.01 vs 0) | {start} | | {100 * np.median(overhead):+.1f}% "
                    f"({100 * overhead.min():+.1f} to {100 * overhead.max():+.1f}) | |")  # fmt: skip
    rows.append(f"| ({algo}: {flops / 1e6:.0f} MFLOP per env step; sgemm {peak:.0f} GFLOP/s, range "
                f"{min(gflops):.0f}-{max(gflops):.0f}; {n} steps per block) | | | | |")  # fmt: skip
    return rows


def main(cfg: Config) -> None:
    global DEVICE
    if cfg.pairs < 1 or cfg.block_scale <= 0:
        raise common.ConfigError(
            f"--pairs must be at least 1 and --block-scale above 0, got {cfg.pairs}, {cfg.block_scale}"
        )
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise common.ConfigError("--device cuda: torch sees no CUDA device here")
    for word, flags in (("compile", {"compile_": True}), ("bf16", {"bf16": True})):
        try:  # a variant the scripts would refuse on this machine is skipped, in their words
            if any(word in v for v in cfg.variants):
                common.check_speed_flags(**{"compile_": None, "bf16": False, "cuda_graphs": False, **flags},
                                         cuda=cfg.device == "cuda")  # fmt: skip
        except common.ConfigError as err:
            print(f"{word} variants skipped: {err}", flush=True)
            cfg = dataclasses.replace(cfg, variants=[v for v in cfg.variants if word not in v])
    DEVICE = torch.device(cfg.device)
    torch.set_default_device(DEVICE)  # the references' tensors, as their own code's .to(device)
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(0)
    np.random.seed(0)
    print(f"load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} (1, 5, 15 min); "
          f"torch {torch.__version__}, {cfg.torch_threads} thread(s), {cfg.pairs} rounds", flush=True)  # fmt: skip
    print("| variant | start | env steps/s, median (range) | vs reference, median (range) | % fp32 roofline |")
    print("|---|---|---|---|---|", flush=True)
    for algo in cfg.scripts:
        for start in cfg.starts:
            if start == "state" and not (cfg.state_dir / algo / "state_final.pt").exists():
                print(f"| {algo} | state | (no {cfg.state_dir / algo / 'state_final.pt'}: run benchmarks/run_state.py) "
                      "| | |", flush=True)  # fmt: skip
                continue
            for row in time_algo(algo, start, cfg):
                print(row, flush=True)
    print(f"load after: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}", flush=True)


if __name__ == "__main__":
    run_state.cli(main, Config)
