"""End-to-end runs of every script on every paper task, a few hundred steps each."""
import math
import os

import pytest
from helpers import TINY, read_eval, run_dir, run_script, tb_scalars

SCRIPTS = ["maddpg.py", "matd3.py", "matd3_ahd.py"]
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
    if script != "maddpg.py":
        assert "losses/qf2_loss" in scalars
    if script == "matd3_ahd.py":  # all three mechanisms are on by default
        n = len(agents)
        for tag in ([f"aep/noise_std_agent{i}" for i in range(n)] + [f"aep/threshold_agent{i}" for i in range(n)]
                    + [f"hsp/priority_cluster{k}" for k in range(8)] + [f"hsp/size_cluster{k}" for k in range(8)]
                    + ["hsp/is_weight_mean", "ddu/actor_interval", "ddu/td_ewma"]):
            assert tag in scalars and all(math.isfinite(v) for v in scalars[tag]), tag  # no NaN threshold first
    model = os.path.join(run, {"maddpg.py": "maddpg", "matd3.py": "matd3", "matd3_ahd.py": "matd3_ahd"}[script] + ".cleanrl_model")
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


FLAG_SETS = [[a, h, d] for a in ("--aep", "--no-aep") for h in ("--hsp", "--no-hsp") for d in ("--ddu", "--no-ddu")]
# small mechanism windows so that each mechanism acts inside a few hundred steps
FAST_MECHANISMS = ["--aep-window", "10", "--hsp-refit-every", "100", "--hsp-fit-samples", "200", "--ddu-period", "20"]


@pytest.mark.parametrize("flags", FLAG_SETS, ids=lambda f: "_".join(x.strip("-") for x in f))
def test_every_mechanism_combination_runs(flags, tmp_path):
    env_id = "simple_speaker_listener_v4"  # heterogeneous agents; simple_spread runs all-on in the test above
    run_script("matd3_ahd.py", ["--env-id", env_id, *flags, *FAST_MECHANISMS, *TINY], tmp_path)
    run = run_dir(tmp_path)
    on = [f[2:] for f in flags if not f.startswith("--no-")]
    expected_name = "matd3_ahd" if len(on) == 3 else "matd3_" + ("_".join(on) or "none")
    assert f"__{expected_name}__" in os.path.basename(run)  # ablations never collide
    assert len(read_eval(run)) == 2
    scalars = tb_scalars(run)
    for mech, tag in (("aep", "aep/noise_std_agent0"), ("hsp", "hsp/is_weight_mean"), ("ddu", "ddu/actor_interval")):
        assert (tag in scalars) == (mech in on), tag
    if "ddu" in on:
        assert set(scalars["ddu/actor_interval"]) <= {1.0, 2.0, 3.0, 4.0}


def test_matd3_ahd_without_mechanisms_is_matd3(tmp_path):
    """--no-aep --no-hsp --no-ddu gives, seed for seed, the eval.csv of matd3.py."""
    texts = []
    for script, extra in (("matd3.py", []), ("matd3_ahd.py", ["--no-aep", "--no-hsp", "--no-ddu"])):
        cwd = tmp_path / script
        cwd.mkdir()
        run_script(script, ["--env-id", "simple_speaker_listener_v4", "--seed", "3", *extra, *TINY], cwd)
        with open(os.path.join(run_dir(cwd), "eval.csv")) as f:
            texts.append(f.read())
    assert texts[0] == texts[1]


def test_maddpg_aep_logs_noise(tmp_path):
    run_script("maddpg.py", ["--aep", "--aep-window", "10", *TINY], tmp_path)
    run = run_dir(tmp_path)
    assert "__maddpg_aep__" in os.path.basename(run)
    sigma = tb_scalars(run)["aep/noise_std_agent0"]
    assert all(0.05 <= s <= 0.2 for s in sigma) and sigma[-1] < 0.2  # moved from sigma_0 = sigma_max


def test_the_eta_is_measured_once_learning_runs(tmp_path):
    flags = ["--total-timesteps", "300", "--learning-starts", "200", "--batch-size", "32", "--buffer-size", "1000",
             "--eval-every", "150", "--eval-episodes", "1"]
    lines = [x for x in run_script("matd3.py", flags, tmp_path).stdout.splitlines() if x.startswith("step=")]
    assert lines[0].endswith(" ETA=?") and lines[1].endswith(" ETA=0.0min"), lines
