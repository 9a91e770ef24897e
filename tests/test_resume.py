"""Long runs survive: resume is exact on CPU, signals checkpoint cleanly, divergence stops with a clear error."""

import csv
import os
import signal
import subprocess
import sys
from dataclasses import asdict, replace

import pytest
import torch
import tyro
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from conftest import ONE_THREAD, ROOT, load_script, one_line_error

FLAGS = ["--env", "hopper", "--policy-steps", "30", "--rollout-batch-size", "64", "--rollout-length", "5",
         "--eval-every", "1",
         "--eval-episodes", "1", "--num-expert-trajs", "4", "--reward-horizon", "20", "--no-cuda",
         "--model-retain-iterations", "2"]  # a model buffer of 2 x 64 x 5 rows: it wraps within the 4 iterations


@pytest.fixture(scope="module")
def data_flags(hopper_file, hopper_expert_file, tmp_path_factory):
    path = tmp_path_factory.mktemp("wm") / "hopper.pt"
    subprocess.run([sys.executable, "world_model.py", "--env", "hopper", "--dataset-path", hopper_file, "--save-path",
                    str(path),
                    "--max-epochs", "1", "--num-members", "3", "--num-elites", "2", "--no-cuda", "--output-dir",
                    str(path.parent)],
                   cwd=ROOT, check=True, capture_output=True, env=ONE_THREAD)
    return ["--dataset-path", hopper_file, "--expert-dataset-path", hopper_expert_file, "--world-model-path", str(path),
            *FLAGS]


def run(script, *flags):
    return subprocess.run([sys.executable, script, *flags], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env=ONE_THREAD)


def rows_without_timing(run_dir):
    with open(os.path.join(run_dir, "progress.csv")) as f:
        return [{k: v for k, v in row.items() if k != "wall_time_s"} for row in csv.DictReader(f)]


def only_run_dir(root):
    (name,) = [d for d in os.listdir(root) if d.startswith("hopper-")]
    return os.path.join(root, name)


@pytest.fixture(scope="module")
def unbroken(data_flags, tmp_path_factory):
    """The reference: 4 iterations of the rank variant (early stopping draws a held-out fifth each reward update)."""
    root = tmp_path_factory.mktemp("unbroken")
    out = run("rankirl_rank.py", *data_flags, "--iterations", "4", "--output-dir", str(root))
    assert out.returncode == 0, out.stderr[-2000:]
    return rows_without_timing(only_run_dir(root))


def test_stopped_and_resumed_run_equals_the_unbroken_run(data_flags, unbroken, tmp_path):
    out = run("rankirl_rank.py", *data_flags, "--iterations", "2", "--output-dir", str(tmp_path))
    assert out.returncode == 0, out.stderr[-2000:]
    run_dir = only_run_dir(tmp_path)
    assert len(rows_without_timing(run_dir)) == 2
    out = run("rankirl_rank.py", *data_flags, "--iterations", "4", "--output-dir", str(tmp_path), "--resume", run_dir)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "resumed" in out.stdout
    assert rows_without_timing(run_dir) == unbroken
    assert len(unbroken) == 4 and float(unbroken[-1]["eval_return"]) != float(unbroken[0]["eval_return"])


@pytest.mark.parametrize("script", ["rankirl_ml.py", "rankirl_ml_rank.py"])
def test_runs_of_the_other_scripts_resume_exactly(data_flags, tmp_path, script):
    out = run(script, *data_flags, "--iterations", "3", "--output-dir", str(tmp_path / "unbroken"))
    assert out.returncode == 0, out.stderr[-2000:]
    unbroken = rows_without_timing(only_run_dir(tmp_path / "unbroken"))
    out = run(script, *data_flags, "--iterations", "1", "--output-dir", str(tmp_path / "resumed"))
    assert out.returncode == 0, out.stderr[-2000:]
    run_dir = only_run_dir(tmp_path / "resumed")
    out = run(script, *data_flags, "--iterations", "3", "--output-dir", str(tmp_path / "resumed"), "--resume", run_dir)
    assert out.returncode == 0 and "resumed" in out.stdout, out.stderr[-2000:]
    assert rows_without_timing(run_dir) == unbroken and len(unbroken) == 3


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signal_checkpoints_and_resume_continues_exactly(data_flags, unbroken, tmp_path, signum):
    flags = [*data_flags, "--iterations", "4", "--output-dir", str(tmp_path), "--save-every", "100"]
    process = subprocess.Popen([sys.executable, "rankirl_rank.py", *flags], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE,
                               text=True, env=ONE_THREAD)
    for line in process.stdout:  # wait until the first iteration is done, then interrupt the second
        if line.startswith("iter 1/4"):
            break
    process.send_signal(signum)
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 0 and "Traceback" not in stderr, stderr[-2000:]
    last = stdout.strip().splitlines()[-1]
    assert last.startswith(f"stopped by {signum.name} after iteration")
    assert "resume with: python rankirl_rank.py" in last
    stopped_at = int(last.split("after iteration ")[1].split(";")[0])
    assert stopped_at < 4
    run_dir = only_run_dir(tmp_path)
    assert torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["iteration"] == stopped_at
    command = last.split("resume with: python ")[1].split()
    out = run(*command)
    assert out.returncode == 0, out.stderr[-2000:]
    assert rows_without_timing(run_dir) == unbroken


