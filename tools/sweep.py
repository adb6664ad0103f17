"""Run every (algorithm, env id, seed) of a sweep file with local worker processes, or as one Slurm job array.

    python tools/sweep.py sweeps/paper_first.json --workers 2
    python tools/sweep.py sweeps/paper_first.json --dry-run      # what would run, and from which step

Stop a sweep with Ctrl-C whenever you like: each running training writes its checkpoint and stops (a second
Ctrl-C aborts them: they resume from their last periodic checkpoint). Rerun the same command later, tomorrow,
to go on: finished runs are skipped, the others resume from their checkpoints.

A sweep file (JSON) names the output folder, the algorithms (a label -> a script and its flags), the env ids,
the seeds and the flags common to every run:

    {"out": "results/paper_first", "algorithms": {"matd3": ["matd3.py"], "matd3_ahd": ["matd3_ahd.py"]},
     "env_ids": ["simple_spread_v3"], "seeds": [1, 2, 3], "flags": ["--total-timesteps", "100000"]}

A run trains in `<scratch>/<env_id>/<label>/seed<seed>-<hash>/` (the hash is of its script and flags without the
budget; `--scratch`, default `$MATD3_AHD_SCRATCH` or `~/.cache/matd3_ahd/sweeps`), with a checkpoint (replay
buffer included) every `--checkpoint-every` steps. Once it reaches its `--total-timesteps` it is published to
`<out>/<env_id>/<label>/seed<seed>/`: `flags.json` (its command), `runs/<run_name>/` (eval.csv, TensorBoard
events, the final model; no checkpoint), `stdout.log`, `mechanisms.csv` (the aep/hsp/ddu scalars) and last
`DONE` (the training's seconds over all its resumes, and its steps). A rerun skips finished runs, resumes the
others from their checkpoints, and extends finished ones when the sweep file raises `--total-timesteps` (exact
when the old budget is a multiple of `--eval-every`). It refuses to start where finished runs were made with
other flags than the sweep file's. `--threads T` gives each training T torch threads (about 1.3x faster; W
workers use W x T cores; the last bits of a run's numbers may differ between thread counts, as between CPUs).

On a Slurm cluster, the same sweep file with `--backend slurm` (`--status`: finished/running/queued/failed):

    python tools/sweep.py sweeps/paper_first.json --backend slurm --partition cpu --time-limit 240

submits every run that is neither finished, queued nor running as a task of one job array (one CPU each), which
does for its run what the local backend does; `<out>/.slurm/<time>/` keeps the batch script `job.sh`, `runs.json`
(array index -> run) and `logs/<index>.log`. The scratch and out folders must be on a filesystem every node
sees. A preempted task is requeued; two minutes before its time limit a task has its training write a
checkpoint and stop, and requeues itself. Rerun the submit command to resubmit cancelled or failed tasks.
"""
import argparse
import csv
import fcntl
import getpass
import glob
import hashlib
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_TOTAL = 500_000  # the scripts' default --total-timesteps
EXIT_STOPPED = 75  # the scripts' exit status for "stopped early, checkpoint written"
# flags that manage a run without changing its numbers: not part of its identity
MANAGEMENT = {"--threads": 1, "--checkpoint-every": 1, "--checkpoint-buffer": 0, "--save-model": 0,
              "--total-timesteps": 1}
SLURM_MIN_MINUTES = 5  # Slurm's USR1 comes 2 min before a task's time limit: it needs time to start and checkpoint
# not published: checkpoints, the lock, half-written files, and the time records of earlier versions of this script
NOT_PUBLISHED = ("checkpoint.pt*", ".lock", "*.tmp", "training.json", "seconds")


