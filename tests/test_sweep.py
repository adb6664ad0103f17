"""The sweep runner (tools/sweep.py): finished means the whole budget; interrupts keep checkpoints;
reruns resume and extend runs to the same numbers as uninterrupted ones."""
import argparse
import contextlib
import fcntl
import glob
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from helpers import ROOT, TINY

sys.path.insert(0, os.path.join(ROOT, "tools"))
import report  # noqa: E402
import sweep  # noqa: E402

ENV = "simple_speaker_listener_v4"
LONG = ["--total-timesteps", "900", "--learning-starts", "64", "--batch-size", "32", "--buffer-size", "2000",
        "--eval-every", "150", "--eval-episodes", "1"]


def write_sweep(path, out, seeds, flags=TINY):
    path.write_text(json.dumps({"out": str(out), "algorithms": {"matd3": ["matd3.py"]}, "env_ids": [ENV],
                                "seeds": seeds, "flags": flags}))
    return str(path)


def eval_csv(run_dir):
    paths = glob.glob(os.path.join(run_dir, "runs", "*", "eval.csv"))
    assert len(paths) == 1, paths
    with open(paths[0]) as f:
        return f.read()


def processes_mentioning(text):
    """PIDs of live processes whose command line contains `text`."""
    pids = []
    for cmdline in glob.glob("/proc/[0-9]*/cmdline"):
        try:
            with open(cmdline, "rb") as f:
                if text.encode() in f.read():
                    pids.append(int(cmdline.split("/")[2]))
        except OSError:
            pass
    return pids


def test_sweep_runs_skips_finished_and_replaces_stale_folders(tmp_path, capsys):
    scratch = ["--scratch", str(tmp_path / "scratch")]
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    assert sweep.main([path, "--workers", "1", *scratch]) == 0
    seed1 = tmp_path / "out" / ENV / "matd3" / "seed1"
    assert (seed1 / "DONE").read_text().endswith("300 steps\n") and (seed1 / "mechanisms.csv").exists()
    assert not (seed1 / "seconds").exists()
    command = json.loads((seed1 / "flags.json").read_text())["command"]
    assert command[0] == "matd3.py" and "--seed" in command and "--checkpoint-buffer" in command
    assert not glob.glob(str(seed1 / "runs" / "*" / "checkpoint.pt"))  # checkpoints stay in the scratch folder
    assert glob.glob(str(tmp_path / "scratch" / ENV / "matd3" / "seed1-*" / "runs" / "*" / "checkpoint.pt"))
    done_mtime = (seed1 / "DONE").stat().st_mtime_ns
    # seed 2 has a stale folder with partial output and no DONE
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1, 2])
    seed2 = tmp_path / "out" / ENV / "matd3" / "seed2"
    (seed2 / "runs" / "stale").mkdir(parents=True)
    capsys.readouterr()
    assert sweep.main([path, "--dry-run", *scratch]) == 0
    out = capsys.readouterr().out
    assert ": 1 finished, 1 to run with 1 worker(s)" in out and "seed2: from step 0 to 300" in out, out
    assert sweep.main([path, "--workers", "2", *scratch]) == 0
    assert (seed2 / "DONE").exists() and not (seed2 / "runs" / "stale").exists()
    assert (seed1 / "DONE").stat().st_mtime_ns == done_mtime  # the finished run was skipped
    assert len(report.load_runs([str(tmp_path / "out")])[(ENV, "matd3")]) == 2
    record = tmp_path / "out" / "sweep.json"
    assert json.loads(record.read_text())["seeds"] == [1, 2]
    # a subset sweep file (seed 1 only) into the same folder must not replace the folder's record
    subset = write_sweep(tmp_path / "subset.json", tmp_path / "out", [1])
    capsys.readouterr()
    assert sweep.main([subset, "--workers", "1", *scratch]) == 0
    assert json.loads(record.read_text())["seeds"] == [1, 2]
    assert "leaves out 1 published run" in capsys.readouterr().out


