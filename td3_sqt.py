"""TD3 + SQT: TD3 (Fujimoto et al., 2018) with the Std Q-target of "Conservative Reinforcement
Learning by Q-function Disagreement"; offline, TD3+BC (Fujimoto & Gu, 2021) with the same target.

    y = r + gamma * (1 - done) * min_i Q'_i(s', a') - alpha * std[B]          (paper eq. 10-11)

Online:   python td3_sqt.py --env-id Hopper-v5            (alpha, t_switch from the paper's tables)
Plain TD3: python td3_sqt.py --env-id Hopper-v5 --alpha 0
Offline:  python td3_sqt.py --offline --dataset hopper_medium-v2.hdf5
Resume:   python td3_sqt.py --resume runs/<run>        (exactly where it stopped; docs/long-runs.md)
"""

from __future__ import annotations

import copy
import math
import signal
import sys
import time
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

ALGORITHM = "TD3"
SCRIPT = Path(__file__).name
LOG_EVERY = 1000  # steps between loss/SPS logs; each log calls .item(), a GPU sync
RECOMPILE_LIMIT = 64  # --compile: compiled variants of each step in one process, ~60 configurations (the agent)


@dataclass
class Args:
    # --- generic (CleanRL) ---
    exp_name: str = "td3_sqt"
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
    """torch.compile each whole step (loss, gradients, Adam, Polyak) into one graph: eager's update to float
    round-off, not bit for bit; 1.3x eager for TD3 on a CPU (docs/speed.md)"""
    bf16: bool = False
    """bfloat16 matmuls in the updates (float32 weights, outputs, targets, losses): other numerics; 1.1x on AMX"""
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
    """if toggled, actor and critics are saved to `model.pt` in the run directory at the end"""
    run_dir: str | None = None
    """write the run into this new or empty directory; None: runs/{env_id}__{exp_name}__{seed}__{time}/"""
    # 10,000 steps: ~80 s of TD3 on Hopper; a checkpoint of 1e6 Hopper transitions writes in ~0.6 s, < 1%
    # of that (docs/long-runs.md). Humanoid-sized ones (2.9 GB, ~13 s): raise it ~5x.
    checkpoint_freq: int = 10_000
    """steps between full-state checkpoints (checkpoint.pt, also at the end and on SIGTERM/Ctrl-C); 0: none"""
    resume: str | None = None
    """continue the run in this directory from its checkpoint.pt, exactly, with its config.json's settings"""

    # --- TD3 (authors' current hyperparameters) ---
    env_id: str | None = None
    """the environment id (default Hopper-v5; offline: the dataset's environment)"""
    total_timesteps: int = 1_000_000
    """environment steps online, gradient steps offline"""
    learning_rate: float = 3e-4
    """Adam learning rate of actor and critics"""
    buffer_size: int = 1_000_000
    """replay buffer capacity"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """Polyak coefficient of the target networks"""
    batch_size: int = 256
    """minibatch size"""
    learning_starts: int = 25_000
    """random-action steps before training starts (online)"""
    exploration_noise: float = 0.1
    """std of the Gaussian exploration noise, in units of max_action (half the action range)"""
    policy_noise: float = 0.2
    """std of the target policy smoothing noise, in units of max_action (half the action range)"""
    noise_clip: float = 0.5
    """clip of the target policy smoothing noise, in units of max_action (half the action range)"""
    policy_frequency: int = 2
    """critic updates per actor and target update"""

    # --- SQT ---
    alpha: float | None = None
    """SQT coefficient; None: the paper's Table 6 value; 0: plain TD3"""
    t_switch: int | None = None
    """step at which SQT starts (gradient steps offline); None: the paper's Table 5 value"""
    alpha_ramp_steps: int = 0
    """ramp alpha linearly from 0 over this many steps after t_switch; 0 jumps, as in the paper"""

    # --- offline (TD3+BC) ---
    offline: bool = False
    """train on a fixed dataset with TD3+BC instead of interacting"""
    dataset: str | None = None
    """D4RL HDF5 file, Minari dataset id, or Minari dataset directory"""
    bc_alpha: float = 2.5
    """TD3+BC's alpha: the actor maximizes bc_alpha / mean|Q| * Q - (pi(s) - a)^2"""
    normalize_states: bool = True
    """normalize states by the dataset's mean and std (offline)"""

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
    "tau": Range(0, 1, low_open=True),
    "batch_size": Range(1),
    "learning_starts": Range(0),
    "exploration_noise": Range(0),
    "policy_noise": Range(0),
    "noise_clip": Range(0),
    "policy_frequency": Range(1),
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
# Networks
# ---------------------------------------------------------------------------------------------
class Actor(nn.Module):
    """Deterministic policy, 256-256 ReLU, tanh scaled to the action bounds.

    `forward` takes the (normalized) states the buffer holds; `act` takes raw observations, so a
    saved actor carries its offline state normalization with it."""

    def __init__(self, obs_dim: int, act_dim: int, action_low=-1.0, action_high=1.0):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, 256), nn.ReLU(),
            nn.Linear(256, 256), nn.ReLU(),
            nn.Linear(256, act_dim), nn.Tanh(),
        )  # fmt: skip
        low = torch.as_tensor(action_low, dtype=torch.float32).expand(act_dim)
        high = torch.as_tensor(action_high, dtype=torch.float32).expand(act_dim)
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs
        for i, layer in enumerate(self.net):
            x = float32_layer(layer, x) if i == len(self.net) - 2 else layer(x)  # the output layer
        return x * self.action_scale + self.action_bias

    def act(self, raw_obs: torch.Tensor) -> torch.Tensor:
        return self((raw_obs - self.obs_mean) / self.obs_std)


