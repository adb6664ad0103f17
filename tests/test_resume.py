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
    assert proc.returncode == 0 and "stopped at step" in out and "Traceback" not in err, out + err
    ckpt = glob.glob(str(tmp_path / "b" / "runs" / "*" / "checkpoint.pt"))[0]
    assert len(eval_csv(tmp_path / "b").splitlines()) < 9  # it really stopped early
    env_id = CASES[script][CASES[script].index("--env-id") + 1] if "--env-id" in CASES[script] else "simple_spread_v3"
    res = run_script(script, ["--resume", ckpt, "--env-id", env_id], tmp_path / "b")
    assert "resuming" in res.stdout
    assert eval_csv(tmp_path / "b") == eval_csv(tmp_path / "a")
    assert not glob.glob(str(tmp_path / "b" / "runs" / "*" / "*.tmp"))  # atomic writes leave no temp file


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
    proc.wait()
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
    for path, frames in ((gif, 25), (os.path.join(run, "videos", "eval.gif"), 50)):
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
