"""--alpha auto: SQT's alpha set online by common.AlphaController from the critic's measured bias.

The signal against a hand computation (a terminated episode with SAC's entropy terms, a truncated
one whose late states have no nearly complete return, an episode not recorded throughout), the
rule's steps, bounds and return to exactly 0, the window, skipped updates, the controller's state
through torch.save; then in all four scripts: the one-line errors, what a run records of it, and
a run extended from its checkpoint equal to the straight run (the controller's state included)."""

from __future__ import annotations

import csv
import importlib
import io
import json
import math
import types

import numpy as np
import pytest
import torch
from conftest import SCRIPTS, assert_cli_error, read_csv, read_scalars
from test_long_runs import assert_same_state, eval_rows, load

import common

GAMMA = 0.5  # H = 7: 0.5^7 = 0.0078 <= 0.01 < 0.5^6


def controller(start: int = 5, **changes) -> common.AlphaController:
    settings = dict(auto_step=0.5, auto_floor=0.01, auto_max=0.05, auto_interval=10, auto_window=8, auto_min_states=2)
    return common.AlphaController(types.SimpleNamespace(**{**settings, "gamma": GAMMA, **changes}), start)


def play(ctrl: common.AlphaController, obs: list[float], rewards: list[float], terminated: bool,
         entropy: list[float] | None = None, length: int | None = None) -> None:  # fmt: skip
    """One scripted episode: observation i is [obs[i]], actions are zero."""
    for i, reward in enumerate(rewards):
        ctrl.record(np.array([obs[i]]), np.zeros(1, np.float32), reward, 0.0 if entropy is None else entropy[i])
    ctrl.end_episode(len(rewards) if length is None else length, terminated)


def q_of_obs(offset: float = 0.0):
    """A stand-in critic: Q(s, a) = s + 100 a + offset (the actions taken are zero)."""
    return lambda states, actions: states[:, 0] + 100.0 * actions[:, 0] + offset


def scripted(**changes) -> common.AlphaController:
    ctrl = controller(**changes)
    # Terminated: every state's return is complete; soft returns with the later steps' entropy terms.
    play(ctrl, [10, 20, 30], [1.0, 2.0, 3.0], True, entropy=[0.1, 0.2, 0.3])
    # Truncated after 9 steps: only states with >= 7 rewards to go (the first 3) count.
    play(ctrl, list(range(1, 10)), [1.0] * 9, False)
    # Not recorded throughout (2 of 3 steps): left out.
    play(ctrl, [1000, 1000], [5.0, 5.0], True, length=3)
    return ctrl


# Hand computation: G2 = 3, G1 = 2 + 0.5 (3 + 0.3), G0 = 1 + 0.5 (2 + 0.2 + 0.5 (3 + 0.3)); the
# truncated episode's first three: sum_k 0.5^k over its 9, 8, 7 remaining rewards.
RETURNS = [1 + 0.5 * (2.2 + 0.5 * 3.3), 2 + 0.5 * 3.3, 3.0, 2 * (1 - 0.5**9), 2 * (1 - 0.5**8), 2 * (1 - 0.5**7)]
BIAS = (10 + 20 + 30 + 1 + 2 + 3) / 6 - sum(RETURNS) / 6


def test_the_signal_is_the_bias_on_states_with_a_complete_return():
    ctrl = scripted()
    np.testing.assert_allclose(ctrl.samples["returns"], RETURNS, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ctrl.samples["obs"][:, 0], [10, 20, 30, 1, 2, 3])
    assert not ctrl.due(4) and ctrl.due(5)  # the first update is due at start (t_switch)
    out = ctrl.update(5, q_of_obs())
    assert out["states"] == 6
    assert out["bias"] == pytest.approx(BIAS, rel=1e-12)
    assert out["normalizer"] == pytest.approx(abs(BIAS), rel=1e-12)  # the first |bias|
    assert ctrl.next_update == 15 and not ctrl.due(14)


