"""Golden runs: each script, a short fixed run, must reproduce its committed eval.csv and final losses exactly.

The maths and every RNG stream (numpy, torch, the envs, HSP's generator) feed these numbers, so a
refactor that changes any of them fails here. Regenerate only on purpose, after a change that is
meant to change the numbers, with `GOLDEN_REGEN=1 python -m pytest tests/test_golden.py`, and say
why in the commit.

Exact equality holds only on the CPU kind a golden was written on (the capability torch reports:
AVX512, AVX2, ...): on another kind the vector kernels round float sums differently and training
amplifies that at once (measured between AVX512 goldens and an AVX2 machine: up to 0.5% at the first
evaluation, 39% at the third), so no tolerance separates rounding from a real change. Hence one
golden per kind, `<case>.<kind>.json`, each written from the same commit's code; on a kind
with none the test is skipped and says how to write one. Write one only for code that passes the
goldens of an existing kind, so that all of them pin the same maths.

The kind is torch's capability, except that an AVX512 processor not made by Intel is `AVX512-AMD`:
torch's own kernels take their AVX512 code there, but MKL (the matrix products) takes its AVX512
code only on Intel processors. Measured on an AVX512 AMD EPYC: the AVX512 goldens (written on an
Intel Xeon) differ from its first evaluation on, while with `ATEN_CPU_CAPABILITY=avx2` it
reproduces the AVX2 goldens exactly, so its products round as on an AVX2 machine.
"""
import json
import os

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


def cpu_vendor():
    """The processor's vendor id (GenuineIntel, AuthenticAMD, ...), "" where /proc/cpuinfo has none."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("vendor_id"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def cpu_kind(capability, vendor):
    """The kind a golden is exact on: the capability, and AVX512 apart from Intel (see the docstring)."""
    if capability.startswith("AVX512") and vendor != "GenuineIntel":
        return f"{capability}-AMD" if vendor == "AuthenticAMD" else f"{capability}-{vendor or 'unknown'}"
    return capability


def golden_path(name, kind):
    return os.path.join(GOLDEN_DIR, f"{name}.{kind}.json")


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden_run_reproduces(name, tmp_path):
    script, flags = CASES[name]
    kind = cpu_kind(torch.backends.cpu.get_cpu_capability(), cpu_vendor())
    path = golden_path(name, kind)
    if not os.environ.get("GOLDEN_REGEN") and not os.path.exists(path):
        kinds = sorted(f.split(".")[1] for f in os.listdir(GOLDEN_DIR) if f.startswith(f"{name}."))
        pytest.skip(f"no golden for CPU kind {kind} (there are: {', '.join(kinds)}); write one with "
                    "GOLDEN_REGEN=1 from code that passes on one of those")
    got = golden_run(script, flags, tmp_path)
    if os.environ.get("GOLDEN_REGEN"):
        with open(path, "w") as f:  # the key "cpu_capability" holds the kind (its name predates AVX512-AMD)
            json.dump({"script": script, "flags": flags, "cpu_capability": kind, "torch": torch.__version__,
                       **got}, f, indent=1)
        pytest.skip(f"wrote {path}")
    with open(path) as f:
        want = json.load(f)
    assert want["flags"] == flags, "the golden was written with other flags: regenerate it on purpose"
    assert want["cpu_capability"] == kind
    assert got["eval_csv"] == want["eval_csv"]
    assert got["final_losses"] == want["final_losses"]


def test_every_cpu_kind_has_a_golden_of_every_case():
    """A kind's goldens come as a set (a case added later gets one for every kind there is)."""
    files = os.listdir(GOLDEN_DIR)
    kinds = {f.split(".")[1] for f in files}
    assert kinds and files and all(f.endswith(".json") and f.count(".") == 2 for f in files)
    for kind in kinds:
        for name in CASES:
            with open(golden_path(name, kind)) as f:
                assert json.load(f)["cpu_capability"] == kind


def test_cpu_kind_keeps_intel_and_avx2_and_parts_amd_avx512():
    assert cpu_kind("AVX512", "GenuineIntel") == "AVX512"
    assert cpu_kind("AVX2", "GenuineIntel") == "AVX2"
    assert cpu_kind("AVX2", "AuthenticAMD") == "AVX2"
    assert cpu_kind("AVX512", "AuthenticAMD") == "AVX512-AMD"
    assert cpu_kind("AVX512", "") == "AVX512-unknown"
