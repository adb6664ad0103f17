"""MADDPG (Lowe et al., 2017) on the mpe2 multi-particle tasks, with the paper's AEP as an option, CleanRL style.

The MADDPG and MADDPG_AEP baselines of Wang et al. (2025), "An Adaptive Exploration-Oriented Multi-Agent
Co-Evolutionary Method Based on MATD3", Electronics 14(21):4181. docs/reading.md says how we read every detail
the paper leaves open; comments cite its sections. In reading order:
  - `Args`: the paper's Table 5 and our settings (docs/reading.md section 2);
  - `BatchedMLP` (every agent's actor or critic in one module) and `ReplayBuffer`;
  - `MADDPG`: the target `y_i = r_i + gamma (1 - d) Q'_i(s', mu'(o'))` (`ddpg_target`), the critic update
    (`update_critic`) and the actor and target update (`update_actor`), section 3;
  - AEP with `--aep` (Section 3.1): Eq. 6 `aep_threshold`, Eq. 7 `aep_sigma`, in `AdaptiveExploration`
    (sections 7 and 10), fed by the single critic's TD error (section 6);
  - `main`: the training loop of the paper's Table 1: act, step, store, learn, evaluate.

    python maddpg.py                                     # simple_spread_v3 with the paper's settings
    python maddpg.py --aep --env-id simple_speaker_listener_v4   # MADDPG_AEP (docs/reading.md section 10)
    python maddpg.py --eval-only --load runs/RUN/maddpg.cleanrl_model --capture-video

Everything below the `INFRASTRUCTURE` line is plumbing (flag checks, env padding, evaluation files,
checkpoints and resume, signals) that a reader may skip.
"""

import contextlib
import csv
import dataclasses
import importlib
import math
import os
import pickle
import random
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import tyro
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    # The task and MATD3 (docs/reading.md sections 1-3; the paper's Table 5)
    env_id: str = "simple_spread_v3"  # an mpe2 task, `simple_spread_multigoal` or `multi_robot_nav[_obstacles]`
    total_timesteps: int = 500_000  # total env steps (one step = all agents act once)
    seed: int = 1  # seed of the experiment
    buffer_size: int = 1_000_000  # the replay memory buffer size
    batch_size: int = 1024  # the batch size of samples from the replay memory
    learning_starts: int = 1024  # first update once the buffer holds more than this many transitions
    actor_lr: float = 5e-4  # the learning rate of the actors' Adam
    critic_lr: float = 5e-4  # the learning rate of the critics' Adam
    gamma: float = 0.95  # the discount factor gamma
    tau: float = 0.01  # target smoothing coefficient
    max_grad_norm: float = 10.0  # gradient norm clip, per agent, for actors and critics
    exploration_noise: float = 0.2  # initial std of the Gaussian exploration noise (in the [-1, 1] action space)
    exploration_noise_final: float = 0.05  # exploration noise std at the end of the linear decay
    exploration_noise_decay_steps: int = 300_000  # env steps of the linear decay; 0 keeps the noise fixed
    policy_frequency: int = 1  # actors and targets update every `policy_frequency` critic updates (MADDPG: every one)
    eval_every: int = 1000  # evaluate the noiseless policy every this many env steps
    eval_episodes: int = 5  # episodes per evaluation
    # AEP: adaptive exploration policy (docs/reading.md sections 7 and 10, Eq. 6 and Eq. 7): the paper's MADDPG_AEP
    aep: bool = False  # adapt each agent's exploration noise std to its TD error (replaces the linear noise decay)
    aep_window: int = 100  # K: the number of previous TD errors behind the threshold
    aep_m: float = 1.0  # m: threshold s_t = mean + m * std of the window
    aep_eta_up: float = 1 + 1e-5  # growth factor of sigma when the TD error exceeds the threshold
    aep_eta_down: float = 1 - 1e-5  # decay factor of sigma otherwise
    aep_sigma_max: float = 0.2  # upper bound of sigma, and its initial value
    aep_sigma_min: float = 0.05  # lower bound of sigma
    # Run management
    exp_name: str = ""  # the name of this experiment (default: maddpg, or maddpg_aep with --aep)
    torch_deterministic: bool = True  # if toggled, `torch.backends.cudnn.deterministic=True`
    save_model: bool = False  # whether to save the actors to `runs/{run_name}/{exp_name}.cleanrl_model`
    capture_video: bool = False  # write a GIF of the final evaluation's first episode (all with `--eval-only`)
    checkpoint_every: int = 0  # write `runs/{run_name}/checkpoint.pt` every this many env steps (0: only when stopped)
    checkpoint_buffer: bool = False  # include the replay buffer in checkpoints (needed for an exact resume)
    resume: str = ""  # continue the run of this checkpoint, in its folder, with the flags it was started with
    load: str = ""  # path of a `.cleanrl_model` file (or a checkpoint) whose actors to load
    eval_only: bool = False  # evaluate the actors of `--load` for `--eval-episodes` episodes and exit
    threads: int = 1  # number of torch CPU threads
    cuda: bool = False  # if toggled, use CUDA when available (64-64 MLPs are usually fastest on the CPU)


