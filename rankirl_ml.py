"""rankirl, variant "ML loss": offline maximum-likelihood IRL in a conservative world-model MDP.

Implements the baseline of "Ranking Games Meet Generative World Models for Offline Inverse Reinforcement
Learning" (Phan & Nguyen): Offline ML-IRL (Zeng, Li, Garcia, Hong, NeurIPS 2023, arXiv 2302.07457), with
SAC (Haarnoja et al. 2018, arXiv 1801.01290) on MOPO-style penalized model rollouts (Yu et al. 2020,
arXiv 2005.13239). The reward r(s, a) and the policy play a bi-level game (eq. 2a/2b): the policy is soft-optimal
for r(s, a) - lambda * U(s, a) in the learned model, and the reward is moved by eq. 3, expert minus agent reward.

    python rankirl_ml.py --env hopper

The siblings rankirl_rank.py (ranking loss, eq. 5-6) and rankirl_ml_rank.py (ML + ranking) are line-aligned
copies of this file: `diff rankirl_ml.py rankirl_rank.py` shows only the reward loss and its flags.
Neither training nor the reward ever reads the dataset's rewards or the true environment; the real
gymnasium env is used for evaluation only.
"""

import copy
import csv
import json
import os
import random
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
import warnings
from dataclasses import asdict, dataclass
from typing import Literal, Optional

import gymnasium as gym
import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    # data
    env: Literal["hopper", "halfcheetah", "walker2d"] = "hopper"
    """the MuJoCo task"""
    dataset: Literal["random", "medium", "medium-replay", "medium-expert", "expert"] = "medium-replay"
    """the D4RL dataset D of transitions (s, a, s') that the world model was trained on"""
    data_dir: str = os.environ.get("D4RL_DATASET_DIR", os.path.expanduser("~/.d4rl/datasets"))
    """where D4RL files live (default $D4RL_DATASET_DIR, else ~/.d4rl/datasets); missing files are downloaded"""
    dataset_path: Optional[str] = None
    """read this D4RL-format hdf5 file or Minari main_data.hdf5 instead of the D4RL file in --data-dir"""
    expert_dataset_path: Optional[str] = None
    """expert demonstrations (default: D4RL's <env>-expert-v2 in --data-dir)"""
    num_expert_trajs: int = 10
    """number of expert trajectories, taken from the start of the expert file"""
    # world model
    world_model_path: Optional[str] = None
    """checkpoint of world_model.py (default {output_dir}/world_models/{env}-{dataset}.pt; trained if missing)"""
    world_model_max_epochs: Optional[int] = None
    """--max-epochs for world_model.py when the world model has to be trained first"""
    # conservative MDP (eq. 2b)
    penalty: Optional[Literal["max-std", "ensemble-std", "ensemble-var"]] = None
    """uncertainty U(s, a) (default per task, see TASK_DEFAULTS)"""
    penalty_coef: Optional[float] = None
    """lambda in r(s, a) - lambda * U(s, a) (default per task)"""
    # MOPO's and Offline ML-IRL's code take U over all members, next states from the elites only
    penalty_members: Literal["elites", "all"] = "all"
    """ensemble members U(s, a) is taken over: the elites, which also make the next states, or all of them"""
    rollout_length: Optional[int] = None
    """model rollout horizon h (default per task)"""
    rollout_batch_size: int = 50_000
    """start states drawn from the dataset for model rollouts, each iteration"""
    bf16_rollouts: bool = False
    """bf16 autocast of the world model's and actor's matmuls in rollouts: faster on AMX / AVX-512 BF16 CPUs and GPUs; penalty within 1% of fp32"""
    onednn: bool = False
    """fp32 GEMMs on oneDNN instead of MKL (CPU only): faster SAC and rollouts on AMD CPUs, where MKL runs at AVX2 speed, slower on Intel ones; same math up to rounding"""
    model_retain_iterations: int = 5
    """the model buffer keeps the rollouts of this many iterations"""
    real_ratio: float = 0.05
    """fraction of each SAC batch drawn from the dataset instead of model rollouts"""
    # the expert's states are where the policy must act well, and medium-replay data rarely reaches them
    expert_start_ratio: float = 0.0
    """fraction of rollout starts drawn from the expert demonstrations' first --reward-horizon states, not D; 0: D only, as in MOPO and ML-IRL"""
    # SAC
    iterations: int = 1000
    """iterations of Algorithm 1"""
    policy_steps: int = 1000
    """SAC updates per iteration"""
    batch_size: int = 256
    """SAC batch size"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """target network smoothing coefficient"""
    policy_lr: float = 3e-4
    """actor learning rate"""
    q_lr: float = 3e-4
    """critic learning rate"""
    alpha_lr: float = 3e-4
    """entropy temperature learning rate"""
    target_entropy_scale: float = 0.5
    """SAC's entropy target is -scale * |A| (Offline ML-IRL's code: 0.5; CleanRL's: 1)"""
    # reward learning
    reward_lr: float = 1e-4
    """reward net Adam learning rate"""
    reward_weight_decay: float = 1e-3
    """reward net Adam weight decay"""
    reward_horizon: int = 200
    """steps of each expert trajectory, and of each agent rollout from the same initial state, in a reward update"""
    leader: Literal["pal", "ral"] = "pal"
    """pal: the reward follows, refit on the newest rollouts; ral: the reward leads with small steps on all rollouts so far"""
    reward_every: int = 1
    """iterations between reward updates"""
    reward_steps: Optional[int] = None
    """gradient steps per reward update (default: pal: PAL_REWARD_STEPS, ML 10, Rank and ML + Rank 50, a cap with early stopping; ral: 5, fixed)"""
    reward_patience: int = 3
    """pal: stop a reward update after this many steps without a lower held-out loss; 0: no held-out fifth, every update takes --reward-steps steps on all time steps"""
    # the l2 term gives the linear loss a minimum, so the reward cannot drift to the clamp (eq. 3 alone drifted there; README)
    reward_l2: float = 0.1
    """c in the ML loss's l2 term c * (mean_A (r - m)^2 + mean_E (r - m)^2), m = 1/(2c), least at agent 0, expert 1/c; 0: eq. 3 alone"""
    # evaluation and logging
    eval_every: int = 5
    """iterations between evaluations in the real env"""
    eval_episodes: int = 10
    """deterministic episodes per evaluation"""
    eval_env_id: Optional[str] = None
    """gymnasium env for evaluation (default Hopper-v4 / HalfCheetah-v4 / Walker2d-v4)"""
    seed: int = 1
    """seed of random, numpy, torch and the evaluation episodes"""
    cuda: bool = True
    """use CUDA when available"""
    cuda_graph_updates: int = 0
    """on CUDA: run SAC as replays of a captured CUDA graph of this many updates (must divide --policy-steps): no launch costs; 0: eager"""
    output_dir: str = "runs"
    """runs are written to {output_dir}/{run_name}"""
    save_every: int = 25
    """iterations between checkpoints; one is also written at the end and on SIGINT / SIGTERM"""
    resume: Optional[str] = None
    """continue the run in this directory from its checkpoint (give the original run's flags too)"""


