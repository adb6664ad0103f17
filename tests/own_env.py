"""A user's env for `--env-id FILE.py:FUNC` (tests/test_own_env.py): three agents of unequal observation and action
sizes on their own action boxes, episodes ended by the env (a termination or 20 steps), and variants that a script
must refuse or get through: not a ParallelEnv, a Discrete or unbounded action, no rgb_array, an agent that leaves,
a state that pickle cannot save."""

import threading

import numpy as np
from gymnasium.spaces import Box, Discrete
from pettingzoo import ParallelEnv

SIZES = {"a": (2, 3), "b": (5, 1), "c": (3, 2)}  # agent -> (observation size, action size)
MIX = np.random.default_rng(0).normal(size=(4, 6))  # how the 6 action numbers move the 4-number state


class OwnEnv(ParallelEnv):
    metadata = {"name": "own_env", "render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, render_mode=None, leave_at=0):
        self.possible_agents, self.render_mode, self.leave_at = list(SIZES), render_mode, leave_at
        self.obs_spaces = {a: Box(-np.inf, np.inf, (o,), np.float32) for a, (o, _) in SIZES.items()}
        self.act_spaces = {a: Box(-0.5, 2.0, (k,), np.float32) for a, (_, k) in SIZES.items()}
        self.rng = np.random.default_rng()

    def observation_space(self, agent):
        return self.obs_spaces[agent]

    def action_space(self, agent):
        return self.act_spaces[agent]

    def observations(self):
        views = {"a": self.s[:2], "b": np.r_[self.s, self.t / 20], "c": self.s[1:]}
        return {a: views[a].astype(np.float32) for a in self.agents}

    def reset(self, seed=None, options=None):
        self.rng = np.random.default_rng(seed) if seed is not None else self.rng
        self.agents, self.t, self.s = list(self.possible_agents), 0, self.rng.normal(size=4)
        return self.observations(), {a: {} for a in self.agents}

    def step(self, actions):
        act = np.concatenate([np.asarray(actions[a]) - 0.75 for a in self.possible_agents])  # the boxes' centre
        self.s = self.s + 0.1 * np.tanh(MIX @ act) + 0.01 * self.rng.normal(size=4)
        self.t, dist, obs = self.t + 1, float(np.linalg.norm(self.s)), self.observations()
        rewards = {a: -dist * (0.5 if a == "c" else 1.0) for a in obs}
        ends = {a: dist < 0.3 for a in obs}, {a: self.t >= 20 for a in obs}  # terminations, truncations
        if dist < 0.3 or self.t >= 20:
            self.agents = []
        elif self.leave_at and self.t >= self.leave_at:
            self.agents = ["a", "b"]  # c leaves in the middle of the episode
        return obs, rewards, *ends, {a: {} for a in obs}

    def render(self):
        return np.full((16, 16, 3), int(255 * min(np.linalg.norm(self.s), 1.0)), np.uint8)


def make_env(render_mode=None):
    return OwnEnv(render_mode)


def make_locked_env(render_mode=None):  # its state holds a lock, which pickle cannot save
    env = OwnEnv(render_mode)
    env.lock = threading.Lock()
    return env


def make_leaving_env(render_mode=None):  # agent c leaves at step 3
    return OwnEnv(render_mode, leave_at=3)


def make_discrete_env(render_mode=None):
    env = OwnEnv(render_mode)
    env.act_spaces["b"] = Discrete(3)
    return env


def make_unbounded_env(render_mode=None):
    env = OwnEnv(render_mode)
    env.act_spaces["c"] = Box(-np.inf, np.inf, (2,), np.float32)
    return env


def make_unrendered_env(render_mode=None):
    env = OwnEnv(render_mode)
    env.metadata = {"name": "own_env", "render_modes": []}
    return env


def not_an_env(render_mode=None):
    return {"agents": ["a", "b", "c"]}
