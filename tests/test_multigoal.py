"""simple_spread_multigoal (docs/reading.md section 11): API, seeding, captures, rewards, rendering."""
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from helpers import ROOT, TINY, read_eval, run_dir, run_script, tb_scalars
from mpe2 import simple_spread_v3
from pettingzoo.test import api_test, parallel_api_test

import simple_spread_multigoal as mg


def test_parallel_api():
    parallel_api_test(mg.parallel_env(continuous_actions=True), num_cycles=100)


@pytest.mark.parametrize("continuous", [True, False])
def test_aec_api(continuous):
    api_test(mg.env(continuous_actions=continuous), num_cycles=100)


def test_spaces_match_simple_spread():
    for n in (2, 3, 4):
        a, b = mg.parallel_env(N=n, continuous_actions=True), simple_spread_v3.parallel_env(N=n, continuous_actions=True)
        assert a.possible_agents == b.possible_agents
        for agent in a.possible_agents:
            assert a.observation_space(agent) == b.observation_space(agent)
            assert a.action_space(agent) == b.action_space(agent)


def rollout(seed, steps=75):
    env = mg.parallel_env(continuous_actions=True, max_cycles=100, capture_radius=0.3)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(0)
    traj = [np.concatenate(list(obs.values()))]
    for _ in range(steps):
        obs, rew, _, _, info = env.step({a: rng.uniform(0, 1, 5).astype(np.float32) for a in env.agents})
        traj.append(np.concatenate(list(obs.values()) + [np.array(list(rew.values()))]))
    return np.concatenate(traj), info


