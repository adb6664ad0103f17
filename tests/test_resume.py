"""Checkpoints: Ctrl-C, resume, and the same eval.csv as a run that never stopped; video capture."""
import glob
import os
import signal
import subprocess
import sys

import pytest
from helpers import ROOT, run_dir, run_script

FLAGS = ["--total-timesteps", "800", "--learning-starts", "64", "--batch-size", "32", "--buffer-size", "2000",
         "--eval-every", "100", "--eval-episodes", "1", "--seed", "4", "--checkpoint-buffer"]
CASES = {
    "matd3_ahd.py": ["--aep-window", "10", "--hsp-refit-every", "150", "--hsp-fit-samples", "300", "--ddu-period", "20"],
    "maddpg.py": ["--aep", "--aep-window", "10"],
    "matd3.py": ["--env-id", "simple_speaker_listener_v4"],
}


def eval_csv(cwd):
    with open(os.path.join(run_dir(cwd), "eval.csv")) as f:
        return f.read()


@pytest.mark.parametrize("script", sorted(CASES))
def test_ctrl_c_then_resume_equals_uninterrupted(script, tmp_path):
    flags = FLAGS + CASES[script]
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    run_script(script, flags, tmp_path / "a")
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, script), *flags], cwd=tmp_path / "b",
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if line.startswith("step=300"):
            proc.send_signal(signal.SIGINT)  # Ctrl-C mid-run
            break
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 75 and "stopped at step" in out and "Traceback" not in err, out + err
    ckpt = glob.glob(str(tmp_path / "b" / "runs" / "*" / "checkpoint.pt"))[0]
    assert len(eval_csv(tmp_path / "b").splitlines()) < 9  # it really stopped early
    assert "without the replay buffer" not in out and "with the replay buffer" in out  # --checkpoint-buffer
    res = run_script(script, ["--resume", ckpt], tmp_path / "b")  # the env id comes from the checkpoint
    assert f"resuming {os.path.dirname(ckpt)} at step" in res.stdout and "empty replay buffer" not in res.stdout
    assert eval_csv(tmp_path / "b") == eval_csv(tmp_path / "a")
    assert not glob.glob(str(tmp_path / "b" / "runs" / "*" / "*.tmp"))  # atomic writes leave no temp file
    # TensorBoard too: every evaluation of the uninterrupted run, at its step, with its value
    want, got = (eval_in_tensorboard(run_dir(tmp_path / d)) for d in ("a", "b"))
    assert len(want) == 8 and got == want


def test_periodic_checkpoint_after_a_crash_resumes(tmp_path):
    """kill -9 after a periodic checkpoint: the rows after it are dropped, the run goes on from it."""
    flags = FLAGS + ["--checkpoint-every", "200"]
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    run_script("matd3.py", flags, tmp_path / "a")
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "matd3.py"), *flags], cwd=tmp_path / "b",
                            stdout=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if line.startswith("step=300"):
            proc.kill()
            break
    assert proc.wait() == -signal.SIGKILL  # it was killed, it did not finish
    assert len(eval_csv(tmp_path / "b").splitlines()) < 9  # header and rows up to at most step 700
    ckpt = glob.glob(str(tmp_path / "b" / "runs" / "*" / "checkpoint.pt"))[0]
    run_script("matd3.py", ["--resume", ckpt], tmp_path / "b")
    assert eval_csv(tmp_path / "b") == eval_csv(tmp_path / "a")


def test_capture_video_writes_gifs(tmp_path):
    from PIL import Image

    run_script("matd3.py", ["--env-id", "simple_speaker_listener_v4", "--total-timesteps", "200", "--eval-every", "100",
                            "--eval-episodes", "1", "--learning-starts", "64", "--batch-size", "32", "--save-model",
                            "--capture-video"], tmp_path)
    run = run_dir(tmp_path)
    gif = os.path.join(run, "videos", "step200.gif")
    model = os.path.join(run, "matd3.cleanrl_model")
    run_script("matd3.py", ["--env-id", "simple_speaker_listener_v4", "--eval-only", "--load", model,
                            "--eval-episodes", "2", "--capture-video"], tmp_path)
    for path, frames in ((gif, 26), (os.path.join(run, "videos", "eval.gif"), 52)):  # 25 steps + the end, per episode
        with Image.open(path) as im:
            assert im.format == "GIF" and im.n_frames == frames and im.size[0] > 100


