"""A markdown report with figures from one or more sweep folders (see tools/sweep.py).

    python tools/report.py results/paper_first --out results/paper_first/report
    python tools/report.py results/hsp_remedies_ahd results/paper_first --out DIR --baselines matd3 matd3_ahd

Reads every finished run (`DONE`) under the folders: `<env_id>/<label>/seed<k>/runs/*/eval.csv` and its
`mechanisms.csv`. Per run the four numbers of METRICS, per task and algorithm their mean, std and 95% interval
over seeds beside the per-seed values, against the baselines (--baselines) the paper's relative improvement,
the Welch interval of A - B and an exact permutation p; QUESTIONS says which statistic answers which question,
and under every table its method is written. Learning curves; across tasks the IQM of normalised scores with a
stratified bootstrap (as rliable computes it; rliable itself takes a runs x tasks array, the same number of runs
on every task, which a sweep still adding seeds lacks, and brings arch, pandas and statsmodels). The paper's own
numbers (Tables 6-10) stand beside ours on its paper_return scale. The robot tasks' episode metrics beside the
reference policies of benchmarks/nav_reference.py; the actor interval DDU chose; HSP: tools/hsp_report.py.
"""
import argparse
import csv
import glob
import itertools
import math
import os
import re
import sys
from collections import defaultdict

import numpy as np
from scipy import stats

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FINAL_FRACTION = 0.2
SMOOTH_WINDOW = 10
CURVE_ZOOM_FROM = 0.1  # the return curves' y-axis: the smoothed means from 10% of the run on
BASELINES = ("matd3", "maddpg")  # default of --baselines
BOOTSTRAP_MIN_RUNS = 10  # per group; fewer: Student-t / Welch
N_RESAMPLES = 10_000
MAX_ARRANGEMENTS = 1_000_000  # exact permutation tests while C(n_A + n_B, n_A) is at most this (10 vs 10: 184,756)
CONFIDENCE = 0.95
# Per task, team_return scale: the score 0 (random) and 1 (best) of the normalised score, with sources.
RANDOM_SOURCE = "uniform random actions, 1000 episodes, seed 0"
REFERENCES = {
    "simple_speaker_listener_v4": {"random": (-72.673, f"{RANDOM_SOURCE} (measure_random_reference)"),
                                   "best": (-13.038, "MATD3 final mean over 3 seeds, results/paper_first (best algorithm there)")},
    "simple_spread_v3": {"random": (-75.046, f"{RANDOM_SOURCE} (measure_random_reference)"),
                         "best": (-48.447, "MATD3 final mean over 3 seeds, results/paper_first (best algorithm there)")},
    "simple_spread_multigoal": {
        "random": (-76.986, f"{RANDOM_SOURCE} (docs/envs.md, benchmarks/multigoal_reference.py)"),
        "best": (-38.68, "scripted policy, agent i steers to landmark i (docs/envs.md, benchmarks/multigoal_reference.py)")},
}
# Wang et al. 2025, on the paper_return scale, beside the metric of ours that has the same form (the minus signs
# the text lost in Tables 6 and 10 restored). "best smoothed": Table 9 (MATD3_AHD, MATD3, MADDPG: "average maximum
# cumulative rewards after convergence"), Table 6 (MATD3_AEP, MADDPG_AEP: the same words) and Table 8 (MATD3_DDU:
# "average cumulative reward after 10,000 episodes"), whose MATD3 and MADDPG entries are the same numbers: one form.
# "last-20% std": Table 7 (the std of the evaluation rewards after 10,000 episodes). "final": Table 10 (mean +- std
# over the last 1e5 steps); its multigoal MATD3 and MADDPG entries repeat the spread ones, as in the paper.
PAPER_BEST = {  # label -> (value, table)
    "simple_speaker_listener_v4": {"matd3_ahd": (-10.266, 9), "matd3": (-10.0327, 9), "maddpg": (-12.4876, 9),
                                   "matd3_aep": (-10.3703, 6), "maddpg_aep": (-11.7825, 6), "matd3_ddu": (-10.135, 8)},
    "simple_spread_v3": {"matd3_ahd": (-132.791, 9), "matd3": (-140.415, 9), "maddpg": (-177.941, 9),
                         "matd3_aep": (-136.483, 6), "maddpg_aep": (-165.946, 6), "matd3_ddu": (-137.004, 8)},
    "simple_spread_multigoal": {"matd3_ahd": (-70.6516, 9), "matd3": (-76.0813, 9), "maddpg": (-94.1553, 9),
                                "matd3_aep": (-73.5716, 6), "maddpg_aep": (-95.2052, 6), "matd3_ddu": (-73.7779, 8)},
}
PAPER_TABLE7 = {
    "simple_speaker_listener_v4": {"maddpg": 4.8382, "matd3": 4.2688, "matd3_hsp": 4.0644},
    "simple_spread_v3": {"maddpg": 17.6133, "matd3": 14.2733, "matd3_hsp": 13.7763},
    "simple_spread_multigoal": {"maddpg": 19.2530, "matd3": 19.3310, "matd3_hsp": 17.9901},
}
PAPER_TABLE10 = {
    "simple_speaker_listener_v4": {"matd3_ahd": (-9.872, 1.152), "matd3": (-9.316, 0.652), "maddpg": (-12.029, 1.569)},
    "simple_spread_v3": {"matd3_ahd": (-82.331, 2.115), "matd3": (-73.764, 2.966), "maddpg": (-85.322, 2.389)},
    "simple_spread_multigoal": {"matd3_ahd": (-82.337, 2.123), "matd3": (-73.764, 2.966), "maddpg": (-85.322, 2.389)},
}


def paper_cell(metric, env, label):
    """The paper's number for one of our metrics (paper_return scale), or None where it has none."""
    found = {"final": PAPER_TABLE10, "best smoothed": PAPER_BEST, "last-20% std": PAPER_TABLE7}[metric].get(env, {}).get(label)
    if found is None:
        return None
    if metric == "final":
        return f"{found[0]:.2f} +- {found[1]:.2f} (T10)"
    return f"{fmt(found[0])} (T{found[1]})" if metric == "best smoothed" else f"{fmt(found)} (T7)"


