"""The references the scripts are timed against: straightforward ports of the authors' code, for
timing only (they are not used anywhere else, and not tested for learning).

- `TD3Reference`: Fujimoto's `TD3.py` + `utils.ReplayBuffer` + `main.py`'s step (nn.Linear
  critics on `torch.cat`, float64 numpy buffer copied to torch per sample, per-step torch copy of
  the observation to act, single-tensor Adam, Polyak by `copy_(tau * p + (1 - tau) * t)`).
- `TD7Reference`: the authors' `TD7.py` + LAP `buffer.py` (one nn.Linear per head, float64 numpy
  buffer, LAP by cumsum + searchsorted over the whole buffer, a full `backward()` in the actor step).
- `REDQReference`: REDQ's `redq_sac.py` structure (Chen et al.): a Python loop over `num_q`
  nn.Linear critics with one Adam each, float32 numpy buffer copied to torch per update,
  `np.random.choice` subsets, Polyak per critic after every update; `num_q=3, num_min=3,
  utd_ratio=1` is MaxMin as REDQ's authors ran it.

Each has `act(obs)` (exploration) and `step(obs, action, reward, next_obs, terminated)` (store, then
train as the authors' loop does). With `alpha > 0` each adds SQT the direct way (the std across
the target critics, which for REDQ means evaluating all N target critics, as `redq_sqt.py` does);
at `alpha == 0` each is the authors' algorithm. `load_from(agent, rb)` copies a `*_sqt.py` agent's
networks, Adam states and buffer into the reference, so both can be timed on one run's state.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.distributions import Normal


def _tensor(x) -> torch.Tensor:
    """The authors' `torch.FloatTensor(x).to(device)`: float32, on torch's default device (benchmarks/
    throughput.py sets it to --device; the authors' code moves its tensors to its device the same way)."""
    return torch.as_tensor(x, dtype=torch.float32)


def avg_l1_norm(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    return x / x.abs().mean(-1, keepdim=True).clamp(min=eps)


def _copy_linear(dst: nn.Linear, weight: torch.Tensor, bias: torch.Tensor) -> None:
    """Our (in, out) weight and (out,) or (1, out) bias into an nn.Linear's (out, in) and (out,)."""
    with torch.no_grad():
        dst.weight.copy_(weight.T)
        dst.bias.copy_(bias.reshape(-1))


def _copy_same_linear(dst: nn.Linear, src: nn.Linear, dst_opt, src_opt) -> None:
    """An nn.Linear of the script's (same layout) into the reference's, with its Adam state when
    both optimizers are given."""
    with torch.no_grad():
        dst.weight.copy_(src.weight)
        dst.bias.copy_(src.bias)
    if dst_opt is not None:
        for pd, ps in ((dst.weight, src.weight), (dst.bias, src.bias)):
            if ps in src_opt.state:
                dst_opt.state[pd] = {k: v.clone() for k, v in src_opt.state[ps].items()}


def _copy_adam(dst_opt: torch.optim.Optimizer, dst: nn.Linear, src_opt: torch.optim.Optimizer,
               weight: torch.Tensor, bias: torch.Tensor, w_view=None, b_view=None) -> None:  # fmt: skip
    """Adam's moments of our `weight`/`bias` (sliced by w_view/b_view) onto `dst`'s parameters."""
    for p_dst, p_src, view, transpose in ((dst.weight, weight, w_view, True), (dst.bias, bias, b_view, False)):
        src_state = src_opt.state.get(p_src)
        if not src_state:
            continue
        state = {"step": src_state["step"].clone()}
        for key in ("exp_avg", "exp_avg_sq"):
            value = src_state[key] if view is None else view(src_state[key])
            state[key] = (value.T if transpose else value.reshape(-1)).contiguous().clone()
        dst_opt.state[p_dst] = state


# ---------------------------------------------------------------------------------------------
# TD3 (sfujim/TD3)
# ---------------------------------------------------------------------------------------------
class NumpyBuffer:
    """`utils.ReplayBuffer` of the TD3/TD7 repositories: float64 numpy arrays, torch copies per sample."""

    def __init__(self, state_dim: int, action_dim: int, max_size: int, dtype=np.float64):
        self.max_size, self.ptr, self.size = max_size, 0, 0
        self.state = np.zeros((max_size, state_dim), dtype)
        self.action = np.zeros((max_size, action_dim), dtype)
        self.next_state = np.zeros((max_size, state_dim), dtype)
        self.reward = np.zeros((max_size, 1), dtype)
        self.not_done = np.zeros((max_size, 1), dtype)

    def add(self, state, action, next_state, reward, done) -> None:
        self.state[self.ptr] = state
        self.action[self.ptr] = action
        self.next_state[self.ptr] = next_state
        self.reward[self.ptr] = reward
        self.not_done[self.ptr] = 1.0 - done
        self.ptr = (self.ptr + 1) % self.max_size
        self.size = min(self.size + 1, self.max_size)

    def sample_ind(self, ind):
        return tuple(_tensor(x[ind]) for x in (self.state, self.action, self.next_state, self.reward,
                                                         self.not_done))  # fmt: skip

    def sample(self, batch_size: int):
        return self.sample_ind(np.random.randint(0, self.size, size=batch_size))

    def load_from(self, rb) -> None:
        """Our buffer's transitions (capacity and order kept)."""
        n = rb.size
        self.state[:n] = rb.obs[:n].cpu().numpy()
        self.action[:n] = rb.actions[:n].cpu().numpy()
        self.next_state[:n] = rb.next_obs[:n].cpu().numpy()
        self.reward[:n] = rb.rewards[:n].cpu().numpy()
        self.not_done[:n] = 1.0 - rb.dones[:n].cpu().numpy()
        self.size, self.ptr = n, rb.ptr


class TD3Actor(nn.Module):
    def __init__(self, state_dim: int, action_dim: int, max_action: float):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(state_dim, 256), nn.Linear(256, 256), nn.Linear(256, action_dim)
        self.max_action = max_action

    def forward(self, state):
        a = F.relu(self.l1(state))
        a = F.relu(self.l2(a))
        return self.max_action * torch.tanh(self.l3(a))


class TD3Critic(nn.Module):
    def __init__(self, state_dim: int, action_dim: int):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(state_dim + action_dim, 256), nn.Linear(256, 256), nn.Linear(256, 1)
        self.l4, self.l5, self.l6 = nn.Linear(state_dim + action_dim, 256), nn.Linear(256, 256), nn.Linear(256, 1)

    def forward(self, state, action):
        sa = torch.cat([state, action], 1)
        q1 = self.l3(F.relu(self.l2(F.relu(self.l1(sa)))))
        q2 = self.l6(F.relu(self.l5(F.relu(self.l4(sa)))))
        return q1, q2

    def Q1(self, state, action):  # noqa: N802 (the authors' name)
        sa = torch.cat([state, action], 1)
        return self.l3(F.relu(self.l2(F.relu(self.l1(sa)))))


class TD3Reference:
    def __init__(self, state_dim: int, action_dim: int, max_action: float, buffer_size: int, alpha: float = 0.0,
                 learning_starts: int = 0):  # fmt: skip
        self.actor = TD3Actor(state_dim, action_dim, max_action)
        self.actor_target = copy.deepcopy(self.actor)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.critic = TD3Critic(state_dim, action_dim)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=3e-4)
        self.max_action, self.action_dim = max_action, action_dim
        self.discount, self.tau, self.policy_noise, self.noise_clip, self.policy_freq = 0.99, 0.005, 0.2, 0.5, 2
        self.total_it, self.alpha = 0, alpha
        self.replay_buffer = NumpyBuffer(state_dim, action_dim, buffer_size)
        self.learning_starts = learning_starts

    def select_action(self, state):
        state = _tensor(state.reshape(1, -1))
        return self.actor(state).cpu().data.numpy().flatten()

    def act(self, obs: np.ndarray) -> np.ndarray:  # main.py
        noise = np.random.normal(0, self.max_action * 0.1, size=self.action_dim)
        return (self.select_action(np.array(obs)) + noise).clip(-self.max_action, self.max_action)

    def step(self, obs, action, reward, next_obs, terminated) -> None:
        self.replay_buffer.add(obs, action, next_obs, reward, float(terminated))
        if self.replay_buffer.size >= self.learning_starts:
            self.train()

    def train(self, batch_size: int = 256) -> None:
        self.total_it += 1
        state, action, next_state, reward, not_done = self.replay_buffer.sample(batch_size)
        with torch.no_grad():
            noise = (torch.randn_like(action) * self.policy_noise).clamp(-self.noise_clip, self.noise_clip)
            next_action = (self.actor_target(next_state) + noise).clamp(-self.max_action, self.max_action)
            target_Q1, target_Q2 = self.critic_target(next_state, next_action)
            target_Q = torch.min(target_Q1, target_Q2)
            target_Q = reward + not_done * self.discount * target_Q
            if self.alpha > 0:  # SQT, the direct way
                target_Q = target_Q - self.alpha * torch.cat([target_Q1, target_Q2], 1).std(1).mean()
        current_Q1, current_Q2 = self.critic(state, action)
        critic_loss = F.mse_loss(current_Q1, target_Q) + F.mse_loss(current_Q2, target_Q)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        if self.total_it % self.policy_freq == 0:
            actor_loss = -self.critic.Q1(state, self.actor(state)).mean()
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            for param, target_param in zip(self.critic.parameters(), self.critic_target.parameters(), strict=True):
                target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)
            for param, target_param in zip(self.actor.parameters(), self.actor_target.parameters(), strict=True):
                target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)

    def load_from(self, agent, rb) -> None:
        """td3_sqt.TD3's networks, Adam states and buffer."""
        pairs = [(self.actor, agent.actor, self.actor_optimizer, agent.actor_optimizer),
                 (self.actor_target, agent.actor_target, None, None)]  # fmt: skip
        for dst, src, dst_opt, src_opt in pairs:
            for d, s in zip((dst.l1, dst.l2, dst.l3), [m for m in src.net if isinstance(m, nn.Linear)], strict=True):
                _copy_same_linear(d, s, dst_opt, src_opt)
        for dst, src, dst_opt, src_opt in ((self.critic, agent.qf, self.critic_optimizer, agent.q_optimizer),
                                           (self.critic_target, agent.qf_target, None, None)):  # fmt: skip
            heads = ((dst.l1, dst.l2, dst.l3), (dst.l4, dst.l5, dst.l6))
            for i, head in enumerate(heads):
                for d, layer in zip(head, src.layers, strict=True):
                    _copy_linear(d, layer.weight[i], layer.bias[i])
                    if dst_opt is not None:
                        _copy_adam(dst_opt, d, src_opt, layer.weight, layer.bias,
                                   lambda t, i=i: t[i], lambda t, i=i: t[i])  # fmt: skip
        self.total_it = agent.num_updates
        self.replay_buffer.load_from(rb)


