"""TD7 + SQT: TD7 (Fujimoto et al., 2023: SALE, LAP, value clipping, policy checkpoints) with the Std
Q-target of "Conservative Reinforcement Learning by Q-function Disagreement"; offline, TD7's own
behavior-cloning variant with the same target.

    y = r + gamma * (1 - done) * clip(min_i Q'_i(s', a'), lo, hi) - alpha * std[B]   (paper eq. 7, 10-11)

The penalty comes from the two target heads at the same (s', a') and is subtracted after TD7's clip;
the running min/max that set the next [lo, hi] track this final target.

Online:   python td7_sqt.py --env-id Hopper-v5            (alpha, t_switch from the paper's tables)
Plain TD7: python td7_sqt.py --env-id Hopper-v5 --alpha 0
Offline:  python td7_sqt.py --offline --dataset hopper_medium-v2.hdf5
Resume:   python td7_sqt.py --resume runs/<run>        (exactly where it stopped; docs/long-runs.md)
"""

from __future__ import annotations

import copy
import math
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import common

ALGORITHM = "TD7"
SCRIPT = Path(__file__).name
LOG_EVERY = 1000  # steps between loss/SPS logs; each log calls .item(), a GPU sync
SUM_TREE_BRANCHING = 128  # 3 levels for 1e6 transitions: a sample or update is ~10 tensor ops per level
RECOMPILE_LIMIT = 64  # --compile: compiled variants of each step in one process, ~60 configurations (the agent)


@dataclass
class Args:
    # --- generic (CleanRL) ---
    exp_name: str = "td7_sqt"
    """the name of this experiment, part of the run directory's name"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda is used when available"""
    torch_threads: int = 1
    """torch CPU threads; 1 is fastest when several runs share a machine"""
    compile: bool = False
    """torch.compile each whole step (encoder, critic, actor: loss, gradients, Adam) into one graph: eager's update
    to float round-off, not bit for bit (docs/speed.md)"""
    bf16: bool = False
    """bfloat16 matmuls in the updates (float32 weights, outputs, targets, losses): other numerics; 1.3x on AMX"""
    cuda_graphs: bool = False
    """with --compile on CUDA, replay the compiled steps as CUDA graphs (reduce-overhead; untested, no GPU here)"""
    track: bool = False
    """if toggled, the run is tracked with Weights and Biases"""
    wandb_project_name: str = "sqt"
    """the wandb project name"""
    wandb_entity: str | None = None
    """the wandb entity (team)"""
    capture_video: bool = False
    """if toggled, the first episode of each evaluation is recorded to `videos/` (needs moviepy)"""
    save_model: bool = False
    """if toggled, the evaluated policy and the whole agent are saved to `model.pt` at the end"""
    run_dir: str | None = None
    """write the run into this new or empty directory; None: runs/{env_id}__{exp_name}__{seed}__{time}/"""
    # 5,000 steps: ~3 min of TD7 on Hopper; a checkpoint of 1e6 Hopper transitions writes in ~0.6 s, < 1%
    # of that (docs/long-runs.md). Humanoid-sized ones (2.9 GB, ~13 s): raise it ~5x.
    checkpoint_freq: int = 5_000
    """steps between full-state run checkpoints (checkpoint.pt, for --resume; not TD7's policy checkpoints),
    also at the end and on SIGTERM/Ctrl-C; 0: none"""
    resume: str | None = None
    """continue the run in this directory from its checkpoint.pt, exactly, with its config.json's settings"""

    # --- TD7 (authors' hyperparameters) ---
    env_id: str | None = None
    """the environment id (default Hopper-v5; offline: the dataset's environment)"""
    total_timesteps: int = 1_000_000
    """environment steps online, gradient steps offline"""
    learning_rate: float = 3e-4
    """Adam learning rate of encoder, actor and critic"""
    buffer_size: int = 1_000_000
    """replay buffer capacity"""
    gamma: float = 0.99
    """discount factor"""
    batch_size: int = 256
    """minibatch size"""
    learning_starts: int = 25_000
    """random-action steps before training starts (online; training starts at the next episode end)"""
    exploration_noise: float = 0.1
    """std of the Gaussian exploration noise, in the agent's [-1, 1] action space (units of max_action)"""
    policy_noise: float = 0.2
    """std of the target policy smoothing noise, in the agent's [-1, 1] action space (units of max_action)"""
    noise_clip: float = 0.5
    """clip of the target policy smoothing noise, in the agent's [-1, 1] action space (units of max_action)"""
    policy_frequency: int = 2
    """critic updates per actor update"""
    target_update_rate: int = 250
    """training steps between hard target copies, encoder copies, LAP max-priority and clip refreshes"""
    lap_alpha: float = 0.4
    """LAP's priority exponent: priority = max(|td|, min_priority) ** lap_alpha"""
    min_priority: float = 1.0
    """LAP's priority floor, also the Huber loss's switch point"""
    zs_dim: int = 256
    """width of the SALE embeddings zs and zsa"""
    hidden_dim: int = 256
    """width of the hidden layers of encoders, critic and actor"""
    use_checkpoints: bool = True
    """policy checkpoints (online only): train in bursts at episode ends, evaluate the checkpoint"""
    max_eps_when_checkpointing: int = 20
    """assessment episodes per checkpoint after steps_before_checkpointing (1 before)"""
    steps_before_checkpointing: int = 750_000
    """training steps after which assessment uses max_eps_when_checkpointing episodes"""
    reset_weight: float = 0.9
    """factor on the best checkpoint's minimum return at the switch to longer assessments"""

    # --- SQT ---
    alpha: float | None = None
    """SQT coefficient; None: the paper's Table 6 value; 0: plain TD7"""
    t_switch: int | None = None
    """step at which SQT starts (environment steps online, gradient steps offline); None: Table 5"""
    alpha_ramp_steps: int = 0
    """ramp alpha linearly from 0 over this many steps after t_switch; 0 jumps, as in the paper"""

    # --- offline (TD7's behavior-cloning variant) ---
    offline: bool = False
    """train on a fixed dataset (no checkpoints, BC term in the actor loss) instead of interacting"""
    dataset: str | None = None
    """D4RL HDF5 file, Minari dataset id, or Minari dataset directory"""
    bc_alpha: float = 0.1
    """TD7's lambda: the actor loss adds bc_alpha * mean|Q| (detached) * (pi(s) - a)^2"""
    normalize_states: bool = False
    """normalize states by the dataset's mean and std (offline; TD7's authors do not)"""

    # --- evaluation ---
    eval_freq: int = 5000
    """steps between evaluations (and one at step 0)"""
    eval_episodes: int = 10
    """deterministic episodes per evaluation"""


