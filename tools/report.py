"""A markdown report with figures from one or more sweep folders (see tools/sweep.py).

    python tools/report.py results/paper_first --out results/paper_first/report
    python tools/report.py results/hsp_remedies_ahd results/paper_first --out DIR --baselines matd3 matd3_ahd

Reads every finished run (`DONE`) under the folders: `<env_id>/<label>/seed<k>/runs/*/eval.csv`
(and `mechanisms.csv` for the AEP noise). Per run, three numbers:

- final: mean of the evaluations in the last 20% of the run (the mean of the paper's Table 10 form;
  a table of that form pairs it with the last-20% std, over time, one reading of Table 10's +-);
- best smoothed: the maximum, over the run, of the mean of 10 consecutive evaluations (our reading
  of Table 9's "average maximum cumulative reward after convergence"; fewer evaluations: all);
- last-20% std: the standard deviation of the evaluations in the last 20% (Table 7's form).

Statistics, chosen for the few seeds (typically 3) that a reproduction can afford; the method
behind every interval is written under its table:

- Per task and algorithm: mean over seeds, sample std over seeds (ddof 1), and a 95% Student-t
  interval, mean +- t(0.975, n - 1) * s / sqrt(n) (scipy.stats.t). A percentile bootstrap over
  seeds is far too narrow with 3 seeds (Agarwal et al. 2021, "Deep RL at the edge of the
  statistical precipice": with 3 runs bootstrap CIs underestimate the true 95% CIs), so it is
  used only where a group has at least BOOTSTRAP_MIN_RUNS = 10 runs (scipy.stats.bootstrap,
  percentile, 10,000 resamples). One seed: no std and no interval ("n/a"). Every table shows the
  per-seed values beside the mean, so that a reader can judge 3 numbers without an interval model.
- Relative improvement over the baselines (--baselines, default MATD3 and MADDPG) keeps the paper's
  formula, 100 * (mean A - mean B) / |mean B|, on each of the three numbers: final performance
  (Table 10's comparison), best smoothed (Tables 6, 8 and 9) and last-20% std (Table 7, where a
  negative change is a steadier run). Its interval is the Welch t-interval of mean A - mean B
  (Welch-Satterthwaite degrees of freedom) divided by |mean B|. That ignores the uncertainty of
  mean B in the denominator: it is the exact interval of the difference, expressed in units of
  the baseline's mean. We chose it over a delta-method or Fieller interval for that plainness; the
  delta method differs by a term ((mean A / mean B)^2 - 1) * Var(mean B) / B^2 in the variance,
  small because the baselines' means are known to 0.9-2.4% of |B| here: on results/paper_first our
  interval is 0.87 to 1.23 times the delta-method width (narrower where A is further from zero
  than B, wider where nearer). The Welch interval of the raw difference A - B is reported
  beside it. With both groups at >= 10 runs both use a two-sample percentile bootstrap instead;
  with a single seed in either group there is no interval.
- Learning curves: mean over seeds at each evaluation, shaded with the same per-evaluation
  interval (Student-t under 10 seeds, percentile bootstrap from 10; none for one seed).
- Across tasks: a normalised score per run, (final team_return - random) / (best - random) with
  the per-task references of REFERENCES below (random = 0, best reference = 1), and per algorithm
  the interquartile mean of all its runs on all its tasks together (scipy.stats.trim_mean(x,
  0.25)) with a 95% stratified percentile bootstrap: 10,000 resamples, each drawing the seeds of
  every task independently with replacement (rliable, Agarwal et al. 2021; marl-eval, Gorsane et
  al. 2022). This aggregate keeps its bootstrap even under 10 runs, since no t-interval exists
  for an IQM, and the report says how many runs it rests on and warns when they are fewer than
  10. The normalisation is the same on the paper_return scale (an affine map of team_return per
  task), so it is computed once, on team_return. Tasks without references are left out (named).
  The earlier report's IQM of the relative improvements across tasks is dropped: over 2 or 3
  tasks trim_mean(.., 0.25) trims nothing, so it was their plain mean, with no interval.

References (REFERENCES): random = the mean team return of uniform random actions in each agent's
action box, 1000 episodes, seed 0 (measure_random_reference; for simple_spread_multigoal it
reproduces README / benchmarks/multigoal_reference.py, -76.99). Best = for
simple_speaker_listener_v4 and simple_spread_v3 the best final mean over seeds among the
algorithms of the first full reproduction (MATD3 in results/paper_first, 3 seeds, frozen here so
that the scale does not move as runs are added; later runs may score above 1), for
simple_spread_multigoal, whose learned runs came after the reference was fixed, the README's scripted
policy (-38.68). At 5e5 steps scores above 1 are expected: the scale is fixed, not re-fitted to each stage.

Wording: counts are singular or plural as they should be ("1 seed", "3 seeds", "1 task").
Both return scales are reported; for `paper_return` the paper's own numbers (Tables 6-10, see
PAPER_BEST) stand beside ours.

Episode metrics (the robot tasks' success_rate, collision_rate, arrivals columns): the final value
with its interval (as for the returns, then cut to what the metric can be: a rate to [0, 1]), the
difference from each baseline on the same task (Welch), beside the reference policies of
benchmarks/nav_reference.py, and curves.

DDU, for runs whose mechanisms.csv has ddu/actor_interval: the share of the logged training steps at
each interval 1-4 per seed (ddu_intervals.png and a table).

HSP (issue 10), for runs whose mechanisms.csv has hsp/ tags: per logged step, each cluster's share
of the batch P(C_k) and the diagnostics batch_share_max, min_cluster_frac, oversampling_max,
ess_frac and ess_frac_is (hsp_series: the run's own hsp/<name> where logged, else recomputed from
hsp/priority_cluster<k> and hsp/size_cluster<k> with matd3_ahd's formulas, BETA and phi from
flags.json); figures hsp_diagnostics.png and hsp_batch_share_<env>_<label>_seed<k>.png (lowest
seed), and a section with per-seed medians / extremes and the windows where a cluster under 1% of
the data held over 20% of the batch.
"""
import argparse
import csv
import glob
import json
import os
import re
import sys
from collections import defaultdict