PAPER_HEADER = {"final": "paper, mean +- std (Table 10)", "best smoothed": "paper (Tables 6, 8, 9)",
                "last-20% std": "paper (Table 7)"}


# The robot tasks' episode metrics (multi_robot_nav.py, eval.csv columns); what each can be (a t-interval of 3 seeds
# near a bound would pass it: the report cuts it there; arrivals of 3 robots); and the reference policies of
# benchmarks/nav_reference.py (`--episodes 200 --seed 0`, 3 robots, 24 beams, 200 steps; docs/envs.md's table).
EPISODE_METRICS = ("success_rate", "collision_rate", "arrivals")
METRIC_RANGE = {"success_rate": (0.0, 1.0), "collision_rate": (0.0, 1.0), "arrivals": (0.0, 3.0)}
NAV_REFERENCES = {
    "multi_robot_nav": {"random": {"success_rate": 0.0, "collision_rate": 1.0, "arrivals": 0.03},
                        "scripted": {"success_rate": 1.0, "collision_rate": 0.0, "arrivals": 3.0}},
    "multi_robot_nav_obstacles": {"random": {"success_rate": 0.0, "collision_rate": 1.0, "arrivals": 0.01},
                                  "scripted": {"success_rate": 0.9, "collision_rate": 0.0, "arrivals": 2.86}},
}


NAN_CI = (float("nan"), float("nan"))
RUN_KEYS = ("seed", "steps", "mech", "dir")  # load_runs' own keys; steps = global_step


def plural(n, word):
    """'1 seed', '3 seeds'."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def seed_number(name):
    m = re.search(r"(\d+)$", name)
    return int(m.group(1)) if m else -1


def load_runs(folders):
    """{(env_id, label): [{"seed": "seed1", "steps": array, "team_return": array, ..., "mech": rows, "dir"}, ...]}
    of finished runs, in seed order."""
    runs = defaultdict(list)
    for folder in folders:
        for done in sorted(glob.glob(os.path.join(folder, "*", "*", "seed*", "DONE"))):
            run_dir = os.path.dirname(done)
            env_id, label = run_dir.split(os.sep)[-3:-1]
            evals = glob.glob(os.path.join(run_dir, "runs", "*", "eval.csv"))
            rows = read_csv(evals[0]) if evals else []
            if not rows:
                continue
            run = {"seed": os.path.basename(run_dir), "steps": np.array([int(r["global_step"]) for r in rows])}
            for key in rows[0]:
                if key != "global_step" and all(r[key] != "" for r in rows):
                    # an env metric named like one of ours (the robot tasks' "steps") becomes episode_<name>
                    run[f"episode_{key}" if key in RUN_KEYS else key] = np.array([float(r[key]) for r in rows])
            mech = os.path.join(run_dir, "mechanisms.csv")
            run["mech"], run["dir"] = read_csv(mech) if os.path.exists(mech) else [], run_dir
            runs[(env_id, label)].append(run)
    for seeds in runs.values():
        seeds.sort(key=lambda s: seed_number(s["seed"]))
    return runs


def final_performance(values):
    return float(np.mean(values[-max(1, int(np.ceil(FINAL_FRACTION * len(values)))):]))


def final_std(values):
    return float(np.std(values[-max(1, int(np.ceil(FINAL_FRACTION * len(values)))):]))


def best_smoothed(values):
    w = min(SMOOTH_WINDOW, len(values))
    return float(np.max(np.convolve(values, np.ones(w) / w, mode="valid")))


def held_out_window(values):
    """(chosen, held out): the evaluations, numbered 0, 1, 2, ... in step order, pair up (0, 1), (2, 3), ...; the
    window of SMOOTH_WINDOW / 2 consecutive pairs whose even-numbered evaluations have the highest mean (chosen) is
    scored by the mean of its odd-numbered ones (held out). chosen - held out: what the choice flatters."""
    values = np.asarray(values, float)
    odd = values[1::2]
    if len(odd) == 0:
        return float("nan"), float("nan")
    w = min(SMOOTH_WINDOW // 2, len(odd))
    chosen = np.convolve(values[0::2][: len(odd)], np.ones(w) / w, mode="valid")
    best = int(np.argmax(chosen))
    return float(chosen[best]), float(np.mean(odd[best : best + w]))


def held_out_best_smoothed(values):
    """best_smoothed without choosing and scoring on the same noise: held_out_window's held-out value."""
    return held_out_window(values)[1]


METRICS = {"final": final_performance, "best smoothed": best_smoothed, "held-out best smoothed": held_out_best_smoothed,
           "last-20% std": final_std}
QUESTIONS = (  # the report's first section
    ("final", "how good is the policy at the end of training? The headline number: it selects nothing."),
    ("best smoothed", "how high did a run get in its best 10 consecutive evaluations (the paper's Tables 6, 8, 9)? The "
     "maximum over ~490 overlapping windows of noisy evaluations: optimistic, the more so the noisier the runs."),
    ("held-out best smoothed", "the same without that optimism: the window chosen on the even-numbered evaluations, "
     "scored on the odd ones; its table's last column is how much the choice flattered."),
    ("last-20% std", "how steady is a run at its end (Table 7)?"),
    ("mean +- std, 95% CI", "where is the mean over seeds, and how far apart are the seeds?"),
    ("A - B [95% CI] (Welch)", "how large is the difference of two algorithms, and how well is its size known?"),
    ("permutation p", "is there a difference at all, assuming nothing about the spread of the seeds? With n vs n "
     "seeds it cannot go below 2 / C(2n, n): 0.10 with 3 seeds, 0.008 with 5."),
    ("IQM of normalised scores", "how does an algorithm do across tasks?"))


# --- intervals and tests ---------------------------------------------------------------------
def uses_bootstrap(*ns):
    return min(ns) >= BOOTSTRAP_MIN_RUNS


