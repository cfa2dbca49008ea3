"""The SQT authors' own runs (results/authors/data/) against the repository's one transcription of the
paper's Tables 1-4 (tools/paper_tables.csv), and tools/report.py --authors on them.

The rule the printed tables follow, checked here cell by cell from the raw runs with pandas alone:
each cell is the mean over the 5 seeds of every run's evaluation 200 (the authors' step 995,001;
their plot.py keeps `total_points = 200` evaluations), and its "±" the std over seeds (ddof=1)
divided by 5, the seed count (plot.py's table line), both to one decimal. Improv. is (SQT - base) /
|base| of the printed means, rounded or cut to the printed digits; three printed cells follow from
no such rounding (KNOWN_EXCEPTIONS).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from conftest import one_line_error

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))  # report.py, rundata.py and authors.py import each other by name
import authors  # noqa: E402
import report  # noqa: E402

DATA = ROOT / "results" / "authors" / "data" / "sqt_authors_runs.csv.gz"
PAPER_STEP_LABEL = 995_001  # the authors' label of evaluation 200: t + 1 after t = 995,000 steps
REPS = 100  # bootstrap resamples: enough to exercise the aggregates, fast

# The printed Improv. cells that no rounding of (SQT - base) / |base| of the printed means gives:
# typed or computed otherwise in the paper, kept as printed in the transcription.
KNOWN_EXCEPTIONS = {
    (1, "Walker2d (MuJoCo)"): "+0.6%: (5,446.0 - 5,421.5) / 5,421.5 = +0.45%",
    (1, "Ant (MuJoCo)"): "-11%: (5,703.4 - 6,353.9) / 6,353.9 = -10.24%",
    (4, "Swimmer (MuJoCo)"): "-15.7: (91.3 - 107.8) / 107.8 = -15.31%",
}


def paper_rows() -> pd.DataFrame:
    paper = report.load_paper()
    return paper[paper.environment != "Average"]


def authors_name(environment: str) -> str:
    """The paper's row as the authors' environment: Hopper (MuJoCo) -> Hopper-v2, Hopper (D4RL) -> hopper-medium-v2."""
    family, setting = environment.split(" (")
    return f"{family}-v2" if setting == "MuJoCo)" else f"{family.lower()}-medium-v2"


@pytest.fixture(scope="module")
def data() -> pd.DataFrame:
    return pd.read_csv(DATA)


@pytest.fixture(scope="module")
def authors_runs() -> list:
    return authors.load_authors(str(DATA))


def test_the_data_is_the_authors_440_runs(data: pd.DataFrame) -> None:
    assert len(data) == 91_640 and list(data.columns) == ["env", "algorithm", "seed", "step", "score"]
    runs = data.groupby(["env", "algorithm", "seed"]).size()
    assert len(runs) == 440 and set(data.seed) == {0, 1, 2, 3, 4}
    long = runs[runs != 201]  # Humanoid-v2 TD3: 4 of its 5 seeds ran to 5e6 steps
    assert long.to_dict() == {("Humanoid-v2", "TD3", s): 1001 for s in (0, 1, 2, 4)}
    assert sorted(data.step.unique()[:3]) == [1, 5001, 10001]


def test_every_transcribed_cell_is_the_rule_applied_to_the_authors_runs(data: pd.DataFrame) -> None:
    at = data[data.step == PAPER_STEP_LABEL].groupby(["env", "algorithm"]).score
    mean, std, n = at.mean(), at.std(ddof=1), at.count()
    not_reproduced = {}
    for p in paper_rows().itertuples():
        env = authors_name(p.environment)
        for algorithm, printed_mean, printed_pm in ((p.algorithm, p.base_mean, p.base_pm),
                                                    (f"{p.algorithm}+SQT", p.sqt_mean, p.sqt_pm)):  # fmt: skip
            key = (env, algorithm)
            assert n[key] == 5
            assert f"{mean[key]:.1f}" == f"{printed_mean:.1f}", key
            assert f"{std[key] / 5:.1f}" == f"{printed_pm:.1f}", key  # the printed "±" is std / n ...
            if std[key] / math.sqrt(5) >= 0.25:  # ... neither the standard error nor the std, where they print apart
                assert f"{std[key] / math.sqrt(5):.1f}" != f"{printed_pm:.1f}", key
        improv = 100 * (p.sqt_mean - p.base_mean) / abs(p.base_mean)
        digits = len(p.improv_printed.rstrip("%").split(".")[1]) if "." in p.improv_printed else 0
        printed = float(p.improv_printed.rstrip("%"))
        if printed not in (round(improv, digits), math.trunc(improv * 10**digits) / 10**digits):
            not_reproduced[(p.table, p.environment)] = improv
    assert set(not_reproduced) == set(KNOWN_EXCEPTIONS)
    for key, why in KNOWN_EXCEPTIONS.items():
        assert why.endswith(f"= {not_reproduced[key]:+.2f}%")


def test_each_last_row_is_the_mean_of_its_printed_improvs() -> None:
    paper = report.load_paper()
    for _, rows in paper.groupby("table"):
        cells = rows[rows.environment != "Average"].improv_printed.str.rstrip("%").astype(float)
        assert round(cells.mean(), 2) == rows[rows.environment == "Average"].improv_pct.item()


def test_the_transcription_carries_the_papers_alpha_and_t_switch() -> None:
    """Tables 5 and 6 as common.py resolves them for each row (the report cannot import common.py)."""
    sys.path.insert(0, str(ROOT))
    import common

    for p in paper_rows().itertuples():
        env_id = f"{p.environment.split(' (')[0]}-v5"
        assert common.paper_alpha(p.algorithm, env_id)[0] == p.alpha
        assert common.paper_t_switch(p.algorithm, env_id)[0] == p.t_switch
    for (algorithm, row), t_switch in authors.AUTHORS_NOT_IN_PAPER.items():
        assert common.paper_t_switch(algorithm, f"{row.split(' (')[0]}-v5")[0] == t_switch


def test_the_sweep_grid_is_the_transcription() -> None:
    spec = importlib.util.spec_from_file_location("sweep_for_authors", ROOT / "tools" / "sweep.py")
    sweep = importlib.util.module_from_spec(spec)
    sys.modules["sweep_for_authors"] = sweep
    spec.loader.exec_module(sweep)
    for p in paper_rows().itertuples():
        family, setting = p.environment.split(" (")
        script = p.algorithm.lower()
        if setting == "MuJoCo)":
            assert f"{family}-v5" in sweep.PAPER_ONLINE[script]
        else:
            assert family.lower() in sweep.PAPER_OFFLINE_ROWS[script] and sweep.PAPER_OFFLINE[family.lower()]
    counts = {s: len(e) + len(sweep.PAPER_OFFLINE_ROWS[s]) for s, e in sweep.PAPER_ONLINE.items()}
    assert counts == {"td3": 11, "td7": 11, "maxmin": 11, "redq": 10}


def test_load_authors(authors_runs: list) -> None:
    assert len(authors_runs) == 440
    hopper = [r for r in authors_runs if r.algorithm == "TD3" and r.env == "Hopper (MuJoCo)" and r.sqt]
    assert len(hopper) == 5 and hopper[0].t_switch == 500_000 and hopper[0].source_env == "Hopper-v2"
    assert hopper[0].steps[:2].tolist() == [0, 5000] and hopper[0].steps[-1] == 1_000_000
    humanoid = [r for r in authors_runs if r.algorithm == "TD3" and r.env == "Humanoid (MuJoCo)" and not r.sqt]
    assert {len(r.steps) for r in humanoid} == {201}  # cut at 1e6: the paper's steps
    offline = next(r for r in authors_runs if r.env == "HalfCheetah (D4RL)")
    assert offline.offline and offline.d4rl and offline.source_env == "halfcheetah-medium-v2"
    redq_ant = [r for r in authors_runs if r.algorithm == "REDQ" and r.env == "Ant (MuJoCo)"]
    assert len(redq_ant) == 10 and all(r.t_switch == 500_000 for r in redq_ant)


def test_the_reports_tables_follow_the_rule(authors_runs: list, data: pd.DataFrame) -> None:
    rows = report.build_rows([authors.at_step(r, authors.PAPER_EVAL_STEP) for r in authors_runs], False, [])
    records = authors.authors_table_records(rows, report.load_paper())
    cells = [r for r in records if r["environment"] != "Average"]
    assert len(cells) == 43 and all(r["base_reproduced"] and r["sqt_reproduced"] for r in cells)
    rules = {(r["table"], r["environment"]): r["improv_rule"] for r in cells}
    assert {key for key, rule in rules.items() if rule == "not reproduced"} == set(KNOWN_EXCEPTIONS)
    assert sorted(rules.values()).count("cut") == 10
    averages = [r for r in records if r["environment"] == "Average"]
    assert [r["improv_rule"] for r in averages] == ["mean of the printed cells"] * 4
    # each last row's Improv. of the runs' unrounded means: the mean over its table's rows, from the data by pandas
    at = data[data.step == PAPER_STEP_LABEL].groupby(["env", "algorithm"]).score.mean()
    for average in averages:
        rows_of = paper_rows()[paper_rows().table == average["table"]]
        improvs = []
        for p in rows_of.itertuples():
            base, sqt = (
                at[(authors_name(p.environment), p.algorithm)],
                at[(authors_name(p.environment), f"{p.algorithm}+SQT")],
            )
            improvs.append(100 * (sqt - base) / abs(base))
        assert average["improv_pct"] == pytest.approx(np.mean(improvs), rel=1e-9)
    text = authors.authors_tables_markdown(records)
    assert "86 of the 86 mean ± cells reproduce" in text and "30 are the rounded value, 10 the cut one" in text
    assert "Table 1 Ant (MuJoCo) (printed -11%, the rule gives -10.24)" in text
    hopper = "| Hopper (MuJoCo) | 3,376.5 ± 74.7 | 3,376.5 ± 74.7 ✓ | 2,885.4 ± 255.6 | 2,885.4 ± 255.6 ✓ | -15% |"
    assert hopper in text


def welch_by_hand(base: np.ndarray, sqt: np.ndarray) -> tuple[float, float, float, float]:
    """(difference, low, high, p): Welch's t with the Welch-Satterthwaite degrees of freedom."""
    vb, vs = base.var(ddof=1) / len(base), sqt.var(ddof=1) / len(sqt)
    se = math.sqrt(vb + vs)
    df = (vb + vs) ** 2 / (vb**2 / (len(base) - 1) + vs**2 / (len(sqt) - 1))
    diff = sqt.mean() - base.mean()
    half = scipy.stats.t.ppf(0.975, df) * se
    return diff, diff - half, diff + half, 2 * scipy.stats.t.sf(abs(diff) / se, df)


