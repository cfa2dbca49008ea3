"""REDQ + SQT: Randomized Ensembled Double Q-learning (Chen et al., 2021), SAC with `num_q`
critics, `utd_ratio` critic updates per environment step and the min over a random subset of
`num_min` target critics, with the Std Q-target of "Conservative Reinforcement Learning by
Q-function Disagreement"; offline, the same with a TD3+BC-style behavior-cloning term
(Fujimoto & Gu, 2021) in the actor loss.

    y = r + gamma * (1 - done) * (min_{i in M} Q'_i(s', a') - ent_coef * log pi(a'|s') - alpha * std[B])
                                       (std[B]: paper eq. 10; M: num_min of the N critics; --sqt-form bootstrap)

std[B] is over all N target critics. The penalty sits inside the bootstrap, as in the SQT authors'
code, so a terminal transition carries none. `--sqt-form eq11` is the paper's eq. 11,
alpha * std[B] subtracted outside gamma * (1 - done) (adding the (1 - done) that eq. 11 leaves out).

Online:     python redq_sqt.py --env-id Hopper-v5           (alpha, t_switch from the paper's tables)
Plain REDQ: python redq_sqt.py --env-id Hopper-v5 --alpha 0
Offline:    python redq_sqt.py --offline --dataset hopper_medium-v2.hdf5
Resume:     python redq_sqt.py --resume runs/<run>          (exactly where it stopped; docs/long-runs.md)
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import common

ALGORITHM = "REDQ"
SCRIPT = Path(__file__).name
Range = common.Range  # each numeric flag's valid values, checked before a run starts
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SAC's log-std clamp, as in REDQ's code
LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


@dataclass
class Args(common.RunArgs):
    # The generic flags (seed, device, speed, logging, outputs, checkpoints, evaluation) are
    # common.RunArgs'; here the script's defaults of some, then the algorithm's, SQT's and offline's.
    exp_name: str = "redq_sqt"
    """the name of this experiment, part of the run directory's name"""
    # An online REDQ step is 20 updates, so checkpoints can come more often (what one costs: docs/long-runs.md).
    checkpoint_freq: int = 1_000
    """steps between full-state checkpoints (checkpoint.pt, also at the end and on SIGTERM/Ctrl-C); 0: none"""

    # --- REDQ (SAC base; REDQ's authors' hyperparameters) ---
    env_id: str | None = None
    """the environment id; None: Hopper-v5 online, the dataset's environment offline"""
    total_timesteps: Annotated[int, Range(1)] = 1_000_000
    """environment steps online, gradient steps offline (with --utd-ratio n offline: n critic updates, one actor's)"""
    learning_rate: Annotated[float, Range(0, low_open=True)] = 3e-4
    """Adam learning rate of actor, critics and entropy coefficient"""
    buffer_size: Annotated[int, Range(1)] = 1_000_000
    """replay buffer capacity"""
    gamma: Annotated[float, Range(0, 1)] = 0.99
    """discount factor"""
    tau: Annotated[float, Range(0, 1, low_open=True)] = 0.005
    """Polyak coefficient of the target critics, applied after every critic update"""
    batch_size: Annotated[int, Range(1)] = 256
    """minibatch size"""
    learning_starts: Annotated[int, Range(0)] = 5_000
    """random-action steps before training starts (online)"""
    num_q: Annotated[int, Range(2, why="SQT's std needs two critics")] = 10
    """number of critics N"""
    num_min: Annotated[int, Range(1)] = 2  # and <= num_q
    """size M of the random subset of target critics the target takes the min over, one per update"""
    utd_ratio: Annotated[int | None, Range(1)] = None
    """critic updates per step (one actor and entropy update); None: 20 online (REDQ's), 1 offline"""
    ent_coef: Annotated[float | None, Range(0)] = None
    """SAC's entropy coefficient, fixed; None: tuned automatically from 1 (log_ent_coef = 0)"""
    target_entropy: Annotated[float | None, Range()] = None
    """target entropy of the automatic tuning; None: REDQ's per-environment table, else -action_dim"""

    # --- SQT ---
    alpha: Annotated[float | Literal["auto"] | None, Range(0)] = None
    """SQT coefficient; None: Table 6's, else 1; 0: plain REDQ; auto: from the critic's bias (docs/auto-alpha.md)"""
    t_switch: Annotated[int | None, Range(0)] = None
    """environment step at which SQT starts (offline: training step); None: Table 5's, else 100,000 (--alpha auto: 0)"""
    alpha_ramp_steps: Annotated[int, Range(0)] = 0
    """ramp alpha linearly from 0 over this many steps after t_switch; 0 jumps, as in the paper"""
    sqt_form: Literal["bootstrap", "eq11"] = "bootstrap"
    """bootstrap: SQT's penalty inside gamma * (1 - done) (the authors' code); eq11: outside (the paper's eq. 11)"""

    # --- offline (SAC + TD3+BC's behavior cloning) ---
    offline: bool = False
    """train on a fixed dataset with a behavior-cloning actor loss instead of interacting"""
    dataset: str | None = None
    """D4RL HDF5 file, Minari dataset id, or Minari dataset directory"""
    bc_alpha: Annotated[float, Range(0)] = 2.5
    """TD3+BC's alpha: actor loss bc_alpha / mean|Q| * SAC loss + MSE(pi's mean action, a)"""
    normalize_states: bool = True
    """normalize states by the dataset's mean and std + 1e-3 (offline; TD3+BC's)"""