def t_interval(x):
    """95% Student-t interval of the mean, mean +- t(0.975, n - 1) s / sqrt(n); nan with one value."""
    x = np.asarray(x, dtype=float)
    if len(x) < 2:
        return NAN_CI
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x))
    return float(x.mean() - half), float(x.mean() + half)


def bootstrap_interval(x):
    """95% percentile bootstrap interval of the mean (only used with >= BOOTSTRAP_MIN_RUNS values)."""
    x = np.asarray(x, dtype=float)
    if np.all(x == x[0]):
        return float(x[0]), float(x[0])
    res = stats.bootstrap((x,), np.mean, confidence_level=CONFIDENCE, n_resamples=N_RESAMPLES, method="percentile",
                          random_state=np.random.default_rng(0))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def mean_interval(x):
    """(low, high), method: 'bootstrap' with >= 10 values, 't' with 2-9, 'none' with one."""
    if len(x) < 2:
        return NAN_CI, "none"
    return (bootstrap_interval(x), "bootstrap") if uses_bootstrap(len(x)) else (t_interval(x), "t")


def welch(a, b):
    """mean a - mean b, its 95% Welch t-interval and the Welch-Satterthwaite degrees of freedom."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    diff = float(a.mean() - b.mean())
    if len(a) < 2 or len(b) < 2:
        return diff, NAN_CI, float("nan")
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    if va + vb == 0:
        return diff, (diff, diff), float("inf")
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, dof) * np.sqrt(va + vb)
    return diff, (diff - half, diff + half), float(dof)


def permutation_test(a, b, limit=MAX_ARRANGEMENTS):
    """Two-sided exact permutation test of mean a - mean b: (p, hits, splits). Of all C(n_a + n_b, n_a) splits of
    the pooled values into groups of n_a and n_b (the observed one among them), `hits` have a |difference of the
    means| at least the observed one; p = hits / splits. Over `limit` splits: p nan, hits 0."""
    pooled, n_a = np.concatenate([a, b]).astype(float), len(a)
    n, splits = len(pooled), math.comb(len(pooled), n_a)
    if splits > limit:
        return float("nan"), 0, splits
    sums = pooled[np.array(list(itertools.combinations(range(n), n_a)))].sum(1)
    diffs = np.abs(sums / n_a - (pooled.sum() - sums) / (n - n_a))
    observed = abs(np.mean(a) - np.mean(b))
    hits = int(np.sum(diffs >= observed - 1e-9 * max(1.0, np.abs(pooled).max())))  # rounding: the observed split
    return hits / splits, hits, splits


def two_sample_bootstrap(a, b, statistic):
    res = stats.bootstrap((a, b), statistic, confidence_level=CONFIDENCE, n_resamples=N_RESAMPLES,
                          method="percentile", vectorized=True, paired=False, random_state=np.random.default_rng(0))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def difference(a, b):
    """(mean a - mean b, (low, high), method, dof): Welch under 10 runs a group, bootstrap from 10."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    diff, ci, dof = welch(a, b)
    if len(a) < 2 or len(b) < 2:
        return diff, NAN_CI, "none", dof
    if uses_bootstrap(len(a), len(b)) and not (np.all(a == a[0]) and np.all(b == b[0])):
        ci = two_sample_bootstrap(a, b, lambda x, y, axis=-1: x.mean(axis) - y.mean(axis))
        return diff, ci, "bootstrap", dof
    return diff, ci, "welch", dof


def relative_improvement(a, b):
    """100 * (mean a - mean b) / |mean b| (the paper's formula), its 95% interval and the method: Welch's interval
    of A - B divided by |mean b| (B's own uncertainty ignored); with >= 10 runs in both groups a bootstrap."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    diff, ci, method, _ = difference(a, b)
    if b.mean() == 0:  # no relative change from a zero baseline
        return float("nan"), NAN_CI, method
    scale = 100.0 / abs(b.mean())
    if method == "bootstrap":
        ci = two_sample_bootstrap(a, b, lambda x, y, axis=-1: 100.0 * (x.mean(axis) - y.mean(axis)) / np.abs(y.mean(axis)))
    elif method == "welch":
        ci = (ci[0] * scale, ci[1] * scale)
    return float(diff * scale), ci, method


# --- across tasks ----------------------------------------------------------------------------
def normalised_score(values, env):
    """(x - random) / (best - random) with the task's REFERENCES (team_return scale)."""
    random_ref, best_ref = REFERENCES[env]["random"][0], REFERENCES[env]["best"][0]
    return (np.asarray(values, float) - random_ref) / (best_ref - random_ref)


def iqm(x):
    return float(stats.trim_mean(np.asarray(x, float), 0.25))


def stratified_bootstrap_iqm(groups, n_resamples=N_RESAMPLES, seed=0):
    """IQM of all groups' (tasks') values together and its 95% stratified percentile bootstrap interval: each
    resample redraws every group's values, with replacement, within that group."""
    groups = [np.asarray(g, float) for g in groups]
    point = iqm(np.concatenate(groups))
    rng = np.random.default_rng(seed)
    resampled = np.concatenate([g[rng.integers(0, len(g), (n_resamples, len(g)))] for g in groups], axis=1)
    boot = stats.trim_mean(resampled, 0.25, axis=1)
    low, high = np.percentile(boot, [100 * (1 - CONFIDENCE) / 2, 100 * (1 + CONFIDENCE) / 2])
    return point, (float(low), float(high))


def measure_random_reference(env_id, episodes=1000, seed=0):
    """Mean team return (sum over steps and agents) of uniform random actions in each agent's box.

    python -c "import sys; sys.path[:0] = ['tools']; import report; print(report.measure_random_reference('simple_spread_v3'))"
    """
    sys.path[:0] = [p for p in (ROOT,) if p not in sys.path]
    import maddpg  # torch and mpe2: only here

    env, rng, returns = maddpg.make_env(env_id), np.random.default_rng(seed), []
    env.reset(seed=seed)
    for _ in range(episodes):
        env.reset()
        returns.append(0.0)
        while env.agents:
            _, rew, _, _, _ = env.step({a: rng.uniform(env.action_space(a).low, env.action_space(a).high).astype(np.float32)
                                        for a in env.agents})
            returns[-1] += sum(rew.values())
    return float(np.mean(returns))


