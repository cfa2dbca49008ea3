"""Run directories -> the paper's Tables 1-4 and Figures 1-7 for *your* runs, with robust aggregates.

    python tools/report.py runs/ --out my_report/                # every run found below runs/
    python tools/report.py sweep_out/ --out my_report/ --paper   # the published numbers beside yours
    python tools/report.py runs/ --final-window 5                # final score = mean of the last 5 evaluations
    python tools/report.py runs/ --where eval_episodes=10        # only the runs whose config.json says so
    python tools/report.py --authors --out authors/              # the SQT authors' own runs, analysed
    python tools/report.py runs/ --authors                       # ... and beside yours

Reads run directories through rundata.py (config.json, evaluations.csv; no torch needed) and writes
into --out: tables.md, tables.csv, curves_<algorithm>.png, qbias_<algorithm>.png, aggregates.md,
aggregates.png; with --authors, authors.py's authors_*.md/csv/png. docs/report.md explains each
output and its statistics.
"""

from __future__ import annotations

import math
import sys
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import cli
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
from rundata import (
    MIN_SEEDS,
    STD_DDOF,
    ReportError,
    Row,
    Run,
    build_rows,
    find_run_dirs,
    improvement,
    load_paper,
    load_run,
    no_comparison,
    no_rows,
    plural,
    read_config,
    select_runs,
    summarize,
    verdict,
    welch,
)

PAPER_TABLE_NUMBER = {"TD3": 1, "TD7": 2, "MaxMin": 3, "REDQ": 4}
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
SMALL_MARK = "†"  # aggregates.md's mark of a task whose normalizer is small against its scores' spread
TITLE_SIZE, MIN_TITLE_SIZE = 10.0, 6.5  # a panel title wider than its panel shrinks down to MIN_TITLE_SIZE

# The SQT authors' runs (results/authors/data/README.md): their GitHub repository's SQTResults.zip as one table.
AUTHORS_DATA = Path(__file__).resolve().parents[1] / "results" / "authors" / "data" / "sqt_authors_runs.csv.gz"


@dataclass
class Args:
    runs: Annotated[
        list[str],
        tyro.conf.Positional,
        tyro.conf.arg(metavar="RUNS...", help_behavior_hint="(required unless --authors)"),
    ] = field(default_factory=list)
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
# Tables
# ---------------------------------------------------------------------------------------------
def final_score_definition(window: int) -> str:
    return "its last evaluation" if window == 1 else f"the mean of its last {window} evaluations"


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
            # markdown only (tables.csv keeps its columns): a gap counts where Welch's 95% interval excludes 0
            scores = [np.array([run.final_score(window) for run in side]) for side in (row.base, row.sqt)]
            record["welch"] = verdict(welch(*scores)) if why_not is None else why_not
            # markdown only too: --include-unfinished's runs, each at the step it was scored at
            record["unfinished"] = {side: [int(run.steps[-1]) for run in runs if not run.finished]
                                    for side, runs in (("base", row.base), ("sqt", row.sqt))}  # fmt: skip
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
            # the paper's Average over the rows ours averages, so that the two compare
            shown = [r["paper_improv_pct"] for r in records[-len(mine) :] if not math.isnan(r["paper_improv_pct"])
                     and not math.isnan(r["improv_pct"])]  # fmt: skip
            average["paper_improv_pct"] = float(np.mean(shown)) if shown else math.nan
        records.append(average)
    return records


