"""End-to-end runs of every script on every paper task, a few hundred steps each."""
import math
import os

import pytest
from helpers import TINY, read_eval, run_dir, run_script, tb_scalars

SCRIPTS = ["maddpg.py", "matd3.py"]
TASKS = ["simple_spread_v3", "simple_speaker_listener_v4"]
COMMON_TAGS = ["charts/episodic_return", "charts/SPS", "eval/team_return", "losses/qf1_loss", "losses/actor_loss",
               "losses/td_error", "losses/td_error_agent0"]


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("env_id", TASKS)
def test_script_runs_and_logs(script, env_id, tmp_path):
    out = run_script(script, ["--env-id", env_id, "--save-model", *TINY], tmp_path)
    assert "step=300" in out.stdout and "ETA=" in out.stdout  # progress line at each evaluation
    run = run_dir(tmp_path)
    rows = read_eval(run)
    assert [int(r["global_step"]) for r in rows] == [150, 300]
    agents = ["speaker_0", "listener_0"] if "speaker" in env_id else ["agent_0", "agent_1", "agent_2"]
    assert list(rows[0]) == ["global_step", "team_return", "paper_return"] + [f"agent_{a}_return" for a in agents]
    scalars = tb_scalars(run)
    for tag in COMMON_TAGS + ["eval/paper_return"] + [f"eval/agent_{a}_return" for a in agents]:
        assert tag in scalars, tag
        assert all(math.isfinite(v) for v in scalars[tag]), tag
    if script == "matd3.py":
        assert "losses/qf2_loss" in scalars
    model = os.path.join(run, script[:-3] + ".cleanrl_model")
    assert os.path.isfile(model)
    # the saved actors load back and evaluate
    ev = run_script(script, ["--env-id", env_id, "--eval-only", "--load", model, "--eval-episodes", "2"], tmp_path)
    assert "team_return=" in ev.stdout


@pytest.mark.parametrize("script", SCRIPTS)
def test_same_seed_same_eval_csv(script, tmp_path):
    texts = []
    for k in range(2):
        cwd = tmp_path / str(k)
        cwd.mkdir()
        run_script(script, ["--env-id", "simple_speaker_listener_v4", "--seed", "7", "--torch-deterministic", *TINY], cwd)
        with open(os.path.join(run_dir(cwd), "eval.csv")) as f:
            texts.append(f.read())
    assert texts[0] == texts[1]


def test_paper_return_not_logged_where_undefined(tmp_path):
    run_script("matd3.py", ["--env-id", "simple_v3", *TINY], tmp_path)
    rows = read_eval(run_dir(tmp_path))
    assert "paper_return" not in rows[0]
