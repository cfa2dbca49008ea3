"""maxmin_sqt.py and redq_sqt.py, the two SAC-based scripts: the batched critic ensemble, the
tanh-Gaussian actor, entropy tuning and its loss, the critic loss, the actor loss online and offline
(lambda and the BC term) by hand, utd_ratio updates with their Polyak steps and the one actor step
after them, and the target around t_switch, on both; then MaxMin's target (min over all critics)
and REDQ's (min over a random subset), and the bad input only these scripts take. What every
script promises is in test_contract.py."""

from __future__ import annotations

import importlib
import json
import math

import numpy as np
import pytest
import torch
import torch.nn as nn
from conftest import assert_cli_error, last_evaluation_normalized

import common
import maxmin_sqt
import redq_sqt

OBS_DIM, ACT_DIM = 11, 3  # Hopper-v5
# The ensemble size make_agent uses unless told: MaxMin's 3, and 5 of REDQ's 10 (fast, still > num_min).
DEFAULT_NUM_Q = {"maxmin_sqt": 3, "redq_sqt": 5}


@pytest.fixture(params=list(DEFAULT_NUM_Q), scope="module")
def algo(request):
    return importlib.import_module(request.param)


def make_agent(algo, num_q: int | None = None, target_entropy: float = -1.0, **kwargs):
    """The script's agent (maxmin_sqt.MaxMin or redq_sqt.REDQ) for Hopper's sizes, seeded."""
    torch.manual_seed(0)
    args = algo.Args(num_q=num_q or DEFAULT_NUM_Q[algo.__name__], **kwargs)
    agent_class = getattr(algo, algo.ALGORITHM)
    return agent_class(OBS_DIM, ACT_DIM, -1.0, 1.0, args, torch.device("cpu"), target_entropy)


def make_batch(n: int = 32, seed: int = 1) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(n, OBS_DIM, generator=g),
        torch.rand(n, ACT_DIM, generator=g) * 2 - 1,
        torch.randn(n, 1, generator=g),
        torch.randn(n, OBS_DIM, generator=g),
        (torch.rand(n, 1, generator=g) < 0.25).float(),
    )


def member_mlp(critic, i: int) -> nn.Sequential:
    """Critic member `i` as an ordinary nn.Linear/ReLU stack with the same weights."""
    layers: list[nn.Module] = []
    for layer in critic.layers:
        linear = nn.Linear(layer.weight.shape[1], layer.weight.shape[2])
        with torch.no_grad():
            linear.weight.copy_(layer.weight[i].T)
            linear.bias.copy_(layer.bias[i, 0])
        layers += [linear, nn.ReLU()]
    return nn.Sequential(*layers[:-1])


def hand_target(agent, rewards, next_obs, dones, subset, alpha, seed):
    """The target of --sqt-form eq11 written out: a' ~ pi(s') from `seed`, each critic as its own MLP
    in float64, the min over `subset`, the entropy term, and SQT's std over all N critics."""
    torch.manual_seed(seed)
    with torch.no_grad():
        next_actions, next_log_pi, _ = agent.actor.sample(next_obs)
        x = torch.cat([next_obs, next_actions], dim=-1).double()
        qs = torch.stack([member_mlp(agent.qf_target, i).double()(x) for i in range(agent.args.num_q)])
    min_q = qs[int(subset[0])]
    for i in subset[1:]:
        min_q = torch.minimum(min_q, qs[int(i)])
    n = agent.args.num_q
    hand_std = (((qs - qs.mean(dim=0)) ** 2).sum(dim=0) / (n - 1)).sqrt().mean()  # over all N
    y = rewards + 0.99 * (1 - dones) * (min_q - agent.ent_coef * next_log_pi) - alpha * hand_std
    return y, hand_std, min_q, qs


