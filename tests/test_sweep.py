"""tools/sweep.py: the grids it expands (the paper's Tables 1-4 exactly, any grid, pass-through
arguments), a real sweep on a local Ray of 2 CPUs (outputs, sweep.json, a second run that starts
nothing, a damaged run repeated alone, a failing run retried and reported, Ctrl-C), and every bad
input (one line, exit 2, nothing started)."""

from __future__ import annotations

import importlib.util
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, read_csv

sys.path.insert(0, str(ROOT / "tools"))  # sweep.py and report.py import cli.py by name
SPEC = importlib.util.spec_from_file_location("sweep", ROOT / "tools" / "sweep.py")
sweep = importlib.util.module_from_spec(SPEC)
sys.modules["sweep"] = sweep
SPEC.loader.exec_module(sweep)

# The paper's Tables 1-4, written out again here from PAPER.md: (algorithm, MuJoCo task) rows...
TABLE_ONLINE = {
    script: ["Humanoid", "Walker2d", "Ant", "HalfCheetah", "Hopper", "HumanoidStandup", "Swimmer"]
    for script in ("td3", "td7", "maxmin")
} | {"redq": ["Humanoid", "Walker2d", "HalfCheetah", "Hopper", "HumanoidStandup", "Swimmer"]}  # Table 4: no Ant
# ... and the D4RL "medium" rows, the same four for every algorithm.
TABLE_OFFLINE = ["walker2d", "ant", "halfcheetah", "hopper"]
SCRIPT_FILES = {"td3": "td3_sqt.py", "td7": "td7_sqt.py", "maxmin": "maxmin_sqt.py", "redq": "redq_sqt.py"}

# Runs of 200 steps, evaluated at 0, 100 and 200, SQT on from step 150: flags both TD3 and MaxMin take.
TINY = ["--learning-starts", "100", "--t-switch", "150", "--eval-freq", "100", "--eval-episodes", "1",
        "--batch-size", "32"]  # fmt: skip


def dry_run(capsys, argv: list[str]) -> list[tuple[str, str, list[str]]]:
    """`--dry-run` as (action, run name, command after `python`), one per run, and its summary line checked."""
    assert sweep.main(["--dry-run", *argv]) == 0
    lines = capsys.readouterr().out.splitlines()
    runs = []
    for line in lines[:-1]:
        action, name, *rest = line.split(maxsplit=2)
        command = shlex.split(rest[0]) if rest else []
        assert command[:1] == (["python"] if action != "done" else [])
        runs.append((action, name, command[1:]))
    assert lines[-1].startswith(f"{len(runs)} run in " if len(runs) == 1 else f"{len(runs)} runs in ")
    return runs


def fresh_command(script: str, flags: list[str], seed: int, alpha: str, extra: list[str], run_dir: Path) -> list[str]:
    alpha_flag = [] if alpha == "paper" else ["--alpha", alpha]
    return [SCRIPT_FILES[script], *flags, "--seed", str(seed), *alpha_flag, "--torch-threads", "1", *extra,
            "--run-dir", str(run_dir)]  # fmt: skip


# --- grids -----------------------------------------------------------------------------------
def test_paper_online_preset_is_tables_1_to_4(capsys, tmp_path):
    runs = dry_run(capsys, ["--preset", "paper-online", "--out", str(tmp_path)])
    expected = {}
    for script, families in TABLE_ONLINE.items():
        for family in families:
            env_id = f"{family}-v5"
            for alpha in ("paper", "0"):
                for seed in (1, 2, 3, 4, 5):
                    name = f"{script}/{env_id}/alpha_{alpha}/seed_{seed}"
                    expected[name] = fresh_command(script, ["--env-id", env_id], seed, alpha,
                                                   ["--total-timesteps", "1000000"], tmp_path / name)  # fmt: skip
    assert len(expected) == 27 * 2 * 5
    assert {name: command for _, name, command in runs} == expected
    assert len(runs) == len(expected) and {action for action, _, _ in runs} == {"new"}


def test_paper_offline_preset_on_d4rl_files_and_minari_ids(capsys, tmp_path, monkeypatch):
    d4rl = tmp_path / "d4rl"
    d4rl.mkdir()
    for family in TABLE_OFFLINE:  # only their existence is checked before a sweep starts
        (d4rl / f"{family}_medium-v2.hdf5").write_bytes(b"")
    runs = dry_run(capsys, ["--preset", "paper-offline", "--d4rl-dir", str(d4rl), "--out", str(tmp_path / "o")])
    expected = {}
    for script in SCRIPT_FILES:
        for family in TABLE_OFFLINE:
            for alpha in ("paper", "0"):
                for seed in (1, 2, 3, 4, 5):
                    name = f"{script}/{family}_medium-v2/alpha_{alpha}/seed_{seed}"
                    flags = ["--offline", "--dataset", str(d4rl / f"{family}_medium-v2.hdf5")]
                    expected[name] = fresh_command(script, flags, seed, alpha, ["--total-timesteps", "1000000"],
                                                   tmp_path / "o" / name)  # fmt: skip
    assert len(expected) == 16 * 2 * 5
    assert {name: command for _, name, command in runs} == expected

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    for family in TABLE_OFFLINE:
        (tmp_path / "minari" / "mujoco" / family / "medium-v0" / "data").mkdir(parents=True)
    runs = dry_run(capsys, ["--preset", "paper-offline", "--minari", "--seeds", "7", "--out", str(tmp_path / "m")])
    names = {(script, family, alpha): f"{script}/mujoco_{family}_medium-v0/alpha_{alpha}/seed_7"
             for script in SCRIPT_FILES for family in TABLE_OFFLINE for alpha in ("paper", "0")}  # fmt: skip
    assert {name: command for _, name, command in runs} == {
        name: fresh_command(script, ["--offline", "--dataset", f"mujoco/{family}/medium-v0"], 7, alpha,
                            ["--total-timesteps", "1000000"], tmp_path / "m" / name)
        for (script, family, alpha), name in names.items()
    }  # fmt: skip


