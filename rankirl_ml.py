"""rankirl, variant "ML loss": offline maximum-likelihood IRL in a conservative world-model MDP.

The baseline of "Ranking Games Meet Generative World Models for Offline Inverse Reinforcement Learning" (Phan &
Nguyen): Offline ML-IRL (Zeng et al., NeurIPS 2023, arXiv 2302.07457), a bi-level game (eq. 2a/2b): SAC (arXiv
1801.01290) is soft-optimal for r(s, a) - lambda * U(s, a) on MOPO's penalized model rollouts (arXiv 2005.13239),
and eq. 3 moves the reward by expert minus agent reward.

    python rankirl_ml.py --env hopper

rankirl_rank.py (ranking loss, eq. 5-6) and rankirl_ml_rank.py (ML + ranking) are line-aligned copies of this file
(`diff rankirl_ml.py rankirl_rank.py`: the reward loss and its flags). No dataset rewards are read; the real env only
evaluates.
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
import urllib.request
import warnings
from dataclasses import asdict, dataclass
from typing import Annotated, Literal, Optional

import gymnasium as gym
import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

PER_TASK = tyro.conf.arg(help_behavior_hint="(default: per task, above)")  # resolve() fills in the None


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    # data
    env: Literal["hopper", "halfcheetah", "walker2d"] = "hopper"
    """the MuJoCo task"""
    dataset: Literal["random", "medium", "medium-replay", "medium-expert", "expert"] = "medium-replay"
    """the D4RL dataset D of transitions (s, a, s') the world model was trained on"""
    data_dir: str = os.environ.get("D4RL_DATASET_DIR", os.path.expanduser("~/.d4rl/datasets"))
    """where D4RL files live; missing ones are downloaded"""
    dataset_path: Optional[str] = None
    """this D4RL-format hdf5 instead (scripts/to_d4rl.py converts Minari files)"""
    expert_dataset_path: Optional[str] = None
    """expert demonstrations (None: D4RL's <env>-expert-v2)"""
    num_expert_trajs: int = 10
    """expert trajectories, the file's first"""
    # world model
    world_model_path: Optional[str] = None
    """world_model.py's checkpoint, trained if missing (None: {output_dir}/world_models/{env}-{dataset}.pt)"""
    world_model_max_epochs: Optional[int] = None
    """world_model.py's --max-epochs, if it trains the world model"""
    # conservative MDP (eq. 2b)
    penalty: Annotated[Optional[Literal["max-std", "ensemble-std", "ensemble-var"]], PER_TASK] = None
    """uncertainty U(s, a)"""
    penalty_coef: Annotated[Optional[float], PER_TASK] = None
    """lambda in r(s, a) - lambda * U(s, a)"""
    penalty_members: Literal["elites", "all"] = "all"
    """members U(s, a) is taken over: the elites (which make s') or all (MOPO's, ML-IRL's code)"""
    rollout_length: Annotated[Optional[int], PER_TASK] = None
    """model rollout horizon h"""
    rollout_batch_size: int = 50_000
    """start states of model rollouts per iteration"""
    bf16_rollouts: bool = False
    """rollouts' matmuls in bf16; the penalty within 1% of fp32"""
    model_retain_iterations: int = 5
    """iterations of rollouts the model buffer keeps"""
    real_ratio: float = 0.05
    """fraction of each SAC batch from D instead of model rollouts"""
    expert_start_ratio: float = 0.0
    """fraction of rollout starts from the expert's states, rare in D; 0: D only (MOPO)"""
    # SAC
    iterations: int = 1000
    """iterations of Alg. 1"""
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
    """SAC's entropy target -scale * |A| (ML-IRL's code: 0.5; CleanRL's: 1)"""
    # reward learning
    reward_lr: float = 1e-4
    """reward net Adam learning rate"""
    reward_weight_decay: float = 1e-3
    """reward net Adam weight decay"""
    reward_horizon: int = 200
    """steps of each expert trajectory and agent rollout in a reward update"""
    reward_every: int = 1
    """iterations between reward updates"""
    # 10: more steps moved the reward too far (ML: to the clamp; ranking: dips)
    reward_steps: int = 10
    """gradient steps per reward update at most: the cap of its early-stopped refit on the newest rollouts"""
    reward_patience: int = 3
    """stop after this many steps without a lower held-out loss; 0: no holdout, all steps"""
    # the l2 term gives the linear loss a minimum, so the reward cannot drift to the clamp (eq. 3 alone did)
    reward_l2: float = 0.1
    """c of the l2 term c (mean_A (r - m)^2 + mean_E (r - m)^2), m = 1/(2c): least at agent 0, expert 1/c; 0: eq. 3"""
    # evaluation and logging
    eval_every: int = 5
    """iterations between evaluations in the real env"""
    eval_episodes: int = 10
    """deterministic episodes per evaluation"""
    eval_env_id: Annotated[Optional[str], PER_TASK] = None
    """gymnasium env for evaluation"""
    seed: int = 1
    """seed of everything, evaluation included"""
    cuda: bool = True
    """use CUDA when available"""
    cuda_graph_updates: int = 0
    """on CUDA: SAC as replays of a graph of K updates, K dividing --policy-steps, up to half; 10-50 pays; 0: eager"""
    output_dir: str = "runs"
    """runs are written to {output_dir}/{run_name}"""
    save_every: int = 25
    """iterations between checkpoints (also at the end and on SIGINT / SIGTERM)"""
    resume: Optional[str] = None
    """continue the run in this directory (with the original run's flags)"""


# (h, lambda, U): Offline ML-IRL's configs; expert data borrows medium-expert's, random medium-replay's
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
TASK_DEFAULTS |= {(env, "expert"): TASK_DEFAULTS[(env, "medium-expert")] for env, _ in list(TASK_DEFAULTS)}
TASK_DEFAULTS |= {(env, "random"): TASK_DEFAULTS[(env, "medium-replay")] for env, _ in list(TASK_DEFAULTS)}


def resolve(args: Args) -> Args:
    """Per-task defaults filled in and every flag checked, before the run."""
    rollout_length, penalty_coef, penalty = TASK_DEFAULTS[(args.env, args.dataset)]
    args.rollout_length = rollout_length if args.rollout_length is None else args.rollout_length
    args.penalty_coef = penalty_coef if args.penalty_coef is None else args.penalty_coef
    args.penalty = args.penalty or penalty
    args.eval_env_id = args.eval_env_id or ENV_IDS[args.env]
    flag = {k: f"--{k.replace('_', '-')} {v}" for k, v in asdict(args).items()}
    counts = ("num_expert_trajs", "rollout_batch_size", "rollout_length", "model_retain_iterations", "iterations",
              "policy_steps", "batch_size", "reward_horizon", "reward_every", "reward_steps", "eval_every",
              "eval_episodes", "save_every")
    errors = [f"{flag[k]}: must be at least 1" for k in counts if getattr(args, k) < 1]
    errors += [f"{flag[k]}: must be in [0, 1)" for k in ("real_ratio", "expert_start_ratio")
               if not 0 <= getattr(args, k) < 1]
    graphs, cuda = args.cuda_graph_updates, args.cuda and torch.cuda.is_available()
    errors += [error for failed, error in [
        (args.reward_patience < 0, f"{flag['reward_patience']}: must be at least 0 (0: no early stopping)"),
        (graphs < 0 or (graphs > 0 and not cuda),
         f"{flag['cuda_graph_updates']}: needs a CUDA device and a count >= 1 (0: eager)"),
        (graphs > 0 and args.policy_steps % graphs, f"{flag['cuda_graph_updates']} must divide {flag['policy_steps']}"),
        (graphs > args.policy_steps // 2, f"{flag['cuda_graph_updates']}: at most half of {flag['policy_steps']}: "
                                          "an iteration that captures (while the buffer fills) must replay"),
        (args.reward_l2 < 0, f"{flag['reward_l2']}: must be at least 0 (0: eq. 3 alone)"),
    ] if failed]
    if errors:
        raise SystemExit(f"error: {errors[0]}")
    return args


# ---- data: D4RL files, checked against the env ----
D4RL_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2/{file_name}"
ENV_IDS = {"hopper": "Hopper-v4", "halfcheetah": "HalfCheetah-v4", "walker2d": "Walker2d-v4"}
D4RL_REF_SCORES = {"hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0),
                   "walker2d": (1.629008, 4592.3)}


def download(url: str, path: str) -> None:
    """Download under a temporary name, renamed when complete: a broken download never looks finished."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    partial = path + ".part"
    try:
        with urllib.request.urlopen(url, timeout=60) as response, open(partial, "wb") as f:
            total = int(response.headers.get("Content-Length") or 0)
            while chunk := response.read(1 << 20):
                f.write(chunk)
                print(f"\rdownloading {url}: {f.tell() / 2**20:.0f} / {total / 2**20:.0f} MiB", end="", flush=True)
            print()
            if total and f.tell() != total:  # a connection closed early ends the loop too
                raise OSError(f"got {f.tell()} of {total} bytes")
        os.replace(partial, path)
    except OSError as e:  # urllib's errors are OSErrors
        if os.path.exists(partial):
            os.remove(partial)
        raise SystemExit(f"error: download of {url} failed ({e}); fetch it by hand and save it as {path}")


def find_dataset(env: str, dataset: str, data_dir: str, dataset_path: Optional[str]) -> str:
    """`dataset_path` if given, else D4RL's file in `data_dir`, downloaded if missing."""
    file_name = f"{env}_{dataset.replace('-', '_')}-v2.hdf5"
    path = os.path.join(data_dir, file_name) if dataset_path is None else dataset_path
    if dataset_path is None and not os.path.exists(path):
        download(D4RL_URL.format(file_name=file_name), path)
    return path


def load_dataset(path: str, env_id: str) -> dict:
    """Transitions (s, a, s'), terminals and timeouts, as float32 / bool numpy arrays."""
    if not os.path.isfile(path):
        raise SystemExit(f"error: {path}: no such file; pass --dataset-path or --data-dir")
    if not h5py.is_hdf5(path):
        raise SystemExit(f"error: {path}: not an hdf5 file; expected a D4RL dataset")
    with h5py.File(path, "r") as f:
        missing = [k for k in ("observations", "actions", "next_observations", "terminals", "timeouts") if k not in f]
        if missing:
            raise SystemExit(f"error: {path}: no {', '.join(missing)}; convert a Minari file or an older D4RL layout "
                             "with scripts/to_d4rl.py")
        obs, actions, next_obs = f["observations"][:], f["actions"][:], f["next_observations"][:]
        terminals, timeouts = f["terminals"][:].astype(bool), f["timeouts"][:].astype(bool)
    env = gym.make(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    if obs.ndim != 2 or obs.shape[1] != obs_dim or next_obs.shape != obs.shape:
        raise SystemExit(f"error: {path}: observations have shape {obs.shape}, {env_id} needs (N, {obs_dim}); "
                         "check --env")
    if actions.ndim != 2 or actions.shape != (len(obs), act_dim):
        raise SystemExit(f"error: {path}: actions have shape {actions.shape}, {env_id} needs ({len(obs)}, {act_dim})")
    if len(terminals) != len(obs) or len(timeouts) != len(obs):
        raise SystemExit(f"error: {path}: terminals/timeouts do not have {len(obs)} rows like the observations")
    if not (np.isfinite(obs).all() and np.isfinite(next_obs).all() and np.isfinite(actions).all()):
        raise SystemExit(f"error: {path}: observations or actions contain NaN or inf")
    return dict(observations=obs.astype(np.float32), actions=actions.astype(np.float32),
                next_observations=next_obs.astype(np.float32), terminals=terminals, timeouts=timeouts)


def load_expert_trajectories(path: str, env_id: str, num_trajs: int, horizon: int):
    """The first `num_trajs` trajectories, cut or padded to `horizon`: obs, actions [N, H, d], mask [N, H]."""
    data = load_dataset(path, env_id)
    ends = np.flatnonzero(data["terminals"] | data["timeouts"]) + 1
    if len(ends) == 0 or ends[-1] != len(data["observations"]):
        ends = np.append(ends, len(data["observations"]))
    if num_trajs > len(ends):
        raise SystemExit(f"error: {path}: --num-expert-trajs {num_trajs} asked for, but the file has only {len(ends)} "
                         "trajectories")
    obs = np.zeros((num_trajs, horizon, data["observations"].shape[1]), np.float32)
    actions = np.zeros((num_trajs, horizon, data["actions"].shape[1]), np.float32)
    mask = np.zeros((num_trajs, horizon), bool)
    for i, (start, end) in enumerate(zip(np.concatenate([[0], ends[:-1]]), ends[:num_trajs])):
        length = min(end - start, horizon)
        obs[i, :length] = data["observations"][start : start + length]
        actions[i, :length] = data["actions"][start : start + length]
        mask[i, :length] = True
    return obs, actions, mask


# ---- the world model: copied from world_model.py; next states come from the elites only ----
class EnsembleLinear(nn.Module):
    """E independent linear layers applied as one batched matmul: weight [E, in, out]."""

    def __init__(self, num_members: int, in_dim: int, out_dim: int):
        super().__init__()
        bound = 1 / np.sqrt(in_dim)  # nn.Linear's default init, per member
        self.weight = nn.Parameter(torch.empty(num_members, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num_members, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [E, B, in] -> [E, B, out]
        return torch.baddbmm(self.bias, x, self.weight)


class GaussianEnsemble(nn.Module):
    """mu_i(s, a), log sigma_i^2(s, a) of the state change, for i = 1..E."""

    def __init__(self, obs_dim: int, act_dim: int, num_members: int = 7, num_elites: int = 5, hidden_dim: int = 200,
                 num_layers: int = 4, input_clip: float = 10.0):
        super().__init__()
        self.input_clip = input_clip
        dims = [obs_dim + act_dim] + [hidden_dim] * num_layers + [2 * obs_dim]
        self.layers = nn.ModuleList(EnsembleLinear(num_members, i, o) for i, o in zip(dims[:-1], dims[1:]))
        # learned log-variance bounds: no wider than the data allowed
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
    except Exception as e:  # torch's own message spans lines
        raise SystemExit(f"error: {path}: not a rankirl world model ({type(e).__name__}); "
                         "train one with world_model.py")
    if checkpoint["env"] != env or (config["obs_dim"], config["act_dim"]) != (obs_dim, act_dim):
        raise SystemExit(f"error: {path}: world model for {checkpoint['env']} (obs {config['obs_dim']}, act "
                         f"{config['act_dim']}), not {env} (obs {obs_dim}, act {act_dim}); pass the right "
                         "--world-model-path")
    if os.path.basename(checkpoint.get("dataset_path", dataset_path)) != os.path.basename(dataset_path):
        print(f"warning: {path} was trained on {checkpoint['dataset_path']}, "
              f"not on this run's {os.path.abspath(dataset_path)}")
    model = GaussianEnsemble(**config).to(device)
    model.load_state_dict(checkpoint["state_dict"])
    if penalty_members == "elites":  # the other members would never be used: drop them
        for layer in model.layers:
            layer.weight, layer.bias = nn.Parameter(layer.weight[model.elites]), nn.Parameter(layer.bias[model.elites])
        model.elites = torch.arange(len(model.elites), device=device)
    return model.eval().requires_grad_(False)


# the real envs' terminations (gymnasium v4 `is_healthy`), on next states
def hopper_done(obs: torch.Tensor) -> torch.Tensor:
    height, angle = obs[:, 0], obs[:, 1]
    healthy = (obs[:, 1:].abs() < 100).all(-1) & (height > 0.7) & (angle.abs() < 0.2)
    return ~(healthy & torch.isfinite(obs).all(-1))


def walker2d_done(obs: torch.Tensor) -> torch.Tensor:
    height, angle = obs[:, 0], obs[:, 1]
    healthy = (height > 0.8) & (height < 2.0) & (angle > -1.0) & (angle < 1.0)
    return ~(healthy & torch.isfinite(obs).all(-1))


def halfcheetah_done(obs: torch.Tensor) -> torch.Tensor:
    return ~torch.isfinite(obs).all(-1)  # only a diverged model state ends a branch


TERMINATION_FNS = {"hopper": hopper_done, "walker2d": walker2d_done, "halfcheetah": halfcheetah_done}


# ---- the conservative MDP (eq. 2b): model steps with uncertainty U(s, a) ----
@torch.no_grad()
def model_step(model: GaussianEnsemble, obs: torch.Tensor, act: torch.Tensor, penalty: str, bf16: bool = False):
    """s' from a random elite per sample (MBPO, MOPO), U(s, a) over all members held. -> s' [B, d], U [B]"""
    rows = 2048 if obs.device.type == "cpu" else len(obs)  # chunks in cache
    with torch.autocast(obs.device.type, torch.bfloat16, enabled=bf16):  # matmuls only; statistics in fp32
        chunks = [model(o, a) for o, a in zip(obs.split(rows), act.split(rows))]
    mean, logvar = (torch.cat(x, dim=1).float() for x in zip(*chunks))
    std = torch.exp(0.5 * logvar)  # mean, std: [E, B, obs_dim]
    samples = obs + mean + std * torch.randn_like(mean)
    member = model.elites[torch.randint(len(model.elites), (len(obs),), device=obs.device)]
    next_obs = samples[member, torch.arange(len(obs), device=obs.device)]
    # U >= 0, subtracted: r - lambda * U (sac_batch); the paper adds U = -max_i ||Sigma_i||_F in eq. 2b
    if penalty == "max-std":  # MOPO's code: max_i ||sigma_i(s, a)||_2, of sigma, not Sigma
        uncertainty = std.norm(dim=-1).amax(0)
    else:  # per state dim, aleatoric + across-member variance (unbiased, as Offline ML-IRL's)
        variance = (std**2).mean(0) + samples.var(0)  # [B, obs_dim]
        uncertainty = variance.mean(-1) if penalty == "ensemble-var" else variance.sqrt().mean(-1)
    return next_obs, uncertainty


@torch.no_grad()
def rollout(actor, model: GaussianEnsemble, start_obs: torch.Tensor, horizon: int, done_fn, penalty: str,
            bf16: bool = False) -> dict:
    """The policy `horizon` steps in the model from each start. -> [N, H, ...], `mask` true up to the ending step"""
    obs, alive, steps = start_obs, torch.ones(len(start_obs), dtype=torch.bool, device=start_obs.device), []
    for _ in range(horizon):
        with torch.autocast(obs.device.type, torch.bfloat16, enabled=bf16):
            act, _ = actor.sample(obs)
        next_obs, uncertainty = model_step(model, obs, act, penalty, bf16)
        done = done_fn(next_obs)
        steps.append(dict(observations=obs, actions=act, next_observations=next_obs, dones=done, penalties=uncertainty,
                          mask=alive))
        alive = alive & ~done
        obs = torch.where(alive[:, None], next_obs, obs)  # frozen once ended, so it cannot diverge
    return {k: torch.stack([step[k] for step in steps], dim=1) for k in steps[0]}


class ModelBuffer:
    """Ring buffer of model transitions, sized for --model-retain-iterations of full-length rollouts (MBPO, MOPO)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device):
        shapes = dict(observations=(obs_dim,), actions=(act_dim,), next_observations=(obs_dim,), dones=(), penalties=())
        self.data = {k: torch.zeros(capacity, *shape, device=device) for k, shape in shapes.items()}  # penalties: U
        self.capacity, self.position, self.size = capacity, 0, 0

    def add(self, transitions: dict) -> None:
        n = len(transitions["observations"])
        index = (self.position + torch.arange(n, device=self.data["dones"].device)) % self.capacity
        for k, v in self.data.items():
            v[index] = transitions[k].to(v.dtype)
        self.position, self.size = (self.position + n) % self.capacity, min(self.size + n, self.capacity)

    def add_rollout(self, rollout: dict) -> dict:
        """A rollout's steps up to each branch's end, with one index (one host sync) for all its tensors. -> them"""
        kept = rollout["mask"].flatten().nonzero().squeeze(1)
        steps = {k: rollout[k].flatten(0, 1).index_select(0, kept) for k in self.data}
        self.add(steps)
        return steps

    def sample(self, batch_size: int) -> dict:
        index = torch.randint(self.size, (batch_size,), device=self.data["dones"].device)
        return {k: v[index] for k, v in self.data.items()}


# ---- SAC (the lower level, eq. 2b) ----
class Actor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int = 256):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, hidden_dim),
                                   nn.ReLU(), nn.Linear(hidden_dim, hidden_dim), nn.ReLU())
        self.mean, self.log_std = nn.Linear(hidden_dim, act_dim), nn.Linear(hidden_dim, act_dim)

    def forward(self, obs: torch.Tensor):
        h = self.trunk(obs)  # bf16 under --bf16-rollouts; the outputs fp32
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


def sac_batch(dataset: dict, buffer: ModelBuffer, reward_net, batch_size: int, num_real: int, penalty_coef: float):
    """`num_real` rows of D (real: no penalty) and model rows, labelled r(s, a) - lambda * U(s, a) by the reward net."""
    device = buffer.data["dones"].device
    real = torch.randint(len(dataset["observations"]), (num_real,), device=device)
    fake = buffer.sample(batch_size - num_real)
    batch = {k: torch.cat([dataset[k][real], fake[k]]) for k in ("observations", "actions", "next_observations")}
    batch["dones"] = torch.cat([dataset["terminals"][real].float(), fake["dones"]])
    with torch.no_grad():
        penalties = torch.cat([torch.zeros(num_real, device=device), fake["penalties"]])
        rewards = reward_net(torch.cat([batch["observations"], batch["actions"]], -1))
        batch["rewards"] = rewards - penalty_coef * penalties
    return batch


def sac_update(batch: dict, actor, qf, qf_target, log_alpha, actor_optimizer, q_optimizer, alpha_optimizer, args,
               target_entropy):
    """One SAC step on a labelled batch. -> losses as tensors (no host sync)"""
    alpha = log_alpha.exp().detach()
    with torch.no_grad():
        next_act, next_log_prob = actor.sample(batch["next_observations"])
        next_q = qf_target(batch["next_observations"], next_act).min(0).values - alpha * next_log_prob
        # an end is worth 0 from then on; `where`, not (1 - done) *: 0 * NaN is NaN
        target_q = batch["rewards"] + args.gamma * torch.where(batch["dones"].bool(), 0.0, next_q)
    q = qf(batch["observations"], batch["actions"])  # [2, B]
    qf_loss = ((q - target_q) ** 2).mean(1).sum()
    q_optimizer.zero_grad()
    qf_loss.backward()
    q_optimizer.step()

    act, log_prob = actor.sample(batch["observations"])
    qf.requires_grad_(False)  # the actor's loss needs no critic gradients
    actor_loss = (alpha * log_prob - qf(batch["observations"], act).min(0).values).mean()
    actor_optimizer.zero_grad()
    actor_loss.backward()
    actor_optimizer.step()
    qf.requires_grad_(True)

    alpha_loss = -(log_alpha.exp() * (log_prob.detach() + target_entropy)).mean()
    alpha_optimizer.zero_grad()
    alpha_loss.backward()
    alpha_optimizer.step()
    with torch.no_grad():  # one kernel on CUDA
        torch._foreach_lerp_(list(qf_target.parameters()), list(qf.parameters()), args.tau)
    return dict(qf_loss=qf_loss.detach(), actor_loss=actor_loss.detach(), alpha_loss=alpha_loss.detach(),
                alpha=alpha, qf_values=q.detach().mean(), entropy=-log_prob.detach().mean())


def capture_cuda_graph(fn):
    """fn as a CUDA graph (no launch costs), captured after a warm-up run on a side stream. -> (graph, fn's dict of
    tensors, rewritten by each replay)"""
    side_stream = torch.cuda.Stream()
    side_stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side_stream), warnings.catch_warnings():
        warnings.filterwarnings("ignore", "This instance was constructed with capturable=True")  # uncaptured on purpose
        warm_up = fn()
    torch.cuda.current_stream().wait_stream(side_stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph, stream=side_stream):
        outputs = fn()
    for k, v in outputs.items():  # the capture computed nothing
        v.copy_(warm_up[k])
    return graph, outputs


# ---- the reward (the upper level) ----
class RewardNet(nn.Module):
    """r(s, a): Linear 256, BatchNorm, ReLU, Linear 256, ReLU, Linear 1, clamped to [-10, 10] (section 4)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int = 256):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim + act_dim, hidden_dim), nn.BatchNorm1d(hidden_dim), nn.ReLU(),
                                 nn.Linear(hidden_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, 1))

    def forward(self, sa: torch.Tensor) -> torch.Tensor:  # [B, obs_dim + act_dim] -> [B]
        return self.net(sa).squeeze(-1).clamp(-10, 10)


# ---- reward loss: maximum likelihood (eq. 3) ----
def reward_inputs(agent_sa, agent_mask, expert_sa, expert_mask, args) -> dict:
    """The loss's inputs: sa [N, H, d], mask [N, H] -> the agent's and the expert's real steps"""
    return dict(agent=agent_sa[agent_mask], expert=expert_sa[expert_mask])


def reward_loss(reward_net: RewardNet, inputs: dict, args) -> tuple:
    """Descending mean_A r - mean_E r steps along g = h(tau_E) - h(tau_A) of eq. 3 (undiscounted, as the reference
    code); one forward pass, so batch norm sees both. -> (loss, mean agent reward, mean expert reward)"""
    agent, expert = inputs["agent"], inputs["expert"]
    r_agent, r_expert = reward_net(torch.cat([agent, expert])).split([len(agent), len(expert)])
    # centred at m = 1/(2c), so that the agent's optimum is 0: below 0, ending an episode beats living (Hopper fell)
    centre = 0.5 / args.reward_l2 if args.reward_l2 > 0 else 0.0
    l2 = args.reward_l2 * ((r_agent - centre).pow(2).mean() + (r_expert - centre).pow(2).mean())
    ml = r_agent.mean() - r_expert.mean()
    return ml + l2, r_agent.mean(), r_expert.mean()


# ---- end of the reward loss ----


def update_reward(reward_net, reward_optimizer, agent_sa, agent_mask, expert_sa, expert_mask, steps: int,
                  patience: Optional[int], args) -> dict:
    """Alg. 1 line 10: `steps` gradient steps on the reward loss; with a `patience`, until the loss of a
    held-out fifth (in eval mode, as the policy sees r) stops falling."""
    holdout = torch.zeros_like(agent_mask)  # [N, H]; none: fit on all, take all `steps`
    if patience:
        holdout = torch.rand(agent_mask.shape, device=agent_mask.device) < 0.2
        if not (agent_mask & expert_mask & holdout).any():  # else a NaN loss
            holdout, patience = torch.zeros_like(agent_mask), None
    # gathered once an update: each boolean-mask gather is a host sync
    fit = reward_inputs(agent_sa, agent_mask & ~holdout, expert_sa, expert_mask & ~holdout, args)
    held_out = reward_inputs(agent_sa, agent_mask & holdout, expert_sa, expert_mask & holdout, args) if patience else {}
    best, since_best = float("inf"), 0
    for step in range(1, steps + 1):
        reward_net.train()
        loss, agent_mean, expert_mean = reward_loss(reward_net, fit, args)
        reward_optimizer.zero_grad()
        loss.backward()
        reward_optimizer.step()
        if patience:
            reward_net.eval()
            with torch.no_grad():
                held_out_loss = reward_loss(reward_net, held_out, args)[0].item()  # the step's one sync
            best, since_best = (held_out_loss, 0) if held_out_loss < best else (best, since_best + 1)
            if since_best >= patience:
                break
    reward_net.eval()
    return dict(reward_loss=loss.detach(), agent_mean=agent_mean.detach(), expert_mean=expert_mean.detach(), steps=step)


# ---- evaluation in the real env (never used for training) ----
def evaluate(actor: Actor, env_id: str, episodes: int, seed: int) -> tuple:
    """Returns and lengths of deterministic episodes, episode i reset with seed + i."""
    actor = copy.deepcopy(actor).cpu()  # one observation a step: too little for a GPU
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


# ---- the run: progress and checkpoints ----
def write_csv(path: str, rows: list) -> None:
    """Rewritten under a temporary name, then renamed: a crash never leaves a torn file."""
    with open(path + ".tmp", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[-1]), restval="")  # old rows may lack new columns
        writer.writeheader()
        writer.writerows(rows)
    os.replace(path + ".tmp", path)


