"""The sweep runner (tools/sweep.py): finished means the whole budget; interrupts keep checkpoints;
reruns resume and extend runs to the same numbers as uninterrupted ones."""
import argparse
import contextlib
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
    assert "1 finished, 0 running, 1 to run" in out and "seed2: from step 0 to 300" in out
    assert "ETA unknown" not in out  # measured from the finished run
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


def test_a_lock_held_for_an_instant_does_not_skip_the_run(tmp_path):
    """Another sweep's held_elsewhere() probe takes a run's lock for an instant: start() tries again."""
    import fcntl
    import threading

    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    run = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "scratch"))[0]
    os.makedirs(run.work_dir)
    held = open(os.path.join(run.work_dir, ".lock"), "w")
    fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
    threading.Timer(0.1, held.close).start()  # the probe lets go after 0.1 s
    proc = sweep.start(run, 100)
    assert proc is not None and run.skipped is None
    assert proc.wait(timeout=120) == 0
    run.lock.close()
    run.log.close()


def two_seed_sweep(tmp_path):
    """A sweep file of seeds 1 and 2, its scratch folder and its planned runs."""
    scratch = str(tmp_path / "scratch")
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1, 2])
    return path, scratch, sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), scratch)


@contextlib.contextmanager
def held_by_another_sweep(run):
    """Hold run's scratch-folder lock the way another sweep training it does."""
    import fcntl

    os.makedirs(run.work_dir, exist_ok=True)
    with open(os.path.join(run.work_dir, ".lock"), "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        yield


def test_progress_counts_runs_that_another_sweep_is_training(tmp_path, capsys):
    """A second sweep on the same file sees the run the first one holds as running elsewhere, and its ETA counts
    that sweep's worker beside its own."""
    path, scratch, runs = two_seed_sweep(tmp_path)
    with held_by_another_sweep(runs[0]):  # the other sweep, training seed 1
        assert sweep.held_elsewhere(runs[0]) and not sweep.held_elsewhere(runs[1])
        text, left, workers = sweep.left_text(runs, 1)
        assert text == "2 left, 1 of them running in another sweep" and workers == 2
        assert [steps for _, steps in left] == [300, 300]
        assert sweep.main([path, "--dry-run", "--scratch", scratch]) == 0
        assert "2 to run, 1 of them running in another sweep" in capsys.readouterr().out
    assert not sweep.held_elsewhere(runs[0])  # released


def test_progress_does_not_count_a_run_another_sweep_finished(tmp_path):
    """A run the other sweep finished since this one planned is neither left nor in the ETA."""
    path, scratch, runs = two_seed_sweep(tmp_path)
    runs[0].finished = lambda: True
    text, left, workers = sweep.left_text(runs, 1)
    assert text == "1 left" and [r for r, _ in left] == runs[1:] and workers == 1


def test_last_line_counts_the_runs_left_to_another_sweep(tmp_path, capsys):
    """A sweep that trained its share while another sweep still trains a run says so in its last line (and exits 0,
    so a chain of sweep files goes on); it does not call the file finished."""
    path, scratch, runs = two_seed_sweep(tmp_path)
    with held_by_another_sweep(runs[0]):  # the other sweep, training seed 1
        capsys.readouterr()
        assert sweep.main([path, "--scratch", scratch]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert runs[1].finished() and not runs[0].finished()
    assert last.startswith("sweep done with its share in ") and last.endswith(
        "0 failed; 1 unfinished (1 of them training in another sweep)"), last


def test_eta_counts_what_a_running_run_has_done(tmp_path):
    """A running run's remaining steps start from its latest evaluation, not from where it was started."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], LONG)  # 900 steps
    run = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))[0]
    run.start_step = 300
    assert sweep.progress(run) == 300  # nothing evaluated since the start
    os.makedirs(os.path.join(run.work_dir, "runs", "r"))
    with open(os.path.join(run.work_dir, "runs", "r", "eval.csv"), "w") as f:
        f.write("global_step,team_return\n450,-20.0\n600,-18.0\n")
    assert sweep.progress(run) == 600
    assert sweep.eta_text([(run, run.total - sweep.progress(run))], {(ENV, "matd3"): 1.0}, 1) == "ETA 5 min"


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
    assert "seed1 stopped (checkpoint kept)" in out and "ETA" not in out.split("stopping")[1]  # no ETA of a stop
    # only the run that trained has a checkpoint; the one never started is not said to have one
    assert "interrupted after" in out and "0 done, 1 stopped (checkpoints kept), 1 left for a later sweep" in out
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
    # each session's piece of the run says how long it took and on what machine; DONE is their sum
    segments = (seed1 / "seconds").read_text().splitlines()
    assert [line.split(" s on ", 1)[1] for line in segments] == [f"{sweep.machine()}, 1 thread"] * 2
    total = sum(float(line.split()[0]) for line in segments)
    assert abs(float((seed1 / "DONE").read_text().split()[0]) - total) <= 1


def test_a_killed_training_counts_in_done_up_to_its_last_checkpoint(tmp_path):
    """kill -9 of the sweep and its training: the rerun resumes from the last periodic checkpoint, and the seconds
    that produced the steps up to it are in `seconds` and DONE (before, that training wrote no line)."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], LONG)
    run = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))[0]
    proc = sweep.start(run, 300)
    deadline = time.time() + 120
    while time.time() < deadline and "step=450" not in open(os.path.join(run.work_dir, "stdout.log")).read():
        time.sleep(0.1)
    proc.kill()  # no checkpoint on SIGKILL, and finish() never runs: as if the machine had gone
    proc.wait()
    killed_at = time.time()
    run.log.close()
    run.lock.close()
    ckpt, step = run.checkpoint()
    assert 0 < step < 900  # 300, or 600 where the training got there before the kill
    kept_until = os.path.getmtime(ckpt)  # the resumed training writes its checkpoints to the same path
    assert sweep.main([path, "--scratch", str(tmp_path / "s"), "--checkpoint-every", "300"]) == 0
    seed1 = tmp_path / "out" / ENV / "matd3" / "seed1"
    lines = (seed1 / "seconds").read_text().splitlines()
    assert len(lines) == 2 and lines[0].endswith(f" s to its last checkpoint (failed or killed) on {sweep.machine()}, "
                                                 "1 thread"), lines
    killed = float(lines[0].split()[0])
    assert 0 < killed < killed_at - run.started and abs(killed - (kept_until - run.started)) < 0.1
    assert sweep.segment_threads(str(seed1)) == [1, 1]
    total = sum(float(line.split()[0]) for line in lines)
    assert abs(float((seed1 / "DONE").read_text().split()[0]) - total) <= 1
    assert not (seed1 / sweep.TRAINING_MARKER).exists()


