"""Wiring, not units: the scripts' own training loops (main) with recording doubles of their classes.

Each test loads a script as a module, swaps one of its classes for a subclass that records what the
loop passes to it, and runs the script's main() for a few hundred steps.
"""
import os
import runpy
import signal
import sys

import numpy as np
import pytest
import torch
from helpers import ROOT

FLAGS = ["--total-timesteps", "300", "--learning-starts", "64", "--batch-size", "32", "--buffer-size", "1000",
         "--eval-every", "300", "--eval-episodes", "1"]


def run_main(namespace, argv, cwd, monkeypatch):
    monkeypatch.chdir(cwd)
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        namespace["main"](namespace["parse_args"](argv))
    finally:  # main installs its own Ctrl-C handling
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])


def load(script):
    """The script's module globals, the ones its functions see (run_path itself returns a copy)."""
    return runpy.run_path(os.path.join(ROOT, script), run_name="wiring")["main"].__globals__


def test_hsp_gets_the_td_errors_of_the_batch_just_updated(tmp_path, monkeypatch):
    ns = load("matd3_ahd.py")
    log, learners = [], []

    class RecordingBuffer(ns["ClusteredReplayBuffer"]):
        def sample_prioritized(self, batch_size):
            slots, weights = super().sample_prioritized(batch_size)
            log.append(("sample", slots.clone(), weights.clone(), self.get(slots)["obs"].clone()))
            return slots, weights

        def update_priorities(self, slots, td):
            log.append(("update", slots.clone(), td.clone()))
            super().update_priorities(slots, td)

        def add(self, obs, act, rew, next_obs, done):
            before = torch.get_rng_state()
            slot = super().add(obs, act, rew, next_obs, done)
            after = torch.get_rng_state()
            torch.set_rng_state(before)  # the same target-smoothing noise as the script's own call
            expected = float(learners[0].td_errors(self.get(torch.tensor([slot]))).mean()) + 1e-6
            torch.set_rng_state(after)
            log.append(("add", slot, float(self.priority[slot]), expected))
            return slot

    class RecordingLearner(ns["MATD3"]):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            learners.append(self)

        def update_critic(self, batch, weights):
            losses, td = super().update_critic(batch, weights)
            log.append(("critic", batch["obs"].clone(), weights.clone(), td.clone()))
            return losses, td

    ns["ClusteredReplayBuffer"], ns["MATD3"] = RecordingBuffer, RecordingLearner
    run_main(ns, [*FLAGS, "--hsp-refit-every", "100", "--hsp-fit-samples", "200"], tmp_path, monkeypatch)
    adds = [e for e in log if e[0] == "add"]
    assert len(adds) == 300
    for _, slot, priority, expected in adds:  # a new transition's priority: its TD error under the current networks
        assert priority == pytest.approx(expected, rel=1e-6)
    steps = [e for e in log if e[0] != "add"]
    assert len(steps) == 3 * (300 - 64)
    for k in range(0, len(steps), 3):
        sample, critic, update = steps[k : k + 3]
        assert (sample[0], critic[0], update[0]) == ("sample", "critic", "update")
        torch.testing.assert_close(critic[1], sample[3])  # the critic trains on the sampled slots' data
        torch.testing.assert_close(critic[2], sample[2])  # with their IS weights
        torch.testing.assert_close(update[1], sample[1])  # and their priorities become
        torch.testing.assert_close(update[2], critic[3].mean(0))  # this update's |delta|, mean over agents


