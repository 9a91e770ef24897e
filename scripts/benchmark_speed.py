"""How fast rankirl runs here, and how close to this machine's limits: prints a table, writes JSON.

    python scripts/benchmark_speed.py --device cpu --json speed.json

Uses the variant script's own code (rankirl_rank.py, imported by path) on the chosen device, in one process, so
the ratios compare like with like:
- the ceiling: GFLOP/s of a plain fp32 matmul at the SAC layer shape (256 x 256 x 256) and of the ensemble's
  batched matmul at the rollout shape ([elites, rows, 200] x [elites, 200, 200]; rows: 2048 on CPU, the whole
  batch on a GPU), each through PyTorch's default (MKL on CPU) and, on CPU, through oneDNN (the variants'
  --onednn); the faster of the two is the fp32 ceiling;
- SAC: updates per second and `sac_efficiency` = the FLOP rate of those updates over the fp32 ceiling, on the
  default path and with --onednn (`sac_onednn_*`), and on CUDA also as replays of a captured CUDA graph of
  --cuda-graph-updates updates (`sac_graph_*`, the variants' --cuda-graph-updates);
- rollouts: model transitions per second at `--rollout-batch-size` x h with the full penalty, and
  `rollout_efficiency` over the batched-matmul fp32 ceiling, on the default path, with --onednn and with bf16
  matmuls (--bf16-rollouts), and their speed-ups; bf16 rollouts also over the bf16 batched-matmul ceiling
  (`ensemble_bf16_gflops`, on AMX where the CPU has it) as `rollout_bf16_efficiency_over_bf16`;
- `iteration_seconds`: one reference-setting iteration (hopper, h = 43, 50,000 starts, 1000 SAC updates, a
  reward update, an evaluation) on the paths --onednn, --bf16-rollouts and, on CUDA, --cuda-graph-updates choose
  (the graph captured beforehand, as in a run once its model buffer is full), split by phase, on data and a
  world model the benchmark makes itself (random hopper transitions and an untrained ensemble: the timings do not
  depend on what the weights are, since rollouts do the same work whatever terminates and evaluation is capped by
  --eval-episodes of the real env);
- world-model training steps per second (world_model.py's loss and fused Adam, 7 members x 256), both ways;
- `rollout_floor_s`, `sac_floor_s`: the two big phases' FLOPs at the fp32 ceilings, the fastest they could be here.
- `rollout_silu_floor_s`, `rollout_bf16_silu_floor_s`: the rollouts' model SiLUs at this device's SiLU rate, fp32
  and bf16: elementwise work that no faster GEMM removes.
"""

import importlib.util
import json
import os
import platform
import time
from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np
import torch
import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclass
class Args:
    device: Literal["cpu", "cuda"] = "cpu"
    """where to measure"""
    json: Optional[str] = None
    """write the figures to this JSON file"""
    rollout_batch_size: int = 50_000
    """start states per iteration (the reference setting)"""
    rollout_length: int = 43
    """model rollout horizon h (hopper's reference setting)"""
    policy_steps: int = 1000
    """SAC updates in the iteration"""
    sac_updates: int = 200
    """SAC updates timed for updates per second"""
    eval_episodes: int = 10
    """evaluation episodes in the iteration"""
    bf16_rollouts: bool = False
    """run the iteration's rollouts with the variants' --bf16-rollouts (every path's rollout speed is always measured)"""
    onednn: bool = False
    """run the iteration with the variants' --onednn (SAC and rollouts are always measured both ways on CPU)"""
    cuda_graph_updates: int = 50
    """on CUDA: SAC updates per captured graph, for `sac_graph_*` and the iteration (0: the iteration runs eagerly)"""
    # on a shared machine the hypervisor's steal comes and goes, so the best of several interleaved timings is kept
    repeats: int = 2
    """timings of SAC and of the rollouts repeated this often, the paths interleaved, and the best kept"""
    seed: int = 1
    """seed of torch and numpy"""


def load_variant(name: str):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def timed(fn, device, repeat: int, warmup: bool = True) -> float:
    """Seconds per call, after a warm-up call unless the caller has warmed up."""
    if warmup:
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - start) / repeat