import numpy as np
from scipy import stats

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FINAL_FRACTION = 0.2
SMOOTH_WINDOW = 10
BASELINES = ("matd3", "maddpg")  # default of --baselines
BOOTSTRAP_MIN_RUNS = 10  # per group; fewer: Student-t / Welch
N_RESAMPLES = 10_000
CONFIDENCE = 0.95
# Per task, team_return scale: the score 0 (random) and 1 (best) of the normalised score, with sources.
REFERENCES = {
    "simple_speaker_listener_v4": {
        "random": (-72.673, "uniform random actions, 1000 episodes, seed 0 (measure_random_reference)"),
        "best": (-13.038, "MATD3 final mean over 3 seeds, results/paper_first (best algorithm there)"),
    },
    "simple_spread_v3": {
        "random": (-75.046, "uniform random actions, 1000 episodes, seed 0 (measure_random_reference)"),
        "best": (-48.447, "MATD3 final mean over 3 seeds, results/paper_first (best algorithm there)"),
    },
    "simple_spread_multigoal": {
        "random": (-76.986, "uniform random actions, 1000 episodes, seed 0 (README, benchmarks/multigoal_reference.py)"),
        "best": (-38.68, "scripted policy, agent i steers to landmark i (README, benchmarks/multigoal_reference.py)"),
    },
}
# Wang et al. 2025, on the paper_return scale, beside the metric of ours that has the same form. The
# text lost the minus signs of Tables 6 and 10; they are restored here.
# - "best smoothed": Table 9 (MATD3_AHD, MATD3, MADDPG: "average maximum cumulative rewards after
#   convergence"), Table 6 (MATD3_AEP, MADDPG_AEP: the same words) and Table 8 (MATD3_DDU: "average
#   cumulative reward after 10,000 episodes"). The MATD3 and MADDPG entries of all three tables are the
#   same numbers, so the paper computed them one way; we read them as one form.
# - "last-20% std": Table 7 (the std of the evaluation rewards after 10,000 episodes).
# - "final": Table 10 (mean +- std over the last 1e5 steps); its multigoal MATD3 and MADDPG entries
#   repeat the spread ones, as in the paper.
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
    if metric == "final":
        found = PAPER_TABLE10.get(env, {}).get(label)
        return None if found is None else f"{found[0]:.2f} +- {found[1]:.2f} (T10)"
    if metric == "best smoothed":
        found = PAPER_BEST.get(env, {}).get(label)
        return None if found is None else f"{fmt(found[0])} (T{found[1]})"
    found = PAPER_TABLE7.get(env, {}).get(label)
    return None if found is None else f"{fmt(found)} (T7)"


PAPER_HEADER = {"final": "paper, mean +- std (Table 10)", "best smoothed": "paper (Tables 6, 8, 9)",
                "last-20% std": "paper (Table 7)"}


# The robot tasks' episode metrics (multi_robot_nav.py, eval.csv columns) and the reference policies
# of benchmarks/nav_reference.py (`--episodes 200 --seed 0`, 3 robots, 24 beams, 200 steps; the README
# table "Reference policies"), drawn beside the learned ones.
EPISODE_METRICS = ("success_rate", "collision_rate", "arrivals")
# what each can be: a t-interval of 3 seeds near a bound would pass it, so the report cuts it there
# (arrivals: of the env ids' 3 robots)
METRIC_RANGE = {"success_rate": (0.0, 1.0), "collision_rate": (0.0, 1.0), "arrivals": (0.0, 3.0)}
NAV_REFERENCES = {
    "multi_robot_nav": {"random": {"success_rate": 0.0, "collision_rate": 1.0, "arrivals": 0.03},
                        "scripted": {"success_rate": 1.0, "collision_rate": 0.0, "arrivals": 3.0}},
    "multi_robot_nav_obstacles": {"random": {"success_rate": 0.0, "collision_rate": 1.0, "arrivals": 0.01},
                                  "scripted": {"success_rate": 0.9, "collision_rate": 0.0, "arrivals": 2.86}},
}


NAN_CI = (float("nan"), float("nan"))


def plural(n, word):
    """'1 seed', '3 seeds'."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def read_command(path):
    """The run's command line from its flags.json ({"command": [...]}); [] if unreadable."""
    try:
        with open(path) as f:
            command = json.load(f).get("command", [])
    except (OSError, ValueError, AttributeError):
        return []
    return [str(c) for c in command] if isinstance(command, list) else []


def seed_number(name):
    m = re.search(r"(\d+)$", name)
    return int(m.group(1)) if m else -1


RUN_KEYS = ("seed", "steps", "mech", "dir", "command")  # load_runs' own keys; steps = global_step


def load_runs(folders):
    """{(env_id, label): [{"seed": "seed1", "steps": array, "team_return": array, ..., "mech": rows}, ...]}
    of finished runs, in seed order."""
    runs = defaultdict(list)
    for folder in folders:
        for done in sorted(glob.glob(os.path.join(folder, "*", "*", "seed*", "DONE"))):
            run_dir = os.path.dirname(done)
            label_dir = os.path.dirname(run_dir)
            env_id, label = os.path.basename(os.path.dirname(label_dir)), os.path.basename(label_dir)
            evals = glob.glob(os.path.join(run_dir, "runs", "*", "eval.csv"))
            if not evals:
                continue
            rows = read_csv(evals[0])
            run = {"seed": os.path.basename(run_dir), "steps": np.array([int(r["global_step"]) for r in rows])}
            for key in rows[0]:
                if key != "global_step" and all(r[key] != "" for r in rows):
                    # an env metric named like one of ours (the robot tasks' "steps") becomes episode_<name>
                    name = f"episode_{key}" if key in RUN_KEYS else key
                    run[name] = np.array([float(r[key]) for r in rows])
            mech = os.path.join(run_dir, "mechanisms.csv")
            run["mech"] = read_csv(mech) if os.path.exists(mech) else []
            run["dir"] = run_dir
            flags = os.path.join(run_dir, "flags.json")
            run["command"] = read_command(flags) if os.path.exists(flags) else []
            runs[(env_id, label)].append(run)
    for seeds in runs.values():
        seeds.sort(key=lambda s: seed_number(s["seed"]))
    return runs


def final_performance(values):
    k = max(1, int(np.ceil(FINAL_FRACTION * len(values))))
    return float(np.mean(values[-k:]))


def final_std(values):
    k = max(1, int(np.ceil(FINAL_FRACTION * len(values))))
    return float(np.std(values[-k:]))


def best_smoothed(values):
    w = min(SMOOTH_WINDOW, len(values))
    return float(np.max(np.convolve(values, np.ones(w) / w, mode="valid")))


METRICS = {"final": final_performance, "best smoothed": best_smoothed, "last-20% std": final_std}


# --- intervals -------------------------------------------------------------------------------

def uses_bootstrap(*ns):
    return min(ns) >= BOOTSTRAP_MIN_RUNS


def t_interval(x):
    """95% Student-t interval of the mean, mean +- t(0.975, n - 1) s / sqrt(n); nan with one value."""
    x = np.asarray(x, dtype=float)
    n = len(x)
    if n < 2:
        return NAN_CI
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * np.std(x, ddof=1) / np.sqrt(n)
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
    n = len(x)
    if n < 2:
        return NAN_CI, "none"
    if uses_bootstrap(n):
        return bootstrap_interval(x), "bootstrap"
    return t_interval(x), "t"


def welch(a, b):
    """mean a - mean b, its 95% Welch t-interval and the Welch-Satterthwaite degrees of freedom."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    diff = float(a.mean() - b.mean())
    if len(a) < 2 or len(b) < 2:
        return diff, NAN_CI, float("nan")
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    se = np.sqrt(va + vb)
    if se == 0:
        return diff, (diff, diff), float("inf")
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, dof) * se
    return diff, (diff - half, diff + half), float(dof)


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
    """100 * (mean a - mean b) / |mean b| (the paper's formula), its 95% interval and the method.

    Interval: Welch's interval of mean a - mean b divided by |mean b| (B's own uncertainty in the
    denominator ignored); with >= 10 runs in both groups a two-sample percentile bootstrap."""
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
    """IQM of all values of all groups (tasks) together and its 95% stratified percentile bootstrap
    interval: each resample redraws every group's values, with replacement, within that group."""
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

    env = maddpg.make_env(env_id)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    returns = []
    for _ in range(episodes):
        env.reset()
        ret = 0.0
        while env.agents:
            act = {a: rng.uniform(env.action_space(a).low, env.action_space(a).high).astype(np.float32) for a in env.agents}
            _, rew, _, _, _ = env.step(act)
            ret += sum(rew.values())
        returns.append(ret)
    return float(np.mean(returns))


