"""How fast rankirl runs here, and how close to this machine's limits: prints a line as each measurement starts and
ends, then a table, and writes JSON.

    python scripts/benchmark_speed.py --json speed.json              # the README's speed table
    python scripts/benchmark_speed.py --all --json speed_all.json    # the full sweep, about 10x as long

Uses the variant script's own code (rankirl_rank.py, imported by path) on the chosen device, in one process, so
the ratios compare like with like, at the reference setting: hopper medium-replay with the defaults that
rankirl_rank.py (Args, TASK_DEFAULTS) and world_model.py (Args, MODEL_DEFAULTS) give it, read from them (now h =
43, the max-std penalty x 5.9 taken over all 7 members as --penalty-members all does, next states from the 5
elites), 50,000 rollout starts, 1000 SAC updates.

The default run measures, on the path the flags choose (--bf16-rollouts, on CUDA --cuda-graph-updates):
- the fp32 ceilings: GFLOP/s of a plain matmul at the SAC layer shape (256 x 256 x 256, `matmul_gflops`) and of
  the ensemble's batched matmul at the rollout shape ([members, rows, 200] x [members, 200, 200]; rows: 2048 on
  CPU, the whole batch on a GPU, `ensemble_bmm_gflops`), through PyTorch's default (MKL on CPU) and, on CPU, through
  oneDNN (`onednn_matmul_gflops`, `onednn_ensemble_gflops`); the faster of the two is the fp32 ceiling that every
  efficiency below is over; and the bf16 batched matmul (`ensemble_bf16_gflops`);
- SAC: updates per second and `sac_efficiency` = the FLOP rate of those updates over the fp32 ceiling, and on
  CUDA also as replays of a captured CUDA graph of --cuda-graph-updates updates (`sac_graph_*`);
- rollouts on the flags' path: model transitions per second of --rollout-batch-size rows x h with the full
  penalty, the iteration's own rollouts timed alone, and their FLOP rate over the batched-matmul fp32 ceiling: in
  fp32 `rollout_transitions_per_s`, `rollout_efficiency`, `rollout_gflops`; with --bf16-rollouts
  `rollout_bf16_transitions_per_s`, `rollout_bf16_efficiency` and, over the bf16 ceiling,
  `rollout_bf16_efficiency_over_bf16`;
- `iteration_seconds`: one reference iteration (the agent's rollouts and a reward update of rankirl_rank.py's
  50-step cap, the model rollouts of h steps, 1000 SAC updates on batches drawn as the variants draw them, an
  evaluation of --eval-episodes in the real env), measured once and split by phase (`reward_s`, `rollout_s`,
  `sac_s`, `eval_s`), on CUDA with the graph captured beforehand (as in a run once its model buffer is full), on
  data and a world model the benchmark makes itself (random hopper transitions and an untrained ensemble: the work
  does not depend on what the weights are, since rollouts run the same operations whatever terminates and the
  evaluation is capped by --eval-episodes, though the values can still move the speed a little);
- `rollout_floor_s`, `sac_floor_s`: the two big phases' FLOPs at the fp32 ceilings, the fastest they could be here.

--all adds every path, each the best of --repeats timings with the paths interleaved (the rollouts then timed on
their own, not in the iteration):
- rollouts in fp32 and in bf16 whatever the flags, and `rollout_bf16_speedup`;
- SAC, rollouts and world-model training on oneDNN's fp32 GEMMs (`sac_onednn_*`, `rollout_onednn_*`,
  `world_model_onednn_steps_per_s`), through this script's own route (`onednn_gemms`; the variants have none);
- world-model training steps per second (world_model.py's loss and fused Adam, 7 members x 256,
  `world_model_steps_per_s`);
- `rollout_silu_floor_s`, `rollout_bf16_silu_floor_s`: the rollouts' model SiLUs at this device's SiLU rate,
  fp32 and bf16: elementwise work that no faster GEMM removes;
- on CPU with more than one thread, `one_thread`: every figure above again on one thread (the iteration included).
Keys a run does not measure are left out of its JSON (as the CUDA-only keys are on CPU). `onednn` stays in it,
always false: the iteration runs on PyTorch's GEMMs, since the variants have no --onednn.
"""