def test_paper_offline_narrowed_by_env_ids_needs_only_the_datasets_it_picks(capsys, tmp_path, monkeypatch, d4rl_hdf5):
    """--env-ids Hopper-v5 picks the Hopper dataset, the only one that must exist (D4RL file or Minari id); a picked
    one missing is its one line, an id the preset lacks is named before any dataset is looked for."""
    d4rl = tmp_path / "d4rl"
    d4rl.mkdir()
    shutil.copy(d4rl_hdf5, d4rl / "hopper_medium-v2.hdf5")
    argv = ["--preset", "paper-offline", "--env-ids", "Hopper-v5", "--scripts", "td3", "--seeds", "1"]
    runs = dry_run(capsys, [*argv, "--d4rl-dir", str(d4rl), "--out", str(tmp_path / "o")])
    flags = ["--offline", "--dataset", str(d4rl / "hopper_medium-v2.hdf5")]
    assert runs == [("new", f"td3/hopper_medium-v2/alpha_{alpha}/seed_1",
                     fresh_command("td3", flags, 1, alpha, ["--total-timesteps", "1000000"],
                                   tmp_path / "o" / f"td3/hopper_medium-v2/alpha_{alpha}/seed_1"))
                    for alpha in ("paper", "0")]  # fmt: skip

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    (tmp_path / "minari" / "mujoco" / "hopper" / "medium-v0" / "data").mkdir(parents=True)
    runs = dry_run(capsys, [*argv, "--minari", "--out", str(tmp_path / "m")])
    flags = ["--offline", "--dataset", "mujoco/hopper/medium-v0"]
    assert runs == [("new", f"td3/mujoco_hopper_medium-v0/alpha_{alpha}/seed_1",
                     fresh_command("td3", flags, 1, alpha, ["--total-timesteps", "1000000"],
                                   tmp_path / "m" / f"td3/mujoco_hopper_medium-v0/alpha_{alpha}/seed_1"))
                    for alpha in ("paper", "0")]  # fmt: skip

    for more, expected in (
        (["--env-ids", "Walker2d-v5", "--d4rl-dir", str(d4rl)],
         f"error: dataset file {d4rl / 'walker2d_medium-v2.hdf5'} does not exist"),
        (["--env-ids", "Ant-v5", "--minari"],
         f"error: dataset 'mujoco/ant/medium-v0' is neither a file, a directory, nor a Minari dataset under "
         f"{tmp_path / 'minari'} (download it with `minari download mujoco/ant/medium-v0`)"),
        (["--env-ids", "Swimmer-v5", "--d4rl-dir", str(tmp_path / "empty")],
         "error: Swimmer-v5 is not in --preset paper-offline for td3 (its ids: Ant-v5, HalfCheetah-v5, Hopper-v5, "
         "Walker2d-v5)"),
    ):  # fmt: skip
        assert sweep.main(["--preset", "paper-offline", "--scripts", "td3", "--dry-run", *more]) == 2
        assert capsys.readouterr().err == expected + "\n"


def test_any_grid_alphas_seeds_and_pass_through_land_in_the_commands(capsys, tmp_path, d4rl_hdf5):
    extra = ["--total-timesteps", "300", "--eval-freq", "100"]
    runs = dry_run(capsys, ["--scripts", "td3", "redq_sqt.py", "--env-ids", "Walker2d-v5",
                            "--datasets", str(d4rl_hdf5), "--alphas", "paper", "0", "0.50", "--seeds", "4", "3",
                            "--out", str(tmp_path), "--", *extra])  # fmt: skip
    settings = {"Walker2d-v5": ["--env-id", "Walker2d-v5"],
                "hopper_medium-v2": ["--offline", "--dataset", str(d4rl_hdf5)]}  # fmt: skip
    # Settings outermost, then scripts, alphas (0.50 spelled 0.5) and seeds in the order given.
    assert runs == [
        ("new", f"{script}/{setting}/alpha_{alpha}/seed_{seed}",
         fresh_command(script, flags, seed, alpha, extra, tmp_path / f"{script}/{setting}/alpha_{alpha}/seed_{seed}"))
        for setting, flags in settings.items() for script in ("td3", "redq") for alpha in ("paper", "0", "0.5")
        for seed in (4, 3)
    ]  # fmt: skip


def test_an_environment_of_one_s_own_module(capsys, tmp_path):
    """`mymodule:MyEnv` as the scripts take it: the module imported (tests/ is on the path here), the id
    resolved to its latest version with the prefix kept, and the run named without the colon."""
    runs = dry_run(capsys, ["--scripts", "td3", "--env-ids", "sqt_test_envs:RecordingBox", "--alphas", "0",
                            "--seeds", "1", "--out", str(tmp_path)])  # fmt: skip
    name = "td3/sqt_test_envs_RecordingBox-v0/alpha_0/seed_1"
    assert runs == [("new", name, fresh_command("td3", ["--env-id", "sqt_test_envs:RecordingBox-v0"], 1, "0", [],
                                                tmp_path / name))]  # fmt: skip


def test_preset_narrowed_and_its_arguments_overridden(capsys, tmp_path):
    runs = dry_run(capsys, ["--preset", "paper-online", "--scripts", "redq", "td7", "--env-ids", "Ant-v5",
                            "Hopper-v5", "--seeds", "1", "--out", str(tmp_path), "--", "--total-timesteps", "5000",
                            "--cuda"])  # fmt: skip
    # REDQ has no Ant row (Table 4). The tables' order of settings; the scripts in the order given.
    assert [name for _, name, _ in runs] == [
        "td7/Ant-v5/alpha_paper/seed_1", "td7/Ant-v5/alpha_0/seed_1",
        "redq/Hopper-v5/alpha_paper/seed_1", "redq/Hopper-v5/alpha_0/seed_1",
        "td7/Hopper-v5/alpha_paper/seed_1", "td7/Hopper-v5/alpha_0/seed_1",
    ]  # fmt: skip
    for _, _, command in runs:  # the user's --total-timesteps replaces the preset's
        assert command[command.index("--torch-threads") + 2 : command.index("--run-dir")] == [
            "--total-timesteps", "5000", "--cuda"]  # fmt: skip

    runs = dry_run(capsys, ["--preset", "smoke", "--out", str(tmp_path / "s")])
    assert len(runs) == 4 * 2 * 2
    redq = next(command for _, name, command in runs if name == "redq/Hopper-v5/alpha_0/seed_2")
    assert redq == fresh_command("redq", ["--env-id", "Hopper-v5"], 2, "0",
                                 ["--total-timesteps", "300", "--learning-starts", "100", "--t-switch", "200",
                                  "--eval-freq", "100", "--eval-episodes", "1", "--batch-size", "32", "--num-q", "5",
                                  "--utd-ratio", "2"], tmp_path / "s" / "redq/Hopper-v5/alpha_0/seed_2")  # fmt: skip


def test_a_grid_of_one_run_is_counted_singular(capsys, tmp_path):
    argv = ["--dry-run", "--scripts", "td3", "--env-ids", "Hopper-v5", "--alphas", "0", "--seeds", "1",
            "--out", str(tmp_path)]  # fmt: skip
    assert sweep.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and lines[0].startswith("new      td3/Hopper-v5/alpha_0/seed_1  python td3_sqt.py")
    assert lines[1] == f"1 run in {tmp_path.resolve()}: 1 new, 0 resume, 0 restart, 0 done"


def test_seeds_run_from_0_to_2_to_the_32_minus_1_numpy_s_seed_range(capsys, tmp_path):
    runs = dry_run(capsys, ["--scripts", "td3", "--env-ids", "Hopper-v5", "--alphas", "0", "--seeds", "0",
                            "4294967295", "--out", str(tmp_path)])  # fmt: skip
    assert [name for _, name, _ in runs] == ["td3/Hopper-v5/alpha_0/seed_0", "td3/Hopper-v5/alpha_0/seed_4294967295"]


