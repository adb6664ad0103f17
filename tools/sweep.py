"""Run every (algorithm, env id, seed) of a sweep with local worker processes; resumable across sessions.

    python tools/sweep.py sweeps/paper_first.json --workers 2
    python tools/sweep.py sweeps/paper_first.json --dry-run      # what would run, and from which step

A sweep file (JSON) names its output folder, the algorithms (a label -> a script and its flags),
the env ids, the seeds and flags common to every run:

    {"out": "results/paper_first",
     "algorithms": {"maddpg": ["maddpg.py"], "matd3": ["matd3.py"], "matd3_ahd": ["matd3_ahd.py"]},
     "env_ids": ["simple_speaker_listener_v4", "simple_spread_v3"],
     "seeds": [1, 2, 3],
     "flags": ["--total-timesteps", "100000"]}

Where things live:
- A run trains in its own scratch folder, `<scratch>/<env_id>/<label>/seed<seed>-<hash>/` (the hash
  is of its script and flags, without the budget), outside the repository (`--scratch`, default
  `$MATD3_AHD_SCRATCH` or `~/.cache/matd3_ahd/sweeps`), with `--checkpoint-every` (10_000) and
  `--checkpoint-buffer`, so its checkpoint survives a new work tree and is never committed.
- Once it has run to its `--total-timesteps`, its results are published to
  `<out>/<env_id>/<label>/seed<seed>/`: `flags.json` (its command), the script's `runs/<run_name>/`
  (eval.csv, TensorBoard events, the final model; no checkpoint), `stdout.log`, `mechanisms.csv`
  (the aep/hsp/ddu scalars, read from TensorBoard) and last a `DONE` marker.

A run is finished only when it has `DONE` and its eval.csv reaches the sweep's budget. A rerun of
the same command skips finished runs, resumes unfinished ones from their latest checkpoint
(`--resume`), and extends finished ones when the sweep file raises `--total-timesteps` (a resumed
checkpoint grows to the new budget without redoing its first steps; exact when the old budget is a
multiple of `--eval-every`). A run whose scratch checkpoint is gone starts again from step 0.
Adding seeds, env ids or algorithms to the file and rerunning extends the sweep. Finished runs
whose flags differ from the sweep file are never overwritten: the sweep refuses to start.

Ctrl-C or SIGTERM: every running training is asked to stop (it writes its checkpoint and exits
with status 75, "stopped early"), the sweep waits for them and exits non-zero; rerun the command
to go on. A second Ctrl-C aborts the trainings without a checkpoint (they resume from their last
periodic one). Every run uses `--threads 1`.
"""
import argparse
import csv
import fcntl
import glob
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_TOTAL = 500_000  # the scripts' default --total-timesteps
EXIT_STOPPED = 75  # the scripts' exit status for "stopped early, checkpoint written"
# flags that manage a run without changing its numbers: not part of its identity
MANAGEMENT = {"--threads": 1, "--checkpoint-every": 1, "--checkpoint-buffer": 0, "--save-model": 0, "--total-timesteps": 1}


def default_scratch():
    if os.environ.get("MATD3_AHD_SCRATCH"):
        return os.environ["MATD3_AHD_SCRATCH"]
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(cache, "matd3_ahd", "sweeps")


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


def strip_management(args):
    """A script's arguments without the flags that do not change its numbers (MANAGEMENT)."""
    out, skip = [], 0
    for token in args:
        if skip:
            skip -= 1
        elif token.split("=")[0] in MANAGEMENT:
            skip = 0 if "=" in token else MANAGEMENT[token]
        else:
            out.append(token)
    return out


def budget(args):
    """The --total-timesteps of a command line (the scripts' default where it is not given)."""
    for k, token in enumerate(args):
        if token == "--total-timesteps":
            return int(float(args[k + 1]))
        if token.startswith("--total-timesteps="):
            return int(float(token.split("=", 1)[1]))
    return DEFAULT_TOTAL


