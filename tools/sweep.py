"""Sweeps: the paper's experiment grids (Tables 1-4), or any grid of scripts x environments or
datasets x alphas x seeds, on this machine or a Ray cluster, resumable. Every run is its script as a
subprocess (`python td3_sqt.py ... --torch-threads 1`), one Ray task with one CPU each.

    python tools/sweep.py --preset paper-online --seeds 1 2 3 4 5        # Tables 1-4, online part
    python tools/sweep.py --preset paper-offline --d4rl-dir ~/d4rl        # the D4RL rows
    python tools/sweep.py --scripts td3 td7 --env-ids Hopper-v5 Walker2d-v5 --alphas paper 0 \\
        --seeds 1 2 3 -- --total-timesteps 300000                        # any grid; after -- to every run
    python tools/sweep.py --preset smoke                                  # try the machinery (1-2 minutes)
    python tools/sweep.py ... --address auto       # join a running Ray cluster (`ray start --head`)
    python tools/sweep.py ... --dry-run            # print the runs and their commands, run nothing

Each run has a stable directory `<out>/<script>/<env or dataset>/alpha_<a>/seed_<s>/`, its log in
`<out>/logs/` and its state in `<out>/sweep.json`, so the same command again skips finished runs,
continues interrupted ones from their checkpoint (`--resume`) and restarts the rest. See docs/sweeps.md.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

import cli
import tyro

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {"td3": "td3_sqt.py", "td7": "td7_sqt.py", "maxmin": "maxmin_sqt.py", "redq": "redq_sqt.py"}

# The paper's Tables 1-4, read from the repository's one transcription of them (report.py reads it
# too): per script, its table's online rows as Gymnasium's v5 environments (seven MuJoCo tasks; Table 4,
# REDQ, has no Ant) and its offline rows as D4RL "medium" dataset families, in the table's order.
PAPER_TABLES = Path(__file__).with_name("paper_tables.csv")


def paper_grid() -> tuple[dict[str, tuple[str, ...]], dict[str, tuple[str, ...]], dict[str, str]]:
    """(script -> online environment ids, script -> offline dataset families, family -> environment id)."""
    online: dict[str, list[str]] = {}
    offline: dict[str, list[str]] = {}
    env_ids: dict[str, str] = {}
    with open(PAPER_TABLES, newline="") as f:
        for row in csv.DictReader(line for line in f if not line.startswith("#")):
            family, _, setting = row["environment"].partition(" (")
            script = row["algorithm"].lower()
            if setting == "MuJoCo)":
                online.setdefault(script, []).append(f"{family}-v5")
            elif setting == "D4RL)":
                offline.setdefault(script, []).append(family.lower())
                env_ids[family.lower()] = f"{family}-v5"
    return ({s: tuple(e) for s, e in online.items()}, {s: tuple(e) for s, e in offline.items()}, env_ids)


PAPER_ONLINE, PAPER_OFFLINE_ROWS, PAPER_OFFLINE = paper_grid()
D4RL_FILE = "{}_medium-v2.hdf5"  # D4RL's own names (d4rl.qlearning_dataset downloads these)
MINARI_ID = "mujoco/{}/medium-v0"
PAPER_STEPS = 1_000_000  # "We ran all algorithms and environments with 1e6 iterations" (Section 5)
PAPER_SEEDS = (1, 2, 3, 4, 5)  # "averaged over 5 seeds"
BASE_AND_SQT = ("paper", "0")  # each table compares the algorithm with (paper's alpha) and without SQT

# Flags the sweep sets on every run itself; after `--` they would contradict the grid.
SWEEP_FLAGS = {"--env-id": "--env-ids", "--dataset": "--datasets", "--offline": "--datasets",
               "--seed": "--seeds", "--alpha": "--alphas", "--run-dir": "--out", "--resume": "--out",
               "--torch-threads": "one CPU per run"}  # fmt: skip
PROBE_TIMEOUT_S = 5.0  # TCP check of --address: Ray itself retries an unreachable address for minutes
STOP_TIMEOUT_S = 600.0  # how long a stopped run may take to write its checkpoint (Humanoid's buffer: 2.8 GB)
STATES = ("pending", "running", "done", "failed", "interrupted")


class SweepError(Exception):
    """Bad input: one line on stderr, exit code 2, before any run starts."""


def plural(n: float, word: str) -> str:
    """`1 run`, `16 runs`, `1 CPU`: every count the sweep prints (Ray counts resources in floats)."""
    text = f"{n:g}" if isinstance(n, float) else str(n)
    return f"{text} {word}" if n == 1 else f"{text} {word}s"


@dataclass(frozen=True)
class Preset:
    """A ready-made grid: per script, its online environments or offline datasets (dataset families
    here, made into files or Minari ids by --d4rl-dir / --minari), and the arguments every run gets."""

    online: dict[str, tuple[str, ...]] = field(default_factory=dict)
    offline: dict[str, tuple[str, ...]] = field(default_factory=dict)
    seeds: tuple[int, ...] = PAPER_SEEDS
    alphas: tuple[str, ...] = BASE_AND_SQT
    args: tuple[str, ...] = ()
    script_args: dict[str, tuple[str, ...]] = field(default_factory=dict)


PRESETS = {
    "paper-online": Preset(online=PAPER_ONLINE, args=("--total-timesteps", str(PAPER_STEPS))),
    "paper-offline": Preset(offline=PAPER_OFFLINE_ROWS, args=("--total-timesteps", str(PAPER_STEPS))),
    # A few hundred steps of every script with SQT switched on mid-run, at the test suite's small sizes.
    "smoke": Preset(
        online={s: ("Hopper-v5",) for s in SCRIPTS}, seeds=(1, 2),
        args=("--total-timesteps", "300", "--learning-starts", "100", "--t-switch", "200", "--eval-freq", "100",
              "--eval-episodes", "1"),
        script_args={"td3": ("--batch-size", "64"),
                     "td7": ("--hidden-dim", "32", "--zs-dim", "32", "--batch-size", "32"),
                     "maxmin": ("--batch-size", "32"),
                     "redq": ("--batch-size", "32", "--num-q", "5", "--utd-ratio", "2")},
    ),
}  # fmt: skip


@dataclass
class Args:
    """Run a grid of the SQT scripts (scripts x environments or datasets x alphas x seeds) on this machine
    or a Ray cluster. Arguments after `--` go to every run. The same command again resumes the sweep."""

    preset: str | None = None
    """a ready-made grid: paper-online (Tables 1-4, MuJoCo), paper-offline (Tables 1-4, D4RL medium),
    smoke (every script on Hopper-v5, 2 seeds, 300 steps)"""
    # A help_behavior_hint where None means a default of its own (tyro would print "(default: None)").
    scripts: Annotated[tuple[str, ...] | None, tyro.conf.arg(help_behavior_hint="(default: all four)")] = None
    """td3 td7 maxmin redq; with a preset, the part of it to run"""
    env_ids: tuple[str, ...] | None = None
    """online environments, e.g. Hopper-v5 Walker2d-v5 (Hopper: its latest version); with a preset, the part to run"""
    datasets: tuple[str, ...] | None = None
    """offline datasets: D4RL HDF5 files, Minari dataset ids or Minari dataset directories"""
    d4rl_dir: str | None = None
    """paper-offline: the folder holding walker2d_medium-v2.hdf5, ant_medium-v2.hdf5, halfcheetah_... , hopper_..."""
    minari: bool = False
    """paper-offline: the Minari datasets mujoco/<env>/medium-v0 instead of D4RL files"""
    alphas: Annotated[tuple[str, ...] | None, tyro.conf.arg(help_behavior_hint="(default: paper 0)")] = None
    """`paper` (Table 6's value: no --alpha passed), `auto` (--alpha auto) and numbers (0: the base algorithm)"""
    seeds: Annotated[tuple[int, ...] | None, tyro.conf.arg(help_behavior_hint="(default: 1 2 3 4 5; smoke: 1 2)")] = (
        None
    )
    """seeds of every setting (five, as the paper)"""
    address: str | None = None
    """a running Ray cluster: auto, host:port or ray://host:port; None starts a local Ray on this machine"""
    max_parallel: int | None = None
    """at most this many runs at once; None: as many as the cluster has CPUs (and GPUs for --gpus-per-run)"""
    gpus_per_run: float = 0.0
    """GPUs each run reserves (fractions share one); 0: runs are CPU runs and see no GPU"""
    retries: int = 1
    """times a failed run is started again before it is reported failed"""
    out: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: sweeps/<preset>, or sweeps/grid)")] = None
    """the sweep's directory (on a cluster: a path every node shares)"""
    dry_run: bool = False
    """print the runs, what each would do and its command; run nothing"""
    verbose: bool = False
    """show Ray's own messages as it starts and stops (hidden by default: its log lines, e.g. the
    authentication token it writes, and the output of the Ray processes it starts here)"""


