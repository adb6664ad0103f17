"""multi_robot_nav (issue 13): API, seeding, lidar geometry, kinematics, collisions, arrivals, truncation,
bad input, rendering, checkpoint round-trip and a scripted controller against random actions."""
import math
import os

import numpy as np
import pytest
from nav_reference import run as reference_run
from pettingzoo.test import parallel_api_test

import matd3
import multi_robot_nav as nav

MAPS = ("empty", "obstacles")
H, R = nav.ARENA_HALF, nav.ROBOT_RADIUS


def place(env, pos, theta, goals=None):
    """Put the robots of a reset env at known poses (and goals), as if the episode had just started there."""
    env.pos = np.array(pos, dtype=float)
    env.theta = np.array(theta, dtype=float)
    if goals is not None:
        env.goals = np.array(goals, dtype=float)
    env.goal_dist = np.hypot(*(env.goals - env.pos).T)
    env.speed = np.zeros((env.n_robots, 2))
    env.ranges = env.scan()
    return env._observe()


def fresh(map_name="empty", **kw):
    env = nav.parallel_env(map_name=map_name, **kw)
    env.reset(seed=0)
    return env


def act(env, v, w):
    return {a: np.array([v, w], dtype=np.float32) for a in env.agents}


# --- API, spaces, seeding ---
@pytest.mark.parametrize("map_name", MAPS)
def test_parallel_api(map_name):
    parallel_api_test(nav.parallel_env(map_name=map_name), num_cycles=300)


def test_spaces_and_metadata():
    env = nav.parallel_env(n_robots=4, n_beams=16)
    assert env.possible_agents == ["robot_0", "robot_1", "robot_2", "robot_3"]
    assert env.unwrapped is env
    assert env.metadata["name"] == "multi_robot_nav" and env.metadata["render_modes"] == ["rgb_array"]
    assert env.metadata["is_parallelizable"]
    for a in env.possible_agents:
        assert env.observation_space(a) is env.observation_space(a) and env.action_space(a) is env.action_space(a)
        assert env.observation_space(a).shape == (16 + 5,) and env.observation_space(a).dtype == np.float32
        np.testing.assert_allclose(env.action_space(a).low, [0.0, -1.82])
        np.testing.assert_allclose(env.action_space(a).high, [0.26, 1.82])
    assert nav.parallel_env(max_cycles=25, unknown=1).max_steps == 200  # extra keywords are ignored


def rollout(map_name, seed, steps=300):
    """Observations and rewards of `steps` random-action steps, resetting (unseeded) after each episode."""
    env = nav.parallel_env(map_name=map_name)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    out = []
    for _ in range(steps):
        if not env.agents:
            obs, _ = env.reset()
        out.append(np.concatenate(list(obs.values())))
        for a, o in obs.items():
            assert env.observation_space(a).contains(o), (a, o)
        obs, rew, _, _, _ = env.step({a: rng.uniform([0, -1.82], [0.26, 1.82]).astype(np.float32) for a in env.agents})
        out.append(np.array(list(rew.values())))
    return np.concatenate(out)


@pytest.mark.parametrize("map_name", MAPS)
def test_same_seed_same_episodes(map_name):
    a, b, c = rollout(map_name, 7), rollout(map_name, 7), rollout(map_name, 8)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)


@pytest.mark.parametrize("map_name", MAPS)
def test_sampled_starts_and_goals_keep_clearances(map_name):
    env = nav.parallel_env(map_name=map_name)
    env.reset(seed=3)
    lim = H - R - nav.WALL_GAP
    for _ in range(50):
        env.reset()
        for pts in (env.pos, env.goals):
            assert np.all(np.abs(pts) <= lim)
            if len(env.pillars):
                d = np.linalg.norm(pts[:, None] - env.pillars[None], axis=2)
                assert d.min() >= nav.PILLAR_RADIUS + R + nav.PILLAR_GAP
            d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(3) * 9
            assert d.min() >= 1.0
        cross = np.linalg.norm(env.goals[:, None] - env.pos[None], axis=2)
        assert np.all(np.diag(cross) >= nav.GOAL_FROM_OWN_START)
        assert np.all((cross + np.eye(3) * 9) >= nav.GOAL_FROM_OTHER_STARTS)
        assert not env.collisions().any()