class Run:
    """One (env id, label, seed) of a sweep: where it trains, where it is published, and its state."""

    def __init__(self, out, scratch, env_id, label, cmd, common, seed):
        self.env_id, self.label, self.seed = env_id, label, seed
        self.script = cmd[0]
        self.args = [*cmd[1:], *common, "--env-id", env_id, "--seed", str(seed)]
        self.total = budget(self.args)
        identity = json.dumps([self.script, strip_management(self.args)])
        digest = hashlib.sha1(identity.encode()).hexdigest()[:10]
        self.out_dir = os.path.join(out, env_id, label, f"seed{seed}")
        self.work_dir = os.path.join(scratch, env_id, label, f"seed{seed}-{digest}")
        self.name = os.path.join(env_id, label, f"seed{seed}")
        self.proc = self.log = self.lock = None
        self.started = self.start_step = None

    def command(self, checkpoint_every):
        """The fresh-start command: the sweep's flags plus one thread, checkpoints and the saved model."""
        return [sys.executable, os.path.join(ROOT, self.script), *self.args, "--threads", "1", "--save-model",
                "--checkpoint-every", str(checkpoint_every), "--checkpoint-buffer"]

    def finished(self):
        return os.path.exists(os.path.join(self.out_dir, "DONE")) and last_step(self.out_dir) == self.total

    def published_args(self):
        """The arguments a published run was started with (None if there is none)."""
        try:
            with open(os.path.join(self.out_dir, "flags.json")) as f:
                return json.load(f)["command"][1:]
        except (OSError, ValueError, KeyError):
            return None

    def checkpoint(self):
        """(path, step) of the scratch checkpoint, or (None, 0)."""
        paths = glob.glob(os.path.join(self.work_dir, "runs", "*", "checkpoint.pt"))
        if not paths:
            return None, 0
        return paths[0], checkpoint_step(paths[0])


def last_step(run_dir):
    """The last global_step of a run folder's eval.csv (0 if there is none)."""
    paths = glob.glob(os.path.join(run_dir, "runs", "*", "eval.csv"))
    if not paths:
        return 0
    try:
        with open(paths[0], newline="") as f:
            rows = [r for r in csv.reader(f) if r]
        return int(rows[-1][0]) if len(rows) > 1 else 0
    except (OSError, ValueError, IndexError):
        return 0


def checkpoint_step(path):
    import torch

    try:
        return int(torch.load(path, map_location="cpu", weights_only=False)["global_step"])
    except Exception:  # a damaged checkpoint: start again
        return 0


def plan(sweep, out, scratch):
    return [Run(out, scratch, env_id, label, cmd, sweep["flags"], seed)
            for env_id in sweep["env_ids"] for label, cmd in sweep["algorithms"].items() for seed in sweep["seeds"]]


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


def publish(run, seconds):
    """Copy a finished scratch run to its out folder (no checkpoints), then mechanisms.csv, then DONE."""
    tmp = run.out_dir + ".publishing"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(run.work_dir, tmp, ignore=shutil.ignore_patterns("checkpoint.pt*", ".lock", "*.tmp"))
    extract_mechanisms(tmp)
    shutil.rmtree(run.out_dir, ignore_errors=True)
    os.replace(tmp, run.out_dir)
    with open(os.path.join(run.out_dir, "DONE"), "w") as f:
        f.write(f"{seconds:.0f} s, {run.total} steps\n")


def measured_rate(out_dirs):
    """Env steps per second of finished runs, {(env_id, label): steps/s}, from their DONE markers."""
    rates = {}
    for done in glob.glob(os.path.join(out_dirs, "*", "*", "seed*", "DONE")):
        try:
            seconds = float(open(done).read().split()[0])
        except (OSError, ValueError, IndexError):
            continue
        run_dir = os.path.dirname(done)
        steps = last_step(run_dir)
        label_dir = os.path.dirname(run_dir)
        key = (os.path.basename(os.path.dirname(label_dir)), os.path.basename(label_dir))
        if seconds > 0 and steps > 0:
            rates.setdefault(key, []).append(steps / seconds)
    return {k: sum(v) / len(v) for k, v in rates.items()}