# --- tables ----------------------------------------------------------------------------------

def summarise(runs, scale):
    """{(env, label): {metric: {"values", "seeds", "mean", "std", "ci", "method"}}} for one return scale."""
    table = {}
    for key, seeds in runs.items():
        seeds = [s for s in seeds if scale in s]
        if not seeds:
            continue
        table[key] = {}
        for name, fn in METRICS.items():
            vals = np.array([fn(s[scale]) for s in seeds])
            std = float(np.std(vals, ddof=1)) if len(vals) > 1 else float("nan")  # one seed: no spread
            ci, method = mean_interval(vals)
            table[key][name] = {"values": vals, "seeds": [s["seed"] for s in seeds], "mean": float(vals.mean()),
                                "std": std, "ci": ci, "method": method}
    return table


def fmt(x, digits=2):
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def fmt_ci(ci, digits=2):
    return "n/a" if not np.all(np.isfinite(ci)) else f"[{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def fmt_seeds(seeds, values):
    return ", ".join(f"s{seed_number(s)} {v:.2f}" for s, v in zip(seeds, values))


def join_numbers(ns):
    ns = sorted(set(ns))
    return ", ".join(str(n) for n in ns[:-1]) + (" and " if len(ns) > 1 else "") + str(ns[-1])


def interval_note(ns, what="seeds"):
    """The method line under a per-task table, from the number of seeds of each row."""
    t_ns = [n for n in ns if 2 <= n < BOOTSTRAP_MIN_RUNS]
    boot_ns = [n for n in ns if n >= BOOTSTRAP_MIN_RUNS]
    parts = []
    if t_ns:
        dofs = join_numbers([n - 1 for n in t_ns])
        parts.append(f"95% Student-t interval over {what} (n = {join_numbers(t_ns)}), mean +- t(0.975, n - 1) * s / sqrt(n) "
                     f"with {dofs} degrees of freedom")
    if boot_ns:
        parts.append(f"95% percentile bootstrap over {what} (n = {join_numbers(boot_ns)}; used only with at least "
                     f"{BOOTSTRAP_MIN_RUNS} runs; scipy.stats.bootstrap, {N_RESAMPLES:,} resamples)")
    if 1 in ns:
        parts.append("rows with one seed: no std and no interval")
    return "Intervals: " + "; ".join(parts) + ". std: sample standard deviation over seeds (n - 1)."


def difference_note(methods):
    parts = []
    if "welch" in methods:
        parts.append("95% Welch t-interval of mean A - mean B (Welch-Satterthwaite degrees of freedom, shown as dof); "
                     "the relative interval is that interval times 100 / |mean B|, which ignores the uncertainty of "
                     "mean B in the denominator")
    if "bootstrap" in methods:
        parts.append(f"where both groups have at least {BOOTSTRAP_MIN_RUNS} runs: two-sample 95% percentile bootstrap "
                     f"({N_RESAMPLES:,} resamples) of the same statistic")
    if "none" in methods:
        parts.append("n/a where either group has one seed")
    return "Intervals: " + "; ".join(parts) + "." if parts else ""


def stat_cells(s):
    """The cells seeds | mean +- std | CI | per seed of one summarised metric (summarise)."""
    spread = f"+- {fmt(s['std'])}" if len(s["values"]) > 1 else "(one seed)"
    return f"{len(s['values'])} | {fmt(s['mean'])} {spread} | {fmt_ci(s['ci'])} | {fmt_seeds(s['seeds'], s['values'])}"


def metric_table(table, name, scale):
    paper = scale == "paper_return"
    header = f"| task | algorithm | seeds | {name}: mean +- std | 95% CI | per seed |"
    if paper:
        header += f" {PAPER_HEADER[name]} |"
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for (env, label), m in sorted(table.items()):
        lines.append(f"| {env} | {label} | {stat_cells(m[name])} |")
        if paper:
            lines[-1] += f" {paper_cell(name, env, label) or 'n/a'} |"
    lines += ["", interval_note([len(m[name]["values"]) for m in table.values()]), ""]
    if paper:
        lines += ["Paper: Wang et al. 2025 (5e5 steps; its curves are over 10 seeds, its tables do not say), minus "
                  "signs of Tables 6 and 10 restored; T6/T7/T8/T9/T10 name the table. A row is comparable to the "
                  "paper only at 5e5 steps, and only approximately: Tables 6-8 average over or after 'the last "
                  "10,000 episodes' (half of a 5e5-step run at 25 steps per episode), our columns over the last 20% "
                  "(final, std) or the best 10 evaluations (best smoothed). Table 10's +- is 'over the last 1e5 "
                  "steps': over time or over seeds, the paper does not say, and its sizes (on speaker-listener "
                  "3-7x below Table 7's stds) argue against a spread over time of single runs. The +- here is over "
                  "seeds; the table of Table 10's form pairs the final return with the last-20% std over time; "
                  "docs/reading.md section 13.", ""]
    return lines


def improvement_table(table, scale, baselines=BASELINES, metric="final"):
    """Each algorithm against each baseline on one metric (METRICS): the paper's relative formula and A - B.

    The final return is Table 10's comparison; the best smoothed return is the one of Tables 6, 8 and 9
    and the last-20% std the one of Table 7 (HSP's claim is a steadier run, not a higher return). [] where no
    algorithm has a baseline's runs on its task."""
    what = ("Change of" if metric == "last-20% std" else "Improvement of") + f" the {metric} {scale}"
    sign = " (negative: a steadier run than the baseline's)" if metric == "last-20% std" else ""
    lines = [f"{what} over the baselines: relative, 100 * (mean A - mean B) / |mean B| "
             f"(the paper's formula), and the raw difference mean A - mean B{sign}:", ""]
    header = "| task | algorithm |" + "".join(f" vs {b}: relative [95% CI] | vs {b}: A - B [95% CI] |" for b in baselines)
    lines += [header, "|" + "---|" * (header.count("|") - 1)]
    methods = set()
    for (env, label), m in sorted(table.items()):
        cells = []
        for base in baselines:
            if (env, base) in table and base != label:
                a, b = m[metric]["values"], table[(env, base)][metric]["values"]
                point, rel_ci, method = relative_improvement(a, b)
                diff, diff_ci, _, dof = difference(a, b)
                methods.add(method)
                dof_text = f" (dof {dof:.1f})" if method == "welch" and np.isfinite(dof) else ""
                rel = f"{point:+.1f}% {fmt_ci(rel_ci, 1)}" if np.isfinite(point) else "n/a (B = 0)"
                cells += [rel, f"{diff:+.2f} {fmt_ci(diff_ci)}{dof_text}"]
            else:
                cells += ["", ""]
        if any(cells):
            lines.append(f"| {env} | {label} | " + " | ".join(cells) + " |")
    if not methods:  # no algorithm has a baseline with runs on its task yet: no table (write_report says so)
        return []
    lines += ["", difference_note(methods), ""]
    return lines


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
    lines += ["", "| algorithm | rests on | IQM of normalised scores [95% CI] | per task: mean (per seed) |",
              "|---|---|---|---|"]
    few = []
    labels = sorted({label for env, label in table if env in REFERENCES})
    for label in labels:
        tasks = [e for e in known if (e, label) in table]
        groups = [normalised_score(table[(e, label)]["final"]["values"], e) for e in tasks]
        point, ci = stratified_bootstrap_iqm(groups)
        n_runs = sum(len(g) for g in groups)
        if n_runs < BOOTSTRAP_MIN_RUNS:
            few.append(label)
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

