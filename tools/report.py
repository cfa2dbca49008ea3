"""Run directories -> the paper's Tables 1-4 and Figures 1-7 for *your* runs, with robust aggregates.

    python tools/report.py runs/ --out my_report/                # every run found below runs/
    python tools/report.py sweep_out/ --out my_report/ --paper   # the published numbers beside yours
    python tools/report.py runs/ --final-window 5                # final score = mean of the last 5 evaluations
    python tools/report.py runs/ --where eval_episodes=10        # only the runs whose config.json says so
    python tools/report.py --authors --out authors/              # the SQT authors' own runs, analysed
    python tools/report.py runs/ --authors                       # ... and beside yours

Reads only what the scripts write into a run directory (config.json, evaluations.csv) and never
imports a script or `common.py` (no torch needed to make a report). A run is "+SQT" when its
resolved alpha is > 0 and SQT acted before its last evaluation; a cell is (algorithm, environment or
dataset, base or +SQT) and its runs are seeds of one experiment. Writes into --out: tables.md,
tables.csv, curves_<algorithm>.png, qbias_<algorithm>.png, aggregates.md, aggregates.png; with
--authors, authors_*.md/csv/png. docs/report.md explains each output and its statistics.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import sys
import textwrap
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any

import matplotlib

matplotlib.use("Agg")  # files only, never a window

import numpy as np
import pandas as pd
import scipy.stats
import tyro
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import FuncFormatter

# rliable's estimators. Its bootstrap (rliable.library) imports `arch`, and the arch versions that
# rliable 1.2 allows (< 8) fail to import under pandas 3, so the stratified bootstrap is written
# out below: the same resampling as rliable's StratifiedBootstrap, with percentile intervals.
from rliable import metrics

ALGORITHM_ORDER = ("TD3", "TD7", "MaxMin", "REDQ")
PAPER_TABLE_NUMBER = {"TD3": 1, "TD7": 2, "MaxMin": 3, "REDQ": 4}
# The paper's row order: Tables 1-4 list these online, then Walker2d, Ant, HalfCheetah, Hopper offline.
ONLINE_ORDER = ("Humanoid", "Walker2d", "Ant", "HalfCheetah", "Hopper", "HumanoidStandup", "Swimmer")
OFFLINE_ORDER = ("Walker2d", "Ant", "HalfCheetah", "Hopper")
MUJOCO_FAMILIES = frozenset(ONLINE_ORDER + ("InvertedPendulum", "InvertedDoublePendulum", "Pusher", "Reacher"))
# Offline families whose evaluations carry a D4RL normalized score (common.D4RL_REF_SCORES); used
# only to name a run that has not evaluated yet, otherwise the file itself says.
D4RL_FAMILIES = frozenset(("Hopper", "HalfCheetah", "Walker2d", "Ant"))
# A dataset name's D4RL/Minari quality; "medium" is the paper's, other qualities get their own row.
DATASET_QUALITY = re.compile(r"(medium[-_]replay|medium[-_]expert|full[-_]replay|medium|expert|random|simple)")

# Settings that may differ between the seeds of one cell: identity, bookkeeping, hardware and
# logging. Every other key of config.json's "args" (and env_kwargs, script) must agree.
IGNORED_SETTINGS = frozenset({
    "seed", "run_dir", "exp_name",                            # the run's identity
    "torch_threads", "cuda", "compile", "torch_deterministic",  # hardware and speed, not the experiment
    "track", "wandb_project_name", "wandb_entity",            # logging
    "capture_video", "save_model",                            # extra outputs
    "checkpoint_freq", "resume",                              # resumable runs: bookkeeping
})  # fmt: skip
# With alpha = 0 SQT never acts, so base runs may differ in its schedule and its target's form.
SQT_SCHEDULE = frozenset({"t_switch", "alpha_ramp_steps", "sqt_form"})
SQT_FORM_BEFORE = "eq11"  # the target of runs made before the scripts' --sqt-form: config.json has no sqt_form
REQUIRED_COLUMNS = ("step", "return_mean", "normalized_score", "q_estimate", "mc_return")
# SQT's alpha of the latest update before each evaluation; runs made before the column have none.
ALPHA_COLUMN = "alpha"
PAPER_TABLES = Path(__file__).with_name("paper_tables.csv")  # the repository's one transcription of Tables 1-4

AUTO = "auto"  # the scripts' --alpha auto: a +SQT run whose alpha its controller sets
STD_DDOF = 1  # sample std over seeds (Bessel-corrected); the paper does not say which it used
BASE_COLOR, SQT_COLOR = "#1f77b4", "#d62728"
# Before t_switch a base curve and its +SQT curve coincide (same seeds, SQT not acting yet): base is
# dashed with open circles and drawn above +SQT's solid line and squares, so both stay visible, and
# the bands are faint enough that where they overlap both lines still read.
CURVE_STYLE = {
    "base": dict(color=BASE_COLOR, ls="--", lw=1.8, marker="o", mfc="none", ms=5, zorder=3),
    "sqt": dict(color=SQT_COLOR, ls="-", lw=1.8, marker="s", ms=4, zorder=2),
}
BAND_ALPHA = 0.12
# The SQT authors' curves under ours (--authors with RUNS): thin, faint, no markers, drawn below ours.
AUTHORS_STYLE = {
    "base": dict(color=BASE_COLOR, ls="-", lw=1.1, alpha=0.6, zorder=1.5),
    "sqt": dict(color=SQT_COLOR, ls="-", lw=1.1, alpha=0.6, zorder=1.5),
}
MARKERS_PER_CURVE = 8  # at most about this many markers per line, so long runs stay readable
PANEL_W, PANEL_H, HEADER_H, DPI = 4.0, 3.2, 1.0, 100
MAX_COLUMNS = 4
MAX_LISTED_WARNINGS = 10
SMALL_MARK = "†"  # aggregates.md's mark of a task whose normalizer is small against its scores' spread
MIN_SEEDS = 2  # a comparison or an interval needs a spread over seeds on each side: one seed has none
TITLE_SIZE, MIN_TITLE_SIZE = 10.0, 6.5  # a panel title wider than its panel shrinks down to MIN_TITLE_SIZE

# The SQT authors' runs (results/authors/data/README.md): their GitHub repository's SQTResults.zip as one table.
AUTHORS_DATA = Path(__file__).resolve().parents[1] / "results" / "authors" / "data" / "sqt_authors_runs.csv.gz"
AUTHORS_COLUMNS = ("env", "algorithm", "seed", "step", "score")
# Their step counter is t + 1 at the evaluation made after t steps (main.py); the report's x-axis counts
# the steps done, so their step s is s - 1 here: the paper's evaluation 200 (plot.py keeps the first
# total_points = 200 evaluations) is their step 995,001, after 995,000 steps.
PAPER_EVAL_STEP = 995_000
AUTHORS_FINAL_STEP = 1_000_000  # the last evaluation of the paper's 1e6 steps (Humanoid TD3 has 4 runs to 5e6)
# Their t_switch counts calls of the agent's train(), not environment steps: online, training starts
# after 25,000 random steps (main.py's timesteps_before_training) with one train() per step, and
# their TD7 trains a second time per step in its checkpoint bursts (TD.py's train_and_reset).
AUTHORS_LEARNING_STARTS = 25_000
AUTHORS_UPDATES_PER_STEP = {"TD7": 2}
# Table 4 has no Ant row, but the authors ran REDQ there too; its t_switch by Table 5's row
# "TD3, MaxMin, REDQ | Ant, Hopper".
AUTHORS_NOT_IN_PAPER = {("REDQ", "Ant (MuJoCo)"): 500_000}


class ReportError(Exception):
    """Bad input: printed as one line on stderr, exit code 2, before anything is written."""


def plural(n: int, word: str) -> str:
    """`1 row`, `3 rows`: every count the report prints."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


@dataclass
class Args:
    runs: Annotated[list[str], tyro.conf.Positional, tyro.conf.arg(metavar="RUNS...")] = field(default_factory=list)
    """run directories, or folders searched (recursively) for directories holding a config.json"""
    out: str = "report"
    """the folder the tables and figures are written into (made if missing)"""
    where: Annotated[list[str], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="KEY=VALUE")] = field(
        default_factory=list
    )
    """use only runs whose config.json has args.KEY equal to VALUE (parsed as that setting's type);
    repeatable: every KEY must match, several values of one KEY match any of them"""
    paper: bool = False
    """add the published values of the paper's Tables 1-4 beside yours"""
    final_window: int = 1
    """a run's final score is the mean of its last K evaluations"""
    include_unfinished: bool = False
    """use runs whose last evaluation is before total_timesteps (their last K evaluations so far)"""
    bootstrap_reps: int = 10_000
    """stratified bootstrap resamples behind each 95% CI of aggregates.md"""
    bootstrap_seed: int = 0
    """seed of the bootstrap, so a report is reproducible"""
    authors: bool = False
    """the SQT authors' own runs: without RUNS, the paper's Tables 1-4 re-derived from them and analysed
    (authors_*.md, .csv, .png); with RUNS, their curves drawn under yours and their scores beside yours"""
    authors_data: str = str(AUTHORS_DATA)
    """the authors' runs, one CSV (env, algorithm, seed, step, score): by default the copy in results/authors/data/"""


# ---------------------------------------------------------------------------------------------
# Reading run directories
# ---------------------------------------------------------------------------------------------
@dataclass
class Run:
    path: Path
    algorithm: str  # the base algorithm: "TD3" for TD3, TD3+SQT, TD3+BC and TD3+BC+SQT
    sqt: bool
    env: str  # the table row, named as in the paper: "Hopper (MuJoCo)", "Hopper (D4RL)"
    offline: bool
    d4rl: bool  # offline and scored by the D4RL normalized score
    seed: int
    total_timesteps: int
    t_switch: int
    settings: dict[str, Any]  # what the seeds of one cell must agree on
    steps: np.ndarray
    score: np.ndarray  # online: return; offline: D4RL normalized score (else return)
    q_bias: np.ndarray  # q_estimate - mc_return; NaN where no state qualified
    never_acted: str | None = None  # a +SQT run whose SQT never acted before its last evaluation: why
    authors: bool = False  # one of the SQT authors' runs (--authors), not a run directory
    source_env: str = ""  # the authors' environment name (Hopper-v2, hopper-medium-v2)

    @property
    def finished(self) -> bool:
        return len(self.steps) > 0 and int(self.steps[-1]) == self.total_timesteps

    def final_score(self, window: int) -> float:
        return float(np.mean(self.score[-window:]))


def find_run_dirs(paths: list[str]) -> list[Path]:
    """Every directory holding a config.json at or below `paths`, once each, in a stable order."""
    found: dict[Path, None] = {}
    for given in paths:
        root = Path(given)
        if not root.exists():
            raise ReportError(f"{given} does not exist")
        if root.is_file():
            raise ReportError(f"{given} is a file; give run directories or folders that hold them")
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames.sort()
            if "config.json" in filenames:
                found[Path(dirpath).resolve()] = None
                dirnames.clear()  # a run directory holds no further runs
    if not found:
        raise ReportError(f"no run directories (a folder with a config.json) found in {' '.join(paths)}")
    return sorted(found)


def env_family(env_id: str) -> str:
    """`Hopper-v5` -> `Hopper`, `gymnasium/Ant-v4` -> `Ant` (the rule of common.env_family)."""
    return re.sub(r"-v\d+$", "", env_id.split("/")[-1])


def row_name(family: str, offline: bool, d4rl: bool, dataset: str | None) -> str:
    """The table row of a run, spelled like the paper's rows so --paper lines up."""
    if not offline:
        return f"{family} (MuJoCo)" if family in MUJOCO_FAMILIES else f"{family} (online)"
    name = Path(dataset or "data").name.lower()
    match = DATASET_QUALITY.search(name)
    quality = match.group(1).replace("_", "-") if match else Path(name).stem  # no quality: the file's name
    if not d4rl:
        return f"{family} (offline {quality}, return)"
    return f"{family} (D4RL)" if quality == "medium" else f"{family} (D4RL {quality})"


def _malformed(path: Path, why: str) -> ReportError:
    return ReportError(f"{path}: malformed {path.name} ({why})")


