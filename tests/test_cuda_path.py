"""The GPU path, as far as a CPU can see it: what the speed flags need of the machine (a C compiler
and Python's headers for --compile, native bfloat16 for --bf16), --cuda-graphs' warning when
inductor replays no graph, --torch-deterministic's CUDA settings, TD7's priority writes with a
batch's duplicate indices, and the checkpoint's CUDA random state: the training device's only.
(tests/test_device_check.py runs the device check on a GPU, when there is one.)"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import ROOT, SCRIPTS, assert_cli_error

import common

# What torch.cpu.get_capabilities() says (cpuinfo's flags; absent ones are another architecture's).
X86 = {"architecture": "x86_64", "sse2": True, "avx2": True, "avx512_f": False, "avx512_bf16": False, "amx_bf16": False}
XEON = {**X86, "avx512_f": True, "avx512_bf16": True, "amx_bf16": True, "amx_tile": True}
EPYC = X86
ARM = {"architecture": "arm64", "neon": True, "sve": True, "bf16": False, "i8mm": False}
ARM_BF16 = {**ARM, "bf16": True, "i8mm": True}


@pytest.mark.parametrize(
    ("cpu", "missing"),
    [
        (XEON, None),
        ({**X86, "avx512_bf16": True}, None),
        ({**X86, "amx_bf16": True}, None),
        (EPYC, "neither AMX (amx_bf16) nor AVX512-BF16 (avx512_bf16)"),
        ({**X86, "avx2": False}, "neither AMX (amx_bf16) nor AVX512-BF16 (avx512_bf16)"),  # x86 by SSE2, not AVX2
        (ARM_BF16, None),
        (ARM, "no BF16 extension (bf16)"),
        ({"architecture": "ppc64le"}, None),  # another architecture: no refusal
    ],
)
def test_native_bfloat16_is_read_off_the_cpu_flags(cpu, missing, monkeypatch):
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: cpu)
    assert common.cpu_bf16_missing() == missing


def test_bf16_on_a_cpu_without_native_bfloat16_is_the_one_line_error(in_tmp, capsys, monkeypatch):
    monkeypatch.setattr(common, "cpu_bf16_missing", lambda: "neither AMX (amx_bf16) nor AVX512-BF16 (avx512_bf16)")
    for name in SCRIPTS:
        expected = (
            "--bf16 on this CPU would be slower than float32: it has no native bfloat16 matmuls (neither "
            "AMX (amx_bf16) nor AVX512-BF16 (avx512_bf16)); SQT_FORCE_BF16=1 runs it anyway"
        )
        assert_cli_error(importlib.import_module(name).main, ["--bf16", "--no-cuda"], capsys, expected)
    monkeypatch.setenv(common.FORCE_BF16, "1")
    common.check_speed_flags(False, True, False, False)  # forced: no error
    monkeypatch.setattr(common, "cpu_bf16_missing", lambda: None)
    monkeypatch.delenv(common.FORCE_BF16)
    common.check_speed_flags(False, True, False, False)  # a CPU with AMX


def test_bf16_on_a_gpu_without_bfloat16_is_the_one_line_error_and_on_one_with_it_runs(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda: "Tesla V100-SXM2-16GB")
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    with pytest.raises(common.ConfigError) as err:
        common.check_speed_flags(False, True, False, True)
    assert str(err.value) == "--bf16: this GPU (Tesla V100-SXM2-16GB) has no bfloat16 support"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: True)
    monkeypatch.setattr(common, "cpu_bf16_missing", lambda: "no BF16 extension (bf16)")  # the host CPU's: not asked
    common.check_speed_flags(False, True, False, True)


def test_compile_on_a_gpu_needs_a_c_compiler_and_python_s_headers(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(common.shutil, "which", lambda name: None)
    monkeypatch.delenv("CC", raising=False)
    with pytest.raises(common.ConfigError, match="^--compile: no C compiler for Triton: cc, gcc, clang not found"):
        common.check_speed_flags(True, False, False, True)
    monkeypatch.setattr(common.shutil, "which", lambda name: f"/usr/bin/{name}")
    common.check_speed_flags(True, False, False, True)
    monkeypatch.setattr(common.sysconfig, "get_paths", lambda: {"include": str(tmp_path)})
    with pytest.raises(common.ConfigError, match=r"^--compile: no Python headers: .*Python\.h not found"):
        common.check_speed_flags(True, False, False, True)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(common.ConfigError, match="^--compile: no Python headers"):  # inductor's C++ too
        common.check_speed_flags(True, False, False, False)


SKIPS_GRAPHS = """
import numpy as np, torch, td3_sqt
args = td3_sqt.Args(batch_size=16, compile=True, cuda_graphs=True)
agent = td3_sqt.TD3(10, 2, -np.ones(2), np.ones(2), args, torch.device("cpu"))
rb = td3_sqt.ReplayBuffer(10, 2, 64, torch.device("cpu"))
rng = np.random.default_rng(0)
for _ in range(64):
    rb.add(rng.normal(size=10), rng.uniform(-1, 1, 2), 1.0, rng.normal(size=10), False)
