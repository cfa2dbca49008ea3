"""What a new user sees: a header and a footer saying what a run does and did, the warning when SQT
never acts, the progress bar's rate and ETA from the training phase and its compile note, `--help`
with one default per flag and no speed figures, and a bad number as one line. Checked on all four
scripts where a script can differ."""

from __future__ import annotations

import dataclasses
import importlib
import io
import json
import re
import sys
import types
import typing
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import SCRIPTS, assert_cli_error, read_scalars

import common
import td3_sqt

TINY = dict(total_timesteps=300, learning_starts=100, eval_freq=150, eval_episodes=1, batch_size=32)
SMALL_NETS = {"td7_sqt": dict(hidden_dim=32, zs_dim=32), "redq_sqt": dict(num_q=3, utd_ratio=1)}


def seconds(duration: str) -> float:
    """`12.3s`, `4m05s`, `3h12m` (the footer's durations) in seconds."""
    h, m, s = re.fullmatch(r"(?:(\d+)h)?(?:(\d+)m)?(?:([\d.]+)s)?", duration).groups()
    return 3600 * int(h or 0) + 60 * int(m or 0) + float(s or 0)


def run(name: str, capsys, **changes) -> tuple[str, str, dict]:
    module = importlib.import_module(name)
    capsys.readouterr()
    result = module.train(module.Args(**{**TINY, **SMALL_NETS.get(name, {}), **changes}))
    out, err = capsys.readouterr()
    return out, err, result


def test_header_and_footer_say_what_the_run_does_and_did(in_tmp, capsys):
    out, err, result = run("td3_sqt", capsys, alpha=0.5, t_switch=200, eval_episodes=2, run_dir="run")
    run_dir = result["run_dir"]
    lines = out.splitlines()
    assert lines[0] == "TD3+SQT on Hopper-v5, 300 environment steps on cpu"
    assert lines[1] == "  alpha 0.5 (command line); t_switch 200 (command line)"
    eager = f"200 critic updates, fewer than the {common.COMPILE_FROM_UPDATES:,} from which compiling pays"
    assert lines[2] == "  SQT target: bootstrap (the authors' code: penalty inside gamma * (1 - done))"
    assert lines[3] == f"  --compile: off ({eager})"
    assert lines[4] == f"  outputs: {run_dir}"
    assert lines[-4] == "done: TD3+SQT, step 300 in " + lines[-4].split(" in ")[-1]
    assert lines[-3] == "  SQT acted after step 200: alpha 0.5 at the last update"
    ev = result["evaluations"][-1]
    returns = f"return {ev['return_mean']:.1f} +- {ev['return_std']:.1f} (mean of 2 episodes)"
    if ev["q_estimate"] is None:  # no state with a nearly complete return: no Q-bias to say
        assert lines[-2] == f"  last evaluation (step 300): {returns}"
    else:
        bias = ev["q_estimate"] - ev["mc_return"]
        assert lines[-2] == (f"  last evaluation (step 300): {returns}, Q-bias {bias:+.1f} (Q {ev['q_estimate']:.1f} "
                             f"vs the discounted MC return {ev['mc_return']:.1f} over {ev['bias_states']:,} "
                             "states)")  # fmt: skip
    assert lines[-1] == (f"  outputs in {run_dir}: evaluations.csv, config.json, TensorBoard events, checkpoint.pt "
                         f"(tensorboard --logdir {run_dir})")  # fmt: skip
    assert "warning" not in err and "TD3+SQT Hopper-v5" in err  # the bar's label says SQT is on
    # Resumed (an extension of the finished run): the header says so and from which step.
    td3_sqt = importlib.import_module("td3_sqt")
    td3_sqt.train(common.resume_args(td3_sqt.Args, run_dir, "td3_sqt.py", total_timesteps=450))
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "TD3+SQT on Hopper-v5, 450 environment steps on cpu"
    assert f"  resumed at step 300 from {run_dir / common.CHECKPOINT}" in out
    assert "  --compile: off (as the run started)" in out
    # The whole run's time, then this process's: of the 150 steps from the checkpoint on.
    done = r"done: TD3\+SQT, step 450 in (\S+) over the whole run; this process ran (\S+), from step 300"
    whole, this = re.fullmatch(done, out[-4]).groups()
    assert seconds(whole) > seconds(this) > 0  # the whole run's holds the first process's too
    # Shorter than LOG_EVERY: the losses are logged at the last step, each part's (the resume's too).
    logged = read_scalars(run_dir)["losses/qf_loss"]
    assert sorted(logged) == [300, 450] and logged[300] == pytest.approx(result["metrics"]["losses/qf_loss"])


def test_a_resumed_run_s_header_gives_the_sources_it_started_with(in_tmp, capsys):
    """--resume hands the run its resolved alpha and t_switch as if typed; the header still names the
    paper as their source, as config.json does, in a resume from Python and from the command line."""
    td3_sqt = importlib.import_module("td3_sqt")
    out, err, result = run("td3_sqt", capsys, total_timesteps=200, run_dir="run")  # the paper's alpha, t_switch
    sqt_line = "  alpha 0.01 (paper Table 6 (TD3, Hopper)); t_switch 500,000 (paper Table 5 (TD3, Hopper))"
    assert out.splitlines()[1] == sqt_line
    sources = json.loads((result["run_dir"] / "config.json").read_text())["sources"]
    assert (sources["alpha"], sources["t_switch"]) == ("paper Table 6 (TD3, Hopper)", "paper Table 5 (TD3, Hopper)")
    td3_sqt.train(common.resume_args(td3_sqt.Args, result["run_dir"], "td3_sqt.py", total_timesteps=250))
    out, err = capsys.readouterr()
    assert out.splitlines()[1] == sqt_line and "t_switch 500,000 (paper Table 5 (TD3, Hopper)) is not before" in err
    td3_sqt.main(["--resume", str(result["run_dir"]), "--total-timesteps", "300"])
    out, err = capsys.readouterr()
    assert out.splitlines()[1] == sqt_line and "resumed at step 250" in out
    config = json.loads((result["run_dir"] / "config.json").read_text())
    assert config["sources"] == sources and config["args"]["total_timesteps"] == 300


