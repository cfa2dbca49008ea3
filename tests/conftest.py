"""Fixtures every algorithm's tests share: every test's own scratch working directory, tiny offline
datasets the tests write themselves (no download is possible here), malformed ones, the bad-input
check, readers for a run's outputs, and the smoke run that several test files inspect."""

from __future__ import annotations

import csv
import importlib
import os
import sys
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# The suite runs on the CPU, also on a machine with a GPU: its bit-for-bit checks are the CPU's, and
# every Args() there defaults to --cuda. Hidden before torch initializes CUDA, so in-process and in
# the subprocesses the tests start; tests/test_device_check.py gives its own subprocesses the GPUs back.
VISIBLE_GPUS = os.environ.get("CUDA_VISIBLE_DEVICES")
os.environ["CUDA_VISIBLE_DEVICES"] = ""

MINARI_ID = "sqttest/hopper/tiny-v0"
SCRIPTS = ["td3_sqt", "td7_sqt", "maxmin_sqt", "redq_sqt"]

# The smoke run: 1,200 steps, learning from 900 (updates before t_switch 1,000 and after it, so the
# losses logged at 1,000 and at the last step, 1,200, straddle the switch), evaluations every 1,000 and at the end.
SMOKE = dict(total_timesteps=1200, learning_starts=900, t_switch=1000, eval_freq=1000, eval_episodes=2,
             save_model=True)  # fmt: skip
# Per script, what its smoke run sets on top: TD3 and TD7 a command-line alpha (MaxMin and REDQ
# take the paper's); TD7 small networks, MaxMin and REDQ small batches and ensembles, to fit CI.
SMOKE_OVERRIDES = {
    "td3_sqt": dict(alpha=0.3),
    "td7_sqt": dict(alpha=0.3, hidden_dim=32, zs_dim=32, batch_size=32),
    "maxmin_sqt": dict(batch_size=32, utd_ratio=2),
    "redq_sqt": dict(batch_size=32, num_q=5, utd_ratio=2),
}


