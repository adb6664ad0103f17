"""MATD3_AHD (Wang et al., 2025): MATD3 plus AEP, HSP and DDU, each behind its own flag, in one CleanRL-style file.

Wang et al., "An Adaptive Exploration-Oriented Multi-Agent Co-Evolutionary Method Based on MATD3", Electronics
14(21):4181. docs/reading.md says how we read every detail the paper leaves open; comments cite its sections.
In reading order: `Args` (Table 5 and ours, section 2); `BatchedMLP` and `ReplayBuffer`; `MATD3`, the TD3 update
(clipped double-Q target with smoothing, critic step, delayed actor step; section 3); then the three mechanisms,
which all read the one TD error of each critic update (section 6):
  - AEP, adaptive exploration noise (Section 3.1, Table 1): Eq. 6 `aep_threshold`, Eq. 7 `aep_sigma` (section 7);
  - HSP, clustered prioritised replay (Section 3.2, Table 2): Eq. 8 and Eq. 9 `hsp_cluster_probs`, Eq. 10 to
    Eq. 12 `hsp_is_weights`, k-means and the bookkeeping in `ClusteredReplayBuffer` (section 8);
  - DDU, dynamic actor delay (Section 3.3, Tables 3-4): Eq. 13 in `DynamicDelay.update`, Table 3 `ddu_rule`
    (section 9);
and `main`, the co-evolution loop of Tables 1, 2 and 4: act, step, store, learn, evaluate.

    python matd3_ahd.py                                  # all three mechanisms on simple_spread_v3
    python matd3_ahd.py --no-hsp --no-ddu --env-id simple_speaker_listener_v4   # MATD3_AEP (section 10)
    python matd3_ahd.py --hsp-size-exponent 1 --seed 2   # HSP with our size remedy (not the paper's)

Everything below the `INFRASTRUCTURE` line is plumbing (flag checks, env padding, evaluation files,
checkpoints and resume, signals) that a reader may skip.
"""

import dataclasses
import importlib.metadata
import importlib.util
import math
import os
import pickle
import random
import re
import signal
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import tyro
from gymnasium.spaces import Box
from pettingzoo import ParallelEnv
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    # The task and MATD3 (docs/reading.md sections 1-3; the paper's Table 5)
    env_id: str = "simple_spread_v3"  # an mpe2 task or ours (ENV_IDS), or your own env: FILE.py:FUNC, module:FUNC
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
    policy_noise: float = 0.2  # std of the target policy smoothing noise
    noise_clip: float = 0.5  # clip of the target policy smoothing noise
    policy_frequency: int = 2  # actors and targets update every `policy_frequency` critic updates
    eval_every: int = 1000  # evaluate the noiseless policy every this many env steps
    eval_episodes: int = 5  # episodes per evaluation
    # AEP: adaptive exploration policy (docs/reading.md section 7, Eq. 6 and Eq. 7)
    aep: bool = True  # adapt each agent's exploration noise std to its TD error (replaces the linear noise decay)
    aep_window: int = 100  # K: the number of previous TD errors behind the threshold
    aep_m: float = 1.0  # m: threshold s_t = mean + m * std of the window
    aep_eta_up: float = 1 + 1e-5  # growth factor of sigma when the TD error exceeds the threshold
    aep_eta_down: float = 1 - 1e-5  # decay factor of sigma otherwise
    aep_sigma_max: float = 0.2  # upper bound of sigma, and its initial value
    aep_sigma_min: float = 0.05  # lower bound of sigma
    # HSP: hierarchical sampling policy (docs/reading.md section 8, Eq. 8 to Eq. 12)
    hsp: bool = True  # sample replay by k-means cluster priority (uniform inside a cluster) with IS weights
    hsp_clusters: int = 8  # K: number of clusters
    hsp_kmeans_iters: int = 10  # Lloyd iterations of each refit
    hsp_fit_samples: int = 50_000  # stored transitions subsampled for each refit
    hsp_refit_every: int = 10_000  # env steps between refits, from learning start on
    hsp_phi: float = 0.4  # phi: importance-sampling exponent
    hsp_size_exponent: float = 0.0  # our remedy, not the paper: P(C_k) ~ |C_k|^x priority(C_k) (0: Eq. 9)
    hsp_min_cluster_frac: float = 0.0  # our remedy, not the paper: merge clusters below this share at refits (0: off)
    # DDU: dynamic delayed update (docs/reading.md section 9, Eq. 13)
    ddu: bool = True  # adapt the actor/target update interval (1-4) to the TD-error trend (replaces --policy-frequency)
    ddu_alpha: float = 0.01  # EWMA factor of td_fast (td_slow uses alpha / 10)
    ddu_period: int = 100  # training steps between interval changes
    ddu_band: float = 0.05  # rho = td_fast / td_slow within 1 +- band counts as stable
    ddu_low: float = 0.5  # stable and td_fast <= low * peak(td_slow): shorten the interval
    # Run management
    exp_name: str = ""  # the name of this experiment; empty: named by the mechanisms on (matd3_ahd, matd3_hsp_ddu, ...)
    torch_deterministic: bool = True  # if toggled, `torch.backends.cudnn.deterministic=True`
    save_model: bool = False  # whether to save the actors to `runs/{run_name}/{exp_name}.cleanrl_model`
    capture_video: bool = False  # write a GIF of the final evaluation's first episode (all with `--eval-only`)
    checkpoint_every: int = 0  # write `runs/{run_name}/checkpoint.pt` every this many env steps (0: only when stopped)
    checkpoint_buffer: bool = False  # include the replay buffer in checkpoints (needed for an exact resume)
    resume: str = ""  # continue the run of this checkpoint, in its folder, with the flags it was started with
    load: str = ""  # path of a `.cleanrl_model` file (or a checkpoint) whose actors to load
    eval_only: bool = False  # evaluate the actors of `--load` for `--eval-episodes` episodes and exit
    threads: int = 1  # number of torch CPU threads
    cuda: bool = False  # if toggled, use CUDA when available (docs/speed.md: what a GPU buys for these networks)
    compile: bool = False  # torch.compile the losses (with --cuda: CUDA graphs); the same maths (docs/speed.md)
    track: bool = False  # if toggled, this experiment will be tracked with Weights and Biases
    wandb_project_name: str = "cleanRL"  # the wandb's project name
    wandb_entity: str = ""  # the entity (team) of wandb's project (empty: your default entity)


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


# --- The learner: MATD3's update (docs/reading.md section 3) ---
def td3_target(rew, done, next_q1, next_q2, gamma: float):
    """Clipped double-Q target `y_i = r_i + gamma (1 - d) min(Q1'_i, Q2'_i)` (docs/reading.md section 3)."""
    return rew + gamma * (1.0 - done) * torch.min(next_q1, next_q2)


def smoothed_target_actions(target_actions, policy_noise: float, noise_clip: float):
    """Target policy smoothing: `clip(mu'(o') + clip(N(0, policy_noise), -c, c), -1, 1)` (docs/reading.md section 3)."""
    noise = (torch.randn_like(target_actions) * policy_noise).clamp_(-noise_clip, noise_clip)
    return (target_actions + noise).clamp_(-1.0, 1.0)