def test_resume_without_the_buffer_refills_it(tmp_path):
    import torch
    from helpers import TINY

    run_script("matd3_ahd.py", [*TINY, "--checkpoint-every", "300", "--aep-window", "10"], tmp_path)
    ckpt = os.path.join(run_dir(tmp_path), "checkpoint.pt")
    data = torch.load(ckpt, weights_only=False)
    assert "storage" not in data["buffer"] and data["buffer"]["centroids"] is not None  # HSP's fit is kept
    data["args"]["total_timesteps"] = 450  # let the resumed run go on past the checkpoint
    torch.save(data, ckpt)
    out = run_script("matd3_ahd.py", ["--resume", ckpt], tmp_path)
    assert "with an empty replay buffer" in out.stdout and "done: 450 steps" in out.stdout
    # learning waits for --learning-starts (64) new transitions again: the 300th update (logged: every 100th) comes
    # 64 + 63 steps after the resume, not 63 (236 updates were done by step 300)
    from helpers import tb_steps

    assert tb_steps(run_dir(tmp_path), "losses/td_error") == [163, 263, 427]


def eval_in_tensorboard(run):
    """{step: value} of eval/team_return over every event file of a run (a resumed one has two)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run, size_guidance={"scalars": 0})
    acc.Reload()
    return {e.step: e.value for e in acc.Scalars("eval/team_return")}


def eval_steps_in_tensorboard(run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run, size_guidance={"scalars": 0})
    acc.Reload()
    return [e.step for e in acc.Scalars("eval/team_return")]


def test_tensorboard_keeps_every_evaluation_after_a_resume(tmp_path):
    """kill -9 after a checkpoint taken on an evaluation step: TensorBoard still has that evaluation."""
    flags = FLAGS + ["--checkpoint-every", "200"]
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "matd3.py"), *flags], cwd=tmp_path,
                            stdout=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if line.startswith("step=300"):
            proc.kill()
            break
    assert proc.wait() == -signal.SIGKILL
    run = run_dir(tmp_path)
    assert len(eval_csv(tmp_path).splitlines()) < 9  # it stopped before the end
    run_script("matd3.py", ["--resume", os.path.join(run, "checkpoint.pt")], tmp_path)
    with open(os.path.join(run, "eval.csv")) as f:
        csv_steps = [int(line.split(",")[0]) for line in f.readlines()[1:]]
    assert csv_steps == list(range(100, 801, 100))
    assert sorted(set(eval_steps_in_tensorboard(run))) == csv_steps


def test_resume_extends_a_finished_run_to_a_larger_budget(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    longer = FLAGS[:1] + ["1200"] + FLAGS[2:]
    run_script("matd3_ahd.py", longer + CASES["matd3_ahd.py"], tmp_path / "a")
    run_script("matd3_ahd.py", FLAGS + CASES["matd3_ahd.py"] + ["--checkpoint-every", "10000"], tmp_path / "b")
    ckpt = os.path.join(run_dir(tmp_path / "b"), "checkpoint.pt")  # written at the last step
    low = run_script("matd3_ahd.py", ["--resume", ckpt, "--total-timesteps", "500"], tmp_path / "b", check=False)
    assert low.returncode != 0 and "below the checkpoint's step 800" in low.stderr
    out = run_script("matd3_ahd.py", ["--resume", ckpt, "--total-timesteps", "1200", "--gamma", "0.5"], tmp_path / "b")
    assert "ignored: --gamma" in out.stdout and "done: 1200 steps" in out.stdout
    assert eval_csv(tmp_path / "b") == eval_csv(tmp_path / "a")


def test_runs_started_in_the_same_second_get_their_own_folders(tmp_path, monkeypatch):
    import itertools
    import runpy
    import time

    from helpers import TINY

    clock = itertools.count(1_800_000_000.0, 1e-6)
    monkeypatch.setattr(time, "time", lambda: next(clock))  # both runs start in the same second
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    monkeypatch.chdir(tmp_path)
    try:
        for _ in range(2):
            monkeypatch.setattr(sys, "argv", ["matd3.py", *TINY, "--total-timesteps", "150"])
            runpy.run_path(os.path.join(ROOT, "matd3.py"), run_name="__main__")
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    base = "simple_spread_v3__matd3__1__1800000000"
    assert sorted(os.listdir(tmp_path / "runs")) == [base, base + "_2"]
    for name in (base, base + "_2"):
        with open(tmp_path / "runs" / name / "eval.csv") as f:
            assert [line.split(",")[0] for line in f.readlines()] == ["global_step", "150"]


def test_eval_every_above_the_budget_still_evaluates_the_last_step(tmp_path):
    from helpers import TINY

    run_script("matd3.py", [*TINY, "--eval-every", "1000", "--capture-video"], tmp_path)
    run = run_dir(tmp_path)
    with open(os.path.join(run, "eval.csv")) as f:
        assert [line.split(",")[0] for line in f.read().splitlines()] == ["global_step", "300"]
    assert os.path.isfile(os.path.join(run, "videos", "step300.gif"))


def test_resume_repairs_a_damaged_eval_csv(tmp_path):
    from helpers import TINY

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    longer = TINY[:1] + ["450"] + TINY[2:]
    run_script("matd3.py", longer, tmp_path / "a")
    run_script("matd3.py", [*TINY, "--checkpoint-every", "300", "--checkpoint-buffer"], tmp_path / "b")
    run = run_dir(tmp_path / "b")
    path = os.path.join(run, "eval.csv")
    with open(path, "rb") as f:
        good = f.read()
    lines = good.split(b"\n")
    damaged = lines[0] + b"\r\n" + lines[1] + b"\n\ngarbage,line\n\xff\xfe\x00binary\r\n" + lines[2] + b"\n30"
    with open(path, "wb") as f:
        f.write(damaged)  # a blank, a garbage and a binary line, then a row cut off mid-write
    out = run_script("matd3.py", ["--resume", os.path.join(run, "checkpoint.pt"), "--total-timesteps", "450"], tmp_path / "b")
    assert "dropped 3 damaged line(s)" in out.stdout
    with open(path, "rb") as f:
        repaired = f.read()
    with open(os.path.join(run_dir(tmp_path / "a"), "eval.csv"), "rb") as f:
        assert repaired == f.read()  # same rows, one line ending throughout
    with open(path, "wb") as f:
        f.write(b"\n".join(lines[1:]))  # its header lost
    out = run_script("matd3.py", ["--resume", os.path.join(run, "checkpoint.pt"), "--total-timesteps", "600"],
                     tmp_path / "b", check=False)
    assert out.returncode != 0 and "Traceback" not in out.stderr and "header" in out.stderr.strip().splitlines()[-1]


def load_script(name):
    import runpy

    return runpy.run_path(os.path.join(ROOT, name), run_name="module")


def test_failed_checkpoint_write_keeps_the_previous_one_and_says_why(tmp_path, monkeypatch):
    import errno

    import torch

    module = load_script("matd3.py")
    path = str(tmp_path / "checkpoint.pt")
    module["save_checkpoint"](path, {"step": 1})

    def full_disk(state, target):
        with open(target, "wb") as f:
            f.write(b"half a checkpoint")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(SystemExit, match="No space left.*disk full.*previous checkpoint is kept"):
        module["save_checkpoint"](path, {"step": 2})
    monkeypatch.undo()
    assert torch.load(path, weights_only=False) == {"step": 1} and os.listdir(tmp_path) == ["checkpoint.pt"]
    with pytest.raises(SystemExit, match="no_such_folder"):
        module["save_checkpoint"](str(tmp_path / "no_such_folder" / "checkpoint.pt"), {"step": 3})


class SignalDuringPickling:
    """Sends this process SIGINT while torch.save is halfway through writing it."""

    def __reduce__(self):
        os.kill(os.getpid(), signal.SIGINT)
        return (int, (7,))


def test_ctrl_c_during_a_checkpoint_write_keeps_the_previous_one_whole(tmp_path):
    """A second Ctrl-C (KeyboardInterrupt) in the middle of torch.save: the previous checkpoint stays, no temp file."""
    import torch

    module = load_script("matd3.py")
    path = str(tmp_path / "checkpoint.pt")
    module["save_checkpoint"](path, {"step": 4})
    previous = signal.getsignal(signal.SIGINT)
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C raises KeyboardInterrupt, as the second one does
        with pytest.raises(KeyboardInterrupt):
            module["save_checkpoint"](path, {"step": 5, "x": SignalDuringPickling()})
    finally:
        signal.signal(signal.SIGINT, previous)
    assert torch.load(path, weights_only=False) == {"step": 4}
    assert os.listdir(tmp_path) == ["checkpoint.pt"]


def test_reader_of_stdout_going_away_does_not_break_the_run(tmp_path):
    """`python matd3.py | head -1`: the pipe breaks after the first line; the run goes on and ends cleanly."""
    from helpers import TINY

    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "matd3.py"), *TINY], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 0 and "Traceback" not in err and "Exception" not in err, err
    with open(os.path.join(run_dir(tmp_path), "eval.csv")) as f:
        assert f.read().splitlines()[-1].startswith("300,")


def run_with_ctrl_c_at_update(n_signals, tmp_path, monkeypatch):
    """matd3.py's main() in this process; at its 100th critic update (global_step 163) this process gets n_signals
    Ctrl-C's, one after the other, inside that update. Returns (exit status, what it printed with the SIGINT handler
    in place at each print, the run folder)."""
    import runpy

    ns = runpy.run_path(os.path.join(ROOT, "matd3.py"), run_name="ctrl_c")["main"].__globals__
    printed = []

    class Learner(ns["MATD3"]):
        calls = 0

        def update_critic(self, batch, weights):
            Learner.calls += 1
            if Learner.calls == 100:
                for _ in range(n_signals):
                    os.kill(os.getpid(), signal.SIGINT)  # handled right here, before the next line
            return super().update_critic(batch, weights)

    def recording_print(*args, **kwargs):
        printed.append((" ".join(map(str, args)), signal.getsignal(signal.SIGINT)))
        print(*args, **kwargs)

    ns["MATD3"], ns["print"] = Learner, recording_print
    monkeypatch.chdir(tmp_path)
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    flags = [*FLAGS, "--env-id", "simple_speaker_listener_v4", "--checkpoint-every", "100", "--eval-every", "150"]
    try:
        with pytest.raises(SystemExit) as stop:
            ns["main"](ns["parse_args"](flags))
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    return stop.value.code, printed, run_dir(tmp_path)


def test_second_ctrl_c_aborts_mid_step(tmp_path, monkeypatch):
    """A second Ctrl-C before the step ends aborts there: exit 75, no new checkpoint (the periodic one of step 100 is
    whole), no temp file, eval.csv up to its last evaluation."""
    import torch

    code, printed, run = run_with_ctrl_c_at_update(2, tmp_path, monkeypatch)
    lines = [text for text, _ in printed]
    assert code == 75 and "aborted at step 163; logs flushed, no checkpoint" in lines, lines
    assert not any(text.startswith("stopped at step") for text in lines)
    assert torch.load(os.path.join(run, "checkpoint.pt"), weights_only=False)["global_step"] == 100
    assert not glob.glob(os.path.join(run, "*.tmp"))
    with open(os.path.join(run, "eval.csv")) as f:
        assert [line.split(",")[0] for line in f.read().splitlines()] == ["global_step", "150"]


def test_one_ctrl_c_stops_after_the_step_with_signals_ignored_on_the_way_out(tmp_path, monkeypatch):
    """One Ctrl-C: the step ends, its checkpoint is written, and from 'stopped at step' on (model, logs) Ctrl-C is
    ignored."""
    import torch

    code, printed, run = run_with_ctrl_c_at_update(1, tmp_path, monkeypatch)
    handler = {text.split(";")[0]: h for text, h in printed}
    assert code == 75 and "stopped at step 164" in handler, printed
    assert handler["stopped at step 164"] == signal.SIG_IGN  # end_run ignores Ctrl-C before it says so
    assert torch.load(os.path.join(run, "checkpoint.pt"), weights_only=False)["global_step"] == 164


@pytest.mark.parametrize("script", sorted(CASES))
def test_eval_only_takes_a_checkpoint_like_a_saved_model(script, tmp_path):
    """--eval-only --load checkpoint.pt evaluates the same actors as the saved model of the same step."""
    from helpers import TINY

    env_id = CASES[script][CASES[script].index("--env-id") + 1] if "--env-id" in CASES[script] else "simple_spread_v3"
    run_script(script, [*TINY, "--env-id", env_id, "--save-model", "--checkpoint-every", "300"], tmp_path)
    run = run_dir(tmp_path)
    said = {}
    for name in ("checkpoint.pt", f"{os.path.splitext(script)[0]}.cleanrl_model"):
        out = run_script(script, ["--eval-only", "--load", os.path.join(run, name), "--env-id", env_id,
                                  "--eval-episodes", "2"], tmp_path).stdout
        line = [x for x in out.splitlines() if x.startswith("2 episodes of ")]
        assert len(line) == 1, out
        said[name] = line[0].split(": ", 1)[1]
    assert "team_return=" in said["checkpoint.pt"] and len(set(said.values())) == 1, said
