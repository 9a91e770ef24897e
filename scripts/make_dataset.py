"""Make D4RL-format MuJoCo datasets without internet: train SAC online, then roll out its snapshots.

D4RL (Fu et al., 2020) built each locomotion dataset family from one SAC run:
  random         uniform random actions
  medium         a policy stopped early, at about one third of the expert's return
  medium-replay  the SAC replay buffer up to the moment the medium policy was saved
  expert         the fully trained policy
  medium-expert  medium and expert concatenated
This script follows that recipe on a gymnasium env and writes the five files under D4RL's names
(e.g. hopper_medium_replay-v2.hdf5) to where D4RL looks for them: $D4RL_DATASET_DIR, else
~/.d4rl/datasets.

How the policies are picked (the hdf5 attrs record the numbers):
* Every --snapshot-every steps (and at the last step) the actor is saved and evaluated with
  --snapshot-eval-episodes deterministic episodes (action = tanh of the mean). All snapshots use the
  same reset seeds, so snapshots differ only by their policy.
* expert = the BEST snapshot by that evaluation, not necessarily the final actor: SAC's learning
  curve on Hopper/Walker2d wobbles and the last actor can sit in a dip.
* medium = among snapshots taken before the expert, the one whose evaluation return is closest to
  a third of the expert snapshot's. (If the expert is the first snapshot, medium = expert.)
* policy_return attr = that snapshot evaluation return. expert_return attr = the expert re-evaluated
  over 10 deterministic episodes on fresh seeds, because the max over snapshots is biased upward.
  random_return = 10 episodes of uniform random actions. Every file carries the same random_return and
  expert_return, so any one of them normalizes a score: 100 * (R - random_return) / (expert_return - random_return).
  medium-replay records the medium policy's step and return, medium-expert the expert's.
* Datasets are rolled out with stochastic actions sampled from the SAC policy, as D4RL did.

Long collections resume: at every snapshot the whole training state (networks, optimizers, replay buffer,
snapshots, every RNG and the simulator's full state) goes to {data_dir}/{env}_collection.ckpt; a run stopped at any
point and started again with the same flags continues from the last snapshot and writes the same files as an
unbroken run. The file is removed once the datasets are written.

Run:
    python scripts/make_dataset.py --env-id Hopper-v4
"""

import os
import random
import time
from dataclasses import dataclass

import gymnasium as gym
import h5py
import mujoco
import numpy as np
import torch
import torch.nn as nn
import tyro

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
D4RL_NAMES = {"Hopper": "hopper", "HalfCheetah": "halfcheetah", "Walker2d": "walker2d"}
REFERENCE_EPISODES = 10


@dataclass
class Args:
    env_id: str = "Hopper-v4"
    """gymnasium environment id (any env with a Box action space)"""
    data_dir: str = os.environ.get("D4RL_DATASET_DIR", "~/.d4rl/datasets")
    """directory for the .hdf5 files; the default is $D4RL_DATASET_DIR when set"""
    seed: int = 1
    """seed of the run"""
    cuda: bool = False
    """train on the GPU if one is available"""
    threads: int = 1
    """torch CPU threads (these small networks gain little from more, and shared cores make them crawl)"""
    total_steps: int = 100_000
    """environment steps of online SAC training"""
    learning_starts: int = 5000
    """steps of uniform random actions before SAC starts learning"""
    snapshot_every: int = 5000
    """save and evaluate the actor every this many environment steps"""
    snapshot_eval_episodes: int = 5
    """deterministic evaluation episodes per snapshot"""
    random_size: int = 100_000
    """transitions in the random dataset"""
    medium_size: int = 100_000
    """transitions in the medium dataset"""
    expert_size: int = 100_000
    """transitions in the expert dataset"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """target network smoothing coefficient"""
    batch_size: int = 256
    """minibatch size of each SAC update"""
    policy_lr: float = 3e-4
    """learning rate of the actor and of the entropy temperature"""
    q_lr: float = 1e-3
    """learning rate of the critics"""
    resume: bool = True
    """continue from the checkpoint a stopped collection with the same flags left in --data-dir"""


RUN_IDENTITY_EXCLUDED = ("data_dir", "cuda", "threads", "resume")  # flags that may differ on resume


def d4rl_env_name(env_id: str) -> str:
    """e.g. "Hopper-v4" -> "hopper"."""
    base = env_id.split("/")[-1].rsplit("-v", 1)[0]
    return D4RL_NAMES.get(base, base.lower())


def d4rl_filename(env_id: str, dataset: str) -> str:
    """D4RL's file name, e.g. ("Hopper-v4", "medium-replay") -> "hopper_medium_replay-v2.hdf5"."""
    return f"{d4rl_env_name(env_id)}_{dataset.replace('-', '_')}-v2.hdf5"