def test_the_rule_steps_multiplicatively_is_bounded_and_returns_to_zero():
    ctrl = scripted()
    alphas = [ctrl.update(5 + 10 * i, q_of_obs())["alpha"] for i in range(5)]
    # From 0 an overestimation sets the floor; then * exp(0.5) per update (u = 1), up to the maximum.
    assert alphas == pytest.approx([0.01, 0.01 * math.e**0.5, 0.01 * math.e, 0.01 * math.e**1.5, 0.05], rel=1e-12)
    # Underestimating now (Q 100 lower): m <- 0.95 m + 0.05 |bias|, u = clip(bias / m) = -1.
    out = ctrl.update(60, q_of_obs(-100.0))
    assert out["bias"] == pytest.approx(BIAS - 100, rel=1e-12)
    assert out["normalizer"] == pytest.approx(0.95 * abs(BIAS) + 0.05 * abs(BIAS - 100), rel=1e-12)
    assert out["alpha"] == pytest.approx(0.05 * math.e**-0.5, rel=1e-12)
    down = [ctrl.update(70 + 10 * i, q_of_obs(-100.0))["alpha"] for i in range(4)]
    # 0.0184, 0.0112, then below the floor: exactly 0, the base algorithm; and it stays there.
    assert down[:2] == pytest.approx([0.05 * math.e**-1, 0.05 * math.e**-1.5], rel=1e-12)
    assert down[2:] == [0.0, 0.0]


def test_a_small_bias_moves_alpha_less():
    ctrl = scripted()
    ctrl.update(5, q_of_obs())
    ctrl.update(15, q_of_obs())  # alpha 0.01 e^0.5, m = |BIAS|
    out = ctrl.update(25, q_of_obs(-BIAS / 2))  # half the bias: u = 0.5 / m', m' = m (0.95 + 0.025)
    u = (BIAS / 2) / (0.975 * BIAS)
    assert out["alpha"] == pytest.approx(0.01 * math.e**0.5 * math.exp(0.5 * u), rel=1e-12)


def test_the_window_keeps_the_most_recent_states_and_too_few_skip():
    ctrl = controller(auto_window=4)
    play(ctrl, [10, 20, 30], [1.0, 2.0, 3.0], True, entropy=[0.1, 0.2, 0.3])
    play(ctrl, list(range(1, 10)), [1.0] * 9, False)
    np.testing.assert_array_equal(ctrl.samples["obs"][:, 0], [30, 1, 2, 3])
    few = controller(auto_min_states=7)
    play(few, [10, 20, 30], [1.0, 2.0, 3.0], True)
    assert few.update(5, q_of_obs()) == {"states": 3}
    assert few.alpha == 0.0 and few.normalizer == 0.0 and few.next_update == 15


def test_an_update_with_exactly_the_least_states_is_made():
    """--auto-min-states is the least an update uses: with exactly that many states it updates (from 0 an
    overestimation sets the floor), with one fewer it is skipped."""
    out = scripted(auto_min_states=6).update(5, q_of_obs())
    assert out["states"] == 6 and out["alpha"] == 0.01 and out["bias"] == pytest.approx(BIAS, rel=1e-12)
    assert scripted(auto_min_states=7).update(5, q_of_obs()) == {"states": 6}


def test_the_controller_state_goes_through_a_checkpoint():
    ctrl = scripted()
    ctrl.update(5, q_of_obs())
    for o in (7.0, 8.0):  # an episode in progress: two of its steps so far
        ctrl.record(np.array([o]), np.zeros(1, np.float32), 1.0, 0.0)
    buffer = io.BytesIO()
    torch.save(ctrl.state_dict(), buffer)
    buffer.seek(0)
    again = controller()
    again.load_state_dict(torch.load(buffer, weights_only=True))
    for c in (ctrl, again):  # the episode goes on: 5 steps, all recorded
        for o in (9.0, 10.0, 11.0):
            c.record(np.array([o]), np.zeros(1, np.float32), 1.0, 0.0)
        c.end_episode(5, True)
    a, b = ctrl.update(15, q_of_obs()), again.update(15, q_of_obs())
    assert a == b and a["states"] == 8
    for key in ("obs", "actions", "returns"):
        np.testing.assert_array_equal(ctrl.samples[key], again.samples[key])


# --- in the scripts ----------------------------------------------------------------------------
COSTLY = "sqt_test_envs:CostlyHopper-v0"  # returns far below a fresh critic's ~0: alpha goes up
SMALL = {
    "td3_sqt": dict(total_timesteps=1200, learning_starts=200, batch_size=32),
    "td7_sqt": dict(total_timesteps=1200, learning_starts=200, batch_size=32, hidden_dim=32, zs_dim=32),
    "maxmin_sqt": dict(total_timesteps=800, learning_starts=200, batch_size=16),
    "redq_sqt": dict(total_timesteps=600, learning_starts=200, batch_size=16, num_q=4, utd_ratio=2),
}
AUTO = dict(env_id=COSTLY, alpha="auto", auto_interval=100, auto_window=300, auto_min_states=20, eval_freq=100,
            eval_episodes=1)  # fmt: skip


