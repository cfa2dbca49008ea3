"""The suite runs in scratch directories (conftest.scratch_dir): a checkout that holds the user's own
`runs/` and `data/`, as it does after the README's quickstart, passes the same tests as a fresh clone."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest
from conftest import ROOT, assert_cli_error

MARKER = "placed_by_test_scratch_dir"


def contents(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.fixture
def user_folders():
    """`runs/` and `data/` in the checkout's root, each with a file in it, as a user's first runs leave
    them; a folder the user already has is used as it is, and only the marker file is taken out."""
    made = []
    for name in ("runs", "data"):
        folder = ROOT / name
        if not folder.exists():
            folder.mkdir()
            made.append(folder)
        (folder / MARKER).write_text("")
    yield {name: contents(ROOT / name) for name in ("runs", "data")}
    for name in ("runs", "data"):
        (ROOT / name / MARKER).unlink()
    for folder in made:
        folder.rmdir()  # only if empty: whatever else landed there stays for the user to see


def test_each_test_runs_in_its_own_empty_tmp_path(tmp_path):
    assert Path.cwd() == tmp_path
    assert not tmp_path.is_relative_to(ROOT)
    assert list(tmp_path.iterdir()) == []


def test_the_user_s_runs_and_data_are_not_seen(user_folders, capsys):
    """The check that saw the user's `runs/` before (a bad input leaves no run directory) passes beside
    them, and nothing is written into them."""
    assert not Path("runs").exists() and not Path("data").exists()
    td3_sqt = importlib.import_module("td3_sqt")
    assert_cli_error(td3_sqt.main, ["--alpha", "-1"], capsys, "--alpha must be >= 0, got -1.0")
    td3_sqt.train(td3_sqt.Args(total_timesteps=40, learning_starts=20, eval_freq=20, eval_episodes=1))
    assert [p.parent.name for p in Path().glob("*/*")] == ["runs"]  # the run went here, to ./runs/<run>
    assert {name: contents(ROOT / name) for name in ("runs", "data")} == user_folders