def test_the_header_of_an_offline_run_and_of_the_base_algorithm(in_tmp, capsys, d4rl_hdf5):
    out, err, _ = run("td3_sqt", capsys, offline=True, dataset=str(d4rl_hdf5), alpha=0.0, total_timesteps=20,
                      eval_freq=20)  # fmt: skip
    lines = out.splitlines()
    assert lines[0].startswith(f"TD3+BC on D4RL HDF5 file {d4rl_hdf5} (")
    assert lines[0].endswith("transitions), evaluated on Hopper-v4, 20 gradient steps on cpu")
    assert lines[1] == "  alpha 0 (command line): the base algorithm"  # no t_switch: nothing switches
    assert not any("SQT target" in line for line in lines)  # no form where SQT never acts
    assert "D4RL score" in lines[-2]
    assert "TD3+BC Hopper-v4" in err  # the progress bar names it as the header does
    out, err, result = run("td3_sqt", capsys, offline=True, dataset=str(d4rl_hdf5), t_switch=10, total_timesteps=20,
                           eval_freq=20)  # fmt: skip
    assert out.startswith("TD3+BC+SQT on D4RL HDF5 file") and "TD3+BC+SQT Hopper-v4" in err
    # Offline as online: once SQT acts, the bar shows its alpha (paper Table 6's 0.01), and so does the footer.
    assert ", alpha 0.01]" in err and "  SQT acted after step 10: alpha 0.01 at the last update" in out.splitlines()
    config = json.loads((result["run_dir"] / "config.json").read_text())
    assert config["algorithm"] == "TD3+BC+SQT"


def test_td7_explains_its_repeated_evaluations(in_tmp, capsys):
    out, _, result = run("td7_sqt", capsys, alpha=0.5, t_switch=200)
    assert f"  {importlib.import_module('td7_sqt').CHECKPOINT_NOTE}" in out.splitlines()
    assert "TD7 paper, Sec. 5" in out and "repeat the same returns" in out


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_warning_when_sqt_never_acts(name, in_tmp, capsys):
    out, err, result = run(name, capsys, total_timesteps=150, eval_freq=150)  # the paper's t_switch: 500k or 100k
    algorithm, t_switch = importlib.import_module(name).ALGORITHM, result["t_switch"]
    label = f"{algorithm} (SQT never acts: t_switch {t_switch:,} ≥ 150 steps)"  # header, bar and footer
    lines = out.splitlines()
    assert lines[0] == f"{label} on Hopper-v5, 150 environment steps on cpu" and f"{label} Hopper-v5:" in err
    assert [line for line in lines if line.startswith("done: ")][0].startswith(f"done: {label}, step 150 in ")
    config = json.loads((result["run_dir"] / "config.json").read_text())
    assert config["algorithm"] == f"{algorithm}+SQT"  # config.json keeps its name: the report reads it as before
    (warning,) = [line for line in err.splitlines() if line.startswith("warning:")]
    assert re.fullmatch(r"warning: t_switch [\d,]+ \(paper .*\) is not before --total-timesteps 150: SQT never acts "
                        r"in this run \(a smaller --t-switch starts it\)", warning)  # fmt: skip
    for changes in (dict(alpha=0.0), dict(t_switch=149)):  # the base algorithm; SQT inside the run
        _, err, _ = run(name, capsys, total_timesteps=150, eval_freq=150, **changes)
        assert "warning" not in err


def stubbed_bar() -> tuple[common.Progress, list[float]]:
    """A bar of 1,000 steps on a clock the test moves: `now[0] += seconds`."""
    now = [0.0]
    bar = common.Progress(0, "TD3+SQT Hopper-v5", 1000, file=io.StringIO(), mininterval=0)
    bar._time = lambda: now[0]
    bar.start_t = bar.last_print_t = 0.0
    return bar, now


def test_the_bar_shows_no_eta_until_training_steps_are_timed():
    """200 random-action steps in 2 s, then a first training step that compiles for 30 s: no rate and
    no ETA, which those would make up. From that step's end on, 96 training steps of 0.125 s: 8 steps/s,
    and the 703 steps left take 87.9 s."""
    bar, now = stubbed_bar()
    for _ in range(20):  # 200 steps at 100 steps/s
        now[0] += 0.1
        bar.update(10)
    assert str(bar).endswith("200/1000 [00:02]")
    now[0] += 30.0
    bar.update(1)
    bar.step_trained(201)
    assert str(bar).endswith("201/1000 [00:32]")  # one end of a training step: nothing timed yet
    for step in range(202, 298):
        now[0] += 0.125
        bar.update(1)
        bar.step_trained(step)
    assert bar.format_dict["rate"] == 8.0
    assert str(bar).endswith("297/1000 [00:44<01:27,  8.00it/s]")
    bar.close()


def test_the_bar_times_td7_s_bursts_whole():
    """TD7 trains in bursts at episodes' ends: the rate is from one burst's end to the latest's, so a
    cycle of 100 fast steps (1 s) and a 100-update burst (9 s) is 10 steps/s, and the steps between two
    bursts, which run at 100 steps/s, do not make it up: the rate stays, the ETA counts down with the steps."""
    bar, now = stubbed_bar()
    now[0] += 5.0
    bar.update(200)
    bar.step_trained(200)  # the first burst's end
    now[0] += 1.0
    bar.update(100)
    assert str(bar).endswith("300/1000 [00:06]")  # a burst is due: 100 steps/s would mislead
    now[0] += 9.0
    bar.step_trained(300)  # the second burst's end: a whole cycle is timed
    now[0] += 1.0
    bar.update(100)
    assert str(bar).endswith("400/1000 [00:16<01:00, 10.00it/s]")
    now[0] += 9.0
    bar.step_trained(400)
    assert bar.format_dict["rate"] == 10.0 and str(bar).endswith("400/1000 [00:25<01:00, 10.00it/s]")
    now[0] += 0.5
    bar.update(50)  # steps between bursts: the rate of whole cycles stays
    assert str(bar).endswith("450/1000 [00:25<00:55, 10.00it/s]")
    bar.close()


def test_the_bar_shows_slow_training_steps_after_fast_random_ones():
    """2,000 random-action steps of 2^-10 s, then training steps of 0.5 s: the bar is redrawn every
    mininterval (1 s) at the step it has reached, 2 steps apart, where tqdm's adaptive miniters, learnt
    on the fast steps, would wait for ~800 more steps (a frozen bar as training starts)."""
    out, now = io.StringIO(), [0.0]
    bar = common.Progress(0, "TD3+SQT Hopper-v5", 5000, file=out, mininterval=1.0)
    bar._time = lambda: now[0]
    bar.start_t = bar.last_print_t = 0.0
    for _ in range(2000):
        now[0] += 2**-10  # exact in binary: the clock's readings are too
        bar.update(1)
    for _ in range(10):
        now[0] += 0.5
        bar.update(1)
    frames = [frame.split("|")[-1].split(" [")[0].strip() for frame in out.getvalue().split("\r") if "|" in frame]
    assert frames[-5:] == ["2001/5000", "2003/5000", "2005/5000", "2007/5000", "2009/5000"]
    bar.close()


