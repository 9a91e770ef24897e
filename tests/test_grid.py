"""scripts/grid.py: a tiny grid end to end, on this machine and on a real one-node SLURM (scripts/local_slurm.sh),
stopped halfway and resumed to the same results; a failing run reported while the others finish; the finished-run
rule; and the statistics against rliable's own functions and a bootstrap written out by hand."""

import csv
import glob
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import scipy.stats
from rliable import library, metrics

from conftest import ONE_THREAD, ROOT, load_script

# 2 variants x 1 env x 1 dataset x 2 seeds, at a tiny budget (a few seconds an iteration at most)
GRID = ["--variants", "ml", "rank", "--envs", "hopper", "--datasets", "medium-replay", "--seeds", "1", "2",
        "--iterations", "3", "--poll-s", "1", "--threads-per-run", "1", "--bootstrap-reps", "200",
        "--world-model-flags", "--max-epochs 1 --num-members 3 --num-elites 2 --no-cuda"]
VARIANT_FLAGS = ["--", "--no-cuda", "--rollout-batch-size", "64", "--rollout-length", "3", "--policy-steps", "10",
                 "--eval-every", "1", "--eval-episodes", "1", "--num-expert-trajs", "3", "--reward-horizon", "20"]
KEYS = [f"hopper-medium-replay__rankirl_{v}__{s}" for s in (1, 2) for v in ("ml", "rank")]


@pytest.fixture(scope="module")
def grid():
    return load_script("scripts/grid")


def grid_command(out, data, *flags):
    return [sys.executable, "scripts/grid.py", *GRID, "--output-dir", str(out), "--dataset-path", data[0],
            "--expert-dataset-path", data[1], *flags, *VARIANT_FLAGS]


def run_grid(out, data, *flags, timeout=600):
    return subprocess.run(grid_command(out, data, *flags), cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env=ONE_THREAD)


def final_scores(out):
    """Each run's final score as the test computes it from progress.csv: the mean of its last three evaluations."""
    scores = {}
    for key in KEYS:
        (run_dir,) = [d for d in os.listdir(out) if d.startswith(key + "__") and
                      os.path.isfile(os.path.join(out, d, "progress.csv"))
                      and len(open(os.path.join(out, d, "progress.csv")).readlines()) == 4]  # header + 3 iterations
        with open(os.path.join(out, run_dir, "progress.csv")) as f:
            scores[key] = np.mean([float(r["normalized_score"]) for r in csv.DictReader(f)][-3:])
    return scores


def wait_for_line(path, prefix, timeout=300, process=None):
    start = time.time()
    while time.time() - start < timeout:
        if os.path.exists(path) and any(line.startswith(prefix) for line in open(path, errors="replace")):
            return
        assert process is None or process.poll() is None, process.communicate()
        time.sleep(0.1)
    raise AssertionError(f"no line {prefix!r} in {path} after {timeout} s")


@pytest.fixture(scope="module")
def data(hopper_file, hopper_expert_file):
    return hopper_file, hopper_expert_file


@pytest.fixture(scope="module")
def unbroken(data, tmp_path_factory):
    """The reference: the grid run straight through on this machine, world model included."""
    out = tmp_path_factory.mktemp("unbroken")
    result = run_grid(out, data, "--max-parallel", "2")
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    return out, result


# ---- statistics ----
SCORES = np.array([[12.0, 80.0, 3.5], [55.0, 91.0, 10.0], [40.0, 20.0, 7.0], [97.0, 88.0, 1.0], [61.0, 79.0, 2.0]])


def test_iqm_is_the_trimmed_mean_of_the_middle_half(grid):
    iqm, lower, upper = grid.plot_results.iqm_interval(SCORES[:4, :2], reps=500, seed=3)
    # 8 scores, a quarter cut at each end: the mean of the middle 4 (40, 55, 80, 88)
    assert iqm == pytest.approx(np.mean([40.0, 55.0, 80.0, 88.0]))
    assert iqm == pytest.approx(scipy.stats.trim_mean(SCORES[:4, :2], 0.25, axis=None))
    assert lower < iqm < upper


