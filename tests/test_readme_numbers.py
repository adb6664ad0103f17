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
