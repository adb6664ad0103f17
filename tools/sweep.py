"""Run every (algorithm, env id, seed) of a sweep with local worker processes or on Slurm; resumable across sessions.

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
  (the aep/hsp/ddu scalars, read from TensorBoard), `seconds` (a line per training that kept steps: its wall
  seconds, the CPU and the torch threads; one that failed, was aborted or was killed counts up to its last
  checkpoint) and last a `DONE` marker (the seconds in all, the steps).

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
periodic one). Every run uses `--threads 1`, or T with `--threads T` (local backend): T threads make one
training about 1.3x faster, and W workers then use W x T cores. A run's numbers may differ in the last bits
between thread counts, as between CPUs.

A machine lent for a while (a laptop until morning, a cloud or session time limit): `--stop-after MIN`
starts only the runs that the measured speed (the upper quartile of the steps/s that the finished runs
of the same env id and label trained at, in the out folder and its siblings such as stage 1's; where
there are none, those of the sweep's closest label of the same script) says will finish within MIN
minutes of the sweep's start, with a 10% margin. Runs still go seed by seed, but within a seed the
longest run that fits starts first, so that long runs take the start of the time and short ones fill its
end; a run that no longer fits is left for a later sweep. The speeds were measured where those runs
trained (a slow run was slowed by its machine or a training beside it, and the fastest may be a lucky
one); once a training here has run 3 minutes, its speed over the measured one of its (env id, label)
scales the predictions of the pairs not yet finished here (the slowest such ratio, never above 1: rather
a run left for later than one stopped; a pair finished here from step 0 is predicted at its own speed),
and a training that at its speed here would need more than the time left (with the margin) is stopped at
once, with its checkpoint, if that frees its worker for a queued run that fits. At MIN minutes a
training still running is stopped as by Ctrl-C, with its checkpoint, and nothing more starts. Where a
machine's scratch folder does not outlive its time limit, this is what keeps a long run from being lost.
Leave a few minutes between MIN and a hard limit: the stopped trainings still write their checkpoints,
replay buffer included. Exit status: 1 if a run failed, else 75 if the time limit stopped a training,
else 0 (runs may be left for later; the last line says how many).

`--stop-after MIN --fill`: a worker that no queued run fits in the time left does not idle: it
starts the run with the most steps done (a checkpoint from an earlier sweep), else the longest of the
lowest seed, and the time limit stops it with its checkpoint. Where the scratch folder outlives the
session (the next sweep on the same machine finds it), a run longer than any one session's time is
finished this way, a piece per session; where it does not, only otherwise idle time is lost. A
filling run gives its worker up, with its checkpoint, to a queued run that fits (a speed measured
since may make one fit; one filling run per such run), and may fill a worker again later.

On a Slurm cluster, the same sweep file with one flag (`--backend local`, the default, is the above):

    python tools/sweep.py sweeps/paper_first.json --backend slurm --partition cpu --time-limit 240
    python tools/sweep.py sweeps/paper_first.json --backend slurm --status    # finished/running/queued/failed

submits every run that is neither finished nor queued or running as one task of a job array
(`sbatch --array=0-N%K`, one CPU each, job name `sweep-<out>-<hash>`, the same for every submission
of the sweep). Each task runs `tools/sweep.py --run-task RUNS INDEX`, which does for its run exactly
what the local backend does: lock its scratch folder, start or resume the training, wait, publish
it with DONE. A submission keeps all it needs in `<out>/.slurm/<time>/`: the batch script `job.sh`,
`runs.json` (array index -> run, so editing the sweep file later changes no submitted task) and
`logs/<index>.log`. The scratch and out folders must be on a filesystem every node sees (the
default ~/.cache and the repository usually are: the shared home); Python and the repository are
used at the paths they have on the submitting machine.

Preemption and time limits: tasks are submitted with `--requeue` and `--signal=B:USR1@120`. Two
minutes before the time limit Slurm sends USR1 to the task (only to it, `B:`); the task asks its
training to stop (SIGTERM: it writes its checkpoint and exits 75) and requeues itself (`scontrol
requeue`), so it starts again later from that checkpoint. Slurm's own SIGTERM (scancel, preemption,
the time limit itself) reaches every process of the job, the training included, which checkpoints
and stops; the task does not forward it (a second SIGTERM would abort the training without a
checkpoint). A preempted task is requeued by Slurm (`--requeue`); a cancelled or failed one is
resubmitted by rerunning the submit command, and resumes from its checkpoint. A rerun never
resubmits what is finished or still queued or running (`squeue --name`), nor overwrites anything
published.

Why a generated batch script and not submitit: no new dependency; the DONE markers and `squeue`
are all the state this needs, while submitit's job.result() waits forever for a job that died
without a result where Slurm has no accounting to tell it so; and the script is there to read, to
run by hand (`sbatch job.sh`) or to fit a site's rules (`--sbatch-arg=--account=...`).
"""
import argparse
import csv
import fcntl
import getpass
import glob
import hashlib
import json
import os
import platform
import re
import shlex
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_TOTAL = 500_000  # the scripts' default --total-timesteps
EXIT_STOPPED = 75  # the scripts' exit status for "stopped early, checkpoint written"
# flags that manage a run without changing its numbers: not part of its identity
MANAGEMENT = {"--threads": 1, "--checkpoint-every": 1, "--checkpoint-buffer": 0, "--save-model": 0, "--total-timesteps": 1}
SLURM_MIN_MINUTES = 5  # Slurm's USR1 comes 2 min before a task's time limit: it needs time to start and checkpoint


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
        self.proc = self.log = self.lock = self.skipped = self.failure = None
        self.started = self.start_step = None
        self.threads = 1  # torch threads of its training (--threads; not part of its identity)
        self.kin = []  # the sweep's other labels of its script, closest first (plan; rate_of)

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
        try:
            with open(os.path.join(self.out_dir, "flags.json")) as f:
                return json.load(f)["command"][1:]
        except (OSError, ValueError, KeyError):
            return None

    def checkpoint(self):
        """(path, step) of the scratch checkpoint, or (None, 0)."""
        path = self.checkpoint_path()
        return (path, checkpoint_step(path)) if path else (None, 0)

    def checkpoint_path(self):
        paths = glob.glob(os.path.join(self.work_dir, "runs", "*", "checkpoint.pt"))
        return paths[0] if paths else None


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
    runs = [Run(out, scratch, env_id, label, cmd, sweep["flags"], seed)
            for env_id in sweep["env_ids"] for label, cmd in sweep["algorithms"].items() for seed in sweep["seeds"]]
    for run in runs:  # the sweep's other labels of the same script: fewest differing flags, then fewest flags, first
        cmd = sweep["algorithms"][run.label]
        kin = [(len(flag_values(cmd[1:]) ^ flag_values(other[1:])), len(other), label)
               for label, other in sweep["algorithms"].items() if label != run.label and other[0] == cmd[0]]
        run.kin = [label for *_, label in sorted(kin, key=lambda k: k[:2])]
    return runs