def default_scratch():
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.environ.get("MATD3_AHD_SCRATCH") or os.path.join(cache, "matd3_ahd", "sweeps")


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
        self.proc = self.log = self.lock = self.skipped = self.failure = self.started = self.start_step = None
        self.threads = 1  # torch threads of its training (--threads; not part of its identity)

    def command(self, checkpoint_every):
        """The fresh-start command: the sweep's flags plus its threads, checkpoints and the saved model."""
        return [sys.executable, os.path.join(ROOT, self.script), *self.args, "--threads", str(self.threads),
                "--save-model", "--checkpoint-every", str(checkpoint_every), "--checkpoint-buffer"]

    def resume_command(self, checkpoint):
        """The command that goes on from a checkpoint (which holds every other flag) to the sweep's budget."""
        return [sys.executable, os.path.join(ROOT, self.script), "--resume", checkpoint, "--env-id", self.env_id,
                "--threads", str(self.threads), "--total-timesteps", str(self.total)]

    def finished(self):
        return os.path.exists(os.path.join(self.out_dir, "DONE")) and last_step(self.out_dir) == self.total

    def published_args(self):
        """The arguments a published run was started with (None if there is none)."""
        flags = read_json(os.path.join(self.out_dir, "flags.json"))
        return flags["command"][1:] if isinstance(flags, dict) and "command" in flags else None

    def checkpoint(self):
        """(path, step) of the scratch checkpoint, or (None, 0)."""
        for path in glob.glob(os.path.join(self.work_dir, "runs", "*", "checkpoint.pt")):
            import torch

            try:
                return path, int(torch.load(path, map_location="cpu", weights_only=False)["global_step"])
            except Exception:  # damaged: its resume fails and says why in its log
                return path, 0
        return None, 0


def last_step(run_dir):
    """The last global_step of a run folder's eval.csv (0 if there is none)."""
    try:
        with open(glob.glob(os.path.join(run_dir, "runs", "*", "eval.csv"))[0], newline="") as f:
            rows = [r for r in csv.reader(f) if r]
        return int(rows[-1][0]) if len(rows) > 1 else 0
    except (OSError, ValueError, IndexError):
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
        writer.writerows([e.step, tag, e.value] for tag in tags for e in acc.Scalars(tag))


def training_seconds(work_dir):
    """The seconds of the scripts' last `done: N steps in S s` line in a run's stdout.log (None if there is none).
    A resumed training counts on from the seconds its checkpoint holds: this is its pieces' sum up to the steps kept."""
    try:
        with open(os.path.join(work_dir, "stdout.log"), errors="replace") as f:
            found = re.findall(r"^done: \d+ steps in ([0-9.]+)s", f.read(), re.MULTILINE)
    except OSError:
        return None
    return float(found[-1]) if found else None


def publish(run, seconds):
    """Copy a finished scratch run beside its out folder (no checkpoints), add mechanisms.csv and last DONE, then
    rename the copy into place: the out folder never holds a DONE without everything before it."""
    tmp = run.out_dir + ".publishing"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(run.work_dir, tmp, ignore=shutil.ignore_patterns(*NOT_PUBLISHED))
    extract_mechanisms(tmp)
    with open(os.path.join(tmp, "DONE"), "w") as f:
        f.write(f"{seconds:.0f} s, {run.total} steps\n")
    shutil.rmtree(run.out_dir, ignore_errors=True)
    os.replace(tmp, run.out_dir)


def why(error):
    """One line for a failed copy: copytree's shutil.Error lists every file that failed; say the first."""
    listed = isinstance(error, shutil.Error) and error.args and isinstance(error.args[0], list)
    failures = error.args[0] if listed else []
    more = f" and {len(failures) - 1} more file(s)" if len(failures) > 1 else ""
    return f"{failures[0][2]}{more}" if failures else error.strerror or str(error)


class Interrupt:
    """SIGINT/SIGTERM: stop starting runs and ask each running training once to write its checkpoint and stop (the
    scripts: a first SIGTERM = checkpoint and stop, a second = abort); a second signal aborts them."""

    def __init__(self):
        self.signals, self.procs, self.asked = [], [], set()
        signal.signal(signal.SIGINT, self.handler)
        signal.signal(signal.SIGTERM, self.handler)

    def ask(self, procs):
        for proc in procs:
            if proc.poll() is None and proc not in self.asked:
                self.asked.add(proc)
                proc.send_signal(signal.SIGTERM)

    def handler(self, signum, frame):
        self.signals.append(signum)
        if len(self.signals) == 1:
            print("\nsweep: stopping; the running trainings write their checkpoints", flush=True)
            return self.ask(self.procs)
        print("\nsweep: aborting the running trainings (they resume from their last periodic checkpoint)", flush=True)
        for proc in [p for p in self.procs if p.poll() is None]:
            proc.send_signal(signal.SIGTERM)


