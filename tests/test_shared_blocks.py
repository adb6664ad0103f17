"""The blocks that the scripts repeat (marked `# --- shared: NAME ---`) stay identical across files."""
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ["maddpg.py", "matd3.py", "matd3_ahd.py"]
# every block that must exist, and in which scripts
EXPECTED = {
    "validation": SCRIPTS,
    "env helpers": SCRIPTS,
    "networks": SCRIPTS,
    "replay buffer": SCRIPTS,
    "evaluation": SCRIPTS,
    "checkpoints": SCRIPTS,
    "aep": ["maddpg.py", "matd3_ahd.py"],
    "matd3 learner": ["matd3.py", "matd3_ahd.py"],
}


def blocks(path):
    text = open(os.path.join(ROOT, path)).read()
    found = {}
    for m in re.finditer(r"^# --- shared: (.+?) ---\n(.*?)^# --- end shared ---$", text, re.S | re.M):
        assert m.group(1) not in found, f"{path}: block {m.group(1)!r} appears twice"
        found[m.group(1)] = m.group(2)
    opened = len(re.findall(r"^# --- shared: ", text, re.M))
    assert opened == len(found), f"{path}: an unclosed shared block"
    return found


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_shared_block_identical(name):
    copies = {script: blocks(script).get(name) for script in SCRIPTS}
    holders = [s for s, b in copies.items() if b is not None]
    assert holders == EXPECTED[name], f"block {name!r} found in {holders}"
    first = copies[holders[0]]
    for script in holders[1:]:
        assert copies[script] == first, f"block {name!r} differs between {holders[0]} and {script}"


def test_no_unexpected_blocks():
    names = set().union(*(blocks(s) for s in SCRIPTS))
    assert names == set(EXPECTED)
