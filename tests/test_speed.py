"""The speed flags change how an update runs, not what it computes: --compile (and the CUDA-graph
path of --cuda-graphs, as far as a CPU runs it) gives eager mode's parameters up to float
rounding, flushing denormal floats to zero (around updates only) moves no weight measurably, and
--bf16 (which does change numerics, on purpose) keeps weights, output layers, targets and losses
in float32. Checked on all four scripts with tiny networks; no timing here (that is benchmarks/)."""

from __future__ import annotations

import contextlib
import copy
import importlib
import types

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import SMOKE, SMOKE_OVERRIDES, assert_cli_error
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

import common

OBS_DIM, ACT_DIM = 5, 2
# Small sizes per script, and the agent's networks and buffers to compare.
TINY = {
    "td3_sqt": dict(batch_size=16),
    "td7_sqt": dict(hidden_dim=16, zs_dim=8, batch_size=16, target_update_rate=40),  # copies within 152 updates
    "maxmin_sqt": dict(batch_size=16, utd_ratio=2),
    "redq_sqt": dict(batch_size=16, num_q=4, utd_ratio=2),
}
NETWORKS = {
    "td3_sqt": ("actor", "actor_target", "qf", "qf_target"),
    "td7_sqt": ("encoder", "fixed_encoder", "fixed_encoder_target", "actor", "actor_target", "qf", "qf_target"),
    "maxmin_sqt": ("actor", "qf", "qf_target"),
    "redq_sqt": ("actor", "qf", "qf_target"),
}


@pytest.fixture(params=list(TINY), scope="module")
def algo(request):
    return importlib.import_module(request.param)


def make_agent(algo, obs_dim: int = OBS_DIM, **overrides):
    """The script's agent at TINY sizes, seeded, with a buffer of 300 random transitions."""
    name = algo.__name__
    args = algo.Args(**{**TINY[name], **overrides})
    device = torch.device("cpu")
    rng = np.random.default_rng(0)
    rb = (algo.LAPBuffer if name == "td7_sqt" else algo.ReplayBuffer)(obs_dim, ACT_DIM, 300, device)
    for _ in range(300):
        rb.add(rng.normal(size=obs_dim), rng.uniform(-1, 1, ACT_DIM), rng.normal(), rng.normal(size=obs_dim),
               rng.random() < 0.1)  # fmt: skip
    torch.manual_seed(0)
    low, high = -np.ones(ACT_DIM), np.ones(ACT_DIM)
    if name == "td7_sqt":
        agent = algo.TD7(obs_dim, ACT_DIM, low, high, rb, args, device)
    elif name == "td3_sqt":
        agent = algo.TD3(obs_dim, ACT_DIM, low, high, args, device)
    else:
        agent = getattr(algo, algo.ALGORITHM)(obs_dim, ACT_DIM, low, high, args, device, -1.0)
    return agent, rb


def train(agent, rb, updates: int, switch_at: int = 100) -> dict[str, float]:
    """`updates` updates from a fixed seed, alpha 0 and then 0.5 (SQT on: compiled, REDQ's critic step
    recompiles for its target over all N critics). Returns the last update's metrics."""
    torch.manual_seed(1)
    rows = agent.args.batch_size * getattr(agent.args, "utd_ratio", 1)
    for step in range(updates):
        metrics = agent.update(rb.sample(rows), 0.0 if step < switch_at else 0.5)
    return {key: value.item() for key, value in metrics.items()}


def assert_same_networks(algo, a, b, rtol: float, atol: float) -> None:
    for name in NETWORKS[algo.__name__]:
        for (key, x), y in zip(getattr(a, name).state_dict().items(), getattr(b, name).state_dict().values(),
                               strict=True):  # fmt: skip
            assert torch.allclose(x, y, rtol=rtol, atol=atol), (name, key, (x - y).abs().max())


# --- --compile -------------------------------------------------------------------------------
def sync(dst, src) -> None:
    """Give `dst` everything of `src` an update reads: networks, Adam states, tensors (clip bounds,
    ent_coef), counters, and TD7's LAP priorities."""
    for key, value in vars(src).items():
        if isinstance(value, torch.nn.Module):
            getattr(dst, key).load_state_dict(value.state_dict())
        elif isinstance(value, torch.optim.Optimizer):  # a copy: load_state_dict would share the moments
            getattr(dst, key).load_state_dict(copy.deepcopy(value.state_dict()))
        elif isinstance(value, torch.Tensor) and value.requires_grad:  # a leaf its optimizer holds
            with torch.no_grad():
                getattr(dst, key).copy_(value)
        elif isinstance(value, torch.Tensor):
            setattr(dst, key, value.clone())
        elif isinstance(value, int):
            setattr(dst, key, value)
    if hasattr(src, "rb"):
        for d, s in zip(dst.rb.tree.levels, src.rb.tree.levels, strict=True):
            d.copy_(s)
        dst.rb.max_priority = src.rb.max_priority.clone()