# --- the batched critic ensemble -------------------------------------------------------------
@pytest.mark.parametrize("num_q", [3, 10])
def test_ensemble_equals_separate_mlps(algo, num_q):
    torch.manual_seed(0)
    critic = algo.Critic(OBS_DIM, ACT_DIM, num_q=num_q)
    mlps = [member_mlp(critic, i) for i in range(num_q)]
    obs, actions, *_ = make_batch()
    target = torch.randn(len(obs), 1)

    qs = critic(obs, actions)
    assert qs.shape == (num_q, len(obs), 1)
    ((qs - target) ** 2).mean(dim=(1, 2)).sum().backward()
    for i, mlp in enumerate(mlps):
        q = mlp(torch.cat([obs, actions], dim=-1))
        torch.testing.assert_close(qs[i], q, rtol=1e-5, atol=1e-5)
        ((q - target) ** 2).mean().backward()
        for layer, linear in zip(critic.layers, mlp[::2], strict=True):
            torch.testing.assert_close(layer.weight.grad[i], linear.weight.grad.T, rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(layer.bias.grad[i, 0], linear.bias.grad, rtol=1e-4, atol=1e-6)

    # The gradient with respect to the actions (the actor's path) also matches.
    a = actions.clone().requires_grad_(True)
    critic(obs, a).mean(dim=0).sum().backward()
    a_ref = actions.clone().requires_grad_(True)
    torch.stack([mlp(torch.cat([obs, a_ref], dim=-1)) for mlp in mlps]).mean(dim=0).sum().backward()
    torch.testing.assert_close(a.grad, a_ref.grad, rtol=1e-4, atol=1e-6)


def assert_xavier_uniform(w: torch.Tensor, fan_in: int, fan_out: int) -> None:
    """w ~ U(-b, b), b = sqrt(6 / (fan_in + fan_out)) (xavier_uniform_, gain 1). U(-b, b) has std
    b / sqrt(3); with n draws the relative standard error of the empirical std is about
    0.45 / sqrt(n): 5 standard errors is the tolerance."""
    bound = math.sqrt(6.0 / (fan_in + fan_out))
    assert w.abs().max() <= bound
    assert w.abs().max() > 0.95 * bound  # fills its range: not a smaller (wrong fan) bound
    assert abs(w.std().item() / (bound / math.sqrt(3)) - 1) < 5 * 0.45 / math.sqrt(w.numel())


def test_init_is_redqs_xavier_uniform_per_member_with_zero_biases(algo):
    """REDQ's code: xavier_uniform_ (gain 1) weights and zero biases in every Linear layer of the
    critics and the actor; for the ensemble, fan-in and fan-out of one member's layer."""
    torch.manual_seed(0)
    num_q = 10
    critic = algo.Critic(OBS_DIM, ACT_DIM, num_q=num_q)
    for layer in critic.layers:
        fan_in, fan_out = layer.weight.shape[1:]
        for i in range(num_q):
            assert_xavier_uniform(layer.weight[i].detach(), fan_in, fan_out)
        assert torch.equal(layer.bias, torch.zeros_like(layer.bias))
        assert not torch.equal(layer.weight[0], layer.weight[1])  # independent members, not copies
    actor = algo.Actor(OBS_DIM, ACT_DIM)
    linears = [m for m in actor.modules() if isinstance(m, nn.Linear)]
    assert len(linears) == 4  # trunk 2, mean and log-std heads
    for linear in linears:
        assert_xavier_uniform(linear.weight.detach(), linear.in_features, linear.out_features)
        assert torch.equal(linear.bias, torch.zeros_like(linear.bias))


# --- the target around t_switch --------------------------------------------------------------
def test_target_below_and_from_t_switch(algo):
    agent = make_agent(algo, sqt_form="eq11")
    _, _, rewards, next_obs, dones = make_batch()
    alpha, t_switch = 0.5, 100

    def target_at(step: int) -> tuple[torch.Tensor, torch.Tensor]:
        torch.manual_seed(3)
        return agent.target(rewards, next_obs, dones, algo.sqt_coefficient(step, alpha, t_switch, 0))

    torch.manual_seed(3)
    base, std = agent.target(rewards, next_obs, dones, 0.0)
    assert torch.equal(target_at(t_switch - 1)[0], base)  # plain MaxMin / REDQ, bit for bit
    y, _ = target_at(t_switch)
    assert std.item() > 0
    assert torch.equal(y, base - alpha * std)  # exactly the penalty, the same for every row (eq. 11)


# --- SAC: tanh-Gaussian actor, entropy tuning, the actor loss, updates -----------------------
def test_tanh_gaussian_log_prob_against_hand_computation(algo):
    torch.manual_seed(0)
    actor = algo.Actor(OBS_DIM, ACT_DIM, -2.0, 2.0)
    obs = make_batch()[0]
    torch.manual_seed(9)
    action, log_prob, mode = actor.sample(obs)

    torch.manual_seed(9)
    with torch.no_grad():
        mean, log_std = actor(obs)
        eps = torch.randn_like(mean)
    mean, std = mean.double(), log_std.double().exp()
    u = mean + std * eps.double()
    gauss = torch.distributions.Normal(mean, std).log_prob(u)
    hand = (gauss - torch.log(1 - torch.tanh(u) ** 2)).sum(dim=-1, keepdim=True)
    torch.testing.assert_close(log_prob.double(), hand, rtol=1e-5, atol=1e-4)
    # Actions are scaled to [-2, 2]; the log-probability is that of tanh(u) (REDQ's convention).
    torch.testing.assert_close(action.double(), 2 * torch.tanh(u), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(mode.double(), 2 * torch.tanh(mean), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(actor.act(obs), mode)
    # Log-std is clamped to [-20, 2].
    with torch.no_grad():
        actor.fc_logstd.bias.fill_(100.0)
    assert torch.equal(actor(obs)[1], torch.full_like(log_std, 2.0))


@pytest.mark.parametrize("target_entropy, direction", [(50.0, 1), (-50.0, -1)])
def test_entropy_tuning_moves_ent_coef(algo, target_entropy, direction):
    agent = make_agent(algo, target_entropy=target_entropy, batch_size=32)
    assert agent.ent_coef.item() == 1.0  # log_ent_coef starts at 0
    metrics = agent.update(make_batch(), alpha=0.0)
    # An unreachable target entropy raises ent_coef (more exploration); a trivial one lowers it.
    assert direction * (agent.ent_coef.item() - 1.0) > 0
    assert metrics["losses/ent_coef"].item() == agent.ent_coef.item()


def test_fixed_ent_coef_is_not_tuned(algo):
    agent = make_agent(algo, ent_coef=0.2, batch_size=32)
    metrics = agent.update(make_batch(), alpha=0.0)
    assert agent.ent_coef.item() == pytest.approx(0.2)
    assert "losses/ent_coef_loss" not in metrics


@pytest.mark.parametrize("bc_alpha", [0.0, 2.5])
def test_offline_actor_loss_adds_behavior_cloning(algo, bc_alpha):
    agent = make_agent(algo, offline=True, dataset="unused", bc_alpha=bc_alpha, batch_size=32)
    batch = make_batch()
    obs, actions = batch[:2]
    with torch.no_grad():  # the actor does not change during the critic updates
        bc = ((agent.actor.mode(obs) - actions) ** 2).mean().item()
    actor_loss = agent.update(batch, alpha=0.0)["losses/actor_loss"].item()
    if bc_alpha == 0.0:  # lambda = 0: the loss is exactly MSE(pi_mean(s), a)
        assert actor_loss == pytest.approx(bc, rel=1e-6)
    else:  # lambda * SAC loss, with lambda = 2.5 / mean|Q|, is added to it
        assert actor_loss != pytest.approx(bc, rel=1e-3)


def test_update_runs_utd_ratio_critic_steps_each_with_polyak(algo):
    # With lr 0 the critics stay put, so each Polyak step shrinks target - critic by (1 - tau).
    agent = make_agent(algo, batch_size=16, utd_ratio=4, tau=0.1, learning_rate=0.0)
    with torch.no_grad():
        for param in agent.qf_target.parameters():
            param.add_(torch.randn_like(param))
    gap = [t - q for t, q in zip(agent.qf_target.parameters(), agent.qf.parameters(), strict=True)]
    metrics = agent.update(make_batch(64), alpha=0.1)
    assert agent.num_updates == 4
    for before, t, q in zip(gap, agent.qf_target.parameters(), agent.qf.parameters(), strict=True):
        torch.testing.assert_close(t - q, before * 0.9**4, rtol=1e-4, atol=1e-6)
    assert all(torch.isfinite(value) for value in metrics.values())
    assert not any(value.requires_grad for value in metrics.values())


# --- the losses by hand ----------------------------------------------------------------------
def test_critic_loss_is_each_critics_mse_to_the_target_summed(algo):
    agent = make_agent(algo)
    obs, actions, rewards, next_obs, dones = make_batch()
    torch.manual_seed(3)
    loss, qs, _ = agent.critic_loss(obs, actions, rewards, next_obs, dones, 0.4)
    torch.manual_seed(3)  # the same a' ~ pi(s') (and REDQ's subset)
    y, _ = agent.target(rewards, next_obs, dones, 0.4)
    with torch.no_grad():
        q = agent.qf(obs, actions)
    expected = sum(((q[i] - y) ** 2).mean() for i in range(agent.args.num_q))
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)
    assert torch.equal(qs.detach(), q)


def sac_actor_loss_by_hand(agent, obs, seed: int):
    """a~ ~ pi(s) from `seed`, and SAC's loss on the mean of all N critics: (loss, pi, log pi, mode, Q mean)."""
    torch.manual_seed(seed)
    pi, log_pi, mode = agent.actor.sample(obs)
    q_mean = agent.qf(obs, pi).mean(dim=0)  # all N, not the min
    return (agent.ent_coef * log_pi - q_mean).mean(), pi, log_pi, mode, q_mean


def test_actor_loss_is_entropy_term_minus_the_mean_of_all_critics(algo):
    agent = make_agent(algo)
    agent.ent_coef = torch.tensor(0.3)
    obs, actions = make_batch()[:2]
    torch.manual_seed(5)
    loss, log_pi, q_pi = agent.actor_loss(obs, actions)
    expected, _, hand_log_pi, _, q_mean = sac_actor_loss_by_hand(agent, obs, seed=5)
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)
    assert torch.equal(log_pi, hand_log_pi) and q_pi.shape == (agent.args.num_q, len(obs), 1)
    with torch.no_grad():  # the min (the target's) would give another loss
        assert (q_pi.min(dim=0).values < q_mean - 1e-4).any()


def test_offline_actor_loss_by_hand(algo):
    """TD3+BC's form: bc_alpha / mean |mean_i Q_i| (no gradient through it) times SAC's loss, plus
    MSE(tanh(mean(s)), a). The critics' outputs are shifted to put their mean on both sides of 0."""
    agent = make_agent(algo, offline=True, dataset="unused", bc_alpha=2.5)
    agent.ent_coef = torch.tensor(0.3)
    obs, actions = make_batch()[:2]
    with torch.no_grad():
        torch.manual_seed(5)
        pi = agent.actor.sample(obs)[0]
        agent.qf.layers[-1].bias -= agent.qf(obs, pi).mean(dim=0).median() - 0.01
    torch.manual_seed(5)
    loss = agent.actor_loss(obs, actions)[0]
    sac, _, _, mode, q_mean = sac_actor_loss_by_hand(agent, obs, seed=5)
    assert (q_mean > 0).any() and (q_mean < 0).any()
    lmbda = 2.5 / q_mean.abs().mean().item()  # a float: no gradient through it
    expected = lmbda * sac + ((mode - actions) ** 2).mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)
    params = list(agent.actor.parameters())
    grads = torch.autograd.grad(loss, params, retain_graph=True)
    for got, want in zip(grads, torch.autograd.grad(expected, params), strict=True):
        # float32 round-off of sums over the batch: relative to each gradient's largest element
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5 * want.abs().max().item())


