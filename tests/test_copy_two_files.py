"""The README's promise: copy a script and common.py into a project and go. Each script runs from a
folder that holds only those two files, as `python <script>.py`, online and --offline on a small
D4RL file, and writes its outputs there. A copy of common.py cut before one of its optional sections
(the speed flags, --alpha auto) still runs TD3's default path, and what needs a section it cut is the
one-line error. Cut before its run toolbox, common.py is the field's helpers alone: lint-clean, and
they work."""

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


# common.py's optional sections, last in the file in this order, each deletable with everything below it;
# for each, what a copy cut before its marker refuses, and the one-line error it gives.
LACKS = "section of common.py, which this copy does not have"
OPTIONAL = {
    "speed flags": (["--compile"], f"--compile needs the speed flags {LACKS}"),
    "--alpha auto": (["--alpha", "auto"], f"--alpha auto needs the --alpha auto {LACKS}"),
}  # fmt: skip


def cut_before(section: str) -> str:
    """common.py up to its `# === optional: <section> ... ===` line: the copy of someone who needs none of it."""
    lines = (ROOT / "common.py").read_text().splitlines()
    at = [i for i, line in enumerate(lines) if line.startswith(f"# === optional: {section}")]
    assert len(at) == 1, section
    return "\n".join(lines[: at[0]]).rstrip() + "\n"


def test_the_optional_sections_come_last_in_their_order():
    markers = [line for line in (ROOT / "common.py").read_text().splitlines() if line.startswith("# === optional: ")]
    assert [next(s for s in OPTIONAL if m.startswith(f"# === optional: {s}")) for m in markers] == list(OPTIONAL)
    assert all(m.endswith(" ===") for m in markers)


SMALL = [*SIZES["td3_sqt"], "--eval-episodes", "1"]


def cut_project(section: str, tmp_path):
    """An empty folder with td3_sqt.py and common.py cut before `section` (checked lint-clean), a 300-step
    online run made there (runs/new), and a runner of td3_sqt.py in that folder."""
    project = tmp_path / "project"
    project.mkdir()
    shutil.copy(ROOT / "td3_sqt.py", project / "td3_sqt.py")
    (project / "common.py").write_text(cut_before(section))
    ruff = [sys.executable, "-m", "ruff", "check", "--no-cache", "--config", str(ROOT / "pyproject.toml"), "common.py"]
    lint = subprocess.run(ruff, cwd=project, capture_output=True, text=True)
    assert lint.returncode == 0, lint.stdout
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}

    def td3(*argv: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-E", "td3_sqt.py", *argv], cwd=project, env=env, capture_output=True,
                              text=True, timeout=600)  # fmt: skip

    done = td3(*MODES["online"], *SMALL, "--eval-freq", "300", "--run-dir", "runs/new")
    assert done.returncode == 0, done.stderr[-3000:]
    with open(project / "runs" / "new" / "evaluations.csv") as f:
        assert [int(row["step"]) for row in csv.DictReader(f)] == [0, 300]
    assert (project / "runs" / "new" / "checkpoint.pt").is_file()
    return project, td3, done


@pytest.mark.slow
def test_common_cut_before_all_optional_sections_resumes_and_runs_offline(tmp_path, d4rl_hdf5):
    """Cut before both optional sections (no speed flags): eager by default, as the header says; --resume of its run
    and an offline run as with the whole file."""
    project, td3, done = cut_project("speed flags", tmp_path)
    assert "  --compile: off (this copy of common.py has no speed flags section)" in done.stdout.splitlines()
    resumed = td3("--resume", "runs/new", "--total-timesteps", "400")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    with open(project / "runs" / "new" / "evaluations.csv") as f:
        assert [int(row["step"]) for row in csv.DictReader(f)] == [0, 300, 400]
    offline = td3(*MODES["offline"], "--dataset", str(d4rl_hdf5), *SMALL, "--eval-freq", "200")
    assert offline.returncode == 0, offline.stderr[-3000:]


@pytest.mark.parametrize("section", OPTIONAL)
def test_common_cut_before_an_optional_section_runs_without_it(section, tmp_path):
    """td3_sqt.py with common.py cut at an optional section's marker (that section and those after it
    gone): lint-clean, a new run online as with the whole file, eager; what needs a section that is
    gone is the one-line error, exit 2."""
    project, td3, done = cut_project(section, tmp_path)
    if section == "speed flags":  # the default's reason, in the header
        assert "  --compile: off (this copy of common.py has no speed flags section)" in done.stdout.splitlines()
    argv, error = OPTIONAL[section]
    refused = td3(*argv, "--total-timesteps", "500")
    assert (refused.returncode, refused.stderr) == (2, f"error: {error}\n")


PART_ONE = """
import numpy as np
import common

assert common.paper_alpha("TD3", "Hopper-v5") == (0.01, "paper Table 6 (TD3, Hopper)")
assert common.paper_t_switch("REDQ", "Humanoid-v5")[0] == 200_000 and common.target_entropy("Ant-v5", 8)[0] == -4.0
env = common.make_env("Hopper-v5")
zero = lambda obs: np.zeros(env.action_space.shape, dtype=np.float32)
ev = common.evaluate(env, zero, lambda s: np.zeros((len(s), 1)), seed=0, episodes=2, gamma=0.99, score_env_id="Hopper")
assert ev.q_estimate == 0.0 and ev.bias_states > 0  # a zero critic; a fallen Hopper terminates
assert ev.normalized_score == common.d4rl_normalized_score("Hopper", ev.return_mean)
data = common.load_offline_dataset(DATASET)
env, env_id, _, _ = common.make_offline_env(None, data, DATASET)
assert env_id == "Hopper-v4" and len(data) > 0
print("ok")
"""


def test_common_cut_before_its_run_toolbox_is_the_field_s_helpers_alone(tmp_path, d4rl_hdf5):
    """The lines above `# === The run toolbox` (the paper's tables, seeding, environments, evaluation
    with the Q-bias, D4RL scores and offline data): lint-clean, importing none of the toolbox's modules,
    and working on their own."""
    lines = (ROOT / "common.py").read_text().splitlines()
    (at,) = [i for i, line in enumerate(lines) if line.startswith("# === The run toolbox")]
    assert at < 600
    (tmp_path / "common.py").write_text("\n".join(lines[:at]).rstrip() + "\n")
    ruff = [sys.executable, "-m", "ruff", "check", "--no-cache", "--config", str(ROOT / "pyproject.toml"), "common.py"]
    lint = subprocess.run(ruff, cwd=tmp_path, capture_output=True, text=True)
    assert lint.returncode == 0, lint.stdout
    script = PART_ONE.replace("DATASET", repr(str(d4rl_hdf5)))
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    done = subprocess.run([sys.executable, "-E", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert (done.returncode, done.stdout) == (0, "ok\n"), done.stderr[-3000:]
