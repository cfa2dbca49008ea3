"""--compile's default: on for a run of COMPILE_FROM_UPDATES critic updates or more where the
toolchain is there, else eager; --compile / --no-compile force either; the header says which and
why in one line, config.json records what was used and where it came from, and a resumed run
keeps what it started with. Nothing here compiles: a run that would is run under dynamo's
`force_eager` stance (the compiled steps then run as written), and `compile_step` is counted."""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import types

import pytest
import torch
from conftest import SCRIPTS, assert_cli_error

import common

FROM = common.COMPILE_FROM_UPDATES
choose_compile = common.choose_compile  # itself: conftest's guard wraps the one the runs call
# 40 critic updates (steps 20 to 60), a checkpoint at the end: a few seconds of TD3.
TINY = dict(total_timesteps=60, learning_starts=20, eval_freq=60, eval_episodes=1, batch_size=16, checkpoint_freq=60,
            alpha=0.5, t_switch=40)  # fmt: skip
OFF_SHORT = f"fewer than the {FROM:,} from which compiling pays"
ON_LONG = "compiling takes up to a minute at the first ones"


# --- the decision ----------------------------------------------------------------------------
def test_the_expected_critic_updates_of_a_run():
    assert common.expected_updates(1_000_000, 25_000) == 975_000  # TD3, TD7 at their defaults
    assert common.expected_updates(1_000_000, 5_000, 20) == 19_900_000  # REDQ: utd_ratio 20
    assert common.expected_updates(1_000_000, 5_000, 1) == 995_000  # MaxMin
    assert common.expected_updates(1_000_000, 0) == 1_000_000  # offline: every step a gradient step
    assert common.expected_updates(5_000, 1_000) == 4_000  # the README's quickstart
    assert common.expected_updates(1_000, 5_000, 20) == 0  # learning never starts


def test_an_offline_run_s_default_counts_every_step_as_an_update(monkeypatch):
    """Offline, --learning-starts does not apply: 100,000 gradient steps compile by default, 99,999 do not."""
    monkeypatch.setattr(common, "compile_toolchain_missing", lambda on_gpu: None)
    td3_sqt = importlib.import_module("td3_sqt")
    on = f"100,000 critic updates; {ON_LONG}"
    args = td3_sqt.Args(offline=True, total_timesteps=100_000, learning_starts=25_000)
    assert common.compile_choice(args, None, 1) == (True, on, f"default: {on}")
    args = dataclasses.replace(args, total_timesteps=99_999)
    assert common.compile_choice(args, None, 1)[:2] == (False, f"99,999 critic updates, {OFF_SHORT}")


def test_long_runs_compile_short_ones_stay_eager():
    assert choose_compile(None, 975_000, None) == (True, f"975,000 critic updates; {ON_LONG}")
    assert choose_compile(None, FROM, None)[0] is True
    assert choose_compile(None, FROM - 1, None) == (False, f"{FROM - 1:,} critic updates, {OFF_SHORT}")
    assert choose_compile(None, 4_000, None) == (False, f"4,000 critic updates, {OFF_SHORT}")
    assert choose_compile(None, 0, None)[0] is False


def test_without_the_toolchain_the_default_stays_eager_and_says_why():
    missing = "no C++ compiler: g++ not found; or set CXX"
    assert choose_compile(None, 975_000, missing) == (False, missing)


def test_compile_and_no_compile_force_either():
    assert choose_compile(True, 40, None) == (True, "--compile")
    assert choose_compile(False, 975_000, None) == (False, "--no-compile")


def test_what_the_toolchain_lacks_in_a_few_words_and_as_the_error(monkeypatch, tmp_path):
    monkeypatch.setenv("CXX", "no-such-g++")
    assert common.compile_toolchain_missing(False) == "no C++ compiler: no-such-g++ not found; or set CXX"
    common.check_speed_flags(None, False, False, False)  # the default is not asking for it: no error
    common.check_speed_flags(False, False, False, False)
    with pytest.raises(common.ConfigError, match=r"^--compile: no C\+\+ compiler: no-such-g\+\+ not found"):
        common.check_speed_flags(True, False, False, False)
    monkeypatch.delenv("CXX")
    monkeypatch.setattr(common.sysconfig, "get_paths", lambda: {"include": str(tmp_path)})
    assert common.compile_toolchain_missing(False) == (
        f"no Python headers: {tmp_path / 'Python.h'} not found; Debian, Ubuntu: apt install python3-dev"
    )
    with pytest.raises(common.ConfigError, match="^--cuda-graphs needs --compile"):  # opt-in, and only with --compile
        common.check_speed_flags(None, False, True, True)