def test_interval_is_rliables_and_a_stratified_bootstrap_written_out(grid):
    reps, seed = 300, 7
    before = np.random.get_state()[1].copy()
    iqm, lower, upper = grid.plot_results.iqm_interval(SCORES, reps=reps, seed=seed)
    assert (np.random.get_state()[1] == before).all()  # numpy's global RNG is left as it was
    # rliable's own functions, on the same numpy seed
    np.random.seed(seed)
    point, interval = library.get_interval_estimates({"x": SCORES}, lambda x: np.array([metrics.aggregate_iqm(x)]),
                                                     reps=reps)
    assert (iqm, lower, upper) == (point["x"][0], interval["x"][0, 0], interval["x"][1, 0])
    # the same by hand: each resample draws 5 runs with replacement within each of the 3 tasks (stratified), the
    # interval is the 2.5th and 97.5th percentiles of the resamples' IQMs (written as arch computes them, 100 times
    # (1 - 0.95) / 2, which is 2.5 but for its last bit)
    np.random.seed(seed)
    stats = []
    for _ in range(reps):
        rows = np.random.choice(5, (5, 3), replace=True)
        stats.append(scipy.stats.trim_mean(SCORES[rows, np.arange(3)], 0.25, axis=None))
    tail = (1 - 0.95) / 2
    assert (lower, upper) == tuple(np.percentile(stats, [100 * tail, 100 * (1 - tail)]))
    assert (lower, upper) == pytest.approx(np.percentile(stats, [2.5, 97.5]), rel=1e-12)
    # fixed seed: the same interval each time; another seed: another interval
    assert grid.plot_results.iqm_interval(SCORES, reps=reps, seed=seed) == (iqm, lower, upper)
    assert grid.plot_results.iqm_interval(SCORES, reps=reps, seed=seed + 1)[1:] != (lower, upper)


# ---- what counts as finished, and the flags ----
def fake_run(out, key, start, iterations, checkpoint):
    run_dir = out / f"{key}__{start}"
    run_dir.mkdir(parents=True)
    if iterations is not None:
        (run_dir / "progress.csv").write_text("iteration,normalized_score\n"
                                              + "".join(f"{i},1.0\n" for i in range(1, iterations + 1)))
    if checkpoint:
        (run_dir / "checkpoint.pt").write_bytes(b"")
    return str(run_dir)


def test_a_run_is_finished_when_its_progress_reaches_the_iterations(grid, tmp_path):
    key = "hopper-medium-replay__rankirl_ml__1"
    assert grid.find_run(str(tmp_path), key, 10) == ("new", None)
    crashed = fake_run(tmp_path, key, 100, None, False)  # stopped before its first checkpoint: passed over
    assert grid.find_run(str(tmp_path), key, 10) == ("new", None)
    stopped = fake_run(tmp_path, key, 200, 6, True)
    assert grid.find_run(str(tmp_path), key, 10) == ("resumable", stopped)
    assert grid.find_run(str(tmp_path), key, 6) == ("finished", stopped)  # a shorter grid: finished
    newer = fake_run(tmp_path, key, 1000, 2, True)  # the newest checkpoint wins (times sort as numbers)
    assert grid.find_run(str(tmp_path), key, 10) == ("resumable", newer)
    assert grid.find_run(str(tmp_path), key, 6) == ("finished", stopped)  # a finished run beats a newer unfinished
    assert grid.find_run(str(tmp_path), "hopper-medium-replay__rankirl_ml__11", 6) == ("new", None)  # seed 11 is not 1
    assert os.path.isdir(crashed)


