"""Run every (algorithm, env id, seed) of a sweep with local worker processes; resumable.

    python tools/sweep.py sweeps/paper_first.json --workers 2
    python tools/sweep.py sweeps/paper_first.json --dry-run      # print the commands only

A sweep file (JSON) names its output folder, the algorithms (a label -> a script and its flags),
the env ids, the seeds and flags common to every run:

    {"out": "results/paper_first",
     "algorithms": {"maddpg": ["maddpg.py"], "matd3": ["matd3.py"], "matd3_ahd": ["matd3_ahd.py"]},
     "env_ids": ["simple_speaker_listener_v4", "simple_spread_v3"],
     "seeds": [1, 2, 3],
     "flags": ["--total-timesteps", "100000"]}

Each run gets `<out>/<env_id>/<label>/seed<seed>/` holding `flags.json` (its command), the script's
own `runs/<run_name>/` (eval.csv, TensorBoard events, the final model) and, once it has finished,
`mechanisms.csv` (the aep/hsp/ddu scalars, read from TensorBoard) and a `DONE` marker. A rerun
skips runs with `DONE` and restarts the others from scratch, so adding seeds, env ids or
algorithms to the file and rerunning extends the sweep without redoing what is finished. Every
run uses `--threads 1`.
"""
import argparse
import csv
import glob
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_sweep(path):
    try:
        with open(path) as f:
            sweep = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        sys.exit(f"error: sweep file {path}: {e}")
    for key in ("out", "algorithms", "env_ids", "seeds"):
        if key not in sweep:
            sys.exit(f"error: sweep file {path} has no '{key}'")
    for label, cmd in sweep["algorithms"].items():
        if not cmd or not os.path.isfile(os.path.join(ROOT, cmd[0])):
            sys.exit(f"error: algorithm '{label}': script {cmd[:1]} not found in {ROOT}")
    sweep.setdefault("flags", [])
    return sweep


def plan(sweep, out):
    """Every run of the sweep: (run_dir, command)."""
    runs = []
    for env_id in sweep["env_ids"]:
        for label, cmd in sweep["algorithms"].items():
            for seed in sweep["seeds"]:
                run_dir = os.path.join(out, env_id, label, f"seed{seed}")
                full = [sys.executable, os.path.join(ROOT, cmd[0]), *cmd[1:], *sweep["flags"], "--env-id", env_id,
                        "--seed", str(seed), "--threads", "1", "--save-model"]
                runs.append((run_dir, full))
    return runs


def extract_mechanisms(run_dir):
    """aep/*, hsp/*, ddu/* TensorBoard scalars of a run -> mechanisms.csv (long form: step, tag, value)."""
    events = glob.glob(os.path.join(run_dir, "runs", "*"))
    if not events:
        return
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(events[0], size_guidance={"scalars": 0})
    acc.Reload()
    tags = [t for t in acc.Tags()["scalars"] if t.split("/")[0] in ("aep", "hsp", "ddu")]
    with open(os.path.join(run_dir, "mechanisms.csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["global_step", "tag", "value"])
        for tag in tags:
            for e in acc.Scalars(tag):
                writer.writerow([e.step, tag, e.value])


def run_one(run_dir, cmd):
    """Runs one training from scratch in run_dir; returns (run_dir, seconds, returncode)."""
    if os.path.exists(run_dir):
        shutil.rmtree(run_dir)  # an unfinished run restarts from scratch
    os.makedirs(run_dir)
    with open(os.path.join(run_dir, "flags.json"), "w") as f:
        json.dump({"command": [os.path.relpath(cmd[1], ROOT)] + cmd[2:]}, f, indent=1)
    start = time.time()
    with open(os.path.join(run_dir, "stdout.log"), "w") as log:
        rc = subprocess.call(cmd, cwd=run_dir, stdout=log, stderr=subprocess.STDOUT)
    if rc == 0:
        extract_mechanisms(run_dir)
        with open(os.path.join(run_dir, "DONE"), "w") as f:
            f.write(f"{time.time() - start:.0f} s\n")
    return run_dir, time.time() - start, rc


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", help="the sweep file (JSON)")
    parser.add_argument("--workers", type=int, default=1, help="runs at a time, one process each")
    parser.add_argument("--out", default=None, help="output folder (default: the sweep file's 'out')")
    parser.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    cli = parser.parse_args(argv)
    if cli.workers < 1:
        sys.exit("error: --workers must be at least 1")
    sweep = load_sweep(cli.sweep)
    out = cli.out or os.path.join(ROOT, sweep["out"])
    runs = plan(sweep, out)
    todo = [(d, c) for d, c in runs if not os.path.exists(os.path.join(d, "DONE"))]
    print(f"{len(runs)} runs in {out}: {len(runs) - len(todo)} finished, {len(todo)} to run", flush=True)
    if cli.dry_run:
        for run_dir, cmd in todo:
            print(f"(cd {run_dir} && {' '.join(cmd)})")
        return 0
    os.makedirs(out, exist_ok=True)
    shutil.copy(cli.sweep, os.path.join(out, "sweep.json"))
    failed, durations, start = [], [], time.time()
    with ThreadPoolExecutor(cli.workers) as pool:
        futures = [pool.submit(run_one, d, c) for d, c in todo]
        try:
            for k, fut in enumerate(as_completed(futures), 1):
                run_dir, seconds, rc = fut.result()
                durations.append(seconds)
                left = len(todo) - k
                eta = sum(durations) / len(durations) * left / cli.workers
                status = "done" if rc == 0 else f"FAILED (exit {rc}, see stdout.log)"
                print(f"[{k}/{len(todo)}] {os.path.relpath(run_dir, out)} {status} in {seconds / 60:.1f} min; "
                      f"ETA {eta / 60:.0f} min", flush=True)
                if rc != 0:
                    failed.append(run_dir)
        except KeyboardInterrupt:
            for fut in futures:
                fut.cancel()
            print("interrupted: finished runs are kept, the others restart on the next run of this command")
            raise
    print(f"sweep finished in {(time.time() - start) / 60:.1f} min; {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