# --- tables ----------------------------------------------------------------------------------
def summarise(runs, scale):
    """{(env, label): {metric: {"values", "seeds", "mean", "std", "ci", "method"}}} for one return scale; the held-out
    best smoothed also has "optimism": per seed the chosen window's mean minus the held-out value."""
    table = {}
    for key, seeds in ((key, [s for s in seeds if scale in s]) for key, seeds in runs.items()):
        if seeds:
            table[key] = {}
            for name, fn in METRICS.items():
                vals = np.array([fn(s[scale]) for s in seeds])
                std = float(np.std(vals, ddof=1)) if len(vals) > 1 else float("nan")  # one seed: no spread
                ci, method = mean_interval(vals)
                table[key][name] = {"values": vals, "seeds": [s["seed"] for s in seeds], "mean": float(vals.mean()),
                                    "std": std, "ci": ci, "method": method}
            table[key]["held-out best smoothed"]["optimism"] = [np.subtract(*held_out_window(s[scale])) for s in seeds]
    return table


def fmt(x, digits=2):
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def fmt_ci(ci, digits=2):
    return "n/a" if not np.all(np.isfinite(ci)) else f"[{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def fmt_seeds(seeds, values):
    return ", ".join(f"s{seed_number(s)} {v:.2f}" for s, v in zip(seeds, values))


def fmt_p(test):
    p, hits, splits = test
    return f"n/a ({splits:,} splits)" if not np.isfinite(p) else f"{p:.3f} ({hits}/{splits})"


def join_numbers(ns):
    ns = sorted(set(ns))
    return ", ".join(str(n) for n in ns[:-1]) + (" and " if len(ns) > 1 else "") + str(ns[-1])


def methods_text(ns, t_text, boot_text, one_text):
    """The parts of a method line from the seed counts: Student-t under BOOTSTRAP_MIN_RUNS, bootstrap from it, one seed."""
    t_ns, boot_ns = [n for n in ns if 2 <= n < BOOTSTRAP_MIN_RUNS], [n for n in ns if n >= BOOTSTRAP_MIN_RUNS]
    return ([t_text(t_ns)] if t_ns else []) + ([boot_text(boot_ns)] if boot_ns else []) + ([one_text] if 1 in ns else [])


def interval_note(ns, what="seeds"):
    """The method line under a per-task table, from the number of seeds of each row."""
    parts = methods_text(
        ns, lambda t_ns: f"95% Student-t interval over {what} (n = {join_numbers(t_ns)}), mean +- t(0.975, n - 1) * s / "
        f"sqrt(n) with {join_numbers([n - 1 for n in t_ns])} degrees of freedom",
        lambda b_ns: f"95% percentile bootstrap over {what} (n = {join_numbers(b_ns)}; used only with at least "
        f"{BOOTSTRAP_MIN_RUNS} runs; scipy.stats.bootstrap, {N_RESAMPLES:,} resamples)",
        "rows with one seed: no std and no interval")
    return "Intervals: " + "; ".join(parts) + ". std: sample standard deviation over seeds (n - 1)."


def difference_note(methods):
    parts = {"welch": "95% Welch t-interval of mean A - mean B (Welch-Satterthwaite degrees of freedom, shown as dof); "
             "the relative interval is that interval times 100 / |mean B|, which ignores the uncertainty of mean B in "
             "the denominator",
             "bootstrap": f"where both groups have at least {BOOTSTRAP_MIN_RUNS} runs: two-sample 95% percentile "
             f"bootstrap ({N_RESAMPLES:,} resamples) of the same statistic",
             "none": "n/a where either group has one seed"}
    found = [text for method, text in parts.items() if method in methods]
    return "Intervals: " + "; ".join(found) + "." if found else ""


def permutation_note(sizes):
    """The line on the permutation p, with the number of splits of each n_A vs n_B in the table."""
    splits = "; ".join(f"{a} vs {b}: {math.comb(a + b, a):,} splits" for a, b in sorted(sizes))
    return ("Permutation p: two-sided exact permutation test of mean A - mean B, the share of all splits of the pooled "
            "per-seed values into groups of n_A and n_B (the observed one among them) whose difference of means is at "
            f"least as large in size (hits/splits shown; seeds {splits}).")


def stat_cells(s):
    """The cells seeds | mean +- std | CI | per seed of one summarised metric (summarise)."""
    spread = f"+- {fmt(s['std'])}" if len(s["values"]) > 1 else "(one seed)"
    return f"{len(s['values'])} | {fmt(s['mean'])} {spread} | {fmt_ci(s['ci'])} | {fmt_seeds(s['seeds'], s['values'])}"


def metric_table(table, name, scale):
    paper = scale == "paper_return" and name in PAPER_HEADER  # the paper has no held-out form
    held_out = name == "held-out best smoothed"
    header = f"| task | algorithm | seeds | {name}: mean +- std | 95% CI | per seed |" + (f" {PAPER_HEADER[name]} |" if paper else "")
    header += " chosen - held out: mean over seeds (per seed) |" if held_out else ""
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for (env, label), m in sorted(table.items()):
        lines.append(f"| {env} | {label} | {stat_cells(m[name])} |" + (f" {paper_cell(name, env, label) or 'n/a'} |" if paper else ""))
        if held_out:
            lines[-1] += f" {fmt(np.mean(m[name]['optimism']))} ({fmt_seeds(m[name]['seeds'], m[name]['optimism'])}) |"
    lines += ["", interval_note([len(m[name]["values"]) for m in table.values()]) + (" Last column: per seed the chosen "
              "window's mean over its even-numbered evaluations minus the held-out mean over its odd-numbered ones, what "
              "choosing the best window adds (0 if nothing)." if held_out else ""), ""]
    if paper:
        lines += ["Paper: Wang et al. 2025 (5e5 steps; its curves are over 10 seeds, its tables do not say), minus signs of "
                  "Tables 6 and 10 restored; T6/T7/T8/T9/T10 name the table. A row is comparable to the paper only at 5e5 "
                  "steps, and only approximately: Tables 6-8 average over or after 'the last 10,000 episodes' (half of a "
                  "5e5-step run at 25 steps per episode), our columns over the last 20% (final, std) or the best 10 "
                  "evaluations (best smoothed). Table 10's +- is 'over the last 1e5 steps': over time or over seeds, the "
                  "paper does not say, and its sizes (on speaker-listener 3-7x below Table 7's stds) argue against a spread "
                  "over time of single runs. The +- here is over seeds; the table of Table 10's form pairs the final return "
                  "with the last-20% std over time; docs/reading.md section 13.", ""]
    return lines


