"""Every script, a table of wrong flags: a one-line message naming the problem, no traceback, no files."""
import glob
import os
import runpy
import subprocess
import sys

import pytest
import torch
from helpers import ROOT, TINY, run_dir, run_script

SCRIPTS = ["maddpg.py", "matd3.py", "matd3_ahd.py"]
COMMON = [
    (["--env-id", "nope"], "--env-id"),
    (["--total-timesteps", "0"], "--total-timesteps"),
    (["--batch-size", "-1"], "--batch-size"),
    (["--buffer-size", "10", "--batch-size", "20"], "--batch-size"),
    (["--tau", "0"], "--tau"),
    (["--tau", "1.5"], "--tau"),
    (["--gamma", "1.1"], "--gamma"),
    (["--learning-starts", "-5"], "--learning-starts"),
    (["--eval-every", "0"], "--eval-every"),
    (["--eval-episodes", "0"], "--eval-episodes"),
    (["--actor-lr", "0"], "--actor-lr"),
    (["--checkpoint-every", "-1"], "--checkpoint-every"),
    (["--threads", "0"], "--threads"),
    (["--eval-only"], "--eval-only"),
    (["--load", "missing.cleanrl_model"], "--load"),
    (["--resume", "missing.pt"], "--resume"),
    (["--seed", "-1"], "--seed"),
    (["--seed", "99999999999"], "--seed"),
    (["--buffer-size", str(10**9)], "--buffer-size"),  # more than any test machine's memory: say how much
    (["--buffer-size", str(10**12)], "--buffer-size"),
    (["--buffer-size", "1000", "--learning-starts", "1000", "--batch-size", "32"], "--learning-starts"),
    (["--actor-lr", "inf"], "--actor-lr"),
    (["--exploration-noise", "nan"], "--exploration-noise"),
    (["--exploration-noise", "inf"], "--exploration-noise"),
    (["--max-grad-norm", "inf"], "--max-grad-norm"),
    (["--exp-name", "../outside"], "--exp-name"),
    (["--exp-name", "a/b"], "--exp-name"),
    (["--total-timesteps", "1.5"], "needs an integer"),
    (["--total-timesteps=2.5e0"], "needs an integer"),
    (["--gamma", "abc"], "needs a number"),
]
MECHANISMS = {
    "maddpg.py": [(["--aep-window", "1"], "--aep-window"), (["--aep-sigma-min", "0.3"], "--aep-sigma-min"),
                  (["--aep-eta-up", "nan"], "--aep-eta-up"), (["--aep-m", "inf"], "--aep-m")],
    "matd3_ahd.py": [
        (["--hsp-clusters", "0"], "--hsp-clusters"),
        (["--hsp-clusters", "2000", "--buffer-size", "1000", "--batch-size", "32"], "--hsp-clusters"),
        (["--aep-sigma-min", "0.3"], "--aep-sigma-min"),
        (["--aep-window", "1"], "--aep-window"),
        (["--ddu-period", "0"], "--ddu-period"),
        (["--ddu-alpha", "1.0"], "--ddu-alpha"),
        (["--ddu-alpha", "0"], "--ddu-alpha"),
        (["--hsp-phi", "-0.1"], "--hsp-phi"),
        (["--hsp-refit-every", "0"], "--hsp-refit-every"),
        (["--hsp-phi", "nan"], "--hsp-phi"),
        (["--hsp-phi", "inf"], "--hsp-phi"),
        (["--ddu-band", "nan"], "--ddu-band"),
        (["--ddu-low", "nan"], "--ddu-low"),
        (["--aep-eta-up", "inf"], "--aep-eta-up"),
        (["--aep-sigma-max", "inf"], "--aep-sigma-max"),
        (["--policy-noise", "nan"], "--policy-noise"),
    ],
    "matd3.py": [(["--policy-frequency", "0"], "--policy-frequency"), (["--noise-clip", "-1"], "--noise-clip"),
                 (["--policy-noise", "inf"], "--policy-noise"), (["--noise-clip", "inf"], "--noise-clip")],
}


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """Real files to feed back: each script's checkpoint and model, copies edited to claim another
    task or other shapes, and a corrupt file."""
    root = tmp_path_factory.mktemp("saved")
    files = {}
    for script in SCRIPTS:
        cwd = root / script
        cwd.mkdir()
        run_script(script, ["--checkpoint-every", "300", "--save-model", *TINY], cwd)
        run = run_dir(cwd)
        files[(script, "checkpoint")] = os.path.join(run, "checkpoint.pt")
        files[(script, "model")] = glob.glob(os.path.join(run, "*.cleanrl_model"))[0]
        for kind, edit in (("other_task", {"env_id": "simple_speaker_listener_v4"}), ("bad_shape", {"obs_dims": [17, 17, 17]})):
            data = torch.load(files[(script, "checkpoint")], weights_only=False)
            data.update(edit)
            files[(script, kind)] = str(root / f"{script}_{kind}.pt")
            torch.save(data, files[(script, kind)])
    corrupt = root / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint at all")
    files["corrupt"] = str(corrupt)
    return files