def flag_values(args):
    """A command line's {(flag, its value or None)}: `--a 1 --b` -> {("--a", "1"), ("--b", None)}."""
    pairs, flag, valued = set(), None, True
    for token in [*args, "--"]:  # the "--" ends the last flag
        if token.startswith("--"):
            if not valued:
                pairs.add((flag, None))
            flag, valued = token, False
        else:
            pairs.add((flag, token))
            valued = True
    return pairs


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
    """Copy a finished scratch run beside its out folder (no checkpoints), add mechanisms.csv and last DONE, then
    rename the copy into place: the out folder never holds a DONE without everything before it."""
    tmp = run.out_dir + ".publishing"
    shutil.rmtree(tmp, ignore_errors=True)
    skip = shutil.ignore_patterns("checkpoint.pt*", ".lock", "*.tmp", TRAINING_MARKER)
    shutil.copytree(run.work_dir, tmp, ignore=skip)
    extract_mechanisms(tmp)
    with open(os.path.join(tmp, "DONE"), "w") as f:
        f.write(f"{seconds:.0f} s, {run.total} steps\n")
    shutil.rmtree(run.out_dir, ignore_errors=True)
    os.replace(tmp, run.out_dir)


def why(error):
    """One line for a failed copy: copytree's shutil.Error lists every file that failed; say the first."""
    if isinstance(error, shutil.Error) and error.args and isinstance(error.args[0], list) and error.args[0]:
        failures = error.args[0]
        more = f" and {len(failures) - 1} more file(s)" if len(failures) > 1 else ""
        return f"{failures[0][2]}{more}"
    return error.strerror or str(error)


def measured_rate(out_dirs, threads=None):
    """Env steps per second of each finished run, {(env_id, label): [steps/s, ...]}, from their DONE markers; with
    `threads`, only of the runs that trained with that many torch threads throughout."""
    rates = {}
    for done in sorted(glob.glob(os.path.join(out_dirs, "*", "*", "seed*", "DONE"))):
        run_dir = os.path.dirname(done)
        rate = run_rate(run_dir)
        if rate is None or threads is not None and set(segment_threads(run_dir)) != {threads}:
            continue
        label_dir = os.path.dirname(run_dir)
        key = (os.path.basename(os.path.dirname(label_dir)), os.path.basename(label_dir))
        rates.setdefault(key, []).append(rate)
    return rates