def check_args(args: Args) -> None:
    for flag in ["total_steps", "snapshot_every", "snapshot_eval_episodes", "random_size",
                 "medium_size", "expert_size", "batch_size", "threads"]:
        if getattr(args, flag) <= 0:
            raise SystemExit(f"error: --{flag.replace('_', '-')} must be > 0, got {getattr(args, flag)}")
    if not 0 <= args.learning_starts < args.total_steps:
        raise SystemExit(f"error: --learning-starts must be in [0, --total-steps), got {args.learning_starts}")
    if args.snapshot_every > args.total_steps:
        raise SystemExit(f"error: --snapshot-every must be <= --total-steps, got {args.snapshot_every}")


def make_env(env_id: str) -> gym.Env:
    try:
        env = gym.make(env_id)
    except gym.error.Error as e:  # unknown id or version, missing dependency
        raise SystemExit(f"error: --env-id {env_id!r}: {e}")
    act, obs = env.action_space, env.observation_space
    if not isinstance(act, gym.spaces.Box) or not np.all(np.isfinite(act.low) & np.isfinite(act.high)):
        raise SystemExit(f"error: --env-id {env_id!r}: needs a bounded Box action space, got {act}")
    if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
        raise SystemExit(f"error: --env-id {env_id!r}: needs a flat Box observation space, got {obs}")
    return env


class Actor(nn.Module):
    def __init__(self, env: gym.Env):
        super().__init__()
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        self.trunk = nn.Sequential(nn.Linear(obs_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU())
        self.fc_mean = nn.Linear(256, act_dim)
        self.fc_logstd = nn.Linear(256, act_dim)
        low, high = env.action_space.low, env.action_space.high
        self.register_buffer("action_scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, x):
        h = self.trunk(x)
        # squash log-std smoothly into [LOG_STD_MIN, LOG_STD_MAX] so exp() can neither vanish nor explode
        log_std = torch.tanh(self.fc_logstd(h))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return self.fc_mean(h), log_std

    def get_action(self, x):
        """Sampled action, its log-probability, and the deterministic (mean) action."""
        mean, log_std = self(x)
        noise = torch.randn_like(mean)
        x_t = mean + log_std.exp() * noise  # reparameterized so the actor loss can backprop through it
        y_t = torch.tanh(x_t)
        # Gaussian log-density written out (torch.distributions adds overhead in the inner loop),
        # then the change of variables for tanh and the affine rescale
        log_prob = -0.5 * noise.pow(2) - log_std - 0.5 * np.log(2 * np.pi)
        log_prob = log_prob - torch.log(self.action_scale * (1 - y_t.pow(2)) + 1e-6)
        action = y_t * self.action_scale + self.action_bias
        return action, log_prob.sum(-1), torch.tanh(mean) * self.action_scale + self.action_bias


class EnsembleLinear(nn.Module):
    """n independent linear layers computed by one batched matmul (nn.Linear's init)."""

    def __init__(self, n: int, in_features: int, out_features: int):
        super().__init__()
        bound = in_features ** -0.5
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, out_features).uniform_(-bound, bound))

    def forward(self, x):  # [n, B, in] -> [n, B, out]
        return torch.baddbmm(self.bias, x, self.weight)