def test_two_ends_of_training_steps_at_one_clock_reading_time_nothing():
    """A coarse clock can read the same at two ends of training steps: no rate (their steps over 0 s) until
    it has moved, then the rate from the first end: 2 steps in 0.5 s."""
    bar, now = stubbed_bar()
    now[0] += 2.0
    bar.update(200)
    bar.step_trained(200)
    bar.update(1)
    bar.step_trained(201)  # the same reading
    assert str(bar).endswith("201/1000 [00:02]")
    now[0] += 0.5
    bar.update(1)
    bar.step_trained(202)
    assert bar.format_dict["rate"] == 4.0
    bar.close()


def test_the_bar_redraws_each_second_on_a_terminal_else_each_30_seconds_and_follows_the_width(monkeypatch):
    """A bar on a terminal redraws at most once a second, one in a log file every 30 s (a line each time);
    at every step that time allows (miniters 1), as wide as the terminal is now; a caller's setting wins."""
    for tty, interval in ((True, 1.0), (False, 30.0)):
        monkeypatch.setattr(sys, "stderr", types.SimpleNamespace(isatty=lambda tty=tty: tty))
        bar = common.Progress(0, "TD3+SQT Hopper-v5", 1000, file=io.StringIO())
        assert (bar.mininterval, bar.miniters, callable(bar.dynamic_ncols)) == (interval, 1, True)
        bar.close()
    bar = common.Progress(0, "TD3+SQT Hopper-v5", 1000, file=io.StringIO(), mininterval=0, dynamic_ncols=False)
    assert (bar.mininterval, bar.dynamic_ncols) == (0, False)
    bar.close()


def test_the_bar_s_note_is_the_last_evaluation_sqt_s_alpha_once_it_acts_and_the_compile_note():
    run = object.__new__(common.Run)  # _postfix reads these three alone
    run.evaluations, run.trained_alpha, run.compiling = [], 0.0, False
    assert run._postfix() == ""
    run.evaluations = [{"return_mean": 12.34}, {"return_mean": -3.456}]
    assert run._postfix() == "eval -3.5"  # alpha 0: SQT does not act yet, nothing said of it
    run.trained_alpha, run.compiling = 0.012345, True
    assert run._postfix() == "eval -3.5, alpha 0.0123, compiling the update"


BOX_RUN = dict(env_id="sqt_test_envs:RecordingBox-v0", total_timesteps=20, learning_starts=8, eval_episodes=1,
               batch_size=4)  # fmt: skip


def compiled_as_eager(monkeypatch) -> None:
    """--compile's path (adam_step, the Steps' compiled calls) with each step run as eager: no compile's wait."""
    monkeypatch.setattr(common, "compile_toolchain_missing", lambda on_gpu: None)
    monkeypatch.setattr(common, "compile_step", lambda fn, cuda_graphs, device: fn)


def test_the_compile_note_stays_through_an_evaluation_until_every_compiled_step_returned(in_tmp, monkeypatch):
    """TD7 (--compile, compiled as eager: only the bar is looked at) on 5-step episodes, learning from step 8:
    the note comes at step 8, stays through the evaluation at step 10 (TD7 acts randomly until step 10 and
    first trains in a burst of 5 updates at the episode's end at step 15), and goes when each compiled step
    has returned once: at the burst's second update, the first with an actor step (every second one)."""
    import td7_sqt

    events = []

    class Recorded(common.Progress):
        def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
            events.append(s)
            super().set_postfix_str(s, refresh)

    observe = common.Run.observe

    def update_marked(run, metrics):
        events.append("update")
        observe(run, metrics)

    monkeypatch.setattr(common, "Progress", Recorded)
    monkeypatch.setattr(common.Run, "observe", update_marked)
    compiled_as_eager(monkeypatch)
    td7_sqt.train(td7_sqt.Args(**BOX_RUN, eval_freq=10, hidden_dim=32, zs_dim=32, compile=True))
    note = "eval 0.0, compiling the update"
    assert events == ["", "eval 0.0", note, note, "update", "update", "eval 0.0", *["update"] * 8, "eval 0.0"]


def test_the_bar_s_clock_starts_once_every_compiled_step_has_returned(in_tmp, monkeypatch):
    """TD3 under --compile learning from step 8: its critic's step first runs at step 8, its actor's at step 9
    (every second update), so the bar's clock starts at the end of step 9 and neither compile is timed."""
    import td3_sqt

    bars = []

    class Kept(common.Progress):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            bars.append(self)

    monkeypatch.setattr(common, "Progress", Kept)
    compiled_as_eager(monkeypatch)
    td3_sqt.train(td3_sqt.Args(**BOX_RUN, eval_freq=20, compile=True))
    assert [steps for steps, _ in bars[0].trained] == [10, 20]
    td3_sqt.train(td3_sqt.Args(**BOX_RUN, eval_freq=20, compile=False))  # eager: from the first step that trained
    assert [steps for steps, _ in bars[1].trained] == [9, 20]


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


def help_text(name: str, capsys, monkeypatch, columns: int = 120) -> str:
    monkeypatch.setenv("COLUMNS", str(columns))  # tyro wraps to the terminal's width, read from here
    with pytest.raises(SystemExit):
        importlib.import_module(name).main(["--help"])
    return capsys.readouterr().out


def plain(text: str) -> str:
    """tyro's help without box drawing (what it prints where stdout's encoding is not "utf-8", as in
    pytest's capture): a box is ` title`, a line of dashes, and its lines indented by two spaces."""
    text = re.sub(r"^╭─ (.*?) ─+╮$", r" \1\n ---", text, flags=re.M)
    text = re.sub(r"^│ (.*) │$", r"  \1", text, flags=re.M)
    return re.sub(r"^╰─+╯$", "", text, flags=re.M)


@pytest.mark.parametrize("name", SCRIPTS)
def test_help_lists_the_basic_flags_first_and_every_flag_once(name, capsys, monkeypatch):
    """tyro's own flat --help, in Args' field order: RunArgs declares the basic flags first."""
    module = importlib.import_module(name)
    listed = re.findall(r"^  (--?[a-z][a-z0-9-]*)", plain(help_text(name, capsys, monkeypatch)), flags=re.M)
    basic = ["--env-id", "--total-timesteps", "--seed", "--alpha", "--t-switch", "--offline", "--dataset"]
    assert listed[:8] == ["-h", *basic]
    assert sorted(listed) == sorted(["-h", *(common.flag(f.name) for f in dataclasses.fields(module.Args))])