# ---------------------------------------------------------------------------------------------
# TD7 (sfujim/TD7)
# ---------------------------------------------------------------------------------------------
class TD7Actor(nn.Module):
    def __init__(self, sd: int, ad: int, zs_dim: int = 256, hdim: int = 256):
        super().__init__()
        self.l0, self.l1 = nn.Linear(sd, hdim), nn.Linear(zs_dim + hdim, hdim)
        self.l2, self.l3 = nn.Linear(hdim, hdim), nn.Linear(hdim, ad)

    def forward(self, state: torch.Tensor, zs: torch.Tensor) -> torch.Tensor:
        a = torch.cat([avg_l1_norm(self.l0(state)), zs], 1)
        return torch.tanh(self.l3(F.relu(self.l2(F.relu(self.l1(a))))))


class TD7Encoder(nn.Module):
    def __init__(self, sd: int, ad: int, zs_dim: int = 256, hdim: int = 256):
        super().__init__()
        self.zs1, self.zs2, self.zs3 = nn.Linear(sd, hdim), nn.Linear(hdim, hdim), nn.Linear(hdim, zs_dim)
        self.zsa1, self.zsa2 = nn.Linear(zs_dim + ad, hdim), nn.Linear(hdim, hdim)
        self.zsa3 = nn.Linear(hdim, zs_dim)

    def zs(self, state: torch.Tensor) -> torch.Tensor:
        return avg_l1_norm(self.zs3(F.elu(self.zs2(F.elu(self.zs1(state))))))

    def zsa(self, zs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.zsa3(F.elu(self.zsa2(F.elu(self.zsa1(torch.cat([zs, action], 1))))))


class TD7Critic(nn.Module):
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


class LAPNumpyBuffer(NumpyBuffer):
    """TD7's `buffer.LAP`: float64 numpy arrays, priorities as a torch tensor, cumsum sampling."""

    def __init__(self, state_dim: int, action_dim: int, max_size: int):
        super().__init__(state_dim, action_dim, max_size)
        self.priority = torch.zeros(max_size)
        self.max_priority = 1.0

    def add(self, state, action, next_state, reward, done) -> None:
        self.priority[self.ptr] = self.max_priority
        super().add(state, action, next_state, reward, done)

    def sample(self, batch_size: int = 256):
        csum = torch.cumsum(self.priority[: self.size], 0)
        val = torch.rand(size=(batch_size,)) * csum[-1]
        self.ind = torch.searchsorted(csum, val).cpu().data.numpy()
        return self.sample_ind(self.ind)

    def update_priority(self, priority: torch.Tensor) -> None:
        self.priority[self.ind] = priority.reshape(-1).detach()
        self.max_priority = max(float(priority.max()), self.max_priority)

    def reset_max_priority(self) -> None:
        self.max_priority = float(self.priority[: self.size].max())


class TD7Reference:
    """The authors' `Agent.train` and `select_action`, one update per environment step (their
    checkpoint bursts make the same number of updates; timing them per step keeps blocks equal)."""

    def __init__(self, sd: int, ad: int, buffer_size: int, alpha: float = 0.0, learning_starts: int = 0):
        self.actor = TD7Actor(sd, ad)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic = TD7Critic(sd, ad)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=3e-4)
        self.critic_target = copy.deepcopy(self.critic)
        self.encoder = TD7Encoder(sd, ad)
        self.encoder_optimizer = torch.optim.Adam(self.encoder.parameters(), lr=3e-4)
        self.fixed_encoder = copy.deepcopy(self.encoder)
        self.fixed_encoder_target = copy.deepcopy(self.encoder)
        self.replay_buffer = LAPNumpyBuffer(sd, ad, buffer_size)
        self.max, self.min, self.max_target, self.min_target = -1e8, 1e8, 0.0, 0.0
        self.training_steps, self.alpha, self.learning_starts = 0, alpha, learning_starts

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            state = _tensor(obs.reshape(1, -1))
            zs = self.fixed_encoder.zs(state)
            action = self.actor(state, zs)
            action = action + torch.randn_like(action) * 0.1
            return action.clamp(-1, 1).cpu().data.numpy().flatten()

    def step(self, obs, action, reward, next_obs, terminated) -> None:
        self.replay_buffer.add(obs, action, next_obs, reward, float(terminated))
        if self.replay_buffer.size >= self.learning_starts:
            self.train()

    def train(self) -> None:
        self.training_steps += 1
        state, action, next_state, reward, not_done = self.replay_buffer.sample()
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
            q_both = self.critic_target(next_state, next_action, fixed_target_zsa, fixed_target_zs)
            q_target = q_both.min(1, keepdim=True)[0]
            q_target = reward + not_done * 0.99 * q_target.clamp(self.min_target, self.max_target)
            if self.alpha > 0:  # SQT, the direct way
                q_target = q_target - self.alpha * q_both.std(1).mean()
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
        self.replay_buffer.update_priority(priority)
        if self.training_steps % 2 == 0:
            actor = self.actor(state, fixed_zs)
            q = self.critic(state, actor, self.fixed_encoder.zsa(fixed_zs, actor), fixed_zs)
            actor_loss = -q.mean()
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
        if self.training_steps % 250 == 0:
            self.actor_target.load_state_dict(self.actor.state_dict())
            self.critic_target.load_state_dict(self.critic.state_dict())
            self.fixed_encoder_target.load_state_dict(self.fixed_encoder.state_dict())
            self.fixed_encoder.load_state_dict(self.encoder.state_dict())
            self.replay_buffer.reset_max_priority()
            self.max_target, self.min_target = self.max, self.min

    def load_from(self, agent, rb) -> None:
        """td7_sqt.TD7's networks, Adam states, clip bounds and LAP buffer."""

        def parts(layer, member=None):
            ws = [w if member is None else w[member] for w in layer.weights]
            return torch.cat(ws, 0), layer.bias if member is None else layer.bias[member]

        def copy_parts(dst: nn.Linear, layer, dst_opt, src_opt, member=None) -> None:
            weight, bias = parts(layer, member)
            _copy_linear(dst, weight, bias)
            if dst_opt is None:
                return
            states = [src_opt.state.get(w) for w in layer.weights]
            if all(states):
                pick = (lambda t: t) if member is None else (lambda t: t[member])
                dst_opt.state[dst.weight] = {
                    "step": states[0]["step"].clone(),
                    **{k: torch.cat([pick(s[k]) for s in states], 0).T.contiguous() for k in ("exp_avg", "exp_avg_sq")},
                }
            bias_state = src_opt.state.get(layer.bias)
            if bias_state:
                pick = (lambda t: t) if member is None else (lambda t: t[member])
                dst_opt.state[dst.bias] = {"step": bias_state["step"].clone(),
                                           **{k: pick(bias_state[k]).reshape(-1).clone()
                                              for k in ("exp_avg", "exp_avg_sq")}}  # fmt: skip

        encoders = ((self.encoder, agent.encoder, self.encoder_optimizer, agent.encoder_optimizer),
                    (self.fixed_encoder, agent.fixed_encoder, None, None),
                    (self.fixed_encoder_target, agent.fixed_encoder_target, None, None))  # fmt: skip
        for dst, src, dst_opt, src_opt in encoders:
            for name in ("zs1", "zs2", "zs3", "zsa2", "zsa3"):
                _copy_same_linear(getattr(dst, name), getattr(src, name), dst_opt, src_opt)
            copy_parts(dst.zsa1, src.zsa1, dst_opt, src_opt)
        for dst, src, dst_opt, src_opt in ((self.actor, agent.actor, self.actor_optimizer, agent.actor_optimizer),
                                           (self.actor_target, agent.actor_target, None, None)):  # fmt: skip
            for name in ("l0", "l2", "l3"):
                _copy_same_linear(getattr(dst, name), getattr(src, name), dst_opt, src_opt)
            copy_parts(dst.l1, src.l1, dst_opt, src_opt)
        for dst, src, dst_opt, src_opt in ((self.critic, agent.qf, self.critic_optimizer, agent.q_optimizer),
                                           (self.critic_target, agent.qf_target, None, None)):  # fmt: skip
            for member, names in enumerate((("q01", "q1", "q2", "q3"), ("q02", "q4", "q5", "q6"))):
                for name, layer in zip(names, (src.q0, src.q1, src.q2, src.q3), strict=True):
                    copy_parts(getattr(dst, name), layer, dst_opt, src_opt, member)
        self.training_steps = agent.training_steps
        self.min_target, self.max_target = float(agent.value_min), float(agent.value_max)
        self.min, self.max = float(agent.running_min), float(agent.running_max)
        self.replay_buffer.load_from(rb)
        self.replay_buffer.priority[: rb.size] = rb.priority
        self.replay_buffer.max_priority = float(rb.max_priority)


