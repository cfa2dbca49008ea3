"""TD7 + SQT: TD7 (Fujimoto et al., 2023: SALE, LAP, value clipping, policy checkpoints) with the Std
Q-target of "Conservative Reinforcement Learning by Q-function Disagreement"; offline, TD7's own
behavior-cloning variant with the same target.

    y = r + gamma * (1 - done) * clip(min_i Q'_i(s', a') - alpha * std[B], lo, hi)   (--sqt-form bootstrap)

std[B] (paper eq. 10) comes from the two target heads at the same (s', a'). The penalty sits inside
the bootstrap and before TD7's value clip (a clip the paper's eq. 7 omits), as in the SQT authors' code, so
a terminal transition carries none; the running min/max that set the next [lo, hi] track this final target.
`--sqt-form eq11` is the paper's eq. 11, the penalty outside (adding the (1 - done) that eq. 11 leaves out)
and after the clip:
y = r + gamma * (1 - done) * clip(min_i Q'_i(s', a'), lo, hi) - alpha * std[B].

Online:   python td7_sqt.py --env-id Hopper-v5            (alpha, t_switch from the paper's tables)
Plain TD7: python td7_sqt.py --env-id Hopper-v5 --alpha 0
Offline:  python td7_sqt.py --offline --dataset hopper_medium-v2.hdf5
Resume:   python td7_sqt.py --resume runs/<run>        (exactly where it stopped; docs/long-runs.md)
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import common

ALGORITHM = "TD7"
SCRIPT = Path(__file__).name
Range = common.Range  # each numeric flag's valid values, checked before a run starts
CHECKPOINT_NOTE = (
    "TD7 evaluates its checkpoint policy (TD7 paper, Sec. 5), which changes only when an assessed policy "
    "becomes the checkpoint: until the first one, and between two, evaluations repeat the same returns"
)


@dataclass
class Args(common.RunArgs):
    # The generic flags (seed, device, speed, logging, outputs, checkpoints, evaluation) are
    # common.RunArgs'; here the script's defaults of some, then the algorithm's, SQT's and offline's.
    exp_name: str = "td7_sqt"
    """the name of this experiment, part of the run directory's name"""
    # TD7's steps are slower than TD3's, so checkpoints can come more often (what one costs: docs/long-runs.md).
    checkpoint_freq: int = 5_000
    """steps between checkpoint.pt's (not TD7's policy checkpoints), also at the end and on SIGTERM/Ctrl-C; 0: none"""

    # --- TD7 (authors' hyperparameters) ---
    env_id: str | None = None
    """the environment id; None: Hopper-v5 online, the dataset's environment offline"""
    total_timesteps: Annotated[int, Range(1)] = 1_000_000
    """environment steps online, gradient steps offline (the SQT paper's 1e6; TD7's own code runs 5e6)"""
    learning_rate: Annotated[float, Range(0, low_open=True)] = 3e-4
    """Adam learning rate of encoder, actor and critic"""
    buffer_size: Annotated[int, Range(1)] = 1_000_000
    """replay buffer capacity"""
    gamma: Annotated[float, Range(0, 1)] = 0.99
    """discount factor"""
    batch_size: Annotated[int, Range(1)] = 256
    """minibatch size"""
    learning_starts: Annotated[int, Range(0)] = 25_000
    """random-action steps; the policy acts from the next episode end (with checkpoints, trains from the one after)"""
    exploration_noise: Annotated[float, Range(0)] = 0.1
    """std of the Gaussian exploration noise, in the agent's [-1, 1] action space (units of max_action)"""
    policy_noise: Annotated[float, Range(0)] = 0.2
    """std of the target policy smoothing noise, in the agent's [-1, 1] action space (units of max_action)"""
    noise_clip: Annotated[float, Range(0)] = 0.5
    """clip of the target policy smoothing noise, in the agent's [-1, 1] action space (units of max_action)"""
    policy_frequency: Annotated[int, Range(1)] = 2
    """critic updates per actor update"""
    target_update_rate: Annotated[int, Range(1)] = 250
    """training steps between hard target copies, encoder copies, LAP max-priority and clip refreshes"""
    lap_alpha: Annotated[float, Range(0)] = 0.4
    """LAP's priority exponent: priority = max(|td|, min_priority) ** lap_alpha"""
    min_priority: Annotated[float, Range(0, low_open=True)] = 1.0
    """LAP's priority floor, also the Huber loss's switch point"""
    zs_dim: Annotated[int, Range(1)] = 256
    """width of the SALE embeddings zs and zsa"""
    hidden_dim: Annotated[int, Range(1)] = 256
    """width of the hidden layers of encoders, critic and actor"""
    use_checkpoints: bool = True
    """policy checkpoints (online only): train in bursts at episode ends, evaluate the checkpoint"""
    max_eps_when_checkpointing: Annotated[int, Range(1)] = 20
    """assessment episodes per checkpoint after steps_before_checkpointing (1 before)"""
    steps_before_checkpointing: Annotated[int, Range(0)] = 750_000
    """training steps after which assessment uses max_eps_when_checkpointing episodes"""
    reset_weight: Annotated[float, Range(0, 1)] = 0.9
    """factor on the best checkpoint's minimum return at the switch to longer assessments"""

    # --- SQT ---
    alpha: Annotated[float | Literal["auto"] | None, Range(0)] = None
    """SQT coefficient; None: Table 6's, else 1; 0: plain TD7; auto: from the critic's bias (docs/auto-alpha.md)"""
    t_switch: Annotated[int | None, Range(0)] = None
    """environment step at which SQT starts (offline: gradient step); None: Table 5's, else 100,000 (--alpha auto: 0)"""
    alpha_ramp_steps: Annotated[int, Range(0)] = 0
    """ramp alpha linearly from 0 over this many steps after t_switch; 0 jumps, as in the paper"""
    sqt_form: Literal["bootstrap", "eq11"] = "bootstrap"
    """bootstrap: SQT's penalty inside gamma * (1 - done) (the authors' code); eq11: outside (the paper's eq. 11)"""

    # --- offline (TD7's behavior-cloning variant) ---
    offline: bool = False
    """train on a fixed dataset with a behavior-cloning actor loss (TD7's policy checkpoints are online only)"""
    dataset: str | None = None
    """D4RL HDF5 file, Minari dataset id, or Minari dataset directory"""
    bc_alpha: Annotated[float, Range(0)] = 0.1
    """TD7's lambda: the actor loss adds bc_alpha * mean|Q| (detached) * (pi(s) - a)^2"""
    normalize_states: bool = False
    """normalize states by the dataset's mean and std + 1e-3 (offline; TD3+BC's; TD7's authors do not)"""