def run_main(script, argv, cwd, monkeypatch):
    """The script's command line, in this process (no torch import per case); returns the exit message."""
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", [script, *argv])
    with pytest.raises(SystemExit) as exc:
        runpy.run_path(os.path.join(ROOT, script), run_name="__main__")
    return exc.value.code


def check_message(message, expected, cwd):
    assert isinstance(message, str) and message.startswith("error: "), message
    assert "\n" not in message and expected in message, message
    assert os.listdir(cwd) == [], os.listdir(cwd)  # nothing written: no runs/ folder, no partial files


def table(script, saved):
    other = "maddpg.py" if script != "maddpg.py" else "matd3.py"
    return COMMON + MECHANISMS[script] + [
        (["--resume", saved["corrupt"]], "not a model or checkpoint"),
        (["--eval-only", "--load", saved["corrupt"]], "not a model or checkpoint"),
        (["--resume", saved[(other, "checkpoint")]], f"written by {other}"),
        (["--resume", saved[(script, "other_task")]], "written for --env-id simple_speaker_listener_v4"),
        (["--resume", saved[(script, "checkpoint")], "--env-id", "simple_v3"], "written for --env-id simple_spread_v3"),
        (["--resume", saved[(script, "bad_shape")]], "do not match"),
        (["--resume", saved[(script, "model")]], "not a checkpoint"),
        (["--eval-only", "--load", saved[(script, "other_task")]], "written for --env-id simple_speaker_listener_v4"),
        (["--eval-only", "--load", saved[(script, "bad_shape")]], "do not match"),
    ]


@pytest.mark.parametrize("script", SCRIPTS)
def test_bad_flags_exit_with_one_line(script, saved, tmp_path, monkeypatch):
    for k, (argv, expected) in enumerate(table(script, saved)):
        cwd = tmp_path / str(k)
        cwd.mkdir()
        check_message(run_main(script, argv, cwd, monkeypatch), expected, cwd)


@pytest.mark.parametrize("script", SCRIPTS)
def test_bad_input_from_the_shell_prints_no_traceback(script, saved, tmp_path):
    for argv, expected in [(["--env-id", "nope"], "--env-id"), (["--resume", saved["corrupt"]], "not a model")]:
        out = subprocess.run([sys.executable, os.path.join(ROOT, script), *argv], cwd=tmp_path, capture_output=True, text=True)
        assert out.returncode != 0 and "Traceback" not in out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and expected in lines[0], out.stderr
        assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("script", SCRIPTS)
def test_non_finite_loss_stops_with_step_loss_and_finite_checkpoint(script, tmp_path):
    out = run_script(script, [*TINY, "--critic-lr", "1e30", "--max-grad-norm", "1e30"], tmp_path, check=False)
    assert out.returncode != 0 and "Traceback" not in out.stderr
    message = out.stderr.strip().splitlines()[-1]
    assert "non-finite" in message and "at step" in message and ("loss" in message or "td_error" in message), message
    ckpt = torch.load(os.path.join(run_dir(tmp_path), "checkpoint.pt"), weights_only=False)
    for net in ckpt["learner"].values():
        for v in net.values():
            if torch.is_tensor(v):
                assert torch.isfinite(v).all()