# --compile is the whole step (loss, torch.autograd.grad, adam_step, Polyak; SAC's actor
# step with its entropy step; TD7's encoder step, target range and LAP priorities) in two graphs
# (TD7: three; REDQ: its critic step in two while alpha is 0, the subset-only one and the last
# update's with all N critics), where eager mode calls fused
# Adam: two Adam kernels that round differently, on gradients that inductor's fused passes round
# differently. The step itself is float round-off apart, with one exception: Adam divides a
# gradient by sqrt(v) + eps (1e-8), so where a gradient is as small as its own round-off,
# round-off decides its entry's step (up to ~lr, Adam's largest).
ULPS = 2  # the new parameter p - step is rounded once in each mode
BULK = 1e-4  # of lr: the step of all but a few entries, the gradient's round-off through Adam
OUTLIERS = 1e-3  # the share of entries beyond BULK: gradients Adam divides by ~eps (seen: 0.03%; MaxMin 2e-4%)
WORST = 1e-2  # of lr: the worst entry (seen: TD3 0.3% here, 0.7% at Hopper's sizes; MaxMin 0.12% here)
WHOLE_STEP = ["td3_sqt", "td7_sqt", "maxmin_sqt", "redq_sqt"]


def trained_tensors(agent) -> dict[str, dict[str, torch.Tensor]]:
    """What an update trains: the networks' tensors and SAC's (MaxMin's, REDQ's) log entropy coefficient."""
    tensors = {name: getattr(agent, name).state_dict() for name in NETWORKS[type(agent).__module__]}
    if hasattr(agent, "log_ent_coef"):
        tensors["log_ent_coef"] = {"": agent.log_ent_coef.detach()}
    return tensors


def assert_same_step(before: dict, eager, compiled) -> None:
    """`compiled` made eager's step from the same state `before` (its trained tensors): each
    entry within ULPS float32 ulps plus WORST * lr, all but OUTLIERS of them within BULK * lr, and
    Adam's moments (the optimizers' own state) alike."""
    lr, eps, excess = eager.args.learning_rate, torch.finfo(torch.float32).eps, []
    ours = trained_tensors(compiled)
    for name, tensors in trained_tensors(eager).items():
        for key, x in tensors.items():
            y, b = ours[name][key], before[name][key]
            excess.append(((x - y).abs() - ULPS * eps * torch.maximum(x.abs(), b.abs())).flatten() / lr)
    excess = torch.cat(excess)
    assert excess.max() <= WORST, excess.max()
    assert (excess > BULK).float().mean() <= OUTLIERS, (excess > BULK).float().mean()
    for opt in (key for key, value in vars(eager).items() if isinstance(value, torch.optim.Adam)):
        ours, theirs = getattr(compiled, opt).state, getattr(eager, opt).state
        assert len(ours) == len(theirs)  # the compiled step updates the optimizers' own state
        for p, q in zip(getattr(compiled, opt).param_groups[0]["params"], getattr(eager, opt).param_groups[0]["params"],
                        strict=True):  # fmt: skip
            if theirs.get(q):
                assert ours[p]["step"] == theirs[q]["step"]
                for key in ("exp_avg", "exp_avg_sq"):
                    m = theirs[q][key]
                    assert torch.allclose(ours[p][key], m, rtol=1e-4, atol=1e-4 * m.abs().max()), (opt, key)


def assert_compiled_steps_match_eager(algo, compiled, updates: int, switch_at: int) -> None:
    """Along eager mode's trajectory, at each of `updates` states, `compiled` is given eager's
    state (networks and optimizers, through load_state_dict as --resume does) and makes the same
    update (batch, random draws): its metrics to float round-off, its step as assert_same_step."""
    eager, rb = make_agent(algo)
    rows = eager.args.batch_size * getattr(eager.args, "utd_ratio", 1)
    torch.manual_seed(1)
    for step in range(updates):
        alpha = 0.0 if step < switch_at else 0.5
        sync(compiled, eager)
        before = copy.deepcopy(trained_tensors(eager))
        batch, rng = rb.sample(rows), torch.get_rng_state()
        expected = {key: value.item() for key, value in eager.update(batch, alpha).items()}
        torch.set_rng_state(rng)
        got = {key: value.item() for key, value in compiled.update(batch, alpha).items()}
        assert got == pytest.approx(expected, rel=1e-5, abs=1e-6), step
        assert_same_step(before, eager, compiled)
        if hasattr(eager, "rb"):  # TD7's LAP priorities (the compiled agent writes them into its own buffer)
            assert torch.allclose(compiled.rb.priority, eager.rb.priority, rtol=1e-5), step
            assert torch.allclose(compiled.rb.max_priority, eager.rb.max_priority, rtol=1e-5), step
    assert "losses/actor_loss" in got and got["losses/sqt_penalty"] > 0