def test_comparisons_and_their_counts(authors_runs: list, data: pd.DataFrame) -> None:
    rows = report.build_rows([authors.at_step(r, authors.PAPER_EVAL_STEP) for r in authors_runs], False, [])
    records = authors.comparison_records(rows, "paper", 1)
    assert len(records) == 44 and [r["environment"] for r in records if not r["in_paper"]] == ["Ant (MuJoCo)"]
    at = data[(data.step == PAPER_STEP_LABEL) & (data.env == "walker2d-medium-v2")]
    base = at[at.algorithm == "MaxMin"].sort_values("seed").score.to_numpy()
    sqt = at[at.algorithm == "MaxMin+SQT"].sort_values("seed").score.to_numpy()
    r = next(r for r in records if r["algorithm"] == "MaxMin" and r["environment"] == "Walker2d (D4RL)")
    assert (r["diff"], r["low"], r["high"], r["p"]) == pytest.approx(welch_by_hand(base, sqt), rel=1e-9)
    assert r["verdict"] == "+SQT higher" and r["low"] > 0
    inside = [r for r in records if r["in_paper"]]
    assert authors.verdict_counts(inside) == "2 / 0 / 41"  # of 43: 2 above 0, none below, 41 hold 0
    assert r["base_printed_pm"] == pytest.approx(r["base_std"] / 5)


