"""Every flag keeps its name and default (tests/flags.json): renaming one breaks users' commands and sweep files.
Change the file only on purpose, with the flag's docs."""
import dataclasses
import json
import os
import runpy

import pytest
from helpers import ROOT


@pytest.mark.parametrize("script", ["maddpg.py", "matd3.py", "matd3_ahd.py"])
def test_flags_keep_their_names_and_defaults(script):
    with open(os.path.join(ROOT, "tests", "flags.json")) as f:
        want = json.load(f)[script]
    args = runpy.run_path(os.path.join(ROOT, script), run_name="flags")["Args"]
    assert {f.name: f.default for f in dataclasses.fields(args)} == want