def test_ent_coef_loss_by_hand(algo):
    """-(log ent_coef * (log pi + target entropy)).mean(), no gradient into log pi."""
    agent = make_agent(algo, target_entropy=-3.0)
    with torch.no_grad():
        agent.log_ent_coef.fill_(0.4)
    log_pi = torch.tensor([[-1.0], [0.5], [2.5]], requires_grad=True)
    loss = agent.ent_coef_loss(log_pi)
    assert loss.item() == pytest.approx(-0.4 * ((-1.0 - 3.0) + (0.5 - 3.0) + (2.5 - 3.0)) / 3, rel=1e-6)
    grad_coef, grad_log_pi = torch.autograd.grad(loss, [agent.log_ent_coef, log_pi], allow_unused=True)
    assert grad_coef.item() == pytest.approx(-((-4.0) + (-2.5) + (-0.5)) / 3, rel=1e-6)
    assert grad_log_pi is None


def test_one_actor_step_per_update_on_the_last_slice_after_the_critic_steps(algo):
    """utd_ratio 3: three critic steps on the three slices, then one actor step on the last slice,
    with the critics as the third critic step left them. A fixed ent_coef of 0 and a log-std at its
    floor make the actor's loss deterministic (a~ = tanh(mean) to 1e-8): -mean Q(s, tanh(mean(s)))
    over all critics; a large critic learning rate makes the critics move visibly."""
    agent = make_agent(algo, batch_size=16, utd_ratio=3, ent_coef=0.0)
    with torch.no_grad():
        agent.actor.fc_logstd.weight.zero_()
        agent.actor.fc_logstd.bias.fill_(-100.0)  # clamped to -20
    agent.q_optimizer.param_groups[0]["lr"] = 0.05
    batch = make_batch(48)
    slices = [x.split(16) for x in batch[:1]][0]
    with torch.no_grad():
        modes = [agent.actor.mode(s) for s in slices]  # the actor does not move before its step
        before = [-agent.qf(s, m).mean(dim=0).mean().item() for s, m in zip(slices, modes, strict=True)]
    metrics = agent.update(batch, alpha=0.0)
    with torch.no_grad():
        after = [-agent.qf(s, m).mean(dim=0).mean().item() for s, m in zip(slices, modes, strict=True)]
    loss = metrics["losses/actor_loss"].item()
    assert loss == pytest.approx(after[2], rel=1e-5, abs=1e-6)
    assert abs(after[2] - before[2]) > 1e-3 and abs(after[2] - after[0]) > 1e-3  # the other readings differ
    assert agent.num_updates == 3
    steps = {int(state["step"]) for state in agent.actor_optimizer.state.values()}
    assert steps == {1}  # one actor step
    assert {int(state["step"]) for state in agent.q_optimizer.state.values()} == {3}


