"""Steps/s of each script on simple_spread_v3 (batch 1024) for CPU eager, GPU eager (--cuda) and GPU compiled
(--cuda --compile), and the cost of compiling; benchmarks/gpu_check.sh runs it on a GPU machine.

    python benchmarks/gpu_sps.py --steps 1000

Each run is a fresh process of the real script with its defaults (learning from step 1025, one critic update per
env step), evaluating every 500 steps. The time of each progress line is taken as it arrives: "warm-up" is the wall
time from step 1000 to 1500 (the first 475 updates: compiling happens there), "steps/s" the speed from step 1500
to 1500 + --steps, evaluations included. The CPU runs (one torch thread each) run alongside the GPU runs, which run
one after another.
"""

import argparse
import os
import re
import subprocess
import sys
import tempfile
import threading
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ["matd3.py", "maddpg.py", "matd3_ahd.py"]
CONFIGS = {"CPU eager": [], "GPU eager": ["--cuda"], "GPU compiled": ["--cuda", "--compile"]}


def timed_run(script, flags, steps, results, key):
    """Runs `script`; results[key] = (steps/s after warm-up, warm-up seconds, the compile lines) or an error."""
    total = 1500 + steps
    cmd = [sys.executable, "-u", os.path.join(ROOT, script), "--env-id", "simple_spread_v3", "--exp-name", "gpu_sps"]
    cmd += ["--total-timesteps", str(total), "--eval-every", "500", *flags]
    at, lines = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.Popen(cmd, cwd=tmp, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for line in proc.stdout:
            lines.append(line.rstrip())
            match = re.match(r"step=(\d+) ", line)
            if match:
                at[int(match.group(1))] = time.perf_counter()
        proc.wait()
    if proc.returncode != 0 or not {1000, 1500, total} <= set(at):
        results[key] = "failed: " + " | ".join(lines[-5:])
        return
    compiled = [line for line in lines if line.startswith(("--compile", "warning"))]
    results[key] = (steps / (at[total] - at[1500]), at[1500] - at[1000], compiled)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000, help="env steps measured after the warm-up (x 500)")
    cli = parser.parse_args()
    if cli.steps <= 0 or cli.steps % 500:
        sys.exit("error: --steps must be a positive multiple of 500")
    if not torch.cuda.is_available():
        sys.exit("error: no CUDA GPU (torch.cuda.is_available() is False)")
    print(f"GPU {torch.cuda.get_device_name()}, torch {torch.__version__} (CUDA {torch.version.cuda}), "
          f"{os.cpu_count()} CPU cores; simple_spread_v3, batch 1024, {cli.steps} steps measured", flush=True)
    results = {}
    cpu_runs = [threading.Thread(target=timed_run, args=(s, [], cli.steps, results, (s, "CPU eager"))) for s in SCRIPTS]
    for thread in cpu_runs:
        thread.start()
    for script in SCRIPTS:
        for name in ("GPU eager", "GPU compiled"):
            start = time.time()
            timed_run(script, CONFIGS[name], cli.steps, results, (script, name))
            print(f"  {script} {name}: {time.time() - start:.0f}s", flush=True)
    for thread in cpu_runs:
        thread.join()
    print("\n| script | CPU eager | GPU eager | GPU compiled | GPU compiled / eager | warm-up: eager, compiled |")
    print("|---|---|---|---|---|---|")
    for script in SCRIPTS:
        row = [results[(script, name)] for name in CONFIGS]
        if any(isinstance(r, str) for r in row):
            print(f"| {script} | " + " | ".join(r if isinstance(r, str) else f"{r[0]:.0f}" for r in row) + " |")
            continue
        (cpu, _, _), (gpu, warm, _), (fast, warm_fast, _) = row
        print(f"| {script} | {cpu:.0f} | {gpu:.0f} | {fast:.0f} | {fast / gpu:.2f}x | {warm:.1f}s, {warm_fast:.1f}s |")
    print("\nsteps/s: env steps per second from step 1500 on (one update per step); warm-up: seconds from step 1000")
    print("to 1500 (the first 475 updates; compiling happens there). Compile lines of the compiled runs:")
    for script in SCRIPTS:
        result = results[(script, "GPU compiled")]
        for line in result[2] if not isinstance(result, str) else []:
            print(f"  {script}: {line}")
