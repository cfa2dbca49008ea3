"""The README's smoke commands, read out of README.md and run as printed (in a scratch directory): each
script's 2,000 steps with updates, SQT acting from t_switch, evaluations after it, and a checkpoint."""

from __future__ import annotations

import json
import math
import shlex
import subprocess
import sys

import pytest
import torch
from conftest import ROOT, SCRIPTS, read_csv, read_scalars

import common


def readme_smoke_commands() -> dict[str, list[str]]:
    """Script name -> its command, from the indented `python ...` lines of README.md's smoke section."""
    section = (ROOT / "README.md").read_text().split("\n## Smoke runs", 1)[1].split("\n## ", 1)[0]
    commands = [shlex.split(line) for line in section.splitlines() if line.startswith("    python ")]
    return {command[1].removesuffix(".py"): command for command in commands}


COMMANDS = readme_smoke_commands()


def test_the_readme_gives_one_smoke_command_per_script():
    assert sorted(COMMANDS) == sorted(SCRIPTS)
    assert all(command[0] == "python" for command in COMMANDS.values())


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_the_smoke_command_as_printed(script, tmp_path):
    command = COMMANDS[script]
    done = subprocess.run([sys.executable, str(ROOT / command[1]), *command[2:]], capture_output=True, text=True,
                          timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "--compile: off" in done.stdout and "SQT never acts" not in done.stderr  # eager, and SQT acts
    (run_dir,) = (tmp_path / "runs").iterdir()
    args = json.loads((run_dir / "config.json").read_text())["args"]
    assert args["total_timesteps"] == 2000 and args["learning_starts"] < 1000 <= args["t_switch"] < 2000
    assert args["alpha"] > 0
    # Updates ran before t_switch (the base target: no penalty) and after it (SQT's penalty), losses finite.
    scalars = read_scalars(run_dir)
    steps = [1000, 2000]  # the losses are logged every 1,000 steps
    assert all(math.isfinite(scalars["losses/qf_loss"][step]) for step in steps)
    assert scalars["losses/sqt_penalty"][1000] == 0.0 and scalars["losses/sqt_penalty"][2000] > 0.0
    rows = read_csv(run_dir / "evaluations.csv")
    assert int(rows[-1]["step"]) == 2000
    after = [row for row in rows if int(row["step"]) > args["t_switch"]]
    assert after and all(float(row["alpha"]) == args["alpha"] for row in after)
    checkpoint = torch.load(run_dir / common.CHECKPOINT, weights_only=True)
    assert (checkpoint["script"], checkpoint["step"]) == (command[1], 2000)
