"""Unit tests of the pieces every script shares: action mapping, returns, truncation, targets."""
import numpy as np
import pytest
import torch

import maddpg
import matd3


def test_action_mapping_spans_the_env_box():
    env = matd3.make_env("simple_speaker_listener_v4")
    spec = matd3.EnvSpec(env)
    acts = np.zeros((spec.n, spec.act_pad), dtype=np.float32)
    acts[0, :3] = [-1.0, 0.0, 1.0]
    acts[1, :5] = [1.0, -1.0, 0.5, -0.5, 0.0]
    out = spec.env_actions(acts)
    np.testing.assert_allclose(out["speaker_0"], [0.0, 0.5, 1.0])  # mpe2 box is [0, 1]
    np.testing.assert_allclose(out["listener_0"], [1.0, 0.0, 0.75, 0.25, 0.5])
    assert out["speaker_0"].shape == (3,) and out["listener_0"].shape == (5,)  # padding never reaches the env
    for a in spec.agents:
        assert env.action_space(a).contains(out[a].astype(np.float32))


def test_obs_padding_layout():
    env = matd3.make_env("simple_speaker_listener_v4")
    spec = matd3.EnvSpec(env)
    obs, _ = env.reset(seed=0)
    arr = spec.obs_array(obs)
    assert arr.shape == (2, 11)
    np.testing.assert_array_equal(arr[0, :3], obs["speaker_0"])
    np.testing.assert_array_equal(arr[0, 3:], 0.0)
    np.testing.assert_array_equal(arr[1], obs["listener_0"])
    flat = torch.from_numpy(arr).flatten()
    np.testing.assert_array_equal(flat[spec.obs_idx].numpy(), np.concatenate([obs["speaker_0"], obs["listener_0"]]))


def test_paper_return_formula():
    assert matd3.paper_return("simple_spread_v3", -30.0, 3, 25) == pytest.approx(2 * -30.0 - 75)
    assert matd3.paper_return("simple_spread_v3", -10.0, 4, 10) == pytest.approx(-20.0 - 40)
    assert matd3.paper_return("simple_speaker_listener_v4", -12.5, 2) == -12.5
    assert matd3.paper_return("simple_v3", -3.0, 1) is None


def test_paper_return_matches_old_mpe_reward_on_a_real_episode():
    # old MPE spread: every agent gets  -sum_l min_a dist - (collisions incl. itself); mpe2 halves and splits it
    env = matd3.make_env("simple_spread_v3")
    spec = matd3.EnvSpec(env)
    env.reset(seed=3)
    world = env.unwrapped.world
    team, old = 0.0, 0.0
    rng = np.random.default_rng(0)
    while env.agents:
        _, rew, _, _, _ = env.step(spec.env_actions(rng.uniform(-1, 1, (3, 5)).astype(np.float32)))
        team += sum(rew.values())
        dist = sum(min(np.linalg.norm(a.state.p_pos - lm.state.p_pos) for a in world.agents) for lm in world.landmarks)
        for a in world.agents:
            hits = sum(env.unwrapped.scenario.is_collision(a, b) for b in world.agents)  # counts itself
            old += -dist - hits
    assert matd3.paper_return("simple_spread_v3", team, 3, 25) == pytest.approx(old, abs=1e-6)


def test_mpe2_episodes_truncate_at_25_steps_and_store_no_done():
    """The env side of "truncation is not termination" (the scripts' loops: test_wiring.py)."""
    env = matd3.make_env("simple_spread_v3")
    spec = matd3.EnvSpec(env)
    rb = matd3.ReplayBuffer(100, spec, "cpu")
    obs, _ = env.reset(seed=0)
    truncated = False
    while env.agents:
        act = np.zeros((spec.n, spec.act_pad), dtype=np.float32)
        next_obs, rew, term, trunc, _ = env.step(spec.env_actions(act))
        rb.add(spec.obs_array(obs), act, [rew[a] for a in spec.agents], spec.obs_array(next_obs),
               [term[a] for a in spec.agents])
        truncated = all(trunc.values())
        obs = next_obs
    assert truncated and rb.size == matd3.MAX_CYCLES
    assert rb.get(torch.arange(rb.size))["done"].abs().sum() == 0  # the target bootstraps at the 25-step limit