def run_rate(run_dir):
    """A published run's env steps per second: its last evaluated step over DONE's seconds; None if unreadable."""
    try:
        with open(os.path.join(run_dir, "DONE")) as f:
            seconds = float(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None
    steps = last_step(run_dir)
    return steps / seconds if seconds > 0 and steps > 0 else None


def known_rates(out, threads=1):
    """The speeds predictions use, {(env id, label): steps/s}: the upper quartile of the speeds its finished runs
    trained at, in `out` and its sibling folders (a new stage-2 folder borrows stage 1's speeds; a rate is per env
    step, so the budget does not matter), of the runs that trained with `threads` torch threads throughout; a pair
    with no such run, that of its runs with other or mixed thread counts. Not the mean, nor out's own first: the
    same code trains about 2x slower on some of the machines this project has been lent, and at 0.55x with a second
    training beside it, so a slow run says what slowed it, not what the pair costs; and not the fastest, which may
    be a lucky one (one of a pair's runs trained 1.3-2x faster than its others). A sweep scales these down (never
    up) by its own trainings' speed (run_all): that is where this machine and its load come in. The thread count
    counts first: two threads are about 1.3x faster than one."""
    rates = {}
    for same in (None, threads):  # any thread count, then overridden by the runs with this one
        found = {}
        for folder in [*sibling_folders(out), out]:
            for key, values in measured_rate(folder, same).items():
                found.setdefault(key, []).extend(values)
        rates.update({key: upper_quartile(values) for key, values in found.items()})
    return rates


def upper_quartile(values):
    """The 75th percentile (linear between the sorted values; the value itself for one)."""
    return values[0] if len(values) == 1 else statistics.quantiles(values, n=4, method="inclusive")[2]


def sibling_folders(out):
    """The other folders beside `out` (results/paper_first beside results/paper_full)."""
    return [d for d in sorted(glob.glob(os.path.join(os.path.dirname(out), "*")))
            if os.path.isdir(d) and os.path.abspath(d) != os.path.abspath(out)]


def progress(run):
    """The step a running training has reached: its scratch eval.csv, or where it started if it has not evaluated."""
    return max(run.start_step or 0, last_step(run.work_dir))


def held_elsewhere(run):
    """Whether another sweep holds this run's lock now (it is training there)."""
    path = os.path.join(run.work_dir, ".lock")
    if not os.path.exists(path):
        return False
    with open(path) as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
        return False


def left_text(queue, workers):
    """'K left[, J of them running in another sweep]; ETA': the other sweeps' runs count as workers beside ours."""
    queue = [r for r in queue if not r.finished()]  # not those another sweep finished since this one planned
    elsewhere = [r for r in queue if held_elsewhere(r)]
    left = [(r, r.total - progress(r)) for r in queue]
    text = f"{len(queue)} left" + (f", {len(elsewhere)} of them running in another sweep" if elsewhere else "")
    return text, left, workers + len(elsewhere)


NO_SPEED = ("--stop-after: no speed measured yet (no finished run here or in a sibling folder): runs start while time "
            "is left, and the time limit stops them with their checkpoints")
TIME_MARGIN = 1.1  # --stop-after: a run starts only if its predicted minutes times this fit in the time left


def predicted_seconds(run, rates):
    """Seconds a run that has not started yet needs, from the step it starts at (its checkpoint's) to its budget, at
    the measured speed of its (env id, label); where it has none, at that of the sweep's closest label on its env
    id (the same script with the fewest other flags: MATD3_AHD for a variant of it), else at the slowest measured
    speed on its env id (else on any: rather a run left for later than one stopped); None where nothing was
    measured yet."""
    if not rates:
        return None
    return max(0, run.total - (run.start_step or 0)) / rate_of(run, rates)


def rate_of(run, rates):
    """The steps/s predictions use for a run (see predicted_seconds); rates must not be empty."""
    for label in [run.label, *run.kin]:
        if (run.env_id, label) in rates:
            return rates[(run.env_id, label)]
    same_env = [v for (env_id, _), v in rates.items() if env_id == run.env_id]
    return min(same_env or rates.values())


LIVE_MIN_SECONDS = 180  # --stop-after: a training's own speed counts once measured over this long
LIVE_CHECK_SECONDS = 10  # and is looked at this often


def live_rate(run, t, marks):
    """Steps/s of a running training here, from its first new evaluation (so without its start-up) to its latest; None
    until that spans LIVE_MIN_SECONDS. marks: run name -> the step first seen (None, step, training), then (time,
    step, training) of the first evaluation after it; a run started again in the same sweep (--fill: it gave its
    worker away, then got one) is measured afresh, so the pause between its trainings does not count. The step first
    seen may be stale: a run resumed from a checkpoint older than its last evaluations keeps those rows until it has
    loaded the checkpoint and rewritten its eval.csv."""
    step = progress(run)
    mark = marks.get(run.name)
    if mark is None or mark[2] is not run.proc:  # its first look at this training
        mark = marks[run.name] = (None, step, run.proc)
    if mark[0] is None or step < mark[1]:  # not evaluated since it was first seen, or its eval.csv was cut back
        if step != mark[1]:
            marks[run.name] = (None, step, run.proc) if step < mark[1] else (t, step, run.proc)
        return None
    t0, step0, _ = mark
    return (step - step0) / (t - t0) if t - t0 >= LIVE_MIN_SECONDS and step > step0 else None


def fits(run, rates, seconds_left):
    """Whether the run is predicted to finish in seconds_left with the margin; with no measured speed, whether any
    time is left (nothing to judge it by)."""
    need = predicted_seconds(run, rates)
    return seconds_left > 0 and (need is None or need * TIME_MARGIN <= seconds_left)


def pick(queue, rates, seconds_left):
    """--stop-after's choice of the next run: of those predicted to fit in the time left, the longest of the lowest
    seed (the seed order stays; within it, long runs take the start of the time and short ones fill its end).
    None where none fits."""
    fitting = [r for r in queue if fits(r, rates, seconds_left)]
    if not fitting:
        return None
    seed = min(r.seed for r in fitting)
    return max((r for r in fitting if r.seed == seed), key=lambda r: predicted_seconds(r, rates) or 0)


FILL_MIN_SECONDS = 300  # --fill: no run is started to fill a worker with less time left than this


def fill_pick(queue, rates):
    """--fill's choice for a worker no queued run fits: the run with the most steps done (a checkpoint of an earlier
    sweep: its work goes on), else the longest of the lowest seed (as pick: the long runs need the sessions most);
    None where the queue holds nothing another sweep is not training or has not finished since this one planned."""
    queue = [r for r in queue if not held_elsewhere(r) and not r.finished()]
    if not queue:
        return None
    begun = [r for r in queue if r.start_step]
    if begun:
        return max(begun, key=lambda r: r.start_step / r.total)
    seed = min(r.seed for r in queue)
    return max((r for r in queue if r.seed == seed), key=lambda r: predicted_seconds(r, rates) or 0)


def left_for_later(queue, rates, seconds_left):
    """The line saying which runs --stop-after leaves for a later sweep, and why (not those another sweep trains)."""
    queue = [r for r in queue if not held_elsewhere(r)]
    needs = [predicted_seconds(r, rates) for r in queue]
    shortest = min((n for n in needs if n is not None), default=None)
    why = f"the shortest needs about {minutes(shortest * TIME_MARGIN)} with the margin" if shortest is not None else ""
    return (f"{plural(len(queue), 'run')} left for a later sweep: {minutes(max(0, seconds_left))} left of "
            f"--stop-after" + (f", {why}" if why else ""))


def plural(n, word):
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def now():
    """The clock --stop-after reads (a test moves it on)."""
    return time.time()


def minutes(seconds):
    return f"{seconds / 60:.1f} min" if seconds < 600 else f"{seconds / 60:.0f} min"


def eta_text(runs_left, rates, workers):
    """Total ETA of the runs left (with the steps each still needs) from the measured steps/s (rate_of)."""
    if not runs_left:
        return "ETA 0 min"
    if not rates:
        return "ETA unknown until a run finishes"
    seconds = sum(steps / rate_of(r, rates) for r, steps in runs_left)
    return f"ETA {seconds / max(1, min(workers, len(runs_left))) / 60:.0f} min"


class Interrupt:
    """SIGINT/SIGTERM: stop starting runs, ask the running trainings to stop (a second signal aborts them)."""

    def __init__(self):
        self.signals = []
        self.procs = []
        self.asked = set()  # the trainings asked to stop already (by a signal or by --stop-after)
        signal.signal(signal.SIGINT, self.handler)
        signal.signal(signal.SIGTERM, self.handler)

    def ask(self, procs):
        """Ask each training not asked yet to write its checkpoint and stop: one SIGTERM each (the scripts: a first
        signal = checkpoint and stop, a second = abort)."""
        for proc in procs:
            if proc.poll() is None and proc not in self.asked:
                self.asked.add(proc)
                proc.send_signal(signal.SIGTERM)

    def handler(self, signum, frame):
        self.signals.append(signum)
        if len(self.signals) == 1:
            print("\nsweep: stopping; the running trainings write their checkpoints", flush=True)
            self.ask(self.procs)
            return
        print("\nsweep: aborting the running trainings (they resume from their last periodic checkpoint)", flush=True)
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)

    def status(self):
        return 128 + self.signals[0] if self.signals else 0