def test_a_second_signal_kills_at_once_and_leaves_no_checkpoint(data_flags, tmp_path):
    # 600 SAC updates an iteration: seconds, so the second signal lands while the first one's iteration still runs
    flags = [*data_flags, "--iterations", "3", "--policy-steps", "600", "--output-dir", str(tmp_path), "--save-every",
             "100"]
    process = subprocess.Popen([sys.executable, "rankirl_ml.py", *flags], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE,
                               text=True, env=ONE_THREAD)
    for line in process.stdout:
        if line.startswith("iter 1/3"):
            process.send_signal(signal.SIGTERM)
        if line.startswith("SIGTERM: stopping after this iteration"):
            process.send_signal(signal.SIGTERM)
            break
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == -signal.SIGTERM, (process.returncode, stderr[-2000:])
    assert "iter 2/3" not in stdout and "stopped by" not in stdout  # killed inside iteration 2, before its checkpoint
    run_dir = only_run_dir(tmp_path)
    assert os.listdir(run_dir) and not any(name.startswith("checkpoint") for name in os.listdir(run_dir))


def test_non_finite_loss_stops_with_the_last_good_checkpoint_kept(data_flags, tmp_path):
    out = run("rankirl_ml.py", *data_flags, "--iterations", "2", "--output-dir", str(tmp_path))
    assert out.returncode == 0, out.stderr[-2000:]
    run_dir = only_run_dir(tmp_path)
    out = run("rankirl_ml.py", *data_flags, "--iterations", "4", "--output-dir", str(tmp_path), "--resume", run_dir,
              "--penalty-coef", "nan",
              "--save-every", "1")  # iteration 3 would checkpoint, were the check not before the save
    assert out.returncode != 0 and "Traceback" not in out.stderr
    last = out.stderr.strip().splitlines()[-1]
    assert "non-finite" in last and "losses/qf_loss" in last and "iteration 3" in last
    assert "checkpoint.pt (iteration 2)" in last
    assert torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)["iteration"] == 2
    assert [row["iteration"] for row in rows_without_timing(run_dir)] == ["1", "2"]  # no row for the diverged iteration
    assert not os.path.exists(os.path.join(run_dir, "checkpoint.pt.tmp"))
    # diverged on a fresh run's first iteration: nothing to fall back on, and no checkpoint is written
    out = run("rankirl_ml.py", *data_flags, "--iterations", "2", "--output-dir", str(tmp_path / "fresh"),
              "--penalty-coef", "nan")
    assert out.returncode != 0 and "Traceback" not in out.stderr
    last = out.stderr.strip().splitlines()[-1]
    assert "non-finite" in last and "iteration 1" in last and last.endswith("Last good checkpoint: none yet")
    assert not os.path.exists(os.path.join(only_run_dir(tmp_path / "fresh"), "checkpoint.pt"))