def start(run, checkpoint_every):
    """Start run's training in its scratch folder (fresh, resumed or extended). None where another sweep holds
    the run or has finished it since this one planned (two sweeps may share a sweep file); run.skipped says which."""
    os.makedirs(run.work_dir, exist_ok=True)
    lock = open(os.path.join(run.work_dir, ".lock"), "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        run.skipped = "finished by another sweep meanwhile" if run.finished() else None
    except OSError:
        run.skipped = "its scratch folder is in use by another sweep"
    if run.skipped:
        lock.close()
        return None
    ckpt, step = run.checkpoint()
    if ckpt:
        cmd = run.resume_command(ckpt)
        record_budget(run.work_dir, run.total, step)
    else:  # nothing to resume: from step 0
        for entry in os.listdir(run.work_dir):
            if entry != ".lock":
                path = os.path.join(run.work_dir, entry)
                shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
        cmd, step = run.command(checkpoint_every), 0
        write_json(os.path.join(run.work_dir, "flags.json"), {"command": [run.script] + cmd[2:]})
    run.lock, run.start_step, run.started = lock, step, time.time()
    run.log = open(os.path.join(run.work_dir, "stdout.log"), "a")
    run.log.write(f"# sweep: {' '.join(cmd)}\n")
    run.log.flush()
    # a session of its own: a Ctrl-C in the terminal reaches the sweep only, which forwards one signal
    # the training inherits the lock: if the sweep dies (kill -9) and the training lives on, a rerun finds its
    # folder in use and leaves it alone instead of starting a second training that writes the same files
    run.proc = subprocess.Popen(cmd, cwd=run.work_dir, stdout=run.log, stderr=subprocess.STDOUT, start_new_session=True,
                                pass_fds=(lock.fileno(),))
    return run.proc


def record_budget(work_dir, total, step):
    """A resumed run whose budget changed: its flags.json command gets the new budget, and "budget_changes" lists
    each change (from what, to what, at which step; a sweep file may raise a budget or cut it)."""
    path = os.path.join(work_dir, "flags.json")
    try:
        flags = read_json(path)
        command = flags["command"]
        i = command.index("--total-timesteps")
        old = int(command[i + 1])
    except (TypeError, ValueError, KeyError, IndexError):
        return
    if old != total:
        command[i + 1] = str(total)
        flags.setdefault("budget_changes", []).append({"from_total": old, "to_total": total, "at_step": step})
        write_json(path, flags)


def write_json(path, data):
    with open(path + ".tmp", "w") as f:
        json.dump(data, f, indent=1)
    os.replace(path + ".tmp", path)


def read_json(path):
    """The JSON a file holds, None where it cannot be read."""
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def finish(run):
    """After the training exits: publish it if it reached its budget. Returns 'done', 'stopped' or 'failed'."""
    rc = run.proc.returncode
    run.log.close()
    if rc == 0 and last_step(run.work_dir) == run.total:
        try:
            publish(run, training_seconds(run.work_dir) or time.time() - run.started)
            state = "done"
        except (OSError, shutil.Error) as e:  # a full disk, say: the finished run stays whole in its scratch folder
            shutil.rmtree(run.out_dir + ".publishing", ignore_errors=True)
            run.failure = (f"could not be published to {run.out_dir} ({why(e)}); it is complete in "
                           f"{run.work_dir}: rerun the sweep to publish it")
            state = "failed"
    else:
        state = "stopped" if rc == EXIT_STOPPED else "failed"
        run.failure = f"exit {rc}, see {run.work_dir}/stdout.log"
    run.lock.close()
    return state


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", nargs="?", help="the sweep file (JSON)")
    parser.add_argument("--workers", type=int, default=1,
                        help="runs at a time, one process (one core, T with --threads T) each (local backend)")
    parser.add_argument("--threads", type=int, default=1, metavar="T", help="torch threads of each training (local "
                        "backend; default 1): with T > 1 one run is faster but --workers W runs use W x T cores")
    parser.add_argument("--out", default=None, help="output folder (default: the sweep file's 'out')")
    parser.add_argument("--scratch", default=None, help="where runs train and keep checkpoints (default: "
                        f"{default_scratch()}); with --backend slurm on a filesystem every node sees")
    parser.add_argument("--checkpoint-every", type=int, default=10_000, help="env steps between a run's checkpoints")
    parser.add_argument("--dry-run", action="store_true", help="print what would run (or be submitted), and exit")
    parser.add_argument("--backend", choices=["local", "slurm"], default="local",
                        help="local worker processes (default), or one Slurm job array")
    slurm = parser.add_argument_group("--backend slurm")
    slurm.add_argument("--status", action="store_true", help="print finished/running/queued/failed runs, and exit")
    slurm.add_argument("--partition", help="the partition to submit to (default: the cluster's default)")
    slurm.add_argument("--time-limit", type=int, metavar="MIN", help=f"each task's time limit in minutes, at least "
                       f"{SLURM_MIN_MINUTES} (default: the partition's); a task it stops resumes from its checkpoint")
    slurm.add_argument("--cpus-per-run", type=int, default=1, metavar="N", help="CPUs per task (default 1)")
    slurm.add_argument("--mem-per-run", type=float, metavar="G", help="memory per task in GB (default: partition's)")
    slurm.add_argument("--max-concurrent", type=int, metavar="K",
                       help="at most K tasks of this submission running at once (default: no limit)")
    slurm.add_argument("--sbatch-arg", action="append", default=[], metavar="ARG",
                       help="one more sbatch option, e.g. --sbatch-arg=--account=lab (repeatable)")
    slurm.add_argument("--run-task", nargs=2, metavar=("RUNS", "INDEX"), help=argparse.SUPPRESS)  # what a task runs
    cli = parser.parse_args(argv)
    if cli.run_task:
        return run_task(cli.run_task[0], int(cli.run_task[1]))
    if cli.sweep is None:
        parser.error("the following arguments are required: sweep")
    for flag in ("workers", "checkpoint_every", "threads"):
        if getattr(cli, flag) < 1:
            sys.exit(f"error: --{flag.replace('_', '-')} must be at least 1")
    if cli.backend == "slurm":
        check_slurm_flags(cli)
    elif cli.status or cli.partition or cli.time_limit or cli.mem_per_run or cli.max_concurrent or cli.sbatch_arg \
            or cli.cpus_per_run != 1:
        sys.exit("error: --status, --partition, --time-limit, --cpus-per-run, --mem-per-run, --max-concurrent and "
                 "--sbatch-arg are for --backend slurm")
    sweep = load_sweep(cli.sweep)
    out = os.path.abspath(cli.out or os.path.join(ROOT, sweep["out"]))
    scratch = os.path.abspath(cli.scratch or default_scratch())
    runs = plan(sweep, out, scratch)
    if cli.status:
        return slurm_status(runs, out)
    changed = [r.name for r in runs if r.published_args() is not None
               and strip_management(r.published_args()) != strip_management(r.args)]
    if changed:
        sys.exit(f"error: {len(changed)} published run(s) in {out} were made with other flags than the sweep file "
                 f"(e.g. {changed[0]}); use another 'out' or --out, nothing was changed")
    # seed by seed: every seed level completes across tasks and algorithms before the next one starts
    todo = sorted((r for r in runs if not r.finished()), key=lambda r: r.seed)
    for r in todo:
        r.start_step, r.threads = r.checkpoint()[1], cli.threads
    beyond = [r for r in todo if r.start_step > r.total]
    if beyond:
        sys.exit(f"error: {beyond[0].work_dir} holds a checkpoint at step {beyond[0].start_step}, beyond the sweep's "
                 f"budget {beyond[0].total}; pass another --scratch (nothing was changed)")
    if cli.backend == "slurm":
        return slurm_submit(cli, sweep, runs, todo, out, scratch)
    print(f"{len(runs)} runs in {out}: {len(runs) - len(todo)} finished, {len(todo)} to run with {cli.workers} "
          "worker(s)", flush=True)
    if cli.dry_run:
        for r in todo:
            print(f"{r.name}: {how_it_starts(r)} (scratch {r.work_dir})")
        return 0
    os.makedirs(out, exist_ok=True)
    record_sweep_file(cli.sweep, out, runs)
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        return run_all(runs, todo, cli)
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])