@pytest.mark.parametrize("name", SCRIPTS)
def test_the_one_line_errors(name, in_tmp, capsys, d4rl_hdf5):
    main = importlib.import_module(name).main
    assert_cli_error(main, ["--offline", "--dataset", str(d4rl_hdf5), "--alpha", "auto"], capsys,
                     "--alpha auto is online only")  # fmt: skip
    assert_cli_error(main, ["--alpha", "auto", "--alpha-ramp-steps", "100"], capsys,
                     "--alpha-ramp-steps does not apply to --alpha auto")  # fmt: skip
    assert_cli_error(main, ["--alpha", "auto", "--auto-floor", "2", "--auto-max", "1"], capsys,
                     "--auto-floor 2.0 must be below --auto-max 1.0")  # fmt: skip
    assert_cli_error(main, ["--alpha", "autox"], capsys, "--alpha")
    # without --alpha auto an --auto-* flag was ignored: the run went on with the paper's alpha (here: 1 step)
    for argv in (["--auto-step", "0.1"], ["--alpha", "0.5", "--auto-window", "10"]):
        assert_cli_error(main, [*argv, "--total-timesteps", "1", "--eval-episodes", "1"], capsys,
                         f"error: {argv[-2]} applies only with --alpha auto, which this run does not use")  # fmt: skip


def test_several_auto_flags_without_alpha_auto_name_the_first_of_them():
    td3_sqt = importlib.import_module("td3_sqt")
    with pytest.raises(common.ConfigError) as err:
        common.check_args(td3_sqt.Args(alpha=0.5, auto_step=0.1, auto_window=10))
    assert str(err.value) == "--auto-step applies only with --alpha auto, which this run does not use"


def test_a_floor_not_below_the_maximum_is_refused(in_tmp, capsys):
    assert_cli_error(importlib.import_module("td3_sqt").main, ["--alpha", "auto", "--auto-floor", "0.5",
                     "--auto-max", "0.5"], capsys, "--auto-floor 0.5 must be below --auto-max 0.5")  # fmt: skip


def test_a_run_gives_the_controller_every_step_the_agent_acts_in(in_tmp):
    """A tiny run (RecordingBox's 5-step episodes, each terminated, reward 0; learning from step 10): the controller
    records the steps from learning_starts on, as they were played, so the episodes of steps 10-14 and 15-19 join
    its window whole; its updates at the episodes' ends (every 5 steps) see 0, 0, 5 and 10 states."""
    import sqt_test_envs

    td3_sqt = importlib.import_module("td3_sqt")
    sqt_test_envs.RecordingBox.RECORDED.clear()
    td3_sqt.train(td3_sqt.Args(env_id="sqt_test_envs:RecordingBox-v0", seed=3, total_timesteps=20, learning_starts=10,
                               batch_size=4, eval_freq=20, eval_episodes=1, alpha="auto", auto_interval=5,
                               auto_min_states=10, checkpoint_freq=20, run_dir="run"))  # fmt: skip
    (played,) = [env.steps for env in sqt_test_envs.RecordingBox.RECORDED if env.reset_seeds[:1] == [3]]
    samples = load(in_tmp / "run")["loop"]["alpha_controller"]["samples"]
    np.testing.assert_array_equal(samples["obs"].numpy(), np.stack([obs for obs, _, _ in played[10:20]]))
    np.testing.assert_array_equal(samples["actions"].numpy(), np.stack([action for _, action, _ in played[10:20]]))
    assert samples["returns"].tolist() == [0.0] * 10
    assert read_scalars(in_tmp / "run")["auto_alpha/states"] == {5: 0.0, 10: 0.0, 15: 5.0, 20: 10.0}


def test_an_episode_s_end_is_charted_at_the_next_step_and_told_to_the_controller_as_it_ended():
    """Run.end_episode at the end of step 41 (of steps 0, 1, ...): the return and length at step 42, the length
    and how the episode ended to the controller, and its update, when due, charted under auto_alpha/."""
    calls = []
    writer = types.SimpleNamespace(add_scalar=lambda tag, value, step: calls.append((tag, value, step)))
    ctrl = types.SimpleNamespace(
        end_episode=lambda length, terminated: calls.append(("end_episode", length, terminated)),
        due=lambda step: calls.append(("due", step)) or True,
        update=lambda step, q_taken: calls.append(("update", step, q_taken)) or {"alpha": 0.25, "bias": -1.5},
    )
    run = object.__new__(common.Run)
    run.global_step, run.out, run.controller, run.q_value = 41, types.SimpleNamespace(writer=writer), ctrl, "q"
    run.env = types.SimpleNamespace(episode_return=12.5, episode_length=7)
    run.end_episode(False)
    assert calls == [("charts/episodic_return", 12.5, 42), ("charts/episodic_length", 7, 42),
                     ("end_episode", 7, False), ("due", 42), ("update", 42, "q"),
                     ("auto_alpha/alpha", 0.25, 42), ("auto_alpha/bias", -1.5, 42)]  # fmt: skip


