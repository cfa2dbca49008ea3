"""The tools' command lines (sweep.py, report.py, make_d4rl_dataset.py): tyro parses them, and what it would
answer with a box (a flag the tool does not have, a number that is none) is one line here first, as every other
bad input. No script imports this."""

from __future__ import annotations

import difflib
import itertools
import types
import typing
from collections.abc import Sequence


def flag(name: str) -> str:
    """A field's flag: `dry_run` -> `--dry-run`."""
    return "--" + name.replace("_", "-")


def unknown_flag(given: str, args_cls: type) -> str:
    """The line for a flag `args_cls` does not have, with the one flag it begins, else the closest by its
    letters beyond the "--" (which every flag shares), if any is close."""
    given = given.split("=", 1)[0]
    name, names = given.replace("_", "-"), [flag(name) for name in typing.get_type_hints(args_cls)]
    close = [known for known in names if known.startswith(name)]
    close = close if len(close) == 1 else difflib.get_close_matches(name[2:], [known[2:] for known in names], n=1)
    return f"unknown flag {given}" + (f" (did you mean --{close[0].lstrip('-')}?)" if close else "")


def _leaves(hint: typing.Any) -> set[typing.Any]:
    """`tuple[int, ...] | None` -> {int, Ellipsis, NoneType}: the types a hint is built of."""
    args = typing.get_args(hint)
    return {leaf for arg in args for leaf in _leaves(arg)} if args else {hint}


def _is_list(hint: typing.Any) -> bool:
    return typing.get_origin(hint) in (tuple, list) or any(_is_list(arg) for arg in typing.get_args(hint))


def bad_number(args_cls: type, argv: Sequence[str]) -> str | None:
    """The line for the first value of a numeric flag in `argv` that is no number of its kind (every value: tyro
    takes the last of a repeated flag, and each of a list's), or None."""
    hints = {flag(name): hint for name, hint in typing.get_type_hints(args_cls).items()}
    for i, token in enumerate(argv):
        given, equals, value = token.partition("=")
        hint = hints.get(given.replace("_", "-"), str)
        if str in (leaves := _leaves(hint)) or not leaves & {int, float}:  # a string flag takes anything
            continue
        values = [value] if equals else list(itertools.takewhile(lambda t: not t.startswith("--"), argv[i + 1 :]))
        for text in values if _is_list(hint) else values[:1]:
            if text == "None" and types.NoneType in leaves:
                continue
            kind = float if float in leaves else int
            try:
                kind(text)
            except ValueError:
                none = " or None" if types.NoneType in leaves else ""
                return f"{given} takes {'a number' if kind is float else 'an integer'}{none}, got {text!r}"
    return None