def float32_layer(layer: nn.Module, x: torch.Tensor, *args) -> torch.Tensor:
    """`layer(x, *args)`, in float32 also inside --bf16's autocast: the output layers (Q values,
    actions) are a sliver of the FLOPs and need more than bfloat16's 8 significant bits."""
    if not torch.is_autocast_enabled(x.device.type):
        return layer(x, *args)
    with torch.autocast(x.device.type, enabled=False):
        return layer(x.float(), *args)


class VectorizedLinear(nn.Module):
    """`num_q` independent linear layers applied in one batched matmul: (N, B, in) -> (N, B, out).

    Each member is initialized like its own `nn.Linear`: U(-1/sqrt(in), 1/sqrt(in)) for weight and
    bias (what kaiming_uniform_(a=sqrt(5)) gives with fan_in = in; fed the stacked (N, in, out)
    weight, kaiming_uniform_ would take the wrong fan-in)."""

    def __init__(self, in_features: int, out_features: int, num_q: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_q, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(num_q, 1, out_features))
        bound = in_features**-0.5
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor, members: slice | None = None) -> torch.Tensor:
        weight, bias = self.weight, self.bias
        if members is not None:  # (not weight[:] for all: its backward would zero-fill and copy the gradient)
            weight, bias = weight[members], bias[members]
        if x.dim() == 2:  # the same input for every member: a stride-0 view, not a copy
            x = x.expand(len(weight), *x.shape)
        # bmm, then the bias: compiled, the add fuses into the ReLU that follows, where baddbmm first
        # copies the broadcast bias into its output for the GEMM to read back (--compile: 1.13x per
        # update); eager, the same values bit for bit. The bias in the product's dtype keeps --bf16's
        # activations in bfloat16, as baddbmm's.
        out = torch.bmm(x, weight)
        return out + bias.to(out.dtype)