def _value(mean: float, std: float, n: int, bold: bool, never_acted: int = 0, unfinished: Sequence[int] = ()) -> str:
    if n == 0:
        return f"— (SQT never acted in {plural(never_acted, 'run')})" if never_acted else "—"
    text = f"**{mean:,.1f}**" if bold else f"{mean:,.1f}"
    steps = f"; {len(unfinished)} unfinished, scored at step {', '.join(f'{s:,}' for s in unfinished)}"
    return f"{text} ± {'—' if math.isnan(std) else f'{std:,.1f}'} (n={n}{steps if unfinished else ''})"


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
            average = _percent(r["improv_pct"], False, 2)  # a mean of Improv. cells has no interval: no bold
            if not r["rows_averaged"]:  # each compared row's base mean is 0 (no Improv.), or no row is compared
                compared = any(not x["no_comparison"] for x in records if x["environment"] != "Average")
                average = "— (each row's base mean is 0)" if compared else f"— (no row with {MIN_SEEDS} seeds a side)"
            cells = [f"Average ({plural(r['rows_averaged'], 'row')})", "", "", average]
            if paper is not None:
                cells += ["", "", _percent(r["paper_improv_pct"], False, 2)]
        else:
            resolved = r["welch"] in ("+SQT higher", "+SQT lower")
            improv = _percent(r["improv_pct"], resolved and r["improv_pct"] > 0)
            if not resolved:
                improv += " (n.s.)" if r["welch"] == "not resolved" else f" ({r['welch']})"
            if math.isnan(r["improv_pct"]) and not r["no_comparison"]:  # no Improv. of a base mean of 0
                improv = "— (base mean 0)"
            improv = f"— ({r['no_comparison']})" if r["no_comparison"] else improv
            better = r["better"] if resolved else ""
            cells = [r["environment"],
                     _value(r["base_mean"], r["base_std"], r["base_n"], better == "base", 0, r["unfinished"]["base"]),
                     _value(r["sqt_mean"], r["sqt_std"], r["sqt_n"], better == "sqt", r["sqt_never_acted"],
                            r["unfinished"]["sqt"]),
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
        "Improv. = (SQT − base) / |base|. Bold: the better mean and a positive Improv., only where Welch's 95% "
        "interval of +SQT − base over seeds excludes 0; (n.s.): it holds 0, so the gap is not told apart from "
        "seed noise" + (f"; each side needs at least {MIN_SEEDS} seeds" if any(r.get("no_comparison") for r in records)
                        else "")
        + ". Last row: the mean of the rows' Improv., as the paper averages (no interval, no bold)."
    )  # fmt: skip
    never = [(r["environment"], r["sqt_never_acted"]) for r in records if r.get("sqt_never_acted")]
    if never:
        caption += (" Not counted as +SQT: " + ", ".join(f"{plural(n, 'run')} on {env}" for env, n in never)
                    + " in which SQT never acted before the last evaluation (its t_switch at or after it, or alpha 0 "
                    "throughout; the warnings name each run).")  # fmt: skip
    if args.include_unfinished:
        caption += (
            " Includes unfinished runs (--include-unfinished): their last evaluations so far, each cell "
            "saying at which step, so a row may compare scores of different steps."
        )
    number = PAPER_TABLE_NUMBER.get(algorithm)
    if paper is not None:
        published = paper[(paper.algorithm == algorithm) & (paper.environment == "Average")]
        if number is not None and len(published):
            caption += (
                f" Paper columns: the paper's Table {number} (5 seeds, 1e6 steps) as printed; its ± is the authors' "
                "std over seeds divided by 5 (their plot.py), not a std: times 5 it compares with the std here. "
                "Their algorithms are variants of one TD7-based agent (docs/fidelity.md), not this project's: "
                "the same tasks, not the same experiment. "
                f"Its Average is over the rows ours averages, its own over all its rows is "
                f"{published.iloc[0]['improv_printed']}."
            )
        else:
            caption += f" The paper has no table for {algorithm}."
    heading = f"## {algorithm} (the paper's Table {number})" if number else f"## {algorithm}"
    return f"{heading}\n\n" + "\n".join(lines) + f"\n\n{caption}\n"


def write_tables(rows: list[Row], args: Args, out: Path, left_out: Sequence[str] = ()) -> list[str]:
    paper = load_paper() if args.paper else None
    records = table_records(rows, args.final_window, paper)
    sections, messages = [], []
    for algorithm in dict.fromkeys(r["algorithm"] for r in records):
        mine = [r for r in records if r["algorithm"] == algorithm]
        sections.append(table_markdown(algorithm, mine, args, paper))
        runs = sum(len(row.base) + len(row.sqt) for row in rows if row.algorithm == algorithm)
        messages.append(f"table {algorithm}: {plural(len(mine) - 1, 'row')}, {plural(runs, 'run')} -> "
                        f"{out / 'tables.md'}, tables.csv")  # fmt: skip
    listed = "".join(f"- {line}\n" for line in left_out)
    listed = f"\nLeft out of the tables (also warned):\n\n{listed}" if listed else ""
    (out / "tables.md").write_text("# Results\n\n" + "\n".join(sections) + listed)
    frame = pd.DataFrame.from_records(records).drop(columns=["welch", "unfinished"])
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
    """Where a panel marks SQT's start on its x-axis (None: no line) and the title's words for it:
    t_switch, unless the runs say otherwise (the authors' t_switch counts updates: authors.py)."""
    if not row.sqt:
        return None, ""
    run = row.sqt[0]
    if run.sqt_start is not None:
        return run.sqt_start
    return (run.t_switch if run.t_switch > 0 else None), f"t_switch {_short(run.t_switch)}"


