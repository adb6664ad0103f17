"""The numbers in README.md and docs/ are those of the committed runs (results/).

The result numbers on these pages are copied by hand from the reports that tools/report.py writes. When a
sweep adds seeds and the reports are regenerated, a number a page still quotes from the old report would
silently go stale; the first test finds it. What it checks, for each quote of the form

    M [L, H]                     a mean or a difference and its interval (prose or table)
    M +- S [L, H]                with the std over seeds
    M [L, H] (v1, v2, ...)       with the per-seed values (M +- S [L, H] (...) too)

(numbers may carry a sign and a %; a quote may be broken across lines): some report holds the same numbers
in one row, as `M +- S | [L, H] | s1 v1, s2 v2` (a per-task table) or `M [L, H]` (a difference cell). A
quoted number with fewer decimals than the report's (prose rounds, "+3.2 [-0.1, 6.5]") matches the report
number it rounds.

The other tests check what the pages say about the runs themselves against their DONE files (run counts,
minutes, hours) and their eval.csv files (which stage-1 and stage-2 runs share their first 1e5 steps).
"""

import glob
import os
import re

from helpers import ROOT

PAGES = {"README.md": 5, "docs/results.md": 150, "docs/hsp.md": 40, "docs/envs.md": 10}  # page: quotes at least
NUM = r"[+-]?\d+\.\d+%?"
README_QUOTE = re.compile(
    rf"(?<![\w.+-])(?P<m>{NUM})(?: \+- (?P<s>\d+\.\d+))? \[(?P<l>{NUM}), (?P<h>{NUM})\]"
    rf"(?: \((?P<v>(?:{NUM}, )+{NUM})\))?"
)
# in a report: "M +- S | [L, H] | s1 v1, s2 v2 |" (per-task tables) and "M [L, H]" (differences)
REPORT_STAT = re.compile(
    rf"\| (?P<m>{NUM}) \+- (?P<s>\d+\.\d+) \| \[(?P<l>{NUM}), (?P<h>{NUM})\] \|"
    rf"(?: (?P<v>(?:s\d+ {NUM}, )*s\d+ {NUM}) \|)?"
)
REPORT_DIFF = re.compile(rf"(?<![\w.+-])(?P<m>{NUM}) \[(?P<l>{NUM}), (?P<h>{NUM})\]")


def read(path):
    with open(os.path.join(ROOT, path)) as f:
        return f.read()


def quote(m, s, lo, hi, v):
    return {"m": m, "s": s, "l": lo, "h": hi, "v": v}


def readme_quotes(text):
    for match in README_QUOTE.finditer(re.sub(r"\s+", " ", text)):  # a quote may wrap onto the next line
        v = match["v"].split(", ") if match["v"] else None
        yield match[0], quote(match["m"], match["s"], match["l"], match["h"], v)


def report_entries(text):
    for match in REPORT_STAT.finditer(text):
        v = re.findall(rf"s\d+ ({NUM})", match["v"]) if match["v"] else None
        yield quote(match["m"], match["s"], match["l"], match["h"], v)
    for match in REPORT_DIFF.finditer(text):
        yield quote(match["m"], None, match["l"], match["h"], None)


def same_number(quoted, reported):
    """quoted as printed, or reported rounded to quoted's decimals (same sign and % sign)."""
    if quoted == reported:
        return True
    if quoted.endswith("%") != reported.endswith("%") or (quoted[0] == "+") != (reported[0] == "+"):
        return False
    q, r = quoted.rstrip("%"), reported.rstrip("%")
    decimals = len(q.split(".")[1])
    return decimals < len(r.split(".")[1]) and abs(float(q) - float(r)) <= 0.5 * 10**-decimals + 1e-9


def matches(q, e):
    if any(not same_number(q[k], e[k]) for k in "mlh"):
        return False
    if q["s"] is not None and (e["s"] is None or not same_number(q["s"], e["s"])):
        return False
    if q["v"] is not None:
        return e["v"] is not None and len(q["v"]) == len(e["v"]) and all(map(same_number, q["v"], e["v"]))
    return True


def stale_quotes(readme, reports):
    entries = [e for text in reports for e in report_entries(text)]
    return [shown for shown, q in readme_quotes(readme) if not any(matches(q, e) for e in entries)]


