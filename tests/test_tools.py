"""The sweep runner (tools/sweep.py) and the report tool (tools/report.py) on tiny synthetic sweeps."""
import csv
import json
import os
import sys

import numpy as np
import pytest
from helpers import ROOT, TINY

sys.path.insert(0, os.path.join(ROOT, "tools"))
import report  # noqa: E402
import sweep  # noqa: E402


def write_sweep(tmp_path, seeds):
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps({"out": str(tmp_path / "out"), "algorithms": {"matd3": ["matd3.py"]},
                                "env_ids": ["simple_speaker_listener_v4"], "seeds": seeds, "flags": TINY}))
    return str(path)


def test_sweep_runs_resumes_and_reruns_interrupted(tmp_path, capsys):
    path = write_sweep(tmp_path, [1])
    assert sweep.main([path, "--workers", "1"]) == 0
    seed1 = tmp_path / "out" / "simple_speaker_listener_v4" / "matd3" / "seed1"
    assert (seed1 / "DONE").exists() and (seed1 / "flags.json").exists()
    assert "--seed" in json.loads((seed1 / "flags.json").read_text())["command"]
    done_mtime = (seed1 / "DONE").stat().st_mtime_ns
    # seed 2 was "interrupted": a folder with partial output and no DONE
    path = write_sweep(tmp_path, [1, 2])
    seed2 = tmp_path / "out" / "simple_speaker_listener_v4" / "matd3" / "seed2"
    (seed2 / "runs" / "stale").mkdir(parents=True)
    capsys.readouterr()
    assert sweep.main([path, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "1 finished, 1 to run" in out and "--seed 2" in out and "--seed 1 " not in out
    assert sweep.main([path, "--workers", "2"]) == 0
    assert (seed2 / "DONE").exists() and not (seed2 / "runs" / "stale").exists()  # restarted from scratch
    assert (seed1 / "DONE").stat().st_mtime_ns == done_mtime  # the finished run was skipped
    runs = report.load_runs([str(tmp_path / "out")])
    assert len(runs[("simple_speaker_listener_v4", "matd3")]) == 2


def fake_run(root, env, label, seed, returns, paper=True, noise=None):
    run = root / env / label / f"seed{seed}"
    (run / "runs" / "x").mkdir(parents=True)
    with open(run / "runs" / "x" / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["global_step", "team_return"] + (["paper_return"] if paper else []))
        for k, r in enumerate(returns):
            w.writerow([1000 * (k + 1), r] + ([2 * r - 75] if paper else []))
    if noise is not None:
        with open(run / "mechanisms.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["global_step", "tag", "value"])
            for k, v in enumerate(noise):
                w.writerow([100 * k, "aep/noise_std_agent0", v])
    (run / "DONE").write_text("1 s\n")


def test_report_numbers_match_hand_computation(tmp_path):
    env = "simple_spread_v3"
    a1 = [-60, -50, -40, -30, -20, -10, -10, -10, -12, -8]  # last 20%: [-12, -8]
    a2 = [-70, -60, -50, -40, -30, -20, -20, -20, -22, -18]
    b1 = [-80, -70, -60, -50, -40, -30, -30, -30, -32, -28]
    b2 = [-90, -80, -70, -60, -50, -40, -40, -40, -42, -38]
    fake_run(tmp_path, env, "matd3_ahd", 1, a1, noise=[0.2, 0.15, 0.1])
    fake_run(tmp_path, env, "matd3_ahd", 2, a2, noise=[0.2, 0.18, 0.12])
    fake_run(tmp_path, env, "matd3", 1, b1)
    fake_run(tmp_path, env, "matd3", 2, b2)
    assert report.final_performance(np.array(a1, float)) == pytest.approx(-10.0)
    assert report.final_std(np.array(a1, float)) == pytest.approx(2.0)
    assert report.best_smoothed(np.array(a1, float)) == pytest.approx(np.mean(a1))  # 10 evaluations: one window
    # windows of 10 over a period-4 sequence: sums 38, 39, 42, 41, ...; the best is (2+8+1+5)*2+2+8 = 42
    assert report.best_smoothed(np.array([1.0, 5.0, 2.0, 8.0] * 5)) == pytest.approx(4.2)
    runs = report.load_runs([str(tmp_path)])
    table = report.summarise(runs, "team_return")
    vals, mean, std, ci = table[(env, "matd3_ahd")]["final"]
    np.testing.assert_allclose(vals, [-10.0, -20.0])
    assert mean == pytest.approx(-15.0) and std == pytest.approx(np.std([-10, -20], ddof=1))
    assert ci[0] <= mean <= ci[1] and ci[0] >= -20.0 and ci[1] <= -10.0
    point, ci = report.relative_improvement([-10.0, -20.0], [-30.0, -40.0])
    assert point == pytest.approx(100 * (-15 - -35) / 35)  # +57.1%: the paper's percent of |baseline|
    assert ci[0] <= point <= ci[1]
    paper = report.summarise(runs, "paper_return")
    assert paper[(env, "matd3")]["final"][1] == pytest.approx(2 * -35.0 - 75)
    path = report.write_report([str(tmp_path)], str(tmp_path / "rep"))
    text = open(path).read()
    assert "+57.1%" in text and "-132.79" in text  # ours and the paper's Table 9 value
    for fig in ("curves_team_return.png", "curves_paper_return.png", "aep_noise.png"):
        with open(tmp_path / "rep" / fig, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_report_without_runs_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no finished runs"):
        report.write_report([str(tmp_path)], str(tmp_path / "rep"))