# --- evaluation on a tiny run ----------------------------------------------------------------
def test_evaluation_acts_with_tanh_mean_and_its_q_estimate_is_the_critics_mean(algo, recording_run):
    """A tiny run on RecordingBox (actions [-1, 1] x [-2, 3]): the evaluation's actions are the
    deterministic tanh(mean(s)) scaled to the bounds; the last evaluation's Q estimate is the mean
    over its 5 states of the mean of all N critics at (s, that action), with the critics the run
    ended with; utd_ratio critic updates per step from learning_starts."""
    result, _, eval_steps = recording_run(algo.__name__, num_q=3, utd_ratio=2)
    assert len(eval_steps) == 10  # steps 0 and 20, one episode of 5 each
    ckpt = torch.load(result["run_dir"] / "model.pt", weights_only=False)
    assert ckpt["num_updates"] == (20 - 8) * 2
    actor = algo.load_actor(result["run_dir"] / "model.pt")
    critic = algo.Critic(3, 2, num_q=3)
    critic.load_state_dict(ckpt["qf"])
    states = torch.as_tensor(np.array([obs for obs, _, _ in eval_steps[5:]]))
    with torch.no_grad():
        assert torch.equal(actor.action_scale, torch.tensor([1.0, 2.5]))
        for obs, action, _ in eval_steps[5:]:
            mean = actor(torch.as_tensor(obs)[None])[0][0]
            expected = torch.tanh(mean) * torch.tensor([1.0, 2.5]) + torch.tensor([0.0, 0.5])
            np.testing.assert_allclose(action, expected.numpy(), rtol=0, atol=1e-6)
        q = critic(states, actor.mode(states)).mean(dim=0).mean().item()
    last = result["evaluations"][-1]
    assert (last["step"], last["bias_states"], last["mc_return"]) == (20, 5, 0.0)
    assert last["q_estimate"] == pytest.approx(q, rel=1e-5, abs=1e-7)


