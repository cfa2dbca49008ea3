"""TD3 + SQT: TD3 (Fujimoto et al., 2018) with the Std Q-target of "Conservative Reinforcement
Learning by Q-function Disagreement"; offline, TD3+BC (Fujimoto & Gu, 2021) with the same target.

    y = r + gamma * (1 - done) * (min_i Q'_i(s', a') - alpha * std[B])    (--sqt-form bootstrap, the default)

std[B] is the batch mean of the std across the two target critics (paper eq. 10). The penalty sits
inside the bootstrap, as in the SQT authors' code, so a terminal transition carries none.
`--sqt-form eq11` is the paper's eq. 11, the penalty outside (adding the (1 - done) that eq. 11 leaves out):
y = r + gamma * (1 - done) * min_i Q'_i(s', a') - alpha * std[B].

Online:   python td3_sqt.py --env-id Hopper-v5            (alpha, t_switch from the paper's tables)
Plain TD3: python td3_sqt.py --env-id Hopper-v5 --alpha 0
Offline:  python td3_sqt.py --offline --dataset hopper_medium-v2.hdf5
Resume:   python td3_sqt.py --resume runs/<run>        (exactly where it stopped; docs/long-runs.md)
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import common

ALGORITHM = "TD3"
SCRIPT = Path(__file__).name
Range = common.Range  # each numeric flag's valid values, checked before a run starts


@dataclass
class Args(common.RunArgs):
    # The generic flags (seed, device, speed, logging, outputs, checkpoints, evaluation) are
    # common.RunArgs'; here the script's defaults of some, then the algorithm's, SQT's and offline's.
    exp_name: str = "td3_sqt"
    """the name of this experiment, part of the run directory's name"""

    # --- TD3 (authors' current hyperparameters) ---
    env_id: str | None = None
    """the environment id; None: Hopper-v5 online, the dataset's environment offline"""
    total_timesteps: Annotated[int, Range(1)] = 1_000_000
    """environment steps online, gradient steps offline"""
    learning_rate: Annotated[float, Range(0, low_open=True)] = 3e-4
    """Adam learning rate of actor and critics"""
    buffer_size: Annotated[int, Range(1)] = 1_000_000
    """replay buffer capacity"""
    gamma: Annotated[float, Range(0, 1)] = 0.99
    """discount factor"""
    tau: Annotated[float, Range(0, 1, low_open=True)] = 0.005
    """Polyak coefficient of the target networks"""
    batch_size: Annotated[int, Range(1)] = 256
    """minibatch size"""
    learning_starts: Annotated[int, Range(0)] = 25_000
    """random-action steps before training starts (online)"""
    exploration_noise: Annotated[float, Range(0)] = 0.1
    """std of the Gaussian exploration noise, in units of max_action (half the action range)"""
    policy_noise: Annotated[float, Range(0)] = 0.2
    """std of the target policy smoothing noise, in units of max_action (half the action range)"""
    noise_clip: Annotated[float, Range(0)] = 0.5
    """clip of the target policy smoothing noise, in units of max_action (half the action range)"""
    policy_frequency: Annotated[int, Range(1)] = 2
    """critic updates per actor and target update"""

    # --- SQT ---
    alpha: Annotated[float | Literal["auto"] | None, Range(0)] = None
    """SQT coefficient; None: Table 6's, else 1; 0: plain TD3; auto: from the critic's bias (docs/auto-alpha.md)"""
    t_switch: Annotated[int | None, Range(0)] = None
    """environment step at which SQT starts (offline: gradient step); None: Table 5's, else 100,000 (--alpha auto: 0)"""
    alpha_ramp_steps: Annotated[int, Range(0)] = 0
    """ramp alpha linearly from 0 over this many steps after t_switch; 0 jumps, as in the paper"""
    sqt_form: Literal["bootstrap", "eq11"] = "bootstrap"
    """bootstrap: SQT's penalty inside gamma * (1 - done) (the authors' code); eq11: outside (the paper's eq. 11)"""

    # --- offline (TD3+BC) ---
    offline: bool = False
    """train on a fixed dataset with TD3+BC instead of interacting"""
    dataset: str | None = None
    """D4RL HDF5 file, Minari dataset id, or Minari dataset directory"""
    bc_alpha: Annotated[float, Range(0)] = 2.5
    """TD3+BC's alpha: the actor maximizes bc_alpha / mean|Q| * Q - (pi(s) - a)^2"""
    normalize_states: bool = True
    """normalize states by the dataset's mean and std + 1e-3 (offline; TD3+BC's)"""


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
        fc1, relu1, fc2, relu2, fc_out, tanh = self.net
        x = relu2(fc2(relu1(fc1(obs))))
        return tanh(common.float32_layer(fc_out, x)) * self.action_scale + self.action_bias

    @torch.no_grad()
    def act(self, raw_obs: torch.Tensor | np.ndarray) -> torch.Tensor:
        raw_obs = torch.as_tensor(raw_obs, dtype=torch.float32, device=self.obs_mean.device)  # a MuJoCo env's float64
        return self((raw_obs - self.obs_mean) / self.obs_std)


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
        # copies the broadcast bias into its output for the GEMM to read back (docs/speed.md); eager,
        # the same values but for the last bits. The bias in the product's dtype keeps --bf16's activations bfloat16.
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
        # Speed: each optimizer step runs through its common.Step, which passes it its optimizers and
        # where --compile and --cuda-graphs wrap it; alpha reaches the critic step as a device tensor.
        self.sqt_alpha = common.DeviceScalar(device)
        self.critic_update = common.Step(self.critic_step, [self.q_optimizer], args, static=[self.sqt_alpha.tensor])
        self.actor_update = common.Step(self.actor_step, [self.actor_optimizer], args)

    @torch.no_grad()
    def target(self, rewards, next_obs, dones, alpha: float | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The SQT target in --sqt-form's form, and std[B]. TD3's target policy smoothing picks a' (eq. 4)."""
        scale = self.actor.action_scale
        noise = torch.randn((len(next_obs), scale.numel()), device=scale.device) * self.args.policy_noise
        noise = noise.clamp(-self.args.noise_clip, self.args.noise_clip) * scale
        next_actions = (self.actor_target(next_obs) + noise).clamp(self.action_low, self.action_high)
        next_qs = self.qf_target(next_obs, next_actions)  # (2, B, 1)
        q_hat = next_qs.min(dim=0).values  # TD3's clipped double Q
        std = sqt_std(next_qs)  # std[B] (paper eq. 10)
        gamma = self.args.gamma
        if self.args.sqt_form == "bootstrap":  # the SQT authors' code: no penalty on a terminal transition
            y = rewards + (1.0 - dones) * gamma * (q_hat - alpha * std)
        else:  # "eq11", the paper's eq. 11
            y = rewards + (1.0 - dones) * gamma * q_hat - alpha * std
        return y, std

    def critic_loss(self, obs, actions, rewards, next_obs, dones, alpha: float | torch.Tensor) -> tuple:
        """The critics' MSE to the SQT target, summed over the critics: (loss, Q (2, B, 1), std[B]).
        With --bf16 the networks' hidden layers run in bfloat16; target and loss stay float32."""
        next_q_value, sqt_std = self.target(rewards, next_obs, dones, alpha)
        qs = self.qf(obs, actions)
        return ((qs - next_q_value) ** 2).mean(dim=(1, 2)).sum(), qs, sqt_std

    def actor_loss(self, obs, actions) -> torch.Tensor:
        """-Q1(s, pi(s)); offline, TD3+BC's lambda * that plus behavior cloning."""
        pi = self.actor(obs)
        q1_pi = self.qf(obs, pi, members=slice(0, 1))
        if self.bc_alpha is None:
            return -q1_pi.mean()
        lmbda = self.bc_alpha / q1_pi.abs().mean().detach()  # TD3+BC: lambda = bc_alpha / mean|Q|
        return -lmbda * q1_pi.mean() + F.mse_loss(pi, actions)

    # The two optimizer steps. `common.minimize` is an Adam step on the given optimizer's parameters
    # only: the actor's step computes no critic weight gradients.
    def critic_step(self, obs, actions, rewards, next_obs, dones, alpha: torch.Tensor, q_optimizer) -> tuple:
        qf_loss, qs, sqt_std = self.critic_loss(obs, actions, rewards, next_obs, dones, alpha)
        common.minimize(qf_loss, q_optimizer)
        return qf_loss.detach(), qs.detach(), sqt_std

    def actor_step(self, obs, actions, actor_optimizer) -> torch.Tensor:
        actor_loss = self.actor_loss(obs, actions)
        common.minimize(actor_loss, actor_optimizer)
        polyak_update(self.target_params, self.actor_params + self.qf_params, self.args.tau)
        return actor_loss.detach()

    def update(self, batch: tuple[torch.Tensor, ...], alpha: float) -> dict[str, torch.Tensor]:
        """One critic step, and every `policy_frequency` steps one actor step and the Polyak
        updates. Returns detached metrics (tensors: no GPU sync here)."""
        obs, actions, rewards, next_obs, dones = batch
        self.num_updates += 1
        alpha_t = self.sqt_alpha.set(alpha)
        qf_loss, qs, sqt_std = self.critic_update(obs, actions, rewards, next_obs, dones, alpha_t)
        metrics = {"losses/qf1_values": qs[0].mean(), "losses/qf2_values": qs[1].mean(), "losses/qf_loss": qf_loss}
        metrics.update({"losses/sqt_std": sqt_std, "losses/sqt_penalty": alpha_t * sqt_std})
        if self.num_updates % self.args.policy_frequency == 0:
            metrics["losses/actor_loss"] = self.actor_update(obs, actions)
        return metrics

    SAVED = ("actor", "actor_target", "qf", "qf_target", "actor_optimizer", "q_optimizer")

    def state_dict(self) -> dict:
        return {**{name: getattr(self, name).state_dict() for name in self.SAVED}, "num_updates": self.num_updates}

    def load_state_dict(self, state: dict) -> None:
        for name in self.SAVED:
            getattr(self, name).load_state_dict(state[name])
        self.num_updates = state["num_updates"]


@torch.no_grad()
def polyak_update(target_params: list[torch.Tensor], params: list[torch.Tensor], tau: float) -> None:
    """target <- target + tau * (param - target), for all parameters in one call."""
    torch._foreach_lerp_(target_params, params, tau)


def load_actor(path: str | Path) -> Actor:
    """`actor = td3_sqt.load_actor("runs/<run>/model.pt")`, then `env.step(actor.act(obs).numpy())`."""
    ckpt = common.load_model(path)
    actor = Actor(ckpt["obs_dim"], ckpt["act_dim"])
    actor.load_state_dict(ckpt["actor"])
    return actor


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------
def train(args: Args) -> dict:
    """Train TD3+SQT (or TD3+BC+SQT with --offline); returns the run's directory and results.
    With `args.resume` (see common.resume_args), continue that run from its checkpoint."""
    run = common.Run(args, ALGORITHM, SCRIPT)  # checks, --resume, seeds, env or dataset
    args = run.args  # with --compile decided
    if run.finished:
        return run.result()
    env, data, device, t_switch = run.env, run.data, run.device, run.t_switch
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    agent = TD3(obs_dim, act_dim, low, high, args, device)
    if data is None:
        rb = ReplayBuffer(obs_dim, act_dim, min(args.buffer_size, args.total_timesteps), device)
    else:
        if args.normalize_states:  # TD3+BC: by the per-dimension mean and std + 1e-3 of the dataset's states
            data.normalize_states(agent.actor)
        rb = ReplayBuffer.from_dataset(data, device)
    rng = np.random.default_rng(args.seed)  # exploration noise
    action_scale = (high - low) / 2  # TD3's N(0, 0.1 * max_action), for any Box

    def q_value(states: torch.Tensor, actions: torch.Tensor | None = None) -> torch.Tensor:
        """Q(s, pi(s)) (the evaluation's Q-bias), or Q(s, a) (--alpha auto's): the critics' mean."""
        s = (states - agent.actor.obs_mean) / agent.actor.obs_std
        return agent.qf(s, agent.actor(s) if actions is None else actions).mean(dim=0)

    model = {"obs_dim": obs_dim, "act_dim": act_dim}
    obs = run.start(
        agent, None if args.offline else rb, agent.actor.act, q_value, rngs={"exploration": rng}, model=model
    )
    with run:
        for global_step in run.steps():
            if not args.offline:
                if global_step < run.learning_starts:
                    action = env.action_space.sample()
                else:
                    noise = rng.normal(0.0, args.exploration_noise, size=act_dim) * action_scale
                    action = (run.policy(obs) + noise).clip(low, high)
                next_obs, reward, terminated, truncated, _ = env.step(action)
                # A time limit is not a termination: bootstrap through it, from the true final state.
                rb.add(obs, action, reward, next_obs, terminated)
                run.record(obs, action, reward)  # --alpha auto's signal (nothing otherwise)
                obs = next_obs
                if terminated or truncated:
                    run.end_episode(terminated)
                    obs, _ = env.reset()

            if global_step >= run.learning_starts:
                alpha_t = sqt_coefficient(global_step, run.alpha, t_switch, args.alpha_ramp_steps)
                run.observe(agent.update(rb.sample(args.batch_size), alpha_t))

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
