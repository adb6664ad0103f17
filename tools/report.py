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

HSP, for runs whose mechanisms.csv has hsp/ tags: what the clustered sampling does to the batch, a section
of its own (tools/hsp_report.py).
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


def grid(rows, cols, width, height):
    """A rows x cols grid of matplotlib panels (headless backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)
    return fig, axes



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
    for folder in cli.folders:
        if not os.path.isdir(folder):
            sys.exit(f"error: {folder} is not a folder")
    runs = load_runs(cli.folders)
    if runs and cli.baselines:  # named by the user: each must exist (the default may be absent: empty cells)
        missing = [b for b in cli.baselines if not any(label == b for _, label in runs)]
        if missing:
            sys.exit(f"error: --baselines: no finished runs labelled {', '.join(missing)} under {', '.join(cli.folders)}")
    print(f"wrote {write_report(cli.folders, cli.out, tuple(cli.baselines or BASELINES), runs)}")