class TwinQ(nn.Module):
    """SAC's two critics as one module: one call evaluates both, which halves the Python overhead."""

    def __init__(self, env: gym.Env, n: int = 2):
        super().__init__()
        in_dim = env.observation_space.shape[0] + env.action_space.shape[0]
        self.n = n
        self.net = nn.Sequential(EnsembleLinear(n, in_dim, 256), nn.ReLU(),
                                 EnsembleLinear(n, 256, 256), nn.ReLU(), EnsembleLinear(n, 256, 1))

    def forward(self, obs, action):  # -> [n, B]
        x = torch.cat([obs, action], -1).unsqueeze(0).expand(self.n, -1, -1)
        return self.net(x).squeeze(-1)


class Transitions:
    """Preallocated arrays in D4RL's layout. The SAC replay buffer is one of these, never overwritten,
    so medium-replay is simply its first rows."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.size = 0
        self.data = {
            "observations": np.zeros((capacity, obs_dim), np.float32),
            "actions": np.zeros((capacity, act_dim), np.float32),
            "next_observations": np.zeros((capacity, obs_dim), np.float32),
            "rewards": np.zeros(capacity, np.float32),
            "terminals": np.zeros(capacity, bool),
            "timeouts": np.zeros(capacity, bool),
        }

    def add(self, obs, action, reward, next_obs, terminated, truncated):
        i, d = self.size, self.data
        d["observations"][i], d["actions"][i], d["next_observations"][i] = obs, action, next_obs
        d["rewards"][i] = reward
        d["terminals"][i] = terminated
        # an episode end is one or the other: a fall on the very last step is a real termination
        d["timeouts"][i] = truncated and not terminated
        self.size += 1

    def sample(self, batch_size: int, device: torch.device):
        idx = np.random.randint(0, self.size, batch_size)
        d = self.data
        return [torch.from_numpy(d[k][idx]).to(device).float()
                for k in ["observations", "actions", "rewards", "next_observations", "terminals"]]

    def first(self, n: int) -> dict:
        return {k: v[:n].copy() for k, v in self.data.items()}


def sac_update(batch, actor, qf, qf_target, q_opt, actor_opt, log_alpha, alpha_opt, target_entropy, args):
    obs, actions, rewards, next_obs, terminals = batch
    alpha = log_alpha.exp().detach()
    with torch.no_grad():
        next_actions, next_log_pi, _ = actor.get_action(next_obs)
        min_q_next = qf_target(next_obs, next_actions).min(0).values - alpha * next_log_pi
        # only true terminations stop bootstrapping; a time-limit cut is not the end of the task
        q_target = rewards + args.gamma * (1 - terminals) * min_q_next
    q_loss = (qf(obs, actions) - q_target).pow(2).mean(1).sum()
    q_opt.zero_grad()
    q_loss.backward()
    q_opt.step()

    # freeze the critics so the actor's backward pass skips their weight gradients
    qf.requires_grad_(False)
    pi, log_pi, _ = actor.get_action(obs)
    actor_loss = (alpha * log_pi - qf(obs, pi).min(0).values).mean()
    actor_opt.zero_grad()
    actor_loss.backward()
    actor_opt.step()
    qf.requires_grad_(True)

    # reuses this step's log-probs instead of a fresh actor pass (CleanRL recomputes; same target)
    alpha_loss = (-log_alpha.exp() * (log_pi.detach() + target_entropy)).mean()
    alpha_opt.zero_grad()
    alpha_loss.backward()
    alpha_opt.step()

    with torch.no_grad():
        for p, p_target in zip(qf.parameters(), qf_target.parameters()):
            p_target.lerp_(p, args.tau)
    return q_loss.detach(), alpha


def pick_snapshots(steps: np.ndarray, returns: np.ndarray, learning_starts: int) -> tuple:
    """The expert is the best snapshot; medium the earlier one closest to a third of its return, as D4RL stopped
    training at about a third of the expert's performance. -> (expert index, medium index, warning or None)"""
    e = int(np.argmax(returns))
    if e == 0:
        return e, e, "warning: the first snapshot is the best one, so medium = expert; train longer"
    m = int(np.argmin(np.abs(returns[:e] - returns[e] / 3)))
    if steps[m] <= learning_starts:
        return e, m, (f"warning: the medium snapshot (step {steps[m]}) is from before training began "
                      f"(--learning-starts {learning_starts}): medium is an untrained policy; train longer")
    return e, m, None


