"""Long runs, on all four scripts: a run interrupted at T/2 and resumed is the straight run bit for
bit (its evaluations.csv but for wall time, and its final checkpoint: networks, optimizers, buffer,
every random stream), whether the interruption is a crash after a periodic checkpoint, a real
SIGTERM to a subprocess, or Ctrl-C; a finished run extends to a larger --total-timesteps as if run
straight; bad --resume inputs are the one-line error with nothing changed; a NaN stops the run
with exit 3 and the last good checkpoint.

The environment is Hopper-v5 behind tests/sqt_test_envs.py, whose hooks pause, signal, crash or
return a NaN at a chosen step. The schedules put T/2 inside an episode, after learning_starts and
before t_switch (the switch comes after it), and for TD7 between two episodes of a three-episode
policy assessment; `test_the_midpoint_is_inside_an_episode_before_t_switch` checks that on the checkpoint."""

from __future__ import annotations

import contextlib
import csv
import errno
import fcntl
import importlib
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ROOT, SCRIPTS, read_csv, read_scalars, write_d4rl_hdf5

import common
import td3_sqt

ENV_ID = "sqt_test_envs:HookedHopper-v0"
# Per script: T and a schedule for T/2 as above (eval_freq divides T/2, so an extended run
# evaluates at the same steps as a straight one).
EXACT = {
    "td3_sqt": dict(total_timesteps=600, learning_starts=200, t_switch=400, alpha=0.5, batch_size=64),
    "td7_sqt": dict(total_timesteps=500, learning_starts=100, t_switch=350, alpha=0.5, hidden_dim=32, zs_dim=32,
                    batch_size=32, steps_before_checkpointing=20, max_eps_when_checkpointing=3, reset_weight=0.0),
    "maxmin_sqt": dict(total_timesteps=400, learning_starts=120, t_switch=300, batch_size=16, utd_ratio=2),
    "redq_sqt": dict(total_timesteps=400, learning_starts=100, t_switch=300, batch_size=16, num_q=4, utd_ratio=2),
}  # fmt: skip
COMMON = dict(env_id=ENV_ID, eval_freq=50, eval_episodes=1)
# What may differ between a straight and a resumed run's checkpoints: wall-clock time, and the
# settings that do not change results (the directory, the checkpoint schedule, --resume itself).
UNEQUAL = {"elapsed_s", "eval_time_s", "run_dir", "checkpoint_freq", "resume"}


def settings(name: str, **changes) -> dict:
    return {**COMMON, **EXACT[name], **changes}


def half(name: str) -> int:
    return EXACT[name]["total_timesteps"] // 2


def as_argv(kwargs: dict) -> list[str]:
    return [arg for key, value in kwargs.items() for arg in (common.flag(key), str(value))]


def hook(monkeypatch, spec: str) -> None:
    monkeypatch.setenv("SQT_TEST_HOOK", spec)


def eval_rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "evaluations.csv") as f:
        return [{k: v for k, v in row.items() if k != "wall_time_s"} for row in csv.DictReader(f)]


def load(run_dir: Path) -> dict:
    return torch.load(run_dir / common.CHECKPOINT, weights_only=True)


def assert_same_state(a, b, path: str = "checkpoint") -> None:
    """Equal, tensors bit for bit (torch.equal, same dtype), but for the UNEQUAL keys."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert set(a) == set(b), path
        for key in a:
            if key not in UNEQUAL:
                assert_same_state(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_state(x, y, f"{path}[{i}]")
    else:
        assert a == b or (a != a and b != b), (path, a, b)  # NaN == NaN here


def assert_same_run(run_dir: Path, straight: Path) -> None:
    assert eval_rows(run_dir) == eval_rows(straight)
    assert_same_state(load(run_dir), load(straight))


@pytest.fixture(params=SCRIPTS, scope="module")
def name(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def algo(name):
    return importlib.import_module(name)


@pytest.fixture(scope="module")
def straight_runs(tmp_path_factory):
    """`straight_runs(name)`: the run dir of script `name`'s straight run to T, one checkpoint at
    the end, made once per module."""
    made = {}

    def run(name: str) -> Path:
        if name not in made:
            run_dir = tmp_path_factory.mktemp("straight") / name
            module = importlib.import_module(name)
            module.train(module.Args(**settings(name, checkpoint_freq=EXACT[name]["total_timesteps"]),
                                     run_dir=str(run_dir)))  # fmt: skip
            made[name] = run_dir
        return made[name]

    return run


# --- a real SIGTERM to a subprocess, then `python X.py --resume DIR` ------------------------------
def sigterm_then_resume(name: str, folder: Path) -> dict:
    """Start the script, SIGTERM it while its env is paused at step T/2, then resume it to the end."""
    run_dir, out = folder / "run", {}
    env = {**os.environ, "PYTHONPATH": str(ROOT / "tests"), "SQT_TEST_HOOK": f"pause:{half(name)}:{folder}"}
    script = str(ROOT / f"{name}.py")
    argv = as_argv(settings(name, checkpoint_freq=EXACT[name]["total_timesteps"])) + ["--run-dir", str(run_dir)]
    proc = subprocess.Popen([sys.executable, script, *argv], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    try:
        while not (folder / "paused").exists() and proc.poll() is None:
            threading.Event().wait(0.02)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        (folder / "signalled").touch()
        _, out["stop_stderr"] = proc.communicate(timeout=300)
        out["stop_rc"] = proc.returncode
        out["stopped"] = load(run_dir) if (run_dir / common.CHECKPOINT).exists() else None
        env.pop("SQT_TEST_HOOK")
        done = subprocess.run([sys.executable, script, "--resume", str(run_dir)], env=env, capture_output=True,
                              text=True, timeout=300)  # fmt: skip
        out["resume_rc"], out["resume_stderr"] = done.returncode, done.stderr
    finally:
        if proc.poll() is None:
            proc.kill()
    out["run_dir"] = run_dir
    return out


# The real signal and `main` are common.py's, the same for every script: TD3's loop and TD7's (its
# bursts) take them as subprocesses; each script's own stop is in-process (the Ctrl-C test below).
SIGTERMED = ["td3_sqt", "td7_sqt"]


@pytest.fixture(scope="module")
def sigterm_runs(tmp_path_factory):
    """The SIGTERM-and-resume subprocesses, started together in threads by the first test that asks
    for them: they run mostly on the core the in-process tests leave idle."""
    results, threads = {}, []
    for script in SIGTERMED:
        folder = tmp_path_factory.mktemp(f"sigterm_{script}")

        def work(script=script, folder=folder):
            results[script] = sigterm_then_resume(script, folder)

        threads.append(threading.Thread(target=work))
        threads[-1].start()
    yield lambda script: (threads[SIGTERMED.index(script)].join(), results[script])[1]
    for thread in threads:
        thread.join()


@pytest.mark.slow
@pytest.mark.parametrize("name", SIGTERMED)
def test_sigterm_to_a_subprocess_then_resume_is_the_straight_run(name, sigterm_runs, straight_runs):
    out = sigterm_runs(name)
    assert out["stop_rc"] == 143, out["stop_stderr"]
    assert out["stop_stderr"].strip().splitlines()[-1] == (
        f"interrupted by SIGTERM at step {half(name)}: checkpoint written; continue with "
        f"`python {shlex.quote(str(ROOT / f'{name}.py'))} --resume {out['run_dir']}`"  # the script as started
    )
    assert out["stopped"]["step"] == half(name)  # the step the signal came in, not a periodic one
    assert out["resume_rc"] == 0, out["resume_stderr"]
    straight = straight_runs(name)
    assert_same_run(out["run_dir"], straight)
    # TensorBoard goes on from the checkpoint: every episode and evaluation logged once, as straight.
    scalars, expected = read_scalars(out["run_dir"]), read_scalars(straight)
    for tag in ("charts/episodic_return", "charts/eval_return", "charts/q_bias"):
        assert scalars[tag] == expected[tag], tag


@pytest.mark.slow
@pytest.mark.parametrize("name", SIGTERMED)
def test_the_midpoint_is_inside_an_episode_before_t_switch(name, sigterm_runs):
    state = sigterm_runs(name)["stopped"]
    loop, args = state["loop"], state["args"]
    assert args["learning_starts"] < state["step"] < args["t_switch"] < args["total_timesteps"]
    assert loop["episode_length"] > 0 and len(loop["episode"]["actions"]) == loop["episode_length"]
    if name == "td7_sqt":  # inside a policy assessment of 3 episodes, with some already played
        assessing = loop["checkpointer"]
        assert loop["allow_train"] and assessing["max_eps_before_update"] == 3
        assert 0 < assessing["eps_since_update"] < 3


# --- in-process: a crash after a periodic checkpoint, an extension, Ctrl-C ------------------------
def test_crash_after_a_periodic_checkpoint_then_resume_is_the_straight_run(name, algo, tmp_path, monkeypatch,
                                                                           straight_runs):  # fmt: skip
    run_dir, t = tmp_path / "run", half(name)
    hook(monkeypatch, f"crash:{t + 75}")  # after the evaluation at T/2 + 50, which resuming drops
    with pytest.raises(RuntimeError, match="crash"):
        algo.train(algo.Args(**settings(name, checkpoint_freq=t), run_dir=str(run_dir)))
    assert load(run_dir)["step"] == t
    assert int(eval_rows(run_dir)[-1]["step"]) == t + 50
    result = algo.train(common.resume_args(algo.Args, run_dir, f"{name}.py"))
    straight = straight_runs(name)
    assert_same_run(run_dir, straight)
    assert [e["step"] for e in result["evaluations"]] == [int(r["step"]) for r in eval_rows(straight)]
    # TensorBoard purged what the crashed run logged after its checkpoint (the evaluation at T/2 + 50).
    assert read_scalars(run_dir)["charts/eval_return"] == read_scalars(straight)["charts/eval_return"]


@pytest.mark.slow
@pytest.mark.parametrize("script", ["td3_sqt", "td7_sqt", "maxmin_sqt", "redq_sqt"])
def test_compiled_crash_then_resume_is_the_straight_compiled_run(script, tmp_path, monkeypatch):
    """--compile steps Adam on the optimizers' own state, read afresh at each
    update, so a resumed run steps the moments and step counts its checkpoint loaded
    (load_state_dict makes new tensors): crashed after its checkpoint at T/2 and resumed, it is the
    straight --compile run bit for bit (the same compiled kernels, in one process, from the same state)."""
    module = importlib.import_module(script)
    run_dir, straight, t = tmp_path / "run", tmp_path / "straight", half(script)
    module.train(module.Args(**settings(script, checkpoint_freq=2 * t, compile=True), run_dir=str(straight)))
    hook(monkeypatch, f"crash:{t + 75}")
    with pytest.raises(RuntimeError, match="crash"):
        module.train(module.Args(**settings(script, checkpoint_freq=t, compile=True), run_dir=str(run_dir)))
    assert load(run_dir)["step"] == t
    module.train(common.resume_args(module.Args, run_dir, f"{script}.py"))
    agent = load(straight)["agent"]
    updates = agent["training_steps"] if script == "td7_sqt" else agent["num_updates"]
    assert load(run_dir)["agent"]["q_optimizer"]["state"][0]["step"] == updates
    assert_same_run(run_dir, straight)


def test_extending_a_finished_run_is_the_straight_run(name, algo, tmp_path, straight_runs):
    run_dir, total = tmp_path / "run", EXACT[name]["total_timesteps"]
    algo.train(algo.Args(**settings(name, total_timesteps=total // 2, checkpoint_freq=total), run_dir=str(run_dir)))
    assert int(eval_rows(run_dir)[-1]["step"]) == total // 2  # finished: last row at its total
    algo.train(common.resume_args(algo.Args, run_dir, f"{name}.py", total_timesteps=total))
    assert_same_run(run_dir, straight_runs(name))
    config = json.loads((run_dir / "config.json").read_text())
    assert config["args"]["total_timesteps"] == total  # finished again, by the tools' definition
    assert [(e["from_total_timesteps"], e["to_total_timesteps"], e["at_step"]) for e in config["extensions"]] == [
        (total // 2, total, total // 2)
    ]


def test_ctrl_c_writes_a_checkpoint_exits_130_and_resumes_exactly(name, algo, tmp_path, monkeypatch, capsys,
                                                                   straight_runs):  # fmt: skip
    run_dir, step = tmp_path / "run", half(name) + 33  # after learning starts, inside an episode
    hook(monkeypatch, f"signal:{step}:SIGINT")
    with pytest.raises(SystemExit) as exc:
        algo.main([*as_argv(settings(name)), "--run-dir", str(run_dir)])
    assert exc.value.code == 130
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith(f"interrupted by SIGINT at step {step}: ")
    assert load(run_dir)["step"] == step
    algo.main(["--resume", str(run_dir)])
    assert_same_run(run_dir, straight_runs(name))


def test_td7_sigterm_inside_a_training_burst_resumes_exactly(tmp_path, monkeypatch, straight_runs):
    """TD7 trains in bursts at episode ends (up to 20,000 updates): a signal stops inside one, and
    resuming runs the rest of the burst before the step's logs and evaluation."""
    td7_sqt = importlib.import_module("td7_sqt")
    run_dir, update, calls = tmp_path / "run", td7_sqt.TD7.update, []

    def update_then_signal(self, batch, alpha):
        calls.append(1)
        if len(calls) == 205:
            os.kill(os.getpid(), signal.SIGTERM)
        return update(self, batch, alpha)

    monkeypatch.setattr(td7_sqt.TD7, "update", update_then_signal)
    with pytest.raises(common.Interrupted):
        td7_sqt.train(td7_sqt.Args(**settings("td7_sqt"), run_dir=str(run_dir)))
    monkeypatch.setattr(td7_sqt.TD7, "update", update)
    state = load(run_dir)
    burst_left, _ = state["loop"]["burst"]
    assert state["agent"]["training_steps"] == 205 and burst_left > 0  # stopped inside the burst
    td7_sqt.train(common.resume_args(td7_sqt.Args, run_dir, "td7_sqt.py"))
    assert_same_run(run_dir, straight_runs("td7_sqt"))


