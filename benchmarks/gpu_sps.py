"""Steps/s of each script on simple_spread_v3 (batch 1024) for CPU eager, GPU eager (--cuda) and GPU compiled
(--cuda --compile), and the cost of compiling; benchmarks/gpu_check.sh runs it on a GPU machine.

    python benchmarks/gpu_sps.py --steps 1000
    python benchmarks/gpu_sps.py --cpu             # no GPU: CPU eager against CPU compiled, one run at a time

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
TIMEOUT = 150  # seconds per run


def timed_run(script, flags, steps, results, key):
    """Runs `script`; results[key] = (steps/s after warm-up, warm-up seconds, the compile lines) or an error."""
    total = 1500 + steps
    cmd = [sys.executable, "-u", os.path.join(ROOT, script), "--env-id", "simple_spread_v3", "--exp-name", "gpu_sps"]
    cmd += ["--total-timesteps", str(total), "--eval-every", "500", *flags]
    at, lines = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.Popen(cmd, cwd=tmp, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        timer = threading.Timer(TIMEOUT, proc.kill)  # a hung run costs at most this, the others still run
        timer.start()
        for line in proc.stdout:
            lines.append(line.rstrip())
            match = re.match(r"step=(\d+) ", line)
            if match:
                at[int(match.group(1))] = time.perf_counter()
        proc.wait()
        timer.cancel()
    if proc.returncode != 0 or not {1000, 1500, total} <= set(at):
        results[key] = f"failed (exit {proc.returncode}): " + " | ".join(lines[-3:])[-300:]
        return
    notes = [line for line in lines if line.startswith(("--compile", "warning")) or "cudagraph" in line]
    results[key] = (steps / (at[total] - at[1500]), at[1500] - at[1000], notes)


def cell(result):
    return result if isinstance(result, str) else f"{result[0]:.0f}"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000, help="env steps measured after the warm-up (x 500)")
    parser.add_argument("--write", default="", help="also write the table to this file")
    parser.add_argument("--cpu", action="store_true", help="CPU eager against CPU --compile (no GPU needed)")
    cli = parser.parse_args()
    if cli.steps <= 0 or cli.steps % 500:
        sys.exit("error: --steps must be a positive multiple of 500")
    if cli.cpu:
        print(f"torch {torch.__version__}, {os.cpu_count()} CPU cores, one torch thread; simple_spread_v3, batch 1024")
        print(
            "| script | CPU eager | CPU compiled | compiled / eager | warm-up: eager, compiled |\n|---|---|---|---|---|"
        )
        for script in SCRIPTS:
            results = {}
            for name, flags in (("eager", []), ("compiled", ["--compile"])):
                timed_run(script, flags, cli.steps, results, name)
            eager, fast = results["eager"], results["compiled"]
            if isinstance(eager, str) or isinstance(fast, str):
                print(f"| {script} | {cell(eager)} | {cell(fast)} | - | - |", flush=True)
                continue
            ratio, warm = f"{fast[0] / eager[0]:.2f}x", f"{eager[1]:.1f}s, {fast[1]:.1f}s"
            print(f"| {script} | {eager[0]:.1f} | {fast[0]:.1f} | {ratio} | {warm} |", flush=True)
        sys.exit()
    if not torch.cuda.is_available():
        sys.exit("error: no CUDA GPU (torch.cuda.is_available() is False)")
    header = (
        f"GPU {torch.cuda.get_device_name()}, torch {torch.__version__} (CUDA {torch.version.cuda}), "
        f"{os.cpu_count()} CPU cores; simple_spread_v3, batch 1024, {cli.steps} steps measured"
    )
    print(header, flush=True)
    results, table = {}, []
    cpu_runs = [threading.Thread(target=timed_run, args=(s, [], cli.steps, results, (s, "CPU eager"))) for s in SCRIPTS]
    for thread in cpu_runs:
        thread.start()
    for script in SCRIPTS:  # one GPU run at a time; each script's GPU row as soon as it has one
        for name in ("GPU eager", "GPU compiled"):
            timed_run(script, CONFIGS[name], cli.steps, results, (script, name))
        (gpu, fast) = (results[(script, name)] for name in ("GPU eager", "GPU compiled"))
        print(f"{script}: GPU eager {cell(gpu)}, GPU compiled {cell(fast)}", flush=True)
    for thread in cpu_runs:
        thread.join()
    table.append("| script | CPU eager | GPU eager | GPU compiled | GPU compiled / eager | warm-up: eager, compiled |")
    table.append("|---|---|---|---|---|---|")
    for script in SCRIPTS:
        cpu, gpu, fast = (results[(script, name)] for name in CONFIGS)
        ratio = f"{fast[0] / gpu[0]:.2f}x" if not isinstance(gpu, str) and not isinstance(fast, str) else "-"
        warm = f"{gpu[1]:.1f}s, {fast[1]:.1f}s" if ratio != "-" else "-"
        table.append(f"| {script} | {cell(cpu)} | {cell(gpu)} | {cell(fast)} | {ratio} | {warm} |")
    table += ["", "steps/s: env steps per second from step 1500 on (one update per step, evaluations included);"]
    table += ["warm-up: seconds from step 1000 to 1500 (the first 475 updates; compiling happens there). Notes:"]
    for script in SCRIPTS:
        result = results[(script, "GPU compiled")]
        table += [f"  {script}: {line}" for line in (result[2] if not isinstance(result, str) else [])]
    print("\n" + "\n".join(table))
    if cli.write:
        with open(cli.write, "w") as f:
            f.write(header + "\n\n" + "\n".join(table) + "\n")
