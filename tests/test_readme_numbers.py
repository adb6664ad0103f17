"""Every interval the README quotes is in a committed report (results/*/report/report.md).

The README's result numbers are copied by hand from the reports that tools/report.py writes. When a
sweep adds seeds and the reports are regenerated, a number the README still quotes from the old
report would silently go stale; this test finds it. What it checks, for each README quote of the form

    M [L, H]                     a mean or a difference and its interval (prose or table)
    M +- S [L, H]                with the std over seeds
    M [L, H] (v1, v2, ...)       with the per-seed values (M +- S [L, H] (...) too)

(numbers may carry a sign and a %): some report holds the same numbers in one row, as
`M +- S | [L, H] | s1 v1, s2 v2` (a per-task table) or `M [L, H]` (a difference cell). A README
number with fewer decimals than the report's (prose rounds, "+3.2 [-0.1, 6.5]") matches the report
number it rounds.
"""
import glob
import os
import re

from helpers import ROOT

NUM = r"[+-]?\d+\.\d+%?"
README_QUOTE = re.compile(
    rf"(?<![\w.+-])(?P<m>{NUM})(?: \+- (?P<s>\d+\.\d+))? \[(?P<l>{NUM}), (?P<h>{NUM})\]"
    rf"(?: \((?P<v>(?:{NUM}, )+{NUM})\))?"
)
# in a report: "M +- S | [L, H] | s1 v1, s2 v2 |" (per-task tables) and "M [L, H]" (differences)
REPORT_STAT = re.compile(
    rf"\| (?P<m>{NUM}) \+- (?P<s>\d+\.\d+) \| \[(?P<l>{NUM}), (?P<h>{NUM})\] \|(?: (?P<v>(?:s\d+ {NUM}, )*s\d+ {NUM}) \|)?"
)
REPORT_DIFF = re.compile(rf"(?<![\w.+-])(?P<m>{NUM}) \[(?P<l>{NUM}), (?P<h>{NUM})\]")


def quote(m, s, l, h, v):
    return {"m": m, "s": s, "l": l, "h": h, "v": v}


def readme_quotes(text):
    for match in README_QUOTE.finditer(text):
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


def test_every_interval_in_the_readme_is_in_a_committed_report():
    with open(os.path.join(ROOT, "README.md")) as f:
        readme = f.read()
    reports = []
    for path in sorted(glob.glob(os.path.join(ROOT, "results", "*", "report", "report.md"))):
        with open(path) as f:
            reports.append(f.read())
    assert len(reports) >= 4
    assert len(list(readme_quotes(readme))) >= 40  # the checker really reads the README's quotes
    assert stale_quotes(readme, reports) == []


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


# The README's table of stage-2 runs (task, label, seed, minutes, pieces) against results/paper_full.
TASKS = {"speaker-listener": "simple_speaker_listener_v4", "spread": "simple_spread_v3",
         "multigoal": "simple_spread_multigoal"}
RUN_ROW = re.compile(
    r"^\| (?P<task>[\w-]+) \| `(?P<label>\w+)` \| (?P<seed>\d+) \| (?P<minutes>\d+) \| (?P<pieces>\d+) \|", re.M)
RUN_COUNT = re.compile(r"\*\*have (\d+) of their 60\s+runs\*\*")
RUN_RANGE = re.compile(r"the runs took (\d+)-(\d+) min each")


def readme_runs(readme):
    """{(env id, label, seed): (minutes, pieces)} of the README's run table."""
    rows = {}
    for m in RUN_ROW.finditer(readme):
        key = (TASKS[m["task"]], m["label"], int(m["seed"]))
        assert key not in rows, f"{key} twice in the README's run table"
        rows[key] = (int(m["minutes"]), int(m["pieces"]))
    return rows


def committed_runs(folder):
    """{(env id, label, seed): (minutes, pieces)} from each finished run's DONE and seconds files."""
    runs = {}
    for done in glob.glob(os.path.join(folder, "*", "*", "seed*", "DONE")):
        run = os.path.dirname(done)
        env_id, label = run.split(os.sep)[-3:-1]
        with open(done) as f:
            seconds = float(f.read().split()[0])
        with open(os.path.join(run, "seconds")) as f:
            pieces = sum(1 for line in f if line.strip())
        runs[(env_id, label, int(os.path.basename(run)[len("seed"):]))] = (round(seconds / 60), pieces)
    return runs


def run_table_errors(readme, runs):
    rows = readme_runs(readme)
    errors = [f"{key}: README {rows.get(key)}, committed {runs.get(key)}"
              for key in sorted(set(rows) | set(runs)) if rows.get(key) != runs.get(key)]
    count = RUN_COUNT.search(readme)
    if count is None or int(count[1]) != len(runs):
        errors.append(f"run count: README {count and count[1]}, committed {len(runs)}")
    spread = RUN_RANGE.search(readme)
    minutes = [m for m, _ in runs.values()]
    if minutes and (spread is None or (int(spread[1]), int(spread[2])) != (min(minutes), max(minutes))):
        errors.append(f"range: README {spread and spread.groups()}, committed {min(minutes)}-{max(minutes)}")
    return errors


def test_the_readme_run_table_is_the_committed_stage_2_runs():
    with open(os.path.join(ROOT, "README.md")) as f:
        readme = f.read()
    runs = committed_runs(os.path.join(ROOT, "results", "paper_full"))
    assert len(runs) >= 17
    assert run_table_errors(readme, runs) == []


def test_the_run_table_check_finds_a_missing_a_stale_and_an_extra_row(tmp_path):
    for label, seed, seconds, pieces in [("maddpg", 1, 6840.0, 1), ("matd3", 2, 10472.4, 2)]:
        run = tmp_path / "simple_spread_v3" / label / f"seed{seed}"
        run.mkdir(parents=True)
        (run / "DONE").write_text(f"{seconds:.0f} s, 500000 steps\n")
        (run / "seconds").write_text("100.0 s on X, 2 cores, 1 thread\n" * pieces)
    runs = committed_runs(str(tmp_path))
    assert runs == {("simple_spread_v3", "maddpg", 1): (114, 1), ("simple_spread_v3", "matd3", 2): (175, 2)}
    head = "**have 2 of their 60\nruns**; the runs took 114-175 min each\n"
    good = "| spread | `maddpg` | 1 | 114 | 1 | EPYC |\n| spread | `matd3` | 2 | 175 | 2 | Xeon |\n"
    assert run_table_errors(head + good, runs) == []
    assert len(run_table_errors(head + good.replace("| 175 |", "| 174 |"), runs)) == 1  # stale minutes
    assert len(run_table_errors(head + good.replace("| 2 | Xeon", "| 1 | Xeon"), runs)) == 1  # pieces
    assert len(run_table_errors(head + good.splitlines(True)[0], runs)) == 1  # a run missing
    extra = good + "| multigoal | `matd3` | 1 | 105 | 2 | EPYC |\n"
    assert len(run_table_errors(head + extra, runs)) == 1  # a row no run backs
    assert len(run_table_errors(head.replace("have 2", "have 3") + good, runs)) == 1  # the count
    assert len(run_table_errors(head.replace("114-175", "57-175") + good, runs)) == 1  # the range