# ---------------------------------------------------------------------------------------------
# The grid
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Setting:
    """One row of a table: an online environment, or an offline dataset (with the environment it is
    evaluated on, where known)."""

    name: str  # its directory: Hopper-v5, hopper_medium-v2, mujoco_hopper_medium-v0
    env_id: str | None
    dataset: str | None = None

    def flags(self) -> list[str]:
        if self.dataset is None:
            return ["--env-id", str(self.env_id)]
        return ["--offline", "--dataset", self.dataset]


@dataclass(frozen=True)
class Run:
    """One grid point: a script on a setting with one alpha and one seed."""

    script: str
    setting: Setting
    alpha: str  # "paper" or a canonical number ("0", "0.5")
    seed: int
    extra: tuple[str, ...]  # the preset's arguments and the pass-through ones

    @property
    def name(self) -> str:
        return f"{self.script}/{self.setting.name}/alpha_{self.alpha}/seed_{self.seed}"

    def args(self) -> list[str]:
        """The script's arguments, less the run directory: what makes this run this run."""
        alpha = [] if self.alpha == "paper" else ["--alpha", self.alpha]
        return [*self.setting.flags(), "--seed", str(self.seed), *alpha, "--torch-threads", "1", *self.extra]

    def requested_steps(self) -> int | None:
        value = flag_value(self.extra, "--total-timesteps")
        try:  # as the script reads it: `1_000` is 1000 (what is no integer, the script refuses in one line)
            return None if value is None else int(value)
        except ValueError:
            return None


def flag_name(token: str) -> str:
    """`--total_timesteps=5` -> `--total-timesteps`: tyro accepts both spellings and the `=` form."""
    return token.split("=", 1)[0].replace("_", "-") if token.startswith("--") else token


def flag_value(tokens: tuple[str, ...] | list[str], flag: str) -> str | None:
    """The last value given to `flag` in `tokens` (the one tyro keeps), or None."""
    value = None
    for i, token in enumerate(tokens):
        if flag_name(token) == flag:
            if "=" in token:
                value = token.split("=", 1)[1]
            elif i + 1 < len(tokens):
                value = tokens[i + 1]
    return value


def merge_args(preset_args: tuple[str, ...], user_args: tuple[str, ...]) -> tuple[str, ...]:
    """The preset's `--flag value` pairs, less those the user gives after `--`, then the user's."""
    given = {flag_name(t) for t in user_args if t.startswith("--")}
    kept: list[str] = []
    for flag, value in zip(preset_args[::2], preset_args[1::2], strict=True):
        if flag not in given:
            kept += [flag, value]
    return (*kept, *user_args)


def canonical_alpha(value: str) -> str:
    """`paper`, `auto` (the scripts' --alpha auto), or the number as the directory and the flag
    spell it: 0, 0.5, 1e-05 (exact: repr)."""
    if value in ("paper", "auto"):
        return value
    try:
        alpha = float(value)
    except ValueError:
        raise SweepError(f"--alphas takes `paper`, `auto` or numbers >= 0, got {value!r}") from None
    if not (math.isfinite(alpha) and alpha >= 0):
        raise SweepError(f"--alphas takes `paper`, `auto` or numbers >= 0, got {value!r}")
    return str(int(alpha)) if alpha.is_integer() else repr(alpha)


def no_duplicates(flag: str, values: list) -> None:
    seen = set()
    for value in values:
        if value in seen:
            raise SweepError(f"{flag} lists {value} twice")
        seen.add(value)


def canonical_script(name: str) -> str:
    short = name.removesuffix(".py").removesuffix("_sqt")
    if short not in SCRIPTS:
        raise SweepError(f"unknown script {name!r} (choose from {', '.join(SCRIPTS)})")
    return short