def start(run, checkpoint_every):
    """Start run's training in its scratch folder (fresh, resumed or extended). None where another sweep holds
    the run or has finished it since this one planned (two sweeps may share a sweep file); run.skipped says which."""
    os.makedirs(run.work_dir, exist_ok=True)
    lock = open(os.path.join(run.work_dir, ".lock"), "w")
    for attempt in range(5):  # a few tries: another sweep's held_elsewhere() holds the lock for an instant
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except OSError:
            time.sleep(0.05)
    else:
        lock.close()
        run.skipped = "its scratch folder is in use by another sweep"
        return None
    if run.finished():
        lock.close()
        run.skipped = "finished by another sweep meanwhile"
        return None
    ckpt, step = run.checkpoint()
    count_lost_training(run.work_dir, ckpt)
    if ckpt:
        cmd = run.resume_command(ckpt)
        record_budget(run.work_dir, run.total, step)
    else:  # nothing to resume: from step 0
        for entry in os.listdir(run.work_dir):
            if entry != ".lock":
                path = os.path.join(run.work_dir, entry)
                shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
        cmd, step = run.command(checkpoint_every), 0
        with open(os.path.join(run.work_dir, "flags.json"), "w") as f:
            json.dump({"command": [run.script] + cmd[2:]}, f, indent=1)
    run.lock, run.start_step, run.started = lock, step, time.time()
    mark_training(run.work_dir, run.started, run.threads)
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
        with open(path) as f:
            flags = json.load(f)
        command = flags["command"]
        i = command.index("--total-timesteps")
        old = int(command[i + 1])
    except (OSError, ValueError, KeyError, IndexError):
        return
    if old == total:
        return
    command[i + 1] = str(total)
    flags.setdefault("budget_changes", []).append({"from_total": old, "to_total": total, "at_step": step})
    with open(path + ".tmp", "w") as f:
        json.dump(flags, f, indent=1)
    os.replace(path + ".tmp", path)


def usable_cores():
    """The cores this process may run on (a Slurm task's or a container's, not the whole host's)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def machine():
    """The CPU this sweep trains on, as `seconds` records it (its name and the usable cores). Speeds differ by
    about 2x between the machines this project has been lent, and two VMs whose CPUs have the same name were
    among them, so this says where a time was measured, not how fast that machine is."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return f"{line.split(':', 1)[1].strip()}, {usable_cores()} cores"
    except OSError:
        pass
    return f"{platform.processor() or platform.machine() or 'an unknown CPU'}, {usable_cores()} cores"


def record_segment(work_dir, seconds, threads, where=None, how=""):
    """Append a training to its run's `seconds` file (published beside DONE): its wall seconds, the machine and
    its torch threads; `how` marks one that the run's next start counted (see below). DONE's seconds are the sum
    of the lines (older files have the seconds alone: those trainings had one thread). A training that failed or
    was killed is counted when the run next starts, and an aborted one when it exits, up to its last periodic
    checkpoint (count_lost_training, finish); one that kept no step (no checkpoint of its own) has no line."""
    with open(os.path.join(work_dir, "seconds"), "a") as f:
        f.write(f"{seconds:.1f} s{how} on {where or machine()}, {plural(threads, 'thread')}\n")


TRAINING_MARKER = "training.json"  # in a run's scratch folder while a training of it runs


def mark_training(work_dir, started, threads):
    """Note that a training starts: when, where, with how many threads. finish() removes the note once it has
    counted the training; a note that is still there at the run's next start is a training that failed or was
    killed (the sweep too: kill -9, a lost machine)."""
    with open(os.path.join(work_dir, TRAINING_MARKER), "w") as f:
        json.dump({"started": started, "machine": machine(), "threads": threads}, f)


def count_lost_training(work_dir, ckpt):
    """A training that ended without finish() counting it (it failed, or it and the sweep were killed) kept its
    steps up to its last periodic checkpoint, which the run now resumes from: count its seconds up to that
    checkpoint, so that DONE's seconds and the speeds measured from them are not short. Its time after the
    checkpoint trained steps that are lost and trained again, so it is not counted."""
    path = os.path.join(work_dir, TRAINING_MARKER)
    try:
        with open(path) as f:
            note = json.load(f)
        seconds = kept_seconds(ckpt, float(note["started"]))
        if seconds > 0:  # else its checkpoint is older than it: it kept nothing
            record_segment(work_dir, seconds, int(note["threads"]), note["machine"],
                           " to its last checkpoint (failed or killed)")
    except (OSError, ValueError, KeyError, TypeError):
        pass
    forget_training(work_dir)


def kept_seconds(ckpt, started):
    """Seconds from a training's start to its run's checkpoint, the last step it kept; <= 0 where it wrote none.
    The checkpoint's time is the file system's: on a shared file system whose clock is off from this machine's
    the count is off by as much."""
    try:
        return os.path.getmtime(ckpt) - started if ckpt else 0.0
    except OSError:
        return 0.0


def forget_training(work_dir):
    try:
        os.remove(os.path.join(work_dir, TRAINING_MARKER))
    except OSError:
        pass


def segments(run_dir):
    """[(wall seconds, torch threads)] of each training of a run, from its `seconds` file (threads 1 where a line
    does not say); [] for a run without the file."""
    try:
        with open(os.path.join(run_dir, "seconds")) as f:
            lines = [line.strip() for line in f if line.strip()]
    except OSError:
        return []
    return [(float(line.split()[0]), int(m.group(1)) if (m := re.search(r", (\d+) threads?$", line)) else 1)
            for line in lines]


def segment_threads(run_dir):
    """The torch threads of each training of a published run (1 for a run without a `seconds` file)."""
    return [threads for _, threads in segments(run_dir)] or [1]


def finish(run):
    """After the training exits: publish it if it reached its budget. Returns 'done', 'stopped' or 'failed'."""
    rc = run.proc.returncode
    run.log.close()
    seconds = time.time() - run.started
    if rc == 0 and last_step(run.work_dir) == run.total:
        record_segment(run.work_dir, seconds, run.threads)
        forget_training(run.work_dir)
        total_seconds = sum(s for s, _ in segments(run.work_dir))
        try:
            publish(run, total_seconds)
            state = "done"
        except (OSError, shutil.Error) as e:  # a full disk, say: the finished run stays whole in its scratch folder
            shutil.rmtree(run.out_dir + ".publishing", ignore_errors=True)
            run.failure = (f"could not be published to {run.out_dir} ({why(e)}); it is complete in "
                           f"{run.work_dir}: rerun the sweep to publish it")
            state = "failed"
    else:
        state = "stopped" if rc == EXIT_STOPPED else "failed"
        run.failure = f"exit {rc}, see {run.work_dir}/stdout.log"
        if state == "stopped":
            # stopped with a checkpoint of its last step, or aborted (a second SIGTERM; also exit 75) after its last
            # periodic one: either way what it kept ends at the checkpoint
            kept = min(seconds, kept_seconds(run.checkpoint_path(), run.started))
            if kept > 0:
                record_segment(run.work_dir, kept, run.threads)
            forget_training(run.work_dir)
        # a failed training keeps its note: the run's next start counts it up to its last checkpoint
    run.lock.close()
    return state