def record_sweep_file(path, out, runs):
    """Copy the sweep file to out/sweep.json, the record of what fills the folder, unless it leaves out runs
    published there (a subset file, e.g. one algorithm's seeds 2-3): then the folder keeps its record."""
    published = {os.path.relpath(os.path.dirname(p), out) for p in glob.glob(os.path.join(out, "*", "*", "*", "DONE"))}
    left_out = sorted(published - {r.name for r in runs})
    target = os.path.join(out, "sweep.json")
    if left_out and os.path.exists(target):
        print(f"kept {target}: {os.path.basename(path)} leaves out {len(left_out)} published run(s) "
              f"(e.g. {left_out[0]})", flush=True)
        return
    shutil.copy(path, target)


def how_it_starts(run):
    return f"{f'resume from step {run.start_step}' if run.start_step else 'from step 0'} to {run.total}"


def run_all(runs, todo, cli):
    """Run `todo` in its order with cli.workers processes, with a line as each ends. Returns the exit status: 128 +
    the signal after Ctrl-C or SIGTERM, else 1 if a run failed, else 75 if a training stopped early, else 0."""
    interrupt, t0 = Interrupt(), time.time()
    queue, running, failed, stopped = list(todo), [], [], []
    while queue or running:
        while queue and len(running) < cli.workers and not interrupt.signals:
            run = queue.pop(0)
            if start(run, cli.checkpoint_every) is None:
                print(f"{run.name}: {run.skipped}; skipped", flush=True)
                continue
            interrupt.procs.append(run.proc)
            running.append(run)
        if interrupt.signals:
            queue = []
            interrupt.ask(interrupt.procs)  # one started while the signal came: asked too (nothing is asked twice)
        time.sleep(0.2)
        for run in [r for r in running if r.proc.poll() is not None]:
            running.remove(run)
            state = finish(run)
            {"failed": failed, "stopped": stopped}.get(state, []).append(run)
            what = {"done": "done", "stopped": "stopped (checkpoint kept)", "failed": f"FAILED ({run.failure})"}[state]
            done = sum(r.finished() for r in runs)  # with the runs another sweep finished meanwhile
            status = "still stopping" if interrupt.signals else f"running, {len(queue)} left"
            print(f"{run.name} {what} in {(time.time() - run.started) / 60:.1f} min; {done} finished, {len(running)} "
                  f"{status}", flush=True)
    done = sum(r.finished() for r in runs)
    skipped = [r for r in runs if r.skipped and not r.finished()]
    left = [r for r in runs if not r.finished() and r not in failed + stopped + skipped]  # never started
    parts = [f"{done} of {len(runs)} finished", f"{len(failed)} failed"]
    parts += [f"{len(stopped)} stopped (checkpoints kept)"] if stopped else []
    parts += [f"{len(skipped)} skipped (in use by another sweep)"] if skipped else []
    parts += [f"{len(left)} not started"] if left else []
    verb = "interrupted" if interrupt.signals else "finished" if done == len(runs) else "ended"
    print(f"sweep {verb} after {(time.time() - t0) / 60:.1f} min: {', '.join(parts)}"
          + ("; rerun the same command to go on" if stopped or left else ""), flush=True)
    return 128 + interrupt.signals[0] if interrupt.signals else 1 if failed else EXIT_STOPPED if stopped else 0