def test_same_seed_same_trajectory():
    (a, info_a), (b, _), (c, _) = rollout(1), rollout(1), rollout(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert info_a["agent_0"]["captures"] > 0  # the wide radius makes captures, so respawns are seeded too


def place(env, agent_pos, landmark_pos):
    world = env.unwrapped.world
    for a, p in zip(world.agents, agent_pos):
        a.state.p_pos, a.state.p_vel = np.array(p, dtype=float), np.zeros(2)
    for lm, p in zip(world.landmarks, landmark_pos):
        lm.state.p_pos = np.array(p, dtype=float)


NO_OP = np.array([0, 0, 0, 0, 0], dtype=np.float32)


def test_agent_on_landmark_triggers_exactly_one_capture():
    env = mg.parallel_env(continuous_actions=True, capture_bonus=1.0)
    env.reset(seed=0)
    place(env, [(0.5, 0.5), (-0.8, 0.8), (0.8, -0.8)], [(0.5, 0.5), (-0.2, -0.2), (0.0, 0.9)])
    ref = mg.parallel_env(continuous_actions=True, capture_bonus=0.0, capture_radius=0.0)  # same state, no captures
    ref.reset(seed=0)
    place(ref, [(0.5, 0.5), (-0.8, 0.8), (0.8, -0.8)], [(0.5, 0.5), (-0.2, -0.2), (0.0, 0.9)])
    _, rew, _, _, info = env.step({a: NO_OP for a in env.agents})
    _, ref_rew, _, _, _ = ref.step({a: NO_OP for a in ref.agents})
    assert info["agent_0"] == {"captures": 1, "step_captures": 1, "episode_metrics": {"captures": 1.0}}
    for a in env.agents:
        assert rew[a] == pytest.approx(ref_rew[a] + 1.0)  # the bonus, to every agent
    landmarks = env.unwrapped.world.landmarks
    moved = landmarks[0].state.p_pos
    assert not np.allclose(moved, (0.5, 0.5)) and np.all(np.abs(moved) <= 1.0)  # respawned inside [-1, 1]^2
    np.testing.assert_array_equal(landmarks[1].state.p_pos, (-0.2, -0.2))  # the others stay
    np.testing.assert_array_equal(landmarks[2].state.p_pos, (0.0, 0.9))


def test_without_capture_rewards_equal_simple_spread():
    env = mg.parallel_env(continuous_actions=True, capture_bonus=0.0)
    ref = simple_spread_v3.parallel_env(continuous_actions=True)
    env.reset(seed=5)
    ref.reset(seed=5)
    far = [(0.9, 0.9), (-0.9, 0.9), (0.9, -0.9)]
    for e in (env, ref):
        place(e, [(0.0, 0.0), (0.1, 0.1), (-0.5, -0.5)], far)  # two agents collide; no landmark within 0.1
    rng = np.random.default_rng(3)
    for _ in range(5):
        act = {a: rng.uniform(0, 0.3, 5).astype(np.float32) for a in env.agents}
        o1, r1, _, _, info = env.step(act)
        o2, r2, _, _, _ = ref.step(act)
        assert info["agent_0"]["step_captures"] == 0
        assert r1 == pytest.approx(r2)
        for a in env.agents:
            np.testing.assert_array_equal(o1[a], o2[a])


def test_rgb_array_render():
    env = mg.parallel_env(continuous_actions=True, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8 and frame.std() > 0
    env.close()


@pytest.mark.parametrize("script", ["maddpg.py", "matd3.py", "matd3_ahd.py"])
def test_scripts_train_on_multigoal(script, tmp_path):
    run_script(script, ["--env-id", "simple_spread_multigoal", *TINY], tmp_path)
    run = run_dir(tmp_path)
    rows = read_eval(run)
    assert "paper_return" not in rows[0]
    scalars = tb_scalars(run)  # eval/captures, the env's own metric: TensorBoard has eval.csv's numbers
    assert scalars["eval/captures"] == pytest.approx([float(r["captures"]) for r in rows], rel=1e-6)
    assert all(0 <= float(r["captures"]) <= 3 * 25 for r in rows) and "charts/captures" in scalars  # 3 goals a step


@pytest.mark.parametrize("script", ["maddpg.py", "matd3.py", "matd3_ahd.py"])
def test_script_copied_alone_trains_an_mpe2_task(script, tmp_path):
    """The scripts are copied out one by one: alone in an empty folder each still trains the mpe2 tasks, and the
    extra tasks that need a module next to it say so in one line."""
    shutil.copy(os.path.join(ROOT, script), tmp_path / script)
    out = subprocess.run([sys.executable, script, "--env-id", "simple_speaker_listener_v4", *TINY], cwd=tmp_path,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert len(read_eval(run_dir(tmp_path))) == 2  # evaluations at steps 150 and 300
    extra = (("multi_robot_nav_obstacles", "multi_robot_nav"), ("simple_spread_multigoal", "simple_spread_multigoal"))
    for env_id, module in extra:
        out = subprocess.run([sys.executable, script, "--env-id", env_id], cwd=tmp_path, capture_output=True, text=True)
        assert out.returncode != 0 and "Traceback" not in out.stderr
        assert out.stderr.strip().splitlines()[-1] == f"error: --env-id {env_id} needs {module}.py next to this script"


def test_env_module_with_a_missing_import_names_it(tmp_path):
    """A module that is there but lacks a dependency is not reported as missing itself."""
    shutil.copy(os.path.join(ROOT, "matd3.py"), tmp_path / "matd3.py")
    (tmp_path / "multi_robot_nav.py").write_text("import not_a_module_xyz\n")
    out = subprocess.run([sys.executable, "matd3.py", "--env-id", "multi_robot_nav"], cwd=tmp_path,
                         capture_output=True, text=True)
    assert out.returncode != 0 and "not_a_module_xyz" in out.stderr and "next to this script" not in out.stderr


def test_script_alone_without_the_module_says_so(tmp_path):
    shutil.copy(os.path.join(ROOT, "matd3.py"), tmp_path / "matd3.py")
    out = subprocess.run([sys.executable, "matd3.py", "--env-id", "simple_spread_multigoal"], cwd=tmp_path,
                         capture_output=True, text=True)
    assert out.returncode != 0 and "Traceback" not in out.stderr
    assert "simple_spread_multigoal.py" in out.stderr.strip().splitlines()[-1]