def test_an_aborted_training_counts_up_to_its_last_checkpoint(tmp_path):
    """A second SIGTERM aborts a training without a checkpoint, and it too exits 75: its seconds after its last
    periodic checkpoint trained steps that are lost, so `seconds` counts it up to that checkpoint only."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    run = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))[0]
    ckpt = os.path.join(run.work_dir, "runs", "r", "checkpoint.pt")
    os.makedirs(os.path.dirname(ckpt))
    open(ckpt, "w").close()
    now = time.time()
    run.started, run.threads = now - 100, 1
    os.utime(ckpt, (now - 60, now - 60))  # its last checkpoint 40 s after its start, 60 s before its exit
    sweep.mark_training(run.work_dir, run.started, 1)
    run.proc, run.log, run.lock = argparse.Namespace(returncode=sweep.EXIT_STOPPED), open(os.devnull, "w"), open(os.devnull)
    assert sweep.finish(run) == "stopped"
    assert [round(s) for s, _ in sweep.segments(run.work_dir)] == [40]
    assert not os.path.exists(os.path.join(run.work_dir, sweep.TRAINING_MARKER))  # counted: not again at the next start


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
        assert sweep.held_elsewhere(again) and sweep.start(again, 300) is None
        assert again.skipped == "its scratch folder is in use by another sweep"
    finally:
        proc.kill()
        proc.wait()
        run.log.close()
    assert not sweep.held_elsewhere(runs()[0])  # free once the training has gone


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
    capsys.readouterr()
    assert sweep.main([fresh, "--scratch", str(tmp_path / "s2"), "--dry-run"]) == 0
    assert "ETA unknown" not in capsys.readouterr().out  # a new out folder borrows the speed of its sibling's runs
    assert sweep.main([fresh, "--scratch", str(tmp_path / "s2")]) == 0
    assert extended == eval_csv(tmp_path / "fresh" / ENV / "matd3" / "seed1")
    # a sweep file with other flags for the same out folder never overwrites what is finished
    other = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], longer + ["--gamma", "0.9"])
    with pytest.raises(SystemExit, match="other flags"):
        sweep.main([other, *scratch])
    assert eval_csv(seed1) == extended


def test_bad_sweep_flags(tmp_path):
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    for argv, expected in ((["--workers", "0"], "--workers"), (["--checkpoint-every", "0"], "--checkpoint-every"),
                           (["--stop-after", "0"], "--stop-after"), (["--stop-after", "nan"], "--stop-after"),
                           (["--stop-after", "5", "--backend", "slurm"], "--stop-after"), (["--fill"], "--fill"),
                           (["--threads", "0"], "--threads"), (["--threads", "2", "--backend", "slurm"], "--threads")):
        with pytest.raises(SystemExit, match=expected):
            sweep.main([path, *argv])


def test_threads_reach_the_training_and_are_not_part_of_a_runs_identity(tmp_path, capsys):
    scratch = ["--scratch", str(tmp_path / "s")]
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    assert sweep.main([path, "--threads", "2", *scratch]) == 0
    seed1 = tmp_path / "out" / ENV / "matd3" / "seed1"
    command = json.loads((seed1 / "flags.json").read_text())["command"]
    assert command[command.index("--threads") + 1] == "2"
    assert (seed1 / "seconds").read_text().rstrip().endswith(", 2 threads")
    assert sweep.segment_threads(str(seed1)) == [2]
    capsys.readouterr()
    assert sweep.main([path, *scratch]) == 0  # one thread now: the same run, finished, not trained again
    assert "1 finished, 0 running, 0 to run" in capsys.readouterr().out
    longer = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], TINY[:1] + ["450"] + TINY[2:])
    assert sweep.main([longer, "--threads", "3", *scratch]) == 0  # extended: resumed from its checkpoint
    started = [line for line in (seed1 / "stdout.log").read_text().splitlines() if line.startswith("# sweep:")]
    assert "--resume" in started[1] and [line.split("--threads ")[1].split()[0] for line in started] == ["2", "3"]
    assert sweep.segment_threads(str(seed1)) == [2, 3]


def fake_published(folder, label, seconds, lines):
    """A finished 300-step run of `label` in folder, DONE after `seconds`, with these lines in its `seconds` file
    (None: no such file, as before the file named the threads)."""
    run_dir = folder / ENV / label / "seed1"
    (run_dir / "runs" / "r").mkdir(parents=True)
    (run_dir / "runs" / "r" / "eval.csv").write_text("global_step,team_return\n300,-1.0\n")
    (run_dir / "DONE").write_text(f"{seconds} s, 300 steps\n")
    if lines is not None:
        (run_dir / "seconds").write_text("".join(f"{line}\n" for line in lines))


def test_speeds_are_the_upper_quartile_of_the_runs_with_the_same_threads_first(tmp_path):
    """A pair's speed is the upper quartile of its finished runs', in out and its sibling folders, of those that
    trained with the sweep's thread count throughout; else of its runs with other or mixed thread counts."""
    one, two = "100.0 s on a CPU, 2 cores, 1 thread", "60.0 s on a CPU, 2 cores, 2 threads"
    fake_published(tmp_path / "stage1", "a", 100, ["100.0"])  # a line without threads: one thread
    fake_published(tmp_path / "stage1", "b", 100, None)  # no seconds file: one thread
    fake_published(tmp_path / "stage2", "a", 60, [two])
    fake_published(tmp_path / "stage2", "b", 50, [two])
    fake_published(tmp_path / "stage1", "c", 100, [one])
    fake_published(tmp_path / "stage2", "c", 160, [one, two])  # mixed: counts for no thread count of its own
    # (with 2 threads, c has no run of its own count: the upper quartile of 3.0 and 1.875 of any count)
    fake_published(tmp_path / "stage1", "d", 100, [one])
    fake_published(tmp_path / "stage2", "d", 150, [one])  # 2.0 and 3.0: their upper quartile, not out's first
    out = str(tmp_path / "stage2")
    assert sweep.known_rates(out, 1) == {(ENV, "a"): 3.0, (ENV, "b"): 3.0, (ENV, "c"): 3.0, (ENV, "d"): 2.75}
    assert sweep.known_rates(out, 2) == {(ENV, "a"): 5.0, (ENV, "b"): 6.0, (ENV, "c"): 2.71875, (ENV, "d"): 2.75}
    assert sweep.upper_quartile([4.0, 1.0, 2.0, 3.0, 5.0]) == 4.0 and sweep.upper_quartile([7.0]) == 7.0
    assert sweep.segment_threads(str(tmp_path / "stage2" / ENV / "c" / "seed1")) == [1, 2]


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