@pytest.mark.parametrize("name", SCRIPTS)
@pytest.mark.parametrize("columns", [80, 120])
def test_help_lines_break_only_at_the_width(name, columns, capsys, monkeypatch):
    """A help text goes on to the next line only where its next word does not fit: no break inside a
    sentence that the source's line breaks would put there."""
    inner = [line[2:] for line in plain(help_text(name, capsys, monkeypatch, columns)).splitlines()
             if line.startswith("  ") and not set(line) <= {" ", "-"}]  # fmt: skip
    width = max(len(line) for line in inner)
    assert width in (columns - 4, columns - 2)  # the box's inside (plain text: 2 more)
    checked = 0
    for line, following in zip(inner[:-1], inner[1:], strict=True):
        invocation_only = line.startswith("--") and "  " not in line.rstrip()
        if not following.startswith("   ") or invocation_only or not line.strip():
            continue  # the next line starts a flag, or this one is a flag whose help starts below
        checked += 1
        assert len(line.rstrip()) + 1 + len(following.split()[0]) > width, (line, following)
    assert checked > 10


# Every flag name before --help had boxes (the old single box's list): all still accepted.
RUN_FLAGS = ("exp_name seed torch_deterministic cuda torch_threads compile bf16 cuda_graphs track wandb_project_name "
             "wandb_entity capture_video save_model run_dir checkpoint_freq resume eval_freq eval_episodes auto_step "
             "auto_floor auto_max auto_interval auto_window auto_min_states")  # fmt: skip
SCRIPT_FLAGS = {
    "td3_sqt": "env_id total_timesteps learning_rate buffer_size gamma tau batch_size learning_starts "
               "exploration_noise policy_noise noise_clip policy_frequency alpha t_switch alpha_ramp_steps offline "
               "dataset bc_alpha normalize_states",
    "td7_sqt": "env_id total_timesteps learning_rate buffer_size gamma batch_size learning_starts exploration_noise "
               "policy_noise noise_clip policy_frequency target_update_rate lap_alpha min_priority zs_dim hidden_dim "
               "use_checkpoints max_eps_when_checkpointing steps_before_checkpointing reset_weight alpha t_switch "
               "alpha_ramp_steps offline dataset bc_alpha normalize_states",
    "maxmin_sqt": "env_id total_timesteps learning_rate buffer_size gamma tau batch_size learning_starts num_q "
                  "utd_ratio ent_coef target_entropy alpha t_switch alpha_ramp_steps offline dataset bc_alpha "
                  "normalize_states",
    "redq_sqt": "env_id total_timesteps learning_rate buffer_size gamma tau batch_size learning_starts num_q num_min "
                "utd_ratio ent_coef target_entropy alpha t_switch alpha_ramp_steps offline dataset bc_alpha "
                "normalize_states",
}  # fmt: skip


@pytest.mark.parametrize("name", SCRIPTS)
def test_every_flag_name_is_still_accepted(name):
    args_cls = importlib.import_module(name).Args
    hints, default = typing.get_type_hints(args_cls), args_cls()
    argv, expected = [], {}
    for field in (RUN_FLAGS + " " + SCRIPT_FLAGS[name]).split():
        kinds = (set(typing.get_args(hints[field])) or {hints[field]}) - {type(None)}  # --compile: bool | None
        before = getattr(default, field)
        if kinds == {bool}:  # --x / --no-x
            argv.append(common.flag(field) if not before else "--no-" + common.flag(field)[2:])
            expected[field] = not before
        else:
            value = 7 if int in kinds else 0.25 if float in kinds else "given"
            argv += [common.flag(field), str(value)]
            expected[field] = value
    args = common.parse_args(args_cls, argv, default)
    assert type(args) is args_cls
    assert {field: getattr(args, field) for field in expected} == expected
    assert common.parse_args(args_cls, ["--total_timesteps=9", "--alpha", "auto"], default).total_timesteps == 9


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_bad_number_is_one_line(name, in_tmp, capsys):
    main = importlib.import_module(name).main
    assert_cli_error(main, ["--alpha", "0.1x"], capsys, "--alpha takes a number, auto or None, got '0.1x'")
    expected = "--total-timesteps takes an integer, got '1e6' (write 1000000)"
    assert_cli_error(main, ["--total-timesteps", "1e6"], capsys, expected)
    assert_cli_error(main, ["--gamma", "high"], capsys, "--gamma takes a number, got 'high'")
    # tyro takes a repeated flag's last value and `--a_b` as `--a-b`: each spelling and value is checked
    assert_cli_error(main, ["--seed", "1", "--seed=x"], capsys, "--seed takes an integer, got 'x'")
    assert_cli_error(main, ["--total_timesteps", "1e6"], capsys, "--total-timesteps takes an integer, got '1e6'")


def test_a_word_that_is_none_of_a_flag_s_words_or_a_fraction_for_an_integer_is_one_line(in_tmp, capsys):
    """`--sqt-form foo` (tyro's box before), and `--total-timesteps 1.5` with no `write` hint (only 1e6 is whole)."""
    td3_sqt = importlib.import_module("td3_sqt")
    for argv, said in (
        (["--sqt-form", "foo"], "error: --sqt-form takes bootstrap or eq11, got 'foo'"),
        (["--total-timesteps", "1.5"], "error: --total-timesteps takes an integer, got '1.5'"),
    ):
        with pytest.raises(SystemExit) as exc:
            td3_sqt.main(argv)
        assert (exc.value.code, capsys.readouterr().err) == (2, said + "\n")


def test_none_is_a_value_of_the_flags_that_take_it(in_tmp, capsys):
    """`--alpha None`, `--t-switch None`: the paper's value (a driver's command line resets a flag so); a flag
    without None among its values still refuses it in one line."""
    td3_sqt = importlib.import_module("td3_sqt")
    argv = ["--alpha", "None", "--t-switch", "None"]
    common.check_numbers(td3_sqt.Args, argv)
    args = common.parse_args(td3_sqt.Args, argv, td3_sqt.Args(alpha=0.5, t_switch=10))
    assert (args.alpha, args.t_switch) == (None, None)
    expected = "--total-timesteps takes an integer, got 'None'"
    assert_cli_error(td3_sqt.main, ["--total-timesteps", "None"], capsys, expected)