def test_a_diverged_model_state_ends_its_branch_and_stays_out_of_sac(data_flags, tmp_path, hopper_file):
    """An elite whose mean overflows sends its share of each step's rows to non-finite (or vast) states: those steps
    end their branches, and their SAC targets end at their rewards without reading those states, so the run goes on.
    The same run checks that --reward-patience 0 takes every reward update's full --reward-steps."""
    flags = list(data_flags)
    checkpoint = torch.load(flags[flags.index("--world-model-path") + 1], weights_only=True)
    state = checkpoint["state_dict"]
    last = f"layers.{sum(k.endswith('.weight') for k in state) - 1}.weight"
    state[last][int(state["elites"][0]), :, :11] = 1e38  # finite weights whose mean output overflows
    flags[flags.index("--world-model-path") + 1] = str(tmp_path / "diverged.pt")
    torch.save(checkpoint, tmp_path / "diverged.pt")
    ml = load_script("rankirl_ml")
    model = ml.load_world_model(str(tmp_path / "diverged.pt"), "hopper", 11, 3, torch.device("cpu"), hopper_file)
    obs = torch.as_tensor(ml.load_dataset(hopper_file, "Hopper-v4")["observations"][:500])
    next_obs, uncertainty = ml.model_step(model, obs, torch.zeros(500, 3), "max-std")
    assert 0 < (~torch.isfinite(next_obs).all(-1)).sum() < 500 and torch.isfinite(uncertainty).all()
    branch = ml.rollout(ml.Actor(11, 3), model, obs, 4, ml.hopper_done, "max-std")
    diverged = ~torch.isfinite(branch["next_observations"]).all(-1)  # [500, 4]
    assert diverged.any() and branch["dones"][diverged].all()  # a non-finite state ends its step...
    assert not (branch["mask"][:, 1:] & diverged.cummax(1).values[:, :-1]).any()  # ...and its branch for good
    assert torch.isfinite(branch["observations"]).all()  # no later step starts from it
    # SAC's target at an end is its reward, whatever the next state holds (`where`, not 0 * NaN)
    torch.manual_seed(0)
    actor, qf, qf_target = ml.Actor(11, 3), ml.TwinQ(11, 3), ml.TwinQ(11, 3)
    log_alpha = torch.zeros(1, requires_grad=True)
    optimizers = [torch.optim.Adam(p, lr=1e-3) for p in (actor.parameters(), qf.parameters(), [log_alpha])]
    batch = dict(observations=obs[:8], actions=torch.zeros(8, 3), rewards=torch.arange(8.0),
                 next_observations=torch.full((8, 11), float("nan")), dones=torch.ones(8))
    q = qf(batch["observations"], batch["actions"]).detach()
    info = ml.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers, ml.Args(), -1.5)
    torch.testing.assert_close(info["qf_loss"], ((q - batch["rewards"]) ** 2).mean(1).sum())
    out = run("rankirl_ml.py", *flags, "--iterations", "2", "--reward-patience", "0", "--reward-steps", "7",
              "--output-dir", str(tmp_path))
    assert out.returncode == 0, out.stderr[-2000:]
    run_dir = only_run_dir(tmp_path)
    assert [row["iteration"] for row in rows_without_timing(run_dir)] == ["1", "2"]
    events = EventAccumulator(run_dir)
    events.Reload()
    assert [s.value for s in events.Scalars("reward/steps")] == [7, 7]


def test_resume_refuses_another_run(data_flags, tmp_path):
    out = run("rankirl_ml.py", *data_flags, "--iterations", "1", "--output-dir", str(tmp_path))
    assert out.returncode == 0, out.stderr[-2000:]
    run_dir = only_run_dir(tmp_path)
    # on the command line: one line, no traceback
    out = run("rankirl_rank.py", *data_flags, "--iterations", "2", "--output-dir", str(tmp_path), "--resume", run_dir)
    assert out.returncode != 0 and "Traceback" not in out.stderr
    assert "run of rankirl_ml.py, not rankirl_rank.py" in out.stderr.strip().splitlines()[-1]
    # the same check in-process, flag by flag
    ml = load_script("rankirl_ml")
    for extra, needle in [(["--dataset", "medium"], "--dataset medium-replay, not medium"),
                          (["--seed", "7"], "--seed 1, not 7"),
                          (["--num-expert-trajs", "3"], "--num-expert-trajs 4, not 3"),
                          # a smaller model buffer would not hold the restored one, a larger one would sample
                          # unwritten rows
                          (["--rollout-batch-size", "32"], "--rollout-batch-size 64, not 32"),
                          (["--model-retain-iterations", "3"], "--model-retain-iterations 2, not 3")]:
        args = ml.resolve(tyro.cli(ml.Args, args=[*data_flags, *extra, "--iterations", "2", "--resume", run_dir]))
        with pytest.raises(SystemExit) as e:
            ml.load_checkpoint(os.path.join(run_dir, "checkpoint.pt"), args)
        one_line_error(e, needle)
    with pytest.raises(SystemExit, match="no checkpoint at"):
        ml.load_checkpoint(str(tmp_path / "nothing" / "checkpoint.pt"), ml.resolve(ml.Args()))