class Critic(nn.Module):
    """TD3's two critics, each 256-256 ReLU on concat(s, a), evaluated in one call: (N, B, 1)."""

    def __init__(self, obs_dim: int, act_dim: int, num_q: int = 2):
        super().__init__()
        self.num_q = num_q
        self.layers = nn.ModuleList(
            [VectorizedLinear(obs_dim + act_dim, 256, num_q),
             VectorizedLinear(256, 256, num_q),
             VectorizedLinear(256, 1, num_q)]
        )  # fmt: skip

    def forward(self, obs: torch.Tensor, act: torch.Tensor, members: slice | None = None) -> torch.Tensor:
        x = torch.cat([obs, act], dim=-1)
        for layer in self.layers[:-1]:
            x = F.relu(layer(x, members))
        return float32_layer(self.layers[-1], x, members)


# ---------------------------------------------------------------------------------------------
# Replay buffer
# ---------------------------------------------------------------------------------------------
class ReplayBuffer:
    """float32 tensors on the training device, sampled uniformly by direct indexing."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, device: torch.device):
        self.capacity, self.size, self.ptr = capacity, 0, 0
        self.obs = torch.zeros((capacity, obs_dim), device=device)
        self.actions = torch.zeros((capacity, act_dim), device=device)
        self.rewards = torch.zeros((capacity, 1), device=device)
        self.next_obs = torch.zeros((capacity, obs_dim), device=device)
        self.dones = torch.zeros((capacity, 1), device=device)

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, done: bool):
        i = self.ptr
        self.obs[i] = torch.as_tensor(obs)
        self.actions[i] = torch.as_tensor(action)
        self.rewards[i] = float(reward)
        self.next_obs[i] = torch.as_tensor(next_obs)
        self.dones[i] = float(done)
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> tuple[torch.Tensor, ...]:
        idx = torch.randint(0, self.size, (batch_size,), device=self.obs.device)
        return self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.dones[idx]

    FIELDS = ("obs", "actions", "rewards", "next_obs", "dones")

    def state_dict(self) -> dict:
        """The filled part only, with the write position."""
        fields = {name: common.filled(getattr(self, name), self.size) for name in self.FIELDS}
        return {"capacity": self.capacity, "size": self.size, "ptr": self.ptr, **fields}

    def load_state_dict(self, state: dict) -> None:
        self.size = state["size"]
        for name in self.FIELDS:
            getattr(self, name)[: self.size] = state[name]
        # A larger capacity (min(buffer_size, total_timesteps) of an extended run) means the buffer
        # never wrapped: it goes on after its last transition.
        self.ptr = state["ptr"] if state["capacity"] == self.capacity else self.size

    @classmethod
    def from_dataset(cls, data: common.OfflineDataset, device: torch.device) -> ReplayBuffer:
        rb = cls(data.observations.shape[1], data.actions.shape[1], len(data), device)
        rb.obs.copy_(torch.from_numpy(data.observations))
        rb.actions.copy_(torch.from_numpy(data.actions))
        rb.rewards.copy_(torch.from_numpy(data.rewards)[:, None])
        rb.next_obs.copy_(torch.from_numpy(data.next_observations))
        rb.dones.copy_(torch.from_numpy(data.terminals)[:, None])
        rb.size = len(data)
        return rb


# ---------------------------------------------------------------------------------------------
# SQT
# ---------------------------------------------------------------------------------------------
@torch.no_grad()
def sqt_penalty(next_qs: torch.Tensor, alpha: float) -> torch.Tensor:
    """alpha * std[B] (paper eq. 10): the batch mean of the Bessel-corrected std across the
    critics (dim 0 of `next_qs`, shape (N, B, 1)). A scalar, with no gradient."""
    return alpha * next_qs.std(dim=0).mean()


def sqt_coefficient(step: int, alpha: float, t_switch: int, ramp_steps: int) -> float:
    """The alpha in force at `step`: 0 before t_switch (TD3 bit for bit; paper Appendix), then
    alpha, or with `ramp_steps` a linear ramp from 0 at t_switch to alpha at t_switch + ramp_steps."""
    if step < t_switch:
        return 0.0
    if ramp_steps == 0:
        return alpha
    return alpha * min(1.0, (step - t_switch) / ramp_steps)


# ---------------------------------------------------------------------------------------------
# The agent: one gradient step at a time
# ---------------------------------------------------------------------------------------------
class TD3:
    def __init__(self, obs_dim: int, act_dim: int, action_low, action_high, args: Args, device):
        self.args = args
        self.actor = Actor(obs_dim, act_dim, action_low, action_high).to(device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.qf = Critic(obs_dim, act_dim).to(device)
        self.qf_target = copy.deepcopy(self.qf).requires_grad_(False)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.learning_rate, fused=True)
        self.q_optimizer = torch.optim.Adam(self.qf.parameters(), lr=args.learning_rate, fused=True)
        self.action_low = torch.as_tensor(action_low, dtype=torch.float32, device=device)
        self.action_high = torch.as_tensor(action_high, dtype=torch.float32, device=device)
        self.num_updates = 0
        self.bc_alpha = args.bc_alpha if args.offline else None
        self.actor_params, self.qf_params = list(self.actor.parameters()), list(self.qf.parameters())
        self.target_params = list(self.actor_target.parameters()) + list(self.qf_target.parameters())
        if args.compile:
            # Each whole step is one graph (critic_step, actor_step): with only the losses compiled,
            # Adam, Polyak and zero_grad stayed eager, with ~31% of a TD3 update in Python and
            # dispatch, and it was no faster than eager. trace_autograd_ops: the graph holds the
            # backward (torch.autograd.grad); fallback_random: eager mode's stream of policy-noise
            # draws; cpp_wrapper: the CPU kernels are called from C++, not from Python.
            torch._inductor.config.fallback_random = True
            torch._dynamo.config.trace_autograd_ops = True
            options = {"triton.cudagraphs": args.cuda_graphs, "cpp_wrapper": torch.device(device).type == "cpu"}
            # A step's compiled variants (dynamo's cache entries) are shared by all agents of the process:
            # the critic step has 2 for the first configuration (alpha 0, then alpha dynamic) and 1 more for
            # each other network size or option set and the first change of the batch size or of a float
            # hyperparameter (then dynamic). Past dynamo's default limit of 8 (a notebook or sweep building
            # several configurations in one process) it would run the step eagerly, slowly and
            # unannounced. Ours, RECOMPILE_LIMIT, holds ~60 configurations; fullgraph makes passing it
            # an error (as it makes a graph break one).
            limit = max(RECOMPILE_LIMIT, torch._dynamo.config.recompile_limit)  # or a higher one dynamo was given
            self.critic_step = torch.compile(self.critic_step, fullgraph=True, recompile_limit=limit, options=options)
            self.actor_step = torch.compile(self.actor_step, fullgraph=True, recompile_limit=limit, options=options)

    @torch.no_grad()
    def target(self, rewards, next_obs, dones, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The SQT target (eq. 11) and std[B]. TD3's target policy smoothing picks a' (eq. 4)."""
        scale = self.actor.action_scale
        noise = torch.randn((len(next_obs), scale.numel()), device=scale.device) * self.args.policy_noise
        noise = noise.clamp(-self.args.noise_clip, self.args.noise_clip) * scale
        next_actions = (self.actor_target(next_obs) + noise).clamp(self.action_low, self.action_high)
        next_qs = self.qf_target(next_obs, next_actions)  # (2, B, 1)
        sqt_std = sqt_penalty(next_qs, 1.0)  # std[B]; the penalty is alpha times it
        next_q_value = rewards + (1.0 - dones) * self.args.gamma * next_qs.min(dim=0).values
        return next_q_value - alpha * sqt_std, sqt_std

    def critic_loss(self, obs, actions, rewards, next_obs, dones, alpha: float) -> tuple[torch.Tensor, ...]:
        """The critics' MSE to the SQT target, summed over the critics: (loss, Q (2, B, 1), std[B]).
        With --bf16 the networks' hidden layers run in bfloat16; target and loss stay float32."""
        with torch.autocast(obs.device.type, torch.bfloat16, enabled=self.args.bf16):
            next_q_value, sqt_std = self.target(rewards, next_obs, dones, alpha)
            qs = self.qf(obs, actions)
        return ((qs - next_q_value) ** 2).mean(dim=(1, 2)).sum(), qs, sqt_std

    def actor_loss(self, obs, actions) -> torch.Tensor:
        """-Q1(s, pi(s)); offline, TD3+BC's lambda * that plus behavior cloning."""
        with torch.autocast(obs.device.type, torch.bfloat16, enabled=self.args.bf16):
            pi = self.actor(obs)
            q1_pi = self.qf(obs, pi, members=slice(0, 1))
        if self.bc_alpha is None:
            return -q1_pi.mean()
        lmbda = self.bc_alpha / q1_pi.abs().mean().detach()  # TD3+BC: lambda = bc_alpha / mean|Q|
        return -lmbda * q1_pi.mean() + F.mse_loss(pi, actions)

    # --compile's two steps: `update`'s eager code, written so that each compiles to one graph.
    # torch.compile breaks the graph at Optimizer.step (on purpose), at fused Adam (compiler-
    # disabled), at zero_grad and at requires_grad_; so the gradients come from torch.autograd.grad
    # (the actor's of the actor's parameters only: what freezing the critic gives in eager mode), and
    # Adam is adam_step, Adam written out, on the optimizer's own state and hyperparameters.
    def critic_step(self, obs, actions, rewards, next_obs, dones, alpha: float, adam) -> tuple[torch.Tensor, ...]:
        qf_loss, qs, sqt_std = self.critic_loss(obs, actions, rewards, next_obs, dones, alpha)
        adam_step(torch.autograd.grad(qf_loss, self.qf_params), adam)
        return qf_loss.detach(), qs.detach(), sqt_std

    def actor_step(self, obs, actions, adam) -> torch.Tensor:
        actor_loss = self.actor_loss(obs, actions)
        adam_step(torch.autograd.grad(actor_loss, self.actor_params), adam)
        polyak_update(self.target_params, self.actor_params + self.qf_params, self.args.tau)
        return actor_loss.detach()

    def update(self, batch: tuple[torch.Tensor, ...], alpha: float) -> dict[str, torch.Tensor]:
        """One critic step, and every `policy_frequency` steps one actor step and the Polyak
        updates. Returns detached metrics (tensors: no GPU sync here)."""
        obs, actions, rewards, next_obs, dones = batch
        self.num_updates += 1
        static = self.args.cuda_graphs  # adam_state: the optimizers' tensors marked static for CUDA graphs
        if static:
            torch.compiler.cudagraph_mark_step_begin()  # the previous step's graph outputs are consumed
        if self.args.compile:
            qf_loss, qs, sqt_std = self.critic_step(obs, actions, rewards, next_obs, dones, alpha,
                                                    adam_state(self.q_optimizer, static))  # fmt: skip
        else:
            qf_loss, qs, sqt_std = self.critic_loss(obs, actions, rewards, next_obs, dones, alpha)
            self.q_optimizer.zero_grad()
            qf_loss.backward()
            self.q_optimizer.step()
        metrics = {
            "losses/qf1_values": qs[0].mean().detach(),
            "losses/qf2_values": qs[1].mean().detach(),
            "losses/qf_loss": qf_loss.detach(),
            "losses/sqt_std": sqt_std,
            "losses/sqt_penalty": alpha * sqt_std,
        }
        if self.num_updates % self.args.policy_frequency == 0:
            if self.args.compile:
                actor_loss = self.actor_step(obs, actions, adam_state(self.actor_optimizer, static))
            else:
                # The actor's gradient needs no critic weight gradients: freezing the critic skips them.
                self.qf.requires_grad_(False)
                actor_loss = self.actor_loss(obs, actions)
                self.actor_optimizer.zero_grad()
                actor_loss.backward()
                self.actor_optimizer.step()
                self.qf.requires_grad_(True)
                polyak_update(self.target_params, self.actor_params + self.qf_params, self.args.tau)
            metrics["losses/actor_loss"] = actor_loss.detach()
        if self.args.cuda_graphs:  # a graph's outputs are overwritten by its next replay
            metrics = {key: value.clone() for key, value in metrics.items()}
        return metrics

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "qf": self.qf.state_dict(),
            "qf_target": self.qf_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "q_optimizer": self.q_optimizer.state_dict(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        for name in ("actor", "actor_target", "qf", "qf_target", "actor_optimizer", "q_optimizer"):
            getattr(self, name).load_state_dict(state[name])
        self.num_updates = state["num_updates"]


@torch.no_grad()
def polyak_update(target_params: list[torch.Tensor], params: list[torch.Tensor], tau: float) -> None:
    """target <- target + tau * (param - target), for all parameters in one call."""
    torch._foreach_lerp_(target_params, params, tau)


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
    reused pow (a compiled update from a real run's state: 1.035x). Equal to torch's Adam to float32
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


def load_actor(path: str | Path) -> Actor:
    """`actor = td3_sqt.load_actor("runs/<run>/model.pt")`, then `actor.act(obs)` on raw observations."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    actor = Actor(ckpt["obs_dim"], ckpt["act_dim"])
    actor.load_state_dict(ckpt["actor"])
    return actor


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------
def train(args: Args) -> dict:
    """Train TD3+SQT (or TD3+BC+SQT with --offline); returns the run's directory and results.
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

    agent = TD3(obs_dim, act_dim, low, high, args, device)
    fingerprint = None
    if data is not None:
        fingerprint = common.dataset_fingerprint(data)
        if args.normalize_states:  # TD3+BC: per-dimension mean and std + 1e-3 of the dataset's states
            mean, std = data.observations.mean(0), data.observations.std(0) + 1e-3
            data.observations = (data.observations - mean) / std
            data.next_observations = (data.next_observations - mean) / std
            agent.actor.obs_mean.copy_(torch.from_numpy(mean))
            agent.actor.obs_std.copy_(torch.from_numpy(std))
        rb = ReplayBuffer.from_dataset(data, device)
    else:
        rb = ReplayBuffer(obs_dim, act_dim, min(args.buffer_size, args.total_timesteps), device)
    if resumed is not None:
        with common.loading_checkpoint(resumed, fingerprint):
            agent.load_state_dict(resumed.state["agent"])
            if data is None:  # offline, the buffer is the dataset
                rb.load_state_dict(resumed.state.pop("buffer"))

    run_dir = resumed.run_dir if resumed else common.make_run_dir(env_id, args.exp_name, args.seed, args.run_dir)
    resolved = {**asdict(args), "run_dir": str(run_dir), "env_id": env_id, "alpha": alpha, "t_switch": t_switch}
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

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        return agent.actor.act(torch.as_tensor(obs, dtype=torch.float32, device=device)).cpu().numpy()

    @torch.no_grad()
    def q_value(states: np.ndarray) -> np.ndarray:
        actor = agent.actor
        s = (torch.as_tensor(states, device=device) - actor.obs_mean) / actor.obs_std
        return agent.qf(s, actor(s)).mean(dim=0).cpu().numpy()  # mean over the critics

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

    def save_run_checkpoint(step: int) -> None:
        """checkpoint.pt: everything the loop below needs to go on from `step` exactly."""
        guard.check(step, agent.state_dict())  # never a checkpoint of a diverged state
        common.save_checkpoint(run_dir, SCRIPT, step, resolved, {
            "agent": agent.state_dict(),
            "buffer": None if args.offline else rb.state_dict(),
            "dataset": fingerprint,
            "loop": {"episode": None if args.offline else env.state_dict(), "episode_return": episode_return,
                     "episode_length": episode_length, "metrics": metrics},
            "rng": common.rng_state({"exploration": rng}),
            "log": {"evaluations": evaluations, "elapsed_s": time.time() - start_time, "eval_time_s": eval_time},
        })  # fmt: skip
        guard.checkpoint_step = step

    rng = np.random.default_rng(args.seed)
    action_scale = (high - low) / 2  # TD3's N(0, 0.1 * max_action), for any Box
    obs, _ = env.reset(seed=args.seed)
    env.action_space.seed(args.seed)
    episode_return, episode_length, metrics = 0.0, 0, {}
    learning_starts = 0 if args.offline else args.learning_starts
    start_step = 0
    if resumed is not None:
        loop, log = resumed.state["loop"], resumed.state["log"]
        if not args.offline:
            obs = env.load_state_dict(loop["episode"])
        episode_return, episode_length, metrics = loop["episode_return"], loop["episode_length"], loop["metrics"]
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
        for global_step in pbar:
            if not args.offline:
                if global_step < args.learning_starts:
                    action = env.action_space.sample()
                else:
                    noise = rng.normal(0.0, args.exploration_noise, size=act_dim) * action_scale
                    action = (policy(obs) + noise).clip(low, high)
                next_obs, reward, terminated, truncated, _ = env.step(action)
                # A time limit is not a termination: bootstrap through it, from the true final state.
                rb.add(obs, action, reward, next_obs, terminated)
                obs = next_obs
                episode_return += float(reward)
                episode_length += 1
                if terminated or truncated:
                    writer.add_scalar("charts/episodic_return", episode_return, global_step + 1)
                    writer.add_scalar("charts/episodic_length", episode_length, global_step + 1)
                    obs, _ = env.reset()
                    episode_return, episode_length = 0.0, 0

            if global_step >= learning_starts:
                if train_start is None:
                    train_start = (time.time(), eval_time)
                alpha_t = sqt_coefficient(global_step, alpha, t_switch, args.alpha_ramp_steps)
                with common.denormals_flushed():  # faster in long runs, the same weights: see there
                    step_metrics = agent.update(rb.sample(args.batch_size), alpha_t)
                guard.observe(step_metrics)
                metrics.update(step_metrics)

            step = global_step + 1
            if step % LOG_EVERY == 0:
                guard.check(step)
                sps = step / (time.time() - start_time)
                writer.add_scalar("charts/SPS", sps, step)
                if metrics:
                    writer.add_scalar("charts/sqt_alpha", alpha_t, step)
                    for key, value in metrics.items():
                        writer.add_scalar(key, value.item(), step)
            if step % args.eval_freq == 0 or step == args.total_timesteps:
                run_evaluation(step)
            # The one per-step cost of checkpoints and signals: this comparison.
            if step == next_checkpoint or stop.signum:
                if args.checkpoint_freq:
                    save_run_checkpoint(step)
                    next_checkpoint = common.next_checkpoint_step(step, args.checkpoint_freq, args.total_timesteps)
                if stop.signum:
                    raise common.Interrupted(stop.signum, step, run_dir, SCRIPT, args.checkpoint_freq > 0)
        guard.check(args.total_timesteps)
    except common.Diverged:
        save_model = False
        raise
    finally:
        stop.restore()
        pbar.close()
        if save_model:
            torch.save({**agent.state_dict(), "obs_dim": obs_dim, "act_dim": act_dim, "args": resolved},
                       run_dir / "model.pt")  # fmt: skip
        eval_log.close()
        writer.close()
        env.close()
        eval_env.close()
        if args.track:
            wandb.finish()

    train_sps = None
    if train_start is not None:
        trained = args.total_timesteps - max(learning_starts, start_step)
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
