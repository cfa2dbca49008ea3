"""What a new user sees: a header and a footer saying what a run does and did, the warning when SQT
never acts, the progress bar's rate and ETA from the training phase, `--help` with one default per
flag and no speed figures, and a bad number as one line. Checked on all four scripts where a
script can differ."""

from __future__ import annotations

import importlib
import io
import re

import pytest
from conftest import SCRIPTS, assert_cli_error

import common

TINY = dict(total_timesteps=300, learning_starts=100, eval_freq=150, eval_episodes=1, batch_size=32)
SMALL_NETS = {"td7_sqt": dict(hidden_dim=32, zs_dim=32), "redq_sqt": dict(num_q=3, utd_ratio=1)}


def run(name: str, capsys, **changes) -> tuple[str, str, dict]:
    module = importlib.import_module(name)
    capsys.readouterr()
    result = module.train(module.Args(**{**TINY, **SMALL_NETS.get(name, {}), **changes}))
    out, err = capsys.readouterr()
    return out, err, result


def test_header_and_footer_say_what_the_run_does_and_did(in_tmp, capsys):
    out, err, result = run("td3_sqt", capsys, alpha=0.5, t_switch=200, run_dir="run")
    run_dir = result["run_dir"]
    lines = out.splitlines()
    assert lines[0] == "TD3+SQT on Hopper-v5, 300 environment steps on cpu"
    assert lines[1] == "  alpha 0.5 (command line); t_switch 200 (command line)"
    assert lines[2] == "  SQT target: bootstrap (the authors' code: penalty inside gamma * (1 - done))"
    assert lines[3] == f"  outputs: {run_dir}"
    assert lines[-3] == "done: step 300 in " + lines[-3].split(" in ")[-1]
    ev = result["evaluations"][-1]
    returns = f"return {ev['return_mean']:.1f} +- {ev['return_std']:.1f}"
    assert lines[-2].startswith(f"  last evaluation (step 300): {returns}")
    if ev["q_estimate"] is not None:
        assert f", Q-bias {ev['q_estimate'] - ev['mc_return']:+.1f} (Q {ev['q_estimate']:.1f}" in lines[-2]
    assert lines[-1] == (f"  outputs in {run_dir}: evaluations.csv, config.json, TensorBoard events, checkpoint.pt "
                         f"(tensorboard --logdir {run_dir})")  # fmt: skip
    assert "warning" not in err and "TD3+SQT Hopper-v5" in err  # the bar's label says SQT is on
    # Resumed (an extension of the finished run): the header says so and from which step.
    td3_sqt = importlib.import_module("td3_sqt")
    td3_sqt.train(common.resume_args(td3_sqt.Args, run_dir, "td3_sqt.py", total_timesteps=450))
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "TD3+SQT on Hopper-v5, 450 environment steps on cpu"
    assert f"  resumed at step 300 from {run_dir / common.CHECKPOINT}" in out
    assert out[-3].startswith("done: step 450 in ")


def test_the_header_of_an_offline_run_and_of_the_base_algorithm(in_tmp, capsys, d4rl_hdf5):
    out, _, _ = run("td3_sqt", capsys, offline=True, dataset=str(d4rl_hdf5), alpha=0.0, total_timesteps=20,
                    eval_freq=20)  # fmt: skip
    lines = out.splitlines()
    assert lines[0].startswith(f"TD3+BC on D4RL HDF5 file {d4rl_hdf5} (")
    assert lines[0].endswith("transitions), evaluated on Hopper-v4, 20 gradient steps on cpu")
    assert lines[1].startswith("  alpha 0 (command line): the base algorithm; t_switch ")
    assert not any("SQT target" in line for line in lines)  # no form where SQT never acts
    assert "D4RL score" in lines[-2]


def test_td7_explains_its_repeated_evaluations(in_tmp, capsys):
    out, _, result = run("td7_sqt", capsys, alpha=0.5, t_switch=200)
    assert f"  {importlib.import_module('td7_sqt').CHECKPOINT_NOTE}" in out.splitlines()
    assert "paper Sec. 5" in out and "repeat the same values" in out


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_warning_when_sqt_never_acts(name, in_tmp, capsys):
    _, err, _ = run(name, capsys, total_timesteps=150, eval_freq=150)  # the paper's t_switch on Hopper: 500k or 100k
    (warning,) = [line for line in err.splitlines() if line.startswith("warning:")]
    assert re.fullmatch(r"warning: t_switch [\d,]+ \(paper .*\) is not before --total-timesteps 150: SQT never acts "
                        r"in this run \(give --t-switch to start it earlier\)", warning)  # fmt: skip
    for changes in (dict(alpha=0.0), dict(t_switch=149)):  # the base algorithm; SQT inside the run
        _, err, _ = run(name, capsys, total_timesteps=150, eval_freq=150, **changes)
        assert "warning" not in err


def test_the_bar_s_rate_and_eta_are_the_training_phase_s():
    """A stubbed clock: 200 random-action steps in 2 s (100 steps/s), then 100 training steps in 10
    s (10 steps/s). tqdm's own rate mixes the two; from training_from on the bar shows 10 steps/s
    and the 700 steps left take 70 s."""
    now = [0.0]
    bar = common.Progress(total=1000, file=io.StringIO(), mininterval=0, smoothing=0.3)
    bar._time = lambda: now[0]
    bar.start_t = bar.last_print_t = 0.0
    for _ in range(20):  # 200 steps at 100 steps/s
        now[0] += 0.1
        bar.update(10)
    bar.training_from(200)
    for _ in range(10):  # 100 steps at 10 steps/s
        now[0] += 1.0
        bar.update(10)
    assert bar.format_dict["rate"] == pytest.approx(10.0)
    assert "300/1000 [00:12<01:10, 10.00it/s]" in str(bar)
    bar.close()


@pytest.mark.parametrize("name", SCRIPTS)
def test_help_says_each_default_once_and_no_speed_figures(name, capsys):
    module = importlib.import_module(name)
    with pytest.raises(SystemExit):
        module.main(["--help"])
    text = capsys.readouterr().out
    flags = re.split(r"\n[│ ] ?(?=--[a-z])", text)[1:]  # a line that starts a flag: box or plain text
    assert len(flags) > 30
    for block in flags:
        words = " ".join(block.split())
        assert words.count("default") == 1 and "(default: " in words, words
    assert not re.search(r"\b\d+(\.\d+)?x\b", text)  # a figure like 1.3x lives in docs/speed.md


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_bad_number_is_one_line(name, in_tmp, capsys):
    main = importlib.import_module(name).main
    assert_cli_error(main, ["--alpha", "0.1x"], capsys, "--alpha takes a number, auto or None, got '0.1x'")
    assert_cli_error(main, ["--total-timesteps", "1e6"], capsys, "--total-timesteps takes an integer, got '1e6'")
    assert_cli_error(main, ["--gamma", "high"], capsys, "--gamma takes a number, got 'high'")


def test_a_missing_minari_dataset_says_how_to_get_it(in_tmp, capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    assert_cli_error(importlib.import_module("td3_sqt").main, ["--offline", "--dataset", "mujoco/hopper/medium-v0"],
                     capsys, "`minari download mujoco/hopper/medium-v0`")  # fmt: skip