def compare(a, b, digits=2, span=None):
    """(A - B [95% CI] (dof), permutation p, the interval's method); span: the largest possible difference (cut there)."""
    diff, ci, method, dof = difference(a, b)
    if span is not None and np.all(np.isfinite(ci)):
        ci = (max(ci[0], -span), min(ci[1], span))
    dof_text = f" (dof {dof:.1f})" if method == "welch" and np.isfinite(dof) else ""
    return f"{diff:+.{digits}f} {fmt_ci(ci, digits)}{dof_text}", fmt_p(permutation_test(a, b)), method


def improvement_table(table, scale, baselines=BASELINES, metric="final"):
    """Each algorithm against each baseline on one metric (METRICS): the paper's relative formula, A - B and the
    permutation p; [] where no algorithm has a baseline's runs on its task."""
    what = ("Change of" if metric == "last-20% std" else "Improvement of") + f" the {metric} {scale}"
    sign = " (negative: a steadier run than the baseline's)" if metric == "last-20% std" else ""
    lines = [f"{what} over the baselines: relative, 100 * (mean A - mean B) / |mean B| "
             f"(the paper's formula), and the raw difference mean A - mean B{sign}:", ""]
    header = "| task | algorithm |" + "".join(f" vs {b}: relative [95% CI] | vs {b}: A - B [95% CI] |" for b in baselines)
    header += "".join(f" vs {b}: permutation p |" for b in baselines)  # the newer columns at the end
    lines += [header, "|" + "---|" * (header.count("|") - 1)]
    methods, sizes = set(), set()
    for (env, label), m in sorted(table.items()):
        cells, tests = [], []
        for base in baselines:
            if (env, base) not in table or base == label:
                cells, tests = cells + ["", ""], tests + [""]
                continue
            a, b = m[metric]["values"], table[(env, base)][metric]["values"]
            (point, rel_ci, _), (diff, test, method) = relative_improvement(a, b), compare(a, b)
            methods, sizes = methods | {method}, sizes | {(len(a), len(b))}
            cells += [f"{point:+.1f}% {fmt_ci(rel_ci, 1)}" if np.isfinite(point) else "n/a (B = 0)", diff]
            tests.append(test)
        if any(cells):
            lines.append(f"| {env} | {label} | " + " | ".join(cells + tests) + " |")
    if not methods:  # no algorithm has a baseline with runs on its task yet: no table (write_report says so)
        return []
    return lines + ["", difference_note(methods) + " " + permutation_note(sizes), ""]


def across_tasks(runs):
    """The normalised-score IQM section (team_return), or [] without any task that has references."""
    table = summarise(runs, "team_return")
    envs = sorted({env for env, _ in table})
    known, unknown = [e for e in envs if e in REFERENCES], [e for e in envs if e not in REFERENCES]
    if not known:
        return []
    lines = ["## Across tasks: normalised final team_return", "",
             "Normalised score per run = (final team_return - random) / (best - random), per task:", "",
             "| task | random (score 0) | source | best reference (score 1) | source |", "|---|---|---|---|---|"]
    for env in known:
        (r, r_src), (b, b_src) = REFERENCES[env]["random"], REFERENCES[env]["best"]
        lines.append(f"| {env} | {r:.2f} | {r_src} | {b:.2f} | {b_src} |")
    lines += ["", "| algorithm | rests on | IQM of normalised scores [95% CI] | per task: mean (per seed) |", "|---|---|---|---|"]
    few, labels = [], sorted({label for env, label in table if env in REFERENCES})
    for label in labels:
        tasks = [e for e in known if (e, label) in table]
        groups = [normalised_score(table[(e, label)]["final"]["values"], e) for e in tasks]
        (point, ci), n_runs = stratified_bootstrap_iqm(groups), sum(len(g) for g in groups)
        few += [label] if n_runs < BOOTSTRAP_MIN_RUNS else []
        per_task = "; ".join(f"{e} {g.mean():.2f} ({fmt_seeds(table[(e, label)]['final']['seeds'], g)})"
                             for e, g in zip(tasks, groups))
        ci_text = "n/a (one seed per task)" if max(len(g) for g in groups) == 1 else fmt_ci(ci)
        lines.append(f"| {label} | {plural(n_runs, 'run')}, {plural(len(tasks), 'task')} | {point:.2f} {ci_text} | "
                     f"{per_task} |")
    lines += ["", "IQM: scipy.stats.trim_mean(scores, 0.25) over all runs of all the algorithm's tasks together "
              f"('rests on': how many runs, of how many tasks). Interval: 95% stratified percentile bootstrap, {N_RESAMPLES:,} "
              "resamples, each redrawing the seeds within every task independently, with replacement (rliable, "
              "marl-eval). Compare only rows with the same tasks. The scores are the same on the paper_return scale "
              "(an affine map of team_return per task)."]
    if few:
        who = "Every row rests on" if len(few) == len(labels) else f"{', '.join(few)} rest on"
        lines[-1] += (f" {who} fewer than {BOOTSTRAP_MIN_RUNS} runs, where percentile bootstrap intervals "
                      "are too narrow (Agarwal et al. 2021); read those intervals as lower bounds on the uncertainty.")
    if unknown:
        lines[-1] += f" Left out, no references: {', '.join(unknown)}."
    return lines + [""]


