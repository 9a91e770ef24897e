"""Convert a dataset to the layout the variants and world_model.py read: D4RL's flat table with next_observations.

    python scripts/to_d4rl.py ~/.minari/datasets/mujoco/hopper/medium-v0/data/main_data.hdf5 data/hopper_medium-v2.hdf5

Reads a Minari main_data.hdf5 (one group per episode, T + 1 observations) or a D4RL-layout file without
next_observations (older D4RL versions), and writes observations, actions, next_observations, terminals, timeouts
(and rewards where the source has them, which training never reads) as float32 / bool, gzip-compressed. In the flat
layout the next row is s' only inside an episode: each episode's last step, whose s' is unknown, is dropped, and the
step before it ends the episode as a timeout. The output is written under a temporary name, then renamed.
"""
import os
from dataclasses import dataclass
from typing import Annotated

import h5py
import numpy as np
import tyro


@dataclass
class Args:
    source: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SOURCE")]
    """a Minari main_data.hdf5, or a D4RL-layout hdf5 without next_observations"""
    target: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="TARGET")]
    """the D4RL-layout hdf5 to write"""


def from_minari(f: h5py.File) -> dict:
    """One group per episode with T + 1 observations -> flat (s, a, s') rows."""
    episodes = [f[k] for k in sorted(f, key=lambda k: int(k.split("_")[-1])) if k.startswith("episode_")]
    missing = [k for k in ("observations", "actions", "terminations", "truncations") if k not in episodes[0]]
    if missing:
        raise SystemExit(f"error: {f.filename}: Minari episode without {', '.join(missing)}")
    table = dict(observations=np.concatenate([e["observations"][:-1] for e in episodes]),
                 next_observations=np.concatenate([e["observations"][1:] for e in episodes]),
                 actions=np.concatenate([e["actions"][:] for e in episodes]),
                 terminals=np.concatenate([e["terminations"][:] for e in episodes]).astype(bool),
                 timeouts=np.concatenate([e["truncations"][:] for e in episodes]).astype(bool))
    if all("rewards" in e for e in episodes):
        table["rewards"] = np.concatenate([e["rewards"][:] for e in episodes])
    ends = np.cumsum([len(e["actions"]) for e in episodes]) - 1
    table["timeouts"][ends] |= ~table["terminals"][ends]  # an episode that ended without terminating was cut short
    return table


def from_d4rl_without_next(f: h5py.File) -> dict:
    """A flat table without s': the next row is s' only inside an episode."""
    missing = [k for k in ("observations", "actions", "terminals", "timeouts") if k not in f]
    if missing:
        raise SystemExit(f"error: {f.filename}: D4RL file without {', '.join(missing)}")
    obs, terminals, timeouts = f["observations"][:], f["terminals"][:].astype(bool), f["timeouts"][:].astype(bool)
    episode_end = np.append((terminals | timeouts)[:-1], True)
    keep = ~episode_end
    table = dict(observations=obs[keep], actions=f["actions"][:][keep],
                 next_observations=np.concatenate([obs[1:], obs[-1:]])[keep],
                 terminals=np.zeros(keep.sum(), bool), timeouts=np.append(episode_end[1:], True)[keep])
    if "rewards" in f:
        table["rewards"] = f["rewards"][:][keep]
    return table


def convert(source: str, target: str) -> int:
    """-> the number of transitions written"""
    if not os.path.isfile(source) or not h5py.is_hdf5(source):
        raise SystemExit(f"error: {source}: no such hdf5 file")
    with h5py.File(source, "r") as f:
        if "next_observations" in f:
            raise SystemExit(f"error: {source}: already D4RL's layout with next_observations; use it as it is")
        if "observations" in f:
            table = from_d4rl_without_next(f)
        elif any(k.startswith("episode_") for k in f):
            table = from_minari(f)
        else:
            raise SystemExit(f"error: {source}: neither D4RL (observations, ...) nor Minari (episode_*) layout")
    os.makedirs(os.path.dirname(os.path.abspath(target)), exist_ok=True)
    with h5py.File(target + ".tmp", "w") as f:
        for key, value in table.items():
            f.create_dataset(key, data=value if value.dtype == bool else value.astype(np.float32), compression="gzip",
                             compression_opts=9, shuffle=True)
    os.replace(target + ".tmp", target)
    return len(table["observations"])


if __name__ == "__main__":
    args = tyro.cli(Args, description=__doc__.splitlines()[0])
    print(f"{args.target}: {convert(args.source, args.target)} transitions")