# --- on RecordingBox (episodes of 5 steps, evaluations at each episode's end): a buffer that wrapped,
# a stop at an evaluation step, a TD7 burst under SQT cut short ------------------------------------
WRAPPING_BOX = dict(env_id="sqt_test_envs:RecordingBox-v0", seed=3, total_timesteps=20, learning_starts=8,
                    batch_size=4, buffer_size=6, alpha=0.5, t_switch=0, eval_freq=5, eval_episodes=1,
                    checkpoint_freq=20)  # fmt: skip
WRAPPING_BOX_SIZES = {"td3_sqt": {}, "td7_sqt": dict(hidden_dim=16, zs_dim=8), "maxmin_sqt": dict(num_q=3),
                      "redq_sqt": dict(num_q=3, utd_ratio=2)}  # fmt: skip


@pytest.fixture(scope="module")
def box_straight_runs(tmp_path_factory):
    """`box_straight_runs(name)`: the run dir of script `name`'s straight WRAPPING_BOX run, made once."""
    made = {}

    def run(name: str) -> Path:
        if name not in made:
            made[name] = tmp_path_factory.mktemp("box_straight") / name
            module = importlib.import_module(name)
            module.train(module.Args(**WRAPPING_BOX, **WRAPPING_BOX_SIZES[name], run_dir=str(made[name])))
        return made[name]

    return run


def test_a_signal_at_an_evaluation_step_with_a_wrapped_buffer_resumes_exactly(name, algo, tmp_path, monkeypatch,
                                                                              box_straight_runs):  # fmt: skip
    """A SIGINT arriving in the 10th environment step: step 10's evaluation is made before the stop's
    checkpoint, and the buffer of 6 has wrapped there (its write position 4, not its size); resumed,
    the run is the straight run bit for bit."""
    import sqt_test_envs

    run_dir, step = tmp_path / "run", sqt_test_envs.RecordingBox.step

    def step_then_signal(env, action):
        out = step(env, action)
        if env.reset_seeds[0] == WRAPPING_BOX["seed"] and len(env.steps) == 10:  # the training env's 10th step
            os.kill(os.getpid(), signal.SIGINT)
        return out

    with monkeypatch.context() as mp:
        mp.setattr(sqt_test_envs.RecordingBox, "step", step_then_signal)
        with pytest.raises(common.Interrupted):
            algo.train(algo.Args(**WRAPPING_BOX, **WRAPPING_BOX_SIZES[name], run_dir=str(run_dir)))
    state = load(run_dir)
    assert state["step"] == 10 and (len(state["buffer"]["obs"]), state["buffer"]["ptr"]) == (6, 4)
    assert [int(r["step"]) for r in eval_rows(run_dir)] == [0, 5, 10]
    algo.train(common.resume_args(algo.Args, run_dir, f"{name}.py"))
    assert_same_run(run_dir, box_straight_runs(name))


def test_td7_signal_inside_a_burst_under_sqt_resumes_its_alpha_and_its_steps_end(tmp_path, monkeypatch,
                                                                                 box_straight_runs):  # fmt: skip
    """The burst at step 15's end (5 updates, alpha 0.5 from t_switch 0) stopped after its 3rd update:
    the checkpoint holds the 2 updates left and their alpha, and step 15's evaluation is not made
    before them; resumed, they run at that alpha, then step 15's end (its evaluation), and the run is
    the straight run bit for bit."""
    td7_sqt = importlib.import_module("td7_sqt")
    run_dir, update, calls = tmp_path / "run", td7_sqt.TD7.update, []

    def update_then_signal(self, batch, alpha):
        calls.append(alpha)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return update(self, batch, alpha)

    with monkeypatch.context() as mp:
        mp.setattr(td7_sqt.TD7, "update", update_then_signal)
        with pytest.raises(common.Interrupted):
            td7_sqt.train(td7_sqt.Args(**WRAPPING_BOX, **WRAPPING_BOX_SIZES["td7_sqt"], run_dir=str(run_dir)))
    state = load(run_dir)
    assert (state["step"], state["agent"]["training_steps"], state["loop"]["burst"]) == (15, 3, [2, 0.5])
    assert calls == [0.5] * 3
    assert [int(r["step"]) for r in eval_rows(run_dir)] == [0, 5, 10]
    td7_sqt.train(common.resume_args(td7_sqt.Args, run_dir, "td7_sqt.py"))
    assert_same_run(run_dir, box_straight_runs("td7_sqt"))


def test_resuming_a_finished_run_changes_nothing(algo, name, tmp_path, capsys, straight_runs):
    run_dir = tmp_path / "run"
    shutil.copytree(straight_runs(name), run_dir)
    before = snapshot(run_dir)
    algo.main(["--resume", str(run_dir)])
    assert f"{run_dir} is finished (step {EXACT[name]['total_timesteps']})" in capsys.readouterr().err
    assert snapshot(run_dir) == before


# --- the stop on NaN / inf -------------------------------------------------------------------------
def test_nan_stops_with_exit_3_keeping_the_last_good_checkpoint(name, algo, in_tmp, monkeypatch, capsys):
    run_dir, t = in_tmp / "run", half(name)  # in_tmp: MuJoCo logs the NaN actions to the working directory
    hook(monkeypatch, f"nan:{t + 10}")  # a NaN reward: the target, the critic loss, then every weight
    with pytest.raises(SystemExit) as exc:
        algo.main([*as_argv(settings(name, checkpoint_freq=50)), "--run-dir", str(run_dir)])
    assert exc.value.code == 3
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[-1].startswith("diverged: ") and "losses/qf_loss" in lines[-1], lines[-1]
    # The first check after the NaN is at T/2 + 50, before that step's evaluation and checkpoint:
    # neither is made from there.
    assert f"became NaN or inf between steps {t + 1} and {t + 50}; stopped at step {t + 50}, " in lines[-1]
    assert f"keeping the checkpoint of step {t} and every output written so far" in lines[-1]
    state = load(run_dir)
    assert state["step"] == t
    assert all(torch.isfinite(p).all() for p in state["agent"]["qf"].values())
    assert int(eval_rows(run_dir)[-1]["step"]) == t  # the outputs so far are kept
    assert not (run_dir / "model.pt").exists()  # nor is a model saved from a diverged state


# --- bad --resume input: the one-line error, exit 2, nothing in the directory changed -------------
def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def small_runs(tmp_path_factory):
    """`small_runs(name, **changes)`: a 60-step run with a checkpoint at its end, a fresh copy each call."""
    made = {}

    def run(name: str, **changes) -> Path:
        key = (name, tuple(sorted(changes.items())))
        if key not in made:
            made[key] = tmp_path_factory.mktemp("small") / name
            module = importlib.import_module(name)
            small = dict(
                total_timesteps=60,
                learning_starts=20,
                eval_freq=30,
                eval_episodes=1,
                checkpoint_freq=30,
                **{k: v for k, v in EXACT[name].items() if k not in ("total_timesteps", "learning_starts")},
            )
            module.train(module.Args(**{**small, **changes}, run_dir=str(made[key])))  # fmt: skip
        copy = Path(str(made[key]) + f"_copy{len(list(made[key].parent.iterdir()))}")
        shutil.copytree(made[key], copy)
        return copy

    return run