# what a resumed run shares with the original (--iterations may grow)
RUN_IDENTITY = ("env", "dataset", "dataset_path", "expert_dataset_path", "num_expert_trajs", "seed",
                "world_model_path", "rollout_batch_size", "rollout_length", "model_retain_iterations", "reward_horizon")


def load_checkpoint(path: str, args: Args) -> dict:
    """The checkpoint of the run resumed, if the same run (variant, RUN_IDENTITY)."""
    if not os.path.isfile(path):
        raise SystemExit(f"error: --resume: no checkpoint at {path}")
    checkpoint = torch.load(path, map_location="cpu", weights_only=False)  # our own file: it holds RNG states
    if checkpoint["variant"] != os.path.basename(__file__):
        raise SystemExit(f"error: {path} is a run of {checkpoint['variant']}, not {os.path.basename(__file__)}; "
                         "resume it with that script")
    for key, kept in dict(leader="pal", reward_tau=1.0).items():  # removed flags, at the value this version runs
        if checkpoint["args"].get(key, kept) != kept:
            raise SystemExit(f"error: {path} was run with --{key.replace('_', '-')} {checkpoint['args'][key]}, which "
                             "this version no longer has (git history has it)")
    for key in RUN_IDENTITY:
        saved = checkpoint["args"].get(key, getattr(Args, key))  # newer than the run: its default
        if saved != getattr(args, key):
            raise SystemExit(f"error: {path} was run with --{key.replace('_', '-')} {saved}, not {getattr(args, key)}; "
                             "resume with the original run's flags")
    return checkpoint