def resolve_env_id(env_id: str) -> str:
    """The id checked against Gymnasium's registry, as the scripts record it: one without its version (`Hopper`)
    is the latest one gymnasium.make takes (`Hopper-v5`), so its runs are named and found as that one's. A
    `mymodule:MyEnv-v0` imports mymodule first, as gymnasium.make does, and keeps its prefix."""
    import importlib

    import gymnasium as gym
    from gymnasium.envs.registration import find_highest_version, get_env_id, parse_env_id

    module, colon, env_name = env_id.rpartition(":")
    try:
        if module:
            importlib.import_module(module)
        namespace, name, version = parse_env_id(env_name)
        latest = find_highest_version(namespace, name) if version is None else None
        resolved = env_name if latest is None else get_env_id(namespace, name, latest)
        gym.spec(resolved)
    except ImportError as err:  # the runs import it too: it must be on their PYTHONPATH (docs/sweeps.md)
        raise SweepError(f"--env-ids {env_id}: cannot import {module} ({err})") from None
    except gym.error.Error as err:
        raise SweepError(f"unknown environment id {env_id!r} ({err})") from None
    return f"{module}{colon}{resolved}"


def minari_root() -> Path:
    """Where Minari keeps local datasets (the rule of minari.storage.get_dataset_path)."""
    return Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))


def dataset_setting(dataset: str, env_id: str | None = None) -> Setting:
    """A --datasets entry as a setting, checked to exist here (the scripts read the same rules:
    a file, a Minari dataset directory, or a Minari id under $MINARI_DATASETS_PATH; nothing downloads)."""
    path = Path(dataset).expanduser()
    if path.is_file() or path.is_dir():
        resolved = str(path.resolve())
        name = path.stem if path.is_file() else path.resolve().name
        if env_id is None and path.is_file():
            family = path.name.lower().split("_")[0].split("-")[0]
            env_id = PAPER_OFFLINE.get(family)
        return Setting(name=name, env_id=env_id, dataset=resolved)
    if path.suffix in (".hdf5", ".h5"):
        raise SweepError(f"dataset file {dataset} does not exist")
    if not (minari_root() / dataset / "data").is_dir():
        raise SweepError(f"dataset {dataset!r} is neither a file, a directory, nor a Minari dataset under "
                         f"{minari_root()} (download it with `minari download {dataset}`)")  # fmt: skip
    return Setting(name=dataset.replace("/", "_"), env_id=env_id, dataset=dataset)


@dataclass
class Grid:
    runs: list[Run]
    preset: str | None
    scripts: list[str]
    settings: dict[str, list[str]]  # script -> its settings' names
    alphas: list[str]
    seeds: list[int]
    extra: list[str]  # the pass-through arguments as given
    out: Path


def preset_env_ids(preset: Preset, script: str) -> list[str]:
    """The environment ids of a preset's settings for `script` (an offline row's: the one it is evaluated on)."""
    return [*preset.online.get(script, ()), *(PAPER_OFFLINE[family] for family in preset.offline.get(script, ()))]


def preset_settings(args: Args, preset: Preset, script: str, env_ids: list[str]) -> list[Setting]:
    """The preset's settings for `script`, only those on `env_ids` when given: only their datasets must exist."""
    settings = [Setting(name=env, env_id=env) for env in preset.online.get(script, ()) if not env_ids or env in env_ids]
    try:
        for family in preset.offline.get(script, ()):
            env_id = PAPER_OFFLINE[family]
            if env_ids and env_id not in env_ids:
                continue
            if args.minari:
                settings.append(dataset_setting(MINARI_ID.format(family), env_id))
            else:
                settings.append(dataset_setting(str(Path(str(args.d4rl_dir)).expanduser() / D4RL_FILE.format(family)),
                                                env_id))  # fmt: skip
    except SweepError as err:  # a first download is one dataset: say how to sweep what is there
        if env_ids:
            raise
        raise SweepError(f"{err}; --env-ids runs only the datasets you have (e.g. --env-ids Hopper-v5)") from None
    return settings


def expand(args: Args, extra: list[str]) -> Grid:
    """Check every input and list the grid's runs, in the order they start: settings outermost, so the
    first finished runs cover every table a little (and the seeds of one setting end close together)."""
    if args.preset is not None and args.preset not in PRESETS:
        raise SweepError(f"unknown preset {args.preset!r} (choose from {', '.join(PRESETS)})")
    preset = PRESETS.get(args.preset) if args.preset else None
    if args.retries < 0:
        raise SweepError(f"--retries must be >= 0, got {args.retries}")
    if args.max_parallel is not None and args.max_parallel < 1:
        raise SweepError(f"--max-parallel must be >= 1, got {args.max_parallel}")
    if not (math.isfinite(args.gpus_per_run) and args.gpus_per_run >= 0):
        raise SweepError(f"--gpus-per-run must be >= 0, got {args.gpus_per_run}")
    if args.gpus_per_run > 1 and not args.gpus_per_run.is_integer():
        raise SweepError(f"--gpus-per-run above 1 must be a whole number (Ray's rule), got {args.gpus_per_run}")
    for token in extra:
        if flag_name(token) in SWEEP_FLAGS:
            raise SweepError(f"{flag_name(token)} after -- : the sweep sets it for each run "
                             f"({SWEEP_FLAGS[flag_name(token)]})")  # fmt: skip
    needs_data = preset is not None and bool(preset.offline)
    if (args.d4rl_dir is not None or args.minari) and not needs_data:
        raise SweepError("--d4rl-dir and --minari choose the datasets of --preset paper-offline")
    if needs_data and args.d4rl_dir is not None and args.minari:
        raise SweepError(f"--preset {args.preset} takes one source of datasets: --d4rl-dir DIR or --minari, not both")
    if needs_data and args.d4rl_dir is None and not args.minari:
        raise SweepError(f"--preset {args.preset} needs --d4rl-dir DIR (D4RL files) or --minari (Minari ids)")
    if preset is not None and args.datasets:
        raise SweepError(f"--datasets makes a grid of its own; --preset {args.preset} has its datasets")

    scripts = [canonical_script(s) for s in args.scripts] if args.scripts else list(SCRIPTS)
    no_duplicates("--scripts", scripts)
    alphas = [canonical_alpha(a) for a in (args.alphas or (preset.alphas if preset else BASE_AND_SQT))]
    no_duplicates("--alphas", alphas)
    seeds = list(args.seeds or (preset.seeds if preset else PAPER_SEEDS))
    no_duplicates("--seeds", seeds)
    for seed in seeds:
        if not 0 <= seed < 2**32:
            raise SweepError(f"--seeds must be in [0, 2**32), got {seed}")
    env_ids = list(args.env_ids or [])
    no_duplicates("--env-ids", env_ids)
    given: dict[str, str] = {}  # resolved -> as given
    for env_id in env_ids:
        resolved = resolve_env_id(env_id)
        if resolved in given:
            raise SweepError(f"--env-ids lists {resolved} twice ({given[resolved]} and {env_id})")
        given[resolved] = env_id
    env_ids = list(given)

    per_script: dict[str, list[Setting]] = {}
    if preset is not None:
        known = sorted({env_id for script in scripts for env_id in preset_env_ids(preset, script)})
        for env_id in env_ids:
            if env_id not in known:
                raise SweepError(
                    f"{env_id} is not in --preset {args.preset} for {' '.join(scripts)} (its ids: {', '.join(known)})"
                )
        # Narrowed to --env-ids before the datasets are checked: those left out need not be here.
        per_script = {script: preset_settings(args, preset, script, env_ids) for script in scripts}
        preset_args = preset.args
    else:
        datasets = list(args.datasets or [])
        no_duplicates("--datasets", datasets)
        settings = [Setting(name=e.replace("/", "_").replace(":", "_"), env_id=e) for e in env_ids]
        settings += [dataset_setting(d) for d in datasets]
        if not settings:
            raise SweepError("nothing to run: give --preset, or --env-ids and/or --datasets")
        no_duplicates("--env-ids/--datasets (as directory names)", [s.name for s in settings])
        per_script = {script: settings for script in scripts}
        preset_args = ()

    order = list(dict.fromkeys(s for script in SCRIPTS if script in per_script for s in per_script[script]))
    runs = []
    for setting in order:
        for script in scripts:
            if setting not in per_script[script]:
                continue
            script_extra = merge_args((*preset_args, *(preset.script_args.get(script, ()) if preset else ())),
                                      tuple(extra))  # fmt: skip
            runs += [Run(script, setting, alpha, seed, script_extra) for alpha in alphas for seed in seeds]
    out = Path(args.out or f"sweeps/{args.preset or 'grid'}").expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out} is a file, not a directory")
    return Grid(runs=runs, preset=args.preset, scripts=scripts,
                settings={s: [x.name for x in per_script[s]] for s in scripts},
                alphas=alphas, seeds=seeds, extra=list(extra), out=out)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# A run's directory: what the scripts write tells where the run stands
