"""One learning check per script: a short run beats the random policy on simple_speaker_listener_v4.

Budget and margin were calibrated on seeds 1-5 (docs/usage.md, "Tests"): 6000 steps, batch 128.
"""
import numpy as np
import pytest
from helpers import read_eval, run_dir, run_script

import matd3

ENV_ID = "simple_speaker_listener_v4"
EPISODES = 20
# Team-return points above the random policy. Calibration (6000 steps, batch 128, 20 eval episodes),
# margin over random on seeds 1-5: maddpg 34.2 11.5 36.8 48.2 29.4; matd3 42.8 23.2 37.9 39.9 33.9;
# matd3_ahd (all mechanisms on) 32.2 32.0 38.8 29.7 33.3. The test runs seed 1.
MARGIN = 10.0


def random_policy_return(seed):
    """Uniform random actions on the same evaluation env seed stream that the scripts use."""
    env = matd3.make_env(ENV_ID)
    spec = matd3.EnvSpec(env)
    env.reset(seed=seed + 100_000)
    rng = np.random.default_rng(seed)
    returns = []
    for _ in range(EPISODES):
        env.reset()
        ret = 0.0
        while env.agents:
            _, rew, _, _, _ = env.step(spec.env_actions(rng.uniform(-1, 1, (spec.n, spec.act_pad)).astype(np.float32)))
            ret += sum(rew.values())
        returns.append(ret)
    return float(np.mean(returns))


@pytest.mark.parametrize("script", ["maddpg.py", "matd3.py", "matd3_ahd.py"])
def test_short_run_beats_random_policy(script, tmp_path):
    seed = 1
    run_script(script, ["--env-id", ENV_ID, "--seed", str(seed), "--total-timesteps", "6000", "--batch-size", "128",
                        "--eval-every", "6000", "--eval-episodes", str(EPISODES)], tmp_path)
    trained = float(read_eval(run_dir(tmp_path))[-1]["team_return"])
    assert trained > random_policy_return(seed) + MARGIN