# ---------------------------------------------------------------------------------------------
# Networks (TD7 paper, Appendix: SALE encoders, critic and actor)
# ---------------------------------------------------------------------------------------------
def avg_l1_norm(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """TD7's AvgL1Norm: x divided by the mean of |x| over its last dimension (floored at eps)."""
    return x / x.abs().mean(-1, keepdim=True).clamp(min=eps)


class PartsLinear(nn.Module):
    """A linear layer on a concatenation `[x_1, ..., x_k]`, one weight block per input: autograd
    differentiates a `torch.cat` as a whole, so an input that needs no gradient (TD7 concatenates
    learned features with fixed-encoder embeddings everywhere) would still get its input gradient
    computed; block by block it gets none. Initialized like one `nn.Linear` on the concatenation,
    U(+-1/sqrt(total width)). With `num_q`, that many independent layers in one batched matmul,
    (N, B, out); a (B, in) input is shared by all members (a stride-0 view, not a copy)."""

    def __init__(self, in_features: Sequence[int], out_features: int, num_q: int | None = None):
        super().__init__()
        bound = sum(in_features) ** -0.5
        lead = () if num_q is None else (num_q,)
        self.weights = nn.ParameterList(
            [nn.Parameter(torch.empty(*lead, n, out_features).uniform_(-bound, bound)) for n in in_features]
        )
        bias_shape = (out_features,) if num_q is None else (num_q, 1, out_features)
        self.bias = nn.Parameter(torch.empty(bias_shape).uniform_(-bound, bound))

    def forward(self, *parts: torch.Tensor, partial: torch.Tensor | None = None) -> torch.Tensor:
        """The layer on `parts`. Fewer parts than blocks: the leading blocks only (a `partial`);
        with `partial` given, `parts` are the trailing inputs and `partial` stands for the rest."""
        out = self.bias if partial is None else partial
        offset = 0 if partial is None else len(self.weights) - len(parts)
        for i, x in enumerate(parts):
            w = self.weights[offset + i]
            if w.dim() == 3:
                out = torch.baddbmm(out, x.expand(len(w), *x.shape) if x.dim() == 2 else x, w)
            else:
                out = torch.addmm(out, x, w)
        return out


class Encoder(nn.Module):
    """SALE: state encoder f(s) = zs (AvgL1Norm on the output) and state-action encoder
    g(zs, a) = zsa (not normalized), each 3 layers with ELU between."""

    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden_dim: int):
        super().__init__()
        self.zs1 = nn.Linear(obs_dim, hidden_dim)
        self.zs2 = nn.Linear(hidden_dim, hidden_dim)
        self.zs3 = nn.Linear(hidden_dim, zs_dim)
        self.zsa1 = PartsLinear((zs_dim, act_dim), hidden_dim)
        self.zsa2 = nn.Linear(hidden_dim, hidden_dim)
        self.zsa3 = nn.Linear(hidden_dim, zs_dim)

    def zs(self, obs: torch.Tensor) -> torch.Tensor:
        return avg_l1_norm(self.zs3(F.elu(self.zs2(F.elu(self.zs1(obs))))))

    def zsa(self, zs: torch.Tensor, action: torch.Tensor, zs_term: torch.Tensor | None = None) -> torch.Tensor:
        """g(zs, a). `zs_term = self.zsa1(zs)` when already computed: the actor step reuses the one
        of the critic step (same fixed encoder, same zs)."""
        x = self.zsa1(action, partial=self.zsa1(zs) if zs_term is None else zs_term)
        return self.zsa3(F.elu(self.zsa2(F.elu(x))))


