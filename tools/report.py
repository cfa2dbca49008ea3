"""Run directories -> the paper's Tables 1-4 and Figures 1-7 for *your* runs, with robust aggregates.

    python tools/report.py runs/ --out my_report/                # every run found below runs/
    python tools/report.py sweep_out/ --out my_report/ --paper   # the published numbers beside yours
    python tools/report.py runs/ --final-window 5                # final score = mean of the last 5 evaluations
    python tools/report.py runs/ --where eval_episodes=10        # only the runs whose config.json says so

Reads only what the scripts write into a run directory (config.json, evaluations.csv) and never
imports a script or `common.py` (no torch needed to make a report). A run is "+SQT" when its
resolved alpha is > 0; a cell is (algorithm, environment or dataset, base or +SQT) and its runs are
seeds of one experiment. Writes into --out: tables.md, tables.csv, curves_<algorithm>.png,
qbias_<algorithm>.png, aggregates.md, aggregates.png. docs/report.md explains each output and its
statistics.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import matplotlib

matplotlib.use("Agg")  # files only, never a window

import numpy as np
import pandas as pd
import scipy.stats
import tyro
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
PAPER_TABLES = Path(__file__).with_name("paper_tables.csv")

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
MARKERS_PER_CURVE = 8  # at most about this many markers per line, so long runs stay readable
PANEL_W, PANEL_H, HEADER_H, DPI = 4.0, 3.2, 1.0, 100
MAX_COLUMNS = 4
MAX_LISTED_WARNINGS = 10
SMALL_MARK = "†"  # aggregates.md's mark of a task whose normalizer is small against its scores' spread


class ReportError(Exception):
    """Bad input: printed as one line on stderr, exit code 2, before anything is written."""


def plural(n: int, word: str) -> str:
    """`1 row`, `3 rows`: every count the report prints."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


@dataclass
class Args:
    runs: Annotated[list[str], tyro.conf.Positional, tyro.conf.arg(metavar="RUNS...")]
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
    (no state qualified for the Q-bias) are NaN; extra columns (bias_states) are ignored."""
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
    index = {column: header.index(column) for column in REQUIRED_COLUMNS}
    columns: dict[str, list[float]] = {column: [] for column in REQUIRED_COLUMNS}
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise _malformed(path, f"line {line} has {len(row)} fields, the header {len(header)}")
        for column in REQUIRED_COLUMNS:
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
    )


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
    cells: dict[tuple[str, str, bool], list[Run]] = {}
    for run in used:
        cells.setdefault((run.algorithm, run.env, run.sqt), []).append(run)
    rows: dict[tuple[str, str], Row] = {}
    for (algorithm, env, sqt), members in cells.items():
        members.sort(key=lambda run: run.seed)
        check_cell(members)
        if len(members) < 2:
            seeds = plural(len(members), "seed")
            warn.append(f"{cell_name(members[0])} has {seeds}: no std, and no band in the figures")
        row = rows.setdefault((algorithm, env), Row(algorithm, env))
        row.sqt, row.base = (members, row.base) if sqt else (row.sqt, members)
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
            improv = improvement(base_mean, sqt_mean)
            if not math.isnan(improv):
                improvs.append(improv)
            better = "" if math.isnan(improv) or sqt_mean == base_mean else "sqt" if sqt_mean > base_mean else "base"
            record = dict(algorithm=algorithm, environment=row.env, setting="offline" if row.offline else "online",
                          score="D4RL normalized score" if row.d4rl else "return",
                          base_n=base_n, base_mean=base_mean, base_std=base_std,
                          sqt_n=sqt_n, sqt_mean=sqt_mean, sqt_std=sqt_std,
                          improv_pct=improv, better=better)  # fmt: skip
            if published is not None:
                match = published[published.environment == row.env]
                paper_row = match.iloc[0] if len(match) else None
                for key in ("base_mean", "base_std", "sqt_mean", "sqt_std", "improv_pct"):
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


def _value(mean: float, std: float, n: int, bold: bool) -> str:
    if n == 0:
        return "—"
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
            cells = [f"Average ({plural(r['rows_averaged'], 'row')})", "", "",
                     _percent(r["improv_pct"], r["improv_pct"] > 0, 2)]  # fmt: skip
            if paper is not None:
                cells += ["", "", _percent(r["paper_improv_pct"], False, 2)]
        else:
            cells = [r["environment"], _value(r["base_mean"], r["base_std"], r["base_n"], r["better"] == "base"),
                     _value(r["sqt_mean"], r["sqt_std"], r["sqt_n"], r["better"] == "sqt"),
                     _percent(r["improv_pct"], r["improv_pct"] > 0)]  # fmt: skip
            if paper is not None:
                printed = r["paper_improv_printed"]
                cells += [_paper_value(r["paper_base_mean"], r["paper_base_std"]),
                          _paper_value(r["paper_sqt_mean"], r["paper_sqt_std"]),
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
        "Bold: the better mean, and a positive Improv. = (SQT − base) / |base|. "
        "Last row: the mean of the rows' Improv., as the paper averages."
    )
    if args.include_unfinished:
        caption += " Includes unfinished runs (--include-unfinished): their last evaluations so far."
    number = PAPER_TABLE_NUMBER.get(algorithm)
    if paper is not None:
        published = paper[(paper.algorithm == algorithm) & (paper.environment == "Average")]
        if number is not None and len(published):
            caption += (
                f" Paper columns: the paper's Table {number} (5 seeds, 1e6 steps); its Average is over the rows "
                f"shown here, its own over all its rows is {published.iloc[0]['improv_printed']}."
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
    counts = [column for column in ("base_n", "sqt_n", "rows_averaged", "paper_table") if column in frame]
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


def plot_rows(algorithm: str, rows: list[Row], quantity: str) -> Figure:
    """`quantity` "score" (curves_*.png) or "q_bias" (qbias_*.png) of one algorithm's rows."""
    columns, nrows = grid_shape(len(rows))
    fig = Figure(figsize=figure_size(len(rows)), dpi=DPI, layout="constrained")
    what = "evaluation score" if quantity == "score" else "Q-value bias: critic's Q(s, π(s)) − Monte Carlo return"
    fig.suptitle(f"{algorithm} vs {algorithm}+SQT: {what}\nline: mean over seeds; band: ±1 std over seeds (ddof=1)")
    axes = fig.subplots(nrows, columns, squeeze=False).ravel()
    for ax, row in zip(axes, rows, strict=False):
        plotted = False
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
            ax.fill_between(curve.index, curve["mean"] - curve["std"], curve["mean"] + curve["std"],
                            color=style["color"], alpha=BAND_ALPHA, lw=0, zorder=1)  # fmt: skip
        last = max(int(run.steps[-1]) for run in row.base + row.sqt)
        switch = ""
        if row.sqt:
            t_switch = row.sqt[0].t_switch
            switch = f", t_switch {_short(t_switch)}" + ("" if t_switch <= last else " (after the end)")
            if 0 < t_switch <= last:
                ax.axvline(t_switch, color="0.35", ls=":", lw=1.2)  # dotted: base's line is the dashed one
        if quantity == "q_bias":
            ax.axhline(0.0, color="0.6", lw=0.8)
        seeds = f"base {plural(len(row.base), 'seed')}, +SQT {plural(len(row.sqt), 'seed')}"
        ax.set_title(f"{row.env}\n{seeds}{switch}", fontsize=10)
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
    handles = [Line2D([], [], **CURVE_STYLE["base"]), Line2D([], [], **CURVE_STYLE["sqt"]),
               Patch(color="0.5", alpha=2 * BAND_ALPHA), Line2D([], [], color="0.35", ls=":", lw=1.2)]  # fmt: skip
    labels = [algorithm, f"{algorithm}+SQT", "±1 std over seeds", "t_switch (SQT penalty starts)"]
    fig.legend(handles, labels, loc="outside lower center", ncols=4, frameon=False)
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
            if row.algorithm != algorithm or not (row.base and row.sqt):
                continue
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
                                 sum(map(len, base)), sum(map(len, sqt)), values, small))  # fmt: skip
    return out


