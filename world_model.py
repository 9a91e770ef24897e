"""Train the world model of rankirl (Alg. 1 line 2): an ensemble of Gaussian dynamics models on offline (s, a, s').

Offline ML-IRL's world model (arXiv 2302.07457), itself MOPO's (arXiv 2005.13239) and MBPO's: member i is
N(mu_i(s, a), diag sigma_i^2(s, a)) over s' - s, fit by likelihood on D. The dataset's rewards are never read.

    python world_model.py --env hopper --dataset medium-replay

The variants (rankirl_*.py) copy its data loading and `GaussianEnsemble`, and run it when they find no checkpoint.
"""

import os
import random
import signal
import sys
import time
import urllib.request
from dataclasses import asdict, dataclass
from typing import Annotated, Literal, Optional, Sequence

import gymnasium as gym
import h5py
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

PER_TASK = tyro.conf.arg(help_behavior_hint="(default: per task, above)")  # resolve() fills in the None


@dataclass
class Args:
    # data
    env: Literal["hopper", "halfcheetah", "walker2d"] = "hopper"
    """the MuJoCo task"""
    dataset: Literal["random", "medium", "medium-replay", "medium-expert", "expert"] = "medium-replay"
    """the D4RL dataset the world model is trained on"""
    data_dir: str = os.environ.get("D4RL_DATASET_DIR", os.path.expanduser("~/.d4rl/datasets"))
    """where D4RL files live; missing ones are downloaded"""
    dataset_path: Optional[str] = None
    """this D4RL-format hdf5 instead (scripts/to_d4rl.py converts Minari files)"""
    # world model
    num_members: Annotated[Optional[int], PER_TASK] = None
    """ensemble size E"""
    num_elites: int = 5
    """members with the lowest holdout MSE: they make the rollouts' next states"""
    hidden_dim: int = 200
    """width of each hidden layer"""
    num_layers: int = 4
    """number of hidden layers"""
    # training
    batch_size: int = 256
    """minibatch size per member"""
    learning_rate: float = 1e-3
    """Adam learning rate"""
    holdout_ratio: float = 0.2
    """fraction of transitions held out for early stopping and elite selection"""
    patience: int = 5
    """stop after this many epochs in which no member improves its holdout MSE by 1%"""
    max_epochs: Optional[int] = None
    """cap on training epochs (default: train until early stopping)"""
    min_epochs: Annotated[Optional[int], PER_TASK] = None
    """no early stop before this epoch; the first plateau before it lowers the learning rate once"""
    lr_drop: float = 0.3
    """factor of that one learning-rate drop"""
    checkpoint_every: int = 10
    """save the training state every this many epochs and on SIGINT / SIGTERM; the same command resumes it"""
    input_clip: float = 10.0
    """standardized inputs are clipped to +-this, so far-off states do not blow up the members"""
    # run
    seed: int = 1
    """seed of random, numpy and torch"""
    cuda: bool = True
    """use CUDA when available"""
    output_dir: str = "runs"
    """tensorboard logs go to {output_dir}/{run_name}"""
    save_path: Optional[str] = None
    """checkpoint file (default {output_dir}/world_models/{env}-{dataset}.pt)"""


# (ensemble size, min epochs): Offline ML-IRL's world models (args_yml/model_base_IRL/*.yml: num_models,
# min_model_epochs); pairs they do not list get 7 members and no minimum
MODEL_DEFAULTS = {
    ("hopper", "medium"): (7, 0), ("hopper", "medium-replay"): (7, 0), ("hopper", "medium-expert"): (12, 0),
    ("halfcheetah", "medium"): (7, 0), ("halfcheetah", "medium-replay"): (11, 0),
    ("halfcheetah", "medium-expert"): (7, 0), ("walker2d", "medium"): (8, 350),
    ("walker2d", "medium-replay"): (13, 350), ("walker2d", "medium-expert"): (12, 350),
}


def defaults_help() -> str:
    """The top of --help: the defaults resolve() fills in."""
    tasks = "\n".join(f"  {env} {data}: {e}, {epochs}" for (env, data), (e, epochs) in sorted(MODEL_DEFAULTS.items()))
    return f"{__doc__.splitlines()[0]}\n\nper task: --num-members, --min-epochs\n{tasks}\n  other pairs: 7, 0"


