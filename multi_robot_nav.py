"""multi_robot_nav: the paper's multi-robot navigation task as a 2-D simulation, in our definition.

The paper (Wang et al. 2025, Section 4.4) has three TurtleBot3 Waffle robots in ROS + Gazebo, each
driving to its own goal with lidar, in an obstacle-free and an obstacle-rich arena, without
collisions. The paper gives no simulator-level detail, so this module is our own 2-D version
(issue 13); every number below is our choice.

    import multi_robot_nav
    env = multi_robot_nav.parallel_env(map_name="obstacles")  # a PettingZoo ParallelEnv

World. A square arena 5 m x 5 m, walls on x = +-2.5 and y = +-2.5 (lines with no thickness).
map_name "empty": walls only. map_name "obstacles": also 9 fixed round pillars (radius 0.15 m) in a
3 x 3 grid at x, y in {-1.2, 0, +1.2}, after the pillar grid of the TurtleBot3 world. Gaps
between pillars are 0.9 m wide, about twice a robot's diameter.

Robots. `n_robots` (default 3) robots named "robot_0", "robot_1", ... Each is a disc of radius
0.22 m (roughly the circle around a Waffle's 281 x 306 mm base) with differential-drive (unicycle)
motion. Action = [v, w] with linear speed v in [0, 0.26] m/s and turn rate w in [-1.82, 1.82]
rad/s (the Waffle's limits). The action Box is these physical ranges (low=[0, -1.82],
high=[0.26, 1.82]), so the scripts' map `low + (a + 1) / 2 * (high - low)` turns a tanh output
straight into speeds. Speed is forward only. This is common in TurtleBot3 DRL navigation work,
and the robot can turn on the spot, so it never has to reverse. It also means that a policy that
knows nothing yet (tanh output near 0) drives forward at half speed instead of sitting still.
Actions outside the box are clipped to it. A non-finite action raises ValueError. A live agent
missing from the actions dict gets [0, 0] (it stops). The command is held for one control period
dt = 0.25 s and the motion over that period is integrated exactly: a circular arc, i.e. a move
along the chord of length v*dt*sinc(w*dt/2) in direction theta + w*dt/2, then theta += w*dt
(kept in [-pi, pi)). There is no acceleration limit, slip or noise.

Lidar. Like the LDS-01: a 360-degree scan of `n_beams` (default 24) evenly spaced beams that start
at the robot's centre. Beam k points at theta + 2*pi*k/n_beams, so beam 0 points straight ahead
and the beams go counter-clockwise. The rays are cast exactly, with no noise, against the 4 walls,
the pillars and the other robots' discs (not the robot's own disc). Vectorised over robots, beams
and objects. A reading is the distance from the centre to the first hit, clamped to
[0.12, 3.5] m: no hit within 3.5 m reads 3.5, and readings under the 0.12 m minimum range are set
to 0.12. Such short readings only happen once a robot overlaps something, which already counts
as a collision.

Observation of each robot (float32 Box of size n_beams + 5, everything in the robot's own frame):
    [scan / 3.5 (n_beams values in [0, 1]),
     distance to its own goal / 7.07 (the arena diagonal), clipped to [0, 1],
     sin and cos of the goal's bearing relative to the heading (sin > 0: goal to the left),
     v / 0.26 and w / 1.82 (the speeds of the last step after clipping; 0 at reset and once
     the robot has arrived)].
Nothing global is observed. In particular the other robots' positions and goals are NOT observed
directly; a robot sees the others only as lidar hits. (The centralised critics of the scripts get
the joint observation anyway.)

Episodes. At every reset, start poses and goals come from the env's numpy Generator
(`reset(seed=s)` makes it np.random.default_rng(s); a reset without a seed carries on with the
same Generator; the first reset without any seed uses fresh OS entropy). Points are drawn
uniformly from the arena in batches of 64 candidates; the first candidate that passes these rules
(distances between centres) is kept: every start and goal >= 0.52 m from each wall (0.3 m gap)
and >= 0.62 m from each pillar centre (0.25 m gap); starts >= 1.0 m apart; goals >= 1.0 m apart;
a robot's goal >= 0.8 m from every other robot's start and >= 1.5 m from its own start. Headings
are uniform in [-pi, pi). All starts are placed first, then all goals. If a point fails 20
batches, the whole placement starts again. After 100 such attempts (which only happens with far
more robots than 3) reset raises RuntimeError.

Step order: move every robot that has not arrived, then check collisions, then arrivals, then
rewards. A collision is a robot's disc overlapping a wall (|x| or |y| > 2.5 - 0.22), a pillar
(centre distance < 0.37) or another robot's disc (centre distance < 0.44). It is checked only at
the end of each step. This is enough because one step moves a robot at most 0.065 m, far less
than any disc, so nothing can pass through anything in one step. A robot that is not in a
collision and is within 0.2 m of its goal has arrived. From then on it stands still: its actions
are ignored, its speeds are 0, it still shows up in the lidar and can still be hit, and it stays
in `env.agents` until the episode ends.

Reward of each robot (its own, not shared), per step (module constants PROGRESS_SCALE,
ARRIVAL_BONUS, COLLISION_PENALTY):
    5.0 * (distance to goal before the step - distance after)   (at most 0.325 per step)
    + 5.0 on the step it arrives
    - 5.0 if it is in a collision this step (robot-wall, robot-pillar or robot-robot; in a
      robot-robot collision each robot involved that has not arrived pays it).
An arrived robot gets 0 afterwards. A typical start-to-goal trip of 2-4 m is worth 10-20 in
progress.

The episode terminates (terminations True for every agent) on the step where every robot has
arrived or any robot has collided. Otherwise it is truncated (truncations True, terminations False)
after `max_steps` steps (default 200 = 50 s). The longest possible start-to-goal line (corner to
corner inside the clearances, 5.60 m) takes 21.5 s = 87 steps at 0.26 m/s, so 200 steps leave time
for turns and detours. If an episode both terminates and reaches max_steps on the same step, it
counts as terminated. As in PettingZoo's parallel envs, `env.agents` is empty after the final step.
On that final step every agent's info holds
    "episode_metrics": {"success_rate": 1.0 if every robot arrived and none collided else 0.0,
                        "collision_rate": 1.0 if any robot collided else 0.0,
                        "arrivals": number of robots that arrived (float),
                        "steps": steps taken (float)}.
On other steps the infos are empty dicts.

Constructor: parallel_env(map_name="empty", n_robots=3, n_beams=24, max_steps=200,
render_mode=None, continuous_actions=True, **ignored). Other keyword arguments are accepted and
ignored (an mpe2-style `max_cycles` among them: the episode length here is always `max_steps`).
The scripts know the two maps as `--env-id multi_robot_nav` and `--env-id multi_robot_nav_obstacles`. Only continuous actions exist: continuous_actions=False raises
ValueError, and so do an unknown map or render mode, n_robots < 1, n_beams < 4 and max_steps < 1.
render_mode="rgb_array": render() returns a 500 x 500 x 3 uint8 image (drawn with PIL) of the
walls, pillars, lidar rays, goals (rings) and robots (discs with a heading line). The colours
match between each robot and its goal.

All episode state lives in plain, picklable attributes of the env object: poses, speeds, goals,
flags, step count, last scan and the Generator. `env.unwrapped` is the env itself. So pickling
`env.unwrapped.__dict__` and later putting it back with `__dict__.update` restores an episode
exactly, which is how the scripts save checkpoints.
"""
import math

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