# --- figures ---------------------------------------------------------------------------------
def grid(rows, cols, width, height):
    """A rows x cols grid of matplotlib panels (headless backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)


def panels(n, height):
    """A row of n panels."""
    fig, axes = grid(1, n, 5.5, height)
    return fig, axes[0]


def finish(ax, title, xlabel, ylabel):
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)


def save(fig, path):
    import matplotlib.pyplot as plt

    for ax in fig.axes:  # env steps as "x 1e5" at the axis end: 6-digit tick labels run into each other
        if ax.get_xlabel() == "env steps":
            ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def curve_band(data):
    """Per-evaluation 95% interval of the mean over seeds (rows): Student-t under 10 seeds, else bootstrap."""
    n, mean = len(data), data.mean(0)
    if uses_bootstrap(n):
        res = stats.bootstrap((data,), np.mean, axis=0, confidence_level=CONFIDENCE, n_resamples=2000,
                              method="percentile", random_state=np.random.default_rng(0))
        low, high = res.confidence_interval
        return np.where(np.isfinite(low), low, mean), np.where(np.isfinite(high), high, mean)
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * data.std(0, ddof=1) / np.sqrt(n)
    return mean - half, mean + half


def trailing_mean(values, window):
    """Each evaluation's mean with the window - 1 before it (fewer at the start): the curve of a noisy metric."""
    cum, end = np.concatenate([[0.0], np.cumsum(np.asarray(values, float))]), np.arange(1, len(values) + 1)
    start = np.maximum(0, end - window)
    return (cum[end] - cum[start]) / (end - start)


def curve_figure(runs, scale, path, references=None, zoom_from=None, raw=False):
    """Learning curves per task, a colour per label: the mean over seeds of each seed's trailing_mean of SMOOTH_WINDOW
    evaluations shaded with curve_band, or (raw) every seed's evaluations. references: {env: {name: value}}, lines;
    zoom_from: the y-axis spans the means from that fraction of the steps on. Returns the seed counts drawn."""
    envs = sorted({e for (e, _), seeds in runs.items() if any(scale in s for s in seeds)})
    if not envs:
        return []
    fig, axes = panels(len(envs), 4)
    import matplotlib.pyplot as plt

    labels, counts = sorted({label for _, label in runs}), []
    colors = plt.get_cmap("tab10" if len(labels) <= 10 else "tab20").colors  # a label's colour is the same on every task
    for ax, env in zip(axes, envs):
        means = []
        for color, label in zip(colors * len(labels), labels):
            seeds = [s for s in runs.get((env, label), []) if scale in s]
            name = f"{label} ({plural(len(seeds), 'seed')})"
            for k, s in enumerate(seeds if raw else []):
                ax.plot(s["steps"], s[scale], color=color, lw=0.5, alpha=0.5, label=None if k else name)
            if raw or not seeds:
                continue
            n = min(len(s["steps"]) for s in seeds)
            steps, data = seeds[0]["steps"][:n], np.stack([trailing_mean(s[scale][:n], SMOOTH_WINDOW) for s in seeds])
            ax.plot(steps, data.mean(0), color=color, label=name)
            counts.append(len(seeds))
            means.append(data.mean(0)[steps >= (zoom_from or 0) * steps[-1]])
            if len(seeds) > 1:
                low, high = curve_band(data)
                if scale in METRIC_RANGE:  # a band, like a table's interval, stays within what the metric can be
                    low, high = np.clip(low, *METRIC_RANGE[scale]), np.clip(high, *METRIC_RANGE[scale])
                ax.fill_between(steps, low, high, color=color, alpha=0.15, lw=0)
        for k, (name, value) in enumerate(sorted((references or {}).get(env, {}).items())):
            ax.axhline(value, color="gray", ls=("--", ":", "-.")[k % 3], lw=1, label=name)
        if zoom_from is not None and means:
            lo, hi = min(m.min() for m in means), max(m.max() for m in means)
            ax.set_ylim(lo - (0.1 * (hi - lo) or 1), hi + (0.1 * (hi - lo) or 1))  # a flat curve: +- 1
        how = "each evaluation of every seed" if raw else f"{SMOOTH_WINDOW}-evaluation trailing mean, mean over seeds, 95% band"
        finish(ax, f"{env}\n{how}", "env steps", scale)
    save(fig, path)
    return counts


def curve_note(counts):
    parts = methods_text(counts, lambda t_ns: f"95% Student-t interval over seeds (n = {join_numbers(t_ns)})",
                         lambda b_ns: f"95% percentile bootstrap over seeds (n = {join_numbers(b_ns)}, 2,000 resamples)",
                         "none for one seed")
    return "Mean over seeds; shaded, at each evaluation: " + "; ".join(parts) + "."


def noise_figure(runs, path):
    """AEP's noise std per agent over env steps, mean over seeds, a panel per task and label; False: no AEP runs."""
    keys = sorted(key for key, seeds in runs.items() if any(r["tag"].startswith("aep/noise_std") for s in seeds for r in s["mech"]))
    if keys:
        fig, axes = panels(len(keys), 3.6)
        for ax, (env, label) in zip(axes, keys):
            per_agent = defaultdict(lambda: defaultdict(list))
            for r in (r for s in runs[(env, label)] for r in s["mech"] if r["tag"].startswith("aep/noise_std_agent")):
                per_agent[r["tag"][len("aep/noise_std_"):]][int(r["global_step"])].append(float(r["value"]))
            for agent, by_step in sorted(per_agent.items()):
                ax.plot(sorted(by_step), [np.mean(by_step[t]) for t in sorted(by_step)], label=agent)
            finish(ax, f"{env} / {label}: AEP sigma ({plural(len(runs[(env, label)]), 'seed')})", "env steps",
                   "noise std (mean over seeds)")
        save(fig, path)
    return bool(keys)