def assert_resume_error(main, run_dir: Path, capsys, expected: str, *flags: str) -> None:
    before = snapshot(run_dir) if run_dir.exists() else None
    capsys.readouterr()  # what making the run printed
    with pytest.raises(SystemExit) as exc:
        main(["--resume", str(run_dir), *flags])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
    assert expected in err, err
    if before is not None:
        assert snapshot(run_dir) == before


def test_resume_errors_wired_into_every_script(algo, name, tmp_path, capsys, small_runs):
    assert_resume_error(algo.main, tmp_path / "nothing", capsys, f"--resume {tmp_path / 'nothing'}: no such directory")
    (tmp_path / "a_file").write_text("")
    assert_resume_error(algo.main, tmp_path / "a_file", capsys, "a_file: a file, not a run directory\n")  # no run
    run_dir = small_runs(name)
    path = run_dir / common.CHECKPOINT
    assert_resume_error(algo.main, path, capsys, f"checkpoint.pt: a file, not a run directory; its run is {run_dir}")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # cut short, as by a full disk
    assert_resume_error(algo.main, run_dir, capsys, "checkpoint.pt is not a readable checkpoint")


def test_resume_of_a_run_without_checkpoints_says_so(tmp_path, capsys, small_runs):
    td3_sqt = importlib.import_module("td3_sqt")
    expected = (
        "no checkpoint.pt there (it ran with --checkpoint-freq 0: start it again in a new directory to have them)"
    )
    assert_resume_error(td3_sqt.main, small_runs("td3_sqt", checkpoint_freq=0), capsys, expected)


@pytest.mark.parametrize(
    "spoil, expected",
    [
        # Killed before its first checkpoint (SIGKILL, a second Ctrl-C): nothing to resume, so start again.
        (lambda d: (d / "checkpoint.pt").unlink(),
         "no checkpoint.pt there (stopped or diverged before its first, due at step 30; start it again in a new "
         "directory)"),
        (lambda d: (d / "checkpoint.pt").write_bytes(os.urandom(1000)), "checkpoint.pt is not a readable checkpoint"),
        (lambda d: (d / "checkpoint.pt").write_bytes(b""), "checkpoint.pt is not a readable checkpoint"),
        (lambda d: ((d / "checkpoint.pt").unlink(), (d / "checkpoint.pt").mkdir()),
         "checkpoint.pt is not a readable checkpoint ([Errno 21] Is a directory"),
        # A torch file of something else: the saved model, a pickle of an object.
        (lambda d: shutil.copy(d / "model.pt", d / "checkpoint.pt"),
         "checkpoint.pt is not a version 1 sqt checkpoint of td3_sqt.py: it says (None, None, None)"),
        (lambda d: torch.save(Path("x"), d / "checkpoint.pt"), "checkpoint.pt is not a readable checkpoint"),
        (lambda d: (d / "config.json").unlink(), "no config.json there, not a run directory"),
        (lambda d: (d / "config.json").write_text("{"), "config.json is not a run's config"),
        (lambda d: (d / "evaluations.csv").write_text("step\n0\n"), "evaluations.csv has columns ['step']"),
        # A row lost (an editor, a copy cut short): the first evaluation that differs, and the counts.
        (lambda d: (d / "evaluations.csv").write_text("".join(open(d / "evaluations.csv").readlines()[:-1])),
         "evaluations.csv's evaluation 3 is missing, checkpoint.pt's is at step 60"),
    ],
)  # fmt: skip
def test_resume_of_a_broken_run_directory(tmp_path, capsys, small_runs, spoil, expected):
    td3_sqt = importlib.import_module("td3_sqt")
    run_dir = small_runs("td3_sqt", save_model=True)
    spoil(run_dir)
    assert_resume_error(td3_sqt.main, run_dir, capsys, expected)


def test_resume_of_a_checkpoint_that_does_not_fit_the_networks(capsys, small_runs):
    """Networks of another size than the checkpoint's (a copier's edit of the layers): the line names the tensor."""
    td3_sqt = importlib.import_module("td3_sqt")
    run_dir = small_runs("td3_sqt")
    state = load(run_dir)
    actor = {**state["agent"]["actor"], "net.0.weight": torch.zeros(64, 17)}  # 64 units where the script has 256
    torch.save({**state, "agent": {**state["agent"], "actor": actor}}, run_dir / common.CHECKPOINT)
    expected = ("checkpoint.pt does not fit this run (Error(s) in loading state_dict for Actor: size mismatch for "
                "net.0.weight: copying a param with shape torch.Size([64, 17]) from checkpoint, the shape in current "
                "model is torch.Size([256, 11]).)")  # fmt: skip
    assert_resume_error(td3_sqt.main, run_dir, capsys, expected, "--total-timesteps", "90")


def test_resume_of_another_scripts_run_or_checkpoint(capsys, small_runs):
    td3_sqt, td7_sqt = importlib.import_module("td3_sqt"), importlib.import_module("td7_sqt")
    td3_run = small_runs("td3_sqt")
    assert_resume_error(td7_sqt.main, td3_run, capsys, "the run was made by td3_sqt.py, not td7_sqt.py")
    td7_run = small_runs("td7_sqt")
    shutil.copy(td3_run / "checkpoint.pt", td7_run / "checkpoint.pt")
    expected = (
        "checkpoint.pt is not a version 1 sqt checkpoint of td7_sqt.py: it says ('sqt checkpoint', 1, 'td3_sqt.py')"
    )
    assert_resume_error(td7_sqt.main, td7_run, capsys, expected)
    other_seed = small_runs("td3_sqt", seed=2)
    shutil.copy(other_seed / "checkpoint.pt", td3_run / "checkpoint.pt")
    assert_resume_error(td3_sqt.main, td3_run, capsys, "checkpoint.pt is of another run (seed = 2, config.json says 1)")


@pytest.mark.parametrize(
    "flags, expected",
    [
        (["--gamma", "0.5"], "--gamma 0.5 contradicts the run's gamma = 0.99 (config.json of "),
        # A flag given with the dataclass default still contradicts the run's own value.
        (["--batch-size", "256"], "--batch-size 256 contradicts the run's batch_size = 64"),
        (["--checkpoint-freq", "10"], "--checkpoint-freq 10 contradicts the run's checkpoint_freq = 30"),
        (["--total-timesteps", "59"], "--total-timesteps 59: with --resume it can only be raised (the run's is 60)"),
        (["--run-dir", "elsewhere"], "--run-dir elsewhere contradicts the run's run_dir = "),
        # A switch as it would be typed: --no-X against the run's True, --X against its False.
        (["--no-torch-deterministic"], "--no-torch-deterministic contradicts the run's torch_deterministic = True"),
        (["--save-model"], "--save-model contradicts the run's save_model = False"),
        (["--gamma", "2"], "--gamma must be in [0, 1], got 2.0"),  # and the ranges still hold
    ],
)
def test_resume_with_a_contradicting_flag(tmp_path, capsys, small_runs, flags, expected):
    td3_sqt = importlib.import_module("td3_sqt")
    assert_resume_error(td3_sqt.main, small_runs("td3_sqt"), capsys, expected, *flags)


def test_resume_with_flags_that_agree_and_a_larger_total(tmp_path, capsys, small_runs):
    td3_sqt = importlib.import_module("td3_sqt")
    run_dir = small_runs("td3_sqt")
    td3_sqt.main(["--resume", str(run_dir), "--gamma", "0.99", "--run-dir", str(run_dir), "--total-timesteps", "90"])
    assert [int(r["step"]) for r in eval_rows(run_dir)] == [0, 30, 60, 90]
    assert load(run_dir)["step"] == 90


def test_the_resume_hint_pastes_a_path_with_spaces_whole(monkeypatch):
    """The interrupt line's command is copied into a shell: a run directory with a space is quoted, and the
    script is named as it was started (from another directory, `td3_sqt.py` alone is not there)."""
    said = str(common.Interrupted(signal.SIGTERM, 5, Path("/tmp/my runs/x"), "my_sqt.py", True))
    assert said.endswith("continue with `python my_sqt.py --resume '/tmp/my runs/x'`")
    # From Python (sys.argv[0] is the driver's): the script's module, where it was imported from.
    module_file = importlib.import_module("td3_sqt").__file__
    said = str(common.Interrupted(signal.SIGTERM, 5, Path("/tmp/x"), "td3_sqt.py", True))
    assert said.endswith(f"continue with `python {module_file} --resume /tmp/x`")
    monkeypatch.setattr(sys, "argv", ["../my sqt/td3_sqt.py", "--seed", "2"])  # started from another directory
    said = str(common.Interrupted(signal.SIGTERM, 5, Path("/tmp/x"), "td3_sqt.py", True))
    assert said.endswith("continue with `python '../my sqt/td3_sqt.py' --resume /tmp/x`")
    assert str(common.Interrupted(signal.SIGTERM, 5, Path("/tmp/x"), "td3_sqt.py", True)).endswith("--resume /tmp/x`")


