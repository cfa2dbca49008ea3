"""Hopper-v5 with test hooks, as the environment id `sqt_test_envs:HookedHopper-v0` (gymnasium
imports this module for the id, in a subprocess too when tests/ is on PYTHONPATH); and
`sqt_test_envs:CostlyHopper-v0`, Hopper-v5 with a cost per step (for --alpha auto); and
`sqt_test_envs:RecordingBox-v0`, a small env with asymmetric action bounds that records every
action it is given (for the exploration noise of TD3's and TD7's loops), and
`sqt_test_envs:RecordingBoxTimeLimit-v0`, the same whose odd episodes run into a time limit.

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
import numpy as np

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


class RecordingBox(gym.Env):
    """Observations [0.3 t - 1, 0.5 (-1)^t, 1] at step t of an episode, reward 0, termination after 5
    steps (with `alternate`, in even episodes only: the odd ones run on, into the time limit the id
    sets); actions in [-1, 1] x [-2, 3] (scale [1, 2.5], bias [0, 0.5]). Every instance appends
    itself to RECORDED and keeps, for each step, the observation acted on, the action, and whether
    the episode terminated there; `reset_seeds` the seeds its resets were given."""

    RECORDED: list[RecordingBox] = []
    LOW, HIGH = np.array([-1.0, -2.0]), np.array([1.0, 3.0])

    def __init__(self, alternate: bool = False):
        self.alternate, self.episodes = alternate, -1
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = gym.spaces.Box(self.LOW.astype(np.float32), self.HIGH.astype(np.float32))
        self.t, self.steps, self.reset_seeds = 0, [], []
        RecordingBox.RECORDED.append(self)

    def _obs(self) -> np.ndarray:
        return np.array([0.3 * self.t - 1.0, 0.5 * (-1) ** self.t, 1.0], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.reset_seeds.append(seed)
        self.t = 0
        self.episodes += 1
        return self._obs(), {}

    def step(self, action):
        obs = self._obs()
        self.t += 1
        terminated = self.t >= 5 and not (self.alternate and self.episodes % 2)
        self.steps.append((obs, np.array(action, dtype=np.float64), terminated))
        return self._obs(), 0.0, terminated, False, {}


gym.register("RecordingBox-v0", entry_point=RecordingBox)
gym.register("RecordingBoxTimeLimit-v0", entry_point=RecordingBox, kwargs={"alternate": True}, max_episode_steps=7)
gym.register("HookedHopper-v0", entry_point=HookedHopper)
gym.register("CostlyHopper-v0", entry_point=CostlyHopper)