def check_settings(args: Args) -> None:
    """REDQ's subset is drawn from the ensemble (common.Run checks the ranges first); --target-entropy steers
    SAC's tuning of ent_coef, which a fixed --ent-coef turns off."""
    if args.num_min > args.num_q:
        raise common.ConfigError(f"--num-min must be in [1, --num-q = {args.num_q}], got {args.num_min}")
    if args.ent_coef is not None and args.target_entropy is not None and not args.resume:  # resumed: as recorded
        raise common.ConfigError("--target-entropy applies only when ent_coef is tuned, not with a fixed --ent-coef")


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
def redq_init_(module: nn.Module) -> None:
    """REDQ's code initializes every nn.Linear, critics and actor alike, with xavier_uniform_ (gain 1)
    weights and zero biases: the ensemble's initial spread (what SQT's std starts from) is REDQ's."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        nn.init.zeros_(module.bias)


class Actor(nn.Module):
    """SAC's tanh-Gaussian policy: a shared 256-256 ReLU trunk, then mean and log-std heads.

    `forward` and `sample` take the (normalized) states the buffer holds; `act` takes raw
    observations, so a saved actor carries its offline state normalization with it."""

    def __init__(self, obs_dim: int, act_dim: int, action_low=-1.0, action_high=1.0):
        super().__init__()
        self.trunk = nn.Sequential(
            nn.Linear(obs_dim, 256), nn.ReLU(),
            nn.Linear(256, 256), nn.ReLU(),
        )  # fmt: skip
        self.fc_mean = nn.Linear(256, act_dim)
        self.fc_logstd = nn.Linear(256, act_dim)
        self.apply(redq_init_)
        low = torch.as_tensor(action_low, dtype=torch.float32).expand(act_dim)
        high = torch.as_tensor(action_high, dtype=torch.float32).expand(act_dim)
        self.register_buffer("action_scale", (high - low) / 2)
        self.register_buffer("action_bias", (high + low) / 2)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-std of the Gaussian before the tanh."""
        h = self.trunk(obs)
        mean, log_std = common.float32_layer(self.fc_mean, h), common.float32_layer(self.fc_logstd, h)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A reparameterized action a ~ pi(.|s), its log-probability (B, 1), and the deterministic
        action tanh(mean); both actions scaled to the bounds.

        The log-probability is that of tanh(u) in [-1, 1], before scaling, as in REDQ's code: the
        target-entropy table is meant for that space."""
        mean, log_std = self(obs)
        eps = torch.randn_like(mean)
        u = mean + log_std.exp() * eps
        # log N(u; mean, std) - log(1 - tanh(u)^2), the second written 2 (log 2 - u - softplus(-2u))
        # so that it stays finite where tanh saturates.
        log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        log_prob = -0.5 * eps.pow(2) - log_std - LOG_SQRT_2PI - log_det
        return self.squash(u), log_prob.sum(dim=-1, keepdim=True), self.squash(mean)

    def squash(self, u: torch.Tensor) -> torch.Tensor:
        return torch.tanh(u) * self.action_scale + self.action_bias

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(mean), scaled to the bounds."""
        return self.squash(self(obs)[0])

    @torch.no_grad()
    def act(self, raw_obs: torch.Tensor | np.ndarray, deterministic: bool = True) -> torch.Tensor:
        """tanh(mean) (evaluation) or a sampled action (exploration), from raw observations."""
        raw_obs = torch.as_tensor(raw_obs, dtype=torch.float32, device=self.obs_mean.device)  # a MuJoCo env's float64
        obs = (raw_obs - self.obs_mean) / self.obs_std
        return self.mode(obs) if deterministic else self.sample(obs)[0]


