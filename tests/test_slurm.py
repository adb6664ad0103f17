"""tools/sweep.py --backend slurm against a real one-node Slurm (tools/slurm_local.sh): the same run folders as
the local backend; a cancelled task resumes from its checkpoint when resubmitted, one warned of its time limit
requeues itself; --status. Opt-in, as they start Slurm daemons as root and write /etc/slurm/slurm.conf: they run
with MATD3_AHD_SLURM_TESTS=1 where Slurm is installed (`sudo tools/slurm_local.sh install`; .ci/run does both)
and are skipped otherwise. The Slurm flags' checks and the batch script are tested without Slurm in
tests/test_sweep.py."""
import contextlib
import fcntl
import glob
import json
import os
import shutil
import subprocess
import sys
import time

import pytest
from helpers import ROOT, TINY

sys.path.insert(0, os.path.join(ROOT, "tools"))
import sweep  # noqa: E402

OPT_IN = "set MATD3_AHD_SLURM_TESTS=1 to run them against a one-node Slurm (root; `sudo tools/slurm_local.sh install`)"
pytestmark = pytest.mark.skipif(os.environ.get("MATD3_AHD_SLURM_TESTS") != "1", reason=OPT_IN)
ENV = "simple_speaker_listener_v4"
SLURM_LOCAL = os.path.join(ROOT, "tools", "slurm_local.sh")
# long enough that a fast machine is still training when the test signals it at step 300: 900 steps took
# 2.5 s on an AVX2-only EPYC and finished between the test's poll and its scancel
LONG = ["--total-timesteps", "3000", "--learning-starts", "64", "--batch-size", "32", "--buffer-size", "2000",
        "--eval-every", "150", "--eval-episodes", "1"]
TOO_FAST = "its training finished before the signal reached it: raise LONG's --total-timesteps for this machine"
USERS = "/tmp/matd3_ahd-slurm-tests.json"  # the pytest-xdist workers that use the Slurm of slurm_local.sh now


def write_sweep(path, out, algorithms, seeds, flags):
    path.write_text(json.dumps({"out": str(out), "algorithms": algorithms, "env_ids": [ENV], "seeds": seeds,
                                "flags": flags}))
    return str(path)


def sweep_cli(*args, env=None):
    """tools/sweep.py in a subprocess, as a user runs it."""
    return subprocess.run([sys.executable, os.path.join(ROOT, "tools", "sweep.py"), *args], capture_output=True,
                          text=True, timeout=300, env=env)


def submit(path, scratch, *more):
    proc = sweep_cli(path, "--backend", "slurm", "--scratch", scratch, *more)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stdout + proc.stderr
    return proc.stdout


def status(path, scratch):
    proc = sweep_cli(path, "--backend", "slurm", "--scratch", scratch, "--status")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


def queue(out):
    """[[array job id, task index, state]] of the sweep's tasks that squeue lists."""
    jobs = subprocess.run(["squeue", "-h", "-r", "--name", sweep.job_name(str(out)), "-o", "%F %K %T"],
                          capture_output=True, text=True, check=True).stdout.split("\n")
    return [line.split() for line in jobs if line]


def wait_until(condition, what, timeout=150):
    deadline = time.time() + timeout
    while not condition():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.3)


def training_log(scratch, seed):
    logs = glob.glob(os.path.join(scratch, ENV, "*", f"seed{seed}-*", "stdout.log"))
    return open(logs[0]).read() if logs else ""


def table(report):
    """--status's table: {(task, algorithm): [finished, running, queued, failed, not submitted]}."""
    rows = [line.split() for line in report.splitlines() if line.startswith(ENV)]
    return {(row[0], row[1]): [int(x) for x in row[2:]] for row in rows}


def published(out, label, seed):
    """What a published run folder holds that must not depend on the backend."""
    run = os.path.join(out, ENV, label, f"seed{seed}")
    (evals,) = glob.glob(os.path.join(run, "runs", "*", "eval.csv"))
    with open(os.path.join(run, "flags.json")) as f:
        command = json.load(f)["command"]
    with open(os.path.join(run, "DONE")) as f:
        steps = f.read().split(",")[1]  # "12 s, 300 steps": the seconds differ
    return {"eval.csv": open(evals).read(), "mechanisms.csv": open(os.path.join(run, "mechanisms.csv")).read(),
            "command": command, "DONE": steps}