# The valid values of every numeric flag (a test walks all numeric fields of Args: a new one needs
# its entry here).
Range = common.Range
ARG_RANGES = {
    "seed": common.SEED_RANGE,
    "torch_threads": Range(1),
    "checkpoint_freq": Range(0),
    "total_timesteps": Range(1),
    "learning_rate": Range(0, low_open=True),
    "buffer_size": Range(1),
    "gamma": Range(0, 1),
    "batch_size": Range(1),
    "learning_starts": Range(0),
    "exploration_noise": Range(0),
    "policy_noise": Range(0),
    "noise_clip": Range(0),
    "policy_frequency": Range(1),
    "target_update_rate": Range(1),
    "lap_alpha": Range(0),
    "min_priority": Range(0, low_open=True),
    "zs_dim": Range(1),
    "hidden_dim": Range(1),
    "max_eps_when_checkpointing": Range(1),
    "steps_before_checkpointing": Range(0),
    "reset_weight": Range(0, 1),
    "alpha": Range(0),
    "t_switch": Range(0),
    "alpha_ramp_steps": Range(0),
    "bc_alpha": Range(0),
    "eval_freq": Range(1),
    "eval_episodes": Range(1),
}


def check_args(args: Args) -> None:
    """Bad input that needs no environment or dataset to see."""
    common.check_ranges(args, ARG_RANGES)
    if args.run_dir is not None and args.resume is None:
        common.check_new_run_dir(args.run_dir)
    if args.offline and args.dataset is None:
        raise common.ConfigError("--offline needs --dataset (a D4RL HDF5 file or a Minari dataset)")
    if args.dataset is not None and not args.offline:
        raise common.ConfigError("--dataset is only used with --offline")
    common.check_speed_flags(args.compile, args.bf16, args.cuda_graphs, args.cuda)
    if args.capture_video:
        try:
            import moviepy  # noqa: F401
        except ImportError:
            raise common.ConfigError("--capture-video needs moviepy: pip install moviepy") from None


# ---------------------------------------------------------------------------------------------
# Networks (TD7 paper, Appendix: SALE encoders, critic and actor)
# ---------------------------------------------------------------------------------------------
def float32_layer(layer: nn.Module, x: torch.Tensor, *args) -> torch.Tensor:
    """`layer(x, *args)`, in float32 also inside --bf16's autocast: the output layers (Q values,
    actions) are a sliver of the FLOPs and need more than bfloat16's 8 significant bits."""
    if not torch.is_autocast_enabled(x.device.type):
        return layer(x, *args)
    with torch.autocast(x.device.type, enabled=False):
        return layer(x.float(), *args)


def avg_l1_norm(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """TD7's AvgL1Norm: x divided by the mean of |x| over its last dimension (floored at eps)."""
    return x / x.abs().mean(-1, keepdim=True).clamp(min=eps)


class PartsLinear(nn.Module):
    """A linear layer on a concatenation `[x_1, ..., x_k]`, kept as one weight block per input.

    Autograd differentiates a `torch.cat` as a whole, so an input that needs no gradient (TD7
    concatenates learned features with fixed-encoder embeddings everywhere) would still get its
    input gradient computed; block by block it gets none. Every block is initialized like one
    `nn.Linear` on the whole concatenation: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), fan_in the total
    width. With `num_q`, that many independent layers run in one batched matmul, (N, B, out); an
    input of shape (B, in) is shared by all members (a stride-0 view, not a copy)."""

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
    """pi(s, zs): Linear(s) -> AvgL1Norm, concat zs, 256-256 ReLU, tanh; actions in [-1, 1]."""

    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden_dim: int):
        super().__init__()
        self.l0 = nn.Linear(obs_dim, hidden_dim)
        self.l1 = PartsLinear((hidden_dim, zs_dim), hidden_dim)
        self.l2 = nn.Linear(hidden_dim, hidden_dim)
        self.l3 = nn.Linear(hidden_dim, act_dim)

    def forward(self, obs: torch.Tensor, zs: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.l1(avg_l1_norm(self.l0(obs)), zs))
        return torch.tanh(float32_layer(self.l3, F.relu(self.l2(x))))


class Critic(nn.Module):
    """TD7's two critic heads in one call: Linear(s, a) -> AvgL1Norm, concat [zsa, zs], 256-256
    ELU, 1. Output (2, B, 1), heads on dim 0 (the layout `sqt_penalty` takes)."""

    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden_dim: int, num_q: int = 2):
        super().__init__()
        self.q0 = PartsLinear((obs_dim, act_dim), hidden_dim, num_q)
        self.q1 = PartsLinear((hidden_dim, zs_dim, zs_dim), hidden_dim, num_q)
        self.q2 = PartsLinear((hidden_dim,), hidden_dim, num_q)
        self.q3 = PartsLinear((hidden_dim,), 1, num_q)

    def forward(self, obs: torch.Tensor, act: torch.Tensor, zsa: torch.Tensor, zs: torch.Tensor) -> torch.Tensor:
        x = F.elu(self.q1(avg_l1_norm(self.q0(obs, act)), zsa, zs))
        return float32_layer(self.q3, F.elu(self.q2(x)))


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

    def act(self, raw_obs: torch.Tensor) -> torch.Tensor:
        """Raw observations (B, obs_dim) -> environment actions."""
        return self((raw_obs - self.obs_mean) / self.obs_std) * self.action_scale + self.action_bias