def test_stop_after_starts_only_the_runs_that_fit(tmp_path, capsys, monkeypatch):
    """--stop-after: a run the measured speed says cannot finish in the time left is not started (a machine whose
    scratch folder dies with its time limit would lose it), and the sweep says so; with time enough it runs."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1, 2])
    scratch = ["--scratch", str(tmp_path / "s")]
    monkeypatch.setattr(sweep, "known_rates", lambda out, threads=1: {(ENV, "matd3"): 1.0})  # 300 s for a 300-step run
    assert sweep.main([path, *scratch, "--dry-run", "--stop-after", "1"]) == 0
    out = capsys.readouterr().out  # the dry run tells each run's predicted time, and that it cannot fit
    assert out.count("seed1: from step 0 to 300, about 5.0 min, left for a later sweep by --stop-after (") == 1, out
    assert sweep.main([path, *scratch, "--stop-after", "1"]) == 0
    out = capsys.readouterr().out
    assert "2 runs left for a later sweep: 1.0 min left of --stop-after, the shortest needs about 5.5 min with the " \
           "margin" in out, out
    last = out.strip().splitlines()[-1]
    assert last.startswith("sweep stopped by --stop-after 1 after ") and last.endswith(
        ": 0 done, 0 failed, 2 left for a later sweep; rerun to go on"), last
    assert not glob.glob(str(tmp_path / "s" / "*" / "*" / "*" / "runs"))  # nothing was started
    monkeypatch.undo()
    first = write_sweep(tmp_path / "first.json", tmp_path / "first", [1])
    assert sweep.main([first, "--scratch", str(tmp_path / "s1")]) == 0  # a real measured speed, borrowed by "out"
    capsys.readouterr()
    assert sweep.main([path, *scratch, "--stop-after", "60"]) == 0
    assert "sweep finished in" in capsys.readouterr().out
    assert all(r.finished() for r in sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s")))


def test_stop_after_margin_and_units(tmp_path):
    """900 steps at 1 step/s: 900 s, which fits in 991 s with the 10% margin and not in 989 s; a run of unknown speed
    fits while any time is left; a checkpoint's step counts as done."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], LONG)  # 900 steps
    run = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))[0]
    rates = {(ENV, "matd3"): 1.0}
    assert sweep.predicted_seconds(run, rates) == 900
    assert sweep.fits(run, rates, 991) and not sweep.fits(run, rates, 989)
    assert sweep.fits(run, {}, 1) and not sweep.fits(run, {}, 0)
    run.start_step = 600
    assert sweep.predicted_seconds(run, rates) == 300
    assert sweep.predicted_seconds(run, {("other", "x"): 2.0, ("other", "y"): 3.0}) == 150  # the slowest of others
    slow_elsewhere = {(ENV, "x"): 3.0, (ENV, "y"): 2.0, ("other", "z"): 0.5}
    assert sweep.predicted_seconds(run, slow_elsewhere) == 150  # the slowest on its own env id first


def test_a_pair_never_measured_borrows_the_closest_label_of_its_script(tmp_path):
    """A variant of a script (its flags and one more) is predicted at its base label's speed on the same env id,
    not at the slowest there; with no label of its script measured, at the slowest; a label of another script does
    not lend its speed."""
    path = tmp_path / "sweep.json"
    algorithms = {"other": ["matd3.py"], "far": ["matd3_ahd.py", "--no-aep", "--no-ddu"],
                  "longer": ["matd3_ahd.py", "--hsp-size-exponent", "1", "--no-aep"],
                  "base": ["matd3_ahd.py"], "variant": ["matd3_ahd.py", "--hsp-size-exponent", "1"],
                  "swapped": ["matd3_ahd.py", "--a", "1", "--b", "2"], "swapped2": ["matd3_ahd.py", "--a", "2", "--b", "1"]}
    path.write_text(json.dumps({"out": str(tmp_path / "out"), "algorithms": algorithms, "env_ids": [ENV],
                                "seeds": [1], "flags": LONG}))  # 900 steps
    runs = {r.label: r for r in sweep.plan(sweep.load_sweep(str(path)), str(tmp_path / "out"), str(tmp_path / "s"))}
    # variant: base and longer differ by one flag (a tie: the label with fewer flags first), far by three (its
    # --hsp-size-exponent 1 and far's two), and so do swapped and swapped2, which have more flags than far
    assert runs["variant"].kin == ["base", "longer", "far", "swapped", "swapped2"] and runs["other"].kin == []
    assert runs["swapped"].kin[0] == "base"  # values count with their flags: --a 2 --b 1 is not the same
    rates = {(ENV, "base"): 3.0, (ENV, "far"): 2.0, (ENV, "other"): 1.0, ("other env", "base"): 9.0}
    assert sweep.predicted_seconds(runs["variant"], rates) == 300
    del rates[(ENV, "base")]
    assert sweep.predicted_seconds(runs["variant"], rates) == 450  # the next closest of its script
    assert sweep.predicted_seconds(runs["other"], {(ENV, "base"): 3.0, (ENV, "far"): 2.0}) == 450  # the slowest