MAP_NAMES = ("empty", "obstacles")
ARENA_HALF = 2.5  # walls at x, y = +-2.5 m
ROBOT_RADIUS = 0.22
PILLAR_RADIUS = 0.15
PILLAR_GRID = (-1.2, 0.0, 1.2)
V_MAX, W_MAX = 0.26, 1.82  # TurtleBot3 Waffle limits, m/s and rad/s
DT = 0.25  # control period, s
LIDAR_MIN, LIDAR_MAX = 0.12, 3.5  # LDS-01 range, m
ARRIVAL_RADIUS = 0.2
PROGRESS_SCALE = 5.0  # reward per metre of progress toward the goal
ARRIVAL_BONUS = 5.0
COLLISION_PENALTY = 5.0
WALL_GAP, PILLAR_GAP = 0.3, 0.25  # free space (beyond the robot's radius) around sampled starts and goals
START_SEPARATION, GOAL_SEPARATION = 1.0, 1.0  # between centres
GOAL_FROM_OTHER_STARTS, GOAL_FROM_OWN_START = 0.8, 1.5
SAMPLING_BATCH, SAMPLING_BATCHES = 64, 20  # candidate points per draw, draws per point
SAMPLING_ATTEMPTS = 100  # fresh tries at placing everyone before reset gives up
DIAGONAL = 2.0 * math.sqrt(2.0) * ARENA_HALF  # goal-distance normaliser
RENDER_SIZE = 500