@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["eager", "compiled"])
def test_adam_step_is_torch_s_adam(compiled):
    """adam_step, the compiled steps' Adam written out (its bias corrections computed once per
    group, as exp(step * log(beta))), makes torch.optim.Adam's steps (fused, as eager mode's):
    1,000 steps with non-default hyperparameters, on gradients of 1 to 1e-9 (where eps matters),
    every parameter and moment within a few float32 ulps; the step counts are the optimizer's."""
    torch.manual_seed(0)
    theirs = [torch.randn(8, 16), torch.randn(16), torch.randn(3)]
    ours = [p.clone() for p in theirs]
    hyper = dict(lr=3e-3, betas=(0.8, 0.99), eps=1e-7)
    torch_adam = torch.optim.Adam([p.requires_grad_() for p in theirs], fused=True, **hyper)
    optimizer = torch.optim.Adam([p.requires_grad_() for p in ours], fused=True, **hyper)
    step = torch.compile(common.adam_step, fullgraph=True) if compiled else common.adam_step
    scales = torch.tensor([1.0, 1e-3, 1e-9])  # the third parameter's gradients are below eps
    for i in range(1000):
        grads = [torch.randn_like(p) * scales[k] * (1 + i % 7) for k, p in enumerate(theirs)]
        for p, g in zip(theirs, grads, strict=True):
            p.grad = g.clone()
        torch_adam.step()
        step(tuple(grads), common.adam_state(optimizer))
    for p, q in zip(theirs, ours, strict=True):
        torch.testing.assert_close(q, p, rtol=1e-6, atol=1e-6)
        for key in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(optimizer.state[q][key], torch_adam.state[p][key], rtol=1e-5, atol=0.0)
        assert optimizer.state[q]["step"] == torch_adam.state[p]["step"] == 1000


def test_a_device_scalar_holds_its_latest_value_in_one_tensor():
    """SQT's alpha as the steps read it: 0 before it is set, then each value set, up or down, in the same tensor."""
    scalar = common.DeviceScalar("cpu")
    tensor = scalar.tensor
    assert scalar.set(0.0) is tensor and tensor.item() == 0.0
    for value in (0.5, 0.25, 0.0):
        assert scalar.set(value) is tensor and (tensor.item(), scalar.value) == (value, value)


def test_adam_state_of_a_fresh_optimizer_is_adam_s_and_only_cuda_graphs_mark_it_static():
    """Before any step: a step count of 0 and zero moments per parameter, as torch's Adam makes them; with
    `static` (--cuda-graphs) the parameters and the state are marked static, else none is."""
    for static in (False, True):
        params = [torch.ones(2, requires_grad=True), torch.ones(3, requires_grad=True)]
        optimizer = torch.optim.Adam(params, lr=0.5, betas=(0.8, 0.9), eps=1e-6)
        (ps, exp_avgs, exp_avg_sqs, steps), hyper = common.adam_state(optimizer, static=static)
        assert ps == params and hyper == {"lr": 0.5, "betas": (0.8, 0.9), "eps": 1e-6}
        assert [s.item() for s in steps] == [0.0, 0.0] and [t.tolist() for t in exp_avgs + exp_avg_sqs] == [
            [0.0, 0.0], [0.0, 0.0, 0.0]] * 2  # fmt: skip
        marked = [getattr(t, "_dynamo_static_input_type", None) for t in ps + exp_avgs + exp_avg_sqs + steps]
        assert marked == ["unguarded" if static else None] * 8