def test_a_run_finished_by_another_sweep_meanwhile_is_not_started_again(tmp_path):
    """Two sweeps may share a sweep file (the run lock keeps them apart); one that planned a run before the other
    finished it must not resume it past its end."""
    scratch = str(tmp_path / "scratch")
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    planned = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), scratch)  # planned while unfinished
    assert not planned[0].finished()
    assert sweep.main([path, "--workers", "1", "--scratch", scratch]) == 0  # the other sweep finishes it
    assert sweep.start(planned[0], 100) is None and planned[0].skipped == "finished by another sweep meanwhile"
    assert planned[0].lock is None and planned[0].proc is None
    planned[0].skipped = None
    assert sweep.start(planned[0], 100) is None  # the lock was released: a second try is not "in use"
    assert planned[0].skipped == "finished by another sweep meanwhile"


@pytest.mark.parametrize("where", ["copy", "copy, file by file", "mechanisms.csv"])
def test_a_full_disk_while_publishing_loses_nothing(where, tmp_path, capsys, monkeypatch):
    """Publishing fails (ENOSPC) in the copy, in copytree's per-file form, or after it: the sweep says so in one line
    and exits 1, nothing is marked finished, the half copy is gone, and a rerun publishes the run from its scratch
    folder without training it."""
    import errno
    import shutil

    scratch = ["--scratch", str(tmp_path / "scratch")]
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    real_copytree, real_extract = shutil.copytree, sweep.extract_mechanisms
    full = OSError(errno.ENOSPC, "No space left on device")

    def full_disk(src, dst, *args, **kw):
        real_copytree(src, dst, *args, **kw)  # it lands (copytree recurses through this name), then the disk is full
        if str(dst).endswith(".publishing"):
            if where == "copy":
                raise full
            raise shutil.Error([(f"{src}/f{k}", f"{dst}/f{k}", str(full)) for k in range(3)])

    def extract_then_full(run_dir):
        real_extract(run_dir)
        raise full

    if where == "mechanisms.csv":
        monkeypatch.setattr(sweep, "extract_mechanisms", extract_then_full)
    else:
        monkeypatch.setattr(sweep.shutil, "copytree", full_disk)
    assert sweep.main([path, "--workers", "1", *scratch]) == 1
    out = capsys.readouterr().out
    failed = [line for line in out.splitlines() if "FAILED" in line]
    assert len(failed) == 1 and "FAILED (could not be published to" in failed[0], out
    assert "No space left on device" in failed[0] and "rerun" in failed[0], failed
    if where == "copy, file by file":
        assert "and 2 more file(s)" in failed[0] and "/f1" not in failed[0]  # one reason, not every file
    seed1 = tmp_path / "out" / ENV / "matd3" / "seed1"
    assert not seed1.exists() and not os.path.exists(str(seed1) + ".publishing")
    monkeypatch.setattr(sweep.shutil, "copytree", real_copytree)
    monkeypatch.setattr(sweep, "extract_mechanisms", real_extract)
    work = glob.glob(str(tmp_path / "scratch" / ENV / "matd3" / "seed1-*"))[0]
    trained = eval_csv(work)
    assert sweep.main([path, "--workers", "1", *scratch]) == 0
    assert (seed1 / "DONE").exists() and eval_csv(seed1) == trained  # published as trained, no row added


def two_seed_sweep(tmp_path):
    """A sweep file of seeds 1 and 2, its scratch folder and its planned runs."""
    scratch = str(tmp_path / "scratch")
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1, 2])
    return path, scratch, sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), scratch)