def test_alphas_auto_runs_the_scripts_alpha_controller(capsys, tmp_path):
    runs = dry_run(capsys, ["--scripts", "td3", "--env-ids", "Hopper-v5", "--alphas", "auto", "--seeds", "1",
                            "--out", str(tmp_path)])  # fmt: skip
    name = "td3/Hopper-v5/alpha_auto/seed_1"
    assert runs == [("new", name, fresh_command("td3", ["--env-id", "Hopper-v5"], 1, "auto", [], tmp_path / name))]


def test_ray_s_resources_are_counted_as_they_read():
    """Ray counts CPUs and GPUs in floats: the start line says `1 CPU, 0 GPUs`, not `1.0 CPUs`."""
    assert [sweep.plural(n, "CPU") for n in (1.0, 2.0, 0.5)] == ["1 CPU", "2 CPUs", "0.5 CPUs"]
    assert sweep.plural(0.0, "GPU") == "0 GPUs" and sweep.plural(1234567, "run") == "1234567 runs"


def test_an_env_id_without_its_version_is_the_latest_one_as_the_scripts_take_it(capsys, tmp_path):
    """`Hopper` is Hopper-v5 (gymnasium.make's choice, which each run records): its runs are named and given that
    id, and the same sweep with `Hopper-v5` is the same runs, a finished one found done; presets narrow by it."""
    argv = ["--scripts", "td3", "--alphas", "0", "--seeds", "1", "--out", str(tmp_path)]
    name = "td3/Hopper-v5/alpha_0/seed_1"
    expected = [("new", name, fresh_command("td3", ["--env-id", "Hopper-v5"], 1, "0", [], tmp_path / name))]
    assert dry_run(capsys, [*argv, "--env-ids", "Hopper"]) == expected
    assert dry_run(capsys, [*argv, "--env-ids", "Hopper-v5"]) == expected

    (run,) = sweep.expand(*sweep.parse([*argv, "--env-ids", "Hopper-v5"])).runs
    (tmp_path / name).mkdir(parents=True)
    (tmp_path / name / "config.json").write_text(json.dumps({"args": {"total_timesteps": 200}}))
    (tmp_path / name / "evaluations.csv").write_text("step,return_mean\n0,1.0\n200,2.0\n")
    (tmp_path / "sweep.json").write_text(json.dumps({"runs": {name: {"args": shlex.join(run.args())}}}))
    assert dry_run(capsys, [*argv, "--env-ids", "Hopper"]) == [("done", name, [])]

    runs = dry_run(capsys, ["--preset", "paper-online", "--scripts", "td3", "--env-ids", "Swimmer", "--seeds", "1",
                            "--out", str(tmp_path / "p")])  # fmt: skip
    assert [name for _, name, _ in runs] == ["td3/Swimmer-v5/alpha_paper/seed_1", "td3/Swimmer-v5/alpha_0/seed_1"]

    assert sweep.main([*argv, "--env-ids", "Hopper", "Hopper-v5", "--dry-run"]) == 2
    assert capsys.readouterr().err == "error: --env-ids lists Hopper-v5 twice (Hopper and Hopper-v5)\n"


def test_run_status_reads_what_the_scripts_write(tmp_path):
    run = sweep.Run("td3", sweep.Setting("Hopper-v5", "Hopper-v5"), "0", 1, ("--total-timesteps", "200"))
    assert sweep.plan(run, sweep.read_status(tmp_path / "missing")) == "new"
    (tmp_path / "config.json").write_text(json.dumps({"args": {"total_timesteps": 200}}))
    csv = tmp_path / "evaluations.csv"
    csv.write_text("step,return_mean\n0,1.0\n100,2.0\n200,3.0\n")
    assert sweep.plan(run, sweep.read_status(tmp_path)) == "done"
    csv.write_text("step,return_mean\n0,1.0\n100,2.0\n200,3")  # a row cut by a kill is no row
    assert sweep.read_status(tmp_path).last_step == 100
    assert sweep.plan(run, sweep.read_status(tmp_path)) == "restart"
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    assert sweep.plan(run, sweep.read_status(tmp_path)) == "resume"
    assert sweep.plan(run, sweep.read_status(tmp_path), resumable=False) == "restart"  # the script refused it
    status = sweep.read_status(tmp_path)
    assert sweep.command(run, tmp_path, "resume", status) == ["td3_sqt.py", "--resume", str(tmp_path)]
    longer = sweep.Run("td3", run.setting, "0", 1, ("--total-timesteps", "400"))
    csv.write_text("step,return_mean\n0,1.0\n100,2.0\n200,3.0\n")
    assert sweep.plan(longer, sweep.read_status(tmp_path)) == "resume"  # finished at 200, now extended to 400
    assert sweep.command(longer, tmp_path, "resume", status)[-2:] == ["--total-timesteps", "400"]


def test_eta_weighs_runs_by_their_scripts_speed():
    eta = sweep.Eta()
    assert eta.left([("td3", 1000, 0.0)], 2) == "eta ?"  # no run finished yet
    eta.add("td3", 1000, 12.0, 1000, stepping=10.0)  # 0.01 s a step, 2 s of start-up
    eta.add("redq", 100, 101.0, None, stepping=100.0)  # 1 s a step, 1 s of start-up: 1.5 s a run
    # td3 1.5 + 10; the td3 run of unknown length 1000 steps (its finished run's), 4 s in; redq 1.5 + 8
    assert eta.left([("td3", 1000, 0.0), ("td3", None, 4.0), ("redq", 8, 0.0)], 2) == "eta 0:00:14"  # 28.5 / 2
    assert eta.left([("redq", 7200, 0.0), ("td3", 100, 0.0)], 4) == "eta 2:00:01"  # the longest run bounds it
    # td7 has no finished run: TD3-equivalent 110 s / (1000 + 100 * 60) steps, times td7's 5
    assert eta.left([("td7", 1000, 0.0)], 1) == "eta ~0:01:20"  # 1.5 + 1000 * 5 * 110 / 7000 = 80.07
    eta.add("td7", 10, 3.0, None)  # no stepping time known: all of it counts as steps
    assert eta.left([("td7", 20, 0.0)], 1) == "eta 0:00:07"  # (2 + 1 + 0) / 3 s start-up + 20 * 0.3


def test_a_run_of_unknown_length_is_estimated_at_its_script_s_latest_finished_run_s_length():
    """Each finished run's total replaces the one before (a sweep extended from 1000 to 2000 steps); a run whose
    total is not known (None) keeps the one there."""
    eta = sweep.Eta()
    eta.add("td3", 1000, 12.0, 1000, stepping=10.0)  # 0.01 s a step, 2 s of start-up
    eta.add("td3", 1000, 12.0, 2000, stepping=10.0)
    eta.add("td3", 1000, 12.0, None, stepping=10.0)
    assert eta.left([("td3", None, 0.0)], 1) == "eta 0:00:22"  # 2 + 2000 * 0.01, not 2 + 1000 * 0.01