# ---------------------------------------------------------------------------------------------
@dataclass
class RunStatus:
    files: bool  # the directory holds anything
    last_step: int | None  # the last complete row of evaluations.csv
    total_steps: int | None  # config.json's args.total_timesteps
    checkpoint: bool  # checkpoint.pt: the script can --resume it

    def finished(self, requested: int | None) -> bool:
        """The contract with the scripts: a run is finished when evaluations.csv's last row is at
        config.json's total_timesteps (and that is at least what the sweep asks for now)."""
        return (self.total_steps is not None and self.last_step == self.total_steps
                and (requested is None or self.total_steps >= requested))  # fmt: skip


def read_status(run_dir: Path) -> RunStatus:
    files = run_dir.is_dir() and any(run_dir.iterdir())
    last_step = total = None
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        total = int(json.loads((run_dir / "config.json").read_text())["args"]["total_timesteps"])
    try:
        rows = (run_dir / "evaluations.csv").read_text().split("\n")[:-1]  # a row cut by a kill is no row
        last_step = int(rows[-1].split(",")[0]) if len(rows) > 1 else None
    except (OSError, ValueError, IndexError):
        pass
    return RunStatus(files, last_step, total, (run_dir / "checkpoint.pt").is_file())


def plan(run: Run, status: RunStatus, resumable: bool = True) -> str:
    """done, new (nothing there), resume (a checkpoint to continue from) or restart (outputs but no
    checkpoint, or one the script refused to resume: removed and started again from step 0)."""
    if status.finished(run.requested_steps()):
        return "done"
    if status.checkpoint and resumable:
        return "resume"
    return "restart" if status.files else "new"


def command(run: Run, run_dir: Path, action: str, status: RunStatus) -> list[str]:
    """The script's command line (after `python`) for this action."""
    if action == "resume":  # the settings come from the run's own config.json (the scripts' --resume)
        wanted = run.requested_steps()
        extend = [] if wanted is None or (status.total_steps or 0) >= wanted else ["--total-timesteps", str(wanted)]
        return [SCRIPTS[run.script], "--resume", str(run_dir), *extend]
    return [SCRIPTS[run.script], *run.args(), "--run-dir", str(run_dir)]