class VectorizedLinear(nn.Module):
    """`num_q` independent linear layers applied in one batched matmul: (N, B, in) -> (N, B, out).

    Initialized as REDQ's code initializes each critic's nn.Linear: xavier_uniform_ weights,
    U(-b, b) with b = sqrt(6 / (in + out)) from one member's fan-in and fan-out (fed the stacked
    (N, in, out) weight, xavier_uniform_ would take in * out as the fan-in and N * out as the fan-out),
    and zero biases."""

    def __init__(self, in_features: int, out_features: int, num_q: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_q, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(num_q, 1, out_features))
        bound = math.sqrt(6.0 / (in_features + out_features))
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        weight, bias = self.weight, self.bias
        if members is not None:  # only these members (REDQ's target subset while alpha is 0)
            weight, bias = weight[members], bias[members]
        if x.dim() == 2:  # the same input for every member: a stride-0 view, not a copy
            x = x.expand(len(weight), *x.shape)
        # bmm, then the bias: compiled, the add fuses into the ReLU that follows, where baddbmm first
        # copies the broadcast bias into its output for the GEMM to read back (docs/speed.md); eager,
        # the same values but for the last bits. The bias in the product's dtype keeps --bf16's activations bfloat16.
        out = torch.bmm(x, weight)
        return out + bias.to(out.dtype)


class Critic(nn.Module):
    """`num_q` critics, each 256-256 ReLU on concat(s, a), evaluated in one call: (N, B, 1)."""

    def __init__(self, obs_dim: int, act_dim: int, num_q: int):
        super().__init__()
        self.num_q = num_q
        self.layers = nn.ModuleList(
            [VectorizedLinear(obs_dim + act_dim, 256, num_q),
             VectorizedLinear(256, 256, num_q),
             VectorizedLinear(256, 1, num_q)]
        )  # fmt: skip

    def forward(self, obs: torch.Tensor, act: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        x = torch.cat([obs, act], dim=-1)
        for layer in self.layers[:-1]:
            x = F.relu(layer(x, members))
        return common.float32_layer(self.layers[-1], x, members)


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
        self.transfers = common.HostTransfers(device)

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, done: bool):
        i, o, a = self.ptr, len(obs), len(action)
        # The transition in one copy to the device (on CUDA not waited for), then into its rows.
        row = self.transfers.to_device(np.concatenate([obs, action, next_obs, [reward, done]]))
        self.obs[i], self.actions[i], self.next_obs[i] = row[:o], row[o : o + a], row[o + a : -2]
        self.rewards[i], self.dones[i] = row[-2], row[-1]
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
        rewards, terminals = data.rewards[:, None], data.terminals[:, None]
        columns = (data.observations, data.actions, rewards, data.next_observations, terminals)
        for name, column in zip(cls.FIELDS, columns, strict=True):
            getattr(rb, name).copy_(torch.from_numpy(column))
        rb.size = len(data)
        return rb