# --- Networks: every agent's actor (or critic) is one member of a batched MLP (docs/reading.md section 2) ---
class BatchedLinear(nn.Module):
    """`n` independent linear layers in one: weight [n, in, out], input [n, B, in] (one baddbmm)."""

    def __init__(self, n: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(n, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(n, 1, out_features))

    def init_(self, in_dims, out_dims, gain: float = 1.0):
        """Orthogonal init of each member's true [in_i, out_i] block, zeros in the padding (reading.md section 2)."""
        with torch.no_grad():
            self.weight.zero_()
            self.bias.zero_()
            for i, (d_in, d_out) in enumerate(zip(in_dims, out_dims)):
                w = torch.empty(d_out, d_in)  # nn.Linear's [out, in] layout, so the init matches it
                nn.init.orthogonal_(w, gain)
                self.weight[i, :d_in, :d_out] = w.T

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class BatchedMLP(nn.Module):
    """`n` separate 64-64 ReLU MLPs evaluated together; `tanh_out` for actors."""

    def __init__(self, n, in_dims, out_dims, hidden=(64, 64), tanh_out=False):
        super().__init__()
        sizes = [max(in_dims)] + list(hidden) + [max(out_dims)]
        self.layers = nn.ModuleList(BatchedLinear(n, a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        dims = [list(in_dims)] + [[h] * n for h in hidden] + [list(out_dims)]
        for layer, d_in, d_out in zip(self.layers, dims[:-1], dims[1:]):
            layer.init_(d_in, d_out)
        self.tanh_out = tanh_out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_from_first(self.layers[0](x))

    def forward_from_first(self, h: torch.Tensor) -> torch.Tensor:
        """The rest of the network, given the first layer's pre-activation `h`."""
        for layer in self.layers[1:]:
            h = layer(torch.relu_(h))
        return torch.tanh_(h) if self.tanh_out else h


def clip_grad_norm_per_agent_(grads, max_norm: float, n_agents: int):
    """torch.nn.utils.clip_grad_norm_ for every agent separately (docs/reading.md section 2).

    Every grads[k] has the n agents on dim 0 (the grads of Q1 and Q2 together clip as one per agent).
    """
    norm = torch.stack([g.pow(2).flatten(1).sum(1) for g in grads]).sum(0).sqrt()  # [n_agents]
    coef = (max_norm / (norm + 1e-6)).clamp_(max=1.0)
    for g in grads:
        g.mul_(coef.view(-1, *([1] * (g.dim() - 1))))


def make_adam(params, lr):
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):  # fused Adam is not built for every device
        return torch.optim.Adam(params, lr=lr, foreach=True)


@torch.no_grad()
def soft_update_(target: nn.Module, source: nn.Module, tau: float):
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


def linear_schedule(start: float, end: float, duration: int, t: int) -> float:
    """The exploration noise std: linear from `start` to `end` over `duration` env steps, then flat; 0 keeps
    `start` (docs/reading.md section 2)."""
    if duration <= 0:
        return start
    return start + min(t / duration, 1.0) * (end - start)


# --- The replay buffer (docs/reading.md sections 1-2) ---
class ReplayBuffer:
    """Preallocated ring buffer; one row holds (obs, act, rew, next_obs, done) of all agents; uniform replay.

    Obs and actions are stored zero-padded per agent ([n, pad]), actions in [-1, 1] (docs/reading.md section 1).
    A batch is one `index_select` of rows. Its interface is the one HSP's ClusteredReplayBuffer has, so the
    training loop never asks which buffer it has: `sample` returns (batch, IS weights, slots), here with unit
    weights, and `update_priorities` and `scalars` have nothing to do.
    """

    def __init__(self, capacity: int, spec, device, host_bytes_per_slot: int = 0):
        n = spec.n
        obs, act = (n, spec.obs_pad), (n, spec.act_pad)
        self.shapes = {"obs": obs, "act": act, "rew": (n,), "next_obs": obs, "done": (n,)}
        self.slices, width = {}, 0  # the columns of each field in a storage row
        for key, shape in self.shapes.items():
            self.slices[key] = slice(width, width + math.prod(shape))
            width += math.prod(shape)
        check_buffer_memory(capacity, 4 * width, host_bytes_per_slot, device)
        self.storage = torch.empty(capacity, width, device=device)  # rows past `size` are never read
        self.row = np.zeros(width, dtype=np.float32)
        self.capacity, self.device = capacity, device
        self.pos, self.size, self.draws = 0, 0, 0  # draws: batches sampled so far

    def add(self, obs, act, rew, next_obs, done) -> int:
        """Store one transition; returns the slot it went to."""
        for key, value in zip(self.shapes, (obs, act, rew, next_obs, done)):
            self.row[self.slices[key]] = np.asarray(value, dtype=np.float32).reshape(-1)
        slot = self.pos
        self.storage[slot].copy_(torch.from_numpy(self.row))
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return slot

    def get(self, slots: torch.Tensor) -> dict:
        rows = self.storage.index_select(0, slots)
        return {k: rows[:, s].view(len(slots), *self.shapes[k]) for k, s in self.slices.items()}

    def sample(self, batch_size: int):
        """A uniform batch: (batch, IS weights (all 1), slots)."""
        self.draws += 1
        slots = torch.randint(0, self.size, (batch_size,), device=self.device)
        return self.get(slots), torch.ones(batch_size, device=self.device), slots

    def update_priorities(self, slots: torch.Tensor, td_abs: torch.Tensor):
        """Uniform replay keeps no priorities."""

    def scalars(self, weights: torch.Tensor) -> dict:
        return {}  # uniform replay has nothing to log

    def state_dict(self, with_data: bool) -> dict:
        if not with_data:
            return {}
        return {"pos": self.pos, "size": self.size, "storage": self.storage[: self.size].cpu().clone()}

    def load_state_dict(self, state: dict):
        if "storage" in state:  # a checkpoint written without --checkpoint-buffer leaves the buffer empty
            self.pos, self.size = state["pos"], state["size"]
            self.storage[: self.size].copy_(state["storage"])


# --- The learner: MADDPG's update (docs/reading.md section 3) ---
def ddpg_target(rew, done, next_q, gamma: float):
    """MADDPG target `y_i = r_i + gamma (1 - d) Q'_i(s', mu'_1(o'_1), .., mu'_n(o'_n))` (docs/reading.md section 3)."""
    return rew + gamma * (1.0 - done) * next_q


class MADDPG:
    """All agents' actors and centralised critics, batched over agents (docs/reading.md section 3)."""

    def __init__(self, spec, args, device):
        n = spec.n
        self.spec, self.n, self.args, self.device = spec, n, args, device
        self.actor = BatchedMLP(n, spec.obs_dims, spec.act_dims, tanh_out=True).to(device)
        # Member i is agent i's critic; every critic sees all obs and actions.
        self.qf = BatchedMLP(n, [spec.critic_in] * n, [1] * n).to(device)
        self.target_actor = BatchedMLP(n, spec.obs_dims, spec.act_dims, tanh_out=True).to(device)
        self.target_qf = BatchedMLP(n, [spec.critic_in] * n, [1] * n).to(device)
        self.target_actor.load_state_dict(self.actor.state_dict())
        self.target_qf.load_state_dict(self.qf.state_dict())
        self.actor_params, self.qf_params = list(self.actor.parameters()), list(self.qf.parameters())
        self.actor_optimizer = make_adam(self.actor_params, args.actor_lr)
        self.qf_optimizer = make_adam(self.qf_params, args.critic_lr)
        self.obs_idx, self.act_idx = spec.obs_idx.to(device), spec.act_idx.to(device)
        # Row of the critic input that holds agent i's k-th action dim (padded dims: row 0, masked out).
        act_start = sum(spec.obs_dims) + np.cumsum([0] + spec.act_dims[:-1])
        rows = [[act_start[i] + k if k < d else 0 for k in range(spec.act_pad)] for i, d in enumerate(spec.act_dims)]
        self.own_rows = torch.tensor(rows, device=device)
        self.own_mask = spec.act_mask.to(device)[..., None]  # [n, act_pad, 1]
        self.agent_ids = torch.arange(n, device=device)[:, None]  # [n, 1]: picks agent i's critic weights

    def joint(self, obs, act):
        """Padded obs [..., n, obs_pad] and actions [..., n, act_pad] -> critic input [..., critic_in]."""
        obs, act = obs.flatten(-2), act.flatten(-2)
        if not self.spec.homogeneous:
            obs, act = obs.index_select(-1, self.obs_idx), act.index_select(-1, self.act_idx)
        return torch.cat([obs, act], dim=-1)

    @torch.no_grad()
    def td_target(self, batch):
        """y [n, B] from the target actors (no smoothing) and target critics."""
        n = self.n
        next_act = self.target_actor(batch["next_obs"].transpose(0, 1))  # [n, B, act_pad]
        next_in = self.joint(batch["next_obs"], next_act.transpose(0, 1))
        next_q = self.target_qf(next_in.expand(n, *next_in.shape)).squeeze(-1)  # [n, B]
        return ddpg_target(batch["rew"].T, batch["done"].T, next_q, self.args.gamma)

    def update_critic(self, batch, weights):
        """One critic step, loss `mean(w (y - Q)^2)` per critic (w: IS weights [B], ones for uniform replay).

        Returns the per-critic losses [n] and the TD error |y - Q| [n, B] (docs/reading.md section 6).
        """
        n, args = self.n, self.args
        y = self.td_target(batch)  # [n, B]
        q = self.qf(self.joint(batch["obs"], batch["act"]).expand(n, -1, -1)).squeeze(-1)
        residual = q - y  # [n, B]
        qf_loss = (residual.square() * weights).mean(1)  # [n]
        check_finite("critic_loss", qf_loss)  # before any step or AEP reads the TD error
        grads = torch.autograd.grad(qf_loss.sum(), self.qf_params)
        clip_grad_norm_per_agent_(grads, args.max_grad_norm, n)
        for p, g in zip(self.qf_params, grads):
            p.grad = g
        self.qf_optimizer.step()
        return qf_loss.detach(), residual.detach().abs()

    def update_actor(self, batch):
        """Actor loss i: `-Q_i(s, a_1, .., mu_i(o_i), .., a_n)`, others' actions from the batch; then both target
        networks move by tau (docs/reading.md section 3)."""
        n = self.n
        pi = self.actor(batch["obs"].transpose(0, 1))  # [n, B, act_pad]
        # Agent i's action enters Q_i's first layer linearly, so Q_i's layer-1 pre-activation is the
        # batch input's plus (pi_i - a_i) @ (the rows of W1_i that read agent i's action): the same
        # maths as rebuilding the joint input per agent, without n copies of it.
        layer1 = self.qf.layers[0]
        q_in = self.joint(batch["obs"], batch["act"]).expand(n, -1, -1)
        w_own = layer1.weight[self.agent_ids, self.own_rows] * self.own_mask  # [n, act_pad, H]
        h = torch.baddbmm(layer1(q_in), pi - batch["act"].transpose(0, 1), w_own)
        q = self.qf.forward_from_first(h)
        actor_loss = -q.mean(dim=(1, 2))  # [n]
        check_finite("actor_loss", actor_loss)
        grads = torch.autograd.grad(actor_loss.sum(), self.actor_params)
        clip_grad_norm_per_agent_(grads, self.args.max_grad_norm, n)
        for p, g in zip(self.actor_params, grads):
            p.grad = g
        self.actor_optimizer.step()
        soft_update_(self.target_actor, self.actor, self.args.tau)
        soft_update_(self.target_qf, self.qf, self.args.tau)
        return actor_loss.detach()


# --- AEP: the adaptive exploration policy, Eq. 6 and Eq. 7 (docs/reading.md section 7) ---
class AdaptiveExploration:
    """AEP (Section 3.1): one Gaussian noise std per agent, driven by its TD error delta_i (docs/reading.md section 7).

    Keeps each agent's previous `window` TD errors; once they fill the window, every step compares
    delta_t with the threshold s_t of the window (taken before delta_t is pushed) and nudges sigma.
    Everything stays on the device: no host sync per step.
    """

    def __init__(self, n_agents, window, m, eta_up, eta_down, sigma_min, sigma_max, device):
        self.window, self.m = window, m
        self.eta_up, self.eta_down, self.sigma_min, self.sigma_max = eta_up, eta_down, sigma_min, sigma_max
        self.sigma = torch.full((n_agents,), sigma_max, device=device)  # sigma_0 = sigma_max
        self.threshold = torch.full((n_agents,), float("nan"), device=device)
        self.history = torch.zeros(window, n_agents, device=device)
        self.count = 0  # TD errors seen so far

    def update(self, delta: torch.Tensor) -> torch.Tensor:
        """delta: [n_agents] mean |y_i - Q1_i| of this step's batch; returns the new sigma [n_agents]."""
        if self.count >= self.window:
            self.threshold = aep_threshold(self.history, self.m)
            self.sigma = aep_sigma(
                self.sigma, delta, self.threshold, self.eta_up, self.eta_down, self.sigma_min, self.sigma_max
            )
        self.history[self.count % self.window] = delta
        self.count += 1
        return self.sigma

    def state_dict(self) -> dict:
        return {"sigma": self.sigma, "threshold": self.threshold, "history": self.history, "count": self.count}

    def load_state_dict(self, state: dict):
        device = self.sigma.device  # checkpoints load on the CPU
        self.sigma, self.threshold, self.history = (state[k].to(device) for k in ("sigma", "threshold", "history"))
        self.count = state["count"]


def aep_threshold(history: torch.Tensor, m: float) -> torch.Tensor:
    """Eq. 6: s_t = mean + m * std of the last K TD errors, per agent (population std: a window, not a sample)."""
    return history.mean(0) + m * history.std(0, correction=0)


def aep_sigma(sigma, delta, threshold, eta_up, eta_down, sigma_min, sigma_max):
    """Eq. 7: grow sigma by eta_up (capped at sigma_max) where delta_t > s_t, else shrink by eta_down (floored)."""
    grown, shrunk = (sigma * eta_up).clamp(max=sigma_max), (sigma * eta_down).clamp(min=sigma_min)
    return torch.where(delta > threshold, grown, shrunk)


# --- The training loop (the paper's Table 1) ---
def main(args) -> None:
    """Train (or evaluate, or resume) as the flags say."""
    validate(args)
    args.exp_name = args.exp_name or ("maddpg_aep" if args.aep else "maddpg")  # docs/reading.md section 10
    device = setup_torch(args)
    env = make_env(args.env_id)
    spec = EnvSpec(env)
    args, ckpt = resume(args, spec)  # with --resume: the run's own flags and its checkpoint
    eval_env = make_env(args.env_id, render_mode="rgb_array" if args.capture_video else None)
    seed_everything(args, eval_env)
    if args.eval_only:
        return evaluate_saved(args, spec, eval_env, device)

    learner = MADDPG(spec, args, device)
    rb = ReplayBuffer(args.buffer_size, spec, device)
    aep = AdaptiveExploration(spec.n, device=device, **prefixed_flags(args, "aep_")) if args.aep else None
    if args.load:
        load_actors_into(learner, args, spec, device)
    obs, _ = env.reset(seed=args.seed)
    obs_np = spec.obs_array(obs)
    mechanisms = {"aep": aep}  # what a checkpoint saves besides the learner and the buffer
    start_step, updates, ep_return = 0, 0, 0.0  # updates: critic updates so far, the paper's t
    if ckpt:
        start_step, updates, ep_return, obs_np = restore(ckpt, args, learner, rb, env, eval_env, mechanisms)

    def loop_state():  # the loop's own variables, for checkpoints
        return {"train_step": updates, "ep_return": ep_return, "obs": obs_np}

    run = Run(args, spec, env, eval_env, device, learner, rb, mechanisms, ckpt, loop_state)
    act_mask = spec.act_mask.to(device)  # no noise on padded action dims
    noise_schedule = (args.exploration_noise, args.exploration_noise_final, args.exploration_noise_decay_steps)
    with run:
        for global_step in run.steps(start_step):
            # act: the policy plus Gaussian noise (Table 1, step 5); AEP: one std per agent instead of the schedule
            sigma = aep.sigma.unsqueeze(1) if aep else linear_schedule(*noise_schedule, global_step)
            with torch.no_grad():
                act = learner.actor(torch.from_numpy(obs_np).to(device).unsqueeze(1)).squeeze(1)
                act = (act + torch.randn_like(act) * sigma * act_mask).clamp_(-1.0, 1.0)
            actions = act.cpu().numpy()

            # step and store; a truncation (the 25-step limit) is not a termination: the target bootstraps
            next_obs, rewards, terminations, _, infos = env.step(spec.env_actions(actions))
            next_obs_np = spec.obs_array(next_obs)
            rew = [rewards[agent] for agent in spec.agents]
            rb.add(obs_np, actions, rew, next_obs_np, [terminations[agent] for agent in spec.agents])
            ep_return += sum(rew)
            obs_np = next_obs_np
            if not env.agents:
                run.log_episode(global_step, ep_return, episode_metrics(infos, spec.agents[0]))
                obs, _ = env.reset()
                obs_np, ep_return = spec.obs_array(obs), 0.0

            # learn: one critic update per env step; actors and targets every policy_frequency (MADDPG: 1)
            if rb.size > args.learning_starts:
                run.learning(global_step)
                batch, weights, _ = rb.sample(args.batch_size)
                qf_loss, td_abs = learner.update_critic(batch, weights)
                updates += 1
                if aep:
                    aep.update(td_abs.mean(1))  # delta_i: mean over the batch of |y_i - Q_i| (section 6)
                actor_loss = learner.update_actor(batch) if updates % args.policy_frequency == 0 else None
                if updates % 100 == 0:  # the only host syncs of the update path
                    log_update(run.writer, global_step, qf_loss, td_abs, actor_loss, sigma, aep)

            # evaluate: every eval_every env steps and after the last one (section 5)
            if (global_step + 1) % args.eval_every == 0 or global_step + 1 == args.total_timesteps:
                run.evaluate(global_step + 1)


def log_update(writer, step, qf_loss, td_abs, actor_loss, sigma, aep):
    """TensorBoard, every 100 training steps: the losses and the TD error, over agents and per agent; the noise,
    and with AEP each agent's std and threshold."""
    n = td_abs.shape[0]
    scalars = {"losses/qf1_loss": qf_loss.mean(), "losses/td_error": td_abs.mean()}
    scalars["charts/exploration_noise"] = aep.sigma.mean() if aep else sigma
    for i in range(n):
        scalars |= {f"losses/qf1_loss_agent{i}": qf_loss[i], f"losses/td_error_agent{i}": td_abs[i].mean()}
    if actor_loss is not None:
        scalars["losses/actor_loss"] = actor_loss.mean()
        scalars |= {f"losses/actor_loss_agent{i}": actor_loss[i] for i in range(n)}
    if aep:
        scalars |= {f"aep/noise_std_agent{i}": aep.sigma[i] for i in range(n)}
        scalars |= {f"aep/threshold_agent{i}": aep.threshold[i] for i in range(n)}
    for tag, value in scalars.items():
        writer.add_scalar(tag, float(value), step)


# ===== INFRASTRUCTURE =====
# Everything below is plumbing a reader may skip: flag validation, env padding, evaluation files,
# checkpoints and resume, signal handling.

# --- Validation: a one-line error naming the flag, never a traceback ---
EVAL_SEED_OFFSET = 100_000  # the evaluation env's seed is --seed + this: its own stream
POSITIVE = (lambda v: v > 0, "must be positive")
NON_NEGATIVE = (lambda v: v >= 0, "must be >= 0")
# What every numeric flag the scripts share may be: name -> (test, what it must be). Each script
# adds its own flags to the table (RULES); check_args reads the table, then the relations between flags.
COMMON_RULES = {
    "seed": (lambda v: 0 <= v <= 2**32 - 1 - EVAL_SEED_OFFSET, f"must be in [0, {2**32 - 1 - EVAL_SEED_OFFSET}]"),
    "threads": (lambda v: 1 <= v <= 1024, "must be in [1, 1024]"),
    "gamma": (lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    "tau": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
    **dict.fromkeys(["total_timesteps", "buffer_size", "batch_size", "actor_lr", "critic_lr"], POSITIVE),
    **dict.fromkeys(["max_grad_norm", "policy_frequency", "eval_every", "eval_episodes"], POSITIVE),
    **dict.fromkeys(["checkpoint_every", "learning_starts", "exploration_noise_decay_steps"], NON_NEGATIVE),
    **dict.fromkeys(["exploration_noise", "exploration_noise_final"], NON_NEGATIVE),
}


def fail(flag: str, why: str):
    sys.exit(f"error: --{flag.replace('_', '-')} {why}")


def check_args(args, rules: dict) -> None:
    """Every float flag finite, every numeric flag passing its entry of `rules`; then the relations between
    flags and the files that flags name."""
    for name, value in vars(args).items():
        if isinstance(value, float) and not math.isfinite(value):
            fail(name, f"must be a finite number, got {value}")
        if name in rules and not rules[name][0](value):
            fail(name, f"{rules[name][1]}, got {value}")
    if args.batch_size > args.buffer_size:
        fail("batch_size", f"({args.batch_size}) must not exceed --buffer-size ({args.buffer_size})")
    if args.exp_name and (args.exp_name in (".", "..") or any(c in args.exp_name for c in "/\\" + os.sep)):
        fail("exp_name", f"must be a plain name (no path separator, not '..'), got {args.exp_name!r}")
    if args.env_id not in KNOWN_ENV_IDS:
        fail("env_id", f"'{args.env_id}' is unknown; known ids: {', '.join(KNOWN_ENV_IDS)}")
    if args.eval_only and not args.load:
        fail("eval_only", "needs --load PATH")
    if args.load and not os.path.isfile(args.load):
        fail("load", f"'{args.load}' is not a file")
    if args.resume and not os.path.isfile(args.resume):
        fail("resume", f"'{args.resume}' is not a file")


def check_learning_starts(args) -> None:
    """After the flags of each script (theirs name the problem first): a buffer that can never start learning."""
    if args.learning_starts >= args.buffer_size:
        fail(
            "learning_starts",
            f"({args.learning_starts}) must be below --buffer-size ({args.buffer_size}), or training never starts",
        )


def parse_args(argv) -> "Args":
    """tyro's command line, with a one-line error for a value that is not a number, and integer-valued
    scientific notation accepted for the integer flags (`--total-timesteps 1e5`)."""
    kinds = {}
    for f in dataclasses.fields(Args):
        if f.type in (int, float, "int", "float"):
            for flag in (f"--{f.name.replace('_', '-')}", f"--{f.name}"):
                kinds[flag] = "int" if f.type in (int, "int") else "float"
    out, previous = [], None
    for token in argv:
        flag, eq, value = token.partition("=")
        flag, value = (flag, value) if eq else (previous, token)
        if flag in kinds and not (not eq and token.startswith("--")):
            try:
                number = float(value)
            except ValueError:
                fail(flag[2:], f"needs {'an integer' if kinds[flag] == 'int' else 'a number'}, got {value!r}")
            if kinds[flag] == "int" and not re.fullmatch(r"-?[0-9]+", value):
                if not (math.isfinite(number) and number.is_integer()):
                    fail(flag[2:], f"needs an integer, got {value!r}")
                value = str(int(number))  # 1e5 -> 100000
            token = f"{flag}={value}" if eq else value
        out.append(token)
        previous = token if not eq else None
    return tyro.cli(Args, args=out)


AEP_RULES = {
    "aep_window": (lambda v: 2 <= v <= 1_000_000, "must be in [2, 1000000]"),
    "aep_m": NON_NEGATIVE,
    "aep_eta_up": (lambda v: v >= 1, "must be >= 1"),
    "aep_eta_down": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
    "aep_sigma_max": POSITIVE,
    "aep_sigma_min": POSITIVE,
}


def check_aep_args(args) -> None:
    """The relation between the AEP flags of docs/reading.md section 7 (each flag's own range: AEP_RULES)."""
    if args.aep_sigma_min > args.aep_sigma_max:
        fail("aep_sigma_min", f"({args.aep_sigma_min}) must not exceed --aep-sigma-max ({args.aep_sigma_max})")


def prefixed_flags(args, prefix: str) -> dict:
    """The flags whose names start with `prefix`, without it: `--aep-window` -> window (a mechanism's arguments)."""
    return {name[len(prefix) :]: value for name, value in vars(args).items() if name.startswith(prefix)}


RULES = {**COMMON_RULES, **AEP_RULES}  # every numeric flag's allowed values


def validate(args) -> None:
    """Every check of the flags, in order; a one-line error naming the flag on the first bad one."""
    check_args(args, RULES)
    check_aep_args(args)
    check_learning_starts(args)


# --- Envs and the padded layout of the batched networks (docs/reading.md section 1) ---
# mpe2 tasks with continuous actions; the paper's two are the default ones.
MPE2_ENV_IDS = tuple(
    "simple_speaker_listener_v4 simple_spread_v3 simple_v3 simple_reference_v3 simple_adversary_v3 simple_crypto_v3 "
    "simple_push_v3 simple_tag_v3 simple_world_comm_v3".split()
)
MAX_CYCLES = 25
# Extra env ids live in their own module next to the script, imported only when asked for:
# env id -> (module, its parallel_env's arguments). The robot tasks keep their own 200-step limit.
EXTRA_ENVS = {
    "simple_spread_multigoal": ("simple_spread_multigoal", {"max_cycles": MAX_CYCLES}),
    "multi_robot_nav": ("multi_robot_nav", {"map_name": "empty"}),
    "multi_robot_nav_obstacles": ("multi_robot_nav", {"map_name": "obstacles"}),
}
KNOWN_ENV_IDS = MPE2_ENV_IDS + tuple(EXTRA_ENVS)


def make_env(env_id: str, render_mode=None):
    """A PettingZoo parallel env with continuous actions (mpe2: the 25-step limit, docs/reading.md section 1)."""
    if env_id in EXTRA_ENVS:
        name, kwargs = EXTRA_ENVS[env_id]
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as missing:
            if missing.name != name:  # the module is there but lacks one of its own imports: say which
                raise
            sys.exit(f"error: --env-id {env_id} needs {name}.py next to this script")
        return module.parallel_env(continuous_actions=True, render_mode=render_mode, **kwargs)
    try:
        module = importlib.import_module(f"mpe2.{env_id}")
    except ModuleNotFoundError as missing:
        if missing.name != f"mpe2.{env_id}":
            raise
        from importlib.metadata import version

        sys.exit(
            f"error: --env-id {env_id}: mpe2 {version('mpe2')} has no such task (mpe2 1.2 renamed "
            "simple_spread_v3 and simple_tag_v3 to _v4); install requirements.txt's mpe2<1.2"
        )
    return module.parallel_env(continuous_actions=True, max_cycles=MAX_CYCLES, render_mode=render_mode)


def episode_metrics(infos: dict, agent: str) -> dict:
    """The env's own end-of-episode numbers, `infos[agent]["episode_metrics"]` (captures, success_rate, ...)."""
    return infos.get(agent, {}).get("episode_metrics", {})


class EnvSpec:
    """Agent names, per-agent dims and the padded layout that the batched networks use."""

    def __init__(self, env):
        self.agents = list(env.possible_agents)
        self.n = len(self.agents)
        self.obs_dims = [int(np.prod(env.observation_space(a).shape)) for a in self.agents]
        self.act_dims = [int(np.prod(env.action_space(a).shape)) for a in self.agents]
        self.obs_pad, self.act_pad = max(self.obs_dims), max(self.act_dims)
        self.act_low = [env.action_space(a).low.astype(np.float32) for a in self.agents]
        self.act_high = [env.action_space(a).high.astype(np.float32) for a in self.agents]
        # Positions of the true (unpadded) dims inside the flattened padded [n * pad] layout.
        self.obs_idx = torch.tensor([i * self.obs_pad + k for i, d in enumerate(self.obs_dims) for k in range(d)])
        self.act_idx = torch.tensor([i * self.act_pad + k for i, d in enumerate(self.act_dims) for k in range(d)])
        self.act_mask = (torch.arange(self.act_pad) < torch.tensor(self.act_dims)[:, None]).float()  # 1: a true dim
        self.homogeneous = len(set(self.obs_dims)) == 1 and len(set(self.act_dims)) == 1
        self.critic_in = sum(self.obs_dims) + sum(self.act_dims)

    def obs_array(self, obs: dict) -> np.ndarray:
        """Observations dict -> zero-padded float32 array [n, obs_pad]."""
        out = np.zeros((self.n, self.obs_pad), dtype=np.float32)
        for i, a in enumerate(self.agents):
            out[i, : self.obs_dims[i]] = obs[a]
        return out

    def env_actions(self, actions: np.ndarray) -> dict:
        """[-1, 1] actions [n, act_pad] -> env actions `low + (a + 1) / 2 * (high - low)` (reading.md section 1)."""
        return {
            a: self.act_low[i] + (actions[i, : self.act_dims[i]] + 1.0) * 0.5 * (self.act_high[i] - self.act_low[i])
            for i, a in enumerate(self.agents)
        }


def setup_torch(args):
    """Torch's CPU threads and the device to train on (the CPU unless --cuda finds a GPU)."""
    torch.set_num_threads(args.threads)
    if args.cuda and not torch.cuda.is_available():
        print("notice: --cuda asked for but no GPU is available; running on the CPU")
    return torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")


def seed_everything(args, eval_env):
    """Python's, numpy's and torch's RNG from --seed; the evaluation env from --seed + EVAL_SEED_OFFSET, its own
    stream (docs/reading.md section 5). The training env is seeded by its first reset."""
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    eval_env.reset(seed=args.seed + EVAL_SEED_OFFSET)


def free_memory(device):
    """Bytes available for new allocations on `device` (None where it cannot be told)."""
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        with open("/proc/meminfo") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration, ValueError):
        return None


def check_buffer_memory(capacity: int, device_bytes_per_slot: int, host_bytes_per_slot: int, device):
    """A one-line error naming --buffer-size when the replay buffer would not fit in memory."""
    cpu, device = torch.device("cpu"), torch.device(device)
    needs = [(capacity * device_bytes_per_slot, device), (capacity * host_bytes_per_slot, cpu)]
    if device.type == "cpu":
        needs = [(capacity * (device_bytes_per_slot + host_bytes_per_slot), cpu)]
    for nbytes, on in needs:
        free = free_memory(on)
        if free is not None and nbytes > free:
            sys.exit(
                f"error: --buffer-size {capacity} needs {nbytes / 2**30:.1f} GiB for the replay buffer on the "
                f"{on.type}, but {free / 2**30:.1f} GiB are free"
            )


class NonFiniteLoss(Exception):
    """A NaN or inf loss, caught before its optimiser step: the networks stay finite."""


def check_finite(name: str, value: torch.Tensor):
    if not bool(torch.isfinite(value).all()):
        raise NonFiniteLoss(f"{name} {value.tolist()}")


# --- Evaluation and its files (docs/reading.md sections 4-5) ---
def paper_return(env_id: str, team_return: float, n_agents: int, steps: int = MAX_CYCLES):
    """The paper's (old OpenAI MPE) return scale, docs/reading.md section 4; None where it is not defined."""
    if env_id == "simple_spread_v3":
        return 2.0 * team_return - n_agents * steps  # mpe2 reward = 0.5 global + 0.5 local; -1 self-collision
    if env_id == "simple_speaker_listener_v4":
        return team_return
    return None


def evaluate(actor, spec: EnvSpec, env, env_id: str, episodes: int, device, frames=None, record=0) -> dict:
    """Mean returns of `episodes` noiseless episodes: team, per agent and paper scale (docs/reading.md section 5);
    with a `frames` list, the first `record` episodes are rendered into it (env made with rgb_array)."""
    team, per_agent, metrics = [], [], []
    for episode in range(episodes):
        obs, _ = env.reset()
        ret = np.zeros(spec.n)
        steps = 0
        recording = frames is not None and episode < record
        while env.agents:
            if recording:
                frames.append(env.render())
            with torch.no_grad():
                actions = actor(torch.from_numpy(spec.obs_array(obs)).to(device).unsqueeze(1)).squeeze(1)
            obs, rew, _, _, infos = env.step(spec.env_actions(actions.cpu().numpy()))
            ret += [rew[a] for a in spec.agents]
            steps += 1
        if recording:
            frames.append(env.render())  # the state after the last step: the arrival, capture or crash
        team.append(ret.sum())
        per_agent.append(ret)
        metrics.append(episode_metrics(infos, spec.agents[0]))
    result = {"team_return": float(np.mean(team))}
    paper = [paper_return(env_id, t, spec.n, steps) for t in team]
    if paper[0] is not None:
        result["paper_return"] = float(np.mean(paper))
    for i, a in enumerate(spec.agents):
        result[f"agent_{a}_return"] = float(np.mean([r[i] for r in per_agent]))
    for key in metrics[0]:  # e.g. success_rate: the mean over the episodes of the env's own metric
        result[key] = float(np.mean([m[key] for m in metrics]))
    return result


def evaluate_saved(args, spec: EnvSpec, eval_env, device):
    """--eval-only: the actors of --load, --eval-episodes episodes, printed (and a GIF of all with --capture-video)."""
    actor = load_actor(args.load, spec, args.env_id, device)
    frames = [] if args.capture_video else None
    result = evaluate(actor, spec, eval_env, args.env_id, args.eval_episodes, device, frames, args.eval_episodes)
    print(f"{args.eval_episodes} episodes of {args.load}: " + ", ".join(f"{k}={v:.3f}" for k, v in result.items()))
    if frames:
        gif = os.path.join(os.path.dirname(os.path.abspath(args.load)), "videos", "eval.gif")
        write_gif(gif, frames, eval_env.metadata)


def write_gif(path: str, frames, metadata: dict):
    """One frame per env step, shown for the env's own step time (its metadata's render_fps; mpe2: 10)."""
    from PIL import Image  # pillow comes with tensorboard

    os.makedirs(os.path.dirname(path), exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    frame_ms = 1000 / metadata.get("render_fps", 10)
    images[0].save(path, save_all=True, append_images=images[1:], duration=frame_ms, loop=0)
    print(f"video written to {path}")


class EvalLog:
    """`runs/<run_name>/eval.csv`, one row per evaluation, flushed (docs/reading.md section 5); `keep_until`: on
    resume, rows written after the checkpoint's step are dropped first."""

    def __init__(self, path: str, keep_until: int = None):
        self.path, self.file, self.writer = path, None, None
        self.newline = "\r\n"  # the csv module's line ending; a resumed file keeps its own
        if keep_until is not None and os.path.exists(path):
            self.keep_rows_until(keep_until)

    def keep_rows_until(self, step: int):
        """Keep the header and every whole, well-formed row up to `step`; a crash mid-write or a damaged
        line is dropped with a notice, a file without its header is refused with a one-line error."""
        with open(self.path, "rb") as f:
            lines = f.read().decode("utf-8", errors="replace").splitlines(keepends=True)
        if not lines or not lines[0].startswith("global_step,"):
            sys.exit(f"error: --resume: {self.path} does not start with its header; move it away to resume without it")
        self.newline = "\r\n" if lines[0].endswith("\r\n") else "\n"
        width = lines[0].count(",") + 1
        kept, damaged = [lines[0]], 0
        for line in lines[1:]:
            row = parse_eval_row(line, width)
            if row is None:
                damaged += bool(line.strip())
            elif row[0] <= step:
                kept.append(line.rstrip("\r\n") + self.newline)
        if damaged:
            print(f"notice: dropped {damaged} damaged line(s) of {self.path}")
        with open(self.path + ".tmp", "w", newline="") as f:
            f.writelines(kept)
        os.replace(self.path + ".tmp", self.path)

    def write(self, global_step: int, result: dict):
        if self.writer is None:
            self.file = open(self.path, "a+", newline="")
            self.file.seek(0)
            header = self.file.readline().rstrip("\r\n")
            fields = header.split(",") if header else ["global_step"] + list(result)  # a resumed file keeps its columns
            self.writer = csv.DictWriter(
                self.file, fieldnames=fields, lineterminator=self.newline, restval="", extrasaction="ignore"
            )
            if not header:
                self.writer.writeheader()
        self.writer.writerow({"global_step": global_step, **result})
        self.file.flush()

    def relog(self, writer, step: int):
        """The eval/ scalars of `step` from the file, into TensorBoard again (after purge_step dropped them)."""
        if os.path.exists(self.path):
            with open(self.path, newline="") as f:
                for row in csv.DictReader(f):
                    for key, value in row.items():
                        if row["global_step"] == str(step) and key != "global_step" and value != "":
                            writer.add_scalar(f"eval/{key}", float(value), step)

    def close(self):
        if self.file is not None:
            self.file.close()


def parse_eval_row(line: str, width: int):
    """A complete eval.csv row (ends with a newline, `width` fields, an integer step, numbers) or None."""
    fields = line.rstrip("\r\n").split(",")
    if not line.endswith("\n") or len(fields) != width or not fields[0].isdigit():
        return None
    try:
        return [int(fields[0])] + [float(v) for v in fields[1:] if v != ""]
    except ValueError:
        return None


# --- The run: its folder, TensorBoard, eval.csv, timing, checkpoints and errors ---
class Run:
    """A run's folder, TensorBoard, eval.csv, timing, checkpoints (with main's `loop_state()`) and Ctrl-C.

    `steps` yields the env steps, and after each writes the periodic checkpoint and stops if asked (Ctrl-C,
    SIGTERM); `with run:` turns a non-finite loss, a failed write or a second Ctrl-C into a one-line message,
    then saves the model (--save-model) and closes every file and env.
    """

    def __init__(self, args, spec: EnvSpec, env, eval_env, device, learner, rb, mechanisms: dict, ckpt, loop_state):
        self.args, self.spec, self.env, self.eval_env, self.device = args, spec, env, eval_env, device
        self.learner, self.actor, self.rb, self.mechanisms = learner, learner.actor, rb, mechanisms
        self.loop_state = loop_state
        if ckpt:
            self.dir = os.path.dirname(os.path.abspath(args.resume))
        else:  # never an existing folder: two runs never mix their files
            self.dir = new_run_dir(f"runs/{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}")
        self.writer = SummaryWriter(self.dir, purge_step=ckpt["global_step"] if ckpt else None)
        if not ckpt:
            table = "\n".join([f"|{key}|{value}|" for key, value in vars(args).items()])
            self.writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
        self.eval_log = EvalLog(f"{self.dir}/eval.csv", keep_until=ckpt["global_step"] if ckpt else None)
        if ckpt:  # purge_step dropped the checkpoint's own evaluation from TensorBoard: write it again
            self.eval_log.relog(self.writer, ckpt["global_step"])
        self.ckpt_path = f"{self.dir}/checkpoint.pt"
        self.stop = StopFlag()
        self.start_time = time.time() - (ckpt["elapsed"] if ckpt else 0.0)
        self.learn_start = self.learn_start_step = None  # when and at which step this process started learning
        self.timed_updates = 0  # training steps of this process, for its SPS while learning
        self.step, self.stopped = 0, False

    def steps(self, start: int):
        """The env steps start, ..., total - 1; after each, the periodic checkpoint and a stop if asked."""
        args = self.args
        self.step = start
        for step in range(start, args.total_timesteps):
            self.step = step
            yield step
            if args.checkpoint_every and (step + 1) % args.checkpoint_every == 0:
                self.write_checkpoint(step + 1)
            if self.stop.requested:
                path = self.write_checkpoint(step + 1)
                self.stop.shutting_down()  # from here on a Ctrl-C cannot interrupt the way out
                print(f"stopped at step {step + 1}; checkpoint: {path} (continue with --resume)", flush=True)
                self.stopped = True
                return
        if args.checkpoint_every and args.total_timesteps % args.checkpoint_every:
            self.write_checkpoint(args.total_timesteps)  # the last step too, so --resume can extend the run
        self.step = args.total_timesteps
        elapsed = time.time() - self.start_time
        learning = self.timed_updates / (time.time() - self.learn_start) if self.learn_start else None
        learn_sps = "n/a" if learning is None else f"{learning:.1f}"  # n/a: no training step in this process
        print(
            f"done: {self.step} steps in {elapsed:.1f}s, SPS={self.step / elapsed:.1f}, SPS while learning={learn_sps}"
        )

    def learning(self, step: int):
        """Called at every training step: the clock of the SPS while learning."""
        if self.learn_start is None:
            self.learn_start, self.learn_start_step = time.time(), step
        self.timed_updates += 1

    def log_episode(self, step: int, ep_return: float, metrics: dict):
        self.writer.add_scalar("charts/episodic_return", ep_return, step)
        for key, value in metrics.items():  # e.g. captures, success_rate
            self.writer.add_scalar(f"charts/{key}", value, step)

    def evaluate(self, step: int):
        """The noiseless actors after `step` env steps: TensorBoard, eval.csv, a progress line, the last one's GIF."""
        args, last = self.args, step == self.args.total_timesteps
        frames = [] if args.capture_video and last else None
        result = evaluate(self.actor, self.spec, self.eval_env, args.env_id, args.eval_episodes, self.device, frames, 1)
        if frames:
            write_gif(f"{self.dir}/videos/step{step}.gif", frames, self.eval_env.metadata)
        for k, v in result.items():
            self.writer.add_scalar(f"eval/{k}", v, step)
        self.eval_log.write(step, result)
        sps = int(step / (time.time() - self.start_time))
        self.writer.add_scalar("charts/SPS", sps, step)
        rate = (step - self.learn_start_step) / (time.time() - self.learn_start) if self.learn_start else sps
        eta = (args.total_timesteps - step) / max(rate, 1e-9)  # at the speed while learning
        paper = f" paper_return={result['paper_return']:.2f}" if "paper_return" in result else ""
        print(f"step={step} team_return={result['team_return']:.2f}{paper} SPS={sps} ETA={eta / 60:.1f}min", flush=True)

    def write_checkpoint(self, next_step: int) -> str:
        """Everything an exact --resume needs (the replay buffer's data only with --checkpoint-buffer)."""
        state = model_record(self.actor, self.spec, self.args)
        state |= {"learner": learner_state(self.learner), "buffer": self.rb.state_dict(self.args.checkpoint_buffer)}
        state |= {"env": env_state(self.env), "eval_env": env_state(self.eval_env), "rng": rng_state()}
        state |= {name: mechanism.state_dict() if mechanism else None for name, mechanism in self.mechanisms.items()}
        state |= {"global_step": next_step, **self.loop_state(), "elapsed": time.time() - self.start_time}
        save_checkpoint(self.ckpt_path, state)
        return self.ckpt_path

    def __enter__(self):
        return self

    def __exit__(self, kind, error, traceback):
        message = None
        try:
            if isinstance(error, NonFiniteLoss):
                message = (
                    f"error: non-finite {error} at step {self.step}; training stopped. "
                    f"Checkpoint of the last finite state: {self.write_checkpoint(self.step + 1)}"
                )
            elif isinstance(error, WriteError):
                message = f"error: {error}"
            elif isinstance(error, OSError):  # eval.csv, a GIF, ...: say what failed and where
                message = f"error: writing into {self.dir} failed at step {self.step}: {error}"
            elif isinstance(error, KeyboardInterrupt):
                print(f"aborted at step {self.step}; logs flushed, no checkpoint")
                self.stopped = True
        finally:
            self.close()
        if message:
            sys.exit(message)
        if self.stopped:
            sys.exit(EXIT_STOPPED)  # not finished: a sweep must not count it as done
        return False

    def close(self):
        self.stop.shutting_down()
        if self.args.save_model:
            model_path = f"{self.dir}/{self.args.exp_name}.cleanrl_model"
            try:
                torch.save(model_record(self.actor, self.spec, self.args), model_path)
                print(f"model saved to {model_path}")
            except (OSError, RuntimeError) as e:
                print(f"error: could not save the model to {model_path}: {e}", file=sys.stderr)
        self.eval_log.close()
        self.writer.close()
        self.env.close()
        self.eval_env.close()


# --- Saved models, checkpoints and resume ---
def model_record(actor, spec: EnvSpec, args) -> dict:
    """What evaluating the actors needs: their weights and the task they fit (checkpoints start with it too)."""
    record = {"script": os.path.basename(__file__), "env_id": args.env_id, "agents": spec.agents}
    record |= {"obs_dims": spec.obs_dims, "act_dims": spec.act_dims}
    return record | {"actor": actor.state_dict(), "args": vars(args)}


def read_saved(path: str, flag: str) -> dict:
    """A model or checkpoint file of these scripts; exits with a one-line message otherwise."""
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
        assert isinstance(data, dict) and "actor" in data and "env_id" in data
        return data
    except Exception as e:
        sys.exit(f"error: --{flag} {path}: not a model or checkpoint file of these scripts ({type(e).__name__})")


def check_task(data: dict, path: str, flag: str, spec: EnvSpec, env_id: str):
    if data["env_id"] != env_id:
        sys.exit(f"error: --{flag} {path} was written for --env-id {data['env_id']}, not {env_id}")
    if data["agents"] != spec.agents or data["obs_dims"] != spec.obs_dims or data["act_dims"] != spec.act_dims:
        sys.exit(
            f"error: --{flag} {path}: its agents/shapes {data['agents']} {data['obs_dims']} {data['act_dims']} "
            f"do not match {env_id}'s {spec.agents} {spec.obs_dims} {spec.act_dims}"
        )


def load_actor(path: str, spec: EnvSpec, env_id: str, device):
    """Actors of a `--save-model` file or a checkpoint, checked against the task."""
    data = read_saved(path, "load")
    check_task(data, path, "load", spec, env_id)
    actor = BatchedMLP(spec.n, spec.obs_dims, spec.act_dims, tanh_out=True).to(device)
    actor.load_state_dict(data["actor"])
    return actor


def load_actors_into(learner, args, spec: EnvSpec, device):
    """--load: start from saved actors (and target actors equal to them)."""
    learner.actor.load_state_dict(load_actor(args.load, spec, args.env_id, device).state_dict())
    learner.target_actor.load_state_dict(learner.actor.state_dict())


RENDER_KEYS = ("screen", "game_font", "viewer", "renderOn")  # pygame objects: rebuilt, never saved


def env_state(env) -> bytes:
    """Everything an mpe2 env holds between steps (world, step count, its RNG, agent lists), pickled."""
    raw = {k: v for k, v in env.unwrapped.__dict__.items() if k not in RENDER_KEYS}
    return pickle.dumps((raw, list(env.agents)))


def set_env_state(env, state: bytes):
    raw, agents = pickle.loads(state)
    env.unwrapped.__dict__.update(raw)
    env.agents = agents


def rng_state() -> dict:
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(), "cuda": cuda}


def set_rng_state(state: dict):
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if state["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def learner_state(learner) -> dict:
    """State dicts of every network and optimiser the learner holds."""
    parts = {k: v for k, v in vars(learner).items() if isinstance(v, (nn.Module, torch.optim.Optimizer))}
    return {k: v.state_dict() for k, v in parts.items()}


def load_learner_state(learner, state: dict):
    for k, v in state.items():
        getattr(learner, k).load_state_dict(v)


def save_checkpoint(path: str, state: dict):
    """Atomic: a temp file renamed over `path` (Ctrl-C/SIGTERM wait for the rename); a failed write removes its
    temp file, keeps the previous checkpoint and raises WriteError saying what failed."""
    with signals_deferred():
        try:
            torch.save(state, path + ".tmp")
            os.replace(path + ".tmp", path)
        except (OSError, RuntimeError) as e:  # torch.save reports a full disk as RuntimeError
            if os.path.exists(path + ".tmp"):
                os.remove(path + ".tmp")
            kept = " (the previous checkpoint is kept)" if os.path.exists(path) else ""
            raise WriteError(
                f"could not write the checkpoint {path}: {e} (disk full or folder not writable?){kept}"
            ) from None


def new_run_dir(base: str) -> str:
    """A new run's folder, created exclusively: never one that exists (a clash gets `_2`, `_3`, ...)."""
    os.makedirs(os.path.dirname(base) or ".", exist_ok=True)
    path, k = base, 1
    while True:
        try:
            os.makedirs(path)
            return path
        except FileExistsError:  # same task, name and seed started in the same second
            k += 1
            path = f"{base}_{k}"


def read_checkpoint(path: str, spec: EnvSpec, env_id: str) -> dict:
    """A checkpoint of this script and task, or a one-line error."""
    data = read_saved(path, "resume")
    script = os.path.basename(__file__)
    if "learner" not in data:
        sys.exit(f"error: --resume {path} is a saved model, not a checkpoint (use --load to evaluate it)")
    if data["script"] != script:
        sys.exit(f"error: --resume {path} was written by {data['script']}, not {script}")
    check_task(data, path, "resume", spec, env_id)
    return data


# what --resume takes from the command line; every other flag comes from the checkpoint
RESUME_OWN_FLAGS = ("resume", "threads", "cuda", "total_timesteps", "env_id")


def given_flags(argv) -> list:
    """The Args fields a command line names (`--no-x` names `x`), in order."""
    fields, names = Args.__dataclass_fields__, []
    for token in argv:
        if token.startswith("--"):
            name = token[2:].split("=")[0].replace("-", "_")
            name = name[3:] if name.startswith("no_") and name[3:] in fields else name
            if name in fields and name not in names:
                names.append(name)
    return names


def resume(args, spec: EnvSpec):
    """--resume: (the flags the run was started with, its checkpoint), else (args, None). --threads, --cuda and a
    larger --total-timesteps may change: nothing in the schedule depends on the total (the noise decay has its
    own length, HSP and DDU count training steps); other flags given are ignored, with a notice."""
    if not args.resume:
        return args, None
    ckpt = read_checkpoint(args.resume, spec, args.env_id)
    given = given_flags(sys.argv[1:])
    own = {k: getattr(args, k) for k in ("resume", "threads", "cuda")}
    if "total_timesteps" in given:
        own["total_timesteps"] = args.total_timesteps
    ignored = [f"--{k.replace('_', '-')}" for k in given if k not in RESUME_OWN_FLAGS]
    args = Args(**{**ckpt["args"], **own})
    if ignored:
        print(f"notice: --resume takes the run's flags from its checkpoint; ignored: {' '.join(ignored)}")
    if args.total_timesteps < ckpt["global_step"]:
        sys.exit(
            f"error: --total-timesteps {args.total_timesteps} is below the checkpoint's step {ckpt['global_step']}"
        )
    return args, ckpt


def restore(ckpt: dict, args, learner, rb, env, eval_env, mechanisms: dict):
    """Networks, optimisers, buffer, envs, RNGs and mechanisms as the checkpoint left them; returns the loop's
    state (global step, training steps, the episode's return so far, its observation)."""
    try:
        load_learner_state(learner, ckpt["learner"])
    except (RuntimeError, KeyError, ValueError) as e:
        sys.exit(f"error: --resume {args.resume}: its networks do not fit this task ({type(e).__name__})")
    rb.load_state_dict(ckpt["buffer"])
    rb.draws = ckpt["train_step"]  # one batch per training step
    set_env_state(env, ckpt["env"])
    set_env_state(eval_env, ckpt["eval_env"])
    set_rng_state(ckpt["rng"])
    for name, mechanism in mechanisms.items():
        if mechanism:
            mechanism.load_state_dict(ckpt[name])
    empty = "" if "storage" in ckpt["buffer"] else " with an empty replay buffer"
    print(f"resuming {os.path.dirname(os.path.abspath(args.resume))} at step {ckpt['global_step']}{empty}")
    return ckpt["global_step"], ckpt["train_step"], ckpt["ep_return"], ckpt["obs"]


# --- Signals, exit statuses and stdout ---
EXIT_STOPPED = 75  # exit status of a run stopped early (Ctrl-C, SIGTERM) after writing its checkpoint: not finished


class WriteError(Exception):
    """A file of the run could not be written (disk full, read-only folder, ...)."""


class StopFlag:
    """Ctrl-C or SIGTERM asks the loop to stop after the current step (a second Ctrl-C aborts at once)."""

    def __init__(self):
        self.requested = self.aborted = False
        signal.signal(signal.SIGTERM, self.handler)
        signal.signal(signal.SIGINT, self.handler)

    def handler(self, signum, frame):
        if self.aborted:  # already on its way out: a third Ctrl-C must not interrupt the shutdown
            return
        if self.requested:
            self.aborted = True
            raise KeyboardInterrupt
        self.requested = True
        print("stopping after this step (Ctrl-C again to abort without a checkpoint)", flush=True)

    def shutting_down(self):
        """After the loop: further Ctrl-C/SIGTERM are ignored while logs and the model are written."""
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def signals_deferred():
    """SIGINT/SIGTERM that arrive inside the block are handled after it, by the handlers that were in place."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending, handlers = [], {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in handlers:
        signal.signal(s, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)
        for signum in pending:
            if callable(handlers[signum]):
                handlers[signum](signum, None)  # e.g. StopFlag: a second Ctrl-C aborts now, after the rename
            elif handlers[signum] == signal.SIG_DFL:
                os.kill(os.getpid(), signum)


class PipeSafeStdout:
    """stdout that survives its reader going away (Ctrl-C on `python script.py | tee log` kills tee too):
    on a broken pipe, output goes to /dev/null from then on and the run still stops cleanly."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text):
        try:
            return self.stream.write(text)
        except BrokenPipeError:
            self.to_devnull()
            return len(text)

    def flush(self):
        try:
            self.stream.flush()
        except BrokenPipeError:
            self.to_devnull()

    def to_devnull(self):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, self.stream.fileno())  # the interpreter's final flush then succeeds too

    def __getattr__(self, name):
        return getattr(self.stream, name)


if __name__ == "__main__":
    sys.stdout = PipeSafeStdout(sys.stdout)
    main(parse_args(sys.argv[1:]))
