"""Training speed (env steps/s) of the scripts against a plain per-agent-loop MATD3.

    python benchmarks/sps.py --env-id simple_spread_v3 --steps 3000

Each script runs its real training loop in a fresh process (`--threads 1`) for `--steps` env steps
after learning starts; the reference is the usual per-agent implementation (separate nn.Modules and
Adam optimisers per agent, a Python loop over agents), same hyperparameters, same env loop. The
numbers printed are steps/s while learning (one gradient step per env step, batch 1024).
"""
import argparse
import copy
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch
import torch.nn as nn

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import matd3  # noqa: E402  (env helpers, replay buffer and Args shared by the reference)


def mlp(d_in, d_out, tanh_out=False):
    layers = [nn.Linear(d_in, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, d_out)]
    for m in layers:
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight, 1.0)
            nn.init.zeros_(m.bias)
    return nn.Sequential(*layers, nn.Tanh()) if tanh_out else nn.Sequential(*layers)


class PerAgentMATD3:
    """The textbook per-agent MATD3, and the clearest statement of its maths: one actor, two critics and two Adams
    per agent, updated in a loop over agents (docs/reading.md sections 2-3).

    matd3.py's batched `MATD3` computes the same updates for all agents at once; tests/test_equivalence.py
    checks that the two stay equal, step for step. Here it is also the speed reference.
    """

    def __init__(self, spec, args):
        self.spec, self.args, n = spec, args, spec.n
        self.actors = [mlp(spec.obs_dims[i], spec.act_dims[i], tanh_out=True) for i in range(n)]
        self.q1s = [mlp(spec.critic_in, 1) for _ in range(n)]
        self.q2s = [mlp(spec.critic_in, 1) for _ in range(n)]
        self.target_actors = copy.deepcopy(self.actors)
        self.target_q1s, self.target_q2s = copy.deepcopy(self.q1s), copy.deepcopy(self.q2s)
        self.actor_opts = [torch.optim.Adam(a.parameters(), lr=args.actor_lr) for a in self.actors]
        self.critic_opts = [
            torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=args.critic_lr)
            for q1, q2 in zip(self.q1s, self.q2s)
        ]

    def split(self, batch, key, dims):
        return [batch[key][:, i, :d] for i, d in enumerate(dims)]

    def act(self, obs_np, sigma):
        with torch.no_grad():
            out = np.zeros((self.spec.n, self.spec.act_pad), dtype=np.float32)
            for i, actor in enumerate(self.actors):
                a = actor(torch.from_numpy(obs_np[i, : self.spec.obs_dims[i]]))
                out[i, : self.spec.act_dims[i]] = (a + torch.randn_like(a) * sigma).clamp(-1, 1).numpy()
            return out

    def update_critic(self, batch):
        args, spec = self.args, self.spec
        obs, act = self.split(batch, "obs", spec.obs_dims), self.split(batch, "act", spec.act_dims)
        next_obs = self.split(batch, "next_obs", spec.obs_dims)
        with torch.no_grad():
            next_act = []
            for i, target_actor in enumerate(self.target_actors):
                a = target_actor(next_obs[i])
                noise = (torch.randn_like(a) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
                next_act.append((a + noise).clamp(-1, 1))
            next_x = torch.cat(next_obs + next_act, dim=1)
        x = torch.cat(obs + act, dim=1)
        for i in range(spec.n):
            with torch.no_grad():
                next_q = torch.min(self.target_q1s[i](next_x), self.target_q2s[i](next_x)).squeeze(-1)
                y = batch["rew"][:, i] + args.gamma * (1 - batch["done"][:, i]) * next_q
            loss = ((self.q1s[i](x).squeeze(-1) - y) ** 2).mean() + ((self.q2s[i](x).squeeze(-1) - y) ** 2).mean()
            self.critic_opts[i].zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(list(self.q1s[i].parameters()) + list(self.q2s[i].parameters()), args.max_grad_norm)
            self.critic_opts[i].step()

    def update_actor(self, batch):
        args, spec = self.args, self.spec
        obs, act = self.split(batch, "obs", spec.obs_dims), self.split(batch, "act", spec.act_dims)
        for i in range(spec.n):
            acts = list(act)
            acts[i] = self.actors[i](obs[i])
            loss = -self.q1s[i](torch.cat(obs + acts, dim=1)).mean()
            self.actor_opts[i].zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(self.actors[i].parameters(), args.max_grad_norm)
            self.actor_opts[i].step()
        with torch.no_grad():
            for nets, targets in ((self.actors, self.target_actors), (self.q1s, self.target_q1s), (self.q2s, self.target_q2s)):
                for net, target in zip(nets, targets):
                    for p, tp in zip(net.parameters(), target.parameters()):
                        tp.data.mul_(1 - args.tau).add_(args.tau * p.data)


def run_reference(env_id, steps, seed=1):
    """The reference in the same env loop as the scripts; returns steps/s while learning."""
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    args = matd3.Args(env_id=env_id)
    env = matd3.make_env(env_id)
    spec = matd3.EnvSpec(env)
    learner = PerAgentMATD3(spec, args)
    rb = matd3.ReplayBuffer(args.buffer_size, spec, "cpu")
    obs, _ = env.reset(seed=seed)
    obs_np = spec.obs_array(obs)
    train_step, start = 0, None
    while train_step < steps:
        actions = learner.act(obs_np, args.exploration_noise)
        next_obs, rew, term, _, _ = env.step(spec.env_actions(actions))
        next_obs_np = spec.obs_array(next_obs)
        rb.add(obs_np, actions, [rew[a] for a in spec.agents], next_obs_np, [term[a] for a in spec.agents])
        obs_np = next_obs_np
        if not env.agents:
            obs_np = spec.obs_array(env.reset()[0])
        if rb.size > args.learning_starts:
            start = start or time.time()
            batch, _, _ = rb.sample(args.batch_size)  # (batch, unit IS weights, slots)
            learner.update_critic(batch)
            train_step += 1
            if train_step % args.policy_frequency == 0:
                learner.update_actor(batch)
    return steps / (time.time() - start)


def run_script(cmd, steps):
    """Runs a script's real training loop; returns its printed steps/s while learning."""
    learning_starts = 1024
    total = learning_starts + 1 + steps
    full = [sys.executable, os.path.join(ROOT, cmd[0])] + cmd[1:] + ["--threads", "1", "--total-timesteps", str(total), "--eval-every", str(total)]
    with tempfile.TemporaryDirectory() as tmp:  # the run's logs are thrown away
        out = subprocess.run(full, cwd=tmp, capture_output=True, text=True)
    match = re.search(r"SPS while learning=([0-9.]+)", out.stdout)
    if out.returncode != 0 or not match:
        sys.exit(f"error: {' '.join(cmd)} failed:\n{out.stdout[-2000:]}\n{out.stderr[-2000:]}")
    return float(match.group(1))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-id", default="simple_spread_v3")
    parser.add_argument("--steps", type=int, default=3000, help="env steps measured after learning starts")
    parser.add_argument("--only", nargs="*", default=None, help="names of the rows to run (default: all)")
    cli = parser.parse_args()
    if cli.steps <= 0:
        sys.exit("error: --steps must be positive")
    rows = {
        "matd3.py": ["matd3.py"],
        "maddpg.py": ["maddpg.py"],
        "matd3_ahd.py": ["matd3_ahd.py"],
        "matd3_ahd.py --aep only": ["matd3_ahd.py", "--no-hsp", "--no-ddu"],
        "matd3_ahd.py --hsp only": ["matd3_ahd.py", "--no-aep", "--no-ddu"],
        "matd3_ahd.py --ddu only": ["matd3_ahd.py", "--no-aep", "--no-hsp"],
    }
    rows = {k: v for k, v in rows.items() if os.path.exists(os.path.join(ROOT, v[0])) and (cli.only is None or k in cli.only)}
    print(f"env={cli.env_id} steps={cli.steps} (after learning starts), batch 1024, torch threads 1, torch {torch.__version__}")
    results = {}
    for name, cmd in rows.items():
        results[name] = run_script(cmd + ["--env-id", cli.env_id, "--exp-name", "sps_benchmark"], cli.steps)
        print(f"{name:28s} {results[name]:8.1f} steps/s", flush=True)
    ref = run_reference(cli.env_id, cli.steps)
    print(f"{'per-agent loop (reference)':28s} {ref:8.1f} steps/s")
    for name, sps in results.items():
        print(f"{name:28s} {sps / ref:5.2f}x the reference")
    if "matd3.py" in results and "matd3_ahd.py" in results:
        print(f"matd3_ahd.py / matd3.py: {results['matd3_ahd.py'] / results['matd3.py']:.2f}")