def panels(n, height):
    """A row of n matplotlib panels (headless backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, height), squeeze=False)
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
    n = len(data)
    mean = data.mean(0)
    if uses_bootstrap(n):
        res = stats.bootstrap((data,), np.mean, axis=0, confidence_level=CONFIDENCE, n_resamples=2000,
                              method="percentile", random_state=np.random.default_rng(0))
        low, high = res.confidence_interval
        return np.where(np.isfinite(low), low, mean), np.where(np.isfinite(high), high, mean)
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * data.std(0, ddof=1) / np.sqrt(n)
    return mean - half, mean + half


def trailing_mean(values, window):
    """Each evaluation's mean with the window - 1 before it (fewer at the start): the curve of a noisy metric."""
    values = np.asarray(values, float)
    cum = np.concatenate([[0.0], np.cumsum(values)])
    end = np.arange(1, len(values) + 1)
    start = np.maximum(0, end - window)
    return (cum[end] - cum[start]) / (end - start)


def curve_figure(runs, scale, path, references=None, smooth=1):
    """Learning curves per task; returns the seed counts drawn (empty: no figure). references: {env: {name:
    value}}, drawn as dashed horizontal lines; smooth > 1: each seed's curve is its trailing_mean first."""
    envs = sorted({e for (e, _), seeds in runs.items() if any(scale in s for s in seeds)})
    if not envs:
        return []
    counts = []
    fig, axes = panels(len(envs), 4)
    for ax, env in zip(axes, envs):
        for (e, label), seeds in sorted(runs.items()):
            seeds = [s for s in seeds if scale in s]
            if e != env or not seeds:
                continue
            n = min(len(s["steps"]) for s in seeds)
            steps, data = seeds[0]["steps"][:n], np.stack([trailing_mean(s[scale][:n], smooth) for s in seeds])
            (line,) = ax.plot(steps, data.mean(0), label=f"{label} ({plural(len(seeds), 'seed')})")
            counts.append(len(seeds))
            if len(seeds) > 1:
                low, high = curve_band(data)
                if scale in METRIC_RANGE:  # a band, like a table's interval, stays within what the metric can be
                    low, high = np.clip(low, *METRIC_RANGE[scale]), np.clip(high, *METRIC_RANGE[scale])
                ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2)
        for k, (name, value) in enumerate(sorted((references or {}).get(env, {}).items())):
            ax.axhline(value, color="gray", ls=("--", ":", "-.")[k % 3], lw=1, label=name)
        finish(ax, env, "env steps", scale)
    save(fig, path)
    return counts


def curve_note(counts):
    parts = []
    t_ns = [n for n in counts if 2 <= n < BOOTSTRAP_MIN_RUNS]
    boot_ns = [n for n in counts if n >= BOOTSTRAP_MIN_RUNS]
    if t_ns:
        parts.append(f"95% Student-t interval over seeds (n = {join_numbers(t_ns)})")
    if boot_ns:
        parts.append(f"95% percentile bootstrap over seeds (n = {join_numbers(boot_ns)}, 2,000 resamples)")
    if 1 in counts:
        parts.append("none for one seed")
    return "Mean over seeds; shaded, at each evaluation: " + "; ".join(parts) + "."


def noise_figure(runs, path):
    keys = sorted(key for key, seeds in runs.items() if any(r["tag"].startswith("aep/noise_std") for s in seeds for r in s["mech"]))
    if not keys:
        return False
    fig, axes = panels(len(keys), 3.6)
    for ax, (env, label) in zip(axes, keys):
        per_agent = defaultdict(lambda: defaultdict(list))
        for s in runs[(env, label)]:
            for r in s["mech"]:
                if r["tag"].startswith("aep/noise_std_agent"):
                    per_agent[r["tag"][len("aep/noise_std_"):]][int(r["global_step"])].append(float(r["value"]))
        for agent, by_step in sorted(per_agent.items()):
            steps = sorted(by_step)
            ax.plot(steps, [np.mean(by_step[t]) for t in steps], label=agent)
        finish(ax, f"{env} / {label}: AEP sigma ({plural(len(runs[(env, label)]), 'seed')})", "env steps",
               "noise std (mean over seeds)")
    save(fig, path)
    return True


# --- episode metrics (the robot tasks) -------------------------------------------------------