@pytest.mark.parametrize("make, got", [
    (lambda p: torch.optim.Adam([p], weight_decay=0.01), "Adam with weight_decay"),
    (lambda p: torch.optim.Adam([p], amsgrad=True, maximize=True), "Adam with amsgrad, maximize"),
    (lambda p: torch.optim.Adam([{"params": [p]}, {"params": [torch.zeros(1, requires_grad=True)]}]),
     "Adam with 2 parameter groups"),
    (lambda p: torch.optim.AdamW([p]), "AdamW with weight_decay"),
    (lambda p: torch.optim.SGD([p], lr=0.1), "SGD"),
    (lambda p: type("MyAdam", (torch.optim.Adam,), {})([p]), "MyAdam"),  # a copier's subclass: its step may differ
])  # fmt: skip
def test_a_compiled_step_refuses_an_optimizer_adam_step_does_not_compute(make, got):
    """adam_step is Adam's default form (the agents' optimizers). A copier's other optimizer, or
    Adam with an option, is the one-line error when the compiled Step is made (before any run
    directory, not at the first update of a real run, which compiles by default), not a step that
    ignores what it does not compute; eager mode takes it."""
    optimizer = make(torch.zeros(3, requires_grad=True))
    args = types.SimpleNamespace(compile=True, cuda_graphs=False, bf16=False)
    with pytest.raises(
        common.ConfigError, match=f"^--compile's steps take torch.optim.Adam .*, not {got}; --no-compile"
    ):
        common.Step(lambda *_: None, [optimizer], args)
    common.Step(lambda *_: None, [optimizer], types.SimpleNamespace(compile=False, cuda_graphs=False, bf16=False))


def test_minimize_steps_every_parameter_group_and_only_the_optimizer_s_parameters():
    """Eager `minimize` is zero_grad, backward and step over all of the optimizer's parameter groups
    (a copier's per-layer learning rates), leaving the gradients of tensors it does not own alone."""
    a, b, other = (torch.ones(2, requires_grad=True) for _ in range(3))
    optimizer = torch.optim.SGD([{"params": [a]}, {"params": [b], "lr": 0.5}], lr=0.25)
    common.minimize(((a + 2 * b) * other).sum(), optimizer)
    assert a.tolist() == [0.75, 0.75] and b.tolist() == [0.0, 0.0] and other.grad is None


def test_a_step_runs_in_bfloat16_autocast_only_under_bf16():
    seen = []
    optimizer = torch.optim.Adam([torch.zeros(1, requires_grad=True)])
    for bf16 in (True, False):
        step = common.Step(lambda *_: seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu"))),
                           [optimizer], types.SimpleNamespace(compile=False, cuda_graphs=False, bf16=bf16))  # fmt: skip
        step()
    assert seen == [(True, torch.bfloat16), (False, torch.bfloat16)]  # (autocast's CPU dtype is bfloat16 when off)


@pytest.mark.parametrize("algo", WHOLE_STEP, indirect=True)
def test_compiled_step_matches_eager_from_the_same_state(algo):
    """Every update of 152 from eager's states (after 0, 1, ..., 151 updates): critic steps (MaxMin,
    REDQ: 2 per update, each with its Polyak update; REDQ's first on the subset's target critics
    only while alpha is 0), actor steps (TD3: every second; MaxMin, REDQ: every update, with the
    entropy step), the change of alpha at 100 (REDQ's one recompilation), with eager mode's random
    draws (fallback_random: policy noise, SAC's actions, REDQ's subsets)."""
    assert_compiled_steps_match_eager(algo, make_agent(algo, compile=True)[0], 152, switch_at=100)


@pytest.mark.parametrize("algo", WHOLE_STEP, indirect=True)
def test_no_state_is_a_compiled_step_s_output(algo):
    """Under CUDA-graph trees the next step's replay overwrites a graph's outputs: nothing the agent
    or its buffer keeps from one update to the next may be one (TD7's running target bounds are
    updated in place inside its critic step)."""
    agent, rb = make_agent(algo, compile=True)
    outputs = []
    for step in (v for v in vars(agent).values() if isinstance(v, common.Step)):
        compiled = step.compiled

        def recording(*args, compiled=compiled):
            out = compiled(*args)
            outputs.extend(t for t in (out if isinstance(out, tuple) else (out,)) if isinstance(t, torch.Tensor))
            return out

        step.compiled = recording
    train(agent, rb, 4, switch_at=2)
    assert outputs
    kept = [
        t
        for owner in (agent, rb, getattr(rb, "tree", None))
        if owner is not None
        for v in vars(owner).values()
        for t in (v if isinstance(v, list) else [v])
        if isinstance(t, torch.Tensor)
    ]
    produced = {t.untyped_storage().data_ptr() for t in outputs if t.numel()}
    assert not [t for t in kept if t.numel() and t.untyped_storage().data_ptr() in produced]