def env_state(env: gym.Env) -> dict:
    """Everything the next env.step depends on: the simulator's full state, the time limit's count, the RNGs."""
    model, data = env.unwrapped.model, env.unwrapped.data
    physics = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(model, data, physics, mujoco.mjtState.mjSTATE_INTEGRATION)
    return dict(physics=physics, elapsed_steps=env.get_wrapper_attr("_elapsed_steps"),
                np_random=env.unwrapped.np_random.bit_generator.state,
                action_space=env.action_space.np_random.bit_generator.state)


def restore_env_state(env: gym.Env, state: dict) -> None:
    env.reset()  # the wrappers ask for a reset before any step; everything it drew is overwritten below
    mujoco.mj_setState(env.unwrapped.model, env.unwrapped.data, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION)
    env.set_wrapper_attr("_elapsed_steps", state["elapsed_steps"])
    env.unwrapped.np_random.bit_generator.state = state["np_random"]
    env.action_space.np_random.bit_generator.state = state["action_space"]


def save_collection(path: str, state: dict) -> None:
    torch.save(state, path + ".tmp")  # a stop while writing leaves the previous checkpoint whole
    os.replace(path + ".tmp", path)


def actor_policy(actor: Actor, device: torch.device, deterministic: bool):
    def policy(obs):
        with torch.no_grad():
            sampled, _, mean = actor.get_action(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])
        return (mean if deterministic else sampled)[0].cpu().numpy()
    return policy


def evaluate(env: gym.Env, policy, episodes: int, seed: int) -> float:
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, ret = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            ret += float(reward)
            done = terminated or truncated
        returns.append(ret)
    return float(np.mean(returns))


