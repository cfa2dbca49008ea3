"""benchmarks/: bad input and what this machine cannot run are one line on stderr and exit 2 before
anything is timed or written, as the scripts' own (no timing here)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))

import auto_alpha_cost  # noqa: E402
import bf16_parity  # noqa: E402
import checkpoint  # noqa: E402
import compile_update  # noqa: E402
import denormals  # noqa: E402
import ensemble  # noqa: E402
import gpu_check  # noqa: E402
import profile_update  # noqa: E402
import run_state  # noqa: E402
import td7_update  # noqa: E402
import throughput  # noqa: E402

import common  # noqa: E402

NO_BF16 = "neither AMX (amx_bf16) nor AVX512-BF16 (avx512_bf16)"
BF16_REFUSED = (
    "--bf16 on this CPU would be slower than float32: it has no native bfloat16 matmuls (neither AMX (amx_bf16) "
    "nor AVX512-BF16 (avx512_bf16)); SQT_FORCE_BF16=1 runs it anyway"
)


@pytest.fixture
def no_native_bf16(monkeypatch):
    monkeypatch.setattr(common, "cpu_bf16_missing", lambda: NO_BF16)
    monkeypatch.delenv(common.FORCE_BF16, raising=False)


def assert_one_line(module, argv, monkeypatch, capsys, expected: str) -> None:
    monkeypatch.setattr(sys, "argv", [module.__file__, *argv])
    with pytest.raises(SystemExit) as exc:
        run_state.cli(module.main, module.Config)
    assert exc.value.code == 2
    assert capsys.readouterr().err == f"error: {expected}\n"


def test_bf16_parity_refuses_bf16_and_unknown_environments_before_any_run(
    no_native_bf16, tmp_path, monkeypatch, capsys
):
    out = tmp_path / "parity"
    assert_one_line(bf16_parity, ["--out", str(out)], monkeypatch, capsys, BF16_REFUSED)
    assert_one_line(bf16_parity, ["--envs", "Foo-v1", "--out", str(out)], monkeypatch, capsys,
                    "--envs Foo-v1: not in SETTINGS (Pendulum-v1, Hopper-v5)")  # fmt: skip
    assert not out.exists()


def test_compile_and_profile_update_refuse_bf16_as_the_scripts_do(no_native_bf16, monkeypatch, capsys):
    assert_one_line(compile_update, ["--bf16"], monkeypatch, capsys, BF16_REFUSED)
    assert_one_line(profile_update, ["--bf16"], monkeypatch, capsys, BF16_REFUSED)
    assert_one_line(compile_update, ["--rounds", "0"], monkeypatch, capsys,
                    "--rounds and --block-updates must be at least 1, got 0, 200")  # fmt: skip


def test_throughput_skips_the_bf16_variants_saying_why(no_native_bf16, monkeypatch, capsys):
    timed = []
    monkeypatch.setattr(throughput, "time_algo", lambda algo, start, cfg: timed.append(cfg.variants) or [])
    throughput.main(throughput.Config(scripts=["td3"], starts=["fresh"], variants=["eager", "bf16", "compile"]))
    assert timed == [["eager", "compile"]]
    assert capsys.readouterr().out.splitlines()[0] == f"bf16 variants skipped: {BF16_REFUSED}"
    assert_one_line(throughput, ["--pairs", "0"], monkeypatch, capsys,
                    "--pairs must be at least 1 and --block-scale above 0, got 0, 1.0")  # fmt: skip


def test_a_missing_snapshot_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(run_state, "STATE_DIR", tmp_path)
    assert_one_line(denormals, ["--script", "td3"], monkeypatch, capsys,
                    f"no snapshots in {tmp_path / 'td3'}: benchmarks/run_state.py --script td3 makes them")  # fmt: skip
    assert_one_line(denormals, ["--script", "td3", "--snapshots", "a.pt"], monkeypatch, capsys,
                    f"a.pt not in {tmp_path / 'td3'}: benchmarks/run_state.py --script td3 makes them")  # fmt: skip
    assert_one_line(profile_update, ["--start", "state"], monkeypatch, capsys,
                    f"no snapshot {tmp_path / 'td3' / 'state_final.pt'}: benchmarks/run_state.py makes them "
                    "(--script, --out)")  # fmt: skip


def test_gpu_check_and_checkpoint_refuse_what_they_cannot_run(tmp_path, monkeypatch, capsys):
    assert_one_line(gpu_check, ["--jobs", "0"], monkeypatch, capsys,
                    "--jobs must be at least 1, --steps 9, --resume-steps 16; got 0, 3000, 1200")  # fmt: skip
    if not torch.cuda.is_available():  # with CUDA this check has work to do
        assert_one_line(gpu_check, ["--variants", "cuda_graphs", "--no-resume"], monkeypatch, capsys,
                        "nothing to check: --variants cuda_graphs needs CUDA, and --no-resume")  # fmt: skip
    missing = tmp_path / "missing"
    assert_one_line(checkpoint, ["--folder", str(missing)], monkeypatch, capsys, f"--folder {missing}: not a directory")


@pytest.mark.parametrize(
    ("module", "flag"),
    [(ensemble, "--reps"), (auto_alpha_cost, "--repeats"), (checkpoint, "--repeats"), (profile_update, "--steps"),
     (td7_update, "--block-updates"), (run_state, "--snapshot-every"), (denormals, "--rounds")],
)  # fmt: skip
def test_a_count_of_zero_is_one_line(module, flag, monkeypatch, capsys):
    assert_one_line(module, [flag, "0"], monkeypatch, capsys, f"{flag} must be at least 1, got 0")


def test_sweep_overhead_runs_as_a_script_and_refuses_zero_rounds_in_one_line():
    """In a fresh interpreter, as docs/sweeps.md runs it: tools/sweep.py imports its neighbour cli.py."""
    script = ROOT / "benchmarks" / "sweep_overhead.py"
    done = subprocess.run([sys.executable, str(script), "--rounds", "0"], capture_output=True, text=True)
    assert (done.returncode, done.stderr) == (2, "error: --rounds and --parallel must be at least 1, got 0, 2\n")
