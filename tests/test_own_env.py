"""A user's own env (`--env-id FILE.py:FUNC`, tests/own_env.py: three agents of unequal sizes) through each script,
copied alone next to the env file: it trains, evaluates, films, and resumes exactly from another folder; bad specs
are one line; an env that pickle cannot save resumes with a new episode; `--track` writes an offline W&B run."""

import glob
import os
import shutil
import subprocess
import sys

import pytest
import torch
from helpers import ROOT, TINY, run_dir
from test_bad_input import check_message, run_main

SCRIPTS = ["maddpg.py", "matd3.py", "matd3_ahd.py"]
OWN_ENV = os.path.join(ROOT, "tests", "own_env.py")
FLAGS = TINY + ["--seed", "3", "--checkpoint-buffer", "--checkpoint-every", "150", "--save-model"]


def project(folder, script):
    """An empty folder with the script and the user's env file in it, nothing else (the script is self-contained)."""
    os.makedirs(folder)
    shutil.copy(os.path.join(ROOT, script), folder)
    shutil.copy(OWN_ENV, folder)
    return str(folder)


def run(folder, script, args, cwd=None, env=None, check=True):
    out = subprocess.run([sys.executable, os.path.join(folder, script), *args], cwd=cwd or folder, text=True,
                         capture_output=True, timeout=600, env=env)
    if check:
        assert out.returncode == 0 and "Traceback" not in out.stderr, out.stdout + out.stderr
    return out


def eval_csv(folder):
    with open(os.path.join(run_dir(folder), "eval.csv")) as f:
        return f.read()


@pytest.mark.parametrize("script", SCRIPTS)
def test_own_env_trains_evaluates_and_resumes_exactly(script, tmp_path):
    a, b = project(tmp_path / "a", script), project(tmp_path / "b", script)
    run(a, script, ["--env-id", "own_env.py:make_env", *FLAGS])
    csv = eval_csv(a)
    assert csv.splitlines()[0] == "global_step,team_return,agent_a_return,agent_b_return,agent_c_return", csv
    assert [line.split(",")[0] for line in csv.splitlines()[1:]] == ["150", "300"]  # no paper_return: not a paper task
    assert os.path.basename(run_dir(a)).startswith("own_env_make_env__")

    # the same run stopped at step 150, then resumed from another folder: the env file is found again
    run(b, script, ["--env-id", "own_env.py:make_env", *FLAGS[2:], "--total-timesteps", "150"])
    ckpt = glob.glob(os.path.join(run_dir(b), "checkpoint.pt"))[0]
    assert torch.load(ckpt, weights_only=False)["env_id"] == os.path.join(b, "own_env.py:make_env")
    out = run(b, script, ["--resume", ckpt, "--total-timesteps", "300"], cwd=tmp_path)
    assert "resuming" in out.stdout and "notice" not in out.stdout, out.stdout
    assert eval_csv(b) == csv

    # --eval-only with --capture-video films the env's rgb_array frames
    model = glob.glob(os.path.join(run_dir(a), "*.cleanrl_model"))[0]
    run(a, script, ["--env-id", "own_env.py:make_env", "--eval-only", "--load", model, "--capture-video"])
    assert os.path.getsize(os.path.join(run_dir(a), "videos", "eval.gif")) > 0


BAD_SPECS = [
    ("nofile.py:make_env", [], "no such file"),
    ("no_such_module_xyz:make_env", [], "No module named 'no_such_module_xyz'"),
    (f"{OWN_ENV}:nope", [], "own_env has no function nope"),
    (f"{OWN_ENV}:not_an_env", [], "returned a dict, not a PettingZoo ParallelEnv"),
    (f"{OWN_ENV}:make_discrete_env", [], "b has actions Discrete(3); needs Box actions"),
    ("mpe2.simple_spread_v3:parallel_env", [], "needs Box actions"),  # mpe2's own default: discrete actions
    (f"{OWN_ENV}:make_unbounded_env", [], "c has actions Box(-inf, inf, (2,), float32); needs Box actions"),
    (f"{OWN_ENV}:make_unrendered_env", ["--capture-video"], "--capture-video needs an env that renders rgb_array"),
]


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_bad_env_spec_is_one_line(script, tmp_path, monkeypatch):
    for k, (env_id, extra, expected) in enumerate(BAD_SPECS):
        cwd = tmp_path / str(k)
        cwd.mkdir()
        check_message(run_main(script, ["--env-id", env_id, *TINY, *extra], cwd, monkeypatch), expected, cwd)


def test_a_module_and_its_function(tmp_path):
    """`module:FUNC`, the module importable from the script's folder; the run folder is named `module_FUNC__...`."""
    folder = project(tmp_path / "p", "matd3.py")
    run(folder, "matd3.py", ["--env-id", "own_env:make_env", *TINY, "--total-timesteps", "100", "--eval-every", "100"])
    assert os.path.basename(run_dir(folder)).startswith("own_env_make_env__matd3__1__")
    assert eval_csv(folder).splitlines()[1].startswith("100,")


def test_an_agent_that_leaves_mid_episode_is_one_line(tmp_path):
    folder = project(tmp_path / "p", "matd3.py")
    out = run(folder, "matd3.py", ["--env-id", "own_env.py:make_leaving_env", *TINY], check=False)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.strip() == "error: the env's agents changed during an episode (a, b); all must act to its end"


def test_an_env_that_pickle_cannot_save_resumes_with_a_new_episode(tmp_path):
    folder = project(tmp_path / "p", "matd3.py")
    run(folder, "matd3.py", ["--env-id", "own_env.py:make_locked_env", *FLAGS[2:], "--total-timesteps", "150"])
    ckpt = os.path.join(run_dir(folder), "checkpoint.pt")
    assert torch.load(ckpt, weights_only=False)["envs"] == [None, None]  # the checkpoint says it holds no env state
    out = run(folder, "matd3.py", ["--resume", ckpt, "--total-timesteps", "300"])
    notices = [line for line in out.stdout.splitlines() if line.startswith("notice:")]
    assert notices == ["notice: the checkpoint holds no env state (the env cannot be pickled); the run goes on from "
                       "a new episode"], out.stdout
    assert [line.split(",")[0] for line in eval_csv(folder).splitlines()[1:]] == ["150", "300"]


def test_track_writes_an_offline_wandb_run(tmp_path):
    pytest.importorskip("wandb")
    folder = project(tmp_path / "p", "matd3.py")
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    run(folder, "matd3.py", ["--env-id", "own_env.py:make_env", *TINY, "--track", "--wandb-project-name", "t"], env=env)
    (log,) = glob.glob(os.path.join(folder, "wandb", "offline-run-*", "run-*.wandb"))
    with open(log, "rb") as f:
        data = f.read()
    assert os.path.basename(run_dir(folder)).encode() in data  # the W&B run is named as the run's folder
    for synced in (b"eval/team_return", b"losses/qf1_loss", b"charts/SPS", b"wandb_project_name"):  # + the flags
        assert synced in data, synced


WITHOUT_WANDB = "import runpy, sys; sys.modules['wandb'] = None; sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], \
run_name='__main__')"


def test_track_without_wandb_is_one_line(tmp_path):
    out = subprocess.run([sys.executable, "-c", WITHOUT_WANDB, os.path.join(ROOT, "matd3.py"), "--track", *TINY],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 1 and out.stderr.strip() == "error: --track needs wandb: pip install wandb", out.stderr
    assert os.listdir(tmp_path) == []