def eight_runs(tmp_path):
    """Two env ids x two labels x seeds 1-2 of 900 steps each, in the sweep's seed order, and speeds that give
    them 300 s (short/a), 450 s (short/b), 600 s (long/b) and 900 s (long/a)."""
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps({"out": str(tmp_path / "out"), "algorithms": {"a": ["matd3.py"], "b": ["matd3.py"]},
                                "env_ids": ["short", "long"], "seeds": [1, 2], "flags": LONG}))
    queue = sorted(sweep.plan(sweep.load_sweep(str(path)), str(tmp_path / "out"), str(tmp_path / "s")),
                   key=lambda r: r.seed)
    return queue, {("short", "a"): 3.0, ("short", "b"): 2.0, ("long", "a"): 1.0, ("long", "b"): 1.5}


def test_stop_after_picks_the_longest_run_that_fits_of_the_lowest_seed(tmp_path):
    """Seed order first; within a seed the longest run that fits (long runs at the start of the time, short ones
    at its end); None where nothing fits."""
    queue, rates = eight_runs(tmp_path)
    name = lambda r: r and r.name  # noqa: E731
    assert name(sweep.pick(queue, rates, 1000)) == os.path.join("long", "a", "seed1")  # 900 s, the longest
    assert name(sweep.pick(queue, rates, 800)) == os.path.join("long", "b", "seed1")  # 600 s
    assert name(sweep.pick(queue, rates, 400)) == os.path.join("short", "a", "seed1")  # 300 s
    assert sweep.pick(queue, rates, 300) is None  # 300 s needs 330 with the margin
    seed2 = [r for r in queue if r.seed == 2]
    assert name(sweep.pick([queue[0]] + seed2, rates, 1000)) == queue[0].name  # a fitting seed 1 goes first
    assert name(sweep.pick(queue, {}, 1)) == queue[0].name  # no speed measured: the order of the queue


class FakeTraining:
    """A training as the sweep sees it: runs until a first SIGTERM, then writes its checkpoint for `stop_s` seconds
    and exits 75; a second SIGTERM aborts it (exit 1, no checkpoint), as the scripts do."""

    def __init__(self, stop_s=0.0, done_s=None):
        self.returncode, self.sigterms, self.stop_s, self.stops_at = None, 0, stop_s, None
        self.done_at = None if done_s is None else time.time() + done_s  # when it reaches its budget by itself

    def poll(self):
        if self.returncode is None and self.stops_at is not None and time.time() >= self.stops_at:
            self.returncode = sweep.EXIT_STOPPED
        if self.returncode is None and self.done_at is not None and time.time() >= self.done_at:
            self.returncode = 0
        return self.returncode

    def send_signal(self, signum):
        assert signum == signal.SIGTERM
        self.sigterms += 1
        if self.sigterms == 1:
            self.asked_at = time.time()
            self.stops_at = self.asked_at + self.stop_s
        elif self.returncode is None:
            self.returncode = 1


