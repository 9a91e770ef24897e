"""The CUDA path's checks on a GPU (issue #24), in one process, as one JSON file; scripts/gpu_check.sh runs it.

    python scripts/gpu_check.py --out DIR              # on a CUDA device: DIR/gpu_check.json
    python scripts/gpu_check.py --out DIR --dry-run    # the same steps on CPU at tiny sizes, CUDA-only ones skipped

Steps, each recorded as ok, failed (with why) or skipped:
- pytest: `pytest tests -k cuda`;
- syncs: host syncs under torch.cuda.set_sync_debug_mode("warn") of one SAC update, a CUDA-graph capture, a PAL reward
  update of 1 and of 5 steps, and a rollout added to the model buffer;
- graphs: eager and graph SAC updates from the same seed, their largest loss and weight differences;
- resumes: a CPU run resumed on CUDA, an eager run resumed with graphs, a graph run resumed against the unbroken one;
- benchmark: scripts/benchmark_speed.py with K = 50 and K = 10 (SAC eager and as graphs, rollouts fp32 and bf16, the
  reference iteration by phase).
"""

import csv
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
import traceback
import warnings
from dataclasses import dataclass

import gymnasium as gym
import h5py
import numpy as np
import torch
import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclass
class Args:
    out: str = "gpu_check_out"
    """folder for gpu_check.json and the logs"""
    dry_run: bool = False
    """the same steps on CPU at tiny sizes; CUDA-only steps are reported as skipped"""


def load_variant(name: str):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def count_syncs(fn) -> int:
    """The host syncs fn makes on CUDA, as torch's sync debug mode warns of them (0 on CPU, where none is seen)."""
    if not torch.cuda.is_available():
        fn()
        return 0
    torch.cuda.synchronize()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sum("synchroniz" in str(w.message) for w in caught)


def sac_setup(v, device, capturable: bool, seed: int = 0):
    """Networks, optimizers, data and a filled model buffer, as the main loop has them, from one seed."""
    torch.manual_seed(seed)
    def rows(n: int) -> dict:
        return dict(observations=torch.randn(n, 11, device=device), actions=torch.rand(n, 3, device=device) * 2 - 1,
                    next_observations=torch.randn(n, 11, device=device))

    dataset = dict(**rows(1000), terminals=(torch.rand(1000, device=device) < 0.05).float())
    buffer = v.ModelBuffer(5000, 11, 3, device)
    buffer.add(dict(**rows(3000), dones=torch.zeros(3000, device=device), penalties=torch.rand(3000, device=device)))
    actor, qf, qf_target = v.Actor(11, 3).to(device), v.TwinQ(11, 3).to(device), v.TwinQ(11, 3).to(device)
    qf_target.load_state_dict(qf.state_dict())
    reward_net = v.RewardNet(11, 3).to(device).eval()
    log_alpha = torch.zeros(1, device=device, requires_grad=True)
    optimizers = [torch.optim.Adam(p, lr=3e-4, fused=True, capturable=capturable)
                  for p in (actor.parameters(), qf.parameters(), [log_alpha])]
    args = v.Args()

    def policy_updates(n: int) -> dict:
        for _ in range(n):
            batch = v.sac_batch(dataset, buffer, reward_net, 256, 12, 1.0)
            info = v.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers, args, -3.0)
        return info

    def params() -> list:
        return [p.detach().clone() for m in (actor, qf, qf_target) for p in m.parameters()]

    return policy_updates, params


def check_syncs(v, device) -> dict:
    """Host syncs of the hot loops' pieces; on CPU the same calls run, uncounted."""
    result = {}
    policy_updates, _ = sac_setup(v, device, capturable=device.type == "cuda")
    policy_updates(1)  # lazy initializations first
    result["sac_update"] = count_syncs(lambda: policy_updates(1))
    if device.type == "cuda":
        result["capture"] = count_syncs(lambda: v.capture_cuda_graph(lambda: policy_updates(10)))
    torch.manual_seed(0)
    args, agent_mask = v.Args(), torch.rand(10, 200, device=device) < 0.9
    agent_sa, expert_sa = torch.randn(10, 200, 14, device=device), torch.randn(10, 200, 14, device=device) + 1
    expert_mask = torch.ones(10, 200, dtype=torch.bool, device=device)
    reward_net = v.RewardNet(11, 3).to(device).eval()
    optimizer = torch.optim.Adam(reward_net.parameters(), lr=1e-4, fused=True)
    for steps in (1, 5):  # patience 100: every step is taken, each with its held-out loss
        result[f"pal_reward_update_{steps}_steps"] = count_syncs(lambda: v.update_reward(
            reward_net, optimizer, agent_sa, agent_mask, expert_sa, expert_mask, steps, 100, args))
    result["pal_reward_per_step"] = (result["pal_reward_update_5_steps"] - result["pal_reward_update_1_steps"]) / 4
    model = v.GaussianEnsemble(11, 3, num_members=5, num_elites=5).to(device).eval().requires_grad_(False)
    actor, buffer = v.Actor(11, 3).to(device), v.ModelBuffer(100_000, 11, 3, device)
    starts = torch.randn(2000, 11, device=device)
    starts[:, 0] = 1.25  # a healthy hopper's height
    branch = v.rollout(actor, model, starts, 5, v.hopper_done, "max-std")
    result["rollout_into_buffer"] = count_syncs(lambda: buffer.add_rollout(branch))
    if device.type == "cuda":
        assert result["sac_update"] == 0, result
    return dict(counted=device.type == "cuda", **result)  # on CPU the calls ran, no sync was counted


