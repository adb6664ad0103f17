"""HSP (issue 10): what the clustered sampling does to the batch, a section of tools/report.py's report.

Eq. 9 draws cluster k with P(C_k) = priority(C_k) / sum_j priority(C_j), priority(C_k) the mean |TD| of its
members, then a member uniformly: a cluster's share of the batch does not depend on its size. For runs whose
mechanisms.csv has hsp/ tags, per logged step: each cluster's share of the batch P(C_k) and the diagnostics
batch_share_max, min_cluster_frac, oversampling_max, ess_frac and ess_frac_is. matd3_ahd.py logs the
diagnostics (hsp/<name>) since issue 10; older runs log only hsp/priority_cluster<k> (mean member priority)
and hsp/size_cluster<k> (|C_k|), from which the same numbers follow with matd3_ahd's own functions
(hsp_cluster_probs, hsp_sampling_diagnostics; BETA and phi from flags.json). Figures hsp_diagnostics.png and
hsp_batch_share_<env>_<label>_seed<k>.png (lowest seed), and a section with per-seed medians / extremes and
the windows where a cluster under 1% of the data held over 20% of the batch.
"""
import json
import os
import re
import sys
from collections import defaultdict

import numpy as np

from report import finish, grid, plural, save, seed_number

sys.path[:0] = [p for p in (os.path.dirname(os.path.dirname(os.path.abspath(__file__))),) if p not in sys.path]
from matd3_ahd import hsp_cluster_probs, hsp_sampling_diagnostics  # noqa: E402 (the repository root, above)

HSP_PHI_DEFAULT = 0.4  # matd3_ahd.Args.hsp_phi
HSP_DIAGNOSTICS = ("batch_share_max", "min_cluster_frac", "oversampling_max", "ess_frac", "ess_frac_is")
SMALL_CLUSTER_FRAC = 0.01  # a window: some cluster under 1% of the stored transitions ...
LARGE_SHARE = 0.2  # ... holds over 20% of the batch (P(C_k))
HSP_WINDOWS_LISTED = 8  # per seed, the longest; the rest are counted


def read_command(path):
    """The run's command line from its flags.json ({"command": [...]}); [] if missing or unreadable."""
    try:
        with open(path) as f:
            command = json.load(f).get("command", [])
    except (OSError, ValueError, AttributeError):
        return []
    return [str(c) for c in command] if isinstance(command, list) else []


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
    command = read_command(os.path.join(run.get("dir", ""), "flags.json"))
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
                shares[i] = hsp_cluster_probs(priority * sizes, sizes, beta)  # from the sums of the priorities
                size_frac[i], n_filled[i] = sizes / sizes.sum(), (sizes > 0).sum()
                for name, value in hsp_sampling_diagnostics(shares[i], sizes, phi).items():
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
              "value is used, else the recomputed one (matd3_ahd.hsp_sampling_diagnostics itself). "
              "Per seed: the median, max or min of that series over the run; 'mean over seeds': the plain mean "
              "of the per-seed values. Windows need the per-cluster tags."]
    return lines + [""]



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