# ---------------------------------------------------------------------------------------------
# LAP replay buffer (Fujimoto et al., 2020)
# ---------------------------------------------------------------------------------------------
class SumTree:
    """Priorities in the leaves of a `branching`-ary tree of float32 tensors, each node the sum of
    its children. Sampling proportionally to priority and writing a batch of priorities take a few
    tensor ops per level (3 levels at 1e6 transitions), where TD7's cumsum over the whole buffer
    costs ~1.4 ms per step at 1e6 on one CPU thread. Nodes are recomputed from their children,
    never incremented, so float32 round-off does not accumulate."""

    def __init__(self, capacity: int, device: torch.device, branching: int = SUM_TREE_BRANCHING):
        self.branching = branching
        depth = 1
        while branching**depth < capacity:
            depth += 1
        self.levels = [torch.zeros(branching**d, device=device) for d in range(depth + 1)]  # root first

    @property
    def leaves(self) -> torch.Tensor:
        return self.levels[-1]

    def update(self, idx: torch.Tensor, priority: torch.Tensor) -> None:
        # Duplicate indices: the last write wins (as in TD7's `priority[ind] = ...`), and every parent
        # is then recomputed from the leaves as written.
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
    transitions get the current max priority; `reset_max_priority` (every 250 training steps)
    lowers it to the largest priority stored."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, device: torch.device):
        self.capacity, self.size, self.ptr = capacity, 0, 0
        self.obs = torch.zeros((capacity, obs_dim), device=device)
        self.actions = torch.zeros((capacity, act_dim), device=device)
        self.rewards = torch.zeros((capacity, 1), device=device)
        self.next_obs = torch.zeros((capacity, obs_dim), device=device)
        self.dones = torch.zeros((capacity, 1), device=device)
        self.tree = SumTree(capacity, device)
        self.max_priority = torch.ones((), device=device)  # a tensor: no .item() sync per step

    @property
    def priority(self) -> torch.Tensor:
        return self.tree.leaves[: self.size]

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, done: bool):
        i = self.ptr
        self.obs[i] = torch.as_tensor(obs)
        self.actions[i] = torch.as_tensor(action)
        self.rewards[i] = float(reward)
        self.next_obs[i] = torch.as_tensor(next_obs)
        self.dones[i] = float(done)
        self.tree.update(torch.tensor([i], device=self.obs.device), self.max_priority.view(1))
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

    def state_dict(self, transitions: bool = True) -> dict:
        """The filled part with the write position, its priorities (the tree's upper levels, small,
        as they are) and the max priority; without `transitions` (offline: the dataset) only these."""
        fields = {name: common.filled(getattr(self, name), self.size) for name in self.FIELDS} if transitions else {}
        return {"capacity": self.capacity, "size": self.size, "ptr": self.ptr, **fields,
                "priority": common.filled(self.tree.leaves, self.size),
                "tree": [level.cpu() for level in self.tree.levels[:-1]],
                "max_priority": self.max_priority}  # fmt: skip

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

    @classmethod
    def from_dataset(cls, data: common.OfflineDataset, actions: np.ndarray, device: torch.device) -> LAPBuffer:
        """The dataset, with `actions` already mapped to [-1, 1]; every priority 1, as TD7 does."""
        rb = cls(data.observations.shape[1], data.actions.shape[1], len(data), device)
        rb.obs.copy_(torch.from_numpy(data.observations))
        rb.actions.copy_(torch.from_numpy(actions))
        rb.rewards.copy_(torch.from_numpy(data.rewards)[:, None])
        rb.next_obs.copy_(torch.from_numpy(data.next_observations))
        rb.dones.copy_(torch.from_numpy(data.terminals)[:, None])
        rb.size = len(data)
        rb.tree.update(torch.arange(rb.size, device=device), torch.ones(rb.size, device=device))
        return rb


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
def sqt_penalty(next_qs: torch.Tensor, alpha: float) -> torch.Tensor:
    """alpha * std[B] (paper eq. 10): the batch mean of the Bessel-corrected std across the
    critics (dim 0 of `next_qs`, shape (N, B, 1)). A scalar, with no gradient."""
    return alpha * next_qs.std(dim=0).mean()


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

    def __init__(self, max_eps_when_checkpointing: int = 20, steps_before_checkpointing: int = 750_000,
                 reset_weight: float = 0.9):  # fmt: skip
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