def check_graphs(v, device) -> dict:
    """30 SAC updates eagerly, and as a 10-update graph's warm-up and 2 replays, from the same seed."""
    eager, eager_params = sac_setup(v, device, capturable=True)
    info_eager = eager(30)
    params_eager = eager_params()
    graphed, graph_params = sac_setup(v, device, capturable=True)
    graph, info_graph = v.capture_cuda_graph(lambda: graphed(10))
    for _ in range(2):
        graph.replay()
    torch.cuda.synchronize()
    loss_diff = max((info_eager[k] - info_graph[k]).abs().max().item() for k in info_eager)
    weight_diff = max((a - b).abs().max().item() for a, b in zip(params_eager, graph_params()))
    assert loss_diff < 1e-3 and weight_diff < 1e-3, (loss_diff, weight_diff)
    return dict(max_loss_difference=loss_diff, max_weight_difference=weight_diff,
                identical=loss_diff == weight_diff == 0)


def write_hopper_data(path: str, steps: int, seed: int) -> str:
    """A D4RL-layout file of random Hopper-v4 steps (rewards NaN: no variant reads them)."""
    env, rng, rows = gym.make("Hopper-v4"), np.random.default_rng(seed), []
    obs, _ = env.reset(seed=seed)
    while len(rows) < steps:
        act = rng.uniform(-1, 1, 3).astype(np.float32)
        next_obs, _, terminated, truncated, _ = env.step(act)
        rows.append((obs, act, next_obs, terminated, truncated or len(rows) == steps - 1))
        obs = env.reset()[0] if terminated or truncated else next_obs
    obs, act, next_obs, terminals, timeouts = (np.array(x) for x in zip(*rows))
    with h5py.File(path, "w") as f:
        f["observations"], f["actions"], f["next_observations"] = obs, act, next_obs
        f["rewards"], f["terminals"], f["timeouts"] = np.full(steps, np.nan), terminals, timeouts & ~terminals
    return path


def check_resumes(out: str, cuda: bool) -> dict:
    """Short runs of rankirl_rank.py stopped and resumed: on another device, with graphs, and against the unbroken."""
    data = os.path.join(out, "data")
    os.makedirs(data, exist_ok=True)
    flags = ["--env", "hopper", "--dataset-path", write_hopper_data(f"{data}/hopper.hdf5", 3000, 0),
             "--expert-dataset-path", write_hopper_data(f"{data}/expert.hdf5", 600, 1), "--world-model-path",
             f"{data}/wm.pt", "--policy-steps", "10", "--rollout-batch-size", "64", "--rollout-length", "3",
             "--eval-every", "1", "--eval-episodes", "1", "--num-expert-trajs", "3", "--reward-horizon", "20",
             "--model-retain-iterations", "2"]

    def run(*command: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, *command], cwd=ROOT, capture_output=True, text=True, timeout=300)

    done = run("world_model.py", "--env", "hopper", "--dataset-path", f"{data}/hopper.hdf5", "--save-path",
               f"{data}/wm.pt", "--max-epochs", "1", "--num-members", "3", "--num-elites", "2", "--output-dir", data)
    assert done.returncode == 0, done.stderr[-2000:]

    def variant_run(name: str, first: list, then: list, iterations=(2, 3)) -> list:
        """A run of `first` flags for iterations[0], resumed with `then` to iterations[1]: its progress rows."""
        root = os.path.join(out, name)
        done = run("rankirl_rank.py", *flags, *first, "--iterations", str(iterations[0]), "--output-dir", root)
        assert done.returncode == 0, done.stderr[-2000:]
        if then is not None:
            (run_dir,) = [os.path.join(root, d) for d in os.listdir(root) if d.startswith("hopper-")]
            done = run("rankirl_rank.py", *flags, *then, "--iterations", str(iterations[1]), "--output-dir", root,
                       "--resume", run_dir)
            assert done.returncode == 0, done.stderr[-2000:]
        (run_dir,) = [os.path.join(root, d) for d in os.listdir(root) if d.startswith("hopper-")]
        with open(os.path.join(run_dir, "progress.csv")) as f:
            return [{k: v for k, v in row.items() if k != "wall_time_s"} for row in csv.DictReader(f)]

    result = dict(cpu_run_resumed_on_cuda=len(variant_run("cpu_then_cuda", ["--no-cuda"], ["--cuda"])))
    result["world_model_resumed_equals_unbroken"] = world_model_resumed(data, cuda)
    if not cuda:
        return result  # the others need --cuda-graph-updates
    result["eager_run_resumed_with_graphs"] = len(variant_run("eager_then_graphs", ["--cuda"],
                                                              ["--cuda", "--cuda-graph-updates", "5"]))
    graphs = ["--cuda", "--cuda-graph-updates", "5"]
    unbroken = variant_run("graphs_unbroken", graphs, None, iterations=(4, 4))
    resumed = variant_run("graphs_resumed", graphs, graphs, iterations=(2, 4))
    result["graph_run_resumed_equals_unbroken"] = resumed == unbroken
    result["graph_run_returns"] = dict(unbroken=[r["eval_return"] for r in unbroken],
                                       resumed=[r["eval_return"] for r in resumed])
    return result