def test_offline_evaluation_and_q_estimate_normalize_the_raw_states(algo, offline_recording_run, box_hdf5):
    """Offline, states normalized by the dataset's mean and std (+ 1e-3): the last evaluation acts
    with tanh(mean((s - m) / std)) scaled to the bounds on the raw states the env gives, and its Q
    estimate is the mean of all N critics at ((s - m) / std, that action), as the run ended them."""
    result, eval_steps = offline_recording_run(algo.__name__, num_q=3)
    ckpt = torch.load(result["run_dir"] / "model.pt", weights_only=False)
    actor, critic = algo.load_actor(result["run_dir"] / "model.pt"), algo.Critic(3, 2, num_q=3)
    critic.load_state_dict(ckpt["qf"])
    normalized, played = last_evaluation_normalized(actor, eval_steps, box_hdf5[0])
    with torch.no_grad():
        actions = torch.tanh(actor(normalized)[0]) * torch.tensor([1.0, 2.5]) + torch.tensor([0.0, 0.5])
        np.testing.assert_allclose(played, actions.numpy(), rtol=0, atol=1e-6)
        q = critic(normalized, actions).mean(dim=0).mean().item()
    last = result["evaluations"][-1]
    assert (last["step"], last["bias_states"]) == (10, 5)
    assert last["q_estimate"] == pytest.approx(q, rel=1e-5, abs=1e-7)


# --- MaxMin: the min over all critics --------------------------------------------------------
def test_maxmin_target_is_min_over_all_critics_minus_entropy_and_sqt():
    agent = make_agent(maxmin_sqt, num_q=3, sqt_form="eq11")
    agent.ent_coef = torch.tensor(0.3)
    _, _, rewards, next_obs, dones = make_batch()
    torch.manual_seed(5)
    y, std = agent.target(rewards, next_obs, dones, alpha=0.7)
    hand_y, hand_std, min_q, qs = hand_target(agent, rewards, next_obs, dones, [0, 1, 2], 0.7, seed=5)
    assert std.item() == pytest.approx(hand_std.item(), rel=1e-5)
    torch.testing.assert_close(y.double(), hand_y, rtol=1e-5, atol=1e-5)
    # The min over all three differs from the min over the first two somewhere in the batch.
    assert (min_q != torch.minimum(qs[0], qs[1])).any()