def test_every_interval_on_the_pages_is_in_a_committed_report():
    reports = [read(p) for p in sorted(glob.glob(os.path.join(ROOT, "results", "*", "report", "report.md")))]
    assert len(reports) >= 4
    pages = [os.path.relpath(p, ROOT) for p in ["README.md", *glob.glob(os.path.join(ROOT, "docs", "*.md"))]]
    assert set(PAGES) <= set(pages)
    for page in pages:
        text = read(page)
        assert len(list(readme_quotes(text))) >= PAGES.get(page, 0), page  # the checker really reads its quotes
        assert stale_quotes(text, reports) == [], page


def test_the_checker_finds_stale_and_accepts_rounded_quotes():
    report = (
        "| simple_spread_v3 | matd3 | 5 | -48.90 +- 1.19 | [-50.38, -47.42] | s1 -50.05, s2 -47.91, s3 -47.38 |\n"
        "| simple_speaker_listener_v4 | matd3_ahd | -34.4% [-54.5, -14.3] | -4.60 [-7.28, -1.91] (dof 4.7) |\n"
    )
    good = [
        "-48.90 +- 1.19 [-50.38, -47.42] (-50.05, -47.91, -47.38)",
        "-48.90 [-50.38, -47.42]",
        "MATD3 -48.9 [-50.4, -47.4] in prose",
        "-34.4% [-54.5, -14.3]",
        "(-4.6 [-7.3, -1.9])",
    ]
    for text in good:
        assert stale_quotes(text, [report]) == [], text
    stale = [
        "-48.90 +- 1.19 [-50.38, -47.42] (-50.05, -47.91, -47.39)",  # a per-seed value changed
        "-48.90 +- 1.19 [-50.38, -47.42] (-50.05, -47.91)",  # a seed fewer
        "-48.90 +- 1.20 [-50.38, -47.42]",  # the std
        "-48.79 [-50.38, -47.42]",  # the mean
        "+34.4% [-54.5, -14.3]",  # the sign
        "-34.4 [-54.5, -14.3]",  # not a percent in the report
        "-4.7 [-7.3, -1.9]",  # rounds wrong
        "-4.600 [-7.280, -1.910]",  # more decimals than the report has
    ]
    for text in stale:
        assert stale_quotes(text, [report]) == [text], text
    assert stale_quotes("a gap of -4.7\n[-7.3, -1.9] over a line break", [report]) == ["-4.7 [-7.3, -1.9]"]


# --- What the pages say about the runs, against their DONE files ---
def done_runs(folder):
    """{(env id, label, seed): (training seconds, env steps)} of the finished runs in folder."""
    runs = {}
    for done in glob.glob(os.path.join(ROOT, folder, "*", "*", "seed*", "DONE")):
        run = os.path.dirname(done)
        env_id, label, seed = run.split(os.sep)[-3:]
        with open(done) as f:
            seconds = float(f.read().split()[0])
        with open(os.path.join(run, "flags.json")) as f:
            steps = int(float(re.search(r'"--total-timesteps",\s*"([^"]+)"', f.read())[1]))
        runs[(env_id, label, int(seed[len("seed") :]))] = (seconds, steps)
    return runs


def minutes(runs):
    m = [s / 60 for s, _ in runs.values()]
    return f"{min(m):.0f}-{max(m):.0f}"


# docs/reproducing.md's cost table: | `results/X` | runs | steps | minutes | hours |, then | all | runs | | | hours |
COST_ROW = re.compile(r"^\| `(results/\w+)` \| (\d+) \| (\S+) \| (\d+-\d+) \| (\d+\.\d) \|$", re.M)
COST_ALL = re.compile(r"^\| all \| (\d+) \| \| \| (\d+\.\d) \|$", re.M)


def cost_table_errors(page, folders):
    """Differences between the page's cost table and {folder: done_runs(folder)}."""
    rows = {m[1]: m.groups()[1:] for m in COST_ROW.finditer(page)}
    errors = [f"{f}: no row" for f in folders if f not in rows] + [f"{f}: no runs" for f in rows if f not in folders]
    for folder, runs in folders.items():
        if folder in rows:
            steps = {s for _, s in runs.values()}
            want = (
                str(len(runs)),
                f"{steps.pop():.0e}".replace("+0", "") if len(steps) == 1 else "mixed",
                minutes(runs),
                f"{sum(s for s, _ in runs.values()) / 3600:.1f}",
            )
            if rows[folder] != want:
                errors.append(f"{folder}: page {rows[folder]}, committed {want}")
    total = COST_ALL.search(page)
    every = [s for runs in folders.values() for s, _ in runs.values()]
    want = (str(len(every)), f"{sum(every) / 3600:.1f}")
    if total is None or total.groups() != want:
        errors.append(f"all: page {total and total.groups()}, committed {want}")
    return errors