def test_replay_buffer_roundtrip_and_wraparound():
    env = matd3.make_env("simple_speaker_listener_v4")
    spec = matd3.EnvSpec(env)
    rb = matd3.ReplayBuffer(3, spec, "cpu")
    for k in range(5):
        obs = np.full((2, 11), k, dtype=np.float32)
        act = np.full((2, 5), -k, dtype=np.float32)
        slot = rb.add(obs, act, [k, 2 * k], obs + 1, [0, 1])
        assert slot == k % 3
    assert rb.size == 3
    batch = rb.get(torch.tensor([0, 1, 2]))
    np.testing.assert_array_equal(batch["obs"][:, 0, 0].numpy(), [3, 4, 2])
    np.testing.assert_array_equal(batch["rew"][:, 1].numpy(), [6, 8, 4])
    np.testing.assert_array_equal(batch["act"][0, 1].numpy(), [-3] * 5)
    np.testing.assert_array_equal(batch["next_obs"][2, 1].numpy(), [3] * 11)
    np.testing.assert_array_equal(batch["done"][1].numpy(), [0, 1])


def test_td3_target_clipped_double_q():
    rew = torch.tensor([[1.0, -1.0, 0.5]])
    done = torch.tensor([[0.0, 0.0, 1.0]])
    q1 = torch.tensor([[2.0, 5.0, 100.0]])
    q2 = torch.tensor([[3.0, 4.0, -100.0]])
    y = matd3.td3_target(rew, done, q1, q2, gamma=0.9)
    torch.testing.assert_close(y, torch.tensor([[1.0 + 0.9 * 2.0, -1.0 + 0.9 * 4.0, 0.5]]))


def test_ddpg_target():
    y = maddpg.ddpg_target(torch.tensor([1.0, 2.0]), torch.tensor([0.0, 1.0]), torch.tensor([3.0, 7.0]), 0.5)
    torch.testing.assert_close(y, torch.tensor([2.5, 2.0]))


def test_target_policy_smoothing_bounds():
    torch.manual_seed(0)
    mu = torch.tensor([-1.0, -0.9, 0.0, 0.9, 1.0]).repeat(20000, 1)
    out = matd3.smoothed_target_actions(mu.clone(), policy_noise=0.2, noise_clip=0.5)
    assert out.min() >= -1.0 and out.max() <= 1.0
    noise = out[:, 2] - mu[:, 2]  # the unclipped action: noise itself
    assert noise.abs().max() <= 0.5 + 1e-6 and noise.abs().max() > 0.45
    assert abs(noise.std().item() - 0.2) < 0.01  # clipping at 2.5 sigma barely changes the std
    assert abs(noise.mean().item()) < 0.01
    torch.testing.assert_close(matd3.smoothed_target_actions(mu.clone(), 0.0, 0.5), mu)


def test_linear_noise_schedule():
    assert matd3.linear_schedule(0.2, 0.05, 100, 0) == 0.2
    assert matd3.linear_schedule(0.2, 0.05, 100, 50) == pytest.approx(0.125)
    assert matd3.linear_schedule(0.2, 0.05, 100, 1000) == pytest.approx(0.05)
    assert matd3.linear_schedule(0.2, 0.05, 0, 1000) == 0.2


def test_per_agent_gradient_clipping_matches_torch():
    torch.manual_seed(0)
    # Q1 and Q2 weights and biases of n = 3 agents; one agent's gradient is tiny and must stay unclipped
    grads = [torch.randn(3, 4, 3) * 10, torch.randn(3, 1, 3), torch.randn(3, 4, 3), torch.randn(3, 1, 3)]
    for g in grads:
        g[1] *= 1e-3
    clipped = [g.clone() for g in grads]
    matd3.clip_grad_norm_per_agent_(clipped, 1.0, 3)
    for i in range(3):
        ref = [torch.nn.Parameter(torch.zeros_like(g[i])) for g in grads]  # Q1_i and Q2_i clip together
        for p, g in zip(ref, grads):
            p.grad = g[i].clone()
        torch.nn.utils.clip_grad_norm_(ref, 1.0)
        for p, g in zip(ref, clipped):
            torch.testing.assert_close(p.grad, g[i])
    torch.testing.assert_close(clipped[0][1], grads[0][1])