# ----------------------------------------------------------------------------------------------
# The Slurm backend: submit the unfinished runs as one job array; each task runs one run (--run-task).

NO_SBATCH = ("error: --backend slurm needs Slurm's sbatch, which is not on PATH: run this on the cluster's login node "
             "(some need `module load slurm`), or start a one-node Slurm here with `sudo tools/slurm_local.sh up`")
RUNNING = {"RUNNING", "COMPLETING", "CONFIGURING", "SUSPENDED", "STOPPED", "SIGNALING", "STAGE_OUT", "RESIZING"}


def job_name(out):
    """The Slurm job name of every submission publishing to `out`: how squeue finds the sweep's tasks."""
    return f"sweep-{os.path.basename(out.rstrip(os.sep))}-{hashlib.sha1(out.encode()).hexdigest()[:6]}"


def slurm(*cmd):
    """Run a Slurm command and return its stdout; a one-line error exit if it fails."""
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    except FileNotFoundError:
        sys.exit(NO_SBATCH)
    if proc.returncode != 0:
        last = (proc.stderr.strip() or proc.stdout.strip() or f"exit {proc.returncode}").splitlines()[-1]
        sys.exit(f"error: {cmd[0]}: {last}")
    return proc.stdout


def check_slurm_flags(cli):
    """The one-line errors of --backend slurm, before anything is submitted."""
    for bad, text in ((cli.time_limit is not None and cli.time_limit < SLURM_MIN_MINUTES,
                       f"--time-limit is in minutes and must be at least {SLURM_MIN_MINUTES} (a task is warned 2 "
                       "minutes before its limit to write its checkpoint)"),
                      (cli.max_concurrent is not None and cli.max_concurrent < 1,
                       "--max-concurrent must be at least 1"),
                      (cli.cpus_per_run < 1, "--cpus-per-run must be at least 1"),
                      (cli.threads != 1, "--threads is for the local backend; a Slurm task's training uses one thread"),
                      (cli.mem_per_run is not None and cli.mem_per_run <= 0, "--mem-per-run (GB) must be positive")):
        if bad:
            sys.exit(f"error: {text}")
    if shutil.which("sbatch") is None:
        sys.exit(NO_SBATCH)
    partitions = slurm("sinfo", "-h", "-o", "%R").split() if cli.partition is not None else []
    if cli.partition is not None and cli.partition not in partitions:
        sys.exit(f"error: unknown partition '{cli.partition}'; this cluster has: {', '.join(sorted(set(partitions)))}")