def test_a_run_s_stepping_time_counts_at_most_its_wall_time_and_a_run_of_no_steps_not_at_all():
    eta = sweep.Eta()
    eta.add("td3", 0, 5.0, 100, stepping=5.0)  # no steps: no speed to learn from
    assert eta.left([("td3", 100, 0.0)], 1) == "eta ?"
    eta.add("td3", 1000, 10.0, None, stepping=12.0)  # stepping above the wall time: 10 s of steps, no start-up
    assert eta.left([("td3", 2000, 0.0)], 1) == "eta 0:00:20"  # 2000 * 0.01, not -2 + 2000 * 0.012


def test_train_seconds_is_the_wall_time_between_evaluations(tmp_path):
    (tmp_path / "evaluations.csv").write_text("step,return_mean,wall_time_s\n0,1.0,0.50\n100,2.0,2.50\n200,3.0,4.75\n")
    assert sweep.train_seconds(tmp_path, 0) == 4.25
    assert sweep.train_seconds(tmp_path, 100) == 2.25  # a resumed attempt, from the row it resumed at
    assert sweep.train_seconds(tmp_path, 50) is None and sweep.train_seconds(tmp_path, 200) is None
    assert sweep.train_seconds(tmp_path / "missing", 0) is None
    # a last row whose wall_time_s is below the first one's (a clock that restarted): no negative time
    (tmp_path / "evaluations.csv").write_text("step,return_mean,wall_time_s\n0,1.0,5.0\n100,2.0,3.0\n")
    assert sweep.train_seconds(tmp_path, 0) == 0.0


def test_the_last_value_of_a_flag_counts_in_either_spelling():
    """tyro keeps a flag's last value, in `--flag value` or `--flag=value`, dashes or underscores: so do the sweep's
    reading of --total-timesteps and its merge of a preset's arguments with those after `--`."""
    tokens = ["--total-timesteps", "100", "--eval-freq", "5", "--total_timesteps=300"]
    assert sweep.flag_value(tokens, "--total-timesteps") == "300" and sweep.flag_value(tokens, "--seed") is None
    assert sweep.flag_value(tokens[:4] + ["--total-timesteps", "200"], "--total-timesteps") == "200"
    run = sweep.Run("td3", sweep.Setting("Hopper-v5", "Hopper-v5"), "0", 1, tuple(tokens))
    assert run.requested_steps() == 300
    # tyro reads `1_000` as 1000: so does the sweep (a finished 300-step run is then extended, not done)
    assert sweep.Run("td3", run.setting, "0", 1, ("--total-timesteps", "1_000")).requested_steps() == 1000
    assert sweep.Run("td3", run.setting, "0", 1, ("--total-timesteps", "1e3")).requested_steps() is None
    preset = ("--total-timesteps", "300", "--eval-freq", "100")
    assert sweep.merge_args(preset, ("--total_timesteps=5000",)) == ("--eval-freq", "100", "--total_timesteps=5000")
    assert sweep.merge_args(preset, ("--eval-freq", "7")) == ("--total-timesteps", "300", "--eval-freq", "7")


def test_a_rerun_may_extend_total_timesteps_but_change_nothing_else(tmp_path):
    """check_same_runs against sweep.json's record of a run whose directory has files: the same arguments with
    another --total-timesteps (either spelling) extend it; any other change is refused in one line."""
    argv = ["--scripts", "td3", "--env-ids", "Hopper-v5", "--alphas", "0", "--seeds", "1", "--out", str(tmp_path)]
    name = "td3/Hopper-v5/alpha_0/seed_1"
    (tmp_path / name).mkdir(parents=True)
    (tmp_path / name / "config.json").write_text("{}")

    def recorded(*extra: str) -> dict:
        (run,) = sweep.expand(*sweep.parse([*argv, "--", *extra])).runs
        return {"runs": {name: {"args": shlex.join(run.args())}}}

    for then, now in ((["--total-timesteps", "300"], ["--total-timesteps", "600"]),
                      (["--total-timesteps=300", "--gamma", "0.99"], ["--total_timesteps", "600", "--gamma", "0.99"]),
                      ([], ["--total-timesteps", "600"])):  # fmt: skip
        sweep.check_same_runs(sweep.expand(*sweep.parse([*argv, "--", *now])), recorded(*then))
    grid = sweep.expand(*sweep.parse([*argv, "--", "--total-timesteps", "600", "--gamma", "0.9"]))
    with pytest.raises(sweep.SweepError, match="was run with other arguments"):
        sweep.check_same_runs(grid, recorded("--total-timesteps", "300"))
    shutil.rmtree(tmp_path / name)  # nothing in its directory: nothing to protect, any arguments go
    sweep.check_same_runs(grid, recorded("--total-timesteps", "300"))


# --- bad input -------------------------------------------------------------------------------
def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