# (rollout length h, penalty coefficient lambda, penalty U) from Offline ML-IRL's per-task configs (README).
# Pairs they do not list borrow a neighbour: expert data is as narrow as medium-expert, random data as broad
# as medium-replay.
RAL_REWARD_STEPS = 5  # the leading reward's few, fixed steps per update (PAL's count is the loss's: PAL_REWARD_STEPS)
TASK_DEFAULTS = {
    ("hopper", "medium"): (43, 37.28, "ensemble-std"),
    ("hopper", "medium-replay"): (43, 5.90, "max-std"),
    ("hopper", "medium-expert"): (43, 5.90, "max-std"),
    ("halfcheetah", "medium"): (6, 5.92, "ensemble-var"),
    ("halfcheetah", "medium-replay"): (37, 0.96, "ensemble-var"),
    ("halfcheetah", "medium-expert"): (5, 4.56, "max-std"),
    ("walker2d", "medium"): (37, 0.99, "ensemble-std"),
    ("walker2d", "medium-replay"): (37, 0.99, "ensemble-std"),
    ("walker2d", "medium-expert"): (37, 0.99, "ensemble-std"),
}
TASK_DEFAULTS.update({(env, "expert"): TASK_DEFAULTS[(env, "medium-expert")] for env in ("hopper", "halfcheetah", "walker2d")})
TASK_DEFAULTS.update({(env, "random"): TASK_DEFAULTS[(env, "medium-replay")] for env in ("hopper", "halfcheetah", "walker2d")})