@contextlib.contextmanager
def held_by_another_sweep(run):
    """Hold run's scratch-folder lock the way another sweep training it does."""
    os.makedirs(run.work_dir, exist_ok=True)
    with open(os.path.join(run.work_dir, ".lock"), "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        yield


def test_a_run_another_sweep_trains_is_skipped(tmp_path, capsys):
    """Two sweeps may share a sweep file: a run whose scratch folder another sweep holds is skipped, the others
    train, and the last line says so; the exit status is 0 (nothing failed: a chain of sweep files goes on)."""
    path, scratch, runs = two_seed_sweep(tmp_path)
    with held_by_another_sweep(runs[0]):  # the other sweep, training seed 1
        assert sweep.main([path, "--scratch", scratch]) == 0
    out = capsys.readouterr().out
    assert f"{runs[0].name}: its scratch folder is in use by another sweep; skipped" in out, out
    assert runs[1].finished() and not runs[0].finished()
    last = out.strip().splitlines()[-1]
    assert last.startswith("sweep ended after ") and last.endswith(
        ": 1 of 2 finished, 0 failed, 1 skipped (in use by another sweep)"), last


def test_unfinished_run_is_not_done(tmp_path):
    """A run whose training exited 0 but whose eval.csv stops short of the budget is not published."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    assert sweep.main([path, "--scratch", str(tmp_path / "s")]) == 0
    run = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))[0]
    assert run.finished()
    with open(glob.glob(os.path.join(run.out_dir, "runs", "*", "eval.csv"))[0]) as f:
        lines = f.readlines()
    with open(glob.glob(os.path.join(run.out_dir, "runs", "*", "eval.csv"))[0], "w") as f:
        f.writelines(lines[:-1])  # as if it had stopped at step 150 of 300
    assert not run.finished()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_interrupted_sweep_keeps_checkpoints_and_resumes_exactly(signum, tmp_path):
    a = write_sweep(tmp_path / "a.json", tmp_path / "a", [1], LONG)
    assert sweep.main([a, "--scratch", str(tmp_path / "sa"), "--checkpoint-every", "300"]) == 0
    b = write_sweep(tmp_path / "b.json", tmp_path / "b", [1, 2], LONG)  # seed 2 waits for the one worker
    cmd = [sys.executable, os.path.join(ROOT, "tools", "sweep.py"), b, "--scratch", str(tmp_path / "sb"),
           "--checkpoint-every", "300", "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    log = []
    while time.time() < deadline:
        log = glob.glob(str(tmp_path / "sb" / ENV / "matd3" / "seed1-*" / "stdout.log"))
        if log and "step=450" in open(log[0]).read():
            break
        time.sleep(0.1)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum and "Traceback" not in err, out + err
    assert "seed1 stopped (checkpoint kept)" in out and "0 finished, 0 still stopping" in out
    # only the run that trained has a checkpoint; the one never started is not said to have one
    last = out.strip().splitlines()[-1]
    summary = ": 0 of 2 finished, 0 failed, 1 stopped (checkpoints kept), 1 not started; rerun the same command"
    assert last.startswith("sweep interrupted after ") and last.endswith(summary + " to go on"), out
    work = os.path.dirname(log[0])
    assert processes_mentioning(work) == []  # no orphaned training
    assert "stopped at step" in open(log[0]).read()  # it wrote its checkpoint on the forwarded signal
    seed1 = tmp_path / "b" / ENV / "matd3" / "seed1"
    assert not (seed1 / "DONE").exists()
    b = write_sweep(tmp_path / "b.json", tmp_path / "b", [1], LONG)  # the rerun: seed 1 only, to keep the test short
    assert sweep.main([b, "--scratch", str(tmp_path / "sb"), "--dry-run"]) == 0
    assert sweep.main([b, "--scratch", str(tmp_path / "sb"), "--checkpoint-every", "300"]) == 0
    assert "resuming" in open(log[0]).read()
    assert eval_csv(seed1) == eval_csv(tmp_path / "a" / ENV / "matd3" / "seed1")
    # DONE's seconds are the training's own, which the resumed piece counts on from its checkpoint's
    (seconds,) = re.findall(r"^done: 900 steps in ([0-9.]+)s", (seed1 / "stdout.log").read_text(), re.MULTILINE)
    assert (seed1 / "DONE").read_text() == f"{float(seconds):.0f} s, 900 steps\n"


def test_a_killed_training_resumes_from_its_last_periodic_checkpoint(tmp_path):
    """kill -9 of a training (as if the machine had gone: no checkpoint of its last step, the sweep never sees it
    end): the rerun resumes it from its last periodic checkpoint and publishes the whole run, each step once."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], LONG)
    run = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))[0]
    proc = sweep.start(run, 300)
    deadline = time.time() + 120
    while time.time() < deadline and "step=450" not in open(os.path.join(run.work_dir, "stdout.log")).read():
        time.sleep(0.1)
    proc.kill()
    proc.wait()
    run.log.close()
    run.lock.close()
    step = run.checkpoint()[1]
    assert 0 < step < 900  # 300, or 600 where the training got there before the kill
    assert sweep.main([path, "--scratch", str(tmp_path / "s"), "--checkpoint-every", "300"]) == 0
    seed1 = tmp_path / "out" / ENV / "matd3" / "seed1"
    assert "resuming" in (seed1 / "stdout.log").read_text() and (seed1 / "DONE").exists()
    steps = [line.split(",")[0] for line in eval_csv(seed1).splitlines()[1:]]
    assert steps == [str(k) for k in range(150, 901, 150)], steps