def cpu_model() -> str:
    """The CPU's model name: speeds (and, through the math libraries' code paths, float results) depend on it."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown"


def mlp_flops(dims, batch: int) -> float:
    """Forward FLOPs of a dense stack: 2 * batch * sum(in * out)."""
    return 2.0 * batch * sum(i * o for i, o in zip(dims[:-1], dims[1:]))


if __name__ == "__main__":
    args = tyro.cli(Args)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda: no CUDA device here")
    # before minutes of timing
    if device.type == "cuda" and args.cuda_graph_updates and args.policy_steps % args.cuda_graph_updates:
        raise SystemExit(f"error: --cuda-graph-updates {args.cuda_graph_updates} must divide "
                         f"--policy-steps {args.policy_steps}")
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    v = load_variant("rankirl_rank")
    obs_dim, act_dim, hidden, elites = 11, 3, 256, 5
    results = dict(device=str(device), cpu=cpu_model(), torch=torch.__version__, threads=torch.get_num_threads(),
                   bf16_rollouts=args.bf16_rollouts, onednn=args.onednn)
    if device.type == "cuda":
        results["gpu"] = torch.cuda.get_device_name()
    # the GEMM paths measured: PyTorch's default, and oneDNN on CPU (the variants' --onednn)
    paths = {"": False, "onednn_": True} if device.type == "cpu" else {"": False}

    # the ceilings
    a, b = torch.randn(256, 256, device=device), torch.randn(256, 256, device=device)
    results["matmul_gflops"] = 2 * 256**3 / timed(lambda: a @ b, device, 5000) / 1e9
    # the shape model_step runs: on CPU chunks of 2048 rows, on a GPU the whole batch
    chunk = min(args.rollout_batch_size, 2048) if device.type == "cpu" else args.rollout_batch_size
    x, w = torch.randn(elites, chunk, 200, device=device), torch.randn(elites, 200, 200, device=device)
    bmm_flops = 2 * elites * chunk * 200 * 200
    results["ensemble_bmm_gflops"] = bmm_flops / timed(lambda: torch.bmm(x, w), device, 500) / 1e9
    if device.type == "cpu":
        results["onednn_matmul_gflops"] = 2 * 256**3 / timed(lambda: v.onednn_gemm(a, b.t()), device, 5000) / 1e9
        results["onednn_ensemble_gflops"] = bmm_flops / timed(
            lambda: torch.stack([v.onednn_gemm(x_i, w_i.t()) for x_i, w_i in zip(x, w)]), device, 500) / 1e9
    # bf16 (--bf16-rollouts): oneDNN on CPU, AMX tiles where the CPU has them
    x16, w16 = x.bfloat16(), w.bfloat16()
    results["ensemble_bf16_gflops"] = bmm_flops / timed(lambda: torch.bmm(x16, w16), device, 500) / 1e9
    matmul_ceiling = max(results["matmul_gflops"], results.get("onednn_matmul_gflops", 0))
    ensemble_ceiling = max(results["ensemble_bmm_gflops"], results.get("onednn_ensemble_gflops", 0))

    # SAC: FLOPs of one update, counting forward as F and a backward as 2F (1F where only input grads are needed)
    actor, qf, qf_target = (v.Actor(obs_dim, act_dim).to(device), v.TwinQ(obs_dim, act_dim).to(device),
                            v.TwinQ(obs_dim, act_dim).to(device))
    log_alpha = torch.zeros(1, device=device, requires_grad=True)
    optimizers = [torch.optim.Adam(p, lr=3e-4, fused=True)
                  for p in (actor.parameters(), qf.parameters(), [log_alpha])]  # as the variants
    sac_args = v.Args()
    batch = dict(observations=torch.randn(256, obs_dim, device=device),
                 actions=torch.rand(256, act_dim, device=device) * 2 - 1,
                 next_observations=torch.randn(256, obs_dim, device=device), rewards=torch.randn(256, device=device),
                 dones=torch.zeros(256, device=device))
    f_actor = mlp_flops([obs_dim, hidden, hidden, hidden, 2 * act_dim], 256)
    f_critic = 2 * mlp_flops([obs_dim + act_dim, hidden, hidden, hidden, 1], 256)  # both critics
    # target (actor + target critics), critic step (fwd + bwd), actor step (actor fwd + bwd, critics fwd + input grads)
    sac_flops = (f_actor + f_critic) + 3 * f_critic + (3 * f_actor + 2 * f_critic)

    def sac_seconds(onednn: bool) -> float:
        v.ONEDNN_GEMMS = onednn
        return timed(lambda: v.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers, sac_args, -float(act_dim)),
                     device, args.sac_updates)

    seconds = {path: min(sac_seconds(onednn) for _ in range(args.repeats)) for path, onednn in paths.items()}
    graphs = device.type == "cuda" and args.cuda_graph_updates > 0
    if graphs:  # the same updates, K to a captured graph, on optimizers that keep their step counts on the GPU
        optimizers = [torch.optim.Adam(p, lr=3e-4, fused=True, capturable=True)
                      for p in (actor.parameters(), qf.parameters(), [log_alpha])]
        graph, _ = v.capture_cuda_graph(lambda: [v.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers,
                                                              sac_args, -float(act_dim))
                                                 for _ in range(args.cuda_graph_updates)][-1])
        replays = max(1, args.sac_updates // args.cuda_graph_updates)
        seconds["graph_"] = min(timed(graph.replay, device, replays) for _ in range(args.repeats)) / args.cuda_graph_updates
        del graph
    for path in seconds:
        results[f"sac_{path}updates_per_s"] = 1 / seconds[path]
        results[f"sac_{path}gflops"] = sac_flops / seconds[path] / 1e9
        results[f"sac_{path}efficiency"] = results[f"sac_{path}gflops"] / matmul_ceiling

    # rollouts with the full penalty, on an elites-only ensemble like the variants use
    model = v.GaussianEnsemble(obs_dim, act_dim, num_members=elites, num_elites=elites).to(device).eval().requires_grad_(False)
    starts = torch.randn(args.rollout_batch_size, obs_dim, device=device)
    starts[:, 0] = 1.25  # healthy hopper height: branches start alive
    rollout_paths = {path: (onednn, False) for path, onednn in paths.items()} | {"bf16_": (False, True)}

    def rollout_seconds(onednn: bool, bf16: bool, rows: Optional[int] = None) -> float:
        v.ONEDNN_GEMMS = onednn
        return timed(lambda: v.rollout(actor, model, starts[:rows], args.rollout_length, v.hopper_done, "max-std", bf16),
                     device, 1, warmup=False)

    for onednn, bf16 in rollout_paths.values():  # warm-up
        rollout_seconds(onednn, bf16, 2048)
    seconds = {path: [] for path in rollout_paths}
    for _ in range(args.repeats):
        for path, (onednn, bf16) in rollout_paths.items():
            seconds[path].append(rollout_seconds(onednn, bf16))
    transitions = args.rollout_batch_size * args.rollout_length
    per_step = (elites * mlp_flops([obs_dim + act_dim, 200, 200, 200, 200, 2 * obs_dim], 1)
                + mlp_flops([obs_dim, hidden, hidden, hidden, 2 * act_dim], 1))
    for path in rollout_paths:
        results[f"rollout_{path}transitions_per_s"] = transitions / min(seconds[path])
        results[f"rollout_{path}efficiency"] = per_step * results[f"rollout_{path}transitions_per_s"] / 1e9 / ensemble_ceiling
        if path:
            results[f"rollout_{path}speedup"] = (results[f"rollout_{path}transitions_per_s"]
                                                 / results["rollout_transitions_per_s"])
    results["rollout_gflops"] = per_step * results["rollout_transitions_per_s"] / 1e9
    results["rollout_bf16_efficiency_over_bf16"] = (per_step * results["rollout_bf16_transitions_per_s"] / 1e9
                                                    / results["ensemble_bf16_gflops"])
    # the model's SiLUs (4 hidden layers x 200 per member and transition) at their rate on one chunk, timed alone: a
    # floor of elementwise work under the rollouts that faster GEMMs (bf16 on AMX) do not lower
    silus = transitions * elites * 4 * 200
    results["rollout_silu_floor_s"] = silus / x.numel() * timed(lambda: torch.nn.functional.silu(x), device, 200)
    results["rollout_bf16_silu_floor_s"] = silus / x16.numel() * timed(lambda: torch.nn.functional.silu(x16), device, 200)

    # world-model training (world_model.py): steps per second of 7 members x 256, both ways
    wm = load_variant("world_model")
    ensemble = wm.GaussianEnsemble(obs_dim, act_dim).to(device)
    wm_optimizer = torch.optim.Adam(ensemble.parameters(), lr=1e-3, fused=True)
    wm_batch = (torch.randn(7, 256, obs_dim, device=device), torch.randn(7, 256, act_dim, device=device),
                torch.randn(7, 256, obs_dim, device=device))

    def world_model_step():
        loss = wm.gaussian_nll(ensemble, *wm_batch)
        wm_optimizer.zero_grad()
        loss.backward()
        wm_optimizer.step()

    for path, onednn in paths.items():
        wm.ONEDNN_GEMMS = onednn
        results[f"world_model_{path}steps_per_s"] = 1 / min(timed(world_model_step, device, 50) for _ in range(args.repeats))
    wm.ONEDNN_GEMMS = False

    # one iteration, phase by phase, as the main loop runs it
    v.ONEDNN_GEMMS = args.onednn and device.type == "cpu"
    reward_net = v.RewardNet(obs_dim, act_dim).to(device).eval()
    reward_optimizer = torch.optim.Adam(reward_net.parameters(), lr=1e-4, weight_decay=1e-3, fused=True)
    rank_args = v.Args()
    buffer = v.ModelBuffer(5 * transitions, obs_dim, act_dim, device)
    dataset = dict(observations=torch.randn(10_000, obs_dim, device=device),
                   actions=torch.rand(10_000, act_dim, device=device) * 2 - 1,
                   next_observations=torch.randn(10_000, obs_dim, device=device), terminals=torch.zeros(10_000, device=device))
    expert_sa = torch.randn(10, 200, obs_dim + act_dim, device=device)
    expert_mask = torch.ones(10, 200, dtype=torch.bool, device=device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)  # a phase ends when its kernels do
    phases = {}
    sync()
    start = time.perf_counter()
    agent = v.rollout(actor, model, expert_sa[:, 0, :obs_dim], 200, v.hopper_done, "max-std", args.bf16_rollouts)
    v.update_reward(reward_net, reward_optimizer, torch.cat([agent["observations"], agent["actions"]], -1), agent["mask"],
                    expert_sa, expert_mask, 50, None, rank_args)
    sync()
    phases["reward_s"] = time.perf_counter() - start
    start = time.perf_counter()
    branch = v.rollout(actor, model, starts, args.rollout_length, v.hopper_done, "max-std", args.bf16_rollouts)
    buffer.add({k: val[branch["mask"]] for k, val in branch.items() if k != "mask"})
    sync()
    phases["rollout_s"] = time.perf_counter() - start

    def policy_updates(num_updates: int) -> dict:
        for _ in range(num_updates):
            batch = v.sac_batch(dataset, buffer, reward_net, 256, int(256 * sac_args.real_ratio), 5.9)
            info = v.sac_update(batch, actor, qf, qf_target, log_alpha, *optimizers, sac_args, -float(act_dim))
        return info

    if graphs:
        start = time.perf_counter()
        graph, _ = v.capture_cuda_graph(lambda: policy_updates(args.cuda_graph_updates))
        torch.cuda.synchronize()
        results["graph_capture_s"] = time.perf_counter() - start
    start = time.perf_counter()
    if graphs:
        for _ in range(args.policy_steps // args.cuda_graph_updates):
            graph.replay()
    else:
        policy_updates(args.policy_steps)
    if device.type == "cuda":
        torch.cuda.synchronize()
    phases["sac_s"] = time.perf_counter() - start
    start = time.perf_counter()
    v.evaluate(actor, "Hopper-v4", args.eval_episodes, args.seed)
    phases["eval_s"] = time.perf_counter() - start
    results.update(phases)
    results["iteration_seconds"] = sum(phases.values())
    # what the two big phases would take at the fp32 ceilings: the iteration's floor on this device in fp32
    results["rollout_floor_s"] = per_step * transitions / (ensemble_ceiling * 1e9)
    results["sac_floor_s"] = args.policy_steps * sac_flops / (matmul_ceiling * 1e9)

    width = max(len(k) for k in results)
    for k, val in results.items():
        print(f"{k:<{width}}  {val:.3f}" if isinstance(val, float) else f"{k:<{width}}  {val}")
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump(results, f, indent=2)
        os.replace(args.json + ".tmp", args.json)