@pytest.mark.parametrize("algo", WHOLE_STEP, indirect=True)
def test_compiled_run_stays_close_to_eager(algo):
    """20 updates each on its own from the same start (alpha 0.5 from the 10th): round-off grows
    along a trajectory (an eager TD3 run started 1 ulp off is ~4e-6 of the distance moved apart
    after 20 updates at Hopper's sizes), so the parameters agree to 1e-3 of the distance eager
    moved them, the metrics to 1e-4; a wrong Adam hyperparameter or other noise draws are ~1e-2
    apart."""
    (eager, rb_e), (compiled, rb_c) = make_agent(algo), make_agent(algo, compile=True)

    def flat(agent) -> torch.Tensor:
        return torch.cat([t.flatten() for tensors in trained_tensors(agent).values() for t in tensors.values()])

    start = flat(eager)
    expected, got = train(eager, rb_e, 20, switch_at=10), train(compiled, rb_c, 20, switch_at=10)
    assert got == pytest.approx(expected, rel=1e-4)
    assert (flat(compiled) - flat(eager)).norm() <= 1e-3 * (flat(eager) - start).norm()


@pytest.mark.slow
@pytest.mark.parametrize("algo", WHOLE_STEP, indirect=True)
def test_cuda_graph_path_matches_eager_on_the_cpu(algo):
    """--cuda-graphs' code path (inductor's CUDA-graph option, step marks, metrics copied out of
    the graph's memory) as far as a CPU runs it: the graphs themselves are GPU-only, so inductor
    skips them here and the rest must still make eager mode's steps."""
    assert_compiled_steps_match_eager(algo, make_agent(algo, compile=True, cuda_graphs=True)[0], 12, switch_at=6)


@pytest.mark.slow
@pytest.mark.parametrize("algo", WHOLE_STEP, indirect=True)
def test_cuda_graph_steps_update_only_static_inputs_in_place(algo, monkeypatch):
    """CUDA-graph trees replay a graph that updates its inputs in place only where those are
    static, else inductor skips the graphs ("mutated inputs") and --cuda-graphs does nothing.
    Inductor's own check, run here as on a GPU (its CPU-device and C++-wrapper reasons set aside,
    the check made at compile time): every graph of the steps passes, as adam_state marks the
    moments, step counts and SAC's log entropy coefficient static (without: 18-39 inputs fail).
    Then, on the same compiled steps: alpha reaches the critic step as a persistent 0-dim tensor
    (common.DeviceScalar), so its changes (t_switch, a ramp, --alpha auto) compile no new graph
    (the warm-up crossed t_switch, so REDQ's variant for alpha > 0, `need_std`, is compiled too)."""
    import torch._inductor.cudagraph_utils as cudagraph_utils
    from torch._dynamo.utils import counters

    verdicts, check = [], cudagraph_utils.check_for_mutation_ignore_cuda_graph_managed_tensor
    monkeypatch.setattr(cudagraph_utils, "check_for_mutation_ignore_cuda_graph_managed_tensor",
                        lambda *args: verdicts.append(check(*args)) or verdicts[-1])  # fmt: skip
    monkeypatch.setattr(cudagraph_utils, "check_lowering_disable_cudagraph", lambda device_nodes: None)
    compile_ = torch.compile
    without_cpp_wrapper = lambda fn, options, **kw: compile_(fn, options={**options, "cpp_wrapper": False}, **kw)  # noqa: E731
    monkeypatch.setattr(torch, "compile", without_cpp_wrapper)
    with torch._inductor.config.patch({"triton.cudagraph_support_input_mutation": False, "fx_graph_cache": False}):
        agent, rb = make_agent(algo, obs_dim=9, compile=True, cuda_graphs=True)  # a size no other test compiles
        train(agent, rb, 4, switch_at=2)
        assert len(verdicts) >= 2 and verdicts == [None] * len(verdicts), verdicts  # a critic and an actor step
        graphs, rows = counters["stats"]["unique_graphs"], agent.args.batch_size * getattr(agent.args, "utd_ratio", 1)
        for alpha in (0.5, 0.25, 0.001, 1.0, 0.0):
            metrics = agent.update(rb.sample(rows), alpha)
            assert metrics["losses/sqt_penalty"].item() == pytest.approx(alpha * metrics["losses/sqt_std"].item())
        assert counters["stats"]["unique_graphs"] == graphs


