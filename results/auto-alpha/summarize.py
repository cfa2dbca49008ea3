"""The --alpha auto comparison's own table and figures, beside tools/report.py's: per environment and
arm (alpha 0, the paper's alpha, --alpha auto, and the step-size rows), the final return and Q-bias
(mean +- std over seeds), and the controller's alpha and measured bias over the run (from each
run's TensorBoard events). Reads run directories only, as the tools do.

    python results/auto-alpha/summarize.py SWEEP_DIR --out results/auto-alpha
"""

from __future__ import annotations

import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402


def arm_of(run: Path, config: dict) -> str:
    alpha = config["args"]["alpha"]
    if alpha == "auto":
        step = config["args"].get("auto_step", 0.2)
        return "auto" if step == 0.2 else f"auto, step {step:g}"
    return "alpha 0" if alpha == 0 else f"paper alpha ({alpha:g})"


def scalars(run: Path, tag: str) -> tuple[np.ndarray, np.ndarray]:
    acc = EventAccumulator(str(run), size_guidance={"scalars": 0})
    acc.Reload()
    if tag not in acc.Tags()["scalars"]:
        return np.zeros(0), np.zeros(0)
    events = acc.Scalars(tag)
    return np.array([e.step for e in events]), np.array([e.value for e in events])


def main(sweep: Path, out: Path) -> None:
    runs = defaultdict(list)  # (env, arm) -> [(seed, run dir, rows)]
    for config_path in sorted(sweep.rglob("config.json")):
        run = config_path.parent
        config = json.loads(config_path.read_text())
        rows = list(csv.DictReader((run / "evaluations.csv").open()))
        if not rows or int(rows[-1]["step"]) != config["args"]["total_timesteps"]:
            print(f"{run}: unfinished, left out", file=sys.stderr)
            continue
        runs[(config["args"]["env_id"], arm_of(run, config))].append((config["args"]["seed"], run, rows))
    out.mkdir(parents=True, exist_ok=True)
    envs = sorted({env for env, _ in runs})
    arms = sorted({arm for _, arm in runs}, key=lambda a: (not a.startswith("alpha 0"), not a.startswith("paper"), a))
    lines = ["| environment | arm | seeds | final return | final Q-bias | alpha at the end |",
             "|---|---|---:|---:|---:|---:|"]  # fmt: skip
    fig, axes = plt.subplots(2, len(envs), figsize=(4.5 * len(envs), 6), squeeze=False)
    for col, env in enumerate(envs):
        for arm in arms:
            members = sorted(runs.get((env, arm), []))
            if not members:
                continue
            final = np.array([float(rows[-1]["return_mean"]) for _, _, rows in members])
            bias = np.array([float(rows[-1]["q_estimate"]) - float(rows[-1]["mc_return"]) if rows[-1]["q_estimate"]
                             else np.nan for _, _, rows in members])  # fmt: skip
            alphas = [rows[-1].get("alpha", "") for _, _, rows in members]
            returns = f"{final.mean():,.1f} +- {final.std(ddof=1):,.1f}"
            biases = f"{np.nanmean(bias):+,.1f} +- {np.nanstd(bias, ddof=1):,.1f}"
            lines.append(f"| {env} | {arm} | {len(members)} | {returns} | {biases} | {', '.join(alphas)} |")
            if arm.startswith("auto"):
                for seed, run, _ in members:
                    for row, tag in ((0, "auto_alpha/alpha"), (1, "auto_alpha/bias")):
                        steps, values = scalars(run, tag)
                        label = f"{arm}, seed {seed}" if row == 0 else None
                        axes[row][col].plot(steps, values, lw=1.2, marker=".", ms=3, label=label)
        axes[0][col].set_title(env)
        axes[0][col].set_ylabel("alpha (the controller's)")
        axes[1][col].set_ylabel("measured bias: Q - return")
        axes[1][col].axhline(0.0, color="0.5", lw=0.8)
        axes[1][col].set_xlabel("environment steps")
        axes[0][col].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "alpha_trajectories.png", dpi=100)
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"-> {out / 'summary.md'}, {out / 'alpha_trajectories.png'}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[sys.argv.index("--out") + 1]) if "--out" in sys.argv else Path("."))