def test_aggregates_reuse_the_reports(authors_runs: list) -> None:
    """TD7 online at evaluation 200 by hand: each run's score over |its task's base mean|, the IQM the
    25% trimmed mean over all 35 runs of the 7 tasks."""
    rows = report.build_rows([authors.at_step(r, authors.PAPER_EVAL_STEP) for r in authors_runs], False, [])
    args = report.Args(runs=[], bootstrap_reps=REPS)
    aggregates = report.compute_aggregates([row for row in rows if authors.in_paper(row)], args, [])
    td7 = next(a for a in aggregates if a.algorithm == "TD7" and a.group == "online")
    online = [row for row in rows if row.algorithm == "TD7" and not row.offline]
    scaled = [np.array([run.score[-1] for run in row.sqt]) / abs(np.mean([run.score[-1] for run in row.base]))
              for row in online]  # fmt: skip
    assert td7.values["iqm_sqt"][0] == pytest.approx(scipy.stats.trim_mean(np.concatenate(scaled), 0.25), rel=1e-12)
    assert len(td7.tasks) == 7 and td7.task_seeds == [(5, 5)] * 7
    assert {a.algorithm for a in aggregates if a.small_normalizers} == {"REDQ"}  # Humanoid: mean 2,962, std 3,803


def test_authors_curves(authors_runs: list) -> None:
    rows = report.build_rows(authors_runs, False, [])
    redq = report.plot_rows("REDQ", [row for row in rows if row.algorithm == "REDQ"], "score")
    titles = [ax.get_title() for ax in redq.axes if ax.get_visible()]
    assert len(titles) == 11
    assert titles[2].splitlines() == ["Ant-v2 (MuJoCo) (not in the paper)", "base 5 seeds, +SQT 5 seeds",
                                      "t_switch 500k updates ≈ step 525k"]  # fmt: skip
    td7 = report.plot_rows("TD7", [row for row in rows if row.algorithm == "TD7"], "score")
    hopper = next(ax for ax in td7.axes if ax.get_title().startswith("Hopper-v2"))
    switch = [line for line in hopper.lines if line.get_linestyle() == ":"]
    assert [line.get_xdata()[0] for line in switch] == [75_000]  # 25k random steps + 100k updates / 2 per step
    offline = next(ax for ax in td7.axes if ax.get_title().startswith("hopper-medium-v2"))
    assert [line.get_xdata()[0] for line in offline.lines if line.get_linestyle() == ":"] == [100_000]