def resolve(args: Args) -> Args:
    """Per-task defaults filled in and flags checked, before training."""
    num_members, min_epochs = MODEL_DEFAULTS.get((args.env, args.dataset), (7, 0))
    args.num_members = num_members if args.num_members is None else args.num_members
    args.min_epochs = min_epochs if args.min_epochs is None else args.min_epochs
    if args.num_elites > args.num_members:
        raise SystemExit(f"error: --num-elites {args.num_elites} is more than --num-members {args.num_members}")
    if args.max_epochs is not None and args.min_epochs > args.max_epochs:
        args.min_epochs = args.max_epochs  # a cap given by hand wins over the task's minimum
    if args.checkpoint_every < 1:
        raise SystemExit(f"error: --checkpoint-every {args.checkpoint_every}: give a number of epochs >= 1")
    return args


# ---- data: D4RL files, checked against the env; rewards never read ----
D4RL_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2/{file_name}"
ENV_IDS = {"hopper": "Hopper-v4", "halfcheetah": "HalfCheetah-v4", "walker2d": "Walker2d-v4"}


def download(url: str, path: str) -> None:
    """Download under a temporary name, renamed when complete: a broken download never looks finished."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    partial = path + ".part"
    try:
        with urllib.request.urlopen(url, timeout=60) as response, open(partial, "wb") as f:
            total = int(response.headers.get("Content-Length") or 0)
            while chunk := response.read(1 << 20):
                f.write(chunk)
                print(f"\rdownloading {url}: {f.tell() / 2**20:.0f} / {total / 2**20:.0f} MiB", end="", flush=True)
            print()
            if total and f.tell() != total:  # a connection closed early ends the loop too
                raise OSError(f"got {f.tell()} of {total} bytes")
        os.replace(partial, path)
    except OSError as e:  # urllib's errors are OSErrors
        if os.path.exists(partial):
            os.remove(partial)
        raise SystemExit(f"error: download of {url} failed ({e}); fetch it by hand and save it as {path}")


def find_dataset(env: str, dataset: str, data_dir: str, dataset_path: Optional[str]) -> str:
    """`dataset_path` if given, else D4RL's file in `data_dir`, downloaded if missing."""
    file_name = f"{env}_{dataset.replace('-', '_')}-v2.hdf5"
    path = os.path.join(data_dir, file_name) if dataset_path is None else dataset_path
    if dataset_path is None and not os.path.exists(path):
        download(D4RL_URL.format(file_name=file_name), path)
    return path


