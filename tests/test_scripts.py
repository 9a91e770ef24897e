"""scripts/ at tiny budgets, and what holds across the scripts: one-line flag help, the variants' shared code."""

import ast
import csv
import difflib
import inspect
import json
import os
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
        writer = csv.DictWriter(f, fieldnames=["iteration", "sac_updates", "wall_time_s", "eval_return", "normalized_score"])
        writer.writeheader()
        for i, s in enumerate(scores, 1):
            writer.writerow(dict(iteration=5 * i, sac_updates=5000 * i, wall_time_s=10 * i, eval_return=30 * s, normalized_score=s))
    return str(run_dir)


def test_mean_std_averages_runs_over_their_common_iterations():
    plot = load_script("scripts/plot_results")
    # a run evaluated every 5 iterations, and one every 10 that went on longer
    iterations, mean, std = plot.mean_std([(np.array([5, 10, 15, 20]), np.array([1.0, 2.0, 3.0, 4.0])),
                                           (np.array([10, 20, 30]), np.array([4.0, 6.0, 9.0]))])
    assert iterations.tolist() == [10, 20]
    np.testing.assert_allclose(mean, [3.0, 5.0])
    np.testing.assert_allclose(std, [1.0, 1.0])


def test_plot_results_draws_a_png(tmp_path):
    runs = [fake_run(tmp_path, "hopper", dataset, variant, seed, np.linspace(0, 50 + seed, 6))
            for dataset in ("medium-replay", "medium-expert") for variant in ("rankirl_ml", "rankirl_rank") for seed in (1, 2)]
    out = tmp_path / "fig" / "curves.png"
    result = subprocess.run([sys.executable, "scripts/plot_results.py", *runs, "--out", str(out)], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert os.listdir(out.parent) == ["curves.png"]
    # the final value is the mean of the last three evaluations, here 40.8 and 41.6
    assert "hopper medium-replay rankirl_rank: final normalized_score 40.8 (seed 1), 41.6 (seed 2); mean 41.2 +- 0.4" in result.stdout
    # and the IQM with its stratified bootstrap interval (scripts/grid.py's statistics): two seeds, so the IQM is their
    # mean, and the resamples' 2.5th and 97.5th percentiles are the two seeds' own values
    assert ("rankirl_rank: final normalized_score 40.8 (seed 1), 41.6 (seed 2); mean 41.2 +- 0.4; "
            "IQM 41.2 [40.8, 41.6] (95% stratified bootstrap CI)") in result.stdout
    # the coverage panel pools each dataset's runs: four per dataset here, finals 40.8 and 41.6 twice
    assert "hopper medium-expert model, all variants: final normalized_score mean 41.2 +- 0.4 over 4 runs" in result.stdout
    bad = subprocess.run([sys.executable, "scripts/plot_results.py", str(tmp_path), "--out", str(out)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "not a rankirl run directory" in bad.stderr and "Traceback" not in bad.stderr
    # fake runs have no episode_length column (runs from before 2026-12-14)
    old = subprocess.run([sys.executable, "scripts/plot_results.py", runs[0], "--metric", "episode_length", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert old.returncode != 0 and "Traceback" not in old.stderr
    assert old.stderr.strip().splitlines()[-1] == f"error: {os.path.join(runs[0], 'progress.csv')}: no episode_length column, or no rows; pick another --metric"


def test_learning_check_pipeline_at_a_tiny_budget(tmp_path):
    env = {**ONE_THREAD, "PYTHON": sys.executable, "ENV": "hopper", "ENV_ID": "Hopper-v4", "SAC_STEPS": "1500", "ITERATIONS": "2",
           "COLLECT_FLAGS": "--learning-starts 500 --snapshot-every 500 --snapshot-eval-episodes 1 --random-size 600 "
                            "--medium-size 600 --expert-size 2500",
           "WORLD_MODEL_FLAGS": "--max-epochs 1",
           "VARIANT_FLAGS": "--rollout-batch-size 64 --rollout-length 3 --policy-steps 5 --eval-every 1 --eval-episodes 1 "
                            "--num-expert-trajs 3 --reward-horizon 20"}
    result = subprocess.run(["bash", "scripts/learning_check.sh", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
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
        assert len(returns) == 2 and v["final_return"] == pytest.approx(np.mean(returns[-3:]))  # the last three, here two
        # the score is against the collected random and expert policies, as D4RL's is against its own
        random_return, expert_return = summary["random_return"], summary["expert_return"]
        assert v["final_score"] == pytest.approx(100 * (v["final_return"] - random_return) / (expert_return - random_return))
        # the second half: evaluations after iteration 2 / 2, here iteration 2's alone
        assert v["second_half_return"] == pytest.approx(returns[1])
        assert v["second_half_score"] == pytest.approx(100 * (returns[1] - random_return) / (expert_return - random_return))
    assert summary["minutes"] == sum(summary["stage_minutes"].values()) > 0
    assert (tmp_path / "learning_curves.png").stat().st_size > 0

    # a rerun skips what is finished and resumes a stopped variant (here: one whose log lost its final line) to the
    # new ITERATIONS from its checkpoint, in the same run directory
    log = tmp_path / "rank.log"
    log.write_text("".join(line for line in log.read_text().splitlines(True) if not line.startswith("final normalized score")))
    collect_seconds = (tmp_path / "times" / "collect").read_text()
    result = subprocess.run(["bash", "scripts/learning_check.sh", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                            timeout=600, env={**env, "ITERATIONS": "3"})
    assert result.returncode == 0, (result.stdout[-2000:], result.stderr[-3000:])
    assert "resumed" in log.read_text() and log.read_text().splitlines()[-1].startswith("final normalized score")
    again = json.loads((tmp_path / "summary.json").read_text())
    assert again["variants"]["rank"]["run_dir"] == summary["variants"]["rank"]["run_dir"]
    with open(os.path.join(again["variants"]["rank"]["run_dir"], "progress.csv")) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    assert again["variants"]["rank"]["second_half_return"] == pytest.approx(np.mean([float(r["eval_return"]) for r in rows[1:]]))  # after 1.5
    assert again["variants"]["ml"] == summary["variants"]["ml"]  # finished: not run again
    assert (tmp_path / "times" / "collect").read_text() == collect_seconds

    # data and world model made outside the script (no logs), and an older crashed attempt's run directory left over
    (tmp_path / "collect.log").unlink()
    (tmp_path / "world_model.log").unlink()
    (tmp_path / "runs" / "hopper-medium-replay__rankirl_ml__1__1000000000").mkdir()
    (tmp_path / "learning_curves.png").unlink()
    result = subprocess.run(["bash", "scripts/learning_check.sh", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                            timeout=600, env={**env, "ITERATIONS": "3"})
    assert result.returncode == 0, (result.stdout[-2000:], result.stderr[-3000:])
    assert json.loads((tmp_path / "summary.json").read_text())["variants"] == again["variants"]
    assert (tmp_path / "learning_curves.png").stat().st_size > 0 and "from 3 runs" in result.stdout


def test_learning_check_fails_loudly_when_a_variant_fails(tmp_path):
    # data and world model "made outside the script" (empty files it never opens: the variants stop at their flags)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "hopper_expert-v2.hdf5").touch()
    (tmp_path / "runs" / "world_models").mkdir(parents=True)
    (tmp_path / "runs" / "world_models" / "hopper-medium-replay.pt").touch()
    env = {**ONE_THREAD, "PYTHON": sys.executable, "ENV": "hopper", "ENV_ID": "Hopper-v4", "VARIANT_FLAGS": "--rollout-length 0"}
    result = subprocess.run(["bash", "scripts/learning_check.sh", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                            timeout=300, env=env)
    assert result.returncode == 1 and "error: a variant failed" in result.stderr, (result.stdout[-2000:], result.stderr[-2000:])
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
    result = subprocess.run(["bash", "scripts/learning_check.sh", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                            timeout=300, env={**env, "PYTHON": str(fake_python), "VARIANT_FLAGS": ""})
    assert result.returncode == 1 and "error: a variant failed" in result.stderr, (result.stdout[-2000:], result.stderr[-2000:])
    assert time.time() - start < 30  # not after the 60 s the others would take
    assert (tmp_path / "stopped_rankirl_rank.py").exists() and (tmp_path / "stopped_rankirl_ml_rank.py").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a machine without CUDA")
def test_benchmark_speed_on_cuda_without_a_gpu_says_so():
    result = subprocess.run([sys.executable, "scripts/benchmark_speed.py", "--device", "cuda"], cwd=ROOT, capture_output=True,
                            text=True, timeout=300, env=ONE_THREAD)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1] == "error: --device cuda: no CUDA device here"


def test_benchmark_speed_writes_its_figures(tmp_path):
    out = tmp_path / "speed.json"
    result = subprocess.run([sys.executable, "scripts/benchmark_speed.py", "--rollout-batch-size", "500", "--rollout-length", "3",
                             "--policy-steps", "5", "--sac-updates", "5", "--eval-episodes", "1", "--bf16-rollouts", "--onednn", "--json", str(out)],
                            cwd=ROOT, capture_output=True, text=True, timeout=300, env=ONE_THREAD)
    assert result.returncode == 0, result.stderr[-2000:]
    figures = json.loads(out.read_text())
    for key in ("sac_updates_per_s", "sac_efficiency", "rollout_efficiency", "rollout_bf16_speedup", "iteration_seconds", "reward_s",
                "rollout_s", "sac_s", "eval_s", "rollout_floor_s", "sac_floor_s", "onednn_matmul_gflops", "sac_onednn_updates_per_s",
                "sac_onednn_efficiency", "rollout_onednn_efficiency", "rollout_onednn_speedup", "world_model_steps_per_s",
                "world_model_onednn_steps_per_s", "ensemble_bf16_gflops", "rollout_bf16_efficiency_over_bf16",
                "rollout_silu_floor_s", "rollout_bf16_silu_floor_s"):
        assert figures[key] > 0, key
    # efficiencies are over the faster library's fp32 ceiling
    assert figures["sac_efficiency"] == figures["sac_gflops"] / max(figures["matmul_gflops"], figures["onednn_matmul_gflops"])
    assert figures["iteration_seconds"] == sum(figures[k] for k in ("reward_s", "rollout_s", "sac_s", "eval_s"))
    # an update's FLOPs, counted here by hand for hopper (obs 11, act 3) at batch 256: forward F, backward 2F, and 1F
    # for the critics' input gradients in the actor's step; actor 11-256-256-256-6, each critic 14-256-256-256-1
    f_actor, f_critic = 2 * 256 * (11 * 256 + 2 * 256 * 256 + 256 * 6), 2 * 2 * 256 * (14 * 256 + 2 * 256 * 256 + 256)
    assert figures["sac_gflops"] * 1e9 / figures["sac_updates_per_s"] == pytest.approx(4 * f_actor + 6 * f_critic)
    # rollouts: per transition, the 5 elites' 14-200-200-200-200-22 forward and the actor's
    per_step = 5 * 2 * (14 * 200 + 3 * 200 * 200 + 200 * 22) + 2 * (11 * 256 + 2 * 256 * 256 + 256 * 6)
    assert figures["rollout_gflops"] * 1e9 / figures["rollout_transitions_per_s"] == pytest.approx(per_step)
    assert "sac_efficiency" in result.stdout and figures["cpu"]


SCRIPTS_WITH_ARGS = ["rankirl_ml.py", "rankirl_rank.py", "rankirl_ml_rank.py", "world_model.py", "scripts/make_dataset.py",
                     "scripts/benchmark_speed.py", "scripts/plot_results.py", "scripts/grid.py"]


def _args_class(tree):
    return next(node for node in tree.body if isinstance(node, ast.ClassDef) and node.name == "Args")


def test_flag_docstrings_are_single_lines():
    # tyro prints a field docstring's line breaks as they are, so a wrapped docstring shows in --help broken mid-sentence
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
    shared = ["d4rl_file_name", "download", "find_dataset", "load_dataset", "EnsembleLinear", "OneDNNLinear", "use_onednn"]
    for name in ("rankirl_ml", "rankirl_rank", "rankirl_ml_rank"):
        variant = load_script(name)
        for obj in shared:
            assert code(getattr(variant, obj)) == code(getattr(wm, obj)), (name, obj)
        for method in ("__init__", "forward"):
            assert code(getattr(variant.GaussianEnsemble, method)) == code(getattr(wm.GaussianEnsemble, method)), (name, method)
        assert variant.D4RL_URL == wm.D4RL_URL and variant.ENV_IDS == wm.ENV_IDS
