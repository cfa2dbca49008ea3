"""A real run's state for the other benchmarks: train one script in-process with its own `train`
(evaluations, TD7's checkpoints and all), and save the agent and its replay buffer at every
`--snapshot-every` updates and at the end, so updates can be timed on what a run is really in
(a buffer of real transitions, LAP priorities learned over tens of thousands of updates, trained
networks and Adam states) and not only on a fresh agent.

    nice -n 10 python benchmarks/run_state.py --script td7 --total-timesteps 55000   # ~45 min, one core
    python benchmarks/run_state.py --script redq --utd-ratio 1                        # REDQ's state, built at utd 1

While it trains it writes `updates.csv` (ms per update over each block of 1,000 updates, and the
share of denormal floats in parameters, gradients and Adam states at each snapshot) next to the
run's own evaluations.csv, which shows where a run's time goes as it grows.
Snapshots go to `runs/bench_state/<script>/` (ignored by git); `load_state` rebuilds an agent from one.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import common  # noqa: E402

STATE_DIR = ROOT / "runs" / "bench_state"
AGENT_CLASS = {"td3": "TD3", "td7": "TD7", "maxmin": "MaxMin", "redq": "REDQ"}
BUFFER_CLASS = {"td3": "ReplayBuffer", "td7": "LAPBuffer", "maxmin": "ReplayBuffer", "redq": "ReplayBuffer"}


@dataclass
class Config:
    script: Literal["td3", "td7", "maxmin", "redq"] = "td7"
    """the script run: td3, td7, maxmin or redq"""
    env_id: str = "Hopper-v5"
    """environment"""
    total_timesteps: int = 55_000
    """environment steps of the run"""
    snapshot_every: int = 5000
    """updates between saved snapshots"""
    utd_ratio: int | None = None
    """maxmin/redq: critic updates per step (REDQ's state may be built at 1 and timed at 20)"""
    seed: int = 1
    """the run's seed"""
    learning_starts: int | None = None
    """random steps first; None: the script's default"""
    out: Path | None = None
    """directory of the snapshots; None: runs/bench_state/<script>"""


def denormal_share(tensors: list[torch.Tensor]) -> float:
    """Fraction of the elements that are subnormal floats (nonzero, below float32's smallest normal)."""
    tiny = torch.finfo(torch.float32).tiny
    total = sum(t.numel() for t in tensors)
    sub = sum(int(((t != 0) & (t.abs() < tiny)).sum()) for t in tensors)
    return sub / max(total, 1)


def optimizers(agent) -> dict[str, torch.optim.Optimizer]:
    return {k: v for k, v in vars(agent).items() if isinstance(v, torch.optim.Optimizer)}


def float_groups(agent) -> dict[str, list[torch.Tensor]]:
    """The agent's float tensors by kind: parameters, their gradients, Adam's two moments."""
    groups: dict[str, list[torch.Tensor]] = {"params": [], "grads": [], "exp_avg": [], "exp_avg_sq": []}
    for opt in optimizers(agent).values():
        for group in opt.param_groups:
            for p in group["params"]:
                groups["params"].append(p.detach())
                if p.grad is not None:
                    groups["grads"].append(p.grad)
                state = opt.state.get(p, {})
                for key in ("exp_avg", "exp_avg_sq"):
                    if key in state:
                        groups[key].append(state[key])
    return groups


def _tensors_of(obj) -> dict:
    """What `load_state` needs of an object: its modules' and optimizers' state dicts, tensors,
    numbers, and (TD7's sum tree) objects made of those."""
    out = {}
    for key, value in vars(obj).items():
        if isinstance(value, torch.nn.Module | torch.optim.Optimizer):
            out[key] = ("state_dict", value.state_dict())
        elif isinstance(value, torch.Tensor):
            out[key] = ("tensor", value.detach().clone())
        elif isinstance(value, bool | int | float) and not key.startswith("_"):
            out[key] = ("value", value)
        elif isinstance(value, list) and value and all(isinstance(v, torch.Tensor) for v in value):
            out[key] = ("tensors", [v.detach().clone() for v in value])
        elif hasattr(value, "__dict__") and type(value).__name__ == "SumTree":
            out[key] = ("object", _tensors_of(value))
    return out


def _restore(obj, saved: dict) -> None:
    for key, (kind, value) in saved.items():
        if not hasattr(obj, key):
            continue
        if kind == "state_dict":
            getattr(obj, key).load_state_dict(value)
        elif kind == "tensor":
            current = getattr(obj, key)
            if isinstance(current, torch.Tensor) and current.shape == value.shape and current.dtype == value.dtype:
                with torch.no_grad():  # in place: a leaf an optimizer holds (log_ent_coef), state the compiled
                    current.copy_(value)  # steps read or update (TD7's target bounds): the same object
            else:
                setattr(obj, key, value.clone())
        elif kind == "value":
            setattr(obj, key, value)
        elif kind == "tensors":
            current = getattr(obj, key)
            if all(isinstance(c, torch.nn.Parameter) for c in current):
                continue  # a list of parameters (TD7's actor_params): restored with their module
            for c, v in zip(current, value, strict=True):
                c.copy_(v)
        elif kind == "object":
            _restore(getattr(obj, key), value)


def save_state(path: Path, algo: str, agent, rb, ctor: dict, args) -> None:
    state = {
        "algo": algo,
        "ctor": ctor,
        "args": dataclasses.asdict(args),
        "agent": _tensors_of(agent),
        "rb": _tensors_of(rb),
        "rb_capacity": rb.capacity,
        "rb_shapes": (rb.obs.shape[1], rb.actions.shape[1]),
    }
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def load_state(path: str | Path, device: torch.device | None = None, **overrides):
    """(module, agent, rb, args) rebuilt from a snapshot on `device` (the CPU by default);
    `overrides` replace Args fields (e.g. compile=True, utd_ratio=20). The agent is built by the
    script's own class, then given the snapshot's networks, optimizer states, counters and buffer."""
    device = torch.device("cpu") if device is None else device
    if not Path(path).is_file():
        raise common.ConfigError(f"no snapshot {path}: benchmarks/run_state.py makes them (--script, --out)")
    state = torch.load(path, map_location=device, weights_only=False)
    algo = state["algo"]
    module = importlib.import_module(f"{algo}_sqt")
    fields = {f.name for f in dataclasses.fields(module.Args)}
    args = module.Args(**{k: v for k, v in state["args"].items() if k in fields})
    args = dataclasses.replace(args, **overrides)
    obs_dim, act_dim = state["rb_shapes"]
    rb = getattr(module, BUFFER_CLASS[algo])(obs_dim, act_dim, state["rb_capacity"], device)
    _restore(rb, state["rb"])
    c = state["ctor"]
    cls = getattr(module, AGENT_CLASS[algo])
    if algo == "td7":
        agent = cls(obs_dim, act_dim, c["low"], c["high"], rb, args, device)
    elif algo == "td3":
        agent = cls(obs_dim, act_dim, c["low"], c["high"], args, device)
    else:
        agent = cls(obs_dim, act_dim, c["low"], c["high"], args, device, c["target_entropy"])
    _restore(agent, state["agent"])
    return module, agent, rb, args


def main(cfg: Config) -> None:
    at_least_one(cfg, "total_timesteps", "snapshot_every")
    algo = cfg.script
    module = importlib.import_module(f"{algo}_sqt")
    out = cfg.out or STATE_DIR / algo
    out.mkdir(parents=True, exist_ok=True)
    captured: dict = {}
    agent_cls, buffer_cls = getattr(module, AGENT_CLASS[algo]), getattr(module, BUFFER_CLASS[algo])

    class CapturedBuffer(buffer_cls):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            captured["rb"] = self

    log = open(out / "updates.csv", "w", newline="")  # noqa: SIM115
    writer = csv.writer(log)
    # CPU seconds (time.process_time) as well as wall seconds: on a shared machine the wall clock also
    # counts the time other processes held the core.
    writer.writerow(["updates", "wall_s", "cpu_s", "update_wall_ms", "update_cpu_ms", "denormal_params",
                     "denormal_grads", "denormal_exp_avg", "denormal_exp_avg_sq"])  # fmt: skip
    t_start = time.perf_counter()

    class CapturedAgent(agent_cls):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            captured["agent"] = self
            names = ["obs_dim", "act_dim", "low", "high"]
            captured["ctor"] = dict(zip(names, a[:4], strict=True))
            captured["ctor"]["target_entropy"] = a[6] if len(a) > 6 else kw.get("target_entropy")
            self._calls, self._block_time, self._block_cpu = 0, 0.0, 0.0

        def update(self, batch, alpha):
            t0, c0 = time.perf_counter(), time.process_time()
            metrics = super().update(batch, alpha)
            self._block_time += time.perf_counter() - t0
            self._block_cpu += time.process_time() - c0
            self._calls += 1
            if self._calls % 1000 == 0:  # per-update times in ms: the block's seconds over its 1,000 updates
                row = [
                    self._calls,
                    round(time.perf_counter() - t_start, 1),
                    round(time.process_time(), 1),
                    round(self._block_time, 3),
                    round(self._block_cpu, 3),
                ]
                if self._calls % cfg.snapshot_every == 0:
                    groups = float_groups(self)
                    row += [f"{denormal_share(groups[k]):.3e}" for k in groups]
                    rb = captured.get("rb", getattr(self, "rb", None))
                    save_state(out / f"state_{self._calls:07d}.pt", algo, self, rb, captured["ctor"], self.args)
                writer.writerow(row)
                log.flush()
                self._block_time, self._block_cpu = 0.0, 0.0
            return metrics

    setattr(module, AGENT_CLASS[algo], CapturedAgent)
    if algo != "td7":
        setattr(module, BUFFER_CLASS[algo], CapturedBuffer)
    extra = {} if cfg.utd_ratio is None else {"utd_ratio": cfg.utd_ratio}
    if cfg.learning_starts is not None:
        extra["learning_starts"] = cfg.learning_starts
    run_dir = out / "run"
    if run_dir.exists():
        import shutil

        shutil.rmtree(run_dir)
    # Eager, as its CPU ms per update and docs/speed.md's states have been (the run's default could compile).
    args = module.Args(env_id=cfg.env_id, total_timesteps=cfg.total_timesteps, seed=cfg.seed, run_dir=str(run_dir),
                       compile=False, **extra)  # fmt: skip
    module.train(args)
    agent = captured["agent"]
    rb = captured.get("rb", getattr(agent, "rb", None))
    save_state(out / "state_final.pt", algo, agent, rb, captured["ctor"], agent.args)
    log.close()
    print(f"saved {out}/state_final.pt after {agent._calls} updates", flush=True)


def at_least_one(cfg: Any, *names: str) -> None:
    """Each named count of a benchmark's Config at least 1, or the one-line error naming its flag."""
    for name in names:
        if (value := getattr(cfg, name)) < 1:
            raise common.ConfigError(f"--{name.replace('_', '-')} must be at least 1, got {value}")


def cli(main: Callable[[Any], Any], config: type) -> None:
    """A benchmark's command line: tyro's, and bad input (common.ConfigError) one line on stderr, exit 2."""
    try:
        raise SystemExit(main(tyro.cli(config)))
    except common.ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    cli(main, Config)