@contextlib.contextmanager
def users():
    """The list of pytest processes using the test Slurm, under a lock (dead ones dropped)."""
    with open(USERS + ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            with open(USERS) as f:
                state = json.load(f)
        except (OSError, ValueError):
            state = {"pids": []}
        state["pids"] = [p for p in state["pids"] if os.path.exists(f"/proc/{p}")]
        yield state
        with open(USERS, "w") as f:
            json.dump(state, f)


@pytest.fixture(scope="module")
def slurm_cluster():
    """A one-node Slurm from tools/slurm_local.sh for this module's tests, brought down after the last user."""
    with users() as state:
        conf = "/etc/slurm/slurm.conf"
        ours = os.path.exists(conf) and "tools/slurm_local.sh" in open(conf).read()
        answers = shutil.which("sinfo") and subprocess.run(["sinfo", "-h"], capture_output=True).returncode == 0
        if answers and not ours:
            pytest.skip("a Slurm that tools/slurm_local.sh did not start answers here: not testing against it")
        missing = [cmd for cmd in ("slurmctld", "slurmd", "sbatch", "munged") if shutil.which(cmd) is None]
        if missing:  # `up` would install them: that is for .ci/run or the user to do, not for a test
            pytest.fail(f"MATD3_AHD_SLURM_TESTS=1, but Slurm is not installed here (no {', '.join(missing)}): run "
                        "`sudo tools/slurm_local.sh install` first")
        up = subprocess.run([SLURM_LOCAL, "up"], capture_output=True, text=True, timeout=600)
        assert up.returncode == 0, up.stdout + up.stderr
        state["pids"].append(os.getpid())
    yield
    with users() as state:
        state["pids"] = [p for p in state["pids"] if p != os.getpid()]
        if not state["pids"]:
            down = subprocess.run([SLURM_LOCAL, "down"], capture_output=True, text=True, timeout=120)
            assert down.returncode == 0, down.stdout + down.stderr


def test_slurm_sweep_publishes_what_the_local_backend_does(tmp_path, slurm_cluster):
    algorithms = {"matd3": ["matd3.py"], "matd3_ahd": ["matd3_ahd.py"]}
    path = write_sweep(tmp_path / "slurm.json", tmp_path / "slurm", algorithms, [1, 2], TINY)
    scratch = str(tmp_path / "s-slurm")
    # an unknown partition: one line, nothing submitted
    proc = sweep_cli(path, "--backend", "slurm", "--scratch", scratch, "--partition", "no_such_partition")
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1 and "unknown partition" in proc.stderr, proc.stderr
    assert not (tmp_path / "slurm" / ".slurm").exists()

    out = submit(path, scratch, "--max-concurrent", "2")
    assert "0 finished, 0 running and 0 queued on Slurm, 4 to submit" in out and "submitted job" in out, out
    local = write_sweep(tmp_path / "local.json", tmp_path / "local", algorithms, [1, 2], TINY)
    assert sweep.main([local, "--workers", "2", "--scratch", str(tmp_path / "s-local")]) == 0  # meanwhile
    wait_until(lambda: not queue(tmp_path / "slurm"), "the job array to end")

    for label in algorithms:
        for seed in (1, 2):
            assert published(tmp_path / "slurm", label, seed) == published(tmp_path / "local", label, seed)
    report = status(path, scratch)
    assert "4 runs in" in report and "4 finished, 0 running, 0 queued, 0 failed, 0 not submitted" in report, report
    assert table(report) == {(ENV, "matd3"): [2, 0, 0, 0, 0], (ENV, "matd3_ahd"): [2, 0, 0, 0, 0]}, report
    # finished runs are never resubmitted or overwritten, by a resubmission or by a task started again
    done = {p: os.stat(p).st_mtime_ns for p in glob.glob(str(tmp_path / "slurm" / ENV / "*" / "*" / "DONE"))}
    assert "4 finished, 0 running and 0 queued on Slurm, 0 to submit" in submit(path, scratch)
    (runs_json,) = glob.glob(str(tmp_path / "slurm" / ".slurm" / "*" / "runs.json"))
    assert sweep.run_task(runs_json, 0) == 0
    assert done == {p: os.stat(p).st_mtime_ns for p in done} and len(done) == 4


def test_cancelled_task_resumes_and_warned_task_requeues_itself(tmp_path, slurm_cluster):
    """Task 0 is cancelled mid-run (scancel) and resubmitted; task 1 gets the time limit's warning (USR1) and
    requeues itself. Both resume from their checkpoints to the eval.csv of uninterrupted runs."""
    out, scratch = tmp_path / "slurm", str(tmp_path / "s-slurm")
    path = write_sweep(tmp_path / "slurm.json", out, {"matd3": ["matd3.py"]}, [1, 2], LONG)
    submit(path, scratch, "--checkpoint-every", "150")
    wait_until(lambda: "step=300" in training_log(scratch, 1) and "step=300" in training_log(scratch, 2),
               "both trainings to pass step 300")
    ((array, _, _), _) = queue(out)
    subprocess.run(["scancel", f"{array}_0"], check=True)
    subprocess.run(["scancel", "--batch", "--signal=USR1", f"{array}_1"], check=True)
    local = write_sweep(tmp_path / "local.json", tmp_path / "local", {"matd3": ["matd3.py"]}, [1, 2], LONG)
    assert sweep.main([local, "--workers", "2", "--scratch", str(tmp_path / "s-local"),
                       "--checkpoint-every", "150"]) == 0  # meanwhile
    (first,) = glob.glob(str(out / ".slurm" / "*" / "logs"))
    task0 = os.path.join(first, "0.log")
    wait_until(lambda: "rerun the submit command" in open(task0).read() or "done; published" in open(task0).read(),
               "task 0 to stop")
    assert "rerun the submit command" in open(task0).read(), f"task 0: {TOO_FAST}"
    wait_until(lambda: [i for _, i, _ in queue(out)] in ([], ["1"]), "task 0 to leave the queue")

    report = status(path, scratch)
    assert "1 failed" in report and f"failed: {ENV}/matd3/seed1 (job {array}_0): " in report, report
    assert "stopped at step" in report and f"log {first}/0.log" in report, report
    resubmitted = submit(path, scratch, "--checkpoint-every", "150")
    assert "1 to submit" in resubmitted and "1 run as array task 0" in resubmitted, resubmitted  # not task 1
    wait_until(lambda: not queue(out), "both runs to end")

    first, again = sorted(glob.glob(str(out / ".slurm" / "*" / "logs")))  # the submission, then the resubmission
    assert "requeued: it resumes from there" in open(f"{first}/1.log").read(), f"task 1: {TOO_FAST}"
    for seed, log in ((1, f"{again}/0.log"), (2, f"{first}/1.log")):
        assert "resume from step" in open(log).read() and "resuming" in training_log(scratch, seed)
        assert published(out, "matd3", seed) == published(tmp_path / "local", "matd3", seed)
    assert "2 finished, 0 running, 0 queued, 0 failed" in status(path, scratch)