# ---- data: D4RL files (or Minari's layout), checked against the env; rewards never read ----
D4RL_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2/{file_name}"
ENV_IDS = {"hopper": "Hopper-v4", "halfcheetah": "HalfCheetah-v4", "walker2d": "Walker2d-v4"}
D4RL_REF_SCORES = {"hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0), "walker2d": (1.629008, 4592.3)}


def d4rl_file_name(env: str, dataset: str) -> str:
    return f"{env}_{dataset.replace('-', '_')}-v2.hdf5"


def download(url: str, path: str) -> None:
    """Download to a temporary name and rename when complete, so a broken download never looks finished."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    partial = path + ".part"
    try:
        with urllib.request.urlopen(url, timeout=60) as response, open(partial, "wb") as f:
            total, done = int(response.headers.get("Content-Length") or 0), 0
            while chunk := response.read(1 << 20):
                f.write(chunk)
                done += len(chunk)
                print(f"\rdownloading {url}: {done / 2**20:.0f} / {total / 2**20:.0f} MiB", end="", flush=True)
        print()
        if total and done != total:  # a connection closed early ends the read loop as if the file were complete
            raise OSError(f"got {done} of {total} bytes")
        os.replace(partial, path)
    except (OSError, urllib.error.URLError) as e:
        if os.path.exists(partial):
            os.remove(partial)
        raise SystemExit(f"error: download of {url} failed ({e}); fetch it by hand and save it as {path}")


def find_dataset(env: str, dataset: str, data_dir: str, dataset_path: Optional[str]) -> str:
    if dataset_path is not None:
        return dataset_path
    path = os.path.join(data_dir, d4rl_file_name(env, dataset))
    if not os.path.exists(path):
        download(D4RL_URL.format(file_name=d4rl_file_name(env, dataset)), path)
    return path


def load_dataset(path: str, env_id: str) -> dict:
    """Transitions (s, a, s') with terminals and timeouts, as float32 / bool numpy arrays of equal length."""
    if not os.path.isfile(path):
        raise SystemExit(f"error: {path}: no such file; pass --dataset-path or --data-dir")
    if not h5py.is_hdf5(path):
        raise SystemExit(f"error: {path}: not an hdf5 file; expected a D4RL or Minari dataset")
    with h5py.File(path, "r") as f:
        if "observations" in f:  # D4RL: one flat table
            missing = [k for k in ("observations", "actions", "terminals", "timeouts") if k not in f]
            if missing:
                raise SystemExit(f"error: {path}: D4RL file without {', '.join(missing)}")
            obs, actions = f["observations"][:], f["actions"][:]
            terminals, timeouts = f["terminals"][:].astype(bool), f["timeouts"][:].astype(bool)
            if "next_observations" in f:
                next_obs = f["next_observations"][:]
            else:  # the next row is s' only inside an episode: drop each episode's last step, whose s' is unknown
                episode_end = terminals | timeouts
                episode_end[-1] = True
                keep = ~episode_end
                obs, actions, next_obs = obs[keep], actions[keep], np.concatenate([obs[1:], obs[-1:]])[keep]
                terminals, timeouts = np.zeros(len(obs), bool), np.append(episode_end[1:], True)[keep]
        elif any(k.startswith("episode_") for k in f):  # Minari: one group per episode, T + 1 observations
            episodes = [f[k] for k in sorted(f, key=lambda k: int(k.split("_")[-1])) if k.startswith("episode_")]
            missing = [k for k in ("observations", "actions", "terminations", "truncations") if k not in episodes[0]]
            if missing:
                raise SystemExit(f"error: {path}: Minari episode without {', '.join(missing)}")
            obs = np.concatenate([e["observations"][:-1] for e in episodes])
            next_obs = np.concatenate([e["observations"][1:] for e in episodes])
            actions = np.concatenate([e["actions"][:] for e in episodes])
            terminals = np.concatenate([e["terminations"][:] for e in episodes]).astype(bool)
            timeouts = np.concatenate([e["truncations"][:] for e in episodes]).astype(bool)
            ends = np.cumsum([len(e["actions"]) for e in episodes]) - 1
            timeouts[ends] |= ~terminals[ends]  # an episode that ended without terminating was cut short
        else:
            raise SystemExit(f"error: {path}: neither D4RL (observations, ...) nor Minari (episode_*) layout")
    env = gym.make(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    if obs.ndim != 2 or obs.shape[1] != obs_dim or next_obs.shape != obs.shape:
        raise SystemExit(f"error: {path}: observations have shape {obs.shape}, {env_id} needs (N, {obs_dim}); check --env")
    if actions.ndim != 2 or actions.shape != (len(obs), act_dim):
        raise SystemExit(f"error: {path}: actions have shape {actions.shape}, {env_id} needs ({len(obs)}, {act_dim})")
    if len(terminals) != len(obs) or len(timeouts) != len(obs):
        raise SystemExit(f"error: {path}: terminals/timeouts do not have {len(obs)} rows like the observations")
    if not (np.isfinite(obs).all() and np.isfinite(next_obs).all() and np.isfinite(actions).all()):
        raise SystemExit(f"error: {path}: observations or actions contain NaN or inf")
    return dict(
        observations=obs.astype(np.float32),
        actions=actions.astype(np.float32),
        next_observations=next_obs.astype(np.float32),
        terminals=terminals,
        timeouts=timeouts,
    )


def load_expert_trajectories(path: str, env_id: str, num_trajs: int, horizon: int):
    """The first `num_trajs` trajectories (split at terminals and timeouts), cut or padded to `horizon` steps.
    Returns obs [N, H, obs_dim], actions [N, H, act_dim] and a mask [N, H] of the real steps."""
    data = load_dataset(path, env_id)
    ends = np.flatnonzero(data["terminals"] | data["timeouts"]) + 1
    if len(ends) == 0 or ends[-1] != len(data["observations"]):
        ends = np.append(ends, len(data["observations"]))
    if num_trajs > len(ends):
        raise SystemExit(f"error: {path}: --num-expert-trajs {num_trajs} asked for, "
                         f"but the file has only {len(ends)} trajectories")
    starts = np.concatenate([[0], ends[:-1]])
    obs = np.zeros((num_trajs, horizon, data["observations"].shape[1]), np.float32)
    actions = np.zeros((num_trajs, horizon, data["actions"].shape[1]), np.float32)
    mask = np.zeros((num_trajs, horizon), bool)
    for i, (start, end) in enumerate(zip(starts[:num_trajs], ends[:num_trajs])):
        length = min(end - start, horizon)
        obs[i, :length] = data["observations"][start : start + length]
        actions[i, :length] = data["actions"][start : start + length]
        mask[i, :length] = True
    return obs, actions, mask


# ---- fp32 GEMMs on oneDNN (--onednn) ----
# PyTorch runs fp32 matmuls on CPU through MKL, which on AMD CPUs runs at about the AVX2 rate even where they have
# AVX-512: half the FLOP rate of oneDNN, the library PyTorch already uses for bf16 (scripts/benchmark_speed.py
# measures both). On Intel CPUs MKL runs at full speed and the per-call cost of oneDNN makes it slower: there,
# leave it off. --onednn sends the fp32 layers' GEMMs, forward and backward, to oneDNN: the same fp32 sums in
# another order.
ONEDNN_GEMMS = False  # set from --onednn


def onednn_gemm(a: torch.Tensor, b: torch.Tensor, bias: Optional[torch.Tensor] = None) -> torch.Tensor:
    """a @ b.T (+ bias) in fp32 on oneDNN: a [M, K], b [N, K], strided views allowed"""
    return torch.ops.mkldnn._linear_pointwise(a, b, bias, "none", [], "")


class OneDNNLinear(torch.autograd.Function):
    """F.linear(x, weight, bias) with its backward's two GEMMs, skipping the gradients nobody needs, as autograd does"""

    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        return onednn_gemm(x, weight, bias)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        need_x, need_weight, need_bias = ctx.needs_input_grad
        return (onednn_gemm(grad, weight.t()) if need_x else None, onednn_gemm(grad.t(), x.t()) if need_weight else None,
                grad.sum(0) if need_bias else None)


def use_onednn(x: torch.Tensor) -> bool:
    # bf16 autocast already runs on oneDNN, and CUDA has its own GEMMs
    return ONEDNN_GEMMS and x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")


class Linear(nn.Linear):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return OneDNNLinear.apply(x, self.weight, self.bias) if use_onednn(x) else F.linear(x, self.weight, self.bias)


# ---- the world model: copied from world_model.py; next states come from the elites only ----
class EnsembleLinear(nn.Module):
    """E independent linear layers applied as one batched matmul: weight [E, in, out]."""

    def __init__(self, num_members: int, in_dim: int, out_dim: int):
        super().__init__()
        bound = 1 / np.sqrt(in_dim)  # nn.Linear's default init, per member
        self.weight = nn.Parameter(torch.empty(num_members, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num_members, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [E, B, in] -> [E, B, out]
        if use_onednn(x):  # one GEMM per member
            return torch.stack([OneDNNLinear.apply(x_i, w.t(), b[0]) for x_i, w, b in zip(x, self.weight, self.bias)])
        return torch.baddbmm(self.bias, x, self.weight)


class GaussianEnsemble(nn.Module):
    """mu_i(s, a), log sigma_i^2(s, a) of the state change, for i = 1..E."""

    def __init__(self, obs_dim: int, act_dim: int, num_members: int = 7, num_elites: int = 5, hidden_dim: int = 200,
                 num_layers: int = 4, input_clip: float = 10.0):
        super().__init__()
        self.input_clip = input_clip
        dims = [obs_dim + act_dim] + [hidden_dim] * num_layers + [2 * obs_dim]
        self.layers = nn.ModuleList(EnsembleLinear(num_members, i, o) for i, o in zip(dims[:-1], dims[1:]))
        # learned bounds on the log-variance, so that it extrapolates no further than the data allowed
        self.max_logvar = nn.Parameter(torch.full((obs_dim,), 0.5))
        self.min_logvar = nn.Parameter(torch.full((obs_dim,), -10.0))
        self.register_buffer("input_mean", torch.zeros(obs_dim + act_dim))
        self.register_buffer("input_std", torch.ones(obs_dim + act_dim))
        self.register_buffer("elites", torch.arange(num_elites))

    def forward(self, obs: torch.Tensor, act: torch.Tensor):
        """obs [B, obs_dim] (same input to every member) or [E, B, obs_dim] -> mean, logvar [E, B, obs_dim]"""
        x = ((torch.cat([obs, act], -1) - self.input_mean) / self.input_std).clamp(-self.input_clip, self.input_clip)
        if x.dim() == 2:
            x = x.expand(self.layers[0].weight.shape[0], *x.shape)
        for layer in self.layers[:-1]:
            x = F.silu(layer(x))
        mean, logvar = self.layers[-1](x).chunk(2, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)  # soft clamp from above
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)  # and from below
        return mean, logvar


def load_world_model(path: str, env: str, obs_dim: int, act_dim: int, device, dataset_path: str,
                     penalty_members: str = "elites") -> GaussianEnsemble:
    if not os.path.isfile(path):
        raise SystemExit(f"error: {path}: no world model there; train one with world_model.py")
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=True)
        config = checkpoint["config"]
    except Exception as e:
        raise SystemExit(f"error: {path}: not a rankirl world model ({type(e).__name__}); "
                         "train one with world_model.py")  # torch's text spans lines
    if checkpoint["env"] != env or (config["obs_dim"], config["act_dim"]) != (obs_dim, act_dim):
        raise SystemExit(
            f"error: {path}: world model for {checkpoint['env']} (obs {config['obs_dim']}, act {config['act_dim']}), "
            f"not {env} (obs {obs_dim}, act {act_dim}); pass the right --world-model-path"
        )
    if checkpoint.get("dataset_path", os.path.abspath(dataset_path)) != os.path.abspath(dataset_path):
        print(f"warning: {path} was trained on {checkpoint['dataset_path']}, "
              f"not on this run's {os.path.abspath(dataset_path)}")
    model = GaussianEnsemble(**config).to(device)
    model.load_state_dict(checkpoint["state_dict"])
    if penalty_members == "elites":  # the other members would never be used: drop them
        for layer in model.layers:
            layer.weight = nn.Parameter(layer.weight[model.elites])
            layer.bias = nn.Parameter(layer.bias[model.elites])
        model.elites = torch.arange(len(model.elites), device=device)
    return model.eval().requires_grad_(False)


# termination functions of the real envs (gymnasium v4 `is_healthy`), on next states [B, obs_dim] -> [B] bool
def hopper_done(obs: torch.Tensor) -> torch.Tensor:
    height, angle = obs[:, 0], obs[:, 1]
    healthy = (obs[:, 1:].abs() < 100).all(-1) & (height > 0.7) & (angle.abs() < 0.2)
    return ~(healthy & torch.isfinite(obs).all(-1))


def walker2d_done(obs: torch.Tensor) -> torch.Tensor:
    height, angle = obs[:, 0], obs[:, 1]
    healthy = (height > 0.8) & (height < 2.0) & (angle > -1.0) & (angle < 1.0)
    return ~(healthy & torch.isfinite(obs).all(-1))


def halfcheetah_done(obs: torch.Tensor) -> torch.Tensor:
    return ~torch.isfinite(obs).all(-1)  # never terminates; only a diverged model state ends a branch


TERMINATION_FNS = {"hopper": hopper_done, "walker2d": walker2d_done, "halfcheetah": halfcheetah_done}


# ---- the conservative MDP (eq. 2b): model steps with uncertainty U(s, a), and rollouts ----
@torch.no_grad()
def model_step(model: GaussianEnsemble, obs: torch.Tensor, act: torch.Tensor, penalty: str, bf16: bool = False):
    """s' ~ a random elite per sample (as MBPO and MOPO); U(s, a) from all members the model holds (all, unless
    --penalty-members elites). [B, obs_dim] -> next_obs [B, obs_dim], U [B]"""
    # on CPU the forward in chunks of 2048 rows keeps the [E, rows, 200] activations in cache: 1.7x faster at 50,000
    # rows on this CPU, same numbers (a GPU takes the batch whole, in fewer launches); the noise below is still drawn
    # for the whole batch at once. bf16 runs the forward's matmuls in bfloat16 (the rest stays fp32), the statistics
    # that follow in fp32
    rows = 2048 if obs.device.type == "cpu" else len(obs)
    with torch.autocast(obs.device.type, torch.bfloat16, enabled=bf16):
        chunks = [model(o, a) for o, a in zip(obs.split(rows), act.split(rows))]
    mean, logvar = (torch.cat(x, dim=1).float() for x in zip(*chunks))
    std = torch.exp(0.5 * logvar)  # mean, std: [E, B, obs_dim]
    samples = obs + mean + std * torch.randn_like(mean)
    member = model.elites[torch.randint(len(model.elites), (len(obs),), device=obs.device)]
    next_obs = samples[member, torch.arange(len(obs), device=obs.device)]
    # U >= 0 enters SAC's reward as r - lambda * U (sac_batch); the paper writes U = -max_i ||Sigma_i||_F, added in
    # eq. 2b. max-std is MOPO's code: the l2 norm of sigma (for a diagonal Sigma, ||Sigma||_F would be ||sigma^2||_2)
    if penalty == "max-std":  # MOPO: max_i ||sigma_i(s, a)||_2
        uncertainty = std.norm(dim=-1).amax(0)
    else:  # per state dim, the ensemble's total variance (aleatoric + across members, unbiased as Offline ML-IRL's)
        variance = (std**2).mean(0) + samples.var(0)  # [B, obs_dim]
        uncertainty = variance.mean(-1) if penalty == "ensemble-var" else variance.sqrt().mean(-1)
    return next_obs, uncertainty


@torch.no_grad()
def rollout(actor, model: GaussianEnsemble, start_obs: torch.Tensor, horizon: int, done_fn, penalty: str,
            bf16: bool = False) -> dict:
    """Roll the stochastic policy `horizon` steps in the model from each start state. Returns [N, H, ...] tensors
    and `mask` [N, H], true up to and including the step whose next state ends the branch."""
    obs = start_obs
    alive = torch.ones(len(obs), dtype=torch.bool, device=obs.device)
    steps = []
    for _ in range(horizon):
        with torch.autocast(obs.device.type, torch.bfloat16, enabled=bf16):  # the actor's matmuls too: 3x faster
            act, _ = actor.sample(obs)
        next_obs, uncertainty = model_step(model, obs, act, penalty, bf16)
        done = done_fn(next_obs)
        steps.append(dict(observations=obs, actions=act, next_observations=next_obs, dones=done, penalties=uncertainty,
                          mask=alive))
        alive = alive & ~done
        obs = torch.where(alive[:, None], next_obs, obs)  # frozen after termination, so it cannot diverge
    return {k: torch.stack([step[k] for step in steps], dim=1) for k in steps[0]}


class ModelBuffer:
    """Ring buffer of model transitions, sized for `model_retain_iterations` iterations of full-length rollouts (where
    branches terminate early, it holds rows of more, older iterations: as MBPO's and MOPO's buffers)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device):
        self.data = dict(
            observations=torch.zeros(capacity, obs_dim, device=device),
            actions=torch.zeros(capacity, act_dim, device=device),
            next_observations=torch.zeros(capacity, obs_dim, device=device),
            dones=torch.zeros(capacity, device=device),
            penalties=torch.zeros(capacity, device=device),  # U(s, a); sac_batch applies lambda
        )
        self.capacity, self.position, self.size = capacity, 0, 0

    def add(self, transitions: dict) -> None:
        n = len(transitions["observations"])
        index = (self.position + torch.arange(n, device=self.data["dones"].device)) % self.capacity
        for k, v in self.data.items():
            v[index] = transitions[k].to(v.dtype)
        self.position, self.size = (self.position + n) % self.capacity, min(self.size + n, self.capacity)

    def sample(self, batch_size: int) -> dict:
        index = torch.randint(self.size, (batch_size,), device=self.data["dones"].device)
        return {k: v[index] for k, v in self.data.items()}


# ---- SAC (the lower level, eq. 2b) ----
class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int = 256):
        super().__init__()
        self.trunk = nn.Sequential(
            Linear(obs_dim, hidden_dim), nn.ReLU(), Linear(hidden_dim, hidden_dim), nn.ReLU(),
            Linear(hidden_dim, hidden_dim), nn.ReLU(),
        )
        self.mean = Linear(hidden_dim, act_dim)
        self.log_std = Linear(hidden_dim, act_dim)

    def forward(self, obs: torch.Tensor):
        h = self.trunk(obs)  # (in bf16 under --bf16-rollouts' autocast; the heads' outputs are fp32 either way)
        return self.mean(h).float(), self.log_std(h).float().clamp(-20, 2)

    def sample(self, obs: torch.Tensor):
        """a = tanh(u), u ~ N(mean, std): action [B, A] and log pi(a|s) [B]"""
        mean, log_std = self(obs)
        u = mean + log_std.exp() * torch.randn_like(mean)
        log_prob = (-0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
        log_prob = log_prob - (2 * (np.log(2) - u - F.softplus(-2 * u))).sum(-1)  # tanh change of variables
        return torch.tanh(u), log_prob

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0])  # deterministic, for evaluation


class TwinQ(nn.Module):
    """Both soft Q-functions in one batched module: Q_1, Q_2 (s, a) -> [2, B]."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int = 256):
        super().__init__()
        dims = [obs_dim + act_dim, hidden_dim, hidden_dim, hidden_dim, 1]
        self.layers = nn.ModuleList(EnsembleLinear(2, i, o) for i, o in zip(dims[:-1], dims[1:]))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], -1).expand(2, len(obs), -1)
        for layer in self.layers[:-1]:
            x = F.relu(layer(x))
        return self.layers[-1](x).squeeze(-1)


def sac_batch(dataset: dict, buffer: ModelBuffer, reward_net, batch_size: int, num_real: int, penalty_coef: float) -> dict:
    """`num_real` dataset transitions and the rest from the model buffer, labelled r(s, a) - lambda * U(s, a) by the
    current reward net. The dataset's transitions are real: no penalty, and their stored rewards are never read."""
    device = buffer.data["dones"].device
    real = torch.randint(len(dataset["observations"]), (num_real,), device=device)
    fake = buffer.sample(batch_size - num_real)
    batch = {k: torch.cat([dataset[k][real], fake[k]]) for k in ("observations", "actions", "next_observations")}
    batch["dones"] = torch.cat([dataset["terminals"][real].float(), fake["dones"]])
    with torch.no_grad():
        penalties = torch.cat([torch.zeros(num_real, device=device), fake["penalties"]])
        batch["rewards"] = reward_net(torch.cat([batch["observations"], batch["actions"]], -1)) - penalty_coef * penalties
    return batch


def sac_update(batch: dict, actor, qf, qf_target, log_alpha, actor_optimizer, q_optimizer, alpha_optimizer, args,
               target_entropy):
    """One SAC step on a batch whose `rewards` are already labelled. Returns losses as tensors (no host sync)."""
    alpha = log_alpha.exp().detach()
    with torch.no_grad():
        next_act, next_log_prob = actor.sample(batch["next_observations"])
        next_q = qf_target(batch["next_observations"], next_act).min(0).values - alpha * next_log_prob
        # a terminal transition's target ends at its reward: `where`, not (1 - done) * next_q, since 0 * NaN is NaN and
        # a diverged model's step ends in a non-finite (or vast) next state
        target_q = batch["rewards"] + args.gamma * torch.where(batch["dones"].bool(), 0.0, next_q)
    q = qf(batch["observations"], batch["actions"])  # [2, B]
    qf_loss = ((q - target_q) ** 2).mean(1).sum()
    q_optimizer.zero_grad()
    qf_loss.backward()
    q_optimizer.step()

    act, log_prob = actor.sample(batch["observations"])
    qf.requires_grad_(False)  # the actor's loss needs no critic gradients: skip computing them
    actor_loss = (alpha * log_prob - qf(batch["observations"], act).min(0).values).mean()
    actor_optimizer.zero_grad()
    actor_loss.backward()
    actor_optimizer.step()
    qf.requires_grad_(True)

    alpha_loss = -(log_alpha.exp() * (log_prob.detach() + target_entropy)).mean()
    alpha_optimizer.zero_grad()
    alpha_loss.backward()
    alpha_optimizer.step()

    with torch.no_grad():  # one call for all tensors: one kernel on CUDA, the same lerp_ per tensor on CPU
        torch._foreach_lerp_(list(qf_target.parameters()), list(qf.parameters()), args.tau)
    return dict(qf_loss=qf_loss.detach(), actor_loss=actor_loss.detach(), alpha_loss=alpha_loss.detach(),
                alpha=alpha, qf_values=q.detach().mean(), entropy=-log_prob.detach().mean())


def capture_cuda_graph(fn):
    """A CUDA graph of fn's kernels, to replay without their launch costs. fn first runs once for real, on a side
    stream (the warm-up capturing needs: lazy initializations must not happen inside a capture); the capture, on the
    same stream, then records without computing. fn returns a dict of tensors.
    -> (graph, fn's outputs, which each replay rewrites)"""
    side_stream = torch.cuda.Stream()
    side_stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side_stream), warnings.catch_warnings():
        warnings.filterwarnings("ignore", "This instance was constructed with capturable=True")  # (uncaptured by design)
        warm_up = fn()
    torch.cuda.current_stream().wait_stream(side_stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph, stream=side_stream):
        outputs = fn()
    for k, v in outputs.items():  # the capture computed nothing: until the first replay, they hold the warm-up's
        v.copy_(warm_up[k])
    return graph, outputs