@pytest.mark.parametrize("algo", WHOLE_STEP, indirect=True)
def test_a_compiled_step_that_dynamo_runs_eagerly_is_the_same_step(algo):
    """Where dynamo runs a compiled step eagerly (TORCH_COMPILE_DISABLE=1, the stance force_eager),
    it is the same step, adam_step included (torch's capturable Adam, which the steps called
    before, refused a CPU when run eagerly: an AssertionError)."""
    with torch.compiler.set_stance("force_eager"):
        assert_compiled_steps_match_eager(algo, make_agent(algo, compile=True)[0], 12, switch_at=6)


# The steps' compiled variants (dynamo's cache entries) are shared by all agents of a process, so a
# process building agents of several sizes (a notebook, a sweep over environments) adds up: REDQ's
# critic step has 2 per network size. Past dynamo's own recompile limit (8) a step used to run
# eagerly, where the capturable Adam it then called refused the CPU (an AssertionError); the steps
# carry their own limit (RECOMPILE_LIMIT), and past it the run stops with dynamo's error. The tests
# lower the limits to 1 so that a few compiles pass them (at 8, REDQ needs five sizes: ten
# compiles), and use observation sizes no other test compiles, so that their compiles happen
# whatever ran before.
@pytest.mark.slow
@pytest.mark.parametrize("algo", WHOLE_STEP, indirect=True)
@torch._dynamo.config.patch(recompile_limit=1)
def test_compiled_steps_are_not_bound_by_dynamo_s_recompile_limit(algo):
    """An agent of a new size, in a process that has filled dynamo's recompile limit, compiles all
    its steps (TD3, MaxMin: 2 critic variants, REDQ: 3) and makes eager's updates, as
    test_compiled_run_stays_close_to_eager (through the change of alpha)."""
    (eager, rb_e), (compiled, rb_c) = make_agent(algo, obs_dim=6), make_agent(algo, obs_dim=6, compile=True)
    expected, got = train(eager, rb_e, 4, switch_at=2), train(compiled, rb_c, 4, switch_at=2)
    assert got == pytest.approx(expected, rel=1e-4)
    assert got["losses/sqt_penalty"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("algo", WHOLE_STEP, indirect=True)
@torch._dynamo.config.patch(recompile_limit=1)
def test_past_the_steps_recompile_limit_is_an_error_not_eager_mode(algo, monkeypatch):
    """Past the steps' own limit the update raises dynamo's error naming the limit: no eager step."""
    monkeypatch.setattr(common, "RECOMPILE_LIMIT", 1)
    compiled, rb = make_agent(algo, obs_dim=7, compile=True)
    with pytest.raises(torch._dynamo.exc.FailOnRecompileLimitHit) as error:
        train(compiled, rb, 4, switch_at=2)
    assert "recompile limit exceeded" in str(error.value.__cause__)
    assert "currently set to 1" in str(error.value.__cause__)


def test_speed_flags_need_what_they_use(algo, in_tmp, capsys, monkeypatch):
    assert_cli_error(algo.main, ["--cuda-graphs", "--no-cuda"], capsys, "--cuda-graphs needs --compile and a CUDA")
    monkeypatch.setattr(common.shutil, "which", lambda name: None)
    monkeypatch.delenv("CXX", raising=False)
    assert_cli_error(algo.main, ["--compile", "--no-cuda"], capsys, "--compile: no C++ compiler: g++ not found")


def test_cuda_graphs_with_compile_need_a_cuda_device_too(monkeypatch):
    """--compile --cuda-graphs on a CPU (or with --no-cuda on a GPU machine): no graph to replay, the one-line error."""
    monkeypatch.setattr(common, "compile_toolchain_missing", lambda on_gpu: None)
    expected = "^--cuda-graphs needs --compile and a CUDA device \\(it replays the compiled update\\)$"
    with pytest.raises(common.ConfigError, match=expected):
        common.check_speed_flags(True, False, True, True)  # --cuda, but no GPU here
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    with pytest.raises(common.ConfigError, match=expected):
        common.check_speed_flags(True, False, True, False)  # --no-cuda
    common.check_speed_flags(True, False, True, True)


# What each script's critic step reads in place at a fixed address besides its optimizers' tensors.
STATIC = {
    "td3_sqt": lambda agent: [agent.sqt_alpha.tensor],
    "td7_sqt": lambda agent: [agent.sqt_alpha.tensor, agent.running_min, agent.running_max],
    "maxmin_sqt": lambda agent: [agent.sqt_alpha.tensor],
    "redq_sqt": lambda agent: [agent.sqt_alpha.tensor],
}


def test_cuda_graphs_mark_the_critic_steps_persistent_inputs_static(algo, monkeypatch):
    """Under --compile --cuda-graphs each Step marks what its step reads or updates in place (SQT's alpha;
    TD7's running min and max) static, the same tensors the agent holds, and nothing else: an input left
    unmarked makes inductor skip the graphs, or copy alpha into the graph once and replay that copy."""
    marked = []
    monkeypatch.setattr(common, "compile_step", lambda fn, cuda_graphs, device: fn)  # nothing compiled here
    monkeypatch.setattr(torch._dynamo, "mark_static_address", marked.append)
    agent, _ = make_agent(algo, compile=True, cuda_graphs=True)
    assert [id(t) for t in marked] == [id(t) for t in STATIC[algo.__name__](agent)]


def test_alpha_reaches_the_critic_step_as_the_one_device_tensor(algo, monkeypatch):
    """Every critic step gets SQT's alpha as the agent's persistent 0-dim tensor (common.DeviceScalar), holding
    that update's alpha: a Python float would make a compiled step recompile for each new alpha (a ramp,
    --alpha auto), and a new tensor each update would not be the static input a CUDA graph reads in place."""
    agent, rb = make_agent(algo)
    critic_update, seen = agent.critic_update, []

    def recording(*inputs):
        seen.append((inputs[5], float(inputs[5])))
        return critic_update(*inputs)

    monkeypatch.setattr(agent, "critic_update", recording)
    rows = agent.args.batch_size * getattr(agent.args, "utd_ratio", 1)
    for alpha in (0.0, 0.5, 0.25):
        agent.update(rb.sample(rows), alpha)
    per_update = getattr(agent.args, "utd_ratio", 1)
    assert [value for _, value in seen] == [a for a in (0.0, 0.5, 0.25) for _ in range(per_update)]
    assert all(tensor is agent.sqt_alpha.tensor for tensor, _ in seen)


# --- denormal floats -------------------------------------------------------------------------
SMALLEST_DENORMAL = torch.tensor(1, dtype=torch.int32).view(torch.float32)  # 1.4e-45, a 0-dim tensor


def flushed() -> bool:
    return (SMALLEST_DENORMAL * 2).item() == 0.0  # 2.8e-45 under gradual underflow, the IEEE default


def test_denormals_are_flushed_only_inside_the_context():
    assert not flushed() and 5e-324 > 0.0
    with common.denormals_flushed():
        assert flushed()
        assert not 5e-324 > 0.0  # the mode is the thread's: Python's floats are flushed too
    assert not flushed() and 5e-324 > 0.0
    with pytest.raises(RuntimeError), common.denormals_flushed():
        raise RuntimeError
    assert not flushed()


def test_a_run_flushes_its_optimizer_steps_and_nothing_else(algo, monkeypatch, tmp_path):
    """Every optimizer step of a run is flushed (common.Step enters the mode); the environment,
    evaluation and Python around them, and the process after the run, are not."""
    minimize, modes = common.minimize, []

    def recording_minimize(*args, **kwargs):
        modes.append(flushed())
        return minimize(*args, **kwargs)

    monkeypatch.setattr(common, "minimize", recording_minimize)
    simulate, env_modes = MujocoEnv.do_simulation, []  # every MuJoCo environment's physics step

    def recording_simulation(self, *args, **kwargs):
        env_modes.append(flushed())
        return simulate(self, *args, **kwargs)

    monkeypatch.setattr(MujocoEnv, "do_simulation", recording_simulation)
    monkeypatch.chdir(tmp_path)
    algo.train(algo.Args(**{**SMOKE, **SMOKE_OVERRIDES[algo.__name__], "total_timesteps": 600, "learning_starts": 500}))
    assert modes and all(modes)  # TD7 trains in bursts at episode ends: fewer than 100 by step 600
    assert env_modes and not any(env_modes)
    assert not flushed() and 5e-324 > 0.0


def test_flushing_denormals_moves_weights_by_less_than_the_bound(algo, monkeypatch):
    """Adam's first moment of a weight behind a dead ReLU decays through the denormal range (what
    slowed TD7 in long runs). Flushed to zero, a moment m moves its weight by lr * m / (sqrt(v) +
    eps) < lr * 1.2e-38 / eps less per update. Here every first moment starts denormal, with half
    of each tensor's entries: after 30 updates no parameter is further than 30 times that bound
    from gradual underflow's (most are bit for bit equal; a weight near zero shows the difference)."""
    results = []
    for flush in (False, True):
        with monkeypatch.context() as patch:
            if not flush:  # gradual underflow inside the steps too
                patch.setattr(common, "denormals_flushed", contextlib.nullcontext)
            agent, rb = make_agent(algo)
            train(agent, rb, 2, switch_at=0)  # creates Adam's moments
            moments = [s["exp_avg"] for opt in vars(agent).values() if isinstance(opt, torch.optim.Adam)
                       for s in opt.state.values()]  # fmt: skip
            for m in moments:
                m.copy_(torch.where(torch.rand_like(m) < 0.5, SMALLEST_DENORMAL * 1000, m))
            train(agent, rb, 30, switch_at=0)
            results.append(agent)
    bound = 30 * agent.args.learning_rate * torch.finfo(torch.float32).tiny / 1e-8  # Adam's eps: 1e-8
    assert_same_networks(algo, results[0], results[1], rtol=0.0, atol=bound)


# --- --bf16 ----------------------------------------------------------------------------------
@pytest.mark.parametrize("script", ["td3_sqt", "maxmin_sqt", "redq_sqt"])
def test_vectorized_linear_adds_its_bias_after_the_matmul_in_its_dtype(script):
    """Each member computes x @ W_i + b_i (the bias added after bmm, for --compile to fuse it into
    the activation); under --bf16's autocast the output stays bfloat16, as baddbmm's did, not
    promoted to float32 by the float32 bias."""
    module = importlib.import_module(script)
    torch.manual_seed(0)
    layer = module.VectorizedLinear(5, 4, 3)
    with torch.no_grad():
        layer.bias.normal_()  # MaxMin's and REDQ's start at zero
    x = torch.randn(7, 5)
    expected = torch.stack([x @ layer.weight[i] + layer.bias[i] for i in range(3)])
    torch.testing.assert_close(layer(x), expected, rtol=0.0, atol=1e-6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = layer(x)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), expected, rtol=0.02, atol=0.05)