def test_repeated_runs_and_where_sqt_acted(authors_runs: list, data: pd.DataFrame) -> None:
    """Runs equal at every evaluation (checked here with pandas), and where each +SQT run departs from its
    base seed: MaxMin on Hopper-v2 equal through step 225,000 and different at 230,000 in all 5 seeds, so
    SQT acted from t_switch 199,001-205,000 updates, not the paper's 500,000."""
    groups = {frozenset(authors.run_name(run) for run in group) for group in authors.repeated_runs(authors_runs)}
    series = data[data.step <= 1_000_001].groupby(["env", "algorithm", "seed"]).score.apply(tuple)
    by_series: dict[tuple, list] = {}
    for (env, algorithm, seed), scores in series.items():
        base, _, plus = algorithm.partition("+")
        by_series.setdefault(scores, []).append(f"{env} {base}{'+SQT' if plus else ''} seed {seed}")
    assert groups == {frozenset(names) for names in by_series.values() if len(names) > 1}
    assert frozenset({"Hopper-v2 TD7 seed 0", "Hopper-v2 TD7 seed 3"}) in groups and len(groups) == 8
    rows = report.build_rows(authors_runs, False, [])
    departures = {(d["algorithm"], d["source_env"], d["seed"]): d for row in rows for d in authors.sqt_departure(row)}
    assert len(departures) == 220
    hopper = [departures[("MaxMin", "Hopper-v2", seed)] for seed in range(5)]
    assert {(d["last_equal"], d["first_different"], d["t_switch_low"], d["t_switch_high"], d["kind"]) for d in hopper} \
        == {(225_000, 230_000, 199_001, 205_000, "not as the paper")}  # fmt: skip
    ant = departures[("REDQ", "ant-medium-v2", 0)]  # offline: equal at 495,000, different at 500,000
    assert (ant["t_switch_low"], ant["t_switch_high"], ant["kind"]) == (495_001, 500_000, "as the paper")
    assert departures[("REDQ", "Humanoid-v2", 2)]["kind"] == "unchanged"
    assert departures[("TD7", "Hopper-v2", 0)]["kind"] == "no reading"  # differs from step 0
    text = authors.authors_checks_markdown(authors_runs, list(departures.values()))
    assert "- Ant-v2 TD3 seed 3 = Humanoid-v2 TD3 seed 3 (201 evaluations)" in text
    assert "Of the 220 +SQT runs: SQT acted where the paper's t_switch puts it: 83; SQT acted with another " \
        "t_switch than the paper's: 34; +SQT equal to base at every evaluation: 5; no reading: 98." in text  # fmt: skip