def world_model_resumed(data: str, cuda: bool) -> bool:
    """world_model.py stopped by SIGTERM after its first epoch, then rerun: does it save the unbroken fit's weights?"""
    def command(name: str) -> list:
        return [sys.executable, "world_model.py", "--env", "hopper", "--dataset-path", f"{data}/hopper.hdf5",
                "--save-path", f"{data}/{name}.pt", "--max-epochs", "4", "--patience", "50", "--num-members", "3",
                "--num-elites", "2", "--output-dir", data, "--cuda" if cuda else "--no-cuda"]

    done = subprocess.run(command("wm_unbroken"), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    stopped = subprocess.Popen(command("wm_resumed"), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
    for line in stopped.stdout:
        if line.startswith("epoch 1:"):
            stopped.send_signal(signal.SIGTERM)
            break
    assert stopped.wait(timeout=300) == 0 and os.path.isfile(f"{data}/wm_resumed.training.pt"), stopped.stdout.read()
    done = subprocess.run(command("wm_resumed"), cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "resuming from epoch" in done.stdout, done.stderr[-2000:]
    a, b = (torch.load(f"{data}/{name}.pt", weights_only=True)["state_dict"] for name in ("wm_unbroken", "wm_resumed"))
    return all(torch.equal(a[k], b[k]) for k in a)


def run_pytest(out: str) -> dict:
    done = subprocess.run([sys.executable, "-m", "pytest", "tests", "-k", "cuda", "-q", "-p", "no:cacheprovider"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    with open(os.path.join(out, "pytest.log"), "w") as f:
        f.write(done.stdout + done.stderr)
    assert done.returncode == 0, done.stdout[-2000:]
    return dict(summary=done.stdout.strip().splitlines()[-1])


def run_benchmark(out: str, dry_run: bool) -> dict:
    """The speed figures: on CUDA with K = 50 and 10 at the reference sizes; on CPU, tiny, eager."""
    sizes = ["--device", "cpu", "--rollout-batch-size", "500", "--rollout-length", "3", "--policy-steps", "10",
             "--sac-updates", "5", "--eval-episodes", "1", "--repeats", "1"] if dry_run else ["--device", "cuda"]
    figures = {}
    for k in ([0] if dry_run else [50, 10]):
        path = os.path.join(out, f"benchmark_k{k}.json")
        done = subprocess.run([sys.executable, "scripts/benchmark_speed.py", *sizes, "--cuda-graph-updates", str(k),
                               "--json", path], cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        with open(path) as f:
            figures[f"k{k}"] = json.load(f)
    return figures


if __name__ == "__main__":
    args = tyro.cli(Args)
    os.makedirs(args.out, exist_ok=True)
    cuda = torch.cuda.is_available() and not args.dry_run
    if not cuda and not args.dry_run:
        raise SystemExit("error: no CUDA device here; --dry-run runs the steps on CPU")
    device = torch.device("cuda" if cuda else "cpu")
    v = load_variant("rankirl_rank")
    report = dict(device=torch.cuda.get_device_name() if cuda else "cpu", torch=torch.__version__, dry_run=args.dry_run,
                  steps={})
    steps = dict(pytest=lambda: run_pytest(args.out), syncs=lambda: check_syncs(v, device),
                 graphs=(lambda: check_graphs(v, device)) if cuda else None,
                 resumes=lambda: check_resumes(args.out, cuda), benchmark=lambda: run_benchmark(args.out, args.dry_run))
    for name, step in steps.items():
        start = time.time()
        if step is None:
            report["steps"][name] = dict(status="skipped", why="needs CUDA")
        else:
            try:
                report["steps"][name] = dict(status="ok", **step())
            except Exception as e:  # one step's failure is reported, and the others still run
                report["steps"][name] = dict(status="failed", why=f"{type(e).__name__}: {e}",
                                             traceback=traceback.format_exc()[-3000:])
        report["steps"][name]["seconds"] = round(time.time() - start, 1)
        print(f"{name}: {report['steps'][name]['status']} ({report['steps'][name]['seconds']} s)", flush=True)
        with open(os.path.join(args.out, "gpu_check.json"), "w") as f:
            json.dump(report, f, indent=2, default=str)
    failed = [name for name, step in report["steps"].items() if step["status"] == "failed"]
    print(f"gpu_check: {len(report['steps']) - len(failed)} of {len(report['steps'])} steps ok or skipped"
          + (f"; failed: {', '.join(failed)}" if failed else "") + f"; {os.path.join(args.out, 'gpu_check.json')}")
    sys.exit(1 if failed else 0)