def test_bf16_keeps_float32_where_it_matters(algo):
    """bfloat16 matmuls in the hidden layers (the loss moves: numerics change, on purpose), while
    weights, Adam states, output layers, targets and losses stay float32, close to float32's."""
    (fp32, rb32), (bf16, rb16) = make_agent(algo), make_agent(algo, bf16=True)
    m32, m16 = train(fp32, rb32, 20, switch_at=10), train(bf16, rb16, 20, switch_at=10)
    assert m16["losses/qf_loss"] != m32["losses/qf_loss"]
    assert m16["losses/qf_loss"] == pytest.approx(m32["losses/qf_loss"], rel=0.1)
    for name in NETWORKS[algo.__name__]:
        assert all(p.dtype == torch.float32 for p in getattr(bf16, name).state_dict().values()), name
    for opt in (v for v in vars(bf16).values() if isinstance(v, torch.optim.Adam)):
        assert all(s["exp_avg"].dtype == torch.float32 for s in opt.state.values())
    obs, actions, rewards, next_obs, dones = rb16.sample(16)[:5]
    with bf16.critic_update.autocast:  # as the critic step runs it
        outputs = bf16.critic_loss(obs, actions, rewards, next_obs, dones, 0.5)
    assert all(t.dtype == torch.float32 for t in outputs[:3])  # loss, Q values, then target or std[B]