# --- REDQ: the min over a random subset ------------------------------------------------------
def test_redq_target_is_min_over_the_given_subset():
    agent = make_agent(redq_sqt, num_q=5, num_min=2, sqt_form="eq11")
    agent.ent_coef = torch.tensor(0.3)
    _, _, rewards, next_obs, dones = make_batch()
    subset = torch.tensor([1, 3])
    torch.manual_seed(5)
    y, std = agent.target(rewards, next_obs, dones, alpha=0.7, subset=subset)
    hand_y, hand_std, min_q, qs = hand_target(agent, rewards, next_obs, dones, [1, 3], 0.7, seed=5)
    assert std.item() == pytest.approx(hand_std.item(), rel=1e-5)
    torch.testing.assert_close(y.double(), hand_y, rtol=1e-5, atol=1e-5)
    # The subset matters: the min over all five critics is lower somewhere in the batch.
    assert (qs.min(dim=0).values < min_q).any()


def test_redq_target_uses_the_sampled_subset():
    agent = make_agent(redq_sqt, num_q=10, num_min=2, sqt_form="eq11")
    _, _, rewards, next_obs, dones = make_batch()
    torch.manual_seed(11)
    y, _ = agent.target(rewards, next_obs, dones, alpha=0.2)
    # Replay the random stream: first a' ~ pi(s'), then the subset.
    torch.manual_seed(11)
    with torch.no_grad():
        agent.actor.sample(next_obs)
    subset = torch.randperm(10)[:2].tolist()
    assert len(set(subset)) == 2
    hand_y, *_ = hand_target(agent, rewards, next_obs, dones, subset, 0.2, seed=11)
    torch.testing.assert_close(y.double(), hand_y, rtol=1e-5, atol=1e-5)


def test_redq_target_without_std_evaluates_only_the_subset():
    """While alpha is 0 the updates that keep no metrics run only the subset's target critics:
    the same target, bit for bit (each member's matmul is its own), and no std[B]."""
    agent = make_agent(redq_sqt, num_q=5, num_min=2)
    _, _, rewards, next_obs, dones = make_batch()
    subset = torch.tensor([4, 1])
    results = []
    for need_std in (True, False):
        torch.manual_seed(7)
        results.append(agent.target(rewards, next_obs, dones, 0.0, subset, need_std=need_std))
    (full, std), (lean, no_std) = results
    assert torch.equal(lean, full)
    assert std is not None and no_std is None
    calls = []
    hook = agent.qf_target.layers[1].register_forward_hook(lambda mod, inp, out: calls.append(out.shape[0]))
    agent.target(rewards, next_obs, dones, 0.0, subset, need_std=False)
    agent.target(rewards, next_obs, dones, 0.3, subset, need_std=False)  # SQT on: all N, whatever asked
    hook.remove()
    assert calls == [2, 5]


def test_redq_sample_subset_draws_distinct_uniform_indices():
    agent = make_agent(redq_sqt, num_q=10, num_min=2)
    torch.manual_seed(0)
    draws = torch.stack([agent.sample_subset() for _ in range(2000)])
    assert draws.shape == (2000, 2)
    assert (draws[:, 0] != draws[:, 1]).all() and draws.min() >= 0 and draws.max() < 10
    # Each index is in a subset with probability M / N = 0.2: 400 of 2000 draws, binomial std 17.9.
    counts = torch.bincount(draws.flatten(), minlength=10)
    assert ((counts - 400).abs() < 5 * 17.9).all()


# --- bad input only these two take -----------------------------------------------------------
# REDQ checks --num-min against --num-q too: a lone --num-q 1 would trip the default --num-min 2.
TOO_FEW_CRITICS = {"maxmin_sqt": ["--num-q", "1"], "redq_sqt": ["--num-q", "1", "--num-min", "1"]}


def test_bad_num_q(algo, in_tmp, capsys):
    argv = TOO_FEW_CRITICS[algo.__name__]
    assert_cli_error(algo.main, argv, capsys, "--num-q must be >= 2 (SQT's std needs two critics), got 1")


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--utd-ratio", "0"], "--utd-ratio must be >= 1, got 0"),
        (["--ent-coef", "-0.1"], "--ent-coef must be >= 0, got -0.1"),
    ],
)
def test_bad_sac_input(algo, argv, expected, in_tmp, capsys):
    assert_cli_error(algo.main, argv, capsys, expected)