def fake_sweep(tmp_path, monkeypatch, seeds, stop_s=0.0, done_s=None, rates=None):
    """Planned runs whose trainings are FakeTraining processes (nothing trains); returns (runs, started)."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", seeds)
    runs = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))
    started = []

    def start(run, checkpoint_every):
        run.proc, run.started = FakeTraining(stop_s, done_s(run) if callable(done_s) else done_s), time.time()
        started.append(run)
        return run.proc

    def finish(run):
        if run.proc.returncode == 0:
            run.finished = lambda: True  # as if published
            return "done"
        run.failure = f"exit {run.proc.returncode}"
        return "stopped" if run.proc.returncode == sweep.EXIT_STOPPED else "failed"

    monkeypatch.setattr(sweep, "start", start)
    monkeypatch.setattr(sweep, "finish", finish)
    monkeypatch.setattr(sweep, "known_rates", lambda out, threads=1: rates or {})
    return runs, started


def within(seconds, fn):
    """fn() in a thread; fails (instead of hanging the suite) if it has not returned in `seconds`."""
    import threading

    result = []
    thread = threading.Thread(target=lambda: result.append(fn()), daemon=True)
    thread.start()
    thread.join(seconds)
    assert result, f"still running after {seconds} s"
    return result[0]


def test_stop_after_stops_the_running_training_and_starts_nothing_more(tmp_path, monkeypatch, capsys):
    """At the time limit the running training gets one SIGTERM (checkpoint and stop), the run queued behind it is
    not started, and the sweep returns 75 instead of waiting for ever on the queue."""
    runs, started = fake_sweep(tmp_path, monkeypatch, [1, 2])
    cli = argparse.Namespace(workers=1, stop_after=0.5 / 60, checkpoint_every=100)  # MIN is minutes: 0.5 s
    monkeypatch.setattr(signal, "signal", lambda *a: None)  # run_all in a thread: no handlers to install there
    t0 = time.time()
    assert within(30, lambda: sweep.run_all(runs, list(runs), str(tmp_path / "out"), {}, cli, t0)) == 75
    assert started == runs[:1] and runs[0].proc.sigterms == 1
    assert 0.5 <= runs[0].proc.asked_at - t0 < 5
    out = capsys.readouterr().out
    assert "of --stop-after are up" in out and "seed1 stopped (checkpoint kept)" in out
    assert out.strip().endswith(": 0 done, 0 failed, 1 stopped (checkpoints kept), 1 left for a later sweep; "
                                "rerun to go on"), out


def test_stop_after_ends_at_once_when_what_is_left_cannot_fit(tmp_path, monkeypatch, capsys):
    """The last run that fitted finishes and the rest cannot fit: the sweep ends then, not at the time limit."""
    rates = {(ENV, "matd3"): 300 / 54.5}  # 300 steps: 54.5 s, 59.95 with the margin: fits in 60 s, not in 59.7
    runs, started = fake_sweep(tmp_path, monkeypatch, [1, 2], done_s=0.3, rates=rates)
    cli = argparse.Namespace(workers=1, stop_after=1, checkpoint_every=100)
    monkeypatch.setattr(signal, "signal", lambda *a: None)  # run_all in a thread: no handlers to install there
    assert within(10, lambda: sweep.run_all(runs, list(runs), str(tmp_path / "out"), rates, cli)) == 0
    assert started == runs[:1]
    out = capsys.readouterr().out
    assert "1 run left for a later sweep: 1.0 min left of --stop-after, the shortest needs about 1.0 min" in out, out
    assert out.strip().endswith(": 1 done, 0 failed, 1 left for a later sweep; rerun to go on"), out


def slow_here(monkeypatch, steps_per_second=20):
    """Fake trainings that go `steps_per_second` here, and a speed check that looks every 0.05 s over 0.3 s."""
    monkeypatch.setattr(sweep, "progress", lambda r: 0 if r.started is None else
                        min(r.total, int((time.time() - r.started) * steps_per_second)))
    monkeypatch.setattr(sweep, "LIVE_MIN_SECONDS", 0.3)
    monkeypatch.setattr(sweep, "LIVE_CHECK_SECONDS", 0.05)
    monkeypatch.setattr(signal, "signal", lambda *a: None)  # run_all in a thread: no handlers to install there


@pytest.mark.parametrize("seed2_steps", [20, 3000])
def test_a_training_too_slow_here_gives_its_worker_to_a_run_that_fits(seed2_steps, tmp_path, monkeypatch, capsys):
    """The measured speeds (3000 steps/s) say seed 1's 3000 steps take 1 s; here it goes 20 steps/s (150 s) and the
    limit is 3 s. Once its own speed is measured the predictions slow down to it (0.0067x), and if a queued run fits
    at that speed (seed 2 of 20 steps: 1 s) seed 1 is stopped early with its checkpoint and seed 2 takes its worker;
    if none fits (seed 2 of 3000 steps) seed 1 goes on until the limit, where it is stopped as usual."""
    rates = {(ENV, "matd3"): 3000.0}
    runs, started = fake_sweep(tmp_path, monkeypatch, [1, 2], stop_s=0.1, rates=rates,
                               done_s=lambda r: 0.2 if r.seed == 2 else None)
    runs[0].total, runs[1].total = 3000, seed2_steps
    slow_here(monkeypatch)
    cli = argparse.Namespace(workers=1, stop_after=0.05, checkpoint_every=100)
    t0 = time.time()
    assert within(30, lambda: sweep.run_all(runs, list(runs), str(tmp_path / "out"), rates, cli, t0)) == 75
    out = capsys.readouterr().out
    assert "--stop-after: trainings here run at 0.01x the measured speeds" in out, out
    assert runs[0].proc.sigterms == 1
    if seed2_steps == 20:
        assert started == runs and runs[0].proc.asked_at - t0 < 2, out  # early, not at the limit
        assert re.search(r"seed1: at its speed here \(\d\d\.\d steps/s\) it needs about 2\.\d min more, "
                         r"\d\.\d min are left; stopped now", out), out
        assert out.strip().endswith(": 1 done, 0 failed, 1 stopped (checkpoints kept); rerun to go on"), out
    else:
        assert started == runs[:1] and runs[0].proc.asked_at - t0 >= 2.9, out  # at the limit
        assert "stopped now" not in out and out.strip().endswith(
            ": 0 done, 0 failed, 1 stopped (checkpoints kept), 1 left for a later sweep; rerun to go on"), out


@pytest.mark.parametrize("seed2_steps", [4000, 6000])
def test_a_speed_measured_here_is_its_own(seed2_steps, tmp_path, monkeypatch, capsys):
    """Seed 1 trains here from step 0 against a measured 400 steps/s, at 200 as the sweep watches it (0.5x), and is
    published at 250 (2000 steps in 8 s); a sibling's faster runs keep the pair's known speed at 400. Seed 2 is
    predicted at seed 1's own 250: not slowed again (0.5 x 250), nor the scaled known speed (0.5 x 400 = 200), nor
    the known one (400). With about 19 s left, 4000 steps start (17.6 s with the margin; 22 at 200), and 6000 do
    not (26.4 s), though at 400 steps/s they would fit (16.5 s)."""
    rates = {(ENV, "matd3"): 400.0}
    runs, started = fake_sweep(tmp_path, monkeypatch, [1, 2], rates=rates,
                               done_s=lambda r: 1.0 if r.seed == 1 else 0.1)
    runs[0].total, runs[1].total = 2000, seed2_steps
    for r in runs:
        r.start_step = 0
    fake_finish = sweep.finish

    def publish(run):  # seed 1 as finish() publishes it: 2000 steps in 8 s
        state = fake_finish(run)
        if state == "done" and run.seed == 1:
            fake_published(tmp_path / "out", "matd3", 8.0, None)
            (tmp_path / "out" / ENV / "matd3" / "seed1" / "runs" / "r" / "eval.csv").write_text(
                "global_step,team_return\n2000,-1.0\n")
        return state

    monkeypatch.setattr(sweep, "finish", publish)
    slow_here(monkeypatch, steps_per_second=200)
    cli = argparse.Namespace(workers=1, stop_after=20 / 60, checkpoint_every=100)  # 20 s
    assert within(60, lambda: sweep.run_all(runs, list(runs), str(tmp_path / "out"), rates, cli)) == 0
    out = capsys.readouterr().out
    assert re.search(r"trainings here run at 0\.(4[6-9]|5[0-4])x", out), out
    assert started == (runs if seed2_steps == 4000 else runs[:1]), out


def test_only_a_measured_pair_sets_the_speed_here(tmp_path, monkeypatch, capsys):
    """A training whose (env id, label) has no finished run is predicted with another pair's speed: its own speed
    here says nothing about the machine, so it does not scale the predictions (nor is it stopped: 1 s of 60 left)."""
    rates = {(ENV, "other"): 1.0}  # a slow pair; matd3 has no speed of its own and borrows it
    runs, started = fake_sweep(tmp_path, monkeypatch, [1], done_s=1.0, rates=rates)
    monkeypatch.setattr(sweep, "progress", lambda r: 0 if r.started is None else int((time.time() - r.started) * 300))
    monkeypatch.setattr(sweep, "LIVE_MIN_SECONDS", 0.3)
    monkeypatch.setattr(sweep, "LIVE_CHECK_SECONDS", 0.05)
    monkeypatch.setattr(signal, "signal", lambda *a: None)
    cli = argparse.Namespace(workers=1, stop_after=10, checkpoint_every=100)
    runs[0].total = 100_000  # predicted 100 000 s at the borrowed speed: does not fit, so start it by hand
    monkeypatch.setattr(sweep, "pick", lambda queue, rates, left: queue[0])
    assert within(30, lambda: sweep.run_all(runs, list(runs), str(tmp_path / "out"), rates, cli)) == 0
    assert "trainings here run at" not in capsys.readouterr().out


def test_live_rate_leaves_out_the_start_up(tmp_path, monkeypatch):
    """A training's speed here counts from its first evaluation after it started, once that is LIVE_MIN_SECONDS
    old."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], LONG)
    run = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))[0]
    run.start_step, steps, marks = 300, [300], {}
    monkeypatch.setattr(sweep, "progress", lambda r: steps[0])
    assert sweep.live_rate(run, 100.0, marks) is None and marks[run.name][:2] == (None, 300)  # still starting
    steps[0] = 450
    assert sweep.live_rate(run, 160.0, marks) is None and marks[run.name][:2] == (160.0, 450)
    steps[0] = 600
    assert sweep.live_rate(run, 160.0 + sweep.LIVE_MIN_SECONDS - 1, marks) is None  # not measured long enough
    assert sweep.live_rate(run, 160.0 + 300, marks) == 0.5  # 150 steps in 300 s, the 60 s of start-up left out