def episode_metrics_report(runs, out, baselines=BASELINES):
    """Per metric of EPISODE_METRICS that some run logs: the final value (mean of the last 20% of the
    evaluations) per task and algorithm with its interval (cut to METRIC_RANGE) and per-seed values, the
    difference from each baseline on the same task, the reference policies beside it, and learning curves
    with the references as lines. [] when no run has them."""
    lines = []
    for metric in EPISODE_METRICS:
        table = summarise(runs, metric)
        if not table:
            continue
        low, high = METRIC_RANGE[metric]
        cut = False
        for m in table.values():
            ci = m["final"]["ci"]
            if np.all(np.isfinite(ci)) and (ci[0] < low or ci[1] > high):
                m["final"]["ci"], cut = (max(ci[0], low), min(ci[1], high)), True
        bases = [b for b in baselines if any((env, b) in table and label != b for env, label in table)]
        if not lines:
            lines = ["## Episode metrics", "",
                     "Final value per run: the mean of its last 20% of evaluations (each evaluation is the mean "
                     "over its episodes). Reference policies: benchmarks/nav_reference.py --episodes 200 --seed 0 "
                     "(NAV_REFERENCES).", ""]
        names = sorted({n for e, _ in table for n in NAV_REFERENCES.get(e, {})})
        header = f"| task | algorithm | seeds | final {metric}: mean +- std | 95% CI | per seed |"
        header += "".join(f" vs {b}: A - B [95% CI] |" for b in bases) + "".join(f" {n} policy |" for n in names)
        lines += [header, "|" + "---|" * (header.count("|") - 1)]
        methods = set()
        for (env, label), m in sorted(table.items()):
            refs, cells = NAV_REFERENCES.get(env, {}), []
            for base in bases:
                if (env, base) in table and base != label:
                    diff, ci, method, dof = difference(m["final"]["values"], table[(env, base)]["final"]["values"])
                    methods.add(method)
                    span = high - low  # a difference of two values in [low, high] lies in [-span, span]
                    if np.all(np.isfinite(ci)):
                        ci = (max(ci[0], -span), min(ci[1], span))
                    dof_text = f" (dof {dof:.1f})" if method == "welch" and np.isfinite(dof) else ""
                    cells.append(f" {diff:+.3f} {fmt_ci(ci, 3)}{dof_text} |")  # 3 decimals: means differ by 0.005
                else:
                    cells.append("  |")
            lines.append(f"| {env} | {label} | {stat_cells(m['final'])} |" + "".join(cells)
                         + "".join(f" {fmt(refs[n][metric]) if n in refs else 'n/a'} |" for n in names))
        lines += ["", interval_note([len(m["final"]["values"]) for m in table.values()])]
        if cut:
            lines[-1] += f" Intervals are cut to what {metric} can be, [{low:g}, {high:g}]."
        if methods:
            how = {"welch": "95% Welch t-interval (Welch-Satterthwaite dof shown)",
                   "bootstrap": f"two-sample 95% percentile bootstrap where both have {BOOTSTRAP_MIN_RUNS}+ seeds",
                   "none": "n/a where either has one seed"}
            lines[-1] += " A - B, the difference of the means: " + "; ".join(how[m] for m in sorted(methods)) + "."
        lines.append("")
        refs = {env: {f"{n} policy": r[metric] for n, r in found.items()} for env, found in NAV_REFERENCES.items()}
        counts = curve_figure(runs, metric, os.path.join(out, f"curves_{metric}.png"), refs, SMOOTH_WINDOW)
        lines += [f"![learning curves, {metric}](curves_{metric}.png)", "",
                  f"Each seed's curve is the trailing mean of {SMOOTH_WINDOW} evaluations (a single evaluation "
                  "averages only a few episodes). " + curve_note(counts), ""]
    return lines


# --- DDU: the actor interval that Eq. 13 / Table 3 chose ---------------------------------------

DDU_INTERVALS = (1, 2, 3, 4)  # Table 3's range of the actor / target update interval


def ddu_shares(run):
    """{"shares": share of the logged training steps (one log per 100) at each interval of DDU_INTERVALS,
    "other": the share at any other value (0 while ddu_rule keeps Table 3's range), "mean": the mean
    interval}, or None for a run without ddu/actor_interval."""
    values = [int(round(float(r["value"]))) for r in run["mech"] if r["tag"] == "ddu/actor_interval"]
    if not values:
        return None
    values = np.array(values)
    shares = np.array([np.mean(values == i) for i in DDU_INTERVALS])
    return {"shares": shares, "other": float(1 - shares.sum()), "mean": float(values.mean())}