import importlib.util
import json
import os
import platform
import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np
import torch
import torch.nn.functional as F
import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV, DATASET = "hopper", "medium-replay"  # the reference setting
CEILING_WINDOW = {False: 0.5, True: 2.0}  # seconds each ceiling is timed for, in the default run and with --all
NAMES = {"": "PyTorch's GEMMs", "onednn_": "oneDNN's GEMMs", "bf16_": "bf16", "graph_": "CUDA graphs"}  # the paths


@dataclass
class Args:
    device: Literal["cpu", "cuda"] = "cpu"
    """where to measure"""
    json: Optional[str] = None
    """write the figures to this JSON file"""
    all: bool = False
    """also every rollout path, oneDNN (own route), world-model training, SiLU floors, one thread; about 10x as long"""
    rollout_batch_size: int = 50_000
    """start states per iteration (the reference setting)"""
    rollout_length: Optional[int] = None
    """model rollout horizon h (default: rankirl_rank.py's for hopper medium-replay, 43)"""
    policy_steps: int = 1000
    """SAC updates in the iteration"""
    sac_updates: int = 200
    """SAC updates timed for updates per second"""
    eval_episodes: int = 10
    """evaluation episodes in the iteration"""
    bf16_rollouts: bool = False
    """time the iteration's rollouts with the variants' --bf16-rollouts (--all times both paths)"""
    cuda_graph_updates: int = 50
    """on CUDA: SAC updates per captured graph, for `sac_graph_*` and the iteration (0: the iteration runs eagerly)"""
    # on a shared machine the hypervisor's steal comes and goes, so the best of several interleaved timings is kept
    repeats: Optional[int] = None
    """repeats of each timing, paths interleaved, the best kept (default 1; with --all 2)"""
    seed: int = 1
    """seed of torch and numpy"""


def load_variant(name: str):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---- fp32 GEMMs on oneDNN, for --all: PyTorch's CPU fp32 matmuls go to MKL, its bf16 ones already to oneDNN ----
def onednn_gemm(a: torch.Tensor, b: torch.Tensor, bias: Optional[torch.Tensor] = None) -> torch.Tensor:
    """a @ b.T (+ bias) in fp32 on oneDNN: a [M, K], b [N, K], strided views allowed"""
    return torch.ops.mkldnn._linear_pointwise(a, b, bias, "none", [], "")


class OneDNNLinear(torch.autograd.Function):
    """F.linear(x, weight, bias) with its backward's two GEMMs, skipping the gradients nobody needs, as autograd does"""

    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        return onednn_gemm(x, weight, bias)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        need_x, need_weight, need_bias = ctx.needs_input_grad
        return (onednn_gemm(grad, weight.t()) if need_x else None,
                onednn_gemm(grad.t(), x.t()) if need_weight else None, grad.sum(0) if need_bias else None)


@contextmanager
def onednn_gemms():
    """While inside: the fp32 CPU GEMMs of F.linear (so nn.Linear) and of torch.baddbmm with a [E, 1, out] bias (the
    ensembles' and the twin critics' layers, one GEMM per member) run on oneDNN, forward and backward. Other calls,
    bf16 autocast (already on oneDNN) and other devices keep PyTorch's own."""
    linear, baddbmm = F.linear, torch.baddbmm

    def routed(x: torch.Tensor) -> bool:
        return x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")

    def onednn_linear(x, weight, bias=None):
        if routed(x) and x.dim() == 2:
            return OneDNNLinear.apply(x, weight, bias)
        return linear(x, weight, bias)

    def onednn_baddbmm(bias, x, weight, *, beta=1, alpha=1, out=None):
        if routed(x) and beta == 1 and alpha == 1 and out is None and bias.dim() == 3 and bias.shape[1] == 1:
            return torch.stack([OneDNNLinear.apply(x_i, w.t(), b[0]) for x_i, w, b in zip(x, weight, bias)])
        return baddbmm(bias, x, weight, beta=beta, alpha=alpha, **({} if out is None else dict(out=out)))

    F.linear, torch.baddbmm = onednn_linear, onednn_baddbmm
    try:
        yield
    finally:
        F.linear, torch.baddbmm = linear, baddbmm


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


