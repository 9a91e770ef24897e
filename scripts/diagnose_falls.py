"""Where a run's policy falls in the real env, and what its world model, penalty and critic say there.

    python scripts/diagnose_falls.py docs/grids/paper/walker2d-medium-replay__rankirl_ml__2__* --json falls.json

For a finished run (its `args.json` and `checkpoint.pt`): the policy's deterministic episodes in the real env, as
the variant evaluates it (episode i reset with seed + i). For each episode that ends by a fall (a termination, not
the time limit), at a few steps t before the fall T:
- `dist_data`, `dist_expert`: the distance from the state to its nearest neighbour among the dataset's states and
  the expert's, each dimension scaled by the dataset's standard deviation, against the same distance between D's
  own states (`D to D`): how far the policy has left what it was trained on;
- `penalty`: U(s, a) as the run computes it; `disagreement`: the members' spread of predicted means, the epistemic
  part alone (the mean over dimensions of the std across members); each against its median on D;
- `q`: min of the twin critics at (s, pi(s));
- `model_ends`: from the real state k steps before the fall, the share of the policy's branches in the world model
  that end within k + 10 steps, and the step at which they end on average: does the model see the fall coming?
Then, from the real start states, long episodes of the policy in the world model (`--model-horizon`): where the
model's own episodes end. This reads the true env, so it is a diagnosis of a finished run, never part of training.
"""

import importlib.util
import json
import os
from dataclasses import dataclass
from typing import List, Optional

import gymnasium as gym
import numpy as np
import torch
import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BEFORE = (100, 40, 20, 5)  # steps before the fall at which the states are probed
BRANCH_LEADS = (5, 10, 20, 40)  # steps before the fall from which model branches start


@dataclass
class Args:
    run_dirs: tyro.conf.Positional[List[str]]
    """finished runs (each with args.json and checkpoint.pt)"""
    episodes: int = 10
    """real episodes per run"""
    branches: int = 100
    """model branches from each probed state, and model episodes from each real start state"""
    model_horizon: int = 1000
    """length of the model episodes from the real start states"""
    reference_states: int = 100000
    """states of D (and of the expert's file) the distances and the medians on D are taken over"""
    json: Optional[str] = None
    """write the figures here as JSON"""
    seed: int = 0
    """seed of the model's sampling and of the reference states"""


