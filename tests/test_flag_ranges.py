"""Every numeric flag of every script has its valid range checked before anything starts: the
walk below covers each numeric field of each Args, so a flag added without its Range
(`Annotated[type, Range(...)]`), or with one its train() does not enforce, fails here."""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import types
import typing
from pathlib import Path

import numpy as np
import pytest
from conftest import SCRIPTS, assert_cli_error

import common


def numeric_fields(args_cls) -> dict[str, type]:
    """name -> int or float, for every field typed int, float, or either or None or a word (--alpha
    auto's Literal); bool is not numeric."""
    out = {}
    for name, hint in typing.get_type_hints(args_cls).items():
        union = typing.get_origin(hint) in (typing.Union, types.UnionType)  # `float | Literal[...]` is a typing.Union
        kinds = set(typing.get_args(hint)) if union else {hint}
        kinds = {kind for kind in kinds if typing.get_origin(kind) is not typing.Literal}
        kinds.discard(type(None))
        if kinds in ({int}, {float}):
            out[name] = kinds.pop()
    return out


def just_outside(valid: common.Range, kind: type) -> list:
    """The nearest values outside the range (one ulp for floats), and the non-finite ones."""
    step = (lambda x, d: x + d) if kind is int else (lambda x, d: float(np.nextafter(x, d * math.inf)))
    out = []
    if valid.low is not None:
        out.append(kind(valid.low) if valid.low_open else step(kind(valid.low), -1))
    if valid.high is not None:
        out.append(step(kind(valid.high), 1))
    return out + ([math.nan, math.inf, -math.inf] if kind is float else [])


def just_inside(valid: common.Range, kind: type) -> list:
    step = (lambda x, d: x + d) if kind is int else (lambda x, d: float(np.nextafter(x, d * math.inf)))
    out = []
    if valid.low is not None:
        out.append(step(kind(valid.low), 1) if valid.low_open else kind(valid.low))
    if valid.high is not None:
        out.append(kind(valid.high))
    return out or [kind(0)]


@pytest.mark.parametrize("name", SCRIPTS)
def test_every_numeric_flag_has_its_range_checked(name):
    algo = importlib.import_module(name)
    fields, ranges = numeric_fields(algo.Args), common.arg_ranges(algo.Args)
    assert set(fields) == set(ranges), "numeric Args fields without a Range, or the reverse"
    for field, kind in fields.items():
        valid = ranges[field]
        for value in just_outside(valid, kind):  # train() checks before anything starts
            with pytest.raises(common.ConfigError, match=f"^{common.flag(field)} must be "):
                algo.train(algo.Args(**{field: value}))
        for value in just_inside(valid, kind):  # an --auto-* flag with --alpha auto, else it is refused
            args = algo.Args(**{field: value}, **({"alpha": "auto"} if field.startswith("auto_") else {}))
            if field != "auto_max" or value > args.auto_floor:  # not the floor-below-max error
                common.check_args(args)


def test_the_ranges_are_the_published_ones():
    """Discount in [0, 1], Polyak in (0, 1], learning rates > 0, noises and clips >= 0, seeds in
    numpy's range, counts >= 1: the parts of the walk above that a typo could get wrong."""
    for name in SCRIPTS:
        ranges = common.arg_ranges(importlib.import_module(name).Args)
        assert ranges["gamma"] == common.Range(0, 1)
        assert ranges["learning_rate"] == common.Range(0, low_open=True)
        assert ranges["seed"] == common.Range(0, 2**32 - 1, why="numpy's seed range")
        assert ranges["torch_threads"] == ranges["total_timesteps"] == ranges["batch_size"] == common.Range(1)
        assert ranges.get("tau", common.Range(0, 1, low_open=True)) == common.Range(0, 1, low_open=True)
        for noise in ("exploration_noise", "policy_noise", "noise_clip", "alpha"):
            assert ranges.get(noise, common.Range(0)) == common.Range(0)