# ---- the reward (the upper level) ----
class RewardNet(nn.Module):
    """r(s, a): Linear 256 -> BatchNorm -> ReLU -> Linear 256 -> ReLU -> Linear 1, clamped to [-10, 10] (section 4)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            Linear(obs_dim + act_dim, hidden_dim), nn.BatchNorm1d(hidden_dim), nn.ReLU(),
            Linear(hidden_dim, hidden_dim), nn.ReLU(), Linear(hidden_dim, 1),
        )

    def forward(self, sa: torch.Tensor) -> torch.Tensor:  # [B, obs_dim + act_dim] -> [B]
        return self.net(sa).squeeze(-1).clamp(-10, 10)


# ---- reward loss: maximum likelihood (eq. 3) ----
# The ML loss is linear in r and has no minimum, so a PAL update takes a few fixed steps rather than fitting to
# convergence: 50 steps an iteration pushed agent and expert rewards to the +-10 clamp within 10 iterations on
# HalfCheetah, after which the policy saw a flat -9 almost everywhere (README, learning check)
PAL_REWARD_STEPS = 10


def reward_loss(reward_net: RewardNet, agent_sa, agent_mask, expert_sa, expert_mask, args) -> tuple:
    """Descending mean_A r - mean_E r steps along g = h(tau_E) - h(tau_A) of eq. 3 (undiscounted, as the
    reference code does). One forward pass for both, so that batch norm sees agent and expert together.
    sa [N, H, d], mask [N, H] -> (loss, mean agent reward, mean expert reward)"""
    agent, expert = agent_sa[agent_mask], expert_sa[expert_mask]
    r_agent, r_expert = reward_net(torch.cat([agent, expert])).split([len(agent), len(expert)])
    # centred at m = 1/(2c), not 0, so that the agent's optimum is 0, not -1/(2c): with negative rewards where the
    # agent goes, ending the episode (value 0) beats living, and on Hopper the policy learned to fall (README)
    centre = 0.5 / args.reward_l2 if args.reward_l2 > 0 else 0.0
    l2 = args.reward_l2 * ((r_agent - centre).pow(2).mean() + (r_expert - centre).pow(2).mean())
    return r_agent.mean() - r_expert.mean() + l2, r_agent.mean(), r_expert.mean()


# ---- end of the reward loss ----


def update_reward(reward_net, reward_optimizer, agent_sa, agent_mask, expert_sa, expert_mask, steps: int,
                  patience: Optional[int], args) -> dict:
    """`steps` gradient steps on the reward loss. With a `patience` (PAL), a random fifth of the time steps is
    held out and the update stops once its loss, measured as the policy will see the reward (eval mode), has
    not fallen for `patience` steps."""
    holdout = torch.zeros_like(agent_mask)  # [N, H]; nothing held out: fit on all steps, take all `steps`
    if patience:  # PAL: hold out a random fifth of the time steps
        holdout = torch.rand(agent_mask.shape, device=agent_mask.device) < 0.2
        if not (agent_mask & expert_mask & holdout).any():  # too short to hold a pair out; an empty loss is NaN
            holdout, patience = torch.zeros_like(agent_mask), None
    best, since_best = float("inf"), 0
    for step in range(1, steps + 1):
        reward_net.train()
        loss, agent_mean, expert_mean = reward_loss(reward_net, agent_sa, agent_mask & ~holdout, expert_sa,
                                                    expert_mask & ~holdout, args)
        reward_optimizer.zero_grad()
        loss.backward()
        reward_optimizer.step()
        if patience:
            reward_net.eval()
            with torch.no_grad():
                held_out_loss = reward_loss(reward_net, agent_sa, agent_mask & holdout, expert_sa,
                                            expert_mask & holdout, args)[0].item()
            best, since_best = (held_out_loss, 0) if held_out_loss < best else (best, since_best + 1)
            if since_best >= patience:
                break
    reward_net.eval()
    return dict(reward_loss=loss.detach(), agent_mean=agent_mean.detach(), expert_mean=expert_mean.detach(), steps=step)


# ---- evaluation in the real env (never used for training) ----
def evaluate(actor: Actor, env_id: str, episodes: int, seed: int) -> tuple:
    """Returns and lengths of `episodes` deterministic episodes (tanh of the mean action), episode i reset with
    seed + i. -> (returns, lengths), arrays of [episodes]"""
    # on a CPU copy: one observation per env step is too little work to pay a GPU's round trip each step, and a
    # policy trained on a GPU then scores exactly as its checkpoint does on a CPU
    actor = copy.deepcopy(actor).cpu()
    env = gym.make(env_id)
    returns, lengths = np.zeros(episodes), np.zeros(episodes, dtype=np.int64)
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done = False
        while not done:
            with torch.no_grad():
                action = actor.act(torch.as_tensor(obs, dtype=torch.float32)[None])[0]
            obs, reward, terminated, truncated, _ = env.step(action.numpy())
            returns[i] += reward
            lengths[i] += 1
            done = terminated or truncated
    env.close()
    return returns, lengths


def normalized_score(env: str, returns):
    """D4RL's normalized score: 0 = random policy, 100 = D4RL's expert."""
    low, high = D4RL_REF_SCORES[env]
    return 100 * (np.asarray(returns) - low) / (high - low)


def write_csv(path: str, rows: list) -> None:
    """Rewrite the whole file under a temporary name, then rename: a crash never leaves a torn file."""
    with open(path + ".tmp", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[-1]), restval="")  # rows from an older checkpoint may lack a column
        writer.writeheader()
        writer.writerows(rows)
    os.replace(path + ".tmp", path)


# what a resumed run must share with the original: its data, seed and game, its world model, and the shapes of the
# model buffer and RAL's rollout history that the checkpoint restores (--iterations may grow, to extend a run)
RUN_IDENTITY = ("env", "dataset", "dataset_path", "expert_dataset_path", "num_expert_trajs", "seed", "leader",
                "world_model_path", "rollout_batch_size", "rollout_length", "model_retain_iterations", "reward_horizon")


def save_checkpoint(path: str, state: dict) -> None:
    torch.save(state, path + ".tmp")  # a crash while writing leaves the previous checkpoint intact
    os.replace(path + ".tmp", path)


def load_checkpoint(path: str, args: Args) -> dict:
    """The checkpoint of the run being resumed, after checking it is the same run: the variant and RUN_IDENTITY."""
    if not os.path.isfile(path):
        raise SystemExit(f"error: --resume: no checkpoint at {path}")
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)  # our own file: it holds RNG states
    if checkpoint["variant"] != os.path.basename(__file__):
        raise SystemExit(f"error: {path} is a run of {checkpoint['variant']}, not {os.path.basename(__file__)}; "
                         "resume it with that script")
    for key in RUN_IDENTITY:
        if checkpoint["args"][key] != getattr(args, key):
            raise SystemExit(f"error: {path} was run with --{key.replace('_', '-')} {checkpoint['args'][key]}, "
                             f"not {getattr(args, key)}; resume with the original run's flags")
    return checkpoint


if __name__ == "__main__":
    args = tyro.cli(Args)
    default_h, default_coef, default_penalty = TASK_DEFAULTS[(args.env, args.dataset)]
    args.rollout_length = default_h if args.rollout_length is None else args.rollout_length
    args.penalty_coef = default_coef if args.penalty_coef is None else args.penalty_coef
    args.penalty = args.penalty or default_penalty
    args.reward_steps = ((PAL_REWARD_STEPS if args.leader == "pal" else RAL_REWARD_STEPS) if args.reward_steps is None
                         else args.reward_steps)
    args.eval_env_id = args.eval_env_id or ENV_IDS[args.env]
    for flag in ("num_expert_trajs", "rollout_batch_size", "rollout_length", "model_retain_iterations", "iterations",
                 "policy_steps", "batch_size", "reward_horizon", "reward_every", "reward_steps", "eval_every",
                 "eval_episodes", "save_every"):
        if getattr(args, flag) < 1:
            raise SystemExit(f"error: --{flag.replace('_', '-')} {getattr(args, flag)}: must be at least 1")
    if args.reward_l2 < 0:
        raise SystemExit(f"error: --reward-l2 {args.reward_l2}: must be at least 0 (0: eq. 3 alone)")
    if args.reward_patience < 0:
        raise SystemExit(f"error: --reward-patience {args.reward_patience}: must be at least 0 (0: no early stopping)")
    for flag in ("real_ratio", "expert_start_ratio"):
        if not 0 <= getattr(args, flag) < 1:
            raise SystemExit(f"error: --{flag.replace('_', '-')} {getattr(args, flag)}: must be in [0, 1)")
    run_name = f"{args.env}-{args.dataset}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = args.resume or os.path.join(args.output_dir, run_name)
    checkpoint_path = os.path.join(run_dir, "checkpoint.pt")
    checkpoint = load_checkpoint(checkpoint_path, args) if args.resume else None
    writer = SummaryWriter(run_dir)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()))
    with open(os.path.join(run_dir, "args.json.tmp"), "w") as f:
        json.dump(asdict(args), f, indent=2)
    os.replace(os.path.join(run_dir, "args.json.tmp"), os.path.join(run_dir, "args.json"))

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    ONEDNN_GEMMS = args.onednn and device.type == "cpu"
    if args.cuda_graph_updates < 0 or (args.cuda_graph_updates > 0 and device.type != "cuda"):
        raise SystemExit(f"error: --cuda-graph-updates {args.cuda_graph_updates}: needs a CUDA device and a count >= 1 "
                         "(0 runs SAC eagerly)")
    if args.cuda_graph_updates and args.policy_steps % args.cuda_graph_updates:
        raise SystemExit(f"error: --cuda-graph-updates {args.cuda_graph_updates} must divide "
                         f"--policy-steps {args.policy_steps}")
    if ONEDNN_GEMMS and not (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")):
        raise SystemExit("error: --onednn: this PyTorch build has no oneDNN linear op; run without --onednn")

    # data D (s, a, s') and expert demonstrations tau_E; no rewards
    env_id = ENV_IDS[args.env]
    dataset_path = find_dataset(args.env, args.dataset, args.data_dir, args.dataset_path)
    dataset = {k: torch.as_tensor(v, device=device) for k, v in load_dataset(dataset_path, env_id).items()}
    obs_dim, act_dim = dataset["observations"].shape[1], dataset["actions"].shape[1]
    expert_path = find_dataset(args.env, "expert", args.data_dir, args.expert_dataset_path)
    expert_obs, expert_act, expert_mask = (torch.as_tensor(x, device=device) for x in load_expert_trajectories(
        expert_path, env_id, args.num_expert_trajs, args.reward_horizon))
    expert_sa = torch.cat([expert_obs, expert_act], -1)  # [N, H, obs_dim + act_dim]
    print(f"data {dataset_path}: {len(dataset['observations'])} transitions; expert {expert_path}: "
          f"{args.num_expert_trajs} trajectories, {expert_mask.sum().item()} steps used")

    # Alg. 1 line 2: the world model, trained first if there is none yet
    world_model_path = args.world_model_path or os.path.join(args.output_dir, "world_models", f"{args.env}-{args.dataset}.pt")
    if not os.path.exists(world_model_path):
        print(f"no world model at {world_model_path}: training one with world_model.py first")
        command = [sys.executable, os.path.join(os.path.dirname(os.path.abspath(__file__)), "world_model.py"),
                   "--env", args.env, "--dataset", args.dataset, "--data-dir", args.data_dir, "--seed", str(args.seed),
                   "--save-path", world_model_path, "--output-dir", args.output_dir, "--cuda" if args.cuda else "--no-cuda"]
        command += ["--dataset-path", dataset_path] if args.dataset_path else []
        command += ["--max-epochs", str(args.world_model_max_epochs)] if args.world_model_max_epochs else []
        if subprocess.run(command).returncode != 0:
            raise SystemExit(f"error: world_model.py failed, so there is no world model at {world_model_path}")
    model = load_world_model(world_model_path, args.env, obs_dim, act_dim, device, dataset_path, args.penalty_members)
    done_fn = TERMINATION_FNS[args.env]

    # Alg. 1 line 1: policy, critics and reward net
    actor = Actor(obs_dim, act_dim).to(device)
    qf = TwinQ(obs_dim, act_dim).to(device)
    qf_target = TwinQ(obs_dim, act_dim).to(device)
    qf_target.load_state_dict(qf.state_dict())
    log_alpha = torch.zeros(1, device=device, requires_grad=True)
    target_entropy = -args.target_entropy_scale * act_dim
    # fused Adam: the same update in one kernel per optimizer (about 10% faster SAC steps on this CPU); capturable
    # keeps its step counts on the GPU, as a CUDA graph needs
    graphs = args.cuda_graph_updates > 0
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.policy_lr, fused=True, capturable=graphs)
    q_optimizer = torch.optim.Adam(qf.parameters(), lr=args.q_lr, fused=True, capturable=graphs)
    alpha_optimizer = torch.optim.Adam([log_alpha], lr=args.alpha_lr, fused=True, capturable=graphs)
    reward_net = RewardNet(obs_dim, act_dim).to(device).eval()
    reward_optimizer = torch.optim.Adam(reward_net.parameters(), lr=args.reward_lr,
                                        weight_decay=args.reward_weight_decay, fused=True)
    buffer = ModelBuffer(args.model_retain_iterations * args.rollout_batch_size * args.rollout_length,
                         obs_dim, act_dim, device)
    num_real = int(args.batch_size * args.real_ratio)
    expert_states, num_expert_starts = expert_obs[expert_mask], int(args.rollout_batch_size * args.expert_start_ratio)
    agent_history = []  # RAL's reward learns from every agent rollout so far
    progress, start_time, sac_updates, first_iteration, last_saved = [], time.time(), 0, 1, None
    networks = dict(actor=actor, qf=qf, qf_target=qf_target, reward_net=reward_net)
    optimizers = dict(actor_optimizer=actor_optimizer, q_optimizer=q_optimizer, alpha_optimizer=alpha_optimizer,
                      reward_optimizer=reward_optimizer)
    if checkpoint is not None:  # everything the next iteration depends on, RNG states included, so it runs as unbroken
        for name, module in {**networks, **optimizers}.items():
            module.load_state_dict(checkpoint[name])
        with torch.no_grad():
            log_alpha.copy_(checkpoint["log_alpha"])
        for k, v in checkpoint["model_buffer"].items():
            buffer.data[k][: len(v)] = v.to(device)
        buffer.position, buffer.size = checkpoint["model_buffer_position"], len(checkpoint["model_buffer"]["dones"])
        agent_history = [(sa.to(device), mask.to(device)) for sa, mask in checkpoint["agent_history"]]
        reward_info = {k: v.to(device) if torch.is_tensor(v) else v for k, v in checkpoint["reward_info"].items()}
        progress, sac_updates, first_iteration = checkpoint["progress"], checkpoint["sac_updates"], checkpoint["iteration"] + 1
        start_time, last_saved = time.time() - checkpoint["wall_time_s"], checkpoint["iteration"]
        torch.set_rng_state(checkpoint["rng"]["torch"])
        np.random.set_state(checkpoint["rng"]["numpy"])
        random.setstate(checkpoint["rng"]["random"])
        if device.type == "cuda":
            torch.cuda.set_rng_state(checkpoint["rng"]["cuda"])
        print(f"resumed {run_dir} after iteration {checkpoint['iteration']}")

    stop_requests = []

    def request_stop(signum, frame):
        """Finish the iteration, checkpoint, exit; a second signal kills at once."""
        stop_requests.append(signal.Signals(signum).name)
        signal.signal(signum, signal.SIG_DFL)
        print(f"{stop_requests[-1]}: stopping after this iteration (send it again to kill at once)", flush=True)

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)

    def policy_updates(num_updates: int) -> dict:
        """num_updates SAC updates, each on a fresh batch; returns the last one's losses"""
        for _ in range(num_updates):
            batch = sac_batch(dataset, buffer, reward_net, args.batch_size, num_real, args.penalty_coef)
            info = sac_update(batch, actor, qf, qf_target, log_alpha, actor_optimizer, q_optimizer, alpha_optimizer,
                              args, target_entropy)
        return info

    sac_graph, graph_buffer_size = None, None
    print(f"{run_name}: h {args.rollout_length}, {args.penalty} penalty x {args.penalty_coef}, leader {args.leader}, "
          f"{args.reward_steps} reward steps every {args.reward_every} iterations; logs in {run_dir}")

    for iteration in range(first_iteration, args.iterations + 1):
        iteration_start = time.time()
        # Alg. 1 lines 5-6, 10: agent trajectories tau_A of the current policy from the expert initial states, and
        # the reward step on the rankings; done first so the reward answers the newest policy (PAL's follower)
        if (iteration - 1) % args.reward_every == 0:
            agent = rollout(actor, model, expert_obs[:, 0], args.reward_horizon, done_fn, args.penalty, args.bf16_rollouts)
            agent_sa, agent_mask = torch.cat([agent["observations"], agent["actions"]], -1), agent["mask"]  # [N, H, d], [N, H]
            if args.leader == "pal":  # follower: refit on the newest rollouts until the held-out loss stops falling
                reward_info = update_reward(reward_net, reward_optimizer, agent_sa, agent_mask, expert_sa, expert_mask,
                                            args.reward_steps, args.reward_patience, args)
            else:  # leader: a few small steps on rollouts drawn from all policies so far, each paired with its expert
                agent_history.append((agent_sa, agent_mask))
                history_sa, history_mask = (torch.cat(x) for x in zip(*agent_history))  # [updates so far * N, H, ...]
                agent_rows = torch.randint(len(history_sa), (len(expert_sa),), device=device)
                expert_rows = agent_rows % len(expert_sa)  # history row j: update j // N's rollout from expert j % N's start
                reward_info = update_reward(reward_net, reward_optimizer, history_sa[agent_rows], history_mask[agent_rows],
                                            expert_sa[expert_rows], expert_mask[expert_rows], args.reward_steps, None, args)
        reward_time = time.time() - iteration_start

        # model rollouts, the data of Alg. 1 lines 8-9 (MOPO): branch from dataset states (and expert states, if asked),
        # keeping each branch up to and including the step that ends it
        phase_start = time.time()
        start_rows = torch.randint(len(dataset["observations"]), (args.rollout_batch_size - num_expert_starts,), device=device)
        starts = dataset["observations"][start_rows]
        if num_expert_starts:
            starts = torch.cat([starts, expert_states[torch.randint(len(expert_states), (num_expert_starts,), device=device)]])
        branch = rollout(actor, model, starts, args.rollout_length, done_fn, args.penalty, args.bf16_rollouts)
        buffer.add({k: v[branch["mask"]] for k, v in branch.items() if k != "mask"})  # [N, h, ...] -> [steps kept, ...]
        rollout_time = time.time() - phase_start

        # Alg. 1 lines 8-9: SAC on r(s, a) - lambda * U(s, a), rewards labelled with the current reward net
        phase_start = time.time()
        if graphs:  # the same updates as replays of a graph of K; a graph has the buffer's size baked into its sampling,
            # so while the buffer fills each new size gets a new capture, whose warm-up runs the first K updates
            replays = args.policy_steps // args.cuda_graph_updates
            if buffer.size != graph_buffer_size:
                sac_graph = None  # frees the old graph's memory first
                sac_graph, sac_info = capture_cuda_graph(lambda: policy_updates(args.cuda_graph_updates))
                graph_buffer_size, replays = buffer.size, replays - 1
            for _ in range(replays):
                sac_graph.replay()
        else:
            sac_info = policy_updates(args.policy_steps)
        if device.type == "cuda":
            torch.cuda.synchronize()  # so that the phase's time is the GPU's, not its launches'
        sac_updates += args.policy_steps
        sac_time = time.time() - phase_start

        # logging: the logged tensors come to the host here, together (the rollouts' boolean masks and PAL's held-out
        # losses are an iteration's only other syncs)
        logged = {f"losses/{k}": v for k, v in sac_info.items()}
        logged.update({"losses/reward_loss": reward_info["reward_loss"], "reward/agent_mean": reward_info["agent_mean"],
                       "reward/expert_mean": reward_info["expert_mean"], "reward/steps": reward_info["steps"],
                       "model/penalty_mean": branch["penalties"][branch["mask"]].mean(),
                       "model/rollout_steps_mean": branch["mask"].float().sum(1).mean()})
        logged = {k: float(v) for k, v in logged.items()}
        # a diverged loss or network stops the run before anything is saved, so the last checkpoint stays good
        broken = [k for k, v in logged.items() if not np.isfinite(v)]
        broken += [f"{name} parameters" for name, net in networks.items()
                   if not torch.isfinite(torch.cat([p.flatten() for p in net.parameters()])).all()]
        if broken:
            raise SystemExit(f"error: non-finite {', '.join(broken)} at iteration {iteration}; stopped. Last good checkpoint: "
                             + (f"{checkpoint_path} (iteration {last_saved})" if last_saved else "none yet"))
        logged.update({"charts/SPS": args.policy_steps / sac_time, "time/reward_s": reward_time,
                       "time/rollout_s": rollout_time, "time/sac_s": sac_time})

        if iteration % args.eval_every == 0 or iteration == args.iterations:
            phase_start = time.time()
            returns, lengths = evaluate(actor, args.eval_env_id, args.eval_episodes, args.seed)
            scores = normalized_score(args.env, returns)
            # short episodes in an env that terminates show a policy that falls, whatever its return
            logged.update({"eval/return": returns.mean(), "eval/normalized_score": scores.mean(),
                           "eval/episode_length": lengths.mean(), "time/eval_s": time.time() - phase_start})
            progress.append(dict(iteration=iteration, sac_updates=sac_updates, wall_time_s=round(time.time() - start_time, 2),
                                 eval_return=returns.mean(), eval_return_std=returns.std(), normalized_score=scores.mean(),
                                 normalized_score_std=scores.std(), episode_length=lengths.mean()))
            write_csv(os.path.join(run_dir, "progress.csv"), progress)
        for k, v in logged.items():
            writer.add_scalar(k, v, iteration)

        seconds_per_iteration = (time.time() - start_time) / iteration
        print(f"iter {iteration}/{args.iterations} | qf {logged['losses/qf_loss']:.3f} "
              f"actor {logged['losses/actor_loss']:.2f} alpha {logged['losses/alpha']:.3f} | reward expert "
              f"{logged['reward/expert_mean']:.2f} agent {logged['reward/agent_mean']:.2f} "
              f"({reward_info['steps']} steps) | penalty {logged['model/penalty_mean']:.3f}"
              + (f" | eval {logged['eval/return']:.0f} score {logged['eval/normalized_score']:.1f} "
                 f"length {logged['eval/episode_length']:.0f}"
                 if "eval/return" in logged else "")
              + f" | {seconds_per_iteration:.1f} s/iter, "
                f"{seconds_per_iteration * (args.iterations - iteration) / 60:.1f} min left",
              flush=True)

        if stop_requests or iteration % args.save_every == 0 or iteration == args.iterations:
            save_checkpoint(checkpoint_path, dict(
                **{name: module.state_dict() for name, module in {**networks, **optimizers}.items()},
                log_alpha=log_alpha.detach(), iteration=iteration, sac_updates=sac_updates, progress=progress,
                wall_time_s=time.time() - start_time, reward_info=reward_info, agent_history=agent_history,
                model_buffer={k: v[: buffer.size] for k, v in buffer.data.items()}, model_buffer_position=buffer.position,
                rng=dict(torch=torch.get_rng_state(), numpy=np.random.get_state(), random=random.getstate(),
                         cuda=torch.cuda.get_rng_state() if device.type == "cuda" else None),
                args=asdict(args), variant=os.path.basename(__file__)))
            last_saved = iteration
        if stop_requests:
            command = " ".join([os.path.basename(__file__)]
                               + [a for a in sys.argv[1:] if a != "--resume" and a != args.resume])
            print(f"stopped by {stop_requests[0]} after iteration {iteration}; "
                  f"resume with: python {command} --resume {run_dir}")
            writer.close()
            sys.exit(0)

    writer.close()
    last = progress[-1]
    print(f"final normalized score {last['normalized_score']:.1f} +- {last['normalized_score_std']:.1f} "
          f"(return {last['eval_return']:.1f} +- {last['eval_return_std']:.1f}, {args.eval_episodes} episodes of "
          f"{last['episode_length']:.0f} steps on average); run in {run_dir}")