class Actor(nn.Module):
    """pi(s, zs): Linear(s) -> AvgL1Norm, concat zs, 2 ReLU layers of hidden_dim (256), tanh; actions in [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden_dim: int):
        super().__init__()
        self.l0 = nn.Linear(obs_dim, hidden_dim)
        self.l1 = PartsLinear((hidden_dim, zs_dim), hidden_dim)
        self.l2 = nn.Linear(hidden_dim, hidden_dim)
        self.l3 = nn.Linear(hidden_dim, act_dim)

    def forward(self, obs: torch.Tensor, zs: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.l1(avg_l1_norm(self.l0(obs)), zs))
        return torch.tanh(common.float32_layer(self.l3, F.relu(self.l2(x))))


class Critic(nn.Module):
    """TD7's two critic heads in one call: Linear(s, a) -> AvgL1Norm, concat [zsa, zs], 2 ELU layers
    of hidden_dim (256), 1. Output (2, B, 1), heads on dim 0 (the layout `sqt_std` takes)."""

    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden_dim: int, num_q: int = 2):
        super().__init__()
        self.q0 = PartsLinear((obs_dim, act_dim), hidden_dim, num_q)
        self.q1 = PartsLinear((hidden_dim, zs_dim, zs_dim), hidden_dim, num_q)
        self.q2 = PartsLinear((hidden_dim,), hidden_dim, num_q)
        self.q3 = PartsLinear((hidden_dim,), 1, num_q)

    def forward(self, obs: torch.Tensor, act: torch.Tensor, zsa: torch.Tensor, zs: torch.Tensor) -> torch.Tensor:
        x = F.elu(self.q1(avg_l1_norm(self.q0(obs, act)), zsa, zs))
        return common.float32_layer(self.q3, F.elu(self.q2(x)))


class Policy(nn.Module):
    """What acts and is evaluated: an actor with the encoder whose zs it reads, plus the maps from
    raw observations (offline state normalization) and to the environment's action bounds."""

    def __init__(self, encoder: Encoder, actor: Actor, obs_dim: int, action_low, action_high):
        super().__init__()
        self.encoder, self.actor = encoder, actor
        act_dim = actor.l3.out_features
        low = torch.as_tensor(action_low, dtype=torch.float32).expand(act_dim)
        high = torch.as_tensor(action_high, dtype=torch.float32).expand(act_dim)
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Buffer-space states -> actions in [-1, 1]."""
        return self.actor(obs, self.encoder.zs(obs))

    @torch.no_grad()
    def act(self, raw_obs: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Raw observations, one (obs_dim,) or a batch (B, obs_dim) -> environment actions."""
        raw_obs = torch.as_tensor(raw_obs, dtype=torch.float32, device=self.obs_mean.device)  # a MuJoCo env's float64
        actions = self((raw_obs.reshape(-1, raw_obs.shape[-1]) - self.obs_mean) / self.obs_std)  # the layers take 2-D
        return (actions * self.action_scale + self.action_bias).reshape(*raw_obs.shape[:-1], -1)


# ---------------------------------------------------------------------------------------------
# LAP replay buffer (Fujimoto et al., 2020)
# ---------------------------------------------------------------------------------------------
class SumTree:
    """Priorities in the leaves of a `branching`-ary tree of float32 tensors, each node the sum of
    its children. Sampling proportionally to priority and writing a batch of priorities take a few
    tensor ops per level (3 levels at 1e6 transitions), where TD7's cumsum over the whole buffer
    costs a pass over every priority per step (docs/speed.md). Nodes are recomputed from their children,
    never incremented, so float32 round-off does not accumulate."""

    def __init__(self, capacity: int, device: torch.device, branching: int = 128):  # 3 levels for 1e6
        self.branching = branching
        depth = 1
        while branching**depth < capacity:
            depth += 1
        self.levels = [torch.zeros(branching**d, device=device) for d in range(depth + 1)]  # root first

    @property
    def leaves(self) -> torch.Tensor:
        return self.levels[-1]

    def update(self, idx: torch.Tensor, priority: torch.Tensor) -> None:
        # Duplicate indices: the last write wins, as in TD7's `priority[ind] = ...` (on a CPU); on
        # CUDA which of the writes to one index wins is unspecified, so every duplicate first takes
        # its last one's value (a stable sort, no host sync), and every parent is then recomputed.
        # A single index (rb.add's, every environment step) cannot repeat.
        if len(idx) > 1:
            idx, order = torch.sort(idx, stable=True)
            priority = priority[order][torch.searchsorted(idx, idx, right=True) - 1]
        self.leaves[idx] = priority
        for d in range(len(self.levels) - 2, -1, -1):
            idx = idx // self.branching
            self.levels[d][idx] = self.levels[d + 1].view(-1, self.branching)[idx].sum(1)

    def find(self, mass: torch.Tensor) -> torch.Tensor:
        """Leaf i with prefix(i) <= mass < prefix(i) + p_i, for each mass in [0, total): a leaf is hit
        with probability p_i / total when mass ~ U[0, total)."""
        idx = torch.zeros_like(mass, dtype=torch.long)
        for level in self.levels[1:]:
            children = level.view(-1, self.branching)[idx]  # (B, branching)
            csum = children.cumsum(1)
            j = (csum <= mass[:, None]).sum(1).clamp_(max=self.branching - 1)
            mass = mass - (csum - children).gather(1, j[:, None]).squeeze(1)
            idx = idx * self.branching + j
        return idx


