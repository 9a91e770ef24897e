"""Small D4RL- and Minari-layout files made from short gymnasium rollouts, so no test needs a download."""

import importlib.util
import os
import sys

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Tiny tensors on 2 shared cores: a second thread only waits for the first (and stalls when another job runs)
torch.set_num_threads(1)
ONE_THREAD = {**os.environ, "OMP_NUM_THREADS": "1"}


def pytest_configure(config):
    # the v4 envs match D4RL's data (same dims and alive bonus); gymnasium's nudge towards v5 is noise here
    config.addinivalue_line("filterwarnings", "ignore:.*is out of date.*:DeprecationWarning")


def load_script(name: str):
    """Import a top-level script by path (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def one_line_error(excinfo, *needles):
    """A SystemExit's message: one line, starting "error: ", holding every needle."""
    message = str(excinfo.value)
    assert "\n" not in message and message.startswith("error: "), message
    for needle in needles:
        assert needle in message, (needle, message)


def collect_episodes(env_id: str, num_steps: int, seed: int, policy=None, max_episode_steps=None):
    """Episodes of a policy (default: uniform random), as lists of (obs, act, next_obs, reward, terminated,
    truncated)."""
    env = gym.make(env_id, max_episode_steps=max_episode_steps)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    episodes, steps = [], 0
    while steps < num_steps:
        obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
        episode = []
        while True:
            act = env.action_space.sample() if policy is None else policy(obs)
            next_obs, reward, terminated, truncated, _ = env.step(act)
            episode.append((obs, act, next_obs, reward, terminated, truncated))
            steps += 1
            obs = next_obs
            if terminated or truncated or steps >= num_steps:
                break
        episodes.append(episode)
    return episodes


def write_d4rl(path, episodes, nan_rewards=True, with_next_observations=True):
    """D4RL layout: one flat table; the last step of an episode cut short is a timeout."""
    rows = [step for episode in episodes for step in episode]
    obs, act, next_obs, reward, terminated, truncated = (np.array(x) for x in zip(*rows))
    ends = np.cumsum([len(e) for e in episodes]) - 1
    timeouts = np.zeros(len(rows), bool)
    timeouts[ends] = ~terminated[ends]
    with h5py.File(path, "w") as f:
        f["observations"] = obs.astype(np.float32)
        f["actions"] = act.astype(np.float32)
        if with_next_observations:
            f["next_observations"] = next_obs.astype(np.float32)
        f["rewards"] = np.full(len(rows), np.nan, np.float32) if nan_rewards else reward.astype(np.float32)
        f["terminals"] = terminated
        f["timeouts"] = timeouts
    return path


def write_minari(path, episodes):
    """Minari layout: a group per episode with T + 1 observations; the true rewards (training never reads them)."""
    with h5py.File(path, "w") as f:
        for i, episode in enumerate(episodes):
            obs, act, next_obs, reward, terminated, truncated = (np.array(x) for x in zip(*episode))
            g = f.create_group(f"episode_{i}")
            g["observations"] = np.concatenate([obs, next_obs[-1:]])
            g["actions"] = act
            g["rewards"] = reward
            g["terminations"] = terminated
            g["truncations"] = truncated
    return path


@pytest.fixture(scope="session")
def hopper_episodes():
    return collect_episodes("Hopper-v4", 4000, seed=0)


@pytest.fixture(scope="session")
def hopper_file(tmp_path_factory, hopper_episodes):
    return str(write_d4rl(tmp_path_factory.mktemp("data") / "hopper_medium_replay-v2.hdf5", hopper_episodes))


@pytest.fixture(scope="session")
def hopper_expert_file(tmp_path_factory):
    """Stand-in 'expert': a fixed hopping-ish open-loop policy, episodes long enough to split into trajectories."""
    rng = np.random.default_rng(1)
    episodes = collect_episodes("Hopper-v4", 600, seed=1, policy=lambda o: np.clip(0.3 * rng.standard_normal(3), -1, 1))
    return str(write_d4rl(tmp_path_factory.mktemp("expert") / "hopper_expert-v2.hdf5", episodes))
