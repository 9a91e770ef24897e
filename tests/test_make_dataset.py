"""Tests for scripts/make_dataset.py: one tiny end-to-end run (shared by the tests below) plus unit tests."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "make_dataset.py"
DATASETS = ["random", "medium", "medium-replay", "medium-expert", "expert"]
SIZES = {"random": 600, "medium": 700, "expert": 800}
TOTAL_STEPS = 2000


def load_script():
    spec = importlib.util.spec_from_file_location("make_dataset", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


md = load_script()


def run_script(*flags, env=None):
    return subprocess.run([sys.executable, str(SCRIPT), *flags], capture_output=True, text=True,
                          cwd=ROOT, timeout=300, env=env)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("d4rl") / "not" / "yet"  # the script must create it
    proc = run_script(
        "--env-id", "Hopper-v4", "--total-steps", str(TOTAL_STEPS), "--learning-starts", "500",
        "--snapshot-every", "250", "--snapshot-eval-episodes", "2", "--random-size", str(SIZES["random"]),
        "--medium-size", str(SIZES["medium"]), "--expert-size", str(SIZES["expert"]),
        "--data-dir", str(data_dir), "--seed", "3",
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    files = {}
    for name in DATASETS:
        with h5py.File(data_dir / md.d4rl_filename("Hopper-v4", name), "r") as f:
            files[name] = ({k: f[k][()] for k in f.keys()}, dict(f.attrs))
    return data_dir, proc.stdout, files


def test_files_have_d4rl_names_and_no_leftovers(made):
    data_dir, stdout, _ = made
    expected = {"hopper_random-v2.hdf5", "hopper_medium-v2.hdf5", "hopper_medium_replay-v2.hdf5",
                "hopper_medium_expert-v2.hdf5", "hopper_expert-v2.hdf5"}
    assert set(os.listdir(data_dir)) == expected
    # the run ends with one summary line per file
    last = stdout.strip().splitlines()[-5:]
    assert sorted(line.split()[0] for line in last) == sorted(str(data_dir / n) for n in expected)


def test_keys_dtypes_shapes(made):
    *_, files = made
    for name, (data, _) in files.items():
        n = len(data["rewards"])
        assert set(data) == {"observations", "actions", "next_observations", "rewards", "terminals", "timeouts"}
        assert data["observations"].shape == data["next_observations"].shape == (n, 11)
        assert data["actions"].shape == (n, 3)
        assert data["rewards"].shape == data["terminals"].shape == data["timeouts"].shape == (n,)
        for key in ["observations", "actions", "next_observations", "rewards"]:
            assert data[key].dtype == np.float32, (name, key)
            assert np.isfinite(data[key]).all(), (name, key)
        assert data["terminals"].dtype == data["timeouts"].dtype == np.bool_
        assert np.abs(data["actions"]).max() <= 1.0 + 1e-6
        # an episode end is a termination or a timeout, never both; the file never ends mid-episode
        assert not (data["terminals"] & data["timeouts"]).any()
        assert data["terminals"][-1] or data["timeouts"][-1]


def test_sizes(made):
    *_, files = made
    for name in ["random", "medium", "expert"]:
        assert len(files[name][0]["rewards"]) == SIZES[name]
    assert len(files["medium-expert"][0]["rewards"]) == SIZES["medium"] + SIZES["expert"]
    replay, replay_attrs = files["medium-replay"]
    assert len(replay["rewards"]) == replay_attrs["policy_env_steps"] > 0


def test_next_observations_follow_within_episodes(made):
    *_, files = made
    for name, (data, _) in files.items():
        inside = ~(data["terminals"] | data["timeouts"])[:-1]
        assert inside.sum() > 0
        np.testing.assert_array_equal(data["next_observations"][:-1][inside], data["observations"][1:][inside],
                                      err_msg=name)
        # and across an episode end the next row starts a fresh episode, not the old one's successor
        ends = ~inside
        assert (data["next_observations"][:-1][ends] != data["observations"][1:][ends]).any(axis=1).all()


def test_timeouts_come_from_the_time_limit(made):
    *_, files = made
    for name, (data, _) in files.items():
        ends = np.flatnonzero(data["terminals"] | data["timeouts"])
        lengths = np.diff(np.concatenate([[-1], ends]))
        assert lengths.max() <= 1000, name
        # a timeout is a full-length (1000-step) episode, except where a part was closed: the file's
        # last row, and in medium-expert the last row of the medium part
        closed = {len(data["rewards"]) - 1} | ({SIZES["medium"] - 1} if name == "medium-expert" else set())
        assert all(length == 1000 for end, length in zip(ends, lengths)
                   if data["timeouts"][end] and end not in closed), name


def test_collect_marks_time_limits_as_timeouts():
    # the fixture's episodes all fall long before 1000 steps, so the time limit is checked here on a 50-step one
    import gymnasium as gym
    env = gym.make("HalfCheetah-v4", max_episode_steps=50)  # never terminates: every episode end is the time limit
    data = md.collect(env, lambda obs: env.action_space.sample(), 120, seed=0)
    assert np.flatnonzero(data["timeouts"]).tolist() == [49, 99] and not data["terminals"].any()
    # after a time limit the env was reset: the next row starts a new episode
    assert not np.allclose(data["next_observations"][49], data["observations"][50])


def test_attrs(made):
    *_, files = made
    first_attrs = files["random"][1]
    for name, (data, attrs) in files.items():
        for key in ["env_id", "dataset", "seed", "sac_total_steps", "policy_env_steps", "policy_return",
                    "data_return", "random_return", "expert_return", "made_by"]:
            assert key in attrs, (name, key)
        assert attrs["env_id"] == "Hopper-v4"
        assert attrs["dataset"] == name
        assert attrs["seed"] == 3
        assert attrs["sac_total_steps"] == TOTAL_STEPS
        assert attrs["made_by"] == "rankirl scripts/make_dataset.py"
        assert np.isfinite(attrs["data_return"])
        # the same normalization constants in every file
        assert attrs["random_return"] == first_attrs["random_return"]
        assert attrs["expert_return"] == first_attrs["expert_return"]
    assert files["random"][1]["policy_env_steps"] == 0
    assert files["random"][1]["policy_return"] == files["random"][1]["random_return"]
    assert files["medium-replay"][1]["policy_return"] == files["medium"][1]["policy_return"]
    assert files["medium-replay"][1]["policy_env_steps"] == files["medium"][1]["policy_env_steps"]
    # Hopper pays ~1 per step alive; a random hopper falls within a few dozen steps
    assert 0 < first_attrs["random_return"] < 100


def test_policy_selection_rule(made):
    """What the selection rule guarantees, checked against the recorded snapshot curve.

    random <= medium <= expert_return is NOT guaranteed with a tiny budget (the medium snapshot may be
    worse than random, and expert_return is an independent re-evaluation); what is guaranteed: the expert
    is the best snapshot, medium comes no later than it, scores no higher, and is the earlier snapshot
    closest to a third of the expert's return."""
    *_, files = made
    medium, expert = files["medium"][1], files["expert"][1]
    steps, returns = expert["snapshot_steps"], expert["snapshot_returns"]
    np.testing.assert_array_equal(steps, np.r_[250:TOTAL_STEPS + 1:250])
    e = int(np.argmax(returns))
    assert expert["policy_env_steps"] == steps[e] and expert["policy_return"] == returns[e]
    assert medium["policy_env_steps"] <= expert["policy_env_steps"]
    assert medium["policy_return"] <= expert["policy_return"]
    assert e > 0  # this seed's best snapshot is not the first, so the medium rule below is checked
    assert medium["policy_env_steps"] < expert["policy_env_steps"]
    distance = np.abs(returns[:e] - returns[e] / 3)
    m = int(np.flatnonzero(steps == medium["policy_env_steps"])[0])
    assert medium["policy_return"] == returns[m]
    assert distance[m] == distance.min()
    # medium-expert is labelled with the expert policy and holds medium's rows, then expert's
    me_data, me_attrs = files["medium-expert"]
    assert me_attrs["policy_env_steps"] == expert["policy_env_steps"]
    np.testing.assert_array_equal(me_data["observations"][:SIZES["medium"]], files["medium"][0]["observations"])
    np.testing.assert_array_equal(me_data["rewards"][SIZES["medium"]:], files["expert"][0]["rewards"])