class LAPBuffer:
    """float32 tensors on the training device; sampling proportional to priority (LAP). New
    transitions get the current max priority; `reset_max_priority` (every `--target-update-rate`
    training steps, 250) lowers it to the largest priority stored."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, device: torch.device):
        self.capacity, self.size, self.ptr = capacity, 0, 0
        self.obs = torch.zeros((capacity, obs_dim), device=device)
        self.actions = torch.zeros((capacity, act_dim), device=device)
        self.rewards = torch.zeros((capacity, 1), device=device)
        self.next_obs = torch.zeros((capacity, obs_dim), device=device)
        self.dones = torch.zeros((capacity, 1), device=device)
        self.tree = SumTree(capacity, device)
        self.max_priority = torch.ones((), device=device)  # a tensor: no .item() sync per step
        self.transfers = common.HostTransfers(device)
        self.dataset = False  # fill: the transitions are an offline dataset's, read again on resume

    @property
    def priority(self) -> torch.Tensor:
        return self.tree.leaves[: self.size]

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, done: bool):
        i, o, a = self.ptr, len(obs), len(action)
        # The transition in one copy to the device (on CUDA not waited for), then into its rows.
        row = self.transfers.to_device(np.concatenate([obs, action, next_obs, [reward, done]]))
        self.obs[i], self.actions[i], self.next_obs[i] = row[:o], row[o : o + a], row[o + a : -2]
        self.rewards[i], self.dones[i] = row[-2], row[-1]
        # Its index made on the device (torch.tensor([i]) would be a host-to-device copy).
        self.tree.update(torch.full((1,), i, device=self.obs.device), self.max_priority.view(1))
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> tuple[torch.Tensor, ...]:
        """(obs, actions, rewards, next_obs, dones, idx), idx for `update_priority`."""
        total = self.tree.levels[0][0]
        mass = torch.rand(batch_size, device=self.obs.device) * total
        # Round-off can land a draw a hair past the last stored leaf; it belongs to that leaf.
        idx = self.tree.find(mass).clamp_(max=self.size - 1)
        return self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.dones[idx], idx

    def update_priority(self, idx: torch.Tensor, priority: torch.Tensor) -> None:
        self.tree.update(idx, priority)
        self.max_priority = torch.maximum(self.max_priority, priority.max())

    def reset_max_priority(self) -> None:
        self.max_priority = self.priority.max()

    FIELDS = ("obs", "actions", "rewards", "next_obs", "dones")

    def state_dict(self) -> dict:
        """The filled part with the write position, its priorities (the tree's upper levels, small,
        as they are) and the max priority; of a dataset's buffer (offline) only these."""
        fields = {} if self.dataset else {name: common.filled(getattr(self, name), self.size) for name in self.FIELDS}
        return {
            "capacity": self.capacity,
            "size": self.size,
            "ptr": self.ptr,
            **fields,
            "priority": common.filled(self.tree.leaves, self.size),
            "tree": [level.cpu() for level in self.tree.levels[:-1]],
            "max_priority": self.max_priority,
        }

    def load_state_dict(self, state: dict) -> None:
        self.size = n = state["size"]
        for name in self.FIELDS:
            if name in state:
                getattr(self, name)[:n] = state[name]
        # A larger capacity (min(buffer_size, total_timesteps) of an extended run) means the buffer
        # never wrapped: it goes on after its last transition.
        self.ptr = state["ptr"] if state["capacity"] == self.capacity else n
        self.tree.leaves[:n] = state["priority"]
        if [len(level) for level in state["tree"]] == [len(level) for level in self.tree.levels[:-1]]:
            for level, saved in zip(self.tree.levels, state["tree"], strict=False):
                level.copy_(saved)
        else:  # a deeper tree (an extended run): its sums, from the leaves
            self.tree.update(torch.arange(n, device=self.obs.device), self.tree.leaves[:n].clone())
        self.max_priority = state["max_priority"].to(self.obs.device)

    def fill(self, data: common.OfflineDataset, actions: np.ndarray) -> None:
        """The dataset (capacity len(data)), `actions` mapped to [-1, 1]; every priority 1, as TD7 does."""
        columns = (data.observations, actions, data.rewards[:, None], data.next_observations, data.terminals[:, None])
        for name, column in zip(self.FIELDS, columns, strict=True):
            getattr(self, name).copy_(torch.from_numpy(column))
        self.size, self.dataset = len(data), True
        self.tree.update(torch.arange(self.size, device=self.obs.device), torch.ones(self.size, device=self.obs.device))


def lap_huber(td: torch.Tensor, min_priority: float = 1.0) -> torch.Tensor:
    """LAP's critic loss on |td| (heads on dim 0): 0.5 td^2 below min_priority, min_priority * td
    above, summed over the heads and averaged over the batch."""
    return torch.where(td < min_priority, 0.5 * td.pow(2), min_priority * td).sum(0).mean()


@torch.no_grad()
def lap_priority(td: torch.Tensor, min_priority: float, lap_alpha: float) -> torch.Tensor:
    """LAP's new priorities: the larger |td| of the heads, floored at min_priority, to the lap_alpha. (B,)"""
    return td.max(dim=0).values.clamp(min=min_priority).pow(lap_alpha).view(-1)


# ---------------------------------------------------------------------------------------------
# SQT
# ---------------------------------------------------------------------------------------------
@torch.no_grad()
def sqt_std(next_qs: torch.Tensor) -> torch.Tensor:
    """std[B] (paper eq. 10): the batch mean of the Bessel-corrected std across the critics (dim 0
    of `next_qs`, shape (N, B, 1)). A scalar, with no gradient; SQT's penalty is alpha times it."""
    return next_qs.std(dim=0).mean()


def sqt_coefficient(step: int, alpha: float, t_switch: int, ramp_steps: int) -> float:
    """The alpha in force at `step`: 0 before t_switch (TD7 bit for bit; paper Appendix), then
    alpha, or with `ramp_steps` a linear ramp from 0 at t_switch to alpha at t_switch + ramp_steps."""
    if step < t_switch:
        return 0.0
    if ramp_steps == 0:
        return alpha
    return alpha * min(1.0, (step - t_switch) / ramp_steps)