class MATD3:
    """All agents' actors and twin centralised critics, batched over agents (docs/reading.md section 3).

    The same maths as one actor, two critics and two Adams per agent: `PerAgentMATD3` in benchmarks/sps.py,
    the textbook statement, which tests/test_equivalence.py checks this class against.
    """

    def __init__(self, spec, args, device):
        n = spec.n
        self.spec, self.n, self.args, self.device = spec, n, args, device
        self.actor = BatchedMLP(n, spec.obs_dims, spec.act_dims, tanh_out=True).to(device)
        # Twin critics, each one network of n members; every critic sees all obs and actions.
        self.qf1 = BatchedMLP(n, [spec.critic_in] * n, [1] * n).to(device)
        self.qf2 = BatchedMLP(n, [spec.critic_in] * n, [1] * n).to(device)
        self.target_actor = BatchedMLP(n, spec.obs_dims, spec.act_dims, tanh_out=True).to(device)
        self.target_qf1 = BatchedMLP(n, [spec.critic_in] * n, [1] * n).to(device)
        self.target_qf2 = BatchedMLP(n, [spec.critic_in] * n, [1] * n).to(device)
        for target, net in ((self.target_actor, self.actor), (self.target_qf1, self.qf1), (self.target_qf2, self.qf2)):
            target.load_state_dict(net.state_dict())
        self.actor_params = list(self.actor.parameters())
        self.qf_params = list(self.qf1.parameters()) + list(self.qf2.parameters())
        self.actor_optimizer = make_adam(self.actor_params, args.actor_lr)
        self.qf_optimizer = make_adam(self.qf_params, args.critic_lr)
        self.obs_idx, self.act_idx = spec.obs_idx.to(device), spec.act_idx.to(device)
        # Row of the critic input that holds agent i's k-th action dim (padded dims: row 0, masked out).
        act_start = sum(spec.obs_dims) + np.cumsum([0] + spec.act_dims[:-1])
        rows = [[act_start[i] + k if k < d else 0 for k in range(spec.act_pad)] for i, d in enumerate(spec.act_dims)]
        self.own_rows = torch.tensor(rows, device=device)
        self.own_mask = spec.act_mask.to(device)[..., None]  # [n, act_pad, 1]
        self.agent_ids = torch.arange(n, device=device)[:, None]  # [n, 1]: picks agent i's critic weights
        if args.compile:  # the two losses and their backward compiled; the optimiser steps stay eager
            self.critic_loss, self.actor_loss = compiled(self.critic_loss, device), compiled(self.actor_loss, device)

    def joint(self, obs, act):
        """Padded obs [..., n, obs_pad] and actions [..., n, act_pad] -> critic input [..., critic_in]."""
        obs, act = obs.flatten(-2), act.flatten(-2)
        if not self.spec.homogeneous:
            obs, act = (obs.index_select(-1, self.obs_idx), act.index_select(-1, self.act_idx))
        return torch.cat([obs, act], dim=-1)

    @torch.no_grad()
    def td_target(self, batch):
        """y [n, B] from the target actors (smoothed) and the twin target critics."""
        n, args = self.n, self.args
        next_act = self.target_actor(batch["next_obs"].transpose(0, 1))  # [n, B, act_pad]
        next_act = smoothed_target_actions(next_act, args.policy_noise, args.noise_clip)
        next_in = self.joint(batch["next_obs"], next_act.transpose(0, 1)).expand(n, -1, -1)
        next_q1, next_q2 = (self.target_qf1(next_in).squeeze(-1), self.target_qf2(next_in).squeeze(-1))  # [n, B]
        return td3_target(batch["rew"].T, batch["done"].T, next_q1, next_q2, args.gamma)

    @torch.no_grad()
    def td_errors(self, batch):
        """|y_i - Q1_i| [n, B] under the current networks, without a gradient step."""
        q1 = self.qf1(self.joint(batch["obs"], batch["act"]).expand(self.n, -1, -1)).squeeze(-1)
        return (q1 - self.td_target(batch)).abs()

    def critic_loss(self, batch, weights):
        """Losses `mean(w (y - Q)^2)` [2n] (Q1 rows, then Q2; w: IS weights [B]), the TD error |y - Q1| [n, B]."""
        n = self.n
        y = self.td_target(batch)  # [n, B]
        q_in = self.joint(batch["obs"], batch["act"]).expand(n, -1, -1)
        residual = torch.cat([self.qf1(q_in), self.qf2(q_in)]).squeeze(-1) - y.repeat(2, 1)  # [2n, B]
        return (residual.square() * weights).mean(1), residual[:n].detach().abs()

    def update_critic(self, batch, weights):
        """One step of both critics on `critic_loss`; returns its losses [2n] and TD error [n, B]."""
        qf_loss, td_abs = self.critic_loss(batch, weights)
        check_finite("critic_loss", qf_loss)  # before any step or mechanism reads the TD error
        grads = torch.autograd.grad(qf_loss.sum(), self.qf_params)
        clip_grad_norm_per_agent_(grads, self.args.max_grad_norm, self.n)
        for p, g in zip(self.qf_params, grads):
            p.grad = g
        self.qf_optimizer.step()
        return qf_loss.detach(), td_abs

    def actor_loss(self, batch):
        """Actor loss i [n]: `-Q1_i(s, a_1, .., mu_i(o_i), .., a_n)`, the others' actions from the batch."""
        n = self.n
        pi = self.actor(batch["obs"].transpose(0, 1))  # [n, B, act_pad]
        # Agent i's action enters Q1_i's first layer linearly, so Q1_i's layer-1 pre-activation is the
        # batch input's plus (pi_i - a_i) @ (the rows of W1_i that read agent i's action): the same
        # maths as rebuilding the joint input per agent, without n copies of it.
        layer1 = self.qf1.layers[0]
        q_in = self.joint(batch["obs"], batch["act"]).expand(n, -1, -1)
        w_own = layer1.weight[self.agent_ids, self.own_rows] * self.own_mask  # [n, act_pad, H]
        h = torch.baddbmm(layer1(q_in), pi - batch["act"].transpose(0, 1), w_own)
        return -self.qf1.forward_from_first(h).mean(dim=(1, 2))

    def update_actor(self, batch):
        """One step of the actors on `actor_loss`; then every target network moves by tau (reading.md section 3)."""
        actor_loss = self.actor_loss(batch)
        check_finite("actor_loss", actor_loss)
        grads = torch.autograd.grad(actor_loss.sum(), self.actor_params)
        clip_grad_norm_per_agent_(grads, self.args.max_grad_norm, self.n)
        for p, g in zip(self.actor_params, grads):
            p.grad = g
        self.actor_optimizer.step()
        for target, net in ((self.target_actor, self.actor), (self.target_qf1, self.qf1), (self.target_qf2, self.qf2)):
            soft_update_(target, net, self.args.tau)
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
        self.eta_up, self.eta_down, self.sigma_min, self.sigma_max = (eta_up, eta_down, sigma_min, sigma_max)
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
    grown, shrunk = ((sigma * eta_up).clamp(max=sigma_max), (sigma * eta_down).clamp(min=sigma_min))
    return torch.where(delta > threshold, grown, shrunk)


# --- HSP: the hierarchical sampling policy, Eq. 8 to Eq. 12 (docs/reading.md section 8) ---
def hsp_cluster_probs(sums: np.ndarray, counts: np.ndarray, size_exponent: float = 0.0) -> np.ndarray:
    """Eq. 8: priority(C_k) = mean member priority; Eq. 9: P(C_k) = priority(C_k) / sum_j priority(C_j); empty: 0.

    With `size_exponent` BETA > 0 (--hsp-size-exponent, our remedy, not the paper) P(C_k) is proportional to
    |C_k|^BETA priority(C_k): under Eq. 9 a cluster's share of the batch does not depend on its size, so a
    tiny cluster with a high mean TD error can fill a third of every batch; BETA = 1 gives every transition
    the probability of its cluster's mean priority (cluster-averaged prioritised replay).
    """
    priority = np.divide(sums, counts, out=np.zeros_like(sums, dtype=np.float64), where=counts > 0)
    if size_exponent:
        priority = priority * counts.astype(np.float64) ** size_exponent
    return priority / priority.sum()


def hsp_is_weights(p_cluster: np.ndarray, cluster_size: np.ndarray, n_stored: int, phi: float) -> np.ndarray:
    """Eq. 10: P(t_i) = P(C_k) / |C_k| (uniform in a cluster); Eq. 11: w_i = (N P(t_i))^-phi; Eq. 12: w_i /= max w."""
    w = (n_stored * p_cluster / cluster_size) ** -phi
    return w / w.max()


def hsp_sampling_diagnostics(p_cluster: np.ndarray, counts: np.ndarray, phi: float) -> dict:
    """What HSP's sampling does to the batch, in O(K) from the cluster sizes and P(C_k) (ours, not the paper):

    batch_share_max: the largest P(C_k); min_cluster_frac: the smallest non-empty |C_k| / N;
    oversampling_max: the largest N P(t_i) (1 = as often as uniform replay); ess_frac: the Kish effective
    sample size (sum P)^2 / sum P^2 of P(t_i) over the N stored transitions, divided by N; ess_frac_is: the
    same for P(t_i) w_i, the weight each stored transition really gets in the IS-weighted loss (Eq. 11, Eq. 12).
    """
    filled = counts > 0
    n = counts.sum()
    p, size = p_cluster[filled], counts[filled].astype(np.float64)
    per_transition = p / size  # Eq. 10
    w = (n * per_transition) ** -phi  # Eq. 11
    weighted = per_transition * w / w.max()  # Eq. 12
    return {
        "batch_share_max": float(p.max()),
        "min_cluster_frac": float(size.min() / n),
        "oversampling_max": float((n * per_transition).max()),
        "ess_frac": float(1.0 / (n * (size * per_transition**2).sum())),
        "ess_frac_is": float((size * weighted).sum() ** 2 / (n * (size * weighted**2).sum())),
    }


def kmeans(points: torch.Tensor, k: int, iters: int, rng: np.random.Generator) -> torch.Tensor:
    """k-means++ seeding then `iters` Lloyd iterations on the rows of `points`; returns centroids [k, D].

    With fewer distinct points than k, the extra centroids repeat a point (their clusters stay empty).
    """
    centroids = points[int(rng.integers(len(points)))].unsqueeze(0)
    d2 = (points - centroids).square().sum(1)
    for _ in range(1, k):
        p = d2.double().numpy()
        p = p / p.sum() if p.sum() > 0 else None  # D^2 weighting; uniform if every point is a centroid
        nxt = points[int(rng.choice(len(points), p=p))].unsqueeze(0)
        centroids = torch.cat([centroids, nxt])
        d2 = torch.minimum(d2, (points - nxt).square().sum(1))
    for _ in range(iters):
        labels = torch.addmm(centroids.square().sum(1), points, centroids.T, alpha=-2).argmin(1)  # |x-c|^2 - |x|^2
        counts = torch.bincount(labels, minlength=k)
        sums = torch.zeros_like(centroids).index_add_(0, labels, points)
        filled = counts > 0  # an emptied cluster keeps its centroid
        centroids[filled] = sums[filled] / counts[filled].unsqueeze(1)
    return centroids