def main(argv=None):
    t0 = time.time()  # --stop-after counts from here
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", nargs="?", help="the sweep file (JSON)")
    parser.add_argument("--workers", type=int, default=1,
                        help="runs at a time, one process (one core, T with --threads T) each (local backend)")
    parser.add_argument("--threads", type=int, default=1, metavar="T",
                        help="torch threads of each training (local backend; default 1): with T > 1 one run is "
                        "faster but --workers W runs use W x T cores")
    parser.add_argument("--out", default=None, help="output folder (default: the sweep file's 'out')")
    parser.add_argument("--scratch", default=None, help="where runs train and keep checkpoints (default: "
                        f"{default_scratch()}); with --backend slurm on a filesystem every node sees")
    parser.add_argument("--checkpoint-every", type=int, default=10_000, help="env steps between a run's checkpoints")
    parser.add_argument("--stop-after", type=float, default=None, metavar="MIN",
                        help="local backend: start only runs predicted to finish within MIN minutes (from the measured "
                        "speed, 10%% margin); at MIN minutes stop the running ones with their checkpoints")
    parser.add_argument("--fill", action="store_true",
                        help="with --stop-after: a worker that no queued run fits starts one anyway (the furthest "
                        "begun, else the longest of the lowest seed), stopped at MIN minutes with its checkpoint for a "
                        "later sweep on this machine")
    parser.add_argument("--dry-run", action="store_true",
                        help="print what would run (or be submitted), and from which step, and exit")
    parser.add_argument("--backend", choices=["local", "slurm"], default="local",
                        help="local worker processes (default), or one Slurm job array")
    slurm = parser.add_argument_group("--backend slurm")
    slurm.add_argument("--status", action="store_true",
                       help="print finished/running/queued/failed per task and algorithm, and exit")
    slurm.add_argument("--partition", help="the partition to submit to (default: the cluster's default)")
    slurm.add_argument("--time-limit", type=int, metavar="MIN",
                       help=f"each task's time limit in minutes, at least {SLURM_MIN_MINUTES} (default: the "
                       "partition's); a task stopped by it resumes from its checkpoint")
    slurm.add_argument("--cpus-per-run", type=int, default=1, metavar="N",
                       help="CPUs per task (default 1; the training uses one thread)")
    slurm.add_argument("--mem-per-run", type=float, metavar="G",
                       help="memory per task in GB (default: the partition's)")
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
    if cli.workers < 1:
        sys.exit("error: --workers must be at least 1")
    if cli.checkpoint_every < 1:
        sys.exit("error: --checkpoint-every must be at least 1")
    if cli.threads < 1:
        sys.exit("error: --threads must be at least 1")
    if cli.threads != 1 and cli.backend == "slurm":
        sys.exit("error: --threads is for the local backend; a Slurm task's training uses one thread")
    if cli.backend == "local" and cli.workers * cli.threads > usable_cores():
        print(f"note: --workers {cli.workers} x --threads {cli.threads} is more torch threads than the "
              f"{usable_cores()} cores here; the trainings will slow each other down", flush=True)
    if cli.stop_after is not None and not cli.stop_after > 0:  # also NaN
        sys.exit("error: --stop-after must be a positive number of minutes")
    if cli.fill and cli.stop_after is None:
        sys.exit("error: --fill needs --stop-after MIN (it fills the workers until then)")
    if cli.stop_after is not None and cli.backend == "slurm":
        sys.exit("error: --stop-after is for the local backend; with --backend slurm use --time-limit")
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
        r.start_step = r.checkpoint()[1]
    beyond = [r for r in todo if r.start_step > r.total]
    if beyond:
        sys.exit(f"error: {beyond[0].work_dir} holds a checkpoint at step {beyond[0].start_step}, beyond the sweep's "
                 f"budget {beyond[0].total}; pass another --scratch (nothing was changed)")
    if cli.backend == "slurm":
        return slurm_submit(cli, sweep, runs, todo, out, scratch)
    for r in runs:
        r.threads = cli.threads
    rates = known_rates(out, cli.threads)
    text, left, workers = left_text(todo, cli.workers)
    print(f"{len(runs)} runs in {out}: {len(runs) - len(todo)} finished, 0 running, {text.replace('left', 'to run', 1)}; "
          f"{eta_text(left, rates, workers)} with {cli.workers} worker(s)", flush=True)
    if cli.dry_run:
        starts, fills = None, set() if cli.fill else None
        if cli.stop_after is not None:
            starts = planned_starts(todo, rates, cli.workers, cli.stop_after * 60, fills)
            if not rates:
                print(NO_SPEED, flush=True)
        for r in todo:
            print(f"{r.name}: {how_it_starts(r)}{predicted_text(r, rates, starts, fills or ())} (scratch {r.work_dir})")
        return 0
    os.makedirs(out, exist_ok=True)
    record_sweep_file(cli.sweep, out, runs)
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        return run_all(runs, todo, out, rates, cli, t0)
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])


def record_sweep_file(path, out, runs):
    """Copy the sweep file to out/sweep.json, the record of what fills the folder, unless it leaves out runs
    published there (a subset file, e.g. one algorithm's seeds 2-3): then the folder keeps its record."""
    names = {r.name for r in runs}
    published = {os.path.relpath(os.path.dirname(p), out) for p in glob.glob(os.path.join(out, "*", "*", "*", "DONE"))}
    left_out = sorted(published - names)
    target = os.path.join(out, "sweep.json")
    if left_out and os.path.exists(target):
        print(f"kept {target}: {os.path.basename(path)} leaves out {len(left_out)} published run(s) "
              f"(e.g. {left_out[0]})", flush=True)
        return
    shutil.copy(path, target)


def predicted_text(run, rates, starts=None, fills=()):
    """', about N min' of a dry run's line; with --stop-after's planned starts, when it would start (and whether to
    fill a worker until the limit, --fill) or that it would be left for a later sweep."""
    need = predicted_seconds(run, rates)
    if need is None:
        return ""
    if starts is None:
        return f", about {minutes(need)}"
    if starts.get(run.name) is None:
        return f", about {minutes(need)}, left for a later sweep by --stop-after"
    if run.name in fills:
        return (f", about {minutes(need)}, would start at +{minutes(starts[run.name])} to fill its worker until the "
                "limit (stopped there with its checkpoint)")
    return f", about {minutes(need)}, would start at +{minutes(starts[run.name])}"