def test_flags_pass_through_and_bad_ones_stop_with_one_line(grid, data, tmp_path):
    args, tail = grid.parse_args(["--world-model-flags", "--max-epochs 1 --no-cuda", "--seeds", "3", "--", "--x", "1"])
    assert args.world_model_flags == "--max-epochs 1 --no-cuda" and args.seeds == [3] and tail == ["--x", "1"]
    world_models, runs = grid.make_specs(args, str(tmp_path), tail)
    assert len(world_models) == 4 and len(runs) == 3 * 4  # the paper's grid: 3 variants x 2 envs x 2 datasets
    assert runs[0].command[-2:] == ["--x", "1"] and "--max-epochs" in world_models[0].command
    assert runs[0].command[runs[0].command.index("--world-model-path") + 1] == world_models[0].world_model_path
    for flags, error in ((["--", "--seed", "3"], "error: flags after --: --seed is set by the grid for each job"),
                         (["--world-model-flags", "--save-path x"], "error: --world-model-flags: --save-path is set"),
                         (["--seeds", "1", "1"], "error: --seeds 1 1: give each value once"),
                         (["--datasets", "medium", "expert", "--dataset-path", "d.hdf5"],
                          "error: --dataset-path d.hdf5: 2 (env, dataset) pairs need {env} and {dataset} in it")):
        args, tail = grid.parse_args(["--envs", "hopper", *flags])
        with pytest.raises(SystemExit, match="^" + re.escape(error)):
            grid.check_args(args)
            grid.make_specs(args, str(tmp_path), tail)
    # on the command line: the one line, no traceback
    result = subprocess.run([sys.executable, "scripts/grid.py", "--output-dir", str(tmp_path), "--dry-run", "--",
                             "--exp-name", "x"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "Traceback" not in result.stderr, result.stderr
    assert result.stderr.strip().splitlines()[-1] == ("error: flags after --: --exp-name is set by the grid for each "
                                                      "job; use grid.py's own flags (--envs, --datasets, --seeds, "
                                                      "--iterations, --output-dir, ...)")
    # no SLURM on the PATH
    result = subprocess.run(grid_command(tmp_path / "noslurm", data, "--executor", "slurm"), cwd=ROOT,
                            capture_output=True, text=True, timeout=120, env={**ONE_THREAD, "PATH": str(tmp_path)})
    assert result.returncode != 0 and result.stderr.strip().splitlines()[-1].startswith(
        "error: --executor slurm: sbatch not found here"), result.stderr


def test_task_flags_go_to_their_own_env_and_dataset_only(grid, tmp_path):
    args, tail = grid.parse_args(["--envs", "hopper", "halfcheetah", "--datasets", "medium-replay", "--task-flags",
                                  "halfcheetah-medium-replay: --rollout-length 5 --penalty max-std", "--seeds", "1",
                                  "--", "--no-cuda"])
    assert args.seeds == [1] and tail == ["--no-cuda"]
    _, runs = grid.make_specs(args, str(tmp_path), tail)
    commands = {r.env: r.command for r in runs if r.kind == "ml"}
    assert commands["halfcheetah"][-5:] == ["--no-cuda", "--rollout-length", "5", "--penalty", "max-std"]
    assert commands["hopper"][-1] == "--no-cuda" and "--rollout-length" not in commands["hopper"]
    # --tasks: the pairs named, not every --envs x --datasets pair
    args, tail = grid.parse_args(["--tasks", "hopper-medium-expert", "walker2d-medium-replay", "--task-flags",
                                  "walker2d-medium-replay: --rollout-length 5", "--seeds", "1", "--", "--no-cuda"])
    world_models, runs = grid.make_specs(args, str(tmp_path), tail)
    assert [(w.env, w.dataset) for w in world_models] == [("hopper", "medium-expert"), ("walker2d", "medium-replay")]
    variants = ("ml", "rank", "ml_rank")
    assert [(r.env, r.kind) for r in runs] == [(e, v) for e in ("hopper", "walker2d") for v in variants]
    assert runs[-1].command[-3:] == ["--no-cuda", "--rollout-length", "5"] and runs[0].command[-1] == "--no-cuda"
    for tasks, error in ((["hopper-medium-replay", "hopper-medium-replay"], "give each value once"),
                         (["hopper_medium"], "error: --tasks hopper_medium: not ENV-DATASET")):
        with pytest.raises(SystemExit, match=re.escape(error)):
            grid.check_args(grid.parse_args(["--tasks", *tasks])[0])
    for entry, error in (("walker2d-medium-replay: --rollout-length 5", "error: --task-flags 'walker2d-medium-replay"),
                         ("hopper-medium-replay: --seed 3", "error: --task-flags hopper-medium-replay: --seed is set"),
                         ("hopper-medium-replay: --no-cuda", "error: --task-flags hopper-medium-replay: --no-cuda is "
                                                              "also after `--`; give it in one place")):
        args, tail = grid.parse_args(["--envs", "hopper", "--datasets", "medium-replay", "--task-flags", entry,
                                      "--", "--no-cuda"])
        with pytest.raises(SystemExit, match="^" + re.escape(error)):
            grid.make_specs(args, str(tmp_path), tail)


def test_a_finished_run_made_with_other_settings_stops_the_grid(grid, tmp_path):
    args, tail = grid.parse_args(["--envs", "hopper", "--datasets", "medium-replay", "--variants", "ml", "--seeds",
                                  "1", "--iterations", "2", "--", "--penalty-coef", "2.5"])
    _, runs = grid.make_specs(args, str(tmp_path), tail)
    settings = grid.command_settings(runs[0].command)  # the variant's own resolve(): per-task defaults filled in
    assert (settings["penalty_coef"], settings["rollout_length"], settings["penalty"]) == (2.5, 43, "max-std")
    run_dir = fake_run(tmp_path, runs[0].key, 1, 2, False)
    with pytest.raises(SystemExit, match=re.escape(f"error: {run_dir}: finished, but its args.json cannot be read")):
        grid.check_finished_settings(runs)
    saved = {**settings, "data_dir": "/elsewhere", "cuda": True, "resume": run_dir}  # where and how: not compared
    del saved["reward_l2"]  # an older run, from before a flag: what it lacks is not compared
    with open(os.path.join(run_dir, "args.json"), "w") as f:
        json.dump(saved, f)
    grid.check_finished_settings(runs)
    with open(os.path.join(run_dir, "args.json"), "w") as f:
        json.dump({**saved, "rollout_length": 5}, f)
    with pytest.raises(SystemExit, match="^" + re.escape(f"error: {run_dir}: finished with --rollout-length 5, but "
                                                         "this command gives 43; pass the flags it ran with")):
        grid.check_finished_settings(runs)
    (tmp_path / os.path.basename(run_dir) / "progress.csv").write_text("iteration,normalized_score\n1,1.0\n")
    (tmp_path / os.path.basename(run_dir) / "checkpoint.pt").write_bytes(b"")  # stopped: resuming would mix settings
    with pytest.raises(SystemExit, match="^" + re.escape(f"error: {run_dir}: resumable with --rollout-length 5")):
        grid.check_finished_settings(runs)
    # a GPU-only flag on a machine without one: not compared, and resolve() is not asked about it
    gpu_args, gpu_flags = grid.parse_args(["--envs", "hopper", "--datasets", "medium-replay", "--variants", "ml",
                                           "--seeds", "1", "--", "--cuda-graph-updates", "10"])
    _, gpu_runs = grid.make_specs(gpu_args, str(tmp_path), gpu_flags)
    assert grid.command_settings(gpu_runs[0].command)["cuda_graph_updates"] == 0
    with pytest.raises(SystemExit):  # a mistyped flag: tyro's own error, no traceback
        grid.command_settings(runs[0].command + ["--rollout-lenght", "5"])
    # on the command line: the one line, before anything starts
    result = subprocess.run([sys.executable, "scripts/grid.py", "--envs", "hopper", "--datasets", "medium-replay",
                             "--variants", "ml", "--seeds", "1", "--iterations", "2", "--output-dir", str(tmp_path),
                             "--dry-run", "--", "--penalty-coef", "2.5"], cwd=ROOT, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode != 0 and result.stderr.strip().splitlines()[-1].startswith(
        f"error: {run_dir}: resumable with --rollout-length 5"), result.stderr


def test_scores_against_the_datas_own_random_and_expert_returns(grid, data, tmp_path):
    import h5py

    path = tmp_path / "collected.hdf5"
    shutil.copy(data[0], path)
    args = grid.Args(dataset_path=str(path))
    assert grid.score_source(args, "hopper", "medium-replay") == ("d4rl", None, None)
    with h5py.File(path, "a") as f:
        f.attrs["random_return"], f.attrs["expert_return"] = 10.0, 210.0
    assert grid.score_source(args, "hopper", "medium-replay") == ("data", 10.0, 210.0)
    assert grid.score_source(grid.Args(dataset_path=str(path), score="d4rl"), "hopper", "medium-replay")[0] == "d4rl"
    run_dir = fake_run(tmp_path, "hopper-medium-replay__rankirl_ml__1", 1, None, False)
    with open(os.path.join(run_dir, "progress.csv"), "w") as f:
        f.write("iteration,eval_return,normalized_score\n5,110.0,3.0\n10,160.0,4.0\n")
    its, scores = grid.run_scores(run_dir, ("data", 10.0, 210.0), 10)
    assert its.tolist() == [5, 10] and scores.tolist() == [50.0, 75.0]
    its, scores = grid.run_scores(run_dir, ("d4rl", None, None), 5)  # rows past --iterations are left out
    assert its.tolist() == [5] and scores.tolist() == [3.0]


def test_results_carry_each_cells_swing_and_dips(grid, tmp_path):
    curves = {1: [50, 60, 40, 80, 50, 60, 20, 60], 2: [10, 20, 30, 40, 50, 50, 50, 50]}  # 8 evaluations each
    for seed, scores in curves.items():
        run_dir = fake_run(tmp_path, f"hopper-medium-replay__rankirl_ml__{seed}", seed, None, False)
        with open(os.path.join(run_dir, "progress.csv"), "w") as f:
            f.write("iteration,normalized_score\n" + "".join(f"{i + 1},{v}\n" for i, v in enumerate(scores)))
    args = grid.Args(envs=["hopper"], datasets=["medium-replay"], variants=["ml"], seeds=[1, 2], iterations=8,
                     score="d4rl", output_dir=str(tmp_path))
    results = grid.collect_results(args, str(tmp_path))
    (cell,) = results["cells"]
    # the second half is iterations 5-8: seed 1 swings (10 + 40 + 40) / 3 and dips once (20 < median 55 - 30)
    assert cell["swing"] == pytest.approx(((10 + 40 + 40) / 3 + 0) / 2) and cell["dips"] == [1, 0]
    # the seeds' mean curve: 30, 40, 35, 60, 50, 55, 35, 55; never 80, its peak 60 at iteration 4
    assert (cell["reached"], cell["peak"], cell["peak_iteration"]) == (None, 60.0, 4)
    table = grid.results_markdown(results, args)
    assert "| hopper | medium-replay | ML | 1, 2 | 46.7, 50.0 | 48.3 +- 1.7 |" in table
    assert "| 15.0 | 1, 0 | - | 60.0 at 4 |" in table


def test_results_name_each_runs_hardware_from_its_log(grid, tmp_path):
    cpu = "Intel(R) Xeon(R) CPU @ 2.00GHz, 2 CPUs"  # parentheses in the name
    logs = {1: ["== grid.py on a (AMD EPYC, 2 CPUs): starting: x", "iter 1/3", f"== grid.py on b ({cpu}): starting: x",
                f"== grid.py on b ({cpu}): resuming /r: python x (y): starting"],  # restarted: the last start counts
            2: ["== grid.py on a: starting: x", "== grid.py on c (AMD EPYC, 2 CPUs): resuming /r: x"],  # an old header
            3: ["== grid.py on a (AMD EPYC, 2 CPUs): starting: x"]}
    (tmp_path / "logs").mkdir()
    for seed, lines in logs.items():
        key = f"hopper-medium-replay__rankirl_ml__{seed}"
        fake_run(tmp_path, key, seed, 3, False)
        (tmp_path / "logs" / f"{key}.log").write_text("\n".join(lines) + "\n")
    assert grid.job_machines(str(tmp_path / "logs" / "none.log")) == []
    args = grid.Args(envs=["hopper"], datasets=["medium-replay"], variants=["ml"], seeds=[1, 2, 3], iterations=3,
                     score="d4rl", output_dir=str(tmp_path))
    results = grid.collect_results(args, str(tmp_path))
    assert results["cells"][0]["machines"] == [cpu, "not recorded + AMD EPYC, 2 CPUs", "AMD EPYC, 2 CPUs"]
    assert (f"Hardware of the finished runs (each job's log): {cpu}: 1 run; not recorded + AMD EPYC, 2 CPUs: 1 run; "
            "AMD EPYC, 2 CPUs: 1 run.") in grid.results_markdown(results, args)
    machine = grid.machine()
    assert re.fullmatch(r".+, [0-9]+ CPUs(; .+)?", machine) and "\n" not in machine
    cpus = machine.split(", ")[-1].split(";")[0]
    for flags, unit in [("fpu avx avx2", " (AVX2)"), ("avx2 avx512f avx512bw", " (AVX-512)"),
                        ("avx512f amx_bf16 amx_tile", " (AMX)"), ("fpu sse2", "")]:  # the widest named, from CPU 0
        (tmp_path / "cpuinfo").write_text(f"processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: {flags}\n\n"
                                          "processor\t: 1\nmodel name\t: other\nflags\t\t: avx512f\n")
        assert grid.machine(str(tmp_path / "cpuinfo")).startswith(f"AMD EPYC{unit}, {cpus}")



def test_readme_gets_the_results_table_between_its_markers(grid, tmp_path):
    out = tmp_path / "grid"
    for seed, scores in {1: [40, 50, 60], 2: [70, 80, 90]}.items():
        run_dir = fake_run(out, f"hopper-medium-replay__rankirl_ml__{seed}", seed, None, False)
        with open(os.path.join(run_dir, "progress.csv"), "w") as f:
            f.write("iteration,normalized_score\n" + "".join(f"{i + 1},{v}\n" for i, v in enumerate(scores)))
    readme = tmp_path / "README.md"
    before, after = "# Title\n\nText.\n", "\nMore text.\n"
    readme.write_text(before + "<!-- grid.py results: grid/results.md -->\nold table\n"
                      "<!-- end of grid.py results -->" + after)
    args = grid.Args(envs=["hopper"], datasets=["medium-replay"], variants=["ml", "rank", "ml_rank"], seeds=[1, 2],
                     iterations=3, score="d4rl", output_dir=str(out), readme=str(readme))
    run_dir = fake_run(out, "hopper-medium-replay__rankirl_rank__1", 1, None, False)
    with open(os.path.join(run_dir, "progress.csv"), "w") as f:
        f.write("iteration,normalized_score\n1,20\n2,30\n3,40\n")
    results = grid.write_results(args, str(out))
    table = grid.results_table(results, args)
    # one seed has no spread and no interval: its score alone
    assert table[2].startswith("| hopper, medium-replay | 65.0 +- 15.0; IQM 65.0 [") and table[2].endswith(
        "(2 seeds) | 30.0 (1 seed) | no finished run |")
    assert (out / "results.md").read_text().split("\n\n")[2] == "\n".join(table)  # the first table of results.md
    expected = (before + "<!-- grid.py results: grid/results.md -->\n" + "\n".join(table) + "\n"
                "<!-- end of grid.py results -->" + after)
    assert readme.read_text() == expected
    grid.update_readme(str(readme), str(out), table)  # again: the same file
    assert readme.read_text() == expected and not os.path.exists(str(readme) + ".tmp")
    readme.write_text("# No block\n")
    with pytest.raises(SystemExit, match=re.escape(f"error: --readme {readme}: no lines '<!-- grid.py results: "
                                                   "grid/results.md -->' and, below it, '<!-- end of grid.py "
                                                   "results -->'; add them where the table goes")):
        grid.readme_parts(str(readme), str(out))
    assert readme.read_text() == "# No block\n"

# ---- end to end on this machine ----
def test_local_grid_runs_world_model_first_then_the_runs_and_writes_the_results(unbroken, data, grid, tmp_path):
    out, result = unbroken
    assert os.path.isfile(out / "world_models" / "hopper-medium-replay.pt")
    world_model_log = (out / "logs" / "world_model__hopper-medium-replay.log").read_text()
    assert "saved" in world_model_log and "no world model at" not in result.stdout
    for key in KEYS:
        log = (out / "logs" / f"{key}.log").read_text()
        assert log.startswith(f"== grid.py on {socket.gethostname()} ({grid.machine()}): starting: ")
        assert log.strip().splitlines()[-1].startswith("final normalized score")
        assert "training one with world_model.py" not in log  # never trains its own world model
        (args_json,) = glob.glob(str(out / f"{key}__*" / "args.json"))  # written as the run starts
        assert os.path.getmtime(out / "world_models" / "hopper-medium-replay.pt") <= os.path.getmtime(args_json)
        assert json.loads((out / "status" / f"{key}.json").read_text())["state"] == "done"
    assert "world models: 1 done | runs: 4 done, 0 failed (of 4)" in result.stdout  # the progress view
    assert "hopper-medium-replay Rank seed 2  done     iteration 3/3, score" in result.stdout
    results = json.loads((out / "results.json").read_text())
    scores = final_scores(out)
    for cell in results["cells"]:
        finals = [scores[f"hopper-medium-replay__rankirl_{cell['variant']}__{s}"] for s in (1, 2)]
        assert cell["seeds"] == [1, 2] and cell["final_scores"] == pytest.approx(finals, abs=1e-12)
        assert cell["mean"] == pytest.approx(np.mean(finals)) and cell["std"] == pytest.approx(np.std(finals))
        assert [cell["iqm"], *cell["iqm_ci"]] == list(grid.plot_results.iqm_interval(np.array(cell["final_scores"])))
    assert [c["variant"] for c in results["cells"]] == ["ml", "rank"] and results["missing"] == []
    md = (out / "results.md").read_text()
    ml = results["cells"][0]
    assert (f"| hopper, medium-replay | {ml['mean']:.1f} +- {ml['std']:.1f}; IQM {ml['iqm']:.1f} "
            f"[{ml['iqm_ci'][0]:.1f}, {ml['iqm_ci'][1]:.1f}] (2 seeds) |") in md
    assert "| env, world-model data | ML | Rank |" in md and "stratified bootstrap" in md
    assert f"Hardware of the finished runs (each job's log): {grid.machine()}: 4 runs." in md
    for figure in ("results_iqm.png", "learning_curves.png"):
        assert (out / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # rerun: nothing to do, says so, the same results
    before = sorted(os.listdir(out))
    again = run_grid(out, data, "--max-parallel", "2")
    assert again.returncode == 0, again.stderr[-2000:]
    assert "world model hopper-medium-replay: exists, skipped" in again.stdout
    assert again.stdout.count(", skipped") == 5
    assert all((out / "logs" / f"{k}.log").read_text().count("== grid.py") == 1 for k in KEYS)  # none ran again
    assert sorted(os.listdir(out)) == before and (out / "results.md").read_text() == md
    # the results alone, from the runs there
    for name in ("results.md", "results.json", "results_iqm.png"):
        (out / name).unlink()
    only = run_grid(out, data, "--results-only")
    assert only.returncode == 0 and (out / "results.md").read_text() == md, only.stderr[-2000:]
    assert (out / "results_iqm.png").exists() and "== grid.py" not in only.stdout
    assert all((out / "logs" / f"{k}.log").read_text().count("== grid.py") == 1 for k in KEYS)
    # the runs committed without their world model (another machine): nothing to train, nothing to run
    model = out / "world_models" / "hopper-medium-replay.pt"
    model.rename(tmp_path / "model.pt")
    try:
        bare = run_grid(out, data, "--max-parallel", "2")
    finally:
        (tmp_path / "model.pt").rename(model)
    assert bare.returncode == 0 and "world model hopper-medium-replay" not in bare.stdout, bare.stdout[-2000:]
    assert bare.stdout.count(", skipped") == 4 and (out / "results.md").read_text() == md


def test_local_grid_stopped_halfway_resumes_to_the_same_results(unbroken, data, tmp_path):
    reference, _ = unbroken
    (tmp_path / "world_models").mkdir()
    shutil.copy(reference / "world_models" / "hopper-medium-replay.pt", tmp_path / "world_models")
    process = subprocess.Popen(grid_command(tmp_path, data, "--max-parallel", "2"), cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=ONE_THREAD)
    wait_for_line(tmp_path / "logs" / f"{KEYS[0]}.log", "iter 1/3", process=process)
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=300)
    stopped = [line for line in stdout.splitlines() if line.startswith("stopped: ")]
    assert process.returncode == 1 and len(stopped) == 1, (stdout[-3000:], stderr[-3000:])
    assert "hopper-medium-replay ML seed 1" in stopped[0] and stopped[0].endswith("rerun the same command to resume")
    log = (tmp_path / "logs" / f"{KEYS[0]}.log").read_text()
    assert "stopped by SIGTERM after iteration" in log and "final normalized score" not in log
    assert not (tmp_path / "results.md").exists()

    result = run_grid(tmp_path, data, "--max-parallel", "2")
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    assert f"hopper-medium-replay ML seed 1: resumes from its checkpoint ({KEYS[0]}__" in result.stdout
    log = (tmp_path / "logs" / f"{KEYS[0]}.log").read_text()
    assert "resumed " in log and log.strip().splitlines()[-1].startswith("final normalized score")
    assert (tmp_path / "results.md").read_text() == (reference / "results.md").read_text()
    assert final_scores(tmp_path) == final_scores(reference)


def test_a_world_model_stopped_halfway_resumes_its_training(data, tmp_path):
    flags = ["--world-model-flags", "--max-epochs 4 --patience 50 --num-members 3 --num-elites 2 --no-cuda"]
    process = subprocess.Popen(grid_command(tmp_path, data, *flags), cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=ONE_THREAD)
    log = tmp_path / "logs" / "world_model__hopper-medium-replay.log"
    wait_for_line(log, "epoch 1:", process=process)
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 1, (stdout[-3000:], stderr[-3000:])
    stopped = [line for line in stdout.splitlines() if line.startswith("stopped: ")]
    assert stopped[0].startswith("stopped: 5 jobs (world model hopper-medium-replay, hopper-medium-replay ML seed 1")
    status = json.loads((tmp_path / "status" / "world_model__hopper-medium-replay.json").read_text())
    assert status["state"] == "stopped" and status["message"].endswith("rerun the grid to resume its training")
    assert os.listdir(tmp_path / "world_models") == ["hopper-medium-replay.training.pt"]
    assert not any(d.startswith("hopper-medium-replay__") for d in os.listdir(tmp_path))  # no run started

    result = run_grid(tmp_path, data, *flags, "--variants", "ml", "--seeds", "1")
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    assert "hopper-medium-replay.training.pt: resuming from epoch" in log.read_text()
    assert "trained 4 epochs" in log.read_text()
    assert os.listdir(tmp_path / "world_models") == ["hopper-medium-replay.pt"]
    assert (tmp_path / "results.md").exists()


def test_a_failing_run_is_reported_with_its_log_and_the_others_finish(unbroken, data, tmp_path):
    reference, _ = unbroken
    (tmp_path / "world_models").mkdir()
    shutil.copy(reference / "world_models" / "hopper-medium-replay.pt", tmp_path / "world_models")
    broken = tmp_path / f"{KEYS[3]}__1700000000"  # Rank seed 2: a checkpoint that cannot be read
    broken.mkdir()
    (broken / "checkpoint.pt").write_bytes(b"not a checkpoint")
    result = run_grid(tmp_path, data, "--max-parallel", "2")
    assert result.returncode == 1, (result.stdout[-3000:], result.stderr[-3000:])
    log = tmp_path / "logs" / f"{KEYS[3]}.log"
    failed = [line for line in result.stdout.splitlines() if line.startswith("failed:")]
    assert len(failed) == 1 and failed[0].startswith("failed: hopper-medium-replay Rank seed 2: exit code 1: ")
    assert failed[0].endswith(f"(log {log})") and "resuming" in log.read_text()
    results = json.loads((tmp_path / "results.json").read_text())
    reference_results = json.loads((reference / "results.json").read_text())
    assert results["cells"][0]["final_scores"] == reference_results["cells"][0]["final_scores"]  # ML: both seeds
    assert results["cells"][1]["seeds"] == [1]
    assert results["cells"][1]["final_scores"] == reference_results["cells"][1]["final_scores"][:1]
    assert results["missing"] == [dict(env="hopper", dataset="medium-replay", variant="rank", seed=2, state="failed",
                                       log=f"logs/{KEYS[3]}.log")]
    md = (tmp_path / "results.md").read_text()
    assert f"- hopper-medium-replay Rank seed 2: failed (log `logs/{KEYS[3]}.log`)" in md


def test_a_failed_world_model_fails_its_runs_at_once(data, tmp_path):
    result = run_grid(tmp_path, data, "--world-model-flags", "--num-elites 9 --no-cuda")
    assert result.returncode == 1, (result.stdout[-3000:], result.stderr[-3000:])
    world_model_log = tmp_path / "logs" / "world_model__hopper-medium-replay.log"
    assert "error: --num-elites 9 is more than --num-members 7" in world_model_log.read_text()
    assert (f"failed: world model hopper-medium-replay: exit code 1: error: --num-elites 9 is more than "
            f"--num-members 7 (log {world_model_log})") in result.stdout
    for key in KEYS:  # each run fails before it starts, pointing at the world model's log
        assert f"its job failed or stopped, see {world_model_log}" in json.loads(
            (tmp_path / "status" / f"{key}.json").read_text())["message"]
        assert not (tmp_path / "logs" / f"{key}.log").exists()
    assert not any(d.startswith("hopper-medium-replay__") for d in os.listdir(tmp_path))


# ---- end to end on SLURM ----
@pytest.fixture(scope="module")
def slurm():
    """A one-node SLURM on this machine: the one running (CI starts it), else started here and stopped after."""
    script = os.path.join(ROOT, "scripts", "local_slurm.sh")
    env_line = subprocess.run(["bash", script, "env"], capture_output=True, text=True).stdout.strip()
    conf = env_line.split("=", 1)[1]
    started = False
    if subprocess.run(["bash", script, "status"], capture_output=True).returncode != 0:
        result = subprocess.run(["bash", script, "start"], capture_output=True, text=True, timeout=600)
        if result.returncode != 0:
            last = (result.stderr.strip().splitlines() or ["no output"])[-1]
            pytest.skip(f"no SLURM here: scripts/local_slurm.sh start failed: {last}")
        started = True
    previous = os.environ.get("SLURM_CONF")
    os.environ["SLURM_CONF"] = conf
    yield conf
    if previous is None:
        del os.environ["SLURM_CONF"]
    if started:
        subprocess.run(["bash", script, "stop"], capture_output=True, timeout=120)


def slurm_job(out, key):
    return (out / "status" / f"{key}.slurm_job_id").read_text().strip()


def release_requeued(job_id, env, timeout=120):
    """SLURM holds a requeued job 2 minutes (its begin time) before it may run again: here 10 seconds, enough for the
    node to clean up the job's first run (started again at once, it can fail with "Job credential revoked")."""
    start = time.time()
    while time.time() - start < timeout:
        state = subprocess.run(["squeue", "-h", "-j", job_id, "-o", "%T"], capture_output=True, text=True, env=env)
        if state.stdout.strip() == "PENDING":
            subprocess.run(["scontrol", "update", f"jobid={job_id}", "StartTime=now+10"], check=True, env=env)
            return
        time.sleep(0.2)
    raise AssertionError(f"SLURM job {job_id} was not requeued within {timeout} s")


def test_slurm_grid_requeues_preempted_jobs_and_a_rerun_follows_them_to_the_same_results(slurm, unbroken, data,
                                                                                          tmp_path):
    reference, _ = unbroken
    flags = ["--executor", "slurm", "--slurm-cpus-per-job", "1", "--slurm-time-min", "20",
             "--slurm-signal-delay-s", "60"]
    env = {**ONE_THREAD, "SLURM_CONF": slurm}
    process = subprocess.Popen(grid_command(tmp_path, data, *flags), cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=env)
    # in the iteration after each seed-1 run's first: a time-out of ML's (USR2, as SLURM sends it
    # --slurm-signal-delay-s before the limit), a preemption of Rank's (SIGTERM to every process of the job, then
    # USR2, as submitit's own tests send them)
    signals = {KEYS[0]: ["USR2"], KEYS[1]: ["TERM", "USR2"]}
    start = time.time()
    while signals and time.time() - start < 300:
        for key in list(signals):
            log = tmp_path / "logs" / f"{key}.log"
            if log.exists() and "\niter 1/3" in log.read_text(errors="replace"):
                for name in signals.pop(key):
                    subprocess.run(["scancel", "--signal", name, slurm_job(tmp_path, key)], check=True, env=env)
        assert process.poll() is None, process.communicate()
        time.sleep(0.05)
    assert not signals, f"no first iteration of {list(signals)} in {time.time() - start:.0f} s"
    for key in KEYS[:2]:
        release_requeued(slurm_job(tmp_path, key), env)
    # the watcher is stopped; the jobs go on
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 0 and "stopped watching; the jobs go on in SLURM" in stdout, (stdout, stderr)
    assert "world model hopper-medium-replay: to train: submitted as SLURM job" in stdout
    assert (f"hopper-medium-replay ML seed 1: starts: submitted as SLURM job {slurm_job(tmp_path, KEYS[0])}, "
            "after job") in stdout
    assert not (tmp_path / "results.md").exists()

    result = subprocess.run(grid_command(tmp_path, data, *flags), cwd=ROOT, capture_output=True, text=True,
                            timeout=600, env=env)
    assert result.returncode == 0, (result.stdout[-3000:], result.stderr[-3000:])
    assert "not submitted again" in result.stdout and "submitted as SLURM job" not in result.stdout
    for key in KEYS[:2]:  # stopped at a checkpoint, requeued by submitit, resumed
        log = (tmp_path / "logs" / f"{key}.log").read_text()
        assert "SIGTERM: stopping after this iteration" in log and "resumed " in log, log[-3000:]
        assert log.count("SIGTERM: stopping") == 1  # one signal only: a second would have killed it unsaved
    submitit_logs = "".join(open(os.path.join(tmp_path, "submitit", name)).read()
                            for name in os.listdir(tmp_path / "submitit") if name.endswith("_log.err"))
    assert submitit_logs.count("Caught signal SIGUSR2") == 2
    # the same results as on this machine (same code, data, seeds and thread count: the same numbers)
    assert (tmp_path / "results.md").read_text() == (reference / "results.md").read_text()
    assert final_scores(tmp_path) == final_scores(reference)