def test_a_range_says_whole_number_bounds_without_a_point_and_finite_once():
    """A copier's Range(0.0, 1.0) reads as the scripts' Range(0, 1) does; a flag without a bound is just "finite"."""
    assert common.Range(0.0, 1.0).describe(1.5) == "in [0, 1]"
    assert common.Range(0.5, low_open=True, why="a rate").describe(0.25) == "> 0.5 (a rate)"
    assert common.Range(2.0).describe(math.inf) == "finite and >= 2"
    assert common.Range().describe(math.nan) == "finite"


# Examples from the command line that were once accepted or ended in a traceback.
@pytest.mark.parametrize(
    ("argv", "expected", "scripts"),
    [
        (["--gamma", "1.5"], "--gamma must be in [0, 1], got 1.5", SCRIPTS),
        (["--tau", "2"], "--tau must be in (0, 1], got 2.0", ["td3_sqt", "maxmin_sqt", "redq_sqt"]),
        (["--policy-noise", "-0.1"], "--policy-noise must be >= 0, got -0.1", ["td3_sqt", "td7_sqt"]),
        (["--learning-rate", "-1"], "--learning-rate must be > 0, got -1.0", SCRIPTS),
        (["--seed", "-1"], "--seed must be in [0, 4294967295] (numpy's seed range), got -1", SCRIPTS),
        (["--torch-threads", "0"], "--torch-threads must be >= 1, got 0", SCRIPTS),
        (["--checkpoint-freq", "-1"], "--checkpoint-freq must be >= 0, got -1", SCRIPTS),
        (["--alpha", "inf"], "--alpha must be finite and >= 0, got inf", SCRIPTS),
        (["--alpha", "nan"], "--alpha must be finite and >= 0, got nan", SCRIPTS),  # not ">= 0": nan is not
        (["--reset-weight", "1.5"], "--reset-weight must be in [0, 1], got 1.5", ["td7_sqt"]),
        (["--min-priority", "0"], "--min-priority must be > 0, got 0.0", ["td7_sqt"]),
        (["--target-entropy", "nan"], "--target-entropy must be finite, got nan", ["maxmin_sqt", "redq_sqt"]),
    ],
)
def test_out_of_range_flags_from_the_command_line(argv, expected, scripts, in_tmp, capsys):
    for name in scripts:
        assert_cli_error(importlib.import_module(name).main, argv, capsys, expected)


@pytest.mark.parametrize(
    "changes, expected",
    [
        (dict(alpha="bogus"), "--alpha takes a number, auto or None, got 'bogus'"),
        (dict(alpha="Auto"), "--alpha takes a number, auto or None, got 'Auto'"),
        (dict(alpha="0.1"), "--alpha takes a number, auto or None, got '0.1' (a string: give 0.1 unquoted)"),
        (dict(total_timesteps="2000"), "--total-timesteps takes an integer, got '2000' (a string: give 2000 unquoted)"),
        (dict(total_timesteps=2000.0), "--total-timesteps takes an integer, got 2000.0"),
        (dict(eval_freq=True), "--eval-freq takes an integer, got True"),
        (dict(learning_rate="3e-4"), "--learning-rate takes a number, got '3e-4' (a string: give 3e-4 unquoted)"),
        (dict(t_switch=1.5), "--t-switch takes an integer or None, got 1.5"),
        (dict(offline=1), "--offline takes True or False, got 1"),
        (dict(env_id=5), "--env-id takes a string or None, got 5"),
        (dict(sqt_form="foo"), "--sqt-form takes bootstrap or eq11, got 'foo'"),
    ],
)
def test_train_from_python_refuses_a_value_of_the_wrong_type_in_one_line(changes, expected, in_tmp):
    """tyro checks the command line's types; train(Args(...)) gets the same check before anything is made."""
    for name in SCRIPTS:
        module = importlib.import_module(name)
        with pytest.raises(common.ConfigError) as err:
            module.train(module.Args(**changes))
        assert str(err.value) == expected
    assert list(in_tmp.iterdir()) == []