def test_resume_of_a_run_still_going_is_refused(small_runs, capsys, monkeypatch):
    """A --resume of a run still going in another process wrote its files over the first's (evaluations.csv lost
    the first's later rows): a run holds a lock on its directory while it runs, and --resume refuses a held one."""
    td3_sqt = importlib.import_module("td3_sqt")
    run_dir = small_runs("td3_sqt")
    fd = os.open(run_dir, os.O_RDONLY)  # as the running process holds it
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        expected = f"error: --resume {run_dir}: the run is still going in another process; stop it first"
        assert_resume_error(td3_sqt.main, run_dir, capsys, expected, "--total-timesteps", "90")
    finally:
        os.close(fd)
    held, evaluate = [], common.Run.evaluate

    def held_while_running(run, step):
        fd = os.open(run.run_dir, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            held.append(step)
        os.close(fd)
        evaluate(run, step)

    monkeypatch.setattr(common.Run, "evaluate", held_while_running)
    for total in (90, 120):  # the second: the first run let it go at its end
        td3_sqt.main(["--resume", str(run_dir), "--total-timesteps", str(total)])
    assert held == [90, 120] and [int(r["step"]) for r in eval_rows(run_dir)] == [0, 30, 60, 90, 120]


@pytest.mark.parametrize("appended", ["90,-1.25,", "\n\n"], ids=["cut-off-row", "blank-lines"])
def test_resume_drops_a_row_cut_off_by_the_kill_or_blank_lines(small_runs, appended):
    """The kill came while evaluations.csv's row after the checkpoint was written, or an editor saved the file
    with blank lines at its end: resuming drops them."""
    td3_sqt = importlib.import_module("td3_sqt")
    run_dir = small_runs("td3_sqt")
    with open(run_dir / "evaluations.csv", "a") as f:
        f.write(appended)
    td3_sqt.main(["--resume", str(run_dir), "--total-timesteps", "90"])
    with open(run_dir / "evaluations.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert [row[0] if row else "" for row in rows] == ["step", "0", "30", "60", "90"]
    assert {len(row) for row in rows} == {len(common.EVAL_COLUMNS)} and "-1.25" not in rows[-1]


SMALL_TD3 = ["--env-id", ENV_ID, "--total-timesteps", "60", "--learning-starts", "20", "--eval-freq", "30",
             "--eval-episodes", "1", "--checkpoint-freq", "30", "--batch-size", "64", "--no-compile"]  # fmt: skip


def assert_cli_exit(main, argv: list[str], capsys, code: int, expected: str) -> None:
    """`main(argv)` exits `code`, its stderr's last line `expected` and no traceback."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == code and "Traceback" not in err, err
    assert err.replace("\r", "\n").strip().splitlines()[-1] == expected, err


def test_a_run_dir_that_cannot_be_made_is_one_line_before_anything(tmp_path, capsys, monkeypatch):
    """A --run-dir through a file, with a name too long for the filesystem, in a directory this process cannot
    write or with a newline in it was a traceback (from mkdir, exists() or the first write) after the environments
    were made, or (the newline) a run whose every line naming its directory broke: now one line, exit 2."""
    td3_sqt = importlib.import_module("td3_sqt")
    (tmp_path / "afile").write_text("")
    long, nested = "x" * 300, tmp_path / "new" / ("y" * 300)
    cases = {
        f"{tmp_path}/afile/run": f"--run-dir {tmp_path}/afile/run: {tmp_path}/afile is a file, not a directory",
        f"{tmp_path}/{long}": f"--run-dir {tmp_path}/{long}: File name too long",
        str(nested): f"--run-dir {nested}: a name in it is longer than this filesystem's 255 bytes",
        f"{tmp_path}/new\nline": f"--run-dir '{tmp_path}/new\\nline': the name has a newline or another control "
        "character",
        "": "--run-dir '': no directory named; give a new or empty one",  # was "--run-dir  already holds files"
    }  # fmt: skip
    for run_dir, expected in cases.items():
        assert_cli_exit(td3_sqt.main, [*SMALL_TD3, "--run-dir", run_dir], capsys, 2, f"error: {expected}")
    monkeypatch.setattr(common.os, "access", lambda path, mode: False)  # as chmod 555 does to a user (not root)
    expected = f"error: --run-dir {tmp_path}/ro/run: {tmp_path} is not writable (its permissions, or a read-only "
    expected += "filesystem)"
    assert_cli_exit(td3_sqt.main, [*SMALL_TD3, "--run-dir", f"{tmp_path}/ro/run"], capsys, 2, expected)
    assert [p.name for p in tmp_path.iterdir()] == ["afile"]  # nothing made


def test_a_run_directory_mkdir_refuses_is_one_line(tmp_path, capsys, monkeypatch):
    """Where check_new_run_dir cannot foresee it (root's --run-dir /proc/x, a read-only working directory's runs/),
    mkdir's refusal was a traceback, exit 1."""
    td3_sqt = importlib.import_module("td3_sqt")

    def refuse(self, *args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(common.Path, "mkdir", refuse)
    expected = f"error: cannot make the run directory {tmp_path}/new: Permission denied"
    assert_cli_exit(td3_sqt.main, [*SMALL_TD3, "--run-dir", f"{tmp_path}/new"], capsys, 2, expected)
    with pytest.raises(SystemExit) as exc:
        td3_sqt.main(SMALL_TD3)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.startswith(f"error: cannot make the run directory {tmp_path}/runs/"), err
    assert err.endswith(": Permission denied\n") and err.count("\n") == 1 and not list(tmp_path.iterdir())


def test_two_new_runs_in_one_run_dir_at_once(tmp_path, capsys, monkeypatch):
    """Two runs started at once with the same new --run-dir both found it empty; the second was then refused
    as `--resume DIR: the run is still going` (it had no --resume), or, when the first had already written and
    let go, wrote its files over the first's. Now a new run takes the lock, then finds the directory still empty."""
    td3_sqt = importlib.import_module("td3_sqt")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    fd = os.open(run_dir, os.O_RDONLY)  # as the other run, starting, holds it
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    expected = f"error: --run-dir {run_dir}: another run started in it at the same time; give each its own"
    try:
        assert_cli_exit(td3_sqt.main, [*SMALL_TD3, "--run-dir", str(run_dir)], capsys, 2, expected)
    finally:
        os.close(fd)
    assert list(run_dir.iterdir()) == []
    make_run_dir = common.make_run_dir

    def the_other_ran_meanwhile(*args):  # it wrote its files and let go while this one made its environments
        (made := make_run_dir(*args)).joinpath("config.json").write_text("{}")
        return made

    monkeypatch.setattr(common, "make_run_dir", the_other_ran_meanwhile)
    assert_cli_exit(td3_sqt.main, [*SMALL_TD3, "--run-dir", str(run_dir)], capsys, 2, expected)
    assert [(p.name, p.read_text()) for p in run_dir.iterdir()] == [("config.json", "{}")]


def test_a_full_disk_at_a_checkpoint_stops_with_one_line_and_resumes_exactly(tmp_path, capsys, monkeypatch):
    """The disk filled up while checkpoint.pt was written: the run ended in a traceback whose last line was
    torch's `RuntimeError: [enforce fail at inline_container.cc:672] . unexpected pos ...`. Now one line naming the
    file and the cause, exit 1; the previous checkpoint is whole and --resume goes on as the straight run."""
    td3_sqt = importlib.import_module("td3_sqt")
    save, saves = torch.save, []

    def full_disk_at_the_second(obj, f):
        saves.append(obj["step"])
        if len(saves) < 2:
            return save(obj, f)
        try:
            f.write(b"PK\x03\x04 part of a zip")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        except OSError:  # what torch.save raises then, the OSError as its context
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 3468608 vs 3468544")  # noqa: B904

    monkeypatch.setattr(torch, "save", full_disk_at_the_second)
    run_dir = tmp_path / "full"
    expected = (f"error: [Errno 28] No space left on device: '{run_dir / 'checkpoint.pt'}'; the run stopped, its files "
                "kept as last written whole")  # fmt: skip
    assert_cli_exit(td3_sqt.main, [*SMALL_TD3, "--run-dir", str(run_dir)], capsys, 1, expected)
    assert saves == [30, 60] and load(run_dir)["step"] == 30 and not (run_dir / "checkpoint.pt.tmp").exists()
    assert [r["step"] for r in eval_rows(run_dir)] == ["0", "30", "60"]
    monkeypatch.setattr(torch, "save", save)
    td3_sqt.main(["--resume", str(run_dir)])
    td3_sqt.main([*SMALL_TD3, "--run-dir", str(tmp_path / "straight")])
    assert eval_rows(run_dir) == eval_rows(tmp_path / "straight")


def test_checkpoint_writes_are_atomic(tmp_path, monkeypatch):
    """A kill while checkpoint.pt is written (here: torch.save failing half-way) leaves the previous
    one whole and no temporary file behind."""
    common.save_checkpoint(tmp_path, "td3_sqt.py", 10, {}, {"x": torch.ones(3)})
    before = (tmp_path / common.CHECKPOINT).read_bytes()

    def half_written(obj, f):
        f.write(b"PK\x03\x04 half a zip")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", half_written)
    with pytest.raises(KeyboardInterrupt):
        common.save_checkpoint(tmp_path, "td3_sqt.py", 20, {}, {"x": torch.zeros(3)})
    assert (tmp_path / common.CHECKPOINT).read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [common.CHECKPOINT]


def test_buffer_checkpoint_holds_only_the_filled_part():
    td3_sqt = importlib.import_module("td3_sqt")
    rb = td3_sqt.ReplayBuffer(11, 3, 1000, torch.device("cpu"))
    for i in range(10):
        rb.add([float(i)] * 11, [0.0] * 3, 1.0, [0.0] * 11, False)
    state = rb.state_dict()
    assert state["obs"].shape == (10, 11) and state["obs"].untyped_storage().nbytes() == 10 * 11 * 4
    again = td3_sqt.ReplayBuffer(11, 3, 1000, torch.device("cpu"))
    again.load_state_dict(state)
    assert (again.size, again.ptr) == (10, 10) and torch.equal(again.obs, rb.obs)


@pytest.mark.parametrize("name", ["td3_sqt", "maxmin_sqt", "redq_sqt"])
def test_an_offline_checkpoint_holds_no_copy_of_the_dataset(name, offline_recording_run):
    """Offline the replay buffer is the dataset, read again on resume: checkpoint.pt holds no buffer (else
    every checkpoint of a D4RL run would copy its million transitions)."""
    result, _ = offline_recording_run(name, **({} if name == "td3_sqt" else {"num_q": 3}))
    state = torch.load(result["run_dir"] / "checkpoint.pt", weights_only=False)
    assert state["step"] == 10 and state["buffer"] is None


def test_a_metric_that_is_not_one_number_is_named():
    """A copier's per-sample penalty logged as a metric: torch.stack's "stack expects each tensor to be equal
    size" named none of them."""
    guard = common.DivergenceGuard(step=0, checkpoint_step=None)
    with pytest.raises(ValueError) as err:
        guard.observe({"losses/qf_loss": torch.tensor(1.0), "losses/sqt_std": torch.ones(64, 1)})
    assert str(err.value) == "an update's metrics must be 0-dim tensors, one number each: {'losses/sqt_std': (64, 1)}"


def test_a_checkpoint_that_does_not_fit_the_networks_names_the_tensor():
    """A copier widened a layer and resumed: the line said "Error(s) in loading state_dict for Linear:", torch's
    next line (which tensor, which shapes) cut off."""
    try:
        torch.nn.Linear(2, 3).load_state_dict(torch.nn.Linear(2, 4).state_dict())
    except RuntimeError as err:
        reason = common._reason(err)
    assert reason == (
        "Error(s) in loading state_dict for Linear: size mismatch for weight: copying a param with shape "
        "torch.Size([4, 2]) from checkpoint, the shape in current model is torch.Size([3, 2])."
    )
    assert common._reason(ValueError("abcdefg " * 30)) == " ".join(["abcdefg"] * 25) + " ..."  # 200 at most, then cut


def test_divergence_guard_names_what_went_non_finite_and_when():
    guard = common.DivergenceGuard(step=1000, checkpoint_step=1000)
    finite = {"losses/qf_loss": torch.tensor(1.0), "losses/sqt_std": torch.tensor(0.5)}
    for _ in range(3):
        guard.observe(finite)
    guard.check(2000, {"qf": {"w": torch.ones(3)}})  # all finite: no stop
    guard.observe({"losses/qf_loss": torch.tensor(float("inf")), "losses/sqt_std": torch.tensor(0.5)})
    guard.observe(finite)  # a later finite value does not hide it
    with pytest.raises(common.Diverged) as err:
        guard.check(3000, {"qf": {"w": torch.tensor([1.0, float("nan")])}, "steps": torch.tensor(3)})
    assert str(err.value) == (
        "losses/qf_loss, qf.w became NaN or inf between steps 2001 and 3000; stopped at step 3000, "
        "keeping the checkpoint of step 1000 and every output written so far"
    )


# --- offline: the buffer is the dataset, read again; TD7's priorities are in the checkpoint --------
OFFLINE_SMALL = {"td3_sqt": {}, "td7_sqt": dict(hidden_dim=32, zs_dim=32, batch_size=32),
                 "maxmin_sqt": dict(batch_size=32), "redq_sqt": dict(batch_size=32, num_q=4, utd_ratio=2)}  # fmt: skip


def test_offline_run_extended_is_the_straight_run(name, algo, tmp_path, d4rl_hdf5):
    offline = dict(offline=True, dataset=str(d4rl_hdf5), t_switch=60, eval_freq=30, eval_episodes=1,
                   checkpoint_freq=120, **OFFLINE_SMALL[name])  # fmt: skip
    straight, extended = tmp_path / "straight", tmp_path / "extended"
    algo.train(algo.Args(**offline, total_timesteps=120, run_dir=str(straight)))
    algo.train(algo.Args(**offline, total_timesteps=60, run_dir=str(extended)))
    algo.train(common.resume_args(algo.Args, extended, f"{name}.py", total_timesteps=120))
    assert_same_run(extended, straight)


def test_a_run_given_numpy_numbers_and_paths_resumes_exactly(tmp_path, d4rl_hdf5):
    """What a driver passes (np.float64 from np.linspace, np.int64, a Path run_dir and dataset) is recorded as Python
    numbers and strings: config.json held "0.5" strings and checkpoint.pt numpy scalars and paths, which --resume
    refused (torch.load's weights_only)."""
    td3_sqt = importlib.import_module("td3_sqt")
    offline = dict(offline=True, eval_freq=30, eval_episodes=1, t_switch=60, checkpoint_freq=60)
    straight, given = tmp_path / "straight", tmp_path / "given"
    td3_sqt.train(
        td3_sqt.Args(**offline, dataset=str(d4rl_hdf5), alpha=0.5, total_timesteps=120, run_dir=str(straight))
    )
    numpy_values = dict(dataset=d4rl_hdf5, alpha=np.float64(0.5), total_timesteps=np.int64(60), run_dir=given)
    td3_sqt.train(td3_sqt.Args(**offline, **numpy_values, normalize_states=np.True_))  # `x > 0`'s bool too
    config = json.loads((given / "config.json").read_text())["args"]
    names = ("dataset", "alpha", "total_timesteps", "run_dir", "normalize_states")
    assert [type(config[name]) for name in names] == [str, float, int, str, bool]
    td3_sqt.train(common.resume_args(td3_sqt.Args, given, "td3_sqt.py", total_timesteps=120))
    assert_same_run(given, straight)


def test_offline_resume_on_other_data_is_refused(tmp_path, capsys, episodes):
    from conftest import write_d4rl_hdf5

    td3_sqt = importlib.import_module("td3_sqt")
    dataset, run_dir = tmp_path / "hopper_medium-v2.hdf5", tmp_path / "run"
    write_d4rl_hdf5(dataset, episodes)
    td3_sqt.train(td3_sqt.Args(offline=True, dataset=str(dataset), total_timesteps=40, eval_freq=20, eval_episodes=1,
                               checkpoint_freq=20, run_dir=str(run_dir)))  # fmt: skip
    write_d4rl_hdf5(dataset, episodes[1:])  # the same file name, other transitions
    assert_resume_error(td3_sqt.main, run_dir, capsys, "the dataset is not the one the run trained on",
                        "--total-timesteps", "60")  # fmt: skip


def test_offline_resume_from_elsewhere_takes_the_dataset_at_its_new_path(tmp_path, capsys, episodes, monkeypatch):
    """A relative --dataset is read from where the run starts; resumed from another directory, the data may be
    given at its path from there: the run goes on if the arrays are the ones it trained on (their hash)."""
    from conftest import write_d4rl_hdf5

    td3_sqt = importlib.import_module("td3_sqt")
    (tmp_path / "data").mkdir()
    write_d4rl_hdf5(tmp_path / "data" / "hopper_medium-v2.hdf5", episodes)
    write_d4rl_hdf5(tmp_path / "data" / "hopper_other-v2.hdf5", episodes[1:])
    monkeypatch.chdir(tmp_path)
    td3_sqt.train(td3_sqt.Args(offline=True, dataset="data/hopper_medium-v2.hdf5", total_timesteps=40, eval_freq=20,
                               eval_episodes=1, checkpoint_freq=20, run_dir="run"))  # fmt: skip
    monkeypatch.chdir(tmp_path / "data")
    expected = f"dataset file data/hopper_medium-v2.hdf5 does not exist in {tmp_path / 'data'} (none is downloaded"
    expected += " at run time: docs/offline.md, Getting the data; tools/make_d4rl_dataset.py writes a small one to try)"
    expected += "; give --dataset its path"
    assert_resume_error(td3_sqt.main, tmp_path / "run", capsys, expected, "--total-timesteps", "60")
    other = ["--total-timesteps", "60", "--dataset", "hopper_other-v2.hdf5"]
    assert_resume_error(td3_sqt.main, tmp_path / "run", capsys, "the dataset is not the one the run trained on", *other)
    td3_sqt.main(["--resume", str(tmp_path / "run"), "--total-timesteps", "60", "--dataset", "hopper_medium-v2.hdf5"])
    rows = (tmp_path / "run" / "evaluations.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in rows] == ["step", "0", "20", "40", "60"]


def test_a_second_ctrl_c_while_model_pt_is_written_leaves_no_torn_model_pt(tmp_path, monkeypatch):
    """Ctrl-C again in `--save-model`'s write (the run's signal handlers are back by then): model.pt is
    written whole or not at all, and the run's outputs are still closed complete."""
    td3_sqt, save = importlib.import_module("td3_sqt"), torch.save

    def interrupted_save(obj, f, *args, **kwargs):
        if str(getattr(f, "name", f)).endswith(("model.pt", "model.pt.tmp")):
            with open(f, "wb") if isinstance(f, str | Path) else contextlib.nullcontext(f) as out:
                out.write(b"PK\x03\x04 a part of the file")
            raise KeyboardInterrupt
        return save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", interrupted_save)
    run_dir = tmp_path / "run"
    args = dict(total_timesteps=60, learning_starts=20, eval_freq=30, eval_episodes=1, checkpoint_freq=30)
    with pytest.raises(KeyboardInterrupt):
        td3_sqt.train(td3_sqt.Args(**settings("td3_sqt", **args), save_model=True, run_dir=str(run_dir)))
    assert sorted(p.name for p in run_dir.iterdir() if not p.name.startswith("events.")) == [
        "checkpoint.pt",
        "config.json",
        "evaluations.csv",
    ]
    assert [row["step"] for row in csv.DictReader(open(run_dir / "evaluations.csv"))] == ["0", "30", "60"]


def test_a_copy_with_a_tuple_flag_resumes(tmp_path):
    """config.json holds a tuple flag as a list: --resume compared (64, 32) with [64, 32] and refused the run."""
    import dataclasses

    td3_sqt = importlib.import_module("td3_sqt")

    @dataclasses.dataclass
    class Args(td3_sqt.Args):
        actor_sizes: tuple[int, ...] = (256, 256)

    small = dict(env_id="Pendulum-v1", learning_starts=20, eval_freq=30, eval_episodes=1, checkpoint_freq=30)
    run_dir = tmp_path / "run"
    td3_sqt.train(Args(**small, total_timesteps=30, actor_sizes=(64, 32), run_dir=str(run_dir)))
    resumed = common.resume_args(Args, run_dir, "td3_sqt.py", total_timesteps=60)
    assert resumed.actor_sizes == (64, 32)
    td3_sqt.train(resumed)
    assert [int(r["step"]) for r in eval_rows(run_dir)] == [0, 30, 60]


def test_the_nan_stop_sees_every_metric_as_one_number():
    """Metrics of one shape stacked without error, and a NaN among them passed the check (a list is truthy)."""
    guard = common.DivergenceGuard(step=0, checkpoint_step=None)
    guard.observe({})  # an update that reports nothing: nothing to check
    with pytest.raises(ValueError, match=r"one number each: \{'a': \(3,\), 'b': \(3,\)\}"):
        guard.observe({"a": torch.tensor([1.0, float("nan"), 2.0]), "b": torch.ones(3)})


# --- what else a run keeps, says and refuses -------------------------------------------------------
BOX = dict(env_id="sqt_test_envs:RecordingBox-v0", total_timesteps=20, learning_starts=8, batch_size=4, alpha=0.0,
           eval_freq=10, eval_episodes=1)  # fmt: skip


def test_each_evaluation_row_is_on_disk_when_written(tmp_path, monkeypatch):
    """evaluations.csv is flushed row by row: a run killed outright (SIGKILL, a power cut) keeps every evaluation
    made before the kill, not only what a buffer had passed on."""
    td3_sqt = importlib.import_module("td3_sqt")
    on_disk, evaluate = [], common.Run.evaluate

    def read_back(run, step):
        evaluate(run, step)
        with open(run.run_dir / "evaluations.csv") as f:  # a reader of its own, as after a kill
            on_disk.append([row["step"] for row in csv.DictReader(f)])

    monkeypatch.setattr(common.Run, "evaluate", read_back)
    td3_sqt.train(td3_sqt.Args(**BOX, run_dir=str(tmp_path / "run")))
    assert on_disk == [["0"], ["0", "10"], ["0", "10", "20"]]


def test_atomic_open_syncs_the_whole_file_before_the_rename_and_the_directory_after(tmp_path, monkeypatch):
    """A power cut after the rename must find the new file's data (fsync'd before os.replace), and the rename
    itself (the directory fsync'd after it)."""
    calls, fsync, replace = [], os.fsync, os.replace

    def fsync_recorded(fd):
        path = Path(os.readlink(f"/proc/self/fd/{fd}"))
        calls.append(("fsync", path.name, path.read_bytes() if path.is_file() else None))
        fsync(fd)

    def replace_recorded(src, dst):
        calls.append(("replace", Path(src).name, Path(dst).name))
        replace(src, dst)

    monkeypatch.setattr(common.os, "fsync", fsync_recorded)
    monkeypatch.setattr(common.os, "replace", replace_recorded)
    with common.atomic_open(tmp_path / "config.json", "w") as f:
        f.write("{}" * 1000)
    assert calls == [("fsync", "config.json.tmp", b"{}" * 1000), ("replace", "config.json.tmp", "config.json"),
                     ("fsync", tmp_path.name, None)]  # fmt: skip
    assert (tmp_path / "config.json").read_text() == "{}" * 1000


def test_a_run_and_its_resume_where_no_directory_opens(tmp_path, monkeypatch):
    """As on Windows: os.open refuses a directory, os has no pathconf and there is no fcntl (no lock). A run
    writes its outputs, and a --resume extending it is the straight run; only the directory's fsync after a
    rename and --run-dir's name-length check are left out."""
    td3_sqt, os_open, refused = importlib.import_module("td3_sqt"), os.open, []
    td3_sqt.train(td3_sqt.Args(**{**BOX, "total_timesteps": 30}, run_dir=str(tmp_path / "straight"), save_model=True))

    def no_directory(path, flags, *args):
        if os.path.isdir(path):
            refused.append(Path(path).name)
            raise PermissionError(13, "Permission denied", str(path))
        return os_open(path, flags, *args)

    monkeypatch.setattr(common.os, "open", no_directory)
    monkeypatch.delattr(common.os, "pathconf")
    monkeypatch.setattr(common, "fcntl", None)
    run_dir = tmp_path / "run"
    td3_sqt.train(td3_sqt.Args(**BOX, run_dir=str(run_dir), save_model=True))
    assert {"config.json", "evaluations.csv", common.CHECKPOINT, "model.pt"} <= {p.name for p in run_dir.iterdir()}
    td3_sqt.train(common.resume_args(td3_sqt.Args, run_dir, "td3_sqt.py", total_timesteps=30))
    assert_same_run(run_dir, tmp_path / "straight")
    assert set(refused) == {"run"}  # each atomic write's directory fsync, tried and left out


def test_a_signal_is_recorded_and_a_ctrl_c_after_one_stops_at_once():
    """SIGTERM and a first Ctrl-C only set signum (the loop stops at the step's end), a repeated SIGTERM too; a
    Ctrl-C after either raises KeyboardInterrupt at once; restore puts the handlers back."""
    before = [signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)]
    for first in (signal.SIGTERM, signal.SIGINT):
        stops = common.StopSignals().install()
        try:
            os.kill(os.getpid(), first)
            assert stops.signum == first
            if first == signal.SIGTERM:
                os.kill(os.getpid(), signal.SIGTERM)
                assert stops.signum == signal.SIGTERM
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), signal.SIGINT)
                threading.Event().wait(1)  # the handler runs here at the latest
        finally:
            stops.restore()
        assert [signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)] == before