# ---------------------------------------------------------------------------------------------
# SAC with a loop over critics (watchernyu/REDQ, redq_sac.py); MaxMin as num_min = num_q
# ---------------------------------------------------------------------------------------------
class Mlp(nn.Module):
    def __init__(self, input_size: int, output_size: int, hidden_sizes=(256, 256)):
        super().__init__()
        self.hidden_layers = nn.ModuleList()
        in_size = input_size
        for h in hidden_sizes:
            self.hidden_layers.append(nn.Linear(in_size, h))
            in_size = h
        self.last_fc_layer = nn.Linear(in_size, output_size)

    def forward(self, x):
        for layer in self.hidden_layers:
            x = F.relu(layer(x))
        return self.last_fc_layer(x)


class TanhGaussianPolicy(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, action_limit: float, hidden_sizes=(256, 256)):
        super().__init__()
        self.hidden_layers = nn.ModuleList()
        in_size = obs_dim
        for h in hidden_sizes:
            self.hidden_layers.append(nn.Linear(in_size, h))
            in_size = h
        self.last_fc_layer = nn.Linear(in_size, action_dim)
        self.last_fc_log_std = nn.Linear(in_size, action_dim)
        self.action_limit = action_limit

    def forward(self, obs, deterministic=False, return_log_prob=True):
        for layer in self.hidden_layers:
            obs = F.relu(layer(obs))
        mean = self.last_fc_layer(obs)
        log_std = torch.clamp(self.last_fc_log_std(obs), -20, 2)
        std = torch.exp(log_std)
        normal = Normal(mean, std)
        pre_tanh_value = mean if deterministic else normal.rsample()
        action = torch.tanh(pre_tanh_value)
        log_prob = None
        if return_log_prob:
            log_prob = normal.log_prob(pre_tanh_value)
            log_prob -= torch.log(1 - action.pow(2) + 1e-6)
            log_prob = log_prob.sum(1, keepdim=True)
        return action * self.action_limit, mean, log_std, log_prob, std, pre_tanh_value