for _ in range(4):
    agent.update(rb.sample(16), 0.1)
"""


@pytest.mark.slow
def test_cuda_graphs_that_inductor_skips_are_said_with_the_reason():
    """On a CPU inductor skips every CUDA graph: torch's own log (on by default) says so, with the reason, so
    --cuda-graphs never does nothing without a word. In a subprocess: what a user sees on stderr."""
    done = subprocess.run([sys.executable, "-c", SKIPS_GRAPHS], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "skipping cudagraphs due to " in done.stderr, done.stderr[-3000:]


def test_torch_deterministic_on_cuda_sets_what_it_says(monkeypatch):
    calls = []
    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG", raising=False)
    record = lambda mode, warn_only=False: calls.append((mode, warn_only))  # noqa: E731
    monkeypatch.setattr(torch, "use_deterministic_algorithms", record)
    with torch._inductor.config.patch(deterministic=False):  # (inductor's config is restored after)
        common.deterministic_cuda()
        assert torch._inductor.config.deterministic is True
    assert os.environ["CUBLAS_WORKSPACE_CONFIG"] == ":4096:8"
    assert calls == [(True, True)]


def test_td7_priority_writes_take_each_index_s_last_value():
    """A batch can hold an index twice: every duplicate writes its last occurrence's priority (what a
    CPU's sequential write gives; on CUDA the winner of two writes is unspecified), and the sums follow."""
    td7_sqt = importlib.import_module("td7_sqt")
    tree = td7_sqt.SumTree(20, torch.device("cpu"), branching=4)
    tree.update(torch.tensor([3, 1, 3, 5, 1, 17]), torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))
    expected = torch.zeros(len(tree.leaves))
    expected[[1, 3, 5, 17]] = torch.tensor([5.0, 3.0, 4.0, 6.0])
    assert torch.equal(tree.leaves, expected)
    for upper, lower in zip(tree.levels[:-1], tree.levels[1:], strict=True):
        assert torch.equal(upper, lower.view(-1, 4).sum(1))


def test_the_checkpoint_keeps_the_training_device_s_cuda_random_state(monkeypatch):
    """Saved on one GPU, restored on that device, also where fewer GPUs are visible."""
    states = {0: torch.tensor([0], dtype=torch.uint8), 1: torch.tensor([1], dtype=torch.uint8)}
    restored = []
    monkeypatch.setattr(torch.cuda, "get_rng_state", lambda device: states[device.index or 0])
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda state, device: restored.append((int(state), str(device))))
    saved = common.rng_state({}, torch.device("cuda:1"))
    assert [int(s) for s in saved["cuda"]] == [1]
    common.set_rng_state(saved, {}, torch.device("cuda"))  # resumed with one GPU visible
    common.set_rng_state(saved, {}, torch.device("cuda:1"))
    assert restored == [(1, "cuda"), (1, "cuda:1")]
    assert common.rng_state({}, torch.device("cpu"))["cuda"] == []


def test_the_suite_runs_on_the_cpu():
    """conftest hides any GPU from the suite (tests/test_device_check.py runs its checks in subprocesses that
    see it)."""
    assert os.environ.get("CUDA_VISIBLE_DEVICES") == ""
    assert common.pick_device(True) == torch.device("cpu")