def test_a_second_ctrl_c_in_a_step_stops_at_once_with_exit_130(tmp_path, monkeypatch, capsys):
    """Ctrl-C twice (the first waits for the step's end): the run stops at once, exit 130, and says what it keeps."""
    td3_sqt = importlib.import_module("td3_sqt")
    update, calls = td3_sqt.TD3.update, []

    def update_then_ctrl_c_twice(self, *args):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
        return update(self, *args)

    monkeypatch.setattr(td3_sqt.TD3, "update", update_then_ctrl_c_twice)
    run_dir = tmp_path / "run"
    argv = [*as_argv({**BOX, "checkpoint_freq": 5}), "--run-dir", str(run_dir)]
    expected = "interrupted at once: the outputs and the last checkpoint, if any, are kept"
    assert_cli_exit(td3_sqt.main, argv, capsys, 130, expected)
    assert len(calls) == 3 and load(run_dir)["step"] == 10  # the last checkpoint: before the step of the Ctrl-Cs
    assert [r["step"] for r in eval_rows(run_dir)] == ["0", "10"]


def test_ctrl_c_without_checkpoints_writes_none_and_says_so(tmp_path, monkeypatch):
    """--checkpoint-freq 0: a Ctrl-C stops the run at the step's end without a checkpoint.pt, and the line says so."""
    td3_sqt = importlib.import_module("td3_sqt")
    update, calls = td3_sqt.TD3.update, []

    def update_then_ctrl_c(self, *args):
        calls.append(1)
        if len(calls) == 3:  # the update of step 11 (updates from step 9, learning_starts 8)
            os.kill(os.getpid(), signal.SIGINT)
        return update(self, *args)

    monkeypatch.setattr(td3_sqt.TD3, "update", update_then_ctrl_c)
    run_dir = tmp_path / "run"
    with pytest.raises(common.Interrupted) as stop:
        td3_sqt.train(td3_sqt.Args(**BOX, checkpoint_freq=0, run_dir=str(run_dir)))
    assert str(stop.value) == (
        "interrupted by SIGINT at step 11 (--checkpoint-freq 0: no checkpoint); the outputs are kept"
    )
    assert not (run_dir / common.CHECKPOINT).exists()
    assert [r["step"] for r in eval_rows(run_dir)] == ["0", "10"]