def soft_update_model1_with_model2(model1: nn.Module, model2: nn.Module, rou: float) -> None:
    for model1_param, model2_param in zip(model1.parameters(), model2.parameters(), strict=True):
        model1_param.data.copy_(rou * model1_param.data + (1 - rou) * model2_param.data)


class REDQReference:
    def __init__(self, obs_dim: int, act_dim: int, act_limit: float, buffer_size: int, num_q: int = 10,
                 num_min: int = 2, utd_ratio: int = 20, target_entropy: float = -1.0, alpha: float = 0.0,
                 learning_starts: int = 0):  # fmt: skip
        self.policy_net = TanhGaussianPolicy(obs_dim, act_dim, act_limit)
        self.q_net_list = [Mlp(obs_dim + act_dim, 1) for _ in range(num_q)]
        self.q_target_net_list = [copy.deepcopy(q) for q in self.q_net_list]
        self.policy_optimizer = torch.optim.Adam(self.policy_net.parameters(), lr=3e-4)
        self.q_optimizer_list = [torch.optim.Adam(q.parameters(), lr=3e-4) for q in self.q_net_list]
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.alpha_optim = torch.optim.Adam([self.log_alpha], lr=3e-4)
        self.ent_alpha = self.log_alpha.cpu().exp().item()
        self.target_entropy, self.num_q, self.num_min, self.utd_ratio = target_entropy, num_q, num_min, utd_ratio
        self.gamma, self.polyak, self.batch_size, self.policy_update_delay = 0.99, 0.995, 256, utd_ratio
        self.sqt_alpha, self.learning_starts = alpha, learning_starts
        # REDQ's ReplayBuffer: float32 numpy arrays, a dict of arrays per sample
        self.obs1_buf = np.zeros((buffer_size, obs_dim), np.float32)
        self.obs2_buf = np.zeros((buffer_size, obs_dim), np.float32)
        self.acts_buf = np.zeros((buffer_size, act_dim), np.float32)
        self.rews_buf = np.zeros(buffer_size, np.float32)
        self.done_buf = np.zeros(buffer_size, np.float32)
        self.ptr, self.size, self.max_size = 0, 0, buffer_size

    def act(self, obs: np.ndarray) -> np.ndarray:  # get_exploration_action
        with torch.no_grad():
            obs_tensor = _tensor(obs).unsqueeze(0)
            action_tensor = self.policy_net.forward(obs_tensor, deterministic=False, return_log_prob=False)[0]
            return action_tensor.cpu().numpy().reshape(-1)

    def step(self, obs, action, reward, next_obs, terminated) -> None:
        self.obs1_buf[self.ptr], self.obs2_buf[self.ptr], self.acts_buf[self.ptr] = obs, next_obs, action
        self.rews_buf[self.ptr], self.done_buf[self.ptr] = reward, float(terminated)
        self.ptr = (self.ptr + 1) % self.max_size
        self.size = min(self.size + 1, self.max_size)
        if self.size >= self.learning_starts:
            self.train()

    def sample_data(self, batch_size: int):
        idxs = np.random.randint(0, self.size, size=batch_size)
        return (_tensor(self.obs1_buf[idxs]), _tensor(self.obs2_buf[idxs]),
                _tensor(self.acts_buf[idxs]), _tensor(self.rews_buf[idxs]).unsqueeze(1),
                _tensor(self.done_buf[idxs]).unsqueeze(1))  # fmt: skip

    def get_redq_q_target_no_grad(self, obs_next_tensor, rews_tensor, done_tensor):
        sample_idxs = np.random.choice(self.num_q, self.num_min, replace=False)
        with torch.no_grad():
            a_tilda_next, _, _, log_prob_a_tilda_next, _, _ = self.policy_net.forward(obs_next_tensor)
            # SQT needs every target critic; REDQ alone evaluates only its subset
            members = range(self.num_q) if self.sqt_alpha > 0 else sample_idxs
            q_next = {i: self.q_target_net_list[i](torch.cat([obs_next_tensor, a_tilda_next], 1)) for i in members}
            q_prediction_next_cat = torch.cat([q_next[i] for i in sample_idxs], 1)
            min_q, _ = torch.min(q_prediction_next_cat, dim=1, keepdim=True)
            next_q_with_log_prob = min_q - self.ent_alpha * log_prob_a_tilda_next
            y_q = rews_tensor + self.gamma * (1 - done_tensor) * next_q_with_log_prob
            if self.sqt_alpha > 0:
                y_q = y_q - self.sqt_alpha * torch.cat(list(q_next.values()), 1).std(1).mean()
        return y_q, sample_idxs

    def train(self) -> None:
        num_update = self.utd_ratio
        for i_update in range(num_update):
            obs_tensor, obs_next_tensor, acts_tensor, rews_tensor, done_tensor = self.sample_data(self.batch_size)
            y_q, sample_idxs = self.get_redq_q_target_no_grad(obs_next_tensor, rews_tensor, done_tensor)
            q_prediction_list = [q(torch.cat([obs_tensor, acts_tensor], 1)) for q in self.q_net_list]
            q_prediction_cat = torch.cat(q_prediction_list, dim=1)
            y_q = y_q.expand((-1, self.num_q)) if y_q.shape[1] == 1 else y_q
            q_loss_all = F.mse_loss(q_prediction_cat, y_q) * self.num_q
            for q_i in range(self.num_q):
                self.q_optimizer_list[q_i].zero_grad()
            q_loss_all.backward()
            last = ((i_update + 1) % self.policy_update_delay == 0) or i_update == num_update - 1
            if last:
                a_tilda, _, _, log_prob_a_tilda, _, _ = self.policy_net.forward(obs_tensor)
                q_a_tilda_list = []
                for sample_idx in range(self.num_q):
                    self.q_net_list[sample_idx].requires_grad_(False)
                    q_a_tilda_list.append(self.q_net_list[sample_idx](torch.cat([obs_tensor, a_tilda], 1)))
                ave_q = torch.mean(torch.cat(q_a_tilda_list, 1), dim=1, keepdim=True)
                policy_loss = (log_prob_a_tilda * self.ent_alpha - ave_q).mean()
                self.policy_optimizer.zero_grad()
                policy_loss.backward()
                for sample_idx in range(self.num_q):
                    self.q_net_list[sample_idx].requires_grad_(True)
                alpha_loss = -(self.log_alpha * (log_prob_a_tilda + self.target_entropy).detach()).mean()
                self.alpha_optim.zero_grad()
                alpha_loss.backward()
                self.alpha_optim.step()
                self.ent_alpha = self.log_alpha.cpu().exp().item()
            for q_i in range(self.num_q):
                self.q_optimizer_list[q_i].step()
            if last:
                self.policy_optimizer.step()
            for q_i in range(self.num_q):
                soft_update_model1_with_model2(self.q_target_net_list[q_i], self.q_net_list[q_i], self.polyak)

    def load_from(self, agent, rb) -> None:
        """maxmin_sqt.MaxMin's / redq_sqt.REDQ's networks, Adam states, entropy coefficient, buffer."""
        src_actor = agent.actor
        linears = [m for m in src_actor.trunk if isinstance(m, nn.Linear)] + [src_actor.fc_mean, src_actor.fc_logstd]
        dsts = [*self.policy_net.hidden_layers, self.policy_net.last_fc_layer, self.policy_net.last_fc_log_std]
        for d, s in zip(dsts, linears, strict=True):
            with torch.no_grad():
                d.weight.copy_(s.weight)
                d.bias.copy_(s.bias)
            for pd, ps in ((d.weight, s.weight), (d.bias, s.bias)):
                if ps in agent.actor_optimizer.state:
                    self.policy_optimizer.state[pd] = {k: v.clone() for k, v in agent.actor_optimizer.state[ps].items()}
        for i in range(self.num_q):
            for nets, src, opt in ((self.q_net_list, agent.qf, self.q_optimizer_list[i]),
                                   (self.q_target_net_list, agent.qf_target, None)):  # fmt: skip
                layers = [*nets[i].hidden_layers, nets[i].last_fc_layer]
                for d, layer in zip(layers, src.layers, strict=True):
                    _copy_linear(d, layer.weight[i], layer.bias[i])
                    if opt is not None:
                        _copy_adam(opt, d, agent.q_optimizer, layer.weight, layer.bias,
                                   lambda t, i=i: t[i], lambda t, i=i: t[i])  # fmt: skip
        with torch.no_grad():
            self.log_alpha.copy_(agent.log_ent_coef.detach().reshape(1))
        self.ent_alpha = math.exp(agent.log_ent_coef.item())
        n = rb.size
        self.obs1_buf[:n], self.obs2_buf[:n] = rb.obs[:n].cpu().numpy(), rb.next_obs[:n].cpu().numpy()
        self.acts_buf[:n], self.rews_buf[:n] = rb.actions[:n].cpu().numpy(), rb.rewards[:n, 0].cpu().numpy()
        self.done_buf[:n] = rb.dones[:n, 0].cpu().numpy()
        self.size, self.ptr = n, rb.ptr