def _check_int(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"multi_robot_nav: {name} must be an integer of at least {minimum}, got {value!r}")
    return int(value)


def pillars(map_name):
    """Pillar centres [P, 2] of a map (P = 0 for "empty")."""
    if map_name == "obstacles":
        return np.array([(x, y) for x in PILLAR_GRID for y in PILLAR_GRID], dtype=np.float64)
    return np.zeros((0, 2), dtype=np.float64)


def cast_rays(origins, angles, circles, radii, skip=None):
    """Exact ray lengths from origins [R, 2] at absolute angles [R, B] to the first of the arena walls and
    the circles [K, 2] with radii [K]; skip[r] is the index of a circle that ray r must not see (its own
    disc), or None. A ray starting inside a circle has length 0. Not clamped to the lidar range.
    Returns (lengths [R, B], squared distances [R, K] from each origin to each circle centre)."""
    dx, dy = np.cos(angles), np.sin(angles)
    # Walls: the ray leaves the square [-H, H]^2 where the first of x or y reaches the boundary.
    ddx = np.where(np.abs(dx) < 1e-12, 1e-12, dx)
    ddy = np.where(np.abs(dy) < 1e-12, 1e-12, dy)
    px, py = origins[:, 0:1], origins[:, 1:2]
    t = np.minimum((np.copysign(ARENA_HALF, ddx) - px) / ddx, (np.copysign(ARENA_HALF, ddy) - py) / ddy)
    f = origins[:, None, :] - circles[None, :, :]  # [R, K, 2]
    d2 = f[:, :, 0] ** 2 + f[:, :, 1] ** 2
    if len(circles):
        c = d2 - radii * radii  # < 0: the origin is inside the circle
        if skip is not None:
            c[np.arange(len(origins)), skip] = np.inf
        b = dx[:, :, None] * f[:, None, :, 0] + dy[:, :, None] * f[:, None, :, 1]  # [R, B, K] = dir . f
        disc = b * b - c[:, None, :]
        hit = -b - np.sqrt(np.maximum(disc, 0.0))  # the nearer intersection along the ray
        hit = np.where((disc >= 0.0) & (hit >= 0.0), hit, np.inf)
        hit = np.where(c[:, None, :] < 0.0, 0.0, hit)
        t = np.minimum(t, hit.min(axis=2))
    return np.maximum(t, 0.0), d2


