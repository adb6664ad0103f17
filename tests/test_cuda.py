"""--cuda on a GPU (skipped where there is none): each script trains there; its checkpoint resumes on the CPU, and a
CPU checkpoint on the GPU; --cuda --compile compiles both losses (CUDA graphs) and trains."""

import os

import pytest
import torch
from helpers import TINY, read_eval, run_dir, run_script
from test_resume import CASES, FLAGS

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (torch.cuda.is_available())")
HALF = ["--total-timesteps", "400", "--checkpoint-every", "400"]  # FLAGS train 800 steps; the resume goes on to 800


@pytest.mark.parametrize("script", sorted(CASES))
@pytest.mark.parametrize("first, then", [(["--cuda"], []), ([], ["--cuda"])], ids=["gpu-then-cpu", "cpu-then-gpu"])
def test_a_checkpoint_moves_between_gpu_and_cpu(script, first, then, tmp_path):
    run_script(script, [*FLAGS, *CASES[script], *HALF, *first], tmp_path)
    ckpt = os.path.join(run_dir(tmp_path), "checkpoint.pt")
    out = run_script(script, ["--resume", ckpt, "--total-timesteps", "800", *then], tmp_path)
    assert "resuming" in out.stdout and "empty replay buffer" not in out.stdout and "done: 800 steps" in out.stdout
    assert [int(row["global_step"]) for row in read_eval(run_dir(tmp_path))] == list(range(100, 801, 100))


@pytest.mark.parametrize("script", sorted(CASES))
def test_cuda_compile_trains_with_both_losses_compiled(script, tmp_path):
    out = run_script(script, [*TINY, *CASES[script], "--cuda", "--compile"], tmp_path)
    assert "critic_loss forward compiled in" in out.stdout and "actor_loss forward compiled in" in out.stdout, (
        out.stdout
    )
    assert "runs eagerly" not in out.stdout and "no GPU is available" not in out.stdout, out.stdout
    assert "skipping cudagraphs" not in out.stderr, out.stderr
    assert len(read_eval(run_dir(tmp_path))) == 2