def save_run(path: str, modules: dict, log_alpha, buffer: ModelBuffer, device, **state) -> None:
    """All the next iteration depends on, RNG states too; renamed into place: a crash leaves the last one."""
    rng = dict(torch=torch.get_rng_state(), numpy=np.random.get_state(), random=random.getstate(),
               cuda=torch.cuda.get_rng_state() if device.type == "cuda" else None)
    torch.save(dict(**{name: module.state_dict() for name, module in modules.items()}, log_alpha=log_alpha.detach(),
                    **state, model_buffer={k: v[: buffer.size] for k, v in buffer.data.items()},
                    model_buffer_position=buffer.position, rng=rng, variant=os.path.basename(__file__)), path + ".tmp")
    os.replace(path + ".tmp", path)


def restore_run(checkpoint: dict, modules: dict, log_alpha, buffer: ModelBuffer, device) -> dict:
    """save_run's state back in place. -> the last reward update's figures, on `device`"""
    for name, module in modules.items():
        capturable = [group["capturable"] for group in getattr(module, "param_groups", [])]
        module.load_state_dict(checkpoint[name])
        for group, flag in zip(getattr(module, "param_groups", []), capturable):
            group["capturable"] = flag  # this run's --cuda-graph-updates
    with torch.no_grad():
        log_alpha.copy_(checkpoint["log_alpha"])
    for k, v in checkpoint["model_buffer"].items():
        buffer.data[k][: len(v)] = v
    buffer.position, buffer.size = checkpoint["model_buffer_position"], len(checkpoint["model_buffer"]["dones"])
    torch.set_rng_state(checkpoint["rng"]["torch"])
    np.random.set_state(checkpoint["rng"]["numpy"])
    random.setstate(checkpoint["rng"]["random"])
    if device.type == "cuda" and checkpoint["rng"]["cuda"] is not None:  # a CPU run's: CUDA's seed
        torch.cuda.set_rng_state(checkpoint["rng"]["cuda"])
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in checkpoint["reward_info"].items()}