def load_variant(name: str):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def diagnose(run_dir: str, args: Args) -> dict:
    for name in ("args.json", "checkpoint.pt"):
        if not os.path.isfile(os.path.join(run_dir, name)):
            raise SystemExit(f"error: {run_dir}: no {name}; pass the directory of a finished run")
    with open(os.path.join(run_dir, "args.json")) as f:
        flags = json.load(f)
    v = load_variant(flags["exp_name"])
    checkpoint = torch.load(os.path.join(run_dir, "checkpoint.pt"), map_location="cpu", weights_only=False)
    env = gym.make(flags["eval_env_id"])
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    actor, qf = v.Actor(obs_dim, act_dim), v.TwinQ(obs_dim, act_dim)
    actor.load_state_dict(checkpoint["actor"])
    qf.load_state_dict(checkpoint["qf"])
    dataset_path = v.find_dataset(flags["env"], flags["dataset"], flags["data_dir"], flags["dataset_path"])
    model = v.load_world_model(flags["world_model_path"], flags["env"], obs_dim, act_dim, "cpu", dataset_path,
                               flags["penalty_members"])
    done_fn = v.TERMINATION_FNS[flags["env"]]
    expert_path = v.find_dataset(flags["env"], "expert", flags["data_dir"], flags["expert_dataset_path"])

    rng = np.random.default_rng(args.seed)
    data = v.load_dataset(dataset_path, flags["eval_env_id"])
    rows = rng.choice(len(data["observations"]), min(args.reference_states, len(data["observations"])), replace=False)
    data_obs, data_act = torch.as_tensor(data["observations"][rows]), torch.as_tensor(data["actions"][rows])
    expert_obs = torch.as_tensor(v.load_dataset(expert_path, flags["eval_env_id"])["observations"])
    expert_obs = expert_obs[rng.choice(len(expert_obs), min(args.reference_states, len(expert_obs)), replace=False)]
    scale = data_obs.std(0).clamp_min(1e-6)

    def nearest(states, reference):  # [n, d] -> [n], excluding a state's own copy in the reference
        distances = torch.cdist(states / scale, reference / scale)
        return distances.masked_fill(distances == 0, float("inf")).min(1).values

    def disagreement(obs, act):  # in chunks, as model_step: the ensemble's activations on all of D would not fit
        with torch.no_grad():
            means = [model(o, a)[0] for o, a in zip(obs.split(4096), act.split(4096))]
        return torch.cat(means, dim=1).std(0).mean(-1)

    torch.manual_seed(args.seed)
    on_data = dict(penalty=float(v.model_step(model, data_obs, data_act, flags["penalty"])[1].median()),
                   disagreement=float(disagreement(data_obs, data_act).median()),
                   dist_data=float(nearest(data_obs[:500], data_obs).median()))
    episodes, starts = [], []
    for i in range(args.episodes):
        obs, _ = env.reset(seed=flags["seed"] + i)
        starts.append(obs)
        states, actions, terminated, truncated = [], [], False, False
        while not (terminated or truncated):
            with torch.no_grad():
                action = actor.act(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
            states.append(obs)
            actions.append(action)
            obs, _, terminated, truncated, _ = env.step(action)
        episode = dict(length=len(states), fell=bool(terminated))
        if terminated:
            states = torch.as_tensor(np.array(states), dtype=torch.float32)
            actions = torch.as_tensor(np.array(actions), dtype=torch.float32)
            length = len(states)
            labelled = [(label, t) for label, t in [("t = 50", 50)] + [(f"T - {k}", length - k) for k in BEFORE]
                        if 0 <= t < length]
            steps = [t for _, t in labelled]
            with torch.no_grad():
                q = qf(states[steps], actor.act(states[steps])).min(0).values
            _, penalty = v.model_step(model, states[steps], actions[steps], flags["penalty"])
            episode["probes"] = [dict(at=label, t=t, before_fall=length - t, dist_data=float(dd), dist_expert=float(de),
                                      penalty=float(u), disagreement=float(g), q=float(qv))
                                 for (label, t), dd, de, u, g, qv in zip(labelled, nearest(states[steps], data_obs),
                                                                nearest(states[steps], expert_obs), penalty,
                                                                disagreement(states[steps], actions[steps]), q)]
            episode["model_ends"] = []
            for k in (k for k in BRANCH_LEADS if k <= length):
                branch = v.rollout(actor, model, states[length - k].expand(args.branches, -1).contiguous(), k + 10,
                                   done_fn, flags["penalty"])
                ended = branch["dones"].any(1)
                end_step = branch["mask"].float().sum(1)[ended].mean() if ended.any() else torch.tensor(float("nan"))
                episode["model_ends"].append(dict(before_fall=k, ended=float(ended.float().mean()),
                                                  mean_end_step=float(end_step)))
        episodes.append(episode)
    env.close()
    start_states = torch.as_tensor(np.array(starts), dtype=torch.float32).repeat_interleave(args.branches, 0)
    long = v.rollout(actor, model, start_states, args.model_horizon, done_fn, flags["penalty"])
    model_lengths = long["mask"].float().sum(1)
    return dict(run_dir=run_dir, iteration=checkpoint["iteration"], on_data=on_data, episodes=episodes,
                model_episodes=dict(horizon=args.model_horizon, ended=float(long["dones"].any(1).float().mean()),
                                    median_length=float(model_lengths.median()),
                                    quartiles=[float(model_lengths.quantile(q)) for q in (0.25, 0.75)]))


def report(result: dict) -> None:
    episodes, on_data = result["episodes"], result["on_data"]
    falls = [e for e in episodes if e["fell"]]
    print(f"{os.path.basename(result['run_dir'].rstrip('/'))} (iteration {result['iteration']}): real episode lengths "
          f"{sorted(e['length'] for e in episodes)}, {len(falls)} of {len(episodes)} fell")
    print(f"  on D: penalty median {on_data['penalty']:.3f}, disagreement median {on_data['disagreement']:.4f}, "
          f"D to D {on_data['dist_data']:.2f}")
    for at in ["t = 50"] + [f"T - {k}" for k in BEFORE]:
        probes = [p for e in falls for p in e["probes"] if p["at"] == at]
        if probes:
            print(f"  {at:>7}: " + ", ".join(f"{k} {np.median([p[k] for p in probes]):.3g}"
                                           for k in ("dist_data", "dist_expert", "penalty", "disagreement", "q")))
    for lead in BRANCH_LEADS:
        ends = [m for e in falls for m in e["model_ends"] if m["before_fall"] == lead]
        if ends:
            print(f"  model branches from T - {lead}: {np.mean([m['ended'] for m in ends]):.2f} end, on average at "
                  f"step {np.nanmean([m['mean_end_step'] for m in ends]):.1f}")
    model = result["model_episodes"]
    print(f"  model episodes of {model['horizon']} steps from the real starts: {model['ended']:.2f} end, median "
          f"length {model['median_length']:.0f} (quartiles {model['quartiles'][0]:.0f}-{model['quartiles'][1]:.0f})")


if __name__ == "__main__":
    args = tyro.cli(Args)
    results = [diagnose(run_dir, args) for run_dir in args.run_dirs]
    for result in results:
        report(result)
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump(results, f, indent=1)
        os.replace(args.json + ".tmp", args.json)