def task_run(submission, index):
    """The Run of array task `index` of a submission (its runs.json)."""
    env_id, label, seed = submission["runs"][index]
    return Run(submission["out"], submission["scratch"], env_id, label, submission["algorithms"][label],
               submission["flags"], seed)


def submissions(out):
    """Every submission of the sweep, oldest first: [(its folder, its runs.json)]."""
    found = [(os.path.dirname(p), read_json(p)) for p in glob.glob(os.path.join(out, ".slurm", "*", "runs.json"))]
    return sorted((s for s in found if s[1] is not None), key=lambda s: s[1]["submitted"])


def slurm_queue(out):
    """{run name: its Slurm state} of the sweep's tasks that are queued or running (squeue by the job name)."""
    lines = slurm("squeue", "-h", "-r", "--name", job_name(out), "-u", getpass.getuser(), "-o", "%F %K %T %o")
    loaded, queue = {}, {}
    for line in lines.splitlines():
        array_id, index, state, script = line.split(" ", 3)
        folder = os.path.dirname(os.path.normpath(script))  # the submission's folder, which holds job.sh
        if folder not in loaded:
            loaded[folder] = read_json(os.path.join(folder, "runs.json"))
            if loaded[folder] is None:
                print(f"warning: job {array_id} has no {folder}/runs.json: its tasks are not counted", flush=True)
        if loaded[folder] is not None and index.isdigit():
            queue[task_run(loaded[folder], int(index)).name] = state
    return queue


def batch_script(cli, out, folder, n):
    """The job array's batch script: one task per run, each running `sweep.py --run-task`."""
    lines = ["#!/bin/bash",
             f"# written by tools/sweep.py --backend slurm: {n} runs of {out}",
             f"#SBATCH --job-name={job_name(out)}",
             f"#SBATCH --array=0-{n - 1}" + (f"%{cli.max_concurrent}" if cli.max_concurrent else ""),
             "#SBATCH --ntasks=1",
             f"#SBATCH --cpus-per-task={cli.cpus_per_run}",
             f"#SBATCH --output={folder}/logs/%a.log",
             "# a requeued task goes on in the same log",
             "#SBATCH --open-mode=append",
             "# preempted, or its node failed: back into the queue, to resume from its checkpoint",
             "#SBATCH --requeue",
             "# two minutes before the time limit, USR1 to this script only: it checkpoints and requeues itself",
             "#SBATCH --signal=B:USR1@120"]
    lines += [f"#SBATCH --partition={cli.partition}"] if cli.partition else []
    lines += [f"#SBATCH --time={cli.time_limit}"] if cli.time_limit else []
    lines += [f"#SBATCH --mem={round(cli.mem_per_run * 1024)}M"] if cli.mem_per_run else []
    task = [sys.executable, os.path.join(ROOT, "tools", "sweep.py"), "--run-task", os.path.join(folder, "runs.json")]
    return "\n".join([*lines, "", "exec " + " ".join(shlex.quote(x) for x in task) + ' "$SLURM_ARRAY_TASK_ID"', ""])


