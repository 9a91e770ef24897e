import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import ROOT, load_script, one_line_error, write_d4rl, write_minari

wm = load_script("world_model")
to_d4rl = load_script("scripts/to_d4rl")
KEYS = ("observations", "actions", "next_observations", "terminals", "timeouts")


def test_minari_converts_to_the_d4rl_table(tmp_path, hopper_episodes):
    d4rl = wm.load_dataset(str(write_d4rl(tmp_path / "d.hdf5", hopper_episodes)), "Hopper-v4")
    source = write_minari(tmp_path / "main_data.hdf5", hopper_episodes)
    run = subprocess.run([sys.executable, "scripts/to_d4rl.py", str(source), str(tmp_path / "out" / "c.hdf5")],
                         cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert f"{len(d4rl['observations'])} transitions" in run.stdout
    converted = wm.load_dataset(str(tmp_path / "out" / "c.hdf5"), "Hopper-v4")
    for key in KEYS:
        np.testing.assert_array_equal(converted[key], d4rl[key], err_msg=key)
    assert not (tmp_path / "out" / "c.hdf5.tmp").exists()
    with h5py.File(tmp_path / "out" / "c.hdf5") as f:
        rewards = np.concatenate([[step[3] for step in episode] for episode in hopper_episodes])
        np.testing.assert_array_equal(f["rewards"][:], rewards.astype(np.float32))  # carried over, never read


def test_without_next_observations_the_next_row_is_s_prime_inside_an_episode(tmp_path, hopper_episodes):
    source = write_d4rl(tmp_path / "no_next.hdf5", hopper_episodes, with_next_observations=False)
    to_d4rl.convert(str(source), str(tmp_path / "c.hdf5"))
    data = wm.load_dataset(str(tmp_path / "c.hdf5"), "Hopper-v4")
    full = wm.load_dataset(str(write_d4rl(tmp_path / "next.hdf5", hopper_episodes)), "Hopper-v4")
    # the last step of each episode has no known s' and is dropped; the rest match the true next states
    assert len(data["observations"]) == len(full["observations"]) - len(hopper_episodes)
    keep = ~(full["terminals"] | full["timeouts"])
    np.testing.assert_array_equal(data["next_observations"], full["next_observations"][keep])
    np.testing.assert_array_equal(data["observations"], full["observations"][keep])
    # episode boundaries survive, now on the step before the dropped one
    ends = np.flatnonzero(data["timeouts"])
    assert len(ends) == sum(len(e) > 1 for e in hopper_episodes)
    assert not np.allclose(data["next_observations"][ends[0]], data["observations"][ends[0] + 1])


def test_a_last_row_without_an_end_flag_is_dropped(tmp_path, hopper_episodes):
    episodes = hopper_episodes[:5]
    path = write_d4rl(tmp_path / "x.hdf5", episodes, with_next_observations=False)
    with h5py.File(path, "r+") as f:  # the file stops mid-episode: its last step has no known s'
        f["terminals"][-1], f["timeouts"][-1] = False, False
    to_d4rl.convert(str(path), str(tmp_path / "c.hdf5"))
    data = wm.load_dataset(str(tmp_path / "c.hdf5"), "Hopper-v4")
    assert len(data["observations"]) == sum(len(e) for e in episodes) - len(episodes)


def test_bad_sources_give_one_line_errors(tmp_path, hopper_file):
    with h5py.File(tmp_path / "minari.hdf5", "w") as f:
        f["episode_0/observations"] = np.zeros((3, 11), np.float32)
        f["episode_0/actions"] = np.zeros((2, 3), np.float32)
    with h5py.File(tmp_path / "neither.hdf5", "w") as f:
        f["something"] = np.zeros(3)
    (tmp_path / "text.hdf5").write_text("not hdf5")
    cases = [(tmp_path / "minari.hdf5", "Minari episode without terminations, truncations"),
             (tmp_path / "neither.hdf5", "neither D4RL", "Minari"), (tmp_path / "text.hdf5", "no such hdf5 file"),
             (hopper_file, "already D4RL's layout")]
    for source, *needles in cases:
        with pytest.raises(SystemExit) as e:
            to_d4rl.convert(str(source), str(tmp_path / "out.hdf5"))
        one_line_error(e, *needles)
        assert str(e.value).startswith(f"error: {source}")
    assert not (tmp_path / "out.hdf5").exists() and not (tmp_path / "out.hdf5.tmp").exists()