def test_live_rate_waits_out_the_stale_rows_of_a_resumed_run(tmp_path, monkeypatch):
    """Resumed from its step-300 checkpoint, a run's eval.csv still holds rows to step 750 from before (a hard stop
    after the checkpoint) until it has loaded the checkpoint: its speed counts from its first new evaluation."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], LONG)
    run = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))[0]
    run.start_step, steps, marks = 300, [750], {}
    monkeypatch.setattr(sweep, "progress", lambda r: steps[0])
    assert sweep.live_rate(run, 0.0, marks) is None  # the stale rows: no mark at step 750
    steps[0] = 300  # eval.csv cut back to the checkpoint
    assert sweep.live_rate(run, 30.0, marks) is None and marks[run.name][:2] == (None, 300)
    steps[0] = 450
    assert sweep.live_rate(run, 60.0, marks) is None and marks[run.name][:2] == (60.0, 450)
    steps[0] = 600
    assert sweep.live_rate(run, 60.0 + 300, marks) == 0.5


def test_live_rate_of_a_run_started_again_leaves_out_its_pause(tmp_path, monkeypatch):
    """A run stopped early for another (--fill) and started again in the same sweep is a new training: its speed
    counts from its new first evaluation, not from its first training's, which would count the pause between them
    (here: 150 steps in 900 s, 0.17 steps/s, where it trains at 0.5; on a real sweep a 0.07x speed factor)."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], LONG)
    run = sweep.plan(sweep.load_sweep(path), str(tmp_path / "out"), str(tmp_path / "s"))[0]
    run.proc, run.start_step, steps, marks = object(), 300, [300], {}
    monkeypatch.setattr(sweep, "progress", lambda r: steps[0])
    assert sweep.live_rate(run, 0.0, marks) is None
    steps[0] = 450
    assert sweep.live_rate(run, 60.0, marks) is None
    steps[0] = 600
    assert sweep.live_rate(run, 360.0, marks) == 0.5  # stopped here with its checkpoint at step 600
    run.proc, run.start_step = object(), 600  # started again 600 s later, from that checkpoint
    assert sweep.live_rate(run, 960.0, marks) is None  # not 150 steps / 900 s
    steps[0] = 750
    assert sweep.live_rate(run, 1000.0, marks) is None
    steps[0] = 900
    assert sweep.live_rate(run, 1300.0, marks) == 0.5


def test_dry_run_plans_the_starts_as_the_sweep_picks(tmp_path):
    """--dry-run --stop-after: the runs each worker would start, and when, by the predicted times."""
    queue, rates = eight_runs(tmp_path)
    starts = sweep.planned_starts(queue, rates, 2, 1000)
    # worker 1: long/a (900 s) at 0; worker 2: long/b (600 s) at 0, then at 600 short/a (330 s with the margin
    # fits in 400, short/b's 495 does not); at 900 nothing fits in 100 s
    assert {k: v for k, v in starts.items() if v is not None} == {
        os.path.join("long", "a", "seed1"): 0, os.path.join("long", "b", "seed1"): 0,
        os.path.join("short", "a", "seed1"): 600}
    assert len(starts) == 8 and sweep.planned_starts(queue, {}, 2, 1000) == {}


def test_fill_picks_the_furthest_begun_run_else_the_longest_of_the_lowest_seed(tmp_path):
    queue, rates = eight_runs(tmp_path)
    assert sweep.fill_pick(queue, rates).name == os.path.join("long", "a", "seed1")  # 900 s, the longest of seed 1
    assert sweep.fill_pick(queue[4:], rates).name == os.path.join("long", "a", "seed2")
    queue[6].start_step, queue[7].start_step = 300, 450  # begun in an earlier sweep: their work goes on first
    assert sweep.fill_pick(queue, rates) is queue[7]
    queue[6].total = 400  # the most done by the share of its budget (3/4), not by steps
    assert sweep.fill_pick(queue, rates) is queue[6]
    with held_by_another_sweep(queue[6]), held_by_another_sweep(queue[7]), held_by_another_sweep(queue[2]):
        assert sweep.fill_pick(queue, rates).name == os.path.join("long", "b", "seed1")  # none another sweep holds
    queue[6].finished = lambda: True  # the most done, but another sweep finished it since this one planned
    assert sweep.fill_pick(queue, rates) is queue[7]
    assert sweep.fill_pick([], rates) is None