def defaults_help() -> str:
    """--help's top: the defaults resolve() fills in."""
    tasks = "\n".join(f"  {env} {data}: {h}, {lam}, {u}" for (env, data), (h, lam, u) in sorted(TASK_DEFAULTS.items()))
    return (f"{__doc__.splitlines()[0]}\n\nper task: --rollout-length, --penalty-coef, --penalty\n{tasks}\n"
            f"--eval-env-id: the --env's, {', '.join(ENV_IDS.values())}")


def train_world_model(args: Args, path: str, dataset_path: str) -> None:
    """Alg. 1 line 2, when there is no world model yet: world_model.py on this run's data and seed."""
    print(f"no world model at {path}: training one with world_model.py first")
    command = [sys.executable, os.path.join(os.path.dirname(os.path.abspath(__file__)), "world_model.py"),
               "--env", args.env, "--dataset", args.dataset, "--data-dir", args.data_dir, "--seed", str(args.seed),
               "--save-path", path, "--output-dir", args.output_dir, "--cuda" if args.cuda else "--no-cuda"]
    command += ["--dataset-path", dataset_path] if args.dataset_path else []
    command += ["--max-epochs", str(args.world_model_max_epochs)] if args.world_model_max_epochs else []
    if subprocess.run(command).returncode != 0 or not os.path.isfile(path):
        raise SystemExit(f"error: world_model.py failed or stopped, so there is no world model at {path} yet "
                         "(rerun: a stopped training resumes)")