def eta_text(runs_left, rates, workers):
    """Total ETA of the runs left (with the steps each still needs) from the measured steps/s."""
    if not runs_left:
        return "ETA 0 min"
    if not rates:
        return "ETA unknown until a run finishes"
    mean = sum(rates.values()) / len(rates)
    seconds = sum(steps / rates.get((r.env_id, r.label), mean) for r, steps in runs_left)
    return f"ETA {seconds / max(1, min(workers, len(runs_left))) / 60:.0f} min"


class Interrupt:
    """SIGINT/SIGTERM: stop starting runs, ask the running trainings to stop (a second signal aborts them)."""

    def __init__(self):
        self.signals = []
        self.procs = []
        signal.signal(signal.SIGINT, self.handler)
        signal.signal(signal.SIGTERM, self.handler)

    def handler(self, signum, frame):
        self.signals.append(signum)
        first = len(self.signals) == 1
        print("\nsweep: stopping; the running trainings write their checkpoints" if first else
              "\nsweep: aborting the running trainings (they resume from their last periodic checkpoint)", flush=True)
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)  # the scripts: first signal = checkpoint and stop, second = abort

    def status(self):
        return 128 + self.signals[0] if self.signals else 0


def start(run, checkpoint_every):
    """Start run's training in its scratch folder (fresh, resumed or extended); None if another process holds it."""
    os.makedirs(run.work_dir, exist_ok=True)
    lock = open(os.path.join(run.work_dir, ".lock"), "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        return None
    ckpt, step = run.checkpoint()
    if ckpt:
        cmd = [sys.executable, os.path.join(ROOT, run.script), "--resume", ckpt, "--env-id", run.env_id,
               "--threads", "1", "--total-timesteps", str(run.total)]
    else:  # nothing to resume: from step 0
        for entry in os.listdir(run.work_dir):
            if entry != ".lock":
                path = os.path.join(run.work_dir, entry)
                shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
        cmd, step = run.command(checkpoint_every), 0
        with open(os.path.join(run.work_dir, "flags.json"), "w") as f:
            json.dump({"command": [run.script] + cmd[2:]}, f, indent=1)
    run.lock, run.start_step, run.started = lock, step, time.time()
    run.log = open(os.path.join(run.work_dir, "stdout.log"), "a")
    run.log.write(f"# sweep: {' '.join(cmd)}\n")
    run.log.flush()
    # a session of its own: a Ctrl-C in the terminal reaches the sweep only, which forwards one signal
    run.proc = subprocess.Popen(cmd, cwd=run.work_dir, stdout=run.log, stderr=subprocess.STDOUT, start_new_session=True)
    return run.proc


def finish(run):
    """After the training exits: publish it if it reached its budget. Returns 'done', 'stopped' or 'failed'."""
    rc = run.proc.returncode
    run.log.close()
    seconds = time.time() - run.started
    if rc == 0 and last_step(run.work_dir) == run.total:
        with open(os.path.join(run.work_dir, "seconds"), "a") as f:
            f.write(f"{seconds:.1f}\n")
        total_seconds = sum(float(x) for x in open(os.path.join(run.work_dir, "seconds")).read().split())
        publish(run, total_seconds)
        state = "done"
    else:
        state = "stopped" if rc == EXIT_STOPPED else "failed"
        if state == "stopped":
            with open(os.path.join(run.work_dir, "seconds"), "a") as f:
                f.write(f"{seconds:.1f}\n")
    run.lock.close()
    return state


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", help="the sweep file (JSON)")
    parser.add_argument("--workers", type=int, default=1, help="runs at a time, one process (one core) each")
    parser.add_argument("--out", default=None, help="output folder (default: the sweep file's 'out')")
    parser.add_argument("--scratch", default=None, help=f"where runs train and keep checkpoints (default: {default_scratch()})")
    parser.add_argument("--checkpoint-every", type=int, default=10_000, help="env steps between a run's checkpoints")
    parser.add_argument("--dry-run", action="store_true", help="print what would run, and from which step, and exit")
    cli = parser.parse_args(argv)
    if cli.workers < 1:
        sys.exit("error: --workers must be at least 1")
    if cli.checkpoint_every < 1:
        sys.exit("error: --checkpoint-every must be at least 1")
    sweep = load_sweep(cli.sweep)
    out = cli.out or os.path.join(ROOT, sweep["out"])
    scratch = os.path.abspath(cli.scratch or default_scratch())
    runs = plan(sweep, out, scratch)
    changed = [r.name for r in runs if r.published_args() is not None
               and strip_management(r.published_args()) != strip_management(r.args)]
    if changed:
        sys.exit(f"error: {len(changed)} published run(s) in {out} were made with other flags than the sweep file "
                 f"(e.g. {changed[0]}); use another 'out' or --out, nothing was changed")
    # seed by seed: every seed level completes across tasks and algorithms before the next one starts
    todo = sorted((r for r in runs if not r.finished()), key=lambda r: r.seed)
    for r in todo:
        r.start_step = r.checkpoint()[1]
    beyond = [r for r in todo if r.start_step > r.total]
    if beyond:
        sys.exit(f"error: {beyond[0].work_dir} holds a checkpoint at step {beyond[0].start_step}, beyond the sweep's "
                 f"budget {beyond[0].total}; pass another --scratch (nothing was changed)")
    rates = measured_rate(out)
    print(f"{len(runs)} runs in {out}: {len(runs) - len(todo)} finished, 0 running, {len(todo)} to run; "
          f"{eta_text([(r, r.total - r.start_step) for r in todo], rates, cli.workers)} with {cli.workers} worker(s)",
          flush=True)
    if cli.dry_run:
        for r in todo:
            how = f"resume from step {r.start_step}" if r.start_step else "from step 0"
            print(f"{r.name}: {how} to {r.total} (scratch {r.work_dir})")
        return 0
    os.makedirs(out, exist_ok=True)
    shutil.copy(cli.sweep, os.path.join(out, "sweep.json"))
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        return run_all(runs, todo, out, rates, cli)
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])