class ClusteredReplayBuffer(ReplayBuffer):
    """HSP (Section 3.2, Table 2): replay sampled by cluster priority, uniform inside a cluster (reading.md section 8).

    `td_errors(batch)` is the learner's |y - Q1| [n, B]: a new transition's priority is its mean over agents under
    the current networks (Table 2, steps 7-8). `sample` refits the clusters every `refit_every` batches, the first
    time at learning start. Bookkeeping lives on the host in numpy: each slot's cluster and priority, each
    cluster's member list (`members[k, :counts[k]]`, swap-remove on overwrite; `member_pos`: a slot's place in
    it) and priority sum (float64). Sampling and priority updates touch only the batch's slots: O(batch).
    """

    def __init__(
        self,
        capacity,
        spec,
        device,
        clusters,
        phi,
        kmeans_iters,
        fit_samples,
        seed,
        refit_every=10_000,
        td_errors=None,
        size_exponent=0.0,
        min_cluster_frac=0.0,
    ):
        super().__init__(capacity, spec, device, host_bytes_per_slot=8 * (3 + clusters))  # the arrays below
        self.k, self.phi, self.kmeans_iters, self.fit_samples = (clusters, phi, kmeans_iters, fit_samples)
        self.size_exponent, self.min_cluster_frac = (size_exponent, min_cluster_frac)  # the remedies; 0 = the paper
        self.refit_every, self.td_errors = refit_every, td_errors
        self.active = np.ones(clusters, dtype=bool)  # centroids in use (--hsp-min-cluster-frac drops some)
        self.rng = np.random.default_rng(seed)
        self.cluster = np.zeros(capacity, dtype=np.int64)
        self.priority = np.zeros(capacity, dtype=np.float64)
        self.member_pos = np.zeros(capacity, dtype=np.int64)  # position of a slot in its cluster's member list
        self.members = np.zeros((clusters, capacity), dtype=np.int64)
        self.counts = np.zeros(clusters, dtype=np.int64)
        self.sums = np.zeros(clusters, dtype=np.float64)
        self.centroids = None  # [k, D] in standardised feature space; None before the first fit
        self.feat_mean = self.feat_std = None
        cols = self.slices  # the columns of a storage row that make the feature: obs, joint action, rewards
        obs_cols, act_cols = (spec.obs_idx + cols["obs"].start, spec.act_idx + cols["act"].start)
        self.feat_idx = torch.cat([obs_cols, act_cols, torch.arange(cols["rew"].start, cols["rew"].stop)]).to(device)

    def features(self, rows: torch.Tensor) -> torch.Tensor:
        """concat(all obs, joint action, all rewards) of storage rows, standardised (docs/reading.md section 8)."""
        return (rows.index_select(1, self.feat_idx) - self.feat_mean) / self.feat_std

    def nearest(self, rows: torch.Tensor) -> np.ndarray:
        """Nearest centroid in standardised feature space, straight from raw storage rows.

        |f - c|^2 with f = (x - m) / s is, up to a term that does not depend on the cluster,
        -2 x . (mu / s^2) + |mu / s|^2 with mu = m + s c: one matmul of the rows, no feature copy.
        """
        if self.centroids is None:
            return np.zeros(len(rows), dtype=np.int64)  # cluster 0 before the first fit
        return torch.addmm(self.assign_b, rows, self.assign_w).argmax(1).cpu().numpy()

    def _set_fit(self, feat_mean, feat_std, centroids):
        self.feat_mean, self.feat_std, self.centroids = feat_mean, feat_std, centroids
        mu, inv_var = (feat_mean + feat_std * centroids, feat_std.pow(-2))  # centroids in raw units
        self.assign_w = torch.zeros(self.storage.shape[1], self.k, device=self.device)
        self.assign_w[self.feat_idx] = (mu * inv_var).T
        self.assign_b = -0.5 * (mu.square() * inv_var).sum(1)
        self.assign_b[torch.from_numpy(~self.active).to(self.device)] = -float("inf")  # dropped: never nearest

    def _remove(self, slot):
        c, pos = self.cluster[slot], self.member_pos[slot]
        last = self.members[c, self.counts[c] - 1]
        self.members[c, pos], self.member_pos[last] = last, pos
        self.counts[c] -= 1
        self.sums[c] -= self.priority[slot]

    def _append(self, slot, c, priority):
        self.members[c, self.counts[c]], self.member_pos[slot] = slot, self.counts[c]
        self.counts[c] += 1
        self.sums[c] += priority
        self.cluster[slot], self.priority[slot] = c, priority

    def add(self, obs, act, rew, next_obs, done) -> int:
        """Store a transition in its nearest cluster, its priority |delta| + 1e-6 its TD error now (Table 2, 7-8)."""
        overwrite = self.size == self.capacity
        slot = super().add(obs, act, rew, next_obs, done)
        if overwrite:
            self._remove(slot)
        slots = torch.tensor([slot], device=self.device)
        td_abs = self.td_errors(self.get(slots)).mean()  # the mean over agents (docs/reading.md section 6)
        check_finite("stored_transition_td_error", td_abs)
        self._append(slot, int(self.nearest(self.storage[slots])[0]), float(td_abs) + 1e-6)
        return slot

    def sample(self, batch_size: int):
        """HSP's batch: (batch, IS weights, slots); the clusters are refit first at learning start and every
        `refit_every` batches after it (Table 2 step 10, on a schedule: docs/reading.md section 8)."""
        if self.draws % self.refit_every == 0:
            self.refit()
        self.draws += 1
        slots, weights = self.sample_prioritized(batch_size)
        return self.get(slots), weights, slots

    def sample_prioritized(self, batch_size: int):
        """A cluster by P(C_k) (Eq. 9), then a uniform member (Eq. 10): (slots, IS weights [B]) (Eq. 11, Eq. 12)."""
        p = hsp_cluster_probs(self.sums, self.counts, self.size_exponent)
        ks = self.rng.choice(self.k, size=batch_size, p=p)
        pos = (self.rng.random(batch_size) * self.counts[ks]).astype(np.int64)
        slots = self.members[ks, pos]
        w = hsp_is_weights(p[ks], self.counts[ks], self.size, self.phi)
        return torch.from_numpy(slots).to(self.device), torch.from_numpy(w).float().to(self.device)

    def update_priorities(self, slots: torch.Tensor, td_abs: torch.Tensor):
        """New |delta| + 1e-6 for sampled slots (Table 2, step 12); a slot drawn twice counts once (its first draw)."""
        slots, first_draw = np.unique(slots.cpu().numpy(), return_index=True)
        new = td_abs.detach().cpu().double().numpy()[first_draw] + 1e-6
        np.add.at(self.sums, self.cluster[slots], new - self.priority[slots])
        self.priority[slots] = new

    def refit(self):
        """Standardise, k-means++ and Lloyd on a subsample, then reassign every stored slot."""
        n = self.size
        # mean / std of all stored data; row sums as matmuls (a column reduction is ~20x slower on CPU)
        total = torch.zeros(2, self.storage.shape[1], dtype=torch.float64, device=self.device)
        for start in range(0, n, 65536):
            rows = self.storage[start : min(n, start + 65536)]
            ones = torch.ones(1, len(rows), device=self.device)
            total[0] += (ones @ rows)[0].double()
            total[1] += (ones @ rows.square())[0].double()
        mean = total[0] / n
        std = (total[1] / n - mean.square()).clamp(min=0).sqrt()
        self.feat_mean, self.feat_std = (mean[self.feat_idx].float(), std[self.feat_idx].float().clamp(min=1e-6))
        fit = torch.from_numpy(self.rng.choice(n, size=min(n, self.fit_samples), replace=False)).to(self.device)
        centroids = kmeans(self.features(self.storage.index_select(0, fit)).cpu(), self.k, self.kmeans_iters, self.rng)
        self.active[:] = True
        self._set_fit(self.feat_mean, self.feat_std, centroids.to(self.device))
        labels = np.concatenate([self.nearest(self.storage[s : min(n, s + 100_000)]) for s in range(0, n, 100_000)])
        if self.min_cluster_frac > 0:
            labels = self.merge_small_clusters(labels)
        order = np.argsort(labels, kind="stable")
        self.counts = np.bincount(labels, minlength=self.k).astype(np.int64)
        self.sums = np.bincount(labels, weights=self.priority[:n], minlength=self.k)
        starts = np.concatenate([[0], np.cumsum(self.counts)[:-1]])
        for c in range(self.k):
            self.members[c, : self.counts[c]] = order[starts[c] : starts[c] + self.counts[c]]
        self.member_pos[order] = np.arange(n) - starts[labels[order]]
        self.cluster[:n] = labels

    def merge_small_clusters(self, labels: np.ndarray) -> np.ndarray:
        """--hsp-min-cluster-frac F (our remedy, not the paper): while some cluster holds fewer than F of the
        stored transitions, drop the smallest one's centroid; its members go to their nearest remaining
        centroid, as every new transition will until the next refit. Empty clusters are dropped too."""
        counts = np.bincount(labels, minlength=self.k)
        while self.active.sum() > 1:
            small = np.flatnonzero(self.active & (counts < self.min_cluster_frac * len(labels)))
            if len(small) == 0:
                break
            dropped = small[np.argmin(counts[small])]
            self.active[dropped] = False
            self.assign_b[dropped] = -float("inf")
            moved = np.flatnonzero(labels == dropped)
            for s in range(0, len(moved), 100_000):
                rows = torch.from_numpy(moved[s : s + 100_000]).to(self.device)
                labels[moved[s : s + 100_000]] = self.nearest(self.storage.index_select(0, rows))
            counts = np.bincount(labels, minlength=self.k)
        return labels

    def cluster_priorities(self) -> np.ndarray:
        return np.divide(self.sums, self.counts, out=np.zeros(self.k), where=self.counts > 0)

    def diagnostics(self) -> dict:
        """hsp_sampling_diagnostics of the distribution the next batch is drawn from."""
        p_cluster = hsp_cluster_probs(self.sums, self.counts, self.size_exponent)
        return hsp_sampling_diagnostics(p_cluster, self.counts, self.phi)

    def scalars(self, weights: torch.Tensor) -> dict:
        """hsp/ for TensorBoard: each cluster's priority and size, the batch's mean IS weight, the diagnostics."""
        out = {"hsp/is_weight_mean": weights.mean()}
        for k, (priority, size) in enumerate(zip(self.cluster_priorities(), self.counts)):
            out |= {f"hsp/priority_cluster{k}": priority, f"hsp/size_cluster{k}": size}
        return out | {f"hsp/{key}": value for key, value in self.diagnostics().items()}

    def state_dict(self, with_data: bool) -> dict:
        """The fit (centroids, standardisation) and RNG always; the per-slot bookkeeping with the data."""
        state = {**super().state_dict(with_data), "centroids": self.centroids, "feat_mean": self.feat_mean}
        state |= {"feat_std": self.feat_std, "rng": self.rng.bit_generator.state, "active": self.active.copy()}
        if with_data:
            n = self.size
            state |= {"cluster": self.cluster[:n].copy(), "priority": self.priority[:n].copy()}
            state |= {"counts": self.counts.copy(), "sums": self.sums.copy()}
            state["members"] = [self.members[c, : self.counts[c]].copy() for c in range(self.k)]
        return state

    def load_state_dict(self, state: dict):
        super().load_state_dict(state)
        self.active[:] = state.get("active", True)  # checkpoints from before the remedies: every centroid
        if state["centroids"] is not None:  # checkpoints load on the CPU
            self._set_fit(*(state[k].to(self.device) for k in ("feat_mean", "feat_std", "centroids")))
        self.rng.bit_generator.state = state["rng"]
        if "cluster" in state:
            n = self.size
            self.cluster[:n], self.priority[:n] = state["cluster"], state["priority"]
            self.counts[:], self.sums[:] = state["counts"], state["sums"]
            for c, members in enumerate(state["members"]):
                self.members[c, : len(members)] = members
                self.member_pos[members] = np.arange(len(members))


