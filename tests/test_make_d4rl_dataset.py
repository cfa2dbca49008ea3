"""tools/make_d4rl_dataset.py: the file it writes is D4RL's layout, replays exactly in the
environment it came from, and goes through the scripts' offline path (load_offline_dataset and a
short td3_sqt.py --offline run); its default names let the scripts infer the environment, in a
folder git ignores; the command it prints runs with SQT acting; bad input is one line and exit code
2 with nothing written."""

from __future__ import annotations

import importlib.util
import json
import shlex
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
from conftest import ROOT, read_csv

import common

sys.path.insert(0, str(ROOT / "tools"))  # the tool imports cli.py by name
SPEC = importlib.util.spec_from_file_location("make_d4rl_dataset", ROOT / "tools" / "make_d4rl_dataset.py")
tool = importlib.util.module_from_spec(SPEC)
sys.modules["make_d4rl_dataset"] = tool  # dataclasses look their module up here
SPEC.loader.exec_module(tool)

STEPS, LIMIT, SEED = 400, 30, 3  # short episodes: the file holds both terminations and time limits


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "hopper_random-small.hdf5"
    tool.main(["--steps", str(STEPS), "--max-episode-steps", str(LIMIT), "--seed", str(SEED), "--out", str(path)])
    return path


def read(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        return {key: f[key][()] for key in f}


def test_file_is_d4rl_layout_and_replays_in_its_environment(dataset: Path) -> None:
    data = read(dataset)
    assert set(data) == {"observations", "actions", "rewards", "terminals", "timeouts"}
    assert data["observations"].shape == (STEPS, 11) and data["actions"].shape == (STEPS, 3)
    assert data["rewards"].shape == data["terminals"].shape == data["timeouts"].shape == (STEPS,)
    assert {data[k].dtype for k in ("observations", "actions", "rewards")} == {np.dtype(np.float32)}
    assert data["terminals"].dtype == data["timeouts"].dtype == np.dtype(bool)
    assert not (data["terminals"] & data["timeouts"]).any()
    assert data["terminals"][-1] or data["timeouts"][-1]  # the rollout's end closes its last episode
    # Stepping Hopper-v4 with the file's actions (first reset seeded, later ones continuing its
    # generator) gives back every row: observations are the states the actions were taken in.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        env = gym.make("Hopper-v4", max_episode_steps=LIMIT)
    obs, _ = env.reset(seed=SEED)
    limits, length, longest = 0, 0, 0
    for i in range(STEPS):
        np.testing.assert_array_equal(data["observations"][i], obs.astype(np.float32))
        obs, reward, terminated, truncated, _ = env.step(data["actions"][i])
        assert data["rewards"][i] == np.float32(reward) and data["terminals"][i] == terminated
        length += 1
        if i < STEPS - 1:  # the last row is a timeout whatever the env said: the file ends there
            assert data["timeouts"][i] == (truncated and not terminated)
            limits += truncated and not terminated
        if terminated or truncated:
            obs, _ = env.reset()
            longest, length = max(longest, length), 0
    env.close()
    assert longest == LIMIT and limits > 0 and data["terminals"].sum() > 0  # both kinds of episode end


def test_file_goes_through_the_offline_path(dataset: Path, tmp_path: Path) -> None:
    import td3_sqt

    data = read(dataset)
    loaded = common.load_offline_dataset(str(dataset))
    # qlearning_dataset's rows: not those at a time limit, and not the file's last.
    assert len(loaded) == STEPS - int(data["timeouts"].sum()) - (not data["timeouts"][-1])
    result = td3_sqt.train(td3_sqt.Args(offline=True, dataset=str(dataset), total_timesteps=20, eval_freq=10,
                                        eval_episodes=1, run_dir=str(tmp_path / "run")))  # fmt: skip
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["args"]["env_id"] == "Hopper-v4"  # inferred from the file's name
    assert config["dataset"]["transitions"] == len(loaded)
    rows = read_csv(result["run_dir"] / "evaluations.csv")
    assert [int(r["step"]) for r in rows] == [0, 10, 20]
    for r in rows:  # D4RL's Hopper normalization: random -20.272305, expert 3234.3
        expected = 100 * (float(r["return_mean"]) + 20.272305) / (3234.3 + 20.272305)
        assert float(r["normalized_score"]) == pytest.approx(expected, abs=1e-3)


@pytest.mark.parametrize(
    ("env_id", "name", "command_env_id"),
    [
        ("Hopper-v4", "data/hopper_random-small.hdf5", None),  # the scripts infer Hopper-v4 from the name
        ("Walker2d-v4", "data/walker2d_random-small.hdf5", None),
        ("HalfCheetah-v5", "data/halfcheetah_random-small.hdf5", "HalfCheetah-v5"),  # the name would give v4
        ("Pendulum-v1", "data/pendulum_random-small.hdf5", "Pendulum-v1"),  # no D4RL family: --env-id
    ],
)
def test_default_names_and_the_command_to_try(env_id: str, name: str, command_env_id: str | None) -> None:
    assert tool.default_out(env_id) == name
    expected = f"python {ROOT / 'td3_sqt.py'} --offline --dataset {name}"  # the tests run in a folder of their own
    expected += f" --env-id {command_env_id}" if command_env_id else ""
    expected += " --total-timesteps 2000 --t-switch 1000 --eval-freq 1000 --eval-episodes 2"  # SQT from step 1,000
    assert tool.try_command(name, env_id) == expected
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(ROOT)
        assert tool.try_command(name, env_id) == expected.replace(str(ROOT / "td3_sqt.py"), "td3_sqt.py")


def test_the_default_file_goes_where_git_does_not_see_it() -> None:
    folder = Path(tool.default_out("Hopper-v4")).parent
    ignored = subprocess.run(["git", "check-ignore", "-q", f"{folder}/hopper_random-small.hdf5"], cwd=ROOT)
    assert folder == Path("data") and ignored.returncode == 0  # 0: ignored by the repository's .gitignore


@pytest.mark.slow
def test_the_command_to_try_runs_with_sqt_acting(dataset: Path, in_tmp) -> None:
    """The printed command, as printed (with this file): 2,000 gradient steps, SQT's alpha in force
    from step 1,000 on (the paper's 0.01 for TD3 on Hopper), and no warning that SQT never acts."""
    command = shlex.split(tool.try_command(str(dataset), "Hopper-v4"))
    assert command[:2] == ["python", str(ROOT / "td3_sqt.py")]  # from this test's own folder
    done = subprocess.run([sys.executable, str(ROOT / "td3_sqt.py"), *command[2:], "--run-dir", "run"],
                          capture_output=True, text=True)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "t_switch 1,000 (command line)" in done.stdout and "SQT never acts" not in done.stderr
    rows = read_csv(Path("run") / "evaluations.csv")
    assert [(int(r["step"]), float(r["alpha"])) for r in rows] == [(0, 0.0), (1000, 0.0), (2000, 0.01)]


def test_default_output_and_its_report(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    tool.main(["--env-id", "Pendulum-v1", "--steps", "250"])  # Pendulum: 200-step episodes, no terminations
    out = capsys.readouterr().out.splitlines()
    assert [p.name for p in tmp_path.iterdir()] == ["data"]  # nothing beside the default folder
    data = read(tmp_path / "data" / "pendulum_random-small.hdf5")
    assert data["timeouts"].nonzero()[0].tolist() == [199, 249] and not data["terminals"].any()
    returns = [float(data["rewards"][:200].sum()), float(data["rewards"][200:].sum())]
    assert out[0] == ("wrote 250 steps of Pendulum-v1 (uniform random actions, seed 0): 2 episodes, 0 ended by "
                      "termination, 1 by the time limit, the last cut by --steps; mean return of the whole "
                      f"episodes {returns[0]:.1f} -> data/pendulum_random-small.hdf5")  # fmt: skip
    assert out[1] == "try: " + tool.try_command("data/pendulum_random-small.hdf5", "Pendulum-v1")


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--steps", "1"], "--steps must be >= 2"),
        (["--max-episode-steps", "1"], "--max-episode-steps must be >= 2"),
        (["--out", "data.txt"], "--out data.txt: give a file name ending in .hdf5 (as D4RL's files) or .h5"),
        (["--env-id", "NoSuchEnv-v0"], "--env-id NoSuchEnv-v0: unknown or unavailable environment"),
        (["--env-id", "CartPole-v1"], "--env-id CartPole-v1 has action space Discrete(2); the scripts need a bounded"),
        (["--out", "taken.hdf5"], "--out taken.hdf5 exists; --overwrite replaces it"),
        (["--steps", "1e5"], "--steps takes an integer, got '1e5'"),  # tyro's box before, as for the two below
        (["--max_episode_steps=x"], "--max_episode_steps takes an integer or None, got 'x'"),
        (["--step", "500"], "unknown flag --step (did you mean --steps?)"),
    ],
)
def test_bad_input(argv: list[str], expected: str, tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "taken.hdf5").write_text("a file of the user's")
    with pytest.raises(SystemExit) as exc:
        tool.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {expected}") and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.hdf5"]  # nothing written
    assert (tmp_path / "taken.hdf5").read_text() == "a file of the user's"