def test_pick_snapshots_and_its_warnings():
    steps = np.array([100, 200, 300, 400, 500])
    # the expert is the best; medium the earlier snapshot nearest a third of it (30), not the nearest after it
    e, m, warning = md.pick_snapshots(steps, np.array([0.0, 25.0, 50.0, 90.0, 31.0]), learning_starts=100)
    assert (e, m, warning) == (3, 1, None)
    # a best first snapshot: medium = expert, said
    e, m, warning = md.pick_snapshots(steps, np.array([9.0, 5.0, 1.0, 2.0, 3.0]), learning_starts=100)
    assert (e, m) == (0, 0) and warning.startswith("warning: the first snapshot is the best one")
    # a medium from before training began (step <= --learning-starts): untrained, said with its step
    e, m, warning = md.pick_snapshots(steps, np.array([30.0, 20.0, 50.0, 90.0, 31.0]), learning_starts=200)
    assert (e, m) == (3, 0)
    assert warning.startswith("warning: the medium snapshot (step 100) is from before training began "
                              "(--learning-starts 200)")
    assert "(step 100)" in md.pick_snapshots(steps, np.array([30.0, 20.0, 50.0, 90.0, 31.0]), learning_starts=100)[2]
    assert md.pick_snapshots(steps, np.array([30.0, 20.0, 50.0, 90.0, 31.0]), learning_starts=99)[2] is None