# --- episode metrics (the robot tasks) -------------------------------------------------------
def episode_metrics_report(runs, out, baselines=BASELINES):
    """Per metric of EPISODE_METRICS that some run logs: the final value with its interval (cut to METRIC_RANGE),
    the difference from each baseline, the reference policies beside it, and curves; [] when no run has them."""
    lines = []
    for metric, table in ((metric, summarise(runs, metric)) for metric in EPISODE_METRICS):
        if not table:
            continue
        (low, high), cut = METRIC_RANGE[metric], False
        for m in table.values():
            ci = m["final"]["ci"]
            if np.all(np.isfinite(ci)) and (ci[0] < low or ci[1] > high):
                m["final"]["ci"], cut = (max(ci[0], low), min(ci[1], high)), True
        bases = [b for b in baselines if any((env, b) in table and label != b for env, label in table)]
        lines = lines or ["## Episode metrics", "", "Final value per run: the mean of its last 20% of evaluations (each "
                          "evaluation is the mean over its episodes). Reference policies: benchmarks/nav_reference.py "
                          "--episodes 200 --seed 0 (NAV_REFERENCES).", ""]
        names = sorted({n for e, _ in table for n in NAV_REFERENCES.get(e, {})})
        header = f"| task | algorithm | seeds | final {metric}: mean +- std | 95% CI | per seed |"
        header += "".join(f" vs {b}: A - B [95% CI] |" for b in bases) + "".join(f" {n} policy |" for n in names)
        header += "".join(f" vs {b}: permutation p |" for b in bases)
        lines += [header, "|" + "---|" * (header.count("|") - 1)]
        methods, sizes = set(), set()
        for (env, label), m in sorted(table.items()):
            refs, cells, tests = NAV_REFERENCES.get(env, {}), "", ""
            for base in bases:
                diff = test = ""
                if (env, base) in table and base != label:
                    a, b = m["final"]["values"], table[(env, base)]["final"]["values"]
                    diff, test, method = compare(a, b, 3, high - low)  # 3 decimals: means differ by 0.005
                    methods, sizes = methods | {method}, sizes | {(len(a), len(b))}
                cells, tests = cells + f" {diff} |", tests + f" {test} |"
            lines.append(f"| {env} | {label} | {stat_cells(m['final'])} |" + cells
                         + "".join(f" {fmt(refs[n][metric]) if n in refs else 'n/a'} |" for n in names) + tests)
        lines += ["", interval_note([len(m["final"]["values"]) for m in table.values()])]
        if cut:
            lines[-1] += f" Intervals are cut to what {metric} can be, [{low:g}, {high:g}]."
        if methods:
            how = {"welch": "95% Welch t-interval (Welch-Satterthwaite dof shown)",
                   "bootstrap": f"two-sample 95% percentile bootstrap where both have {BOOTSTRAP_MIN_RUNS}+ seeds",
                   "none": "n/a where either has one seed"}
            lines[-1] += (" A - B, the difference of the means: " + "; ".join(how[m] for m in sorted(methods)) + ". "
                          + permutation_note(sizes))
        refs = {env: {f"{n} policy": r[metric] for n, r in found.items()} for env, found in NAV_REFERENCES.items()}
        counts = curve_figure(runs, metric, os.path.join(out, f"curves_{metric}.png"), refs)
        lines += ["", f"![learning curves, {metric}](curves_{metric}.png)", "", f"Each seed's curve is the trailing mean "
                  f"of {SMOOTH_WINDOW} evaluations (a single evaluation averages only a few episodes). {curve_note(counts)}", ""]
    return lines


# --- DDU: the actor interval that Eq. 13 / Table 3 chose ---------------------------------------
DDU_INTERVALS = (1, 2, 3, 4)  # Table 3's range of the actor / target update interval


def ddu_shares(run):
    """{"shares": share of the logged training steps (one log per 100) at each interval of DDU_INTERVALS, "other": at
    any other value (0 while ddu_rule keeps Table 3's range), "mean": the mean interval}; None without DDU logs."""
    values = np.array([int(round(float(r["value"]))) for r in run["mech"] if r["tag"] == "ddu/actor_interval"])
    if not len(values):
        return None
    shares = np.array([np.mean(values == i) for i in DDU_INTERVALS])
    return {"shares": shares, "other": float(1 - shares.sum()), "mean": float(values.mean())}