# ---------------------------------------------------------------------------------------------
# The agent: one gradient step at a time
# ---------------------------------------------------------------------------------------------
class TD7:
    def __init__(self, obs_dim: int, act_dim: int, action_low, action_high, rb: LAPBuffer, args: Args,
                 device: torch.device):  # fmt: skip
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
        self.encoder_params = list(self.encoder.parameters())
        self.actor_params, self.qf_params = list(self.actor.parameters()), list(self.qf.parameters())
        if args.compile:
            # Each whole step is one graph (encoder_step, critic_step, actor_step): with only the
            # losses compiled, Adam, zero_grad and autograd's engine stayed eager around them.
            # trace_autograd_ops: the graph holds the backward (torch.autograd.grad);
            # fallback_random: eager mode's stream of policy-noise draws; cpp_wrapper: the CPU
            # kernels are called from C++, not from Python.
            torch._inductor.config.fallback_random = True
            torch._dynamo.config.trace_autograd_ops = True
            options = {"triton.cudagraphs": args.cuda_graphs, "cpp_wrapper": torch.device(device).type == "cpu"}
            # A step's compiled variants (dynamo's cache entries) are shared by all agents of the process,
            # one or two per network size and option set: past dynamo's default limit of 8 (a notebook or
            # sweep building several in one process) it would run a step eagerly. Ours holds ~60;
            # fullgraph makes passing it an error (as it makes a graph break one).
            limit = max(RECOMPILE_LIMIT, torch._dynamo.config.recompile_limit)  # or a higher one dynamo was given
            self.encoder_step = torch.compile(self.encoder_step, fullgraph=True, recompile_limit=limit, options=options)
            self.critic_step = torch.compile(self.critic_step, fullgraph=True, recompile_limit=limit, options=options)
            self.actor_step = torch.compile(self.actor_step, fullgraph=True, recompile_limit=limit, options=options)

    @torch.no_grad()
    def target(self, rewards, next_obs, dones, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The SQT target and std[B]: TD7's clipped target (eq. 7, with the fixed target encoder),
        minus alpha * std[B] of the two target heads at (s', a'), after the clip (eq. 11)."""
        next_zs = self.fixed_encoder_target.zs(next_obs)
        noise = torch.randn((len(next_obs), self.actor.l3.out_features), device=next_obs.device)
        noise = (noise * self.args.policy_noise).clamp(-self.args.noise_clip, self.args.noise_clip)
        next_actions = (self.actor_target(next_obs, next_zs) + noise).clamp(-1.0, 1.0)
        next_zsa = self.fixed_encoder_target.zsa(next_zs, next_actions)
        next_qs = self.qf_target(next_obs, next_actions, next_zsa, next_zs)  # (2, B, 1)
        sqt_std = sqt_penalty(next_qs, 1.0)  # std[B]; the penalty is alpha times it
        next_q = next_qs.min(dim=0).values.clamp(self.value_min, self.value_max)
        next_q_value = rewards + (1.0 - dones) * self.args.gamma * next_q
        return next_q_value - alpha * sqt_std, sqt_std

    def encoder_loss(self, obs, actions, next_obs) -> torch.Tensor:
        """SALE's loss: g(f(s), a) regresses onto f(s') of the current encoder. With --bf16 the
        networks run in bfloat16 (output layers aside, see float32_layer); losses stay float32."""
        with torch.autocast(obs.device.type, torch.bfloat16, enabled=self.args.bf16):
            with torch.no_grad():
                next_zs = self.encoder.zs(next_obs)
            zsa = self.encoder.zsa(self.encoder.zs(obs), actions)
        return F.mse_loss(zsa.float(), next_zs.float())

    def critic_loss(self, obs, actions, rewards, next_obs, dones, alpha: float) -> tuple[torch.Tensor, ...]:
        """LAP Huber loss on the SQT target, with what the rest of the step reuses:
        (loss, Q (2, B, 1), |td|, target, std[B], fixed zs, fixed encoder's zs term of g)."""
        with torch.autocast(obs.device.type, torch.bfloat16, enabled=self.args.bf16):
            next_q_value, sqt_std = self.target(rewards, next_obs, dones, alpha)
            with torch.no_grad():
                fixed_zs = self.fixed_encoder.zs(obs)
                zs_term = self.fixed_encoder.zsa1(fixed_zs)
                fixed_zsa = self.fixed_encoder.zsa(fixed_zs, actions, zs_term)
            qs = self.qf(obs, actions, fixed_zsa, fixed_zs)
        td = (qs - next_q_value).abs()
        return lap_huber(td, self.args.min_priority), qs, td, next_q_value, sqt_std, fixed_zs, zs_term

    def actor_loss(self, obs, actions, fixed_zs, zs_term) -> torch.Tensor:
        """-Q(s, pi(s)), the mean of both heads (not Q1 as in TD3); offline plus TD7's BC term."""
        with torch.autocast(obs.device.type, torch.bfloat16, enabled=self.args.bf16):
            pi = self.actor(obs, fixed_zs)
            q_pi = self.qf(obs, pi, self.fixed_encoder.zsa(fixed_zs, pi, zs_term), fixed_zs)
        actor_loss = -q_pi.mean()
        if self.bc_lambda is not None:  # offline TD7: lambda * mean|Q| (detached) * BC
            actor_loss = actor_loss + self.bc_lambda * q_pi.abs().mean().detach() * F.mse_loss(pi, actions)
        return actor_loss

    # --compile's three steps: `update`'s eager code, written so that each compiles to one graph.
    # torch.compile breaks the graph at Optimizer.step (on purpose), at fused Adam (compiler-
    # disabled), at zero_grad and at requires_grad_; so the gradients come from torch.autograd.grad
    # (the actor's of the actor's parameters only: what freezing the critic gives in eager mode), and
    # Adam is adam_step, Adam written out, on the optimizer's own state and hyperparameters.
    def encoder_step(self, obs, actions, next_obs, adam) -> torch.Tensor:
        encoder_loss = self.encoder_loss(obs, actions, next_obs)
        adam_step(torch.autograd.grad(encoder_loss, self.encoder_params), adam)
        return encoder_loss.detach()

    def critic_step(self, obs, actions, rewards, next_obs, dones, alpha: float, adam) -> tuple[torch.Tensor, ...]:
        """The critic's step, with the running target range and the LAP priorities it sets."""
        qf_loss, qs, td, next_q_value, sqt_std, fixed_zs, zs_term = self.critic_loss(
            obs, actions, rewards, next_obs, dones, alpha
        )
        adam_step(torch.autograd.grad(qf_loss, self.qf_params), adam)
        running_min = torch.minimum(self.running_min, next_q_value.min())
        running_max = torch.maximum(self.running_max, next_q_value.max())
        priority = lap_priority(td, self.args.min_priority, self.args.lap_alpha)
        return qf_loss.detach(), qs.detach(), sqt_std, fixed_zs, zs_term, running_min, running_max, priority

    def actor_step(self, obs, actions, fixed_zs, zs_term, adam) -> torch.Tensor:
        actor_loss = self.actor_loss(obs, actions, fixed_zs, zs_term)
        adam_step(torch.autograd.grad(actor_loss, self.actor_params), adam)
        return actor_loss.detach()

    def update(self, batch: tuple[torch.Tensor, ...], alpha: float) -> dict[str, torch.Tensor]:
        """One TD7 training step: encoder, critic, LAP priorities, every `policy_frequency` steps the
        actor, every `target_update_rate` steps the copies. Returns detached metrics (tensors)."""
        args = self.args
        obs, actions, rewards, next_obs, dones, idx = batch
        self.training_steps += 1
        static = args.cuda_graphs  # adam_state: the optimizers' tensors marked static for CUDA graphs
        if static:
            torch.compiler.cudagraph_mark_step_begin()  # the previous step's graph outputs are consumed

        if args.compile:
            encoder_loss = self.encoder_step(obs, actions, next_obs, adam_state(self.encoder_optimizer, static))
            qf_loss, qs, sqt_std, fixed_zs, zs_term, self.running_min, self.running_max, priority = self.critic_step(
                obs, actions, rewards, next_obs, dones, alpha, adam_state(self.q_optimizer, static)
            )
        else:
            encoder_loss = self.encoder_loss(obs, actions, next_obs)
            self.encoder_optimizer.zero_grad()
            encoder_loss.backward()
            self.encoder_optimizer.step()

            qf_loss, qs, td, next_q_value, sqt_std, fixed_zs, zs_term = self.critic_loss(
                obs, actions, rewards, next_obs, dones, alpha
            )
            self.running_min = torch.minimum(self.running_min, next_q_value.min())
            self.running_max = torch.maximum(self.running_max, next_q_value.max())
            self.q_optimizer.zero_grad()
            qf_loss.backward()
            self.q_optimizer.step()
            priority = lap_priority(td, args.min_priority, args.lap_alpha)
        self.rb.update_priority(idx, priority)
        metrics = {
            "losses/qf1_values": qs[0].mean().detach(),
            "losses/qf2_values": qs[1].mean().detach(),
            "losses/qf_loss": qf_loss.detach(),
            "losses/encoder_loss": encoder_loss.detach(),
            "losses/sqt_std": sqt_std,
            "losses/sqt_penalty": alpha * sqt_std,
            "charts/value_min": self.value_min,
            "charts/value_max": self.value_max,
        }

        if self.training_steps % args.policy_frequency == 0:
            if args.compile:
                actor_loss = self.actor_step(obs, actions, fixed_zs, zs_term, adam_state(self.actor_optimizer, static))
            else:
                # Gradients for the actor only: freezing the critic skips its weight gradients (the
                # fixed encoder is frozen for good).
                self.qf.requires_grad_(False)
                actor_loss = self.actor_loss(obs, actions, fixed_zs, zs_term)
                self.actor_optimizer.zero_grad()
                actor_loss.backward()
                self.actor_optimizer.step()
                self.qf.requires_grad_(True)
            metrics["losses/actor_loss"] = actor_loss.detach()

        if self.training_steps % args.target_update_rate == 0:
            # Hard copies, in TD7's order: the fixed target takes the old fixed encoder before the
            # fixed encoder takes the current one.
            hard_update(self.actor_target, self.actor)
            hard_update(self.qf_target, self.qf)
            hard_update(self.fixed_encoder_target, self.fixed_encoder)
            hard_update(self.fixed_encoder, self.encoder)
            self.rb.reset_max_priority()
            # Copies, not aliases: a compiled critic step would recompile for inputs that share memory.
            self.value_min, self.value_max = self.running_min.clone(), self.running_max.clone()
        if args.cuda_graphs:  # a graph's outputs are overwritten by its next replay
            metrics = {key: value.clone() for key, value in metrics.items()}
        return metrics

    def save_checkpoint(self) -> None:
        """The current actor and fixed encoder become the checkpoint."""
        hard_update(self.checkpoint, self.policy)

    @torch.no_grad()
    def q_value(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Q(s, a) of the current critic (mean of the heads), with the fixed encoder's embeddings."""
        zs = self.fixed_encoder.zs(obs)
        return self.qf(obs, actions, self.fixed_encoder.zsa(zs, actions), zs).mean(dim=0)

    def state_dict(self) -> dict:
        return {
            "encoder": self.encoder.state_dict(),
            "fixed_encoder": self.fixed_encoder.state_dict(),
            "fixed_encoder_target": self.fixed_encoder_target.state_dict(),
            "actor": self.actor.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "qf": self.qf.state_dict(),
            "qf_target": self.qf_target.state_dict(),
            "checkpoint": self.checkpoint.state_dict(),
            "encoder_optimizer": self.encoder_optimizer.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "q_optimizer": self.q_optimizer.state_dict(),
            "training_steps": self.training_steps,
            "value_clip": [self.value_min, self.value_max, self.running_min, self.running_max],
        }

    def load_state_dict(self, state: dict) -> None:
        for name in ("encoder", "fixed_encoder", "fixed_encoder_target", "actor", "actor_target", "qf", "qf_target",
                     "checkpoint", "encoder_optimizer", "actor_optimizer", "q_optimizer"):  # fmt: skip
            getattr(self, name).load_state_dict(state[name])
        self.training_steps = state["training_steps"]
        device = self.value_min.device
        self.value_min, self.value_max, self.running_min, self.running_max = (v.to(device) for v in state["value_clip"])


@torch.no_grad()
def hard_update(target: nn.Module, source: nn.Module) -> None:
    target.load_state_dict(source.state_dict())  # in place: the compiled steps keep reading the same tensors


def adam_state(optimizer: torch.optim.Adam, static: bool = False) -> tuple[list[list[torch.Tensor]], dict]:
    """What `optimizer.step()` reads, for adam_step: parameters, state tensors (exp_avg, exp_avg_sq
    and step, created as Adam creates them before its first step) and hyperparameters. Read at
    every update, outside the graph: load_state_dict (--resume) replaces the state tensors, and a
    graph that read the optimizer object would be tied to that one object (a guard on its id).
    `static` (--cuda-graphs): CUDA-graph trees replay a graph that updates its inputs in place only
    where those are static; parameters already are, the moments and step counts are marked (else
    inductor skips the graphs: "mutated inputs")."""
    group = optimizer.param_groups[0]
    if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
        raise ValueError("adam_step is Adam without weight decay, amsgrad or maximize (the agent's optimizers)")
    for p in group["params"]:
        if not optimizer.state[p]:
            optimizer.state[p] = {"step": torch.zeros((), device=p.device), "exp_avg": torch.zeros_like(p),
                                  "exp_avg_sq": torch.zeros_like(p)}  # fmt: skip
    tensors = [[optimizer.state[p][key] for p in group["params"]] for key in ("exp_avg", "exp_avg_sq", "step")]
    if static:
        for tensor in (t for ts in (group["params"], *tensors) for t in ts):
            torch._dynamo.mark_static_address(tensor)
    return [group["params"], *tensors], {"lr": group["lr"], "betas": group["betas"], "eps": group["eps"]}


@torch.no_grad()
def adam_step(grads: tuple[torch.Tensor, ...], adam: tuple[list[list[torch.Tensor]], dict]) -> None:
    """`optimizer.step()` with these gradients, traceable: Adam (Kingma & Ba, 2015, Algorithm 1, as
    torch.optim.Adam computes it) on the optimizer's own parameters and state (adam_state: it stays
    their owner, for checkpoints), in foreach ops inductor fuses. Written out rather than calling
    torch.optim.adam.adam: there each parameter has its own bias corrections (beta ** step of its
    own step tensor), which inductor computes again for every 16-float vector of its fused kernels
    (powf: 1.7% of a TD3 update). The group's parameters step together, so here they are computed
    once, as exp(step * log(beta)): inductor keeps a reused exp in a buffer, where it inlines a
    reused pow (a compiled update from a real run's state: 1.05x). Equal to torch's Adam to float32
    round-off: tests/test_speed.py."""
    (params, exp_avgs, exp_avg_sqs, steps), hyper = adam
    (beta1, beta2), eps = hyper["betas"], hyper["eps"]
    torch._foreach_add_(steps, 1)
    step = steps[0]
    step_size = -hyper["lr"] / (1 - torch.exp(step * math.log(beta1)))
    bias_correction2_sqrt = (1 - torch.exp(step * math.log(beta2))).sqrt()
    torch._foreach_lerp_(exp_avgs, grads, 1 - beta1)
    torch._foreach_mul_(exp_avg_sqs, beta2)
    torch._foreach_addcmul_(exp_avg_sqs, grads, grads, value=1 - beta2)
    denom = torch._foreach_div(torch._foreach_sqrt(exp_avg_sqs), bias_correction2_sqrt)
    torch._foreach_add_(denom, eps)
    torch._foreach_div_(denom, step_size)
    torch._foreach_addcdiv_(params, exp_avgs, denom)


def load_actor(path: str | Path) -> Policy:
    """`policy = td7_sqt.load_actor("runs/<run>/model.pt")`, then `policy.act(obs)` on raw
    observations: the evaluated actor with its encoder (the checkpoint when checkpoints were on)."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    obs_dim, act_dim, zs_dim, hidden_dim = ckpt["obs_dim"], ckpt["act_dim"], ckpt["zs_dim"], ckpt["hidden_dim"]
    policy = Policy(Encoder(obs_dim, act_dim, zs_dim, hidden_dim), Actor(obs_dim, act_dim, zs_dim, hidden_dim),
                    obs_dim, -1.0, 1.0)  # fmt: skip
    policy.load_state_dict(ckpt["policy"])
    return policy


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------
def train(args: Args) -> dict:
    """Train TD7+SQT (or offline TD7+SQT with --offline); returns the run's directory and results.
    With `args.resume` (see common.resume_args), continue that run from its checkpoint."""
    check_args(args)
    resumed = common.open_resume(args, SCRIPT) if args.resume else None
    if resumed is not None and resumed.step == args.total_timesteps:
        return common.finished_run(resumed)
    common.seed_everything(args.seed, args.torch_deterministic, args.torch_threads)
    device = common.pick_device(args.cuda)

    # Every bad input is found here, before the run directory exists (resuming: is changed).
    data = None
    if args.offline:
        data = common.load_offline_dataset(args.dataset)
        env, env_id, env_kwargs, env_source = common.make_offline_env(args.env_id, data, args.dataset)
    else:
        env_id, env_kwargs = args.env_id or "Hopper-v5", {}
        env_source = "command line" if args.env_id else "default"
        env = common.ReplayableEpisode(common.make_env(env_id))
    eval_env = common.make_env(env_id, **env_kwargs, **({"render_mode": "rgb_array"} if args.capture_video else {}))
    alpha, t_switch, sources = common.resolve_sqt(ALGORITHM, env_id, args.alpha, args.t_switch)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    # Inside the agent actions live in [-1, 1] (TD7 divides by max_action); this maps any Box.
    action_scale, action_bias = (high - low) / 2, (high + low) / 2
    use_checkpoints = args.use_checkpoints and not args.offline  # TD7's authors: none offline

    fingerprint = None
    if data is not None:
        fingerprint = common.dataset_fingerprint(data)
        mean, std = np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32)
        if args.normalize_states:  # off by default: TD7's authors train on raw states
            mean, std = data.observations.mean(0), data.observations.std(0) + 1e-3
            data.observations = (data.observations - mean) / std
            data.next_observations = (data.next_observations - mean) / std
        norm_actions = ((data.actions - action_bias) / action_scale).astype(np.float32)
        rb = LAPBuffer.from_dataset(data, norm_actions, device)
    else:
        rb = LAPBuffer(obs_dim, act_dim, min(args.buffer_size, args.total_timesteps), device)
    agent = TD7(obs_dim, act_dim, low, high, rb, args, device)
    if data is not None:
        for policy_net in (agent.policy, agent.checkpoint):
            policy_net.obs_mean.copy_(torch.from_numpy(mean))
            policy_net.obs_std.copy_(torch.from_numpy(std))
    ckpt = Checkpointer(args.max_eps_when_checkpointing, args.steps_before_checkpointing, args.reset_weight)
    if resumed is not None:
        with common.loading_checkpoint(resumed, fingerprint):
            agent.load_state_dict(resumed.state["agent"])
            rb.load_state_dict(resumed.state.pop("buffer"))

    run_dir = resumed.run_dir if resumed else common.make_run_dir(env_id, args.exp_name, args.seed, args.run_dir)
    resolved = {**asdict(args), "run_dir": str(run_dir), "env_id": env_id, "alpha": alpha, "t_switch": t_switch,
                "use_checkpoints": use_checkpoints}  # fmt: skip
    if resumed is None:
        common.write_config(run_dir, {
            "algorithm": ALGORITHM + ("+BC" if args.offline else "") + ("+SQT" if alpha > 0 else ""),
            "script": SCRIPT,
            "args": resolved,
            "sources": {**sources, "env_id": env_source},
            "env_kwargs": env_kwargs,
            "dataset": None if data is None else {"source": data.source, "transitions": len(data)},
            "device": str(device),
        })  # fmt: skip
    else:
        common.continue_run(resumed, args.total_timesteps, device)
    # Resuming, TensorBoard drops what the run logged after its checkpoint (steps > the checkpoint's).
    writer = SummaryWriter(str(run_dir), purge_step=None if resumed is None else resumed.step + 1)
    if resumed is None:
        writer.add_text(
            "hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in resolved.items())
        )
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=resolved, name=run_dir.name, save_code=True)  # fmt: skip
    if args.capture_video:
        eval_env = common.record_first_episodes(eval_env, run_dir / "videos", args.eval_episodes)
    eval_log = common.EvalLog(run_dir / "evaluations.csv", append=resumed is not None)
    evaluated = agent.checkpoint if use_checkpoints else agent.policy  # TD7 evaluates the checkpoint

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        return evaluated.act(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])[0].cpu().numpy()

    @torch.no_grad()
    def q_value(states: np.ndarray) -> np.ndarray:
        s = (torch.as_tensor(states, device=device) - evaluated.obs_mean) / evaluated.obs_std
        return agent.q_value(s, evaluated(s)).cpu().numpy()  # the critic on the evaluated policy

    @torch.no_grad()
    def explore(obs: np.ndarray) -> np.ndarray:
        """The current actor with the fixed encoder, plus N(0, 0.1) in [-1, 1] space."""
        s = torch.as_tensor(obs, dtype=torch.float32, device=device)[None] - agent.policy.obs_mean
        action = agent.policy(s / agent.policy.obs_std)[0].cpu().numpy()
        return (action + rng.normal(0.0, args.exploration_noise, size=act_dim)).clip(-1.0, 1.0)

    start_time = time.time()
    eval_time, train_start, evaluations = 0.0, None, []

    def run_evaluation(step: int) -> None:
        nonlocal eval_time
        guard.check(step)  # no evaluation of a diverged state
        t0 = time.time()
        score_env_id = env_id if args.offline else None  # D4RL scores are for offline runs
        ev = common.evaluate(eval_env, policy, q_value, args.seed + 100, args.eval_episodes, args.gamma, score_env_id)
        eval_time += time.time() - t0
        eval_log.write(step, ev, time.time() - start_time)
        evaluations.append({"step": step, **asdict(ev)})
        writer.add_scalar("charts/eval_return", ev.return_mean, step)
        if ev.q_estimate is not None:  # None: no state with a nearly complete return (common.evaluate)
            writer.add_scalar("charts/q_bias", ev.q_estimate - ev.mc_return, step)
        if ev.normalized_score is not None:
            writer.add_scalar("charts/normalized_score", ev.normalized_score, step)
        pbar.set_postfix_str(f"eval {ev.return_mean:.1f}", refresh=False)

    def train_steps(n: int, alpha_t: float) -> None:
        """n training steps, unless a signal cuts them short: a burst can be 20,000 updates (minutes,
        longer than a cluster's grace period before SIGKILL), so its rest is then left for resume."""
        nonlocal trained_alpha, burst_left, burst_alpha
        if args.compile and agent.training_steps == 0 and n:
            pbar.set_postfix_str("compiling the update", refresh=True)  # a pause, not a hang
        for i in range(n):
            if stop.signum:
                burst_left, burst_alpha = n - i, alpha_t
                return
            with common.denormals_flushed():  # faster in long runs, the same weights: see there
                step_metrics = agent.update(rb.sample(args.batch_size), alpha_t)
            guard.observe(step_metrics)
            metrics.update(step_metrics)
            trained_alpha = alpha_t
        burst_left = 0

    def end_step(step: int) -> None:
        """What closes a step: logs, the evaluation, the checkpoint when one is due or a signal came."""
        nonlocal next_checkpoint
        if step % LOG_EVERY == 0:
            guard.check(step)
            sps = step / (time.time() - start_time)
            writer.add_scalar("charts/SPS", sps, step)
            if metrics:
                writer.add_scalar("charts/sqt_alpha", trained_alpha, step)
                for key, value in metrics.items():
                    writer.add_scalar(key, value.item(), step)
        if step % args.eval_freq == 0 or step == args.total_timesteps:
            run_evaluation(step)
        # The one per-step cost of checkpoints and signals: this comparison.
        if step == next_checkpoint or stop.signum:
            stop_or_checkpoint(step)
            next_checkpoint = common.next_checkpoint_step(step, args.checkpoint_freq, args.total_timesteps)

    def stop_or_checkpoint(step: int) -> None:
        if args.checkpoint_freq:
            save_run_checkpoint(step)
        if stop.signum:
            raise common.Interrupted(stop.signum, step, run_dir, SCRIPT, args.checkpoint_freq > 0)

    def save_run_checkpoint(step: int) -> None:
        """checkpoint.pt: everything the loop below needs to go on from `step` exactly. With a burst
        cut short, the step's end (the rest of the burst, logs, evaluation) is still to come."""
        # Never a checkpoint of a diverged state; the value clip's running bounds start at +-inf.
        guard.check(step, {k: v for k, v in agent.state_dict().items() if k != "value_clip"})
        common.save_checkpoint(run_dir, SCRIPT, step, resolved, {
            "agent": agent.state_dict(),
            "buffer": rb.state_dict(transitions=not args.offline),
            "dataset": fingerprint,
            "loop": {"episode": None if args.offline else env.state_dict(), "episode_return": episode_return,
                     "episode_length": episode_length, "metrics": metrics, "allow_train": allow_train,
                     "trained_alpha": trained_alpha, "checkpointer": dict(vars(ckpt)),
                     "burst": [burst_left, burst_alpha]},
            "rng": common.rng_state({"exploration": rng}),
            "log": {"evaluations": evaluations, "elapsed_s": time.time() - start_time, "eval_time_s": eval_time},
        })  # fmt: skip
        guard.checkpoint_step = step

    rng = np.random.default_rng(args.seed)
    obs, _ = env.reset(seed=args.seed)
    env.action_space.seed(args.seed)
    episode_return, episode_length, metrics = 0.0, 0, {}
    trained_alpha = 0.0  # the alpha of the latest update, the one its logged metrics used
    burst_left, burst_alpha = 0, 0.0  # training steps a signal cut off, and their alpha
    # TD7 acts randomly until the first episode end after learning_starts, then trains.
    allow_train = args.offline
    start_step = 0
    if resumed is not None:
        loop, log = resumed.state["loop"], resumed.state["log"]
        if not args.offline:
            obs = env.load_state_dict(loop["episode"])
        episode_return, episode_length, metrics = loop["episode_return"], loop["episode_length"], loop["metrics"]
        allow_train, trained_alpha, burst_left, burst_alpha = loop["allow_train"], loop["trained_alpha"], *loop["burst"]
        vars(ckpt).update(loop["checkpointer"])
        evaluations, eval_time, start_time = log["evaluations"], log["eval_time_s"], time.time() - log["elapsed_s"]
        common.set_rng_state(resumed.state["rng"], {"exploration": rng})
        start_step = resumed.step
    guard = common.DivergenceGuard(start_step, None if resumed is None else start_step)
    next_checkpoint = common.next_checkpoint_step(start_step, args.checkpoint_freq, args.total_timesteps)
    pbar = tqdm(range(start_step, args.total_timesteps), desc=f"{ALGORITHM} {env_id}", initial=start_step,
                total=args.total_timesteps, dynamic_ncols=True,
                mininterval=1.0 if sys.stderr.isatty() else 30.0)  # fmt: skip
    save_model = args.save_model
    stop = common.StopSignals().install()  # SIGTERM, Ctrl-C: a checkpoint at the end of the step, then exit
    try:
        if resumed is None:
            run_evaluation(0)
        elif burst_left:  # the burst a signal cut short, then the end of its step
            train_steps(burst_left, burst_alpha)
            if burst_left:
                stop_or_checkpoint(start_step)
            end_step(start_step)
        for global_step in pbar:
            if train_start is None and (args.offline or global_step >= args.learning_starts):
                train_start = (time.time(), eval_time)
            # SQT's clock: environment steps online (with checkpoints, the count when a burst
            # starts), gradient steps offline (the same count there).
            alpha_t = sqt_coefficient(global_step, alpha, t_switch, args.alpha_ramp_steps)
            if args.offline:
                train_steps(1, alpha_t)
            else:
                if allow_train:
                    action = explore(obs)
                    env_action = action * action_scale + action_bias
                else:
                    env_action = env.action_space.sample()
                    action = (env_action - action_bias) / action_scale
                next_obs, reward, terminated, truncated, _ = env.step(env_action)
                # A time limit is not a termination: bootstrap through it, from the true final state.
                rb.add(obs, action, reward, next_obs, terminated)
                obs = next_obs
                episode_return += float(reward)
                episode_length += 1
                if allow_train and not use_checkpoints:
                    train_steps(1, alpha_t)
                if terminated or truncated:
                    writer.add_scalar("charts/episodic_return", episode_return, global_step + 1)
                    writer.add_scalar("charts/episodic_length", episode_length, global_step + 1)
                    if allow_train and use_checkpoints:
                        save, updates = ckpt.end_episode(episode_length, episode_return, agent.training_steps)
                        if save:
                            agent.save_checkpoint()
                            writer.add_scalar("charts/checkpoint_return", ckpt.best_min_return, global_step + 1)
                        train_steps(updates, alpha_t)
                    if global_step >= args.learning_starts:
                        allow_train = True
                    obs, _ = env.reset()
                    episode_return, episode_length = 0.0, 0

            step = global_step + 1
            if burst_left:  # a signal cut the burst: its rest, and this step's end, come on resume
                stop_or_checkpoint(step)
            end_step(step)
        guard.check(args.total_timesteps)
    except common.Diverged:
        save_model = False
        raise
    finally:
        stop.restore()
        pbar.close()
        if save_model:
            torch.save({**agent.state_dict(), "policy": evaluated.state_dict(), "obs_dim": obs_dim,
                        "act_dim": act_dim, "zs_dim": args.zs_dim, "hidden_dim": args.hidden_dim,
                        "args": resolved}, run_dir / "model.pt")  # fmt: skip
        eval_log.close()
        writer.close()
        env.close()
        eval_env.close()
        if args.track:
            wandb.finish()

    train_sps = None
    if train_start is not None:
        trained = args.total_timesteps - max(0 if args.offline else args.learning_starts, start_step)
        train_sps = trained / (time.time() - train_start[0] - (eval_time - train_start[1]) + 1e-9)
    return {
        "run_dir": run_dir,
        "evaluations": evaluations,
        "metrics": {key: value.item() for key, value in metrics.items()},
        "alpha": alpha,
        "t_switch": t_switch,
        "train_sps": train_sps,
    }


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    # Until the loop takes over SIGTERM (stopping at the end of a step, with a checkpoint), a kill
    # unwinds like Ctrl-C.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        # With --resume the run's config.json gives the defaults: a flag given is then a change.
        train(tyro.cli(Args, args=argv, default=common.resume_default(Args, argv, SCRIPT)))
    except common.ConfigError as err:
        common.fail(err)
    except common.Interrupted as stop:
        print(stop, file=sys.stderr)
        raise SystemExit(128 + stop.signum) from None
    except common.Diverged as err:
        print(f"diverged: {err}", file=sys.stderr)
        raise SystemExit(3) from None
    except KeyboardInterrupt:
        print("interrupted: the outputs written so far are kept", file=sys.stderr)
        raise SystemExit(130) from None


if __name__ == "__main__":
    main()