def fill_sweep(tmp_path, monkeypatch, totals, done_s, workers):
    """--fill with fake trainings: seeds 1..len(totals) with those budgets, going 100 steps/s here; the measured
    speed is 10 steps/s until the first run finishes, then 100 (so runs of 100 steps fit in what is left of the 6 s
    limit, and runs of 1000 never); seed k finishes after done_s[k] seconds (the others run until stopped). start()
    skips a run another sweep holds, as the real one does."""
    runs, started = fake_sweep(tmp_path, monkeypatch, list(range(1, len(totals) + 1)), stop_s=0.05,
                               done_s=lambda r: done_s.get(r.seed))
    for r, total in zip(runs, totals):
        r.total = total
    monkeypatch.setattr(sweep, "known_rates", lambda out, threads=1: {(ENV, "matd3"): 100.0})  # read after a run finishes
    fake_start = sweep.start
    monkeypatch.setattr(sweep, "start", lambda run, every: None if sweep.held_elsewhere(run) else fake_start(run, every))
    slow_here(monkeypatch, steps_per_second=100)
    monkeypatch.setattr(sweep, "FILL_MIN_SECONDS", 0.5)
    cli = argparse.Namespace(workers=workers, stop_after=6 / 60, checkpoint_every=100, fill=True)
    return runs, started, {(ENV, "matd3"): 10.0}, cli


def test_a_queued_run_that_fits_stops_one_filling_run_not_all(tmp_path, monkeypatch, capsys):
    """3 workers: seed 1 (10 steps) fits; seeds 2 and 3 (1000 steps) fill the other two. Once seed 1 is done the speed
    is 100 steps/s and seeds 4 and 5 (100 steps) fit: seed 4 takes seed 1's worker, and one filling run gives its
    worker to seed 5; the other fills its worker until the limit."""
    runs, started, rates, cli = fill_sweep(tmp_path, monkeypatch, [10, 1000, 1000, 100, 100],
                                           {1: 0.5, 4: 0.5, 5: 0.5}, workers=3)
    t0 = time.time()
    assert within(30, lambda: sweep.run_all(runs, list(runs), str(tmp_path / "out"), rates, cli, t0)) == 75
    out = capsys.readouterr().out
    assert out.count("to leave its worker to a run that fits") == 1 and {4, 5} <= {r.seed for r in started}, out
    assert out.count("started to fill its worker") >= 2, out


def test_a_queued_run_another_sweep_holds_does_not_stop_a_filling_run(tmp_path, monkeypatch, capsys):
    """2 workers: seed 1 (10 steps) fits, seed 2 (1000 steps) fills. Once seed 1 is done, seed 3 (100 steps) takes
    its worker; seed 4 (100 steps) would fit too, but another sweep trains it: seed 2 is not stopped for it."""
    runs, started, rates, cli = fill_sweep(tmp_path, monkeypatch, [10, 1000, 100, 100], {1: 0.5, 3: 0.5}, workers=2)
    t0 = time.time()
    with held_by_another_sweep(runs[3]):
        assert within(30, lambda: sweep.run_all(runs, list(runs), str(tmp_path / "out"), rates, cli, t0)) == 75
    out = capsys.readouterr().out
    assert runs[1].proc.sigterms == 1 and runs[1].proc.asked_at - t0 >= 5.5 and "stopped now" not in out, out


def test_a_filling_run_that_gave_way_fills_a_worker_again(tmp_path, monkeypatch, capsys):
    """2 workers: seed 2 (1000 steps) fills, gives its worker to seed 4 once that fits, and when seeds 3 and 4 are
    done it fills a worker again (its checkpoint: the most done) until the limit stops it."""
    runs, started, rates, cli = fill_sweep(tmp_path, monkeypatch, [10, 1000, 100, 100], {1: 0.5, 3: 0.5, 4: 0.5},
                                           workers=2)
    t0 = time.time()
    assert within(30, lambda: sweep.run_all(runs, list(runs), str(tmp_path / "out"), rates, cli, t0)) == 75
    out = capsys.readouterr().out
    assert [r.seed for r in started].count(2) == 2 and runs[1].proc.asked_at - t0 >= 5.5, out
    assert out.strip().endswith(": 3 done, 0 failed, 1 stopped (checkpoints kept); rerun to go on"), out


def test_dry_run_plans_the_fill_of_the_idle_workers(tmp_path, monkeypatch):
    """--dry-run --stop-after 1300 s --fill on two workers: the runs that fit as without --fill; then each worker
    that nothing fits with at least FILL_MIN_SECONDS left is filled until the limit, seed 2's longest first."""
    monkeypatch.setattr(sweep, "FILL_MIN_SECONDS", 60)
    queue, rates = eight_runs(tmp_path)
    fills = set()
    starts = sweep.planned_starts(queue, rates, 2, 1300, fills)
    # long/a 0-900 and long/b 0-600 (seed 1's two longest), short/b 600-1050, short/a 900-1200; at 1050 (250 s
    # left) and 1200 (100 s) no seed-2 run fits (the shortest needs 330 s): long/a and long/b of seed 2 fill them
    names = {os.path.join(e, label, f"seed{k}"): v for (e, label, k), v in {
        ("long", "a", 1): 0, ("long", "b", 1): 0, ("short", "b", 1): 600, ("short", "a", 1): 900,
        ("long", "a", 2): 1050, ("long", "b", 2): 1200}.items()}
    assert {k: v for k, v in starts.items() if v is not None} == names
    assert fills == {os.path.join("long", "a", "seed2"), os.path.join("long", "b", "seed2")}
    assert {k for k, v in sweep.planned_starts(queue, rates, 2, 1300).items() if v is not None} == set(names) - fills
    assert "to fill its worker until the limit" in sweep.predicted_text(queue[7], rates, starts, fills)