def device_time(device) -> float:
    """time.time() once the queued kernels are done: a phase's time is theirs, not their launches'."""
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.time()


def stop_on_signals() -> list:
    """SIGINT / SIGTERM: finish the iteration, checkpoint, exit; a second one kills. -> the signals received"""
    requests = []

    def request_stop(signum, frame):
        requests.append(signal.Signals(signum).name)
        signal.signal(signum, signal.SIG_DFL)
        print(f"{requests[-1]}: stopping after this iteration (send it again to kill at once)", flush=True)

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    return requests


if __name__ == "__main__":
    args = resolve(tyro.cli(Args, description=defaults_help()))
    run_name = f"{args.env}-{args.dataset}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = args.resume or os.path.join(args.output_dir, run_name)
    checkpoint_path = os.path.join(run_dir, "checkpoint.pt")
    checkpoint = load_checkpoint(checkpoint_path, args) if args.resume else None
    writer, flags = SummaryWriter(run_dir), asdict(args)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in flags.items()))
    with open(os.path.join(run_dir, "args.json.tmp"), "w") as f:
        json.dump(flags, f, indent=2)
    os.replace(os.path.join(run_dir, "args.json.tmp"), os.path.join(run_dir, "args.json"))

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    # data D (s, a, s') and expert demonstrations tau_E; no rewards
    env_id = ENV_IDS[args.env]
    dataset_path = find_dataset(args.env, args.dataset, args.data_dir, args.dataset_path)
    dataset = {k: torch.as_tensor(v, device=device) for k, v in load_dataset(dataset_path, env_id).items()}
    obs_dim, act_dim = dataset["observations"].shape[1], dataset["actions"].shape[1]
    expert_path = find_dataset(args.env, "expert", args.data_dir, args.expert_dataset_path)
    demos = load_expert_trajectories(expert_path, env_id, args.num_expert_trajs, args.reward_horizon)
    expert_obs, expert_act, expert_mask = (torch.as_tensor(x, device=device) for x in demos)
    expert_sa = torch.cat([expert_obs, expert_act], -1)  # [N, H, obs_dim + act_dim]
    print(f"data {dataset_path}: {len(dataset['observations'])} transitions; expert {expert_path}: "
          f"{args.num_expert_trajs} trajectories, {expert_mask.sum().item()} steps used")

    # Alg. 1 lines 2-3: the world model (trained first if missing) and its penalty U
    world_model_path = args.world_model_path or os.path.join(args.output_dir, "world_models",
                                                             f"{args.env}-{args.dataset}.pt")
    if not os.path.exists(world_model_path):
        train_world_model(args, world_model_path, dataset_path)
    model = load_world_model(world_model_path, args.env, obs_dim, act_dim, device, dataset_path, args.penalty_members)
    done_fn = TERMINATION_FNS[args.env]

    # Alg. 1 line 1: policy, critics and reward net
    actor = Actor(obs_dim, act_dim).to(device)
    qf = TwinQ(obs_dim, act_dim).to(device)
    qf_target = TwinQ(obs_dim, act_dim).to(device)
    qf_target.load_state_dict(qf.state_dict())
    log_alpha = torch.zeros(1, device=device, requires_grad=True)
    target_entropy = -args.target_entropy_scale * act_dim
    graphs = args.cuda_graph_updates > 0  # capturable: step counts on the GPU, as a graph needs
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.policy_lr, fused=True, capturable=graphs)
    q_optimizer = torch.optim.Adam(qf.parameters(), lr=args.q_lr, fused=True, capturable=graphs)
    alpha_optimizer = torch.optim.Adam([log_alpha], lr=args.alpha_lr, fused=True, capturable=graphs)
    reward_net = RewardNet(obs_dim, act_dim).to(device).eval()
    reward_optimizer = torch.optim.Adam(reward_net.parameters(), lr=args.reward_lr,
                                        weight_decay=args.reward_weight_decay, fused=True)
    buffer = ModelBuffer(args.model_retain_iterations * args.rollout_batch_size * args.rollout_length, obs_dim,
                         act_dim, device)
    num_real = int(args.batch_size * args.real_ratio)
    expert_states, num_expert_starts = expert_obs[expert_mask], int(args.rollout_batch_size * args.expert_start_ratio)
    networks = dict(actor=actor, qf=qf, qf_target=qf_target, reward_net=reward_net)
    modules = dict(**networks, actor_optimizer=actor_optimizer, q_optimizer=q_optimizer,
                   alpha_optimizer=alpha_optimizer, reward_optimizer=reward_optimizer)
    progress, start_time, sac_updates, first_iteration, last_saved = [], time.time(), 0, 1, None
    if checkpoint is not None:
        reward_info = restore_run(checkpoint, modules, log_alpha, buffer, device)
        progress, sac_updates, last_saved = checkpoint["progress"], checkpoint["sac_updates"], checkpoint["iteration"]
        first_iteration, start_time = last_saved + 1, time.time() - checkpoint["wall_time_s"]
        print(f"resumed {run_dir} after iteration {last_saved}")
    stop_requests, sac_graph, graph_buffer_size = stop_on_signals(), None, None

    def policy_updates(num_updates: int) -> dict:
        """SAC updates, each on a fresh batch. -> the last one's losses"""
        for _ in range(num_updates):
            batch = sac_batch(dataset, buffer, reward_net, args.batch_size, num_real, args.penalty_coef)
            info = sac_update(batch, actor, qf, qf_target, log_alpha, actor_optimizer, q_optimizer, alpha_optimizer,
                              args, target_entropy)
        return info

    print(f"{run_name}: h {args.rollout_length}, {args.penalty} x {args.penalty_coef}; logs: {run_dir}")

    for iteration in range(first_iteration, args.iterations + 1):
        iteration_start = time.time()
        # Alg. 1 lines 5-6, 10: tau_A from the expert's starts; the reward step answers the newest policy
        if (iteration - 1) % args.reward_every == 0:
            agent = rollout(actor, model, expert_obs[:, 0], args.reward_horizon, done_fn, args.penalty,
                            args.bf16_rollouts)
            agent_sa, agent_mask = torch.cat([agent["observations"], agent["actions"]], -1), agent["mask"]  # [N, H, d]
            reward_info = update_reward(reward_net, reward_optimizer, agent_sa, agent_mask, expert_sa, expert_mask,
                                        args.reward_steps, args.reward_patience, args)  # PAL: the reward follows
        reward_time = device_time(device) - iteration_start

        # model rollouts, the data of Alg. 1 lines 8-9 (MOPO)
        phase_start = time.time()
        num_starts = args.rollout_batch_size - num_expert_starts
        starts = dataset["observations"][torch.randint(len(dataset["observations"]), (num_starts,), device=device)]
        if num_expert_starts:
            rows = torch.randint(len(expert_states), (num_expert_starts,), device=device)
            starts = torch.cat([starts, expert_states[rows]])
        branch = rollout(actor, model, starts, args.rollout_length, done_fn, args.penalty, args.bf16_rollouts)
        kept = buffer.add_rollout(branch)
        rollout_time = device_time(device) - phase_start

        # Alg. 1 lines 8-9: SAC on r(s, a) - lambda * U(s, a) of the current reward net
        phase_start = time.time()
        if graphs:  # a graph of K updates holds the buffer's size: a new size, a new capture
            replays = args.policy_steps // args.cuda_graph_updates
            if buffer.size != graph_buffer_size:
                sac_graph = None  # frees the old graph's memory first
                sac_graph, sac_info = capture_cuda_graph(lambda: policy_updates(args.cuda_graph_updates))
                graph_buffer_size, replays = buffer.size, replays - 1
            for _ in range(replays):
                sac_graph.replay()
        else:
            sac_info = policy_updates(args.policy_steps)
        sac_updates += args.policy_steps
        sac_time = device_time(device) - phase_start

        # logging: the tensors come to the host together
        logged = {f"losses/{k}": v for k, v in sac_info.items()}
        logged.update({"losses/reward_loss": reward_info["reward_loss"], "reward/agent_mean": reward_info["agent_mean"],
                       "reward/expert_mean": reward_info["expert_mean"], "reward/steps": reward_info["steps"],
                       "model/penalty_mean": kept["penalties"].mean(),
                       "model/rollout_steps_mean": branch["mask"].float().sum(1).mean()})
        logged = {k: float(v) for k, v in logged.items()}
        # a diverged run stops before it saves
        broken = [k for k, v in logged.items() if not np.isfinite(v)] + [
            f"{name} parameters" for name, net in networks.items()
            if not torch.isfinite(torch.cat([p.flatten() for p in net.parameters()])).all()]
        if broken:
            last_good = f"{checkpoint_path} (iteration {last_saved})" if last_saved else "none yet"
            raise SystemExit(f"error: non-finite {', '.join(broken)} at iteration {iteration}; stopped. Last good "
                             f"checkpoint: {last_good}")
        logged.update({"charts/SPS": args.policy_steps / sac_time, "time/reward_s": reward_time,
                       "time/rollout_s": rollout_time, "time/sac_s": sac_time})

        if iteration % args.eval_every == 0 or iteration == args.iterations:
            phase_start = time.time()
            returns, lengths = evaluate(actor, args.eval_env_id, args.eval_episodes, args.seed)
            scores = normalized_score(args.env, returns)
            # short episodes show a policy that falls, whatever its return
            logged.update({"eval/return": returns.mean(), "eval/normalized_score": scores.mean(),
                           "eval/episode_length": lengths.mean(), "time/eval_s": time.time() - phase_start})
            progress.append(dict(iteration=iteration, sac_updates=sac_updates,
                                 wall_time_s=round(time.time() - start_time, 2), eval_return=returns.mean(),
                                 eval_return_std=returns.std(), normalized_score=scores.mean(),
                                 normalized_score_std=scores.std(), episode_length=lengths.mean()))
            write_csv(os.path.join(run_dir, "progress.csv"), progress)
        for k, v in logged.items():
            writer.add_scalar(k, v, iteration)
        seconds = (time.time() - start_time) / iteration
        scored = f"score {scores.mean():.1f} | return {returns.mean():.0f} | " if "eval/return" in logged else ""
        print(f"iter {iteration}/{args.iterations} | {scored}reward E {logged['reward/expert_mean']:.2f} A "
              f"{logged['reward/agent_mean']:.2f} | alpha {logged['losses/alpha']:.3f} | {seconds:.1f} s/it | "
              f"{seconds * (args.iterations - iteration) / 60:.0f} min left", flush=True)

        if stop_requests or iteration % args.save_every == 0 or iteration == args.iterations:
            save_run(checkpoint_path, modules, log_alpha, buffer, device, iteration=iteration, sac_updates=sac_updates,
                     progress=progress, wall_time_s=time.time() - start_time, reward_info=reward_info, args=flags)
            last_saved = iteration
        if stop_requests:
            given = " ".join(a for a in sys.argv[1:] if a not in ("--resume", args.resume))
            print(f"stopped by {stop_requests[0]} after iteration {iteration}; resume with: python "
                  f"{os.path.basename(__file__)} {given} --resume {run_dir}")
            writer.close()
            sys.exit(0)

    writer.close()
    last = progress[-1]
    print(f"final normalized score {last['normalized_score']:.1f} +- {last['normalized_score_std']:.1f} (return "
          f"{last['eval_return']:.1f} +- {last['eval_return_std']:.1f}, {args.eval_episodes} episodes of "
          f"{last['episode_length']:.0f} steps on average); run in {run_dir}")
