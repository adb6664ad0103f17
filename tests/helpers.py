import csv
import glob
import math
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# a few hundred steps with a small batch: enough to cross learning-starts and evaluate twice
TINY = ["--total-timesteps", "300", "--learning-starts", "64", "--batch-size", "32", "--buffer-size", "1000",
        "--eval-every", "150", "--eval-episodes", "1"]


def run_script(script, args, cwd, check=True, timeout=600, env=None):
    out = subprocess.run([sys.executable, os.path.join(ROOT, script), *args], cwd=cwd, capture_output=True,
                         text=True, timeout=timeout, env=env)
    if check and out.returncode != 0:
        raise AssertionError(f"{script} {' '.join(args)} failed:\n{out.stdout}\n{out.stderr}")
    return out


def run_dir(cwd):
    dirs = glob.glob(os.path.join(cwd, "runs", "*"))
    assert len(dirs) == 1, dirs
    return dirs[0]


def read_eval(run):
    with open(os.path.join(run, "eval.csv")) as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        for k, v in row.items():
            assert math.isfinite(float(v)), (k, v)
    return rows


def tb_scalars(run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run, size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def tb_steps(run, tag):
    """The steps at which a run's TensorBoard logged `tag`, in order, over all its event files."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run, size_guidance={"scalars": 0})
    acc.Reload()
    return [e.step for e in acc.Scalars(tag)]