BAD_INPUT = [
    (["--scripts", "td4"], "unknown script 'td4' (choose from td3, td7, maxmin, redq)"),
    (["--env-ids", "NoSuchEnv-v0"], "unknown environment id 'NoSuchEnv-v0'"),
    (["--env-ids", "nosuchmodule:X-v0"], "--env-ids nosuchmodule:X-v0: cannot import nosuchmodule (No module named"),
    (["--env-ids", "Hopper-v5", "Hopper-v5"], "--env-ids lists Hopper-v5 twice"),
    (["--datasets", "no/such/hopper_medium-v2.hdf5"], "dataset file no/such/hopper_medium-v2.hdf5 does not exist"),
    (["--datasets", "nobody/nothing-v0"], "'nobody/nothing-v0' is neither a file, a directory, nor a Minari dataset"),
    (["--preset", "paper-offline"], "--preset paper-offline needs --d4rl-dir DIR (D4RL files) or --minari"),
    (["--preset", "paper-offline", "--d4rl-dir", "."], "walker2d_medium-v2.hdf5 does not exist; --env-ids runs only "
     "the datasets you have (e.g. --env-ids Hopper-v5)"),
    (["--preset", "smoke", "--minari"], "--d4rl-dir and --minari choose the datasets of --preset paper-offline"),
    (["--preset", "paper-offline", "--d4rl-dir", ".", "--minari"],
     "--preset paper-offline takes one source of datasets: --d4rl-dir DIR or --minari, not both"),
    (["--preset", "paper-online", "--env-ids", "Pusher-v5"], "Pusher-v5 is not in --preset paper-online for td3 td7 "
     "maxmin redq (its ids: Ant-v5, HalfCheetah-v5, Hopper-v5, Humanoid-v5, HumanoidStandup-v5, Swimmer-v5, "
     "Walker2d-v5)"),
    (["--preset", "paper"], "unknown preset 'paper' (choose from paper-online, paper-offline, smoke)"),
    (["--env-ids", "Hopper-v5", "--seeds", "1", "2", "1"], "--seeds lists 1 twice"),
    (["--env-ids", "Hopper-v5", "--seeds", "-1"], "--seeds must be in [0, 2**32), got -1"),
    (["--env-ids", "Hopper-v5", "--seeds", "4294967296"], "--seeds must be in [0, 2**32), got 4294967296"),
    (["--env-ids", "Hopper-v5", "--alphas", "0", "0.0"], "--alphas lists 0 twice"),
    (["--env-ids", "Hopper-v5", "--alphas", "paper", "-1"], "--alphas takes `paper`, `auto` or numbers >= 0, got '-1'"),
    (["--env-ids", "Hopper-v5", "--alphas", "nan"], "--alphas takes `paper`, `auto` or numbers >= 0, got 'nan'"),
    (["--env-ids", "Hopper-v5", "--retries", "-1"], "--retries must be >= 0, got -1"),
    (["--env-ids", "Hopper-v5", "--max-parallel", "0"], "--max-parallel must be >= 1, got 0"),
    (["--env-ids", "Hopper-v5", "--gpus-per-run", "1.5"], "--gpus-per-run above 1 must be a whole number"),
    (["--env-ids", "Hopper-v5", "--gpus-per-run", "-1"], "--gpus-per-run must be >= 0, got -1.0"),
    (["--preset", "smoke", "--datasets", "hopper_medium-v2.hdf5"],
     "--datasets makes a grid of its own; --preset smoke has its datasets"),
    (["--env-ids", "Hopper-v5", "--", "--seed", "3"], "--seed after -- : the sweep sets it for each run (--seeds)"),
    (["--env-ids", "Hopper-v5", "--", "--run_dir=x"], "--run-dir after -- : the sweep sets it for each run"),
    (["--env-ids", "Hopper-v5", "--", "--offline"], "--offline after -- : the sweep sets it for each run (--datasets)"),
    ([], "nothing to run: give --preset, or --env-ids and/or --datasets"),
    (["--sedes", "1", "--env-ids", "Hopper-v5"], "unknown flag --sedes (did you mean --seeds?)"),  # tyro's box before
    # A number that is none: tyro's box before. Each value of a list, each of a repeated flag, either spelling.
    (["--env-ids", "Hopper-v5", "--seeds", "1", "1.5"], "--seeds takes an integer or None, got '1.5'"),
    (["--env-ids", "Hopper-v5", "--retries", "2", "--retries=x"], "--retries takes an integer, got 'x'"),
    (["--env-ids", "Hopper-v5", "--gpus_per_run", "half"], "--gpus_per_run takes a number, got 'half'"),
    (["--env-ids", "Hopper-v5", "--retries", "None"], "--retries takes an integer, got 'None'"),  # not optional
    # The scripts check what goes after -- before any run starts (each run failed on it alone before).
    (["--scripts", "td3", "redq", "--env-ids", "Hopper-v5", "--", "--total-timestep", "5"],
     "td3_sqt.py refuses the arguments after --: unknown flag --total-timestep (did you mean --total-timesteps?)"),
    (["--scripts", "redq", "--env-ids", "Hopper-v5", "--dry-run", "--", "--utd-ratio", "x"],
     "redq_sqt.py refuses the arguments after --: --utd-ratio takes an integer or None, got 'x'"),
    (["--env-ids", "Hopper-v5", "--address", "127.0.0.1:{port}"],
     "cannot reach a Ray cluster at 127.0.0.1:{port}: connection refused"),
    (["--env-ids", "Hopper-v5", "--address", "nowhere"], "--address must be auto, host:port or ray://host:port"),
]  # fmt: skip


def test_an_unknown_flag_is_named_a_tool_flag_only_where_one_is_meant(capsys, tmp_path):
    """The one flag it begins, else the closest by its letters beyond the "--" every flag shares, if any is close:
    `--max` is --max-parallel (it said --minari), `--auth` none (it said --out)."""
    for given, line in (("--max", "error: unknown flag --max (did you mean --max-parallel?)\n"),
                        ("--auth", "error: unknown flag --auth\n"),
                        ("--d", "error: unknown flag --d\n"),  # begins --datasets, --d4rl-dir, --dry-run: none
                        ("--max_p", "error: unknown flag --max_p (did you mean --max-parallel?)\n")):  # fmt: skip
        assert sweep.main(["--out", str(tmp_path / "out"), given, "1"]) == 2
        assert capsys.readouterr().err == line
    # the `--flag=value` form is named by its flag alone
    assert sweep.main(["--out", str(tmp_path / "out"), "--max=4"]) == 2
    assert capsys.readouterr().err == "error: unknown flag --max (did you mean --max-parallel?)\n"


def assert_one_line_error(err: str, expected: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], err


@pytest.mark.parametrize(("argv", "expected"), BAD_INPUT)
def test_bad_input(capsys, tmp_path, monkeypatch, argv, expected):
    monkeypatch.chdir(tmp_path)
    port = closed_port()
    argv = [a.format(port=port) for a in argv]
    assert sweep.main(["--out", str(tmp_path / "out"), *argv]) == 2
    assert_one_line_error(capsys.readouterr().err, expected.format(port=port))
    assert not (tmp_path / "out").exists()


def test_bad_input_from_the_real_command_line(tmp_path):
    port = closed_port()
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "sweep.py"), "--preset", "smoke", "--address",
                           f"127.0.0.1:{port}", "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines() == [f"error: cannot reach a Ray cluster at 127.0.0.1:{port}: connection refused"]
    assert not (tmp_path / "out").exists()


def test_a_local_ray_has_the_cores_the_sweep_may_use(monkeypatch):
    """A cluster job given 4 cores of a 64-core node (its CPU affinity): the local Ray has 4 CPUs, so 4 runs at
    once, not 64 on those 4 cores."""
    got = {}
    fake = type(sys)("ray")
    fake.init = lambda **kwargs: got.update(kwargs)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 5, 6, 7}, raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    sweep.init(fake, sweep.Args(), None)
    assert (got["address"], got["num_cpus"]) == ("local", 4)