# --- DDU: the dynamic delayed update, Eq. 13 and Table 3 (docs/reading.md section 9) ---
def ddu_rule(interval: int, td_fast: float, td_slow: float, td_peak: float, band: float, low: float) -> int:
    """Table 3: the actor interval after one period, from rho = td_fast / td_slow (docs/reading.md section 9)."""
    rho = td_fast / td_slow
    if rho > 1 + band:  # rising or fluctuating: exploration phase, delay the actors more
        return min(interval + 1, 4)
    if rho < 1 - band:  # gradually decreasing: convergence phase
        return 2
    return max(interval - 1, 1) if td_fast <= low * td_peak else 2  # stable: low -> stabilisation phase


class DynamicDelay:
    """DDU (Section 3.3): EWMAs of the TD error set the actor/target update interval I_t (docs/reading.md section 9).

    The EWMAs stay on the device; the host reads them once per `period` training steps.
    """

    def __init__(self, alpha, period, band, low, interval=2, device="cpu"):
        self.alpha, self.period, self.band, self.low = alpha, period, band, low
        self.interval, self.device = interval, device
        self.td_fast = self.td_slow = self.td_peak = None
        self.steps = 0

    def update(self, td_t: torch.Tensor) -> int:
        """td_t: this step's TD_t (mean over agents of delta_i); returns the interval I_t."""
        if self.td_fast is None:  # both EWMAs start at the first TD_t
            self.td_fast, self.td_slow, self.td_peak = (td_t.clone(), td_t.clone(), td_t.clone())
        else:
            self.td_fast = self.alpha * td_t + (1 - self.alpha) * self.td_fast  # Eq. 13
            self.td_slow = self.alpha / 10 * td_t + (1 - self.alpha / 10) * self.td_slow  # slow reference
            self.td_peak = torch.maximum(self.td_peak, self.td_slow)
        self.steps += 1
        if self.steps % self.period == 0:
            fast, slow, peak = (float(self.td_fast), float(self.td_slow), float(self.td_peak))
            self.interval = ddu_rule(self.interval, fast, slow, peak, self.band, self.low)
        return self.interval

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("interval", "td_fast", "td_slow", "td_peak", "steps")}

    def load_state_dict(self, state: dict):
        for k, v in state.items():  # checkpoints load on the CPU
            setattr(self, k, v.to(self.device) if torch.is_tensor(v) else v)


# --- The co-evolution loop (the paper's Tables 1, 2 and 4) ---
def main(args) -> None:
    """Train (or evaluate, or resume) as the flags say."""
    validate(args)
    args.exp_name = args.exp_name or default_exp_name(args)
    args, ckpt = resume_args(args)  # with --resume: the run's own flags and its checkpoint
    env = make_env(args.env_id)
    spec = EnvSpec(env)
    eval_env = make_env(args.env_id, render_mode="rgb_array" if args.capture_video else None)
    device = setup(args, eval_env)  # threads, device, seeds
    if args.eval_only:
        return evaluate_saved(args, spec, eval_env, device)

    learner = MATD3(spec, args, device)
    if args.hsp:  # HSP: clustered prioritised replay, a new transition's priority its TD error (Table 2, steps 7-8)
        hsp = prefixed_flags(args, "hsp_")  # --hsp-clusters, --hsp-phi, ...: the buffer's keyword arguments
        rb = ClusteredReplayBuffer(args.buffer_size, spec, device, seed=args.seed, td_errors=learner.td_errors, **hsp)
    else:
        rb = ReplayBuffer(args.buffer_size, spec, device)
    aep = AdaptiveExploration(spec.n, device=device, **prefixed_flags(args, "aep_")) if args.aep else None
    ddu = DynamicDelay(device=device, **prefixed_flags(args, "ddu_")) if args.ddu else None
    if args.load:  # start from saved actors (and target actors equal to them)
        learner.actor.load_state_dict(load_actor(args.load, spec, args.env_id, device).state_dict())
        learner.target_actor.load_state_dict(learner.actor.state_dict())
    obs_np = spec.obs_array(env.reset(seed=args.seed)[0])
    mechanisms = {"aep": aep, "ddu": ddu}  # what a checkpoint saves besides the learner and the buffer
    start_step, updates, ep_return = 0, 0, 0.0  # updates: critic updates so far, the paper's t
    if ckpt:
        read_saved(args.resume, "resume", spec, args.env_id)  # a checkpoint of this task
        restore(ckpt, args.resume, learner, rb, (env, eval_env), mechanisms)
        start_step, updates, ep_return, obs_np = (ckpt[k] for k in ("global_step", "train_step", "ep_return", "obs"))
    run_dir, writer = open_run(args, ckpt)  # runs/<run_name>/: TensorBoard, eval.csv, checkpoint.pt, the model
    clock = {"start": time.time() - (ckpt["elapsed"] if ckpt else 0.0), "learn_step": None}  # SPS and the ETA

    def save(next_step: int) -> str:  # a checkpoint: everything an exact --resume needs
        loop = {"global_step": next_step, "train_step": updates, "ep_return": ep_return, "obs": obs_np}
        state = run_state(args, spec, learner, rb, (env, eval_env), mechanisms) | loop
        save_checkpoint(f"{run_dir}/checkpoint.pt", state | {"elapsed": time.time() - clock["start"]})
        return f"{run_dir}/checkpoint.pt"

    noise_schedule = (args.exploration_noise, args.exploration_noise_final, args.exploration_noise_decay_steps)
    interval = ddu.interval if ddu else args.policy_frequency  # I_t, the actors' delay
    stop, act_mask, global_step, error = StopFlag(), spec.act_mask.to(device), start_step, None
    try:
        for global_step in range(start_step, args.total_timesteps):
            # act: the policy plus Gaussian noise (Table 1, step 5); AEP: one std per agent instead of the schedule
            sigma = aep.sigma.unsqueeze(1) if aep else linear_schedule(*noise_schedule, global_step)
            with torch.no_grad():
                act = learner.actor(torch.from_numpy(obs_np).to(device).unsqueeze(1)).squeeze(1)
                act = (act + torch.randn_like(act) * sigma * act_mask).clamp_(-1.0, 1.0)  # no noise on padding
            actions = act.cpu().numpy()

            # step and store; a truncation (the 25-step limit) is not a termination: the target bootstraps
            next_obs, rewards, terminations, _, infos = env.step(spec.env_actions(actions))
            next_obs_np = spec.obs_array(next_obs)
            rew = [rewards[agent] for agent in spec.agents]
            rb.add(obs_np, actions, rew, next_obs_np, [terminations[agent] for agent in spec.agents])
            ep_return += sum(rew)
            obs_np = next_obs_np
            if not env.agents:
                writer.add_scalar("charts/episodic_return", ep_return, global_step)
                for key, value in infos.get(spec.agents[0], {}).get("episode_metrics", {}).items():  # e.g. success_rate
                    writer.add_scalar(f"charts/{key}", value, global_step)
                obs_np, ep_return = spec.obs_array(env.reset()[0]), 0.0

            # learn: one critic update per env step, on a batch that HSP samples by priority with IS weights
            if rb.size > args.learning_starts:
                clock["learn_step"] = clock["learn_step"] or (global_step, time.time())
                batch, weights, slots = rb.sample(args.batch_size)
                qf_loss, td_abs = learner.update_critic(batch, weights)
                updates += 1
                # one TD error, three readers (section 6): delta_i (AEP), each row's |delta| (HSP), TD_t (DDU)
                delta = td_abs.mean(1)  # [n]
                if aep:
                    aep.update(delta)
                rb.update_priorities(slots, td_abs.mean(0))  # uniform replay: nothing to update
                if ddu:
                    interval = ddu.update(delta.mean())
                actor_loss = learner.update_actor(batch) if updates % interval == 0 else None  # "t mod I_t = 0"
                if updates % 100 == 0:  # the only host syncs of the update path
                    log_update(writer, global_step, qf_loss, td_abs, actor_loss, sigma, aep, rb, weights, ddu)

            # evaluate: every eval_every env steps and after the last one (section 5)
            if (global_step + 1) % args.eval_every == 0 or global_step + 1 == args.total_timesteps:
                log_eval(args, writer, run_dir, global_step + 1, learner.actor, spec, eval_env, device, clock)

            # checkpoint every checkpoint_every steps and after the last one; stop here after Ctrl-C or SIGTERM
            every = args.checkpoint_every
            if stop.requested or every and ((global_step + 1) % every == 0 or global_step + 1 == args.total_timesteps):
                save(global_step + 1)
            if stop.requested:
                break
    except BaseException as e:  # a non-finite loss, a failed write, a second Ctrl-C, ...: end_run says which
        error = e
    end_run(error, args, stop, global_step, save, run_dir, writer, learner.actor, spec, (env, eval_env), clock)


