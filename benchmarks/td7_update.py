"""Time one TD7 training step (encoder, critic, LAP priorities, actor every 2nd step), back to back:

- `reference`: a straightforward port of the authors' `TD7.py` + `buffer.py` (one nn.Linear per head
  on `torch.cat` inputs, float64 numpy buffer copied to torch per sample, LAP by cumsum +
  searchsorted over the whole buffer, `loss.backward()` through critic and encoders in the
  actor step). For timing only: it is not used anywhere else.
- `td7_sqt`: `td7_sqt.TD7.update`, eager.
- `td7_sqt --compile`: the same with `Args(compile=True)`.

The variants run in one process, alternating blocks of updates, so a shared machine's drift hits
all of them alike; the table gives the fastest and the median block.

    python benchmarks/td7_update.py                       # Hopper-v5 sizes, 1 thread
    python benchmarks/td7_update.py --buffer 1000000 --no-compile
"""

from __future__ import annotations

import copy
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import td7_sqt  # noqa: E402
from td7_sqt import avg_l1_norm  # noqa: E402  (the authors' AvgL1Norm, the same function)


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


class RefActor(nn.Module):
    def __init__(self, sd: int, ad: int, zs_dim: int = 256, hdim: int = 256):
        super().__init__()
        self.l0, self.l1 = nn.Linear(sd, hdim), nn.Linear(zs_dim + hdim, hdim)
        self.l2, self.l3 = nn.Linear(hdim, hdim), nn.Linear(hdim, ad)

    def forward(self, state: torch.Tensor, zs: torch.Tensor) -> torch.Tensor:
        a = torch.cat([avg_l1_norm(self.l0(state)), zs], 1)
        return torch.tanh(self.l3(F.relu(self.l2(F.relu(self.l1(a))))))


class RefEncoder(nn.Module):
    def __init__(self, sd: int, ad: int, zs_dim: int = 256, hdim: int = 256):
        super().__init__()
        self.zs1, self.zs2, self.zs3 = nn.Linear(sd, hdim), nn.Linear(hdim, hdim), nn.Linear(hdim, zs_dim)
        self.zsa1, self.zsa2 = nn.Linear(zs_dim + ad, hdim), nn.Linear(hdim, hdim)
        self.zsa3 = nn.Linear(hdim, zs_dim)

    def zs(self, state: torch.Tensor) -> torch.Tensor:
        return avg_l1_norm(self.zs3(F.elu(self.zs2(F.elu(self.zs1(state))))))

    def zsa(self, zs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.zsa3(F.elu(self.zsa2(F.elu(self.zsa1(torch.cat([zs, action], 1))))))


class RefCritic(nn.Module):
    def __init__(self, sd: int, ad: int, zs_dim: int = 256, hdim: int = 256):
        super().__init__()
        self.q01, self.q1 = nn.Linear(sd + ad, hdim), nn.Linear(2 * zs_dim + hdim, hdim)
        self.q2, self.q3 = nn.Linear(hdim, hdim), nn.Linear(hdim, 1)
        self.q02, self.q4 = nn.Linear(sd + ad, hdim), nn.Linear(2 * zs_dim + hdim, hdim)
        self.q5, self.q6 = nn.Linear(hdim, hdim), nn.Linear(hdim, 1)

    def forward(self, state, action, zsa, zs) -> torch.Tensor:
        sa, embeddings = torch.cat([state, action], 1), torch.cat([zsa, zs], 1)
        q1 = F.elu(self.q1(torch.cat([avg_l1_norm(self.q01(sa)), embeddings], 1)))
        q1 = self.q3(F.elu(self.q2(q1)))
        q2 = F.elu(self.q4(torch.cat([avg_l1_norm(self.q02(sa)), embeddings], 1)))
        q2 = self.q6(F.elu(self.q5(q2)))
        return torch.cat([q1, q2], 1)


class Reference:
    """The authors' `Agent.train` and `LAP` buffer, minus checkpoints (not part of an update)."""

    def __init__(self, sd: int, ad: int, size: int):
        self.actor = RefActor(sd, ad)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic = RefCritic(sd, ad)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=3e-4)
        self.critic_target = copy.deepcopy(self.critic)
        self.encoder = RefEncoder(sd, ad)
        self.encoder_optimizer = torch.optim.Adam(self.encoder.parameters(), lr=3e-4)
        self.fixed_encoder = copy.deepcopy(self.encoder)
        self.fixed_encoder_target = copy.deepcopy(self.encoder)
        rng = np.random.default_rng(0)
        self.state, self.next_state = rng.normal(size=(size, sd)), rng.normal(size=(size, sd))
        self.action, self.reward = rng.uniform(-1, 1, (size, ad)), rng.normal(size=(size, 1))
        self.not_done = np.ones((size, 1))
        self.priority = torch.ones(size)
        self.max, self.min, self.max_target, self.min_target = -1e8, 1e8, 0.0, 0.0
        self.training_steps = 0

    def sample(self, batch_size: int = 256):
        csum = torch.cumsum(self.priority, 0)
        val = torch.rand(size=(batch_size,)) * csum[-1]
        self.ind = torch.searchsorted(csum, val).cpu().data.numpy()
        return tuple(
            torch.tensor(x[self.ind], dtype=torch.float)
            for x in (self.state, self.action, self.next_state, self.reward, self.not_done)
        )

    def train(self) -> None:
        self.training_steps += 1
        state, action, next_state, reward, not_done = self.sample()
        with torch.no_grad():
            next_zs = self.encoder.zs(next_state)
        encoder_loss = F.mse_loss(self.encoder.zsa(self.encoder.zs(state), action), next_zs)
        self.encoder_optimizer.zero_grad()
        encoder_loss.backward()
        self.encoder_optimizer.step()
        with torch.no_grad():
            fixed_target_zs = self.fixed_encoder_target.zs(next_state)
            noise = (torch.randn_like(action) * 0.2).clamp(-0.5, 0.5)
            next_action = (self.actor_target(next_state, fixed_target_zs) + noise).clamp(-1, 1)
            fixed_target_zsa = self.fixed_encoder_target.zsa(fixed_target_zs, next_action)
            q_target = self.critic_target(next_state, next_action, fixed_target_zsa, fixed_target_zs)
            q_target = q_target.min(1, keepdim=True)[0]
            q_target = reward + not_done * 0.99 * q_target.clamp(self.min_target, self.max_target)
            self.max, self.min = max(self.max, float(q_target.max())), min(self.min, float(q_target.min()))
            fixed_zs = self.fixed_encoder.zs(state)
            fixed_zsa = self.fixed_encoder.zsa(fixed_zs, action)
        q = self.critic(state, action, fixed_zsa, fixed_zs)
        td_loss = (q - q_target).abs()
        critic_loss = torch.where(td_loss < 1.0, 0.5 * td_loss.pow(2), td_loss).sum(1).mean()
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        priority = td_loss.max(1)[0].clamp(min=1.0).pow(0.4)
        self.priority[self.ind] = priority.reshape(-1).detach()
        if self.training_steps % 2 == 0:
            actor = self.actor(state, fixed_zs)
            q = self.critic(state, actor, self.fixed_encoder.zsa(fixed_zs, actor), fixed_zs)
            actor_loss = -q.mean()
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()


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
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(0)
    reference = Reference(cfg.obs_dim, cfg.act_dim, cfg.buffer)
    variants = {"reference (authors' structure)": reference.train, "td7_sqt": ours(cfg, False)}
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
    main(tyro.cli(Config))
