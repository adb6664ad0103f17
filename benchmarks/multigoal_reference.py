"""Reference returns on simple_spread_multigoal: a random policy and a simple scripted policy.

    python benchmarks/multigoal_reference.py --episodes 1000 --seed 0

Random: uniform actions in the env's box. Scripted: agent i steers toward landmark i (whichever
landmark currently sits in that slot, so it follows respawns) with a proportional controller.
Prints the mean team return (sum over steps and agents), its standard error, and captures per
episode.
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import simple_spread_multigoal  # noqa: E402


def scripted_action(obs, i, gain=2.0):
    """obs = [vel(2), pos(2), landmark rel pos (2N), ...]; action [no_op, left, right, down, up] in [0, 1]."""
    dx, dy = obs[4 + 2 * i : 6 + 2 * i] * gain - obs[0:2] * 0.5  # toward landmark i, damped by velocity
    return np.clip(np.array([0.0, -dx, dx, -dy, dy]), 0.0, 1.0).astype(np.float32)


def run(policy, episodes, seed):
    env = simple_spread_multigoal.parallel_env(continuous_actions=True, max_cycles=25)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    returns, captures = [], []
    for _ in range(episodes):
        obs, _ = env.reset()
        ret, info = 0.0, {}
        while env.agents:
            if policy == "random":
                act = {a: rng.uniform(0, 1, 5).astype(np.float32) for a in env.agents}
            else:
                act = {a: scripted_action(obs[a], i) for i, a in enumerate(env.agents)}
            obs, rew, _, _, info = env.step(act)
            ret += sum(rew.values())
        returns.append(ret)
        captures.append(info["agent_0"]["captures"])
    return np.mean(returns), np.std(returns) / np.sqrt(episodes), np.mean(captures)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    cli = parser.parse_args()
    if cli.episodes <= 0:
        sys.exit("error: --episodes must be positive")
    print(f"simple_spread_multigoal (N=3, 25 steps), {cli.episodes} episodes, seed {cli.seed}")
    for policy in ("random", "scripted"):
        mean, se, caps = run(policy, cli.episodes, cli.seed)
        print(f"{policy:9s} team_return {mean:8.2f} +- {se:.2f} (s.e.)   captures/episode {caps:.2f}")