def collect(env: gym.Env, policy, n: int, seed: int) -> dict:
    """Roll out `policy` for exactly n transitions, resetting after every episode end."""
    store = Transitions(n, env.observation_space.shape[0], env.action_space.shape[0])
    obs, _ = env.reset(seed=seed)
    while store.size < n:
        action = policy(obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        store.add(obs, action, reward, next_obs, terminated, truncated)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    return store.data


def complete_episode_returns(data: dict) -> list:
    """Returns of the episodes that end inside `data`; a trailing unfinished episode is left out."""
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    starts = np.concatenate([[0], ends[:-1] + 1])
    return [float(data["rewards"][s:e + 1].sum()) for s, e in zip(starts, ends)]


def close_last_episode(data: dict) -> dict:
    # so that no episode runs across the end of a file (or into the next part of medium-expert)
    if not data["terminals"][-1]:
        data["timeouts"][-1] = True
    return data


def write_hdf5(path: str, data: dict, attrs: dict) -> None:
    # write under a temporary name and rename: a crash never leaves a half-written file under the real name
    tmp = path + ".tmp"
    try:
        with h5py.File(tmp, "w") as f:
            for key, value in data.items():
                # compressed losslessly: the shipped data/ files fit the repository's size budget
                f.create_dataset(key, data=value, compression="gzip", compression_opts=9, shuffle=True)
            f.attrs.update(attrs)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


if __name__ == "__main__":
    args = tyro.cli(Args)
    check_args(args)
    env, eval_env = make_env(args.env_id), make_env(args.env_id)
    data_dir = os.path.expanduser(args.data_dir)
    os.makedirs(data_dir, exist_ok=True)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    # intra-op threads fight any other busy process for the cores: one thread by default
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # tiny values that build up in training's optimizer state slow every GEMM on CPU
    env.action_space.seed(args.seed)
    eval_env.action_space.seed(args.seed + 1)
    device = torch.device("cuda" if args.cuda and torch.cuda.is_available() else "cpu")
    # distinct reset seeds per purpose, so e.g. the reference evaluation never replays a selection episode
    snapshot_seed, reference_seed, collect_seed = args.seed + 10_000, args.seed + 20_000, args.seed + 30_000

    actor = Actor(env).to(device)
    qf, qf_target = TwinQ(env).to(device), TwinQ(env).to(device)
    qf_target.load_state_dict(qf.state_dict())
    q_opt = torch.optim.Adam(qf.parameters(), lr=args.q_lr)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.policy_lr)
    target_entropy = -float(np.prod(env.action_space.shape))
    log_alpha = torch.zeros(1, requires_grad=True, device=device)
    alpha_opt = torch.optim.Adam([log_alpha], lr=args.policy_lr)
    buffer = Transitions(args.total_steps, env.observation_space.shape[0], env.action_space.shape[0])

    snapshots = []  # (env step, snapshot eval return, actor state dict on CPU)
    explore = actor_policy(actor, device, deterministic=False)
    obs, _ = env.reset(seed=args.seed)
    start_time = last_time = time.time()
    identity = {k: v for k, v in vars(args).items() if k not in RUN_IDENTITY_EXCLUDED}
    checkpoint_path = os.path.join(data_dir, f"{d4rl_env_name(args.env_id)}_collection.ckpt")
    first_step, networks = 1, dict(actor=actor, qf=qf, qf_target=qf_target, q_opt=q_opt, actor_opt=actor_opt,
                                   alpha_opt=alpha_opt)
    if args.resume and os.path.exists(checkpoint_path):
        state = torch.load(checkpoint_path, weights_only=False)
        if state["identity"] != identity:
            changed = sorted(k for k in identity if state["identity"].get(k) != identity[k])
            raise SystemExit(f"error: {checkpoint_path}: a stopped collection with other flags ({', '.join(changed)}); "
                             "pass the same flags, --no-resume, or delete the file")
        for name, module in networks.items():
            module.load_state_dict(state[name])
        with torch.no_grad():
            log_alpha.copy_(state["log_alpha"])
        for k, v in state["buffer"].items():
            buffer.data[k][: len(v)] = v
        buffer.size, snapshots, obs = len(state["buffer"]["rewards"]), state["snapshots"], state["obs"]
        first_step = state["step"] + 1
        restore_env_state(env, state["env"])
        random.setstate(state["rng"]["random"])
        np.random.set_state(state["rng"]["numpy"])
        torch.set_rng_state(state["rng"]["torch"])
        start_time, last_time = time.time() - state["wall_time_s"], time.time()  # the interval's SPS: from now
        print(f"resumed {checkpoint_path} at step {state['step']}", flush=True)
    for step in range(first_step, args.total_steps + 1):
        if step <= args.learning_starts:
            action = env.action_space.sample()
        else:
            action = explore(obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, action, reward, next_obs, terminated, truncated)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()

        if step > args.learning_starts:
            q_loss, alpha = sac_update(buffer.sample(args.batch_size, device), actor, qf, qf_target, q_opt,
                                       actor_opt, log_alpha, alpha_opt, target_entropy, args)

        if step % args.snapshot_every == 0 or step == args.total_steps:
            ret = evaluate(eval_env, actor_policy(actor, device, True), args.snapshot_eval_episodes, snapshot_seed)
            snapshots.append((step, ret, {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()}))
            # speed over the last interval: the random warm-up is far faster than training steps
            sps = (step - (snapshots[-2][0] if len(snapshots) > 1 else 0)) / (time.time() - last_time)
            last_time = time.time()
            line = f"step {step}/{args.total_steps} | SPS {sps:.0f} | snapshot eval return {ret:.1f}"
            if step > args.learning_starts:  # before that there are no losses, and the SPS says nothing of training
                line += f" | q_loss {q_loss.item():.2f} | alpha {alpha.item():.3f}"
                line += f" | ETA {(args.total_steps - step) / sps / 60:.1f} min"
            save_collection(checkpoint_path, dict(
                identity=identity, step=step, obs=obs, snapshots=snapshots, log_alpha=log_alpha.detach().cpu(),
                buffer=buffer.first(buffer.size), env=env_state(env), wall_time_s=time.time() - start_time,
                rng=dict(random=random.getstate(), numpy=np.random.get_state(), torch=torch.get_rng_state()),
                **{name: module.state_dict() for name, module in networks.items()}))
            print(line, flush=True)  # after the checkpoint: a stop from here on resumes at this step

    print(f"trained {args.total_steps} steps in {(time.time() - start_time) / 60:.1f} min", flush=True)
    steps = np.array([s[0] for s in snapshots])
    returns = np.array([s[1] for s in snapshots])
    e, m, warning = pick_snapshots(steps, returns, args.learning_starts)
    if warning:
        print(warning, flush=True)

    def load_actor(i):
        policy_actor = Actor(env).to(device)
        policy_actor.load_state_dict(snapshots[i][2])
        return policy_actor

    expert_actor, medium_actor = load_actor(e), load_actor(m)
    random_policy = lambda obs: eval_env.action_space.sample()  # noqa: E731
    random_return = evaluate(eval_env, random_policy, REFERENCE_EPISODES, reference_seed)
    expert_return = evaluate(eval_env, actor_policy(expert_actor, device, True), REFERENCE_EPISODES, reference_seed)
    print(f"random return {random_return:.1f} | medium: step {steps[m]}, snapshot return {returns[m]:.1f} | "
          f"expert: step {steps[e]}, snapshot return {returns[e]:.1f}, re-evaluated {expert_return:.1f}", flush=True)

    medium_data = collect(eval_env, actor_policy(medium_actor, device, False), args.medium_size, collect_seed)
    expert_data = collect(eval_env, actor_policy(expert_actor, device, False), args.expert_size, collect_seed + 1)
    # name -> (transitions, training step of the policy that made them, that policy's return)
    datasets = {
        "random": (collect(eval_env, random_policy, args.random_size, collect_seed + 2), 0, random_return),
        "medium": (medium_data, int(steps[m]), float(returns[m])),
        "medium-replay": (buffer.first(int(steps[m])), int(steps[m]), float(returns[m])),
        "expert": (expert_data, int(steps[e]), float(returns[e])),
    }
    episode_returns = {name: complete_episode_returns(data) for name, (data, _, _) in datasets.items()}
    for data, _, _ in datasets.values():
        close_last_episode(data)
    # concatenated after each part's last episode was closed, so no episode spans the seam
    both = {k: np.concatenate([medium_data[k], expert_data[k]]) for k in medium_data}
    datasets["medium-expert"] = (both, int(steps[e]), float(returns[e]))
    episode_returns["medium-expert"] = episode_returns["medium"] + episode_returns["expert"]

    written = []
    for name in ["random", "medium", "medium-replay", "medium-expert", "expert"]:
        data, policy_steps, policy_return = datasets[name]
        data_return = float(np.mean(episode_returns[name])) if episode_returns[name] else float("nan")
        path = os.path.join(data_dir, d4rl_filename(args.env_id, name))
        write_hdf5(path, data, {
            "env_id": args.env_id, "dataset": name, "seed": args.seed, "sac_total_steps": args.total_steps,
            "policy_env_steps": policy_steps, "policy_return": policy_return, "data_return": data_return,
            "random_return": random_return, "expert_return": expert_return,
            "snapshot_steps": steps, "snapshot_returns": returns, "made_by": "rankirl scripts/make_dataset.py",
        })
        written.append((path, len(data["rewards"]), data_return))
    os.remove(checkpoint_path)  # the datasets are complete: nothing left to resume
    for path, n, data_return in written:
        print(f"{path}  {n} transitions  mean data return {data_return:.1f}")