@pytest.mark.parametrize("flags, fragment", [
    (["--random-size", "0"], "--random-size"),
    (["--total-steps", "-5"], "--total-steps"),
    (["--total-steps", "100", "--learning-starts", "100"], "--learning-starts"),
    (["--total-steps", "100", "--learning-starts", "10", "--snapshot-every", "101"], "--snapshot-every"),
    (["--env-id", "NoSuchEnv-v0"], "NoSuchEnv-v0"),
    (["--env-id", "CartPole-v1"], "Box"),
])
def test_bad_flags_give_a_one_line_error(flags, fragment, tmp_path):
    proc = run_script(*flags, "--data-dir", str(tmp_path / "out"))
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and fragment in errors[0], proc.stderr
    assert not (tmp_path / "out").exists() or not os.listdir(tmp_path / "out")


def test_every_count_flag_must_be_positive():
    for flag in ["total_steps", "snapshot_every", "snapshot_eval_episodes", "random_size", "medium_size", "expert_size",
                 "batch_size", "threads"]:
        with pytest.raises(SystemExit, match=f"^error: --{flag.replace('_', '-')} must be > 0, got 0$"):
            md.check_args(md.Args(**{flag: 0}))
    md.check_args(md.Args())  # the defaults pass


def test_help_lists_flags():
    proc = run_script("--help")
    assert proc.returncode == 0
    for flag in ["--env-id", "--data-dir", "--total-steps", "--learning-starts", "--snapshot-every",
                 "--snapshot-eval-episodes", "--random-size", "--medium-size", "--expert-size", "--cuda"]:
        assert flag in proc.stdout


def test_data_dir_default(monkeypatch):
    monkeypatch.setenv("D4RL_DATASET_DIR", "/somewhere/d4rl")
    assert load_script().Args().data_dir == "/somewhere/d4rl"
    monkeypatch.delenv("D4RL_DATASET_DIR")
    assert load_script().Args().data_dir == "~/.d4rl/datasets"


