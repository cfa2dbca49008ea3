"""Run directories -> the paper's Tables 1-4 and Figures 1-7 for *your* runs, with robust aggregates.

    python tools/report.py runs/ --out results/                 # every run found below runs/
    python tools/report.py sweep_out/ --out results/ --paper    # the published numbers beside yours
    python tools/report.py runs/ --final-window 5               # final score = mean of the last 5 evaluations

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
    "checkpoint_freq", "resume",                              # resumable runs (issue 9): bookkeeping
})  # fmt: skip
# With alpha = 0 the SQT schedule never acts, so base runs may differ in it.
SQT_SCHEDULE = frozenset({"t_switch", "alpha_ramp_steps"})
REQUIRED_COLUMNS = ("step", "return_mean", "normalized_score", "q_estimate", "mc_return")
PAPER_TABLES = Path(__file__).with_name("paper_tables.csv")

STD_DDOF = 1  # sample std over seeds (Bessel-corrected); the paper does not say which it used
BASE_COLOR, SQT_COLOR = "#1f77b4", "#d62728"
PANEL_W, PANEL_H, HEADER_H, DPI = 4.0, 3.2, 1.0, 100
MAX_COLUMNS = 4
MAX_LISTED_WARNINGS = 10


class ReportError(Exception):
    """Bad input: printed as one line on stderr, exit code 2, before anything is written."""


@dataclass
class Args:
    runs: Annotated[list[str], tyro.conf.Positional, tyro.conf.arg(metavar="RUNS...")]
    """run directories, or folders searched (recursively) for directories holding a config.json"""
    out: str = "report"
    """the folder the tables and figures are written into (made if missing)"""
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
    kinds = {"env_id": (str,), "seed": (int,), "alpha": (int, float), "total_timesteps": (int,), "offline": (bool,)}
    if isinstance(args.get("alpha"), int | float) and args["alpha"] > 0:
        kinds["t_switch"] = (int,)  # only a +SQT run needs its switch step (the figures mark it)
    for key, types in kinds.items():
        value = args.get(key)
        if not isinstance(value, types) or (bool not in types and isinstance(value, bool)):
            raise _malformed(path, f"args.{key} is {value!r}")
    if not math.isfinite(args["alpha"]) or args["alpha"] < 0:
        raise _malformed(path, f"args.alpha is {args['alpha']!r}")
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


def load_run(run_dir: Path) -> Run:
    config = read_config(run_dir / "config.json")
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
    sqt = args["alpha"] > 0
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
            raise ReportError(
                f"runs of {cell_name(first)} disagree on {key}: {first.settings.get(key, '<missing>')!r} "
                f"({first.path}) vs {run.settings.get(key, '<missing>')!r} ({run.path})"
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
        warn.append(f"... and {len(unfinished) - MAX_LISTED_WARNINGS} more unfinished runs")
    used = [run for run in runs if run.finished or (include_unfinished and len(run.steps))]
    cells: dict[tuple[str, str, bool], list[Run]] = {}
    for run in used:
        cells.setdefault((run.algorithm, run.env, run.sqt), []).append(run)
    rows: dict[tuple[str, str], Row] = {}
    for (algorithm, env, sqt), members in cells.items():
        members.sort(key=lambda run: run.seed)
        check_cell(members)
        if len(members) < 2:
            warn.append(f"{cell_name(members[0])} has {len(members)} seed: no std, and no band in the figures")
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
            cells = [f"Average ({r['rows_averaged']} rows)", "", "", _percent(r["improv_pct"], r["improv_pct"] > 0, 2)]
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
        messages.append(f"table {algorithm}: {len(mine) - 1} rows, {runs} runs -> {out / 'tables.md'}, tables.csv")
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
        for runs, color in ((row.base, BASE_COLOR), (row.sqt, SQT_COLOR)):
            if not runs:
                continue
            curve = seed_curve(runs, quantity)
            plotted = plotted or len(curve) > 0
            # base drawn wider, so it shows beside +SQT where they coincide (before t_switch)
            ax.plot(curve.index, curve["mean"], color=color, lw=2.4 if color == BASE_COLOR else 1.4)
            ax.fill_between(curve.index, curve["mean"] - curve["std"], curve["mean"] + curve["std"],
                            color=color, alpha=0.2, lw=0)  # fmt: skip
        last = max(int(run.steps[-1]) for run in row.base + row.sqt)
        switch = ""
        if row.sqt:
            t_switch = row.sqt[0].t_switch
            switch = f", t_switch {_short(t_switch)}" + ("" if t_switch <= last else " (after the end)")
            if 0 < t_switch <= last:
                ax.axvline(t_switch, color="0.35", ls="--", lw=1)
        if quantity == "q_bias":
            ax.axhline(0.0, color="0.6", lw=0.8)
        ax.set_title(f"{row.env}\nn = {len(row.base)} vs {len(row.sqt)} seeds{switch}", fontsize=10)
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
    handles = [Line2D([], [], color=BASE_COLOR, lw=1.5), Line2D([], [], color=SQT_COLOR, lw=1.5),
               Patch(color="0.5", alpha=0.3), Line2D([], [], color="0.35", ls="--", lw=1)]  # fmt: skip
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


def compute_aggregates(rows: list[Row], args: Args, warn: list[str]) -> list[Aggregate]:
    out = []
    for algorithm in dict.fromkeys(row.algorithm for row in rows):
        paired = []
        for row in rows:
            if row.algorithm != algorithm or not (row.base and row.sqt):
                continue
            scores = normalized_scores(row, args.final_window)
            if scores is None:
                warn.append(f"{algorithm} on {row.env}: base mean final score is 0, left out of aggregates.md")
            else:
                paired.append((row, scores))
        groups = {"online": [p for p in paired if not p[0].offline], "offline": [p for p in paired if p[0].offline]}
        if groups["online"] and groups["offline"]:
            groups["all"] = paired
        for group, members in groups.items():
            if not members:
                continue
            base = [scores[0] for _, scores in members]
            sqt = [scores[1] for _, scores in members]
            values = bootstrap_aggregates(base, sqt, args.bootstrap_reps, args.bootstrap_seed)
            if group == "all":
                # online and D4RL scores are normalized differently, so an IQM across both mixes two
                # scales; P(improvement) compares within each task and stays meaningful.
                values = {"p_improvement": values["p_improvement"]}
            out.append(Aggregate(algorithm, group, [row.env for row, _ in members],
                                 sum(map(len, base)), sum(map(len, sqt)), values))  # fmt: skip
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
        lines.append(
            f"| {a.algorithm} ({a.group}) | {len(a.tasks)}: {', '.join(a.tasks)} | {a.base_runs} / {a.sqt_runs} | "
            f"{_interval(v.get('iqm_base'))} | {_interval(v.get('iqm_sqt'))} | {_interval(v.get('iqm_ratio'))} | "
            f"{_interval(v['p_improvement'])} |"
        )
    window = final_score_definition(args.final_window)
    lines += [
        "",
        f"Point estimate [95% CI]. A run's final score is {window}, normalized per task: online (and offline "
        "rows without a D4RL score) by |the base algorithm's mean final score on that task|, so base averages "
        "1.0; offline D4RL rows by 100 (D4RL normalized score / 100: 1.0 = the expert). IQM: the interquartile "
        "mean (25% trimmed mean) over all runs of all tasks (rliable's `aggregate_iqm`). P(+SQT > base): for "
        "each task, the probability that a random +SQT run beats a random base run (ties count 1/2), averaged "
        "over tasks (rliable's `probability_of_improvement`); 0.5 = no difference. CIs: stratified bootstrap "
        f"({args.bootstrap_reps} resamples, seed {args.bootstrap_seed}; each task's runs resampled with "
        "replacement, base and +SQT independently), percentile intervals. With few seeds per task the "
        "intervals are wide and themselves uncertain: read them as a lower bound on the uncertainty.",
        "",
        "![aggregates](aggregates.png)",
        "",
    ]
    return "\n".join(lines)


def plot_aggregates(aggregates: list[Aggregate]) -> Figure:
    n = len(aggregates)
    fig = Figure(figsize=(2 * PANEL_W + 1.5, 0.55 * n + 1.9), dpi=DPI, layout="constrained")
    fig.suptitle("IQM of normalized final scores and P(+SQT > base), 95% stratified bootstrap CIs")
    iqm_ax, p_ax = fig.subplots(1, 2, sharey=True, width_ratios=[1.4, 1])
    y = np.arange(n)[::-1]
    has_iqm = np.array(["iqm_base" in a.values for a in aggregates])
    for offset, key, color in ((0.15, "iqm_base", BASE_COLOR), (-0.15, "iqm_sqt", SQT_COLOR)):
        point, low, high = np.array([a.values[key] for a in aggregates if key in a.values]).T
        iqm_ax.errorbar(point, y[has_iqm] + offset, xerr=[point - low, high - point], fmt="o", color=color, capsize=3)
    for row_y in y[~has_iqm]:
        iqm_ax.text(0.5, row_y, "(no IQM across mixed scales)", transform=iqm_ax.get_yaxis_transform(),
                    ha="center", va="center", color="0.4")  # fmt: skip
    point, low, high = np.array([a.values["p_improvement"] for a in aggregates]).T
    p_ax.errorbar(point, y, xerr=[point - low, high - point], fmt="s", color="0.2", capsize=3)
    p_ax.axvline(0.5, color="0.6", ls="--", lw=1)
    p_ax.set_xlim(0, 1)
    labels = [f"{a.algorithm} {a.group}\n({len(a.tasks)} task{'s' * (len(a.tasks) > 1)})" for a in aggregates]
    iqm_ax.set_yticks(y, labels)
    iqm_ax.set_ylim(-0.6, n - 0.4)
    iqm_ax.set_xlabel("IQM of normalized score\n(online: ÷ |base mean|; D4RL: score / 100)")
    p_ax.set_xlabel("P(+SQT > base)\n(0.5 = no difference)")
    for ax in (iqm_ax, p_ax):
        ax.grid(axis="x", alpha=0.3)
    handles = [Line2D([], [], color=BASE_COLOR, marker="o", ls=""), Line2D([], [], color=SQT_COLOR, marker="o", ls="")]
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
    runs = [load_run(run_dir) for run_dir in find_run_dirs(args.runs)]
    warn: list[str] = []
    rows = build_rows(runs, args.include_unfinished, warn)
    if not rows:
        raise ReportError(f"none of the {len(runs)} runs finished; --include-unfinished uses them as they are")
    short = [row for row in rows if any(len(run.score) < args.final_window for run in row.base + row.sqt)]
    for row in short:
        warn.append(f"{row.algorithm} on {row.env}: a run has fewer than {args.final_window} evaluations; "
                    "its final score averages those it has")  # fmt: skip
    aggregates = compute_aggregates(rows, args, warn)
    for line in warn:
        print(f"warning: {line}", file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"warnings": warn, "rows": rows, "figures": [], "aggregates": aggregates}
    summary["messages"] = write_tables(rows, args, out)
    for algorithm in dict.fromkeys(row.algorithm for row in rows):
        mine = [row for row in rows if row.algorithm == algorithm]
        for quantity, stem in (("score", "curves"), ("q_bias", "qbias")):
            summary["figures"].append(save(plot_rows(algorithm, mine, quantity), out / f"{stem}_{algorithm}.png"))
    if aggregates:
        (out / "aggregates.md").write_text(aggregates_markdown(aggregates, args))
        summary["figures"].append(save(plot_aggregates(aggregates), out / "aggregates.png"))
        summary["messages"].append(f"aggregates: {len(aggregates)} rows -> {out / 'aggregates.md'}")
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