@pytest.mark.parametrize(
    ("offline", "utd_ratio", "expected", "source"),
    [
        (True, None, 1, "offline default: one gradient step per step"),
        (True, 3, 3, "command line"),
        (False, None, 20, "REDQ's default"),
    ],
)
def test_redq_utd_ratio_is_one_offline_unless_given(in_tmp, d4rl_hdf5, offline, utd_ratio, expected, source):
    """Offline, a step is one critic and one actor update, as in the other scripts: 30 steps are 30
    critic updates (not 600), so --total-timesteps and --t-switch count gradient steps."""
    data = dict(offline=True, dataset=str(d4rl_hdf5)) if offline else dict(learning_starts=30)
    result = redq_sqt.train(redq_sqt.Args(total_timesteps=30, eval_freq=30, eval_episodes=1, batch_size=16,
                                          num_q=3, utd_ratio=utd_ratio, save_model=True, **data))  # fmt: skip
    config = json.loads((result["run_dir"] / "config.json").read_text())
    assert (config["args"]["utd_ratio"], config["sources"]["utd_ratio"]) == (expected, source)
    updates = torch.load(result["run_dir"] / "model.pt", weights_only=False)["num_updates"]
    assert updates == (30 * expected if offline else 0)  # online: all 30 steps are random (learning_starts)


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--num-min", "0"], "--num-min must be >= 1, got 0"),
        (["--num-q", "3", "--num-min", "4"], "--num-min must be in [1, --num-q = 3]"),
    ],
)
def test_bad_redq_num_min(argv, expected, in_tmp, capsys):
    assert_cli_error(redq_sqt.main, argv, capsys, expected)


def test_redq_num_min_may_be_every_critic():
    """M = N is a subset REDQ may take (the min over all N critics, MaxMin's target); M = N + 1 is refused."""
    redq_sqt.check_settings(redq_sqt.Args(num_q=3, num_min=3))
    with pytest.raises(common.ConfigError, match=r"^--num-min must be in \[1, --num-q = 3\], got 4$"):
        redq_sqt.check_settings(redq_sqt.Args(num_q=3, num_min=4))


@pytest.mark.parametrize("name", ["maxmin_sqt", "redq_sqt"])
def test_target_entropy_with_a_fixed_ent_coef_is_refused(name, in_tmp, capsys):
    """A fixed --ent-coef turns SAC's tuning off, so a --target-entropy beside it would be silently unused."""
    main = importlib.import_module(name).main
    expected = "error: --target-entropy applies only when ent_coef is tuned, not with a fixed --ent-coef"
    assert_cli_error(main, ["--ent-coef", "0.1", "--target-entropy", "-2"], capsys, expected)


@pytest.mark.parametrize("name", ["maxmin_sqt", "redq_sqt"])
def test_the_header_names_the_settings_the_script_worked_out(name, in_tmp, capsys):
    """SAC's target entropy (and REDQ's utd_ratio) with their sources in the header; a fixed ent_coef has no
    target entropy: none in the header, null in config.json, and a run that recorded one still resumes."""
    module = importlib.import_module(name)
    tiny = dict(total_timesteps=20, learning_starts=10, eval_freq=20, eval_episodes=1, batch_size=8, run_dir="tuned")
    module.train(module.Args(**tiny, utd_ratio=2))
    lines = capsys.readouterr().out.splitlines()
    redq = "; --utd-ratio 2 (command line)" if name == "redq_sqt" else ""
    assert lines[2] == f"  --target-entropy -1.0 (REDQ's table){redq}"  # Hopper's
    result = module.train(module.Args(**{**tiny, "run_dir": "fixed"}, utd_ratio=2, ent_coef=0.1))
    lines = capsys.readouterr().out.splitlines()
    if redq:
        assert lines[2] == "  --utd-ratio 2 (command line)"
    else:
        assert lines[2].startswith("  SQT target: ")
    run_dir = result["run_dir"]
    config = json.loads((run_dir / "config.json").read_text())
    assert config["args"]["target_entropy"] is None and "target_entropy" not in config["sources"]
    # Before, a fixed-ent_coef run recorded REDQ's table's value too: its resume is not refused.
    config["args"]["target_entropy"] = -1.0
    (run_dir / "config.json").write_text(json.dumps(config))
    checkpoint = torch.load(run_dir / common.CHECKPOINT, weights_only=True)
    checkpoint["args"]["target_entropy"] = -1.0
    torch.save(checkpoint, run_dir / common.CHECKPOINT)
    resumed = module.train(common.resume_args(module.Args, run_dir, module.SCRIPT, total_timesteps=30))
    assert resumed["evaluations"][-1]["step"] == 30