def test_the_cpp_compiler_looked_for_is_the_one_inductor_calls_on_each_platform(monkeypatch):
    monkeypatch.delenv("CXX", raising=False)
    found = set()
    monkeypatch.setattr(common.shutil, "which", lambda name: name if name in found else None)
    for platform, cxx in (("linux", "g++"), ("darwin", "clang++"), ("win32", "cl")):  # MSVC's on Windows
        monkeypatch.setattr(common.sys, "platform", platform)
        found.clear()
        assert common.compile_toolchain_missing(False) == f"no C++ compiler: {cxx} not found; or set CXX"
        found.add(cxx)
        assert common.compile_toolchain_missing(False) is None


@pytest.mark.parametrize(("name", "changes", "expected"), [
    ("td3_sqt", {}, 1), ("td7_sqt", {}, 1), ("maxmin_sqt", {}, 1), ("maxmin_sqt", {"utd_ratio": 3}, 3),
    ("redq_sqt", {}, 20), ("redq_sqt", {"utd_ratio": 5}, 5), ("redq_sqt", {"offline": True, "dataset": "d"}, 1),
])  # fmt: skip
def test_each_script_counts_its_critic_updates_per_step(name, changes, expected, monkeypatch):
    module, seen = importlib.import_module(name), {}

    class Seen(Exception):
        pass

    def run(self, *args, updates_per_step=1, **kwargs):
        seen["updates_per_step"] = updates_per_step
        raise Seen

    monkeypatch.setattr(common.Run, "__init__", run)
    with pytest.raises(Seen):
        module.train(module.Args(**changes))
    assert seen["updates_per_step"] == expected


# --- a run: the header, config.json, and whether the steps are compiled ----------------------------
@pytest.fixture
def compiled(monkeypatch) -> list[str]:
    """The names of the steps `common.Step` compiles (under `force_eager` they then run as written)."""
    names, real = [], common.compile_step

    def counted(fn, cuda_graphs, device):
        names.append(fn.__name__)
        return real(fn, cuda_graphs, device)

    monkeypatch.setattr(common, "compile_step", counted)
    return names


def tiny_run(capsys, **changes) -> tuple[str, dict]:
    """A few-second TD3 run; its header's --compile line and its config.json."""
    td3_sqt = importlib.import_module("td3_sqt")
    capsys.readouterr()
    with torch.compiler.set_stance("force_eager"):
        result = td3_sqt.train(td3_sqt.Args(**{**TINY, **changes}))
    (line,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("  --compile: ")]
    return line, json.loads((result["run_dir"] / "config.json").read_text())


def recorded(config: dict) -> tuple[bool, str]:
    return config["args"]["compile"], config["sources"]["compile"]


def test_a_short_run_stays_eager_and_says_why(in_tmp, capsys, compiled):
    line, config = tiny_run(capsys)
    assert line == f"  --compile: off (40 critic updates, {OFF_SHORT})"
    assert recorded(config) == (False, f"default: 40 critic updates, {OFF_SHORT}")
    assert compiled == []


@pytest.mark.compiles_by_default
def test_a_long_run_compiles(in_tmp, capsys, compiled, monkeypatch):
    monkeypatch.setattr(common, "COMPILE_FROM_UPDATES", 40)  # this run's 40 updates are "long"
    line, config = tiny_run(capsys)
    assert line == f"  --compile: on (40 critic updates; {ON_LONG})"
    assert recorded(config) == (True, f"default: 40 critic updates; {ON_LONG}")
    assert compiled == ["critic_step", "actor_step"]


# The steps each script's agent builds through common.Step, in the order it builds them.
STEPS = {
    "td3_sqt": ["critic_step", "actor_step"],
    "td7_sqt": ["encoder_step", "critic_step", "actor_step"],
    "maxmin_sqt": ["critic_step", "actor_step"],
    "redq_sqt": ["critic_step", "actor_step"],
}