def timed_for(fn, device, seconds: float) -> float:
    """Seconds per call over about `seconds` of calls (at least 3), after a warm-up and a doubling count of calls
    that sizes the window (one call alone would misjudge it whenever the machine is busy)."""
    fn()
    calls = 1
    while (per_call := timed(fn, device, calls, warmup=False)) * calls < seconds / 10:
        calls *= 2
    return timed(fn, device, max(3, int(seconds / per_call)), warmup=False)


class Progress:
    """Prints a line as each measurement starts and one as it ends: what it found and how long it took."""

    def __init__(self):
        self.start = time.perf_counter()

    def __call__(self, what: str, fn, show):
        begin = time.perf_counter()
        print(f"[{begin - self.start:6.1f} s] {what} ...", flush=True)
        value = fn()
        end = time.perf_counter()
        print(f"[{end - self.start:6.1f} s] {what}: {show(value)} ({end - begin:.1f} s)", flush=True)
        return value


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


class Setup:
    """The networks, data and FLOP counts every measurement shares, at the reference setting."""

    def __init__(self, args: Args, device: torch.device):
        self.v, self.wm = load_variant("rankirl_rank"), load_variant("world_model")
        v, wm = self.v, self.wm
        self.device, self.obs_dim, self.act_dim, self.hidden = device, 11, 3, 256
        default_h, self.penalty_coef, self.penalty = v.TASK_DEFAULTS[(ENV, DATASET)]
        self.horizon = args.rollout_length or default_h
        # the rollouts' ensemble as load_world_model keeps it: every member unless U is over the elites only
        self.elites = wm.Args.num_elites
        self.members = wm.MODEL_DEFAULTS[(ENV, DATASET)][0] if v.Args.penalty_members == "all" else self.elites
        obs_dim, act_dim, hidden = self.obs_dim, self.act_dim, self.hidden
        self.sac_args = v.Args()
        self.target_entropy = -self.sac_args.target_entropy_scale * act_dim
        self.actor = v.Actor(obs_dim, act_dim).to(device)
        self.qf, self.qf_target = v.TwinQ(obs_dim, act_dim).to(device), v.TwinQ(obs_dim, act_dim).to(device)
        self.log_alpha = torch.zeros(1, device=device, requires_grad=True)
        self.optimizers = self.adam(capturable=False)
        self.batch = dict(observations=torch.randn(256, obs_dim, device=device),
                          actions=torch.rand(256, act_dim, device=device) * 2 - 1,
                          next_observations=torch.randn(256, obs_dim, device=device),
                          rewards=torch.randn(256, device=device), dones=torch.zeros(256, device=device))
        f_actor = mlp_flops([obs_dim, hidden, hidden, hidden, 2 * act_dim], 256)
        f_critic = 2 * mlp_flops([obs_dim + act_dim, hidden, hidden, hidden, 1], 256)  # both critics
        # forward F, backward 2F (1F where only input gradients are needed): the target (actor + target critics),
        # the critic step (forward + backward), the actor step (actor forward + backward, critics forward + input grads)
        self.sac_flops = (f_actor + f_critic) + 3 * f_critic + (3 * f_actor + 2 * f_critic)
        self.model = v.GaussianEnsemble(obs_dim, act_dim, num_members=self.members, num_elites=self.elites)
        self.model = self.model.to(device).eval().requires_grad_(False)
        self.starts = torch.randn(args.rollout_batch_size, obs_dim, device=device)
        self.starts[:, 0] = 1.25  # healthy hopper height: branches start alive
        model_dims = [obs_dim + act_dim, 200, 200, 200, 200, 2 * obs_dim]
        self.per_step = (self.members * mlp_flops(model_dims, 1)
                         + mlp_flops([obs_dim, hidden, hidden, hidden, 2 * act_dim], 1))
        # the shape model_step runs: on CPU chunks of 2048 rows, on a GPU the whole batch
        chunk = min(args.rollout_batch_size, 2048) if device.type == "cpu" else args.rollout_batch_size
        self.x = torch.randn(self.members, chunk, 200, device=device)
        self.w = torch.randn(self.members, 200, 200, device=device)
        self.bmm_flops = 2 * self.members * chunk * 200 * 200

    def adam(self, capturable: bool) -> list:
        """The variants' three fused Adams; capturable ones keep their step counts on the GPU, as a graph needs."""
        return [torch.optim.Adam(p, lr=3e-4, fused=True, capturable=capturable)
                for p in (self.actor.parameters(), self.qf.parameters(), [self.log_alpha])]

    def sac_update(self, batch, optimizers):
        return self.v.sac_update(batch, self.actor, self.qf, self.qf_target, self.log_alpha, *optimizers,
                                 self.sac_args, self.target_entropy)


