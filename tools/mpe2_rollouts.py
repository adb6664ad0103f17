"""Do two mpe2 releases give the same tasks? A fixed rollout (seeded resets, seeded uniform random continuous
actions, 300 steps across episode ends) of each task this project uses, under each release; prints whether the
observations, rewards and episode ends agree exactly.

    pip download --no-deps mpe2==1.1.1 -d /tmp/m111 && (cd /tmp/m111 && unzip -q mpe2-*.whl)
    pip download --no-deps mpe2==1.2.0 -d /tmp/m120 && (cd /tmp/m120 && unzip -q mpe2-*.whl)
    python tools/mpe2_rollouts.py /tmp/m111 /tmp/m120

Each folder holds an unpacked mpe2 wheel; every release runs in its own process. mpe2 1.2 renamed
simple_spread_v3 to simple_spread_v4: that task is taken under whichever name the release has.
"""
import importlib
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TASKS = ("simple_speaker_listener_v4", "simple_spread_v3", "simple_spread_multigoal")


def make(task):
    if task == "simple_spread_multigoal":
        sys.path.insert(1, ROOT)
        return importlib.import_module("simple_spread_multigoal").parallel_env(continuous_actions=True)
    try:
        module = importlib.import_module(f"mpe2.{task}")
    except ModuleNotFoundError:  # mpe2 1.2: simple_spread_v4
        module = importlib.import_module(f"mpe2.{task[:-1]}{int(task[-1]) + 1}")
    return module.parallel_env(continuous_actions=True, max_cycles=25)


def rollout(task, seed=3, steps=300):
    env = make(task)
    obs, _ = env.reset(seed=seed)
    rng, rows = np.random.default_rng(0), []
    for t in range(steps):
        actions = {a: rng.random(env.action_space(a).shape).astype(np.float32) for a in env.agents}
        obs, rew, term, trunc, _ = env.step(actions)
        rows.append(np.concatenate([np.concatenate([np.ravel(obs[a]), [rew[a], term[a], trunc[a]]]) for a in sorted(obs)]))
        if not env.agents or all(term.values()) or all(trunc.values()):
            obs, _ = env.reset(seed=seed + t + 1)
    return np.stack(rows)


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--one":  # in a child process: one release, one task
        sys.path.insert(0, sys.argv[2])
        np.save(sys.argv[4], rollout(sys.argv[3]))
        return 0
    folders = sys.argv[1:]
    if len(folders) < 2:
        sys.exit("usage: python tools/mpe2_rollouts.py WHEEL_DIR WHEEL_DIR [...] (see the docstring)")
    same = True
    with tempfile.TemporaryDirectory() as tmp:
        for task in TASKS:
            results = []
            for k, folder in enumerate(folders):
                path = os.path.join(tmp, f"{task}-{k}.npy")
                subprocess.run([sys.executable, __file__, "--one", os.path.abspath(folder), task, path], check=True,
                               capture_output=True)
                results.append(np.load(path))
            agree = all(r.shape == results[0].shape and np.array_equal(r, results[0]) for r in results[1:])
            same &= agree
            print(f"{task}: {results[0].shape[0]} steps, {'identical' if agree else 'DIFFERENT'} across {len(folders)}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