def planned_starts(todo, rates, workers, seconds, fills=None):
    """--dry-run --stop-after: when each run would start (seconds after the sweep's start) if the predicted times
    held, by the sweep's own choice (pick) on `workers` workers; None for a run left for a later sweep. {} where no
    speed is measured (nothing to plan by). fills: a set to collect the runs --fill starts (each holds its worker
    until the limit); None without --fill."""
    if not rates:
        return {}
    starts = {r.name: None for r in todo}
    queue, free = [r for r in todo if not held_elsewhere(r)], [0.0] * workers  # when each worker is free next
    while queue and free:
        free.sort()
        run = pick(queue, rates, seconds - free[0])
        if run is None and fills is not None and seconds - free[0] >= FILL_MIN_SECONDS:
            run = fill_pick(queue, rates)
            if run is not None:
                queue.remove(run)
                starts[run.name], free[0] = free[0], seconds
                fills.add(run.name)
                continue
        if run is None:  # nothing fits in what this worker has left; the others have less
            break
        queue.remove(run)
        starts[run.name] = free[0]
        free[0] += predicted_seconds(run, rates)
    return starts


def how_it_starts(run):
    start = f"resume from step {run.start_step}" if run.start_step else "from step 0"
    return f"{start} to {run.total}"


def ask_blocked(interrupt, procs):
    """interrupt.ask(procs) with Ctrl-C held off: none between asking a training and noting it as asked."""
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        interrupt.ask(procs)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)


def run_all(runs, todo, out, rates, cli, t0=None):
    """Run `todo` with cli.workers processes; print progress; returns the exit status. t0: when the sweep started
    (--stop-after counts from it)."""
    interrupt = Interrupt()
    t0 = time.time() if t0 is None else t0
    queue, running, failed, stopped, done = list(todo), [], [], [], len(runs) - len(todo)
    deadline = t0 + cli.stop_after * 60 if cli.stop_after is not None else None
    no_time, time_up = [], False  # --stop-after: the runs left for a later sweep; whether it asked trainings to stop
    # --stop-after: first evaluations (live_rate); the speed here over the measured speeds (at most 1); when checked
    marks, factor, shown, checked = {}, None, None, 0.0
    measured, here_rates = dict(rates), {}  # the speeds as the sweep started; those of the pairs trained here
    filling, early = set(), set()  # --fill: the runs started to fill a worker; the runs stopped early for another

    def here():  # the speeds as this machine runs them now: those measured elsewhere scaled, its own as they are
        return {**{k: v * factor if factor else v for k, v in rates.items()}, **here_rates}

    if deadline is not None and not rates:
        print(NO_SPEED, flush=True)
    while queue or running:
        if deadline is not None and now() >= deadline and queue:
            print(left_for_later(queue, here(), 0), flush=True)
            no_time, queue = no_time + queue, []  # nothing starts once the time is up
        while queue and len(running) < cli.workers and not interrupt.signals:
            if deadline is None:
                run = queue.pop(0)
            else:
                run = pick(queue, here(), deadline - now())
                if run is None and getattr(cli, "fill", False) and deadline - now() >= FILL_MIN_SECONDS:
                    run = fill_pick(queue, here())  # none fits: it trains until the limit, for a later sweep
                    if run is not None:
                        need = predicted_seconds(run, here())
                        print(f"{run.name}: does not fit in the {minutes(deadline - now())} left"
                              + (f" (needs about {minutes(need)}, {minutes(need * TIME_MARGIN)} with the margin)"
                                 if need is not None else "")
                              + "; started to fill its worker, the limit stops it with its checkpoint (--fill)",
                              flush=True)
                        filling.add(run.name)
                if run is None:  # none fits now; one may once a finished run refines the speeds, or none ever
                    if not running:
                        print(left_for_later(queue, here(), deadline - now()), flush=True)
                        no_time, queue = no_time + queue, []
                    break
                queue.remove(run)
            proc = start(run, cli.checkpoint_every)
            if proc is None:
                print(f"{run.name}: {run.skipped}; skipped", flush=True)
                continue
            interrupt.procs.append(proc)
            running.append(run)
        if interrupt.signals:
            queue = []
            interrupt.ask(interrupt.procs)  # one started while the signal came: asked too (nothing is asked twice)
        if deadline is not None and not interrupt.signals and time.time() - checked >= LIVE_CHECK_SECONDS:
            checked = time.time()  # the speed here: another machine or load than where the speeds were measured
            live = [(r, live_rate(r, checked, marks)) for r in running if r.proc not in interrupt.asked]
            live = [(r, v) for r, v in live if v]
            ratios = [v / measured[(r.env_id, r.label)] for r, v in live if (r.env_id, r.label) in measured]
            if ratios:  # against the speeds the sweep started with, each pair's own; never above 1 (faster here:
                factor = min(1.0, *ratios)  # runs are rather left for later than stopped)
                if shown is None or abs(factor - shown) > 0.1 * shown:
                    shown = factor
                    print(f"--stop-after: trainings here run at {factor:.2f}x the measured speeds; predictions use "
                          "that from now on", flush=True)
            # one that cannot finish in time gives its worker to a queued run that can: one run each, the runs
            # another sweep holds or finished left out, and those owed a worker by a training stopping already
            startable, left = [q for q in queue if not held_elsewhere(q) and not q.finished()], deadline - now()
            for _ in range(sum(r.proc in interrupt.asked for r in running)):
                taker = pick(startable, here(), left) if startable else None
                if taker is None:
                    break
                startable.remove(taker)
            for r, v in sorted(live, key=lambda rv: rv[0].name not in filling):  # the filling runs give way first
                need = (r.total - progress(r)) / v
                taker = pick(startable, here(), left) if startable and need > TIME_MARGIN * left else None
                if taker is not None:
                    startable.remove(taker)
                    print(f"{r.name}: at its speed here ({v:.1f} steps/s) it needs about {minutes(need)} more, "
                          f"{minutes(left)} are left; stopped now with its checkpoint, to leave its worker to a run "
                          "that fits", flush=True)
                    early.add(r.name)
                    ask_blocked(interrupt, [r.proc])
        if deadline is not None and not time_up and running and not interrupt.signals and now() >= deadline:
            time_up = True  # the trainings still running write their checkpoints and stop, as on a first Ctrl-C
            print(f"\nsweep: the {cli.stop_after:g} min of --stop-after are up; the running trainings write their "
                  "checkpoints", flush=True)
            ask_blocked(interrupt, [r.proc for r in running])
        time.sleep(0.2)
        for run in [r for r in running if r.proc.poll() is not None]:
            running.remove(run)
            state = finish(run)
            done = sum(r.finished() for r in runs)  # with the runs another sweep finished meanwhile
            if state == "failed":
                failed.append(run)
            elif state == "stopped" and getattr(cli, "fill", False) and run.name in early and not time_up \
                    and not interrupt.signals:  # --fill: it gave way to a run that fits, and may fill a worker again
                early.discard(run.name)
                run.start_step = run.checkpoint()[1]
                queue.append(run)
            elif state == "stopped":
                stopped.append(run)
            own = run_rate(run.out_dir) if state == "done" and run.start_step == 0 else None
            if own:  # trained here from its start: its speed is this machine's (the latest such run's: the load now)
                here_rates[(run.env_id, run.label)] = own
            rates = known_rates(out, getattr(cli, "threads", 1)) or rates
            what = {"done": "done", "stopped": "stopped (checkpoint kept)",
                    "failed": f"FAILED ({run.failure})"}[state]
            if interrupt.signals or time_up:
                status = f"{done} done, {len(running)} still stopping"
            else:
                text, left, workers = left_text(queue, cli.workers)
                left += [(r, r.total - progress(r)) for r in running]
                status = f"{done} done, {len(running)} running, {text}; {eta_text(left, here(), workers)}"
            print(f"{run.name} {what} in {(time.time() - run.started) / 60:.1f} min; {status}", flush=True)
    if interrupt.signals:
        done = sum(r.finished() for r in runs)  # with the runs another sweep finished meanwhile
        left = [r for r in runs if not r.finished() and r not in failed + stopped]  # never started by this sweep
        parts = [f"{done} done"] + ([f"{len(failed)} failed"] if failed else [])
        parts += [f"{len(stopped)} stopped (checkpoints kept)"] if stopped else []
        parts += [f"{len(left)} left for a later sweep"] if left else []
        print(f"sweep interrupted after {(time.time() - t0) / 60:.1f} min: {', '.join(parts)}; rerun the same "
              "command to resume them", flush=True)
        return interrupt.status()
    elapsed = (time.time() - t0) / 60
    if time_up or no_time or stopped:  # stopped: by the time limit, or early for a run that fits
        done = sum(r.finished() for r in runs)  # with the runs another sweep finished meanwhile
        elsewhere = [r for r in runs if not r.finished() and r not in failed + stopped and held_elsewhere(r)]
        left = [r for r in runs if not r.finished() and r not in failed + stopped + elsewhere]
        parts = [f"{done} done", f"{len(failed)} failed"]
        parts += [f"{len(stopped)} stopped (checkpoints kept)"] if stopped else []
        parts += [f"{len(left)} left for a later sweep"] if left else []
        parts += [f"{len(elsewhere)} training in another sweep"] if elsewhere else []
        print(f"sweep stopped by --stop-after {cli.stop_after:g} after {elapsed:.1f} min: {', '.join(parts)}; "
              "rerun to go on", flush=True)
        return 1 if failed else EXIT_STOPPED if stopped else 0
    unfinished = [r for r in runs if not r.finished() and r not in failed]  # skipped: another sweep holds them
    if not unfinished:
        print(f"sweep finished in {elapsed:.1f} min; {len(failed)} failed", flush=True)
    else:
        elsewhere = sum(held_elsewhere(r) for r in unfinished)
        print(f"sweep done with its share in {elapsed:.1f} min; {len(failed)} failed; {len(unfinished)} unfinished "
              f"({elsewhere} of them training in another sweep)", flush=True)
    return 1 if failed else 0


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
    if cli.time_limit is not None and cli.time_limit < SLURM_MIN_MINUTES:
        sys.exit(f"error: --time-limit is in minutes and must be at least {SLURM_MIN_MINUTES} (a task is warned 2 "
                 "minutes before its limit to write its checkpoint)")
    if cli.max_concurrent is not None and cli.max_concurrent < 1:
        sys.exit("error: --max-concurrent must be at least 1")
    if cli.cpus_per_run < 1:
        sys.exit("error: --cpus-per-run must be at least 1")
    if cli.mem_per_run is not None and cli.mem_per_run <= 0:
        sys.exit("error: --mem-per-run (GB) must be positive")
    if shutil.which("sbatch") is None:
        sys.exit(NO_SBATCH)
    if cli.partition is not None:
        partitions = slurm("sinfo", "-h", "-o", "%R").split()
        if cli.partition not in partitions:
            sys.exit(f"error: unknown partition '{cli.partition}'; this cluster has: "
                     f"{', '.join(sorted(set(partitions)))}")