def test_the_nan_stop_names_four_and_counts_the_rest():
    """Many metrics go NaN together: the first four named, the rest counted; four are named without a count."""
    for count, names in ((6, "m0, m1, m2, m3 and 2 more"), (4, "m0, m1, m2, m3")):
        guard = common.DivergenceGuard(step=0, checkpoint_step=None)
        guard.observe({"ok": torch.tensor(1.0), **{f"m{i}": torch.tensor(float("nan")) for i in range(count)}})
        with pytest.raises(common.Diverged) as err:
            guard.check(1000)
        assert str(err.value) == (
            f"{names} became NaN or inf between steps 1 and 1000; stopped at step 1000, keeping no checkpoint and "
            "every output written so far"
        )


@pytest.mark.parametrize(
    "raised, code, said",
    [
        (KeyboardInterrupt(), 130, "interrupted at once: the outputs and the last checkpoint, if any, are kept"),
        (OSError(errno.EDQUOT, os.strerror(errno.EDQUOT), "/r/checkpoint.pt"), 1,
         f"error: [Errno {errno.EDQUOT}] {os.strerror(errno.EDQUOT)}: '/r/checkpoint.pt'; the run stopped, its files "
         "kept as last written whole"),
        (OSError(errno.EFBIG, os.strerror(errno.EFBIG), "/r/checkpoint.pt"), 1,
         f"error: [Errno {errno.EFBIG}] {os.strerror(errno.EFBIG)}: '/r/checkpoint.pt'; the run stopped, its files "
         "kept as last written whole"),
    ],
    ids=["ctrl-c-at-once", "quota", "file-too-large"],
)  # fmt: skip
def test_main_s_exit_codes_for_what_stops_a_run_from_outside(raised, code, said, capsys):
    """A Ctrl-C the run could not wait for: 130; a disk quota or file size limit at a write, as a full disk: 1; each
    one line. Another OSError is a bug's traceback, not a line."""
    td3_sqt = importlib.import_module("td3_sqt")

    def train(args):
        raise raised

    with pytest.raises(SystemExit) as exc:
        common.main(train, td3_sqt.Args, "td3_sqt.py", [])
    assert exc.value.code == code and capsys.readouterr().err == said + "\n"

    def denied(args):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), "/r/checkpoint.pt")

    with pytest.raises(PermissionError):
        common.main(denied, td3_sqt.Args, "td3_sqt.py", [])


def test_a_run_stopped_by_a_signal_exits_128_plus_the_signal_with_its_line(capsys):
    for signum, code in ((signal.SIGTERM, 143), (signal.SIGINT, 130)):
        stop = common.Interrupted(signum, 1234, Path("r"), "td3_sqt.py", checkpointed=False)

        def train(args, stop=stop):
            raise stop

        with pytest.raises(SystemExit) as exc:
            common.main(train, td3_sqt.Args, "td3_sqt.py", [])
        said = (
            f"interrupted by {signum.name} at step 1,234 (--checkpoint-freq 0: no checkpoint); the outputs are kept\n"
        )
        assert (exc.value.code, capsys.readouterr().err) == (code, said)


def test_a_sigterm_before_the_run_takes_it_over_exits_143_and_main_puts_the_handler_back(capsys):
    """From main's start until the run's own handler (a checkpoint at a step's end): SIGTERM exits 143 at once."""
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as exc:
        common.main(lambda args: signal.raise_signal(signal.SIGTERM), td3_sqt.Args, "td3_sqt.py", [])
    assert exc.value.code == 143 and signal.getsignal(signal.SIGTERM) is before


def test_the_last_of_two_resume_flags_is_the_run_resumed(in_tmp, capsys):
    """tyro takes a repeated flag's last value: so do the run's settings, read before tyro parses."""
    with pytest.raises(SystemExit) as exc:
        common.main(lambda args: None, td3_sqt.Args, "td3_sqt.py", ["--resume", "first", "--resume", "second"])
    assert (exc.value.code, capsys.readouterr().err) == (2, "error: --resume second: no such directory\n")