def test_address_auto_without_a_cluster_says_what_to_do(capsys, tmp_path, monkeypatch):
    """ray.init(address="auto") with no Ray running here raises Ray's ConnectionError (its text in Ray 2.61, which
    names its own CLI's --address): the sweep's line keeps it and says how to get a cluster, or to go without."""
    said = ("Could not find any running Ray instance. Please specify the one to connect to by setting `--address` "
            "flag or `RAY_ADDRESS` environment variable.")  # fmt: skip

    def init(**kwargs):
        assert kwargs["address"] == "auto"
        raise ConnectionError(said)

    # A stand-in for ray: a real `auto` would join any Ray running on this machine (another test's, say).
    fake = type(sys)("ray")
    fake.is_initialized, fake.init = lambda: False, init
    monkeypatch.setitem(sys.modules, "ray", fake)
    for name in ("RAY_USAGE_STATS_ENABLED", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"):  # connect's setdefault: undone
        monkeypatch.setenv(name, os.environ.get(name, "0"))
    argv = ["--address", "auto", "--scripts", "td3", "--env-ids", "Hopper-v5", "--alphas", "0", "--seeds", "1",
            "--out", str(tmp_path / "out")]  # fmt: skip
    assert sweep.main(argv) == 2
    assert capsys.readouterr().err == (f"error: cannot connect to Ray at auto: {said} (start one with `ray start "
                                       "--head`, or leave out --address for a local Ray)\n")  # fmt: skip
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("address, error", [("auto", RuntimeError("x")), ("127.0.0.1:6379", ConnectionError("x"))])
def test_a_ray_error_other_than_auto_finding_no_cluster_has_no_hint(address, error, capsys, tmp_path, monkeypatch):
    """The `ray start --head` hint is for `auto` finding no cluster (a ConnectionError) only."""

    def init(**kwargs):
        raise error

    fake = type(sys)("ray")
    fake.is_initialized, fake.init = lambda: False, init
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.setattr(sweep, "probe", lambda address: None)  # host:port: as if it answered
    for name in ("RAY_USAGE_STATS_ENABLED", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"):
        monkeypatch.setenv(name, os.environ.get(name, "0"))
    argv = ["--address", address, "--scripts", "td3", "--env-ids", "Hopper-v5", "--alphas", "0", "--seeds", "1",
            "--out", str(tmp_path / "out")]  # fmt: skip
    assert sweep.main(argv) == 2
    assert capsys.readouterr().err == f"error: cannot connect to Ray at {address}: x\n"


def test_sweep_help_says_the_defaults_none_stands_for(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")
    with pytest.raises(SystemExit) as exc:
        sweep.main(["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    for said in ("td3 td7 maxmin redq; with a preset, the part of it to run (default: all four)",
                 "numbers (0: the base algorithm) (default: paper 0)",
                 "seeds of every setting (five, as the paper) (default: 1 2 3 4 5; smoke: 1 2)",
                 "a path every node shares) (default: sweeps/<preset>, or sweeps/grid)"):  # fmt: skip
        assert said in text, said


# --- real sweeps on a local Ray ------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_ray_s_own_messages_only_with_verbose(tmp_path):
    """A local Ray started for the sweep, in a home with no Ray token yet (Ray's C++ core then logs
    that it wrote one to stderr): hidden, the sweep's error is its one line; shown with --verbose."""
    argv = [sys.executable, str(ROOT / "tools" / "sweep.py"), "--env-ids", "Hopper-v5", "--gpus-per-run", "0.5"]
    error = "error: --gpus-per-run 0.5, but the Ray cluster has no GPU"
    for verbose in (False, True):
        home = tmp_path / f"home_{verbose}"
        home.mkdir()
        out = tmp_path / f"out_{verbose}"
        done = subprocess.run([*argv, "--out", str(out), *(["--verbose"] if verbose else [])], capture_output=True,
                              text=True, timeout=120, env={**os.environ, "HOME": str(home)})  # fmt: skip
        assert done.returncode == 2 and not out.exists()
        assert (home / ".ray" / "auth_token").is_file()  # Ray wrote its token, and said so ...
        said = "authentication token" in done.stdout + done.stderr
        assert said == verbose  # ... only when asked
        if not verbose:
            assert done.stdout == "" and done.stderr == error + "\n"
        assert done.stderr.splitlines()[-1] == error


# Under xdist (-n 2) the tests that start Ray share one worker: two local Rays of 2 CPUs each, on
# 2 cores, would change the timing the Ctrl-C test's signal relies on.
RAY = pytest.mark.xdist_group("ray")


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray of 2 CPUs, on loopback, for every in-process sweep of this file (a start costs
    seconds); the sweep uses a Ray that is already up."""
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # bind to 127.0.0.1
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import logging

    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level=logging.ERROR, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.mark.slow
@RAY
def test_gpus_per_run_without_a_gpu(local_ray, capsys, tmp_path):
    assert sweep.main(["--env-ids", "Hopper-v5", "--gpus-per-run", "0.5", "--out", str(tmp_path / "out")]) == 2
    assert_one_line_error(capsys.readouterr().err, "--gpus-per-run 0.5, but the Ray cluster has no GPU")
    assert not (tmp_path / "out").exists()


def grid_argv(out: Path, *extra: str) -> list[str]:
    return ["--scripts", "td3", "maxmin", "--env-ids", "Hopper-v5", "--alphas", "paper", "0", "--seeds", "1", "2",
            "--max-parallel", "2", "--out", str(out), "--", "--total-timesteps", "200", *TINY, *extra]  # fmt: skip


NAMES = [f"{s}/Hopper-v5/alpha_{a}/seed_{seed}" for s in ("td3", "maxmin") for a in ("paper", "0") for seed in (1, 2)]


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under `root` but sweep.json: (size, modification time)."""
    files = (p for p in root.rglob("*") if p.is_file() and p.name != "sweep.json")
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in files}


def runs_touched(before: dict, after: dict) -> set[str]:
    """The runs whose directory or log differs between two snapshots."""
    changed = {k for k in before.keys() | after.keys() if before.get(k) != after.get(k)}
    return {"/".join(k.removeprefix("logs/").removesuffix(".log").split("/")[:4]) for k in changed}


@pytest.fixture(scope="module")
def first_sweep(local_ray, tmp_path_factory):
    """2 scripts x 2 seeds x {paper, 0}, 200 steps each, on the 2-CPU Ray: exit code and output."""
    out = tmp_path_factory.mktemp("sweep") / "out"
    return out, sweep.main(grid_argv(out))


@pytest.mark.slow
@RAY
def test_sweep_makes_every_run_with_complete_outputs(first_sweep, local_ray):
    out, code = first_sweep
    assert code == 0
    record = json.loads((out / "sweep.json").read_text())
    assert {e["node_id"] for e in record["runs"].values()} == {n["NodeID"] for n in local_ray.nodes()}  # the one
    assert record["status"] == "done" and record["summary"]["done"] == 8
    assert record["grid"]["alphas"] == ["paper", "0"] and record["grid"]["seeds"] == [1, 2]
    assert sorted(record["runs"]) == sorted(NAMES)
    for name in NAMES:
        entry = record["runs"][name]
        assert (entry["state"], entry["attempts"], entry["exit_code"], entry["action"]) == ("done", 1, 0, "new")
        run_dir = out / name
        assert entry["dir"] == name and entry["log"] == f"logs/{name}.log"
        assert [int(r["step"]) for r in read_csv(run_dir / "evaluations.csv")] == [0, 100, 200]
        config = json.loads((run_dir / "config.json").read_text())
        script, _, alpha, seed = name.split("/")
        # alpha "paper": the script's own Table 6 value (Hopper 0.01); "0": the base algorithm.
        assert config["args"]["alpha"] == (0.01 if alpha == "alpha_paper" else 0.0)
        assert config["args"]["seed"] == int(seed.removeprefix("seed_")) and config["args"]["total_timesteps"] == 200
        assert config["args"]["torch_threads"] == 1 and config["args"]["t_switch"] == 150
        assert config["script"] == SCRIPT_FILES[script]
        assert any(p.name.startswith("events.out.tfevents") for p in run_dir.iterdir())
        log = (out / entry["log"]).read_text()
        assert log.startswith("=== attempt 1 (new) on ") and f"\n=== {entry['command']}\n" in log
        assert log.rstrip().split("\n")[-1].startswith("=== exit code 0 after ")


@pytest.mark.slow
@RAY
def test_the_same_command_again_starts_nothing(first_sweep, capsys, monkeypatch):
    out, _ = first_sweep
    before = snapshot(out)
    capsys.readouterr()
    monkeypatch.setattr(sweep, "connect", lambda *_: pytest.fail("Ray started for a sweep with nothing to run"))
    assert sweep.main(grid_argv(out)) == 0
    assert "8 runs (8 already done)" in capsys.readouterr().out
    assert snapshot(out) == before
    assert {e["attempts"] for e in json.loads((out / "sweep.json").read_text())["runs"].values()} == {1}


@pytest.mark.slow
@RAY
def test_a_failing_run_is_retried_and_reported(local_ray, tmp_path, capsys):
    # A learning rate of 1e30 makes TD3 diverge (exit 3) before its first checkpoint: each try starts again.
    out = tmp_path / "out"
    argv = ["--scripts", "td3", "--env-ids", "Hopper-v5", "--alphas", "0", "--seeds", "1", "--out", str(out),
            "--", "--total-timesteps", "200", *TINY, "--learning-rate", "1e30"]  # fmt: skip
    assert sweep.main(argv) == 1
    stdout = capsys.readouterr().out
    entry = json.loads((out / "sweep.json").read_text())["runs"]["td3/Hopper-v5/alpha_0/seed_1"]
    assert (entry["state"], entry["attempts"], entry["exit_code"], entry["error"]) == ("failed", 2, 3, "exit code 3")
    log = out / entry["log"]
    assert f"failed   td3/Hopper-v5/alpha_0/seed_1 (exit code 3); trying again, log: {log}" in stdout.splitlines()
    assert f"  failed: td3/Hopper-v5/alpha_0/seed_1 (exit code 3, 2 attempts), log: {log}" in stdout.splitlines()
    assert log.read_text().count("=== exit code 3 ") == 2 and log.read_text().count("diverged: ") == 2


@pytest.mark.slow
@RAY
def test_a_damaged_run_is_repeated_alone(first_sweep, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(first_sweep[0], out)
    damaged = "maxmin/Hopper-v5/alpha_0/seed_2"
    csv = out / damaged / "evaluations.csv"
    csv.write_text("".join(csv.read_text().splitlines(keepends=True)[:-1]))  # its last row lost
    before = snapshot(out)
    # The run's final checkpoint is there, so the sweep tries --resume first; the script refuses it
    # (its evaluations.csv no longer matches the checkpoint: exit 2, nothing changed), and the run
    # starts again from step 0, without using up a retry (there are none here).
    assert [(a, n) for a, n, _ in dry_run(capsys, grid_argv(out)) if a != "done"] == [("resume", damaged)]
    assert sweep.main(["--retries", "0", *grid_argv(out)]) == 0
    assert runs_touched(before, snapshot(out)) == {damaged}
    assert [int(r["step"]) for r in read_csv(csv)] == [0, 100, 200]
    entry = json.loads((out / "sweep.json").read_text())["runs"][damaged]
    assert (entry["state"], entry["attempts"], entry["action"], entry["exit_code"]) == ("done", 3, "restart", 0)
    log = (out / entry["log"]).read_text()
    assert [line.split(" on ")[0] for line in log.splitlines() if line.startswith("=== attempt ")] == [
        "=== attempt 1 (new)", "=== attempt 2 (resume)", "=== attempt 3 (restart)"]  # fmt: skip
    assert (
        "=== exit code 2 " in log and "evaluations.csv's evaluation 3 is missing, checkpoint.pt's is at step 200" in log
    )


@pytest.mark.slow
@RAY
def test_a_resume_refused_as_still_going_never_empties_the_run(first_sweep, tmp_path, capsys):
    """An earlier attempt's script still holds the run (an orphan past STOP_TIMEOUT_S): its --resume is refused,
    and the restart that a refused checkpoint gets would empty the directory under it. It fails instead."""
    import fcntl

    out = tmp_path / "out"
    shutil.copytree(first_sweep[0], out)
    held = "td3/Hopper-v5/alpha_0/seed_1"
    csv = out / held / "evaluations.csv"
    csv.write_text("".join(csv.read_text().splitlines(keepends=True)[:-1]))  # unfinished: the sweep resumes it
    before = {k: v for k, v in snapshot(out).items() if not k.startswith("logs/")}
    fd = os.open(out / held, os.O_RDONLY)  # as the orphaned script holds it
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        assert sweep.main(["--retries", "0", *grid_argv(out)]) == 1
    finally:
        os.close(fd)
    assert runs_touched(before, {k: v for k, v in snapshot(out).items() if not k.startswith("logs/")}) == set()
    entry = json.loads((out / "sweep.json").read_text())["runs"][held]
    assert (entry["state"], entry["action"], entry["exit_code"]) == ("failed", "resume", 2)
    assert entry["error"] == (f"exit code 2: --resume {out / held}: the run is still going in another process; "
                              "stop it first")  # fmt: skip


@pytest.mark.slow
@RAY
def test_rerun_with_other_arguments_is_refused(first_sweep, capsys):
    out, _ = first_sweep
    assert sweep.main(["--dry-run", *grid_argv(out, "--gamma", "0.9")]) == 2
    err = capsys.readouterr().err
    assert_one_line_error(err, "was run with other arguments (then: ")
    assert "; now: " in err and "--gamma 0.9)" in err  # both, to compare


@pytest.mark.slow
@RAY
def test_a_run_that_refuses_its_input_fails_once_saying_why_and_the_others_go_on(local_ray, tmp_path, capsys,
                                                                                 d4rl_hdf5):  # fmt: skip
    # A dataset file that is not HDF5 passes the sweep's checks (it is there, and the flags after -- are
    # good) and fails its run at the start (exit 2), which a retry would repeat: the default --retries 1
    # is not spent on it. (A flag a script does not take is the sweep's own one line now, before any run.)
    broken, out = tmp_path / "hopper_broken-v2.hdf5", tmp_path / "out"
    broken.write_text("not HDF5")
    argv = ["--scripts", "td3", "--datasets", str(d4rl_hdf5), str(broken), "--alphas", "0", "--seeds", "1",
            "--out", str(out), "--", "--total-timesteps", "200", *TINY]  # fmt: skip
    assert sweep.main(argv) == 1
    stdout = capsys.readouterr().out
    record = json.loads((out / "sweep.json").read_text())
    bad, good = (record["runs"][f"td3/{name}/alpha_0/seed_1"] for name in ("hopper_broken-v2", "hopper_medium-v2"))
    said = f"exit code 2: dataset {broken}: not a readable HDF5 file"
    assert (bad["state"], bad["attempts"], bad["exit_code"]) == ("failed", 1, 2) and bad["error"].startswith(said)
    assert (good["state"], good["attempts"], good["exit_code"]) == ("done", 1, 0)
    assert record["status"] == "failed" and record["summary"]["failed"] == 1 and record["summary"]["done"] == 1
    log = out / bad["log"]
    assert f"  failed: td3/hopper_broken-v2/alpha_0/seed_1 ({bad['error']}, 1 attempt), log: {log}" in stdout
    assert log.read_text().count("=== exit code 2 ") == 1 and "not a readable HDF5 file" in log.read_text()
    assert not (out / "td3/hopper_broken-v2").exists()  # the script stopped before making its run directory
    assert [int(r["step"]) for r in read_csv(out / "td3/hopper_medium-v2/alpha_0/seed_1/evaluations.csv")] == [
        0, 100, 200]  # fmt: skip


def sqt_processes(marker: str) -> list[int]:
    """Processes whose command line mentions `marker` (this test's output directory)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and marker in (proc / "cmdline").read_bytes().decode(errors="replace"):
                pids.append(int(proc.name))
        except OSError:
            pass
    return pids


@pytest.mark.slow
@RAY
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_run_whose_ray_worker_dies_is_resumed_from_the_checkpoint_of_its_sigterm(local_ray, tmp_path):
    """`kill -9` of the Ray worker under a run: the kernel SIGTERMs the run (PR_SET_PDEATHSIG), which writes its
    checkpoint; the retry waits for it to end (it holds the run's lock file) and resumes, not starts over."""
    out = tmp_path / "out"
    argv = ["--scripts", "td3", "--env-ids", "Hopper-v5", "--alphas", "0", "--seeds", "1", "--out", str(out),
            "--", "--total-timesteps", "1000", *TINY, "--checkpoint-freq", "100000"]  # fmt: skip
    command = [sys.executable, str(ROOT / "tools" / "sweep.py"), *argv]
    proc = subprocess.Popen(command, cwd=tmp_path, start_new_session=True, stdout=subprocess.PIPE, text=True)
    csv = out / "td3/Hopper-v5/alpha_0/seed_1/evaluations.csv"
    deadline = time.time() + 120
    while not (csv.exists() and csv.read_text().count("\n") >= 3) and time.time() < deadline:
        time.sleep(0.2)  # evaluated at steps 0 and 100: training
    (script,) = [pid for pid in sqt_processes(str(out)) if b"td3_sqt.py" in Path(f"/proc/{pid}/cmdline").read_bytes()]
    worker = int(Path(f"/proc/{script}/stat").read_text().rsplit(")", 1)[1].split()[1])  # the script's parent
    os.kill(worker, signal.SIGKILL)
    stdout, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, stdout
    entry = json.loads((out / "sweep.json").read_text())["runs"]["td3/Hopper-v5/alpha_0/seed_1"]
    assert (entry["state"], entry["attempts"], entry["action"]) == ("done", 2, "resume")
    log = (out / entry["log"]).read_text()
    assert "interrupted by SIGTERM at step " in log and "checkpoint written" in log
    assert [int(r["step"]) for r in read_csv(csv)] == list(range(0, 1001, 100))  # no row repeated or lost


@pytest.mark.slow
@RAY
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_stops_the_runs_cleanly_and_the_same_command_continues(
    local_ray, tmp_path, capsys, signum, code
):
    """Ctrl-C (SIGINT to the terminal's process group) or a scheduler's SIGTERM (to the sweep alone)."""
    out = tmp_path / "out"
    argv = ["--scripts", "td3", "--env-ids", "Hopper-v5", "--alphas", "0", "--seeds", "1", "2", "--out", str(out),
            "--", "--total-timesteps", "1000", *TINY]  # fmt: skip
    # Its own process group, as a terminal's foreground job: Ctrl-C is SIGINT to the whole group. A
    # handled SIGINT here resets to the default in the child: were this pytest started in the
    # background (`pytest &` ignores SIGINT), the sweep would inherit the ignoring and never see it.
    # The SIGTERM case is a scheduler's batch script, which starts the sweep in the background, SIGINT ignored
    # (and so in Ray's workers, where ray.cancel's interrupt then did nothing: the runs trained on to the end).
    handler = signal.default_int_handler if signum == signal.SIGINT else signal.SIG_IGN
    previous = signal.signal(signal.SIGINT, handler)
    try:
        proc = subprocess.Popen([sys.executable, str(ROOT / "tools" / "sweep.py"), *argv], cwd=tmp_path,
                                start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)  # fmt: skip
    finally:
        signal.signal(signal.SIGINT, previous)
    csvs = [out / f"td3/Hopper-v5/alpha_0/seed_{s}/evaluations.csv" for s in (1, 2)]
    deadline = time.time() + 120
    while not all(c.exists() and c.read_text().count("\n") >= 2 for c in csvs) and time.time() < deadline:
        time.sleep(0.2)  # both runs evaluated at step 0 and are training
    os.killpg(proc.pid, signum) if signum == signal.SIGINT else os.kill(proc.pid, signum)
    stdout, stderr = proc.communicate(timeout=180)
    assert proc.returncode == code and "Traceback" not in stderr, stderr
    assert "stopping 2 running runs" in stdout and "interrupted: run the same command again" in stderr
    assert sqt_processes(str(out)) == []  # no run left behind
    record = json.loads((out / "sweep.json").read_text())
    assert record["status"] == "interrupted" and record["summary"]["interrupted"] == 2
    for entry in record["runs"].values():
        assert (entry["state"], entry["exit_code"]) == ("interrupted", 143)  # SIGTERM'd: they checkpoint
        assert (out / entry["log"]).read_text().rstrip().split("\n")[-1].startswith("=== exit code 143 ")
        assert entry["last_step"] is not None and entry["last_step"] < 1000
        assert (out / entry["dir"] / "checkpoint.pt").is_file()  # written on the SIGTERM
    assert [a for a, _, _ in dry_run(capsys, argv)] == ["resume", "resume"]
    assert sweep.main(argv) == 0
    record = json.loads((out / "sweep.json").read_text())
    for csv in csvs:
        entry = record["runs"][f"td3/Hopper-v5/alpha_0/{csv.parent.name}"]
        assert (entry["state"], entry["attempts"], entry["action"]) == ("done", 2, "resume")
        assert [int(r["step"]) for r in read_csv(csv)] == list(range(0, 1001, 100))  # no row repeated or lost


def test_a_dry_run_into_a_pipe_closed_early_exits_without_a_traceback(tmp_path):
    """`sweep.py --dry-run | head -3`: head leaves, and the rest of the plan met a BrokenPipeError traceback."""
    read, write = os.pipe()
    os.close(read)  # the reader has gone before the first write: every write fails
    try:
        command = [sys.executable, str(ROOT / "tools" / "sweep.py"), "--preset", "smoke", "--dry-run", "--out",
                   str(tmp_path / "out")]  # fmt: skip
        done = subprocess.run(command, stdout=write, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write)
    assert (done.returncode, done.stderr) == (1, "")
