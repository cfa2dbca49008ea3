"""Time one TD7 training step (encoder, critic, LAP priorities, actor every 2nd step), back to back:

- `reference`: benchmarks/references.py's port of the authors' `TD7.py` + `buffer.py` (one
  nn.Linear per head on `torch.cat` inputs, float64 numpy buffer copied to torch per sample, LAP by
  cumsum + searchsorted over the whole buffer, `loss.backward()` through critic and encoders in
  the actor step).
- `td7_sqt`: `td7_sqt.TD7.update`, eager.
- `td7_sqt --compile`: the same with `Args(compile=True)`.

The variants run in one process, alternating blocks of updates, so a shared machine's drift hits
all of them alike; the table gives the fastest and the median block.

    python benchmarks/td7_update.py                       # Hopper-v5 sizes, 1 thread
    python benchmarks/td7_update.py --buffer 1000000 --no-compile
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import references  # noqa: E402
import run_state  # noqa: E402

import td7_sqt  # noqa: E402


@dataclass
class Config:
    obs_dim: int = 11
    """Hopper-v5's observation size"""
    act_dim: int = 3
    """Hopper-v5's action size"""
    buffer: int = 100_000
    """transitions stored (the reference's LAP cumsum runs over all of them)"""
    blocks: int = 12
    """timed blocks per variant"""
    block_updates: int = 10
    """updates per block"""
    compile: bool = True
    """also time td7_sqt with --compile (about half a minute to compile first)"""
    torch_threads: int = 1
    """torch CPU threads"""


def reference(cfg: Config) -> references.TD7Reference:
    """The authors' update (benchmarks/references.py) on a buffer of random transitions."""
    ref = references.TD7Reference(cfg.obs_dim, cfg.act_dim, cfg.buffer)
    rng = np.random.default_rng(0)
    buf = ref.replay_buffer
    buf.state[:], buf.next_state[:] = rng.normal(size=buf.state.shape), rng.normal(size=buf.next_state.shape)
    buf.action[:], buf.reward[:] = rng.uniform(-1, 1, buf.action.shape), rng.normal(size=buf.reward.shape)
    buf.not_done[:] = 1.0
    buf.priority[:] = 1.0
    buf.size = cfg.buffer
    return ref


def ours(cfg: Config, compile_: bool):
    rb = td7_sqt.LAPBuffer(cfg.obs_dim, cfg.act_dim, cfg.buffer, torch.device("cpu"))
    rng = np.random.default_rng(0)
    rb.obs.copy_(torch.from_numpy(rng.normal(size=(cfg.buffer, cfg.obs_dim)).astype(np.float32)))
    rb.next_obs.copy_(torch.from_numpy(rng.normal(size=(cfg.buffer, cfg.obs_dim)).astype(np.float32)))
    rb.actions.uniform_(-1, 1)
    rb.rewards.normal_()
    rb.size = cfg.buffer
    rb.tree.update(torch.arange(cfg.buffer), torch.ones(cfg.buffer))
    args = td7_sqt.Args(compile=compile_)
    agent = td7_sqt.TD7(cfg.obs_dim, cfg.act_dim, -np.ones(cfg.act_dim), np.ones(cfg.act_dim), rb, args,
                        torch.device("cpu"))  # fmt: skip
    return lambda: agent.update(rb.sample(args.batch_size), 0.01)


def main(cfg: Config) -> None:
    run_state.at_least_one(cfg, "blocks", "block_updates", "buffer")
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(0)
    torch.set_flush_denormal(True)  # as the scripts' updates run; fresh networks have none anyway
    variants = {"reference (authors' structure)": reference(cfg).train, "td7_sqt": ours(cfg, False)}
    if cfg.compile:
        variants["td7_sqt --compile"] = ours(cfg, True)
    for name, step in variants.items():  # warm-up (and compilation), not timed
        t0 = time.perf_counter()
        for _ in range(50):
            step()
        print(f"{name}: warm-up {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(cfg.blocks):
        for name, step in variants.items():
            t0 = time.perf_counter()
            for _ in range(cfg.block_updates):
                step()
            times[name].append((time.perf_counter() - t0) / cfg.block_updates * 1e3)
    base = np.median(times["reference (authors' structure)"])
    print(f"| variant ({cfg.torch_threads} thread(s), buffer {cfg.buffer:,}) | fastest ms/update | "
          "median ms/update | reference / variant (medians) |")  # fmt: skip
    print("|---|---|---|---|")
    for name, ts in times.items():
        print(f"| {name} | {min(ts):.1f} | {np.median(ts):.1f} | {base / np.median(ts):.2f}x |")


if __name__ == "__main__":
    run_state.cli(main, Config)
