"""What the scripts repeat stays identical: every top-level function, class and constant that two or more of
them define has the same source (its `ast` segment, comments inside it included) in each, wherever each
script puts it, unless it is one of the few that are each script's own (SCRIPT_OWN)."""

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ["maddpg.py", "matd3.py", "matd3_ahd.py"]
# The pieces that must be shared, and by which scripts (so that renaming one copy cannot hide a difference).
ALL = """EVAL_SEED_OFFSET EXIT_STOPPED COMMON_RULES say fail parse_args check_args ENV_IDS make_env EnvSpec setup
user_env BatchedLinear BatchedMLP clip_grad_norm_per_agent_ make_adam soft_update_ linear_schedule ReplayBuffer
check_buffer_memory check_finite compiled paper_return evaluate write_gif log_eval evaluate_saved
open_run model_record read_saved load_actor resume_args env_state set_env_state run_state restore
save_checkpoint StopFlag end_run""".split()
EXPECTED = {
    **dict.fromkeys(ALL, SCRIPTS),
    **dict.fromkeys(
        ("AEP_RULES", "AdaptiveExploration", "aep_threshold", "aep_sigma", "prefixed_flags"),
        ["maddpg.py", "matd3_ahd.py"],
    ),
    **dict.fromkeys(("TD3_RULES", "td3_target", "smoothed_target_actions", "MATD3"), ["matd3.py", "matd3_ahd.py"]),
}
# Each script's own: its flags, its loop and logging, its table of rules and their check.
SCRIPT_OWN = {"Args", "main", "log_update", "RULES", "validate"}


def definitions(script):
    """name -> source of every top-level def, class and assignment to one name (with its decorators)."""
    with open(os.path.join(ROOT, script)) as f:
        text = f.read()
    lines = text.splitlines(keepends=True)
    found = {}
    for node in ast.parse(text).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            name = node.name
        elif isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            name = node.targets[0].id
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            name = node.target.id
        else:
            continue
        assert name not in found, f"{script}: {name} is defined twice"
        start = min([node.lineno] + [d.lineno for d in getattr(node, "decorator_list", [])])
        found[name] = "".join(lines[start - 1 : node.end_lineno])
    return found


@pytest.fixture(scope="module")
def defs():
    return {script: definitions(script) for script in SCRIPTS}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_expected_pieces_are_where_they_belong(name, defs):
    assert [s for s in SCRIPTS if name in defs[s]] == EXPECTED[name]


def test_every_repeated_piece_is_identical(defs):
    names = set().union(*(defs[s] for s in SCRIPTS)) - SCRIPT_OWN
    checked = 0
    for name in sorted(names):
        holders = [s for s in SCRIPTS if name in defs[s]]
        for script in holders[1:]:
            assert defs[script][name] == defs[holders[0]][name], f"{name} differs between {holders[0]} and {script}"
        checked += len(holders) > 1
    assert checked >= len(EXPECTED)


def test_each_script_keeps_its_own_pieces(defs):
    for script in SCRIPTS:
        assert SCRIPT_OWN <= set(defs[script]), script
