"""tools/report.py on run directories the tests write themselves, with every number computed by hand.

The grid: TD3 on Hopper-v5 (base finals 100, 110, 120; +SQT 130, 140, 150), TD3 on HalfCheetah-v5
(base 200, 240; +SQT 180, 200) and TD3+BC on a D4RL Hopper file (normalized base 50, 60; +SQT 55, 65).
Each run evaluates at steps 1000, 2000, 3000 with scores final - 40, final - 20, final, so the
last 2 evaluations average to final - 10.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
from conftest import one_line_error
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))  # report.py, rundata.py and authors.py import each other by name
import report  # noqa: E402
import rundata  # noqa: E402

STEPS = [1000, 2000, 3000]
REPS = 200  # bootstrap resamples: enough to exercise the code, fast in CI


def write_run(root: Path, name: str, final: float, *, seed: int, alpha: float = 0.0, env_id: str = "Hopper-v5",
              offline: bool = False, steps: list[int] = STEPS, total: int | None = None,
              q: list[str] | None = None, mc: list[str] | None = None, bias_states: bool = False,
              base_algorithm: str = "TD3", scored: bool | None = None, **settings: object) -> Path:  # fmt: skip
    """A run directory as the scripts write it; scores final - 40, final - 20, final (last 3). Offline runs
    have a D4RL normalized score unless `scored` is False (a dataset without D4RL's reference scores)."""
    run = root / name
    run.mkdir(parents=True)
    args = {
        "exp_name": "td3_sqt", "seed": seed, "torch_threads": 1, "cuda": True, "run_dir": str(run),
        "env_id": env_id, "total_timesteps": steps[-1] if total is None else total, "learning_rate": 3e-4,
        "alpha": alpha, "t_switch": 2000, "alpha_ramp_steps": 0, "offline": offline,
        "dataset": "/data/hopper_medium-v2.hdf5" if offline else None, "eval_freq": 1000, "eval_episodes": 10,
    } | settings  # fmt: skip
    algorithm = base_algorithm + ("+BC" if offline else "") + ("+SQT" if alpha > 0 else "")
    config = {"algorithm": algorithm, "script": "td3_sqt.py", "args": args, "sources": {}, "env_kwargs": {},
              "dataset": None, "device": "cpu", "versions": {}}  # fmt: skip
    (run / "config.json").write_text(json.dumps(config))
    scores = [final - 20 * (len(steps) - 1 - i) for i in range(len(steps))]
    header = ["step", "return_mean", "return_std", "normalized_score", "q_estimate", "mc_return", "wall_time_s"]
    with open(run / "evaluations.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header + (["bias_states"] if bias_states else []))
        for i, (step, score) in enumerate(zip(steps, scores, strict=True)):
            ret, norm = (30 * score, f"{score:.4f}" if scored is not False else "") if offline else (score, "")
            q_i = q[i] if q else f"{score + 5:.4f}"
            mc_i = mc[i] if mc else f"{score:.4f}"
            row = [step, f"{ret:.4f}", "0.0", norm, q_i, mc_i, "1.0"]
            writer.writerow(row + ([0 if q_i == "" else 100] if bias_states else []))
    return run


@pytest.fixture
def grid(tmp_path: Path) -> Path:
    runs = tmp_path / "runs"
    for seed, (base, sqt) in enumerate([(100, 130), (110, 140), (120, 150)], start=1):
        write_run(runs, f"hopper/base/{seed}", base, seed=seed)
        write_run(runs, f"hopper/sqt/{seed}", sqt, seed=seed, alpha=0.01)
    for seed, (base, sqt) in enumerate([(200, 180), (240, 200)], start=1):
        write_run(runs, f"cheetah/base/{seed}", base, seed=seed, env_id="HalfCheetah-v5")
        write_run(runs, f"cheetah/sqt/{seed}", sqt, seed=seed, env_id="HalfCheetah-v5", alpha=1.0)
    for seed, (base, sqt) in enumerate([(50, 55), (60, 65)], start=1):
        write_run(runs, f"d4rl/base/{seed}", base, seed=seed, offline=True)
        write_run(runs, f"d4rl/sqt/{seed}", sqt, seed=seed, offline=True, alpha=1.0)
    return runs


def run_report(runs: Path, out: Path, *flags: str) -> dict:
    return report.report(report.tyro.cli(report.Args, args=[str(runs), "--out", str(out),
                                                            "--bootstrap-reps", str(REPS), *flags]))  # fmt: skip


def md_rows(out: Path) -> list[str]:
    return [line for line in (out / "tables.md").read_text().splitlines() if line.startswith("| ")]


def csv_rows(out: Path) -> dict[str, dict[str, str]]:
    with open(out / "tables.csv") as f:
        return {row["environment"]: row for row in csv.DictReader(f)}


def test_table_cells_equal_hand_computation(grid: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    run_report(grid, out)
    assert md_rows(out) == [
        "| Environment | TD3 | TD3+SQT | Improv. |",
        "| --- | ---: | ---: | ---: |",
        # std([200, 240], ddof=1) = sqrt(800) = 28.28; (190 - 220) / 220 = -13.64%. Welch: se^2 = 800/2 + 200/2
        # = 500, df = 500^2 / (400^2 + 100^2) = 1.47, t_0.975(1.47) > 6: the interval -30 +- 140 holds 0
        "| HalfCheetah (MuJoCo) | 220.0 ± 28.3 (n=2) | 190.0 ± 14.1 (n=2) | -13.6% (n.s.) |",
        # std([100, 110, 120], ddof=1) = 10; (140 - 110) / 110 = +27.27%. Welch: se = sqrt(100/3 + 100/3) = 8.165,
        # df = 4, t = 2.776: 30 +- 22.7 excludes 0, so bold
        "| Hopper (MuJoCo) | 110.0 ± 10.0 (n=3) | **140.0** ± 10.0 (n=3) | **+27.3%** |",
        # std([50, 60], ddof=1) = 7.07; (60 - 55) / 55 = +9.09%. Welch: se = 7.07, df = 2, t = 4.303: 5 +- 30.4
        "| Hopper (D4RL) | 55.0 ± 7.1 (n=2) | 60.0 ± 7.1 (n=2) | +9.1% (n.s.) |",
        # (300/11 - 150/11 + 100/11) / 3 = 250/33 = 7.5758%; a mean of Improv. cells has no interval: no bold
        "| Average (3 rows) |  |  | +7.58% |",
    ]
    text = (out / "tables.md").read_text()
    assert "std with ddof=1" in text and "final score is its last evaluation" in text
    rows = csv_rows(out)
    cheetah = rows["HalfCheetah (MuJoCo)"]
    assert float(cheetah["base_mean"]) == 220.0 and float(cheetah["sqt_mean"]) == 190.0
    assert float(cheetah["base_std"]) == pytest.approx(math.sqrt(800), rel=1e-12)
    assert float(cheetah["improv_pct"]) == pytest.approx(-300 / 22, rel=1e-12)
    assert cheetah["better"] == "base" and cheetah["base_n"] == "2" and cheetah["setting"] == "online"
    assert float(rows["Hopper (MuJoCo)"]["improv_pct"]) == pytest.approx(300 / 11, rel=1e-12)
    assert rows["Hopper (D4RL)"]["score"] == "D4RL normalized score"
    assert float(rows["Average"]["improv_pct"]) == pytest.approx(250 / 33, rel=1e-12)
    assert rows["Average"]["rows_averaged"] == "3"


def test_final_window_averages_the_last_k_evaluations(grid: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    run_report(grid, out, "--final-window", "2")
    rows = csv_rows(out)
    # every final score drops by 10: HalfCheetah 210 vs 180 (-14.29%), Hopper 100 vs 130 (+30%)
    assert float(rows["HalfCheetah (MuJoCo)"]["base_mean"]) == 210.0
    assert float(rows["HalfCheetah (MuJoCo)"]["improv_pct"]) == pytest.approx(-100 * 30 / 210, rel=1e-12)
    assert float(rows["Hopper (MuJoCo)"]["improv_pct"]) == pytest.approx(30.0, rel=1e-12)
    assert float(rows["Hopper (D4RL)"]["sqt_mean"]) == 50.0
    # the std is unchanged: the same offset for every seed
    assert float(rows["Hopper (MuJoCo)"]["base_std"]) == pytest.approx(10.0, rel=1e-12)
    assert rows["Hopper (MuJoCo)"]["final_window"] == "2"
    assert "the mean of its last 2 evaluations" in (out / "tables.md").read_text()


def test_a_final_window_is_the_mean_of_the_last_k_scores(tmp_path: Path) -> None:
    """The mean, not another average: scores 0, 10, 50, 60 give 60, 55, 40 (the median would be 50) and, for a
    window longer than the run, the mean of all four, 30."""
    run = write_run(tmp_path, "r", 0, seed=1, steps=[1000, 2000, 3000, 4000])
    lines = (run / "evaluations.csv").read_text().splitlines()
    rows = [line.split(",") for line in lines[1:]]
    for row, score in zip(rows, ["0", "10", "50", "60"], strict=True):
        row[1] = score
    (run / "evaluations.csv").write_text("\n".join([lines[0], *(",".join(row) for row in rows)]) + "\n")
    loaded = report.load_run(run)
    assert [loaded.final_score(k) for k in (1, 2, 3, 4, 10)] == [60.0, 55.0, 40.0, 30.0, 30.0]


def test_a_window_longer_than_a_run_is_warned_and_averages_what_it_has(grid: Path, tmp_path: Path) -> None:
    """The grid's runs have 3 evaluations: a window of 3 uses them all, silently (final - 20); a window of 4 gives
    the same scores, and says so once per row. Cells of 2 or 3 seeds warn nothing else."""
    summary = run_report(grid, tmp_path / "three", "--final-window", "3")
    assert summary["warnings"] == []
    rows = csv_rows(tmp_path / "three")
    assert [float(rows[env]["base_mean"]) for env in ("HalfCheetah (MuJoCo)", "Hopper (MuJoCo)", "Hopper (D4RL)")] \
        == [200.0, 90.0, 35.0]  # fmt: skip
    summary = run_report(grid, tmp_path / "four", "--final-window", "4")
    assert summary["warnings"] == [
        f"TD3 on {env}: a run has fewer than 4 evaluations; its final score averages those it has"
        for env in ("HalfCheetah (MuJoCo)", "Hopper (MuJoCo)", "Hopper (D4RL)")
    ]
    assert csv_rows(tmp_path / "four")["Hopper (MuJoCo)"]["base_mean"] == rows["Hopper (MuJoCo)"]["base_mean"]


def test_unfinished_runs_are_left_out_and_warned(grid: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    write_run(grid, "hopper/base/4", 1000, seed=4, steps=[1000, 2000], total=3000)  # stopped at 2000
    (write_run(grid, "hopper/base/5", 0, seed=5) / "evaluations.csv").unlink()  # stopped before evaluating
    out = tmp_path / "out"
    summary = run_report(grid, out)
    err = capsys.readouterr().err
    assert "unfinished (evaluated up to step 2000 of 3000); left out" in err and "hopper/base/4" in err
    assert "hopper/base/5: unfinished (no evaluation yet); left out" in err
    assert csv_rows(out)["Hopper (MuJoCo)"]["base_n"] == "3"
    assert any("unfinished" in line for line in summary["warnings"])
    text = (out / "tables.md").read_text()  # the runs left out are listed under the tables, not on stderr alone
    assert text.endswith(f"Left out of the tables (also warned):\n\n- {grid / 'hopper/base/4'}: unfinished (evaluated "
                         f"up to step 2000 of 3000); left out\n- {grid / 'hopper/base/5'}: unfinished (no evaluation "
                         "yet); left out\n")  # fmt: skip
    # included, its last evaluation (1000) counts: base (100 + 110 + 120 + 1000) / 4 = 332.5
    run_report(grid, out, "--include-unfinished")
    err = capsys.readouterr().err
    assert "used (--include-unfinished)" in err and "(no evaluation yet); left out" in err
    row = csv_rows(out)["Hopper (MuJoCo)"]
    assert row["base_n"] == "4" and float(row["base_mean"]) == 332.5
    text = (out / "tables.md").read_text()
    assert (
        "Includes unfinished runs" in text and "(n=4; 1 unfinished, scored at step 2,000)" in text
    )  # the cell says so


def test_cells_with_one_seed_are_warned(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    write_run(tmp_path / "runs", "a", 100, seed=1)
    write_run(tmp_path / "runs", "b", 120, seed=1, alpha=0.5)
    summary = run_report(tmp_path / "runs", tmp_path / "out")
    captured = capsys.readouterr()
    assert "TD3 on Hopper (MuJoCo) has 1 seed: no std" in captured.err
    assert "normalizer" not in captured.err  # one seed a side: no std to compare the normalizer with
    # one seed a side: no Improv., no bold, no average, and no aggregate with a zero-width "interval"
    rows = md_rows(tmp_path / "out")
    assert rows[2] == "| Hopper (MuJoCo) | 100.0 ± — (n=1) | 120.0 ± — (n=1) | — (n=1: no comparison) |"
    assert rows[3] == "| Average (0 rows) |  |  | — (no row with 2 seeds a side) |"
    assert "each side needs at least 2 seeds" in (tmp_path / "out" / "tables.md").read_text()
    run_report(tmp_path / "runs", tmp_path / "paper", "--paper")  # the paper's Average over the same 0 rows
    assert md_rows(tmp_path / "paper")[3] == "| Average (0 rows) |  |  | — (no row with 2 seeds a side) |  |  | — |"
    row = csv_rows(tmp_path / "out")["Hopper (MuJoCo)"]
    assert (row["improv_pct"], row["better"], row["no_comparison"]) == ("", "", "n=1: no comparison")
    assert summary["aggregates"] == [] and not (tmp_path / "out" / "aggregates.png").exists()
    text = (tmp_path / "out" / "aggregates.md").read_text()
    assert "None: no task has at least 2 seeds of both base and +SQT" in text and "[" not in text
    assert "Left out: TD3 on Hopper (MuJoCo) (n=1: no comparison)." in text
    assert "warning: TD3 on Hopper (MuJoCo) (n=1: no comparison): left out of aggregates.md" in captured.err


def scored_row(base: list[float], sqt: list[float]) -> rundata.Row:
    """A TD3 row on Hopper (MuJoCo) of runs evaluated once, at step 10 of 10, with these final scores."""
    row = rundata.Row("TD3", "Hopper (MuJoCo)")
    for side, finals in ((row.base, base), (row.sqt, sqt)):
        for seed, final in enumerate(finals, start=1):
            side.append(rundata.Run(Path(f"{seed}"), "TD3", side is row.sqt, row.env, False, False, seed, 10, 5, {},
                                    np.array([10]), np.array([final]), np.array([np.nan])))  # fmt: skip
    return row


@pytest.mark.filterwarnings("error")  # numpy's "Degrees of freedom <= 0" on stderr is not the user's
def test_one_seed_has_no_std_and_no_numpy_warning() -> None:
    row = scored_row([100.0], [])
    n, mean, std = rundata.summarize(row.base, window=1)
    assert (n, mean) == (1, 100.0) and math.isnan(std)
    assert rundata.summarize(row.sqt, window=1)[0] == 0


def test_equal_means_have_an_improvement_of_zero_and_no_better_side() -> None:
    """Base 100, 120 and +SQT 120, 100: both means 110, Improv. +0.0%, and tables.csv's `better` names neither side
    (not base, as a plain `sqt_mean > base_mean` would); Welch's interval 0 +- t * 14.1 holds 0."""
    (record, average) = report.table_records([scored_row([100.0, 120.0], [120.0, 100.0])], 1, None)
    assert (record["improv_pct"], record["better"], record["welch"]) == (0.0, "", "not resolved")
    assert (average["rows_averaged"], average["improv_pct"]) == (1, 0.0)


def test_a_comparison_needs_two_seeds_a_side(grid: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """One seed on one side is enough to leave a row out of Improv., bold and the aggregates; the
    other rows keep theirs, and the aggregates' caption says how many seeds its intervals rest on."""
    write_run(grid, "walker/base/1", 300, seed=1, env_id="Walker2d-v5")
    write_run(grid, "walker/base/2", 320, seed=2, env_id="Walker2d-v5")
    write_run(grid, "walker/sqt/1", 400, seed=1, env_id="Walker2d-v5", alpha=1.0)
    out = tmp_path / "out"
    summary = run_report(grid, out)
    rows = md_rows(out)
    assert "| Walker2d (MuJoCo) | 310.0 ± 14.1 (n=2) | 400.0 ± — (n=1) | — (+SQT n=1: no comparison) |" in rows
    assert rows[-1] == "| Average (3 rows) |  |  | +7.58% |"  # the grid's three rows, as without Walker2d
    online = next(a for a in summary["aggregates"] if a.group == "online")
    assert online.tasks == ["HalfCheetah (MuJoCo)", "Hopper (MuJoCo)"]
    assert online.task_seeds == [(2, 2), (3, 3)]
    text = (out / "aggregates.md").read_text()
    assert "percentile intervals, over 2 to 3 seeds per task and side:" in text
    assert "Left out (each side needs at least 2 seeds): TD3 on Walker2d (MuJoCo) (+SQT n=1: no comparison)." in text
    assert report.no_comparison(2, 0) == "no +SQT runs" and report.no_comparison(1, 3) == "base n=1: no comparison"
    assert report.no_comparison(2, 2) is None


def write_never_acted(root: Path, name: str, final: float, seed: int, **kw: object) -> Path:
    return write_run(root, name, final, seed=seed, alpha=0.5, **kw)


def test_a_run_in_which_sqt_never_acted_is_not_sqt(grid: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """+SQT runs whose t_switch is at or after their last evaluation (or whose logged alpha stayed 0
    after t_switch) are named, and count neither as +SQT nor in the aggregates."""
    for seed in (1, 2):  # Walker2d: t_switch 3000 = the last step; base 300, 320
        write_run(grid, f"walker/base/{seed}", 280 + 20 * seed, seed=seed, env_id="Walker2d-v5")
        write_run(grid, f"walker/sqt/{seed}", 900, seed=seed, env_id="Walker2d-v5", alpha=0.5, t_switch=3000)
    out = tmp_path / "out"
    summary = run_report(grid, out)
    err = capsys.readouterr().err
    assert err.count("SQT never acted (t_switch 3,000 >= its last evaluated step 3,000); not counted as +SQT") == 2
    assert "walker/sqt/1" in err
    walker = next(row for row in summary["rows"] if row.env == "Walker2d (MuJoCo)")
    assert (len(walker.base), len(walker.sqt), len(walker.never_acted)) == (2, 0, 2)
    row = "| Walker2d (MuJoCo) | 310.0 ± 14.1 (n=2) | — (SQT never acted in 2 runs) | — (no +SQT runs) |"
    assert row in md_rows(out)
    text = (out / "tables.md").read_text()
    assert "Not counted as +SQT: 2 runs on Walker2d (MuJoCo) in which SQT never acted" in text
    assert csv_rows(out)["Walker2d (MuJoCo)"]["sqt_never_acted"] == "2"
    assert "TD3 on Walker2d (MuJoCo) (SQT never acted in its 2 +SQT runs)" in (out / "aggregates.md").read_text()
    assert all("Walker2d (MuJoCo)" not in a.tasks for a in summary["aggregates"])
    curves = report.plot_rows("TD3", summary["rows"], "score")
    walker_ax = next(ax for ax in curves.axes if ax.get_title().startswith("Walker2d"))
    assert walker_ax.get_title().splitlines()[1] == "base 2 seeds, +SQT 0 seeds (2 never acted)"


@pytest.mark.parametrize(
    ("alphas", "t_switch", "never"),
    [
        (None, 2999, None),  # no alpha column (a run from before it): t_switch before the last step acted
        (None, 3000, "t_switch 3,000 >= its last evaluated step 3,000"),
        (["0", "0", "0"], 1500, "alpha 0 at every evaluation after t_switch"),  # --alpha auto that stayed at 0
        (["0", "0", "0.2"], 1500, None),
        (["0", "", ""], 1500, None),  # resumed from a run before the column: empty cells say nothing
        (["0.5", "0", "0"], 1000, "alpha 0 at every evaluation after t_switch"),  # only rows after t_switch count
    ],
)
def test_sqt_never_acted_rule(tmp_path: Path, alphas: list[str] | None, t_switch: int, never: str | None) -> None:
    run = write_run(tmp_path, "r", 100, seed=1, alpha=0.5, t_switch=t_switch)
    if alphas is not None:
        lines = (run / "evaluations.csv").read_text().splitlines()
        rows = [lines[0] + ",alpha"] + [f"{line},{a}" for line, a in zip(lines[1:], alphas, strict=True)]
        (run / "evaluations.csv").write_text("\n".join(rows) + "\n")
    assert report.load_run(run).never_acted == never


def test_counts_of_one_are_singular(tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch) -> None:
    runs = tmp_path / "runs"
    write_run(runs, "a", 100, seed=1)
    write_run(runs, "b", 120, seed=1, alpha=0.5)
    write_run(runs, "a2", 100, seed=2)
    write_run(runs, "b2", 120, seed=2, alpha=0.5)
    summary = report.report(report.tyro.cli(report.Args, args=[str(runs), "--out", str(tmp_path / "out"),
                                                                "--bootstrap-reps", "1"]))  # fmt: skip
    stdout = capsys.readouterr().out.splitlines()
    assert stdout[0] == f"table TD3: 1 row, 4 runs -> {tmp_path / 'out' / 'tables.md'}, tables.csv"
    assert stdout[1] == f"aggregates: 1 row -> {tmp_path / 'out' / 'aggregates.md'}"
    # each side's two seeds score alike: no spread, so no interval and no bold
    assert md_rows(tmp_path / "out")[2:] == ["| Hopper (MuJoCo) | 100.0 ± 0.0 (n=2) | 120.0 ± 0.0 (n=2) | "
                                             "+20.0% (no spread over seeds: no interval) |",
                                             "| Average (1 row) |  |  | +20.00% |"]  # fmt: skip
    assert "stratified bootstrap (1 resample, seed 0;" in (tmp_path / "out" / "aggregates.md").read_text()
    curves = report.plot_rows("TD3", summary["rows"], "score")
    assert curves.axes[0].get_title() == "Hopper (MuJoCo)\nbase 2 seeds, +SQT 2 seeds\nt_switch 2000"
    # and the singular beside them
    for name in ("a2", "b2"):
        shutil.rmtree(runs / name)
    write_run(runs, "c", 110, seed=2, alpha=0.5)
    fig = report.plot_rows("TD3", report.build_rows([report.load_run(d) for d in report.find_run_dirs([str(runs)])],
                                                    include_unfinished=False, warn=[]), "score")  # fmt: skip
    assert fig.axes[0].get_title() == "Hopper (MuJoCo)\nbase 1 seed, +SQT 2 seeds\nt_switch 2000"
    monkeypatch.setattr(rundata, "MAX_LISTED_WARNINGS", 1)
    write_run(runs, "d", 0, seed=3, steps=[1000], total=3000)
    write_run(runs, "e", 0, seed=4, steps=[1000], total=3000)
    warn: list[str] = []
    report.build_rows([report.load_run(d) for d in report.find_run_dirs([str(runs)])], False, warn)
    assert warn[1] == "... and 1 more unfinished run"


def expect_error(capsys: pytest.CaptureFixture, argv: list[str]) -> str:
    return one_line_error(report.main, argv, capsys)


def no_row_error(capsys: pytest.CaptureFixture, runs: Path, *flags: str) -> list[str]:
    """A report left without a row: exit code 2, nothing written; its stderr's lines (the warnings, then the error)."""
    out = runs.parent / "out"
    with pytest.raises(SystemExit) as exc:
        report.main([str(runs), "--out", str(out), *flags])
    assert exc.value.code == 2 and not out.exists()
    return capsys.readouterr().err.splitlines()


NEVER_ACTED_HINT = "(rerun with a --t-switch below --total-timesteps, or pass its base runs too)"


def test_no_row_of_unfinished_runs_says_so(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Only unfinished runs: each warned, then the error whose --include-unfinished makes the row; with the flag,
    a run that has not evaluated yet is all that is left, and the flag is not suggested again."""
    runs = tmp_path / "runs"
    write_run(runs, "x", 0, seed=1, steps=[1000], total=3000)
    assert no_row_error(capsys, runs) == [
        f"warning: {runs / 'x'}: unfinished (evaluated up to step 1000 of 3000); left out",
        "error: no run has finished (1 run found); --include-unfinished uses them as they are",
    ]
    (runs / "x" / "evaluations.csv").unlink()  # stopped before its first evaluation
    assert no_row_error(capsys, runs, "--include-unfinished") == [
        f"warning: {runs / 'x'}: unfinished (no evaluation yet); left out",
        "error: no run left to report (1 run found): 1 run with no evaluation yet",
    ]


def test_no_row_of_runs_in_which_sqt_never_acted_says_so(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Finished +SQT runs in which SQT never acted: the warning saying why, then an error that counts them and
    suggests no --include-unfinished; a smaller --t-switch only where their t_switch is why."""
    runs = tmp_path / "runs"
    write_never_acted(runs, "a", 100, seed=1, t_switch=3000)
    assert no_row_error(capsys, runs) == [
        f"warning: {runs / 'a'}: SQT never acted (t_switch 3,000 >= its last evaluated step 3,000); not counted as "
        "+SQT",
        f"error: no run left to report (1 run found): 1 +SQT run in which SQT never acted, not counted as +SQT "
        f"{NEVER_ACTED_HINT}",
    ]
    auto = write_never_acted(tmp_path / "auto", "b", 100, seed=1, t_switch=1500)  # --alpha auto kept alpha at 0
    lines = (auto / "evaluations.csv").read_text().splitlines()
    (auto / "evaluations.csv").write_text("\n".join([lines[0] + ",alpha"] + [f"{line},0" for line in lines[1:]]))
    assert no_row_error(capsys, tmp_path / "auto") == [
        f"warning: {auto}: SQT never acted (alpha 0 at every evaluation after t_switch); not counted as +SQT",
        "error: no run left to report (1 run found): 1 +SQT run in which SQT never acted, not counted as +SQT "
        "(pass its base runs too)",
    ]


def test_no_row_of_two_never_acted_runs_says_their(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    runs = tmp_path / "runs"
    for seed in (1, 2):
        write_never_acted(runs, f"s{seed}", 100, seed=seed, t_switch=3000)
    assert no_row_error(capsys, runs)[-1] == (
        "error: no run left to report (2 runs found): 2 +SQT runs in which SQT never acted, not counted as +SQT "
        "(rerun with a --t-switch below --total-timesteps, or pass their base runs too)"
    )


def test_no_row_with_a_where_that_keeps_every_run_counts_no_run_left_out(tmp_path: Path, capsys) -> None:
    runs = tmp_path / "runs"
    write_never_acted(runs, "a", 100, seed=1, t_switch=3000)
    assert no_row_error(capsys, runs, "--where", "eval_episodes=10")[-1] == (
        f"error: no run left to report (1 run found): 1 +SQT run in which SQT never acted, not counted as +SQT "
        f"{NEVER_ACTED_HINT}"
    )


def test_report_help_says_runs_are_required_unless_authors(capsys: pytest.CaptureFixture, monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")
    with pytest.raises(SystemExit) as exc:
        report.main(["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    assert "directories holding a config.json (required unless --authors)" in text


def test_an_unfinished_sqt_run_before_its_t_switch_is_not_told_to_lower_it(tmp_path: Path, capsys) -> None:
    """Mid-sweep, with --include-unfinished: a +SQT run whose t_switch (2,500) is below its total (3,000) but not
    yet reached has not acted so far; it is said so, and no smaller --t-switch is suggested: it will act."""
    runs = tmp_path / "runs"
    write_never_acted(runs, "sqt", 120, seed=1, t_switch=2500, steps=[1000, 2000], total=3000)
    assert no_row_error(capsys, runs, "--include-unfinished") == [
        f"warning: {runs / 'sqt'}: unfinished (evaluated up to step 2000 of 3000); used (--include-unfinished)",
        f"warning: {runs / 'sqt'}: SQT never acted (t_switch 2,500 >= its last evaluated step 2,000 of 3,000: not "
        "reached yet); not counted as +SQT",
        "error: no run left to report (1 run found): 1 +SQT run in which SQT never acted, not counted as +SQT "
        "(pass its base runs too)",
    ]


def test_no_row_of_a_mix_counts_each_reason(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """An unfinished base run, a finished +SQT run in which SQT never acted, and a run --where leaves out: each
    counted with its hint, and --include-unfinished then makes the row its hint promises. An unfinished +SQT run
    whose t_switch is past its last evaluation would not act if used: no --include-unfinished for it."""
    runs = tmp_path / "runs"
    write_run(runs, "base", 100, seed=1, steps=[1000, 2000], total=3000)
    write_never_acted(runs, "sqt", 120, seed=1, t_switch=3000)
    write_run(runs, "quick", 100, seed=2, eval_episodes=2)
    where = ("--where", "eval_episodes=10")
    assert no_row_error(capsys, runs, *where) == [
        f"warning: {runs / 'base'}: unfinished (evaluated up to step 2000 of 3000); left out",
        f"warning: {runs / 'sqt'}: SQT never acted (t_switch 3,000 >= its last evaluated step 3,000); not counted as "
        "+SQT",
        "error: no run left to report (3 runs found, 1 left out by --where eval_episodes=10): 1 unfinished run "
        f"(--include-unfinished uses it as it is); 1 +SQT run in which SQT never acted, not counted as +SQT "
        f"{NEVER_ACTED_HINT}",
    ]
    summary = run_report(runs, tmp_path / "used", *where, "--include-unfinished")
    assert [(row.env, len(row.base), len(row.sqt), len(row.never_acted)) for row in summary["rows"]] == [
        ("Hopper (MuJoCo)", 1, 0, 1)
    ]
    capsys.readouterr()
    shutil.rmtree(runs / "base")
    write_never_acted(runs, "late", 120, seed=2, t_switch=3000, steps=[1000, 2000], total=3000)
    (write_run(runs, "new", 0, seed=3) / "evaluations.csv").unlink()
    assert no_row_error(capsys, runs, *where)[-1] == (
        "error: no run left to report (4 runs found, 1 left out by --where eval_episodes=10): 1 unfinished run; "
        f"1 run with no evaluation yet; 1 +SQT run in which SQT never acted, not counted as +SQT {NEVER_ACTED_HINT}"
    )


def test_cells_that_disagree_are_the_one_line_error(grid: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    write_run(grid, "hopper/sqt/4", 160, seed=4, alpha=0.01, steps=[1000, 2000, 4000])
    err = expect_error(capsys, [str(grid), "--out", str(tmp_path / "out")])
    assert "runs of TD3+SQT on Hopper (MuJoCo) disagree on total_timesteps: 3000" in err and "4000" in err
    assert err.endswith("; select with --where total_timesteps=<value>\n")
    assert not (tmp_path / "out").exists()  # nothing written


def test_seeds_of_two_scripts_are_passed_apart_not_selected_by_where(tmp_path: Path, capsys) -> None:
    """config.json's script is no args key --where could pick: the error says to pass the runs apart."""
    runs = tmp_path / "runs"
    write_run(runs, "a", 100, seed=1)
    config_path = write_run(runs, "b", 110, seed=2) / "config.json"
    config = json.loads(config_path.read_text())
    config_path.write_text(json.dumps(config | {"script": "my_td3.py"}))
    err = expect_error(capsys, [str(runs), "--out", str(tmp_path / "out")])
    assert "runs of TD3 on Hopper (MuJoCo) disagree on script: 'td3_sqt.py' (" in err and ") vs 'my_td3.py' (" in err
    assert err.endswith("; pass the runs apart\n")


def ad_hoc_runs(root: Path) -> Path:
    """The grid's Hopper cells, plus runs evaluated with 2 episodes instead of 10 in both cells."""
    for seed, (base, sqt) in enumerate([(100, 130), (110, 140), (120, 150)], start=1):
        write_run(root, f"base/{seed}", base, seed=seed)
        write_run(root, f"sqt/{seed}", sqt, seed=seed, alpha=0.01)
    write_run(root, "quick/base", 500, seed=9, eval_episodes=2)
    write_run(root, "quick/sqt", 10, seed=9, alpha=0.01, eval_episodes=2)
    return root


def test_where_selects_runs_by_their_config(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    runs = ad_hoc_runs(tmp_path / "runs")
    err = expect_error(capsys, [str(runs), "--out", str(tmp_path / "out")])
    assert "runs of TD3 on Hopper (MuJoCo) disagree on eval_episodes: 10 (" in err and ") vs 2 (" in err
    assert err.endswith("; select with --where eval_episodes=<value>\n")
    # "10.0" and "10" are the same number; dashes read as the scripts' flags do.
    for value, key in (("10", "eval_episodes"), ("10.0", "eval-episodes")):
        out = tmp_path / f"out{value}"
        summary = run_report(runs, out, "--where", f"{key}={value}")
        assert summary["messages"][0] == f"--where {key}={value}: kept 6 of 8 runs"
        row = csv_rows(out)["Hopper (MuJoCo)"]
        assert (row["base_n"], row["sqt_n"], float(row["base_mean"]), float(row["sqt_mean"])) == ("3", "3", 110, 140)
    run_report(runs, tmp_path / "quick", "--where", "eval_episodes=2", "--where", "offline=false")
    row = csv_rows(tmp_path / "quick")["Hopper (MuJoCo)"]
    assert (row["base_n"], float(row["base_mean"]), float(row["sqt_mean"])) == ("1", 500, 10)
    capsys.readouterr()
    # several values of one key match any of them: all 8 runs again, and the disagreement again
    assert "disagree on eval_episodes" in expect_error(
        capsys, [str(runs), "--out", str(tmp_path / "o"), "--where", "eval_episodes=2", "--where", "eval_episodes=10"]
    )


def test_a_grid_of_several_alphas_is_reported_one_alpha_with_its_base(tmp_path: Path, capsys) -> None:
    """A sweep's `--alphas 0 0.5 1`: the error says to keep the base runs (alpha 0) beside one alpha."""
    runs = tmp_path / "runs"
    for seed in (1, 2):
        for alpha, final in ((0.0, 100), (0.5, 120), (1.0, 90)):
            write_run(runs, f"a{alpha}_s{seed}", final + seed, seed=seed, alpha=alpha)
    err = expect_error(capsys, [str(runs), "--out", str(tmp_path / "out")])
    assert "disagree on alpha: " in err
    assert err.endswith("; select with --where alpha=<value> --where alpha=0 (the base runs), or pass one alpha's runs "
                        "apart\n")  # fmt: skip
    run_report(runs, tmp_path / "half", "--where", "alpha=0.5", "--where", "alpha=0")
    row = csv_rows(tmp_path / "half")["Hopper (MuJoCo)"]
    assert (row["base_n"], row["sqt_n"], float(row["base_mean"]), float(row["sqt_mean"])) == ("2", "2", 101.5, 121.5)


@pytest.mark.parametrize(
    ("where", "message"),
    [
        (["eval_episodes=ten"], "--where eval_episodes=ten: 'ten' is not a number, as args.eval_episodes is in "),
        (["offline=no"], "--where offline=no: 'no' is not true or false, as args.offline is in "),
        (["eval_episodes"], "--where eval_episodes: give KEY=VALUE, e.g. --where eval_episodes=10"),
        (["no_such_flag=1"], "--where no_such_flag: no run's config.json has args.no_such_flag (8 runs found)"),
        (["eval_episodes=5"], "none of the 8 runs found matches --where eval_episodes=5"),
        (["eval_episodes=10", "env_id=Walker2d-v5"], "found matches --where eval_episodes=10 env_id=Walker2d-v5"),
    ],
)
def test_where_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture, where: list[str], message: str) -> None:
    runs = ad_hoc_runs(tmp_path / "runs")
    flags = [flag for item in where for flag in ("--where", item)]
    assert message in expect_error(capsys, [str(runs), "--out", str(tmp_path / "out"), *flags])
    assert not (tmp_path / "out").exists()


def test_where_none_null_and_none_lowercase_match_a_setting_that_is_none() -> None:
    """`--where dataset=None` (or none, null) picks the runs whose setting is None, as the docstring says."""
    for text in ("None", "none", "null", " null "):
        assert rundata.where_matches(text, None, "dataset", Path("c")), text
    assert not rundata.where_matches("0", None, "dataset", Path("c"))
    assert not rundata.where_matches("NULL", None, "dataset", Path("c"))


def test_settings_that_may_differ_between_seeds(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    write_run(runs, "a", 100, seed=1, torch_threads=1, cuda=True, exp_name="x", checkpoint_freq=0)
    write_run(runs, "b", 110, seed=2, torch_threads=4, cuda=False, exp_name="y", checkpoint_freq=500)
    # base runs: alpha = 0 makes the SQT schedule inert, so it may differ too
    write_run(runs, "c", 120, seed=3, t_switch=500_000)
    run_report(runs, tmp_path / "out")
    assert csv_rows(tmp_path / "out")["Hopper (MuJoCo)"]["base_n"] == "3"


def test_sqt_runs_must_agree_on_the_schedule(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    runs = tmp_path / "runs"
    write_run(runs, "a", 100, seed=1, alpha=0.1)
    write_run(runs, "b", 110, seed=2, alpha=0.1, t_switch=500)
    assert "disagree on t_switch: 2000" in expect_error(capsys, [str(runs), "--out", str(tmp_path / "out")])


def test_sqt_runs_must_agree_on_the_target_form(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """A config.json without sqt_form (a run from before --sqt-form) is eq11; +SQT seeds of both forms
    are refused, base seeds (alpha 0: no penalty either way) are not."""
    runs = tmp_path / "runs"
    write_run(runs, "base/1", 100, seed=1)  # no sqt_form: eq11
    write_run(runs, "base/2", 120, seed=2, sqt_form="bootstrap")
    write_run(runs, "sqt/1", 130, seed=1, alpha=0.1)  # no sqt_form: eq11
    write_run(runs, "sqt/2", 150, seed=2, alpha=0.1, sqt_form="eq11")
    run_report(runs, tmp_path / "out")
    row = csv_rows(tmp_path / "out")["Hopper (MuJoCo)"]
    assert (row["base_n"], row["sqt_n"], float(row["base_mean"]), float(row["sqt_mean"])) == ("2", "2", 110, 140)
    assert "differ in sqt_form" not in capsys.readouterr().err
    write_run(runs, "sqt/3", 170, seed=3, alpha=0.1, sqt_form="bootstrap")
    err = expect_error(capsys, [str(runs), "--out", str(tmp_path / "out2")])
    assert "runs of TD3+SQT on Hopper (MuJoCo) disagree on sqt_form: 'eq11' (" in err and ") vs 'bootstrap' (" in err
    assert err.endswith("; select with --where sqt_form=<value>\n")
    summary = run_report(runs, tmp_path / "out3", "--where", "sqt_form=eq11")  # the runs without the key too
    assert summary["messages"][0] == "--where sqt_form=eq11: kept 3 of 5 runs"
    assert csv_rows(tmp_path / "out3")["Hopper (MuJoCo)"]["sqt_n"] == "2"


def test_base_and_sqt_differing_beyond_alpha_is_a_warning(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    runs = tmp_path / "runs"
    write_run(runs, "a", 100, seed=1, learning_rate=1e-3, eval_episodes=2)
    write_run(runs, "b", 110, seed=1, alpha=0.1)
    run_report(runs, tmp_path / "out")
    expected = (
        "base and +SQT runs differ in eval_episodes (2 vs 10), learning_rate (0.001 vs 0.0003); compare with care"
    )
    assert expected in capsys.readouterr().err  # every difference, not the first


def bad_config(run: Path) -> None:
    (run / "config.json").write_text("{not json")


def missing_column(run: Path) -> None:
    (run / "evaluations.csv").write_text("step,return_mean\n1000,5.0\n")


def not_a_number(run: Path) -> None:
    (run / "evaluations.csv").write_text(
        "step,return_mean,return_std,normalized_score,q_estimate,mc_return,wall_time_s\n1000,abc,0,,1,1,1\n"
    )


def ragged_row(run: Path) -> None:
    with open(run / "evaluations.csv", "a") as f:
        f.write("4000,5.0\n")


def repeated_step(run: Path) -> None:
    with open(run / "evaluations.csv", "a") as f:
        f.write("3000,5.0,0.0,,1.0,1.0,1.0\n")


def not_finite(run: Path) -> None:
    (run / "evaluations.csv").write_text(
        "step,return_mean,return_std,normalized_score,q_estimate,mc_return,wall_time_s\n1000,nan,0,,1,1,1\n"
    )


def partly_scored(run: Path) -> None:
    (run / "evaluations.csv").write_text(
        "step,return_mean,return_std,normalized_score,q_estimate,mc_return,wall_time_s\n"
        "1000,5.0,0,,1,1,1\n2000,6.0,0,0.2,1,1,1\n3000,7.0,0,0.3,1,1,1\n"
    )


def no_alpha(run: Path) -> None:
    config = json.loads((run / "config.json").read_text())
    del config["args"]["alpha"]
    (run / "config.json").write_text(json.dumps(config))


def negative_alpha(run: Path) -> None:
    config = json.loads((run / "config.json").read_text())
    config["args"]["alpha"] = -0.5
    (run / "config.json").write_text(json.dumps(config))


def bool_seed(run: Path) -> None:
    config = json.loads((run / "config.json").read_text())
    config["args"]["seed"] = True  # JSON's true is no seed, though Python's bool is an int
    (run / "config.json").write_text(json.dumps(config))


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (bad_config, "config.json: malformed config.json"),
        (no_alpha, "config.json: malformed config.json (args.alpha is None)"),
        (negative_alpha, "config.json: malformed config.json (args.alpha is -0.5)"),
        (bool_seed, "config.json: malformed config.json (args.seed is True)"),
        (missing_column, "evaluations.csv: malformed evaluations.csv (missing column(s) normalized_score, q_estimate"),
        (not_a_number, "evaluations.csv: malformed evaluations.csv (line 2: return_mean is 'abc')"),
        (ragged_row, "malformed evaluations.csv (line 5 has 2 fields, the header 7)"),
        (repeated_step, "malformed evaluations.csv (steps are not increasing whole numbers)"),  # 3000 twice
        (not_finite, "malformed evaluations.csv (line 2: return_mean is 'nan')"),
        (partly_scored, "malformed evaluations.csv (normalized_score is empty in some rows and not in others)"),
    ],
)
def test_malformed_run_files_are_named(tmp_path: Path, capsys: pytest.CaptureFixture, damage, message: str) -> None:
    run = write_run(tmp_path / "runs", "x/1", 100, seed=1)
    damage(run)
    err = expect_error(capsys, [str(tmp_path / "runs"), "--out", str(tmp_path / "out")])
    assert message in err and str(run.resolve()) in err


def test_other_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "empty").mkdir()
    assert "no run directories" in expect_error(capsys, [str(tmp_path / "empty"), "--out", str(tmp_path / "o")])
    assert "does not exist" in expect_error(capsys, [str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")])
    runs = tmp_path / "runs"
    write_run(runs, "a", 100, seed=1)
    (tmp_path / "file").write_text("")
    assert "--out" in expect_error(capsys, [str(runs), "--out", str(tmp_path / "file")])
    assert "--final-window must be >= 1" in expect_error(capsys, [str(runs), "--final-window", "0"])
    assert "--bootstrap-reps must be >= 1, got 0" in expect_error(capsys, [str(runs), "--bootstrap-reps", "0"])
    assert "--bootstrap-reps takes an integer, got '1e4'" in expect_error(capsys, [str(runs), "--bootstrap-reps=1e4"])
    assert "--final-window takes an integer, got 'last'" in expect_error(capsys, [str(runs), "--final-window", "last"])
    write_run(runs, "copy", 100, seed=1)
    assert "repeat seed 1" in expect_error(capsys, [str(runs), "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_bias_states_column_and_empty_q_cells(tmp_path: Path) -> None:
    """The Q-bias counts only states with a nearly complete return: evaluations.csv then ends in a
    bias_states column, and its Q cells are empty where no state qualified; such rows are skipped
    in the Q-bias curve, not read as 0."""
    runs = tmp_path / "runs"
    old = write_run(runs, "old", 100, seed=1, q=["15", "12", "14"], mc=["10", "10", "10"])
    new = write_run(runs, "new", 100, seed=2, q=["", "16", "12"], mc=["", "10", "10"], bias_states=True)
    runs_ = [report.load_run(old.resolve()), report.load_run(new.resolve())]
    curve = report.seed_curve(runs_, "q_bias")
    assert list(curve.index) == STEPS
    assert list(curve["mean"]) == [5.0, 4.0, 3.0]  # (5), (2 + 6) / 2, (4 + 2) / 2
    assert list(curve["n"]) == [1, 2, 2]
    assert curve["std"].iloc[0] == 0.0 and curve["std"].iloc[1] == pytest.approx(math.sqrt(8), rel=1e-12)
    out = tmp_path / "out"
    summary = run_report(runs, out)
    qbias = next(fig for fig in summary["figures"] if fig["path"].name == "qbias_TD3.png")
    assert qbias["panels"] == ["Hopper (MuJoCo)"]


def png_size(path: Path) -> tuple[int, int]:
    with Image.open(path) as image:
        assert image.format == "PNG"
        image.load()  # decodes every pixel: a truncated or corrupt file fails here
        return image.size


def test_figures_one_panel_per_environment(grid: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    summary = run_report(grid, out)
    figures = {fig["path"].name: fig for fig in summary["figures"]}
    assert set(figures) == {"curves_TD3.png", "qbias_TD3.png", "aggregates.png"}
    panels = ["HalfCheetah (MuJoCo)", "Hopper (MuJoCo)", "Hopper (D4RL)"]
    for name in ("curves_TD3.png", "qbias_TD3.png"):
        assert figures[name]["panels"] == panels
        # 3 panels: 3 columns of 4.0 in, one row of 3.2 in plus a 1.0 in header, at 100 dpi
        assert figures[name]["size"] == (1200, 420) == png_size(out / name)
    assert png_size(out / "aggregates.png") == figures["aggregates.png"]["size"]
    stdout = capsys.readouterr().out
    assert "table TD3: 3 rows, 14 runs" in stdout and f"figure {out / 'curves_TD3.png'}" in stdout


def test_curve_panels_plot_the_seed_means_and_mark_t_switch(grid: Path) -> None:
    runs = [report.load_run(path) for path in report.find_run_dirs([str(grid)])]
    rows = report.build_rows(runs, include_unfinished=False, warn=[])
    fig = report.plot_rows("TD3", rows, "score")
    hopper = fig.axes[1]
    assert hopper.get_xlabel() == "environment steps" and hopper.get_ylabel() == "episode return"
    assert fig.axes[2].get_xlabel() == "gradient steps" and fig.axes[2].get_ylabel() == "D4RL normalized score"
    base, sqt, switch = hopper.lines
    assert list(base.get_ydata()) == [70.0, 90.0, 110.0] and list(sqt.get_ydata()) == [100.0, 120.0, 140.0]
    assert base.get_color() == report.BASE_COLOR and sqt.get_color() == report.SQT_COLOR
    assert list(switch.get_xdata()) == [2000, 2000]
    assert "t_switch 2000" in hopper.get_title()
    legend = [text.get_text() for text in fig.legends[0].get_texts()]
    assert legend[:2] == ["TD3", "TD3+SQT"]


def test_base_stays_visible_where_the_curves_coincide(tmp_path: Path) -> None:
    """Before t_switch base and +SQT coincide: base is dashed, open-marked and drawn above +SQT's
    solid, square-marked line, their markers interleave, and the bands lie faint under both."""
    steps = list(range(1000, 21000, 1000))  # 20 evaluations: markers every 20 // 8 = 2nd one
    for seed, final in enumerate([100, 120], start=1):  # the same scores on both sides
        write_run(tmp_path, f"base/{seed}", final, seed=seed, steps=steps)
        write_run(tmp_path, f"sqt/{seed}", final, seed=seed, alpha=0.01, steps=steps)
    rows = report.build_rows([report.load_run(d) for d in report.find_run_dirs([str(tmp_path)])], False, [])
    for quantity in ("score", "q_bias"):
        ax = report.plot_rows("TD3", rows, quantity).axes[0]
        base, sqt = ax.lines[:2]
        np.testing.assert_array_equal(base.get_ydata(), sqt.get_ydata())  # the case: one curve under the other
        assert (base.get_linestyle(), sqt.get_linestyle()) == ("--", "-")
        assert base.get_zorder() > sqt.get_zorder()
        assert (base.get_marker(), sqt.get_marker()) == ("o", "s") and base.get_markerfacecolor() == "none"
        assert (base.get_markevery(), sqt.get_markevery()) == ((0, 2), (1, 2))
        bands = ax.collections
        assert [band.get_alpha() for band in bands] == [report.BAND_ALPHA] * 2 and report.BAND_ALPHA <= 0.15
        assert all(band.get_zorder() < sqt.get_zorder() for band in bands)
    handles = report.plot_rows("TD3", rows, "score").legends[0].legend_handles
    assert (handles[0].get_linestyle(), handles[0].get_marker()) == ("--", "o")
    assert (handles[1].get_linestyle(), handles[1].get_marker()) == ("-", "s")


def legend_labels(fig) -> list[str]:
    return [text.get_text() for text in fig.legends[0].get_texts()]


def test_the_legend_shows_only_what_is_drawn(tmp_path: Path) -> None:
    """One seed a side: no band, so no band in the legend or the title; SQT from step 0: no t_switch line."""
    write_run(tmp_path, "base/1", 100, seed=1)
    write_run(tmp_path, "sqt/1", 120, seed=1, alpha=0.5, t_switch=0)
    rows = report.build_rows([report.load_run(d) for d in report.find_run_dirs([str(tmp_path)])], False, [])
    fig = report.plot_rows("TD3", rows, "score")
    assert legend_labels(fig) == ["TD3", "TD3+SQT"]
    assert len(fig.axes[0].collections) == 0 and len(fig.axes[0].lines) == 2  # two curves, no band, no t_switch line
    assert fig.axes[0].get_title().endswith("\nt_switch 0")
    assert "band" not in fig._suptitle.get_text()
    # a second base seed: its band, and only then the legend's band entry
    write_run(tmp_path, "base/2", 110, seed=2)
    rows = report.build_rows([report.load_run(d) for d in report.find_run_dirs([str(tmp_path)])], False, [])
    fig = report.plot_rows("TD3", rows, "score")
    assert legend_labels(fig) == ["TD3", "TD3+SQT", "±1 std over seeds"]
    assert len(fig.axes[0].collections) == 1 and "band: ±1 std over seeds" in fig._suptitle.get_text()


def title_widths(fig) -> list[tuple[float, float]]:
    fig.draw_without_rendering()
    renderer = fig.canvas.get_renderer()
    return [(ax.title.get_window_extent(renderer).width, ax.get_window_extent(renderer).width)
            for ax in fig.axes if ax.get_visible()]  # fmt: skip


def test_panel_titles_fit_their_panels(tmp_path: Path) -> None:
    """A long row name (a dataset's own name) shrinks its title to its panel's width; the others keep
    their size, and every title fits."""
    long = "/d/hopper_my_own_collection_of_trajectories_v3.hdf5"  # no quality: the file's name is the row
    for seed in (1, 2):
        write_run(tmp_path, f"long/base/{seed}", 50 + seed, seed=seed, offline=True, dataset=long)
        write_run(tmp_path, f"long/sqt/{seed}", 55 + seed, seed=seed, offline=True, dataset=long, alpha=1.0)
        write_run(tmp_path, f"short/base/{seed}", 100 + seed, seed=seed)
        write_run(tmp_path, f"short/sqt/{seed}", 120 + seed, seed=seed, alpha=0.5)
    rows = report.build_rows([report.load_run(d) for d in report.find_run_dirs([str(tmp_path)])], False, [])
    fig = report.plot_rows("TD3", rows, "score")
    titles = {ax.get_title().splitlines()[0]: ax.title.get_fontsize() for ax in fig.axes if ax.get_visible()}
    assert titles["Hopper (MuJoCo)"] == report.TITLE_SIZE
    assert titles["Hopper (D4RL hopper_my_own_collection_of_trajectories_v3)"] < report.TITLE_SIZE
    for title, panel in title_widths(fig):
        assert title <= panel
    fig.savefig(tmp_path / "fig.png")  # saving keeps the layout the fit was made for
    for title, panel in title_widths(fig):
        assert title <= panel


def test_aggregates_when_sqt_wins_every_run() -> None:
    base = [np.array([1.0, 1.1, 0.9]), np.array([0.5, 0.6])]
    sqt = [np.array([1.2, 1.3, 1.25]), np.array([0.7, 0.8])]
    values = report.bootstrap_aggregates(base, sqt, reps=REPS, seed=0)
    assert values["p_improvement"] == (1.0, 1.0, 1.0)  # every resample still has +SQT ahead


def test_aggregates_when_scores_are_identical() -> None:
    scores = [np.array([1.0, 1.1, 0.9, 1.3]), np.array([0.5, 0.6, 0.55, 0.4])]
    values = report.bootstrap_aggregates(scores, [s.copy() for s in scores], reps=REPS, seed=0)
    assert values["iqm_ratio"][0] == 1.0 and values["iqm_base"][0] == values["iqm_sqt"][0]
    assert values["p_improvement"][0] == 0.5
    low, high = values["p_improvement"][1:]
    assert low < 0.5 < high


def test_aggregate_p_is_mann_whitney_u_on_every_resample() -> None:
    """The bootstrap's weighted-pairs P equals Mann-Whitney's U / (n_x n_y) of the same resample (the
    statistic rliable's probability_of_improvement divides), ties counting 1/2."""
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=4), rng.normal(size=3)
    ix, iy = np.array([3, 3, 0, 1]), np.array([2, 0, 0])
    weights_x, weights_y = np.bincount(ix, minlength=4), np.bincount(iy, minlength=3)
    wins = (x[:, None] > y[None, :]) + 0.5 * (x[:, None] == y[None, :])
    ours = weights_x @ wins @ weights_y / 12
    u = scipy.stats.mannwhitneyu(x[ix], y[iy], alternative="greater").statistic
    assert ours == pytest.approx(u / 12, rel=1e-12)


def test_aggregate_point_estimates_by_hand() -> None:
    """IQM: the 25% trimmed mean of all tasks' runs pooled; P: per task the share of (+SQT, base) pairs
    that +SQT wins, ties 1/2, then the mean over tasks."""
    base = [np.array([1.0, 2.0, 3.0]), np.array([5.0, 5.0])]
    sqt = [np.array([2.0, 4.0, 6.0]), np.array([5.0, 7.0])]
    # pooled +SQT 2, 4, 5, 6, 7: trimming 1 of 5 each side leaves 4, 5, 6
    assert report._iqm(sqt) == 5.0
    # task 1: 2 beats 1 and ties 2 (1.5), 4 and 6 beat all (3 each): 7.5 / 9; task 2: 5 ties both (1), 7 beats both (2)
    assert report._p_improvement(sqt, base) == pytest.approx((7.5 / 9 + 3 / 4) / 2, rel=1e-15)


def test_aggregates_normalize_online_by_the_base_mean_and_d4rl_by_100(grid: Path, tmp_path: Path) -> None:
    summary = run_report(grid, tmp_path / "out")
    by_group = {a.group: a for a in summary["aggregates"]}
    assert set(by_group) == {"online", "offline", "all"}
    assert set(by_group["all"].values) == {"p_improvement"}  # no IQM across two normalizations
    online = by_group["online"]
    # +SQT normalized: HalfCheetah 180/220, 200/220; Hopper 130/110, 140/110, 150/110. IQM of 5 values
    # trims 1 from each end: (200/220 + 130/110 + 140/110) / 3.
    assert online.values["iqm_sqt"][0] == pytest.approx((200 / 220 + 130 / 110 + 140 / 110) / 3, rel=1e-12)
    # P: Hopper 1 (every +SQT run beats every base run), HalfCheetah: 180 < 200, 240; 200 = 200, < 240: 0.5/4
    assert online.values["p_improvement"][0] == pytest.approx((1 + 0.5 / 4) / 2, rel=1e-12)
    offline = by_group["offline"]
    assert offline.values["iqm_base"][0] == pytest.approx(0.55, rel=1e-12)  # (50 + 60) / 2 / 100
    text = (tmp_path / "out" / "aggregates.md").read_text()
    assert "| TD3 (online) | 2: HalfCheetah (MuJoCo), Hopper (MuJoCo) | 5 / 5 |" in text
    assert "| TD3 (all) | 3: HalfCheetah (MuJoCo), Hopper (MuJoCo), Hopper (D4RL) | 7 / 7 | — (mixed scales) |" in text


def small_normalizer_runs(root: Path) -> Path:
    """TD3 on Hopper with a base mean of 1.0 against seeds that spread by 10 (the case the warning is
    for); TD3 on HalfCheetah (220 against 28.3) and TD7 on Hopper (110 against 10) are fine."""
    for seed, (base, sqt) in enumerate([(-5, 10), (2, 20), (6, 30)], start=1):  # base std sqrt(31), +SQT std 10
        write_run(root, f"td3/hopper/base/{seed}", base, seed=seed)
        write_run(root, f"td3/hopper/sqt/{seed}", sqt, seed=seed, alpha=0.01)
    for seed, (base, sqt) in enumerate([(200, 180), (240, 200)], start=1):
        write_run(root, f"td3/cheetah/base/{seed}", base, seed=seed, env_id="HalfCheetah-v5")
        write_run(root, f"td3/cheetah/sqt/{seed}", sqt, seed=seed, env_id="HalfCheetah-v5", alpha=1.0)
    for seed, (base, sqt) in enumerate([(100, 130), (110, 140), (120, 150)], start=1):
        write_run(root, f"td7/hopper/base/{seed}", base, seed=seed, base_algorithm="TD7")
        write_run(root, f"td7/hopper/sqt/{seed}", sqt, seed=seed, alpha=0.01, base_algorithm="TD7")
    return root


def test_a_small_normalizer_is_warned(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    runs = small_normalizer_runs(tmp_path / "runs")
    out = tmp_path / "out"
    summary = run_report(runs, out)
    expected = ("TD3 on Hopper (MuJoCo): the aggregates' normalizer |base mean final score| 1 is below the std over "
                "seeds 10 of the scores it normalizes: the IQMs and their ratio over this task follow the noise "
                "(P(+SQT > base) does not)")  # fmt: skip
    assert f"warning: {expected}\n" in capsys.readouterr().err
    assert [line for line in summary["warnings"] if "normalizer" in line] == [expected]  # only that task
    online = {a.algorithm: a for a in summary["aggregates"]}
    assert online["TD3"].small_normalizers == {"Hopper (MuJoCo)": (1.0, 10.0)} and not online["TD7"].small_normalizers
    text = (out / "aggregates.md").read_text()
    assert "| TD3 (online) | 2: HalfCheetah (MuJoCo), Hopper (MuJoCo) † | 5 / 5 |" in text
    assert "| TD7 (online) | 1: Hopper (MuJoCo) | 3 / 3 |" in text
    assert "\n- TD3 on Hopper (MuJoCo): |base mean| 1, std over seeds 10\n" in text
    assert "† **Small normalizer**: the task's |base mean final score| is below" in text


@pytest.mark.parametrize(
    ("base", "sqt", "flagged"),
    [
        ([0, 10, 20], [5, 10, 15], None),  # |mean| 10 equals base's std 10: not below it
        ([-0.5, 10, 20.5], [5, 10, 15], (10.0, 10.5)),  # base's std 10.5
        ([5, 10, 15], [-1, 10, 21], (10.0, 11.0)),  # +SQT's std 11: the scores it normalizes include +SQT's
    ],
)
def test_small_normalizer_rule(tmp_path: Path, base: list[float], sqt: list[float], flagged) -> None:
    for seed, (b, q) in enumerate(zip(base, sqt, strict=True), start=1):
        write_run(tmp_path, f"base/{seed}", b, seed=seed)
        write_run(tmp_path, f"sqt/{seed}", q, seed=seed, alpha=0.01)
    (row,) = report.build_rows([report.load_run(d) for d in report.find_run_dirs([str(tmp_path)])], False, [])
    assert report.small_normalizer(row, window=1) == (pytest.approx(flagged) if flagged else None)


def test_d4rl_rows_are_never_flagged(tmp_path: Path) -> None:
    for seed, (b, q) in enumerate([(0.1, 50), (0.2, 60)], start=1):  # divided by a fixed 100, not by the mean
        write_run(tmp_path, f"base/{seed}", b, seed=seed, offline=True)
        write_run(tmp_path, f"sqt/{seed}", q, seed=seed, offline=True, alpha=1.0)
    (row,) = report.build_rows([report.load_run(d) for d in report.find_run_dirs([str(tmp_path)])], False, [])
    assert row.d4rl and report.small_normalizer(row, window=1) is None


def test_each_aggregate_row_has_its_own_iqm_axis(tmp_path: Path) -> None:
    summary = run_report(small_normalizer_runs(tmp_path / "runs"), tmp_path / "out")
    aggregates = summary["aggregates"]
    assert [(a.algorithm, a.group) for a in aggregates] == [("TD3", "online"), ("TD7", "online")]
    fig = report.plot_aggregates(aggregates)
    (td3_iqm, td3_p), (td7_iqm, td7_p) = fig.axes[0:2], fig.axes[2:4]
    assert not td3_iqm.get_shared_x_axes().joined(td3_iqm, td7_iqm)
    for ax, a in ((td3_iqm, aggregates[0]), (td7_iqm, aggregates[1])):
        assert ax.get_xlim() == pytest.approx(report.iqm_limits(a.values))
    # TD7's +SQT IQM is 140 / 110, its base 1.0: its axis spans its own intervals, not TD3's
    low, high = td7_iqm.get_xlim()
    assert low < aggregates[1].values["iqm_base"][1] and aggregates[1].values["iqm_sqt"][2] < high
    assert high - low < 1.0 < td3_iqm.get_xlim()[1] - td3_iqm.get_xlim()[0]
    assert td3_p.get_xlim() == td7_p.get_xlim() == (0.0, 1.0)
    assert "† small normalizer" in td3_iqm.get_yticklabels()[0].get_text()
    assert "small normalizer" not in td7_iqm.get_yticklabels()[0].get_text()


def test_a_p_only_aggregate_row_draws_no_iqm_panel(grid: Path, tmp_path: Path) -> None:
    """The grid's "all" row (online and D4RL: no IQM across the two scales) has its P panel and no IQM
    panel; the IQM axis label sits under the last IQM drawn, and the legend names the IQM markers."""
    summary = run_report(grid, tmp_path / "out")
    assert [a.group for a in summary["aggregates"]] == ["online", "offline", "all"]
    fig = report.plot_aggregates(summary["aggregates"])
    (_, _), (offline_iqm, _), (all_iqm, all_p) = (fig.axes[i : i + 2] for i in (0, 2, 4))
    assert not all_iqm.get_visible() and all_p.get_visible()
    assert all_p.get_yticklabels()[0].get_text() == "TD3 all\n(3 tasks)\nP only (mixed scales)"
    assert offline_iqm.get_xlabel().startswith("IQM of normalized score")
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["base", "+SQT"]


def test_a_row_left_out_of_the_aggregates_for_one_acting_sqt_seed_says_so_beside_a_run_that_never_acted() -> None:
    """The never-acted reason is for a row with no +SQT run left; one that acted and one that did not is a +SQT side
    of one seed."""
    row = scored_row([100.0, 110.0], [120.0])
    row.never_acted = [scored_row([], [130.0]).sqt[0]]
    assert report.aggregate_left_out([row]) == ["TD3 on Hopper (MuJoCo) (+SQT n=1: no comparison)"]
    row.sqt = []
    assert report.aggregate_left_out([row]) == ["TD3 on Hopper (MuJoCo) (SQT never acted in its 1 +SQT run)"]


def test_the_aggregates_caption_counts_one_number_of_seeds_or_its_range() -> None:
    def aggregate(*task_seeds: tuple[int, int]) -> report.Aggregate:
        return report.Aggregate("TD3", "online", [], 0, 0, {}, task_seeds=list(task_seeds))

    assert report.seeds_text([aggregate((3, 3), (3, 3))]) == "3 seeds"
    assert report.seeds_text([aggregate((1, 1))]) == "1 seed"
    assert report.seeds_text([aggregate((3, 3)), aggregate((2, 5))]) == "2 to 5 seeds"


def test_iqm_limits() -> None:
    assert report.iqm_limits({"iqm_base": (1.0, 0.5, 1.5), "iqm_sqt": (2.0, 1.0, 3.0)}) == pytest.approx((0.3, 3.2))
    assert report.iqm_limits({"iqm_base": (2.0, 2.0, 2.0), "iqm_sqt": (2.0, 2.0, 2.0)}) == pytest.approx((1.9, 2.1))


def test_paper_columns(grid: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    run_report(grid, out, "--paper")
    rows = md_rows(out)
    assert rows[0] == "| Environment | TD3 | TD3+SQT | Improv. | Paper TD3 | Paper TD3+SQT | Paper Improv. |"
    assert rows[3].endswith("| 3,376.5 ± 74.7 | 2,885.4 ± 255.6 | -15% |")  # Table 1, Hopper (MuJoCo)
    assert rows[4].endswith("| 75.1 ± 2.6 | 70.3 ± 1.1 | -6.4% |")  # Table 1, Hopper (D4RL)
    assert rows[5].endswith("| -5.80% |")  # the paper's Improv. of these rows: (4 - 15 - 6.4) / 3
    assert "its own over all its rows is +1.15%" in (out / "tables.md").read_text()
    paper = csv_rows(out)["HalfCheetah (MuJoCo)"]
    assert float(paper["paper_base_mean"]) == 12086.7 and paper["paper_table"] == "1"


def test_paper_data_is_the_papers_tables() -> None:
    """Each table's published average Improv. is the mean of its rows' printed Improv.: a row lost or
    mistyped in the transcription breaks it."""
    paper = report.load_paper()
    rows = paper[paper.environment != "Average"]
    assert rows.groupby("table").size().to_dict() == {1: 11, 2: 11, 3: 11, 4: 10}  # Table 4 has no online Ant
    for table, average in {1: 1.15, 2: 5.59, 3: -1.39, 4: -1.62}.items():
        assert round(rows[rows.table == table].improv_pct.mean(), 2) == average
        assert paper[(paper.table == table) & (paper.environment == "Average")].improv_pct.item() == average
    assert set(rows.environment) <= {f"{f} (MuJoCo)" for f in rundata.ONLINE_ORDER} | {
        f"{f} (D4RL)" for f in rundata.OFFLINE_ORDER
    }


@pytest.mark.parametrize(
    ("offline", "d4rl", "dataset", "name"),
    [
        (False, False, None, "Hopper (MuJoCo)"),
        (True, True, "/d/hopper_medium-v2.hdf5", "Hopper (D4RL)"),
        (True, True, "mujoco/hopper/medium-v0", "Hopper (D4RL)"),
        (True, True, "/d/hopper_medium_replay-v2.hdf5", "Hopper (D4RL medium-replay)"),
        (True, False, "/d/swimmer_expert.hdf5", "Hopper (offline expert, return)"),
        (True, True, "/d/my_data.hdf5", "Hopper (D4RL my_data)"),  # never guessed to be the paper's medium
        (True, True, "/d/hopper_random-v2.hdf5", "Hopper (D4RL random)"),  # D4RL's own random file
        (True, True, "mujoco/hopper/expert-v0", "Hopper (D4RL expert)"),
        # tools/make_d4rl_dataset.py's file: what the name adds after its quality is kept, so it is not D4RL's
        (True, True, "data/hopper_random-small.hdf5", "Hopper (D4RL random-small)"),
        (True, True, "/d/hopper_medium-small.hdf5", "Hopper (D4RL medium-small)"),  # nor the paper's medium
        (True, False, "data/pendulum_random-small.hdf5", "Hopper (offline random-small, return)"),
        (True, True, "data/hopper_medium-v10.hdf5", "Hopper (D4RL)"),  # a version of two digits
        (True, True, "data/hopper_random-small-v12.hdf5", "Hopper (D4RL random-small)"),
    ],
)
def test_row_names(offline: bool, d4rl: bool, dataset: str | None, name: str) -> None:
    assert rundata.row_name("Hopper", offline, d4rl, dataset) == name
    assert rundata.row_name("Pendulum", False, False, None) == "Pendulum (online)"


def test_command_line(grid: Path, tmp_path: Path) -> None:
    cmd = [sys.executable, str(ROOT / "tools" / "report.py"), str(grid), "--out", str(tmp_path / "out"),
           "--bootstrap-reps", "50"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[0].startswith("table TD3: 3 rows, 14 runs ->")
    (tmp_path / "file").write_text("")
    done = subprocess.run(cmd[:3] + ["--out", str(tmp_path / "file")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr == f"error: --out {tmp_path / 'file'} is a file, not a directory\n"


def test_a_task_whose_base_mean_is_negative_keeps_higher_scores_higher() -> None:
    """Normalized by a negative base mean, x / m put +SQT's better scores below base's (an IQM ratio of 0.76 where
    +SQT's IQM was the higher); (x - m) / |m| + 1 keeps the order, base at 1 on average."""
    row = rundata.Row("TD3", "HalfCheetah (MuJoCo)")
    for seed, (base, sqt) in enumerate([(-300.0, -200.0), (-280.0, -250.0)]):
        for side, final in ((row.base, base), (row.sqt, sqt)):
            side.append(rundata.Run(Path("x"), "TD3", side is row.sqt, row.env, False, False, seed, 10, 5, {},
                                    np.array([10]), np.array([final]), np.array([np.nan])))  # fmt: skip
    base, sqt = report.normalized_scores(row, window=1)
    assert base.mean() == pytest.approx(1.0) and (sqt > base).all()
    assert base.tolist() == pytest.approx([1 - 10 / 290, 1 + 10 / 290]) and sqt.tolist() == pytest.approx(
        [1 + 90 / 290, 1 + 40 / 290]
    )


def test_an_offline_run_without_a_d4rl_score_is_scored_by_its_return(tmp_path: Path) -> None:
    """An offline dataset without D4RL's reference scores: evaluations.csv's normalized_score is empty, so the row is
    the dataset's return row, scored by the return (30 x score here) and normalized by its base mean."""
    for seed, (base, sqt) in enumerate([(50, 55), (60, 65)], start=1):
        write_run(tmp_path / "runs", f"base/{seed}", base, seed=seed, offline=True, scored=False)
        write_run(tmp_path / "runs", f"sqt/{seed}", sqt, seed=seed, offline=True, scored=False, alpha=1.0)
    summary = run_report(tmp_path / "runs", tmp_path / "out")
    (row,) = summary["rows"]
    assert (row.env, row.offline, row.d4rl) == ("Hopper (offline medium, return)", True, False)
    record = csv_rows(tmp_path / "out")["Hopper (offline medium, return)"]
    assert (record["score"], float(record["base_mean"]), float(record["sqt_mean"])) == ("return", 1650.0, 1800.0)
    (offline,) = summary["aggregates"]
    # normalized by the base mean 1650, not by 100: +SQT 1650 / 1650 and 1950 / 1650, the IQM of two is their mean
    assert offline.group == "offline" and offline.values["iqm_sqt"][0] == pytest.approx(1800 / 1650, rel=1e-12)


def test_improvement_by_hand() -> None:
    """(SQT - base) / |base|: a negative base that +SQT raises is a positive Improv.; none for a base of 0 or NaN."""
    assert rundata.improvement(200.0, 250.0) == 25.0
    assert rundata.improvement(-200.0, -150.0) == 25.0 and rundata.improvement(-200.0, -250.0) == -25.0
    assert math.isnan(rundata.improvement(0.0, 5.0)) and math.isnan(rundata.improvement(math.nan, 5.0))


@pytest.mark.filterwarnings("error")  # scipy's precision-loss warning, on the side without spread, is not the user's
def test_welch_with_one_side_without_spread_still_has_its_interval() -> None:
    """Base 100, 100 (no spread), +SQT 110, 130: se = sqrt(0 + 200 / 2) = 10, Welch-Satterthwaite df = 100^2 /
    (100^2 / 1) = 1, so the interval is 20 +- t_0.975(1) * 10; only both sides without spread have none."""
    test = rundata.welch(np.array([100.0, 100.0]), np.array([110.0, 130.0]))
    half = scipy.stats.t.ppf(0.975, 1) * 10
    assert (test["diff"], test["df"]) == (20.0, pytest.approx(1.0, rel=1e-12))
    assert (test["low"], test["high"]) == (pytest.approx(20 - half, rel=1e-12), pytest.approx(20 + half, rel=1e-12))
    assert test["p"] == pytest.approx(2 * scipy.stats.t.sf(2.0, 1), rel=1e-12)
    assert rundata.welch(np.array([100.0, 100.0]), np.array([120.0, 120.0])) == "no spread over seeds: no interval"


def test_an_interval_with_0_at_an_end_holds_0_so_is_not_resolved() -> None:
    """Bold needs Welch's interval to exclude 0: [0, 10] and [-10, 0] hold it."""
    test = dict(diff=5.0, low=0.0, high=10.0, p=0.05, df=2.0)
    assert rundata.verdict(test) == "not resolved"
    assert rundata.verdict(test | dict(diff=-5.0, low=-10.0, high=0.0)) == "not resolved"
    assert rundata.verdict(test | dict(low=1e-9)) == "+SQT higher"
    assert rundata.verdict(test | dict(low=-10.0, high=-1e-9)) == "+SQT lower"


def test_a_resolved_loss_bolds_the_base_mean_and_not_the_improvement(tmp_path: Path) -> None:
    """+SQT 50, 60, 70 against base 100, 110, 120: Welch's interval -50 +- 22.7 excludes 0, so base's mean is the bold
    one and the negative Improv. (60 - 110) / 110 = -45.45% is not bold."""
    for seed, (base, sqt) in enumerate([(100, 50), (110, 60), (120, 70)], start=1):
        write_run(tmp_path / "runs", f"base/{seed}", base, seed=seed)
        write_run(tmp_path / "runs", f"sqt/{seed}", sqt, seed=seed, alpha=0.01)
    run_report(tmp_path / "runs", tmp_path / "out")
    assert md_rows(tmp_path / "out")[2] == "| Hopper (MuJoCo) | **110.0** ± 10.0 (n=3) | 60.0 ± 10.0 (n=3) | -45.5% |"
    assert csv_rows(tmp_path / "out")["Hopper (MuJoCo)"]["better"] == "base"


def test_bootstrap_intervals_are_the_percentiles_of_the_stratified_resamples() -> None:
    """The bootstrap written out by brute force: the same generator draws each task's base resamples, then each
    task's +SQT resamples; each resample's IQM is the trimmed mean of the resampled runs pooled over tasks, its P
    the mean over tasks of the share of resampled pairs +SQT wins (ties 1/2), its ratio IQM(+SQT) / IQM(base);
    each CI the 2.5th and 97.5th percentiles over resamples."""
    base = [np.array([1.0, 2.0, 3.0, 4.0]), np.array([5.0, 6.0])]
    sqt = [np.array([2.0, 2.0, 5.0]), np.array([4.0, 6.0, 8.0])]
    reps = 50
    values = report.bootstrap_aggregates(base, sqt, reps, seed=3)
    rng = np.random.default_rng(3)
    draws = [[rng.integers(0, len(x), size=(reps, len(x))) for x in side] for side in (base, sqt)]
    samples: dict[str, list[float]] = {"iqm_base": [], "iqm_sqt": [], "iqm_ratio": [], "p_improvement": []}
    for r in range(reps):
        b = [x[i[r]] for x, i in zip(base, draws[0], strict=True)]
        q = [x[i[r]] for x, i in zip(sqt, draws[1], strict=True)]
        iqm_b, iqm_q = (scipy.stats.trim_mean(np.concatenate(side), 0.25) for side in (b, q))
        shares = [
            np.mean([1.0 if u > v else 0.5 if u == v else 0.0 for u in x for v in y]) for x, y in zip(q, b, strict=True)
        ]
        for key, value in (("iqm_base", iqm_b), ("iqm_sqt", iqm_q), ("iqm_ratio", iqm_q / iqm_b),
                           ("p_improvement", np.mean(shares))):  # fmt: skip
            samples[key].append(value)
    for key, resampled in samples.items():
        low, high = np.percentile(resampled, [2.5, 97.5])
        assert values[key][1:] == (pytest.approx(low, rel=1e-12), pytest.approx(high, rel=1e-12)), key
    # constant tasks: every resample is the same, so every interval is its point
    values = report.bootstrap_aggregates([np.ones(3)], [np.full(3, 2.0)], reps, seed=0)
    assert values["iqm_ratio"] == (2.0, 2.0, 2.0) and values["iqm_base"] == (1.0, 1.0, 1.0)


def test_a_base_mean_of_zero_has_no_improvement_and_no_aggregate(tmp_path: Path) -> None:
    """Base finals -10 and 10 average 0: no Improv. (no division by 0) and no normalizer, so the row is named and
    left out of the aggregates; the other row stays in both."""
    for seed, (base, sqt) in enumerate([(-10, 5), (10, 15)], start=1):
        write_run(tmp_path / "runs", f"hopper/base/{seed}", base, seed=seed)
        write_run(tmp_path / "runs", f"hopper/sqt/{seed}", sqt, seed=seed, alpha=0.01)
    for seed, (base, sqt) in enumerate([(200, 180), (240, 200)], start=1):
        write_run(tmp_path / "runs", f"cheetah/base/{seed}", base, seed=seed, env_id="HalfCheetah-v5")
        write_run(tmp_path / "runs", f"cheetah/sqt/{seed}", sqt, seed=seed, env_id="HalfCheetah-v5", alpha=1.0)
    summary = run_report(tmp_path / "runs", tmp_path / "out")
    assert "TD3 on Hopper (MuJoCo): base mean final score is 0, left out of aggregates.md" in summary["warnings"]
    (online,) = summary["aggregates"]
    assert online.tasks == ["HalfCheetah (MuJoCo)"]
    rows = csv_rows(tmp_path / "out")
    assert (rows["Hopper (MuJoCo)"]["improv_pct"], float(rows["Hopper (MuJoCo)"]["base_mean"])) == ("", 0.0)
    assert rows["Average"]["rows_averaged"] == "1"
    assert float(rows["Average"]["improv_pct"]) == pytest.approx(-300 / 22, rel=1e-12)  # HalfCheetah's alone
    assert md_rows(tmp_path / "out")[3] == "| Hopper (MuJoCo) | 0.0 ± 14.1 (n=2) | 10.0 ± 7.1 (n=2) | — (base mean 0) |"
    # (std over seeds, ddof 1) Hopper alone: no row has an Improv. to average, though each side has its 2 seeds
    shutil.rmtree(tmp_path / "runs" / "cheetah")
    run_report(tmp_path / "runs", tmp_path / "hopper")
    assert md_rows(tmp_path / "hopper")[3] == "| Average (0 rows) |  |  | — (each row's base mean is 0) |"