# ---------------------------------------------------------------------------------------------
# SQT
# ---------------------------------------------------------------------------------------------
@torch.no_grad()
def sqt_std(next_qs: torch.Tensor) -> torch.Tensor:
    """std[B] (paper eq. 10): the batch mean of the Bessel-corrected std across the critics (dim 0
    of `next_qs`, shape (N, B, 1)). A scalar, with no gradient; SQT's penalty is alpha times it."""
    return next_qs.std(dim=0).mean()


def sqt_coefficient(step: int, alpha: float, t_switch: int, ramp_steps: int) -> float:
    """The alpha in force at `step`: 0 before t_switch (REDQ bit for bit; paper Appendix), then
    alpha, or with `ramp_steps` a linear ramp from 0 at t_switch to alpha at t_switch + ramp_steps."""
    if step < t_switch:
        return 0.0
    if ramp_steps == 0:
        return alpha
    return alpha * min(1.0, (step - t_switch) / ramp_steps)


# ---------------------------------------------------------------------------------------------
# The agent: one step (utd_ratio critic updates, one actor and entropy update) at a time
# ---------------------------------------------------------------------------------------------
class REDQ:
    """SAC with `num_q` critics, `utd_ratio` critic updates per step, min over a random subset."""

    def __init__(self, obs_dim: int, act_dim: int, action_low, action_high, args: Args, device, target_entropy: float):
        self.args = args
        self.actor = Actor(obs_dim, act_dim, action_low, action_high).to(device)
        self.qf = Critic(obs_dim, act_dim, args.num_q).to(device)
        self.qf_target = copy.deepcopy(self.qf).requires_grad_(False)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.learning_rate, fused=True)
        self.q_optimizer = torch.optim.Adam(self.qf.parameters(), lr=args.learning_rate, fused=True)
        self.target_entropy = target_entropy
        self.autotune = args.ent_coef is None
        # SAC's automatic entropy tuning; log_ent_coef starts at 0 (ent_coef = 1), as in REDQ's code.
        self.log_ent_coef = torch.zeros((), device=device, requires_grad=True)
        self.ent_coef_optimizer = torch.optim.Adam([self.log_ent_coef], lr=args.learning_rate, fused=True)
        if self.autotune:
            self.ent_coef = self.log_ent_coef.detach().exp()
        else:
            self.ent_coef = torch.tensor(args.ent_coef, device=device)
        self.num_updates = 0  # critic updates
        self.qf_params, self.qf_target_params = list(self.qf.parameters()), list(self.qf_target.parameters())
        self.device = torch.device(device)
        self.bc_alpha = args.bc_alpha if args.offline else None
        # Speed: each optimizer step runs through its common.Step, which passes it its optimizers and
        # where --compile and --cuda-graphs wrap it; alpha reaches the critic step as a device tensor.
        self.sqt_alpha = common.DeviceScalar(device)
        self.critic_update = common.Step(self.critic_step, [self.q_optimizer], args, static=[self.sqt_alpha.tensor])
        entropy_optimizers = [self.ent_coef_optimizer] if self.autotune else []
        self.actor_update = common.Step(self.actor_step, [self.actor_optimizer, *entropy_optimizers], args)

    def sample_subset(self) -> torch.Tensor:
        """REDQ's M distinct critic indices, drawn uniformly for each update."""
        return torch.randperm(self.args.num_q, device=self.device)[: self.args.num_min]

    @torch.no_grad()
    def target(
        self,
        rewards,
        next_obs,
        dones,
        alpha: float | torch.Tensor,
        subset: torch.Tensor | None = None,
        need_std: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The SQT target in --sqt-form's form, and std[B], on REDQ's soft target: the min over the
        target critics in `subset` (default: a fresh `sample_subset()`, one for the whole batch) at
        a' ~ pi(s'), minus the entropy term. With alpha 0 and `need_std` False only the subset's
        target critics run (REDQ's own cost) and std[B] is None. (`update` passes alpha as the
        step's 0-dim tensor, with need_std True whenever alpha > 0: a compiled step cannot branch
        on a tensor's value.)"""
        next_actions, next_log_pi, _ = self.actor.sample(next_obs)
        if subset is None:
            subset = self.sample_subset()
        if need_std or (isinstance(alpha, float) and alpha > 0):
            # All N target critics in one call: the std is over all of them (paper eq. 10),
            # the min over the subset only, as REDQ does.
            next_qs = self.qf_target(next_obs, next_actions)  # (N, B, 1)
            std = sqt_std(next_qs)  # std[B] (paper eq. 10)
            subset_qs = next_qs[subset]
        else:
            subset_qs, std = self.qf_target(next_obs, next_actions, members=subset), None  # (M, B, 1)
        q_hat = subset_qs.min(dim=0).values - self.ent_coef * next_log_pi
        gamma = self.args.gamma
        if std is None:  # alpha 0: REDQ's own target
            y = rewards + (1.0 - dones) * gamma * q_hat
        elif self.args.sqt_form == "bootstrap":  # the SQT authors' code: no penalty on a terminal transition
            y = rewards + (1.0 - dones) * gamma * (q_hat - alpha * std)
        else:  # "eq11", the paper's eq. 11
            y = rewards + (1.0 - dones) * gamma * q_hat - alpha * std
        return y, std

    def critic_loss(
        self, obs, actions, rewards, next_obs, dones, alpha: float | torch.Tensor, need_std: bool = True
    ) -> tuple[torch.Tensor, ...]:
        """The critics' MSE to the SQT target, summed over the critics: (loss, Q (N, B, 1), std[B], or None
        where need_std is False).
        With --bf16 the networks' hidden layers run in bfloat16; target and loss stay float32."""
        next_q_value, sqt_std = self.target(rewards, next_obs, dones, alpha, need_std=need_std)
        qs = self.qf(obs, actions)
        return ((qs - next_q_value) ** 2).mean(dim=(1, 2)).sum(), qs, sqt_std

    def actor_loss(self, obs, actions) -> tuple[torch.Tensor, ...]:
        """SAC's actor loss on the mean of the N critics (as REDQ's code), offline in TD3+BC's form:
        (loss, log pi(a~|s), Q_i(s, a~) (N, B, 1))."""
        pi, log_pi, pi_mode = self.actor.sample(obs)
        q_pi = self.qf(obs, pi)  # (N, B, 1)
        q_pi_mean = q_pi.mean(dim=0)
        actor_loss = (self.ent_coef * log_pi - q_pi_mean).mean()
        if self.bc_alpha is not None:  # TD3+BC's form: lambda = bc_alpha / mean|Q| (detached), plus BC
            lmbda = self.bc_alpha / q_pi_mean.abs().mean().detach()
            actor_loss = lmbda * actor_loss + F.mse_loss(pi_mode, actions)
        return actor_loss, log_pi, q_pi

    def ent_coef_loss(self, log_pi: torch.Tensor) -> torch.Tensor:
        """SAC's temperature loss: raises ent_coef while the policy's entropy -log pi is below the target."""
        return -(self.log_ent_coef * (log_pi.detach() + self.target_entropy)).mean()

    # The two optimizer steps. `common.minimize` is an Adam step on the given optimizer's parameters
    # only: the actor's step computes no critic weight gradients. need_std is a Python bool a
    # compiled step is specialized on: while alpha is 0 the critic step is two graphs, the
    # subset-only one and the last update's with all N target critics.
    def critic_step(
        self, obs, actions, rewards, next_obs, dones, alpha: torch.Tensor, need_std: bool, q_optimizer
    ) -> tuple:
        qf_loss, qs, sqt_std = self.critic_loss(obs, actions, rewards, next_obs, dones, alpha, need_std)
        common.minimize(qf_loss, q_optimizer)
        polyak_update(self.qf_target_params, self.qf_params, self.args.tau)
        return qf_loss.detach(), qs.detach(), sqt_std

    def actor_step(self, obs, actions, actor_optimizer, ent_coef_optimizer=None) -> tuple:
        """The actor step and, when tuned, the entropy step (on the log pi from before the actor's
        update): (actor loss, log pi, Q_i(s, a~), entropy loss or None)."""
        actor_loss, log_pi, q_pi = self.actor_loss(obs, actions)
        common.minimize(actor_loss, actor_optimizer)
        ent_coef_loss = None
        if ent_coef_optimizer is not None:  # raise ent_coef while the policy's entropy is below the target
            ent_coef_loss = self.ent_coef_loss(log_pi)
            common.minimize(ent_coef_loss, ent_coef_optimizer)
            ent_coef_loss = ent_coef_loss.detach()
        return actor_loss.detach(), log_pi.detach(), q_pi.detach(), ent_coef_loss

    def update(self, batch: tuple[torch.Tensor, ...], alpha: float) -> dict[str, torch.Tensor]:
        """`utd_ratio` critic steps, each on its own `batch_size` slice of `batch` and each followed
        by the Polyak update, then one actor step and one entropy step on the last slice. Returns
        detached metrics (tensors: no GPU sync here)."""
        alpha_t = self.sqt_alpha.set(alpha)
        # One sample of utd_ratio * batch_size rows, cut into slices: the same i.i.d. uniform
        # minibatches as utd_ratio separate samples, in one indexing call.
        slices = list(zip(*(x.split(self.args.batch_size) for x in batch), strict=True))
        for i, (obs, actions, rewards, next_obs, dones) in enumerate(slices):
            self.num_updates += 1
            # While alpha is 0 only the last update (whose metrics are kept) evaluates all N target
            # critics for std[B]; the others need only the subset's.
            need_std = alpha > 0 or i == len(slices) - 1
            qf_loss, qs, sqt_std = self.critic_update(obs, actions, rewards, next_obs, dones, alpha_t, need_std)
        actor_loss, log_pi, q_pi, ent_coef_loss = self.actor_update(obs, actions)
        metrics = {"losses/qf1_values": qs[0].mean(), "losses/qf2_values": qs[1].mean(), "losses/qf_loss": qf_loss}
        metrics.update(
            {"losses/sqt_std": sqt_std, "losses/sqt_penalty": alpha_t * sqt_std, "losses/actor_loss": actor_loss}
        )
        metrics.update({"losses/q_ensemble_mean": q_pi.mean(), "losses/q_ensemble_std": q_pi.std(dim=0).mean()})
        if self.autotune:
            self.ent_coef = self.log_ent_coef.detach().exp()
            metrics["losses/ent_coef_loss"] = ent_coef_loss
        metrics["losses/ent_coef"] = self.ent_coef
        return metrics

    SAVED = ("actor", "qf", "qf_target", "actor_optimizer", "q_optimizer", "ent_coef_optimizer")

    def state_dict(self) -> dict:
        state = {name: getattr(self, name).state_dict() for name in self.SAVED}
        return {**state, "log_ent_coef": self.log_ent_coef.detach().clone(), "num_updates": self.num_updates}

    def load_state_dict(self, state: dict) -> None:
        for name in self.SAVED:
            getattr(self, name).load_state_dict(state[name])
        with torch.no_grad():
            self.log_ent_coef.copy_(state["log_ent_coef"])
        if self.autotune:
            self.ent_coef = self.log_ent_coef.detach().exp()
        self.num_updates = state["num_updates"]


@torch.no_grad()
def polyak_update(target_params: list[torch.Tensor], params: list[torch.Tensor], tau: float) -> None:
    """target <- target + tau * (param - target), for all parameters in one call."""
    torch._foreach_lerp_(target_params, params, tau)


def load_actor(path: str | Path) -> Actor:
    """`actor = redq_sqt.load_actor("runs/<run>/model.pt")`, then `env.step(actor.act(obs).numpy())`."""
    ckpt = common.load_model(path)
    actor = Actor(ckpt["obs_dim"], ckpt["act_dim"])
    actor.load_state_dict(ckpt["actor"])
    return actor


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------
def train(args: Args) -> dict:
    """Train REDQ+SQT (or REDQ+BC+SQT with --offline); returns the run's directory and results.
    With `args.resume` (see common.resume_args), continue that run from its checkpoint."""
    # Offline there is no sample efficiency to buy with 20 critic updates per actor update, and the
    # paper ran 1e6 offline iterations for every algorithm: one critic update per step, so
    # --total-timesteps and --t-switch count gradient steps as in the other three scripts.
    utd_default = (1, "offline default: one gradient step per step") if args.offline else (20, "REDQ's default")
    # checks, --resume, seeds, env or dataset; utd_ratio critic updates per step (--compile's default)
    run = common.Run(
        args,
        ALGORITHM,
        SCRIPT,
        check_settings,
        updates_per_step=utd_default[0] if args.utd_ratio is None else args.utd_ratio,
    )
    args = run.args  # with --compile decided
    if run.finished:
        return run.result()
    env, data, device, t_switch = run.env, run.data, run.device, run.t_switch
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    tuned = args.ent_coef is None  # a fixed ent_coef has no target entropy
    target_entropy = run.resolve("target_entropy", *common.target_entropy(run.env_id, act_dim)) if tuned else None
    utd_ratio = run.resolve("utd_ratio", *utd_default)
    agent = REDQ(obs_dim, act_dim, low, high, args, device, target_entropy)
    if data is None:
        rb = ReplayBuffer(obs_dim, act_dim, min(args.buffer_size, args.total_timesteps), device)
    else:
        if args.normalize_states:  # TD3+BC: by the per-dimension mean and std + 1e-3 of the dataset's states
            data.normalize_states(agent.actor)
        rb = ReplayBuffer.from_dataset(data, device)

    io = run.transfers  # one host sync per step on CUDA: the action

    @torch.no_grad()
    def explore(obs: np.ndarray) -> tuple[np.ndarray, float]:
        """a ~ pi(.|s), and its entropy term -ent_coef * log pi(a|s) (--alpha auto's soft return),
        in one copy from the device."""
        s = (io.to_device(obs) - agent.actor.obs_mean) / agent.actor.obs_std
        action, log_pi, _ = agent.actor.sample(s)
        out = io.to_host(torch.cat([action, -agent.ent_coef * log_pi]))
        return out[:-1].copy(), float(out[-1])

    def q_value(states: torch.Tensor, actions: torch.Tensor | None = None) -> torch.Tensor:
        """Q(s, tanh(mean)) (the evaluation's Q-bias), or Q(s, a) (--alpha auto's): the critics' mean."""
        s = (states - agent.actor.obs_mean) / agent.actor.obs_std
        return agent.qf(s, agent.actor.mode(s) if actions is None else actions).mean(dim=0)

    model = {"obs_dim": obs_dim, "act_dim": act_dim}
    obs = run.start(agent, None if args.offline else rb, agent.actor.act, q_value, model=model)
    with run:
        for global_step in run.steps():
            if not args.offline:
                if global_step < run.learning_starts:
                    action, entropy = env.action_space.sample(), 0.0
                else:
                    action, entropy = explore(obs)
                next_obs, reward, terminated, truncated, _ = env.step(action)
                # A time limit is not a termination: bootstrap through it, from the true final state.
                rb.add(obs, action, reward, next_obs, terminated)
                run.record(obs, action, reward, entropy)  # --alpha auto's signal (nothing otherwise)
                obs = next_obs
                if terminated or truncated:
                    run.end_episode(terminated)
                    obs, _ = env.reset()

            if global_step >= run.learning_starts:
                # t_switch counts environment steps (offline: steps of this loop), not critic updates:
                # all utd_ratio critic updates of one step use that step's coefficient.
                alpha_t = sqt_coefficient(global_step, run.alpha, t_switch, args.alpha_ramp_steps)
                run.observe(agent.update(rb.sample(args.batch_size * utd_ratio), alpha_t))

            step = global_step + 1  # steps done: what the schedule counts
            if run.log_due(step):
                run.log(step)
            if run.evaluation_due(step):
                run.evaluate(step)
            if run.stopping:  # SIGTERM or Ctrl-C: a checkpoint (if --checkpoint-freq > 0), then exit
                run.stop(step)
            if run.checkpoint_due(step):
                run.save_checkpoint(step)
    return run.result()


def main(argv: list[str] | None = None) -> None:
    common.main(train, Args, SCRIPT, argv)


if __name__ == "__main__":
    main()
