"""tools/mpe2_rollouts.py, the check behind pinning mpe2: it finds two copies of one release identical and a copy
with changed physics different."""
import os
import shutil
import subprocess
import sys

import mpe2
from helpers import ROOT


def test_rollouts_tell_a_changed_release_from_the_same_one(tmp_path):
    source = os.path.dirname(mpe2.__file__)
    for name in ("a", "b", "changed"):
        shutil.copytree(source, tmp_path / name / "mpe2", ignore=shutil.ignore_patterns("__pycache__"))
    core = tmp_path / "changed" / "mpe2" / "_mpe_utils" / "core.py"
    text = core.read_text()
    assert "self.damping: float = 0.25" in text
    core.write_text(text.replace("self.damping: float = 0.25", "self.damping: float = 0.24"))
    tool = [sys.executable, os.path.join(ROOT, "tools", "mpe2_rollouts.py")]
    same = subprocess.run([*tool, str(tmp_path / "a"), str(tmp_path / "b")], capture_output=True, text=True,
                          timeout=300)
    assert same.returncode == 0 and same.stdout.count("identical across 2") == 3, same.stdout + same.stderr
    other = subprocess.run([*tool, str(tmp_path / "a"), str(tmp_path / "changed")], capture_output=True, text=True,
                           timeout=300)
    assert other.returncode == 1 and other.stdout.count("DIFFERENT") == 3, other.stdout + other.stderr
