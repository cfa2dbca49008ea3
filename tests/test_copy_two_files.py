"""The README's promise: copy a script and common.py into a project and go. Each script runs from a
folder that holds only those two files, as `python <script>.py`, online and --offline on a small
D4RL file, and writes its outputs there."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys

import pytest
from conftest import ROOT, SCRIPTS

# A few hundred steps each, with what keeps each script small (conftest's SMOKE_OVERRIDES sizes).
SIZES = {
    "td3_sqt": ["--batch-size", "32"],
    "td7_sqt": ["--batch-size", "32", "--hidden-dim", "32", "--zs-dim", "32"],
    "maxmin_sqt": ["--batch-size", "32", "--utd-ratio", "2"],
    "redq_sqt": ["--batch-size", "32", "--num-q", "5", "--utd-ratio", "2"],
}
MODES = {
    "online": ["--total-timesteps", "300", "--learning-starts", "100", "--t-switch", "200", "--alpha", "0.5"],
    "offline": ["--offline", "--total-timesteps", "200", "--t-switch", "100", "--alpha", "0.5"],
}


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", SCRIPTS)
def test_a_script_with_common_alone_runs_in_an_empty_folder(name, mode, tmp_path, d4rl_hdf5):
    project = tmp_path / "project"
    project.mkdir()
    for file in (f"{name}.py", "common.py"):
        shutil.copy(ROOT / file, project / file)
    data = ["--dataset", str(d4rl_hdf5)] if mode == "offline" else []
    steps = int(MODES[mode][MODES[mode].index("--total-timesteps") + 1])
    argv = [*MODES[mode], *data, *SIZES[name], "--eval-freq", str(steps), "--eval-episodes", "1",
            "--run-dir", "runs/copied", "--save-model"]  # fmt: skip
    # -E: no PYTHONPATH, so nothing of the repository is importable; the script's folder is sys.path[0].
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    done = subprocess.run([sys.executable, "-E", f"{name}.py", *argv], cwd=project, env=env, capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert sorted(p.name for p in project.iterdir() if p.suffix == ".py") == sorted([f"{name}.py", "common.py"])
    run_dir = project / "runs" / "copied"
    with open(run_dir / "evaluations.csv") as f:
        assert [int(row["step"]) for row in csv.DictReader(f)] == [0, steps]
    config = json.loads((run_dir / "config.json").read_text())
    assert config["script"] == f"{name}.py" and config["args"]["offline"] == (mode == "offline")
    assert (run_dir / "model.pt").is_file() and (run_dir / "checkpoint.pt").is_file()