def test_the_dataset_fingerprint_covers_every_array():
    """A resumed offline run must train on the same data: the same arrays give the same fingerprint, one value
    changed in any of them (a terminal flag too) another."""
    rng = np.random.default_rng(0)
    arrays = dict(observations=rng.normal(size=(6, 3)), actions=rng.normal(size=(6, 2)), rewards=rng.normal(size=6),
                  next_observations=rng.normal(size=(6, 3)), terminals=np.zeros(6, np.float32))  # fmt: skip
    fingerprint = common.dataset_fingerprint(types.SimpleNamespace(**arrays))
    assert common.dataset_fingerprint(types.SimpleNamespace(**{k: v.copy() for k, v in arrays.items()})) == fingerprint
    for name in arrays:
        changed = {k: v.copy() for k, v in arrays.items()}
        changed[name].flat[-1] += 1.0
        assert common.dataset_fingerprint(types.SimpleNamespace(**changed)) != fingerprint, name


def test_a_run_resumed_on_another_device_is_warned_of(capsys, small_runs):
    """A run trained on another device goes on, but not bit for bit: said once, as a warning; on its own, nothing."""
    td3_sqt = importlib.import_module("td3_sqt")
    moved, stayed = small_runs("td3_sqt"), small_runs("td3_sqt")
    config = json.loads((moved / "config.json").read_text())
    (moved / "config.json").write_text(json.dumps({**config, "device": "cuda:0"}))
    capsys.readouterr()
    td3_sqt.train(common.resume_args(td3_sqt.Args, moved, "td3_sqt.py", total_timesteps=90))
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning: the run")]
    assert warnings == ["warning: the run trained on cuda:0; on cpu it goes on, but not bit for bit"]
    td3_sqt.train(common.resume_args(td3_sqt.Args, stayed, "td3_sqt.py", total_timesteps=90))
    assert "warning: the run" not in capsys.readouterr().err


def test_train_on_a_finished_run_returns_its_results(small_runs, capsys):
    """train() of a finished run trains nothing and returns what the run had: its evaluations, last metrics, alpha
    and t_switch (what a driver, tools/sweep.py's too, reads), no steps per second."""
    td3_sqt = importlib.import_module("td3_sqt")
    run_dir = small_runs("td3_sqt")
    state = load(run_dir)
    result = td3_sqt.train(common.resume_args(td3_sqt.Args, run_dir, "td3_sqt.py"))
    assert result["run_dir"] == run_dir.resolve()
    assert [e["step"] for e in result["evaluations"]] == [0, 30, 60]
    assert result["evaluations"] == state["log"]["evaluations"]
    assert result["metrics"] == {key: value.item() for key, value in state["loop"]["metrics"].items()}
    assert "losses/qf_loss" in result["metrics"]
    assert (result["alpha"], result["t_switch"], result["train_sps"]) == (0.5, 400, None)


def test_tensorboard_shows_each_step_once_after_a_crash_and_resume(tmp_path, monkeypatch):
    """What the crashed run logged after its checkpoint (the evaluation at step 15, the episode ending there) is
    purged when the resumed run logs again: TensorBoard has every point once, not the crashed run's beside the
    resumed run's."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    td3_sqt = importlib.import_module("td3_sqt")
    update, calls = td3_sqt.TD3.update, []

    def update_then_crash(self, *args):
        calls.append(1)
        if len(calls) == 8:  # step 16's update, after the evaluation at step 15
            raise RuntimeError("crash")
        return update(self, *args)

    monkeypatch.setattr(td3_sqt.TD3, "update", update_then_crash)
    run_dir = tmp_path / "run"
    with pytest.raises(RuntimeError, match="crash"):
        td3_sqt.train(td3_sqt.Args(**{**BOX, "eval_freq": 5}, checkpoint_freq=10, run_dir=str(run_dir)))
    assert load(run_dir)["step"] == 10 and [r["step"] for r in eval_rows(run_dir)] == ["0", "5", "10", "15"]
    monkeypatch.setattr(td3_sqt.TD3, "update", update)
    td3_sqt.train(common.resume_args(td3_sqt.Args, run_dir, "td3_sqt.py"))
    events = EventAccumulator(str(run_dir))
    events.Reload()
    assert [e.step for e in events.Scalars("charts/eval_return")] == [0, 5, 10, 15, 20]
    assert [e.step for e in events.Scalars("charts/episodic_return")] == [5, 10, 15, 20]


def test_tensorboard_s_evaluation_charts_are_the_evaluations(tmp_path):
    """charts/eval_return is each evaluation's mean return and charts/q_bias its Q estimate less its discounted
    return (RecordingBox's episodes terminate, so every state's return is complete), at the evaluation's step."""
    td3_sqt = importlib.import_module("td3_sqt")
    result = td3_sqt.train(td3_sqt.Args(**BOX, run_dir=str(tmp_path / "run")))
    scalars = read_scalars(tmp_path / "run")
    evaluations = result["evaluations"]
    assert [e["step"] for e in evaluations] == [0, 10, 20] and all(e["q_estimate"] is not None for e in evaluations)
    assert scalars["charts/eval_return"] == {e["step"]: pytest.approx(e["return_mean"], rel=1e-6) for e in evaluations}
    assert scalars["charts/q_bias"] == {
        e["step"]: pytest.approx(e["q_estimate"] - e["mc_return"], rel=1e-6, abs=1e-6) for e in evaluations
    }


def test_a_filesystem_without_locks_runs_and_resumes_unlocked(tmp_path, monkeypatch):
    """flock refused (ENOLCK: a network filesystem without locks): the run goes on without the lock, its --resume
    too."""
    td3_sqt = importlib.import_module("td3_sqt")

    def no_locks(fd, operation):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(common.fcntl, "flock", no_locks)
    run_dir = tmp_path / "run"
    td3_sqt.train(td3_sqt.Args(**BOX, checkpoint_freq=10, run_dir=str(run_dir)))
    td3_sqt.train(common.resume_args(td3_sqt.Args, run_dir, "td3_sqt.py", total_timesteps=30))
    assert [r["step"] for r in eval_rows(run_dir)] == ["0", "10", "20", "30"] and load(run_dir)["step"] == 30


def test_the_nan_stop_sums_finite_float32_metrics_without_overflow():
    """Two updates' losses of 3e38 each (finite float32) sum to 6e38, past float32's 3.4e38: the sums are float64,
    so nothing reads as inf and the check passes."""
    guard = common.DivergenceGuard(step=0, checkpoint_step=None)
    for _ in range(2):
        guard.observe({"losses/qf_loss": torch.tensor(3e38, dtype=torch.float32)})
    guard.check(10)
    assert guard.checked_step == 10


def test_the_nan_stop_names_a_metric_of_several_key_sets_once():
    """TD3's critic step and its actor step both report losses/qf_loss: NaN in both is named once."""
    guard = common.DivergenceGuard(step=0, checkpoint_step=None)
    nan = torch.tensor(float("nan"))
    guard.observe({"losses/qf_loss": nan})
    guard.observe({"losses/qf_loss": nan, "losses/actor_loss": torch.tensor(1.0)})
    with pytest.raises(common.Diverged) as err:
        guard.check(5)
    assert str(err.value) == (
        "losses/qf_loss became NaN or inf between steps 1 and 5; stopped at step 5, keeping no checkpoint and "
        "every output written so far"
    )


def test_the_next_checkpoint_from_a_step_just_before_one_is_that_one():
    """From a Ctrl-C's checkpoint at step 99 (freq 100), the next is 100, not 200; with freq 1 every step has one;
    the end (to extend a finished run) caps it; freq 0: none."""
    assert common.next_checkpoint_step(99, 100, 1000) == 100
    assert common.next_checkpoint_step(100, 100, 1000) == 200
    assert [common.next_checkpoint_step(s, 1, 4) for s in range(4)] == [1, 2, 3, 4]
    assert common.next_checkpoint_step(950, 100, 990) == 990
    assert common.next_checkpoint_step(5, 0, 1000) == -1


def test_rng_state_puts_back_python_s_numpy_s_torch_s_and_the_script_s_streams():
    """Every stream rng_state names: after set_rng_state the same draws come again (the four scripts draw from
    neither python's `random` nor numpy's global stream, so only this checks those two)."""
    import random

    saved_streams = (random.getstate(), np.random.get_state(), torch.get_rng_state())
    try:
        gen = np.random.default_rng(1)
        state = common.rng_state({"noise": gen}, torch.device("cpu"))

        def draws():
            return random.random(), float(np.random.rand()), torch.rand(1).item(), float(gen.random())

        first = draws()
        common.set_rng_state(state, {"noise": gen}, torch.device("cpu"))
        assert draws() == first
    finally:
        random.setstate(saved_streams[0]), np.random.set_state(saved_streams[1]), torch.set_rng_state(saved_streams[2])


def test_evaluation_and_log_are_due_at_the_last_step_of_a_total_no_interval_divides():
    """A 250-step run evaluating every 100: evaluations at 0, 100, 200 and 250 (the last step), none at 249; its
    losses are logged at each 1,000th step and at 250."""
    run = types.SimpleNamespace(args=types.SimpleNamespace(eval_freq=100, total_timesteps=250))
    assert [s for s in range(251) if common.Run.evaluation_due(run, s)] == [0, 100, 200, 250]
    assert [s for s in range(251) if common.Run.log_due(run, s)] == [0, 250]


def test_a_checkpoint_s_loop_state_and_log_come_back_whole(monkeypatch):
    """checkpoint_state then restore_state (an offline run, so no episode to replay): the latest metrics, SQT's alpha
    of the latest update, the evaluations, the evaluation time and the wall time so far, the step."""
    monkeypatch.setattr(common.time, "time", lambda: 1000.0)
    agent = types.SimpleNamespace(state_dict=lambda: {})
    saved = types.SimpleNamespace(
        args=types.SimpleNamespace(offline=True), metrics={"losses/qf_loss": torch.tensor(2.5)}, trained_alpha=0.3,
        loop_state=None, controller=None, evaluations=[{"step": 0}, {"step": 40}], start_time=900.0, eval_time=7.5,
        buffer=None, agent=agent, fingerprint="abc", rngs={}, device=torch.device("cpu"),
    )  # fmt: skip
    state = {**common.checkpoint_state(saved), "step": 40}
    monkeypatch.setattr(common.time, "time", lambda: 5000.0)  # resumed later
    run = types.SimpleNamespace(args=saved.args, loop_state=None, controller=None, rngs={}, device=saved.device)
    assert common.restore_state(run, state) is None
    assert (run.metrics, run.trained_alpha, run.evaluations) == (saved.metrics, 0.3, saved.evaluations)
    assert (run.eval_time, run.start_time, run.start_step) == (7.5, 5000.0 - 100.0, 40)