# --- lidar ---
def test_lidar_reads_wall_distance_on_front_beam():
    env = fresh(n_robots=1)
    place(env, [(1.0, 0.3)], [0.0])
    assert env.ranges[0, 0] == pytest.approx(1.5)  # wall x = 2.5 straight ahead
    assert env.ranges[0, 6] == pytest.approx(2.2)  # beam 6 of 24 looks left (+90 degrees): wall y = 2.5
    assert env.ranges[0, 12] == pytest.approx(3.5)  # behind: wall 3.5 away, exactly the max range
    assert env.ranges[0, 18] == pytest.approx(2.8)
    obs = place(env, [(0.3, -1.0)], [math.pi / 2])  # turned to face +y: the front beam follows the heading
    assert env.ranges[0, 0] == pytest.approx(3.5)
    assert env.ranges[0, 18] == pytest.approx(2.2)  # right of a robot facing +y is +x
    np.testing.assert_allclose(obs["robot_0"][:24], env.ranges[0] / 3.5, rtol=1e-6)


def test_lidar_max_range_when_nothing_is_hit():
    env = fresh(n_robots=1, n_beams=8)
    place(env, [(0.0, 0.0)], [0.0])
    np.testing.assert_allclose(env.ranges[0], [2.5, 3.5] * 4)  # the diagonals reach 3.54 m: clamped to 3.5


def test_lidar_sees_pillars():
    env = fresh("obstacles", n_robots=1)
    place(env, [(0.6, 0.6)], [0.0])  # pillars at (0, 0), (1.2, 0), (0, 1.2), (1.2, 1.2) around it
    expected = math.hypot(0.6, 0.6) - nav.PILLAR_RADIUS
    for beam in (3, 9, 15, 21):  # 45, 135, 225, 315 degrees
        assert env.ranges[0, beam] == pytest.approx(expected)
    assert env.ranges[0, 0] == pytest.approx(1.9)  # between the pillars to the wall
    place(env, [(0.6, 0.6)], [math.pi / 4])
    assert env.ranges[0, 0] == pytest.approx(expected)
    empty = fresh("empty", n_robots=1)
    place(empty, [(0.6, 0.6)], [math.pi / 4])
    assert empty.ranges[0, 0] == pytest.approx(min(3.5, 1.9 * math.sqrt(2)))  # no pillars on the empty map


def test_lidar_sees_other_robots_not_itself():
    env = fresh(n_robots=2)
    place(env, [(0.0, 0.0), (1.0, 0.0)], [0.0, 0.0])
    assert env.ranges[0, 0] == pytest.approx(1.0 - R)  # robot 1's disc ahead
    assert env.ranges[1, 12] == pytest.approx(1.0 - R)  # robot 0's disc behind robot 1
    assert env.ranges[0, 6] == pytest.approx(2.5) and env.ranges[1, 0] == pytest.approx(1.5)  # own disc unseen
    place(env, [(0.0, 0.0), (0.3, 0.0)], [0.0, 0.0])  # overlapping: 0.08 m is under the minimum range
    assert env.ranges[0, 0] == pytest.approx(nav.LIDAR_MIN)
    assert env.collisions().all()


def reference_ranges(env):
    """Per-beam scalar ray casting (walls, pillars, other robots), clamped like the LDS-01."""
    out = np.zeros((env.n_robots, env.n_beams))
    circles = [(c, nav.PILLAR_RADIUS, None) for c in env.pillars] + [(p, R, j) for j, p in enumerate(env.pos)]
    for i, (p, th) in enumerate(zip(env.pos, env.theta)):
        for k in range(env.n_beams):
            a = th + 2 * math.pi * k / env.n_beams
            d = np.array([math.cos(a), math.sin(a)])
            best = min(((math.copysign(H, d[ax]) - p[ax]) / d[ax]) for ax in (0, 1) if abs(d[ax]) > 1e-12)
            for c, r, owner in circles:
                if owner == i:
                    continue
                f = p - c
                b, cc = f @ d, f @ f - r * r
                if cc < 0:
                    best = 0.0
                elif b * b >= cc and -b - math.sqrt(b * b - cc) >= 0:
                    best = min(best, -b - math.sqrt(b * b - cc))
            out[i, k] = min(max(best, nav.LIDAR_MIN), nav.LIDAR_MAX)
    return out


@pytest.mark.parametrize("map_name", MAPS)
def test_lidar_matches_scalar_ray_casting(map_name):
    env = nav.parallel_env(map_name=map_name, n_beams=37)
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(20):
        place(env, rng.uniform(-2.2, 2.2, (3, 2)), rng.uniform(-np.pi, np.pi, 3))
        np.testing.assert_allclose(env.ranges, reference_ranges(env), rtol=1e-9, atol=1e-9)


