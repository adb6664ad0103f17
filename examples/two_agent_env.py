"""Your own environment, the smallest example: a driver and a throttle move one point to a goal together.

The two agents differ in sizes: the driver sees the goal's offset (2 numbers) and picks a direction in [-1, 1]^2;
the throttle sees only the distance (1 number) and picks a speed in [0, 1]. They share the reward, minus the
distance, each step; an episode ends at the goal (a termination) or after 50 steps (a truncation).

    python matd3.py --env-id examples/two_agent_env.py:make_env --total-timesteps 10000 --eval-every 1000
"""

import numpy as np
from gymnasium.spaces import Box
from pettingzoo import ParallelEnv


class TwoAgentEnv(ParallelEnv):
    metadata = {"name": "two_agent_v0", "render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode=None, max_steps=50):
        self.possible_agents, self.render_mode, self.max_steps = ["driver", "throttle"], render_mode, max_steps
        self.spaces = {  # agent -> (observation space, action space)
            "driver": (Box(-2.0, 2.0, (2,), np.float32), Box(-1.0, 1.0, (2,), np.float32)),
            "throttle": (Box(0.0, 3.0, (1,), np.float32), Box(0.0, 1.0, (1,), np.float32)),
        }
        self.rng = np.random.default_rng()

    def observation_space(self, agent):
        return self.spaces[agent][0]

    def action_space(self, agent):
        return self.spaces[agent][1]

    def observations(self):
        offset = (self.goal - self.pos).astype(np.float32)
        return {"driver": offset, "throttle": np.array([np.linalg.norm(offset)], np.float32)}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.pos, self.goal = self.rng.uniform(-1.0, 1.0, (2, 2))
        self.agents, self.steps = list(self.possible_agents), 0
        return self.observations(), {a: {} for a in self.agents}

    def step(self, actions):
        speed = float(np.clip(actions["throttle"][0], 0.0, 1.0))
        self.pos = np.clip(self.pos + 0.2 * speed * np.clip(actions["driver"], -1.0, 1.0), -1.0, 1.0)
        self.steps += 1
        distance = float(np.linalg.norm(self.goal - self.pos))
        at_goal, out_of_time = distance < 0.1, self.steps >= self.max_steps
        observations, rewards = self.observations(), {a: -distance for a in self.agents}
        terminations, truncations = {a: at_goal for a in self.agents}, {a: out_of_time for a in self.agents}
        if at_goal or out_of_time:
            self.agents = []  # the episode is over
        return observations, rewards, terminations, truncations, {a: {} for a in observations}

    def render(self):
        """A 64x64 picture: the goal green, the point red."""
        image = np.full((64, 64, 3), 255, np.uint8)
        for (x, y), colour in ((self.goal, (0, 160, 0)), (self.pos, (200, 0, 0))):
            row, col = int((1.0 - y) * 31.5), int((x + 1.0) * 31.5)
            image[max(row - 2, 0) : row + 3, max(col - 2, 0) : col + 3] = colour
        return image


def make_env(render_mode=None):
    return TwoAgentEnv(render_mode)