def log_update(writer, step, qf_loss, td_abs, actor_loss, sigma, aep, rb, weights, ddu):
    """TensorBoard, every 100 training steps: the losses and the TD error, over agents and per agent; the noise;
    each mechanism's state (aep/, hsp/, ddu/)."""
    n = td_abs.shape[0]
    scalars = {"losses/qf1_loss": qf_loss[:n].mean(), "losses/qf2_loss": qf_loss[n:].mean()}
    scalars |= {"losses/td_error": td_abs.mean(), "charts/exploration_noise": aep.sigma.mean() if aep else sigma}
    for i in range(n):
        scalars |= {f"losses/qf1_loss_agent{i}": qf_loss[i], f"losses/qf2_loss_agent{i}": qf_loss[n + i]}
        scalars[f"losses/td_error_agent{i}"] = td_abs[i].mean()
    if actor_loss is not None:
        scalars["losses/actor_loss"] = actor_loss.mean()
        scalars |= {f"losses/actor_loss_agent{i}": actor_loss[i] for i in range(n)}
    if aep:
        scalars |= {f"aep/noise_std_agent{i}": aep.sigma[i] for i in range(n)}
        if aep.count > aep.window:  # the threshold exists once the window is full
            scalars |= {f"aep/threshold_agent{i}": aep.threshold[i] for i in range(n)}
    scalars |= rb.scalars(weights)  # hsp/ (uniform replay: none)
    if ddu:
        scalars |= {"ddu/actor_interval": ddu.interval, "ddu/td_ewma": ddu.td_fast}
    for tag, value in scalars.items():
        writer.add_scalar(tag, float(value), step)