def test_aep_and_ddu_read_this_steps_td_and_set_the_noise_and_the_actor_delay(tmp_path, monkeypatch):
    """AEP gets delta_i = mean |y_i - Q1_i| of the batch the critic just trained on, and its sigma_i is the std of
    agent i's exploration noise; DDU gets TD_t = mean_i delta_i, and the actor updates exactly when
    t mod I_t = 0 with the I_t that DDU returned at this step t (Eq. 6-7, Eq. 13, Table 4)."""
    ns = load("matd3_ahd.py")
    log, learners, aeps = [], [], []

    class RecordingLearner(ns["MATD3"]):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            learners.append(self)

        def update_critic(self, batch, weights):
            losses, td = super().update_critic(batch, weights)
            log.append(("critic", td.clone()))
            return losses, td

        def update_actor(self, batch):
            log.append(("actor",))
            return super().update_actor(batch)

    class RecordingAEP(ns["AdaptiveExploration"]):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            aeps.append(self)

        def update(self, delta):
            log.append(("aep", delta.clone()))
            return super().update(delta)

    class RecordingDDU(ns["DynamicDelay"]):
        def update(self, td_t):
            interval = super().update(td_t)
            log.append(("ddu", td_t.clone(), interval))
            return interval

    class RecordingBuffer(ns["ClusteredReplayBuffer"]):
        def add(self, obs, act, rew, next_obs, done):  # nothing has changed the actor or sigma since it acted
            with torch.no_grad():
                policy = learners[0].actor(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(1)).squeeze(1)
            act = torch.as_tensor(act)
            noise = (act - policy) / aeps[0].sigma.unsqueeze(1)  # in units of each agent's sigma
            log.append(("act", noise[act.abs() < 1]))  # clipped actions do not show their noise
            return super().add(obs, act, rew, next_obs, done)

    ns["MATD3"], ns["AdaptiveExploration"], ns["DynamicDelay"] = RecordingLearner, RecordingAEP, RecordingDDU
    ns["ClusteredReplayBuffer"] = RecordingBuffer
    # sigma_max 0.5: AEP's noise is far from the schedule's 0.2, so a loop that used the schedule would show it;
    # DDU where every TD is "stable and low" (Table 3): the interval falls from 2 to 1 at the first period
    run_main(ns, [*FLAGS, "--total-timesteps", "600", "--aep-sigma-max", "0.5", "--ddu-period", "10", "--ddu-band", "100",
                  "--ddu-low", "100",
                  "--hsp-refit-every", "200", "--hsp-fit-samples", "200"], tmp_path, monkeypatch)
    noise = torch.cat([e[1] for e in log if e[0] == "act"])
    assert len(noise) > 2000 and abs(float(noise.mean())) < 0.1 and 0.85 < float(noise.std()) < 1.1
    steps, current = [], None
    for entry in (e for e in log if e[0] != "act"):
        if entry[0] == "critic":
            current = [entry]
            steps.append(current)
        else:
            current.append(entry)
    assert len(steps) == 600 - 64
    intervals = []
    for t, step in enumerate(steps, start=1):
        kinds = [e[0] for e in step]
        assert kinds[:3] == ["critic", "aep", "ddu"], kinds
        td = step[0][1]  # |y - Q1| [agents, batch] of this step's critic update
        torch.testing.assert_close(step[1][1], td.mean(1), rtol=0, atol=0)  # delta_i
        torch.testing.assert_close(step[2][1], td.mean(1).mean(), rtol=0, atol=0)  # TD_t
        interval = step[2][2]
        intervals.append(interval)
        assert kinds[3:] == (["actor"] if t % interval == 0 else []), (t, interval, kinds)
    assert intervals[:10] == [2] * 9 + [1] and set(intervals[10:]) == {1}  # DDU changed the delay mid-run


@pytest.mark.parametrize("script", ["maddpg.py", "matd3.py", "matd3_ahd.py"])
def test_the_loop_stores_terminations_not_truncations(script, tmp_path, monkeypatch):
    """simple_spread only truncates (every stored done is 0); multi_robot_nav terminates on a collision
    (some stored dones are 1, each on an episode's last step)."""
    for env_id in ("simple_spread_v3", "multi_robot_nav"):
        ns = load(script)
        stored = []

        class RecordingReplay(ns["ReplayBuffer"]):
            def add(self, obs, act, rew, next_obs, done):
                stored.append(np.asarray(done, dtype=np.float32).copy())
                return super().add(obs, act, rew, next_obs, done)

        ns["ReplayBuffer"] = RecordingReplay
        if "ClusteredReplayBuffer" in ns:
            class RecordingClustered(RecordingReplay, ns["ClusteredReplayBuffer"]):
                pass

            ns["ClusteredReplayBuffer"] = RecordingClustered
        (tmp_path / env_id).mkdir(exist_ok=True)
        run_main(ns, [*FLAGS, "--env-id", env_id, "--seed", "3"], tmp_path / env_id, monkeypatch)
        done = np.array(stored)
        assert len(done) == 300
        if env_id == "simple_spread_v3":
            assert done.sum() == 0  # 12 truncations at the 25-step limit, all bootstrapped
        else:
            assert done.sum() > 0 and set(np.unique(done)) <= {0.0, 1.0}