def test_t_switch_between_by_hand(authors_runs: list) -> None:
    """Offline t_switch in (last equal, first different]; online (one update a step after the first episode end at
    or after 25,000 steps, episodes of at most 1,000) in [last equal - 25,999, first different - 25,000]; their TD7,
    whose updates per step vary, gives none."""
    rows = {(row.algorithm, row.env): row for row in report.build_rows(authors_runs, False, [])}
    assert authors.t_switch_between(rows[("TD3", "Hopper (D4RL)")], 495_000, 500_000) == (495_001, 500_000)
    assert authors.t_switch_between(rows[("TD3", "Hopper (MuJoCo)")], 225_000, 230_000) == (199_001, 205_000)
    assert authors.t_switch_between(rows[("TD7", "Hopper (MuJoCo)")], 225_000, 230_000) == (None, None)
    assert authors.t_switch_between(rows[("TD7", "Hopper (D4RL)")], 495_000, 500_000) == (None, None)
    assert authors.t_switch_between(rows[("TD3", "Hopper (D4RL)")], None, 500_000) == (None, None)


def test_ours_beside_theirs_at_our_earliest_last_step(authors_runs: list) -> None:
    """Ours on Hopper (D4RL), base to step 505,000 and +SQT to 500,000: both compared at 500,000, the earlier, where
    their SQT (t_switch 500,000 updates from step 0) starts, so theirs has no comparison yet; at 505,000 it has."""
    theirs = {(row.algorithm, row.env): row for row in report.build_rows(authors_runs, False, [])}

    def ours(base_end: int, sqt_end: int) -> list:
        row = report.Row("TD3", "Hopper (D4RL)")
        for seed in (1, 2):
            for side, end in ((row.base, base_end), (row.sqt, sqt_end)):
                final = 50.0 + seed + 5 * (side is row.sqt)
                side.append(report.Run(Path(f"{end}/{seed}"), "TD3", side is row.sqt, row.env, True, True, seed, end,
                                       500_000, {}, np.array([0, end]), np.array([1.0, final]),
                                       np.full(2, np.nan)))  # fmt: skip
        return [row]

    (record,) = authors.ours_vs_theirs(ours(505_000, 500_000), theirs, 1)
    assert (record["step"], record["their_step"]) == (500_000, 500_000)
    assert record["theirs_verdict"] == "their SQT starts at step 500,000: no comparison yet"
    (record,) = authors.ours_vs_theirs(ours(505_000, 505_000), theirs, 1)
    assert (record["step"], record["their_step"]) == (505_000, 505_000)
    assert record["theirs_verdict"] in ("+SQT higher", "+SQT lower", "not resolved")
    assert (record["ours_base_mean"], record["ours_sqt_mean"]) == (51.5, 56.5)