# --- kinematics ---
def test_straight_line_turn_in_place_arc_and_clipping():
    env = fresh(n_robots=1)
    place(env, [(0.0, 0.0)], [0.0], goals=[(-2.0, -2.0)])
    obs, *_ = env.step(act(env, 0.26, 0.0))
    np.testing.assert_allclose(env.pos[0], [0.26 * 0.25, 0.0], atol=1e-12)
    np.testing.assert_allclose(obs["robot_0"][-2:], [1.0, 0.0])  # normalised speeds
    place(env, [(0.0, 0.0)], [0.3])
    obs, *_ = env.step(act(env, 0.0, 1.82))
    np.testing.assert_allclose(env.pos[0], [0.0, 0.0], atol=1e-12)
    assert env.theta[0] == pytest.approx(0.3 + 1.82 * 0.25)
    np.testing.assert_allclose(obs["robot_0"][-2:], [0.0, 1.0])
    v, w, th = 0.25, -1.0, 0.5  # (exact in float32) an arc: exact integration of the unicycle over 0.25 s
    place(env, [(0.1, 0.2)], [th])
    env.step(act(env, v, w))
    th1 = th + w * 0.25
    np.testing.assert_allclose(env.pos[0], [0.1 + v / w * (math.sin(th1) - math.sin(th)),
                                            0.2 - v / w * (math.cos(th1) - math.cos(th))], atol=1e-12)
    assert env.theta[0] == pytest.approx(th1)
    for raw, clipped in (((1.0, 5.0), (0.26, 1.82)), ((-1.0, -5.0), (0.0, -1.82))):
        a, b = fresh(n_robots=1), fresh(n_robots=1)
        for e in (a, b):
            place(e, [(0.0, 0.0)], [0.0], goals=[(-2.0, -2.0)])
        oa, ra, *_ = a.step(act(a, *raw))
        ob, rb, *_ = b.step({"robot_0": np.array(clipped, dtype=np.float64)})  # the limits exactly
        np.testing.assert_array_equal(a.pos, b.pos)
        np.testing.assert_array_equal(oa["robot_0"], ob["robot_0"])
        assert ra == rb


