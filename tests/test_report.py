"""The report tool (tools/report.py) on tiny synthetic sweeps: its statistics against hand computations."""
import csv
import json
import math
import os
import re
import sys

import numpy as np
import pytest
from helpers import ROOT

sys.path.insert(0, os.path.join(ROOT, "tools"))
import report  # noqa: E402

# t(0.975, 2) from a table, so that the n = 3 checks do not lean on scipy's own t
T975 = {2: 4.302652729749464, 4: 2.7764451051977987}  # t(0.975, dof)


def fake_run(root, env, label, seed, returns, paper=True, noise=None, mech=None, command=None):
    """mech: extra mechanisms.csv rows (global_step, tag, value); command: flags.json's command line."""
    run = root / env / label / f"seed{seed}"
    (run / "runs" / "x").mkdir(parents=True)
    with open(run / "runs" / "x" / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["global_step", "team_return"] + (["paper_return"] if paper else []))
        for k, r in enumerate(returns):
            w.writerow([1000 * (k + 1), r] + ([2 * r - 75] if paper else []))
    if noise is not None or mech is not None:
        with open(run / "mechanisms.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["global_step", "tag", "value"])
            for k, v in enumerate(noise or []):
                w.writerow([100 * k, "aep/noise_std_agent0", v])
            w.writerows(mech or [])
    if command is not None:
        (run / "flags.json").write_text(json.dumps({"command": command}))
    (run / "DONE").write_text("1 s\n")


def flat_run(root, env, label, seed, final):
    """A run whose final performance (mean of the last 20% of its 10 evaluations) is exactly `final`."""
    fake_run(root, env, label, seed, [final - 30.0] * 8 + [final - 1.0, final + 1.0], paper=False)


def report_text(root):
    with open(report.write_report([str(root)], str(root / "rep"))) as f:
        return f.read()


def test_report_numbers_match_hand_computation(tmp_path):
    env = "simple_spread_v3"
    a1 = [-60, -50, -40, -30, -20, -10, -10, -10, -12, -8]  # last 20%: [-12, -8]
    a2 = [-70, -60, -50, -40, -30, -20, -20, -20, -22, -18]
    a3 = [-75, -65, -55, -45, -35, -25, -25, -25, -27, -23]
    b1 = [-80, -70, -60, -50, -40, -30, -30, -30, -32, -28]
    b2 = [-90, -80, -70, -60, -50, -40, -40, -40, -42, -38]
    fake_run(tmp_path, env, "matd3_ahd", 1, a1, noise=[0.2, 0.15, 0.1])
    fake_run(tmp_path, env, "matd3_ahd", 2, a2, noise=[0.2, 0.18, 0.12])
    fake_run(tmp_path, env, "matd3_ahd", 3, a3, noise=[0.2, 0.17, 0.11])
    fake_run(tmp_path, env, "matd3", 1, b1)
    fake_run(tmp_path, env, "matd3", 2, b2)
    assert report.final_performance(np.array(a1, float)) == pytest.approx(-10.0)
    assert report.final_std(np.array(a1, float)) == pytest.approx(2.0)
    assert report.best_smoothed(np.array(a1, float)) == pytest.approx(np.mean(a1))  # 10 evaluations: one window
    # windows of 10 over a period-4 sequence: sums 38, 39, 42, 41, ...; the best is (2+8+1+5)*2+2+8 = 42
    assert report.best_smoothed(np.array([1.0, 5.0, 2.0, 8.0] * 5)) == pytest.approx(4.2)
    runs = report.load_runs([str(tmp_path)])
    table = report.summarise(runs, "team_return")
    s = table[(env, "matd3_ahd")]["final"]
    np.testing.assert_allclose(s["values"], [-10.0, -20.0, -25.0])
    assert s["seeds"] == ["seed1", "seed2", "seed3"]
    # Student-t by hand: half-width t(0.975, 2) * s / sqrt(3), s the sample std (n - 1)
    mean = -55.0 / 3
    sd = math.sqrt(((-10 - mean) ** 2 + (-20 - mean) ** 2 + (-25 - mean) ** 2) / 2)
    half = T975[2] * sd / math.sqrt(3)
    assert s["mean"] == pytest.approx(mean) and s["std"] == pytest.approx(sd)
    assert s["method"] == "t"
    np.testing.assert_allclose(s["ci"], [mean - half, mean + half], rtol=1e-9)
    # the paper's relative improvement, its Welch interval divided by |mean B|
    a, b = [-10.0, -20.0, -25.0], [-30.0, -40.0]
    point, ci, method = report.relative_improvement(a, b)
    assert point == pytest.approx(100 * (mean - -35) / 35) and method == "welch"
    diff, dci, dmethod, dof = report.difference(a, b)
    va, vb = sd**2 / 3, 50.0 / 2  # var(b, ddof=1) = 50
    dof_hand = (va + vb) ** 2 / (va**2 / 2 + vb**2 / 1)
    assert diff == pytest.approx(mean + 35) and dof == pytest.approx(dof_hand) and dmethod == "welch"
    from scipy import stats

    t = stats.t.ppf(0.975, dof_hand)
    np.testing.assert_allclose(dci, [diff - t * math.sqrt(va + vb), diff + t * math.sqrt(va + vb)], rtol=1e-9)
    np.testing.assert_allclose(ci, [100 * dci[0] / 35, 100 * dci[1] / 35], rtol=1e-9)
    assert ci[0] <= point <= ci[1]
    paper = report.summarise(runs, "paper_return")
    assert paper[(env, "matd3")]["final"]["mean"] == pytest.approx(2 * -35.0 - 75)
    text = report_text(tmp_path)
    assert f"{point:+.1f}%" in text and "-132.79" in text  # ours and the paper's Table 9 value
    assert f"{mean:.2f} +- {sd:.2f} | [{mean - half:.2f}, {mean + half:.2f}] | s1 -10.00, s2 -20.00, s3 -25.00 |" in text
    assert "95% Student-t interval over seeds (n = 2 and 3)" in text
    assert "95% Welch t-interval of mean A - mean B" in text and f"(dof {dof_hand:.1f})" in text
    assert "percentile bootstrap over seeds" not in text  # no group has 10 runs
    for fig in ("curves_team_return.png", "curves_paper_return.png", "curves_raw_team_return.png", "aep_noise.png"):
        with open(tmp_path / "rep" / fig, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_t_interval_by_hand():
    x = [-12.6, -13.5, -13.0]
    m, s = np.mean(x), np.std(x, ddof=1)
    low, high = report.t_interval(x)
    assert low == pytest.approx(m - T975[2] * s / math.sqrt(3)) and high == pytest.approx(m + T975[2] * s / math.sqrt(3))
    assert all(math.isnan(v) for v in report.t_interval([1.0]))
    assert report.mean_interval([1.0])[1] == "none"


def test_bootstrap_only_from_ten_seeds(tmp_path):
    rng = np.random.default_rng(1)
    nine, ten = rng.normal(size=9), rng.normal(size=10)
    assert report.mean_interval(nine) == (report.t_interval(nine), "t")
    ci, method = report.mean_interval(ten)
    assert method == "bootstrap" and ci != report.t_interval(ten) and ci[0] < ten.mean() < ci[1]
    assert report.relative_improvement(ten - 5, nine - 5)[2] == "welch"  # one group under 10: Welch
    assert report.relative_improvement(ten - 5, ten[::-1] - 6)[2] == "bootstrap"
    env = "simple_speaker_listener_v4"
    for seed in range(1, 11):
        flat_run(tmp_path, env, "matd3", seed, -13.0 + 0.1 * seed)
    for seed in range(1, 4):
        flat_run(tmp_path, env, "maddpg", seed, -16.0 + 0.2 * seed)
    text = report_text(tmp_path)
    assert "95% Student-t interval over seeds (n = 3)" in text
    assert "95% percentile bootstrap over seeds (n = 10; used only with at least 10 runs" in text
    assert "Welch t-interval" in text and "two-sample 95% percentile bootstrap" not in text  # 3 vs 10 seeds: Welch
    assert "shaded, at each evaluation: 95% Student-t interval over seeds (n = 3); 95% percentile bootstrap" in text
    # per-seed values in seed order, seed10 last
    assert "s1 -12.90, s2 -12.80, s3 -12.70, s4 -12.60, s5 -12.50, s6 -12.40, s7 -12.30, s8 -12.20, s9 -12.10, s10 -12.00 |" in text


def test_one_seed_and_one_task_wording(tmp_path, monkeypatch):
    env = "simple_spread_v3"
    flat_run(tmp_path, env, "matd3", 1, -50.0)
    flat_run(tmp_path, env, "maddpg", 1, -60.0)
    flat_run(tmp_path, env, "maddpg", 2, -62.0)
    legends = []
    original = report.save

    def spy(fig, path):
        legends.extend(t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts())
        original(fig, path)

    monkeypatch.setattr(report, "save", spy)
    text = report_text(tmp_path)
    assert "matd3 (1 seed)" in legends and "maddpg (2 seeds)" in legends
    assert not re.search(r"\b1 (seeds|tasks|runs)\b", text + " ".join(legends))
    assert "| simple_spread_v3 | matd3 | 1 | -50.00 (one seed) | n/a | s1 -50.00 |" in text
    assert "rows with one seed: no std and no interval" in text
    assert "| matd3 | 1 run, 1 task | " in text and "| maddpg | 2 runs, 1 task | " in text
    assert report.plural(1, "seed") == "1 seed" and report.plural(0, "task") == "0 tasks"
    assert report.plural(2, "task") == "2 tasks"


def test_normalised_iqm_by_hand(tmp_path):
    refs = report.REFERENCES
    # two tasks, 3 and 4 seeds: normalised scores by hand, then the IQM of all 7 together
    finals = {"simple_spread_v3": [-50.0, -55.0, -60.0], "simple_speaker_listener_v4": [-13.0, -15.0, -20.0, -30.0]}
    scores = []
    for env, xs in finals.items():
        r, b = refs[env]["random"][0], refs[env]["best"][0]
        scores += [(x - r) / (b - r) for x in xs]
        for seed, x in enumerate(xs, 1):
            flat_run(tmp_path, env, "matd3", seed, x)
    np.testing.assert_allclose(report.normalised_score(finals["simple_spread_v3"], "simple_spread_v3"), scores[:3])
    ordered = sorted(scores)
    iqm_hand = np.mean(ordered[1:-1])  # trim int(0.25 * 7) = 1 from each end
    groups = [report.normalised_score(xs, env) for env, xs in finals.items()]
    point, (low, high) = report.stratified_bootstrap_iqm(groups)
    assert point == pytest.approx(iqm_hand)
    assert low <= point <= high and low >= min(scores) and high <= max(scores) and low < high
    # stratified: every resample redraws within each task, so tasks whose runs agree leave no spread at all
    # (a pooled resample of [0, 0, 1, 1] would give IQMs from 0 to 1)
    assert report.stratified_bootstrap_iqm([np.zeros(2), np.ones(2)]) == (0.5, (0.5, 0.5))
    text = report_text(tmp_path)
    assert f"| matd3 | 7 runs, 2 tasks | {iqm_hand:.2f} [{low:.2f}, {high:.2f}] |" in text
    assert "stratified percentile bootstrap" in text and "fewer than 10 runs" in text
    assert f"| simple_spread_v3 | {refs['simple_spread_v3']['random'][0]:.2f} |" in text  # the references are named


def test_task_without_references_is_left_out(tmp_path):
    flat_run(tmp_path, "made_up_task", "matd3", 1, -5.0)
    flat_run(tmp_path, "simple_spread_v3", "matd3", 1, -50.0)
    text = report_text(tmp_path)
    assert "Left out, no references: made_up_task." in text


def test_random_reference_reproduces_its_procedure():
    env = "simple_speaker_listener_v4"
    assert report.measure_random_reference(env, episodes=1000, seed=0) == pytest.approx(report.REFERENCES[env]["random"][0], abs=5e-3)


def test_report_without_runs_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no finished runs"):
        report.write_report([str(tmp_path)], str(tmp_path / "rep"))


# every paper cell by hand, from the text of Tables 6-10 (minus signs of Tables 6 and 10 restored)
PAPER_CELLS = {
    "simple_speaker_listener_v4": {"best": {"matd3_aep": "-10.37 (T6)", "maddpg_aep": "-11.78 (T6)",
                                            "matd3_ddu": "-10.13 (T8)", "matd3_ahd": "-10.27 (T9)",
                                            "matd3": "-10.03 (T9)", "maddpg": "-12.49 (T9)"},
                                   "std": {"matd3_hsp": "4.06 (T7)", "matd3": "4.27 (T7)", "maddpg": "4.84 (T7)"},
                                   "final": {"matd3_ahd": "-9.87 +- 1.15 (T10)", "matd3": "-9.32 +- 0.65 (T10)",
                                             "maddpg": "-12.03 +- 1.57 (T10)"}},
    "simple_spread_v3": {"best": {"matd3_aep": "-136.48 (T6)", "maddpg_aep": "-165.95 (T6)",
                                  "matd3_ddu": "-137.00 (T8)", "matd3_ahd": "-132.79 (T9)",
                                  "matd3": "-140.41 (T9)", "maddpg": "-177.94 (T9)"},
                         "std": {"matd3_hsp": "13.78 (T7)", "matd3": "14.27 (T7)", "maddpg": "17.61 (T7)"},
                         "final": {"matd3_ahd": "-82.33 +- 2.12 (T10)", "matd3": "-73.76 +- 2.97 (T10)",
                                   "maddpg": "-85.32 +- 2.39 (T10)"}},
    "simple_spread_multigoal": {"best": {"matd3_aep": "-73.57 (T6)", "maddpg_aep": "-95.21 (T6)",
                                         "matd3_ddu": "-73.78 (T8)", "matd3_ahd": "-70.65 (T9)",
                                         "matd3": "-76.08 (T9)", "maddpg": "-94.16 (T9)"},
                                "std": {"matd3_hsp": "17.99 (T7)", "matd3": "19.33 (T7)", "maddpg": "19.25 (T7)"},
                                "final": {"matd3_ahd": "-82.34 +- 2.12 (T10)", "matd3": "-73.76 +- 2.97 (T10)",
                                          "maddpg": "-85.32 +- 2.39 (T10)"}},
}
LABELS = ("matd3_aep", "maddpg_aep", "matd3_hsp", "matd3_ddu", "matd3_ahd", "matd3", "maddpg", "matd3_hsp_beta1")


def paper_table_rows(text, metric):
    """{label: row} of the paper_return table of one metric."""
    part = text[text.index(f"| {metric}: mean", text.index("## paper_return")):]
    return part[: part.index("\n\n")].splitlines()


@pytest.mark.parametrize("env", sorted(PAPER_CELLS))
def test_paper_numbers_stand_beside_the_ablations(tmp_path, env):
    for label in LABELS:  # matd3_hsp_beta1: a variant the paper has no number for
        fake_run(tmp_path, env, label, 1, [-20.0] * 10)
    text = report_text(tmp_path)
    for metric, key, header in (("best smoothed", "best", "paper (Tables 6, 8, 9)"),
                                ("last-20% std", "std", "paper (Table 7)"),
                                ("final", "final", "paper, mean +- std (Table 10)")):
        lines = paper_table_rows(text, metric)
        assert lines[0].endswith(f"| {header} |")
        rows = {line.split(" | ")[1]: line for line in lines[2:]}
        assert set(rows) == set(LABELS)
        for label in LABELS:
            assert rows[label].endswith(f"| {PAPER_CELLS[env][key].get(label, 'n/a')} |"), (metric, label)
    # team_return tables carry no paper column: the paper reports on its own scale only
    team = text[text.index("## team_return"):text.index("## paper_return")]
    assert "(T9)" not in team and "Table" not in team.split("\n\n")[1].splitlines()[0]


def test_ddu_interval_shares_by_hand(tmp_path):
    env = "simple_spread_v3"
    intervals = [1, 1, 2, 4, 1, 2, 3, 1]  # shares 4/8, 2/8, 1/8, 1/8; mean 15/8
    mech = [(100 * (k + 1), "ddu/actor_interval", v) for k, v in enumerate(intervals)]
    fake_run(tmp_path, env, "matd3_ddu", 1, [-50.0] * 5, mech=mech)
    fake_run(tmp_path, env, "matd3_ddu", 2, [-50.0] * 5, mech=[(100, "ddu/actor_interval", 2.0)])
    fake_run(tmp_path, env, "matd3", 1, [-50.0] * 5)  # no DDU: no row
    runs = report.load_runs([str(tmp_path)])
    d = report.ddu_shares(runs[(env, "matd3_ddu")][0])
    np.testing.assert_allclose(d["shares"], [0.5, 0.25, 0.125, 0.125])
    assert d["other"] == 0 and d["mean"] == pytest.approx(15 / 8)
    assert report.ddu_shares(runs[(env, "matd3")][0]) is None
    text = report_text(tmp_path)
    section = text[text.index("## DDU: the actor interval"):]
    assert f"| {env} | matd3_ddu | seed1 | 50.0% | 25.0% | 12.5% | 12.5% | 1.88 |" in section
    assert f"| {env} | matd3_ddu | seed2 | 0.0% | 100.0% | 0.0% | 0.0% | 2.00 |" in section
    assert "| matd3 |" not in section and "other" not in section
    with open(tmp_path / "rep" / "ddu_intervals.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_no_ddu_section_without_ddu_data(tmp_path):
    flat_run(tmp_path, "simple_spread_v3", "matd3", 1, -50.0)
    text = report_text(tmp_path)
    assert "## DDU" not in text and not (tmp_path / "rep" / "ddu_intervals.png").exists()


def test_baselines_flag_compares_with_any_label(tmp_path):
    import subprocess

    env = "simple_speaker_listener_v4"
    flat_run(tmp_path, env, "matd3_ahd", 1, -20.0)
    flat_run(tmp_path, env, "matd3_ahd", 2, -22.0)
    flat_run(tmp_path, env, "matd3_ahd_beta1", 1, -15.0)
    flat_run(tmp_path, env, "matd3_ahd_beta1", 2, -17.0)
    with open(report.write_report([str(tmp_path)], str(tmp_path / "rep"), ("matd3_ahd",))) as f:
        text = f.read()
    assert "vs matd3_ahd: relative [95% CI]" in text and "vs maddpg" not in text
    row = next(line for line in text.splitlines() if line.startswith(f"| {env} | matd3_ahd_beta1 | +"))
    assert row.startswith(f"| {env} | matd3_ahd_beta1 | +{100 * 5 / 21:.1f}% ") and "| +5.00 " in row
    tool = os.path.join(ROOT, "tools", "report.py")
    # the default baselines need not exist (empty cells); a named one must
    ok = subprocess.run([sys.executable, tool, str(tmp_path), "--out", str(tmp_path / "r")], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    none = subprocess.run([sys.executable, tool, str(empty), "--out", str(tmp_path / "r"), "--baselines", "matd3"],
                          capture_output=True, text=True)
    assert none.returncode != 0 and "no finished runs (DONE)" in none.stderr
    bad = subprocess.run([sys.executable, tool, str(tmp_path), "--out", str(tmp_path / "r"), "--baselines", "nope"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and bad.stderr.strip().splitlines() == [
        f"error: --baselines: no finished runs labelled nope under {tmp_path}"]


def nav_run(root, env, label, seed, success):
    """A robot-task run: eval.csv with team_return and the episode metrics; success per evaluation."""
    run = root / env / label / f"seed{seed}"
    (run / "runs" / "x").mkdir(parents=True)
    with open(run / "runs" / "x" / "eval.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["global_step", "team_return", "success_rate", "collision_rate", "arrivals", "steps"])
        for k, s in enumerate(success):
            w.writerow([1000 * (k + 1), 10 * s, s, 1 - s, 3 * s, 100])
    (run / "DONE").write_text("1 s\n")


def test_episode_metrics_beside_the_reference_policies(tmp_path):
    env = "multi_robot_nav_obstacles"
    nav_run(tmp_path, env, "matd3", 1, [0.0] * 8 + [0.6, 0.8])  # final: mean of the last 2 = 0.7
    nav_run(tmp_path, env, "matd3", 2, [0.0] * 8 + [0.4, 0.6])  # 0.5
    nav_run(tmp_path, env, "matd3", 3, [0.0] * 8 + [0.2, 0.4])  # 0.3
    run = report.load_runs([str(tmp_path)])[(env, "matd3")][0]
    # the env's own "steps" (episode length) must not replace the env steps of the evaluations
    np.testing.assert_array_equal(run["steps"], 1000 * np.arange(1, 11))
    np.testing.assert_array_equal(run["episode_steps"], [100] * 10)
    text = report_text(tmp_path)
    section = text[text.index("## Episode metrics"):]
    half = T975[2] * 0.2 / math.sqrt(3)
    assert (f"| {env} | matd3 | 3 | 0.50 +- 0.20 | [{0.5 - half:.2f}, {0.5 + half:.2f}] | s1 0.70, s2 0.50, s3 0.30 "
            "| 0.00 | 0.90 |") in section
    assert "| final success_rate: mean +- std | 95% CI | per seed | random policy | scripted policy |" in section
    collision = section[section.index("final collision_rate"):]
    assert f"| {env} | matd3 | 3 | 0.50 +- 0.20 | [{0.5 - half:.2f}, {0.5 + half:.2f}] | s1 0.30, s2 0.50, s3 0.70 | 1.00 | 0.00 |" in collision
    arrivals = section[section.index("final arrivals"):]
    assert f"| {env} | matd3 | 3 | 1.50 +- 0.60 | [{1.5 - 3 * half:.2f}, {1.5 + 3 * half:.2f}] | s1 2.10, s2 1.50, s3 0.90 | 0.01 | 2.86 |" in arrivals
    assert "final steps" not in section and "final episode_steps" not in section
    for metric in report.EPISODE_METRICS:
        with open(tmp_path / "rep" / f"curves_{metric}.png", "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_no_episode_metrics_section_on_the_mpe_tasks(tmp_path):
    flat_run(tmp_path, "simple_spread_v3", "matd3", 1, -50.0)
    assert "## Episode metrics" not in report_text(tmp_path)


def test_ddu_interval_outside_table_3_gets_its_own_column(tmp_path):
    mech = [(100 * (k + 1), "ddu/actor_interval", v) for k, v in enumerate([1, 6, 6, 2])]
    fake_run(tmp_path, "simple_spread_v3", "matd3_ddu", 1, [-50.0] * 5, mech=mech)
    section = report_text(tmp_path).split("## DDU: the actor interval")[1]
    assert "| I = 4 | other | mean I |" in section
    assert "| seed1 | 25.0% | 25.0% | 0.0% | 0.0% | 50.0% | 3.75 |" in section


def test_nav_references_are_the_readme_table():
    """The reference lines drawn beside the robot runs are docs/envs.md's measured table, not a drifted copy."""
    rows = {}
    names = {"empty": "multi_robot_nav", "obstacles": "multi_robot_nav_obstacles"}
    with open(os.path.join(ROOT, "docs", "envs.md")) as f:
        for line in f:
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if len(cells) == 6 and cells[0] in names and cells[2][:1].isdigit():
                policy = "random" if cells[1].startswith("uniform random") else "scripted"
                rows.setdefault(names[cells[0]], {})[policy] = dict(zip(report.EPISODE_METRICS, map(float, cells[2:5])))
    assert rows == report.NAV_REFERENCES


def test_trailing_mean_by_hand():
    """The episode-metric curves' smoothing: the mean of each value and the window - 1 before it."""
    np.testing.assert_allclose(report.trailing_mean([0, 1, 0, 1, 1], 3), [0, 0.5, 1 / 3, 2 / 3, 2 / 3])
    np.testing.assert_allclose(report.trailing_mean([2.0, 4.0], 1), [2.0, 4.0])  # window 1: unchanged


def test_env_step_axes_are_in_scientific_notation(tmp_path):
    """An env-steps axis up to 4e5 gets its power of ten once at the axis end, not six digits per tick."""
    fig, axes = report.panels(2, 3)
    for ax, xlabel in zip(axes, ("env steps", "interval")):
        ax.plot([0, 400_000], [0, 1], label="a")
        report.finish(ax, "t", xlabel, "y")
    report.save(fig, str(tmp_path / "f.png"))
    steps, other = (ax.xaxis.get_offset_text().get_text() for ax in axes)
    assert "10^{5}" in steps or steps == "1e5", steps
    assert other == ""  # other axes keep their own tick labels


def test_episode_metric_intervals_stay_in_range_and_differences_by_hand(tmp_path):
    """Rates near 1 over 3 seeds: the t-interval is cut at 1 (and arrivals at 3 robots); MATD3_AHD - MATD3 is the
    Welch interval of the two groups' final values."""
    env = "multi_robot_nav"
    for seed, last in zip((1, 2, 3), (1.0, 0.9, 0.8)):
        nav_run(tmp_path, env, "matd3", seed, [0.0] * 8 + [last, last])
    for seed, last in zip((1, 2, 3), (0.6, 0.7, 0.5)):
        nav_run(tmp_path, env, "matd3_ahd", seed, [0.0] * 8 + [last, last])
    text = report_text(tmp_path)
    section = text[text.index("## Episode metrics"):text.index("final collision_rate")]
    half = T975[2] * 0.1 / math.sqrt(3)  # 0.25: 0.90 + 0.25 > 1
    assert f"| {env} | matd3 | 3 | 0.90 +- 0.10 | [{0.9 - half:.2f}, 1.00] | s1 1.00, s2 0.90, s3 0.80 |" in section
    assert f"| {env} | matd3_ahd | 3 | 0.60 +- 0.10 | [{0.6 - half:.2f}, {0.6 + half:.2f}] |" in section
    diff, (lo, hi), dof = report.welch([0.6, 0.7, 0.5], [1.0, 0.9, 0.8])
    se = math.sqrt(0.01 / 3 + 0.01 / 3)  # by hand: equal variances, dof = 4
    assert dof == pytest.approx(4.0) and hi - diff == pytest.approx(T975[4] * se)
    assert f"| -0.300 [{lo:.3f}, {hi:.3f}] (dof 4.0) |" in section
    assert "Intervals are cut to what success_rate can be, [0, 1]." in section
    # a difference of two rates is cut to [-1, 1]: 0.43 +- 0.93 over 3 seeds, against a constant 0
    for seed, last in zip((1, 2, 3), (0.0, 0.0, 0.0)):
        nav_run(tmp_path / "wide", env, "matd3", seed, [0.0] * 8 + [last, last])
    for seed, last in zip((1, 2, 3), (0.65, 0.0, 0.65)):
        nav_run(tmp_path / "wide", env, "matd3_ahd", seed, [0.0] * 8 + [last, last])
    wide = report_text(tmp_path / "wide")
    assert "| multi_robot_nav | matd3_ahd | n/a (B = 0) | +4.33" in wide  # team_return: no relative change from 0
    wide = wide[wide.index("## Episode metrics"):wide.index("final collision_rate")]
    mean, sd = 1.3 / 3, float(np.std([0.65, 0.0, 0.65], ddof=1))  # the other group has no spread: dof 2
    assert f"| +0.433 [{mean - T975[2] * sd / math.sqrt(3):.3f}, 1.000] (dof 2.0) |" in wide, wide
    arrivals = text[text.index("final arrivals"):]
    assert f"| {env} | matd3 | 3 | 2.70 +- 0.30 | [{2.7 - 3 * half:.2f}, 3.00] |" in arrivals


def test_no_improvement_table_without_a_baseline_beside_an_algorithm(tmp_path):
    """A first stage-2 run alone (one baseline, nothing to hold it against): one line says so, no empty table."""
    flat_run(tmp_path, "simple_speaker_listener_v4", "maddpg", 1, -16.0)
    text = report_text(tmp_path)
    assert "over the baselines (matd3, maddpg): none yet, no task has runs of an algorithm and of a baseline" in text
    assert "| task | algorithm | vs matd3" not in text


def improvement_rows(text, scale, metric):
    """{label: row cells} of the improvement table of `metric` on `scale`."""
    section = text[text.index(f"## {scale}"):]
    start = section.index(f"of the {metric} {scale} over the baselines")
    block = section[start:].split("\n\n")[1].splitlines()
    return {line.split(" | ")[1]: [c.strip() for c in line.strip("|").split("|")] for line in block[2:]}


def test_best_smoothed_and_std_are_compared_with_the_baselines_by_hand(tmp_path):
    """Tables 6-8 claim gains in best returns and in steadiness (std), not only in final returns: the report
    compares each metric with the baselines, by the same formula and Welch interval as the final return."""
    env = "simple_spread_v3"

    def run(label, seed, level, d):  # 20 evaluations: a plateau at level + 4 mid-run, then the last 20% (4) at
        # level, level, level - d, level + d. So best smoothed = level + 4, final = level, last-20% std = d / sqrt(2)
        fake_run(tmp_path, env, label, seed, [level - 30] * 6 + [level + 4] * 10 + [level, level, level - d, level + d])

    for seed, (level, d) in enumerate([(-20.0, 1.0), (-22.0, 2.0), (-27.0, 3.0)], 1):
        run("matd3_hsp", seed, level, d)
    for seed, (level, d) in enumerate([(-30.0, 2.0), (-40.0, 4.0)], 1):
        run("matd3", seed, level, d)
    text = report_text(tmp_path)
    from scipy import stats

    r2 = math.sqrt(2)
    for metric, a, b, point in (("final", [-20, -22, -27], [-30, -40], "+34.3%"),  # (-23 + 35) / 35
                                ("best smoothed", [-16, -18, -23], [-26, -36], "+38.7%"),  # (-19 + 31) / 31
                                ("last-20% std", [1 / r2, 2 / r2, 3 / r2], [2 / r2, 4 / r2], "-33.3%")):  # (2 - 3) / 3
        a, b = np.array(a, float), np.array(b, float)
        va, vb = a.var(ddof=1) / 3, b.var(ddof=1) / 2  # Welch by hand
        dof = (va + vb) ** 2 / (va**2 / 2 + vb**2 / 1)
        diff, half = a.mean() - b.mean(), stats.t.ppf(0.975, dof) * math.sqrt(va + vb)
        scale = 100 / abs(b.mean())
        row = improvement_rows(text, "team_return", metric)["matd3_hsp"]
        assert row[2] == f"{point} [{(diff - half) * scale:.1f}, {(diff + half) * scale:.1f}]", metric
        assert row[3] == f"{diff:+.2f} [{diff - half:.2f}, {diff + half:.2f}] (dof {dof:.1f})", metric
    assert "negative: a steadier run than the baseline's" in text
    # on the paper's scale (spread: 2 * team_return - 75) the best smoothed compares as the paper's Tables 6 and 8 do:
    # A -107, -111, -121 (mean -113) against B -127, -147 (mean -137): +17.5%
    assert improvement_rows(text, "paper_return", "best smoothed")["matd3_hsp"][2].startswith("+17.5% ")


def test_table10_form_puts_the_std_over_time_beside_the_paper(tmp_path):
    """Under the over-time reading of Table 10's +- (one of two, docs/reading.md section 13), the report's row of
    Table 10's form pairs the final return with the std of the same evaluations (over time), each averaged over
    seeds, not the std over seeds."""
    env = "simple_spread_v3"
    # 20 evaluations, the last 20% (4) at level, level, level - d, level + d: final = level and last-20% std =
    # d / sqrt(2) on team_return; on the paper's scale (2 * team_return - 75): 2 * level - 75 and d * sqrt(2)
    for seed, (level, d) in enumerate([(-20.0, 1.0), (-22.0, 2.0), (-27.0, 3.0)], 1):
        fake_run(tmp_path, env, "matd3", seed, [level - 30] * 16 + [level, level, level - d, level + d])
    text = report_text(tmp_path)
    paper = text[text.index("## paper_return"):]
    part = paper[paper.index("| task | algorithm | seeds | final +- last-20% std"):]
    lines = part[: part.index("\n\n")].splitlines()
    assert lines[0].endswith("| per seed: final +- last-20% std | paper, mean +- std (Table 10) |")
    # finals -115, -119, -129 (mean -121); stds sqrt(2) * (1, 2, 3) (mean 2 sqrt(2) = 2.83); over seeds it would be 7.21
    assert lines[2] == ("| simple_spread_v3 | matd3 | 3 | -121.00 +- 2.83 | s1 -115.00 +- 1.41, s2 -119.00 +- 2.83, "
                        "s3 -129.00 +- 4.24 | -73.76 +- 2.97 (T10) |")
    assert "final +- last-20% std" not in text[: text.index("## paper_return")]  # the paper's scale only


# --- statistics that select nothing, or say what their selection adds (issue 58) ------------------------------

def test_permutation_test_by_hand():
    # 2 vs 2: the 6 splits of 1, 2, 3, 4 into two pairs differ in mean by 2, 1, 0, 0, 1, 2; the observed 2 twice
    assert report.permutation_test([1.0, 2.0], [3.0, 4.0]) == (pytest.approx(2 / 6), 2, 6)
    # 1 vs 3: the splits with A = 1, 2, 3, 10 differ by 1.5, 2.67, 1.33, 8; only the observed one reaches 8
    assert report.permutation_test([10.0], [1.0, 2.0, 3.0]) == (0.25, 1, 4)
    # groups apart: only the split and its mirror are as far apart, so 3 seeds a side cannot go below 0.10, 5 below 0.008
    assert report.permutation_test([5.0, 6.0, 7.0], [1.0, 2.0, 3.0]) == (0.1, 2, 20)
    assert report.permutation_test(np.arange(5.0) + 10, np.arange(5.0)) == (pytest.approx(2 / 252), 2, 252)
    # a split and its mirror differ equally, though in floating point the recomputed sums may not (here by 1e-16)
    assert report.permutation_test([0.1, 0.2], [0.3, 0.6]) == (pytest.approx(2 / 6), 2, 6)
    p, hits, splits = report.permutation_test([1.0] * 4, [2.0] * 4, limit=50)  # 70 splits: over the limit
    assert np.isnan(p) and (hits, splits) == (0, 70) and report.fmt_p((p, hits, splits)) == "n/a (70 splits)"


def test_held_out_best_window_by_hand():
    # 20 evaluations: the even-numbered ones (0, 2, ..., 18) are 0 but a 50 at evaluation 18, the odd-numbered ones
    # 0, 1, ..., 9. Of the windows of 5 pairs only the last (evaluations 10-19) holds the 50: chosen 50 / 5 = 10,
    # held out: the mean of its odd-numbered evaluations 5, 6, 7, 8, 9 = 7
    values = np.zeros(20)
    values[1::2], values[18] = np.arange(10), 50.0
    assert report.held_out_window(values) == (10.0, 7.0) and report.held_out_best_smoothed(values) == 7.0
    assert report.best_smoothed(values) == pytest.approx((50 + 5 + 6 + 7 + 8 + 9) / 10)  # chosen and scored on one set
    # fewer than 10 evaluations: one window of all the pairs; an unpaired last evaluation is left out
    assert report.held_out_window([1.0, 2.0, 3.0, 4.0, 100.0]) == (2.0, 3.0)
    assert np.isnan(report.held_out_best_smoothed([1.0]))


def test_held_out_best_window_is_not_flattered_by_noise():
    """On pure noise (mean 0, std 1, 500 evaluations, 200 runs) the best smoothed value is far above the true 0, the
    held-out one is not (its mean over 200 runs has a standard error of 1 / sqrt(5 * 200) = 0.03)."""
    runs = np.random.default_rng(0).normal(size=(200, 500))
    assert np.mean([report.best_smoothed(r) for r in runs]) > 0.6
    assert abs(np.mean([report.held_out_best_smoothed(r) for r in runs])) < 0.15


def test_permutation_p_held_out_table_and_questions_in_the_report(tmp_path):
    env = "simple_spread_v3"
    for seed, final in enumerate([-20.0, -21.0, -22.0], 1):
        flat_run(tmp_path, env, "matd3_ahd", seed, final)
    for seed, final in enumerate([-30.0, -31.0, -32.0], 1):
        flat_run(tmp_path, env, "matd3", seed, final)
    text = report_text(tmp_path)
    assert text.index("Which statistic answers which question:") < text.index("## team_return")
    assert "- final: how good is the policy at the end of training? The headline number" in text
    # the permutation p stands after the older columns: vs matd3 2/20 (groups apart), vs maddpg nothing (no runs)
    for metric in ("final", "best smoothed", "held-out best smoothed"):
        assert improvement_rows(text, "team_return", metric)["matd3_ahd"][-2:] == ["0.100 (2/20)", ""], metric
    assert "| vs matd3: A - B [95% CI] | vs maddpg: relative [95% CI] | vs maddpg: A - B [95% CI] | vs matd3: permutation p " in text
    assert "(hits/splits shown; seeds 3 vs 3: 20 splits)" in text
    # flat_run's 10 evaluations: 8 at final - 30, then final - 1, final + 1. Pairs (0, 1) ... (8, 9), one window of 5:
    # chosen (even-numbered) 4 * -30 / 5 + (final - 1) / 5 = final - 24.2, held out (odd-numbered) final - 23.8
    assert ("| simple_spread_v3 | matd3_ahd | 3 | -44.80 +- 1.00 | [-47.28, -42.32] | s1 -43.80, s2 -44.80, s3 -45.80 | "
            "-0.40 (s1 -0.40, s2 -0.40, s3 -0.40) |") in text


def test_curves_y_axis_follows_the_smoothed_means(tmp_path, monkeypatch):
    """Runs that start at -250 and then live between -30 and -10: the y-axis spans the smoothed means (trailing 10)
    from 10% of the run on, so neither the start nor single noisy evaluations stretch it; the raw view keeps all."""
    env = "simple_speaker_listener_v4"
    rng = np.random.default_rng(0)
    for seed in (1, 2, 3):
        fake_run(tmp_path, env, "matd3", seed, np.concatenate([[-250.0] * 5, -20 + 10 * rng.uniform(-1, 1, 195)]))
    limits, original = {}, report.save

    def spy(fig, path):
        limits[os.path.basename(path)] = fig.axes[0].get_ylim()
        original(fig, path)

    monkeypatch.setattr(report, "save", spy)
    report_text(tmp_path)
    seeds = report.load_runs([str(tmp_path)])[(env, "matd3")]
    means = np.mean([report.trailing_mean(s["team_return"], 10) for s in seeds], 0)[seeds[0]["steps"] >= 20_000]
    pad = 0.1 * (means.max() - means.min())
    assert limits["curves_team_return.png"] == pytest.approx((means.min() - pad, means.max() + pad))
    assert -30 < limits["curves_team_return.png"][0] and limits["curves_team_return.png"][1] < -10
    assert limits["curves_raw_team_return.png"][0] < -250


@pytest.mark.parametrize("folder", ["paper_first", "paper_full"])
def test_the_committed_reports_hold_what_the_code_computes(folder):
    """Every row of the per-task and comparison tables that the code computes from a committed sweep (both return
    scales) stands in its committed report.md: regenerating kept the numbers, and a change to the statistics
    without regenerating the reports fails here."""
    runs = report.load_runs([os.path.join(ROOT, "results", folder)])
    with open(os.path.join(ROOT, "results", folder, "report", "report.md")) as f:
        committed = set(f.read().splitlines())
    rows = []
    for scale in ("team_return", "paper_return"):
        table = report.summarise(runs, scale)
        for name in report.METRICS:
            rows += [line for line in report.metric_table(table, name, scale) + report.improvement_table(table, scale, metric=name)
                     if line.startswith("| simple_")]
    assert len(rows) > 100 and [row for row in rows if row not in committed] == []