def ddu_report(runs, out):
    """The DDU interval histogram (ddu_intervals.png) and its table; [] when no run has DDU data."""
    found = {}
    for key, seeds in sorted(runs.items()):
        per_seed = [(s["seed"], ddu_shares(s)) for s in seeds]
        per_seed = [(seed, shares) for seed, shares in per_seed if shares is not None]
        if per_seed:
            found[key] = per_seed
    if not found:
        return []
    cols = min(3, len(found))
    rows = -(-len(found) // cols)
    fig, axes = grid(rows, cols, 5.0, 3.2)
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
    lines += ["", "Share of the logged training steps (ddu/actor_interval, one log per 100 training steps, so "
              "the share of training time after learning starts) at each interval; MATD3's fixed interval is 2.", ""]
    return lines


# --- HSP: what the clustered sampling does to the batch (issue 10) ----------------------------
#
# Eq. 9 draws cluster k with P(C_k) = priority(C_k) / sum_j priority(C_j), priority(C_k) the mean |TD|
# of its members, then a member uniformly: a cluster's share of the batch does not depend on its
# size. matd3_ahd.py logs the diagnostics below (hsp/<name>) since issue 10; older runs log only
# hsp/priority_cluster<k> (mean member priority) and hsp/size_cluster<k> (|C_k|), from which the same
# numbers follow exactly. The formulas re-implement matd3_ahd.hsp_cluster_probs and
# hsp_sampling_diagnostics (the report does not import the training scripts; tests/test_report.py
# checks that they agree).

HSP_PHI_DEFAULT = 0.4  # matd3_ahd.Args.hsp_phi
HSP_DIAGNOSTICS = ("batch_share_max", "min_cluster_frac", "oversampling_max", "ess_frac", "ess_frac_is")
SMALL_CLUSTER_FRAC = 0.01  # a window: some cluster under 1% of the stored transitions ...
LARGE_SHARE = 0.2  # ... holds over 20% of the batch (P(C_k))
HSP_WINDOWS_LISTED = 8  # per seed, the longest; the rest are counted


def flag_value(command, name, default):
    """The float value of --<name> in a command line (`--name v` or `--name=v`, `-` or `_`), else default."""
    names = {f"--{name}", f"--{name.replace('-', '_')}"}
    value = default
    for i, arg in enumerate(command):
        key, eq, rest = arg.partition("=")
        if key in names:
            raw = rest if eq else (command[i + 1] if i + 1 < len(command) else None)
            try:
                value = float(raw)
            except (TypeError, ValueError):
                pass
    return value


def hsp_shares(priority, sizes, size_exponent=0.0):
    """P(C_k) from each cluster's mean priority and size: size_k^BETA * priority_k / sum_j (same), empty: 0
    (matd3_ahd.hsp_cluster_probs, with sums = priority * size)."""
    priority, sizes = np.asarray(priority, np.float64), np.asarray(sizes, np.float64)
    priority = np.where(sizes > 0, priority, 0.0)
    if size_exponent:
        priority = priority * sizes**size_exponent
    return priority / priority.sum()


def hsp_diagnostics(p_cluster, counts, phi):
    """matd3_ahd.hsp_sampling_diagnostics: over the non-empty clusters, with N = sum |C_k|,
    P(t_i) = P(C_k) / |C_k| (Eq. 10), w_i = (N P(t_i))^-phi / max w (Eq. 11-12)."""
    p_cluster, counts = np.asarray(p_cluster, np.float64), np.asarray(counts, np.float64)
    filled = counts > 0
    n = counts.sum()
    p, size = p_cluster[filled], counts[filled]
    per_transition = p / size
    w = (n * per_transition) ** -phi
    weighted = per_transition * w / w.max()
    return {
        "batch_share_max": float(p.max()),
        "min_cluster_frac": float(size.min() / n),
        "oversampling_max": float((n * per_transition).max()),
        "ess_frac": float(1.0 / (n * (size * per_transition**2).sum())),
        "ess_frac_is": float((size * weighted).sum() ** 2 / (n * (size * weighted**2).sum())),
    }


def hsp_series(run):
    """Per logged step of one run, what HSP's sampling did to the batch; None without hsp/ tags.

    {"steps": [T], "shares": [T, K] P(C_k) (nan without priority/size tags), "size_frac": [T, K] |C_k| / N,
     "diag": {name: [T]} for HSP_DIAGNOSTICS, "source": {name: "logged" | "recomputed" | "mixed"},
     "fitted": [T] bool (after the first refit), "beta", "phi"}.
    A logged hsp/<name> is used where the step has one, else the value recomputed from the cluster tags.
    """
    by_tag = defaultdict(dict)
    for r in run.get("mech", []):
        if r["tag"].startswith("hsp/"):
            by_tag[r["tag"][4:]][int(r["global_step"])] = float(r["value"])  # a step logged twice: the last
    ks = sorted(int(t[len("priority_cluster"):]) for t in by_tag
                if re.fullmatch(r"priority_cluster\d+", t) and f"size_cluster{t[len('priority_cluster'):]}" in by_tag)
    if not ks and not any(name in by_tag for name in HSP_DIAGNOSTICS):
        return None
    command = run.get("command", [])
    beta = flag_value(command, "hsp-size-exponent", 0.0)
    phi = flag_value(command, "hsp-phi", HSP_PHI_DEFAULT)
    steps = sorted(set().union(*(by_tag[f"priority_cluster{k}"] for k in ks),
                               *(by_tag[name] for name in HSP_DIAGNOSTICS if name in by_tag)))
    n_k = max(ks) + 1 if ks else 0
    shares, size_frac = np.full((len(steps), n_k), np.nan), np.full((len(steps), n_k), np.nan)
    diag = {name: np.full(len(steps), np.nan) for name in HSP_DIAGNOSTICS}
    logged = {name: np.zeros(len(steps), bool) for name in HSP_DIAGNOSTICS}
    n_filled = np.full(len(steps), -1)
    for i, step in enumerate(steps):
        if ks and all(step in by_tag[f"priority_cluster{k}"] and step in by_tag[f"size_cluster{k}"] for k in ks):
            priority, sizes = np.zeros(n_k), np.zeros(n_k)
            for k in ks:
                priority[k], sizes[k] = by_tag[f"priority_cluster{k}"][step], by_tag[f"size_cluster{k}"][step]
            if sizes.sum() > 0:
                shares[i], size_frac[i], n_filled[i] = hsp_shares(priority, sizes, beta), sizes / sizes.sum(), (sizes > 0).sum()
                for name, value in hsp_diagnostics(shares[i], sizes, phi).items():
                    diag[name][i] = value
        for name in HSP_DIAGNOSTICS:
            if step in by_tag.get(name, {}):
                diag[name][i], logged[name][i] = by_tag[name][step], True
    source = {name: "logged" if logged[name].all() else "recomputed" if not logged[name].any() else "mixed"
              for name in HSP_DIAGNOSTICS}
    # before the first fit every transition sits in cluster 0; matd3_ahd refits at the first training step,
    # before its first log (train step 100), so normally no logged step is dropped
    several = np.flatnonzero(n_filled > 1)
    fitted = np.arange(len(steps)) >= (several[0] if len(several) else 0)
    if not (n_filled >= 0).any():
        fitted[:] = True  # no cluster tags: nothing tells a fit apart
    return {"steps": np.array(steps), "shares": shares, "size_frac": size_frac, "diag": diag, "source": source,
            "fitted": fitted, "beta": beta, "phi": phi}


def small_cluster_windows(series):
    """Runs of consecutive logged steps (after the first refit) where some cluster holding under
    SMALL_CLUSTER_FRAC of the stored transitions has P(C_k) over LARGE_SHARE:
    [{"start", "end", "logs", "share": its largest such share, "frac": that cluster's |C_k| / N}]."""
    shares, frac = series["shares"], series["size_frac"]
    if shares.shape[1] == 0:
        return []
    hit = (frac > 0) & (frac < SMALL_CLUSTER_FRAC) & (shares > LARGE_SHARE)
    hit &= series["fitted"][:, None]
    windows = []
    for i in np.flatnonzero(hit.any(1)):
        k = int(np.argmax(np.where(hit[i], shares[i], -1.0)))
        if windows and windows[-1]["last"] == i - 1:
            w = windows[-1]
            w["end"], w["last"], w["logs"] = int(series["steps"][i]), i, w["logs"] + 1
            if shares[i, k] > w["share"]:
                w["share"], w["frac"] = float(shares[i, k]), float(frac[i, k])
        else:
            windows.append({"start": int(series["steps"][i]), "end": int(series["steps"][i]), "last": i, "logs": 1,
                            "share": float(shares[i, k]), "frac": float(frac[i, k])})
    for w in windows:
        del w["last"]
    return windows


HSP_STATS = (  # (row label, diagnostic, reducer over the run's logged steps)
    ("batch_share_max: median", "batch_share_max", np.median),
    ("batch_share_max: max", "batch_share_max", np.max),
    ("min_cluster_frac: median", "min_cluster_frac", np.median),
    ("min_cluster_frac: min", "min_cluster_frac", np.min),
    ("oversampling_max: median", "oversampling_max", np.median),
    ("oversampling_max: max", "oversampling_max", np.max),
    ("ess_frac: median", "ess_frac", np.median),
    ("ess_frac: min", "ess_frac", np.min),
    ("ess_frac_is: median", "ess_frac_is", np.median),
    ("ess_frac_is: min", "ess_frac_is", np.min),
)


def hsp_summary(series):
    """{row label: value} over the logged steps after the first refit (nan where a diagnostic is missing)."""
    out = {}
    for row, name, reduce in HSP_STATS:
        x = series["diag"][name][series["fitted"]]
        x = x[np.isfinite(x)]
        out[row] = float(reduce(x)) if len(x) else float("nan")
    return out


def hsp_runs(runs):
    """{(env, label): [(seed, series), ...]} of the runs with HSP data, in seed order."""
    out = {}
    for key, seeds in sorted(runs.items()):
        found = [(s["seed"], series) for s in seeds if (series := hsp_series(s)) is not None]
        if found:
            out[key] = found
    return out


def fmt_g(x):
    """3 significant digits; integers from 1000 on."""
    if x is None or not np.isfinite(x):
        return "n/a"
    return f"{x:.0f}" if abs(x) >= 1000 else f"{x:.3g}"


def fmt_window(w):
    span = f"steps {w['start']}-{w['end']}" if w["end"] > w["start"] else f"step {w['start']}"
    return f"{span} ({plural(w['logs'], 'log')}; up to {w['share']:.2f} of the batch, cluster of {100 * w['frac']:.2f}% of the data)"


def fmt_windows(windows, series):
    """One seed's windows: how many, how much of the run, the longest HSP_WINDOWS_LISTED in step order."""
    if not windows:
        return "none"
    n_logs = int(series["fitted"].sum())
    flagged = sum(w["logs"] for w in windows)
    listed = sorted(sorted(windows, key=lambda w: -w["logs"])[:HSP_WINDOWS_LISTED], key=lambda w: w["start"])
    text = (f"{plural(len(windows), 'window')}, {flagged} of {n_logs} logged steps ({100 * flagged / n_logs:.1f}%): "
            + "; ".join(fmt_window(w) for w in listed))
    if len(windows) > len(listed):
        text += f"; and {len(windows) - len(listed)} shorter"
    worst = max(windows, key=lambda w: w["share"])
    if worst not in listed:
        text += f"; largest share: {fmt_window(worst)}"
    return text


def hsp_section(hsp, figures):
    """The markdown section; `figures`: {"diagnostics": file or None, (env, label): (seed, file)}."""
    lines = ["## HSP: what the clustered sampling does to the batch", "",
             "HSP (Eq. 9) draws cluster k with P(C_k) proportional to its mean member priority, then a member "
             "uniformly, so a cluster's share of the batch does not depend on its size: a small cluster with a "
             "high mean TD error can fill a large part of every batch.", ""]
    if figures.get("diagnostics"):
        lines += [f"![HSP diagnostics over env steps]({figures['diagnostics']})", "",
                  "Per task: batch_share_max, ess_frac and oversampling_max (log axis) at each logged step; thin "
                  "lines: seeds, thick: their mean (per-seed values interpolated onto the lowest seed's steps, over "
                  "the steps every seed covers).", ""]
    for (env, label), found in hsp.items():
        seeds = [seed for seed, _ in found]
        summaries = [hsp_summary(series) for _, series in found]
        by_source = defaultdict(list)  # where each seed's numbers come from: "logged" | "recomputed" | "mixed"
        for seed, series in found:
            kinds = set(series["source"].values())
            by_source[kinds.pop() if len(kinds) == 1 else "mixed"].append(seed)
        params = sorted({(series["beta"], series["phi"]) for _, series in found})
        lines += [f"### {env} / {label}", "",
                  "| statistic over the run | mean over seeds | " + " | ".join(seeds) + " |",
                  "|---|---|" + "---|" * len(seeds)]
        for row, _, _ in HSP_STATS:
            vals = np.array([s[row] for s in summaries])
            mean = float(np.mean(vals[np.isfinite(vals)])) if np.isfinite(vals).any() else float("nan")
            lines.append(f"| {row} | {fmt_g(mean)} | " + " | ".join(fmt_g(v) for v in vals) + " |")
        lines += ["", f"Windows where a cluster holding under {100 * SMALL_CLUSTER_FRAC:g}% of the stored transitions had "
                  f"over {100 * LARGE_SHARE:g}% of the batch (P(C_k) > {LARGE_SHARE:g}), consecutive logged steps, per seed:", ""]
        for seed, series in found:
            lines.append(f"- {seed}: {fmt_windows(small_cluster_windows(series), series)}")
        origin = {"logged": "logged by the run (hsp/<name>)", "mixed": "logged where the run logged them, else recomputed",
                  "recomputed": "recomputed from hsp/priority_cluster<k> and hsp/size_cluster<k> (the run logged none)"}
        if len(by_source) == 1:
            where = origin[next(iter(by_source))]
        else:
            where = "; ".join(f"{origin[src]}: {', '.join(names)}" for src, names in sorted(by_source.items(), reverse=True))
        lines += ["", "Diagnostics: " + where + "; "
                  + "; ".join(f"BETA (--hsp-size-exponent) {b:g}, phi {p:g}" for b, p in params) + "."]
        if (env, label) in figures:
            seed, name = figures[(env, label)]
            lines += ["", f"![P(C_k) and |C_k| / N, {env} / {label} / {seed}]({name})", "",
                      f"{seed} (the lowest seed): top, each cluster's P(C_k), stacked (the batch's composition); bottom, "
                      "each cluster's |C_k| / N, stacked (the buffer's composition); black line: the share of the batch held by "
                      f"clusters under {100 * SMALL_CLUSTER_FRAC:g}% of the data; red bars: the windows above. Cluster "
                      "numbers are relabelled at every refit (k-means starts afresh), so a colour is one cluster "
                      "only between two refits."]
        lines.append("")
    lines += ["How each number is computed. Every mechanisms.csv step with hsp/ tags (logged every 100 training "
              "steps) after the first refit counts (the first refit runs at the first training step, before the "
              "first log, so normally all do; a leading step with every transition in one cluster, the state "
              "before any fit, would not). At each step, from hsp/priority_cluster<k> (mean member priority) and "
              "hsp/size_cluster<k> (|C_k|), N = sum_k |C_k|: P(C_k) = |C_k|^BETA priority_k / sum_j |C_j|^BETA "
              "priority_j (Eq. 9 with BETA = 0); P(t_i) = P(C_k) / |C_k| (Eq. 10); w_i = (N P(t_i))^-phi / max w "
              "(Eq. 11-12); BETA and phi from the run's flags.json (defaults 0 and 0.4). Over the non-empty "
              "clusters: batch_share_max = max_k P(C_k); min_cluster_frac = min_k |C_k| / N; oversampling_max = "
              "max N P(t_i) (1 = as often as uniform replay); ess_frac = (sum_i P(t_i))^2 / (N sum_i P(t_i)^2), "
              "the Kish effective sample size of the sampling distribution over the N stored transitions as a "
              "fraction of N (1 = uniform); ess_frac_is = the same for P(t_i) w_i, each stored transition's weight "
              "in the IS-weighted loss. Where a run logged hsp/<name> itself (matd3_ahd.py since issue 10) that "
              "value is used, else the recomputed one (the same formulas: matd3_ahd.hsp_sampling_diagnostics). "
              "Per seed: the median, max or min of that series over the run; 'mean over seeds': the plain mean "
              "of the per-seed values. Windows need the per-cluster tags."]
    return lines + [""]


def grid(rows, cols, width, height):
    """A rows x cols grid of matplotlib panels (headless backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)
    return fig, axes


def hsp_diagnostics_figure(hsp, path):
    """Per task a row: batch_share_max, ess_frac, oversampling_max (log) over env steps, a line per label."""
    envs = sorted({env for env, _ in hsp})
    panels_ = (("batch_share_max", "largest P(C_k)", False), ("ess_frac", "Kish ESS / N", False),
               ("oversampling_max", "max N P(t_i)", True))
    fig, axes = grid(len(envs), len(panels_), 5.5, 3.6)
    import matplotlib.pyplot as plt

    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    all_labels = sorted({label for _, label in hsp})
    for row, env in zip(axes, envs):
        for (e, label), found in hsp.items():
            if e != env:
                continue
            color = cycle[all_labels.index(label) % len(cycle)]  # one colour per label in every panel
            base_steps = found[0][1]["steps"][found[0][1]["fitted"]]
            lo = max(series["steps"][series["fitted"]][0] for _, series in found)
            hi = min(series["steps"][series["fitted"]][-1] for _, series in found)
            grid_steps = base_steps[(base_steps >= lo) & (base_steps <= hi)]
            for ax, (name, ylabel, log) in zip(row, panels_):
                curves = []
                for _, series in found:
                    x, y = series["steps"][series["fitted"]], series["diag"][name][series["fitted"]]
                    ok = np.isfinite(y)
                    if ok.sum() == 0:
                        continue
                    if len(found) > 1:
                        ax.plot(x[ok], y[ok], lw=0.5, alpha=0.35, color=color)
                    curves.append(np.interp(grid_steps, x[ok], y[ok]))
                if not curves:
                    continue
                ax.plot(grid_steps, np.mean(curves, 0), lw=1.4, color=color, label=f"{label} ({plural(len(curves), 'seed')})")
                if log:
                    ax.set_yscale("log")
        for ax, (name, ylabel, _) in zip(row, panels_):
            finish(ax, f"{env}: {name}", "env steps", ylabel)
        row[0].axhline(LARGE_SHARE, color="grey", lw=0.6, ls=":")
    save(fig, path)


def hsp_share_figure(env, label, seed, series, path):
    """One run: stacked P(C_k) over steps (the batch) above stacked |C_k| / N (the buffer); a black line on
    top: the share of the batch held by clusters under SMALL_CLUSTER_FRAC of the data; red bars: the windows."""
    fig, axes = grid(2, 1, 10, 3.3)
    top, bottom = axes[0, 0], axes[1, 0]
    keep = np.isfinite(series["shares"]).all(1)
    steps, shares, frac = series["steps"][keep], series["shares"][keep], series["size_frac"][keep]
    k = shares.shape[1]
    labels = [f"cluster {i}" for i in range(k)]
    top.stackplot(steps, shares.T, labels=labels, linewidth=0)
    bottom.stackplot(steps, frac.T, labels=labels, linewidth=0)
    small = np.where((frac > 0) & (frac < SMALL_CLUSTER_FRAC), shares, 0.0).sum(1)
    top.plot(steps, small, color="black", lw=0.9, label=f"clusters < {100 * SMALL_CLUSTER_FRAC:g}% of the data")
    for w in small_cluster_windows(series):
        top.axvspan(w["start"] - 50, w["end"] + 50, ymin=0.965, ymax=1.0, color="red", lw=0)
    for ax, ylabel in ((top, "P(C_k): share of the batch"), (bottom, "|C_k| / N: share of the data")):
        ax.set_ylim(0, 1)
        ax.set_xlim(steps[0], steps[-1])
        ax.set_ylabel(ylabel)
    top.set_title(f"{env} / {label} / {seed}: HSP cluster shares\nred: a cluster under {100 * SMALL_CLUSTER_FRAC:g}% "
                  f"of the data holds over {100 * LARGE_SHARE:g}% of the batch", fontsize=10)
    bottom.set_xlabel("env steps")
    top.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))  # as save() does for the labelled bottom axis
    top.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    save(fig, path)


def hsp_report(runs, out):
    """The HSP figures and section lines ([] when no run has HSP data)."""
    hsp = hsp_runs(runs)
    if not hsp:
        return []
    figures = {"diagnostics": "hsp_diagnostics.png"}
    hsp_diagnostics_figure(hsp, os.path.join(out, figures["diagnostics"]))
    for (env, label), found in hsp.items():
        seed, series = found[0]  # the lowest seed
        if np.isfinite(series["shares"]).all(1).any():
            name = f"hsp_batch_share_{env}_{label}_seed{seed_number(seed)}.png"
            hsp_share_figure(env, label, seed, series, os.path.join(out, name))
            figures[(env, label)] = (seed, name)
    return hsp_section(hsp, figures)


def table10_form(table):
    """Table 10's form (mean +- std over the last 1e5 steps), its +- read as a spread over time: per run the final
    return and the std of the same last-20% evaluations (at 5e5 steps Table 10's last 1e5), each averaged over
    seeds. The other reading, over seeds, is the final table's +- (docs/reading.md section 13)."""
    header = ("| task | algorithm | seeds | final +- last-20% std: means over seeds | per seed: final +- last-20% std | "
              f"{PAPER_HEADER['final']} |")
    lines = [header, "|---|---|---|---|---|---|"]
    for (env, label), m in sorted(table.items()):
        final, std = m["final"], m["last-20% std"]
        per_seed = ", ".join(f"s{seed_number(s)} {f:.2f} +- {d:.2f}"
                             for s, f, d in zip(final["seeds"], final["values"], std["values"]))
        lines.append(f"| {env} | {label} | {len(final['values'])} | {fmt(final['mean'])} +- {fmt(std['mean'])} | "
                     f"{per_seed} | {paper_cell('final', env, label) or 'n/a'} |")
    lines += ["", "Table 10's form, its +- read as a spread over time: the std of a run's evaluations over its last "
              "20% (at 5e5 steps Table 10's last 1e5; in a 1e5-step run its last 2e4), averaged over seeds. "
              "Table 10's +- values are 3-7x below the paper's own stds over time on speaker-listener (Table 7), "
              "so they may be a spread over seeds instead: the final table's +-; docs/reading.md section 13. "
              "The intervals over seeds of both numbers are in the final and last-20% std tables above.", ""]
    return lines


def write_report(folders, out, baselines=BASELINES, runs=None):
    runs = load_runs(folders) if runs is None else runs
    if not runs:
        sys.exit(f"error: no finished runs (DONE) under {', '.join(folders)}")
    os.makedirs(out, exist_ok=True)
    lines = ["# Reproduction report", "", f"Sweep folders: {', '.join(folders)}.", ""]
    lines += ["| task | algorithm | seeds | evaluations | last step |", "|---|---|---|---|---|"]
    for (env, label), seeds in sorted(runs.items()):
        lines.append(f"| {env} | {label} | {len(seeds)} | {min(len(s['steps']) for s in seeds)} | "
                     f"{min(int(s['steps'][-1]) for s in seeds)} |")
    lines.append("")
    for scale in ("team_return", "paper_return"):
        table = summarise(runs, scale)
        if not table:
            continue
        lines += [f"## {scale}", ""]
        for name in METRICS:
            lines += metric_table(table, name, scale)
        if scale == "paper_return":
            lines += table10_form(table)
        # final (Table 10), best smoothed (Tables 6, 8, 9), last-20% std (Table 7); or one line saying there is none
        comparisons = [line for name in METRICS for line in improvement_table(table, scale, baselines, name)]
        lines += comparisons or [f"Improvement over the baselines ({', '.join(baselines)}): none yet, no task has "
                                 "runs of an algorithm and of a baseline.", ""]
        counts = curve_figure(runs, scale, os.path.join(out, f"curves_{scale}.png"))
        if counts:
            lines += [f"![learning curves, {scale}](curves_{scale}.png)", "", curve_note(counts), ""]
    lines += across_tasks(runs)
    lines += episode_metrics_report(runs, out, baselines)
    if noise_figure(runs, os.path.join(out, "aep_noise.png")):
        lines += ["## AEP noise", "", "![AEP noise std per agent](aep_noise.png)", ""]
    lines += ddu_report(runs, out)
    lines += hsp_report(runs, out)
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
    for folder in cli.folders:
        if not os.path.isdir(folder):
            sys.exit(f"error: {folder} is not a folder")
    runs = load_runs(cli.folders)
    if runs and cli.baselines:  # named by the user: each must exist (the default may be absent: empty cells)
        missing = [b for b in cli.baselines if not any(label == b for _, label in runs)]
        if missing:
            sys.exit(f"error: --baselines: no finished runs labelled {', '.join(missing)} under {', '.join(cli.folders)}")
    print(f"wrote {write_report(cli.folders, cli.out, tuple(cli.baselines or BASELINES), runs)}")
