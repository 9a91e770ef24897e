"""scripts/ at tiny budgets, and what holds across the scripts: one-line flag help, the variants' shared code."""

import ast
import csv
import difflib
import inspect
import json
import os
import re
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch

from conftest import ONE_THREAD, ROOT, load_script


def fake_run(root, env, dataset, variant, seed, scores):
    run_dir = root / f"{env}-{dataset}__{variant}__{seed}__1700000000"
    run_dir.mkdir(parents=True)
    with open(run_dir / "progress.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["iteration", "sac_updates", "wall_time_s", "eval_return",
                                               "normalized_score"])
        writer.writeheader()
        for i, s in enumerate(scores, 1):
            writer.writerow(dict(iteration=5 * i, sac_updates=5000 * i, wall_time_s=10 * i, eval_return=30 * s,
                                 normalized_score=s))
    return str(run_dir)


def test_mean_std_averages_runs_over_their_common_iterations():
    plot = load_script("scripts/plot_results")
    # a run evaluated every 5 iterations, and one every 10 that went on longer
    iterations, mean, std = plot.mean_std([(np.array([5, 10, 15, 20]), np.array([1.0, 2.0, 3.0, 4.0])),
                                           (np.array([10, 20, 30]), np.array([4.0, 6.0, 9.0]))])
    assert iterations.tolist() == [10, 20]
    np.testing.assert_allclose(mean, [3.0, 5.0])
    np.testing.assert_allclose(std, [1.0, 1.0])


def test_curve_summary_of_the_seeds_mean():
    plot = load_script("scripts/plot_results")
    curves = [(np.array([5, 10, 15, 20]), np.array([40.0, 70, 100, 90])), (np.array([5, 10, 15, 20]),
                                                                          np.array([60.0, 90, 80, 110]))]
    assert plot.curve_summary(curves) == (10, 100.0, 20)  # mean 50, 80, 90, 100: 80 first at 10, the peak at 20
    assert plot.curve_summary(curves[:1]) == (15, 100.0, 15)
    assert plot.curve_summary([(np.array([5, 10]), np.array([10.0, 20.0]))])[0] is None


def test_stability_of_the_second_half():
    plot = load_script("scripts/plot_results")
    iterations = np.arange(5, 85, 5)  # 16 evaluations, midpoint 40: the last 8 count
    values = [0, -50, 90, 20, 0, 70, 10, 40] + [50, 60, 50, 60, 10, 60, 50, 60]
    swing, dips = plot.stability(iterations, values)
    assert swing == pytest.approx((5 * 10 + 2 * 50) / 7)  # the first half's larger jumps do not count
    assert dips == 1  # 10 is more than 30 under the median 55; 50 is not
    assert plot.stability(iterations, [80] * 16) == (0.0, 0)