def read_config(path: Path) -> dict[str, Any]:
    try:
        config = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise _malformed(path, str(err)) from None
    if not isinstance(config, dict) or not isinstance(config.get("args"), dict):
        raise _malformed(path, "no 'args' object")
    if not isinstance(config.get("algorithm"), str) or not config["algorithm"].split("+")[0]:
        raise _malformed(path, f"'algorithm' is {config.get('algorithm')!r}")
    args = config["args"]
    auto = args.get("alpha") == AUTO  # --alpha auto: alpha set online by the script's controller
    kinds = {"env_id": (str,), "seed": (int,), "alpha": (str,) if auto else (int, float), "total_timesteps": (int,),
             "offline": (bool,)}  # fmt: skip
    if auto or (isinstance(args.get("alpha"), int | float) and args["alpha"] > 0):
        kinds["t_switch"] = (int,)  # only a +SQT run needs its switch step (the figures mark it)
    for key, types in kinds.items():
        value = args.get(key)
        if not isinstance(value, types) or (bool not in types and isinstance(value, bool)):
            raise _malformed(path, f"args.{key} is {value!r}")
    if not auto and (not math.isfinite(args["alpha"]) or args["alpha"] < 0):
        raise _malformed(path, f"args.alpha is {args['alpha']!r}")
    args.setdefault("sqt_form", SQT_FORM_BEFORE)
    return config


def _number(text: str, path: Path, line: int, column: str, required: bool) -> float:
    if text == "" and not required:
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise _malformed(path, f"line {line}: {column} is {text!r}") from None
    if not math.isfinite(value):
        raise _malformed(path, f"line {line}: {column} is {text!r}")
    return value


def read_evaluations(path: Path) -> dict[str, np.ndarray]:
    """The columns the report uses. Empty normalized_score (online) and empty q_estimate/mc_return
    (no state qualified for the Q-bias) are NaN, and so is an empty alpha (a run made before that
    column, then resumed); the alpha column is read where the file has it, others (bias_states) ignored."""
    try:
        with open(path, newline="") as f:
            rows = [row for row in csv.reader(f) if row]
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise _malformed(path, str(err)) from None
    if not rows:
        raise _malformed(path, "empty file, no header")
    header = rows[0]
    missing = [column for column in REQUIRED_COLUMNS if column not in header]
    if missing:
        raise _malformed(path, f"missing column(s) {', '.join(missing)}")
    read = REQUIRED_COLUMNS + ((ALPHA_COLUMN,) if ALPHA_COLUMN in header else ())
    index = {column: header.index(column) for column in read}
    columns: dict[str, list[float]] = {column: [] for column in read}
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise _malformed(path, f"line {line} has {len(row)} fields, the header {len(header)}")
        for column in read:
            required = column in ("step", "return_mean")
            columns[column].append(_number(row[index[column]], path, line, column, required))
    out = {column: np.asarray(values, dtype=float) for column, values in columns.items()}
    steps = out["step"]
    if (steps != np.round(steps)).any() or (steps < 0).any() or (np.diff(steps) <= 0).any():
        raise _malformed(path, "steps are not increasing whole numbers")
    return out


def load_run(run_dir: Path, config: dict[str, Any] | None = None) -> Run:
    """A run directory as a Run; `config` is its config.json when already read (by --where)."""
    config = read_config(run_dir / "config.json") if config is None else config
    args = config["args"]
    csv_path = run_dir / "evaluations.csv"
    # A run that stopped before its first evaluation may have no evaluations.csv: it is unfinished.
    ev = read_evaluations(csv_path) if csv_path.exists() else {c: np.zeros(0) for c in REQUIRED_COLUMNS}
    family = env_family(args["env_id"])
    offline = args["offline"]
    scored = ~np.isnan(ev["normalized_score"])
    if scored.any() and not scored.all():
        raise _malformed(csv_path, "normalized_score is empty in some rows and not in others")
    d4rl = offline and (bool(scored.all()) if len(scored) else family in D4RL_FAMILIES)
    sqt = args["alpha"] == AUTO or args["alpha"] > 0
    never = sqt_never_acted(args, ev["step"], ev.get(ALPHA_COLUMN)) if sqt else None
    ignored = IGNORED_SETTINGS if sqt else IGNORED_SETTINGS | SQT_SCHEDULE
    settings = {key: value for key, value in args.items() if key not in ignored}
    settings["script"] = config.get("script")
    settings["env_kwargs"] = config.get("env_kwargs")
    return Run(
        path=run_dir,
        algorithm=config["algorithm"].split("+")[0],
        sqt=sqt,
        env=row_name(family, offline, d4rl, args.get("dataset")),
        offline=offline,
        d4rl=d4rl,
        seed=args["seed"],
        total_timesteps=args["total_timesteps"],
        t_switch=args.get("t_switch") or 0,
        settings=settings,
        steps=ev["step"].astype(np.int64),
        score=ev["normalized_score"] if d4rl else ev["return_mean"],
        q_bias=ev["q_estimate"] - ev["mc_return"],
        never_acted=never,
    )


def sqt_never_acted(args: dict[str, Any], steps: np.ndarray, alphas: np.ndarray | None) -> str | None:
    """Why a +SQT run's SQT never acted before its last evaluation, or None if it did (or it has no
    evaluation yet: then it is unfinished). Its final score is then the base algorithm's, so it is not
    counted as +SQT. The scripts penalize the updates at steps >= t_switch, and log in evaluations.csv's
    alpha column the alpha of the latest update (0 before t_switch; --alpha auto's controller may keep
    it 0 throughout)."""
    if not len(steps):
        return None
    last = int(steps[-1])
    if args["t_switch"] >= last:
        return f"t_switch {args['t_switch']:,} >= its last evaluated step {last:,}"
    logged = alphas[steps > args["t_switch"]] if alphas is not None else np.zeros(0)
    logged = logged[~np.isnan(logged)]
    if len(logged) and not (logged > 0).any():
        return "alpha 0 at every evaluation after t_switch"
    return None


# ---------------------------------------------------------------------------------------------
# Selecting runs: --where KEY=VALUE
# ---------------------------------------------------------------------------------------------
def parse_where(where: list[str]) -> dict[str, list[str]]:
    """`["eval_episodes=10", "env-id=Hopper-v5"]` -> {key: [values]}; dashes in a key read as the
    scripts' flags do (`--eval-episodes` is args.eval_episodes)."""
    conditions: dict[str, list[str]] = {}
    for item in where:
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise ReportError(f"--where {item}: give KEY=VALUE, e.g. --where eval_episodes=10")
        conditions.setdefault(key, []).append(value)
    return conditions


def where_matches(text: str, actual: Any, key: str, path: Path) -> bool:
    """VALUE parsed as the type of the run's setting, then compared: `10` equals 10 and 10.0,
    `3e-4` equals 0.0003, `true` equals True, `None` (or `null`) a setting that is None; a list or an
    object is written as JSON. VALUE that cannot be read as that type is bad input."""
    if actual is None:
        return text.strip() in ("None", "none", "null")
    if isinstance(actual, str):
        return text == actual
    if isinstance(actual, bool):  # before int: a bool is an int
        kind, parsed = "true or false", {"true": True, "false": False}.get(text.strip().lower())
    elif isinstance(actual, int | float):
        kind, parsed = "a number", _float_or_none(text)
    else:
        kind, parsed = "JSON", _json_or_none(text)
    if parsed is None:
        raise ReportError(
            f"--where {key}={text}: {text!r} is not {kind}, as args.{key} is in {path} ({json.dumps(actual)})"
        )
    return parsed == actual