def test_a_training_that_outlives_its_sweep_keeps_its_folder_locked(tmp_path):
    """kill -9 of the sweep alone leaves its training running (a session of its own): a rerun must not start a
    second training in the same folder, so the training holds the run's lock until it exits."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], LONG)
    runs = lambda: sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))  # noqa: E731
    run = runs()[0]
    proc = sweep.start(run, 300)
    run.lock.close()  # the sweep's own handle is gone, as when it is killed
    try:
        again = runs()[0]
        assert sweep.start(again, 300) is None and again.skipped == "its scratch folder is in use by another sweep"
    finally:
        proc.kill()
        proc.wait()
        run.log.close()
    with open(os.path.join(run.work_dir, ".lock")) as lock:  # free once the training has gone
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)


def test_raised_budget_extends_finished_runs(tmp_path, capsys):
    scratch = ["--scratch", str(tmp_path / "s")]
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], TINY)  # 300 steps
    assert sweep.main([path, *scratch]) == 0
    seed1 = tmp_path / "out" / ENV / "matd3" / "seed1"
    short = eval_csv(seed1)
    longer = TINY[:1] + ["450"] + TINY[2:]
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], longer)
    capsys.readouterr()
    assert sweep.main([path, "--dry-run", *scratch]) == 0
    assert "seed1: resume from step 300 to 450" in capsys.readouterr().out
    assert sweep.main([path, *scratch]) == 0
    extended = eval_csv(seed1)
    assert extended.startswith(short) and (seed1 / "DONE").read_text().endswith("450 steps\n")
    flags = json.loads((seed1 / "flags.json").read_text())  # the published command states the budget it reached
    command = flags["command"]
    assert command[command.index("--total-timesteps") + 1] == "450"
    assert flags["budget_changes"] == [{"from_total": 300, "to_total": 450, "at_step": 300}]
    fresh = write_sweep(tmp_path / "fresh.json", tmp_path / "fresh", [1], longer)
    assert sweep.main([fresh, "--scratch", str(tmp_path / "s2")]) == 0
    assert extended == eval_csv(tmp_path / "fresh" / ENV / "matd3" / "seed1")
    # a sweep file with other flags for the same out folder never overwrites what is finished
    other = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], longer + ["--gamma", "0.9"])
    with pytest.raises(SystemExit, match="other flags"):
        sweep.main([other, *scratch])
    assert eval_csv(seed1) == extended


def test_bad_sweep_flags(tmp_path):
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    for argv, expected in ((["--workers", "0"], "--workers must be at least 1"),
                           (["--checkpoint-every", "0"], "--checkpoint-every must be at least 1"),
                           (["--threads", "0"], "--threads must be at least 1"),
                           (["--threads", "2", "--backend", "slurm"], "--threads is for the local backend")):
        with pytest.raises(SystemExit, match=expected):
            sweep.main([path, *argv])
    assert not (tmp_path / "out").exists()


def test_threads_reach_the_training_and_are_not_part_of_a_runs_identity(tmp_path, capsys):
    scratch = ["--scratch", str(tmp_path / "s")]
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    assert sweep.main([path, "--threads", "2", *scratch]) == 0
    seed1 = tmp_path / "out" / ENV / "matd3" / "seed1"
    command = json.loads((seed1 / "flags.json").read_text())["command"]
    assert command[command.index("--threads") + 1] == "2"
    capsys.readouterr()
    assert sweep.main([path, *scratch]) == 0  # one thread now: the same run, finished, not trained again
    assert "1 finished, 0 to run" in capsys.readouterr().out
    longer = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], TINY[:1] + ["450"] + TINY[2:])
    assert sweep.main([longer, "--threads", "3", *scratch]) == 0  # extended: resumed from its checkpoint
    started = [line for line in (seed1 / "stdout.log").read_text().splitlines() if line.startswith("# sweep:")]
    assert "--resume" in started[1] and [line.split("--threads ")[1].split()[0] for line in started] == ["2", "3"]


# import a script as a module (not __main__) and parse a command line with its own parse_args
PARSE_ONLY = """import importlib.util, sys
spec = importlib.util.spec_from_file_location("script_under_test", sys.argv[1])
module = importlib.util.module_from_spec(spec)
sys.modules["script_under_test"] = module
spec.loader.exec_module(module)
module.parse_args(sys.argv[2:])
"""


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(ROOT, "sweeps", "*.json"))), ids=os.path.basename)
def test_committed_sweep_files_are_valid(path, tmp_path):
    """Every sweep file in sweeps/ names existing scripts and flags the scripts accept (a dry run parses them)."""
    sweep_def = json.load(open(path))
    assert sweep_def["out"].startswith("results/")
    done = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "sweep.py"), path, "--dry-run",
                           "--out", str(tmp_path / "out"), "--scratch", str(tmp_path / "scratch")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    n = len(sweep_def["algorithms"]) * len(sweep_def["env_ids"]) * len(sweep_def["seeds"])
    assert done.stdout.startswith(f"{n} runs in ")
    for cmd in sweep_def["algorithms"].values():  # the flags themselves: each script's parser takes them
        script = os.path.join(ROOT, cmd[0])
        check = subprocess.run([sys.executable, "-c", PARSE_ONLY, script, *cmd[1:], *sweep_def["flags"]],
                               capture_output=True, text=True, timeout=120)
        assert check.returncode == 0, (cmd, check.stderr)



class FakeTraining:
    """A training as the sweep sees it: runs until a first SIGTERM, then writes its checkpoint for `stop_s` seconds
    and exits 75; a second SIGTERM aborts it at once (also exit 75, without a checkpoint), as the scripts do."""

    def __init__(self, stop_s):
        self.returncode, self.sigterms, self.stop_s, self.stops_at = None, 0, stop_s, None

    def poll(self):
        if self.returncode is None and self.stops_at is not None and time.time() >= self.stops_at:
            self.returncode = sweep.EXIT_STOPPED
        return self.returncode

    def send_signal(self, signum):
        assert signum == signal.SIGTERM
        self.sigterms += 1
        if self.sigterms == 1:
            self.stops_at = time.time() + self.stop_s
        elif self.returncode is None:
            self.returncode = sweep.EXIT_STOPPED


@pytest.mark.parametrize("ctrl_c", [1, 2])
def test_ctrl_c_asks_each_training_once_and_a_second_aborts_them(ctrl_c, tmp_path, monkeypatch, capsys):
    """Ctrl-C: each running training gets one SIGTERM (it writes its checkpoint and stops), the queued run is not
    started, and the sweep exits 130; a second Ctrl-C while they write their checkpoints sends each the second
    SIGTERM that aborts it. The trainings are fakes: nothing trains."""
    import threading

    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1, 2, 3])
    runs = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))
    started = []

    def start(run, checkpoint_every):
        run.proc, run.started = FakeTraining(stop_s=1.0), time.time()
        started.append(run)
        return run.proc

    monkeypatch.setattr(sweep, "start", start)
    monkeypatch.setattr(sweep, "finish", lambda run: "stopped")
    for k in range(ctrl_c):  # at 0.3 s, and at 0.6 s while the trainings still write their checkpoints
        threading.Timer(0.3 * (k + 1), lambda: os.kill(os.getpid(), signal.SIGINT)).start()
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        status = sweep.run_all(runs, list(runs), argparse.Namespace(workers=2, checkpoint_every=100))
    finally:  # run_all's handlers stay installed otherwise (main puts the old ones back)
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    assert status == 128 + signal.SIGINT and started == runs[:2]
    assert [r.proc.sigterms for r in started] == [ctrl_c, ctrl_c]
    out = capsys.readouterr().out
    assert ("aborting the running trainings" in out) == (ctrl_c == 2), out
    assert out.strip().endswith(": 0 of 3 finished, 0 failed, 2 stopped (checkpoints kept), 1 not started; rerun the "
                                "same command to go on"), out


def test_slurm_dry_run_lists_the_runs_and_the_batch_script(tmp_path, capsys, monkeypatch):
    """The Slurm backend's dry run lists each run to submit and the batch script its flags make, and submits and
    writes nothing (sbatch and squeue are stood in for: no Slurm is needed)."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1, 2])
    monkeypatch.setattr(sweep.shutil, "which", lambda name: f"/usr/bin/{name}")
    monkeypatch.setattr(sweep, "slurm_queue", lambda out: {})
    assert sweep.main([path, "--scratch", str(tmp_path / "s"), "--backend", "slurm", "--dry-run", "--max-concurrent",
                       "1", "--time-limit", "30", "--mem-per-run", "1.5", "--cpus-per-run", "2"]) == 0
    out = capsys.readouterr().out
    assert "2 runs in" in out and ": 0 finished, 0 running and 0 queued on Slurm, 2 to submit" in out, out
    assert f"{ENV}/matd3/seed2: from step 0 to 300 (scratch {tmp_path / 's'}" in out, out
    for line in ("--array=0-1%1", "--time=30", "--mem=1536M", "--cpus-per-task=2", "--requeue", "--signal=B:USR1@120",
                 f"--job-name={sweep.job_name(str(tmp_path / 'out'))}"):
        assert f"#SBATCH {line}\n" in out, (line, out)
    task = r"\nexec \S+ \S+/tools/sweep\.py --run-task '?\S+/runs\.json'? \"\$SLURM_ARRAY_TASK_ID\"\n"
    assert re.search(task, out), out
    assert not (tmp_path / "out").exists()