@pytest.mark.parametrize("name", ["maxmin_sqt", "redq_sqt"])
def test_exploration_hands_run_record_the_entropy_term_minus_ent_coef_log_pi(name, monkeypatch):
    """--alpha auto's soft return adds, for each step the policy acted in, -ent_coef * log pi(a|s)
    of the action it took (0 for the random actions before learning_starts): what `explore` hands
    `run.record`, checked against the log pi and ent_coef of the very call that drew the action."""
    algo = importlib.import_module(name)
    agent_class = getattr(algo, algo.ALGORITHM)
    agents, drawn, recorded = [], [], []
    init, sample = agent_class.__init__, algo.Actor.sample

    def spy_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        agents.append(self)

    def spy_sample(self, obs):
        out = sample(self, obs)
        if obs.dim() == 1:  # explore's single state (the updates' batches are 2-D)
            drawn.append((out[0].detach().clone(), -(agents[0].ent_coef * out[1]).item()))
        return out

    monkeypatch.setattr(agent_class, "__init__", spy_init)
    monkeypatch.setattr(algo.Actor, "sample", spy_sample)
    monkeypatch.setattr(
        common.Run, "record", lambda run, obs, action, reward, entropy=0.0: recorded.append((action, entropy))
    )
    extra = {"utd_ratio": 1} if name == "redq_sqt" else {}
    args = algo.Args(env_id="sqt_test_envs:RecordingBox-v0", seed=3, total_timesteps=20, learning_starts=8,
                     batch_size=4, alpha=0.0, eval_freq=20, eval_episodes=1, **extra)  # fmt: skip
    algo.train(args)
    assert len(recorded) == 20 and len(drawn) == 12
    assert all(entropy == 0.0 for _, entropy in recorded[:8])
    for (action, entropy), (drawn_action, expected) in zip(recorded[8:], drawn, strict=True):
        assert np.array_equal(action, drawn_action.numpy())
        assert entropy == pytest.approx(expected, rel=1e-6) and expected != 0.0


@pytest.mark.parametrize("name", ["maxmin_sqt", "redq_sqt"])
def test_entropy_step_uses_the_log_pi_of_the_actor_steps_own_sample(name, monkeypatch):
    """SAC's temperature step takes the log pi of the actions the actor loss drew, from before the
    actor's update (as REDQ's code): not a fresh sample of the updated actor."""
    algo = importlib.import_module(name)
    torch.manual_seed(0)
    agent = getattr(algo, algo.ALGORITHM)(5, 2, -1.0, 1.0, algo.Args(batch_size=8), torch.device("cpu"), -1.0)
    seen = []
    loss = agent.ent_coef_loss
    monkeypatch.setattr(agent, "ent_coef_loss", lambda log_pi: seen.append(log_pi.detach().clone()) or loss(log_pi))
    obs, actions = torch.randn(8, 5), torch.rand(8, 2) * 2 - 1
    _, log_pi, _, _ = agent.actor_step(obs, actions, agent.actor_optimizer, agent.ent_coef_optimizer)
    assert len(seen) == 1 and torch.equal(seen[0], log_pi)


def test_redq_every_critic_update_of_a_step_carries_the_penalty_when_alpha_is_positive(monkeypatch):
    """With alpha > 0 each of the utd_ratio critic updates of a step has SQT's penalty in its target
    (std[B] over all N target critics); only with alpha 0 do the first utd_ratio - 1 evaluate the
    subset alone (std[B] None), the last one all N for its metrics."""
    torch.manual_seed(0)
    args = redq_sqt.Args(batch_size=8, utd_ratio=3, num_q=4)
    agent = redq_sqt.REDQ(5, 2, -1.0, 1.0, args, torch.device("cpu"), -1.0)
    stds = []
    target = agent.target

    def spy(*a, **k):
        y, std = target(*a, **k)
        stds.append(std)
        return y, std

    monkeypatch.setattr(agent, "target", spy)
    batch = (torch.randn(24, 5), torch.rand(24, 2) * 2 - 1, torch.randn(24, 1), torch.randn(24, 5), torch.zeros(24, 1))
    metrics = agent.update(batch, 0.5)
    assert len(stds) == 3 and all(std is not None and std.item() > 0 for std in stds)
    assert metrics["losses/sqt_penalty"].item() == pytest.approx(0.5 * stds[-1].item())
    stds.clear()
    agent.update(batch, 0.0)
    assert [std is None for std in stds] == [True, True, False]
