"""docs/fidelity.md's recipes ("Closest with today's flags"): every command there parses into its
script's Args with the values the page derives from the paper's tables and the authors' clock, and
runs at smoke scale with its config.json recording them."""

from __future__ import annotations

import importlib
import json
import re
import shlex
from pathlib import Path

import pytest
import tyro

import common

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Closest with today's flags"
ALGORITHM = {"td3_sqt": "TD3", "td7_sqt": "TD7", "maxmin_sqt": "MaxMin", "redq_sqt": "REDQ"}
AUTHORS_LEARNING_STARTS = 25_000  # main.py's timesteps_before_training: their t_switch counts updates after it
# At smoke scale: a short run that still learns and evaluates; the recipe's other flags stay as written.
SMOKE = ["--total-timesteps", "300", "--buffer-size", "1000", "--checkpoint-freq", "0", "--eval-episodes", "1",
         "--batch-size", "32"]  # fmt: skip
SMOKE_ONLINE = ["--learning-starts", "100"]


def recipes() -> list[tuple[str, list[str]]]:
    """(script, its arguments) of each indented `python <script>.py ...` line of the section."""
    text = (ROOT / "docs" / "fidelity.md").read_text()
    section = text[text.index(SECTION) :]
    section = section[: section.find("\n## ", 1)] if "\n## " in section[1:] else section
    return [(m[1], shlex.split(m[2])) for m in re.finditer(r"^    python (\w+_sqt)\.py (.+)$", section, re.M)]


RECIPES = recipes()
IDS = [f"{script}-{'offline' if '--offline' in argv else 'online'}" for script, argv in RECIPES]


def named_fields(argv: list[str]) -> set[str]:
    """The Args fields a command line sets: `--t-switch 1` -> t_switch, `--no-normalize-states` -> normalize_states."""
    names = {a[2:].removeprefix("no-").replace("-", "_") for a in argv if a.startswith("--")}
    return names


def parse(script: str, argv: list[str]):
    module = importlib.import_module(script)
    return module, tyro.cli(module.Args, args=argv)


def test_each_script_has_an_online_and_an_offline_recipe() -> None:
    assert sorted(IDS) == sorted(f"{s}-{where}" for s in ALGORITHM for where in ("online", "offline"))


@pytest.mark.parametrize(("script", "argv"), RECIPES, ids=IDS)
def test_recipe_flags_are_the_authors_setting(script: str, argv: list[str]) -> None:
    _, args = parse(script, argv)
    algorithm = ALGORITHM[script]
    t_switch, _ = common.paper_t_switch(algorithm, "Hopper-v5")  # Table 5, in the authors' updates
    assert args.alpha == common.paper_alpha(algorithm, "Hopper-v5")[0]  # Table 6
    assert (args.seed, args.eval_freq, args.eval_episodes, args.total_timesteps) == (0, 5000, 10, 1_000_000)
    if args.offline:
        assert Path(args.dataset).name == "hopper_medium-v2.hdf5"
        assert args.t_switch == t_switch - 1  # their first SQT update is number t_switch, ours number t_switch + 1
        assert args.normalize_states is False  # their buffer.LAP.load_D4RL keeps raw states
        # their BC: -Q + 0.1 mean|Q| MSE; TD7's form takes 0.1, TD3+BC's (bc_alpha / mean|Q|) 1 / 0.1
        assert args.bc_alpha == (0.1 if algorithm == "TD7" else 10.0)
    else:
        assert args.env_id == "Hopper-v5" and args.learning_starts == AUTHORS_LEARNING_STARTS
        # from about step 25,000 (Hopper's random episodes are short) their TD7 updates twice per step, the others once
        per_step = 2 if algorithm == "TD7" else 1
        assert args.t_switch == AUTHORS_LEARNING_STARTS + t_switch // per_step
    if algorithm in ("MaxMin", "REDQ"):
        assert args.num_q == 3
    if algorithm == "REDQ":
        assert (args.num_min, args.utd_ratio) == (2, 1)


@pytest.mark.slow
@pytest.mark.parametrize(("script", "argv"), RECIPES, ids=IDS)
def test_recipe_runs_and_config_json_records_it(script: str, argv: list[str], d4rl_hdf5: Path, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    monkeypatch.chdir(tmp_path)
    if "--dataset" in argv:
        argv = argv.copy()
        argv[argv.index("--dataset") + 1] = str(d4rl_hdf5)
    smoke = SMOKE + ([] if "--offline" in argv else SMOKE_ONLINE) + ["--run-dir", str(tmp_path / "run")]
    module, args = parse(script, argv + smoke)
    module.train(args)
    recorded = json.loads((tmp_path / "run" / "config.json").read_text())["args"]
    _, recipe = parse(script, argv)
    for name in named_fields(argv) - named_fields(smoke) - {"dataset"}:
        assert recorded[name] == getattr(recipe, name), name
    assert recorded["total_timesteps"] == 300 and recorded["dataset"] == args.dataset
    rows = (tmp_path / "run" / "evaluations.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in rows[1:]] == ["0", "300"]  # eval every 5,000 steps: at 0 and the last