@pytest.mark.parametrize("name", ["rankirl_ml", "rankirl_rank", "rankirl_ml_rank"])
def test_resume_checks_the_world_model_and_the_shapes_it_restores(tmp_path, name):
    """The flags whose change the checkpoint could not carry: the world model, the rollout length (the model buffer's
    size) and the reward horizon (the steps the reward is fit on); --iterations may grow."""
    script = load_script(name)
    args = script.Args(world_model_path="wm.pt", rollout_length=5, reward_horizon=20, iterations=4)
    path = str(tmp_path / "checkpoint.pt")
    torch.save(dict(variant=f"{name}.py", args=asdict(args)), path)
    assert script.load_checkpoint(path, replace(args, iterations=8))["args"]["iterations"] == 4
    for key, value, needle in [("world_model_path", "other.pt", "--world-model-path wm.pt, not other.pt"),
                               ("rollout_length", 6, "--rollout-length 5, not 6"),
                               ("reward_horizon", 30, "--reward-horizon 20, not 30"),
                               ("env", "walker2d", "--env hopper, not walker2d"),
                               ("expert_dataset_path", "e.hdf5", "--expert-dataset-path None, not e.hdf5")]:
        with pytest.raises(SystemExit, match=needle):
            script.load_checkpoint(path, replace(args, **{key: value}))
    # a run from before a flag existed ran without it: its default
    older = dict(variant=f"{name}.py", args={k: v for k, v in asdict(args).items() if k != "expert_dataset_path"})
    torch.save(older, path)
    assert script.load_checkpoint(path, args)["args"] == older["args"]
    with pytest.raises(SystemExit, match="--expert-dataset-path None, not e.hdf5"):
        script.load_checkpoint(path, replace(args, expert_dataset_path="e.hdf5"))


@pytest.mark.parametrize("name", ["rankirl_ml", "rankirl_rank", "rankirl_ml_rank"])
def test_resume_refuses_a_run_of_a_removed_flag(tmp_path, name):
    """A checkpoint of an older run with --leader ral or --reward-tau below 1 (both since removed) is refused in one
    line, not resumed as this version's PAL with SAC on the reward net; one with --leader pal and --reward-tau 1.0,
    what this version does, resumes."""
    script = load_script(name)
    args = script.Args(world_model_path="wm.pt", rollout_length=5, reward_horizon=20, iterations=4)
    path = str(tmp_path / "checkpoint.pt")
    for old, flag in [(dict(leader="ral"), "--leader ral"), (dict(reward_tau=0.5), "--reward-tau 0.5")]:
        torch.save(dict(variant=f"{name}.py", args=dict(asdict(args), **old)), path)
        with pytest.raises(SystemExit) as e:
            script.load_checkpoint(path, args)
        one_line_error(e, f"{path} was run with {flag}, which this version no longer has (git history has it)")
    torch.save(dict(variant=f"{name}.py", args=dict(asdict(args), leader="pal", reward_tau=1.0)), path)
    saved = script.load_checkpoint(path, args)["args"]
    assert (saved["leader"], saved["reward_tau"]) == ("pal", 1.0)


def test_resumed_wall_time_continues_from_the_checkpoint(data_flags, tmp_path):
    out = run("rankirl_ml.py", *data_flags, "--iterations", "1", "--output-dir", str(tmp_path))
    assert out.returncode == 0, out.stderr[-2000:]
    run_dir = only_run_dir(tmp_path)
    path = os.path.join(run_dir, "checkpoint.pt")
    checkpoint = torch.load(path, weights_only=False)
    checkpoint["wall_time_s"] += 1e6  # as if the first part had run for days
    torch.save(checkpoint, path)
    out = run("rankirl_ml.py", *data_flags, "--iterations", "2", "--output-dir", str(tmp_path), "--resume", run_dir)
    assert out.returncode == 0, out.stderr[-2000:]
    with open(os.path.join(run_dir, "progress.csv")) as f:
        rows = list(csv.DictReader(f))
    assert [r["iteration"] for r in rows] == ["1", "2"] and float(rows[1]["wall_time_s"]) > 1e6
    resumed = torch.load(path, weights_only=False)  # saved again by the resumed run, not the file written above
    assert resumed["iteration"] == 2 and resumed["wall_time_s"] >= float(rows[1]["wall_time_s"]) - 0.01  # csv: 2 dp