# ---------------------------------------------------------------------------------------------
# Policy checkpoints (TD7 paper, Sec. 5): which policy is kept, and when to train
# ---------------------------------------------------------------------------------------------
class Checkpointer:
    """TD7's checkpoint schedule, driven by the returns of the episodes the current policy plays.

    The current policy is assessed over `max_eps_before_update` episodes (1, then
    `max_eps_when_checkpointing` once training passes `steps_before_checkpointing`, when the best
    minimum is also scaled by `reset_weight`). An episode below the checkpoint's minimum return
    ends the assessment early; surviving it makes the current policy the checkpoint. Either way
    training follows: one update per environment step played since the last burst."""

    def __init__(
        self, max_eps_when_checkpointing: int = 20, steps_before_checkpointing: int = 750_000, reset_weight: float = 0.9
    ):
        self.max_eps_when_checkpointing = max_eps_when_checkpointing
        self.steps_before_checkpointing = steps_before_checkpointing
        self.reset_weight = reset_weight
        self.max_eps_before_update = 1
        self.best_min_return = -math.inf  # the checkpoint's minimum return (none yet)
        self._reset()

    def _reset(self) -> None:
        self.eps_since_update, self.timesteps_since_update, self.min_return = 0, 0, math.inf

    def end_episode(self, length: int, episode_return: float, training_steps: int) -> tuple[bool, int]:
        """Record one finished episode; returns (save the current policy as the checkpoint, number
        of training steps to run now). `training_steps` is the count before that burst."""
        self.eps_since_update += 1
        self.timesteps_since_update += length
        self.min_return = min(self.min_return, episode_return)
        if self.min_return < self.best_min_return:  # worse than the checkpoint: stop assessing
            save = False
        elif self.eps_since_update == self.max_eps_before_update:
            save = True
            self.best_min_return = self.min_return
        else:
            return False, 0
        updates = self.timesteps_since_update
        # TD7 checks `training_steps == steps_before_checkpointing` before each update of the burst;
        # its effect is first read at the next episode end, so applying it here is the same.
        if training_steps <= self.steps_before_checkpointing < training_steps + updates:
            self.best_min_return *= self.reset_weight
            self.max_eps_before_update = self.max_eps_when_checkpointing
        self._reset()
        return save, updates

    COUNTERS = ("max_eps_before_update", "best_min_return", "eps_since_update", "timesteps_since_update", "min_return")

    def state_dict(self) -> dict:
        return {name: getattr(self, name) for name in self.COUNTERS}

    def load_state_dict(self, state: dict) -> None:
        for name in self.COUNTERS:
            setattr(self, name, state[name])


# ---------------------------------------------------------------------------------------------
# The agent: one gradient step at a time
# ---------------------------------------------------------------------------------------------
class CriticLoss(NamedTuple):
    """TD7's critic loss and what the rest of its update reuses."""

    loss: torch.Tensor  # LAP's Huber loss to the SQT target
    qs: torch.Tensor  # Q(s, a) of both heads, (2, B, 1)
    td: torch.Tensor  # |Q - y|, for LAP's priorities
    target: torch.Tensor  # y, for the running target range of the value clip
    sqt_std: torch.Tensor  # std[B]
    fixed_zs: torch.Tensor  # the fixed encoder's zs of s, which the actor step reuses,
    zs_term: torch.Tensor  # and its term of g(zs, a)