# ---------------------------------------------------------------------------------------------
# sweep.json
# ---------------------------------------------------------------------------------------------
def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def write_json_atomic(path: Path, data: dict) -> None:
    """A temporary file, fsync, rename: a reader (or a crash) sees the old file or the new one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_sweep(out: Path) -> dict:
    path = out / "sweep.json"
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
        assert isinstance(data.get("runs"), dict)
        return data
    except (OSError, ValueError, AssertionError):
        raise SweepError(f"{path} is not a sweep's record; give another --out") from None


def check_pass_through(grid: Grid, previous: dict) -> None:
    """The arguments after `--`, checked by each script before any run starts (with `--help` after them, the
    script checks its flags and exits): a mistyped flag or a value that is no number is its one line here,
    not a failure of every run. The checks that need the environment or the data stay the runs' own."""
    if not grid.extra:
        return
    firsts: dict[str, Run] = {}
    recorded = previous.get("runs", {})  # started before with these arguments (check_same_runs): checked then
    for run in grid.runs:  # the first run of each script that is to start for the first time
        if run.name not in recorded and plan(run, read_status(grid.out / run.name)) != "done":
            firsts.setdefault(run.script, run)
    checks = {script: subprocess.Popen([sys.executable, SCRIPTS[script], *run.args(), "--help"], cwd=ROOT,
                                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
              for script, run in firsts.items()}  # fmt: skip
    for script, check in checks.items():
        said = [line for line in check.communicate(timeout=300)[1].splitlines() if line.startswith("error: ")]
        if check.returncode != 0:
            why = said[-1][len("error: ") :] if said else f"exit code {check.returncode}"
            raise SweepError(f"{SCRIPTS[script]} refuses the arguments after --: {why}")


def check_same_runs(grid: Grid, previous: dict) -> None:
    """A run directory already made by this sweep must be the same run: same arguments, save a longer
    --total-timesteps (which extends it)."""

    def key(args: list[str]) -> list[str]:
        out, skip = [], False
        for token in args:
            if skip:
                skip = False
            elif flag_name(token) == "--total-timesteps":
                skip = "=" not in token
            else:
                out.append(token)
        return out

    for run in grid.runs:
        old = previous.get("runs", {}).get(run.name)
        changed = old and old.get("args") is not None and key(shlex.split(old["args"])) != key(run.args())
        if changed and read_status(grid.out / run.name).files:
            raise SweepError(f"{grid.out / run.name} was run with other arguments (then: {old['args']}; now: "
                             f"{shlex.join(run.args())}); give the same arguments or another --out")  # fmt: skip


class Record:
    """sweep.json: the grid, the command, and every run's state, attempts, exit code and log, rewritten
    atomically whenever a run changes."""

    def __init__(self, grid: Grid, previous: dict, argv: list[str]):
        self.path = grid.out / "sweep.json"
        self.data: dict[str, Any] = {
            "command": shlex.join(["python", "tools/sweep.py", *argv]),
            "started": now(),
            "updated": None,
            "status": "running",
            "out": str(grid.out),
            "grid": {
                "preset": grid.preset,
                "scripts": grid.scripts,
                "settings": grid.settings,
                "alphas": grid.alphas,
                "seeds": grid.seeds,
                "pass_through": grid.extra,
                "runs": len(grid.runs),
            },  # fmt: skip
            "ray": None,
            "summary": None,
            # Runs of earlier invocations that this grid leaves out keep their record.
            "runs": dict(previous.get("runs", {})),
        }

    def set_run(self, run: Run, **fields: Any) -> dict:
        entry = self.data["runs"].setdefault(run.name, {
            "script": run.script, "setting": run.setting.name, "env_id": run.setting.env_id,
            "dataset": run.setting.dataset, "alpha": run.alpha, "seed": run.seed, "dir": run.name,
            "log": f"logs/{run.name}.log", "attempts": 0})  # fmt: skip
        entry["args"] = shlex.join(run.args())
        entry.update(fields)
        return entry

    def write(self) -> None:
        self.data["updated"] = now()
        write_json_atomic(self.path, self.data)


# ---------------------------------------------------------------------------------------------
# One run, inside a Ray task
# ---------------------------------------------------------------------------------------------
# On Linux the script is started through a small launcher that asks the kernel to SIGTERM it if the
# Ray worker dies (a second Ctrl-C, a lost driver): no orphan keeps training into the run's directory.
# (Ray 2.61 SIGKILLs a dead driver's task processes first: no checkpoint then, docs/sweeps.md.) It also
# takes the run's lock file, which the script holds until it exits however it ends, so that a retry
# waits for an orphan still writing its checkpoint (`orphan_running`). preexec_fn is not safe in a
# multi-threaded Ray worker; exec is.
LAUNCHER = """
import ctypes, fcntl, os, signal, sys
ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # 1: PR_SET_PDEATHSIG
os.getppid() == int(sys.argv[1]) or sys.exit(143)  # the worker died before prctl
lock = os.open(sys.argv[2], os.O_WRONLY | os.O_CREAT)
try:
    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
except OSError:  # held by a lingering process, or a filesystem without locks: the run goes on regardless
    pass
os.set_inheritable(lock, True)
os.execv(sys.executable, [sys.executable, *sys.argv[3:]])
"""


def lock_path(log: Path) -> Path:
    return log.with_suffix(".lock")


def orphan_running(log: Path) -> bool:
    """Whether an earlier attempt's script, its Ray worker dead, still runs (it holds the run's lock file)."""
    if not sys.platform.startswith("linux") or not lock_path(log).exists():
        return False
    import fcntl

    with open(lock_path(log), "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        except OSError:  # no locks on this filesystem: nothing to tell
            return False
        fcntl.flock(f, fcntl.LOCK_UN)
    return False


def run_task(argv: list[str], cwd: str | None, log: str, env: dict[str, str], header: str) -> dict:
    """Run `python <argv>` with its output in `log`; on cancellation (the sweep stopping) SIGTERM it so
    it checkpoints, and wait for it. Returns its exit code and whether it was stopped."""
    start = time.time()
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # a sweep started in the background (`sweep.py &`):
        signal.signal(signal.SIGINT, signal.default_int_handler)  # ray.cancel's interrupt needs a Python handler
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **env}
    launch = ["-c", LAUNCHER, str(os.getpid()), str(lock_path(Path(log)))] if sys.platform.startswith("linux") else []
    interrupted = False
    with open(log, "a") as log_file:
        log_file.write(f"=== {header} on {socket.gethostname()} at {now()}\n=== python {shlex.join(argv)}\n")
        log_file.flush()
        proc = subprocess.Popen([sys.executable, *launch, *argv], cwd=cwd, env=full_env, stdout=log_file,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
        try:
            while True:  # poll, so the KeyboardInterrupt of ray.cancel is raised between waits
                try:
                    code = proc.wait(timeout=1.0)
                    break
                except subprocess.TimeoutExpired:
                    pass
        except KeyboardInterrupt:
            interrupted = True
            proc.send_signal(signal.SIGTERM)
            try:
                code = proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait()
        log_file.write(f"=== exit code {code} after {time.time() - start:.1f} s\n")
    import ray

    return {
        "exit_code": code,
        "interrupted": interrupted,
        "node": socket.gethostname(),
        "node_id": ray.get_runtime_context().get_node_id(),  # hosts can share a name; Ray's nodes cannot
        "wall_s": round(time.time() - start, 1),
    }


# ---------------------------------------------------------------------------------------------
# Ray
# ---------------------------------------------------------------------------------------------
class Stop(Exception):
    """Ctrl-C or SIGTERM to the sweep: stop the runs cleanly."""


def probe(address: str) -> None:
    """A quick TCP connect to host:port; Ray's own client retries an unreachable address for minutes."""
    if address == "auto":
        return
    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise SweepError(f"--address must be auto, host:port or ray://host:port, got {address!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=PROBE_TIMEOUT_S).close()
    except OSError as err:
        reason = err.strerror or str(err) or type(err).__name__
        raise SweepError(f"cannot reach a Ray cluster at {address}: {reason.lower()}") from None


def one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 300 else text[:297] + "..."


@contextlib.contextmanager
def ray_output(verbose: bool):
    """Without --verbose, what Ray writes to this process's stdout and stderr while it starts or stops
    goes to a temporary file: its C++ core logs past Python's logging level, and the Ray processes it
    starts here inherit these descriptors for their whole lives."""
    if verbose:
        yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            for fd, copy in zip((1, 2), saved, strict=True):
                os.dup2(copy, fd)
                os.close(copy)


def init(ray: Any, args: Args, grid: Grid) -> None:
    """ray.init as the sweep needs it; its own log lines at Ray's default level only with --verbose."""
    import logging

    level = logging.INFO if args.verbose else logging.ERROR
    if args.address is None:  # the cores this process may use (a cluster job's share of a node), not the node's
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        ray.init(address="local", num_cpus=cpus, include_dashboard=False, logging_level=level,
                 log_to_driver=False)  # fmt: skip
    else:
        excludes = [".git", ".venv*", "runs/", "sweeps/", "__pycache__"]
        if grid.out.is_relative_to(ROOT):
            excludes.append(f"/{grid.out.relative_to(ROOT)}/")
        ray.init(address=args.address, logging_level=level, log_to_driver=False,
                 runtime_env={"working_dir": str(ROOT), "excludes": excludes})  # fmt: skip


def connect(args: Args, grid: Grid) -> tuple[Any, bool, dict]:
    """ray.init: a new local Ray on loopback without --address, else the cluster, with this project as
    the runtime environment's working directory. Returns (ray, whether we started it, resources)."""
    started = False
    if args.address is not None:
        probe(args.address)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if args.address is None:
        # Without this Ray binds a local instance to the machine's network address, not loopback.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    if not ray.is_initialized():
        try:
            with ray_output(args.verbose):
                init(ray, args, grid)
        except Exception as err:  # Ray raises ConnectionError, RuntimeError, ValueError, ...
            # `auto` finds no cluster: Ray's own advice names its CLI's --address, not what to do here.
            hint = ""
            if args.address == "auto" and isinstance(err, ConnectionError):
                hint = " (start one with `ray start --head`, or leave out --address for a local Ray)"
            raise SweepError(f"cannot connect to Ray at {args.address}: {one_line(err)}{hint}") from None
        started = True
    try:
        nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
        resources = {"CPU": sum(n.get("CPU", 0) for n in nodes), "GPU": sum(n.get("GPU", 0) for n in nodes),
                     "nodes": len(nodes),
                     "max_gpus_per_node": max((n.get("GPU", 0) for n in nodes), default=0)}  # fmt: skip
        if resources["CPU"] < 1:
            raise SweepError("the Ray cluster has no CPU to run on")
        if args.gpus_per_run > 0 and resources["GPU"] == 0:
            raise SweepError(f"--gpus-per-run {args.gpus_per_run:g}, but the Ray cluster has no GPU")
        if args.gpus_per_run > resources["max_gpus_per_node"]:
            raise SweepError(f"--gpus-per-run {args.gpus_per_run:g}, but no node of the Ray cluster has that many "
                             f"GPUs (at most {resources['max_gpus_per_node']:g})")  # fmt: skip
    except SweepError:
        if started:
            with ray_output(args.verbose):
                ray.shutdown()
        raise
    return ray, started, resources


# ---------------------------------------------------------------------------------------------
# The sweep
# ---------------------------------------------------------------------------------------------
# Each script's cost per environment step relative to TD3's at the paper's settings (docs/speed.md's
# table: Hopper-v5, one thread, eager TD3 143.6, TD7 27.2, MaxMin 67.5, REDQ 2.3 steps/s): until a run
# of a script has finished, its runs are estimated from the other scripts' finished runs.
RELATIVE_STEP_COST = {"td3": 1.0, "td7": 5.0, "maxmin": 2.0, "redq": 60.0}
SCRIPT_DEFAULT_STEPS = 1_000_000  # every script's --total-timesteps default


def train_seconds(run_dir: Path, first_step: int) -> float | None:
    """The run's wall time from its evaluation at `first_step` to its last one (evaluations.csv's
    wall_time_s): its steps without the start-up, the first evaluation and the last checkpoint."""
    try:
        with open(run_dir / "evaluations.csv", newline="") as f:
            rows = [(int(r["step"]), float(r["wall_time_s"])) for r in csv.DictReader(f)]
    except (OSError, KeyError, TypeError, ValueError):
        return None
    first = next((wall for step, wall in rows if step == first_step), None)
    if first is None or not rows or rows[-1][0] <= first_step:
        return None
    return max(0.0, rows[-1][1] - first)


class Eta:
    """Time left, from the runs this sweep finished: per script its wall time per step (a REDQ step
    costs about sixty TD3 steps, so a count of runs would mislead on the paper's grids), plus each run's
    start-up. A script none of whose runs has finished yet is estimated from the finished runs of the
    others, scaled by RELATIVE_STEP_COST, and the ETA says so with a `~`."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}  # per script: the finished runs' seconds of steps ...
        self.steps: dict[str, int] = {}  # ... and their steps
        self.overheads: list[float] = []  # each finished run's wall time besides its steps
        self.totals: dict[str, int] = {}  # a finished run's length, for runs that do not say theirs

    def add(self, script: str, steps: int, seconds: float | None, total: int | None,
            stepping: float | None = None) -> None:  # fmt: skip
        """A finished run: `steps` run in `seconds` of wall time, `stepping` of them in its steps."""
        if steps > 0 and seconds:
            stepping = seconds if stepping is None else min(stepping, seconds)
            self.seconds[script] = self.seconds.get(script, 0.0) + stepping
            self.steps[script] = self.steps.get(script, 0) + steps
            self.overheads.append(seconds - stepping)
        if total:
            self.totals[script] = total

    def left(self, work: list[tuple[str, int | None, float]], parallel: int) -> str:
        """`work`: (script, steps still to run or None when unknown, seconds it has run already).
        The work shared by `parallel` slots, but never less than the longest run left."""
        if not self.steps:
            return "eta ?"
        # TD3-equivalent seconds per step over every finished run, for the scripts not measured yet.
        pooled = sum(self.seconds.values()) / sum(n * RELATIVE_STEP_COST[s] for s, n in self.steps.items())
        overhead = sum(self.overheads) / len(self.overheads)
        seconds, longest, estimated = 0.0, 0.0, False
        for script, steps, running_s in work:
            steps = self.totals.get(script, SCRIPT_DEFAULT_STEPS) if steps is None else steps
            if script in self.steps:
                per_step = self.seconds[script] / self.steps[script]
            else:
                per_step, estimated = pooled * RELATIVE_STEP_COST[script], True
            left = max(0.0, overhead + steps * per_step - running_s)
            seconds, longest = seconds + left, max(longest, left)
        m, sec = divmod(int(max(seconds / parallel, longest)), 60)
        h, m = divmod(m, 60)
        return f"eta {'~' if estimated else ''}{h}:{m:02d}:{sec:02d}"


def print_plan(grid: Grid) -> None:
    actions = {}
    for run in grid.runs:
        status = read_status(grid.out / run.name)
        action = plan(run, status)
        actions[action] = actions.get(action, 0) + 1
        shown = "" if action == "done" else "  python " + shlex.join(command(run, grid.out / run.name, action, status))
        print(f"{action:<8} {run.name}{shown}")
    counts = ", ".join(f"{actions.get(a, 0)} {a}" for a in ("new", "resume", "restart", "done"))
    print(f"{plural(len(grid.runs), 'run')} in {grid.out}: {counts}")


def execute(args: Args, grid: Grid, argv: list[str], previous: dict) -> int:
    from tqdm import tqdm

    recorded = {name: entry.get("state") for name, entry in previous.get("runs", {}).items()}
    if all(
        recorded.get(run.name) == "done" and plan(run, read_status(grid.out / run.name)) == "done" for run in grid.runs
    ):
        print(f"sweep: {plural(len(grid.runs), 'run')} ({len(grid.runs)} already done) in {grid.out}; nothing to start")
        return 0  # the same command again: no Ray to start, nothing to record
    ray, started_ray, resources = connect(args, grid)
    grid.out.mkdir(parents=True, exist_ok=True)
    lock = open(grid.out / ".sweep.lock", "a")  # "a": taking the lock changes no file
    try:
        import fcntl

        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        if started_ray:
            with ray_output(args.verbose):
                ray.shutdown()
        raise SweepError(f"another sweep is running in {grid.out}") from None
    if __name__ != "__main__":  # imported (tests, a notebook): ship this module to the workers by value
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

    capacity = int(resources["CPU"])
    if args.gpus_per_run > 0:
        capacity = min(capacity, int(resources["GPU"] / args.gpus_per_run + 1e-9))
    capacity = min(capacity, args.max_parallel or capacity)
    record = Record(grid, previous, argv)
    record.data["ray"] = {"address": args.address or "local", **resources, "parallel": capacity,
                          "gpus_per_run": args.gpus_per_run}  # fmt: skip
    todo: deque[Run] = deque()
    for run in grid.runs:
        if plan(run, read_status(grid.out / run.name)) == "done":
            record.set_run(run, state="done")
        else:
            record.set_run(run, state="pending")
            todo.append(run)
    record.write()
    local = args.address is None
    task = ray.remote(run_task).options(num_cpus=1, num_gpus=args.gpus_per_run, max_retries=0)
    # CPU runs must not find a GPU (Ray leaves CUDA_VISIBLE_DEVICES alone for tasks without GPUs).
    env = {} if args.gpus_per_run > 0 else {"CUDA_VISIBLE_DEVICES": ""}
    env.update({k: os.environ[k] for k in ("MINARI_DATASETS_PATH",) if k in os.environ})
    tries = {run.name: 0 for run in todo}
    refused: set[str] = set()  # runs whose --resume the script refused (exit 2): restarted once instead
    orphaned: dict[str, float] = {}  # runs whose Ray worker died under them, and when
    inflight: dict[Any, tuple[Run, str, int | None, int, float]] = {}  # run, action, steps, first step, start
    counts = {"done": len(grid.runs) - len(todo), "failed": 0}
    start = time.time()
    print(f"sweep: {plural(len(grid.runs), 'run')} ({counts['done']} already done) in {grid.out}; "
          f"{capacity} at once on {'a local Ray' if local else args.address} "
          f"({plural(resources['CPU'], 'CPU')}, {plural(resources['GPU'], 'GPU')})", flush=True)  # fmt: skip
    tty = sys.stderr.isatty()
    # tqdm's own ETA counts runs; ours (in the postfix) weighs them by their scripts' speed.
    bar = tqdm(total=len(grid.runs), initial=counts["done"], unit="run", desc="sweep", dynamic_ncols=True,
               mininterval=1.0 if tty else 60.0,
               bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")  # fmt: skip
    eta = Eta()

    def postfix() -> None:
        t = time.time()
        work = [(run.script, run.requested_steps(), 0.0) for run in todo]
        work += [(run.script, steps, t - started) for run, _, steps, _, started in inflight.values()]
        bar.set_postfix_str(f"running {len(inflight)}, failed {counts['failed']}, {eta.left(work, capacity)}",
                            refresh=False)  # fmt: skip

    def submit(run: Run) -> None:
        run_dir = grid.out / run.name
        status = read_status(run_dir)
        action = plan(run, status, resumable=run.name not in refused)
        if action == "restart":
            shutil.rmtree(run_dir)
        tries[run.name] += 1
        entry = record.set_run(run, state="running", action=action, started=now(), ended=None, exit_code=None)
        entry["attempts"] = entry.get("attempts", 0) + 1
        argv_run = command(run, run_dir, action, status)
        entry["command"] = shlex.join(["python", *argv_run])
        header = f"attempt {entry['attempts']} ({action})"
        ref = task.remote(argv_run, str(ROOT) if local else None, str(grid.out / "logs" / f"{run.name}.log"),
                          env, header)  # fmt: skip
        first_step = (status.last_step or 0) if action == "resume" else 0
        total = run.requested_steps() or (status.total_steps if action == "resume" else None)
        inflight[ref] = (run, action, None if total is None else total - first_step, first_step, time.time())

    def finish(ref: Any, stopping: bool) -> None:
        run, action, _, first_step, started = inflight.pop(ref)
        try:
            result = ray.get(ref)
        except Exception as err:  # the worker or its node died, or the task was cancelled before it ran
            result = {"exit_code": None, "interrupted": stopping, "error": one_line(err), "wall_s": None}
            orphaned[run.name] = time.time()  # its script may still be writing its checkpoint (the SIGTERM)
        status = read_status(grid.out / run.name)
        fields = {"exit_code": result["exit_code"], "ended": now(), "wall_s": result.get("wall_s"),
                  "node": result.get("node"), "node_id": result.get("node_id"), "last_step": status.last_step,
                  "total_timesteps": status.total_steps}  # fmt: skip
        log = grid.out / "logs" / f"{run.name}.log"
        if status.finished(run.requested_steps()):
            eta.add(run.script, (status.last_step or 0) - first_step, time.time() - started, status.total_steps,
                    train_seconds(grid.out / run.name, first_step))  # fmt: skip
            record.set_run(run, state="done", error=None, **fields)
            counts["done"] += 1
            bar.update(1)
        elif result["exit_code"] is None and stopping and not status.files:  # cancelled before it started
            entry = record.set_run(run, state="pending", **fields)
            entry["attempts"] -= 1
        elif stopping or result["interrupted"]:
            record.set_run(run, state="interrupted", error=None, **fields)
        else:
            if result["exit_code"] == 0:
                error = f"exited 0 but {grid.out / run.name}/evaluations.csv ends at step {status.last_step}"
                if not local:
                    error += " (is --out on a filesystem every node shares?)"
            else:
                error = result.get("error") or f"exit code {result['exit_code']}"
            bad_input = result["exit_code"] == 2 and action != "resume"  # the script's one line: the same each try
            lines = log.read_text().splitlines() if result["exit_code"] == 2 and log.is_file() else []
            if said := [line for line in lines if line.startswith("error: ")]:
                error += f": {said[-1][len('error: ') :]}"
            still_going = "still going in another process" in error  # an orphan past STOP_TIMEOUT_S: never rmtree it
            if action == "resume" and result["exit_code"] in (0, 2) and run.name not in refused and not still_going:
                # The checkpoint does not fit the directory (its evaluations.csv lost rows, say): the
                # script changed nothing, and only a fresh start can finish the run. Not a retry.
                refused.add(run.name)
                tries[run.name] -= 1
                record.set_run(run, state="pending", error=f"--resume refused ({error}); restarting", **fields)
                todo.appendleft(run)
                bar.write(f"restart  {run.name}: its --resume was refused ({error}), log: {log}")
            elif tries[run.name] <= args.retries and not bad_input:
                record.set_run(run, state="pending", error=error, **fields)
                todo.append(run)
                bar.write(f"failed   {run.name} ({error}); trying again, log: {log}")
            else:
                record.set_run(run, state="failed", error=error, **fields)
                counts["failed"] += 1
                bar.write(f"failed   {run.name} ({error}), log: {log}")
        record.write()
        postfix()

    def orphan_waits(run: Run) -> bool:
        """An earlier attempt's script, orphaned by its dead worker, still runs: the retry waits for it to end
        (for STOP_TIMEOUT_S at most), or it would find no checkpoint yet, start over and race it."""
        since = orphaned.get(run.name)
        if since is None or time.time() - since > STOP_TIMEOUT_S:
            return False
        return orphan_running(grid.out / "logs" / f"{run.name}.log")

    # SIGTERM only marks the stop, which the loop raises between waits: raised from the handler, it would
    # surface inside ray.wait's C code, which turns it into a SystemError.
    sigterm: list[int] = []
    old_sigterm = signal.signal(signal.SIGTERM, lambda signum, _: sigterm.append(signum))
    code = 0
    try:
        try:
            while todo or inflight:
                for run in [todo.popleft() for _ in range(len(todo))]:  # in order, those that can start now
                    if len(inflight) < capacity and not orphan_waits(run):
                        submit(run)
                        record.write()
                    else:
                        todo.append(run)
                if not inflight:  # only orphans to wait for
                    time.sleep(1.0)
                    if sigterm:
                        raise Stop
                    continue
                postfix()
                if tty:
                    bar.refresh()
                ready, _ = ray.wait(list(inflight), num_returns=1, timeout=1.0)
                for ref in ready:
                    finish(ref, stopping=False)
                if sigterm:
                    raise Stop
        except (KeyboardInterrupt, Stop) as err:
            code = 130 if isinstance(err, KeyboardInterrupt) else 143
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            bar.write(f"stopping {len(inflight)} running runs: they write their checkpoints "
                      "(Ctrl-C again kills them)")  # fmt: skip
            for ref in inflight:
                ray.cancel(ref)
            deadline = time.time() + STOP_TIMEOUT_S + 30
            try:
                while inflight and time.time() < deadline:
                    ready, _ = ray.wait(list(inflight), num_returns=1, timeout=1.0)
                    for ref in ready:
                        finish(ref, stopping=True)
            except KeyboardInterrupt:
                for ref in inflight:
                    ray.cancel(ref, force=True)
    finally:
        for run in grid.runs:  # killed, still going, or the sweep itself failed: the driver's exit ends them
            if record.data["runs"][run.name]["state"] == "running":
                status = read_status(grid.out / run.name)
                record.set_run(run, state="interrupted", ended=now(), last_step=status.last_step)
        signal.signal(signal.SIGTERM, old_sigterm)
        bar.close()
        states = {s: 0 for s in STATES}
        for run in grid.runs:
            states[record.data["runs"][run.name]["state"]] += 1
        record.data["summary"] = states
        record.data["status"] = "interrupted" if code else ("failed" if states["failed"] else "done")
        record.write()
        lock.close()
        if started_ray:
            with ray_output(args.verbose):
                ray.shutdown()
    elapsed = time.time() - start
    print(f"sweep: {states['done']} done, {states['failed']} failed, {states['interrupted']} interrupted, "
          f"{states['pending']} not started, of {len(grid.runs)}, in {elapsed:.0f} s; "
          f"record: {record.path}")  # fmt: skip
    for run in grid.runs:
        entry = record.data["runs"][run.name]
        if entry["state"] == "failed":
            print(f"  failed: {run.name} ({entry['error']}, {plural(entry['attempts'], 'attempt')}), "
                  f"log: {grid.out / entry['log']}")  # fmt: skip
    if code:
        print("interrupted: run the same command again to continue", file=sys.stderr)
        return code
    return 1 if states["failed"] else 0


def parse(argv: list[str]) -> tuple[Args, list[str]]:
    """tyro for the sweep's own flags; everything after the first `--` goes to every run. A flag the sweep
    does not have, or a number that is none, is one line (tyro's is a box)."""
    i = argv.index("--") if "--" in argv else len(argv)
    if bad := cli.bad_number(Args, argv[:i]):
        raise SweepError(bad)
    args, unknown = tyro.cli(Args, args=argv[:i], prog="tools/sweep.py", return_unknown_args=True)
    if unknown:
        raise SweepError(cli.unknown_flag(unknown[0], Args))
    return args, argv[i + 1 :]


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args, extra = parse(argv)
        grid = expand(args, extra)
        previous = load_sweep(grid.out)
        check_same_runs(grid, previous)
        check_pass_through(grid, previous)
        if args.dry_run:
            print_plan(grid)
            return 0
        return execute(args, grid, argv, previous)
    except SweepError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `--dry-run | head`: the reader has gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # else the exit's flush fails again
        return 1


if __name__ == "__main__":
    sys.exit(main())
