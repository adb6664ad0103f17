"""Reference success and collision rates on multi_robot_nav: a uniform-random and a scripted policy.

    python benchmarks/nav_reference.py --episodes 200 --seed 0

Random: every robot samples its action uniformly from its action box.
Scripted: each robot uses only its own observation. Among 49 headings (the goal's bearing and 48
evenly spaced ones) it keeps those along which a 0.7 m-wide corridor is free of lidar hits for
0.8 m, or up to the goal if that is nearer (asking for less room when no heading has that much).
It picks the kept heading closest to the goal's bearing, with a slight preference for going
straight, for passing on the right and for turning the same way as in the last step. It turns
toward that heading with a proportional controller, turns on the spot if the heading is more than
45 degrees off, and slows down when something is close in front.
Prints each map's success rate, collision rate, mean arrivals and mean episode length.
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import multi_robot_nav as nav  # noqa: E402

HALF_WIDTH = 0.35  # half-width of the corridor that must be clear (robot radius 0.22 + margin)
LOOKAHEAD = 0.5  # how far ahead (beyond the stopping gap) a direction must be clear, metres
STOP_GAP = 0.3  # distance that must stay free in front of the robot's centre
HYSTERESIS = 2.0  # extra cost of reversing the turn direction of the last step
N_CANDIDATES = 48  # headings tried besides the goal's bearing (even, so one is straight ahead)


def scripted_action(obs, n_beams):
    """[v, w] toward the goal around what the lidar sees, from one robot's observation."""
    ranges = obs[:n_beams].astype(np.float64) * nav.LIDAR_MAX
    dist = float(obs[n_beams]) * nav.DIAGONAL
    bearing = float(np.arctan2(obs[n_beams + 1], obs[n_beams + 2]))
    beams = 2 * np.pi * np.arange(n_beams) / n_beams
    seen = ranges < nav.LIDAR_MAX - 1e-6
    px, py = ranges[seen] * np.cos(beams[seen]), ranges[seen] * np.sin(beams[seen])
    cand = np.concatenate([[bearing], np.linspace(-np.pi, np.pi, N_CANDIDATES, endpoint=False)])
    c, s = np.cos(cand)[:, None], np.sin(cand)[:, None]
    ahead = c * px + s * py  # [C, hits]
    side = -s * px + c * py
    blocking = (ahead > 0) & (np.abs(side) < HALF_WIDTH)
    clearance = np.where(blocking, ahead, np.inf).min(axis=1) if len(px) else np.full(len(cand), np.inf)
    err = np.abs((cand - bearing + np.pi) % (2 * np.pi) - np.pi)
    last_turn = float(obs[n_beams + 4])  # keep turning the same way as last step (no left-right dithering)
    cost = err + 0.2 * np.abs(cand) + 0.05 * (cand > 0) + HYSTERESIS * (abs(last_turn) > 0.5) * (cand * last_turn < 0)
    target = cand[np.argmax(clearance)]  # nothing clear enough: the most open direction
    for look in (LOOKAHEAD, 0.5 * LOOKAHEAD, 0.2):  # ask for less room when nothing has enough
        free = clearance >= min(dist, look) + STOP_GAP
        if free.any():
            target = cand[free][np.argmin(cost[free])]
            break
    w = np.clip(2.5 * target, -nav.W_MAX, nav.W_MAX)
    v = nav.V_MAX * np.cos(target) ** 2 if abs(target) < np.pi / 4 else 0.0
    front = clearance[1 + N_CANDIDATES // 2]  # the candidate pointing straight ahead (angle 0)
    v = min(v, max(0.0, 0.8 * (front - STOP_GAP)))
    return np.array([v, w], dtype=np.float32)


def run(policy, map_name, episodes, seed):
    """Means of the episode metrics over `episodes` episodes (one env, seeded once)."""
    env = nav.parallel_env(map_name=map_name)
    rng = np.random.default_rng(seed + 1)
    env.reset(seed=seed)
    totals = {}
    for _ in range(episodes):
        obs, _ = env.reset()
        info = {}
        while env.agents:
            if policy == "random":
                act = {a: env.action_space(a).low + rng.uniform(0, 1, 2).astype(np.float32)
                       * (env.action_space(a).high - env.action_space(a).low) for a in env.agents}
            else:
                act = {a: scripted_action(obs[a], env.n_beams) for a in env.agents}
            obs, _, _, _, info = env.step(act)
        for k, v in info[env.possible_agents[0]]["episode_metrics"].items():
            totals[k] = totals.get(k, 0.0) + v
    return {k: v / episodes for k, v in totals.items()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    cli = parser.parse_args()
    if cli.episodes <= 0:
        sys.exit("error: --episodes must be positive")
    print(f"multi_robot_nav (3 robots, 24 beams, 200 steps), {cli.episodes} episodes per row, seed {cli.seed}")
    for map_name in nav.MAP_NAMES:
        for policy in ("random", "scripted"):
            m = run(policy, map_name, cli.episodes, cli.seed)
            print(f"{map_name:9s} {policy:8s} success {m['success_rate']:.3f}  collision {m['collision_rate']:.3f}"
                  f"  arrivals {m['arrivals']:.2f}  steps {m['steps']:.1f}")
