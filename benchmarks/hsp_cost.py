"""Cost of HSP's replay operations at a full 1e6-transition buffer (simple_spread_v3 layout).

    python benchmarks/hsp_cost.py --size 1000000

Fills the buffer with random transitions, then times a refit (standardise, k-means++ and 10 Lloyd
iterations on 50k samples, reassign every slot), a prioritised batch of 1024, its priority update,
and the insertion of one transition. One torch thread.
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import matd3_ahd  # noqa: E402


def timed(fn, repeat):
    start = time.perf_counter()
    for _ in range(repeat):
        out = fn()
    return (time.perf_counter() - start) / repeat, out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=1_000_000)
    cli = parser.parse_args()
    if cli.size < 1024:
        sys.exit("error: --size must be at least 1024")
    torch.set_num_threads(1)
    spec = matd3_ahd.EnvSpec(matd3_ahd.make_env("simple_spread_v3"))
    rb = matd3_ahd.ClusteredReplayBuffer(cli.size, spec, "cpu", 8, 0.4, 10, 50_000, seed=0)
    rb.storage.normal_()
    rb.size, rb.pos = cli.size, 0  # full: the next insert overwrites slot 0
    rb.priority[:] = np.random.default_rng(0).uniform(0.01, 1.0, cli.size)
    rb.counts[0], rb.sums[0] = cli.size, rb.priority.sum()  # everything in cluster 0, as before the first fit
    rb.members[0] = np.arange(cli.size)
    rb.member_pos[:] = np.arange(cli.size)
    refit, _ = timed(rb.refit, 3)
    sample, (slots, _) = timed(lambda: rb.sample_prioritized(1024), 200)
    td = torch.rand(1024)
    update, _ = timed(lambda: rb.update_priorities(slots, td), 200)
    obs, act = np.zeros((3, 18), np.float32), np.zeros((3, 5), np.float32)
    rb.td_errors = lambda batch: torch.tensor(0.5)  # a fixed TD error: the learner is not timed
    insert, _ = timed(lambda: rb.add(obs, act, [0.0] * 3, obs, [0.0] * 3), 2000)
    print(f"HSP at {cli.size} stored transitions, 8 clusters, torch threads 1:")
    print(f"  refit (standardise + k-means on 50k + reassign all): {refit * 1e3:8.1f} ms")
    print(f"  sample a batch of 1024 with IS weights:             {sample * 1e3:8.3f} ms")
    print(f"  update 1024 priorities:                             {update * 1e3:8.3f} ms")
    print(f"  insert one transition (nearest centroid, no TD):    {insert * 1e3:8.3f} ms")