def ddu_report(runs, out):
    """The DDU interval histogram (ddu_intervals.png) and its table; [] when no run has DDU data."""
    found = {key: [(s["seed"], d) for s in seeds if (d := ddu_shares(s)) is not None] for key, seeds in sorted(runs.items())}
    found = {key: per_seed for key, per_seed in found.items() if per_seed}
    if not found:
        return []
    cols = min(3, len(found))
    fig, axes = grid(-(-len(found) // cols), cols, 5.0, 3.2)
    for ax in axes.flat[len(found):]:
        ax.set_visible(False)
    for ax, ((env, label), per_seed) in zip(axes.flat, found.items()):
        shares = np.array([d["shares"] for _, d in per_seed])
        ax.bar(DDU_INTERVALS, shares.mean(0), color="tab:blue", alpha=0.6, label="mean over seeds")
        for k, sh in enumerate(shares):
            ax.plot(DDU_INTERVALS, sh, "o", color="black", ms=3, label="one seed" if k == 0 else None)
        ax.set_xticks(DDU_INTERVALS)
        finish(ax, f"{env} / {label}: DDU interval ({plural(len(per_seed), 'seed')})", "actor interval I_t",
               "share of training steps")
    save(fig, os.path.join(out, "ddu_intervals.png"))
    other = any(d["other"] > 0 for per_seed in found.values() for _, d in per_seed)  # outside Table 3's range
    header = ("| task | algorithm | seed | " + " | ".join(f"I = {i}" for i in DDU_INTERVALS)
              + (" | other" if other else "") + " | mean I |")
    lines = ["## DDU: the actor interval", "", "![DDU interval histogram](ddu_intervals.png)", "", header,
             "|" + "---|" * (header.count("|") - 1)]
    for (env, label), per_seed in found.items():
        for seed, d in per_seed:
            cells = [f"{100 * x:.1f}%" for x in d["shares"]] + ([f"{100 * d['other']:.1f}%"] if other else [])
            lines.append(f"| {env} | {label} | {seed} | {' | '.join(cells)} | {d['mean']:.2f} |")
    return lines + ["", "Share of the logged training steps (ddu/actor_interval, one log per 100 training steps, so "
                    "the share of training time after learning starts) at each interval; MATD3's fixed interval is 2.", ""]


def table10_form(table):
    """Table 10's form (mean +- std over the last 1e5 steps), its +- read as a spread over time: per run the final
    return and the std of the same last-20% evaluations (at 5e5 steps Table 10's last 1e5), each averaged over
    seeds. The other reading, over seeds, is the final table's +- (docs/reading.md section 13)."""
    lines = ["| task | algorithm | seeds | final +- last-20% std: means over seeds | per seed: final +- last-20% std | "
             f"{PAPER_HEADER['final']} |", "|---|---|---|---|---|---|"]
    for (env, label), m in sorted(table.items()):
        final, std = m["final"], m["last-20% std"]
        per_seed = ", ".join(f"s{seed_number(s)} {f:.2f} +- {d:.2f}" for s, f, d in zip(final["seeds"], final["values"], std["values"]))
        lines.append(f"| {env} | {label} | {len(final['values'])} | {fmt(final['mean'])} +- {fmt(std['mean'])} | "
                     f"{per_seed} | {paper_cell('final', env, label) or 'n/a'} |")
    return lines + ["", "Table 10's form, its +- read as a spread over time: the std of a run's evaluations over its last "
                    "20% (at 5e5 steps Table 10's last 1e5; in a 1e5-step run its last 2e4), averaged over seeds. "
                    "Table 10's +- values are 3-7x below the paper's own stds over time on speaker-listener (Table 7), "
                    "so they may be a spread over seeds instead: the final table's +-; docs/reading.md section 13. "
                    "The intervals over seeds of both numbers are in the final and last-20% std tables above.", ""]


def write_report(folders, out, baselines=BASELINES, runs=None):
    runs = load_runs(folders) if runs is None else runs
    if not runs:
        sys.exit(f"error: no finished runs (DONE) under {', '.join(folders)}")
    os.makedirs(out, exist_ok=True)
    lines = ["# Reproduction report", "", f"Sweep folders: {', '.join(folders)}.", "",
             "| task | algorithm | seeds | evaluations | last step |", "|---|---|---|---|---|"]
    lines += [f"| {env} | {label} | {len(seeds)} | {min(len(s['steps']) for s in seeds)} | "
              f"{min(int(s['steps'][-1]) for s in seeds)} |" for (env, label), seeds in sorted(runs.items())]
    lines += ["", "Which statistic answers which question:", ""] + [f"- {name}: {q}" for name, q in QUESTIONS] + [""]
    for scale, table in ((scale, summarise(runs, scale)) for scale in ("team_return", "paper_return")):
        if not table:
            continue
        lines += [f"## {scale}", ""] + [line for name in METRICS for line in metric_table(table, name, scale)]
        lines += table10_form(table) if scale == "paper_return" else []
        # final (Table 10), best smoothed (Tables 6, 8, 9), last-20% std (Table 7); or one line saying there is none
        comparisons = [line for name in METRICS for line in improvement_table(table, scale, baselines, name)]
        lines += comparisons or [f"Improvement over the baselines ({', '.join(baselines)}): none yet, no task has "
                                 "runs of an algorithm and of a baseline.", ""]
        counts = curve_figure(runs, scale, os.path.join(out, f"curves_{scale}.png"), zoom_from=CURVE_ZOOM_FROM)
        curve_figure(runs, scale, os.path.join(out, f"curves_raw_{scale}.png"), raw=True)
        lines += [f"![learning curves, {scale}](curves_{scale}.png)", "", f"Each seed's curve is the trailing mean of "
                  f"{SMOOTH_WINDOW} evaluations (fewer at the start). {curve_note(counts)} The y-axis spans the means from "
                  f"{100 * CURVE_ZOOM_FROM:g}% of the run on (lower values before that run off it). Every seed's raw "
                  f"evaluations: [curves_raw_{scale}.png](curves_raw_{scale}.png).", ""]
    lines += across_tasks(runs) + episode_metrics_report(runs, out, baselines)
    if noise_figure(runs, os.path.join(out, "aep_noise.png")):
        lines += ["## AEP noise", "", "![AEP noise std per agent](aep_noise.png)", ""]
    lines += ddu_report(runs, out)
    if any(r["tag"].startswith("hsp/") for seeds in runs.values() for s in seeds for r in s["mech"]):
        import hsp_report  # only here: it imports matd3_ahd (and torch) for HSP's own formulas

        lines += hsp_report.hsp_report(runs, out)
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines))
    return os.path.join(out, "report.md")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", help="sweep output folders")
    parser.add_argument("--out", required=True, help="folder for report.md and the figures")
    parser.add_argument("--baselines", nargs="+", default=None, metavar="LABEL",
                        help=f"labels every algorithm is compared with (default: {' '.join(BASELINES)})")
    cli = parser.parse_args()
    for folder in (folder for folder in cli.folders if not os.path.isdir(folder)):
        sys.exit(f"error: {folder} is not a folder")
    runs = load_runs(cli.folders)
    if runs and cli.baselines:  # named by the user: each must exist (the default may be absent: empty cells)
        missing = [b for b in cli.baselines if not any(label == b for _, label in runs)]
        if missing:
            sys.exit(f"error: --baselines: no finished runs labelled {', '.join(missing)} under {', '.join(cli.folders)}")
    print(f"wrote {write_report(cli.folders, cli.out, tuple(cli.baselines or BASELINES), runs)}")
