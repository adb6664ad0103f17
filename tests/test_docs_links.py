"""Every relative link and image in README.md and docs/*.md resolves: the file exists, and a #anchor names a
heading of the page it points to (GitHub's anchors: the heading in lower case, punctuation dropped, spaces
as hyphens)."""

import glob
import os
import re

from helpers import ROOT

LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")  # [text](target), ![alt](target)
HTML = re.compile(r"<(?:img|a)\s[^>]*?(?:src|href)=\"([^\"]+)\"", re.I)
EXTERNAL = re.compile(r"^[a-z][a-z0-9+.-]*:", re.I)  # https:, mailto:, ...


def prose(text):
    """The page without fenced code blocks and inline code, where brackets are not links."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    return re.sub(r"`[^`\n]*`", "code", text)


def anchors(text):
    """The anchors GitHub gives the headings of a Markdown page (a repeated heading gets -1, -2, ...)."""
    seen, out = {}, set()
    for heading in re.findall(r"^#{1,6}\s+(.+?)\s*#*\s*$", prose(text), re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")
        out.add(f"{slug}-{seen[slug]}" if slug in seen else slug)
        seen[slug] = seen.get(slug, 0) + 1
    return out


def broken_links(path):
    """The relative links and images of the Markdown file at path that do not resolve."""
    with open(path) as f:
        text = f.read()
    targets = LINK.findall(prose(text)) + HTML.findall(prose(text))
    broken = []
    for target in targets:
        if EXTERNAL.match(target):
            continue
        file, _, anchor = target.partition("#")
        dest = os.path.normpath(os.path.join(os.path.dirname(path), file)) if file else path
        if not os.path.exists(dest):
            broken.append(target)
        elif anchor and dest.endswith(".md"):
            with open(dest) as f:
                if anchor not in anchors(f.read()):
                    broken.append(target)
    return broken


def pages():
    return [os.path.join(ROOT, "README.md"), *sorted(glob.glob(os.path.join(ROOT, "docs", "*.md")))]


def test_every_relative_link_and_image_resolves():
    checked = 0
    for page in pages():
        assert broken_links(page) == [], os.path.relpath(page, ROOT)
        with open(page) as f:
            checked += len(LINK.findall(prose(f.read())))
    assert checked >= 30  # the pages really have links, and the pattern finds them


def test_the_checker_finds_broken_links_and_anchors(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "fig.png").write_bytes(b"")
    (tmp_path / "docs" / "page.md").write_text(
        "# A page\n\n## Stage 2 (5e5 steps, the paper's budget)\n\n## Notes\n\n## Notes\n"
    )
    readme = tmp_path / "README.md"
    good = (
        "[page](docs/page.md) ![fig](fig.png) [x](docs/page.md#stage-2-5e5-steps-the-papers-budget) "
        "[y](docs/page.md#notes-1) [top](#title) [web](https://example.org/missing) `[no](link.md)`\n"
        "# Title\n```\n[not a link](nowhere.md)\n```\n"
    )
    readme.write_text(good)
    assert broken_links(str(readme)) == []
    bad = {
        "[gone](docs/gone.md)": "docs/gone.md",
        "![fig](figure.png)": "figure.png",
        "[x](docs/page.md#stage-2)": "docs/page.md#stage-2",
        "[y](docs/page.md#notes-2)": "docs/page.md#notes-2",
        "[z](#no-such-heading)": "#no-such-heading",
        '<img src="missing.gif">': "missing.gif",
        "[up](../no-such-page.md)": "../no-such-page.md",
    }
    for link, target in bad.items():
        readme.write_text(good + link + "\n")
        assert broken_links(str(readme)) == [target], link
