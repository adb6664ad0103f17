"""--compile: the compiled losses compute the eager maths (50 updates from one state agree to 1e-5 on the CPU, to 1e-4
on a GPU, whose kernels sum in other orders), each in one graph (fullgraph) that is not compiled again after warm-up;
where compiling fails, one line and the run goes on eagerly, the same run as without --compile."""

import dataclasses
import os
import shutil

import pytest
import torch
from helpers import TINY, read_eval, run_dir, run_script
from test_equivalence import random_transitions

import maddpg
import matd3
import matd3_ahd

DEVICES = [
    pytest.param(
        "cpu", marks=pytest.mark.skipif(not shutil.which(os.environ.get("CXX", "g++")), reason="no C++ compiler")
    ),
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")),
]
CASES = [  # (script, task): heterogeneous agents (the index_select path), homogeneous, IS weights
    (matd3, "simple_speaker_listener_v4", False),
    (maddpg, "simple_spread_v3", False),
    (matd3_ahd, "simple_spread_v3", True),
]


def parameters(learner):
    return [
        p.detach().clone() for k, v in vars(learner).items() if isinstance(v, torch.nn.Module) for p in v.parameters()
    ]


def train(learner, batches, seed):
    """Critic updates on `batches`, the actors on every second; the losses of each."""
    torch.manual_seed(seed)  # the target policy noise: the same draws for both learners
    losses = []
    for k, (batch, weights) in enumerate(batches):
        qf_loss, td_abs = learner.update_critic(batch, weights)
        if k % 2:
            losses.append(learner.update_actor(batch))
        losses += [qf_loss, td_abs]  # kept past later updates (CUDA graphs reuse their outputs' memory)
    return losses


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("module, env_id, is_weights", CASES, ids=[c[0].__name__ for c in CASES])
def test_compiled_updates_match_eager_and_do_not_recompile(module, env_id, is_weights, device, capsys):
    env = module.make_env(env_id)
    spec = module.EnvSpec(env)
    rb = random_transitions(module, env, spec)
    learner_class = module.MADDPG if module is maddpg else module.MATD3
    args = module.Args(env_id=env_id, batch_size=128)
    torch.manual_seed(0)
    eager = learner_class(spec, args, torch.device(device))
    fast = learner_class(spec, dataclasses.replace(args, compile=True), torch.device(device))
    for key, value in vars(eager).items():
        if isinstance(value, torch.nn.Module):
            getattr(fast, key).load_state_dict(value.state_dict())
    gen = torch.Generator().manual_seed(3)
    batches = []
    for _ in range(60):
        batch, weights, _ = rb.sample(128)
        weights = torch.rand(128, generator=gen) * 0.9 + 0.1 if is_weights else weights
        batches.append(({k: v.to(device) for k, v in batch.items()}, weights.to(device)))

    expected, got = train(eager, batches[:50], seed=7), train(fast, batches[:50], seed=7)
    tol = 1e-5 if device == "cpu" else 1e-4
    for a, b in zip(expected, got):
        torch.testing.assert_close(b, a, rtol=tol, atol=tol)
    for a, b in zip(parameters(eager), parameters(fast)):
        torch.testing.assert_close(b, a, rtol=tol, atol=tol)

    with torch._dynamo.config.patch(error_on_recompile=True):  # warmed up: no new graph for the same shapes
        train(fast, batches[50:], seed=8)
    if device == "cuda":  # CUDA graphs were used, not skipped
        assert torch._dynamo.utils.counters["inductor"]["cudagraph_skips"] == 0
    out = capsys.readouterr().out
    # compiled (fullgraph: a graph break would have raised, and the losses would run eagerly)
    assert "critic_loss forward compiled in" in out and "actor_loss forward compiled in" in out, out
    assert "runs eagerly" not in out, out


def test_a_failed_compile_runs_eagerly_with_one_line(tmp_path):
    """No C++ compiler for inductor's CPU code: one warning per loss, and the run equals the one without --compile."""
    env = {**os.environ, "CXX": str(tmp_path / "no-such-compiler"), "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "cache")}
    (tmp_path / "eager").mkdir(), (tmp_path / "compile").mkdir()
    plain = run_script("matd3.py", TINY, tmp_path / "eager")
    failed = run_script("matd3.py", [*TINY, "--compile"], tmp_path / "compile", env=env)
    warnings = [line for line in failed.stdout.splitlines() if line.startswith("warning: --compile")]
    assert len(warnings) == 2 and all("runs eagerly" in w for w in warnings), failed.stdout
    assert "Traceback" not in failed.stderr, failed.stderr
    assert read_eval(run_dir(tmp_path / "compile")) == read_eval(run_dir(tmp_path / "eager")), plain.stdout


@pytest.mark.parametrize("module", [matd3, maddpg, matd3_ahd])
def test_a_torch_that_cannot_compile_runs_eagerly(module, monkeypatch, capsys):
    """torch.compile itself refusing (an old torch, a Python its dynamo does not support): one line, eager results."""

    def refuse(*args, **kwargs):
        raise RuntimeError("Dynamo is not supported on this Python")

    monkeypatch.setattr(torch, "compile", refuse)
    square = module.compiled(lambda x: x * x, torch.device("cpu"))
    assert square(torch.tensor(3.0)) == 9.0 and square(torch.tensor(4.0)) == 16.0
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and "runs eagerly (RuntimeError: Dynamo is not supported" in out, out


@pytest.mark.parametrize("module", [matd3, maddpg, matd3_ahd])
def test_an_eager_fallback_on_cuda_does_not_copy_outputs(module, monkeypatch):
    """The copies that outlive a CUDA graph's replay are for a graph: once the losses run eagerly, none are made."""

    def refuse(*args, **kwargs):
        raise RuntimeError("Dynamo is not supported on this Python")

    monkeypatch.setattr(torch, "compile", refuse)
    loss = torch.tensor(1.0)
    fixed = module.compiled(lambda: loss, torch.device("cuda"))  # the device only decides on CUDA graphs here
    assert fixed() is loss and fixed() is loss and fixed() is loss