def test_resume_drops_a_row_cut_off_inside_its_step(in_tmp):
    """The kill came after the first digit of step 90's row: `9` has no newline, so it is cut off and dropped (read
    as a step, 9 <= 60 would be an evaluation before the checkpoint's)."""
    td3_sqt.main([*SMALL_TD3, "--run-dir", "run"])
    with open(in_tmp / "run" / "evaluations.csv", "a") as f:
        f.write("9")
    td3_sqt.main(["--resume", "run", "--total-timesteps", "90"])
    assert [row["step"] for row in read_csv(in_tmp / "run" / "evaluations.csv")] == ["0", "30", "60", "90"]


def test_an_offline_run_resumed_from_elsewhere_resumes_again_there(tmp_path, episodes, monkeypatch):
    """Resumed from data/ with --dataset at its path from there, its checkpoint holds that path while config.json
    keeps the first; a second resume from there goes on (the dataset is not a setting the two must agree on)."""
    (tmp_path / "data").mkdir()
    write_d4rl_hdf5(tmp_path / "data" / "hopper_medium-v2.hdf5", episodes)
    monkeypatch.chdir(tmp_path)
    td3_sqt.train(td3_sqt.Args(offline=True, dataset="data/hopper_medium-v2.hdf5", total_timesteps=20, eval_freq=10,
                               eval_episodes=1, checkpoint_freq=10, run_dir="run"))  # fmt: skip
    monkeypatch.chdir(tmp_path / "data")
    for total in ("30", "40"):
        td3_sqt.main(
            ["--resume", str(tmp_path / "run"), "--total-timesteps", total, "--dataset", "hopper_medium-v2.hdf5"]
        )
    rows = read_csv(tmp_path / "run" / "evaluations.csv")
    assert [row["step"] for row in rows] == ["0", "10", "20", "30", "40"]
    assert (
        torch.load(tmp_path / "run" / common.CHECKPOINT, weights_only=True)["args"]["dataset"]
        == "hopper_medium-v2.hdf5"
    )


def test_an_offline_run_records_its_device_and_charts_its_d4rl_scores(in_tmp, d4rl_hdf5):
    """config.json names the device the run trained on (--resume elsewhere warns from it), and TensorBoard's
    charts/normalized_score holds each evaluation's D4RL score, as evaluations.csv does."""
    result = td3_sqt.train(td3_sqt.Args(offline=True, dataset=str(d4rl_hdf5), total_timesteps=20, eval_freq=10,
                                        eval_episodes=1, run_dir="run"))  # fmt: skip
    assert json.loads((in_tmp / "run" / "config.json").read_text())["device"] == "cpu"
    scores = {int(row["step"]): float(row["normalized_score"]) for row in read_csv(in_tmp / "run" / "evaluations.csv")}
    charted = read_scalars(result["run_dir"])["charts/normalized_score"]
    assert sorted(charted) == sorted(scores) == [0, 10, 20]
    assert charted == pytest.approx(scores, abs=1e-4)


def test_a_filesystem_without_locks_leaves_no_descriptor_open(tmp_path, monkeypatch):
    """The directory's descriptor, opened for the lock the filesystem refuses, is closed (counted by the calls,
    not /proc: another thread's descriptors would move that count)."""
    opened, closed, real_open, real_close = [], [], os.open, os.close

    def refuse(fd, op):
        raise OSError(38, "Function not implemented")

    monkeypatch.setattr(common, "fcntl", types.SimpleNamespace(flock=refuse, LOCK_EX=2, LOCK_NB=4))

    def recording_open(path, *args, **kwargs):
        fd = real_open(path, *args, **kwargs)
        opened.extend([fd] if Path(path) == tmp_path else [])
        return fd

    monkeypatch.setattr(os, "open", recording_open)
    monkeypatch.setattr(os, "close", lambda fd: closed.append(fd) or real_close(fd))
    assert common.hold_run_dir(tmp_path) is None
    monkeypatch.undo()
    assert len(opened) == 1 and opened[0] in closed


def test_a_run_directory_under_a_shared_lock_is_still_refused(tmp_path):
    other = os.open(tmp_path, os.O_RDONLY)  # another open file: flock conflicts with it even in this process
    try:
        fcntl.flock(other, fcntl.LOCK_SH | fcntl.LOCK_NB)
        with pytest.raises(common.ConfigError) as err:
            common.hold_run_dir(tmp_path)
        assert str(err.value) == f"--resume {tmp_path}: the run is still going in another process; stop it first"
    finally:
        os.close(other)


def test_the_dataset_fingerprint_is_a_fixed_hash_of_all_the_bytes():
    data = types.SimpleNamespace(
        observations=np.arange(40, dtype=np.float32).reshape(20, 2),
        actions=np.zeros((20, 1), np.float32),
        rewards=np.arange(20, dtype=np.float32),
        next_observations=np.ones((20, 2), np.float32),
        terminals=np.float32([0] * 19 + [1]),
    )
    assert common.dataset_fingerprint(data) == "ef22e42de927a2760ab92e8faad70aee"
    data.terminals = np.float32([0] * 18 + [1, 0])  # a change past the arrays' first bytes
    assert common.dataset_fingerprint(data) == "cf03c8a4bcf55901e2dcbfe6480da5bd"


def test_the_reason_of_an_error_exactly():
    assert common._reason(RuntimeError("a:\nb. c")) == "a: b"  # the line after a colon, then the first sentence
    assert common._reason(RuntimeError("a:")) == "a:"
    assert common._reason(ValueError("")) == "ValueError"  # no text: the exception's name
    assert common._reason(ValueError("x" * 200)) == "x" * 200  # 200 exactly: not cut
    assert common._reason(ValueError("v1.2 fails. next")) == "v1.2 fails"  # a dot inside a word ends no sentence


class _FsPath:
    def __fspath__(self) -> str:
        return "some/dir"


def test_plain_values_turns_numpy_scalars_and_any_path_like_into_python_values():
    import dataclasses

    @dataclasses.dataclass
    class Args:
        alpha: float = 0.1
        run_dir: object = None
        dataset: object = None
        seed: int = 1

    plain = common.plain_values(Args(alpha=np.float64(0.25), run_dir=Path("a/b"), dataset=_FsPath(), seed=np.int64(3)))
    assert plain == {"run_dir": "a/b", "dataset": "some/dir", "alpha": 0.25, "seed": 3}
    assert [type(plain[k]) for k in ("alpha", "seed")] == [float, int]


def test_trained_state_is_the_networks_optimizers_and_trained_tensors_only():
    agent = types.SimpleNamespace(net=torch.nn.Linear(1, 1), log_alpha=torch.zeros(1, requires_grad=True))
    agent.opt = torch.optim.Adam(agent.net.parameters())
    agent.low, agent.steps = torch.full((1,), -float("inf")), 3  # untrained: may be infinite on purpose
    state = common.trained_state(agent)
    assert sorted(state) == ["log_alpha", "net", "opt"]
    assert state["opt"]["param_groups"][0]["params"] == [0, 1] and state["log_alpha"] is agent.log_alpha
    assert sorted(state["net"]) == ["bias", "weight"]


def _resumed(tmp_path, **state) -> common.Resumed:
    state = {"loop": {"metrics": {"loss": torch.tensor(0.5)}}, "log": {"evaluations": [{"step": 1000}]}, **state}
    config = {"args": {"alpha": 0.1, "t_switch": 500, "total_timesteps": 1234}}
    return common.Resumed(tmp_path, config, state, 1234, [])


def test_a_finished_run_says_so_and_returns_its_results_as_python_numbers(tmp_path, capsys):
    done = common.finished_run(_resumed(tmp_path))
    assert capsys.readouterr().err == f"{tmp_path} is finished (step 1,234); raise --total-timesteps to extend it\n"
    assert done == {"run_dir": tmp_path, "evaluations": [{"step": 1000}], "metrics": {"loss": 0.5},
                    "alpha": 0.1, "t_switch": 500, "train_sps": None}  # fmt: skip
    assert type(done["metrics"]["loss"]) is float


@pytest.mark.parametrize("error", [KeyError("'actor'"), IndexError("list index out of range")])
def test_a_checkpoint_missing_a_part_is_one_line(tmp_path, error):
    with pytest.raises(common.ConfigError) as err, common.loading_checkpoint(_resumed(tmp_path, dataset=None), None):
        raise error
    assert str(err.value) == f"--resume {tmp_path}: checkpoint.pt does not fit this run ({common._reason(error)})"


def test_continue_run_records_the_extension_and_keeps_the_checkpoint_s_rows(tmp_path, capsys):
    import json
    import re

    (tmp_path / "evaluations.csv").write_bytes(b"step,x\n100,1\n200,2\n300,3\n")
    config = {"args": {"total_timesteps": 1000}, "device": "cpu", "extensions": [{"from_total_timesteps": 500}]}
    resumed = common.Resumed(tmp_path, config, {}, 800, [b"step,x\n", b"100,1\n"])
    common.continue_run(resumed, 1001, torch.device("cpu"))
    assert (tmp_path / "evaluations.csv").read_bytes() == b"step,x\n100,1\n"
    written = json.loads((tmp_path / "config.json").read_text())
    assert written["args"] == {"total_timesteps": 1001}
    first, record = written["extensions"]
    assert first == {"from_total_timesteps": 500}  # an earlier extension stays
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d[+-]\d{4}", record.pop("time"))
    assert record == {"from_total_timesteps": 1000, "to_total_timesteps": 1001, "at_step": 800}
    assert capsys.readouterr().err == ""  # the same device: no warning


def test_continue_run_at_the_same_total_writes_no_config(tmp_path, capsys):
    resumed = common.Resumed(tmp_path, {"args": {"total_timesteps": 1000}}, {}, 800, [b"step,x\n"])
    common.continue_run(resumed, 1000, torch.device("cuda:0"))  # a config.json without a device: no warning
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evaluations.csv"]
    assert capsys.readouterr().err == ""


def test_an_offline_checkpoint_into_an_online_run_is_refused(tmp_path):
    resumed = _resumed(tmp_path, dataset="9bc7a54ee8d76fedb2bd7e654d25dbff")
    with pytest.raises(common.ConfigError) as err, common.loading_checkpoint(resumed, None):
        pass
    assert str(err.value) == f"--resume {tmp_path}: the dataset is not the one the run trained on"
