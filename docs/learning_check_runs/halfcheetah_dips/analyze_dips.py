"""What the HalfCheetah evaluation dips are: a diagnosis of runs resumed with `--eval-every 1` and a snapshot of the
actor and reward net saved after every iteration, by one line added to a copy of the variant's loop after its
tensorboard writes:
    torch.save(dict(actor=actor.state_dict(), reward_net=reward_net.state_dict()),
               os.path.join(run_dir, f"snap_{iteration}.pt"))

Steps the true env, which training never does (and reads no dataset rewards): a diagnosis, not part of the method.
Per iteration: the score of the run's own 10-episode evaluation (progress.csv), what the policy does in its first
evaluation episode (forward velocity, steps on its back), the learned reward on those real steps, on the dataset's
flipped and upright states and on the expert's, and the reward update's expert and agent means from the run's
tensorboard log. Then: do the reward update's numbers at a dip's first iteration differ from calm iterations?

python docs/learning_check_runs/halfcheetah_dips/analyze_dips.py --variant rankirl_rank.py --run-dir RUN \
    --data-dir DATA --random-return -268.8 --expert-return 4995.4 --out RUN/dips.json
"""
import argparse
import glob
import importlib.util
import json
import os
import sys

import gymnasium as gym
import numpy as np
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

p = argparse.ArgumentParser()
p.add_argument("--variant", required=True)
p.add_argument("--run-dir", required=True)
p.add_argument("--data-dir", required=True)
p.add_argument("--random-return", type=float, required=True)
p.add_argument("--expert-return", type=float, required=True)
p.add_argument("--dip-score", type=float, default=40.0, help="an evaluation under this score is a dip")
p.add_argument("--out", required=True)
args = p.parse_args()
torch.set_num_threads(1)
spec = importlib.util.spec_from_file_location("variant", args.variant)
v = importlib.util.module_from_spec(spec)
sys.modules["variant"] = v
spec.loader.exec_module(v)

FLIPPED = 1.5  # |torso pitch| (obs[1], rad) beyond which the cheetah is on its back
datasets = {name: v.load_dataset(path, "HalfCheetah-v4") for name in ("medium_replay", "medium", "expert")
            if os.path.exists(path := os.path.join(args.data_dir, f"halfcheetah_{name}-v2.hdf5"))}
data, expert = datasets["medium_replay"], datasets["expert"]
data_sa = torch.as_tensor(np.concatenate([data["observations"], data["actions"]], -1))
data_flipped = torch.as_tensor(np.abs(data["observations"][:, 1]) > FLIPPED)
expert_sa = torch.as_tensor(np.concatenate([expert["observations"], expert["actions"]], -1))
seed = json.load(open(os.path.join(args.run_dir, "args.json")))["seed"]
env = gym.make("HalfCheetah-v4")
resets = np.array([env.reset(seed=seed + i)[0] for i in range(10)])  # the evaluation's start states
for name, dataset in datasets.items():
    states = dataset["observations"]
    to_reset = np.linalg.norm(states[:, None] - resets[None], axis=-1).min(1)
    print(f"{name}: {len(states)} states, {(np.abs(states[:, 1]) > FLIPPED).mean():.3f} on their back, "
          f"{(to_reset < 1).mean():.4f} within 1 of a reset state, {(to_reset < 2).mean():.4f} within 2")

actor, reward_net = v.Actor(17, 6), v.RewardNet(17, 6).eval()
rows = [r.split(",") for r in open(os.path.join(args.run_dir, "progress.csv")).read().split()[1:]]
score = {int(r[0]): 100 * (float(r[3]) - args.random_return) / (args.expert_return - args.random_return) for r in rows}
events = EventAccumulator(args.run_dir)
events.Reload()
logged = {k: {e.step: e.value for e in events.Scalars(k)} for k in ("reward/expert_mean", "reward/agent_mean")}
table = []
snapshots = {int(path.split("_")[-1][:-3]): path for path in glob.glob(os.path.join(args.run_dir, "snap_*.pt"))}
for iteration, path in sorted(snapshots.items()):
    snap = torch.load(path, weights_only=True)
    actor.load_state_dict(snap["actor"])
    reward_net.load_state_dict(snap["reward_net"])
    obs, _ = env.reset(seed=seed)  # the evaluation's first episode
    states, actions = [], []
    for _ in range(1000):
        with torch.no_grad():
            action = actor.act(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
        states.append(obs)
        actions.append(action)
        obs, *_ = env.step(action)
    states, actions = torch.as_tensor(np.array(states), dtype=torch.float32), torch.as_tensor(np.array(actions))
    flipped = states[:, 1].abs() > FLIPPED
    with torch.no_grad():
        r_episode = reward_net(torch.cat([states, actions], -1))
        r_data = reward_net(data_sa)
        r_expert = reward_net(expert_sa).mean()
    table.append(dict(
        iteration=iteration, score=score.get(iteration), forward_velocity=float(states[:, 8].mean()),
        on_back=float(flipped.float().mean()),
        first_step_on_back=int(flipped.float().argmax()) if flipped.any() else None,
        r_episode_upright=float(r_episode[~flipped].mean()) if (~flipped).any() else None,
        r_episode_on_back=float(r_episode[flipped].mean()) if flipped.any() else None,
        r_data_upright=float(r_data[~data_flipped].mean()), r_data_on_back=float(r_data[data_flipped].mean()),
        r_expert=float(r_expert), update_expert_mean=logged["reward/expert_mean"][iteration],
        update_agent_mean=logged["reward/agent_mean"][iteration]))
    print(" ".join(f"{k} {x:.2f}" if isinstance(x, float) else f"{k} {x}" for k, x in table[-1].items()), flush=True)


def auc(positives, negatives):
    """P(a positive's value > a negative's), ties halved"""
    a, b = np.array(positives)[:, None], np.array(negatives)[None]
    return float((a > b).mean() + 0.5 * (a == b).mean())


by_iteration = {row["iteration"]: row for row in table}
dip = {i: row["score"] < args.dip_score for i, row in by_iteration.items()}
onsets = [i for i in by_iteration if dip[i] and (i - 1) in dip and not dip[i - 1]]
calm = [i for i in by_iteration if not dip[i] and (i - 1) in dip and not dip[i - 1]]
gap = {i: row["update_expert_mean"] - row["update_agent_mean"] for i, row in by_iteration.items()}
summary = dict(dips=[i for i in by_iteration if dip[i]], onsets=onsets, calm=calm,
               gap_at_onsets=float(np.mean([gap[i] for i in onsets])) if onsets else None,
               gap_before_onsets=float(np.mean([gap[i - 1] for i in onsets])) if onsets else None,
               gap_calm=float(np.mean([gap[i] for i in calm])) if calm else None,
               gap_auc=auc([gap[i] for i in onsets], [gap[i] for i in calm]) if onsets else None)
print(json.dumps(summary))
with open(args.out + ".tmp", "w") as f:
    json.dump(dict(summary=summary, iterations=table), f, indent=1)
os.replace(args.out + ".tmp", args.out)