def ceilings(s: Setup, full: bool, progress: Progress, tag: str) -> dict:
    """GFLOP/s of the SAC layer's matmul and of the ensemble's batched matmul, fp32 on each library, and bf16."""
    out, device = {}, s.device
    a, b = torch.randn(256, 256, device=device), torch.randn(256, 256, device=device)
    x, w, x16, w16 = s.x, s.w, s.x.bfloat16(), s.w.bfloat16()
    shape = f"[{s.members}, {s.x.shape[1]}, 200] x [{s.members}, 200, 200]"
    cases = {"matmul_gflops": ("256 x 256 x 256 matmul, PyTorch's", 2 * 256**3, lambda: a @ b),
             "ensemble_bmm_gflops": (f"{shape} bmm, PyTorch's", s.bmm_flops, lambda: torch.bmm(x, w))}
    if device.type == "cpu":
        cases["onednn_matmul_gflops"] = ("256 x 256 x 256 matmul, oneDNN's", 2 * 256**3, lambda: onednn_gemm(a, b.t()))
        cases["onednn_ensemble_gflops"] = (f"{shape}, oneDNN's per member", s.bmm_flops,
                                           lambda: torch.stack([onednn_gemm(x_i, w_i.t()) for x_i, w_i in zip(x, w)]))
    cases["ensemble_bf16_gflops"] = (f"{shape} bmm in bf16", s.bmm_flops, lambda: torch.bmm(x16, w16))
    for key, (what, flops, fn) in cases.items():
        out[key] = progress(f"ceiling: {what}{tag}", lambda: flops / timed_for(fn, device, CEILING_WINDOW[full]) / 1e9,
                            lambda g: f"{g:.0f} GFLOP/s")
    out["matmul_ceiling"] = max(out["matmul_gflops"], out.get("onednn_matmul_gflops", 0))
    out["ensemble_ceiling"] = max(out["ensemble_bmm_gflops"], out.get("onednn_ensemble_gflops", 0))
    return out