def run_all(runs, todo, out, rates, cli):
    """Run `todo` with cli.workers processes; print progress; returns the exit status."""
    interrupt = Interrupt()
    queue, running, failed, done, t0 = list(todo), [], [], len(runs) - len(todo), time.time()
    while queue or running:
        while queue and len(running) < cli.workers and not interrupt.signals:
            run = queue.pop(0)
            proc = start(run, cli.checkpoint_every)
            if proc is None:
                print(f"{run.name}: its scratch folder is in use by another sweep; skipped", flush=True)
                continue
            interrupt.procs.append(proc)
            running.append(run)
        if interrupt.signals:
            queue = []
        time.sleep(0.2)
        for run in [r for r in running if r.proc.poll() is not None]:
            running.remove(run)
            state = finish(run)
            done += state == "done"
            if state == "failed":
                failed.append(run)
            rates = measured_rate(out) or rates
            left = [(r, r.total - r.start_step) for r in queue] + [(r, r.total - r.start_step) for r in running]
            what = {"done": "done", "stopped": "stopped (checkpoint kept)",
                    "failed": f"FAILED (exit {run.proc.returncode}, see {run.work_dir}/stdout.log)"}[state]
            print(f"{run.name} {what} in {(time.time() - run.started) / 60:.1f} min; {done} done, {len(running)} running, "
                  f"{len(queue)} left; {eta_text(left, rates, cli.workers)}", flush=True)
    if interrupt.signals:
        print(f"sweep interrupted after {(time.time() - t0) / 60:.1f} min: finished runs are kept; "
              "rerun the same command to resume the others from their checkpoints", flush=True)
        return interrupt.status()
    print(f"sweep finished in {(time.time() - t0) / 60:.1f} min; {len(failed)} failed", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