@pytest.mark.parametrize("flag, module", [("--track", "wandb"), ("--capture-video", "moviepy")])
def test_a_flag_whose_package_is_missing_is_one_line(flag, module, in_tmp, capsys, monkeypatch):
    """W&B and moviepy are not in requirements.txt: without them the flag is refused before a run directory exists."""
    monkeypatch.setitem(sys.modules, module, None)  # what `import` then raises: ImportError
    expected = f"{flag} needs {module}: pip install {module}"
    assert_cli_error(importlib.import_module("td3_sqt").main, [flag], capsys, expected)


def test_capture_video_where_mujoco_cannot_render_is_one_line_before_the_run(in_tmp, capsys, monkeypatch):
    """A machine without a display (MUJOCO_GL unset) fails at the first frame, with GLFW's warnings first: that is
    found when the environments are made, one line with the way out, not a traceback at the step-0 evaluation."""
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

    def no_display(self):
        warnings.warn("X11: The DISPLAY environment variable is missing", UserWarning, stacklevel=1)
        raise RuntimeError("an OpenGL platform library has not been loaded into this process, this most likely ...")

    monkeypatch.setitem(sys.modules, "moviepy", types.ModuleType("moviepy"))
    monkeypatch.setattr(MujocoEnv, "render", no_display)
    expected = (
        "error: --capture-video: Hopper-v5 cannot render here (an OpenGL platform library has not been loaded into "
        "this process, this most likely ...); on a machine without a display set MUJOCO_GL=egl"
    )
    assert_cli_error(importlib.import_module("td3_sqt").main, ["--capture-video"], capsys, expected)


def test_capture_video_that_cannot_render_closes_the_env_and_shows_no_glfw_warning(monkeypatch):
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

    failed, closed, close = [], [], MujocoEnv.close

    def no_display(self):
        failed.append(self)
        warnings.warn("X11: The DISPLAY environment variable is missing", UserWarning, stacklevel=1)
        raise RuntimeError("no OpenGL")

    def recording_close(self):
        closed.append(self)
        close(self)

    monkeypatch.setattr(MujocoEnv, "render", no_display)
    monkeypatch.setattr(MujocoEnv, "close", recording_close)
    with warnings.catch_warnings(record=True) as caught, pytest.raises(common.ConfigError) as err:
        warnings.simplefilter("always")
        common.make_envs(importlib.import_module("td3_sqt").Args(capture_video=True))
    assert str(err.value).startswith("--capture-video: Hopper-v5 cannot render here (no OpenGL); ")
    assert len(failed) == 1 and any(env is failed[0] for env in closed)  # the env that failed is closed
    assert [str(w.message) for w in caught if "DISPLAY" in str(w.message)] == []


def test_the_footer_lists_the_videos_folder_when_there_is_one(tmp_path):
    (tmp_path / common.CHECKPOINT).write_bytes(b"")
    (tmp_path / "videos").mkdir()
    run = types.SimpleNamespace(
        args=types.SimpleNamespace(total_timesteps=300, eval_episodes=2),
        label="TD3",
        start_time=0.0,
        resumed=None,
        controller=None,
        trained_alpha=0.0,
        evaluations=[],
        run_dir=tmp_path,
        t_switch=0,
    )
    assert common.footer(run).splitlines()[-1] == (
        f"  outputs in {tmp_path}: evaluations.csv, config.json, TensorBoard events, checkpoint.pt, videos/ "
        f"(tensorboard --logdir {tmp_path})"
    )