def test_td7_gives_the_controller_only_the_steps_its_policy_acts_in(in_tmp):
    """TD7's policy acts from the first episode end at or after learning_starts (5: the end of step 9). The
    episode of steps 5-9, from learning_starts on but random (the action space's samples, not the policy's),
    is left out: the controller's window holds the episodes of steps 10-14 and 15-19 only, their actions in
    the agent's [-1, 1] space (the buffer's), their returns complete (0) because each episode terminated."""
    import sqt_test_envs

    td7_sqt = importlib.import_module("td7_sqt")
    sqt_test_envs.RecordingBox.RECORDED.clear()
    td7_sqt.train(td7_sqt.Args(env_id="sqt_test_envs:RecordingBox-v0", seed=3, total_timesteps=20, learning_starts=5,
                               batch_size=4, hidden_dim=16, zs_dim=8, eval_freq=20, eval_episodes=1, alpha="auto",
                               auto_interval=5, auto_min_states=10, checkpoint_freq=20, run_dir="run"))  # fmt: skip
    (played,) = [env.steps for env in sqt_test_envs.RecordingBox.RECORDED if env.reset_seeds[:1] == [3]]
    samples = load(in_tmp / "run")["loop"]["alpha_controller"]["samples"]
    np.testing.assert_array_equal(samples["obs"].numpy(), np.stack([obs for obs, _, _ in played[10:20]]))
    scale, bias = np.array([1.0, 2.5]), np.array([0.0, 0.5])  # RecordingBox's bounds [-1, 1] x [-2, 3]
    agents = np.stack([(action - bias) / scale for _, action, _ in played[10:20]])
    np.testing.assert_allclose(samples["actions"].numpy(), agents, rtol=0, atol=1e-6)
    assert samples["returns"].tolist() == [0.0] * 10


