"""A markdown report with figures from one or more sweep folders (see tools/sweep.py).

    python tools/report.py results/paper_first --out results/paper_first/report

Reads every finished run (`DONE`) under the folders: `<env_id>/<label>/seed<k>/runs/*/eval.csv`
(and `mechanisms.csv` for the AEP noise). Per task and algorithm, over seeds:

- final: mean of the evaluations in the last 20% of the run (the paper's Table 10 form);
- best smoothed: the maximum, over the run, of the mean of 10 consecutive evaluations (our reading
  of Table 9's "average maximum cumulative reward after convergence"; fewer evaluations: all);
- last-20% std: the standard deviation of the evaluations in the last 20% (Table 7's form);

each as mean +- std over seeds with a 95% percentile-bootstrap interval over seeds
(scipy.stats.bootstrap, 10,000 resamples). Relative improvement = 100 * (A - B) / |B| on the
final performance, as the paper computes it, with a two-sample bootstrap interval; its
interquartile mean across tasks is scipy.stats.trim_mean(.., 0.25). Both return scales are
reported; for `paper_return` the paper's own Table 9 and Table 10 numbers stand beside ours.
"""
import argparse
import csv
import glob
import os
import sys
from collections import defaultdict

import numpy as np
from scipy import stats

FINAL_FRACTION = 0.2
SMOOTH_WINDOW = 10
BASELINES = ("matd3", "maddpg")
# Wang et al. 2025, Table 9 (average maximum cumulative reward after convergence) and Table 10
# (final mean +- std over the last 1e5 steps; the text lost the minus signs, restored here).
PAPER_TABLE9 = {
    "simple_speaker_listener_v4": {"matd3_ahd": -10.266, "matd3": -10.0327, "maddpg": -12.4876},
    "simple_spread_v3": {"matd3_ahd": -132.791, "matd3": -140.415, "maddpg": -177.941},
    "simple_spread_multigoal": {"matd3_ahd": -70.6516, "matd3": -76.0813, "maddpg": -94.1553},
}
PAPER_TABLE10 = {
    "simple_speaker_listener_v4": {"matd3_ahd": (-9.872, 1.152), "matd3": (-9.316, 0.652), "maddpg": (-12.029, 1.569)},
    "simple_spread_v3": {"matd3_ahd": (-82.331, 2.115), "matd3": (-73.764, 2.966), "maddpg": (-85.322, 2.389)},
    "simple_spread_multigoal": {"matd3_ahd": (-82.337, 2.123), "matd3": (-73.764, 2.966), "maddpg": (-85.322, 2.389)},
}


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def load_runs(folders):
    """{(env_id, label): [{"steps": array, "team_return": array, ..., "mech": rows}, ...]} of finished runs."""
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
                    run[key] = np.array([float(r[key]) for r in rows])
            mech = os.path.join(run_dir, "mechanisms.csv")
            run["mech"] = read_csv(mech) if os.path.exists(mech) else []
            runs[(env_id, label)].append(run)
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