def task_run(submission, index):
    """The Run of array task `index` of a submission (its runs.json)."""
    env_id, label, seed = submission["runs"][index]
    return Run(submission["out"], submission["scratch"], env_id, label, submission["algorithms"][label],
               submission["flags"], seed)


def submissions(out):
    """Every submission of the sweep, oldest first: [(its folder, its runs.json)]."""
    found = []
    for path in glob.glob(os.path.join(out, ".slurm", "*", "runs.json")):
        try:
            with open(path) as f:
                found.append((os.path.dirname(path), json.load(f)))
        except (OSError, ValueError):
            continue
    return sorted(found, key=lambda s: s[1]["submitted"])


def slurm_queue(out):
    """{run name: its Slurm state} of the sweep's tasks that are queued or running (squeue by the job name)."""
    lines = slurm("squeue", "-h", "-r", "--name", job_name(out), "-u", getpass.getuser(), "-o", "%F %K %T %o")
    loaded, queue = {}, {}
    for line in lines.splitlines():
        array_id, index, state, script = line.split(" ", 3)
        folder = os.path.dirname(os.path.normpath(script))  # the submission's folder, which holds job.sh
        if folder not in loaded:
            try:
                with open(os.path.join(folder, "runs.json")) as f:
                    loaded[folder] = json.load(f)
            except (OSError, ValueError):
                loaded[folder] = None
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
    if cli.partition:
        lines.append(f"#SBATCH --partition={cli.partition}")
    if cli.time_limit:
        lines.append(f"#SBATCH --time={cli.time_limit}")
    if cli.mem_per_run:
        lines.append(f"#SBATCH --mem={round(cli.mem_per_run * 1024)}M")
    task = [sys.executable, os.path.join(ROOT, "tools", "sweep.py"), "--run-task", os.path.join(folder, "runs.json")]
    lines += ["", "exec " + " ".join(shlex.quote(x) for x in task) + ' "$SLURM_ARRAY_TASK_ID"', ""]
    return "\n".join(lines)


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
        rates = known_rates(out)
        for r in todo:
            print(f"{r.name}: {how_it_starts(r)}{predicted_text(r, rates)} (scratch {r.work_dir})")
        print(batch_script(cli, out, os.path.join(out, ".slurm", "<time>"), len(todo)))
        return 0
    stamp = time.strftime("%Y%m%d-%H%M%S")
    folder, k = os.path.join(out, ".slurm", stamp), 1
    while os.path.exists(folder):  # two submissions in one second
        k += 1
        folder = os.path.join(out, ".slurm", f"{stamp}-{k}")
    os.makedirs(os.path.join(folder, "logs"))
    record_sweep_file(cli.sweep, out, runs)
    submission = {"submitted": time.time(), "sweep_file": os.path.abspath(cli.sweep), "out": out, "scratch": scratch,
                  "checkpoint_every": cli.checkpoint_every, "algorithms": sweep["algorithms"], "flags": sweep["flags"],
                  "runs": [[r.env_id, r.label, r.seed] for r in todo]}
    write_json(os.path.join(folder, "runs.json"), submission)
    with open(os.path.join(folder, "job.sh"), "w") as f:
        f.write(batch_script(cli, out, folder, len(todo)))
    job_id = slurm("sbatch", "--parsable", *cli.sbatch_arg, os.path.join(folder, "job.sh")).strip().split(";")[0]
    submission["job_id"] = job_id
    write_json(os.path.join(folder, "runs.json"), submission)
    limit = f", at most {cli.max_concurrent} at a time" if cli.max_concurrent else ""
    tasks = "1 run as array task 0" if len(todo) == 1 else f"{len(todo)} runs as array tasks 0-{len(todo) - 1}"
    print(f"submitted job {job_id} ({job_name(out)}): {tasks}{limit}; "
          f"logs in {folder}/logs/; watch with --status", flush=True)
    return 0