# Values of 10**15 (ints) or 1e15 (floats) that a flag deliberately accepts: odd but harmless
# (a long run, no clipping, actions clipped to [-1, 1], sigma capped at --aep-sigma-max, ...).
# --buffer-size accepts it here and is refused by the memory check when the buffer is made.
HUGE_OK = {"checkpoint_every", "total_timesteps", "buffer_size", "actor_lr", "critic_lr", "max_grad_norm",
           "exploration_noise", "exploration_noise_final", "exploration_noise_decay_steps", "policy_frequency",
           "eval_every", "eval_episodes", "policy_noise", "noise_clip", "aep_m", "aep_eta_up", "aep_sigma_max",
           "hsp_kmeans_iters", "hsp_fit_samples", "hsp_refit_every", "ddu_period", "ddu_band", "ddu_low"}


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_numeric_flag_refuses_non_finite_and_out_of_range_values(script):
    """Walk every numeric field of Args: it has a rule, and nan, +-inf, negative and (unless HUGE_OK)
    huge values stop with a one-line message naming exactly that flag."""
    import dataclasses
    import math

    module = runpy.run_path(os.path.join(ROOT, script), run_name="walk")
    Args, validate = module["Args"], module["validate"]
    numeric = [f for f in dataclasses.fields(Args) if f.type in (int, float, "int", "float")]
    assert {f.name for f in numeric} <= set(module["RULES"]), "a numeric flag without a rule"
    for field in numeric:
        is_float = field.type in (float, "float")
        values = [-1e12 if is_float else -10**12]
        values += [math.nan, math.inf, -math.inf] if is_float else []
        values += [] if field.name in HUGE_OK else [1e15 if is_float else 10**15]
        for value in values:
            with pytest.raises(SystemExit) as exc:
                validate(Args(**{field.name: value}))
            message = exc.value.code
            flag = "--" + field.name.replace("_", "-")
            assert isinstance(message, str) and message.startswith("error: ") and "\n" not in message, message
            assert message.startswith(f"error: {flag} "), (field.name, value, message)  # it names the bad flag first
        validate(Args())  # the defaults pass


def test_an_integer_flag_says_how_to_write_one(tmp_path, monkeypatch):
    message = run_main("matd3.py", ["--total-timesteps", "3e2"], tmp_path, monkeypatch)
    assert message == "error: --total-timesteps needs an integer, e.g. 100000, got '3e2'"


# run a script with mpe2.simple_spread_v3 missing, as under mpe2 1.2 (which renamed it simple_spread_v4)
WITHOUT_SPREAD_V3 = """import runpy, sys
class Missing:
    def find_spec(self, name, path=None, target=None):
        if name == "mpe2.simple_spread_v3":
            raise ModuleNotFoundError(f"No module named '{name}'", name=name)
sys.meta_path.insert(0, Missing())
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


@pytest.mark.parametrize("script", SCRIPTS)
def test_an_mpe2_without_the_task_is_one_line(script, tmp_path):
    """mpe2 1.2 renamed simple_spread_v3: a script run against it says so in one line and names the pin."""
    out = subprocess.run([sys.executable, "-c", WITHOUT_SPREAD_V3, os.path.join(ROOT, script), *TINY,
                          "--env-id", "simple_spread_v3"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.strip().startswith("error: --env-id simple_spread_v3: mpe2 ") and "mpe2<1.2" in out.stderr


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_runs_path_that_is_a_file_is_one_line(script, tmp_path):
    (tmp_path / "runs").write_text("not a folder")
    out = run_script(script, TINY, tmp_path, check=False)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.strip().splitlines() == [f"error: cannot make the run folder {tmp_path}/runs/" + out.stderr.split(
        "/runs/", 1)[1].strip()] and "Not a directory" in out.stderr


def test_flags_that_a_mechanism_overrides_get_one_warning_each(capsys):
    module = runpy.run_path(os.path.join(ROOT, "matd3_ahd.py"), run_name="walk")
    module["validate"](module["Args"](policy_frequency=3, aep=False, aep_window=5, exploration_noise=0.3))
    assert sorted(capsys.readouterr().out.splitlines()) == [
        "warning: --aep-window does nothing with --no-aep",
        "warning: --policy-frequency does nothing with DDU on (it sets the actor delay)"]
    module["validate"](module["Args"](exploration_noise=0.3, ddu=False))
    assert capsys.readouterr().out == "warning: --exploration-noise does nothing with AEP on (it sets the noise)\n"
    module = runpy.run_path(os.path.join(ROOT, "maddpg.py"), run_name="walk")
    module["validate"](module["Args"](aep_window=5))
    assert capsys.readouterr().out == "warning: --aep-window does nothing without --aep\n"