def test_a_slurm_task_runs_its_run_as_the_local_backend_does(tmp_path, capsys, monkeypatch):
    """Without Slurm (sbatch, squeue and sinfo stood in for): a submission writes job.sh and runs.json, and its array
    task 0, run as job.sh runs it (`--run-task`), trains and publishes its run; a task started again leaves it."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    calls = []
    monkeypatch.setattr(sweep.shutil, "which", lambda name: f"/usr/bin/{name}")
    monkeypatch.setattr(sweep, "slurm", lambda *cmd: calls.append(cmd) or ("123\n" if cmd[0] == "sbatch" else ""))
    assert sweep.main([path, "--scratch", str(tmp_path / "s"), "--backend", "slurm"]) == 0
    assert "submitted job 123 (sweep-out-" in capsys.readouterr().out
    (job,) = glob.glob(str(tmp_path / "out" / ".slurm" / "*" / "job.sh"))
    runs_json = os.path.join(os.path.dirname(job), "runs.json")
    assert calls[-1] == ("sbatch", "--parsable", job) and json.load(open(runs_json))["job_id"] == "123"
    task = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "sweep.py"), "--run-task", runs_json, "0"],
                          capture_output=True, text=True, timeout=300)
    assert task.returncode == 0 and "from step 0 to 300 on " in task.stdout, task.stdout + task.stderr
    seed1 = tmp_path / "out" / ENV / "matd3" / "seed1"
    assert f"done; published to {seed1}" in task.stdout and (seed1 / "DONE").read_text().endswith("300 steps\n")
    assert sweep.run_task(runs_json, 0) == 0 and "already finished" in capsys.readouterr().out


def test_slurm_bad_input(tmp_path):
    """Each bad Slurm flag, and no sbatch on PATH, is a one-line error before anything is submitted or written."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    scratch = ["--scratch", str(tmp_path / "s")]
    no_slurm = {**os.environ, "PATH": str(tmp_path)}  # no sbatch on PATH
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "sweep.py"), path, "--backend", "slurm",
                           *scratch], capture_output=True, text=True, timeout=120, env=no_slurm)
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1, proc.stderr
    assert "sbatch" in proc.stderr and "not on PATH" in proc.stderr and "slurm_local.sh up" in proc.stderr
    for argv, expected in ((["--time-limit", "2"], "--time-limit .* at least 5"),
                           (["--max-concurrent", "0"], "--max-concurrent must be at least 1"),
                           (["--cpus-per-run", "0"], "--cpus-per-run"), (["--mem-per-run", "0"], "--mem-per-run")):
        with pytest.raises(SystemExit, match=expected):
            sweep.main([path, "--backend", "slurm", *scratch, *argv])
    with pytest.raises(SystemExit, match="are for --backend slurm"):
        sweep.main([path, "--partition", "debug", *scratch])
    assert not (tmp_path / "out").exists()  # nothing was submitted or written