def bootstrap_ci(x, statistic=np.mean):
    """95% percentile bootstrap over seeds; (nan, nan) with fewer than 2 seeds or no spread."""
    x = np.asarray(x, dtype=float)
    if len(x) < 2:
        return np.nan, np.nan
    if np.all(x == x[0]):
        return float(x[0]), float(x[0])
    res = stats.bootstrap((x,), statistic, confidence_level=0.95, n_resamples=10_000, method="percentile",
                          random_state=np.random.default_rng(0))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def relative_improvement(a, b):
    """100 * (mean a - mean b) / |mean b| with a two-sample 95% percentile bootstrap interval."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    point = 100.0 * (a.mean() - b.mean()) / abs(b.mean())
    if len(a) < 2 or len(b) < 2:
        return point, (np.nan, np.nan)

    def stat(x, y, axis=-1):
        return 100.0 * (x.mean(axis) - y.mean(axis)) / np.abs(y.mean(axis))

    res = stats.bootstrap((a, b), stat, confidence_level=0.95, n_resamples=10_000, method="percentile",
                          vectorized=True, paired=False, random_state=np.random.default_rng(0))
    return float(point), (float(res.confidence_interval.low), float(res.confidence_interval.high))


def summarise(runs, scale):
    """{(env, label): {metric: (per-seed values, mean, std, ci)}} for one return scale."""
    table = {}
    for key, seeds in runs.items():
        seeds = [s for s in seeds if scale in s]
        if not seeds:
            continue
        table[key] = {}
        for name, fn in METRICS.items():
            vals = np.array([fn(s[scale]) for s in seeds])
            std = float(np.std(vals, ddof=1)) if len(vals) > 1 else float("nan")  # one seed: no spread
            table[key][name] = (vals, float(vals.mean()), std, bootstrap_ci(vals))
    return table


def fmt(x, digits=2):
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def fmt_ci(ci):
    return "n/a" if not np.all(np.isfinite(ci)) else f"[{ci[0]:.2f}, {ci[1]:.2f}]"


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

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def curve_figure(runs, scale, path):
    envs = sorted({e for (e, _), seeds in runs.items() if any(scale in s for s in seeds)})
    if not envs:
        return False
    fig, axes = panels(len(envs), 4)
    for ax, env in zip(axes, envs):
        for (e, label), seeds in sorted(runs.items()):
            seeds = [s for s in seeds if scale in s]
            if e != env or not seeds:
                continue
            n = min(len(s["steps"]) for s in seeds)
            steps, data = seeds[0]["steps"][:n], np.stack([s[scale][:n] for s in seeds])
            mean = data.mean(0)
            ax.plot(steps, mean, label=f"{label} ({len(seeds)} seeds)")
            if len(seeds) > 1:
                res = stats.bootstrap((data,), np.mean, axis=0, confidence_level=0.95, n_resamples=2000,
                                      method="percentile", random_state=np.random.default_rng(0))
                low, high = res.confidence_interval
                ax.fill_between(steps, np.where(np.isfinite(low), low, mean), np.where(np.isfinite(high), high, mean), alpha=0.2)
        finish(ax, env, "env steps", scale)
    save(fig, path)
    return True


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
        finish(ax, f"{env} / {label}: AEP sigma", "env steps", "noise std (mean over seeds)")
    save(fig, path)
    return True


def write_report(folders, out):
    runs = load_runs(folders)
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
        header = "| task | algorithm | final (mean +- std) | 95% CI | best smoothed | 95% CI | last-20% std | 95% CI |"
        if scale == "paper_return":
            header += " paper Table 9 | paper Table 10 |"
        lines += [header, "|" + "---|" * (header.count("|") - 1)]
        for (env, label), m in sorted(table.items()):
            f, b, s = m["final"], m["best smoothed"], m["last-20% std"]
            row = (f"| {env} | {label} | {fmt(f[1])} +- {fmt(f[2])} | {fmt_ci(f[3])} | {fmt(b[1])} | {fmt_ci(b[3])} | "
                   f"{fmt(s[1])} | {fmt_ci(s[3])} |")
            if scale == "paper_return":
                t9 = PAPER_TABLE9.get(env, {}).get(label)
                t10 = PAPER_TABLE10.get(env, {}).get(label)
                row += f" {fmt(t9)} | {'n/a' if t10 is None else f'{t10[0]:.2f} +- {t10[1]:.2f}'} |"
            lines.append(row)
        lines.append("")
        lines += [f"Relative improvement of the final {scale}, 100 * (A - B) / |B|, with its 95% bootstrap interval:", ""]
        lines += ["| task | algorithm | vs matd3 | vs maddpg |", "|---|---|---|---|"]
        across = defaultdict(lambda: defaultdict(list))
        for (env, label), m in sorted(table.items()):
            cells = []
            for base in BASELINES:
                if (env, base) in table and base != label:
                    point, ci = relative_improvement(m["final"][0], table[(env, base)]["final"][0])
                    across[label][base].append(point)
                    cells.append(f"{point:+.1f}% {fmt_ci(ci)}")
                else:
                    cells.append("")
            lines.append(f"| {env} | {label} | {cells[0]} | {cells[1]} |")
        lines += ["", "Interquartile mean across tasks (scipy.stats.trim_mean, 25%):", ""]
        for label, by_base in sorted(across.items()):
            parts = [f"vs {base} {stats.trim_mean(v, 0.25):+.1f}% ({len(v)} tasks)" for base, v in sorted(by_base.items())]
            lines.append(f"- {label}: " + ", ".join(parts))
        lines.append("")
        if curve_figure(runs, scale, os.path.join(out, f"curves_{scale}.png")):
            lines += [f"![learning curves, {scale}](curves_{scale}.png)", "",
                      "Mean over seeds, shaded: 95% percentile bootstrap interval over seeds at each evaluation.", ""]
    if noise_figure(runs, os.path.join(out, "aep_noise.png")):
        lines += ["## AEP noise", "", "![AEP noise std per agent](aep_noise.png)", ""]
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(lines))
    return os.path.join(out, "report.md")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="+", help="sweep output folders")
    parser.add_argument("--out", required=True, help="folder for report.md and the figures")
    cli = parser.parse_args()
    for folder in cli.folders:
        if not os.path.isdir(folder):
            sys.exit(f"error: {folder} is not a folder")
    print(f"wrote {write_report(cli.folders, cli.out)}")
