"""simple_spread_multigoal: the paper's third task, in our definition (docs/reading.md section 11).

The paper (Wang et al. 2025) names "Simple_Spread_Multigoal" without defining it beyond "higher
non-stationarity"; this is our reading. It is mpe2's simple_spread_v3 (same N, observation layout
and shapes, local_ratio, collisions, 25 steps) whose landmarks are goals that move once reached:
after each step every landmark within `capture_radius` of some agent is captured, every agent gets
`+capture_bonus` per captured landmark in that step's reward, and the landmark respawns uniformly
in [-1, 1]^2 from the env's own seeded RNG. `infos[agent]["captures"]` counts the episode's
captures so far (`"step_captures"`: this step's), and `"episode_metrics"` holds it as
`{"captures": n}` for the scripts, which log it as charts/captures and eval/captures.

    import simple_spread_multigoal
    env = simple_spread_multigoal.parallel_env(continuous_actions=True)

Built on mpe2's own pieces (the simple_spread scenario, SimpleEnv, the parallel wrapper).
"""
import numpy as np
from gymnasium.utils import EzPickle
from mpe2._mpe_utils.simple_env import make_env
from mpe2.simple_spread.simple_spread import raw_env as spread_raw_env
from pettingzoo.utils.conversions import parallel_wrapper_fn


class raw_env(spread_raw_env):
    def __init__(
        self,
        N: int = 3,
        local_ratio: float = 0.5,
        max_cycles: int = 25,
        continuous_actions: bool = False,
        render_mode=None,
        capture_radius: float = 0.1,
        capture_bonus: float = 1.0,
    ):
        assert capture_radius >= 0, "capture_radius must be >= 0"
        super().__init__(N=N, local_ratio=local_ratio, max_cycles=max_cycles,
                         continuous_actions=continuous_actions, render_mode=render_mode)
        EzPickle.__init__(self, N=N, local_ratio=local_ratio, max_cycles=max_cycles,
                          continuous_actions=continuous_actions, render_mode=render_mode,
                          capture_radius=capture_radius, capture_bonus=capture_bonus)
        self.capture_radius, self.capture_bonus = capture_radius, capture_bonus
        self.episode_captures = 0
        self.metadata["name"] = "simple_spread_multigoal"

    def reset(self, seed=None, options=None):
        super().reset(seed=seed, options=options)
        self.episode_captures = 0
        for name in self.agents:
            self.infos[name] = {"captures": 0, "step_captures": 0, "episode_metrics": {"captures": 0.0}}

    def captured_landmarks(self):
        """Landmarks within capture_radius of at least one agent (checked before any respawn)."""
        agents = np.array([a.state.p_pos for a in self.world.agents])
        return [lm for lm in self.world.landmarks
                if np.linalg.norm(agents - lm.state.p_pos, axis=1).min() < self.capture_radius]

    def _execute_world_step(self):
        super()._execute_world_step()  # physics and simple_spread's rewards
        captured = self.captured_landmarks()
        for lm in captured:  # the goal moves: respawn from the env's seeded RNG
            lm.state.p_pos = self.np_random.uniform(-1, +1, self.world.dim_p)
        self.episode_captures += len(captured)
        for agent in self.world.agents:
            self.rewards[agent.name] += self.capture_bonus * len(captured)
            self.infos[agent.name] = {"captures": self.episode_captures, "step_captures": len(captured),
                                      "episode_metrics": {"captures": float(self.episode_captures)}}


env = make_env(raw_env)
parallel_env = parallel_wrapper_fn(env)
