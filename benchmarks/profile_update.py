"""Where an update's time goes: one script's training step (TD3/TD7/MaxMin: one update; REDQ: its
utd_ratio critic updates and one actor update), split into the matmul kernels, the other kernels
(elementwise passes, reductions, casts), the optimizer (Adam, Polyak, zero_grad) and the rest
(Python, dispatch, autograd's bookkeeping), with the matmuls' FLOPs and the rate they ran at
against this core's sgemm rate, measured in the same run.

    python benchmarks/profile_update.py --script td3
    python benchmarks/profile_update.py --script redq --start state --compile
    python benchmarks/profile_update.py --script td7 --start state --snapshot state_0010000.pt --no-flush-denormal

The total is CPU time without the profiler; the split is the profiler's per-operator self times as
shares of the profiled step (its own overhead lands in "rest", so read the split as approximate).
The matmul rate is the FLOPs over that scaled matmul time. With --compile, inductor's C++ kernels
are recorded too (its cpp.enable_kernel_profile): the fused kernels, the matmuls the compiled
code calls (aoti_torch_cpu_*mm*), and the compiled code's own entry (dynamo's guards and cache
lookup, the wrapper around each graph) each get a row.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))

import run_state  # noqa: E402
import throughput  # noqa: E402

MATMULS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"}
COMPILED_MATMULS = {f"aoti_torch_cpu_{op}_out" for op in ("mm", "addmm", "bmm", "baddbmm")}  # --compile's calls
COMPILED_ENTRY = ("TorchDynamo Cache Lookup", "Torch-Compiled Region", "## Call CompiledFxGraph", "AOTDispatcher")
OPTIMIZER = {"aten::_fused_adam_", "aten::lerp_", "aten::_foreach_lerp_", "Optimizer.step#Adam.step",
             "Optimizer.zero_grad#Adam.zero_grad"}  # fmt: skip


@dataclass
class Config:
    script: Literal["td3", "td7", "maxmin", "redq"] = "td3"
    """the script profiled: td3, td7, maxmin or redq"""
    start: Literal["fresh", "state"] = "fresh"
    """fresh or state (a snapshot of benchmarks/run_state.py)"""
    snapshot: str = "state_final.pt"
    """with --start state: the snapshot in runs/bench_state/<script>/"""
    compile: bool = False
    """profile the script with --compile"""
    bf16: bool = False
    """profile the script with --bf16"""
    flush_denormal: bool = True
    """flush denormals to zero, as the scripts' steps do"""
    steps: int = 20
    """training steps timed (REDQ: fewer suffice)"""


def main(cfg: Config) -> None:
    run_state.at_least_one(cfg, "steps")
    throughput.common.check_speed_flags(cfg.compile or None, cfg.bf16, False, False)  # as the scripts refuse them
    torch.set_num_threads(1)
    if not cfg.flush_denormal:  # common.Step flushes around each step: gradual underflow there too
        throughput.common.denormals_flushed = contextlib.nullcontext
    overrides = {"alpha": 0.01, "torch_threads": 1}
    if cfg.compile:
        overrides["compile"] = True
        torch._inductor.config.cpp.enable_kernel_profile = True  # else the compiled kernels are one opaque call
    if cfg.bf16:
        overrides["bf16"] = True
    if cfg.start == "state":
        _, agent, rb, args = run_state.load_state(run_state.STATE_DIR / cfg.script / cfg.snapshot, **overrides)
    else:
        config = throughput.Config(scripts=[cfg.script])
        _, agent, rb, args = throughput.build_start(cfg.script, cfg.start, config, overrides)
    rows = args.batch_size * getattr(args, "utd_ratio", 1)

    def step() -> None:
        agent.update(rb.sample(rows), 0.01)

    steps = cfg.steps + cfg.steps % 2  # TD3/TD7 update the actor every second step
    for _ in range(max(4, steps // 2)):  # warm-up, compilation
        step()
    totals = []
    for _ in range(5):
        t0 = time.process_time()
        for _ in range(steps):
            step()
        totals.append((time.process_time() - t0) / steps * 1e3)
    total = float(np.median(totals))
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step()
    profiled_wall = (time.perf_counter() - t0) / steps * 1e3
    # The profiler's times are wall-clock (on a shared core they include the time others held it)
    # and carry its own overhead: its shares of the profiled step, scaled to the unprofiled CPU time.
    scale = total / profiled_wall
    split: dict[str, float] = defaultdict(float)
    for event in prof.key_averages():
        ms = event.self_cpu_time_total / steps / 1e3 * scale
        if event.key in MATMULS or event.key in COMPILED_MATMULS:
            split["matmul kernels"] += ms
        elif event.key in OPTIMIZER or "cpp_fused__foreach" in event.key:  # inductor's fused Adam and Polyak
            split["optimizer (Adam, Polyak, zero_grad)"] += ms
        elif "cpp_fused" in event.key:
            split["compiled fused kernels (elementwise, reductions)"] += ms
        elif event.key.startswith(COMPILED_ENTRY):
            split["compiled code's entry (guards, graph wrappers)"] += ms
        elif event.key.startswith("aten::"):
            split["other kernels (elementwise, reductions, copies)"] += ms
    profiled = sum(split.values())
    # The same FLOPs counted eagerly: dynamo does not compile under a dispatch mode such as
    # FlopCounterMode (the compiled steps, fullgraph, would raise).
    with torch.compiler.set_stance("force_eager"), FlopCounterMode(display=False) as counter:
        for _ in range(2):
            step()
    flops = counter.get_total_flops() / 2
    peak = throughput.sgemm_gflops()
    variant = " ".join(f"--{k}" for k in ("compile", "bf16") if getattr(cfg, k)) or "eager"
    print(f"load: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{cfg.script}_sqt.py {variant}, {cfg.start} start, denormals {'flushed' if cfg.flush_denormal else 'IEEE'}: "
          f"{total:.2f} ms per training step (CPU time, median of 5 x {steps}; range "
          f"{min(totals):.2f}-{max(totals):.2f}), {flops / 1e9:.3f} GFLOP of matmuls")  # fmt: skip
    print("| part | ms per step | share |")
    print("|---|---|---|")
    for name, ms in sorted(split.items(), key=lambda kv: -kv[1]):
        print(f"| {name} | {ms:.2f} | {100 * ms / total:.0f}% |")
    print(f"| rest (Python, dispatch, autograd, profiler) | {max(total - profiled, 0):.2f} | "
          f"{100 * max(total - profiled, 0) / total:.0f}% |")  # fmt: skip
    mm = split["matmul kernels"]
    if mm:
        floor = flops / peak / 1e6
        print(
            f"matmul kernels at {flops / mm / 1e6:.0f} GFLOP/s; this core's sgemm (256^3, hot): {peak:.0f} GFLOP/s; "
            f"all FLOPs at that rate: {floor:.2f} ms = {100 * floor / total:.0f}% of the step"
        )


if __name__ == "__main__":
    run_state.cli(main, Config)