@pytest.mark.parametrize("env_id, dataset, expected", [
    ("Hopper-v4", "medium-replay", "hopper_medium_replay-v2.hdf5"),
    ("HalfCheetah-v5", "medium-expert", "halfcheetah_medium_expert-v2.hdf5"),
    ("Walker2d-v4", "random", "walker2d_random-v2.hdf5"),
    ("Ant-v4", "expert", "ant_expert-v2.hdf5"),
    ("InvertedPendulum-v5", "medium", "invertedpendulum_medium-v2.hdf5"),
])
def test_d4rl_filename(env_id, dataset, expected):
    assert md.d4rl_filename(env_id, dataset) == expected


def test_episode_bookkeeping():
    data = {"rewards": np.array([1, 2, 3, 4, 5, 6], np.float32),
            "terminals": np.array([0, 1, 0, 0, 0, 0], bool),
            "timeouts": np.array([0, 0, 0, 1, 0, 0], bool)}
    # the unfinished episode at the end (rewards 5, 6) is not a complete episode
    assert md.complete_episode_returns(data) == [3.0, 7.0]
    md.close_last_episode(data)
    assert data["timeouts"][-1] and not data["terminals"][-1]
    data["terminals"][-1], data["timeouts"][-1] = True, False
    md.close_last_episode(data)  # a terminated last step stays a termination only
    assert data["terminals"][-1] and not data["timeouts"][-1]


def test_write_is_atomic(tmp_path):
    path = str(tmp_path / "x.hdf5")
    data = {"rewards": np.zeros(3, np.float32)}
    md.write_hdf5(path, data, {"dataset": "random"})
    with h5py.File(path, "r") as f:
        assert f.attrs["dataset"] == "random"
    # a failing write keeps the old file intact and leaves no temporary behind
    with pytest.raises(TypeError, match="no native HDF5 equivalent"):
        md.write_hdf5(path, {"rewards": np.ones(5, np.float32)}, {"bad": object()})
    assert os.listdir(tmp_path) == ["x.hdf5"]
    with h5py.File(path, "r") as f:
        assert len(f["rewards"]) == 3


def test_a_stopped_collection_resumes_and_writes_what_an_unbroken_one_does(tmp_path):
    flags = ["--env-id", "Hopper-v4", "--total-steps", "600", "--learning-starts", "200", "--snapshot-every", "200",
             "--snapshot-eval-episodes", "1", "--random-size", "100", "--medium-size", "100", "--expert-size", "100",
             "--batch-size", "16", "--seed", "5"]
    unbroken, stopped = tmp_path / "unbroken", tmp_path / "stopped"
    assert run_script(*flags, "--data-dir", str(unbroken)).returncode == 0
    checkpoint = stopped / "hopper_collection.ckpt"
    proc = subprocess.Popen([sys.executable, str(SCRIPT), *flags, "--data-dir", str(stopped)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    for line in proc.stdout:  # killed after its second snapshot, 200 SAC updates in
        if line.startswith("step 400/"):
            break
    proc.kill()
    proc.wait()
    assert checkpoint.exists() and not (stopped / "hopper_expert-v2.hdf5").exists()
    other = run_script(*[("6" if f == "5" else f) for f in flags], "--data-dir", str(stopped))
    assert other.returncode != 0 and other.stderr.strip().splitlines()[-1] == (
        f"error: {checkpoint}: a stopped collection with other flags (seed); pass the same flags, --no-resume, "
        "or delete the file")
    resumed = run_script(*flags, "--data-dir", str(stopped))
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"resumed {checkpoint} at step 400" in resumed.stdout and not checkpoint.exists()
    for name in DATASETS:
        file_name = md.d4rl_filename("Hopper-v4", name)
        with h5py.File(unbroken / file_name) as a, h5py.File(stopped / file_name) as b:
            assert set(a) == set(b) and all(np.array_equal(a[k][()], b[k][()]) for k in a), name
            assert all(np.array_equal(a.attrs[k], b.attrs[k]) for k in a.attrs), name