# ===== INFRASTRUCTURE =====
# Plumbing a reader may skip: flag checks, envs and their padded layout, evaluation and its files, checkpoints and
# resume, Ctrl-C. The three scripts carry the same copy of it (tests/test_shared_blocks.py keeps them equal).
EVAL_SEED_OFFSET = 100_000  # the evaluation env's seed is --seed + this: its own stream
EXIT_STOPPED = 75  # exit status of a run stopped early (Ctrl-C, SIGTERM) after writing its checkpoint
POSITIVE, NON_NEGATIVE = ((lambda v: v > 0, "must be positive"), (lambda v: v >= 0, "must be >= 0"))
COMMON_RULES = {  # flag -> (test, what it must be); each script's RULES adds its own flags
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


def say(text: str):
    """print, flushed, that outlives its reader (`python matd3.py | tee log`: Ctrl-C ends tee too)."""
    try:
        print(text, flush=True)
    except BrokenPipeError:  # from now on into /dev/null; the run goes on and stops cleanly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def parse_args(argv) -> "Args":
    """tyro's command line, after a one-line error for a numeric flag whose value is not a number."""
    kinds = {f"--{f.name.replace('_', '-')}": f.type for f in dataclasses.fields(Args) if f.type in (int, float)}
    for flag, value in [t.split("=", 1) for t in argv if "=" in t] + list(zip(argv, argv[1:])):
        try:
            kinds.get(flag, str)(value)
        except ValueError:
            fail(flag[2:], f"needs {'an integer, e.g. 100000' if kinds[flag] is int else 'a number'}, got {value!r}")
    args = tyro.cli(Args, args=argv)
    path, _, func = args.env_id.rpartition(":")  # a user's env file: absolute, so that --resume finds it from anywhere
    return dataclasses.replace(args, env_id=f"{os.path.abspath(path)}:{func}") if path.endswith(".py") else args


def check_args(args, rules: dict, relations: list, unused: dict) -> None:
    """Every float flag finite, every numeric flag within its rule, then each (bad, flag, why) of `relations`; a
    warning for each flag set away from its default that does nothing ({name prefix: why, or None})."""
    for name, value in vars(args).items():
        if isinstance(value, float) and not math.isfinite(value):
            fail(name, f"must be a finite number, got {value}")
        if name in rules and not rules[name][0](value):
            fail(name, f"{rules[name][1]}, got {value}")
    known = f"known ids: {', '.join(ENV_IDS)}, or your own env's FILE.py:FUNC or module:FUNC"
    plain = args.exp_name not in (".", "..") and not any(c in args.exp_name for c in "/\\" + os.sep)
    for bad, flag, why in relations + [
        (args.batch_size > args.buffer_size, "batch_size", f"({args.batch_size}) must not exceed --buffer-size"),
        (not plain, "exp_name", f"must be a plain name (no path separator, not '..'), got {args.exp_name!r}"),
        (":" not in args.env_id and args.env_id not in ENV_IDS, "env_id", f"'{args.env_id}' is unknown; {known}"),
        (args.track and not importlib.util.find_spec("wandb"), "track", "needs wandb: pip install wandb"),
        (args.eval_only and not args.load, "eval_only", "needs --load PATH"),
        (args.load and not os.path.isfile(args.load), "load", f"'{args.load}' is not a file"),
        (args.resume and not os.path.isfile(args.resume), "resume", f"'{args.resume}' is not a file"),
        (args.learning_starts >= args.buffer_size, "learning_starts", "must be below --buffer-size, or no update runs"),
    ]:
        if bad:
            fail(flag, why)
    for f in dataclasses.fields(args):
        why = next((why for prefix, why in unused.items() if why and f.name.startswith(prefix)), None)
        if why and getattr(args, f.name) != f.default:
            say(f"warning: --{f.name.replace('_', '-')} does nothing {why}")


# --- Envs and the padded layout of the batched networks (docs/reading.md section 1) ---
MAX_CYCLES = 25  # mpe2's episode length; the paper's two tasks are the default ones
MPE2_ENV_IDS = "simple_speaker_listener_v4 simple_spread_v3 simple_v3 simple_reference_v3 simple_adversary_v3"
EXTRA_ENVS = {  # env id -> (a module next to this script, its parallel_env's arguments); robots keep 200 steps
    "simple_spread_multigoal": ("simple_spread_multigoal", {"max_cycles": MAX_CYCLES}),
    "multi_robot_nav": ("multi_robot_nav", {"map_name": "empty"}),
    "multi_robot_nav_obstacles": ("multi_robot_nav", {"map_name": "obstacles"}),
}
ENV_IDS = (MPE2_ENV_IDS + " simple_crypto_v3 simple_push_v3 simple_tag_v3 simple_world_comm_v3").split() + [*EXTRA_ENVS]


def make_env(env_id: str, render_mode=None):
    """A PettingZoo parallel env with continuous actions (mpe2: the 25-step limit, docs/reading.md section 1)."""
    if ":" in env_id:
        return user_env(env_id, render_mode)
    name, kwargs = EXTRA_ENVS.get(env_id, (f"mpe2.{env_id}", {"max_cycles": MAX_CYCLES}))
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as missing:
        if missing.name != name:  # the module is there but lacks one of its own imports: say which
            raise
        if env_id in EXTRA_ENVS:
            sys.exit(f"error: --env-id {env_id} needs {name}.py next to this script")
        sys.exit(
            f"error: --env-id {env_id}: mpe2 {importlib.metadata.version('mpe2')} has no such task (mpe2 1.2 "
            "renamed simple_spread_v3 and simple_tag_v3 to _v4); install requirements.txt's mpe2<1.2"
        )
    return module.parallel_env(continuous_actions=True, render_mode=render_mode, **kwargs)


def user_env(env_id: str, render_mode=None):
    """FUNC(render_mode=...) of `FILE.py:FUNC` or `module:FUNC`: a ParallelEnv with 1-D Box spaces (README.md)."""
    where, _, func = env_id.rpartition(":")
    if where.endswith(".py") and os.path.isfile(where):  # a file: imported as a module from its folder
        sys.path.insert(0, os.path.dirname(where))
        where = os.path.basename(where)[: -len(".py")]
    try:
        module = importlib.import_module(where)
    except ModuleNotFoundError as missing:  # no such file or module, or a module that one of its imports lacks
        sys.exit(f"error: --env-id {env_id}: {'no such file' if where.endswith('.py') else missing}")
    if not callable(getattr(module, func, None)):
        sys.exit(f"error: --env-id {env_id}: {where} has no function {func}")
    env = getattr(module, func)(render_mode=render_mode)
    if not isinstance(env, ParallelEnv):
        sys.exit(f"error: --env-id {env_id}: {func}() returned a {type(env).__name__}, not a PettingZoo ParallelEnv")
    for agent, kind in [(a, k) for a in env.possible_agents for k in ("observation", "action")]:
        space = getattr(env, f"{kind}_space")(agent)
        if not (isinstance(space, Box) and len(space.shape) == 1 and (kind == "observation" or space.is_bounded())):
            sys.exit(f"error: --env-id {env_id}: {agent} has {kind}s {space}; needs Box {kind}s (1-D, actions bounded)")
    if render_mode and render_mode not in getattr(env, "metadata", {}).get("render_modes", []):
        fail("capture_video", f"needs an env that renders {render_mode} (its metadata's render_modes)")
    return env


class EnvSpec:
    """Agent names, per-agent dims and the padded layout that the batched networks use."""

    def __init__(self, env):
        self.agents = list(env.possible_agents)
        self.agent_set = set(self.agents)  # obs_array's check, without a new set per step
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
        if obs.keys() != self.agent_set:  # an agent left or joined before the episode's end
            sys.exit(f"error: the env's agents changed during an episode ({', '.join(obs)}); all must act to its end")
        out = np.zeros((self.n, self.obs_pad), dtype=np.float32)
        for i, a in enumerate(self.agents):
            out[i, : self.obs_dims[i]] = obs[a]
        return out

    def env_actions(self, actions: np.ndarray) -> dict:
        """[-1, 1] actions [n, act_pad] -> env actions `low + (a + 1) / 2 * (high - low)` (reading.md section 1)."""
        low, high, dims = self.act_low, self.act_high, self.act_dims
        return {a: low[i] + (actions[i, : dims[i]] + 1.0) * 0.5 * (high[i] - low[i]) for i, a in enumerate(self.agents)}


def setup(args, eval_env):
    """Torch's threads and device; Python's, numpy's and torch's RNG from --seed, the evaluation env from --seed +
    EVAL_SEED_OFFSET, its own stream (docs/reading.md section 5). The training env is seeded by its first reset."""
    torch.set_num_threads(args.threads)
    if args.cuda and not torch.cuda.is_available():
        say("notice: --cuda asked for but no GPU is available; running on the CPU")
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    eval_env.reset(seed=args.seed + EVAL_SEED_OFFSET)
    return torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")


def check_buffer_memory(capacity: int, device_bytes: int, host_bytes: int, device):
    """A one-line error naming --buffer-size when the replay buffer (bytes per slot) would not fit in memory."""
    try:  # the free memory: MemAvailable (Linux), or the GPU's; elsewhere not checked
        with open("/proc/meminfo") as f:
            free = {"cpu": next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))}
    except (OSError, StopIteration):
        free = {}
    on_gpu = torch.device(device).type == "cuda"
    free |= {"cuda": torch.cuda.mem_get_info(device)[0]} if on_gpu else {}
    for kind, nbytes in (("cuda", device_bytes * on_gpu), ("cpu", host_bytes + device_bytes * (not on_gpu))):
        if kind in free and capacity * nbytes > free[kind]:
            fail("buffer_size", f"{capacity} needs {capacity * nbytes / 2**30:.1f} GiB, {free[kind] / 2**30:.1f} free")


class NonFiniteLoss(Exception):
    """A NaN or inf loss, caught before its optimiser step: the networks stay finite."""


def check_finite(name: str, value: torch.Tensor):
    if not bool(torch.isfinite(value).all()):
        raise NonFiniteLoss(f"{name} {value.tolist()}")


def compiled(fn, device):
    """--compile: `fn` through torch.compile, one graph (on CUDA with CUDA graphs), drawing the random numbers that
    eager draws; where it cannot compile (no C++ compiler, an old torch, ...), one line and `fn` runs eagerly."""
    graph, cuda_graphs = None, device.type == "cuda"  # the graph: made at the first call, which compiles

    def copies(out):  # a CUDA graph's next replay reuses its outputs' memory: copies outlive it
        return (tuple(t.clone() for t in out) if isinstance(out, tuple) else out.clone()) if cuda_graphs else out

    def call(*args):
        nonlocal graph, cuda_graphs
        if graph is not None:
            return copies(graph(*args))
        start = time.time()
        try:  # a failure comes while compiling, before anything runs: nothing drawn, nothing changed
            import torch._inductor.config

            torch._inductor.config.fallback_random = True  # torch's own RNG: the run of the same seed, up to rounding
            graph = torch.compile(fn, fullgraph=True, mode="reduce-overhead" if cuda_graphs else None)
            out = copies(graph(*args))
        except Exception as e:
            say(f"warning: --compile: {fn.__name__} runs eagerly ({type(e).__name__}: {str(e).strip()[:200]})")
            graph, cuda_graphs = fn, False  # eager outputs need no copies
            return fn(*args)
        say(f"--compile: {fn.__name__} forward compiled in {time.time() - start:.1f}s (its backward: on first use)")
        return out

    return call


# --- Evaluation and its files (docs/reading.md sections 4-5) ---
def paper_return(env_id: str, team_return: float, n_agents: int, steps: int = MAX_CYCLES):
    """The paper's (old OpenAI MPE) return scale, docs/reading.md section 4; None where it is not defined."""
    if env_id == "simple_spread_v3":
        return 2.0 * team_return - n_agents * steps  # mpe2 reward = 0.5 global + 0.5 local; -1 self-collision
    return team_return if env_id == "simple_speaker_listener_v4" else None


def evaluate(actor, spec: EnvSpec, env, env_id: str, episodes: int, device, frames=None, record=0) -> dict:
    """Mean returns of `episodes` noiseless episodes: team, per agent and paper scale (docs/reading.md section 5),
    and the env's own `episode_metrics`; with a `frames` list, the first `record` episodes rendered into it."""
    team, per_agent, metrics = [], [], []
    for episode in range(episodes):
        (obs, _), ret, steps, film = (env.reset(), np.zeros(spec.n), 0, frames is not None and episode < record)
        while env.agents:
            frames.append(env.render()) if film else None
            with torch.no_grad():
                actions = actor(torch.from_numpy(spec.obs_array(obs)).to(device).unsqueeze(1)).squeeze(1)
            obs, rew, _, _, infos = env.step(spec.env_actions(actions.cpu().numpy()))
            ret, steps = ret + [rew[a] for a in spec.agents], steps + 1
        frames.append(env.render()) if film else None  # the state after the last step: the arrival, capture or crash
        team, per_agent = team + [ret.sum()], per_agent + [ret]
        metrics.append(infos.get(spec.agents[0], {}).get("episode_metrics", {}))  # e.g. success_rate
    result = {"team_return": float(np.mean(team))}
    if paper_return(env_id, team[0], spec.n, steps) is not None:
        result["paper_return"] = float(np.mean([paper_return(env_id, t, spec.n, steps) for t in team]))
    result |= {f"agent_{a}_return": float(np.mean([r[i] for r in per_agent])) for i, a in enumerate(spec.agents)}
    return result | {key: float(np.mean([m[key] for m in metrics])) for key in metrics[0]}