def test_plot_curves_panels_per_task_and_coverage_per_env(tmp_path):
    plot = load_script("scripts/plot_results")
    dirs = [fake_run(tmp_path, env, dataset, variant, 1, np.linspace(0, 50, 6))
            for env, dataset in [("walker2d", "medium-replay"), ("hopper", "medium-expert"),
                                 ("hopper", "medium-replay")]
            for variant in ("rankirl_ml", "rankirl_rank")]
    runs = [plot.read_run(d, "normalized_score") for d in dirs]
    titles = plot.plot_curves(runs, str(tmp_path / "curves.png"), "normalized_score")
    # rows by env, columns in D4RL's dataset order, the coverage panel last and only where an env has two datasets
    assert titles == ["hopper medium-replay: variants", "hopper medium-expert: variants",
                      "hopper: world-model coverage (every variant)", "walker2d medium-replay: variants"]
    assert plot.plot_curves(runs[:2], str(tmp_path / "one.png"), "normalized_score") == [
        "walker2d medium-replay: variants"]
    assert sorted(f for f in os.listdir(tmp_path) if f.endswith(".png")) == ["curves.png", "one.png"]
    for name in ("curves.png", "one.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "curves.png").stat().st_size > 2 * (tmp_path / "one.png").stat().st_size  # 4 panels, not 1


def test_plot_results_draws_a_png(tmp_path):
    runs = [fake_run(tmp_path, "hopper", dataset, variant, seed, np.linspace(0, 50 + seed, 6))
            for dataset in ("medium-replay", "medium-expert") for variant in ("rankirl_ml",
                                                                              "rankirl_rank") for seed in (1, 2)]
    out = tmp_path / "fig" / "curves.png"
    result = subprocess.run([sys.executable, "scripts/plot_results.py", *runs, "--out", str(out)], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert os.listdir(out.parent) == ["curves.png"]
    # the final value is the mean of the last three evaluations, here 40.8 and 41.6
    # and the IQM with its stratified bootstrap interval (scripts/grid.py's statistics): two seeds, so the IQM is their
    # mean, and the resamples' 2.5th and 97.5th percentiles are the two seeds' own values; the second half's swing is
    # the mean step of the last three evaluations, 10.2 and 10.4
    assert ("hopper medium-replay rankirl_rank: final normalized_score 40.8 (seed 1), 41.6 (seed 2); mean 41.2 +- 0.4; "
            "IQM 41.2 [40.8, 41.6] (95% stratified bootstrap CI); second half: swing 10.3, dips 0, 0") in result.stdout
    # the coverage panel pools each dataset's runs: four per dataset here, finals 40.8 and 41.6 twice
    assert ("hopper medium-expert model, all variants: final normalized_score mean 41.2 +- 0.4 over 4 runs"
            in result.stdout)
    bad = subprocess.run([sys.executable, "scripts/plot_results.py", str(tmp_path), "--out", str(out)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "not a rankirl run directory" in bad.stderr and "Traceback" not in bad.stderr
    # fake runs have no episode_length column, as older runs
    old = subprocess.run([sys.executable, "scripts/plot_results.py", runs[0], "--metric", "episode_length", "--out",
                          str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert old.returncode != 0 and "Traceback" not in old.stderr
    assert old.stderr.strip().splitlines()[-1] == (f"error: {os.path.join(runs[0], 'progress.csv')}: no episode_length "
                                                   "column, or no rows; pick another --metric")


def test_learning_check_pipeline_at_a_tiny_budget(tmp_path):
    env = {**ONE_THREAD, "PYTHON": sys.executable, "ENV": "hopper", "ENV_ID": "Hopper-v4", "COLLECT": "1",
           "SAC_STEPS": "600",
           "ITERATIONS": "2",
           "COLLECT_FLAGS": "--learning-starts 400 --snapshot-every 200 --snapshot-eval-episodes 1 --random-size 600 "
                            "--medium-size 600 --expert-size 2500",
           "WORLD_MODEL_FLAGS": "--max-epochs 1",
           "VARIANT_FLAGS": "--rollout-batch-size 64 --rollout-length 3 --policy-steps 5 --eval-every 1 "
                            "--eval-episodes 1 --num-expert-trajs 3 --reward-horizon 20"}
    result = subprocess.run(["bash", "scripts/learning_check.sh", str(tmp_path)], cwd=ROOT, capture_output=True,
                            text=True,
                            timeout=600, env=env)
    assert result.returncode == 0, (result.stdout[-2000:], result.stderr[-3000:])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["env"] == "hopper" and set(summary["variants"]) == {"ml", "rank", "ml_rank"}
    for key in ("minutes", "random_return", "expert_return", "medium_replay_return"):
        assert np.isfinite(summary[key]), key
    for v in summary["variants"].values():
        assert np.isfinite(v["final_return"]) and np.isfinite(v["final_score"])
        with open(os.path.join(v["run_dir"], "progress.csv")) as f:
            returns = [float(r["eval_return"]) for r in csv.DictReader(f)]
        # the last three, here two
        assert len(returns) == 2 and v["final_return"] == pytest.approx(np.mean(returns[-3:]))
        # the score is against the collected random and expert policies, as D4RL's is against its own
        random_return, expert_return = summary["random_return"], summary["expert_return"]
        score = lambda r: 100 * (r - random_return) / (expert_return - random_return)  # noqa: E731
        assert v["final_score"] == pytest.approx(score(v["final_return"]))
        # the second half: evaluations after iteration 2 / 2, here iteration 2's alone
        assert v["second_half_return"] == pytest.approx(returns[1])
        assert v["second_half_score"] == pytest.approx(score(returns[1]))
    assert summary["minutes"] == sum(summary["stage_minutes"].values()) > 0
    assert (tmp_path / "learning_curves.png").stat().st_size > 0

    # a rerun skips what is finished and resumes a stopped variant (here: one whose log lost its final line) to the
    # new ITERATIONS from its checkpoint, in the same run directory
    log = tmp_path / "rank.log"
    log.write_text("".join(line for line in log.read_text().splitlines(True)
                           if not line.startswith("final normalized score")))
    collect_seconds = (tmp_path / "times" / "collect").read_text()
    result = subprocess.run(["bash", "scripts/learning_check.sh", str(tmp_path)], cwd=ROOT, capture_output=True,
                            text=True,
                            timeout=600, env={**env, "ITERATIONS": "3"})
    assert result.returncode == 0, (result.stdout[-2000:], result.stderr[-3000:])
    assert "resumed" in log.read_text() and log.read_text().splitlines()[-1].startswith("final normalized score")
    again = json.loads((tmp_path / "summary.json").read_text())
    assert again["variants"]["rank"]["run_dir"] == summary["variants"]["rank"]["run_dir"]
    with open(os.path.join(again["variants"]["rank"]["run_dir"], "progress.csv")) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    # after 1.5
    assert again["variants"]["rank"]["second_half_return"] == pytest.approx(np.mean([float(r["eval_return"])
                                                                                     for r in rows[1:]]))
    # stability over the evaluations after 1.5: swing the mean absolute change, dips those 30 points under the median
    low, high = again["random_return"], again["expert_return"]
    scores = [100 * (float(r["eval_return"]) - low) / (high - low) for r in rows[1:]]
    assert again["variants"]["rank"]["swing"] == pytest.approx(abs(scores[1] - scores[0]))
    assert again["variants"]["rank"]["dips"] == sum(s < np.median(scores) - 30 for s in scores)
    assert summary["variants"]["ml"]["swing"] is None  # one evaluation after the midpoint: no change to measure
    assert again["variants"]["ml"] == summary["variants"]["ml"]  # finished: not run again
    assert (tmp_path / "times" / "collect").read_text() == collect_seconds

    # data and world model made outside the script (no logs), and an older crashed attempt's run directory left over
    (tmp_path / "collect.log").unlink()
    (tmp_path / "world_model.log").unlink()
    (tmp_path / "runs" / "hopper-medium-replay__rankirl_ml__1__1000000000").mkdir()
    (tmp_path / "learning_curves.png").unlink()
    result = subprocess.run(["bash", "scripts/learning_check.sh", str(tmp_path)], cwd=ROOT, capture_output=True,
                            text=True,
                            timeout=600, env={**env, "ITERATIONS": "3"})
    assert result.returncode == 0, (result.stdout[-2000:], result.stderr[-3000:])
    assert json.loads((tmp_path / "summary.json").read_text())["variants"] == again["variants"]
    assert (tmp_path / "learning_curves.png").stat().st_size > 0 and "from 3 runs" in result.stdout


def test_learning_check_fails_loudly_when_a_variant_fails(tmp_path):
    # data and world model "made outside the script" (empty files it never opens: the variants stop at their flags)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "hopper_expert-v2.hdf5").touch()
    env = {**ONE_THREAD, "PYTHON": sys.executable, "ENV": "hopper", "ENV_ID": "Hopper-v4",
           "VARIANT_FLAGS": "--rollout-length 0", "DATA_DIR": str(tmp_path / "data")}
    # data that is not there: one line naming the file and what to do, before any stage runs
    result = subprocess.run(["bash", "scripts/learning_check.sh", str(tmp_path)], cwd=ROOT, capture_output=True,
                            text=True, timeout=60, env=env)
    assert result.returncode == 1 and result.stderr.strip().splitlines()[-1] == (
        f"error: {tmp_path}/data/hopper_medium_replay-v2.hdf5: no such file; set DATA_DIR, or COLLECT=1 to collect it")
    (tmp_path / "data" / "hopper_medium_replay-v2.hdf5").touch()
    (tmp_path / "runs" / "world_models").mkdir(parents=True)
    (tmp_path / "runs" / "world_models" / "hopper-medium-replay.pt").touch()
    result = subprocess.run(["bash", "scripts/learning_check.sh", str(tmp_path)], cwd=ROOT, capture_output=True,
                            text=True,
                            timeout=300, env=env)
    assert result.returncode == 1 and "error: a variant failed" in result.stderr, (result.stdout[-2000:],
                                                                                   result.stderr[-2000:])
    assert "--rollout-length 0: must be at least 1" in (tmp_path / "rank.log").read_text()
    assert not (tmp_path / "summary.json").exists()

    # one variant fails while the others run: the script stops them at once (SIGTERM, on which a variant checkpoints)
    fake_python = tmp_path / "fake_python"
    fake_python.write_text('#!/bin/bash\n'
                           'case "$1" in\n'
                           '  rankirl_ml.py) sleep 2; echo "error: fake failure" >&2; exit 1;;\n'  # once the others run
                           f'  *) sleep 60 & trap "kill $!; touch {tmp_path}/stopped_$1; exit 0" TERM; wait; exit 0;;\n'
                           'esac\n')
    fake_python.chmod(0o755)
    start = time.time()
    result = subprocess.run(["bash", "scripts/learning_check.sh", str(tmp_path)], cwd=ROOT, capture_output=True,
                            text=True,
                            timeout=300, env={**env, "PYTHON": str(fake_python), "VARIANT_FLAGS": ""})
    assert result.returncode == 1 and "error: a variant failed" in result.stderr, (result.stdout[-2000:],
                                                                                   result.stderr[-2000:])
    assert time.time() - start < 30  # not after the 60 s the others would take
    assert (tmp_path / "stopped_rankirl_rank.py").exists() and (tmp_path / "stopped_rankirl_ml_rank.py").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a machine without CUDA")
def test_benchmark_speed_on_cuda_without_a_gpu_says_so():
    result = subprocess.run([sys.executable, "scripts/benchmark_speed.py", "--device", "cuda"], cwd=ROOT,
                            capture_output=True,
                            text=True, timeout=300, env=ONE_THREAD)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1] == "error: --device cuda: no CUDA device here"


TINY_BENCHMARK = ["scripts/benchmark_speed.py", "--rollout-batch-size", "500", "--rollout-length", "3",
                  "--policy-steps", "5", "--sac-updates", "5", "--eval-episodes", "1"]
# what the README's speed table reports, which the default run measures: on every path, and on the flags' path
README_FIGURES = ("matmul_gflops", "ensemble_bmm_gflops", "onednn_matmul_gflops", "onednn_ensemble_gflops",
                  "ensemble_bf16_gflops", "sac_updates_per_s", "sac_gflops", "sac_efficiency", "iteration_seconds",
                  "reward_s", "rollout_s", "sac_s", "eval_s", "rollout_floor_s", "sac_floor_s")
FP32_ROLLOUTS = ("rollout_transitions_per_s", "rollout_efficiency", "rollout_gflops")
BF16_ROLLOUTS = ("rollout_bf16_transitions_per_s", "rollout_bf16_efficiency", "rollout_bf16_efficiency_over_bf16")
SWEEP_FIGURES = ("rollout_bf16_speedup", "sac_onednn_updates_per_s", "sac_onednn_gflops", "sac_onednn_efficiency",
                 "rollout_onednn_transitions_per_s", "rollout_onednn_efficiency", "rollout_onednn_speedup",
                 "world_model_steps_per_s", "world_model_onednn_steps_per_s", "rollout_silu_floor_s",
                 "rollout_bf16_silu_floor_s")


def _benchmark(tmp_path, *flags):
    out = tmp_path / "speed.json"
    result = subprocess.run([sys.executable, *TINY_BENCHMARK, *flags, "--json", str(out)], cwd=ROOT,
                            capture_output=True, text=True, timeout=600, env=ONE_THREAD)
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(out.read_text()), result.stdout


def _check_figures(figures, keys):
    for key in keys:
        assert np.isfinite(figures[key]) and figures[key] > 0, key
    for key in keys:  # a ratio of two timings: load moved one to 1.51 on 2 busy cores; a unit slip is 5x or more off
        if "efficiency" in key:
            assert 0 < figures[key] < 3, key
    # efficiencies are over the faster library's fp32 ceiling
    ceiling = max(figures["matmul_gflops"], figures["onednn_matmul_gflops"])
    assert figures["sac_efficiency"] == figures["sac_gflops"] / ceiling
    assert figures["iteration_seconds"] == sum(figures[k] for k in ("reward_s", "rollout_s", "sac_s", "eval_s"))
    # an update's FLOPs, counted here by hand for hopper (obs 11, act 3) at batch 256: forward F, backward 2F, and 1F
    # for the critics' input gradients in the actor's step; actor 11-256-256-256-6, each critic 14-256-256-256-1
    f_actor = 2 * 256 * (11 * 256 + 2 * 256 * 256 + 256 * 6)
    f_critic = 2 * 2 * 256 * (14 * 256 + 2 * 256 * 256 + 256)
    assert figures["sac_gflops"] * 1e9 / figures["sac_updates_per_s"] == pytest.approx(4 * f_actor + 6 * f_critic)
    # rollouts: per transition, the forward of all 7 members of hopper medium-replay's ensemble (U over all members,
    # the variants' default), 14-200-200-200-200-22 each, and the actor's
    per_step = 7 * 2 * (14 * 200 + 3 * 200 * 200 + 200 * 22) + 2 * (11 * 256 + 2 * 256 * 256 + 256 * 6)
    ensemble_ceiling = max(figures["ensemble_bmm_gflops"], figures["onednn_ensemble_gflops"])
    for path in ("", "bf16_"):
        if f"rollout_{path}transitions_per_s" in figures:
            assert (figures[f"rollout_{path}efficiency"] * ensemble_ceiling * 1e9
                    / figures[f"rollout_{path}transitions_per_s"] == pytest.approx(per_step))
    if "rollout_gflops" in figures:
        assert figures["rollout_gflops"] * 1e9 / figures["rollout_transitions_per_s"] == pytest.approx(per_step)


def _progress_lines(stdout):
    """The measurements' start lines `[t s] what ...` and end lines `[t s] what: result (s s)`, each start ended."""
    starts = re.findall(r"^\[ *([0-9.]+) s\] (.+) \.\.\.$", stdout, re.M)
    ends = re.findall(r"^\[ *([0-9.]+) s\] (.+): (.+) \(([0-9.]+) s\)$", stdout, re.M)
    assert starts and [what for _, what in starts] == [what for _, what, _, _ in ends]
    clock = [float(t) for line in zip(starts, ends) for t in (line[0][0], line[1][0])]
    assert clock == sorted(clock)
    return [what for _, what in starts]


@pytest.mark.parametrize("bf16", [False, True])
def test_benchmark_speed_default_run_measures_the_readme_figures(tmp_path, bf16):
    figures, stdout = _benchmark(tmp_path, *(["--bf16-rollouts"] if bf16 else []))
    flag_path, other_path = (BF16_ROLLOUTS, FP32_ROLLOUTS) if bf16 else (FP32_ROLLOUTS, BF16_ROLLOUTS)
    _check_figures(figures, README_FIGURES + flag_path)
    assert figures["bf16_rollouts"] == bf16 and not figures["all"] and not figures["onednn"] and figures["threads"] == 1
    assert not [key for key in other_path + SWEEP_FIGURES + ("one_thread",) if key in figures]  # behind --all
    # the flags' rollouts are the iteration's own, timed without filling the buffer
    transitions_per_s = figures[flag_path[0]]
    assert 500 * 3 / figures["rollout_s"] < transitions_per_s
    steps, warmed_up = _progress_lines(stdout), "bf16" if bf16 else "PyTorch's GEMMs"
    for what in ("setup: rankirl_rank.py and world_model.py imported, networks and data made",
                 "ceiling: 256 x 256 x 256 matmul, PyTorch's", "SAC updates, PyTorch's GEMMs, timing 1 of 1",
                 f"rollouts warm-up, 2048 x 2, {warmed_up}",
                 "reference iteration: agent rollouts and 10 reward steps",
                 "reference iteration: rollouts, 500 x 3" + (" in bf16" if bf16 else ""),
                 "reference iteration: 5 SAC updates", "reference iteration: 1 evaluation episodes"):
        assert what in steps, (what, steps)
    assert not [what for what in steps if "oneDNN's GEMMs" in what or "timing 1 of 1" in what and "rollouts" in what]
    assert f"{transitions_per_s:,.0f} transitions/s" in stdout
    assert "sac_efficiency" in stdout and figures["cpu"] and figures["benchmark_s"] > 0


def test_benchmark_speed_all_adds_the_sweep(tmp_path):
    figures, stdout = _benchmark(tmp_path, "--all", "--repeats", "1")
    _check_figures(figures, README_FIGURES + FP32_ROLLOUTS + BF16_ROLLOUTS + SWEEP_FIGURES)
    assert figures["all"] and not figures["bf16_rollouts"]
    assert "one_thread" not in figures  # already on one thread
    steps = _progress_lines(stdout)
    for what in ("SAC updates, oneDNN's GEMMs, timing 1 of 1", "rollouts, 500 x 3, PyTorch's GEMMs, timing 1 of 1",
                 "rollouts, 500 x 3, oneDNN's GEMMs, timing 1 of 1", "rollouts, 500 x 3, bf16, timing 1 of 1",
                 "world-model training, oneDNN's GEMMs, timing 1 of 1", "SiLU floor: rollout_silu_floor_s",
                 "reference iteration: rollouts, 500 x 3"):
        assert what in steps, (what, steps)


def test_benchmark_speed_all_runs_the_sweep_again_on_one_thread(monkeypatch, capsys):
    bench = load_script("scripts/benchmark_speed")
    runs = []

    def measure(s, args, full, repeats, progress, tag=""):
        runs.append((full, repeats, tag, torch.get_num_threads()))
        return dict(figure=float(torch.get_num_threads()))

    fake = type("Setup", (), dict(starts=[0] * 5, horizon=3, members=7))  # all that main reads of it
    monkeypatch.setattr(bench, "Setup", lambda args, device: fake)
    monkeypatch.setattr(bench, "measure", measure)
    torch.set_num_threads(2)
    try:
        results = bench.main(bench.Args(all=True))
        assert torch.get_num_threads() == 2
        assert runs == [(True, 2, "", 2), (True, 2, ", 1 thread", 1)]
        assert results["figure"] == 2 and results["one_thread"] == dict(threads=1, figure=1.0)
        runs.clear()
        results = bench.main(bench.Args())
        assert runs == [(False, 1, "", 2)] and "one_thread" not in results
    finally:
        torch.set_num_threads(1)
    assert "one_thread.figure" in capsys.readouterr().out


def test_benchmark_onednn_route_runs_pytorchs_math_on_onednn(monkeypatch):
    """The sweep's oneDNN figures time the same computation: under the benchmark's own route, SAC updates, a model
    step and world-model gradients agree with PyTorch's GEMMs to fp32 rounding, and oneDNN's GEMMs did run."""
    bench = load_script("scripts/benchmark_speed")
    v, wm = bench.load_variant("rankirl_rank"), bench.load_variant("world_model")
    calls, gemm = [], bench.onednn_gemm
    monkeypatch.setattr(bench, "onednn_gemm", lambda *a: calls.append(1) or gemm(*a))
    routes = {False: bench.nullcontext, True: bench.onednn_gemms}
    linear, baddbmm = torch.nn.functional.linear, torch.baddbmm

    def close(a, b):
        return a.shape == b.shape and (a - b).abs().max() <= 1e-4 * a.abs().max() + 1e-7

    results = {}
    for onednn, route in routes.items():
        calls.clear()
        torch.manual_seed(0)
        actor, qf, qf_target = v.Actor(11, 3), v.TwinQ(11, 3), v.TwinQ(11, 3)
        qf_target.load_state_dict(qf.state_dict())
        log_alpha = torch.zeros(1, requires_grad=True)
        optimizers = [torch.optim.Adam(m, lr=3e-4, fused=True)
                      for m in (actor.parameters(), qf.parameters(), [log_alpha])]
        batch = dict(observations=torch.randn(256, 11), actions=torch.rand(256, 3) * 2 - 1,
                     next_observations=torch.randn(256, 11), rewards=torch.randn(256),
                     dones=(torch.rand(256) < 0.1).float())
        model = v.GaussianEnsemble(11, 3, num_members=7).eval().requires_grad_(False)
        ensemble = wm.GaussianEnsemble(11, 3, num_members=7)
        wm_batch = torch.randn(7, 256, 11), torch.randn(7, 256, 3), 0.1 * torch.randn(7, 256, 11)
        with route():
            losses = [v.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers, v.Args(), -1.5)
                      for _ in range(3)]
            torch.manual_seed(1)
            step = v.model_step(model, batch["observations"], batch["actions"], "max-std")
            wm.gaussian_nll(ensemble, *wm_batch).backward()
        networks = list(actor.parameters()) + list(qf.parameters())
        results[onednn] = ([loss for update in losses for loss in update.values()], [p.grad for p in networks]
                           + [p.detach() for p in networks] + list(step) + [p.grad for p in ensemble.parameters()])
        assert (len(calls) > 0) == onednn
        assert torch.nn.functional.linear is linear and torch.baddbmm is baddbmm  # restored on leaving
    for a, b in zip(results[False][0], results[True][0]):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)
    for a, b in zip(results[False][1], results[True][1]):
        assert close(a, b)


def test_benchmark_uses_no_onednn_code_of_the_variants():
    """The variants and world_model.py keep no oneDNN path: the benchmark's oneDNN figures come from its own route."""
    source = open(os.path.join(ROOT, "scripts/benchmark_speed.py")).read()
    assert not re.findall(r"\b(?:v|wm|s\.v|s\.wm)\.\w*onednn\w*", source, re.I)


SCRIPTS_WITH_ARGS = ["rankirl_ml.py", "rankirl_rank.py", "rankirl_ml_rank.py", "world_model.py",
                     "scripts/make_dataset.py",
                     "scripts/benchmark_speed.py", "scripts/plot_results.py", "scripts/gpu_check.py", "scripts/grid.py",
                     "scripts/diagnose_falls.py"]


def _args_class(tree):
    return next(node for node in tree.body if isinstance(node, ast.ClassDef) and node.name == "Args")


def test_flag_docstrings_are_single_lines():
    # tyro 1.0.17 keeps a field docstring's line breaks in --help (and re-wraps each source line on its own), so a
    # docstring wrapped in the source shows ragged at any other terminal width: one line each, within 120 columns
    broken = []
    for path in SCRIPTS_WITH_ARGS:
        tree = ast.parse(open(os.path.join(ROOT, path)).read())
        args = _args_class(tree)
        for field, doc in zip(args.body, args.body[1:] + [None]):
            if isinstance(field, ast.AnnAssign):  # every flag has its --help line
                assert isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant), (path, field.target.id)
                assert doc.value.value.strip(), (path, field.target.id)
                if "\n" in doc.value.value:
                    broken.append(f"{path}: --{field.target.id.replace('_', '-')}")
    assert not broken, broken



def _variant_parts(path, other):
    """A variant's lines, and those where it may differ from `other`: its docstring, the reward-loss section, and
    the flags `other` lacks (their fields, comments and checks). Blank lines may differ anywhere."""
    source = open(os.path.join(ROOT, path)).read()
    lines, tree = source.splitlines(), ast.parse(source)
    flags = lambda t: {f.target.id for f in _args_class(t).body if isinstance(f, ast.AnnAssign)}
    own_flags = flags(tree) - flags(ast.parse(open(os.path.join(ROOT, other)).read()))
    args = _args_class(tree)
    start = next(i for i, line in enumerate(lines, 1) if line.startswith("# ---- reward loss"))
    end = next(i for i, line in enumerate(lines, 1) if line.startswith("# ---- end of the reward loss"))
    spans = [(1, tree.body[0].end_lineno), (start, end)]
    for field, doc in zip(args.body, args.body[1:] + [None]):  # in Args, only its own flags (docstrings, comments)
        if isinstance(field, ast.AnnAssign) and field.target.id in own_flags:
            spans.append((field.lineno, doc.end_lineno if isinstance(doc, ast.Expr) else field.end_lineno))
    spans += [(n, n) for n in range(args.lineno, args.end_lineno + 1) if lines[n - 1].strip().startswith("#")]
    spans += [(n.lineno, n.end_lineno) for n in ast.walk(tree) if isinstance(n, ast.If)
              and any(isinstance(a, ast.Attribute) and a.attr in own_flags for a in ast.walk(n.test))]
    spans += [(n.lineno, n.end_lineno) for n in ast.walk(tree) if isinstance(n, ast.Tuple)  # resolve()'s checks
              and any(isinstance(a, ast.Attribute) and a.attr in own_flags for a in ast.walk(n))]
    allowed = {n for first, last in spans for n in range(first, last + 1)}
    return lines, allowed | {n for n, line in enumerate(lines, 1) if not line.strip()}


def test_variants_differ_only_in_the_reward_loss_and_its_flags():
    for a, b in (("rankirl_ml.py", "rankirl_rank.py"), ("rankirl_rank.py", "rankirl_ml_rank.py")):
        (lines_a, allowed_a), (lines_b, allowed_b) = _variant_parts(a, b), _variant_parts(b, a)
        outside = []
        for tag, i1, i2, j1, j2 in difflib.SequenceMatcher(None, lines_a, lines_b, autojunk=False).get_opcodes():
            if tag != "equal":
                outside += [f"{a}:{n}" for n in range(i1 + 1, i2 + 1) if n not in allowed_a]
                outside += [f"{b}:{n}" for n in range(j1 + 1, j2 + 1) if n not in allowed_b]
        assert not outside, outside  # a shared part changed in one copy only


def test_variants_copy_world_models_data_and_model_code_unchanged():
    code = lambda obj: ast.dump(ast.parse(textwrap.dedent(inspect.getsource(obj))))  # comments aside
    wm = load_script("world_model")
    shared = ["download", "find_dataset", "load_dataset", "EnsembleLinear"]
    for name in ("rankirl_ml", "rankirl_rank", "rankirl_ml_rank"):
        variant = load_script(name)
        for obj in shared:
            assert code(getattr(variant, obj)) == code(getattr(wm, obj)), (name, obj)
        for method in ("__init__", "forward"):
            assert code(getattr(variant.GaussianEnsemble, method)) == code(getattr(wm.GaussianEnsemble,
                                                                                   method)), (name, method)
        assert variant.D4RL_URL == wm.D4RL_URL and variant.ENV_IDS == wm.ENV_IDS


def test_diagnose_falls_probes_a_finished_runs_falls(tmp_path, hopper_file, hopper_expert_file):
    """A 2-iteration run's hopper falls at once: each fall probed, model branches from before it run, JSON written."""
    run = lambda *a: subprocess.run([sys.executable, *a], cwd=ROOT, capture_output=True, text=True, timeout=600,
                                    env=ONE_THREAD)
    world_model = str(tmp_path / "hopper.pt")
    out = run("world_model.py", "--env", "hopper", "--dataset-path", hopper_file, "--save-path", world_model,
              "--max-epochs", "1", "--no-cuda", "--output-dir", str(tmp_path))
    assert out.returncode == 0, out.stderr[-3000:]
    out = run("rankirl_ml.py", "--env", "hopper", "--dataset-path", hopper_file, "--expert-dataset-path",
              hopper_expert_file, "--world-model-path", world_model, "--output-dir", str(tmp_path / "runs"),
              "--iterations", "2", "--policy-steps", "10", "--rollout-batch-size", "128", "--eval-every", "1",
              "--eval-episodes", "1", "--num-expert-trajs", "5", "--no-cuda")
    assert out.returncode == 0, out.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").glob("hopper-medium-replay__rankirl_ml__1__*")
    out = run("scripts/diagnose_falls.py", str(run_dir), "--episodes", "2", "--branches", "4", "--model-horizon", "30",
              "--reference-states", "500", "--json", str(tmp_path / "falls.json"))
    assert out.returncode == 0, out.stderr[-3000:]
    (result,) = json.load(open(tmp_path / "falls.json"))
    assert result["iteration"] == 2 and len(result["episodes"]) == 2
    falls = [e for e in result["episodes"] if e["fell"]]
    assert falls, result["episodes"]  # an untrained hopper falls within its first hundred steps
    for episode in falls:
        probes = {p["before_fall"]: p for p in episode["probes"] if p["at"] != "t = 50"}
        assert all(p["at"] == f"T - {k}" for k, p in probes.items())
        assert 5 in probes and all(probes[k]["t"] == episode["length"] - k for k in probes)
        assert all(p["dist_data"] > 0 and p["penalty"] >= 0 and p["disagreement"] >= 0 for p in probes.values())
        assert all(0 <= m["ended"] <= 1 for m in episode["model_ends"]) and episode["model_ends"][0]["before_fall"] == 5
    assert result["model_episodes"]["horizon"] == 30 and 1 <= result["model_episodes"]["median_length"] <= 30
    assert result["on_data"]["penalty"] > 0 and "fell" in out.stdout and "model branches from T - 5" in out.stdout
    out = run("scripts/diagnose_falls.py", str(tmp_path))
    assert out.returncode != 0 and out.stderr.strip().splitlines()[-1] == (
        f"error: {tmp_path}: no args.json; pass the directory of a finished run")
