"""The batched critic ensemble (`redq_sqt.Critic`, one baddbmm per layer for all N critics) against
a Python loop over N separate nn.Linear critics with the same shapes: one critic update (forward,
summed MSE, backward, fused Adam step) and one no-grad target forward, at Hopper-v5's sizes.

    python benchmarks/ensemble.py                        # N = 10 and 3, batch 256, 1 thread
    python benchmarks/ensemble.py --num-qs 10 20 --batch-size 512

Run it on an otherwise idle machine: the figures are wall-clock times.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn as nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import run_state  # noqa: E402

import redq_sqt  # noqa: E402


@dataclass
class Config:
    num_qs: list[int] = field(default_factory=lambda: [10, 3])
    """ensemble sizes to time"""
    batch_size: int = 256
    """minibatch size"""
    obs_dim: int = 11
    """observation size (Hopper-v5)"""
    act_dim: int = 3
    """action size (Hopper-v5)"""
    reps: int = 200
    """timed repetitions (after 20 warm-up ones)"""
    torch_threads: int = 1
    """torch CPU threads"""
    cuda: bool = False
    """time on the GPU when there is one"""


class LoopCritic(nn.Module):
    """N ordinary critics, evaluated one after another: (N, B, 1)."""

    def __init__(self, obs_dim: int, act_dim: int, num_q: int):
        super().__init__()
        self.members = nn.ModuleList(
            nn.Sequential(
                nn.Linear(obs_dim + act_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1)
            )  # fmt: skip
            for _ in range(num_q)
        )

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], dim=-1)
        return torch.stack([member(x) for member in self.members])


def time_ms(fn, reps: int, device: torch.device) -> float:
    for _ in range(20):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) / reps * 1000


def bench(critic: nn.Module, cfg: Config, device: torch.device) -> tuple[float, float]:
    """(ms per critic update, ms per no-grad forward)."""
    g = torch.Generator(device=device).manual_seed(0)
    obs = torch.randn(cfg.batch_size, cfg.obs_dim, device=device, generator=g)
    act = torch.rand(cfg.batch_size, cfg.act_dim, device=device, generator=g) * 2 - 1
    y = torch.randn(cfg.batch_size, 1, device=device, generator=g)
    optimizer = torch.optim.Adam(critic.parameters(), lr=3e-4, fused=True)

    def update() -> None:
        loss = ((critic(obs, act) - y) ** 2).mean(dim=(1, 2)).sum()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    @torch.no_grad()
    def forward() -> None:
        critic(obs, act)

    return time_ms(update, cfg.reps, device), time_ms(forward, cfg.reps, device)


def main(cfg: Config) -> None:
    run_state.at_least_one(cfg, "reps", "batch_size", "obs_dim", "act_dim")
    torch.set_num_threads(cfg.torch_threads)
    device = torch.device("cuda" if cfg.cuda and torch.cuda.is_available() else "cpu")
    print(f"device {device}, batch {cfg.batch_size}, {cfg.torch_threads} thread(s); ms per call")
    print("| N | update, batched | update, loop | speed-up | forward, batched | forward, loop | speed-up |")
    print("|---|---|---|---|---|---|---|")
    for num_q in cfg.num_qs:
        torch.manual_seed(0)
        batched = redq_sqt.Critic(cfg.obs_dim, cfg.act_dim, num_q).to(device)
        loop = LoopCritic(cfg.obs_dim, cfg.act_dim, num_q).to(device)
        (bu, bf), (lu, lf) = bench(batched, cfg, device), bench(loop, cfg, device)
        print(f"| {num_q} | {bu:.2f} | {lu:.2f} | {lu / bu:.2f}x | {bf:.2f} | {lf:.2f} | {lf / bf:.2f}x |",
              flush=True)  # fmt: skip


if __name__ == "__main__":
    run_state.cli(main, Config)