def write_gif(path: str, frames, metadata: dict):
    """One frame per env step, shown for the env's own step time (its metadata's render_fps; mpe2: 10)."""
    from PIL import Image  # pillow comes with tensorboard

    os.makedirs(os.path.dirname(path), exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=1000 / metadata.get("render_fps", 10))
    say(f"video written to {path}")


def log_eval(args, writer, run_dir, step, actor, spec, eval_env, device, clock):
    """An evaluation (the last one filmed with --capture-video) into TensorBoard, eval.csv and a progress line."""
    frames = [] if args.capture_video and step == args.total_timesteps else None
    result = evaluate(actor, spec, eval_env, args.env_id, args.eval_episodes, device, frames, 1)
    if frames:
        write_gif(f"{run_dir}/videos/step{step}.gif", frames, eval_env.metadata)
    header = "" if os.path.exists(f"{run_dir}/eval.csv") else ",".join(["global_step", *result]) + "\n"
    with open(f"{run_dir}/eval.csv", "a") as f:
        f.write(header + ",".join(map(str, [step, *result.values()])) + "\n")
    for key, value in result.items():
        writer.add_scalar(f"eval/{key}", value, step)
    sps = int(step / (time.time() - clock["start"]))
    writer.add_scalar("charts/SPS", sps, step)
    learn_step, learn_time = clock["learn_step"] or (step, 0)  # the ETA at the speed while learning
    eta = f"{(args.total_timesteps - step) * (time.time() - learn_time) / max(step - learn_step, 1) / 60:.1f}min"
    paper = f" paper_return={result['paper_return']:.2f}" if "paper_return" in result else ""
    say(f"step={step} team_return={result['team_return']:.2f}{paper} SPS={sps} ETA={eta if step > learn_step else '?'}")


def evaluate_saved(args, spec: EnvSpec, eval_env, device):
    """--eval-only: the actors of --load, --eval-episodes episodes, printed (and a GIF of all with --capture-video)."""
    actor, frames = (load_actor(args.load, spec, args.env_id, device), [] if args.capture_video else None)
    result = evaluate(actor, spec, eval_env, args.env_id, args.eval_episodes, device, frames, args.eval_episodes)
    say(f"{args.eval_episodes} episodes of {args.load}: " + ", ".join(f"{k}={v:.3f}" for k, v in result.items()))
    if frames:
        write_gif(f"{os.path.dirname(os.path.abspath(args.load))}/videos/eval.gif", frames, eval_env.metadata)


# --- The run's folder, saved models, checkpoints and resume ---
def open_run(args, ckpt):
    """The run's folder and TensorBoard: a new folder (never one that exists), or on --resume the checkpoint's, its
    eval.csv cut back to the checkpoint's step (damaged lines dropped) and TensorBoard purged from that step on."""
    run_dir = os.path.dirname(os.path.abspath(args.resume)) if ckpt else None
    if not ckpt:
        task = re.sub(r"(\.py)?:", "_", os.path.basename(args.env_id))  # a user's dir/FILE.py:FUNC: FILE_FUNC
        base = run_dir = f"runs/{task}__{args.exp_name}__{args.seed}__{int(time.time())}"
        for k in range(2, 10**6):
            try:
                os.makedirs(run_dir)
                break
            except FileExistsError:  # a run of the same name started in the same second
                run_dir = f"{base}_{k}"
            except OSError as e:
                sys.exit(f"error: cannot make the run folder {os.path.abspath(run_dir)}: {e.strerror}")
    if args.track:  # before the SummaryWriter, which W&B syncs from; the W&B run is named as the folder
        import wandb

        name, entity = os.path.basename(run_dir), args.wandb_entity or None
        wandb.init(project=args.wandb_project_name, entity=entity, name=name, config=vars(args), sync_tensorboard=True)
    writer = SummaryWriter(run_dir, purge_step=ckpt["global_step"] if ckpt else None)
    if not ckpt:
        writer.add_text(
            "hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
        )
        return run_dir, writer
    step, path = ckpt["global_step"], f"{run_dir}/eval.csv"
    with open(path, "a+", errors="replace") as f:
        f.seek(0)
        header, *lines = f.read().split("\n")
    if header and not header.startswith("global_step,"):
        fail("resume", f"{path} does not start with its header; move it away to resume without it")
    rows = [r.strip().split(",") for r in lines[:-1] if re.fullmatch(r"[0-9]+(,[-+0-9.einfa]*)+", r.strip())]
    rows = [r for r in rows if len(r) == header.count(",") + 1]  # whole lines of numbers, one per header field
    if len(rows) < sum(bool(line.strip()) for line in lines):
        say(f"notice: dropped {sum(bool(line.strip()) for line in lines) - len(rows)} damaged line(s) of {path}")
    with open(path + ".tmp", "w") as f:
        f.writelines(
            line + "\n" for line in [header.strip()] * bool(header) + [",".join(r) for r in rows if int(r[0]) <= step]
        )
    os.replace(path + ".tmp", path)
    for key, value in (kv for r in rows if int(r[0]) == step for kv in zip(header.split(",")[1:], r[1:]) if kv[1]):
        writer.add_scalar(f"eval/{key}", float(value), step)  # the checkpoint's own evaluation, purged with the rest
    return run_dir, writer


def model_record(actor, spec: EnvSpec, args) -> dict:
    """What evaluating the actors needs: their weights and the task they fit (checkpoints start with it too)."""
    record = {"script": os.path.basename(__file__), "env_id": args.env_id, "agents": spec.agents, "args": vars(args)}
    return record | {"obs_dims": spec.obs_dims, "act_dims": spec.act_dims, "actor": actor.state_dict()}


def read_saved(path: str, flag: str, spec=None, env_id=None) -> dict:
    """A model or checkpoint file of these scripts (with `spec`: of that task), or a one-line error."""
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
        assert isinstance(data, dict) and "actor" in data and "env_id" in data
    except Exception as e:
        sys.exit(f"error: --{flag} {path}: not a model or checkpoint file of these scripts ({type(e).__name__})")
    if spec and data["env_id"] != env_id:
        sys.exit(f"error: --{flag} {path} was written for --env-id {data['env_id']}, not {env_id}")
    shapes = [(d["agents"], d["obs_dims"], d["act_dims"]) for d in (data, vars(spec) if spec else data)]
    if shapes[0] != shapes[1]:
        sys.exit(f"error: --{flag} {path}: its agents and shapes {shapes[0]} do not match {env_id}'s {shapes[1]}")
    return data


def load_actor(path: str, spec: EnvSpec, env_id: str, device):
    """Actors of a `--save-model` file or a checkpoint, checked against the task."""
    actor = BatchedMLP(spec.n, spec.obs_dims, spec.act_dims, tanh_out=True).to(device)
    actor.load_state_dict(read_saved(path, "load", spec, env_id)["actor"])
    return actor


def resume_args(args):
    """--resume CKPT: (the flags its run was started with, the checkpoint), else (args, None). --threads, --cuda,
    --compile, the W&B flags and a larger --total-timesteps (no schedule reads it) may change; others are ignored."""
    if not args.resume:
        return args, None
    ckpt, script = read_saved(args.resume, "resume"), os.path.basename(__file__)
    if "learner" not in ckpt:
        fail("resume", f"{args.resume} is a saved model, not a checkpoint (use --load to evaluate it)")
    if ckpt["script"] != script:
        fail("resume", f"{args.resume} was written by {ckpt['script']}, not {script}")
    given = [t[2:].split("=")[0].replace("-", "_").removeprefix("no_") for t in sys.argv[1:] if t.startswith("--")]
    own = ["resume", "threads", "cuda", "compile", "track", "wandb_project_name", "wandb_entity"]
    own += ["total_timesteps"] * ("total_timesteps" in given)
    if "env_id" in given and args.env_id != ckpt["env_id"]:
        fail("resume", f"{args.resume} was written for --env-id {ckpt['env_id']}, not {args.env_id}")
    ignored = [
        f"--{k.replace('_', '-')}" for k in dict.fromkeys(given) if k not in own + ["env_id"] and k in vars(args)
    ]
    if ignored:
        say(f"notice: --resume takes the run's flags from its checkpoint; ignored: {' '.join(ignored)}")
    args = Args(**{**ckpt["args"], **{k: getattr(args, k) for k in own}})
    if args.total_timesteps < ckpt["global_step"]:
        fail("total_timesteps", f"{args.total_timesteps} is below the checkpoint's step {ckpt['global_step']}")
    return args, ckpt


RENDER_KEYS = ("screen", "game_font", "viewer", "renderOn")  # pygame objects: rebuilt, never saved


def env_state(env) -> bytes | None:
    """Everything an env holds between steps (mpe2: the world, the step count, its RNG, the agent list)."""
    try:
        return pickle.dumps(({k: v for k, v in env.unwrapped.__dict__.items() if k not in RENDER_KEYS}, env.agents))
    except Exception:  # a user's env that pickle cannot save (it holds a lock, a socket, ...): no state
        return None