def _float_or_none(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def _json_or_none(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return None


def select_runs(configs: dict[Path, dict[str, Any]], where: list[str]) -> dict[Path, dict[str, Any]]:
    """The runs whose config.json's args match every --where KEY (any of its values)."""
    conditions = parse_where(where)
    for key in conditions:
        if not any(key in config["args"] for config in configs.values()):
            found = plural(len(configs), "run")
            raise ReportError(f"--where {key}: no run's config.json has args.{key} ({found} found)")
    selected = {
        path: config
        for path, config in configs.items()
        if all(key in config["args"] and any(where_matches(text, config["args"][key], key, path) for text in values)
               for key, values in conditions.items())
    }  # fmt: skip
    if not selected:
        raise ReportError(f"none of the {plural(len(configs), 'run')} found matches --where {' '.join(where)}")
    return selected


# ---------------------------------------------------------------------------------------------
# Cells and rows
# ---------------------------------------------------------------------------------------------
@dataclass
class Row:
    """One table row: an algorithm on one environment (or dataset), its base and +SQT seeds."""

    algorithm: str
    env: str
    base: list[Run] = field(default_factory=list)
    sqt: list[Run] = field(default_factory=list)
    never_acted: list[Run] = field(default_factory=list)  # +SQT runs in which SQT never acted: not counted

    @property
    def offline(self) -> bool:
        return (self.base + self.sqt)[0].offline

    @property
    def d4rl(self) -> bool:
        return (self.base + self.sqt)[0].d4rl


def cell_name(run: Run) -> str:
    return f"{run.algorithm}{'+SQT' if run.sqt else ''} on {run.env}"


def first_difference(a: dict[str, Any], b: dict[str, Any], skip: frozenset[str] = frozenset()) -> str | None:
    keys = sorted((set(a) | set(b)) - skip)
    return next((key for key in keys if a.get(key, "<missing>") != b.get(key, "<missing>")), None)


def check_cell(runs: list[Run]) -> None:
    """The seeds of a cell are one experiment: same settings but the seed, each seed once."""
    first = runs[0]
    for run in runs[1:]:
        key = first_difference(first.settings, run.settings)
        if key is not None:
            # script and env_kwargs are not args, so --where cannot pick them; name the directories instead.
            how = f"select with --where {key}=<value>" if key not in ("script", "env_kwargs") else "pass the runs apart"
            raise ReportError(
                f"runs of {cell_name(first)} disagree on {key}: {first.settings.get(key, '<missing>')!r} "
                f"({first.path}) vs {run.settings.get(key, '<missing>')!r} ({run.path}); {how}"
            )
    seen: dict[int, Path] = {}
    for run in runs:
        if run.seed in seen:
            raise ReportError(
                f"runs of {cell_name(run)} repeat seed {run.seed}: {seen[run.seed]} and {run.path}; pass one of them"
            )
        seen[run.seed] = run.path


def sort_key(row: Row) -> tuple:
    algo = ALGORITHM_ORDER.index(row.algorithm) if row.algorithm in ALGORITHM_ORDER else len(ALGORITHM_ORDER)
    family = row.env.split(" (")[0]
    order = OFFLINE_ORDER if row.offline else ONLINE_ORDER
    position = order.index(family) if family in order and row.env.endswith(("(MuJoCo)", "(D4RL)")) else len(order)
    return (algo, row.algorithm, row.offline, position, row.env)


def build_rows(runs: list[Run], include_unfinished: bool, warn: list[str]) -> list[Row]:
    unfinished = [run for run in runs if not run.finished]
    for run in unfinished[:MAX_LISTED_WARNINGS]:
        if len(run.steps):
            where = f"evaluated up to step {run.steps[-1]} of {run.total_timesteps}"
            fate = "used (--include-unfinished)" if include_unfinished else "left out"
        else:
            where, fate = "no evaluation yet", "left out"
        warn.append(f"{run.path}: unfinished ({where}); {fate}")
    if len(unfinished) > MAX_LISTED_WARNINGS:
        warn.append(f"... and {plural(len(unfinished) - MAX_LISTED_WARNINGS, 'more unfinished run')}")
    used = [run for run in runs if run.finished or (include_unfinished and len(run.steps))]
    never = [run for run in used if run.sqt and run.never_acted]
    for run in never[:MAX_LISTED_WARNINGS]:
        warn.append(f"{run.path}: SQT never acted ({run.never_acted}); not counted as +SQT")
    if len(never) > MAX_LISTED_WARNINGS:
        warn.append(f"... and {plural(len(never) - MAX_LISTED_WARNINGS, 'more run')} in which SQT never acted")
    cells: dict[tuple[str, str, bool], list[Run]] = {}
    for run in used:
        if not (run.sqt and run.never_acted):
            cells.setdefault((run.algorithm, run.env, run.sqt), []).append(run)
    rows: dict[tuple[str, str], Row] = {}
    for (algorithm, env, sqt), members in cells.items():
        members.sort(key=lambda run: run.seed)
        check_cell(members)
        if len(members) < 2:
            seeds = plural(len(members), "seed")
            warn.append(f"{cell_name(members[0])} has {seeds}: no std, no comparison, and no band in the figures")
        row = rows.setdefault((algorithm, env), Row(algorithm, env))
        row.sqt, row.base = (members, row.base) if sqt else (row.sqt, members)
    for run in never:
        if (run.algorithm, run.env) in rows:
            rows[(run.algorithm, run.env)].never_acted.append(run)
    for row in rows.values():
        if row.base and row.sqt:
            key = first_difference(row.base[0].settings, row.sqt[0].settings, skip=frozenset({"alpha"}) | SQT_SCHEDULE)
            if key is not None:
                warn.append(
                    f"{row.algorithm} on {row.env}: base and +SQT runs differ in {key} "
                    f"({row.base[0].settings.get(key)!r} vs {row.sqt[0].settings.get(key)!r}); compare with care"
                )
    return sorted(rows.values(), key=sort_key)


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------
def final_score_definition(window: int) -> str:
    return "its last evaluation" if window == 1 else f"the mean of its last {window} evaluations"


def summarize(runs: list[Run], window: int) -> tuple[int, float, float]:
    """(n, mean, std over seeds) of the runs' final scores; NaN where undefined."""
    scores = np.array([run.final_score(window) for run in runs])
    if len(scores) == 0:
        return 0, math.nan, math.nan
    std = float(np.std(scores, ddof=STD_DDOF)) if len(scores) > STD_DDOF else math.nan
    return len(scores), float(np.mean(scores)), std


def improvement(base: float, sqt: float) -> float:
    """(SQT - base) / |base| in percent, the paper's Improv.; NaN when undefined."""
    if math.isnan(base) or math.isnan(sqt) or base == 0:
        return math.nan
    return 100.0 * (sqt - base) / abs(base)


def no_comparison(base_n: int, sqt_n: int) -> str | None:
    """Why a row's base and +SQT are not compared (no Improv., no bold, no difference), or None: a
    side without runs, or with one seed, whose score has no spread over seeds to judge a gap by."""
    if base_n == 0 or sqt_n == 0:
        return "no runs" if base_n == sqt_n else f"no {'base' if base_n == 0 else '+SQT'} runs"
    short = [f"{name} n={n}" for name, n in (("base", base_n), ("+SQT", sqt_n)) if n < MIN_SEEDS]
    if not short:
        return None
    return f"n={base_n}: no comparison" if len(short) == 2 else f"{short[0]}: no comparison"


def load_paper() -> pd.DataFrame:
    return pd.read_csv(PAPER_TABLES, comment="#", dtype={"improv_printed": str})


def table_records(rows: list[Row], window: int, paper: pd.DataFrame | None) -> list[dict[str, Any]]:
    """tables.csv's records: one per row and one "Average" per algorithm, numbers unrounded."""
    records: list[dict[str, Any]] = []
    for algorithm in dict.fromkeys(row.algorithm for row in rows):
        mine = [row for row in rows if row.algorithm == algorithm]
        published = paper[paper.algorithm == algorithm] if paper is not None else None
        improvs = []
        for row in mine:
            base_n, base_mean, base_std = summarize(row.base, window)
            sqt_n, sqt_mean, sqt_std = summarize(row.sqt, window)
            why_not = no_comparison(base_n, sqt_n)
            improv = improvement(base_mean, sqt_mean) if why_not is None else math.nan
            if not math.isnan(improv):
                improvs.append(improv)
            better = "" if math.isnan(improv) or sqt_mean == base_mean else "sqt" if sqt_mean > base_mean else "base"
            record = dict(algorithm=algorithm, environment=row.env, setting="offline" if row.offline else "online",
                          score="D4RL normalized score" if row.d4rl else "return",
                          base_n=base_n, base_mean=base_mean, base_std=base_std,
                          sqt_n=sqt_n, sqt_mean=sqt_mean, sqt_std=sqt_std,
                          improv_pct=improv, better=better, no_comparison=why_not or "",
                          sqt_never_acted=len(row.never_acted))  # fmt: skip
            if published is not None:
                match = published[published.environment == row.env]
                paper_row = match.iloc[0] if len(match) else None
                for key in ("base_mean", "base_pm", "sqt_mean", "sqt_pm", "improv_pct"):
                    record[f"paper_{key}"] = float(paper_row[key]) if paper_row is not None else math.nan
                record["paper_improv_printed"] = paper_row["improv_printed"] if paper_row is not None else ""
                record["paper_table"] = int(paper_row["table"]) if paper_row is not None else None
            records.append(record)
        average = dict(algorithm=algorithm, environment="Average", rows_averaged=len(improvs),
                       improv_pct=float(np.mean(improvs)) if improvs else math.nan)  # fmt: skip
        if published is not None:
            shown = [r["paper_improv_pct"] for r in records[-len(mine) :] if not math.isnan(r["paper_improv_pct"])]
            average["paper_improv_pct"] = float(np.mean(shown)) if shown else math.nan
        records.append(average)
    return records


def _value(mean: float, std: float, n: int, bold: bool, never_acted: int = 0) -> str:
    if n == 0:
        return f"— (SQT never acted in {plural(never_acted, 'run')})" if never_acted else "—"
    text = f"**{mean:,.1f}**" if bold else f"{mean:,.1f}"
    return f"{text} ± {'—' if math.isnan(std) else f'{std:,.1f}'} (n={n})"


def _percent(value: float, bold: bool, digits: int = 1) -> str:
    if math.isnan(value):
        return "—"
    text = f"{value:+.{digits}f}%"
    return f"**{text}**" if bold else text


def _paper_value(mean: float, std: float) -> str:
    return "—" if math.isnan(mean) else f"{mean:,.1f} ± {std:,.1f}"


def table_markdown(algorithm: str, records: list[dict[str, Any]], args: Args, paper: pd.DataFrame | None) -> str:
    base, sqt = algorithm, f"{algorithm}+SQT"
    header = ["Environment", base, sqt, "Improv."]
    if paper is not None:
        header += [f"Paper {base}", f"Paper {sqt}", "Paper Improv."]
    lines = ["| " + " | ".join(header) + " |", "| --- |" + " ---: |" * (len(header) - 1)]
    for r in records:
        if r["environment"] == "Average":
            average = _percent(r["improv_pct"], r["improv_pct"] > 0, 2)
            if not r["rows_averaged"]:
                average = f"— (no row with {MIN_SEEDS} seeds a side)"
            cells = [f"Average ({plural(r['rows_averaged'], 'row')})", "", "", average]
            if paper is not None:
                cells += ["", "", _percent(r["paper_improv_pct"], False, 2)]
        else:
            improv = _percent(r["improv_pct"], r["improv_pct"] > 0)
            improv = f"— ({r['no_comparison']})" if r["no_comparison"] else improv
            cells = [r["environment"], _value(r["base_mean"], r["base_std"], r["base_n"], r["better"] == "base"),
                     _value(r["sqt_mean"], r["sqt_std"], r["sqt_n"], r["better"] == "sqt", r["sqt_never_acted"]),
                     improv]  # fmt: skip
            if paper is not None:
                printed = r["paper_improv_printed"]
                cells += [_paper_value(r["paper_base_mean"], r["paper_base_pm"]),
                          _paper_value(r["paper_sqt_mean"], r["paper_sqt_pm"]),
                          "—" if not printed else printed if printed.endswith("%") else f"{printed}%"]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    window = final_score_definition(args.final_window)
    offline_scores = {r["score"] for r in records if r.get("setting") == "offline"}
    offline = {"D4RL normalized score": "the D4RL normalized score", "return": "the return"}
    caption = (
        f"{base} vs {sqt}. A run's final score is {window} (online: the evaluation return, averaged over "
        "its evaluation episodes"
        + (
            f"; offline rows, {algorithm}+BC: " + " or ".join(offline[k] for k in sorted(offline_scores))
            if offline_scores
            else ""
        )
        + f"). Cells: mean ± std over seeds (std with ddof={STD_DDOF}, the sample std), n = seeds. "
        "Bold: the better mean, and a positive Improv. = (SQT − base) / |base|"
        + (f", both only where each side has at least {MIN_SEEDS} seeds" if any(r.get("no_comparison") for r in records)
           else "")
        + ". Last row: the mean of the rows' Improv., as the paper averages."
    )  # fmt: skip
    never = [(r["environment"], r["sqt_never_acted"]) for r in records if r.get("sqt_never_acted")]
    if never:
        caption += (" Not counted as +SQT: " + ", ".join(f"{plural(n, 'run')} on {env}" for env, n in never)
                    + " in which SQT never acted before the last evaluation (its t_switch at or after it, or alpha 0 "
                    "throughout; the warnings name each run).")  # fmt: skip
    if args.include_unfinished:
        caption += " Includes unfinished runs (--include-unfinished): their last evaluations so far."
    number = PAPER_TABLE_NUMBER.get(algorithm)
    if paper is not None:
        published = paper[(paper.algorithm == algorithm) & (paper.environment == "Average")]
        if number is not None and len(published):
            caption += (
                f" Paper columns: the paper's Table {number} (5 seeds, 1e6 steps) as printed; its ± is the authors' "
                "std over seeds divided by 5 (their plot.py), not a std: times 5 it compares with the std here. "
                f"Its Average is over the rows shown here, its own over all its rows is "
                f"{published.iloc[0]['improv_printed']}."
            )
        else:
            caption += f" The paper has no table for {algorithm}."
    heading = f"## {algorithm} (the paper's Table {number})" if number else f"## {algorithm}"
    return f"{heading}\n\n" + "\n".join(lines) + f"\n\n{caption}\n"


def write_tables(rows: list[Row], args: Args, out: Path) -> list[str]:
    paper = load_paper() if args.paper else None
    records = table_records(rows, args.final_window, paper)
    sections, messages = [], []
    for algorithm in dict.fromkeys(r["algorithm"] for r in records):
        mine = [r for r in records if r["algorithm"] == algorithm]
        sections.append(table_markdown(algorithm, mine, args, paper))
        runs = sum(len(row.base) + len(row.sqt) for row in rows if row.algorithm == algorithm)
        messages.append(f"table {algorithm}: {plural(len(mine) - 1, 'row')}, {plural(runs, 'run')} -> "
                        f"{out / 'tables.md'}, tables.csv")  # fmt: skip
    (out / "tables.md").write_text("# Results\n\n" + "\n".join(sections))
    frame = pd.DataFrame.from_records(records)
    counts = ("base_n", "sqt_n", "sqt_never_acted", "rows_averaged", "paper_table")
    counts = [column for column in counts if column in frame]
    frame[counts] = frame[counts].astype("Int64")  # counts stay integers beside the Average rows' blanks
    frame.insert(len(frame.columns), "final_window", args.final_window)
    frame.insert(len(frame.columns), "std_ddof", STD_DDOF)
    frame.to_csv(out / "tables.csv", index=False)
    return messages


# ---------------------------------------------------------------------------------------------
# Figures: one panel per environment, mean over seeds with a ±1 std band
# ---------------------------------------------------------------------------------------------
def _short(x: float, _pos: object = None) -> str:
    """Tick labels that stay short: 250000 -> 250k, 1000000 -> 1M."""
    magnitude = abs(x)
    if magnitude >= 1e6:
        return f"{x / 1e6:g}M"
    if magnitude >= 1e4:
        return f"{x / 1e3:g}k"
    return f"{x:g}"


def seed_curve(runs: list[Run], quantity: str) -> pd.DataFrame:
    """Per evaluation step: mean, std (ddof=1; 0 where fewer than 2 seeds) and n over the seeds that
    have a value there (Q-bias rows with no qualifying state are skipped, not counted as 0)."""
    frame = pd.concat([pd.DataFrame({"step": run.steps, "value": getattr(run, quantity)}) for run in runs])
    grouped = frame.dropna().groupby("step")["value"]
    curve = pd.DataFrame({"mean": grouped.mean(), "std": grouped.std(ddof=STD_DDOF), "n": grouped.count()})
    curve.loc[curve["n"] < 2, "std"] = 0.0
    return curve


def grid_shape(panels: int) -> tuple[int, int]:
    columns = min(panels, MAX_COLUMNS)
    return columns, math.ceil(panels / columns)


def figure_size(panels: int) -> tuple[float, float]:
    """Inches; at DPI this is the PNG's size in pixels. At least two panels wide so the title fits."""
    columns, rows = grid_shape(panels)
    return max(columns, 2) * PANEL_W, rows * PANEL_H + HEADER_H


def sqt_start(row: Row) -> tuple[float | None, str]:
    """Where a panel marks SQT's start on its x-axis (None: no line) and the title's words for it.
    The authors' t_switch counts their agent's updates, not environment steps (AUTHORS_LEARNING_STARTS)."""
    if not row.sqt:
        return None, ""
    run = row.sqt[0]
    if run.authors:
        if run.offline:  # one update per gradient step, from the first
            return run.t_switch, f"t_switch {_short(run.t_switch)} updates"
        step = AUTHORS_LEARNING_STARTS + run.t_switch / AUTHORS_UPDATES_PER_STEP.get(row.algorithm, 1)
        return step, f"t_switch {_short(run.t_switch)} updates ≈ step {_short(step)}"
    return (run.t_switch if run.t_switch > 0 else None), f"t_switch {_short(run.t_switch)}"


def panel_name(row: Row) -> str:
    """A panel's first title line: the row, or for the authors' runs their environment's own name."""
    run = (row.base + row.sqt)[0]
    if not run.authors:
        return row.env
    setting = "D4RL" if run.offline else "MuJoCo"
    missing = " (not in the paper)" if (row.algorithm, row.env) in AUTHORS_NOT_IN_PAPER else ""
    return f"{run.source_env} ({setting}){missing}"


def fit_titles(fig: Figure) -> None:
    """Shrink each panel title wider than its panel until it fits (down to MIN_TITLE_SIZE), and wrap a
    suptitle line wider than the figure: a long row name or a long note never runs into the next panel
    or off the figure."""
    FigureCanvasAgg(fig)
    fig.draw_without_rendering()
    renderer = fig.canvas.get_renderer()
    texts = [(ax.title, ax.get_window_extent(renderer).width) for ax in fig.axes if ax.get_visible()]
    suptitle = fig._suptitle
    if suptitle is not None:
        width = fig.bbox.width * 0.98
        measured = suptitle.get_window_extent(renderer).width
        if measured > width:  # wrap every line at the characters that fit
            longest = max(len(line) for line in suptitle.get_text().splitlines())
            chars = max(20, int(longest * width / measured) - 2)
            suptitle.set_text("\n".join(textwrap.fill(line, chars) for line in suptitle.get_text().splitlines()))
            fig.draw_without_rendering()
        texts.append((suptitle, width))
    for text, width in texts:
        while (
            text.get_text()
            and text.get_window_extent(renderer).width > width
            and (text.get_fontsize() > MIN_TITLE_SIZE)
        ):
            text.set_fontsize(text.get_fontsize() - 0.5)


def plot_rows(algorithm: str, rows: list[Row], quantity: str, theirs: dict[str, Row] | None = None,
              header: str | None = None) -> Figure:  # fmt: skip
    """`quantity` "score" (curves_*.png) or "q_bias" (qbias_*.png) of one algorithm's rows; `theirs`:
    the SQT authors' rows of the same algorithm by row name, drawn thin under ours up to our last step."""
    columns, nrows = grid_shape(len(rows))
    fig = Figure(figsize=figure_size(len(rows)), dpi=DPI, layout="constrained")
    axes = fig.subplots(nrows, columns, squeeze=False).ravel()
    drawn: set[str] = set()  # what the legend may show
    for ax, row in zip(axes, rows, strict=False):
        plotted = False
        last = max(int(run.steps[-1]) for run in row.base + row.sqt)
        for runs, side in ((row.base, "base"), (row.sqt, "sqt")):
            if not runs:
                continue
            curve = seed_curve(runs, quantity)
            plotted = plotted or len(curve) > 0
            every = max(1, len(curve) // MARKERS_PER_CURVE)
            # +SQT's markers fall between base's, so coinciding curves still show both kinds
            offset = every // 2 if side == "sqt" else 0
            style = CURVE_STYLE[side]
            ax.plot(curve.index, curve["mean"], markevery=(offset, every), **style)
            drawn.add(side)
            spread = (curve["n"] >= MIN_SEEDS).to_numpy()
            if spread.any():  # one seed has no spread: no band
                ax.fill_between(curve.index, curve["mean"] - curve["std"], curve["mean"] + curve["std"], where=spread,
                                color=style["color"], alpha=BAND_ALPHA, lw=0, zorder=1)  # fmt: skip
                drawn.add("band")
        other = (theirs or {}).get(row.env) if quantity == "score" else None
        if other is not None:
            for runs, side in ((other.base, "base"), (other.sqt, "sqt")):
                curve = seed_curve(runs, "score") if runs else pd.DataFrame()
                curve = curve[curve.index <= last] if len(curve) else curve
                if len(curve):
                    ax.plot(curve.index, curve["mean"], **AUTHORS_STYLE[side])
                    drawn.add(f"authors_{side}")
        x_switch, switch = sqt_start(row)
        if x_switch is not None and x_switch <= last:
            ax.axvline(x_switch, color="0.35", ls=":", lw=1.2)  # dotted: base's line is the dashed one
            drawn.add("switch")
        if quantity == "q_bias":
            ax.axhline(0.0, color="0.6", lw=0.8)
        lines = [panel_name(row), f"base {plural(len(row.base), 'seed')}, +SQT {plural(len(row.sqt), 'seed')}"]
        if row.never_acted:
            lines[1] += f" ({len(row.never_acted)} never acted)"
        lines += [switch] if switch else []
        ax.set_title("\n".join(lines), fontsize=TITLE_SIZE)
        ax.set_xlabel("gradient steps" if row.offline else "environment steps")
        if quantity == "q_bias":
            ax.set_ylabel("Q bias (return units)")
        else:
            ax.set_ylabel("D4RL normalized score" if row.d4rl else "episode return")
        ax.xaxis.set_major_formatter(FuncFormatter(_short))
        ax.yaxis.set_major_formatter(FuncFormatter(_short))
        ax.grid(alpha=0.3)
        if not plotted:
            ax.text(0.5, 0.5, "no data (no state qualified)", transform=ax.transAxes, ha="center", color="0.4")
    for ax in axes[len(rows) :]:
        ax.set_visible(False)
    what = "evaluation score" if quantity == "score" else "Q-value bias: critic's Q(s, π(s)) − Monte Carlo return"
    ours = " (ours)" if drawn & {"authors_base", "authors_sqt"} else ""
    title = [header or f"{algorithm} vs {algorithm}+SQT: {what}",
             "line: mean over seeds" + ("; band: ±1 std over seeds (ddof=1)" if "band" in drawn else "")]  # fmt: skip
    if ours:
        title.append("thin lines: the SQT authors' runs, mean of 5 seeds, to our last step "
                     "(their MuJoCo v2 and D4RL medium-v2 against our Gymnasium v5)")  # fmt: skip
    fig.suptitle("\n".join(title))
    legend = {
        "base": (Line2D([], [], **CURVE_STYLE["base"]), f"{algorithm}{ours}"),
        "sqt": (Line2D([], [], **CURVE_STYLE["sqt"]), f"{algorithm}+SQT{ours}"),
        "authors_base": (Line2D([], [], **AUTHORS_STYLE["base"]), f"authors' {algorithm}"),
        "authors_sqt": (Line2D([], [], **AUTHORS_STYLE["sqt"]), f"authors' {algorithm}+SQT"),
        "band": (Patch(color="0.5", alpha=2 * BAND_ALPHA), "±1 std over seeds"),
        "switch": (Line2D([], [], color="0.35", ls=":", lw=1.2), "t_switch (SQT penalty starts)"),
    }
    shown = [entry for key, entry in legend.items() if key in drawn]
    fig.legend([h for h, _ in shown], [label for _, label in shown], loc="outside lower center",
               ncols=min(len(shown), 3 if len(shown) > 4 else 4), frameon=False)  # fmt: skip
    fit_titles(fig)
    return fig


def figure_summary(fig: Figure, path: Path) -> dict[str, Any]:
    panels = [ax.get_title().split("\n")[0] for ax in fig.axes if ax.get_visible() and ax.get_title()]
    width, height = fig.get_size_inches() * fig.dpi
    return {"path": path, "panels": panels, "size": (round(width), round(height))}


def save(fig: Figure, path: Path) -> dict[str, Any]:
    fig.savefig(path)
    return figure_summary(fig, path)


# ---------------------------------------------------------------------------------------------
# Aggregates (rliable): IQM of normalized scores and P(+SQT > base), stratified bootstrap CIs
# ---------------------------------------------------------------------------------------------
def normalized_scores(row: Row, window: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A row's final scores normalized: D4RL rows by 100 (the D4RL scale: expert = 1), others by
    |the base algorithm's mean final score| there (base = 1 on average). None if undefined."""
    base = np.array([run.final_score(window) for run in row.base])
    sqt = np.array([run.final_score(window) for run in row.sqt])
    if row.d4rl:
        return base / 100.0, sqt / 100.0
    scale = abs(float(np.mean(base)))
    if scale == 0:
        return None
    return base / scale, sqt / scale


def small_normalizer(row: Row, window: int) -> tuple[float, float] | None:
    """(|base mean|, the larger of base's and +SQT's std over seeds) when the normalizer of a row
    normalized by its base mean is smaller than the spread of the scores it normalizes, else None.

    Divided by |m|, a side's scores spread by s / |m| > 1: one seed's noise is larger than the
    whole base level that the normalization calls 1.0, and IQMs, their ratio and CIs over such a
    task follow the noise (a base mean near 0 sends them to +-tens). With base's own s, it also
    means the base mean is not told apart from 0: |m| / (s / sqrt(n)) < sqrt(n), below the 95%
    two-sided t quantile for every n <= 6 seeds (n = 5: 2.24 < 2.78). D4RL rows are divided by a
    fixed 100, not an estimate, and are never flagged; P(+SQT > base) does not depend on the scale."""
    if row.d4rl:
        return None
    base, sqt = ([run.final_score(window) for run in side] for side in (row.base, row.sqt))
    stds = [float(np.std(side, ddof=STD_DDOF)) for side in (base, sqt) if len(side) > STD_DDOF]
    scale = abs(float(np.mean(base)))
    if not stds or scale >= max(stds):
        return None  # a side with one seed has no spread to compare with
    return scale, max(stds)


def _iqm(tasks: list[np.ndarray]) -> float:
    # rliable's IQM is over all runs of all tasks at once (trim 25% each side).
    return float(metrics.aggregate_iqm(np.concatenate(tasks)[:, None]))


def _p_improvement(sqt: list[np.ndarray], base: list[np.ndarray]) -> float:
    # rliable's P(X > Y) per task (Mann-Whitney U / (n_x n_y), ties count 1/2), averaged over tasks.
    per_task = [metrics.probability_of_improvement(x[:, None], y[:, None]) for x, y in zip(sqt, base, strict=True)]
    return float(np.mean(per_task))


def _counts(draws: np.ndarray) -> np.ndarray:
    """(reps, n) indices drawn from range(n) -> (reps, n) how often each index was drawn."""
    reps, n = draws.shape
    return np.bincount((draws + n * np.arange(reps)[:, None]).ravel(), minlength=reps * n).reshape(reps, n)


def bootstrap_aggregates(
    base: list[np.ndarray], sqt: list[np.ndarray], reps: int, seed: int
) -> dict[str, tuple[float, float, float]]:
    """Point estimate and 95% percentile CI of IQM(base), IQM(+SQT), their ratio and P(+SQT > base).

    Stratified bootstrap as rliable's: each task's runs are resampled with replacement, tasks never
    mixed, base and +SQT independently (seeds are not paired). Works with unequal seeds per task."""
    rng = np.random.default_rng(seed)
    draws = [[rng.integers(0, len(x), size=(reps, len(x))) for x in side] for side in (base, sqt)]
    iqm = [scipy.stats.trim_mean(np.concatenate([x[i] for x, i in zip(side, idx, strict=True)], axis=1), 0.25, axis=1)
           for side, idx in zip((base, sqt), draws, strict=True)]  # fmt: skip
    p = np.zeros(reps)
    for x, y, ix, iy in zip(sqt, base, draws[1], draws[0], strict=True):
        # P(x > y) of a resample: the original pairs' wins (1, ties 1/2) weighted by how often each run was drawn.
        wins = (x[:, None] > y[None, :]) + 0.5 * (x[:, None] == y[None, :])
        p += np.einsum("ri,ij,rj->r", _counts(ix), wins, _counts(iy)) / (len(x) * len(y))
    p /= len(base)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = iqm[1] / iqm[0]
    samples = {"iqm_base": iqm[0], "iqm_sqt": iqm[1], "iqm_ratio": ratio, "p_improvement": p}
    iqm_base, iqm_sqt = _iqm(base), _iqm(sqt)
    points = {"iqm_base": iqm_base, "iqm_sqt": iqm_sqt, "iqm_ratio": iqm_sqt / iqm_base,
              "p_improvement": _p_improvement(sqt, base)}  # fmt: skip
    out = {}
    for key, point in points.items():
        low, high = np.percentile(samples[key], [2.5, 97.5])
        out[key] = (point, float(low), float(high))
    return out


@dataclass
class Aggregate:
    algorithm: str
    group: str  # "online", "offline" or "all"
    tasks: list[str]
    base_runs: int
    sqt_runs: int
    values: dict[str, tuple[float, float, float]]
    # task -> (|base mean|, std over seeds) where small_normalizer flags it; empty for "all" (no IQM)
    small_normalizers: dict[str, tuple[float, float]] = field(default_factory=dict)
    task_seeds: list[tuple[int, int]] = field(default_factory=list)  # (base, +SQT) seeds of each task


def aggregate_left_out(rows: list[Row]) -> list[str]:
    """The rows the aggregates cannot use, each with why: a side without runs, or with one seed (its
    task would enter the bootstrap with no spread, and a task of one seed a side gives a zero-width
    interval that says nothing)."""
    out = []
    for row in rows:
        why = no_comparison(len(row.base), len(row.sqt))
        if why is not None:
            if row.never_acted and not row.sqt:
                why = f"SQT never acted in its {plural(len(row.never_acted), '+SQT run')}"
            out.append(f"{row.algorithm} on {row.env} ({why})")
    return out


def small_normalizer_text(scale: float, std: float) -> str:
    return (f"the aggregates' normalizer |base mean final score| {scale:.4g} is below the std over seeds "
            f"{std:.4g} of the scores it normalizes: the IQMs and their ratio over this task follow the noise "
            "(P(+SQT > base) does not)")  # fmt: skip


def compute_aggregates(rows: list[Row], args: Args, warn: list[str]) -> list[Aggregate]:
    out = []
    for algorithm in dict.fromkeys(row.algorithm for row in rows):
        paired = []
        flagged: dict[str, tuple[float, float]] = {}
        for row in rows:
            if row.algorithm != algorithm or no_comparison(len(row.base), len(row.sqt)) is not None:
                continue  # aggregate_left_out names it
            scores = normalized_scores(row, args.final_window)
            if scores is None:
                warn.append(f"{algorithm} on {row.env}: base mean final score is 0, left out of aggregates.md")
                continue
            paired.append((row, scores))
            small = small_normalizer(row, args.final_window)
            if small is not None:
                flagged[row.env] = small
                warn.append(f"{algorithm} on {row.env}: {small_normalizer_text(*small)}")
        groups = {"online": [p for p in paired if not p[0].offline], "offline": [p for p in paired if p[0].offline]}
        if groups["online"] and groups["offline"]:
            groups["all"] = paired
        for group, members in groups.items():
            if not members:
                continue
            base = [scores[0] for _, scores in members]
            sqt = [scores[1] for _, scores in members]
            values = bootstrap_aggregates(base, sqt, args.bootstrap_reps, args.bootstrap_seed)
            small = {row.env: flagged[row.env] for row, _ in members if row.env in flagged}
            if group == "all":
                # online and D4RL scores are normalized differently, so an IQM across both mixes two
                # scales; P(improvement) compares within each task and stays meaningful.
                values, small = {"p_improvement": values["p_improvement"]}, {}
            out.append(Aggregate(algorithm, group, [row.env for row, _ in members],
                                 sum(map(len, base)), sum(map(len, sqt)), values, small,
                                 [(len(b), len(q)) for b, q in zip(base, sqt, strict=True)]))  # fmt: skip
    return out


def _interval(value: tuple[float, float, float] | None) -> str:
    if value is None:
        return "— (mixed scales)"
    point, low, high = value
    return f"{point:.3f} [{low:.3f}, {high:.3f}]"


def seeds_text(aggregates: list[Aggregate]) -> str:
    """`3 seeds` or `2 to 5 seeds`: the seeds per task and side behind the aggregates' intervals."""
    counts = [n for a in aggregates for pair in a.task_seeds for n in pair]
    low, high = min(counts), max(counts)
    return plural(low, "seed") if low == high else f"{low} to {high} seeds"


def aggregates_markdown(aggregates: list[Aggregate], args: Args, left_out: list[str] = ()) -> str:
    if not aggregates:
        lines = ["# Aggregates", "", f"None: no task has at least {MIN_SEEDS} seeds of both base and +SQT, so no "
                 "interval can be computed."]  # fmt: skip
        lines += ["", "Left out: " + "; ".join(left_out) + "."] if left_out else []
        return "\n".join(lines) + "\n"
    lines = [
        "# Aggregates",
        "",
        "| Algorithm | Tasks | Runs (base / +SQT) | IQM base | IQM +SQT | IQM ratio (+SQT / base) | P(+SQT > base) |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for a in aggregates:
        v = a.values
        tasks = ", ".join(f"{task} {SMALL_MARK}" if task in a.small_normalizers else task for task in a.tasks)
        lines.append(
            f"| {a.algorithm} ({a.group}) | {len(a.tasks)}: {tasks} | {a.base_runs} / {a.sqt_runs} | "
            f"{_interval(v.get('iqm_base'))} | {_interval(v.get('iqm_sqt'))} | {_interval(v.get('iqm_ratio'))} | "
            f"{_interval(v['p_improvement'])} |"
        )
    flagged = {(a.algorithm, task): small for a in aggregates for task, small in a.small_normalizers.items()}
    if flagged:
        lines += [
            "",
            f"{SMALL_MARK} **Small normalizer**: the task's |base mean final score| is below the larger "
            "of base's and +SQT's std over seeds, so its normalized scores spread by more than the base level "
            "1.0 they are scaled to (docs/report.md: why this rule). The IQMs and IQM ratio of the rows it is "
            "marked in follow that noise; P(+SQT > base) does not depend on the scale.",
        ]
        lines += [f"- {algorithm} on {task}: |base mean| {scale:.4g}, std over seeds {std:.4g}"
                  for (algorithm, task), (scale, std) in flagged.items()]  # fmt: skip
    window = final_score_definition(args.final_window)
    lines += [
        "",
        f"Point estimate [95% CI]. A run's final score is {window}, normalized per task: online (and offline "
        "rows without a D4RL score) by |the base algorithm's mean final score on that task|, so base averages "
        "1.0; offline D4RL rows by 100 (D4RL normalized score / 100: 1.0 = the expert). IQM: the interquartile "
        "mean (25% trimmed mean) over all runs of all tasks (rliable's `aggregate_iqm`). P(+SQT > base): for "
        "each task, the probability that a random +SQT run beats a random base run (ties count 1/2), averaged "
        "over tasks (rliable's `probability_of_improvement`); 0.5 = no difference. CIs: stratified bootstrap "
        f"({plural(args.bootstrap_reps, 'resample')}, seed {args.bootstrap_seed}; each task's runs resampled with "
        "replacement, base and +SQT independently), percentile intervals, over "
        f"{seeds_text(aggregates)} per task and side: a bootstrap over so few seeds understates the "
        "uncertainty, so read the intervals as a lower bound on it.",
    ]
    if left_out:
        lines += ["", f"Left out (each side needs at least {MIN_SEEDS} seeds): " + "; ".join(left_out) + "."]
    lines += ["", "![aggregates](aggregates.png)", ""]
    return "\n".join(lines)


def iqm_limits(values: dict[str, tuple[float, float, float]]) -> tuple[float, float]:
    """An IQM panel's x-range: its own points and intervals with 8% to spare on each side (at least
    +-0.05 around a zero-width interval), so no other row's interval sets its scale."""
    ends = [x for key in ("iqm_base", "iqm_sqt") for x in values[key] if math.isfinite(x)]
    low, high = (min(ends), max(ends)) if ends else (0.0, 1.0)
    pad = 0.08 * (high - low) if high > low else 0.05 * max(abs(high), 1.0)
    return low - pad, high + pad


def plot_aggregates(aggregates: list[Aggregate], scores: str = "final scores") -> Figure:
    """One line of panels per aggregate row: its IQMs on an x-axis of its own (a task with a small
    normalizer stretches only its own rows), and P(+SQT > base) on the common [0, 1]."""
    n = len(aggregates)
    fig = Figure(figsize=(2 * PANEL_W + 1.5, 1.0 * n + 1.6), dpi=DPI, layout="constrained")
    fig.suptitle(f"IQM of normalized {scores} and P(+SQT > base), 95% stratified bootstrap CIs\n"
                 "(each row's IQM has its own x-axis)")  # fmt: skip
    axes = fig.subplots(n, 2, squeeze=False, width_ratios=[1.4, 1])
    for (iqm_ax, p_ax), a in zip(axes, aggregates, strict=True):
        label = f"{a.algorithm} {a.group}\n({plural(len(a.tasks), 'task')})"
        if a.small_normalizers:
            label += f"\n{SMALL_MARK} small normalizer"
        if "iqm_base" in a.values:
            for y, key, side in ((0.15, "iqm_base", "base"), (-0.15, "iqm_sqt", "sqt")):
                point, low, high = a.values[key]
                style = CURVE_STYLE[side]
                iqm_ax.errorbar([point], [y], xerr=[[point - low], [high - point]], fmt=style["marker"],
                                color=style["color"], mfc=style.get("mfc"), capsize=3)  # fmt: skip
            iqm_ax.set_xlim(*iqm_limits(a.values))
        else:
            iqm_ax.text(0.5, 0, "(no IQM across mixed scales)", transform=iqm_ax.get_yaxis_transform(),
                        ha="center", va="center", color="0.4")  # fmt: skip
            iqm_ax.set_xticks([])
        iqm_ax.set_yticks([0], [label])
        point, low, high = a.values["p_improvement"]
        p_ax.errorbar(
            [point], [0], xerr=[[point - low], [high - point]], fmt="D", color="0.2", capsize=3, clip_on=False
        )  # P = 1.0 (or 0) sits on the frame: draw it whole
        p_ax.axvline(0.5, color="0.6", ls="--", lw=1)
        p_ax.set_xlim(0, 1)
        p_ax.set_yticks([])
        for ax in (iqm_ax, p_ax):
            ax.set_ylim(-0.5, 0.5)
            ax.grid(axis="x", alpha=0.3)
    axes[-1, 0].set_xlabel("IQM of normalized score\n(online: ÷ |base mean|; D4RL: score / 100)")
    axes[-1, 1].set_xlabel("P(+SQT > base)\n(0.5 = no difference)")
    handles = [Line2D([], [], color=CURVE_STYLE[side]["color"], marker=CURVE_STYLE[side]["marker"],
                      mfc=CURVE_STYLE[side].get("mfc"), ls="") for side in ("base", "sqt")]  # fmt: skip
    fig.legend(handles, ["base", "+SQT"], loc="outside lower center", ncols=2, frameon=False)
    return fig


# ---------------------------------------------------------------------------------------------
# The SQT authors' runs (--authors): the paper's tables re-derived, analysed, and beside ours
# ---------------------------------------------------------------------------------------------
# (name, the step the runs are cut at, what it is): the tables' statistic, and the runs' last evaluation.
AUTHORS_STATISTICS = (
    ("paper", PAPER_EVAL_STEP, "evaluation 200 (their step 995,001), the statistic of the paper's tables"),
    ("final", AUTHORS_FINAL_STEP, "the final evaluation (their step 1,000,001)"),
)


def authors_row_name(env: str, path: Path) -> tuple[str, bool]:
    """Their environment as the report's row, and whether it is offline: `Hopper-v2` -> Hopper
    (MuJoCo); `halfcheetah-medium-v2` -> HalfCheetah (D4RL), the paper's D4RL "medium" rows."""
    if env.endswith("-medium-v2"):
        family = next((f for f in OFFLINE_ORDER if f.lower() == env.removesuffix("-medium-v2")), None)
        if family is None:
            raise ReportError(f"{path}: unknown D4RL environment {env!r}")
        return f"{family} (D4RL)", True
    return f"{env_family(env)} (MuJoCo)", False


def load_authors(path: str) -> list[Run]:
    """The authors' runs (results/authors/data/README.md) as Runs to step 1,000,000 (their step label
    minus 1, the steps done), each +SQT run with the paper's t_switch for its algorithm and task."""
    source = Path(path)
    if not source.is_file():
        raise ReportError(f"--authors-data {path} does not exist")
    try:
        frame = pd.read_csv(source)
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ReportError(f"{path}: not a CSV of the authors' runs ({err})") from None
    missing = [column for column in AUTHORS_COLUMNS if column not in frame]
    if missing:
        raise ReportError(f"{path}: missing column(s) {', '.join(missing)}")
    frame = frame[frame["step"] - 1 <= AUTHORS_FINAL_STEP]
    paper = load_paper()
    switch = {(r.algorithm, r.environment): int(r.t_switch) for r in paper.itertuples() if r.environment != "Average"}
    switch |= AUTHORS_NOT_IN_PAPER
    runs = []
    for (env, algorithm, seed), group in frame.groupby(["env", "algorithm", "seed"], sort=True):
        base, plus, rest = algorithm.partition("+")
        row, offline = authors_row_name(env, source)
        if rest not in ("", "SQT") or (plus and not rest) or (base, row) not in switch:
            raise ReportError(f"{path}: {algorithm} on {env} is not a run of the paper's tables")
        group = group.sort_values("step")
        steps = group["step"].to_numpy(np.int64) - 1
        runs.append(Run(path=Path(f"{source.name}:{env}/{algorithm}/seed {seed}"), algorithm=base, sqt=bool(rest),
                        env=row, offline=offline, d4rl=offline, seed=int(seed), total_timesteps=int(steps[-1]),
                        t_switch=switch[(base, row)], settings={}, steps=steps,
                        score=group["score"].to_numpy(float), q_bias=np.full(len(steps), np.nan), authors=True,
                        source_env=env))  # fmt: skip
    return runs


def at_step(run: Run, step: int) -> Run:
    """The run as it stood at its last evaluation at or before `step`."""
    keep = run.steps <= step
    return replace(run, steps=run.steps[keep], score=run.score[keep], q_bias=run.q_bias[keep],
                   total_timesteps=int(run.steps[keep][-1]))  # fmt: skip


def in_paper(row: Row) -> bool:
    return (row.algorithm, row.env) not in AUTHORS_NOT_IN_PAPER


def printed_digits(text: str) -> int:
    """Decimals of a printed number: `+0.6%` -> 1, `-15%` -> 0."""
    number = text.rstrip("%")
    return len(number.split(".")[1]) if "." in number else 0


def improv_rule(printed: str, base_mean: float, sqt_mean: float) -> tuple[float, str]:
    """The Improv. of the means as printed, and how the printed cell follows from it: "rounded" to
    its digits, "cut" (truncated toward 0; the paper does both), or "not reproduced"."""
    value = improvement(base_mean, sqt_mean)
    digits, target = printed_digits(printed), float(printed.rstrip("%"))
    if round(value, digits) == target:
        return value, "rounded"
    if math.trunc(value * 10**digits) / 10**digits == target:
        return value, "cut"
    return value, "not reproduced"


def side_scores(runs: list[Run], window: int) -> np.ndarray:
    return np.array([run.final_score(window) for run in runs])


def authors_table_records(rows: list[Row], paper: pd.DataFrame) -> list[dict[str, Any]]:
    """Each printed cell of Tables 1-4 beside the authors' runs' value by the rule: the mean over
    seeds of evaluation 200 (rows cut at PAPER_EVAL_STEP), ± std (ddof=1) / n."""
    by_key = {(row.algorithm, row.env): row for row in rows}
    records = []
    for table, published in paper.groupby("table", sort=True):
        improvs, unrounded = [], []
        for p in published.itertuples():
            if p.environment == "Average":
                continue
            row = by_key[(p.algorithm, p.environment)]
            record: dict[str, Any] = dict(table=table, algorithm=p.algorithm, environment=p.environment)
            for side, runs, mean, pm in (("base", row.base, p.base_mean, p.base_pm), ("sqt", row.sqt, p.sqt_mean,
                                                                                    p.sqt_pm)):  # fmt: skip
                scores = side_scores(runs, 1)
                std = float(np.std(scores, ddof=STD_DDOF))
                record |= {
                    f"{side}_n": len(scores),
                    f"{side}_mean": float(np.mean(scores)),
                    f"{side}_std": std,
                    f"{side}_pm": std / len(scores),
                    f"paper_{side}_mean": mean,
                    f"paper_{side}_pm": pm,
                }
                record[f"{side}_reproduced"] = (f"{record[f'{side}_mean']:.1f}", f"{record[f'{side}_pm']:.1f}") == (
                    f"{mean:.1f}", f"{pm:.1f}")  # fmt: skip
            value, how = improv_rule(p.improv_printed, p.base_mean, p.sqt_mean)
            record |= dict(paper_improv_printed=p.improv_printed, improv_of_printed_means=value, improv_rule=how,
                           improv_pct=improvement(record["base_mean"], record["sqt_mean"]))  # fmt: skip
            improvs.append(float(p.improv_printed.rstrip("%")))
            unrounded.append(record["improv_pct"])
            records.append(record)
        printed = published[published.environment == "Average"].iloc[0]
        mean_printed = float(np.mean(improvs))
        records.append(dict(table=table, algorithm=printed.algorithm, environment="Average",
                            paper_improv_printed=printed.improv_printed, improv_of_printed_means=mean_printed,
                            improv_rule="mean of the printed cells" if round(mean_printed, 2) == printed.improv_pct
                            else "not reproduced", improv_pct=float(np.mean(unrounded))))  # fmt: skip
    return records


def _mean_pm(mean: float, pm: float) -> str:
    return f"{mean:,.1f} ± {pm:,.1f}"


def authors_tables_markdown(records: list[dict[str, Any]]) -> str:
    sections = []
    for table in dict.fromkeys(r["table"] for r in records):
        mine = [r for r in records if r["table"] == table]
        algo = mine[0]["algorithm"]
        header = (f"| Environment | {algo}: paper | {algo}: runs | {algo}+SQT: paper | {algo}+SQT: runs "
                  "| Improv.: paper | Improv. of the printed means |")  # fmt: skip
        lines = [f"## Table {table}: {algo} vs {algo}+SQT", "", header, "| --- |" + " ---: |" * 6]
        for r in mine:
            rule = r["improv_rule"]
            mark = "✓" if rule in ("rounded", "cut", "mean of the printed cells") else "✗"
            digits = 2 if r["environment"] == "Average" else 3
            improv = f"{r['improv_of_printed_means']:+.{digits}f}: {rule} {mark}"
            if r["environment"] == "Average":
                lines.append(f"| Average (the unlabeled last row) |  |  |  |  | {r['paper_improv_printed']} | {improv} "
                             f"(of the runs' unrounded means: {r['improv_pct']:+.2f}) |")  # fmt: skip
                continue
            cells = [r["environment"]]
            for side in ("base", "sqt"):
                ours = _mean_pm(r[f"{side}_mean"], r[f"{side}_pm"])
                cells += [_mean_pm(r[f"paper_{side}_mean"], r[f"paper_{side}_pm"]),
                          f"{ours} {'✓' if r[f'{side}_reproduced'] else '✗'}"]  # fmt: skip
            printed = r["paper_improv_printed"]
            cells += [printed if printed.endswith("%") else f"{printed} (no %)", improv]
            lines.append("| " + " | ".join(cells) + " |")
        sections.append("\n".join(lines))
    cells = [r for r in records if r["environment"] != "Average"]
    means = sum(r[f"{side}_reproduced"] for r in cells for side in ("base", "sqt"))
    rules = {how: sum(r["improv_rule"] == how for r in cells) for how in ("rounded", "cut", "not reproduced")}
    averages = [r for r in records if r["environment"] == "Average"]
    missed = [f"Table {r['table']} {r['environment']} (printed {r['paper_improv_printed']}, the rule gives "
              f"{r['improv_of_printed_means']:+.2f})"
              for r in cells if r["improv_rule"] == "not reproduced"]  # fmt: skip
    rule = (
        "**The rule.** Each printed cell is the mean over the 5 seeds of each run's evaluation 200 (their step "
        "995,001, after 995,000 steps: their plot.py keeps the first `total_points = 200` evaluations of a run, "
        "of 201), ± the std over the seeds (ddof=1) divided by n = 5 (plot.py's table line divides `torch.std` "
        "by the seed count, not by its square root): a fifth of the std, 0.45 of the standard error. "
        "Improv. = (SQT − base) / |base| × 100 of the means as printed (one decimal), given to the printed "
        "digits, sometimes rounded and sometimes cut; the last row is the mean of the printed Improv. cells. "
        f"**Checked:** {means} of the {2 * len(cells)} mean ± cells reproduce to the printed digits; of the "
        f"{len(cells)} Improv. cells {rules['rounded']} are the rounded value, {rules['cut']} the cut one "
        f"(truncated toward 0), {rules['not reproduced']} neither"
        + (": " + "; ".join(missed) if missed else "")
        + f"; {sum(r['improv_rule'] != 'not reproduced' for r in averages)} of the {len(averages)} last rows are "
        "the mean of their table's printed Improv. cells to 2 decimals. ✓: reproduced; ✗: not. Three cells of "
        "Table 4 print no %."
    )
    return "# The paper's Tables 1-4 from the authors' own runs\n\n" + rule + "\n\n" + "\n\n".join(sections) + "\n"


def welch(base: np.ndarray, sqt: np.ndarray) -> dict[str, float] | str:
    """+SQT − base with Welch's 95% interval and two-sided p-value over seeds, or why there is none."""
    why = no_comparison(len(base), len(sqt))
    if why is not None:
        return why.replace("no comparison", "no interval")
    diff = float(np.mean(sqt) - np.mean(base))
    if np.std(base) == 0 and np.std(sqt) == 0:
        return "no spread over seeds: no interval"
    result = scipy.stats.ttest_ind(sqt, base, equal_var=False)
    interval = result.confidence_interval(0.95)
    return dict(diff=diff, low=float(interval.low), high=float(interval.high), p=float(result.pvalue),
                df=float(result.df))  # fmt: skip


def verdict(test: dict[str, float] | str) -> str:
    if isinstance(test, str):
        return test
    return "+SQT higher" if test["low"] > 0 else "+SQT lower" if test["high"] < 0 else "not resolved"


def comparison_records(rows: list[Row], statistic: str, window: int) -> list[dict[str, Any]]:
    records = []
    for row in rows:
        base, sqt = side_scores(row.base, window), side_scores(row.sqt, window)
        test = welch(base, sqt)
        record = dict(statistic=statistic, algorithm=row.algorithm, environment=row.env,
                      in_paper=in_paper(row), setting="offline" if row.offline else "online")  # fmt: skip
        for side, scores in (("base", base), ("sqt", sqt)):
            std = float(np.std(scores, ddof=STD_DDOF)) if len(scores) > STD_DDOF else math.nan
            record |= {f"{side}_n": len(scores), f"{side}_mean": float(np.mean(scores)), f"{side}_std": std,
                       f"{side}_printed_pm": std / len(scores)}  # fmt: skip
        record["improv_pct"] = improvement(record["base_mean"], record["sqt_mean"])
        fields = test if isinstance(test, dict) else {}
        record |= {key: fields.get(key, math.nan) for key in ("diff", "low", "high", "p", "df")}
        record["verdict"] = verdict(test)
        records.append(record)
    return records


def _difference(r: dict[str, Any]) -> str:
    if math.isnan(r["low"]):
        return f"— ({r['verdict']})"
    return f"{r['diff']:+,.1f} [{r['low']:+,.1f}, {r['high']:+,.1f}]"


def comparisons_markdown(records: list[dict[str, Any]], what: str) -> list[str]:
    lines = ["| Algorithm | Environment | base: mean ± std | +SQT: mean ± std | +SQT − base [95% CI] | Improv. | "
             "Welch p | the interval |", "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |"]  # fmt: skip
    for r in records:
        env = r["environment"] + ("" if r["in_paper"] else " (not in the paper)")
        p = "—" if math.isnan(r["p"]) else f"{r['p']:.3f}"
        lines.append(f"| {r['algorithm']} | {env} | {r['base_mean']:,.1f} ± {r['base_std']:,.1f} | "
                     f"{r['sqt_mean']:,.1f} ± {r['sqt_std']:,.1f} | {_difference(r)} | {r['improv_pct']:+.1f}% | {p} | "
                     f"{r['verdict']} |")  # fmt: skip
    return lines


def verdict_counts(records: list[dict[str, Any]]) -> str:
    counts = {v: sum(r["verdict"] == v for r in records) for v in ("+SQT higher", "+SQT lower", "not resolved")}
    return f"{counts['+SQT higher']} / {counts['+SQT lower']} / {counts['not resolved']}"


def authors_report(args: Args, out: Path) -> dict[str, Any]:
    """--authors without RUNS: the authors' runs analysed into --out (authors_*.md, .csv, .png)."""
    runs = load_authors(args.authors_data)
    paper = load_paper()
    warn: list[str] = []
    stats = {name: build_rows([at_step(run, step) for run in runs], False, []) for name, step, _ in AUTHORS_STATISTICS}
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"warnings": warn, "figures": [], "messages": [], "rows": stats}
    tables = authors_table_records(stats["paper"], paper)
    (out / "authors_tables.md").write_text(authors_tables_markdown(tables))
    pd.DataFrame.from_records(tables).to_csv(out / "authors_tables.csv", index=False)
    summary["tables"] = tables
    comparisons, aggregates = [], {}
    md = ["# The authors' runs: +SQT against base, per comparison and per algorithm", ""]
    for name, _, what in AUTHORS_STATISTICS:
        rows = stats[name]
        records = comparison_records(rows, name, args.final_window)
        comparisons += records
        paper_rows = [row for row in rows if in_paper(row)]
        noted: list[str] = []
        aggregates[name] = compute_aggregates(paper_rows, args, noted)
        warn += [f"at {what.split(' (')[0]}: {line}" for line in noted]
        score = what if args.final_window == 1 else f"the mean of {args.final_window} evaluations up to {what}"
        inside = [r for r in records if r["in_paper"]]
        md += [f"## At {what}", "",
               "| Algorithm | Tasks | +SQT higher / lower / not resolved | IQM base | IQM +SQT "
               "| IQM ratio (+SQT / base) | P(+SQT > base) |",
               "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
        for a in aggregates[name]:
            mine = [r for r in inside
                    if r["algorithm"] == a.algorithm and (a.group == "all" or r["setting"] == a.group)]  # fmt: skip
            md.append(f"| {a.algorithm} ({a.group}) | {len(a.tasks)} | {verdict_counts(mine)} | "
                      f"{_interval(a.values.get('iqm_base'))} | {_interval(a.values.get('iqm_sqt'))} | "
                      f"{_interval(a.values.get('iqm_ratio'))} | {_interval(a.values['p_improvement'])} |")  # fmt: skip
        md.append(f"| all four (the paper's tables) | {len(inside)} | {verdict_counts(inside)} |  |  |  |  |")
        flagged = sorted({(a.algorithm, t) for a in aggregates[name] for t in a.small_normalizers})
        seeds = sorted({r[f"{side}_n"] for r in records for side in ("base", "sqt")})
        seeds_text = plural(seeds[0], "seed") if len(seeds) == 1 else f"{seeds[0]}-{seeds[-1]} seeds"
        md += ["", f"Scores: {score}. Per comparison (algorithm × task, {seeds_text} a side): +SQT − base of the means "
               "with Welch's 95% interval (unequal variances); higher / lower: the interval excludes 0 above / below; "
               "not resolved: it holds 0. At the 5% level about 1 in 20 comparisons of no true difference still "
               f"excludes 0: of {len(inside)}, about {0.05 * len(inside):.1f} by chance. Aggregates over the paper's "
               "rows, as aggregates.md of a report (docs/report.md): online scores normalized by |base mean| per "
               "task, D4RL by 100; IQM and P(+SQT > base) with stratified-bootstrap 95% CIs "
               f"({plural(args.bootstrap_reps, 'resample')}, seed {args.bootstrap_seed})"
               + ("; small normalizer (the IQMs of its row follow the noise): "
                  + ", ".join(f"{alg} on {task}" for alg, task in flagged) if flagged else "")
               + ".", "", *comparisons_markdown(records, what), "",
               f"![aggregates](authors_aggregates_{name}.png)", ""]  # fmt: skip
        summary["figures"].append(save(plot_aggregates(aggregates[name], f"scores at {what.split(' (')[0]}"),
                                       out / f"authors_aggregates_{name}.png"))  # fmt: skip
    by_key = {(r["algorithm"], r["environment"]): r for r in comparisons if r["statistic"] == "final" and r["in_paper"]}

    def sign(r: dict[str, Any]) -> float:
        return float(np.sign(r["sqt_mean"] - r["base_mean"]))

    flips = [(r, by_key[(r["algorithm"], r["environment"])]) for r in comparisons if r["statistic"] == "paper"
             and r["in_paper"] and sign(r) != sign(by_key[(r["algorithm"], r["environment"])])]  # fmt: skip
    md += ["## Evaluation 200 against the final evaluation, 5,000 steps later", "",
           f"{len(flips)} of the {len(by_key)} differences +SQT − base change sign between the two: "
           + "; ".join(f"{a['algorithm']} on {a['environment']} {a['improv_pct']:+.1f}% → {b['improv_pct']:+.1f}%"
                       for a, b in flips) + ".", ""]  # fmt: skip
    (out / "authors_comparisons.md").write_text("\n".join(md))
    departures = [d for row in stats["final"] for d in sqt_departure(row)]
    (out / "authors_checks.md").write_text(authors_checks_markdown(runs, departures))
    pd.DataFrame.from_records(departures).to_csv(out / "authors_checks.csv", index=False)
    summary["departures"] = departures
    pd.DataFrame.from_records(comparisons).to_csv(out / "authors_comparisons.csv", index=False)
    summary["comparisons"], summary["aggregates"] = comparisons, aggregates
    for algorithm in dict.fromkeys(row.algorithm for row in stats["final"]):
        mine = [row for row in stats["final"] if row.algorithm == algorithm]
        per_step = AUTHORS_UPDATES_PER_STEP.get(algorithm, 1)
        header = (f"The SQT authors' runs: {algorithm} vs {algorithm}+SQT, evaluation score (MuJoCo v2, D4RL "
                  "medium-v2)\ndotted: SQT's start by the paper's t_switch, which counts updates, not environment "
                  f"steps (online: after 25k random steps, {plural(per_step, 'update')} per step)")  # fmt: skip
        summary["figures"].append(save(plot_rows(algorithm, mine, "score", header=header),
                                       out / f"authors_curves_{algorithm}.png"))  # fmt: skip
    summary["messages"] += [
        f"the paper's Tables 1-4 from {plural(len(runs), 'run')} of the authors -> {out / 'authors_tables.md'}, .csv",
        f"comparisons and aggregates -> {out / 'authors_comparisons.md'}, authors_comparisons.csv",
        f"repeated runs and where SQT acted -> {out / 'authors_checks.md'}, authors_checks.csv",
    ] + [f"figure {fig['path']}" for fig in summary["figures"]]
    for line in warn:
        print(f"warning: {line}", file=sys.stderr)
    for line in summary["messages"]:
        print(line)
    return summary


def repeated_runs(runs: list[Run]) -> list[list[Run]]:
    """Groups of runs whose scores are equal at every evaluation: one experiment filed twice (a copy),
    or a +SQT run that SQT never changed."""
    groups: dict[tuple[float, ...], list[Run]] = {}
    for run in runs:
        groups.setdefault(tuple(run.score.tolist()), []).append(run)
    return [group for group in groups.values() if len(group) > 1]


def run_name(run: Run) -> str:
    return f"{run.source_env} {run.algorithm}{'+SQT' if run.sqt else ''} seed {run.seed}"


def sqt_departure(row: Row) -> list[dict[str, Any]]:
    """Per seed, the last evaluation at which the +SQT run still equals the base run of the same seed,
    and the first at which it differs. Runs of one seed that are otherwise deterministic stay equal
    until SQT's first update, so the pair (last equal, first different] brackets where SQT acted;
    runs that differ as soon as learning starts (nondeterministic) bracket nothing."""
    base = {run.seed: run for run in row.base}
    starts, _ = sqt_start(row)
    learning = 0 if row.offline else AUTHORS_LEARNING_STARTS
    out = []
    for sqt in row.sqt:
        other = base.get(sqt.seed)
        if other is None or not np.array_equal(other.steps, sqt.steps):
            continue
        equal = other.score == sqt.score
        first = int(np.argmin(equal)) if not equal.all() else None
        record = dict(algorithm=row.algorithm, environment=row.env, source_env=sqt.source_env, seed=sqt.seed,
                      paper_t_switch=sqt.t_switch, sqt_starts=starts,
                      last_equal=int(sqt.steps[first - 1]) if first else (None if first == 0 else int(sqt.steps[-1])),
                      first_different=int(sqt.steps[first]) if first is not None else None)  # fmt: skip
        low, high = t_switch_between(row, record["last_equal"], record["first_different"])
        record |= dict(t_switch_low=low, t_switch_high=high)
        if first is None:
            kind, reading = "unchanged", "equal to base at every evaluation: SQT changed nothing"
        elif record["first_different"] <= learning + 5_000:
            kind, reading = "no reading", "differs before SQT could act (the runs are not deterministic): no reading"
        elif low is None:  # their TD7's updates per step vary: no exact t_switch from a step
            kind, reading = "no reading", (f"SQT acted between steps {record['last_equal']:,} and "
                                           f"{record['first_different']:,}")  # fmt: skip
        elif low <= sqt.t_switch <= high:
            kind, reading = "as the paper", "SQT acted where the paper's t_switch puts it"
        else:
            kind = "not as the paper"
            reading = f"SQT acted with a t_switch of {low:,}-{high:,} updates, not the paper's"
        record |= dict(kind=kind, reading=reading)
        out.append(record)
    return out


def t_switch_between(row: Row, last_equal: int | None, first_different: int | None) -> tuple[int | None, int | None]:
    """The t_switch (in updates) that makes a +SQT run equal to its base run at `last_equal` and
    different at `first_different`: offline the first SQT update is at step t_switch - 1, so t_switch
    lies in (last_equal, first_different]; online (one update per step after the first episode end
    at or after 25,000 steps, an episode being at most 1,000 steps) in [last_equal - 25,999,
    first_different - 25,000]. None where it cannot be read."""
    if last_equal is None or first_different is None or AUTHORS_UPDATES_PER_STEP.get(row.algorithm, 1) != 1:
        return None, None
    if row.offline:
        return last_equal + 1, first_different
    return last_equal - AUTHORS_LEARNING_STARTS - 999, first_different - AUTHORS_LEARNING_STARTS


def authors_checks_markdown(runs: list[Run], departures: list[dict[str, Any]]) -> str:
    lines = [
        "# The authors' runs: repeated runs and where SQT acted",
        "",
        "## Runs equal to another at every evaluation",
        "",
    ]
    for group in repeated_runs(runs):
        lines.append(f"- {' = '.join(run_name(run) for run in group)} ({len(group[0].steps)} evaluations)")
    lines += ["", "A base run and its +SQT run of the same seed that are equal at every evaluation mean SQT never "
              "changed that run (it never acted, or the file is a copy); two seeds, or two environments, with equal "
              "runs mean one run filed twice. The paper's tables count every file as a seed.", "",
              "## Where each +SQT run first departs from the base run of its seed", "",
              "Per cell, seeds 0-4: the last evaluation (steps done) at which the +SQT run equals its base run, then "
              "the first at which they differ; SQT's first update lies between them where the runs are otherwise "
              "deterministic. `=` : equal at every evaluation; `≠ from s`: they differ from step s, before SQT could "
              "act (not deterministic: no reading). The paper's t_switch (Table 5, in updates) puts SQT's start at "
              "the step shown (online: after 25,000 random steps, one update per step; their TD7 about two). Where "
              "SQT acted elsewhere, the reading gives the t_switch the two steps bracket (online: learning starts at "
              "the first episode end at or after 25,000 steps, an episode is at most 1,000 steps; offline: the first "
              "SQT update is at step t_switch − 1).", "",
              "| Algorithm | Environment | paper: SQT starts at | seed 0 | seed 1 | seed 2 | seed 3 | seed 4 "
              "| reading |",
              "| --- | --- | ---: | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    cells: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for d in departures:
        cells.setdefault((d["algorithm"], d["environment"]), []).append(d)
    for (algorithm, env), seeds in cells.items():
        shown = []
        for d in sorted(seeds, key=lambda d: d["seed"]):
            if d["first_different"] is None:
                shown.append("=")
            elif d["last_equal"] is None:
                shown.append(f"≠ from {_short(d['first_different'])}")
            else:
                shown.append(f"{_short(d['last_equal'])} → {_short(d['first_different'])}")
        readings = dict.fromkeys(d["reading"] for d in seeds)
        reading = "; ".join(f"{r} ({', '.join(str(d['seed']) for d in seeds if d['reading'] == r)})"
                            if len(readings) > 1 else r for r in readings)  # fmt: skip
        name = seeds[0]["source_env"] + ("" if (algorithm, env) not in AUTHORS_NOT_IN_PAPER else " (not in the paper)")
        lines.append(
            f"| {algorithm} | {name} | {_short(seeds[0]['sqt_starts'])} "
            f"(t_switch {_short(seeds[0]['paper_t_switch'])}) | " + " | ".join(shown) + f" | {reading} |"
        )
    kinds = {"as the paper": "SQT acted where the paper's t_switch puts it",
             "not as the paper": "SQT acted with another t_switch than the paper's",
             "unchanged": "+SQT equal to base at every evaluation", "no reading": "no reading"}  # fmt: skip
    counts = {k: sum(d["kind"] == k for d in departures) for k in kinds}
    lines += ["", f"Of the {len(departures)} +SQT runs: " + "; ".join(f"{kinds[k]}: {n}" for k, n in counts.items())
              + "."]  # fmt: skip
    return "\n".join(lines) + "\n"


def ours_vs_theirs(rows: list[Row], theirs: dict[tuple[str, str], Row], window: int) -> list[dict[str, Any]]:
    """Per row of ours that the authors ran too: both at our last evaluation step, theirs at their
    last evaluation at or before it."""
    records = []
    for row in rows:
        other = theirs.get((row.algorithm, row.env))
        if other is None:
            continue
        step = min(int(run.steps[-1]) for run in row.base + row.sqt)
        cut = Row(other.algorithm, other.env, [at_step(r, step) for r in other.base],
                  [at_step(r, step) for r in other.sqt])  # fmt: skip
        their_step = int(cut.sqt[0].steps[-1])
        starts, _ = sqt_start(other)
        record = dict(algorithm=row.algorithm, environment=row.env, in_paper=in_paper(other), step=step,
                      their_step=their_step, env_ids=", ".join(sorted({r.settings.get("env_id", "") or "" for r in
                                                                        row.base + row.sqt})),
                      their_env=other.base[0].source_env, their_sqt_from=starts,
                      learning_starts=", ".join(f"{v:,}" for v in sorted({r.settings.get("learning_starts") for r in
                                                row.base + row.sqt} - {None})) if not row.offline else "")  # fmt: skip
        for who, mine in (("ours", row), ("theirs", cut)):
            for side in ("base", "sqt"):
                scores = side_scores(getattr(mine, side), window)
                record |= {
                    f"{who}_{side}_n": len(scores),
                    f"{who}_{side}_mean": float(np.mean(scores)) if len(scores) else math.nan,
                    f"{who}_{side}_std": float(np.std(scores, ddof=STD_DDOF)) if len(scores) > 1 else math.nan,
                }
            test = welch(side_scores(mine.base, window), side_scores(mine.sqt, window))
            if who == "theirs" and starts is not None and their_step <= starts:
                test = f"their SQT starts {'at' if other.offline else '≈'} step {starts:,.0f}: no comparison yet"
            fields = test if isinstance(test, dict) else {}
            record |= {f"{who}_{key}": fields.get(key, math.nan) for key in ("diff", "low", "high", "p")}
            record[f"{who}_verdict"] = verdict(test)
        records.append(record)
    return records


def _cell(r: dict[str, Any], prefix: str) -> str:
    n, mean, std = r[f"{prefix}_n"], r[f"{prefix}_mean"], r[f"{prefix}_std"]
    return _value(mean, std, n, False)


def ours_vs_theirs_markdown(records: list[dict[str, Any]], missing: list[str], window: int) -> str:
    lines = ["# Ours beside the SQT authors' runs", "",
             "| Algorithm | Environment | step: ours / theirs | base: ours | base: theirs | +SQT: ours | +SQT: theirs "
             "| +SQT − base [95% CI]: ours | +SQT − base [95% CI]: theirs |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]  # fmt: skip
    for r in records:
        diffs = []
        for who in ("ours", "theirs"):
            if math.isnan(r[f"{who}_low"]):
                diffs.append(f"— ({r[f'{who}_verdict']})")
            else:
                diffs.append(f"{r[f'{who}_diff']:+,.1f} [{r[f'{who}_low']:+,.1f}, {r[f'{who}_high']:+,.1f}]: "
                             f"{r[f'{who}_verdict']}")  # fmt: skip
        env = f"{r['environment']}: {r['env_ids']} / {r['their_env']}"
        env += "" if r["in_paper"] else " (not in the paper)"
        lines.append(f"| {r['algorithm']} | {env} | {r['step']:,} / {r['their_step']:,} | {_cell(r, 'ours_base')} | "
                     f"{_cell(r, 'theirs_base')} | {_cell(r, 'ours_sqt')} | {_cell(r, 'theirs_sqt')} | {diffs[0]} | "
                     f"{diffs[1]} |")  # fmt: skip
    score = "the last evaluation" if window == 1 else f"the mean of the last {window} evaluations"
    starts = list(dict.fromkeys(r["learning_starts"] for r in records if r["learning_starts"]))
    ours_start = f" (ours after {' or '.join(starts)}: learning_starts in config.json)" if starts else ""
    lines += [
        "",
        f"Each side's score: {score} at or before the step shown (ours: our runs' last evaluation step; "
        "theirs: their last evaluation at or before it, their step label minus 1, the steps done), mean ± std "
        "over seeds (ddof=1), n = seeds; +SQT − base of the means with Welch's 95% interval. Their environments "
        "are Gym's MuJoCo v2 (mujoco-py) and D4RL's medium-v2 datasets, ours the ids shown (Gymnasium's v5 "
        "online): the same tasks, not the same simulators or datasets. Their runs learn after 25,000 random "
        f"steps online{ours_start}, with their own code (one TD7-based agent: docs/report.md), and their "
        "t_switch counts updates.",
    ]
    if missing:
        lines += ["", "The authors have no runs of: " + ", ".join(missing) + "."]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------
def check_args(args: Args) -> Path:
    if not args.runs and not args.authors:
        raise ReportError("give the run directories, or folders that hold them: python tools/report.py runs/ "
                          "(or --authors for the SQT authors' own runs)")  # fmt: skip
    if not args.runs:
        given = [flag for flag, on in (("--where", args.where), ("--paper", args.paper),
                                       ("--include-unfinished", args.include_unfinished)) if on]  # fmt: skip
        if given:
            raise ReportError(f"{', '.join(given)} select or add to RUNS; --authors alone always shows the paper's "
                              "numbers beside the authors' runs")  # fmt: skip
    if args.final_window < 1:
        raise ReportError(f"--final-window must be >= 1, got {args.final_window}")
    if args.bootstrap_reps < 1:
        raise ReportError(f"--bootstrap-reps must be >= 1, got {args.bootstrap_reps}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ReportError(f"--out {args.out} is a file, not a directory")
    return out


def report(args: Args) -> dict[str, Any]:
    """Everything the command does; returns what it wrote (tests read this) and its warnings."""
    out = check_args(args)
    if not args.runs:
        return authors_report(args, out)
    configs = {run_dir: read_config(run_dir / "config.json") for run_dir in find_run_dirs(args.runs)}
    selection = []
    if args.where:
        selected = select_runs(configs, args.where)
        selection.append(f"--where {' '.join(args.where)}: kept {len(selected)} of {plural(len(configs), 'run')}")
        configs = selected
    runs = [load_run(run_dir, config) for run_dir, config in configs.items()]
    warn: list[str] = []
    rows = build_rows(runs, args.include_unfinished, warn)
    if not rows:
        raise ReportError(f"no run has finished ({plural(len(runs), 'run')} found); "
                          "--include-unfinished uses them as they are")  # fmt: skip
    short = [row for row in rows if any(len(run.score) < args.final_window for run in row.base + row.sqt)]
    for row in short:
        warn.append(f"{row.algorithm} on {row.env}: a run has fewer than {args.final_window} evaluations; "
                    "its final score averages those it has")  # fmt: skip
    aggregates = compute_aggregates(rows, args, warn)
    theirs = {(row.algorithm, row.env): row for row in build_rows(load_authors(args.authors_data), False, [])
              } if args.authors else None  # fmt: skip
    left_out = aggregate_left_out(rows)
    warn += [f"{line}: left out of aggregates.md" for line in left_out]
    for line in warn:
        print(f"warning: {line}", file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"warnings": warn, "rows": rows, "figures": [], "aggregates": aggregates}
    summary["messages"] = selection + write_tables(rows, args, out)
    for algorithm in dict.fromkeys(row.algorithm for row in rows):
        mine = [row for row in rows if row.algorithm == algorithm]
        overlay = {env: row for (alg, env), row in theirs.items() if alg == algorithm} if theirs else None
        for quantity, stem in (("score", "curves"), ("q_bias", "qbias")):
            figure = plot_rows(algorithm, mine, quantity, overlay)
            summary["figures"].append(save(figure, out / f"{stem}_{algorithm}.png"))
    if theirs is not None:
        records = ours_vs_theirs(rows, theirs, args.final_window)
        missing = [f"{row.algorithm} on {row.env}" for row in rows if (row.algorithm, row.env) not in theirs]
        (out / "authors_vs_ours.md").write_text(ours_vs_theirs_markdown(records, missing, args.final_window))
        pd.DataFrame.from_records(records).to_csv(out / "authors_vs_ours.csv", index=False)
        summary["authors_vs_ours"] = records
        summary["messages"].append(f"ours beside the authors' runs: {plural(len(records), 'row')} -> "
                                   f"{out / 'authors_vs_ours.md'}, .csv")  # fmt: skip
    if aggregates:
        (out / "aggregates.md").write_text(aggregates_markdown(aggregates, args, left_out))
        summary["figures"].append(save(plot_aggregates(aggregates), out / "aggregates.png"))
        summary["messages"].append(f"aggregates: {plural(len(aggregates), 'row')} -> {out / 'aggregates.md'}")
    else:
        (out / "aggregates.md").write_text(aggregates_markdown(aggregates, args, left_out))
        summary["messages"].append(f"aggregates: none (no environment has {MIN_SEEDS} seeds of both base and +SQT) "
                                   f"-> {out / 'aggregates.md'}")  # fmt: skip
    summary["messages"] += [f"figure {fig['path']}" for fig in summary["figures"]]
    for line in summary["messages"]:
        print(line)
    return summary


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(Args, args=argv)
    try:
        report(args)
    except ReportError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
