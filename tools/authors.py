"""The SQT authors' own runs (--authors): the paper's Tables 1-4 re-derived from them, analysed, and beside ours.

    python tools/report.py --authors --out results/authors      # their runs analysed (authors_*.md, .csv, .png)
    python tools/report.py runs/ --authors --out my_report      # ... their curves under yours, their scores beside

tools/report.py's command calls this module; it reads the runs with rundata.py and writes with
report.py's tables, figures and aggregates. The runs: results/authors/data/README.md.
"""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from report import (
    Args,
    _interval,
    _short,
    _value,
    compute_aggregates,
    plot_aggregates,
    plot_rows,
    save,
    sqt_start,
)
from rundata import (
    OFFLINE_ORDER,
    STD_DDOF,
    ReportError,
    Row,
    Run,
    build_rows,
    env_family,
    improvement,
    load_paper,
    plural,
    verdict,
    welch,
)

AUTHORS_COLUMNS = ("env", "algorithm", "seed", "step", "score")
# Their step counter is t + 1 at the evaluation made after t steps (main.py:89-92); the report's x-axis
# counts the steps done, so their step s is s - 1 here: the paper's evaluation 200 (plot.py:93 keeps the
# first total_points = 200 evaluations) is their step 995,001, after 995,000 steps.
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
        t_switch = switch[(base, row)]
        if offline:  # one update per gradient step, from the first
            starts = (t_switch, f"t_switch {_short(t_switch)} updates")
        else:
            step = AUTHORS_LEARNING_STARTS + t_switch / AUTHORS_UPDATES_PER_STEP.get(base, 1)
            starts = (step, f"t_switch {_short(t_switch)} updates ≈ step {_short(step)}")
        missing = " (not in the paper)" if (base, row) in AUTHORS_NOT_IN_PAPER else ""
        runs.append(Run(path=Path(f"{source.name}:{env}/{algorithm}/seed {seed}"), algorithm=base, sqt=bool(rest),
                        env=row, offline=offline, d4rl=offline, seed=int(seed), total_timesteps=int(steps[-1]),
                        t_switch=t_switch, settings={}, steps=steps,
                        score=group["score"].to_numpy(float), q_bias=np.full(len(steps), np.nan), authors=True,
                        source_env=env, panel=f"{env} ({'D4RL' if offline else 'MuJoCo'}){missing}",
                        sqt_start=starts if rest else None))  # fmt: skip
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


def their_rows(path: str) -> dict[tuple[str, str], Row]:
    """The authors' rows by (algorithm, row name), to put beside a report's rows (RUNS --authors)."""
    return {(row.algorithm, row.env): row for row in build_rows(load_authors(path), False, [])}


def write_ours_vs_theirs(rows: list[Row], theirs: dict[tuple[str, str], Row], window: int, out: Path,
                         summary: dict[str, Any]) -> str:  # fmt: skip
    """authors_vs_ours.md and .csv of a report with --authors; returns the report's line about them."""
    records = ours_vs_theirs(rows, theirs, window)
    missing = [f"{row.algorithm} on {row.env}" for row in rows if (row.algorithm, row.env) not in theirs]
    (out / "authors_vs_ours.md").write_text(ours_vs_theirs_markdown(records, missing, window))
    pd.DataFrame.from_records(records).to_csv(out / "authors_vs_ours.csv", index=False)
    summary["authors_vs_ours"] = records
    return f"ours beside the authors' runs: {plural(len(records), 'row')} -> {out / 'authors_vs_ours.md'}, .csv"