def test_a_missing_minari_dataset_says_how_to_get_it(in_tmp, capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    assert_cli_error(importlib.import_module("td3_sqt").main, ["--offline", "--dataset", "mujoco/hopper/medium-v0"],
                     capsys, "`minari download mujoco/hopper/medium-v0`")  # fmt: skip


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_flag_typo_is_one_line_naming_the_flag_meant(name, in_tmp, capsys):
    main = importlib.import_module(name).main
    assert_cli_error(main, ["--total-timestep", "5"], capsys,
                     "error: unknown flag --total-timestep (did you mean --total-timesteps?)")  # fmt: skip
    assert_cli_error(main, ["--no-sucha-flag"], capsys, "error: unknown flag --no-sucha-flag")
    # A flag without its value, a word where a flag belongs: one line too, not tyro's box.
    assert_cli_error(main, ["--seed", "2", "--total-timesteps"], capsys, "error: --total-timesteps needs a value")
    assert_cli_error(main, ["--total-timesteps", "--seed", "2"], capsys, "error: --total-timesteps needs a value")
    expected = "error: unexpected argument 'Hopper-v5': the scripts take flags only (--help lists them)"
    assert_cli_error(main, ["Hopper-v5"], capsys, expected)
    assert_cli_error(main, ["--alpha", "0.1", "0.2"], capsys, "error: unexpected argument '0.2'")
    # A switch with a value (tyro's box before): the two ways to give it.
    assert_cli_error(
        main, ["--compile=False"], capsys, "error: --compile takes no value: give --compile or --no-compile"
    )
    assert_cli_error(main, ["--no-save_model=1"], capsys, "--no-save_model takes no value: give --save-model or --no-")
    # Or after it, as argparse's `type=bool` takes one (`--cuda False`; before: "unexpected argument").
    said = "error: --offline takes no value, got 'true': give --offline or --no-offline"
    assert_cli_error(main, ["--offline", "true", "--seed", "2"], capsys, said)
    assert_cli_error(
        main, ["--no-cuda", "0"], capsys, "error: --no-cuda takes no value, got '0': give --cuda or --no-cuda"
    )


@pytest.mark.parametrize(
    "given, meant",
    [
        ("--total", "--total-timesteps"),  # the one flag it begins (before: --tau, the closest by letters)
        ("--no-compiles", "--no-compile"),  # a switch's --no- form (before: --compile)
        ("--bad", None),  # nothing close once the "--" is left out (before: --tau)
        ("--device", None),  # (before: --env-id)
        ("--eval-frq", "--eval-freq"),
        ("--t", None),  # begins --total-timesteps, --t-switch, --tau, --torch-threads, ...: none of them
        ("--gama", "--gamma"),  # close by difflib's default cutoff (0.6), not by a stricter one
        ("--total_timestep", "--total-timesteps"),  # named as given, underscore and all
    ],
)
def test_a_flag_typo_names_a_flag_only_where_one_is_meant(given, meant, in_tmp, capsys):
    with pytest.raises(SystemExit) as exc:
        importlib.import_module("td3_sqt").main([given, "1"])
    assert exc.value.code == 2
    assert (
        capsys.readouterr().err
        == f"error: unknown flag {given}" + (f" (did you mean {meant}?)" if meant else "") + "\n"
    )


@pytest.mark.parametrize("argv", [["--help", "x"], ["-h", "x"], ["--offline", "--seed", "2", "x"]])
def test_a_word_after_help_or_after_a_flag_s_value_is_an_unexpected_argument(argv, in_tmp, capsys):
    """Only a word right after a switch is that switch's value; after --help, or after --seed's value that
    followed a switch, it is a word where a flag belongs."""
    with pytest.raises(SystemExit) as exc:
        importlib.import_module("td3_sqt").main(argv)
    assert exc.value.code == 2
    said = "error: unexpected argument 'x': the scripts take flags only (--help lists them)\n"
    assert capsys.readouterr().err == said


def test_a_removed_environment_version_names_the_current_one(in_tmp, capfd):
    """gymnasium 1.x has no Hopper-v3: one line naming Hopper-v5, and no library warning before it."""
    with pytest.raises(SystemExit) as exc:
        importlib.import_module("td3_sqt").main(["--env-id", "Hopper-v3"])
    assert exc.value.code == 2
    major = common.gym.__version__.split(".")[0]
    assert capfd.readouterr().err == f"error: Hopper-v3 is not available in gymnasium {major}.x: use Hopper-v5\n"


class _NeedsBox2D(common.gym.Env):
    def __init__(self):  # what gymnasium's Box2D environments raise without box2d
        raise common.gym.error.DependencyNotInstalled('Box2D is not installed, run `pip install "gymnasium[box2d]"`')


class _Spaces(common.gym.Env):
    def __init__(self, action_space, observation_space):
        self.action_space, self.observation_space = action_space, observation_space


def test_an_environment_the_scripts_cannot_run_is_one_line_saying_what_to_do(in_tmp, capsys):
    """A missing dependency is not an unknown id; an unbounded or 2-D action Box (before: a traceback
    from the actor) and a Dict or image observation say what the scripts need; a trailing space is
    not 'use Hopper-v5' (before: "Hopper-v5  is not available ...: use Hopper-v5"), and an empty
    --env-id is not the default Hopper-v5 (before: a Hopper run)."""
    box, flat = common.gym.spaces.Box, common.gym.spaces.Box(-1, 1, (3,))
    envs = {
        "NeedsBox2D-v0": (_NeedsBox2D, {}),
        "UnboundedAction-v0": (_Spaces, dict(action_space=box(-np.inf, np.inf, (2,)), observation_space=flat)),
        "MatrixAction-v0": (_Spaces, dict(action_space=box(-1, 1, (2, 2)), observation_space=flat)),
        "DictObservation-v0": (_Spaces, dict(action_space=flat, observation_space=common.gym.spaces.Dict(a=flat))),
        "ImageObservation-v0": (_Spaces, dict(action_space=flat, observation_space=box(0, 255, (4, 4, 3), np.uint8))),
    }
    for env_id, (entry_point, kwargs) in envs.items():
        common.gym.register(env_id, entry_point=entry_point, kwargs=kwargs)
    try:
        main = importlib.import_module("td3_sqt").main
        expected = {
            "NeedsBox2D-v0": "error: environment 'NeedsBox2D-v0' cannot be made: Box2D is not installed, run "
            '`pip install "gymnasium[box2d]"`',
            "UnboundedAction-v0": "error: UnboundedAction-v0 has the action space Box(-inf, inf, (2,), float32); "
            "these algorithms need a flat Box with finite low and high",
            "MatrixAction-v0": "error: MatrixAction-v0 has the action space Box(-1.0, 1.0, (2, 2), float32); these "
            "algorithms need a flat Box with finite low and high",
            "DictObservation-v0": "error: DictObservation-v0 needs a flat Box observation, got Dict('a': Box(-1.0, "
            "1.0, (3,), float32)): wrap it in gymnasium's FlattenObservation",
            "ImageObservation-v0": "error: ImageObservation-v0 needs a flat Box observation, got Box(0, 255, (4, 4, "
            "3), uint8): wrap it in gymnasium's FlattenObservation",
        }
        malformed = (
            "(Malformed environment ID: {}. (Currently all IDs must be of the form [namespace/](env-name)-v(version). "
        )
        expected["Hopper-v5 "] = (
            "error: unknown environment id 'Hopper-v5 ' " + malformed.format("Hopper-v5 ") + "(namespace is optional)))"
        )
        expected[""] = "error: unknown environment id '' " + malformed.format("") + "(namespace is optional)))"
        for env_id, line in expected.items():
            with pytest.raises(SystemExit) as exc:
                main(["--env-id", env_id, "--run-dir", "run"])
            assert exc.value.code == 2
            assert capsys.readouterr().err == line + "\n"
            assert not Path("run").exists()
    finally:
        for env_id in envs:
            del common.gym.registry[env_id]


def test_an_environment_without_a_time_limit_is_named(capsys):
    """Registered without max_episode_steps, an episode ends only when the environment ends it: one
    that never does hung the first evaluation, where a SIGTERM waits for the step's end (before: no word)."""
    flat = common.gym.spaces.Box(-1, 1, (3,))
    common.gym.register("NoTimeLimit-v0", entry_point=_Spaces, kwargs=dict(action_space=flat, observation_space=flat))
    try:
        td3_sqt = importlib.import_module("td3_sqt")
        common.make_envs(td3_sqt.Args(env_id="Pendulum-v1"))
        assert capsys.readouterr().err == ""
        common.make_envs(td3_sqt.Args(env_id="NoTimeLimit-v0"))
        expected = "warning: NoTimeLimit-v0 has no time limit: episodes end only when it ends them\n"
        assert capsys.readouterr().err == expected
    finally:
        del common.gym.registry["NoTimeLimit-v0"]


def test_an_unversioned_environment_id_is_recorded_with_the_version_gymnasium_took():
    """`--env-id Pendulum` runs gymnasium's latest Pendulum: config.json and the run directory name it (before:
    `Pendulum`, which names another environment once gymnasium adds a version)."""
    td3_sqt = importlib.import_module("td3_sqt")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env, eval_env, _, env_id, _, _ = common.make_envs(td3_sqt.Args(env_id="Pendulum"))
    assert env_id == "Pendulum-v1" == eval_env.spec.id
    assert not [w for w in caught if "latest versioned" in str(w.message)]  # gymnasium's: the header says it
    env.close(), eval_env.close()
    for given, recorded in (
        ("sqt_test_envs:HookedHopper-v0", "sqt_test_envs:HookedHopper-v0"),  # as given: the
        ("sqt_test_envs:HookedHopper", "sqt_test_envs:HookedHopper-v0"),
    ):  # module stays
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env, eval_env, _, env_id, _, _ = common.make_envs(td3_sqt.Args(env_id=given))
        assert env_id == recorded
        env.close(), eval_env.close()


def test_a_footer_without_a_q_bias_says_why(in_tmp, capsys):
    """Pendulum's 200-step episodes never terminate, and 200 < 459 rewards: no state's return is nearly complete,
    and the footer's Q-bias was gone without a word."""
    out, _, _ = run("td3_sqt", capsys, env_id="Pendulum-v1", total_timesteps=20, learning_starts=10, eval_freq=20)
    assert out.splitlines()[-2].endswith(
        "(mean of 1 episode), no Q-bias: no evaluated state had a nearly complete return (docs/usage.md, the Q-bias "
        "rule)"
    )


def test_a_run_that_never_trains_says_so_in_its_header(in_tmp, capsys):
    out, _, result = run("td3_sqt", capsys, learning_starts=400, total_timesteps=300, eval_freq=300)
    assert ("  no update: --learning-starts 400 is not below --total-timesteps 300, so this run never trains"
            in out.splitlines())  # fmt: skip
    assert result["metrics"] == {} and result["train_sps"] is None


def test_help_into_a_pipe_closed_early_exits_without_a_traceback():
    """`td3_sqt.py --help | head -1`: head leaves, and the rest of the help met a BrokenPipeError traceback."""
    import os
    import subprocess

    from conftest import ROOT

    read, write = os.pipe()
    os.close(read)  # the reader has gone before the first write: every write fails
    try:
        command = [sys.executable, str(ROOT / "td3_sqt.py"), "--help"]
        done = subprocess.run(command, stdout=write, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write)
    assert (done.returncode, done.stderr) == (1, "")


def test_a_registered_version_that_cannot_be_made_is_not_called_removed(monkeypatch):
    """Hopper-v4 (an offline run's default) on a machine without MuJoCo was "not available in gymnasium 1.x: use
    Hopper-v5", the advice for a removed version, though gymnasium has it."""

    def make(env_id, **kwargs):
        raise common.gym.error.DependencyNotInstalled("MuJoCo is not installed, run `pip install gymnasium[mujoco]`")

    monkeypatch.setattr(common.gym, "make", make)
    with pytest.raises(common.ConfigError) as err:
        common.make_env("Hopper-v4")
    assert (
        str(err.value)
        == "environment 'Hopper-v4' cannot be made: MuJoCo is not installed, run `pip install gymnasium[mujoco]`"
    )


def test_the_latest_version_that_fails_to_import_is_not_called_removed_and_a_box_unbounded_below_is_refused():
    """An environment whose latest (only) version cannot be imported is not "not available ...: use" itself; an
    action Box with a finite high but an infinite low is refused as an unbounded one is."""
    flat = common.gym.spaces.Box(-1, 1, (3,))
    half_open = dict(action_space=common.gym.spaces.Box(np.float32([-np.inf, -1]), np.float32([1, 1])),
                     observation_space=flat)  # fmt: skip
    common.gym.register("BrokenImport-v1", entry_point="no_such_module_of_the_tests:Env")
    common.gym.register("HalfOpenAction-v0", entry_point=_Spaces, kwargs=half_open)
    try:
        with pytest.raises(common.ConfigError) as err:
            common.make_env("BrokenImport-v1")
        said = "environment 'BrokenImport-v1' cannot be made: No module named 'no_such_module_of_the_tests'"
        assert str(err.value) == said
        with pytest.raises(common.ConfigError) as err:
            common.make_env("HalfOpenAction-v0")
        assert str(err.value) == (
            "HalfOpenAction-v0 has the action space Box([-inf  -1.], 1.0, (2,), float32); these algorithms need a "
            "flat Box with finite low and high"
        )
    finally:
        del common.gym.registry["BrokenImport-v1"], common.gym.registry["HalfOpenAction-v0"]


def test_sqt_switched_on_at_the_last_step_s_end_never_acts_and_says_so(in_tmp, capsys):
    """t_switch equal to --total-timesteps: the last update runs at step total - 1, before the switch, so SQT never
    acts, and the label and the warning say so; with t_switch one step earlier the last update is SQT's."""
    td3_sqt = importlib.import_module("td3_sqt")
    capsys.readouterr()
    td3_sqt.train(td3_sqt.Args(**BOX_RUN, eval_freq=20, alpha=0.5, t_switch=20))
    out, err = capsys.readouterr()
    label = "TD3 (SQT never acts: t_switch 20 ≥ 20 steps)"
    assert out.splitlines()[0] == f"{label} on sqt_test_envs:RecordingBox-v0, 20 environment steps on cpu"
    assert [line for line in out.splitlines() if line.startswith("done: ")][0].startswith(f"done: {label}, step 20 in ")
    (warning,) = [line for line in err.splitlines() if line.startswith("warning: t_switch")]
    assert warning == ("warning: t_switch 20 (command line) is not before --total-timesteps 20: SQT never acts in "
                       "this run (a smaller --t-switch starts it)")  # fmt: skip
    td3_sqt.train(td3_sqt.Args(**BOX_RUN, eval_freq=20, alpha=0.5, t_switch=19))
    out, err = capsys.readouterr()
    assert out.splitlines()[0] == "TD3+SQT on sqt_test_envs:RecordingBox-v0, 20 environment steps on cpu"
    assert "warning: t_switch" not in err
    assert "  SQT acted after step 19: alpha 0.5 at the last update" in out.splitlines()


def test_a_run_whose_learning_starts_at_its_total_never_trains_and_says_so(in_tmp, capsys):
    """--learning-starts equal to --total-timesteps: no step trains (the first would be step total), as the header
    says; one step earlier, the last step trains and no such line is written."""
    td3_sqt = importlib.import_module("td3_sqt")
    never = "  no update: --learning-starts 20 is not below --total-timesteps 20, so this run never trains"
    capsys.readouterr()
    result = td3_sqt.train(td3_sqt.Args(**{**BOX_RUN, "learning_starts": 20}, eval_freq=20))
    assert never in capsys.readouterr().out.splitlines()
    assert result["metrics"] == {} and result["train_sps"] is None
    result = td3_sqt.train(td3_sqt.Args(**{**BOX_RUN, "learning_starts": 19}, eval_freq=20))
    assert not any("no update" in line for line in capsys.readouterr().out.splitlines())
    assert result["metrics"] and result["train_sps"] > 0


def test_a_run_that_fails_writes_no_footer(in_tmp, capsys, monkeypatch):
    """The footer ("done: ...") is a finished run's: a run an exception stops says nothing of the kind."""
    td3_sqt = importlib.import_module("td3_sqt")

    def fail(self, *args):
        raise RuntimeError("an update failed")

    monkeypatch.setattr(td3_sqt.TD3, "update", fail)
    capsys.readouterr()
    with pytest.raises(RuntimeError, match="an update failed"):
        td3_sqt.train(td3_sqt.Args(**BOX_RUN, eval_freq=20, alpha=0.0))
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("TD3 on sqt_test_envs:RecordingBox-v0, 20 environment steps on cpu")
    assert not any(line.startswith("done: ") or "last evaluation" in line for line in lines), lines


def test_the_header_names_the_speed_flags_that_change_numerics(in_tmp, capsys, monkeypatch):
    """--bf16 (here forced on a CPU without native bfloat16) is named in the header's first line."""
    monkeypatch.setenv(common.FORCE_BF16, "1")
    td3_sqt = importlib.import_module("td3_sqt")
    capsys.readouterr()
    td3_sqt.train(td3_sqt.Args(**BOX_RUN, eval_freq=20, alpha=0.0, bf16=True, cuda=False))
    assert capsys.readouterr().out.splitlines()[0] == (
        "TD3 on sqt_test_envs:RecordingBox-v0, 20 environment steps on cpu, --bf16"
    )


def test_an_auto_alpha_run_s_footer_gives_the_alpha_of_its_last_update(in_tmp, capsys):
    """--alpha auto's footer line: the alpha the last update trained with (the checkpoint's), in 3 digits."""
    td3_sqt.train(td3_sqt.Args(env_id="sqt_test_envs:RecordingBox-v0", seed=3, total_timesteps=20, learning_starts=10,
                               batch_size=4, eval_freq=20, eval_episodes=1, alpha="auto", auto_interval=5,
                               auto_min_states=10, checkpoint_freq=20, run_dir="run"))  # fmt: skip
    trained = torch.load(in_tmp / "run" / common.CHECKPOINT, weights_only=True)["loop"]["trained_alpha"]
    lines = capsys.readouterr().out.splitlines()
    assert f"  --alpha auto: alpha {trained:.3g} at the last update" in lines
    assert not any(line.startswith("  SQT acted after step") for line in lines)


FLAT = common.gym.spaces.Box(-1, 1, (3,))


class _ClosingSpaces(common.gym.Env):
    closed: list[str] = []

    def __init__(self, action_space, observation_space, name="?"):
        self.action_space, self.observation_space, self.name = action_space, observation_space, name

    def close(self):
        _ClosingSpaces.closed.append(self.name)


def _refusal(env_id: str, **spaces) -> str:
    common.gym.register(env_id, entry_point=_ClosingSpaces, kwargs={**spaces, "name": env_id})
    try:
        with pytest.raises(common.ConfigError) as err:
            common.make_env(env_id)
        return str(err.value)
    finally:
        del common.gym.registry[env_id]


def test_an_action_box_unbounded_above_is_refused():
    action = common.gym.spaces.Box(np.float32([-1, -1]), np.float32([1, np.inf]))
    assert _refusal("HalfOpenAbove-v0", action_space=action, observation_space=FLAT) == (
        "HalfOpenAbove-v0 has the action space Box(-1.0, [ 1. inf], (2,), float32); these algorithms need a "
        "flat Box with finite low and high"
    )


def test_a_scalar_action_box_is_refused_as_not_flat():
    action = common.gym.spaces.Box(-1.0, 1.0, ())
    assert _refusal("ScalarAction-v0", action_space=action, observation_space=FLAT) == (
        "ScalarAction-v0 has the action space Box(-1.0, 1.0, (), float32); these algorithms need a "
        "flat Box with finite low and high"
    )


def test_a_refused_environment_is_closed():
    _ClosingSpaces.closed.clear()
    _refusal("Discrete4Action-v0", action_space=common.gym.spaces.Discrete(4), observation_space=FLAT)
    assert _ClosingSpaces.closed == ["Discrete4Action-v0"]


def test_a_removed_version_with_the_gymnasium_namespace_names_the_current_one():
    major = common.gym.__version__.split(".")[0]
    with pytest.raises(common.ConfigError) as err:
        common.make_env("gymnasium/Pendulum-v0")
    assert str(err.value) == f"gymnasium/Pendulum-v0 is not available in gymnasium {major}.x: use gymnasium/Pendulum-v1"


def _bare_run(**given) -> common.Run:
    run = object.__new__(common.Run)  # resolve and the header read only these
    run.args = types.SimpleNamespace(**{"target_entropy": None, "utd_ratio": None, **given})
    run.resumed, run.sources = None, {"alpha": "command line", "t_switch": "default"}
    run.resolved = {"env_id": "Hopper-v5", "alpha": 0.1, "t_switch": 500}
    return run


def test_resolve_takes_the_command_line_even_when_it_is_zero():
    run = _bare_run(utd_ratio=0)
    assert run.resolve("target_entropy", -1.5, "REDQ's table") == -1.5
    assert run.resolve("utd_ratio", 20, "REDQ's default") == 0
    assert run.sources == {"alpha": "command line", "t_switch": "default", "target_entropy": "REDQ's table",
                           "utd_ratio": "command line"}  # fmt: skip
    assert run.resolved == {"env_id": "Hopper-v5", "alpha": 0.1, "t_switch": 500, "target_entropy": -1.5,
                            "utd_ratio": 0}  # fmt: skip


def test_the_header_names_each_worked_out_value_with_its_source(tmp_path):
    run = _bare_run(total_timesteps=1000, offline=False, bf16=False, cuda_graphs=False, sqt_form="bootstrap",
                    compile=False)  # fmt: skip
    run.resolve("target_entropy", -1.5, "REDQ's table")
    run.resolve("utd_ratio", 20, "REDQ's default")
    run.resolved["use_checkpoints"] = False  # TD7's: worked out, with no source, not on this line
    run.algorithm, run.controller, run.t_switch, run.learning_starts = "REDQ", None, 500, 100
    run.env_id, run.env_kwargs, run.data, run.device = "Hopper-v5", {}, None, torch.device("cpu")
    run.compile_reason, run.run_dir, run.notes = "short run", tmp_path, []
    lines = common.header(run).splitlines()
    assert lines[2] == "  --target-entropy -1.5 (REDQ's table); --utd-ratio 20 (REDQ's default)"