def test_heading_wraps_and_missing_action_stops():
    env = fresh(n_robots=2)
    place(env, [(-1.0, 0.0), (1.0, 0.0)], [3.0, 0.0])
    env.step({"robot_0": np.array([0.0, 1.82])})  # robot_1 gives no action: it stays put
    assert -math.pi <= env.theta[0] < math.pi and env.theta[0] == pytest.approx(3.0 + 0.455 - 2 * math.pi)
    np.testing.assert_array_equal(env.pos[1], [1.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        env.step({"robot_0": np.array([np.nan, 0.0])})


# --- collisions, arrivals, truncation ---
def assert_final(env, term, trunc, infos, terminated, **metrics):
    """The episode's last step: terminated xor truncated for every agent, no agents left, the metrics."""
    if terminated:
        assert all(term.values()) and not any(trunc.values())
    else:
        assert all(trunc.values()) and not any(term.values())
    assert env.agents == []
    for a in env.possible_agents:
        m = infos[a]["episode_metrics"]
        assert set(m) == {"success_rate", "collision_rate", "arrivals", "steps"}
        assert all(isinstance(v, float) for v in m.values())
        for k, v in metrics.items():
            assert m[k] == v, (k, m)


def test_collision_with_wall():
    env = fresh(n_robots=1)
    place(env, [(H - R - 0.03, 0.0)], [0.0], goals=[(-2.0, 0.0)])
    _, rew, term, trunc, infos = env.step(act(env, 0.26, 0.0))
    assert rew["robot_0"] == pytest.approx(-5.0 * 0.065 - 5.0)  # moved away from the goal, then the penalty
    assert all(term.values()) and not any(trunc.values())
    assert_final(env, term, trunc, infos, terminated=True, collision_rate=1.0, success_rate=0.0, arrivals=0.0,
                 steps=1.0)


def test_collision_with_pillar():
    env = fresh("obstacles", n_robots=1)
    place(env, [(0.4, 0.0)], [math.pi], goals=[(-1.9, -1.9)])  # facing the pillar at the origin, 0.03 m gap
    _, rew, term, trunc, infos = env.step(act(env, 0.0, 0.0))
    assert rew["robot_0"] == 0.0 and not any(term.values())  # standing still is fine
    _, rew, term, trunc, infos = env.step(act(env, 0.26, 0.0))
    assert rew["robot_0"] < -4.5 and all(term.values())
    assert_final(env, term, trunc, infos, terminated=True, collision_rate=1.0, success_rate=0.0, steps=2.0)


def test_collision_between_robots():
    env = fresh(n_robots=3)
    place(env, [(0.0, 0.0), (0.5, 0.0), (-1.5, 1.5)], [0.0, math.pi, 0.0],
          goals=[(1.5, -1.5), (-1.5, -1.5), (1.5, 1.5)])
    _, rew, term, trunc, infos = env.step({"robot_0": np.array([0.26, 0.0]), "robot_1": np.array([0.26, 0.0]),
                                           "robot_2": np.array([0.0, 0.0])})
    assert rew["robot_0"] < -4.5 and rew["robot_1"] < -4.5 and rew["robot_2"] == 0.0  # only the two that met
    np.testing.assert_array_equal(env.collided, [True, True, False])
    assert_final(env, term, trunc, infos, terminated=True, collision_rate=1.0, success_rate=0.0)


def test_arrival_holds_still_and_all_arrived_is_success():
    env = fresh(n_robots=2)
    place(env, [(0.0, 0.0), (1.0, 1.0)], [0.0, 0.0], goals=[(0.25, 0.0), (1.0, -1.0)])
    obs, rew, term, trunc, infos = env.step(act(env, 0.26, 0.0))
    assert rew["robot_0"] == pytest.approx(5.0 * 0.065 + 5.0)  # progress + arrival bonus
    assert env.arrived.tolist() == [True, False] and not any(term.values()) and infos["robot_0"] == {}
    np.testing.assert_array_equal(obs["robot_0"][-2:], [0.0, 0.0])
    held = env.pos[0].copy()
    obs, rew, term, _, _ = env.step(act(env, 0.26, 1.82))  # robot_0's actions are now ignored
    np.testing.assert_array_equal(env.pos[0], held)
    assert rew["robot_0"] == 0.0 and env.speed[0].tolist() == [0.0, 0.0] and not any(term.values())
    assert env.agents == ["robot_0", "robot_1"]  # an arrived robot stays until the episode ends
    place(env, [held, (1.0, -0.75)], [0.0, -math.pi / 2])  # robot_1 next to its goal, facing it
    _, rew, term, trunc, infos = env.step(act(env, 0.26, 0.0))
    assert rew["robot_0"] == 0.0 and rew["robot_1"] == pytest.approx(5.0 * 0.065 + 5.0)
    assert all(term.values()) and not any(trunc.values())
    assert_final(env, term, trunc, infos, terminated=True, success_rate=1.0, collision_rate=0.0, arrivals=2.0,
                 steps=3.0)


def test_hitting_an_arrived_robot_is_a_collision():
    env = fresh(n_robots=2)
    place(env, [(0.0, 0.0), (0.5, 0.0)], [0.0, 0.0], goals=[(1.5, 0.0), (0.6, 0.0)])
    env.arrived[1] = True  # robot_1 sits on its goal
    _, rew, term, _, infos = env.step(act(env, 0.26, 0.0))
    assert rew["robot_0"] < -4.5 and rew["robot_1"] == 0.0 and all(term.values())
    assert infos["robot_0"]["episode_metrics"]["collision_rate"] == 1.0


def test_truncation_at_max_steps():
    env = nav.parallel_env(max_steps=5)
    env.reset(seed=1)
    for t in range(5):
        _, rew, term, trunc, infos = env.step(act(env, 0.0, 0.5))  # turning in place: never arrives or collides
        assert not any(term.values())
        assert all(trunc.values()) == (t == 4)
        assert all(i == {} for i in infos.values()) == (t < 4)
    assert_final(env, term, trunc, infos, terminated=False, success_rate=0.0, collision_rate=0.0, arrivals=0.0,
                 steps=5.0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


# --- bad input ---
@pytest.mark.parametrize("kwargs, name", [
    ({"map_name": "maze"}, "map_name"), ({"n_robots": 0}, "n_robots"), ({"n_beams": 2}, "n_beams"),
    ({"max_steps": 0}, "max_steps"), ({"n_robots": 2.5}, "n_robots"), ({"continuous_actions": False}, "continuous"),
    ({"render_mode": "human"}, "render_mode"),
])
def test_bad_input(kwargs, name):
    with pytest.raises(ValueError, match=f"^multi_robot_nav: .*{name}"):
        nav.parallel_env(**kwargs)


# --- rendering and checkpoints ---
@pytest.mark.parametrize("map_name", MAPS)
def test_rgb_array_render(map_name):
    env = nav.parallel_env(map_name=map_name, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(act(env, 0.26, 0.3))
    frame = env.render()
    assert frame.shape == (nav.RENDER_SIZE, nav.RENDER_SIZE, 3) and frame.dtype == np.uint8
    assert (frame != 255).any(axis=2).mean() > 0.02  # walls, pillars, robots, goals, rays on white
    with pytest.warns(UserWarning, match="render_mode"):
        assert nav.parallel_env().render() is None  # no render mode: nothing drawn


@pytest.mark.parametrize("map_name", MAPS)
def test_checkpoint_round_trip(map_name):
    env = nav.parallel_env(map_name=map_name, max_steps=40)
    env.reset(seed=5)
    rng = np.random.default_rng(1)
    actions = [{a: np.array([0.1, x], dtype=np.float32) for a, x in zip(env.possible_agents, rng.uniform(-1, 1, 3))}
               for _ in range(200)]

    def play(e, start):
        out = []
        for a in actions[start:]:
            if not e.agents:
                obs, _ = e.reset()  # the restored Generator must give the same next episode too
                out.append(np.concatenate(list(obs.values())))
                continue
            obs, rew, term, trunc, _ = e.step(a)
            out.append(np.concatenate(list(obs.values()) + [list(rew.values()), list(term.values())]))
        return np.concatenate(out)

    for a in actions[:7]:
        env.step(a)
    saved = matd3.env_state(env)  # what a script's checkpoint stores of the env, and how it restores it
    other = nav.parallel_env(map_name=map_name, max_steps=40)
    other.reset(seed=99)
    matd3.set_env_state(other, saved)
    np.testing.assert_array_equal(play(env, 7), play(other, 7))


# --- a scripted controller beats random actions ---
@pytest.mark.parametrize("map_name, scripted_min", [("empty", 0.85), ("obstacles", 0.7)])
def test_scripted_controller_beats_random(map_name, scripted_min):
    scripted = reference_run("scripted", map_name, episodes=20, seed=0)
    random = reference_run("random", map_name, episodes=20, seed=0)
    assert scripted["success_rate"] >= scripted_min, scripted
    assert scripted["collision_rate"] <= 0.1, scripted
    assert random["success_rate"] <= 0.1, random
    assert scripted["success_rate"] >= random["success_rate"] + 0.6


@pytest.mark.parametrize("script", ["maddpg.py", "matd3.py", "matd3_ahd.py"])
@pytest.mark.parametrize("env_id", ["multi_robot_nav", "multi_robot_nav_obstacles"])
def test_scripts_train_on_both_maps(script, env_id, tmp_path):
    from helpers import TINY, read_eval, run_dir, run_script, tb_scalars

    run_script(script, ["--env-id", env_id, *TINY], tmp_path)
    run = run_dir(tmp_path)
    rows = read_eval(run)
    assert [int(r["global_step"]) for r in rows] == [150, 300] and "paper_return" not in rows[0]
    bounds = {"success_rate": 1, "collision_rate": 1, "arrivals": 3, "steps": 200}
    for key, bound in bounds.items():
        assert 0 <= float(rows[-1][key]) <= bound, key
    assert float(rows[-1]["success_rate"]) + float(rows[-1]["collision_rate"]) <= 1  # an episode is at most one
    scalars = tb_scalars(run)
    for key in ("success_rate", "collision_rate", "arrivals"):  # TensorBoard has eval.csv's numbers
        assert scalars[f"eval/{key}"] == pytest.approx([float(r[key]) for r in rows], rel=1e-6), key
    assert "charts/success_rate" in scalars


def test_capture_video_on_the_obstacle_map(tmp_path):
    from PIL import Image
    from helpers import TINY, read_eval, run_dir, run_script

    run_script("matd3.py", ["--env-id", "multi_robot_nav_obstacles", "--capture-video", *TINY], tmp_path)
    last = read_eval(run_dir(tmp_path))[-1]  # one evaluation episode: its steps are the GIF's
    with Image.open(os.path.join(run_dir(tmp_path), "videos", "step300.gif")) as im:
        assert im.format == "GIF" and im.size[0] >= 200
        # every state from the reset to the one after the last step (the arrival or the crash is shown) ...
        assert im.n_frames == int(float(last["steps"])) + 1
        # ... at the env's own pace: one frame per 0.25 s control period
        assert im.info["duration"] == 1000 / nav.parallel_env().metadata["render_fps"] == 250