@pytest.mark.slow
def test_authors_report_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    summary = report.report(report.tyro.cli(report.Args, args=["--authors", "--out", str(out),
                                                                "--bootstrap-reps", str(REPS)]))  # fmt: skip
    names = sorted(p.name for p in out.iterdir())
    assert names == ["authors_aggregates_final.png", "authors_aggregates_paper.png", "authors_checks.csv",
                     "authors_checks.md", "authors_comparisons.csv",
                     "authors_comparisons.md", "authors_curves_MaxMin.png", "authors_curves_REDQ.png",
                     "authors_curves_TD3.png", "authors_curves_TD7.png", "authors_tables.csv",
                     "authors_tables.md"]  # fmt: skip
    with open(out / "authors_comparisons.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 88 and {r["statistic"] for r in rows} == {"paper", "final"}
    text = (out / "authors_comparisons.md").read_text()
    assert "| all four (the paper's tables) | 43 | 2 / 0 / 41 |" in text
    flips = "12 of the 43 differences +SQT − base change sign between the two: TD3 on Walker2d (MuJoCo) +0.5% → -0.5%;"
    assert flips in text
    assert len(summary["figures"]) == 6 and capsys.readouterr().out.startswith("the paper's Tables 1-4 from 440 runs")


def write_run(root: Path, name: str, scores: list[float], steps: list[int], *, seed: int, alpha: float,
              env_id: str = "Hopper-v5", offline: bool = False, t_switch: int = 6000) -> None:  # fmt: skip
    run = root / name
    run.mkdir(parents=True)
    args = {"seed": seed, "env_id": env_id, "total_timesteps": steps[-1], "alpha": alpha, "t_switch": t_switch,
            "offline": offline, "learning_starts": 1000,
            "dataset": "/d/hopper_medium-v2.hdf5" if offline else None}  # fmt: skip
    algorithm = "TD3" + ("+BC" if offline else "") + ("+SQT" if alpha else "")
    (run / "config.json").write_text(json.dumps({"algorithm": algorithm, "script": "td3_sqt.py", "args": args}))
    lines = ["step,return_mean,return_std,normalized_score,q_estimate,mc_return,wall_time_s"]
    lines += [f"{step},{30 * s if offline else s},0,{s if offline else ''},1,1,1"
              for step, s in zip(steps, scores, strict=True)]  # fmt: skip
    (run / "evaluations.csv").write_text("\n".join(lines) + "\n")


def test_ours_beside_theirs(tmp_path: Path, data: pd.DataFrame) -> None:
    """Our runs to step 12,000 against theirs at their last evaluation at or before it: step 10,000 (their
    label 10,001). Their +SQT has not acted by then (TD3 Hopper: ≈ step 525,000): no comparison of theirs."""
    runs = tmp_path / "runs"
    steps = [0, 5000, 10000, 12000]
    for seed in (1, 2):
        write_run(runs, f"base/{seed}", [10, 20, 30, 40 + seed], steps, seed=seed, alpha=0)
        write_run(runs, f"sqt/{seed}", [10, 20, 30, 50 + 2 * seed], steps, seed=seed, alpha=0.01)
        write_run(runs, f"d4rl/base/{seed}", [1, 2, 3, 4 + seed], steps, seed=seed, alpha=0, offline=True)
        write_run(runs, f"d4rl/sqt/{seed}", [1, 2, 3, 5 + seed], steps, seed=seed, alpha=1.0, offline=True)
        write_run(runs, f"pendulum/base/{seed}", [1, 2, 3, 4], steps, seed=seed, alpha=0, env_id="Pendulum-v1")
    out = tmp_path / "out"
    summary = report.report(report.tyro.cli(report.Args, args=[str(runs), "--authors", "--out", str(out),
                                                                "--bootstrap-reps", str(REPS)]))  # fmt: skip
    records = {r["environment"]: r for r in summary["authors_vs_ours"]}
    assert set(records) == {"Hopper (MuJoCo)", "Hopper (D4RL)"}
    for env, name, starts in (("Hopper (MuJoCo)", "Hopper-v2", "≈ step 525,000"),
                              ("Hopper (D4RL)", "hopper-medium-v2", "at step 500,000")):  # fmt: skip
        theirs = data[(data.env == name) & (data.step == 10_001)]
        r = records[env]
        assert (r["step"], r["their_step"], r["their_env"]) == (12_000, 10_000, name)
        for side, algorithm in (("base", "TD3"), ("sqt", "TD3+SQT")):
            scores = theirs[theirs.algorithm == algorithm].score
            assert r[f"theirs_{side}_mean"] == pytest.approx(scores.mean(), rel=1e-12)
            assert r[f"theirs_{side}_std"] == pytest.approx(scores.std(ddof=1), rel=1e-12)
        assert r["theirs_verdict"] == f"their SQT starts {starts}: no comparison yet"
    hopper = records["Hopper (MuJoCo)"]
    assert (hopper["ours_base_mean"], hopper["ours_sqt_mean"], hopper["ours_diff"]) == (41.5, 53.0, 11.5)
    assert hopper["ours_low"] > 0 and hopper["ours_verdict"] == "+SQT higher"  # 52, 54 against 41, 42
    text = (out / "authors_vs_ours.md").read_text()
    assert "| TD3 | Hopper (MuJoCo): Hopper-v5 / Hopper-v2 | 12,000 / 10,000 | 41.5 ± 0.7 (n=2) |" in text
    assert "The authors have no runs of: TD3 on Pendulum (online)." in text
    assert "learn after 25,000 random steps online (ours after 1,000: learning_starts in config.json)" in text
    theirs = report.build_rows(authors.load_authors(str(DATA)), False, [])
    fig = report.plot_rows("TD3", summary["rows"], "score", {row.env: row for row in theirs if row.algorithm == "TD3"})
    ax = next(ax for ax in fig.axes if ax.get_title().startswith("Hopper (MuJoCo)"))
    faint = [line for line in ax.lines if line.get_alpha() == report.AUTHORS_STYLE["base"]["alpha"]]
    assert len(faint) == 2 and all(max(line.get_xdata()) <= 12_000 for line in faint)
    assert [text.get_text() for text in fig.legends[0].get_texts()][:4] == [
        "TD3 (ours)", "TD3+SQT (ours)", "authors' TD3", "authors' TD3+SQT"]  # fmt: skip
    assert "their MuJoCo v2 and D4RL medium-v2 against our Gymnasium v5" in fig._suptitle.get_text().replace("\n", " ")


def test_authors_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    def error(argv: list[str]) -> str:
        return one_line_error(report.main, argv, capsys)

    assert "--authors-data /nowhere.csv does not exist" in error(["--authors", "--authors-data", "/nowhere.csv"])
    (tmp_path / "bad.csv").write_text("env,algorithm,seed,step\nHopper-v2,TD3,0,1\n")
    assert "missing column(s) score" in error(["--authors", "--authors-data", str(tmp_path / "bad.csv")])
    (tmp_path / "odd.csv").write_text("env,algorithm,seed,step,score\nHopper-v2,SAC,0,1,5.0\n")
    assert "SAC on Hopper-v2 is not a run of the paper's tables" in error(
        ["--authors", "--authors-data", str(tmp_path / "odd.csv")])  # fmt: skip
    assert "--where needs RUNS (they select your runs or add to their tables)" in error(
        ["--authors", "--where", "seed=1"]
    )
    assert "--where, --paper need RUNS" in error(["--authors", "--where", "seed=1", "--paper"])
    assert "or --authors for the SQT authors' own runs" in error([])
    assert "unknown flag --pape (did you mean --paper?)" in error(["--authors", "--pape"])  # tyro's box before
    assert not (tmp_path / "report").exists()