def write_json(path, data):
    with open(path + ".tmp", "w") as f:
        json.dump(data, f, indent=1)
    os.replace(path + ".tmp", path)


def slurm_status(runs, out):
    """Print finished / running / queued / failed (and not submitted) per task and algorithm; failed tasks' logs."""
    queue = slurm_queue(out)
    latest = {}  # run name -> (job id, log file) of its latest submission
    for folder, submission in submissions(out):
        for index in range(len(submission["runs"])):
            log = os.path.join(folder, "logs", f"{index}.log")
            latest[task_run(submission, index).name] = (f"{submission.get('job_id', '?')}_{index}", log)
    states = ["finished", "running", "queued", "failed", "not submitted"]
    counts, failed = {}, []
    for r in runs:
        if r.finished():
            state = "finished"
        elif r.name in queue:
            state = "running" if queue[r.name] in RUNNING else "queued"
        elif r.name in latest:
            state = "failed"
            failed.append(r)
        else:
            state = "not submitted"
        counts.setdefault((r.env_id, r.label), dict.fromkeys(states, 0))[state] += 1
    total = {s: sum(c[s] for c in counts.values()) for s in states}
    print(f"{len(runs)} runs in {out} (Slurm job name {job_name(out)}): "
          + ", ".join(f"{total[s]} {s}" for s in states))
    w_task = max(len(env_id) for env_id in ["task", *(env_id for env_id, _ in counts)])
    w_label = max(len(label) for label in ["algorithm", *(label for _, label in counts)])
    print(f"{'task':<{w_task}}  {'algorithm':<{w_label}}  " + "  ".join(states))
    for (env_id, label), c in counts.items():
        print(f"{env_id:<{w_task}}  {label:<{w_label}}  " + "  ".join(f"{c[s]:>{len(s)}}" for s in states))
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
    """In an array task. USR1 (the time limit is 2 minutes away): ask the training to stop, once. SIGTERM
    (scancel, preemption, the time limit): only noted, as Slurm sends it to the training too and a second
    one would abort the training without a checkpoint."""

    def __init__(self):
        self.proc, self.time_up, self.terminated = None, False, False
        signal.signal(signal.SIGUSR1, self.usr1)
        signal.signal(signal.SIGTERM, self.term)

    def usr1(self, signum, frame):
        if not self.time_up and self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        self.time_up = True

    def term(self, signum, frame):
        self.terminated = True


def run_task(runs_path, index):
    """An array task (--run-task): run `index` of a submission as the local backend would; returns the exit status:
    0 published, EXIT_STOPPED stopped with its checkpoint (requeued if the time limit was near), 1 failed."""
    with open(runs_path) as f:
        submission = json.load(f)
    run = task_run(submission, index)

    # this task's own job id: the bare SLURM_JOB_ID of one task can equal the whole array's id
    job = f"{os.environ.get('SLURM_ARRAY_JOB_ID', '-')}_{os.environ.get('SLURM_ARRAY_TASK_ID', index)}"

    def say(text):
        print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} task {index} {run.name} (job {job}): {text}", flush=True)

    if run.finished():
        say(f"already finished in {run.out_dir}; nothing to do")
        return 0
    published = run.published_args()
    if published is not None and strip_management(published) != strip_management(run.args):
        say(f"FAILED: {run.out_dir} was published with other flags; nothing was changed")
        return 1
    signals = TaskSignals()
    if signals.terminated:
        say("stopped by Slurm before it started")
        return EXIT_STOPPED
    proc = start(run, submission["checkpoint_every"])
    if proc is None and run.finished():
        say(f"finished by another sweep meanwhile in {run.out_dir}; nothing to do")
        return 0
    if proc is None:
        say(f"FAILED: its scratch folder {run.work_dir} is in use by another sweep")
        return 1
    signals.proc = proc
    if signals.time_up:  # USR1 came while it started
        proc.send_signal(signal.SIGTERM)
    say(f"{how_it_starts(run)} on {socket.gethostname()}; training log {run.work_dir}/stdout.log")
    proc.wait()
    state = finish(run)
    if state == "done":
        say(f"done; published to {run.out_dir}")
        return 0
    if state == "failed" and proc.returncode == 0:  # trained to the end, not published
        say(f"FAILED: {run.failure}")
        return 1
    if state == "failed":
        with open(os.path.join(run.work_dir, "stdout.log"), errors="replace") as f:
            print("".join(f.readlines()[-20:]), end="", flush=True)
        say(f"FAILED: training exit {proc.returncode}; its log (end above): {run.work_dir}/stdout.log")
        return 1
    step = run.checkpoint()[1]
    if signals.time_up and not signals.terminated:
        say(f"stopped at step {step} before the time limit, checkpoint kept; requeued: it resumes from there")
        requeue = subprocess.run(["scontrol", "requeue", job], capture_output=True, text=True)
        if requeue.returncode != 0:
            say(f"could not requeue ({requeue.stderr.strip()}); rerun the submit command to resume it")
    else:
        say(f"stopped at step {step}, checkpoint kept; rerun the submit command to resume it")
    return EXIT_STOPPED


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BrokenPipeError:  # `sweep.py ... --dry-run | head`: the reader has gone, nothing is lost
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)