@pytest.fixture(scope="module")
def auto_runs(tmp_path_factory):
    """`auto_runs(name)`: (straight run to T, run to T/2 extended to T) of script `name`."""
    import sys

    from conftest import ROOT

    sys.path.insert(0, str(ROOT / "tests"))  # gymnasium imports sqt_test_envs for the env id
    made = {}

    def run(name: str):
        if name not in made:
            module = importlib.import_module(name)
            folder = tmp_path_factory.mktemp(f"auto_{name}")
            settings = {**SMALL[name], **AUTO}
            total = settings["total_timesteps"]
            module.train(module.Args(**settings, checkpoint_freq=total, run_dir=str(folder / "straight")))
            half = {**settings, "total_timesteps": total // 2}
            module.train(module.Args(**half, checkpoint_freq=total, run_dir=str(folder / "extended")))
            module.train(common.resume_args(module.Args, folder / "extended", f"{name}.py", total_timesteps=total))
            made[name] = folder / "straight", folder / "extended"
        return made[name]

    return run


@pytest.mark.slow
@pytest.mark.parametrize("name", SCRIPTS)
def test_a_run_records_the_controller(name, auto_runs):
    straight, _ = auto_runs(name)
    config = json.loads((straight / "config.json").read_text())
    assert config["algorithm"].endswith("+SQT") and config["args"]["alpha"] == "auto"
    assert config["args"]["t_switch"] == common.AUTO_T_SWITCH
    assert config["sources"]["t_switch"].startswith("--alpha auto")
    assert {k: config["args"][k] for k in ("auto_interval", "auto_window", "auto_min_states")} == {
        "auto_interval": 100, "auto_window": 300, "auto_min_states": 20}  # fmt: skip
    scalars = read_scalars(straight)
    alphas = scalars["auto_alpha/alpha"]
    assert set(scalars["auto_alpha/bias"]) == set(scalars["auto_alpha/normalizer"]) == set(alphas)
    assert set(alphas) <= set(scalars["auto_alpha/states"])  # skipped updates log their states only
    assert all(b > 0 for b in scalars["auto_alpha/bias"].values())  # the costly env: overestimated
    assert max(alphas.values()) > common.RunArgs.auto_floor  # raised past the floor
    rows = read_csv(straight / "evaluations.csv")
    assert rows[0]["alpha"] == "0" and float(rows[-1]["alpha"]) > 0  # the alpha in force at each evaluation


@pytest.mark.slow
@pytest.mark.parametrize("name", SCRIPTS)
def test_a_resumed_auto_run_is_the_straight_run(name, auto_runs):
    straight, extended = auto_runs(name)
    assert eval_rows(extended) == eval_rows(straight)
    state = load(extended)
    assert state["loop"]["alpha_controller"]["alpha"] > 0
    assert_same_state(state, load(straight))
    assert read_scalars(extended)["auto_alpha/alpha"] == read_scalars(straight)["auto_alpha/alpha"]


def test_an_old_runs_evaluations_csv_without_the_alpha_column_is_refused(tmp_path):
    """A run made before the alpha column: --resume refuses it in one line, and changes nothing."""
    td3_sqt = importlib.import_module("td3_sqt")
    run_dir = tmp_path / "run"
    small = dict(total_timesteps=40, learning_starts=20, eval_freq=20, eval_episodes=1, checkpoint_freq=40,
                 alpha=0.5, t_switch=0, run_dir=str(run_dir))  # fmt: skip
    td3_sqt.train(td3_sqt.Args(**small))
    path = run_dir / "evaluations.csv"
    rows = list(csv.reader(path.open()))
    with path.open("w", newline="") as f:
        csv.writer(f).writerows([row[:-1] for row in rows])  # as an older script wrote it
    before = path.read_bytes()
    with pytest.raises(common.ConfigError, match="evaluations.csv has columns .* this script's are"):
        td3_sqt.train(common.resume_args(td3_sqt.Args, run_dir, "td3_sqt.py", total_timesteps=60))
    assert path.read_bytes() == before


def _zero_bias(ctrl: common.AlphaController):
    """A critic whose mean over the window is the returns' mean exactly: a bias of 0."""
    return lambda states, actions: ctrl.samples["returns"].copy()


def test_from_zero_a_bias_of_exactly_zero_leaves_alpha_at_zero():
    """u = 0 is no overestimation: alpha stays 0 (only u > 0 sets the floor)."""
    ctrl = scripted()
    out = ctrl.update(5, _zero_bias(ctrl))
    assert out == {"alpha": 0.0, "bias": 0.0, "normalizer": 0.0, "states": 6}


def test_alpha_at_the_floor_with_a_bias_of_zero_stays_at_the_floor():
    """From the floor (0.01), u = 0 multiplies alpha by exp(0) = 1: exactly the floor, which is kept (alpha goes to 0
    only below it)."""
    ctrl = scripted()
    assert ctrl.update(5, q_of_obs())["alpha"] == 0.01
    out = ctrl.update(15, _zero_bias(ctrl))
    assert (out["alpha"], out["bias"]) == (0.01, 0.0)
    assert out["normalizer"] == pytest.approx(0.95 * abs(BIAS), rel=1e-12)


def test_the_next_update_is_due_an_interval_after_the_update_s_step():
    """An update made late (at the end of an episode that ended at step 8, due from 5) sets the next at 8 + 10."""
    ctrl = scripted()
    ctrl.update(8, q_of_obs())
    assert ctrl.next_update == 18 and not ctrl.due(17) and ctrl.due(18)


def test_a_checkpoint_holds_the_alpha_controller_and_gives_it_back():
    """--alpha auto's controller through checkpoint_state and restore_state: its alpha, normalizer, next update and
    window as they were (the fast tier's resume tests run no controller)."""
    ctrl = scripted()
    ctrl.update(5, q_of_obs())
    agent = types.SimpleNamespace(state_dict=lambda: {})
    saved = types.SimpleNamespace(
        args=types.SimpleNamespace(offline=True), metrics={}, trained_alpha=0.0, loop_state=None, controller=ctrl,
        evaluations=[], start_time=0.0, eval_time=0.0, buffer=None, agent=agent, fingerprint=None, rngs={},
        device=torch.device("cpu"),
    )  # fmt: skip
    state = {**common.checkpoint_state(saved), "step": 9}
    fresh = scripted(start=0)
    run = types.SimpleNamespace(args=saved.args, loop_state=None, controller=fresh, rngs={}, device=saved.device)
    common.restore_state(run, state)
    assert (fresh.alpha, fresh.normalizer, fresh.next_update) == (0.01, ctrl.normalizer, 15)
    np.testing.assert_array_equal(fresh.samples["returns"], ctrl.samples["returns"])