def set_env_state(env, state: bytes):
    raw, env.agents = pickle.loads(state)
    env.unwrapped.__dict__.update(raw)


def run_state(args, spec, learner, rb, envs, mechanisms: dict) -> dict:
    """A checkpoint's state: networks and optimisers, the buffer (its data with --checkpoint-buffer), each env's,
    every RNG, the mechanisms'."""
    parts = {k: v.state_dict() for k, v in vars(learner).items() if isinstance(v, (nn.Module, torch.optim.Optimizer))}
    state = model_record(learner.actor, spec, args) | {
        "learner": parts,
        "buffer": rb.state_dict(args.checkpoint_buffer),
    }
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
    state |= {
        "envs": [env_state(e) for e in envs],
        "rng": (random.getstate(), np.random.get_state(), torch.get_rng_state(), cuda),
    }
    return state | {name: m.state_dict() if m else None for name, m in mechanisms.items()}


def restore(ckpt: dict, path: str, learner, rb, envs, mechanisms: dict):
    """Everything `run_state` saved, back in place."""
    try:
        for key, value in ckpt["learner"].items():
            getattr(learner, key).load_state_dict(value)
    except (RuntimeError, KeyError, ValueError, AttributeError) as e:
        fail("resume", f"{path}: its networks do not fit this task ({type(e).__name__})")
    rb.load_state_dict(ckpt["buffer"])
    rb.draws = ckpt["train_step"]  # one batch per training step
    for env, state in zip(envs, ckpt["envs"]):
        set_env_state(env, state) if state else None
    if None in ckpt["envs"]:  # the training env starts a new episode, seeded as at the run's start
        say("notice: the checkpoint holds no env state (the env cannot be pickled); the run goes on from a new episode")
        ckpt |= {"obs": learner.spec.obs_array(envs[0].reset(seed=ckpt["args"]["seed"])[0]), "ep_return": 0.0}
    python, numpy, torch_cpu, cuda = ckpt["rng"]
    random.setstate(python), np.random.set_state(numpy), torch.set_rng_state(torch_cpu)
    if cuda is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda)
    for name, mechanism in mechanisms.items():
        mechanism.load_state_dict(ckpt[name]) if mechanism else None
    empty = "" if "storage" in ckpt["buffer"] else " with an empty replay buffer (not an exact resume)"
    say(f"resuming {os.path.dirname(os.path.abspath(path))} at step {ckpt['global_step']}{empty}")


def save_checkpoint(path: str, state: dict):
    """Written to a temp file, then renamed: a failed or interrupted write leaves the previous checkpoint whole."""
    try:
        torch.save(state, path + ".tmp")
        os.replace(path + ".tmp", path)
    except (OSError, RuntimeError) as e:  # torch.save reports a full disk as RuntimeError
        kept = " (the previous checkpoint is kept)" if os.path.exists(path) else ""
        sys.exit(f"error: could not write the checkpoint {path}: {e} (disk full or folder not writable?){kept}")
    finally:
        if os.path.exists(path + ".tmp"):
            os.remove(path + ".tmp")


class StopFlag:
    """The first Ctrl-C or SIGTERM sets `requested`: the loop ends after this step, with a checkpoint; a second one
    aborts at once (KeyboardInterrupt, no checkpoint)."""

    def __init__(self):
        self.requested = False
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, self.handler)

    def handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        say("stopping after this step (Ctrl-C again to abort without a checkpoint)")


def end_run(error, args, stop, step, save, run_dir, writer, actor, spec, envs, clock):
    """After the loop, Ctrl-C and SIGTERM ignored: what ended it in one line (done, stopped, aborted, a non-finite
    loss with a checkpoint of the last finite state, a failed write); the model (--save-model); files closed."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)
    if isinstance(error, NonFiniteLoss):
        error = SystemExit(
            f"error: non-finite {error} at step {step}; training stopped. Checkpoint of the last "
            f"finite state: {save(step + 1)}"
        )
    elif isinstance(error, OSError):  # eval.csv, a GIF, ...: say what failed and where
        error = SystemExit(f"error: writing into {run_dir} failed at step {step}: {error}")
    elif isinstance(error, KeyboardInterrupt) or stop.requested and error is None:
        exact = (
            "with the replay buffer: --resume is exact"
            if args.checkpoint_buffer
            else ("without the replay buffer: --resume refills it, not exactly (--checkpoint-buffer saves it)")
        )
        stopped = f"stopped at step {step + 1}; checkpoint {run_dir}/checkpoint.pt {exact}"
        say(f"aborted at step {step}; logs flushed, no checkpoint" if error else stopped)
        error = SystemExit(EXIT_STOPPED)  # not finished: a sweep must not count it as done
    elif error is None:
        elapsed, (learn_step, learn_time) = (time.time() - clock["start"], clock["learn_step"] or (0, 0))
        learning = f"{(step + 1 - learn_step) / (time.time() - learn_time):.1f}" if learn_time else "n/a"
        sps = f"SPS={args.total_timesteps / elapsed:.1f}, SPS while learning={learning}"
        say(f"done: {args.total_timesteps} steps in {elapsed:.1f}s, {sps}")
    if args.save_model:
        torch.save(model_record(actor, spec, args), f"{run_dir}/{args.exp_name}.cleanrl_model")
        say(f"model saved to {run_dir}/{args.exp_name}.cleanrl_model")
    writer.close()
    if args.track:  # W&B's run ends with the writer's last events
        sys.modules["wandb"].finish()
    [env.close() for env in envs]
    if error is not None:
        raise error


# --- This script's flags: their rules and the relations between them ---
TD3_RULES = {"policy_noise": NON_NEGATIVE, "noise_clip": NON_NEGATIVE}
AEP_RULES = {
    "aep_window": (lambda v: 2 <= v <= 1_000_000, "must be in [2, 1000000]"),
    "aep_m": NON_NEGATIVE,
    "aep_eta_up": (lambda v: v >= 1, "must be >= 1"),
    "aep_eta_down": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
    "aep_sigma_max": POSITIVE,
    "aep_sigma_min": POSITIVE,
}
MECHANISM_RULES = {  # the HSP and DDU flags of docs/reading.md sections 8-9
    **dict.fromkeys(["hsp_clusters", "hsp_kmeans_iters", "hsp_fit_samples", "hsp_refit_every"], POSITIVE),
    "hsp_phi": (lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    "hsp_size_exponent": (lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    "hsp_min_cluster_frac": (lambda v: 0 <= v < 0.5, "must be in [0, 0.5)"),
    "ddu_alpha": (lambda v: 0 < v < 1, "must be in (0, 1)"),
    **{"ddu_period": POSITIVE, "ddu_band": NON_NEGATIVE, "ddu_low": NON_NEGATIVE},
}
RULES = {**COMMON_RULES, **TD3_RULES, **AEP_RULES, **MECHANISM_RULES}  # every numeric flag's allowed values


def prefixed_flags(args, prefix: str) -> dict:
    """The flags whose names start with `prefix`, without it: `--aep-window` -> window (a mechanism's arguments)."""
    return {name[len(prefix) :]: value for name, value in vars(args).items() if name.startswith(prefix)}


def validate(args) -> None:
    """Every check of the flags, in order; a one-line error naming the flag on the first bad one."""
    no_hsp = "changes HSP's sampling, so it does nothing with --no-hsp"
    relations = [
        (args.aep_sigma_min > args.aep_sigma_max, "aep_sigma_min", "must not exceed --aep-sigma-max"),
        (args.hsp_clusters > args.buffer_size, "hsp_clusters", f"({args.hsp_clusters}) must not exceed --buffer-size"),
        (not args.hsp and args.hsp_size_exponent != 0, "hsp_size_exponent", no_hsp),
        (not args.hsp and args.hsp_min_cluster_frac != 0, "hsp_min_cluster_frac", no_hsp),
    ]
    unused = {"aep_": "with --no-aep", "hsp_": "with --no-hsp", "ddu_": "with --no-ddu"}
    unused = {k: why for k, why in unused.items() if not getattr(args, k[:-1])}
    unused |= {"exploration_noise": "with AEP on (it sets the noise)" if args.aep else None}
    unused |= {"policy_frequency": "with DDU on (it sets the actor delay)" if args.ddu else None}
    check_args(args, RULES, relations, unused)


def default_exp_name(args) -> str:
    """matd3_ahd with all three mechanisms, else matd3_ plus the ones that are on (matd3_none: none); the HSP
    remedies add _beta<x> and _minfrac<x> (docs/reading.md section 10)."""
    on = [name for name in ("aep", "hsp", "ddu") if getattr(args, name)]
    name = "matd3_ahd" if len(on) == 3 else "matd3_" + ("_".join(on) or "none")
    if args.hsp and args.hsp_size_exponent:
        name += f"_beta{args.hsp_size_exponent:g}"
    if args.hsp and args.hsp_min_cluster_frac:
        name += f"_minfrac{args.hsp_min_cluster_frac:g}"
    return name


if __name__ == "__main__":
    main(parse_args(sys.argv[1:]))
