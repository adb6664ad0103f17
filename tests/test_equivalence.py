"""The batched networks compute the same maths as separate per-agent networks and optimisers: matd3.py's `MATD3`
against `PerAgentMATD3` in benchmarks/sps.py, the textbook per-agent MATD3 (one actor, two critics and two Adams
per agent, a loop over agents), and maddpg.py's `MADDPG` against `PerAgentMADDPG` below."""
import copy

import pytest
import torch

import maddpg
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


def random_transitions(module, env, spec, n=300):
    """A replay buffer of the script `module` holding n transitions of uniform random actions (seeded)."""
    rb = module.ReplayBuffer(512, spec, "cpu")
    obs, _ = env.reset(seed=0)
    gen = torch.Generator().manual_seed(1)
    for _ in range(n):
        act = torch.zeros(spec.n, spec.act_pad)
        for i, d in enumerate(spec.act_dims):
            act[i, :d] = torch.rand(d, generator=gen) * 2 - 1
        next_obs, rew, term, _, _ = env.step(spec.env_actions(act.numpy()))
        rb.add(spec.obs_array(obs), act.numpy(), [rew[a] for a in spec.agents], spec.obs_array(next_obs),
               [term[a] for a in spec.agents])
        obs = next_obs if env.agents else env.reset()[0]
    return rb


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
    rb = random_transitions(matd3, env, spec)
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


class PerAgentMADDPG:
    """The textbook per-agent MADDPG (Lowe et al. 2017): one actor, one centralised critic and one Adam each per
    agent, a loop over agents; y_i = r_i + gamma (1 - d_i) Q'_i(o', mu'(o')), no smoothing, no twin critics."""

    def __init__(self, spec, args):
        self.spec, self.args, n = spec, args, spec.n
        self.actors = [sps.mlp(spec.obs_dims[i], spec.act_dims[i], tanh_out=True) for i in range(n)]
        self.qs = [sps.mlp(spec.critic_in, 1) for _ in range(n)]
        self.target_actors, self.target_qs = copy.deepcopy(self.actors), copy.deepcopy(self.qs)
        self.actor_opts = [torch.optim.Adam(a.parameters(), lr=args.actor_lr) for a in self.actors]
        self.critic_opts = [torch.optim.Adam(q.parameters(), lr=args.critic_lr) for q in self.qs]

    def split(self, batch, key, dims):
        return [batch[key][:, i, :d] for i, d in enumerate(dims)]

    def update_critic(self, batch):
        args, spec = self.args, self.spec
        obs, act = self.split(batch, "obs", spec.obs_dims), self.split(batch, "act", spec.act_dims)
        next_obs = self.split(batch, "next_obs", spec.obs_dims)
        with torch.no_grad():
            next_x = torch.cat(next_obs + [mu(o) for mu, o in zip(self.target_actors, next_obs)], dim=1)
        x = torch.cat(obs + act, dim=1)
        for i in range(spec.n):
            with torch.no_grad():
                y = batch["rew"][:, i] + args.gamma * (1 - batch["done"][:, i]) * self.target_qs[i](next_x).squeeze(-1)
            loss = ((self.qs[i](x).squeeze(-1) - y) ** 2).mean()
            self.critic_opts[i].zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.qs[i].parameters(), args.max_grad_norm)
            self.critic_opts[i].step()

    def update_actor(self, batch):
        args, spec = self.args, self.spec
        obs, act = self.split(batch, "obs", spec.obs_dims), self.split(batch, "act", spec.act_dims)
        for i in range(spec.n):
            acts = list(act)
            acts[i] = self.actors[i](obs[i])  # only agent i's own action comes from its policy
            loss = -self.qs[i](torch.cat(obs + acts, dim=1)).mean()
            self.actor_opts[i].zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.actors[i].parameters(), args.max_grad_norm)
            self.actor_opts[i].step()
        with torch.no_grad():
            for nets, targets in ((self.actors, self.target_actors), (self.qs, self.target_qs)):
                for net, target in zip(nets, targets):
                    for p, tp in zip(net.parameters(), target.parameters()):
                        tp.mul_(1 - args.tau).add_(args.tau * p)


def maddpg_pairs(batched, ref):
    """(batched network, member, per-agent network) for every network of maddpg.py's MADDPG."""
    return [pair for i in range(ref.spec.n) for pair in [
        (batched.actor, i, ref.actors[i]), (batched.qf, i, ref.qs[i]),
        (batched.target_actor, i, ref.target_actors[i]), (batched.target_qf, i, ref.target_qs[i])]]


@pytest.mark.parametrize("env_id", ["simple_speaker_listener_v4", "simple_spread_v3"])
def test_batched_maddpg_equals_per_agent_networks(env_id):
    """maddpg.py's batched MADDPG (its actor loss uses the layer-1 linearity shortcut) against the per-agent loop."""
    torch.manual_seed(0)
    args = maddpg.Args(env_id=env_id, max_grad_norm=0.5)  # a small clip norm so clipping acts
    env = maddpg.make_env(env_id)
    spec = maddpg.EnvSpec(env)
    batched = maddpg.MADDPG(spec, args, torch.device("cpu"))
    ref = PerAgentMADDPG(spec, args)
    pairs = maddpg_pairs(batched, ref)
    with torch.no_grad():
        for net, member, seq in pairs:
            for layer, lin in zip(net.layers, [m for m in seq if isinstance(m, torch.nn.Linear)]):
                d_out, d_in = lin.weight.shape
                lin.weight.copy_(layer.weight[member, :d_in, :d_out].T)
                lin.bias.copy_(layer.bias[member, 0, :d_out])
    before = [p.detach().clone() for p in batched.actor_params + batched.qf_params]
    rb = random_transitions(maddpg, env, spec)
    for _ in range(6):
        batch, weights, _ = rb.sample(256)  # uniform replay: unit IS weights
        batched.update_critic(batch, weights)
        ref.update_critic(batch)
        batched.update_actor(batch)
        ref.update_actor(batch)
    for net, member, seq in pairs:
        for layer, lin in zip(net.layers, [m for m in seq if isinstance(m, torch.nn.Linear)]):
            d_out, d_in = lin.weight.shape
            torch.testing.assert_close(layer.weight[member, :d_in, :d_out].T, lin.weight, atol=1e-5, rtol=0)
            torch.testing.assert_close(layer.bias[member, 0, :d_out], lin.bias, atol=1e-5, rtol=0)
            assert layer.weight[member, d_in:, :].abs().sum() == 0 and layer.weight[member, :, d_out:].abs().sum() == 0
    after = batched.actor_params + batched.qf_params
    assert all((a - b).abs().max() > 1e-3 for a, b in zip(after, before))  # the updates really moved them