def _interval(value: tuple[float, float, float] | None) -> str:
    if value is None:
        return "— (mixed scales)"
    point, low, high = value
    return f"{point:.3f} [{low:.3f}, {high:.3f}]"


def aggregates_markdown(aggregates: list[Aggregate], args: Args) -> str:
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
        "replacement, base and +SQT independently), percentile intervals. With few seeds per task the "
        "intervals are wide and themselves uncertain: read them as a lower bound on the uncertainty.",
        "",
        "![aggregates](aggregates.png)",
        "",
    ]
    return "\n".join(lines)


def iqm_limits(values: dict[str, tuple[float, float, float]]) -> tuple[float, float]:
    """An IQM panel's x-range: its own points and intervals with 8% to spare on each side (at least
    +-0.05 around a zero-width interval), so no other row's interval sets its scale."""
    ends = [x for key in ("iqm_base", "iqm_sqt") for x in values[key] if math.isfinite(x)]
    low, high = (min(ends), max(ends)) if ends else (0.0, 1.0)
    pad = 0.08 * (high - low) if high > low else 0.05 * max(abs(high), 1.0)
    return low - pad, high + pad


def plot_aggregates(aggregates: list[Aggregate]) -> Figure:
    """One line of panels per aggregate row: its IQMs on an x-axis of its own (a task with a small
    normalizer stretches only its own rows), and P(+SQT > base) on the common [0, 1]."""
    n = len(aggregates)
    fig = Figure(figsize=(2 * PANEL_W + 1.5, 1.0 * n + 1.6), dpi=DPI, layout="constrained")
    fig.suptitle("IQM of normalized final scores and P(+SQT > base), 95% stratified bootstrap CIs\n"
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
# The command
# ---------------------------------------------------------------------------------------------
def check_args(args: Args) -> Path:
    if not args.runs:
        raise ReportError("give the run directories, or folders that hold them: python tools/report.py runs/")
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
    for line in warn:
        print(f"warning: {line}", file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"warnings": warn, "rows": rows, "figures": [], "aggregates": aggregates}
    summary["messages"] = selection + write_tables(rows, args, out)
    for algorithm in dict.fromkeys(row.algorithm for row in rows):
        mine = [row for row in rows if row.algorithm == algorithm]
        for quantity, stem in (("score", "curves"), ("q_bias", "qbias")):
            summary["figures"].append(save(plot_rows(algorithm, mine, quantity), out / f"{stem}_{algorithm}.png"))
    if aggregates:
        (out / "aggregates.md").write_text(aggregates_markdown(aggregates, args))
        summary["figures"].append(save(plot_aggregates(aggregates), out / "aggregates.png"))
        summary["messages"].append(f"aggregates: {plural(len(aggregates), 'row')} -> {out / 'aggregates.md'}")
    else:
        summary["messages"].append("aggregates: none (no environment has both base and +SQT runs)")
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
