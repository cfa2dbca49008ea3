"""Run directories as Runs and Rows: what tools/report.py and tools/authors.py read, shared by both.

Reads only what the scripts write into a run directory (config.json, evaluations.csv) and never
imports a script or `common.py` (no torch needed). A run is "+SQT" when its resolved alpha is > 0
and SQT acted before its last evaluation; a cell is (algorithm, environment or dataset, base or
+SQT) and its runs are seeds of one experiment; a Row is one algorithm on one environment.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import scipy.stats

ALGORITHM_ORDER = ("TD3", "TD7", "MaxMin", "REDQ")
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
MAX_LISTED_WARNINGS = 10
MIN_SEEDS = 2  # a comparison or an interval needs a spread over seeds on each side: one seed has none


class ReportError(Exception):
    """Bad input: printed as one line on stderr, exit code 2, before anything is written."""


def plural(n: int, word: str) -> str:
    """`1 row`, `3 rows`: every count the report prints."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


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
    panel: str = ""  # a figure panel's name where not the row's (the authors' environments)
    # where a figure marks SQT's start and its words for it, where not at step t_switch (the authors' t_switch
    # counts updates); None: at t_switch
    sqt_start: tuple[float | None, str] | None = None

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
    stem = Path(Path(dataset or "data").name.lower()).stem
    match = DATASET_QUALITY.search(stem)
    quality = stem  # no quality: the file's name
    if match:
        # the rest of the name after its quality stays, less a -vN version: make_d4rl_dataset.py's
        # hopper_random-small is not D4RL's hopper_random-v2
        quality = match.group(1).replace("_", "-") + re.sub(r"-v\d+$", "", stem[match.end() :])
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
        later = (
            f" of {args['total_timesteps']:,}: not reached yet" if args["t_switch"] < args["total_timesteps"] else ""
        )
        return f"t_switch {args['t_switch']:,} >= its last evaluated step {last:,}{later}"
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
            if key == "alpha":  # the base runs' alpha is 0: a selection by alpha must keep them too
                how = (
                    "select with --where alpha=<value> --where alpha=0 (the base runs), or pass one alpha's runs apart"
                )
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


def in_use(run: Run, include_unfinished: bool) -> bool:
    """Whether build_rows reads a run at all: finished, or evaluated and --include-unfinished."""
    return run.finished or (include_unfinished and len(run.steps) > 0)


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
    used = [run for run in runs if in_use(run, include_unfinished)]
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
            base, sqt = row.base[0].settings, row.sqt[0].settings
            keys = sorted((set(base) | set(sqt)) - {"alpha"} - SQT_SCHEDULE)
            if differ := [f"{k} ({base.get(k)!r} vs {sqt.get(k)!r})" for k in keys if base.get(k) != sqt.get(k)]:
                warn.append(
                    f"{row.algorithm} on {row.env}: base and +SQT runs differ in {', '.join(differ)}; compare with care"
                )
    return sorted(rows.values(), key=sort_key)


def no_rows(runs: list[Run], include_unfinished: bool, found: str) -> str:
    """Why build_rows left no row, for the error: what it dropped, counted, each with the hint that fits;
    `found` counts the runs found (and those --where left out)."""
    dropped = [run for run in runs if not in_use(run, include_unfinished)]
    never = [run for run in runs if in_use(run, include_unfinished) and run.sqt and run.never_acted]
    # --include-unfinished fits only where it makes a row: an evaluated base run, or +SQT with SQT acting
    fits = not include_unfinished and any(len(run.steps) and not (run.sqt and run.never_acted) for run in dropped)
    if fits and not never:
        return f"no run has finished ({found}); --include-unfinished uses them as they are"
    parts = []
    if evaluated := [run for run in dropped if len(run.steps)]:
        uses = "it as it is" if len(evaluated) == 1 else "them as they are"
        hint = f" (--include-unfinished uses {uses})" if fits else ""
        parts.append(plural(len(evaluated), "unfinished run") + hint)
    if waiting := [run for run in dropped if not len(run.steps)]:
        parts.append(f"{plural(len(waiting), 'run')} with no evaluation yet")
    if never:
        its = "its" if len(never) == 1 else "their"
        # only a t_switch at or after the run's end is cured by a smaller one (not --alpha auto's alpha 0, nor an
        # unfinished run's t_switch still to come)
        switch = any(run.t_switch >= run.total_timesteps for run in never)
        rerun = "rerun with a --t-switch below --total-timesteps, or " if switch else ""
        parts.append(f"{plural(len(never), '+SQT run')} in which SQT never acted, not counted as +SQT "
                     f"({rerun}pass {its} base runs too)")  # fmt: skip
    return f"no run left to report ({found}): " + "; ".join(parts)


# ---------------------------------------------------------------------------------------------
# Scores over seeds
# ---------------------------------------------------------------------------------------------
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


def welch(base: np.ndarray, sqt: np.ndarray) -> dict[str, float] | str:
    """+SQT − base with Welch's 95% interval and two-sided p-value over seeds, or why there is none."""
    why = no_comparison(len(base), len(sqt))
    if why is not None:
        return why.replace("no comparison", "no interval")
    diff = float(np.mean(sqt) - np.mean(base))
    if np.std(base) == 0 and np.std(sqt) == 0:
        return "no spread over seeds: no interval"
    with warnings.catch_warnings():  # one side without spread: scipy warns of a precision loss its result lacks
        warnings.filterwarnings("ignore", "Precision loss occurred", RuntimeWarning)
        result = scipy.stats.ttest_ind(sqt, base, equal_var=False)
    interval = result.confidence_interval(0.95)
    return dict(diff=diff, low=float(interval.low), high=float(interval.high), p=float(result.pvalue),
                df=float(result.df))  # fmt: skip


def verdict(test: dict[str, float] | str) -> str:
    if isinstance(test, str):
        return test
    return "+SQT higher" if test["low"] > 0 else "+SQT lower" if test["high"] < 0 else "not resolved"