def slurm_submit(cli, sweep, runs, todo, out, scratch):
    """Submit the runs of `todo` that are not queued or running yet as one job array; returns the exit status."""
    queue = slurm_queue(out)
    finished, todo = len(runs) - len(todo), [r for r in todo if r.name not in queue]
    running = sum(state in RUNNING for state in queue.values())
    print(f"{len(runs)} runs in {out}: {finished} finished, {running} running and {len(queue) - running} queued "
          f"on Slurm, {len(todo)} to submit", flush=True)
    if not todo:
        return 0
    if cli.dry_run:
        for r in todo:
            print(f"{r.name}: {how_it_starts(r)} (scratch {r.work_dir})")
        print(batch_script(cli, out, os.path.join(out, ".slurm", "<time>"), len(todo)))
        return 0
    stamp, k = time.strftime("%Y%m%d-%H%M%S"), 1
    while os.path.exists(folder := os.path.join(out, ".slurm", stamp + (f"-{k}" if k > 1 else ""))):
        k += 1  # two submissions in one second
    os.makedirs(os.path.join(folder, "logs"))
    record_sweep_file(cli.sweep, out, runs)
    submission = {"submitted": time.time(), "sweep_file": os.path.abspath(cli.sweep), "out": out, "scratch": scratch,
                  "checkpoint_every": cli.checkpoint_every, "algorithms": sweep["algorithms"], "flags": sweep["flags"],
                  "runs": [[r.env_id, r.label, r.seed] for r in todo]}
    write_json(os.path.join(folder, "runs.json"), submission)
    with open(os.path.join(folder, "job.sh"), "w") as f:
        f.write(batch_script(cli, out, folder, len(todo)))
    job_id = slurm("sbatch", "--parsable", *cli.sbatch_arg, os.path.join(folder, "job.sh")).strip().split(";")[0]
    write_json(os.path.join(folder, "runs.json"), {**submission, "job_id": job_id})
    limit = f", at most {cli.max_concurrent} at a time" if cli.max_concurrent else ""
    tasks = "1 run as array task 0" if len(todo) == 1 else f"{len(todo)} runs as array tasks 0-{len(todo) - 1}"
    print(f"submitted job {job_id} ({job_name(out)}): {tasks}{limit}; logs in {folder}/logs/; watch with --status",
          flush=True)
    return 0


def slurm_status(runs, out):
    """Print finished / running / queued / failed (and not submitted) per task and algorithm; failed tasks' logs."""
    queue = slurm_queue(out)
    latest = {task_run(submission, index).name: (f"{submission.get('job_id', '?')}_{index}",
                                                 os.path.join(folder, "logs", f"{index}.log"))
              for folder, submission in submissions(out) for index in range(len(submission["runs"]))}
    states = ["finished", "running", "queued", "failed", "not submitted"]
    counts, failed = {}, []
    for r in runs:
        if r.finished():
            state = "finished"
        elif r.name in queue:
            state = "running" if queue[r.name] in RUNNING else "queued"
        else:
            state = "failed" if r.name in latest else "not submitted"
        failed += [r] if state == "failed" else []
        counts.setdefault((r.env_id, r.label), dict.fromkeys(states, 0))[state] += 1
    total = {s: sum(c[s] for c in counts.values()) for s in states}
    print(f"{len(runs)} runs in {out} (Slurm job name {job_name(out)}): "
          + ", ".join(f"{total[s]} {s}" for s in states))
    w = [max(len(key[i]) for key in [("task", "algorithm"), *counts]) for i in (0, 1)]
    print(f"{'task':<{w[0]}}  {'algorithm':<{w[1]}}  " + "  ".join(states))
    for (env_id, label), c in counts.items():
        print(f"{env_id:<{w[0]}}  {label:<{w[1]}}  " + "  ".join(f"{c[s]:>{len(s)}}" for s in states))
    for r in failed:
        job, log = latest[r.name]
        print(f"failed: {r.name} (job {job}): {last_line(log)}; log {log}")
    return 0