def test_the_cost_table_is_the_committed_runs():
    sweeps = glob.glob(os.path.join(ROOT, "results", "*", "sweep.json"))
    folders = {os.path.relpath(os.path.dirname(p), ROOT) for p in sweeps}
    assert len(folders) >= 7
    assert cost_table_errors(read("docs/reproducing.md"), {f: done_runs(f) for f in folders}) == []


def test_the_cost_table_check_finds_a_stale_a_missing_and_an_extra_row():
    folders = {
        "results/a": {("t", "x", 1): (600.0, 100000), ("t", "x", 2): (1200.0, 100000)},
        "results/b": {("t", "y", 1): (7200.0, 500000)},
    }
    good = "| `results/a` | 2 | 1e5 | 10-20 | 0.5 |\n| `results/b` | 1 | 5e5 | 120-120 | 2.0 |\n| all | 3 | | | 2.5 |\n"
    assert cost_table_errors(good, folders) == []
    assert len(cost_table_errors(good.replace("10-20", "10-21"), folders)) == 1  # minutes
    assert len(cost_table_errors(good.replace("| 2 | 1e5", "| 3 | 1e5"), folders)) == 1  # run count
    assert len(cost_table_errors(good.replace("| 0.5 |", "| 0.6 |"), folders)) == 1  # hours
    assert len(cost_table_errors(good.replace("| 2.5 |", "| 2.4 |"), folders)) == 1  # the total
    assert len(cost_table_errors(good.splitlines(True)[1] + good.splitlines(True)[2], folders)) == 1  # a missing row
    assert len(cost_table_errors(good + "| `results/c` | 1 | 1e5 | 1-1 | 0.0 |\n", folders)) == 1  # an extra row


def test_results_page_states_stage_2_as_committed():
    """docs/results.md: how many of paper_full's runs are in, their minutes and hours; the README's 1e5-step times."""
    page = re.sub(r"\s+", " ", read("docs/results.md"))
    runs = done_runs("results/paper_full")
    total = 5 * 3 * 4  # seeds x tasks x algorithms of sweeps/paper_full.json
    assert re.search(rf"\*\*{len(runs)} of its {total} runs\*\*", page), len(runs)
    assert f"one run took {minutes(runs)} min of training" in page
    assert f"{sum(s for s, _ in runs.values()) / 3600:.0f} hours in all" in page
    stage1 = {k: v for k, v in done_runs("results/paper_first").items() if k[:2] == ("simple_spread_v3", "matd3_ahd")}
    assert len(stage1) == 5
    assert f"runs took {minutes(stage1)} min per 1e5 steps" in re.sub(r"\s+", " ", read("README.md"))


def first_evaluations(folder, env_id, label, seed, rows=100):
    (path,) = glob.glob(os.path.join(ROOT, folder, env_id, label, f"seed{seed}", "runs", "*", "eval.csv"))
    with open(path) as f:
        return f.readlines()[: rows + 1]


def test_the_stage_1_and_2_runs_named_identical_are_and_no_others():
    """docs/results.md: MATD3's seed 1 on speaker-listener and spread repeats stage 1's first 1e5 steps bit for
    bit; the other seed-1 pairs part after the first evaluation."""
    page = re.sub(r"\s+", " ", read("docs/results.md"))
    assert "MATD3's seed 1 on speaker-listener and spread (both stages on the Xeon)" in page
    named = {("simple_speaker_listener_v4", "matd3"), ("simple_spread_v3", "matd3")}
    for env_id in ("simple_speaker_listener_v4", "simple_spread_v3", "simple_spread_multigoal"):
        for label in ("maddpg", "matd3", "matd3_ahd"):
            first, full = (first_evaluations(f"results/{s}", env_id, label, 1) for s in ("paper_first", "paper_full"))
            assert (first == full) == ((env_id, label) in named), (env_id, label)
            assert first[1].split(",")[0] == full[1].split(",")[0] == "1000"  # same evaluation steps


def test_the_readme_script_table_gives_each_scripts_lines_and_update():
    """The README's table of the three scripts: each one's `wc -l` and the method where its update starts."""
    with open(os.path.join(ROOT, "README.md")) as f:
        rows = [line.split("|") for line in f if line.startswith("| [`") and ".py`](" in line]
    assert len(rows) == 3
    for row in rows:
        script, lines, (cls, method) = row[1].split("`")[1], int(row[3]), row[4].strip(" `").split(".")
        with open(os.path.join(ROOT, script)) as f:
            text = f.read()
        assert lines == len(text.splitlines()), script
        assert f"class {cls}" in text and f"    def {method}(" in text, script