def panel_name(row: Row) -> str:
    """A panel's first title line: the row, or the name its runs give (the authors' environments)."""
    return (row.base + row.sqt)[0].panel or row.env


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
# Aggregates (rliable's estimators): IQM of normalized scores and P(+SQT > base), stratified bootstrap CIs
# ---------------------------------------------------------------------------------------------
def normalized_scores(row: Row, window: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A row's final scores normalized: D4RL rows by 100 (the D4RL scale: expert = 1), others by
    the base algorithm's mean final score m there (base = 1 on average); where m < 0 (returns below 0
    early in training), x / m would put a lower score higher, so (x - m) / |m| + 1. None if m = 0."""
    base = np.array([run.final_score(window) for run in row.base])
    sqt = np.array([run.final_score(window) for run in row.sqt])
    if row.d4rl:
        return base / 100.0, sqt / 100.0
    mean = float(np.mean(base))
    if mean == 0:
        return None
    if mean > 0:
        return base / mean, sqt / mean
    return (base - mean) / -mean + 1.0, (sqt - mean) / -mean + 1.0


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
    # The IQM over all runs of all tasks at once: the 25% trimmed mean (rliable's aggregate_iqm).
    return float(scipy.stats.trim_mean(np.concatenate(tasks), 0.25))


def _p_improvement(sqt: list[np.ndarray], base: list[np.ndarray]) -> float:
    # P(X > Y) per task, ties 1/2 (Mann-Whitney U / (n_x n_y), rliable's probability_of_improvement), mean over tasks.
    per_task = [np.mean((x[:, None] > y[None, :]) + 0.5 * (x[:, None] == y[None, :]))
                for x, y in zip(sqt, base, strict=True)]  # fmt: skip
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
        "rows without a D4RL score) by the base algorithm's mean final score m on that task, so base averages "
        "1.0 (where m < 0, as (x - m) / |m| + 1, so that a higher score stays higher); offline D4RL rows by 100 "
        "(D4RL normalized score / 100: 1.0 = the expert). IQM: the interquartile "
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
        drawn_iqm = "iqm_base" in a.values
        if drawn_iqm:
            for y, key, side in ((0.15, "iqm_base", "base"), (-0.15, "iqm_sqt", "sqt")):
                point, low, high = a.values[key]
                style = CURVE_STYLE[side]
                iqm_ax.errorbar([point], [y], xerr=[[point - low], [high - point]], fmt=style["marker"],
                                color=style["color"], mfc=style.get("mfc"), capsize=3)  # fmt: skip
            iqm_ax.set_xlim(*iqm_limits(a.values))
        else:  # no IQM across online and D4RL scales: no IQM panel, the row's label beside its P
            iqm_ax.set_visible(False)
            label += "\nP only (mixed scales)"
        (iqm_ax if drawn_iqm else p_ax).set_yticks([0], [label])
        point, low, high = a.values["p_improvement"]
        p_ax.errorbar(
            [point], [0], xerr=[[point - low], [high - point]], fmt="D", color="0.2", capsize=3, clip_on=False
        )  # P = 1.0 (or 0) sits on the frame: draw it whole
        p_ax.axvline(0.5, color="0.6", ls="--", lw=1)
        p_ax.set_xlim(0, 1)
        if drawn_iqm:
            p_ax.set_yticks([])
        for ax in (iqm_ax, p_ax):
            ax.set_ylim(-0.5, 0.5)
            ax.grid(axis="x", alpha=0.3)
    shown = [ax for ax in axes[:, 0] if ax.get_visible()]  # the last row may be P only
    if shown:
        shown[-1].set_xlabel("IQM of normalized score\n(online: ÷ |base mean|; D4RL: score / 100)")
    axes[-1, 1].set_xlabel("P(+SQT > base)\n(0.5 = no difference)")
    handles = [Line2D([], [], color=CURVE_STYLE[side]["color"], marker=CURVE_STYLE[side]["marker"],
                      mfc=CURVE_STYLE[side].get("mfc"), ls="") for side in ("base", "sqt")]  # fmt: skip
    if any("iqm_base" in a.values for a in aggregates):  # the legend names the IQM markers only where drawn
        fig.legend(handles, ["base", "+SQT"], loc="outside lower center", ncols=2, frameon=False)
    return fig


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
            need = "needs" if len(given) == 1 else "need"
            raise ReportError(f"{', '.join(given)} {need} RUNS (they select your runs or add to their tables); "
                              "--authors alone always shows the paper's numbers beside the authors' runs")  # fmt: skip
    if args.final_window < 1:
        raise ReportError(f"--final-window must be >= 1, got {args.final_window}")
    if args.bootstrap_reps < 1:
        raise ReportError(f"--bootstrap-reps must be >= 1, got {args.bootstrap_reps}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ReportError(f"--out {args.out} is a file, not a directory")
    return out


def print_warnings(warn: list[str]) -> None:
    for line in warn:
        print(f"warning: {line}", file=sys.stderr)


def report(args: Args) -> dict[str, Any]:
    """Everything the command does; returns what it wrote (tests read this) and its warnings."""
    out = check_args(args)
    if not args.runs:
        import authors  # here, not above: authors.py builds on this module's readers and writers

        return authors.authors_report(args, out)
    configs = {run_dir: read_config(run_dir / "config.json") for run_dir in find_run_dirs(args.runs)}
    found = f"{plural(len(configs), 'run')} found"
    selection = []
    if args.where:
        selected = select_runs(configs, args.where)
        selection.append(f"--where {' '.join(args.where)}: kept {len(selected)} of {plural(len(configs), 'run')}")
        if len(selected) < len(configs):
            found += f", {len(configs) - len(selected)} left out by --where {' '.join(args.where)}"
        configs = selected
    runs = [load_run(run_dir, config) for run_dir, config in configs.items()]
    warn: list[str] = []
    rows = build_rows(runs, args.include_unfinished, warn)
    if not rows:  # the warnings name each run left out: they come first, the error counts them
        print_warnings(warn)
        raise ReportError(no_rows(runs, args.include_unfinished, found))
    short = [row for row in rows if any(len(run.score) < args.final_window for run in row.base + row.sqt)]
    for row in short:
        warn.append(f"{row.algorithm} on {row.env}: a run has fewer than {args.final_window} evaluations; "
                    "its final score averages those it has")  # fmt: skip
    aggregates = compute_aggregates(rows, args, warn)
    theirs = None
    if args.authors:
        import authors

        theirs = authors.their_rows(args.authors_data)
    left_out = aggregate_left_out(rows)
    warn += [f"{line}: left out of aggregates.md" for line in left_out]
    print_warnings(warn)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"warnings": warn, "rows": rows, "figures": [], "aggregates": aggregates}
    not_used = [
        line for line in warn if line.endswith("; left out") or line.startswith("... and ") and "unfinished" in line
    ]
    summary["messages"] = selection + write_tables(rows, args, out, not_used)
    for algorithm in dict.fromkeys(row.algorithm for row in rows):
        mine = [row for row in rows if row.algorithm == algorithm]
        overlay = {env: row for (alg, env), row in theirs.items() if alg == algorithm} if theirs else None
        for quantity, stem in (("score", "curves"), ("q_bias", "qbias")):
            figure = plot_rows(algorithm, mine, quantity, overlay)
            summary["figures"].append(save(figure, out / f"{stem}_{algorithm}.png"))
    if theirs is not None:
        summary["messages"].append(authors.write_ours_vs_theirs(rows, theirs, args.final_window, out, summary))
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
    try:
        if bad := cli.bad_number(Args, sys.argv[1:] if argv is None else argv):  # one line, not tyro's box
            raise ReportError(bad)
        args, unknown = tyro.cli(Args, args=argv, return_unknown_args=True)
        if unknown:
            raise ReportError(cli.unknown_flag(unknown[0], Args))
        report(args)
    except ReportError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    sys.modules.setdefault("report", sys.modules[__name__])  # authors.py's `import report` is this run, not a copy
    main()