# --- one host sync per environment step -----------------------------------------------------------
class HostReads(torch.utils._python_dispatch.TorchDispatchMode):
    """Counts the ops that read a tensor's value back to the host (.item(), float(t), bool(t))."""

    def __init__(self):
        super().__init__()
        self.reads = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten._local_scalar_dense.default:
            self.reads.append(func)
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("name", SCRIPTS)
def test_an_update_reads_nothing_back_to_the_host(name):
    module = importlib.import_module(name)
    cpu, rng = torch.device("cpu"), np.random.default_rng(0)
    args = module.Args(batch_size=16, num_q=4, utd_ratio=2) if name == "redq_sqt" else module.Args(batch_size=16)
    if name == "td7_sqt":
        args = module.Args(batch_size=16, hidden_dim=16, zs_dim=8, target_update_rate=2)
    rb = (module.LAPBuffer if name == "td7_sqt" else module.ReplayBuffer)(5, 2, 100, cpu)
    for _ in range(100):
        rb.add(rng.normal(size=5), rng.uniform(-1, 1, 2), rng.normal(), rng.normal(size=5), rng.random() < 0.1)
    low, high = -np.ones(2), np.ones(2)
    if name == "td7_sqt":
        agent = module.TD7(5, 2, low, high, rb, args, cpu)
    elif name == "td3_sqt":
        agent = module.TD3(5, 2, low, high, args, cpu)
    else:
        agent = getattr(module, module.ALGORITHM)(5, 2, low, high, args, cpu, -1.0)
    rows = args.batch_size * (args.utd_ratio or 1 if name == "redq_sqt" else getattr(args, "utd_ratio", 1))
    with HostReads() as mode:
        for alpha in (0.0, 0.3, 0.3, 0.0):  # every step kind: actor steps, TD7's copies, an alpha change
            agent.update(rb.sample(rows), alpha)
    assert mode.reads == []


def test_on_cuda_a_copy_to_the_device_is_float32_through_pinned_memory_and_not_waited_for(monkeypatch):
    calls = []
    monkeypatch.setattr(torch.Tensor, "pin_memory", lambda self: calls.append(("pin", self.dtype)) or self)
    monkeypatch.setattr(torch.Tensor, "to", lambda self, device, non_blocking=False: calls.append(
        ("to", str(device), non_blocking)) or self)  # fmt: skip
    x = common.HostTransfers("cuda").to_device(np.array([1.0, 2.5]))  # an environment's float64
    assert calls == [("pin", torch.float32), ("to", "cuda", True)] and x.tolist() == [1.0, 2.5]
    x = common.HostTransfers("cpu").to_device(np.array([1.0, 2.5]))
    assert len(calls) == 2 and x.dtype == torch.float32  # on the CPU: no copy


@pytest.mark.parametrize("name", SCRIPTS)
def test_an_environment_step_moves_data_once_each_way(name, in_tmp, monkeypatch):
    """The budget per environment step of a training run: no host read at all, at most two copies to
    the device (the observation for the policy, the transition into the buffer) and one back (the
    action), each through common.HostTransfers (on CUDA: pinned, only the action waited for). Steps
    with an evaluation or a log line (every 1,000) are outside the count."""
    module = importlib.import_module(name)
    counts = {"to_device": 0, "to_host": 0}
    for method in counts:
        original = getattr(common.HostTransfers, method)

        def counted(self, x, method=method, original=original):
            counts[method] += 1
            return original(self, x)

        monkeypatch.setattr(common.HostTransfers, method, counted)
    small = dict(total_timesteps=400, learning_starts=100, eval_freq=10_000, eval_episodes=1, checkpoint_freq=0,
                 batch_size=16, alpha=0.3, t_switch=200)  # fmt: skip
    small |= {"td7_sqt": dict(hidden_dim=16, zs_dim=8), "redq_sqt": dict(num_q=3, utd_ratio=2)}.get(name, {})
    mode = HostReads()
    # Left out: the evaluations (the first and the last here), the log (at the last step here), the
    # divergence guard's reads (at evaluations and log steps) and the result's metrics, read once at the end.
    run, guard = common.Run, common.DivergenceGuard
    for owner, method in ((run, "evaluate"), (run, "log"), (run, "result"), (guard, "check")):
        original = getattr(owner, method)

        def outside(*args, original=original, **kwargs):
            with torch.utils._python_dispatch._disable_current_modes():
                before = dict(counts)
                out = original(*args, **kwargs)
                counts.update(before)
                return out

        monkeypatch.setattr(owner, method, outside)
    with mode:
        module.train(module.Args(**small))
    assert mode.reads == []
    assert counts["to_host"] <= 400 and counts["to_device"] <= 2 * 400
    assert counts["to_host"] >= 300 - 50  # the policy acted from step 100 (TD7 from its first episode's end)


def test_a_gpu_checkpoint_s_cuda_stream_is_not_set_on_a_cpu(monkeypatch):
    """A run checkpointed on CUDA (its `cuda` stream saved) resumed on a CPU: no CUDA stream is set, the others are."""
    calls = []
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda *args: calls.append(args))
    state = common.rng_state({}, torch.device("cpu"))
    state["cuda"] = [torch.zeros(16, dtype=torch.uint8)]
    common.set_rng_state(state, {}, torch.device("cpu"))
    assert calls == []
    common.set_rng_state(state, {}, torch.device("cuda"))  # on CUDA it is set (the stand-in records it)
    assert len(calls) == 1 and calls[0][1] == torch.device("cuda")