def test_fill_trains_a_run_that_cannot_finish_until_the_limit(tmp_path, monkeypatch, capsys):
    """--fill: the one run needs 100 s and 1 s is left; it is started anyway, the limit stops it with its checkpoint
    (one SIGTERM) and the sweep returns 75. Without --fill it is left for later at once (exit 0)."""
    rates = {(ENV, "matd3"): 3.0}  # 300 steps: 100 s
    monkeypatch.setattr(sweep, "FILL_MIN_SECONDS", 0.5)
    monkeypatch.setattr(signal, "signal", lambda *a: None)  # run_all in a thread: no handlers to install there
    runs, started = fake_sweep(tmp_path, monkeypatch, [1], rates=rates)
    cli = argparse.Namespace(workers=1, stop_after=1 / 60, checkpoint_every=100, fill=True)
    t0 = time.time()
    assert within(30, lambda: sweep.run_all(runs, list(runs), str(tmp_path / "out"), rates, cli, t0)) == 75
    assert started == runs and runs[0].proc.sigterms == 1 and runs[0].proc.asked_at - t0 >= 0.9
    out = capsys.readouterr().out
    assert re.search(r"seed1: does not fit in the 0\.\d min left \(needs about 1\.\d min, 1\.\d min with the margin\); "
                     r"started to fill", out), out
    assert out.strip().endswith(": 0 done, 0 failed, 1 stopped (checkpoints kept); rerun to go on"), out
    runs, started = fake_sweep(tmp_path, monkeypatch, [1], rates=rates)
    cli.fill = False
    assert within(30, lambda: sweep.run_all(runs, list(runs), str(tmp_path / "out"), rates, cli)) == 0
    assert started == [] and "1 run left for a later sweep" in capsys.readouterr().out
    runs, started = fake_sweep(tmp_path, monkeypatch, [1], rates=rates)
    cli.fill, cli.stop_after = True, 0.4 / 60  # less than FILL_MIN_SECONDS left: nothing is started
    assert within(30, lambda: sweep.run_all(runs, list(runs), str(tmp_path / "out"), rates, cli)) == 0
    assert started == []


@pytest.mark.parametrize("ctrl_c_at", [0.2, 0.6])
def test_ctrl_c_and_the_time_limit_together_send_one_sigterm(ctrl_c_at, tmp_path, monkeypatch, capsys):
    """A Ctrl-C shortly before the time limit, or while the trainings write the checkpoints the time limit asked
    for, must not send them a second SIGTERM (that aborts a training: no checkpoint, reported failed)."""
    runs, started = fake_sweep(tmp_path, monkeypatch, [1], stop_s=1.0)
    cli = argparse.Namespace(workers=1, stop_after=0.4 / 60, checkpoint_every=100)
    import threading

    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    threading.Timer(ctrl_c_at, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
    try:
        status = sweep.run_all(runs, list(runs), str(tmp_path / "out"), {}, cli)
    finally:  # run_all's handlers stay installed otherwise (main puts the old ones back)
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    assert runs[0].proc.sigterms == 1 and runs[0].proc.returncode == 75
    assert status == 128 + signal.SIGINT and "FAILED" not in capsys.readouterr().out


def test_stop_after_stops_a_real_training_with_its_checkpoint(tmp_path, capsys, monkeypatch):
    """The same with a real training: stopped at the time limit, it writes its checkpoint, is not published, and a
    rerun resumes it. The --stop-after clock jumps past the limit once the training has evaluated at step 450, so
    that the test does not depend on the machine's speed."""
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1], LONG)  # no measured speed: it is started
    scratch = tmp_path / "s"

    def clock():
        log = glob.glob(str(scratch / ENV / "matd3" / "seed1-*" / "stdout.log"))
        return time.time() + (1e6 if log and "step=450" in open(log[0]).read() else 0)

    monkeypatch.setattr(sweep, "now", clock)
    assert sweep.main([path, "--scratch", str(scratch), "--checkpoint-every", "300", "--stop-after", "30"]) == 75
    out = capsys.readouterr().out
    assert "30 min of --stop-after are up" in out and "seed1 stopped (checkpoint kept)" in out
    assert out.strip().endswith(": 0 done, 0 failed, 1 stopped (checkpoints kept); rerun to go on"), out
    log = glob.glob(str(scratch / ENV / "matd3" / "seed1-*" / "stdout.log"))[0]
    assert "stopped at step" in open(log).read() and processes_mentioning(os.path.dirname(log)) == []
    assert not (tmp_path / "out" / ENV / "matd3" / "seed1" / "DONE").exists()
    monkeypatch.setattr(sweep, "now", time.time)
    assert sweep.main([path, "--scratch", str(scratch), "--checkpoint-every", "300"]) == 0
    assert "resuming" in open(log).read() and (tmp_path / "out" / ENV / "matd3" / "seed1" / "DONE").exists()


def test_slurm_dry_run_gives_the_predicted_minutes(tmp_path, capsys, monkeypatch):
    """The Slurm backend's dry run lists each run with its predicted time (measured speeds of the sibling folder)
    and the batch script, without submitting (sbatch and squeue are stood in for: nothing is run)."""
    first = write_sweep(tmp_path / "first.json", tmp_path / "first", [1])
    assert sweep.main([first, "--scratch", str(tmp_path / "s1")]) == 0
    path = write_sweep(tmp_path / "sweep.json", tmp_path / "out", [1])
    monkeypatch.setattr(sweep.shutil, "which", lambda name: f"/usr/bin/{name}")
    monkeypatch.setattr(sweep, "slurm_queue", lambda out: {})
    capsys.readouterr()
    assert sweep.main([path, "--scratch", str(tmp_path / "s"), "--backend", "slurm", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "seed1: from step 0 to 300, about 0." in out and "#SBATCH" in out, out