def test_is_weights_reach_the_critic_loss():
    ns = load("matd3_ahd.py")
    env = ns["make_env"]("simple_spread_v3")
    spec = ns["EnvSpec"](env)
    args = ns["Args"]()
    rb = ns["ReplayBuffer"](64, spec, "cpu")
    rng = np.random.default_rng(0)
    for _ in range(32):
        rb.add(rng.normal(size=(spec.n, spec.obs_pad)), rng.uniform(-1, 1, (spec.n, spec.act_pad)),
               rng.normal(size=spec.n), rng.normal(size=(spec.n, spec.obs_pad)), np.zeros(spec.n))
    batch = rb.get(torch.arange(32))
    weights = torch.from_numpy(rng.uniform(0.1, 1.0, 32)).float()
    torch.manual_seed(0)
    learners = [ns["MATD3"](spec, args, "cpu") for _ in range(3)]
    state = {k: v.state_dict() for k, v in vars(learners[0]).items() if hasattr(v, "state_dict")}
    for other in learners[1:]:
        for key, value in state.items():
            getattr(other, key).load_state_dict(value)
    hand, weighted, unit = learners
    torch.manual_seed(1)  # the same target-smoothing noise in all three
    y = hand.td_target(batch)
    x = hand.joint(batch["obs"], batch["act"]).expand(spec.n, -1, -1)
    q = torch.cat([hand.qf1(x), hand.qf2(x)]).squeeze(-1)
    expected = (weights * (q - y.repeat(2, 1)) ** 2).mean(1).detach()  # mean(w (y - Q)^2) per critic
    torch.manual_seed(1)
    loss_w, _ = weighted.update_critic(batch, weights)
    torch.manual_seed(1)
    loss_1, _ = unit.update_critic(batch, torch.ones(32))  # uniform replay's unit weights
    torch.testing.assert_close(loss_w, expected)
    assert not torch.allclose(loss_w, loss_1)
    changed = [not torch.equal(a, b) for a, b in zip(weighted.qf1.parameters(), unit.qf1.parameters())]
    assert all(changed)  # a different gradient step


def test_a_new_transitions_priority_is_the_critic_updates_td():
    """td_errors (HSP's priority of a stored transition) is the |y - Q1| that update_critic returns for the same
    batch, computed before its gradient step, with the same target-smoothing noise."""
    ns = load("matd3_ahd.py")
    env = ns["make_env"]("simple_speaker_listener_v4")
    spec = ns["EnvSpec"](env)
    rb = ns["ReplayBuffer"](64, spec, "cpu")
    rng = np.random.default_rng(0)
    for _ in range(32):
        rb.add(rng.normal(size=(spec.n, spec.obs_pad)), rng.uniform(-1, 1, (spec.n, spec.act_pad)),
               rng.normal(size=spec.n), rng.normal(size=(spec.n, spec.obs_pad)), rng.integers(0, 2, spec.n))
    batch = rb.get(torch.arange(32))
    torch.manual_seed(0)
    learner = ns["MATD3"](spec, ns["Args"](), "cpu")
    torch.manual_seed(1)
    priority = learner.td_errors(batch)
    torch.manual_seed(1)
    _, td = learner.update_critic(batch, torch.ones(32))
    torch.testing.assert_close(priority, td, rtol=0, atol=0)
    torch.manual_seed(1)
    assert not torch.equal(learner.td_errors(batch), td)  # the step changed the critics: it is the pre-step TD


def test_hsp_diagnostics_reach_tensorboard(tmp_path, monkeypatch):
    from helpers import run_dir, tb_scalars

    ns = load("matd3_ahd.py")
    run_main(ns, [*FLAGS, "--hsp-refit-every", "100", "--hsp-fit-samples", "200", "--hsp-min-cluster-frac", "0.05"],
             tmp_path, monkeypatch)
    scalars = tb_scalars(run_dir(tmp_path))
    for key in ("batch_share_max", "min_cluster_frac", "oversampling_max", "ess_frac", "ess_frac_is"):
        values = scalars[f"hsp/{key}"]
        assert len(values) == 2 and all(np.isfinite(values)), key
    assert "_minfrac0.05" in run_dir(tmp_path)


if __name__ == "__main__":
    sys.exit(pytest.main([__file__]))
