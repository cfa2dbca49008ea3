"""Hopper-v5 with test hooks, as the environment id `sqt_test_envs:HookedHopper-v0` (gymnasium
imports this module for the id, in a subprocess too when tests/ is on PYTHONPATH); and
`sqt_test_envs:CostlyHopper-v0`, Hopper-v5 with a cost per step (for --alpha auto).

Without SQT_TEST_HOOK it is Hopper-v5 itself, step for step. SQT_TEST_HOOK="<what>:<step>[:<arg>]"
acts at that environment step (counted from 1) of the first env made after it is set, the training
env (the evaluation env is made second; the hook is consumed):

    pause:N:DIR     touch DIR/paused, then wait for DIR/signalled: the test sends its signal between
    signal:N:NAME   send the signal NAME (SIGINT, SIGTERM) to this process
    crash:N         raise RuntimeError: a kill after which the run writes nothing more
    nan:N           return a NaN reward
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import gymnasium as gym

HOOK = "SQT_TEST_HOOK"


class HookedHopper(gym.Wrapper):
    def __init__(self):
        super().__init__(gym.make("Hopper-v5"))
        hook = os.environ.pop(HOOK, None)
        self.hook = None if hook is None else hook.split(":", 2)
        self.steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        if self.hook is not None and self.steps == int(self.hook[1]):
            what = self.hook[0]
            if what == "pause":
                folder = Path(self.hook[2])
                (folder / "paused").touch()
                deadline = time.monotonic() + 120
                while not (folder / "signalled").exists() and time.monotonic() < deadline:
                    time.sleep(0.01)
            elif what == "signal":
                os.kill(os.getpid(), getattr(signal, self.hook[2]))
            elif what == "crash":
                raise RuntimeError(f"crash at step {self.steps}")
            elif what == "nan":
                reward = float("nan")
        return obs, reward, terminated, truncated, info


class CostlyHopper(gym.Wrapper):
    """Hopper-v5 paying 5 for every step: returns far below what a fresh critic (about 0) expects,
    so the critic starts out overestimating and --alpha auto's controller raises alpha."""

    def __init__(self):
        super().__init__(gym.make("Hopper-v5"))

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward - 5.0, terminated, truncated, info


gym.register("HookedHopper-v0", entry_point=HookedHopper)
gym.register("CostlyHopper-v0", entry_point=CostlyHopper)