class MultiRobotNavEnv(ParallelEnv):
    metadata = {"name": "multi_robot_nav", "render_modes": ["rgb_array"], "is_parallelizable": True,
                "render_fps": int(round(1 / DT))}

    def __init__(self, map_name="empty", n_robots=3, n_beams=24, max_steps=200, render_mode=None,
                 continuous_actions=True, **ignored):
        if map_name not in MAP_NAMES:
            raise ValueError(f"multi_robot_nav: map_name must be one of {', '.join(MAP_NAMES)}, got {map_name!r}")
        n_robots = _check_int("n_robots", n_robots, 1)
        n_beams = _check_int("n_beams", n_beams, 4)
        max_steps = _check_int("max_steps", max_steps, 1)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"multi_robot_nav: render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not continuous_actions:
            raise ValueError("multi_robot_nav: only continuous actions are supported, got continuous_actions=False")
        self.map_name, self.n_robots, self.n_beams, self.max_steps = map_name, n_robots, n_beams, max_steps
        self.render_mode = render_mode
        self.possible_agents = [f"robot_{i}" for i in range(n_robots)]
        self.agents = []
        self.pillars = pillars(map_name)
        self.beam_offsets = 2.0 * np.pi * np.arange(n_beams) / n_beams
        # circles the lidar sees: the pillars, then the robots (each robot skips its own disc)
        self.circle_radii = np.concatenate([np.full(len(self.pillars), PILLAR_RADIUS), np.full(n_robots, ROBOT_RADIUS)])
        self.self_index = len(self.pillars) + np.arange(n_robots)
        self.act_low = np.array([0.0, -W_MAX])
        self.act_high = np.array([V_MAX, W_MAX])
        obs_low = np.concatenate([np.zeros(n_beams), [0.0, -1.0, -1.0, 0.0, -1.0]]).astype(np.float32)
        obs_high = np.ones(n_beams + 5, dtype=np.float32)
        self.observation_spaces = {a: spaces.Box(obs_low, obs_high, dtype=np.float32) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Box(self.act_low.astype(np.float32), self.act_high.astype(np.float32),
                                            dtype=np.float32) for a in self.possible_agents}
        self.np_random = None
        # episode state (filled by reset)
        self.pos = np.zeros((n_robots, 2))
        self.theta = np.zeros(n_robots)
        self.speed = np.zeros((n_robots, 2))  # last applied [v, w]
        self.goals = np.zeros((n_robots, 2))
        self.goal_dist = np.zeros(n_robots)
        self.arrived = np.zeros(n_robots, dtype=bool)
        self.collided = np.zeros(n_robots, dtype=bool)
        self.ranges = np.full((n_robots, n_beams), LIDAR_MAX)
        self.steps = 0

    def observation_space(self, agent):
        return self.observation_spaces[agent]

    def action_space(self, agent):
        return self.action_spaces[agent]

    # --- episode sampling ---
    def _sample_point(self, rng, rules):
        """A point drawn uniformly from where a start or goal may lie (clear of walls and pillars) with
        |p - q| >= d for every (q, d) in rules; None if SAMPLING_BATCHES batches of candidates all fail."""
        lim = ARENA_HALF - ROBOT_RADIUS - WALL_GAP
        pillar_d2 = (PILLAR_RADIUS + ROBOT_RADIUS + PILLAR_GAP) ** 2
        for _ in range(SAMPLING_BATCHES):
            p = rng.uniform(-lim, lim, (SAMPLING_BATCH, 2))
            ok = np.ones(SAMPLING_BATCH, dtype=bool)
            for q in self.pillars:
                ok &= np.sum((p - q) ** 2, axis=1) >= pillar_d2
            for q, d in rules:
                ok &= np.sum((p - q) ** 2, axis=1) >= d * d
            if ok.any():
                return p[np.argmax(ok)]
        return None

    def _sample_episode(self, rng):
        """Starts [R, 2], goals [R, 2] and headings [R] obeying the clearance rules of the docstring."""
        for _ in range(SAMPLING_ATTEMPTS):
            starts, goals = [], []
            for _ in range(self.n_robots):
                p = self._sample_point(rng, [(q, START_SEPARATION) for q in starts])
                if p is None:
                    break
                starts.append(p)
            else:
                for i in range(self.n_robots):
                    rules = [(q, GOAL_SEPARATION) for q in goals]
                    rules += [(q, GOAL_FROM_OWN_START if j == i else GOAL_FROM_OTHER_STARTS) for j, q in enumerate(starts)]
                    g = self._sample_point(rng, rules)
                    if g is None:
                        break
                    goals.append(g)
                else:
                    return np.array(starts), np.array(goals), rng.uniform(-np.pi, np.pi, self.n_robots)
        raise RuntimeError(f"multi_robot_nav: could not place {self.n_robots} robots and goals on map "
                           f"{self.map_name!r} with the required clearances")

    def reset(self, seed=None, options=None):
        if seed is not None or self.np_random is None:
            self.np_random = np.random.default_rng(seed)
        self.pos, self.goals, self.theta = self._sample_episode(self.np_random)
        self.speed = np.zeros((self.n_robots, 2))
        self.arrived = np.zeros(self.n_robots, dtype=bool)
        self.collided = np.zeros(self.n_robots, dtype=bool)
        self.steps = 0
        self.agents = list(self.possible_agents)
        self.goal_dist = np.hypot(*(self.goals - self.pos).T)
        self.ranges = self._sense()[0]
        return self._observe(), {a: {} for a in self.agents}

    # --- sensing ---
    def _sense(self):
        """Lidar ranges [R, B] (metres, clamped to [0.12, 3.5]) and, per robot, whether its disc overlaps a
        wall, a pillar or another robot's disc, at the current poses."""
        circles = np.concatenate([self.pillars, self.pos])
        t, d2 = cast_rays(self.pos, self.theta[:, None] + self.beam_offsets, circles, self.circle_radii,
                          self.self_index)
        n_p = len(self.pillars)
        d2[np.arange(self.n_robots), self.self_index] = np.inf
        touch = np.concatenate([np.full(n_p, (ROBOT_RADIUS + PILLAR_RADIUS) ** 2),
                                np.full(self.n_robots, (2 * ROBOT_RADIUS) ** 2)])
        hit = (np.abs(self.pos) > ARENA_HALF - ROBOT_RADIUS).any(axis=1) | (d2 < touch).any(axis=1)
        return np.clip(t, LIDAR_MIN, LIDAR_MAX), hit

    def scan(self):
        """Lidar ranges [R, B] in metres at the current poses, clamped to [0.12, 3.5]."""
        return self._sense()[0]

    def collisions(self):
        """Per robot: whether its disc overlaps a wall, a pillar or another robot's disc now."""
        return self._sense()[1]

    def _observe(self):
        """Observations from self.ranges, the goals and self.speed (see the module docstring)."""
        rel = self.goals - self.pos
        c, s = np.cos(self.theta), np.sin(self.theta)
        fwd = c * rel[:, 0] + s * rel[:, 1]
        left = c * rel[:, 1] - s * rel[:, 0]
        d = self.goal_dist
        safe = np.where(d > 0, d, 1.0)
        b = self.n_beams
        obs = np.empty((self.n_robots, b + 5), dtype=np.float32)
        obs[:, :b] = self.ranges * (1.0 / LIDAR_MAX)
        obs[:, b] = np.minimum(d * (1.0 / DIAGONAL), 1.0)
        obs[:, b + 1] = np.where(d > 0, left / safe, 0.0)
        obs[:, b + 2] = np.where(d > 0, fwd / safe, 1.0)
        obs[:, b + 3] = self.speed[:, 0] * (1.0 / V_MAX)
        obs[:, b + 4] = self.speed[:, 1] * (1.0 / W_MAX)
        return dict(zip(self.possible_agents, obs))

    # --- dynamics ---
    def step(self, actions):
        if not self.agents:
            raise RuntimeError("multi_robot_nav: step() called with no live agents; call reset() first")
        act = np.zeros((self.n_robots, 2))
        for i, a in enumerate(self.possible_agents):
            if a in actions:
                act[i] = actions[a]
        if not np.isfinite(act).all():
            raise ValueError("multi_robot_nav: actions must be finite numbers")
        act = np.minimum(np.maximum(act, self.act_low), self.act_high)
        act[self.arrived] = 0.0
        v, w = act[:, 0], act[:, 1]
        half = w * (0.5 * DT)
        ratio = np.divide(np.sin(half), half, out=np.ones(self.n_robots), where=half != 0.0)
        chord = v * DT * ratio  # exact arc: the chord has length (2 v / w) sin(w dt / 2)
        heading = self.theta + half
        self.pos = self.pos + (chord * np.array([np.cos(heading), np.sin(heading)])).T
        self.theta = (self.theta + w * DT + np.pi) % (2 * np.pi) - np.pi
        self.speed = act
        self.steps += 1

        prev = self.goal_dist
        self.goal_dist = np.hypot(*(self.goals - self.pos).T)
        self.ranges, touching = self._sense()
        new_collisions = touching & ~self.arrived
        self.collided |= new_collisions
        new_arrivals = (self.goal_dist < ARRIVAL_RADIUS) & ~self.arrived & ~new_collisions
        reward = np.where(self.arrived, 0.0, PROGRESS_SCALE * (prev - self.goal_dist))
        reward += ARRIVAL_BONUS * new_arrivals - COLLISION_PENALTY * new_collisions
        self.arrived |= new_arrivals
        self.speed[self.arrived] = 0.0

        obs = self._observe()
        agents = self.possible_agents
        terminated = bool(self.arrived.all() or self.collided.any())
        truncated = not terminated and self.steps >= self.max_steps
        rewards = dict(zip(agents, reward.tolist()))
        terms = dict.fromkeys(agents, terminated)
        truncs = dict.fromkeys(agents, truncated)
        if terminated or truncated:
            m = {"success_rate": float(self.arrived.all() and not self.collided.any()),
                 "collision_rate": float(self.collided.any()),
                 "arrivals": float(self.arrived.sum()), "steps": float(self.steps)}
            infos = {a: {"episode_metrics": dict(m)} for a in agents}
            self.agents = []
        else:
            infos = {a: {} for a in agents}
        return obs, rewards, terms, truncs, infos

    # --- rendering ---
    def render(self):
        if self.render_mode is None:
            import gymnasium

            gymnasium.logger.warn("multi_robot_nav: render() called without render_mode='rgb_array'")
            return None
        from PIL import Image, ImageDraw

        size = RENDER_SIZE
        scale = (size - 20) / (2 * ARENA_HALF)

        def px(p):
            return (size / 2 + p[0] * scale, size / 2 - p[1] * scale)

        def disc(draw, c, r, **kw):
            x, y = px(c)
            draw.ellipse([x - r * scale, y - r * scale, x + r * scale, y + r * scale], **kw)

        img = Image.new("RGB", (size, size), (255, 255, 255))
        draw = ImageDraw.Draw(img)
        lo, hi = px((-ARENA_HALF, ARENA_HALF)), px((ARENA_HALF, -ARENA_HALF))
        draw.rectangle([lo, hi], outline=(0, 0, 0), width=3)
        for c in self.pillars:
            disc(draw, c, PILLAR_RADIUS, fill=(120, 120, 120))
        colours = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
        angles = self.theta[:, None] + self.beam_offsets
        for i in range(self.n_robots):
            hits = self.pos[i] + self.ranges[i][:, None] * np.stack([np.cos(angles[i]), np.sin(angles[i])], axis=1)
            for h in hits:
                draw.line([px(self.pos[i]), px(h)], fill=(255, 190, 190), width=1)
        for i in range(self.n_robots):
            col = colours[i % len(colours)]
            disc(draw, self.goals[i], ARRIVAL_RADIUS, outline=col, width=3)
            disc(draw, self.pos[i], ROBOT_RADIUS, fill=col, outline=(0, 0, 0) if not self.collided[i] else (255, 0, 0),
                 width=2)
            tip = self.pos[i] + ROBOT_RADIUS * np.array([math.cos(self.theta[i]), math.sin(self.theta[i])])
            draw.line([px(self.pos[i]), px(tip)], fill=(0, 0, 0), width=3)
        return np.asarray(img, dtype=np.uint8).copy()

    def close(self):
        pass


def parallel_env(map_name="empty", n_robots=3, n_beams=24, max_steps=200, render_mode=None,
                 continuous_actions=True, **ignored):
    """The multi-robot navigation ParallelEnv (see the module docstring for its definition)."""
    return MultiRobotNavEnv(map_name=map_name, n_robots=n_robots, n_beams=n_beams, max_steps=max_steps,
                            render_mode=render_mode, continuous_actions=continuous_actions, **ignored)
