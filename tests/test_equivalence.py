"""The batched networks compute the same maths as separate per-agent networks and optimisers: matd3.py's `MATD3`
against `PerAgentMATD3` in benchmarks/sps.py, the textbook per-agent MATD3 (one actor, two critics and two Adams
per agent, a loop over agents)."""
import pytest
import torch

import matd3
import sps  # benchmarks/sps.py: the per-agent-loop reference


def copy_into_reference(batched, ref):
    with torch.no_grad():
        n = ref.spec.n
        for i in range(n):
            nets = [(batched.actor, i, ref.actors[i]), (batched.qf1, i, ref.q1s[i]), (batched.qf2, i, ref.q2s[i])]
            nets += [(batched.target_actor, i, ref.target_actors[i]), (batched.target_qf1, i, ref.target_q1s[i]),
                     (batched.target_qf2, i, ref.target_q2s[i])]
            for net, member, seq in nets:
                linears = [m for m in seq if isinstance(m, torch.nn.Linear)]
                for layer, lin in zip(net.layers, linears):
                    d_out, d_in = lin.weight.shape
                    lin.weight.copy_(layer.weight[member, :d_in, :d_out].T)
                    lin.bias.copy_(layer.bias[member, 0, :d_out])


def assert_same(batched, ref, atol):
    n = ref.spec.n
    for i in range(n):
        for net, member, seq in [(batched.actor, i, ref.actors[i]), (batched.qf1, i, ref.q1s[i]),
                                 (batched.qf2, i, ref.q2s[i]), (batched.target_actor, i, ref.target_actors[i]),
                                 (batched.target_qf1, i, ref.target_q1s[i]), (batched.target_qf2, i, ref.target_q2s[i])]:
            linears = [m for m in seq if isinstance(m, torch.nn.Linear)]
            for layer, lin in zip(net.layers, linears):
                d_out, d_in = lin.weight.shape
                torch.testing.assert_close(layer.weight[member, :d_in, :d_out].T, lin.weight, atol=atol, rtol=0)
                torch.testing.assert_close(layer.bias[member, 0, :d_out], lin.bias, atol=atol, rtol=0)
                # the padding stays exactly zero
                assert layer.weight[member, d_in:, :].abs().sum() == 0 and layer.weight[member, :, d_out:].abs().sum() == 0


@pytest.mark.parametrize("env_id", ["simple_speaker_listener_v4", "simple_spread_v3"])
def test_batched_matd3_equals_per_agent_networks(env_id):
    torch.manual_seed(0)
    # smoothing noise off: both sides then draw no random numbers; a small clip norm so clipping acts
    args = matd3.Args(env_id=env_id, policy_noise=0.0, max_grad_norm=0.5)
    env = matd3.make_env(env_id)
    spec = matd3.EnvSpec(env)
    batched = matd3.MATD3(spec, args, torch.device("cpu"))
    ref = sps.PerAgentMATD3(spec, args)
    copy_into_reference(batched, ref)
    assert_same(batched, ref, atol=0)
    before = [p.detach().clone() for p in batched.actor_params + batched.qf_params]
    rb = matd3.ReplayBuffer(512, spec, "cpu")
    obs, _ = env.reset(seed=0)
    gen = torch.Generator().manual_seed(1)
    for _ in range(300):
        act = torch.zeros(spec.n, spec.act_pad)
        for i, d in enumerate(spec.act_dims):
            act[i, :d] = torch.rand(d, generator=gen) * 2 - 1
        next_obs, rew, term, _, _ = env.step(spec.env_actions(act.numpy()))
        rb.add(spec.obs_array(obs), act.numpy(), [rew[a] for a in spec.agents], spec.obs_array(next_obs),
               [term[a] for a in spec.agents])
        obs = next_obs if env.agents else env.reset()[0]
    for step in range(1, 7):
        batch, weights, _ = rb.sample(256)  # uniform replay: unit IS weights
        batched.update_critic(batch, weights)
        ref.update_critic(batch)
        if step % 2 == 0:
            batched.update_actor(batch)
            ref.update_actor(batch)
    assert_same(batched, ref, atol=1e-5)
    after = batched.actor_params + batched.qf_params
    assert all((a - b).abs().max() > 1e-3 for a, b in zip(after, before))  # the updates really moved them