def test_train_from_python_takes_numpy_numbers_and_paths():
    """What a driver script passes: numpy's integers and floats, a Path for a directory or a dataset."""
    for name in SCRIPTS:
        args = importlib.import_module(name).Args
        common.check_args(args(seed=np.int64(3), alpha=np.float64(0.1), learning_rate=1, run_dir=Path("new")))
        common.check_args(args(offline=True, dataset=Path("data.hdf5")))


def test_train_from_python_takes_numpy_s_float32_and_bool():
    """np.float32 is no Python float (np.float64 is) and np.bool_ no bool: what `x > 0` and a float32 array give."""
    args = importlib.import_module("td3_sqt").Args
    common.check_args(args(alpha=np.float32(0.5), gamma=np.float32(0.5), cuda=np.bool_(False), save_model=np.True_))


def copier_args() -> type:
    """td3_sqt's Args with what a copier adds: a tuple flag (network sizes) and a number without a Range."""
    td3_sqt = importlib.import_module("td3_sqt")

    @dataclasses.dataclass
    class Args(td3_sqt.Args):
        actor_sizes: tuple[int, ...] = (256, 256)
        knob: float = 0.5

    return Args


def test_a_subclass_s_range_wins_and_one_declared_again_without_a_range_keeps_its_base_s():
    td3_sqt = importlib.import_module("td3_sqt")

    @dataclasses.dataclass
    class Args(td3_sqt.Args):
        eval_freq: typing.Annotated[int, common.Range(10)] = 5000
        seed: int = 3

    ranges = common.arg_ranges(Args)
    assert (ranges["eval_freq"], ranges["seed"]) == (
        common.Range(10),
        common.Range(0, 2**32 - 1, why="numpy's seed range"),
    )


def test_a_copier_s_flag_of_an_int_or_a_float_takes_a_number():
    td3_sqt = importlib.import_module("td3_sqt")

    @dataclasses.dataclass
    class Args(td3_sqt.Args):
        scale: int | float = 1

    with pytest.raises(common.ConfigError) as err:
        common.check_args(Args(scale="big"))
    assert str(err.value) == "--scale takes a number, got 'big'"
    common.check_args(Args(scale=0.5))


def test_a_copier_s_own_flags_a_list_and_a_number_without_a_range(tmp_path):
    """A flag of several values took only one on the command line (`--actor-sizes 64 32`: "unexpected argument
    '32'"), a wrong one raised IndexError, --resume gave config.json's list where the field is a tuple; a number
    without a Range took NaN."""
    args_cls = copier_args()
    common.check_flags(args_cls, ["--actor-sizes", "64", "32", "--seed", "2"])
    args = common.parse_args(args_cls, ["--actor-sizes", "64", "32", "--seed", "2"], args_cls())
    assert (args.actor_sizes, args.seed) == ((64, 32), 2)
    with pytest.raises(common.ConfigError, match="^unexpected argument '2': the scripts take flags only"):
        common.check_flags(args_cls, ["--seed", "1", "2"])
    with pytest.raises(common.ConfigError, match=r"^--actor-sizes takes tuple\[int, \.\.\.\], got 'abc'$"):
        common.check_args(args_cls(actor_sizes="abc"))
    with pytest.raises(common.ConfigError, match="^--knob must be finite, got nan$"):
        common.check_args(args_cls(knob=math.nan))
    config = {"script": "mine.py", "args": dataclasses.asdict(args_cls(actor_sizes=(64, 32)))}
    (tmp_path / "config.json").write_text(json.dumps(config))
    assert common.resume_args(args_cls, tmp_path, "mine.py").actor_sizes == (64, 32)


def test_an_integer_too_large_for_a_float_is_checked_as_an_integer():
    """math.isfinite(10**400) raised OverflowError: a traceback where every bad input is one line."""
    args = importlib.import_module("td3_sqt").Args
    common.check_args(args(eval_freq=10**400))  # >= 1: in its range
    with pytest.raises(
        common.ConfigError, match=r"^--seed must be in \[0, 4294967295\] \(numpy's seed range\), got 10"
    ):
        common.check_args(args(seed=10**400))