@pytest.mark.compiles_by_default
@pytest.mark.parametrize("name", SCRIPTS)
def test_every_script_builds_its_steps_with_the_compile_its_run_decided(name, in_tmp, monkeypatch):
    """The default is decided in common.Run (run.args); the agent must be built from those args, not the ones
    train() was given (compile None: no step compiled, whatever the header says). Here every run is "long"
    and compile_step hands back the step itself (nothing is compiled, the compiled path runs eagerly)."""
    names = []
    monkeypatch.setattr(common, "COMPILE_FROM_UPDATES", 1)
    monkeypatch.setattr(common, "compile_step", lambda fn, cuda_graphs, device: names.append(fn.__name__) or fn)
    module = importlib.import_module(name)
    small = {
        "td7_sqt": dict(hidden_dim=16, zs_dim=8),
        "maxmin_sqt": dict(num_q=2),
        "redq_sqt": dict(num_q=2, utd_ratio=1),
    }
    result = module.train(module.Args(env_id="sqt_test_envs:RecordingBox-v0", total_timesteps=12, learning_starts=4,
                                      batch_size=4, eval_freq=12, eval_episodes=1, **small.get(name, {})))  # fmt: skip
    assert names == STEPS[name]
    config = json.loads((result["run_dir"] / "config.json").read_text())
    assert config["args"]["compile"] is True and math.isfinite(result["metrics"]["losses/qf_loss"])


def test_a_long_run_without_the_toolchain_stays_eager_and_says_why(in_tmp, capsys, compiled, monkeypatch):
    monkeypatch.setattr(common, "COMPILE_FROM_UPDATES", 40)
    monkeypatch.setenv("CXX", "no-such-g++")
    line, config = tiny_run(capsys, run_dir="eager")
    assert line == "  --compile: off (no C++ compiler: no-such-g++ not found; or set CXX)"
    assert recorded(config) == (False, "default: no C++ compiler: no-such-g++ not found; or set CXX")
    assert compiled == []
    assert_cli_error(importlib.import_module("td3_sqt").main, ["--compile", "--no-cuda"], capsys,
                     "--compile: no C++ compiler: no-such-g++ not found; or set CXX")  # fmt: skip


def test_compile_forced_on_a_short_run_and_off_a_long_one(in_tmp, capsys, compiled, monkeypatch):
    line, config = tiny_run(capsys, compile=True)
    assert (line, recorded(config)) == ("  --compile: on (--compile)", (True, "command line"))
    assert compiled == ["critic_step", "actor_step"]
    monkeypatch.setattr(common, "COMPILE_FROM_UPDATES", 40)
    line, config = tiny_run(capsys, compile=False)
    assert (line, recorded(config)) == ("  --compile: off (--no-compile)", (False, "command line"))
    assert compiled == ["critic_step", "actor_step"]  # nothing more


@pytest.mark.parametrize("name", SCRIPTS)
def test_the_command_line_spellings(name, in_tmp, capsys):
    """--compile and --no-compile as before; the default is neither, and the help says what it does."""
    module = importlib.import_module(name)
    with pytest.raises(SystemExit):
        module.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--compile, --no-compile" in text
    assert f"(default: on from {FROM:,} critic updates, where compiling pays, if this machine can)" in text
    assert module.Args().compile is None


# --- --resume: the run goes on as it started ----------------------------------------------------
def resume(capsys, run_dir, **changes) -> str:
    td3_sqt = importlib.import_module("td3_sqt")
    capsys.readouterr()
    args = common.resume_args(td3_sqt.Args, run_dir, "td3_sqt.py", **changes)
    with torch.compiler.set_stance("force_eager"):
        td3_sqt.train(args)
    (line,) = [line for line in capsys.readouterr().out.splitlines() if line.startswith("  --compile: ")]
    return line


@pytest.mark.compiles_by_default
def test_a_resumed_run_keeps_what_it_started_with(in_tmp, capsys, compiled, monkeypatch):
    # Started short (eager), extended to a length whose new run would compile: still eager.
    _, config = tiny_run(capsys, run_dir="short")
    monkeypatch.setattr(common, "COMPILE_FROM_UPDATES", 60)
    assert resume(capsys, "short", total_timesteps=120) == "  --compile: off (as the run started)"
    assert compiled == []
    # Started long (compiled), resumed where the same length is short: still compiled.
    tiny_run(capsys, run_dir="long", total_timesteps=80)  # 60 critic updates
    monkeypatch.setattr(common, "COMPILE_FROM_UPDATES", FROM)
    assert resume(capsys, "long", total_timesteps=120) == "  --compile: on (as the run started)"
    assert compiled == ["critic_step", "actor_step"] * 2
    config = json.loads((in_tmp / "long" / "config.json").read_text())
    assert recorded(config) == (True, f"default: 60 critic updates; {ON_LONG}")  # the start's, kept