def sac_speeds(s: Setup, args: Args, paths: dict, repeats: int, ceiling: float, progress: Progress, tag: str) -> dict:
    """SAC updates per second on a fixed batch, per GEMM path, best of `repeats` interleaved."""
    seconds = {path: [] for path in paths}
    for r in range(repeats):
        for path, route in paths.items():
            with route():
                seconds[path].append(progress(
                    f"SAC updates, {NAMES[path]}{tag}, timing {r + 1} of {repeats}",
                    lambda: timed(lambda: s.sac_update(s.batch, s.optimizers), s.device, args.sac_updates),
                    lambda t: f"{1e3 * t:.1f} ms/update ({1 / t:.0f}/s)"))
    seconds = {path: min(t) for path, t in seconds.items()}
    if s.device.type == "cuda" and args.cuda_graph_updates > 0:  # K updates to a captured graph
        optimizers = s.adam(capturable=True)

        def updates():
            return [s.sac_update(s.batch, optimizers) for _ in range(args.cuda_graph_updates)][-1]

        graph = progress(f"CUDA graph capture of {args.cuda_graph_updates} SAC updates{tag}",
                         lambda: s.v.capture_cuda_graph(updates)[0], lambda _: "captured")
        replays = max(1, args.sac_updates // args.cuda_graph_updates)
        seconds["graph_"] = min(progress(f"SAC updates, CUDA graphs of {args.cuda_graph_updates}{tag}, timing {r + 1} "
                                         f"of {repeats}",
                                         lambda: timed(graph.replay, s.device, replays) / args.cuda_graph_updates,
                                         lambda t: f"{1e3 * t:.2f} ms/update ({1 / t:.0f}/s)")
                                for r in range(repeats))
        del graph
    out = {}
    for path, t in seconds.items():
        out[f"sac_{path}updates_per_s"] = 1 / t
        out[f"sac_{path}gflops"] = s.sac_flops / t / 1e9
        out[f"sac_{path}efficiency"] = out[f"sac_{path}gflops"] / ceiling
    return out


def rollout_warmup(s: Setup, paths: dict, progress: Progress, tag: str) -> None:
    """A short rollout of one CPU chunk on each path, so that the timed ones find their kernels ready."""
    def run():
        for route, bf16 in paths.values():
            with route():
                s.v.rollout(s.actor, s.model, s.starts[:2048], 2, s.v.hopper_done, s.penalty, bf16)
    progress(f"rollouts warm-up, 2048 x 2, {', '.join(NAMES[path] for path in paths)}{tag}", run, lambda _: "done")


def rollout_times(s: Setup, paths: dict, repeats: int, progress: Progress, tag: str) -> dict:
    """Seconds of whole rollouts (the batch x h steps) per path, `repeats` of each, the paths interleaved."""
    v, transitions = s.v, len(s.starts) * s.horizon

    def seconds(path: str) -> float:
        route, bf16 = paths[path]
        with route():
            return timed(lambda: v.rollout(s.actor, s.model, s.starts, s.horizon, v.hopper_done, s.penalty, bf16),
                         s.device, 1, warmup=False)

    times = {path: [] for path in paths}
    for r in range(repeats):
        for path in paths:
            times[path].append(progress(f"rollouts, {len(s.starts)} x {s.horizon}, {NAMES[path]}{tag}, "
                                        f"timing {r + 1} of {repeats}",
                                        lambda: seconds(path), lambda t: f"{transitions / t:,.0f} transitions/s"))
    return times


def rollout_figures(s: Setup, times: dict, ceilings_: dict) -> dict:
    """Transitions per second and efficiencies of the rollouts' best times, per path."""
    out, transitions = {}, len(s.starts) * s.horizon
    for path in times:
        out[f"rollout_{path}transitions_per_s"] = transitions / min(times[path])
        out[f"rollout_{path}efficiency"] = (s.per_step * out[f"rollout_{path}transitions_per_s"] / 1e9
                                            / ceilings_["ensemble_ceiling"])
    for path in times:
        if path and "" in times:
            out[f"rollout_{path}speedup"] = out[f"rollout_{path}transitions_per_s"] / out["rollout_transitions_per_s"]
    if "" in times:
        out["rollout_gflops"] = s.per_step * out["rollout_transitions_per_s"] / 1e9
    if "bf16_" in times:
        out["rollout_bf16_efficiency_over_bf16"] = (s.per_step * out["rollout_bf16_transitions_per_s"] / 1e9
                                                    / ceilings_["ensemble_bf16_gflops"])
    return out


def silu_floors(s: Setup, progress: Progress, tag: str) -> dict:
    """The iteration's model SiLUs (4 hidden layers x 200 per member and transition) at their rate on one chunk,
    timed alone: a floor of elementwise work under the rollouts that faster GEMMs (bf16) do not lower."""
    silus = len(s.starts) * s.horizon * s.members * 4 * 200
    out = {}
    for key, x in (("rollout_silu_floor_s", s.x), ("rollout_bf16_silu_floor_s", s.x.bfloat16())):
        out[key] = progress(f"SiLU floor: {key}{tag}", lambda: silus / x.numel() * timed_for(
            lambda: F.silu(x), s.device, CEILING_WINDOW[True]), lambda t: f"{t:.2f} s")
    return out


def world_model_speeds(s: Setup, paths: dict, repeats: int, progress: Progress, tag: str) -> dict:
    """Training steps per second of world_model.py's default ensemble (7 members x 256), per GEMM path."""
    wm, device, obs_dim, act_dim = s.wm, s.device, s.obs_dim, s.act_dim
    ensemble = wm.GaussianEnsemble(obs_dim, act_dim).to(device)
    optimizer = torch.optim.Adam(ensemble.parameters(), lr=1e-3, fused=True)
    members = ensemble.layers[0].weight.shape[0]
    batch = (torch.randn(members, 256, obs_dim, device=device), torch.randn(members, 256, act_dim, device=device),
             torch.randn(members, 256, obs_dim, device=device))

    def step():
        loss = wm.gaussian_nll(ensemble, *batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    times = {path: [] for path in paths}
    for r in range(repeats):
        for path, route in paths.items():
            with route():
                times[path].append(progress(f"world-model training, {NAMES[path]}{tag}, timing {r + 1} of {repeats}",
                                            lambda: timed(step, device, 50), lambda t: f"{1 / t:.0f} steps/s"))
    return {f"world_model_{path}steps_per_s": 1 / min(t) for path, t in times.items()}


def reference_iteration(s: Setup, args: Args, progress: Progress, tag: str) -> tuple:
    """One iteration, phase by phase, as rankirl_rank.py's main loop runs it at the reference setting.
    -> (its figures, the seconds of its rollouts alone, without filling the buffer)"""
    v, device, obs_dim, act_dim = s.v, s.device, s.obs_dim, s.act_dim
    reward_net = v.RewardNet(obs_dim, act_dim).to(device).eval()
    reward_optimizer = torch.optim.Adam(reward_net.parameters(), lr=s.sac_args.reward_lr,
                                        weight_decay=s.sac_args.reward_weight_decay, fused=True)
    transitions = len(s.starts) * s.horizon
    capacity = s.sac_args.model_retain_iterations * transitions
    buffer = progress(f"reference iteration: a model buffer of {capacity:,} rows{tag}",
                      lambda: v.ModelBuffer(capacity, obs_dim, act_dim, device), lambda _: "made")
    dataset = dict(observations=torch.randn(10_000, obs_dim, device=device),
                   actions=torch.rand(10_000, act_dim, device=device) * 2 - 1,
                   next_observations=torch.randn(10_000, obs_dim, device=device),
                   terminals=torch.zeros(10_000, device=device))
    horizon, trajs = s.sac_args.reward_horizon, s.sac_args.num_expert_trajs
    expert_sa = torch.randn(trajs, horizon, obs_dim + act_dim, device=device)
    expert_mask = torch.ones(trajs, horizon, dtype=torch.bool, device=device)
    graphs = device.type == "cuda" and args.cuda_graph_updates > 0
    optimizers = s.adam(capturable=True) if graphs else s.optimizers
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)  # a phase ends when its kernels do
    out, alone = {}, {}

    def phase(key: str, what: str, fn, show=lambda t: f"{t:.1f} s"):
        def run():
            sync()
            start = time.perf_counter()
            fn()
            sync()
            return time.perf_counter() - start
        out[key] = progress(f"reference iteration: {what}{tag}", run, show)

    def reward():
        agent = v.rollout(s.actor, s.model, expert_sa[:, 0, :obs_dim], horizon, v.hopper_done, s.penalty,
                          args.bf16_rollouts)
        # the cap of its steps, without the early stop whose step count depends on the data
        v.update_reward(reward_net, reward_optimizer, torch.cat([agent["observations"], agent["actions"]], -1),
                        agent["mask"], expert_sa, expert_mask, s.sac_args.reward_steps, None, s.sac_args)

    def rollouts():
        start = time.perf_counter()
        branch = v.rollout(s.actor, s.model, s.starts, s.horizon, v.hopper_done, s.penalty, args.bf16_rollouts)
        sync()
        alone["s"] = time.perf_counter() - start
        buffer.add({k: val[branch["mask"]] for k, val in branch.items() if k != "mask"})

    def policy_updates(num_updates: int) -> dict:
        num_real = int(s.sac_args.batch_size * s.sac_args.real_ratio)
        for _ in range(num_updates):
            batch = v.sac_batch(dataset, buffer, reward_net, s.sac_args.batch_size, num_real, s.penalty_coef)
            info = s.sac_update(batch, optimizers)
        return info

    phase("reward_s", f"agent rollouts and {s.sac_args.reward_steps} reward steps", reward)
    phase("rollout_s", f"rollouts, {len(s.starts)} x {s.horizon}" + (" in bf16" if args.bf16_rollouts else ""),
          rollouts, lambda t: f"{t:.1f} s, the rollouts alone {alone['s']:.1f} s "
                              f"({transitions / alone['s']:,.0f} transitions/s)")
    if graphs:  # captured beforehand, as in a run once its model buffer is full; not part of the iteration's time
        def capture():
            start = time.perf_counter()
            graph = v.capture_cuda_graph(lambda: policy_updates(args.cuda_graph_updates))[0]
            torch.cuda.synchronize()
            return graph, time.perf_counter() - start

        graph, out["graph_capture_s"] = progress(f"CUDA graph capture{tag}", capture, lambda g: f"{g[1]:.1f} s")

        def sac():
            for _ in range(args.policy_steps // args.cuda_graph_updates):
                graph.replay()
    else:
        def sac():
            policy_updates(args.policy_steps)
    phase("sac_s", f"{args.policy_steps} SAC updates", sac)
    phase("eval_s", f"{args.eval_episodes} evaluation episodes",
          lambda: v.evaluate(s.actor, v.ENV_IDS[ENV], args.eval_episodes, args.seed))
    out["iteration_seconds"] = sum(out[k] for k in ("reward_s", "rollout_s", "sac_s", "eval_s"))
    return out, alone["s"]


def measure(s: Setup, args: Args, full: bool, repeats: int, progress: Progress, tag: str = "") -> dict:
    """Every figure of one run on the current thread count: the default run's, and with `full` the sweep's."""
    cpu = s.device.type == "cpu"
    default_gemms = {"": nullcontext}
    gemms = default_gemms | ({"onednn_": onednn_gemms} if full and cpu else {})
    rollout_paths = {path: (route, False) for path, route in gemms.items()} | {"bf16_": (nullcontext, True)}
    out = ceilings(s, full, progress, tag)
    matmul_ceiling, ensemble_ceiling = out.pop("matmul_ceiling"), out.pop("ensemble_ceiling")
    out |= sac_speeds(s, args, gemms, repeats, matmul_ceiling, progress, tag)
    # the default run times the rollouts of the flags' path only, those of its iteration: the steps of a rollout
    # need not take equally long, so no shorter window stands in for the whole
    flag_path = "bf16_" if args.bf16_rollouts else ""
    if not full:
        rollout_paths = {flag_path: rollout_paths[flag_path]}
    rollout_warmup(s, rollout_paths, progress, tag)
    times = rollout_times(s, rollout_paths, repeats, progress, tag) if full else {}
    if full:
        out |= silu_floors(s, progress, tag)
        out |= world_model_speeds(s, gemms, repeats, progress, tag)
    iteration, rollout_alone_s = reference_iteration(s, args, progress, tag)
    times = times or {flag_path: [rollout_alone_s]}
    out |= rollout_figures(s, times, out | dict(ensemble_ceiling=ensemble_ceiling)) | iteration
    # what the two big phases would take at the fp32 ceilings: the iteration's floor on this device in fp32
    out["rollout_floor_s"] = s.per_step * len(s.starts) * s.horizon / (ensemble_ceiling * 1e9)
    out["sac_floor_s"] = args.policy_steps * s.sac_flops / (matmul_ceiling * 1e9)
    return out


def flat(results: dict, prefix: str = "") -> dict:
    """`one_thread`'s figures as `one_thread.key`, for the table."""
    out = {}
    for k, val in results.items():
        out |= flat(val, f"{prefix}{k}.") if isinstance(val, dict) else {prefix + k: val}
    return out


def print_table(results: dict) -> None:
    rows = flat(results)
    width = max(len(k) for k in rows)
    for k, val in rows.items():
        print(f"{k:<{width}}  {val:.3f}" if isinstance(val, float) else f"{k:<{width}}  {val}")


def main(args: Args) -> dict:
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda: no CUDA device here")
    # before minutes of timing
    if device.type == "cuda" and args.cuda_graph_updates and args.policy_steps % args.cuda_graph_updates:
        raise SystemExit(f"error: --cuda-graph-updates {args.cuda_graph_updates} must divide "
                         f"--policy-steps {args.policy_steps}")
    if args.repeats is not None and args.repeats < 1:
        raise SystemExit(f"error: --repeats {args.repeats}: needs at least 1")
    if device.type == "cpu" and args.all and not (torch.backends.mkldnn.is_available()
                                                   and hasattr(torch.ops.mkldnn, "_linear_pointwise")):
        raise SystemExit("error: --all: this PyTorch build has no oneDNN linear op; run without --all")
    repeats = args.repeats or (2 if args.all else 1)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    progress = Progress()
    s = progress("setup: rankirl_rank.py and world_model.py imported, networks and data made",
                 lambda: Setup(args, device), lambda s: "done")
    threads = torch.get_num_threads()
    # `onednn`: the iteration's GEMM path, always PyTorch's own since the variants have no --onednn
    results = dict(device=str(device), cpu=cpu_model(), torch=torch.__version__, threads=threads,
                   bf16_rollouts=args.bf16_rollouts, onednn=False, all=args.all)
    if device.type == "cuda":
        results["gpu"] = torch.cuda.get_device_name()
    # other jobs slow every figure, and threads that wait on each other's far more: say so in the figures
    results["load_average"] = os.getloadavg()[0]
    print(f"{'the full sweep' if args.all else 'the default run'} on {device} ({results['cpu']}, {threads} "
          f"thread{'s' if threads > 1 else ''}, load average {results['load_average']:.1f} on {os.cpu_count()} CPUs), "
          f"{ENV} {DATASET}: {len(s.starts)} x {s.horizon} rollouts over {s.members} members, "
          f"{args.policy_steps} SAC updates; best of {repeats}", flush=True)
    if results["load_average"] > 0.5 * (os.cpu_count() or 1):
        print("warning: other jobs are running here: the figures will be slower than this machine's, and with more "
              "than one thread far slower (OMP_NUM_THREADS=1 suffers least)", flush=True)
    results |= measure(s, args, args.all, repeats, progress)
    if args.all and device.type == "cpu" and threads > 1:
        torch.set_num_threads(1)
        try:
            results["one_thread"] = dict(threads=1) | measure(s, args, True, repeats, progress, ", 1 thread")
        finally:
            torch.set_num_threads(threads)
    results["benchmark_s"] = time.perf_counter() - progress.start
    print_table(results)
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump(results, f, indent=2)
        os.replace(args.json + ".tmp", args.json)
    return results


if __name__ == "__main__":
    main(tyro.cli(Args))