@pytest.mark.parametrize("algo", ["td3_sqt", "td7_sqt"], indirect=True)
def test_bf16_runs_the_actors_output_layer_in_float32_on_bfloat16_hidden_activations(algo):
    """Under --bf16's autocast the actor's hidden layers run in bfloat16 and its output layer in float32 on
    them (an action needs more than bfloat16's 8 bits): the action is tanh of the float32 layer on those
    activations, to float32 round-off, not of the bfloat16 layer's output (off by up to 2^-8 of it)."""
    agent, rb = make_agent(algo, bf16=True)
    obs, actor = rb.sample(16)[0], agent.actor
    with agent.actor_update.autocast:  # as the actor step runs it
        if algo.__name__ == "td3_sqt":
            fc1, relu1, fc2, relu2, out_layer, _ = actor.net
            hidden, action = relu2(fc2(relu1(fc1(obs)))), actor(obs)
            scale, bias = actor.action_scale, actor.action_bias
        else:
            zs, out_layer = agent.fixed_encoder.zs(obs), actor.l3
            hidden = F.relu(actor.l2(F.relu(actor.l1(algo.avg_l1_norm(actor.l0(obs)), zs))))
            action, scale, bias = actor(obs, zs), 1.0, 0.0
    assert hidden.dtype == torch.bfloat16 and action.dtype == torch.float32
    expected = torch.tanh(F.linear(hidden.float(), out_layer.weight, out_layer.bias)) * scale + bias
    torch.testing.assert_close(action, expected, rtol=0, atol=1e-6)