def load_dataset(path: str, env_id: str) -> dict:
    """Transitions (s, a, s'), terminals and timeouts, as float32 / bool numpy arrays."""
    if not os.path.isfile(path):
        raise SystemExit(f"error: {path}: no such file; pass --dataset-path or --data-dir")
    if not h5py.is_hdf5(path):
        raise SystemExit(f"error: {path}: not an hdf5 file; expected a D4RL dataset")
    with h5py.File(path, "r") as f:
        missing = [k for k in ("observations", "actions", "next_observations", "terminals", "timeouts") if k not in f]
        if missing:
            raise SystemExit(f"error: {path}: no {', '.join(missing)}; convert a Minari file or an older D4RL layout "
                             "with scripts/to_d4rl.py")
        obs, actions, next_obs = f["observations"][:], f["actions"][:], f["next_observations"][:]
        terminals, timeouts = f["terminals"][:].astype(bool), f["timeouts"][:].astype(bool)
    env = gym.make(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    if obs.ndim != 2 or obs.shape[1] != obs_dim or next_obs.shape != obs.shape:
        raise SystemExit(f"error: {path}: observations have shape {obs.shape}, {env_id} needs (N, {obs_dim}); "
                         "check --env")
    if actions.ndim != 2 or actions.shape != (len(obs), act_dim):
        raise SystemExit(f"error: {path}: actions have shape {actions.shape}, {env_id} needs ({len(obs)}, {act_dim})")
    if len(terminals) != len(obs) or len(timeouts) != len(obs):
        raise SystemExit(f"error: {path}: terminals/timeouts do not have {len(obs)} rows like the observations")
    if not (np.isfinite(obs).all() and np.isfinite(next_obs).all() and np.isfinite(actions).all()):
        raise SystemExit(f"error: {path}: observations or actions contain NaN or inf")
    return dict(observations=obs.astype(np.float32), actions=actions.astype(np.float32),
                next_observations=next_obs.astype(np.float32), terminals=terminals, timeouts=timeouts)


# ---- the world model: E Gaussians in one vectorized module ----
class EnsembleLinear(nn.Module):
    """E independent linear layers applied as one batched matmul: weight [E, in, out]."""

    def __init__(self, num_members: int, in_dim: int, out_dim: int):
        super().__init__()
        bound = 1 / np.sqrt(in_dim)  # nn.Linear's default init, per member
        self.weight = nn.Parameter(torch.empty(num_members, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num_members, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [E, B, in] -> [E, B, out]
        return torch.baddbmm(self.bias, x, self.weight)


class GaussianEnsemble(nn.Module):
    """mu_i(s, a), log sigma_i^2(s, a) of the state change, for i = 1..E."""

    @staticmethod
    def weight_decays(num_layers: int) -> list:
        """Per-layer weight decay, the output layer's last: MBPO's and Offline ML-IRL's (2.5e-5, 5e-5, 7.5e-5,
        7.5e-5, 1e-4) for 4 hidden layers; other depths keep 7.5e-5 for the layers after the second."""
        return ([2.5e-5, 5e-5] + [7.5e-5] * num_layers)[:num_layers] + [1e-4]

    def __init__(self, obs_dim: int, act_dim: int, num_members: int = 7, num_elites: int = 5, hidden_dim: int = 200,
                 num_layers: int = 4, input_clip: float = 10.0):
        super().__init__()
        self.input_clip = input_clip
        dims = [obs_dim + act_dim] + [hidden_dim] * num_layers + [2 * obs_dim]
        self.layers = nn.ModuleList(EnsembleLinear(num_members, i, o) for i, o in zip(dims[:-1], dims[1:]))
        # learned log-variance bounds: no wider than the data allowed
        self.max_logvar = nn.Parameter(torch.full((obs_dim,), 0.5))
        self.min_logvar = nn.Parameter(torch.full((obs_dim,), -10.0))
        self.register_buffer("input_mean", torch.zeros(obs_dim + act_dim))
        self.register_buffer("input_std", torch.ones(obs_dim + act_dim))
        self.register_buffer("elites", torch.arange(num_elites))

    def forward(self, obs: torch.Tensor, act: torch.Tensor):
        """obs [B, obs_dim] (same input to every member) or [E, B, obs_dim] -> mean, logvar [E, B, obs_dim]"""
        x = ((torch.cat([obs, act], -1) - self.input_mean) / self.input_std).clamp(-self.input_clip, self.input_clip)
        if x.dim() == 2:
            x = x.expand(self.layers[0].weight.shape[0], *x.shape)
        for layer in self.layers[:-1]:
            x = F.silu(layer(x))
        mean, logvar = self.layers[-1](x).chunk(2, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)  # soft clamp from above
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)  # and from below
        return mean, logvar


def gaussian_nll(model: GaussianEnsemble, obs, act, delta) -> torch.Tensor:
    """Sum over members of twice the mean Gaussian NLL, constants dropped (as MBPO's code), plus the 0.01
    log-variance bound term."""
    mean, logvar = model(obs, act)
    nll = (((mean - delta) ** 2) * torch.exp(-logvar) + logvar).mean(dim=(1, 2)).sum()
    return nll + 0.01 * (model.max_logvar.sum() - model.min_logvar.sum())


@torch.no_grad()
def holdout_mse(model: GaussianEnsemble, obs, act, delta, chunk: int = 16384) -> torch.Tensor:
    """Squared error of each member's mean prediction, averaged over state dims and samples: [E]."""
    errors = [((model(o, a)[0] - d) ** 2).mean(-1).sum(-1)
              for o, a, d in zip(obs.split(chunk), act.split(chunk), delta.split(chunk))]
    return torch.stack(errors).sum(0) / len(obs)


# flags that may change between a stop and its resume: where things are, and how long to go on
RESUMABLE_FLAGS = ("data_dir", "dataset_path", "output_dir", "save_path", "cuda", "checkpoint_every", "max_epochs")


def training_state_path(save_path: str) -> str:
    return os.path.splitext(save_path)[0] + ".training.pt"


def training_flags(args: Args) -> dict:
    """The flags a resumed fit must share with the stopped one."""
    return {k: v for k, v in asdict(args).items() if k not in RESUMABLE_FLAGS}


def load_training_state(path: str, args: Args, num_transitions: int, device) -> Optional[dict]:
    """The state a stopped fit saved, checked against this run's flags and data; None if there is none."""
    if not os.path.isfile(path):
        return None
    state = torch.load(path, map_location="cpu", weights_only=True)  # the RNG state must stay on the CPU
    changed = [f"--{k.replace('_', '-')} {state['flags'].get(k)} -> {v}" for k, v in training_flags(args).items()
               if state["flags"].get(k) != v]
    if state["num_transitions"] != num_transitions:
        changed.append(f"{state['num_transitions']} -> {num_transitions} transitions")
    if changed:
        raise SystemExit(f"error: {path}: a stopped training with other settings ({', '.join(changed)}); "
                         "rerun it with those, or delete the file to start over")
    return state


def fit_world_model(model: GaussianEnsemble, data: dict, args: Args, device,
                    writer: Optional[SummaryWriter] = None, state_path: Optional[str] = None,
                    stop: Sequence = ()) -> Optional[dict]:
    """Train until no member improves its holdout MSE by 1% for `patience` epochs (not before `min_epochs`: the first
    such plateau before it lowers the learning rate once, as Offline ML-IRL); keep each member's best weights.
    With `state_path`, resume the state saved there and save it every `checkpoint_every` epochs; a non-empty `stop`
    (a signal came) saves it after this epoch and returns None."""
    device = torch.device(device)
    obs = torch.as_tensor(data["observations"], device=device)
    act = torch.as_tensor(data["actions"], device=device)
    delta = torch.as_tensor(data["next_observations"], device=device) - obs
    num_members, n = model.layers[0].weight.shape[0], len(obs)
    permutation = torch.randperm(n, device=device)
    num_holdout = max(1, int(args.holdout_ratio * n))
    holdout, train = permutation[:num_holdout], permutation[num_holdout:]
    inputs = torch.cat([obs[train], act[train]], -1)
    model.input_mean.copy_(inputs.mean(0))
    model.input_std.copy_(inputs.std(0).clamp_min(1e-6))

    member_params = [p for layer in model.layers for p in (layer.weight, layer.bias)]  # each [E, ...]
    optimizer = torch.optim.Adam(
        [{"params": [layer.weight], "weight_decay": wd}
         for layer, wd in zip(model.layers, model.weight_decays(len(model.layers) - 1), strict=True)]
        + [{"params": [layer.bias for layer in model.layers] + [model.max_logvar, model.min_logvar],
            "weight_decay": 0.0}],
        lr=args.learning_rate,
        fused=True,  # one kernel for all parameters
    )
    # each member trains on its own bootstrap resample of the training set, visited in its own order
    bootstrap = train[torch.randint(len(train), (num_members, len(train)), device=device)]  # [E, N_train] row indices
    best_mse = holdout_mse(model, obs[holdout], act[holdout], delta[holdout])
    best_weights = [p.detach().clone() for p in member_params]
    epochs_since_improvement, epoch, history, lr_dropped, elapsed = 0, 0, [], False, 0.0
    # the split and the resamples above are drawn again from the seed; the state holds what the epochs changed
    state = load_training_state(state_path, args, n, device) if state_path else None
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        best_mse, best_weights = state["best_mse"].to(device), [w.to(device) for w in state["best_weights"]]
        epochs_since_improvement, epoch, history, lr_dropped, elapsed = (
            state[k] for k in ("epochs_since_improvement", "epoch", "history", "lr_dropped", "elapsed"))
        torch.set_rng_state(state["rng"])
        if device.type == "cuda" and state["cuda_rng"] is not None:
            torch.cuda.set_rng_state(state["cuda_rng"], device)
        print(f"{state_path}: resuming from epoch {epoch}", flush=True)
    min_epochs = args.min_epochs or 0
    start = time.time() - elapsed
    while args.max_epochs is None or epoch < args.max_epochs:
        epoch += 1
        order = bootstrap.gather(1, torch.argsort(torch.rand(num_members, len(train), device=device), dim=1))
        total_nll = torch.zeros((), device=device)
        steps = max(1, len(train) // args.batch_size)
        for batch in order[:, : steps * args.batch_size].split(args.batch_size, dim=1):  # [E, B] indices
            loss = gaussian_nll(model, obs[batch], act[batch], delta[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total_nll += loss.detach()
        train_nll = total_nll.item() / steps / num_members
        mse = holdout_mse(model, obs[holdout], act[holdout], delta[holdout])
        improved = (best_mse - mse) / best_mse > 0.01
        with torch.no_grad():
            for p, best in zip(member_params, best_weights):
                best[improved] = p[improved]
        best_mse = torch.where(improved, mse, best_mse)
        epochs_since_improvement = 0 if improved.any() else epochs_since_improvement + 1
        history.append(train_nll)

        elapsed = time.time() - start
        if writer is not None:
            writer.add_scalar("losses/train_nll", train_nll, epoch)
            writer.add_scalar("losses/holdout_mse", mse.mean().item(), epoch)
            writer.add_scalar("losses/best_holdout_mse", best_mse.mean().item(), epoch)
            writer.add_scalar("charts/steps_per_s", epoch * steps / elapsed, epoch)
        soonest = max(args.patience - epochs_since_improvement, min_epochs - epoch)  # if no member improves again
        latest = None if args.max_epochs is None else args.max_epochs - epoch
        print(
            f"epoch {epoch}: train nll {train_nll:.3f}, holdout mse {mse.mean().item():.5f} "
            f"(best {best_mse.mean().item():.5f}), no gain for {epochs_since_improvement}/{args.patience} epochs | "
            f"{epoch * steps / elapsed:.0f} steps/s, {elapsed / epoch:.1f} s/epoch, "
            + (f"stops in {min(soonest, latest)}-{latest} epochs, at most {latest * elapsed / epoch / 60:.1f} min left"
               if latest is not None else f"stops in >= {soonest} epochs"),
            flush=True,
        )
        if epochs_since_improvement >= args.patience:
            if epoch >= min_epochs:
                break
            if not lr_dropped:  # a plateau too early: fine-tune at a lower rate instead
                for group in optimizer.param_groups:
                    group["lr"] *= args.lr_drop
                lr_dropped, epochs_since_improvement = True, 0
                print(f"epoch {epoch}: no gain for {args.patience} epochs before --min-epochs {min_epochs}: "
                      f"learning rate x{args.lr_drop}", flush=True)
        if state_path and (stop or epoch % args.checkpoint_every == 0):
            cuda_rng = torch.cuda.get_rng_state(device) if device.type == "cuda" else None
            state = dict(model=model.state_dict(), optimizer=optimizer.state_dict(), best_mse=best_mse,
                         best_weights=best_weights, epochs_since_improvement=epochs_since_improvement, epoch=epoch,
                         history=history, lr_dropped=lr_dropped, elapsed=time.time() - start,
                         rng=torch.get_rng_state(), cuda_rng=cuda_rng, num_transitions=n, flags=training_flags(args))
            torch.save(state, state_path + ".tmp")
            os.replace(state_path + ".tmp", state_path)
        if stop:
            return None
    with torch.no_grad():
        for p, best in zip(member_params, best_weights):
            p.copy_(best)
    model.elites.copy_(torch.argsort(best_mse)[: len(model.elites)])
    # raw MSEs differ across envs: also as a share of the targets' variance (the mean-only predictor's MSE)
    target_variance = delta[holdout].var(0, unbiased=False).mean().item()
    return dict(holdout_mse=best_mse.tolist(), epochs=epoch, train_nll=history, holdout_size=num_holdout,
                holdout_target_variance=target_variance, minutes=(time.time() - start) / 60)  # resumed parts too


def save_world_model(path: str, model: GaussianEnsemble, **info) -> None:
    """Everything a variant needs to rebuild the model; written to a temporary name, then renamed."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    checkpoint = dict(state_dict=model.state_dict(), **info)
    torch.save(checkpoint, path + ".tmp")
    os.replace(path + ".tmp", path)


def stop_on_signals() -> list:
    """SIGINT / SIGTERM: finish the epoch, save the training state, exit; a second one kills. -> the signals"""
    requests = []

    def request_stop(signum, frame):
        requests.append(signal.Signals(signum).name)
        signal.signal(signum, signal.SIG_DFL)
        print(f"{requests[-1]}: stopping after this epoch (send it again to kill at once)", flush=True)

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    return requests


def load_world_model(path: str, env: str, obs_dim: int, act_dim: int, device) -> GaussianEnsemble:
    """The saved ensemble as trained, all members (the variants have their own copy)."""
    if not os.path.isfile(path):
        raise SystemExit(f"error: {path}: no world model there; train one with world_model.py")
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=True)
        config = checkpoint["config"]
    except Exception as e:
        raise SystemExit(f"error: {path}: not a rankirl world model ({type(e).__name__}); "
                         "train one with world_model.py")  # torch's text spans lines
    if checkpoint["env"] != env or (config["obs_dim"], config["act_dim"]) != (obs_dim, act_dim):
        raise SystemExit(
            f"error: {path}: world model for {checkpoint['env']} (obs {config['obs_dim']}, act {config['act_dim']}), "
            f"not {env} (obs {obs_dim}, act {act_dim}); pass the right --world-model-path"
        )
    model = GaussianEnsemble(**config).to(device)
    model.load_state_dict(checkpoint["state_dict"])
    return model.eval()


if __name__ == "__main__":
    args = resolve(tyro.cli(Args, description=defaults_help()))
    save_path = args.save_path or os.path.join(args.output_dir, "world_models", f"{args.env}-{args.dataset}.pt")
    run_name = f"world_model__{args.env}-{args.dataset}__{args.seed}__{int(time.time())}"
    writer = SummaryWriter(os.path.join(args.output_dir, run_name))
    flags = asdict(args)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in flags.items()))

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    env_id = ENV_IDS[args.env]
    dataset_path = find_dataset(args.env, args.dataset, args.data_dir, args.dataset_path)
    data = load_dataset(dataset_path, env_id)
    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]
    print(f"{dataset_path}: {len(data['observations'])} transitions, obs {obs_dim}, act {act_dim}")

    config = dict(obs_dim=obs_dim, act_dim=act_dim, num_members=args.num_members, num_elites=args.num_elites,
                  hidden_dim=args.hidden_dim, num_layers=args.num_layers, input_clip=args.input_clip)
    model = GaussianEnsemble(**config).to(device)
    state_path = training_state_path(save_path)
    os.makedirs(os.path.dirname(os.path.abspath(save_path)), exist_ok=True)
    result = fit_world_model(model, data, args, device, writer, state_path, stop_on_signals())
    if result is None:
        writer.close()
        print(f"stopped; training state saved in {state_path}: the same command resumes it", flush=True)
        sys.exit(0)
    elite_mse = [result["holdout_mse"][i] for i in model.elites.tolist()]
    save_world_model(save_path, model, config=config, env=args.env, env_id=env_id, dataset=args.dataset,
                     dataset_path=os.path.abspath(dataset_path), elites=model.elites.tolist(),
                     holdout_mse=result["holdout_mse"], holdout_target_variance=result["holdout_target_variance"],
                     epochs=result["epochs"], args=flags)
    if os.path.exists(state_path):  # finished: nothing left to resume
        os.remove(state_path)
    writer.close()
    print(f"trained {result['epochs']} epochs in {result['minutes']:.1f} min; elites {model.elites.tolist()} "
          f"holdout mse {np.mean(elite_mse):.5f} ({', '.join(f'{m:.5f}' for m in elite_mse)}), "
          f"{np.mean(elite_mse) / result['holdout_target_variance']:.1%} of the targets' variance; saved {save_path}")