def hopper_episodes(num_steps: int = 1500, max_len: int = 100, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Random-policy Hopper-v5 episodes, cut at `max_len` steps so the data holds both
    terminations and time-limit truncations."""
    env = gym.make("Hopper-v5")
    env.action_space.seed(seed)
    episodes, steps = [], 0
    while steps < num_steps:
        obs, _ = env.reset(seed=seed + len(episodes))
        ep = {"observations": [obs], "actions": [], "rewards": [], "terminations": [], "truncations": []}
        for t in range(max_len):
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            truncated = truncated or t == max_len - 1
            for key, value in zip(
                ("observations", "actions", "rewards", "terminations", "truncations"),
                (obs, action, reward, terminated, truncated and not terminated),
                strict=True,
            ):
                ep[key].append(value)
            if terminated or truncated:
                break
        episodes.append({key: np.asarray(value) for key, value in ep.items()})
        steps += len(ep["actions"])
    env.close()
    return episodes


def write_d4rl_hdf5(path: Path, episodes: list[dict[str, np.ndarray]], **replace: np.ndarray) -> Path:
    """D4RL's layout: one row per step, `terminals` and `timeouts` flags, no next_observations.
    `replace` swaps or (with None) drops a key, to make malformed files."""
    data = {
        "observations": np.concatenate([ep["observations"][:-1] for ep in episodes]),
        "actions": np.concatenate([ep["actions"] for ep in episodes]),
        "rewards": np.concatenate([ep["rewards"] for ep in episodes]),
        "terminals": np.concatenate([ep["terminations"] for ep in episodes]),
        "timeouts": np.concatenate([ep["truncations"] for ep in episodes]),
    }
    data.update(replace)
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            if value is not None:
                f[key] = value
    return path


# --- the two tiers ---------------------------------------------------------------------------
SLOW_LEFT_OUT = pytest.StashKey[int]()


def pytest_addoption(parser) -> None:
    parser.addoption("--slow", action="store_true",
                     help="also run the tests marked slow: the whole contract, as .ci/run does")  # fmt: skip


def pytest_collection_modifyitems(config, items) -> None:
    """Without --slow (or an -m of the user's own) the tests marked slow are left out: that is the
    contributor's loop, the README's test command. Each slow test checks more of what the fast tier
    already covers at smoke scale, or pays for a cold compile or a minute of training (tests/README.md)."""
    for item in items:  # under xdist's --dist loadgroup, one worker per script: it compiles and trains each once
        params = item.callspec.params.values() if hasattr(item, "callspec") else ()
        script = next((v for v in params if isinstance(v, str) and v in SCRIPTS), None)
        if script is not None:
            item.add_marker(pytest.mark.xdist_group(script))
    if config.getoption("--slow") or config.getoption("markexpr"):
        return
    slow = [item for item in items if item.get_closest_marker("slow")]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [item for item in items if not item.get_closest_marker("slow")]
    config.stash[SLOW_LEFT_OUT] = len(slow)


def pytest_terminal_summary(terminalreporter, config) -> None:
    left_out = config.stash.get(SLOW_LEFT_OUT, 0)  # (0 under xdist, whose controller collects nothing)
    if left_out:
        tests = f"{left_out} slow test{'s' * (left_out != 1)}"
        terminalreporter.write_line(f"fast tier: {tests} left out; --slow runs them too")


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """One CPU thread, as every train() pins it (common.seed_everything): the unit tests then run
    as fast, and as reproducibly, before the first run as after it."""
    import torch

    torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def no_compiling_by_default(request, monkeypatch):
    """No test's run compiles unless it asks for --compile (or is marked compiles_by_default): a
    test made long enough for the default to compile fails at its first compiled step instead of
    adding its compiling, tens of seconds, to the suite's time."""
    if request.node.get_closest_marker("compiles_by_default"):
        return
    import common

    choose, compile_step, default_on = common.choose_compile, common.compile_step, []

    def choose_compile(asked, updates, missing):  # each new run decides before it builds its steps
        use, why = choose(asked, updates, missing)
        default_on[:] = [why] if use and asked is None else []
        return use, why

    def compile_step_asked_for(fn, cuda_graphs, device):
        assert not default_on, f"this test's run compiles by default ({default_on[0]}): give it fewer steps"
        return compile_step(fn, cuda_graphs, device)

    monkeypatch.setattr(common, "choose_compile", choose_compile)
    monkeypatch.setattr(common, "compile_step", compile_step_asked_for)


@pytest.fixture(scope="session")
def episodes() -> list[dict[str, np.ndarray]]:
    return hopper_episodes()


@pytest.fixture(scope="session")
def box_hdf5(tmp_path_factory) -> tuple[Path, dict[str, np.ndarray]]:
    """A D4RL-format file of 30 random transitions with RecordingBox's sizes (3-dim states, 2-dim
    actions in [-1, 1] x [-2, 3]), one episode that terminates; and that episode."""
    rng = np.random.default_rng(0)
    n = 30
    episode = {"observations": rng.normal(size=(n + 1, 3)), "actions": rng.uniform([-1, -2], [1, 3], (n, 2)),
               "rewards": rng.normal(size=n), "terminations": np.eye(1, n, n - 1, dtype=bool)[0],
               "truncations": np.zeros(n, bool)}  # fmt: skip
    return write_d4rl_hdf5(tmp_path_factory.mktemp("box") / "box.hdf5", [episode]), episode


@pytest.fixture(scope="session")
def d4rl_hdf5(tmp_path_factory, episodes) -> Path:
    """A tiny `hopper_medium-v2.hdf5` in D4RL's format (the name lets scripts infer Hopper-v4)."""
    return write_d4rl_hdf5(tmp_path_factory.mktemp("d4rl") / "hopper_medium-v2.hdf5", episodes)


@pytest.fixture(scope="session")
def minari_root(tmp_path_factory, episodes) -> Path:
    """A tiny Minari dataset `sqttest/hopper/tiny-v0`, written with create_dataset_from_buffers
    (no jax needed), under its own MINARI_DATASETS_PATH."""
    import os
    import warnings

    import minari
    from minari.data_collector import EpisodeBuffer

    root = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        buffers = [EpisodeBuffer(id=i, **{key: ep[key] for key in ep}) for i, ep in enumerate(episodes)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # minari warns about missing author/description metadata
            minari.create_dataset_from_buffers(MINARI_ID, buffers, env="Hopper-v5", algorithm_name="random")
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
    return root


@pytest.fixture
def minari_id(minari_root, monkeypatch) -> str:
    """The id of the tiny Minari dataset, with MINARI_DATASETS_PATH pointing at it."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_root))
    return MINARI_ID


@pytest.fixture(scope="session", autouse=True)
def session_scratch_dir(tmp_path_factory):
    """The session's fixtures run in a scratch directory too: nothing the suite does reads or
    writes the checkout's `runs/`, `data/` or `sweeps/`."""
    old = Path.cwd()
    os.chdir(tmp_path_factory.mktemp("session_cwd"))
    yield
    os.chdir(old)


@pytest.fixture(autouse=True)
def scratch_dir(tmp_path, monkeypatch) -> Path:
    """Every test runs in its own tmp_path, so a `runs/` or `data/` the user's own runs left in the
    checkout is neither seen nor written by the suite (tests/test_scratch_dir.py)."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture
def in_tmp(scratch_dir) -> Path:
    """The scratch directory the test runs in, by name, for tests that look at what lands there."""
    return scratch_dir


def assert_cli_error(main, argv: list[str], capsys, expected: str) -> None:
    """Bad input: exit code 2, one line on stderr naming the problem, no traceback, no run dir."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert expected in lines[0], err
    assert "Traceback" not in err
    assert not Path("runs").exists()


def one_line_error(main, argv: list[str], capsys) -> str:
    """A tool's bad input: exit code 2 and one line on stderr, `error: ...`; returns that line."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ")
    return err


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


def read_scalars(run_dir: Path) -> dict[str, dict[int, float]]:
    """Every TensorBoard scalar of a run: tag -> {step: value}."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return {tag: {e.step: e.value for e in acc.Scalars(tag)} for tag in acc.Tags()["scalars"]}


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """`smoke_run(name)`: the result of script `name`'s smoke run (SMOKE + SMOKE_OVERRIDES[name]),
    trained once per session in its own directory, for test_contract.py and the algorithm files."""
    results = {}

    def run(name: str) -> dict:
        if name not in results:
            module = importlib.import_module(name)
            with pytest.MonkeyPatch.context() as mp:
                mp.chdir(tmp_path_factory.mktemp(f"smoke_{name}"))
                results[name] = module.train(module.Args(**SMOKE, **SMOKE_OVERRIDES[name]))
        return results[name]

    return run


@pytest.fixture(scope="session")
def recording_run(tmp_path_factory):
    """`recording_run(name, **changes)`: script `name` trained on `sqt_test_envs:RecordingBox-v0`
    (seed 3, 20 steps, learning from 8, one evaluation episode at steps 0 and 20, model.pt saved),
    once per session for each set of changes, in its own directory. Returns the result, the
    training env's steps and the evaluation env's (the instances whose first reset took the
    run's seed, and seed + 100)."""
    import sqt_test_envs

    results = {}

    def run(name: str, **changes) -> tuple[dict, list, list]:
        key = (name, tuple(sorted(changes.items())))
        if key not in results:
            module = importlib.import_module(name)
            args = module.Args(**{**dict(env_id="sqt_test_envs:RecordingBox-v0", seed=3, total_timesteps=20,
                                         learning_starts=8, batch_size=4, alpha=0.0, eval_freq=20, eval_episodes=1,
                                         save_model=True), **changes})  # fmt: skip
            sqt_test_envs.RecordingBox.RECORDED.clear()
            with pytest.MonkeyPatch.context() as mp:
                mp.chdir(tmp_path_factory.mktemp(f"recording_{name}"))
                result = module.train(args)
            envs = {e.reset_seeds[0]: e.steps for e in sqt_test_envs.RecordingBox.RECORDED if e.reset_seeds}
            results[key] = (result, envs[args.seed], envs[args.seed + 100])
        return results[key]

    return run


@pytest.fixture(scope="session")
def offline_recording_run(tmp_path_factory, box_hdf5):
    """`offline_recording_run(name, **changes)`: script `name` trained offline on `box_hdf5` (seed 3,
    10 gradient steps, batch 4, states normalized by the data's mean and std), evaluated on
    `sqt_test_envs:RecordingBox-v0` (one episode at steps 0 and 10, model.pt saved), once per session
    for each set of changes. Returns the result and the evaluation env's steps."""
    import sqt_test_envs

    results = {}

    def run(name: str, **changes) -> tuple[dict, list]:
        key = (name, tuple(sorted(changes.items())))
        if key not in results:
            module = importlib.import_module(name)
            args = module.Args(**{**dict(offline=True, dataset=str(box_hdf5[0]), env_id="sqt_test_envs:RecordingBox-v0",
                                         seed=3, total_timesteps=10, batch_size=4, normalize_states=True,
                                         eval_freq=10, eval_episodes=1, save_model=True), **changes})  # fmt: skip
            sqt_test_envs.RecordingBox.RECORDED.clear()
            with pytest.MonkeyPatch.context() as mp:
                mp.chdir(tmp_path_factory.mktemp(f"offline_recording_{name}"))
                result = module.train(args)
            envs = {e.reset_seeds[0]: e.steps for e in sqt_test_envs.RecordingBox.RECORDED if e.reset_seeds}
            results[key] = (result, envs[args.seed + 100])
        return results[key]

    return run


def last_evaluation_normalized(policy, eval_steps: list, dataset: Path) -> tuple:
    """An offline_recording_run's last evaluation (its second episode of 5 steps): the raw states it was given,
    normalized by the dataset's mean and std + 1e-3 (TD3+BC's, which the saved `policy` must hold and which
    must not be the identity), as a tensor, and the actions it played."""
    import torch

    import common

    assert len(eval_steps) == 10  # steps 0 and 10, one episode of 5 each
    data = common.load_offline_dataset(str(dataset))
    mean, std = data.observations.mean(0), data.observations.std(0) + 1e-3
    assert np.abs(mean).min() > 0.01 and np.abs(std - 1).min() > 0.01  # the map is not the identity
    np.testing.assert_allclose(policy.obs_mean.numpy(), mean, rtol=1e-6)
    np.testing.assert_allclose(policy.obs_std.numpy(), std, rtol=1e-6)
    states = torch.as_tensor(np.array([obs for obs, _, _ in eval_steps[5:]]))
    return (states - torch.as_tensor(mean)) / torch.as_tensor(std), np.array([a for _, a, _ in eval_steps[5:]])


def saved_buffer(run_dir: Path) -> dict:
    """The replay buffer's filled part (obs, actions, rewards, next_obs, dones) from the run's
    final checkpoint."""
    import torch

    return torch.load(run_dir / "checkpoint.pt", weights_only=False)["buffer"]


# Malformed offline files (all named hopper_*, so the env is inferred as Hopper-v4), with extra
# command-line arguments and the message each must give.
BAD_DATASETS = {
    "missing_actions": ([], "missing required key(s) ['actions']"),
    "missing_rewards": ([], "missing required key(s) ['rewards']"),
    "short_observations": ([], "arrays have different lengths"),
    "short_rewards": ([], "arrays have different lengths"),
    "nan_reward": ([], "'rewards' holds NaN or inf"),
    "narrow_observations": ([], "observation/action sizes 5/3 do not match Hopper-v4's 11/3"),
    "good": (["--env-id", "Walker2d-v5"], "observation/action sizes 11/3 do not match Walker2d-v5's 17/6"),
}


@pytest.fixture(scope="session")
def bad_datasets(tmp_path_factory) -> dict[str, Path]:
    """One file per BAD_DATASETS entry, from 200 random Hopper steps."""
    eps = hopper_episodes(num_steps=200)
    d = tmp_path_factory.mktemp("bad")
    obs = np.concatenate([ep["observations"][:-1] for ep in eps])
    rewards = np.concatenate([ep["rewards"] for ep in eps])
    nan_rewards = rewards.copy()
    nan_rewards[3] = np.nan
    replace = {
        "missing_actions": {"actions": None},
        "missing_rewards": {"rewards": None},
        "short_observations": {"observations": obs[:-5]},
        "short_rewards": {"rewards": rewards[:-1]},
        "nan_reward": {"rewards": nan_rewards},
        "narrow_observations": {"observations": obs[:, :5]},
        "good": {},
    }
    assert set(replace) == set(BAD_DATASETS)
    return {name: write_d4rl_hdf5(d / f"hopper_{name}-v2.hdf5", eps, **kw) for name, kw in replace.items()}