def test_an_old_run_resumes_with_what_it_recorded(in_tmp, capsys, compiled):
    """A run from before the default: config.json has args.compile (true or false) and no source."""
    for run_dir, forced in (("old_eager", False), ("old_compiled", True)):
        tiny_run(capsys, run_dir=run_dir, compile=forced)
        path = in_tmp / run_dir / "config.json"
        config = json.loads(path.read_text())
        del config["sources"]["compile"]
        path.write_text(json.dumps(config))
        before = len(compiled)
        used = "on" if forced else "off"
        assert resume(capsys, run_dir, total_timesteps=90) == f"  --compile: {used} (as the run started)"
        assert len(compiled) - before == (2 if forced else 0)


def test_a_run_from_before_compile_resumes_eager():
    """A config.json whose args have no `compile` at all (a run made before the flag): it ran eagerly."""
    td3_sqt = importlib.import_module("td3_sqt")
    resumed = types.SimpleNamespace(config={"args": {"total_timesteps": 1000}})
    assert common.compile_choice(td3_sqt.Args(), resumed, 1)[:2] == (False, "as the run started")


def test_resuming_with_the_default_or_against_what_the_run_used(in_tmp, capsys, compiled):
    tiny_run(capsys, run_dir="run")
    td3_sqt = importlib.import_module("td3_sqt")
    args = dataclasses.replace(common.resume_args(td3_sqt.Args, "run", "td3_sqt.py", total_timesteps=90), compile=None)
    capsys.readouterr()
    td3_sqt.train(args)  # None: the run's own
    assert "  --compile: off (as the run started)" in capsys.readouterr().out.splitlines()
    assert_cli_error(td3_sqt.main, ["--resume", "run", "--compile"], capsys,
                     "--compile contradicts the run's compile = False (config.json of run); only "
                     "--total-timesteps can change with --resume")  # fmt: skip
    assert compiled == []


def test_a_compiled_run_resumed_where_the_toolchain_is_missing_is_the_error(in_tmp, capsys, compiled, monkeypatch):
    tiny_run(capsys, run_dir="run", compile=True)
    monkeypatch.setenv("CXX", "no-such-g++")
    td3_sqt = importlib.import_module("td3_sqt")
    args = common.resume_args(td3_sqt.Args, "run", "td3_sqt.py", total_timesteps=90)
    for given in (args, dataclasses.replace(args, compile=None)):  # as recorded, and the default (the run's own)
        with pytest.raises(common.ConfigError, match=r"^--compile: no C\+\+ compiler: no-such-g\+\+"):
            td3_sqt.train(given)
    assert compiled == ["critic_step", "actor_step"]  # the first run's only


def test_a_compiled_run_resumed_in_a_copy_without_the_speed_section_says_why(in_tmp, capsys, compiled, monkeypatch):
    tiny_run(capsys, run_dir="run", compile=True)
    for name in ("check_speed_flags", "compile_toolchain_missing"):  # as in a copy cut before the speed flags
        monkeypatch.delitem(vars(common), name)
    td3_sqt = importlib.import_module("td3_sqt")
    expected = "--resume of a run made with --compile needs the speed flags section of common.py"
    assert_cli_error(td3_sqt.main, ["--resume", "run", "--total-timesteps", "90"], capsys, expected)
    args = common.resume_args(td3_sqt.Args, "run", "td3_sqt.py", total_timesteps=90)
    with pytest.raises(common.ConfigError, match=expected):  # --compile's default on resume: the run's own
        td3_sqt.train(dataclasses.replace(args, compile=None))


def test_speed_flags_in_a_copy_without_the_speed_section_name_the_first_one_given(monkeypatch):
    monkeypatch.delitem(vars(common), "check_speed_flags")  # as in a copy cut before the speed flags
    td3_sqt = importlib.import_module("td3_sqt")
    with pytest.raises(common.ConfigError) as err:
        common.check_args(td3_sqt.Args(bf16=True, cuda_graphs=True))
    assert str(err.value) == "--bf16 needs the speed flags section of common.py, which this copy does not have"


def test_a_forced_compile_choice_is_the_flag_s_even_without_the_toolchain():
    """--compile / --no-compile decide whatever the machine lacks: --no-compile's header says --no-compile, not
    what the default would have stayed eager for (the flag's own check refuses --compile without the toolchain)."""
    missing = "no C++ compiler: g++ not found; or set CXX"
    assert common.choose_compile(False, 975_000, missing) == (False, "--no-compile")
    assert common.choose_compile(True, 40, missing) == (True, "--compile")


def test_the_default_compiles_from_100_000_critic_updates():
    """docs/speed.md's threshold, as a number: 99,999 updates stay eager, 100,000 compile."""
    said = "99,999 critic updates, fewer than the 100,000 from which compiling pays"
    assert common.choose_compile(None, 99_999, None) == (False, said)
    assert common.choose_compile(None, 100_000, None)[0] is True
