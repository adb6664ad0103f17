"""Cost of multi_robot_nav's step() and reset() with uniform-random actions.

    python benchmarks/nav_step.py --steps 20000 --robots 3 --beams 24

For each map it runs `--steps` steps (resetting whenever an episode ends) and prints the mean
time per step() and per reset(). The random actions are drawn up front, so their cost is not
counted.
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import multi_robot_nav as nav  # noqa: E402


def measure(map_name, steps, robots, beams, seed=0):
    env = nav.parallel_env(map_name=map_name, n_robots=robots, n_beams=beams)
    rng = np.random.default_rng(seed)
    low, high = env.action_space(env.possible_agents[0]).low, env.action_space(env.possible_agents[0]).high
    pool = [{a: (low + rng.uniform(0, 1, 2) * (high - low)).astype(np.float32) for a in env.possible_agents}
            for _ in range(1000)]
    env.reset(seed=seed)
    step_time = reset_time = 0.0
    resets = 0
    for k in range(steps):
        t0 = time.perf_counter()
        env.step(pool[k % len(pool)])
        step_time += time.perf_counter() - t0
        if not env.agents:
            t0 = time.perf_counter()
            env.reset()
            reset_time += time.perf_counter() - t0
            resets += 1
    return step_time / steps, reset_time / max(resets, 1), resets


TARGET_S = 0.3e-3  # issue 13: an env step of 3 robots x 24 beams well under a training update

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--beams", type=int, default=24)
    cli = parser.parse_args()
    if cli.steps <= 0:
        sys.exit("error: --steps must be positive")
    print(f"multi_robot_nav, {cli.robots} robots x {cli.beams} beams, {cli.steps} random-action steps per map")
    for map_name in nav.MAP_NAMES:
        step_s, reset_s, resets = measure(map_name, cli.steps, cli.robots, cli.beams)
        verdict = "under" if step_s < TARGET_S else "OVER"
        print(f"{map_name:9s} step {step_s * 1e3:.3f} ms ({verdict} the {TARGET_S * 1e3:.1f} ms target)   "
              f"reset {reset_s * 1e3:.3f} ms ({resets} resets)")
    print("for scale: a training step of matd3.py on simple_spread_v3 takes about 14 ms on a 2-core Intel Xeon @ 2.00GHz "
          "(73.7 env steps/s, docs/speed.md)")