def last_line(path):
    """The last line of a task's log (what it said when it ended), without run_task's time/task/job prefix."""
    try:
        with open(path, errors="replace") as f:
            lines = [line.strip() for line in f if line.strip()]
    except OSError:
        return "no log: it never started"
    return re.sub(r"^\S+ \S+ task \d+ \S+ \(job \S+\): ", "", lines[-1]) if lines else "empty log"


class TaskSignals:
    """In an array task. USR1 (the time limit is 2 minutes away): ask the training to stop, once. SIGTERM (scancel,
    preemption, the time limit): only noted, as Slurm sends it to the training too (a second would abort it)."""

    def __init__(self):
        self.proc, self.time_up, self.terminated = None, False, False
        signal.signal(signal.SIGUSR1, self.usr1)
        signal.signal(signal.SIGTERM, lambda signum, frame: setattr(self, "terminated", True))

    def usr1(self, signum, frame):
        if not self.time_up and self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        self.time_up = True


def run_task(runs_path, index):
    """An array task (--run-task): run `index` of a submission as the local backend would; returns the exit status:
    0 published, EXIT_STOPPED stopped with its checkpoint (requeued if the time limit was near), 1 failed."""
    submission = read_json(runs_path)
    run = task_run(submission, index)
    # this task's own job id: the bare SLURM_JOB_ID of one task can equal the whole array's id
    job = f"{os.environ.get('SLURM_ARRAY_JOB_ID', '-')}_{os.environ.get('SLURM_ARRAY_TASK_ID', index)}"

    def say(text, status=None):
        print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} task {index} {run.name} (job {job}): {text}", flush=True)
        return status

    if run.finished():
        return say(f"already finished in {run.out_dir}; nothing to do", 0)
    published = run.published_args()
    if published is not None and strip_management(published) != strip_management(run.args):
        return say(f"FAILED: {run.out_dir} was published with other flags; nothing was changed", 1)
    signals = TaskSignals()
    if signals.terminated:
        return say("stopped by Slurm before it started", EXIT_STOPPED)
    proc = signals.proc = start(run, submission["checkpoint_every"])
    if proc is None and run.finished():
        return say(f"finished by another sweep meanwhile in {run.out_dir}; nothing to do", 0)
    if proc is None:
        return say(f"FAILED: its scratch folder {run.work_dir} is in use by another sweep", 1)
    if signals.time_up:  # USR1 came while it started
        proc.send_signal(signal.SIGTERM)
    say(f"{how_it_starts(run)} on {socket.gethostname()}; training log {run.work_dir}/stdout.log")
    proc.wait()
    state = finish(run)
    if state == "done":
        return say(f"done; published to {run.out_dir}", 0)
    if state == "failed":
        if proc.returncode != 0:  # the training failed (else it trained to the end and was not published)
            with open(os.path.join(run.work_dir, "stdout.log"), errors="replace") as f:
                print("".join(f.readlines()[-20:]), end="", flush=True)
        return say(f"FAILED: {run.failure}", 1)
    step = run.checkpoint()[1]
    if not signals.time_up or signals.terminated:
        return say(f"stopped at step {step}, checkpoint kept; rerun the submit command to resume it", EXIT_STOPPED)
    say(f"stopped at step {step} before the time limit, checkpoint kept; requeued: it resumes from there")
    requeue = subprocess.run(["scontrol", "requeue", job], capture_output=True, text=True)
    if requeue.returncode != 0:
        say(f"could not requeue ({requeue.stderr.strip()}); rerun the submit command to resume it")
    return EXIT_STOPPED


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BrokenPipeError:  # `sweep.py ... --dry-run | head`: the reader has gone, nothing is lost
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)