class TD7:
    def __init__(
        self, obs_dim: int, act_dim: int, action_low, action_high, rb: LAPBuffer, args: Args, device: torch.device
    ):
        self.args, self.rb = args, rb
        zs_dim, hidden_dim = args.zs_dim, args.hidden_dim
        self.encoder = Encoder(obs_dim, act_dim, zs_dim, hidden_dim).to(device)
        self.fixed_encoder = copy.deepcopy(self.encoder).requires_grad_(False)  # used by actor and critic
        self.fixed_encoder_target = copy.deepcopy(self.encoder).requires_grad_(False)  # by their targets
        self.actor = Actor(obs_dim, act_dim, zs_dim, hidden_dim).to(device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.qf = Critic(obs_dim, act_dim, zs_dim, hidden_dim).to(device)
        self.qf_target = copy.deepcopy(self.qf).requires_grad_(False)
        self.policy = Policy(self.fixed_encoder, self.actor, obs_dim, action_low, action_high).to(device)
        self.checkpoint = copy.deepcopy(self.policy).requires_grad_(False)  # checkpoint actor + encoder
        lr = args.learning_rate
        self.encoder_optimizer = torch.optim.Adam(self.encoder.parameters(), lr=lr, fused=True)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=lr, fused=True)
        self.q_optimizer = torch.optim.Adam(self.qf.parameters(), lr=lr, fused=True)
        self.training_steps = 0
        # Value clipping: [value_min, value_max] in use, starting at [0, 0], refreshed every
        # target_update_rate steps from the running min/max of all targets computed so far.
        self.value_min = torch.zeros((), device=device)
        self.value_max = torch.zeros((), device=device)
        self.running_min = torch.full((), math.inf, device=device)
        self.running_max = torch.full((), -math.inf, device=device)
        self.bc_lambda = args.bc_alpha if args.offline else None
        # Speed: each optimizer step runs through its common.Step, which passes it its optimizers and
        # where --compile and --cuda-graphs wrap it; alpha reaches the critic step as a device tensor.
        self.encoder_update = common.Step(self.encoder_step, [self.encoder_optimizer], args)
        self.sqt_alpha = common.DeviceScalar(device)
        # The running bounds are updated in place inside the critic step: persistent state, as the
        # Adam moments are (a graph's outputs are overwritten by its next CUDA-graph replay).
        running = [self.sqt_alpha.tensor, self.running_min, self.running_max]
        self.critic_update = common.Step(self.critic_step, [self.q_optimizer], args, static=running)
        self.actor_update = common.Step(self.actor_step, [self.actor_optimizer], args)

    @torch.no_grad()
    def target(self, rewards, next_obs, dones, alpha: float | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The SQT target in --sqt-form's form, and std[B] of the two target heads at (s', a'), on
        TD7's target (paper eq. 7, with the fixed target encoder) and its value clip."""
        next_zs = self.fixed_encoder_target.zs(next_obs)
        noise = torch.randn((len(next_obs), self.actor.l3.out_features), device=next_obs.device)
        noise = (noise * self.args.policy_noise).clamp(-self.args.noise_clip, self.args.noise_clip)
        next_actions = (self.actor_target(next_obs, next_zs) + noise).clamp(-1.0, 1.0)
        next_zsa = self.fixed_encoder_target.zsa(next_zs, next_actions)
        next_qs = self.qf_target(next_obs, next_actions, next_zsa, next_zs)  # (2, B, 1)
        q_hat = next_qs.min(dim=0).values
        std = sqt_std(next_qs)  # std[B] (paper eq. 10)
        gamma, lo, hi = self.args.gamma, self.value_min, self.value_max
        if self.args.sqt_form == "bootstrap":  # the SQT authors' code: the clip after the penalty
            y = rewards + (1.0 - dones) * gamma * (q_hat - alpha * std).clamp(lo, hi)
        else:  # "eq11", the paper's eq. 11: the penalty after the clip
            y = rewards + (1.0 - dones) * gamma * q_hat.clamp(lo, hi) - alpha * std
        return y, std

    def encoder_loss(self, obs, actions, next_obs) -> torch.Tensor:
        """SALE's loss: g(f(s), a) regresses onto f(s') of the current encoder. With --bf16 the
        encoder runs in bfloat16, its zs and zsa too (cast here); losses stay float32."""
        with torch.no_grad():
            next_zs = self.encoder.zs(next_obs)
        zsa = self.encoder.zsa(self.encoder.zs(obs), actions)
        return F.mse_loss(zsa.float(), next_zs.float())

    def critic_loss(self, obs, actions, rewards, next_obs, dones, alpha: float | torch.Tensor) -> CriticLoss:
        """LAP Huber loss on the SQT target, with what the rest of the step reuses."""
        next_q_value, sqt_std = self.target(rewards, next_obs, dones, alpha)
        with torch.no_grad():
            fixed_zs = self.fixed_encoder.zs(obs)
            zs_term = self.fixed_encoder.zsa1(fixed_zs)
            fixed_zsa = self.fixed_encoder.zsa(fixed_zs, actions, zs_term)
        qs = self.qf(obs, actions, fixed_zsa, fixed_zs)
        td = (qs - next_q_value).abs()
        return CriticLoss(lap_huber(td, self.args.min_priority), qs, td, next_q_value, sqt_std, fixed_zs, zs_term)

    def actor_loss(self, obs, actions, fixed_zs, zs_term) -> torch.Tensor:
        """-Q(s, pi(s)), the mean of both heads (not Q1 as in TD3); offline plus TD7's BC term."""
        pi = self.actor(obs, fixed_zs)
        q_pi = self.qf(obs, pi, self.fixed_encoder.zsa(fixed_zs, pi, zs_term), fixed_zs)
        actor_loss = -q_pi.mean()
        if self.bc_lambda is not None:  # offline TD7: lambda * mean|Q| (detached) * BC
            actor_loss = actor_loss + self.bc_lambda * q_pi.abs().mean().detach() * F.mse_loss(pi, actions)
        return actor_loss

    # The three optimizer steps. `common.minimize` is an Adam step on the given optimizer's parameters
    # only: the actor's step computes no critic weight gradients (the fixed encoder is frozen for good).
    def encoder_step(self, obs, actions, next_obs, encoder_optimizer) -> torch.Tensor:
        encoder_loss = self.encoder_loss(obs, actions, next_obs)
        common.minimize(encoder_loss, encoder_optimizer)
        return encoder_loss.detach()

    def critic_step(self, obs, actions, rewards, next_obs, dones, alpha: torch.Tensor, q_optimizer) -> tuple:
        """The critic's step, with the running target range (in place) and the LAP priorities it sets."""
        c = self.critic_loss(obs, actions, rewards, next_obs, dones, alpha)
        common.minimize(c.loss, q_optimizer)
        with torch.no_grad():
            self.running_min.copy_(torch.minimum(self.running_min, c.target.min()))
            self.running_max.copy_(torch.maximum(self.running_max, c.target.max()))
        priority = lap_priority(c.td, self.args.min_priority, self.args.lap_alpha)
        return c.loss.detach(), c.qs.detach(), c.sqt_std, c.fixed_zs, c.zs_term, priority

    def actor_step(self, obs, actions, fixed_zs, zs_term, actor_optimizer) -> torch.Tensor:
        actor_loss = self.actor_loss(obs, actions, fixed_zs, zs_term)
        common.minimize(actor_loss, actor_optimizer)
        return actor_loss.detach()

    def update(self, batch: tuple[torch.Tensor, ...], alpha: float) -> dict[str, torch.Tensor]:
        """One TD7 training step: encoder, critic, LAP priorities, every `policy_frequency` steps the
        actor, every `target_update_rate` steps the copies. Returns detached metrics (tensors)."""
        args = self.args
        obs, actions, rewards, next_obs, dones, idx = batch
        self.training_steps += 1
        encoder_loss = self.encoder_update(obs, actions, next_obs)
        alpha_t = self.sqt_alpha.set(alpha)
        qf_loss, qs, sqt_std, fixed_zs, zs_term, priority = self.critic_update(
            obs, actions, rewards, next_obs, dones, alpha_t
        )
        self.rb.update_priority(idx, priority)
        metrics = {
            "losses/qf1_values": qs[0].mean(),
            "losses/qf2_values": qs[1].mean(),
            "losses/qf_loss": qf_loss,
            "losses/encoder_loss": encoder_loss,
            "losses/sqt_std": sqt_std,
            "losses/sqt_penalty": alpha_t * sqt_std,
            "charts/value_min": self.value_min.clone(),  # clones: the clip's bounds change in place
            "charts/value_max": self.value_max.clone(),
        }
        if self.training_steps % args.policy_frequency == 0:
            metrics["losses/actor_loss"] = self.actor_update(obs, actions, fixed_zs, zs_term)
        if self.training_steps % args.target_update_rate == 0:
            # Hard copies, in TD7's order: the fixed target takes the old fixed encoder before the
            # fixed encoder takes the current one.
            for target, source in (
                (self.actor_target, self.actor),
                (self.qf_target, self.qf),
                (self.fixed_encoder_target, self.fixed_encoder),
                (self.fixed_encoder, self.encoder),
            ):
                hard_update(target, source)
            self.rb.reset_max_priority()
            # Copies, not aliases: a compiled critic step would recompile for inputs that share memory.
            self.value_min.copy_(self.running_min)
            self.value_max.copy_(self.running_max)
        return metrics

    SAVED = (
        "encoder",
        "fixed_encoder",
        "fixed_encoder_target",
        "actor",
        "actor_target",
        "qf",
        "qf_target",
        "checkpoint",
        "encoder_optimizer",
        "actor_optimizer",
        "q_optimizer",
    )

    def state_dict(self) -> dict:
        value_clip = [self.value_min, self.value_max, self.running_min, self.running_max]
        return {
            **{name: getattr(self, name).state_dict() for name in self.SAVED},
            "training_steps": self.training_steps,
            "value_clip": value_clip,
        }

    def load_state_dict(self, state: dict) -> None:
        for name in self.SAVED:
            getattr(self, name).load_state_dict(state[name])
        self.training_steps = state["training_steps"]
        bounds = (self.value_min, self.value_max, self.running_min, self.running_max)
        for tensor, saved in zip(bounds, state["value_clip"], strict=True):  # in place: the steps read these
            tensor.copy_(saved)


@torch.no_grad()
def hard_update(target: nn.Module, source: nn.Module) -> None:
    target.load_state_dict(source.state_dict())  # in place: the compiled steps keep reading the same tensors


def load_actor(path: str | Path) -> Policy:
    """`policy = td7_sqt.load_actor("runs/<run>/model.pt")`, then `env.step(policy.act(obs).numpy())`:
    the evaluated actor with its encoder (the checkpoint when checkpoints were on)."""
    ckpt = common.load_model(path)
    obs_dim, act_dim, zs_dim, hidden_dim = ckpt["obs_dim"], ckpt["act_dim"], ckpt["zs_dim"], ckpt["hidden_dim"]
    policy = Policy(
        Encoder(obs_dim, act_dim, zs_dim, hidden_dim), Actor(obs_dim, act_dim, zs_dim, hidden_dim), obs_dim, -1.0, 1.0
    )
    policy.load_state_dict(ckpt["policy"])
    return policy


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------
class Training:
    """What TD7's loop carries across steps besides agent and buffer (its checkpoint's loop section):
    whether the policy acts yet (randomly until the first episode end after learning_starts), the
    policy checkpoints' `Checkpointer`, and what is left of a training burst. A burst can be 20,000
    updates (longer than a cluster's grace before SIGKILL): a signal stops it, its rest runs on resume."""

    def __init__(self, agent: TD7, run: common.Run, checkpointer: Checkpointer):
        self.agent, self.run, self.checkpointer = agent, run, checkpointer
        self.allow_train = run.args.offline
        self.left, self.alpha = 0, 0.0  # the updates of a burst a signal cut short, and their alpha

    def train(self, updates: int, alpha: float) -> None:
        """`updates` training steps at SQT coefficient `alpha`, unless a signal stops them."""
        self.left, self.alpha = updates, alpha
        while self.left and not self.run.stopping:
            self.run.observe(self.agent.update(self.agent.rb.sample(self.run.args.batch_size), alpha))
            self.left -= 1

    def state_dict(self) -> dict:
        return {
            "allow_train": self.allow_train,
            "checkpointer": self.checkpointer.state_dict(),
            "burst": [self.left, self.alpha],
        }

    def load_state_dict(self, loop: dict) -> None:
        self.allow_train, (self.left, self.alpha) = loop["allow_train"], loop["burst"]
        self.checkpointer.load_state_dict(loop["checkpointer"])


def train(args: Args) -> dict:
    """Train TD7+SQT (or offline TD7+SQT with --offline); returns the run's directory and results.
    With `args.resume` (see common.resume_args), continue that run from its checkpoint."""
    run = common.Run(args, ALGORITHM, SCRIPT)  # checks, --resume, seeds, env or dataset
    args = run.args  # with --compile decided
    if run.finished:
        return run.result()
    env, data, device, t_switch = run.env, run.data, run.device, run.t_switch
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    # Inside the agent actions live in [-1, 1] (TD7 divides by max_action); this maps any Box.
    action_scale, action_bias = (high - low) / 2, (high + low) / 2
    use_checkpoints = run.resolved["use_checkpoints"] = args.use_checkpoints and not args.offline  # none offline
    rb = LAPBuffer(obs_dim, act_dim, min(args.buffer_size, args.total_timesteps) if data is None else len(data), device)
    agent = TD7(obs_dim, act_dim, low, high, rb, args, device)
    if data is not None:
        if args.normalize_states:  # off by default: TD7's authors train on raw states
            data.normalize_states(agent.policy, agent.checkpoint)
        rb.fill(data, ((data.actions - action_bias) / action_scale).astype(np.float32))
    ckpt = Checkpointer(args.max_eps_when_checkpointing, args.steps_before_checkpointing, args.reset_weight)
    training = Training(agent, run, ckpt)  # with --resume, as the checkpoint left it (run.start)
    evaluated = agent.checkpoint if use_checkpoints else agent.policy  # TD7 evaluates the checkpoint
    rng = np.random.default_rng(args.seed)  # exploration noise

    def q_value(states: torch.Tensor, actions: torch.Tensor | None = None) -> torch.Tensor:
        """The critic (mean of the heads, fixed encoder) on the evaluated policy's actions (the
        evaluation's Q-bias), or on given ones in [-1, 1] (--alpha auto's)."""
        s = (states - evaluated.obs_mean) / evaluated.obs_std
        a = evaluated(s) if actions is None else actions
        zs = agent.fixed_encoder.zs(s)
        return agent.qf(s, a, agent.fixed_encoder.zsa(zs, a), zs).mean(dim=0)

    @torch.no_grad()
    def explore(obs: np.ndarray) -> np.ndarray:
        """The current actor with the fixed encoder, plus N(0, exploration_noise) in [-1, 1] space, clipped."""
        s = run.transfers.to_device(obs)[None] - agent.policy.obs_mean  # (on CUDA the action's copy is the step's sync)
        action = run.transfers.to_host(agent.policy(s / agent.policy.obs_std)[0])
        return (action + rng.normal(0.0, args.exploration_noise, size=act_dim)).clip(-1.0, 1.0)

    sizes = {"obs_dim": obs_dim, "act_dim": act_dim, "zs_dim": args.zs_dim, "hidden_dim": args.hidden_dim}
    model, notes = {"policy": evaluated, **sizes}, [CHECKPOINT_NOTE] if use_checkpoints else []
    obs = run.start(
        agent, rb, evaluated.act, q_value, rngs={"exploration": rng}, model=model, loop_state=training, notes=notes
    )

    def end_step(step: int) -> None:  # the schedule, after each step (and after a resumed burst's rest)
        if training.left:  # a signal cut the burst short: a checkpoint (if on); its rest and this end on resume
            run.stop(step)
        if run.log_due(step):
            run.log(step)
        if run.evaluation_due(step):
            run.evaluate(step)
        if run.stopping:  # SIGTERM or Ctrl-C: a checkpoint (if --checkpoint-freq > 0), then exit
            run.stop(step)
        if run.checkpoint_due(step):
            run.save_checkpoint(step)

    with run:
        if training.left:  # resumed inside a burst a signal cut short: its rest, then the end of its step
            training.train(training.left, training.alpha)
            end_step(run.start_step)
        for global_step in run.steps():
            # SQT's clock: environment steps online (with checkpoints, the count when a burst
            # starts), gradient steps offline (the same count there).
            alpha_t = sqt_coefficient(global_step, run.alpha, t_switch, args.alpha_ramp_steps)
            if args.offline:
                training.train(1, alpha_t)
            else:
                if training.allow_train:
                    action = explore(obs)
                    env_action = action * action_scale + action_bias
                else:
                    env_action = env.action_space.sample()
                    action = (env_action - action_bias) / action_scale
                next_obs, reward, terminated, truncated, _ = env.step(env_action)
                # A time limit is not a termination: bootstrap through it, from the true final state.
                rb.add(obs, action, reward, next_obs, terminated)
                if training.allow_train:  # the policy acted: --alpha auto's signal (nothing otherwise)
                    run.record(obs, action, reward)
                obs = next_obs
                if training.allow_train and not use_checkpoints:
                    training.train(1, alpha_t)
                if terminated or truncated:
                    run.end_episode(terminated)
                    if training.allow_train and use_checkpoints:
                        save, updates = ckpt.end_episode(env.episode_length, env.episode_return, agent.training_steps)
                        if save:
                            hard_update(agent.checkpoint, agent.policy)  # the current actor and fixed encoder
                            run.out.writer.add_scalar("charts/checkpoint_return", ckpt.best_min_return, global_step + 1)
                        training.train(updates, alpha_t)
                    if global_step >= run.learning_starts:
                        training.allow_train = True
                    obs, _ = env.reset()
            end_step(global_step + 1)
    return run.result()


def main(argv: list[str] | None = None) -> None:
    common.main(train, Args, SCRIPT, argv)


if __name__ == "__main__":
    main()
