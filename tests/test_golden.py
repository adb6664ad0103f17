"""Golden runs: each script, a short fixed run, must reproduce its committed eval.csv and final losses exactly.

The maths and every RNG stream (numpy, torch, the envs, HSP's generator) feed these numbers, so a
refactor that changes any of them fails here. Regenerate only on purpose, after a change that is
meant to change the numbers, with `GOLDEN_REGEN=1 python -m pytest tests/test_golden.py`, and say
why in the commit.

Exact equality holds on the machine kind the goldens were written on (the CPU capability torch
reports, stored with them). On a CPU with other vector kernels float sums may round differently,
so there the check is a close match (rtol 1e-3), which still catches a changed RNG stream or a
changed equation: both move the returns by far more than that.
"""
import json
import os

import numpy as np
import pytest
import torch
from helpers import run_dir, run_script, tb_scalars

GOLDEN_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden")
BASE = ["--total-timesteps", "1500", "--learning-starts", "256", "--batch-size", "64", "--buffer-size", "2000",
        "--eval-every", "500", "--eval-episodes", "2", "--seed", "1"]
CASES = {
    "maddpg": ("maddpg.py", BASE),
    "maddpg_aep": ("maddpg.py", BASE + ["--aep", "--aep-window", "20"]),
    "matd3": ("matd3.py", BASE + ["--env-id", "simple_speaker_listener_v4"]),
    "matd3_ahd": ("matd3_ahd.py", BASE + ["--aep-window", "20", "--hsp-refit-every", "500", "--hsp-fit-samples", "500",
                                          "--ddu-period", "50"]),
}
LOSS_TAGS = ("losses/qf1_loss", "losses/qf2_loss", "losses/actor_loss", "losses/td_error")


def golden_run(script, flags, cwd):
    run_script(script, flags, cwd)
    run = run_dir(cwd)
    with open(os.path.join(run, "eval.csv")) as f:
        eval_csv = f.read()
    scalars = tb_scalars(run)
    losses = {tag: scalars[tag][-1] for tag in LOSS_TAGS if tag in scalars}
    return {"eval_csv": eval_csv, "final_losses": losses}


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden_run_reproduces(name, tmp_path):
    script, flags = CASES[name]
    got = golden_run(script, flags, tmp_path)
    path = os.path.join(GOLDEN_DIR, f"{name}.json")
    capability = torch.backends.cpu.get_cpu_capability()
    if os.environ.get("GOLDEN_REGEN"):
        with open(path, "w") as f:
            json.dump({"script": script, "flags": flags, "cpu_capability": capability, "torch": torch.__version__,
                       **got}, f, indent=1)
        pytest.skip(f"wrote {path}")
    with open(path) as f:
        want = json.load(f)
    assert want["flags"] == flags, "the golden was written with other flags: regenerate it on purpose"
    compare(got, want, exact=capability == want["cpu_capability"])


def eval_rows(text):
    return np.array([[float(v) for v in line.split(",")] for line in text.splitlines()[1:]])


def compare(got, want, exact):
    """Exact equality on the goldens' machine kind; elsewhere every number within rtol 1e-3."""
    if exact:
        assert got["eval_csv"] == want["eval_csv"]
        assert got["final_losses"] == want["final_losses"]
        return
    # other vector kernels: float sums may round differently
    assert got["eval_csv"].splitlines()[0] == want["eval_csv"].splitlines()[0]
    np.testing.assert_allclose(eval_rows(got["eval_csv"]), eval_rows(want["eval_csv"]), rtol=1e-3)
    assert sorted(got["final_losses"]) == sorted(want["final_losses"])
    tags = sorted(want["final_losses"])
    np.testing.assert_allclose([got["final_losses"][t] for t in tags], [want["final_losses"][t] for t in tags],
                               rtol=1e-3)


def scaled(golden, factor):
    """A golden with every eval.csv number after the step column and every loss times factor."""
    lines = golden["eval_csv"].splitlines()
    rows = [",".join([r.split(",")[0]] + [repr(float(v) * factor) for v in r.split(",")[1:]]) for r in lines[1:]]
    return {"eval_csv": "\n".join([lines[0], *rows]) + "\n",
            "final_losses": {k: v * factor for k, v in golden["final_losses"].items()}}


def test_close_match_on_another_cpu_kind_compares_numbers():
    """The branch other CPUs take (not this machine's): a rounding-sized difference passes, a 1% one fails."""
    with open(os.path.join(GOLDEN_DIR, "matd3_ahd.json")) as f:
        want = json.load(f)
    compare(scaled(want, 1 + 1e-6), want, exact=False)
    with pytest.raises(AssertionError):
        compare(scaled(want, 1 + 1e-6), want, exact=True)
    with pytest.raises(AssertionError):
        compare(scaled(want, 1.01), want, exact=False)
