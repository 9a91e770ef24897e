"""The paper's experiment grid: one world model per (env, dataset), then every (env, dataset, variant, seed) run, on
this machine or on a SLURM cluster through submitit; resumable; with rliable's statistics at the end.

    python scripts/grid.py --max-parallel 2 -- --no-cuda         # the paper's grid here, two runs at a time
    python scripts/grid.py --executor slurm --slurm-partition gpu --slurm-gpus-per-job 1

Flags after `--` go to every variant (e.g. `-- --rollout-batch-size 10000 --no-cuda`); `--world-model-flags "..."`
to world_model.py. The variants and world_model.py run as commands, unchanged. What goes to OUTPUT_DIR:
  world_models/ENV-DATASET.pt                    one world model per (env, dataset), trained first (skipped if there)
  ENV-DATASET__rankirl_VARIANT__SEED__TIME/      the variants' run directories (progress.csv, args.json, checkpoint.pt)
  logs/KEY.log, status/KEY.json                  each job's output and its last state
  results.md, results.json                       per (env, dataset, variant): final scores, mean +- std, IQM + CI
  results_iqm.png, learning_curves.png           rliable's interval estimates; the paper's figures 1 and 2
Rerunning the same command skips finished runs, resumes stopped ones from their checkpoints (`--resume`), leaves
SLURM jobs that are still queued or running alone, and says what it does. A run is finished when its progress.csv
reaches --iterations (the variants always evaluate their last iteration).
"""

import collections
import csv
import fcntl
import glob
import importlib.util
import json
import os
import platform
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import List, Literal, Optional, get_args

import h5py
import numpy as np
import submitit
import tyro

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import plot_results  # noqa: E402  (scripts/ is no package: the statistics and curves of plot_results.py)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


Env = Literal["hopper", "halfcheetah", "walker2d"]
Dataset = Literal["random", "medium", "medium-replay", "medium-expert", "expert"]
ENVS, DATASETS = get_args(Env), get_args(Dataset)


@dataclass
class Args:
    """The paper's grid of offline IRL runs, locally or on SLURM. Flags after `--` go to every variant."""

    variants: List[Literal["ml", "rank", "ml_rank"]] = field(default_factory=lambda: ["ml", "rank", "ml_rank"])
    """the variants (rankirl_VARIANT.py)"""
    envs: List[Env] = field(default_factory=lambda: ["hopper", "halfcheetah"])
    """the MuJoCo tasks"""
    datasets: List[Dataset] = field(default_factory=lambda: ["medium-replay", "medium-expert"])
    """the datasets the world models are trained on"""
    tasks: List[str] = field(default_factory=list)
    """ENV-DATASET pairs instead of every --envs x --datasets pair (e.g. hopper-medium-expert walker2d-medium-replay)"""
    seeds: List[int] = field(default_factory=lambda: [1, 2, 3, 4])
    """seeds of each (env, dataset, variant); the paper reports at least 4"""
    iterations: int = 1000
    """--iterations of every variant run; a run whose progress.csv reaches it is finished"""
    output_dir: str = "runs/grid"
    """where world models, runs, logs and results go"""
    data_dir: str = os.environ.get("D4RL_DATASET_DIR", os.path.expanduser("~/.d4rl/datasets"))
    """where D4RL files live (default $D4RL_DATASET_DIR, else ~/.d4rl/datasets); missing ones are downloaded first"""
    dataset_path: Optional[str] = None
    """the world-model data instead of D4RL's file in --data-dir; {env} and {dataset} are filled in"""
    expert_dataset_path: Optional[str] = None
    """the expert demonstrations instead of D4RL's <env>-expert-v2 in --data-dir; {env} is filled in"""
    world_model_flags: str = ""
    """more flags for world_model.py, as one string (e.g. "--max-epochs 100 --no-cuda")"""
    task_flags: List[str] = field(default_factory=list)
    """more variant flags for one task, "ENV-DATASET: FLAGS" each (e.g. "hopper-medium-replay: --rollout-length 5")"""
    score: Literal["auto", "d4rl", "data"] = "auto"
    """d4rl: D4RL's reference returns; data: the data file's random_return, expert_return; auto: data if it has them"""
    executor: Literal["local", "slurm"] = "local"
    """local: runs on this machine, --max-parallel at once; slurm: one SLURM job per run, through submitit"""
    max_parallel: int = 1
    """local: jobs at once (world models and runs)"""
    threads_per_run: Optional[int] = None
    """OMP_NUM_THREADS of each job (default: $OMP_NUM_THREADS, else CPUs / --max-parallel; SLURM: its CPUs)"""
    slurm_partition: Optional[str] = None
    """SLURM partition (default: the cluster's)"""
    slurm_gpus_per_job: int = 0
    """GPUs per SLURM job"""
    slurm_cpus_per_job: int = 4
    """CPUs per SLURM job"""
    slurm_mem_gb: Optional[int] = None
    """memory per SLURM job in GB (default: the cluster's); a hopper checkpoint holds a 1.2 GB model buffer"""
    slurm_time_min: int = 600
    """time limit per SLURM job; a run that reaches it checkpoints and is requeued, and resumes"""
    slurm_signal_delay_s: int = 300
    """USR2 this long before the time limit: the run finishes its iteration and writes its checkpoint in it"""
    slurm_max_timeouts: int = 10
    """requeues after time limits per job (preemptions do not count)"""
    slurm_additional: str = ""
    """more sbatch options, "KEY=VALUE ..." (e.g. "qos=high account=rl"; a KEY alone is a flag)"""
    wait: bool = True
    """slurm: show the progress until every job has ended, then write the results; --no-wait submits and exits"""
    poll_s: float = 30.0
    """seconds between looks at the jobs (progress lines are printed when something changed)"""
    bootstrap_reps: int = plot_results.BOOTSTRAP_REPS
    """bootstrap resamples of each IQM's 95% confidence interval"""
    bootstrap_seed: int = plot_results.BOOTSTRAP_SEED
    """seed of the bootstrap: the same final scores give the same intervals"""
    dry_run: bool = False
    """say what would be done, do nothing"""
    results_only: bool = False
    """write the results from the runs that have finished, start nothing"""
    readme: Optional[str] = None
    """also write the results table into this markdown file, between its grid.py results markers (docs/grid.md)"""


VARIANT_LABELS = {"ml": "ML", "rank": "Rank", "ml_rank": "ML + Rank"}
# flags the grid sets itself: in `--` or --world-model-flags they would split a run from its world model or its
# run directory from the name the grid looks for
VARIANT_FLAGS_SET = ("--env", "--dataset", "--seed", "--iterations", "--output-dir", "--resume", "--world-model-path",
                     "--data-dir", "--dataset-path", "--expert-dataset-path", "--exp-name", "--world-model-max-epochs")
WORLD_MODEL_FLAGS_SET = ("--env", "--dataset", "--output-dir", "--save-path", "--data-dir", "--dataset-path")


def d4rl_file(data_dir: str, env: str, dataset: str) -> str:
    """D4RL's file of (env, dataset) in data_dir, under D4RL's own name (hopper_medium_replay-v2.hdf5)."""
    return os.path.abspath(os.path.join(data_dir, f"{env}_{dataset.replace('-', '_')}-v2.hdf5"))


# ---- runs on disk: which run directory belongs to a (env, dataset, variant, seed), and is it finished ----
def run_key(env: str, dataset: str, variant: str, seed: int) -> str:
    """A run directory's name without its start time, the variants' `{env}-{dataset}__{exp_name}__{seed}`."""
    return f"{env}-{dataset}__rankirl_{variant}__{seed}"


def last_iteration(run_dir: str) -> int:
    """The iteration of the last row of a run's progress.csv; 0 without rows."""
    try:
        with open(os.path.join(run_dir, "progress.csv")) as f:
            rows = list(csv.DictReader(f))
    except (OSError, csv.Error):
        return 0
    return int(rows[-1]["iteration"]) if rows else 0


def run_dirs(out: str, key: str) -> List[str]:
    """A run's directories, oldest first (by the start time that ends their names)."""
    started = lambda d: int(d.rsplit("__", 1)[1]) if d.rsplit("__", 1)[1].isdigit() else -1  # noqa: E731
    return sorted(glob.glob(os.path.join(out, key + "__*")), key=started)


def find_run(out: str, key: str, iterations: int):
    """(state, run directory) of a run: ("finished", dir) where a directory's progress.csv reaches `iterations`,
    else ("resumable", dir) where one holds a checkpoint, else ("new", None). The newest wins in each case; a
    directory with neither (a run that stopped before its first checkpoint) is passed over: a fresh run, from the
    same seed, replaces it."""
    dirs = run_dirs(out, key)
    finished = [d for d in dirs if last_iteration(d) >= iterations]
    if finished:
        return "finished", finished[-1]
    resumable = [d for d in dirs if os.path.isfile(os.path.join(d, "checkpoint.pt"))]
    return ("resumable", resumable[-1]) if resumable else ("new", None)


# a finished run's args.json entries that may differ from the command's: where files were, hardware, bookkeeping
RUN_SPECIFIC = ("exp_name", "data_dir", "dataset_path", "expert_dataset_path", "world_model_path",
                "world_model_max_epochs", "iterations", "cuda", "cuda_graph_updates", "output_dir", "save_every",
                "resume")


_VARIANTS = {}  # variant script path -> its module, loaded once


def command_settings(command: List[str]) -> dict:
    """What a variant makes of a run's command: its own Args, parsed and resolved (per-task defaults filled in)."""
    path = command[1]
    if path not in _VARIANTS:
        name = "_grid_" + os.path.basename(path)[: -len(".py")]  # in sys.modules: tyro's errors read its source
        spec = importlib.util.spec_from_file_location(name, path)
        _VARIANTS[path] = sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(_VARIANTS[path])
    variant = _VARIANTS[path]
    args = tyro.cli(variant.Args, args=command[2:])
    args.cuda, args.cuda_graph_updates = False, 0  # not compared; resolve() would ask this machine for a GPU
    return asdict(variant.resolve(args))


def check_finished_settings(runs: list) -> None:
    """Stops with one line where a finished or resumable run was made with other settings than its command's: the
    grid would count it in the results (a resumed run would go on with the new ones). Entries an older args.json
    lacks (flags added since) are not compared."""
    for spec in runs:
        state, run_dir = find_run(spec.out, spec.key, spec.iterations)
        if state == "new" or (state == "resumable" and not os.path.isfile(os.path.join(run_dir, "args.json"))):
            continue  # a stopped run without args.json: the variant's resume checks its checkpoint
        try:
            with open(os.path.join(run_dir, "args.json")) as f:
                saved = json.load(f)
        except (OSError, ValueError) as e:
            raise SystemExit(f"error: {run_dir}: {state}, but its args.json cannot be read ({type(e).__name__}), so "
                             f"its settings are unknown; move it out of {spec.out}")
        wanted = command_settings(spec.command)
        differ = [k for k in wanted if k in saved and k not in RUN_SPECIFIC and saved[k] != wanted[k]]
        if differ:
            flag = "--" + differ[0].replace("_", "-")
            raise SystemExit(f"error: {run_dir}: {state} with {flag} {saved[differ[0]]}, but this command gives "
                             f"{wanted[differ[0]]}; pass the flags it ran with, or move it out of {spec.out}")


# ---- data: each (env, dataset)'s world-model file, the env's expert file, and where their scores come from ----
def dataset_file(args: Args, env: str, dataset: str) -> str:
    if args.dataset_path:
        return os.path.abspath(args.dataset_path.format(env=env, dataset=dataset))
    return d4rl_file(args.data_dir, env, dataset)


def expert_file(args: Args, env: str) -> str:
    if args.expert_dataset_path:
        return os.path.abspath(args.expert_dataset_path.format(env=env))
    return d4rl_file(args.data_dir, env, "expert")


def grid_tasks(args: Args) -> List[tuple]:
    """The (env, dataset) pairs of the grid: --tasks, else every --envs x --datasets pair."""
    if not args.tasks:
        return [(env, dataset) for env in args.envs for dataset in args.datasets]
    pairs = [tuple(task.split("-", 1)) for task in args.tasks]  # env names hold no "-"
    for task, pair in zip(args.tasks, pairs):
        if len(pair) != 2 or pair[0] not in ENVS or pair[1] not in DATASETS:
            raise SystemExit(f"error: --tasks {task}: not ENV-DATASET of {'/'.join(ENVS)} and "
                             f"{'/'.join(DATASETS)} (e.g. hopper-medium-replay)")
    return pairs


def grid_envs(args: Args) -> List[str]:
    return list(dict.fromkeys(env for env, _ in grid_tasks(args)))


def fetch_missing_d4rl_files(args: Args) -> None:
    """Downloads missing D4RL files here, one at a time, before any job starts: two jobs would write the same file at
    once, and compute nodes often have no internet."""
    wanted = [] if args.dataset_path else grid_tasks(args)
    wanted += [] if args.expert_dataset_path else [(env, "expert") for env in grid_envs(args)]
    missing = [(env, d) for env, d in wanted if not os.path.exists(d4rl_file(args.data_dir, env, d))]
    if missing:
        sys.path.insert(0, ROOT)
        from world_model import find_dataset  # its download: to FILE.part, renamed when complete

        for env, d in missing:
            find_dataset(env, d, args.data_dir, None)


def score_source(args: Args, env: str, dataset: str):
    """("data", random_return, expert_return) from the world-model data file's attributes (scripts/make_dataset.py
    writes them), or ("d4rl", None, None): progress.csv's normalized_score, against D4RL's reference returns."""
    if args.score == "d4rl":
        return "d4rl", None, None
    path = dataset_file(args, env, dataset)
    try:
        with h5py.File(path, "r") as f:
            attrs = {k: float(f.attrs[k]) for k in ("random_return", "expert_return") if k in f.attrs}
    except OSError:
        attrs = {}
    if len(attrs) == 2:
        return "data", attrs["random_return"], attrs["expert_return"]
    if args.score == "data":
        raise SystemExit(f"error: --score data: {path} has no random_return / expert_return attributes; "
                         "use --score d4rl")
    return "d4rl", None, None


def run_scores(run_dir: str, source, iterations: int):
    """(iterations, scores) of a run's evaluations up to `iterations`, as `source` scores them."""
    kind, random_return, expert_return = source
    _, _, _, its, values, _ = plot_results.read_run(run_dir, "eval_return" if kind == "data" else "normalized_score")
    keep = its <= iterations
    values = values[keep]
    if kind == "data":
        values = 100 * (values - random_return) / (expert_return - random_return)
    return its[keep], values


# ---- jobs: each runs one command (world_model.py or a variant) as a child process, and records its state ----
@dataclass
class JobSpec:
    key: str
    """world_model__ENV-DATASET or ENV-DATASET__rankirl_VARIANT__SEED"""
    kind: str
    """world_model, or the variant"""
    env: str
    dataset: str
    seed: int
    command: List[str]
    """the command without --resume (the job adds it when a checkpoint is there)"""
    out: str
    world_model_path: str
    iterations: int
    threads: Optional[int]
    stop_timeout_s: float
    """SLURM: how long checkpoint() waits for the run to write its checkpoint"""


def log_path(out: str, key: str) -> str:
    return os.path.join(out, "logs", f"{key}.log")


def machine(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The hardware a job runs on: CPU model and its widest vector unit (the GEMMs' kernels, hence the last bits of
    a run, follow it: "AMD EPYC" names CPUs with AVX2 and with AVX-512), the CPUs it may use, nvidia-smi's GPUs."""
    cpu = platform.processor() or platform.machine()
    try:
        with open(cpuinfo) as f:  # the first CPU's block
            first = f.read().split("\n\n")[0].splitlines()
        info = {k.strip(): v.strip() for k, v in (line.split(":", 1) for line in first if ":" in line)}
        cpu, flags = info.get("model name", cpu), set(info.get("flags", "").split())
        unit = next((name for flag, name in [("amx_tile", "AMX"), ("avx512f", "AVX-512"), ("avx2", "AVX2")]
                     if flag in flags), None)
        cpu += f" ({unit})" if unit else ""
    except OSError:
        pass
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    gpus = ""
    try:  # a record, never a reason for the job to fail
        query = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                               text=True, timeout=30)
        gpus = ", ".join(query.stdout.splitlines()) if query.returncode == 0 else ""
    except (OSError, subprocess.TimeoutExpired):  # no nvidia-smi, or it hangs
        pass
    return f"{cpu}, {cpus} CPUs" + (f"; {gpus}" if gpus else "")


LOG_HEADER = re.compile(r"== grid\.py on \S+?(?: \((.*?)\))?: (starting|resuming)")


def job_machines(path: str) -> List[str]:
    """The machines of a job's last run, from its log's headers since the last start: one per leg ("not recorded"
    where a header names none)."""
    legs = []
    try:
        with open(path, errors="replace") as f:
            for match in filter(None, map(LOG_HEADER.match, f)):
                legs = ([] if match[2] == "starting" else legs) + [match[1] or "not recorded"]
    except OSError:
        pass
    return list(dict.fromkeys(legs))


def status_path(out: str, key: str) -> str:
    return os.path.join(out, "status", f"{key}.json")


def read_status(out: str, key: str) -> dict:
    try:
        with open(status_path(out, key)) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def write_status(out: str, key: str, **status) -> None:
    path = status_path(out, key)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + f".tmp{os.getpid()}", "w") as f:
        json.dump(dict(key=key, log=log_path(out, key), **status), f, indent=2)
    os.replace(path + f".tmp{os.getpid()}", path)


class GridJob(submitit.helpers.Checkpointable):
    """One job of the grid. Locally a thread calls run(); on SLURM, submitit calls the job (__call__), and on
    preemption or time-out (USR2) checkpoint(), which stops the run at its next checkpoint and requeues the job."""

    def __init__(self, spec: JobSpec):
        self.spec = spec
        self.child = None
        self.stop_sent = False
        self.sigterm_seen = False
        self.result = None

    def status(self, state: str, **info) -> dict:
        if os.environ.get("SLURM_JOB_ID"):
            info["slurm_job_id"] = os.environ["SLURM_JOB_ID"]
        write_status(self.spec.out, self.spec.key, state=state, **info)
        return dict(key=self.spec.key, state=state, **info)

    def run(self) -> dict:
        s = self.spec
        command, resume = list(s.command), None
        if s.kind == "world_model":
            if os.path.isfile(s.world_model_path):
                return self.status("done", message=f"{s.world_model_path} exists: not trained again")
        else:
            if not os.path.isfile(s.world_model_path):  # the variant would train it itself: never in a grid
                wm_key = f"world_model__{s.env}-{s.dataset}"
                return self.status("failed", message=f"no world model at {s.world_model_path}: its job failed or "
                                   f"stopped, see {log_path(s.out, wm_key)}")
            state, run_dir = find_run(s.out, s.key, s.iterations)
            if state == "finished":
                return self.status("done", run_dir=run_dir, message=f"finished in {run_dir}")
            if state == "resumable":
                resume = run_dir
                command += ["--resume", run_dir]
        env = dict(os.environ)
        if s.threads:
            env["OMP_NUM_THREADS"] = str(s.threads)
        os.makedirs(os.path.dirname(log_path(s.out, s.key)), exist_ok=True)
        with open(log_path(s.out, s.key), "a") as log:
            log.write(f"== grid.py on {socket.gethostname()} ({machine()}): "
                      f"{'resuming ' + resume if resume else 'starting'}: "
                      f"{shlex.join(command)}\n")
            log.flush()
            # its own session: a Ctrl-C at the terminal reaches grid.py only, which passes one SIGTERM on (a second
            # signal would kill the run before its checkpoint); USR2 ignored: SLURM signals every process of a job,
            # and the variants take USR2's default, to die
            self.child = subprocess.Popen(["/bin/sh", "-c", 'trap "" USR2; exec "$@"', "sh", *command], cwd=ROOT,
                                          env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.status("running", pid=self.child.pid, host=socket.gethostname(), resumed_from=resume)
        while self.child.poll() is None:  # poll, not wait(): checkpoint() polls it too, from a signal handler
            time.sleep(0.5)
        code = self.child.returncode
        if s.kind == "world_model":
            if code == 0 and os.path.isfile(s.world_model_path):
                return self.status("done", returncode=code, message=f"trained {s.world_model_path}")
            if code == 0 or self.stop_sent or self.sigterm_seen:  # world_model.py saves its training on a signal
                return self.status("stopped", returncode=code,
                                   message="stopped by a signal; rerun the grid to resume its training")
        else:
            state, run_dir = find_run(s.out, s.key, s.iterations)
            if state == "finished":
                return self.status("done", returncode=code, run_dir=run_dir, message=f"finished in {run_dir}")
            if code == 0 or self.stop_sent or self.sigterm_seen:  # a variant stopped by a signal checkpoints, exits 0
                return self.status("stopped", returncode=code, run_dir=run_dir,
                                   message="stopped by a signal before its last iteration; rerun the grid to resume")
        return self.status("failed", returncode=code,
                           message=f"exit code {code}: {last_error(log_path(s.out, s.key))}")

    def stop(self) -> None:
        """Asks the run to stop: one SIGTERM, on which a variant finishes its iteration, checkpoints and exits."""
        if self.child is not None and self.child.poll() is None and not self.stop_sent:
            self.stop_sent = True
            self.child.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        """A second SIGTERM, on which a variant dies at once, without its checkpoint."""
        if self.child is not None and self.child.poll() is None:
            self.child.send_signal(signal.SIGTERM)

    def note_sigterm(self, signum, frame) -> None:
        # SLURM's SIGTERM (scancel, preemption, the time limit) reaches every process of the job, the run too, which
        # checkpoints on it: passing it on would be a second signal, that kills at once
        self.sigterm_seen = True

    def __call__(self) -> dict:
        signal.signal(signal.SIGTERM, self.note_sigterm)
        result = self.run()
        if result["state"] != "done":  # so that SLURM marks the job FAILED
            raise RuntimeError(f"{self.spec.key} {result['state']}: {result['message']}; "
                               f"log {log_path(self.spec.out, self.spec.key)}")
        return result

    def checkpoint(self, *args, **kwargs):
        """On USR2 (submitit: preemption or the coming time limit): stop the run at its next checkpoint, wait for it,
        and requeue a fresh job, which resumes from that checkpoint."""
        if not self.sigterm_seen:
            self.stop()
        deadline = time.time() + self.spec.stop_timeout_s
        while self.child is not None and self.child.poll() is None and time.time() < deadline:
            time.sleep(0.5)
        self.status("requeued", message="preempted or timed out: requeued, resumes from its checkpoint")
        return submitit.helpers.DelayedSubmission(GridJob(self.spec))


def last_error(path: str) -> str:
    """The last line of a log that starts with `error` or names an exception, else its last line."""
    try:
        with open(path, errors="replace") as f:
            lines = [line.strip() for line in f if line.strip()]
    except OSError:
        return "no log"
    errors = [line for line in lines if line.startswith("error") or "Error" in line.split(" ")[0]]
    return (errors or lines or ["empty log"])[-1][:300]


# ---- the plan: the commands of every job ----
def check_flags(flags: List[str], forbidden, where: str) -> None:
    for flag in flags:
        if flag.split("=", 1)[0] in forbidden:
            raise SystemExit(f"error: {where}: {flag.split('=', 1)[0]} is set by the grid for each job; "
                             "use grid.py's own flags (--envs, --datasets, --seeds, --iterations, --output-dir, ...)")


def task_flags(args: Args, variant_flags: List[str]) -> dict:
    """--task-flags as {(env, dataset): [flags]}, each checked."""
    def name(flag: str) -> str:  # --no-cuda is --cuda's
        return flag.split("=", 1)[0].replace("--no-", "--", 1)

    tasks, given = {}, {name(f) for f in variant_flags if f.startswith("--")}
    for entry in args.task_flags:
        task, _, flags = entry.partition(":")
        pair = next((p for p in grid_tasks(args) if "-".join(p) == task.strip()), None)
        if pair is None or pair in tasks:
            raise SystemExit(f"error: --task-flags {entry!r}: give \"ENV-DATASET: FLAGS\" once per (env, dataset) of "
                             "this grid (--tasks, or --envs x --datasets)")
        tasks[pair] = shlex.split(flags)
        check_flags(tasks[pair], VARIANT_FLAGS_SET, f"--task-flags {task.strip()}")
        repeated = [f for f in tasks[pair] if f.startswith("--") and name(f) in given]
        if repeated:
            raise SystemExit(f"error: --task-flags {task.strip()}: {repeated[0].split('=', 1)[0]} is also after `--`; "
                             "give it in one place")
    return tasks


def make_specs(args: Args, out: str, variant_flags: List[str]):
    """The world-model jobs and the run jobs, runs ordered seed by seed (early results cover every cell)."""
    world_model_flags = shlex.split(args.world_model_flags)
    check_flags(world_model_flags, WORLD_MODEL_FLAGS_SET, "--world-model-flags")
    check_flags(variant_flags, VARIANT_FLAGS_SET, "flags after --")
    per_task = task_flags(args, variant_flags)
    threads = args.threads_per_run or (args.slurm_cpus_per_job if args.executor == "slurm" else None)
    if threads is None and "OMP_NUM_THREADS" not in os.environ:  # runs at once would share the cores, not fight
        threads = max(1, (os.cpu_count() or 1) // args.max_parallel)
    stop_timeout = max(args.slurm_signal_delay_s - 30, 30)  # what is left of the delay when the job has to end
    data_flags = ["--data-dir", os.path.abspath(args.data_dir)]
    world_models, runs = [], []
    for env, dataset in grid_tasks(args):
        path = os.path.join(out, "world_models", f"{env}-{dataset}.pt")
        paths = ["--dataset-path", dataset_file(args, env, dataset)] if args.dataset_path else []
        command = [sys.executable, os.path.join(ROOT, "world_model.py"), "--env", env, "--dataset", dataset,
                   *data_flags, *paths, "--output-dir", out, "--save-path", path, *world_model_flags]
        world_models.append(JobSpec(f"world_model__{env}-{dataset}", "world_model", env, dataset, 0, command, out,
                                    path, args.iterations, threads, stop_timeout))
    for seed in args.seeds:
        for env, dataset in grid_tasks(args):
            path = os.path.join(out, "world_models", f"{env}-{dataset}.pt")
            paths = ["--dataset-path", dataset_file(args, env, dataset)] if args.dataset_path else []
            paths += ["--expert-dataset-path", expert_file(args, env)] if args.expert_dataset_path else []
            for variant in args.variants:
                command = [sys.executable, os.path.join(ROOT, f"rankirl_{variant}.py"), "--env", env, "--dataset",
                           dataset, "--seed", str(seed), "--iterations", str(args.iterations), *data_flags, *paths,
                           "--world-model-path", path, "--output-dir", out, *variant_flags,
                           *per_task.get((env, dataset), [])]
                runs.append(JobSpec(run_key(env, dataset, variant, seed), variant, env, dataset, seed, command, out,
                                    path, args.iterations, threads, stop_timeout))
    return world_models, runs


def label(spec: JobSpec) -> str:
    if spec.kind == "world_model":
        return f"world model {spec.env}-{spec.dataset}"
    return f"{spec.env}-{spec.dataset} {VARIANT_LABELS[spec.kind]} seed {spec.seed}"


def describe(spec: JobSpec) -> str:
    """What a job will do, as it stands on disk now."""
    if spec.kind == "world_model":
        return "exists, skipped" if os.path.isfile(spec.world_model_path) else "to train"
    state, run_dir = find_run(spec.out, spec.key, spec.iterations)
    if state == "finished":
        return f"finished ({os.path.basename(run_dir)}), skipped"
    if state == "resumable":
        return (f"resumes from its checkpoint ({os.path.basename(run_dir)}, last evaluation at iteration "
                f"{last_iteration(run_dir)})")
    return "starts"


# ---- the progress view ----
class Progress:
    """Prints how many jobs are done / running / queued / failed, and each run's latest evaluation, when it changed."""

    def __init__(self, args: Args, world_models: List[JobSpec], runs: List[JobSpec]):
        self.args, self.world_models, self.runs = args, world_models, runs
        self.sources = {(s.env, s.dataset): score_source(args, s.env, s.dataset) for s in world_models + runs}
        self.last_text, self.last_counts, self.last_time = None, None, 0.0

    def latest(self, spec: JobSpec) -> str:
        """The newest run directory's last evaluation."""
        dirs = run_dirs(spec.out, spec.key)
        if not dirs or last_iteration(dirs[-1]) == 0:
            return ""
        its, scores = run_scores(dirs[-1], self.sources[spec.env, spec.dataset], 10**9)
        return f"iteration {its[-1]}/{spec.iterations}, score {scores[-1]:.1f}"

    def show(self, states: dict, force: bool = False) -> None:
        count = lambda specs, state: sum(states[s.key] == state for s in specs)  # noqa: E731
        names = ("done", "running", "queued", "failed", "stopped", "lost")
        counts = tuple(count(self.world_models + self.runs, n) for n in names)
        if not force and counts == self.last_counts and time.time() - self.last_time < self.args.poll_s:
            return
        world = ", ".join(f"{count(self.world_models, n)} {n}" for n in names if count(self.world_models, n))
        runs = ", ".join(f"{count(self.runs, n)} {n}" for n in names if count(self.runs, n) or n in ("done", "failed"))
        lines = [f"world models: {world} | runs: {runs} (of {len(self.runs)})"]
        width = max(len(label(s)) for s in self.runs)
        lines += [f"  {label(s):<{width}}  {states[s.key]:<8} {self.latest(s)}" for s in self.runs]
        text = "\n".join(lines)
        self.last_counts, self.last_time = counts, time.time()
        if text != self.last_text or force:
            print(f"[grid {time.strftime('%H:%M:%S')}] " + text, flush=True)
            self.last_text = text


# ---- executors ----
def pid_runs_here(status: dict, out: str) -> bool:
    """The status names a child process of an earlier grid.py on this host that still runs in this output dir."""
    if status.get("state") != "running" or status.get("host") != socket.gethostname() or "pid" not in status:
        return False
    try:
        with open(f"/proc/{status['pid']}/cmdline", "rb") as f:
            return out.encode() in f.read()
    except OSError:
        return False


def run_local(args: Args, world_models: List[JobSpec], runs: List[JobSpec]) -> dict:
    """Runs the jobs here, --max-parallel at once, a run only after its world model's job has ended. SIGINT, SIGTERM
    or SIGHUP stop every running job (the runs at their next checkpoint) and start no more."""
    states, queue, busy = {}, [], []
    for spec in world_models + runs:
        status, plan = read_status(spec.out, spec.key), describe(spec)
        if pid_runs_here(status, spec.out):
            busy.append(spec)
            print(f"{label(spec)}: still runs as process {status['pid']} of an earlier grid.py (kill {status['pid']} "
                  "stops it; a run checkpoints first)")
        else:
            print(f"{label(spec)}: {plan}")
        states[spec.key] = "done" if plan.endswith("skipped") else "queued"
        queue += [] if plan.endswith("skipped") else [spec]
    if busy:
        raise SystemExit(f"error: {len(busy)} jobs of an earlier grid.py still run in {args.output_dir}; rerun when "
                         "they have ended")
    progress = Progress(args, world_models, runs)
    running, stopping = {}, []

    def on_signal(signum, frame):
        stopping.append(signum)
        if len(stopping) > 1:  # as the variants do: a second signal kills at once
            print(f"{signal.Signals(signum).name} again: killing {len(running)} running jobs, without checkpoints",
                  flush=True)
            for job, _ in running.values():
                job.kill()
            return
        print(f"{signal.Signals(signum).name}: stopping {len(running)} running jobs (runs checkpoint first; a second "
              "signal kills them at once); rerun the same command to resume", flush=True)
        for job, _ in running.values():
            job.stop()

    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, on_signal)

    def work(job: GridJob):
        try:
            job.result = job.run()
        except Exception as e:  # noqa: BLE001  (a broken job is reported, the others go on)
            job.result = job.status("failed", message=f"{type(e).__name__}: {e}")

    progress.show(states, force=True)
    while queue or running:
        for spec in list(queue):
            if stopping or len(running) >= args.max_parallel:
                break
            world_model_key = f"world_model__{spec.env}-{spec.dataset}"
            if spec.kind != "world_model" and (world_model_key in running or world_model_key in [q.key for q in queue]):
                continue  # waits for its world model
            queue.remove(spec)
            job = GridJob(spec)
            thread = threading.Thread(target=work, args=(job,), name=spec.key)
            running[spec.key] = (job, thread)
            states[spec.key] = "running"
            thread.start()
        if stopping:
            for spec in queue:
                states[spec.key] = "stopped"
            queue.clear()
        changed = False
        for key, (job, thread) in list(running.items()):
            if not thread.is_alive():
                thread.join()
                states[key] = job.result["state"]
                del running[key]
                changed = True
        progress.show(states, force=changed)
        time.sleep(0.2)
    return states


def squeue_states() -> dict:
    """{job id: SLURM state} of the jobs SLURM still holds (pending, running, requeued, completing)."""
    result = subprocess.run(["squeue", "-h", "-o", "%i|%T"], capture_output=True, text=True, timeout=120)
    if result.returncode != 0:
        raise SystemExit(f"error: squeue failed ({result.stderr.strip()}); is SLURM reachable from here?")
    return dict(line.split("|", 1) for line in result.stdout.split())


def slurm_id_path(out: str, key: str) -> str:
    return os.path.join(out, "status", f"{key}.slurm_job_id")


def slurm_job_of(out: str, key: str, live: dict) -> Optional[str]:
    """The SLURM job id this output dir submitted for a key, where SLURM still holds that job."""
    try:
        with open(slurm_id_path(out, key)) as f:
            job_id = f.read().strip()
    except OSError:
        return None
    return job_id if job_id in live else None


def run_slurm(args: Args, world_models: List[JobSpec], runs: List[JobSpec]) -> Optional[dict]:
    """Submits one job per world model to train and per unfinished run (each run after its world model's job,
    `afterany`: a run whose world model failed fails at once and says so), skipping jobs that SLURM still holds from
    an earlier invocation; then shows the progress until none is left, unless --no-wait."""
    for tool in ("sbatch", "squeue", "scontrol"):
        if shutil.which(tool) is None:
            raise SystemExit(f"error: --executor slurm: {tool} not found here; run grid.py on a SLURM login node "
                             "(scripts/local_slurm.sh start makes a one-node cluster on this machine)")
    out = (world_models + runs)[0].out
    live = squeue_states()
    executor = submitit.SlurmExecutor(folder=os.path.join(out, "submitit"), max_num_timeout=args.slurm_max_timeouts)
    extra = dict(item.split("=", 1) if "=" in item else (item, True) for item in shlex.split(args.slurm_additional))
    executor.update_parameters(time=args.slurm_time_min, cpus_per_task=args.slurm_cpus_per_job,
                               signal_delay_s=args.slurm_signal_delay_s, partition=args.slurm_partition,
                               gpus_per_node=args.slurm_gpus_per_job or None,
                               mem=f"{args.slurm_mem_gb}G" if args.slurm_mem_gb else None,
                               additional_parameters={"requeue": True, **extra})
    world_model_jobs = {}
    for spec in world_models + runs:
        job_id, plan = slurm_job_of(out, spec.key, live), describe(spec)
        if plan.endswith("skipped"):
            print(f"{label(spec)}: {plan}")
            continue
        if job_id:
            print(f"{label(spec)}: held by SLURM as job {job_id} ({live[job_id].lower()}), not submitted again")
        else:
            # the job decides at its start whether to resume: an earlier job may have checkpointed since
            dependency = world_model_jobs.get((spec.env, spec.dataset)) if spec.kind != "world_model" else None
            executor.update_parameters(job_name=f"rankirl_{spec.key}",
                                       dependency=f"afterany:{dependency}" if dependency else None)
            job_id = executor.submit(GridJob(spec)).job_id
            with open(slurm_id_path(out, spec.key), "w") as f:
                f.write(job_id)
            print(f"{label(spec)}: {plan}: submitted as SLURM job {job_id}"
                  + (f", after job {dependency}" if dependency else ""))
        if spec.kind == "world_model":
            world_model_jobs[spec.env, spec.dataset] = job_id
    if not args.wait:
        print("submitted; rerun the same command to follow the jobs and write the results when they have ended")
        return None
    progress, gone, interrupted = Progress(args, world_models, runs), {}, []
    signal.signal(signal.SIGINT, lambda signum, frame: interrupted.append(signum))
    signal.signal(signal.SIGTERM, lambda signum, frame: interrupted.append(signum))
    while True:
        live, states = squeue_states(), {}
        for spec in world_models + runs:
            job_id, status = slurm_job_of(out, spec.key, live), read_status(out, spec.key)
            if job_id:
                states[spec.key] = "running" if live[job_id] in ("RUNNING", "COMPLETING") else "queued"
            elif spec.kind == "world_model" and os.path.isfile(spec.world_model_path):
                states[spec.key] = "done"
            elif spec.kind != "world_model" and find_run(out, spec.key, spec.iterations)[0] == "finished":
                states[spec.key] = "done"
            elif status.get("state") in ("failed", "stopped"):
                states[spec.key] = status["state"]
            else:  # gone from SLURM without a last word (cancelled while pending, killed): after a second look
                gone[spec.key] = gone.get(spec.key, 0) + 1
                states[spec.key] = "lost" if gone[spec.key] > 1 else "running"
        progress.show(states)
        if not any(state in ("queued", "running") for state in states.values()):
            return states
        if interrupted:
            print("stopped watching; the jobs go on in SLURM (squeue); rerun the same command to follow them "
                  "and write the results")
            return None
        for _ in range(int(max(args.poll_s, 1) / 0.2)):
            if interrupted:
                break
            time.sleep(0.2)


# ---- results: final scores, mean +- std, IQM and its stratified bootstrap interval; figures ----
def fmt_ci(iqm: float, lower: float, upper: float) -> str:
    return f"{iqm:.1f} [{lower:.1f}, {upper:.1f}]"


def collect_results(args: Args, out: str) -> dict:
    """Every (env, dataset, variant): its finished runs' final scores (the mean of each run's last three evaluations
    up to --iterations), their mean +- std (ddof 0, as plot_results.py) and IQM with its confidence interval; per
    variant over all tasks, the IQM stratified over (env, dataset) when every task has the same number of runs."""
    cells, missing, curves = [], [], []
    for env, dataset in grid_tasks(args):
        source = score_source(args, env, dataset)
        for variant in args.variants:
            seeds, finals, run_dirs, swings, dips, machines, own_curves = [], [], [], [], [], [], []
            for seed in args.seeds:
                key = run_key(env, dataset, variant, seed)
                state, run_dir = find_run(out, key, args.iterations)
                if state != "finished":
                    status = read_status(out, key)
                    missing.append(dict(env=env, dataset=dataset, variant=variant, seed=seed,
                                        state=status.get("state", "not run"),
                                        log=os.path.relpath(log_path(out, key), out)))
                    continue
                its, scores = run_scores(run_dir, source, args.iterations)
                seeds.append(seed)
                finals.append(plot_results.final_value(scores))
                swing, dip_count = plot_results.stability(its, scores)
                swings.append(swing)
                dips.append(dip_count)
                run_dirs.append(os.path.relpath(run_dir, out))
                machines.append(" + ".join(job_machines(log_path(out, key))) or "not recorded")
                curves.append((env, dataset, VARIANT_LABELS[variant], its, scores, seed))
                own_curves.append((its, scores))
            cell = dict(env=env, dataset=dataset, variant=variant, score=source[0], seeds=seeds,
                        final_scores=finals, run_dirs=run_dirs, swings=swings, dips=dips, machines=machines)
            if finals:
                iqm, lower, upper = plot_results.iqm_interval(np.array(finals), args.bootstrap_reps,
                                                              args.bootstrap_seed)
                reached, peak, peak_iteration = plot_results.curve_summary(own_curves)
                cell.update(mean=float(np.mean(finals)), std=float(np.std(finals)), iqm=iqm, iqm_ci=[lower, upper],
                            swing=float(np.nanmean(swings)) if np.isfinite(swings).any() else None,
                            reached=reached, peak=peak, peak_iteration=peak_iteration)
            cells.append(cell)
    aggregates = []
    tasks = grid_tasks(args)
    for variant in args.variants if len(tasks) > 1 else []:
        own = [c for c in cells if c["variant"] == variant]
        counts = {len(c["final_scores"]) for c in own}
        entry = dict(variant=variant, tasks=len(own), runs_per_task=min(counts))
        if len(counts) == 1 and min(counts) > 0:
            scores = np.array([c["final_scores"] for c in own]).T  # [runs, tasks]
            iqm, lower, upper = plot_results.iqm_interval(scores, args.bootstrap_reps, args.bootstrap_seed)
            entry.update(mean=float(scores.mean()), iqm=iqm, iqm_ci=[lower, upper])
        else:
            entry["note"] = "not computed: the tasks have different numbers of finished runs"
        aggregates.append(entry)
    sources = sorted({c["score"] for c in cells})
    return dict(iterations=args.iterations, score=sources, bootstrap=dict(reps=args.bootstrap_reps,
                seed=args.bootstrap_seed, confidence=plot_results.CONFIDENCE), cells=cells, over_tasks=aggregates,
                missing=missing, curves=curves)


def results_table(results: dict, args: Args) -> List[str]:
    """results.md's first table, the one --readme copies: per (env, dataset) and variant, mean +- std and IQM [CI]
    (one seed: its score alone, which has neither)."""
    cells = {(c["env"], c["dataset"], c["variant"]): c for c in results["cells"]}
    lines = ["| env, world-model data | " + " | ".join(VARIANT_LABELS[v] for v in args.variants) + " |",
             "|---|" + "---|" * len(args.variants)]
    for env, dataset in grid_tasks(args):
        row = []
        for c in (cells[(env, dataset, variant)] for variant in args.variants):
            if len(c["final_scores"]) > 1:
                row.append(f"{c['mean']:.1f} +- {c['std']:.1f}; IQM {fmt_ci(c['iqm'], *c['iqm_ci'])} "
                           f"({len(c['seeds'])} seeds)")
            else:
                row.append(f"{c['mean']:.1f} (1 seed)" if c["final_scores"] else "no finished run")
        lines.append(f"| {env}, {dataset} | " + " | ".join(row) + " |")
    return lines


README_START, README_END = "<!-- grid.py results: {} -->", "<!-- end of grid.py results -->"


def readme_parts(path: str, out: str) -> tuple:
    """`path`'s text before and after its block for this grid's results.md (the markers kept): checked at the start."""
    results_path = os.path.relpath(os.path.join(out, "results.md"), os.path.dirname(os.path.abspath(path)))
    start = README_START.format(results_path)
    try:
        with open(path, encoding="utf-8") as f:
            head, marker, rest = f.read().partition(start)
    except OSError as e:
        raise SystemExit(f"error: --readme {path}: {e.strerror}")
    if not marker or README_END not in rest:
        raise SystemExit(f"error: --readme {path}: no lines '{start}' and, below it, '{README_END}'; add them where "
                         "the table goes")
    return head + start + "\n", README_END + rest.split(README_END, 1)[1]


def update_readme(path: str, out: str, table: List[str]) -> None:
    """Puts `table` between the markers: the README's results are the grid's, never a hand copy."""
    head, tail = readme_parts(path, out)
    with open(path + ".tmp", "w", encoding="utf-8") as f:
        f.write(head + "\n".join(table) + "\n" + tail)
    os.replace(path + ".tmp", path)


def machines_line(cells: List[dict]) -> str:
    """The finished runs' hardware, from their logs, most runs first."""
    counts = collections.Counter(m for c in cells for m in c["machines"])
    listed = "; ".join(f"{m}: {n} run{'s' * (n != 1)}" for m, n in counts.most_common())
    return f"Hardware of the finished runs (each job's log): {listed or 'none yet'}."


def results_markdown(results: dict, args: Args) -> str:
    """results.md: nothing in it depends on when or how the runs ran (no times, no run directory names), so a grid
    stopped and resumed writes the same file as one that ran straight through."""
    cells, done = results["cells"], sum(len(c["final_scores"]) for c in results["cells"])
    score = {"d4rl": "D4RL-normalized (`100 * (R - random) / (expert - random)`, D4RL's reference returns)",
             "data": "normalized against the random and expert returns recorded in the data file "
                     "(scripts/make_dataset.py's `random_return`, `expert_return`)"}
    boot = results["bootstrap"]
    lines = ["# Results of scripts/grid.py", "",
             f"{done} of {len(args.variants) * len(grid_tasks(args)) * len(args.seeds)} runs finished, "
             f"{results['iterations']} iterations each. Scores: "
             + "; ".join(f"{score[s]}" for s in results["score"]) + ". A run's final score is the mean of its last "
             "three evaluations. Per cell: mean +- std over seeds (ddof 0), and the interquartile mean (IQM, the 25% "
             f"trimmed mean) with its {boot['confidence']:.0%} stratified bootstrap confidence interval (rliable, "
             f"{boot['reps']} resamples, seed {boot['seed']}; Agarwal et al., NeurIPS 2021).", "",
             *results_table(results, args), "", machines_line(cells), "", "## Per (env, dataset, variant)", "",
             "Stability over each run's second half (scripts/plot_results.py's `stability`): `swing`, the mean "
             "absolute change between consecutive evaluations, averaged over seeds; `dips`, evaluations more than "
             f"{plot_results.DIP_POINTS} points below their half's median, per seed. The seeds' mean curve (at the "
             f"iterations every seed evaluated): `reaches {plot_results.REACHED}`, its first iteration at "
             f"{plot_results.REACHED} or more; `peak`, its highest score, at that iteration.", "",
             f"| env | dataset | variant | seeds | final scores | mean +- std | IQM [95% CI] | swing | dips | "
             f"reaches {plot_results.REACHED} | peak |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in cells:
        swing = "-" if c.get("swing") is None else f"{c['swing']:.1f}"
        stats = (f"{c['mean']:.1f} +- {c['std']:.1f} | {fmt_ci(c['iqm'], *c['iqm_ci'])} | {swing} | "
                 f"{', '.join(map(str, c['dips']))} | {c['reached'] or '-'} | {c['peak']:.1f} at {c['peak_iteration']}"
                 if c["final_scores"] else "- | - | - | - | - | -")
        seeds, finals = ", ".join(map(str, c["seeds"])), ", ".join(f"{v:.1f}" for v in c["final_scores"])
        lines.append(f"| {c['env']} | {c['dataset']} | {VARIANT_LABELS[c['variant']]} | {seeds or '-'} | "
                     f"{finals or '-'} | {stats} |")
    if results["over_tasks"]:
        lines += ["", "## Each variant over all tasks", "",
                  "IQM over every run of every (env, dataset), its interval by resampling runs within each task.", "",
                  "| variant | tasks | runs per task | mean | IQM [95% CI] |", "|---|---|---|---|---|"]
        for a in results["over_tasks"]:
            stats = f"{a['mean']:.1f} | {fmt_ci(a['iqm'], *a['iqm_ci'])}" if "iqm" in a else f"- | {a['note']}"
            lines.append(f"| {VARIANT_LABELS[a['variant']]} | {a['tasks']} | {a['runs_per_task']} | {stats} |")
    if results["missing"]:
        lines += ["", "## Runs without a final score", ""]
        lines += [f"- {m['env']}-{m['dataset']} {VARIANT_LABELS[m['variant']]} seed {m['seed']}: {m['state']} "
                  f"(log `{m['log']}`)" for m in results["missing"]]
    lines += ["", "Figures: `results_iqm.png` (the IQMs and their intervals), `learning_curves.png` "
              "(scripts/plot_results.py's curves, mean +- std over seeds: a panel per task comparing the variants, "
              "the paper's figure 2, and per env the world models' coverage, pooled over variants, its figure 1).",
              ""]
    return "\n".join(lines)


def plot_iqm(results: dict, args: Args, path: str) -> None:
    """rliable's interval estimates: one panel per (env, dataset), and one over all tasks where computed."""
    from rliable import plot_utils  # seaborn: seconds to import

    tasks = grid_tasks(args)
    names = [f"{env}\n{dataset}" for env, dataset in tasks]
    over = {a["variant"]: a for a in results["over_tasks"] if "iqm" in a}
    if over:
        names.append("all tasks")
    points, intervals = {}, {}
    for variant in args.variants:
        values = []
        for env, dataset in tasks:
            c = next(c for c in results["cells"] if (c["env"], c["dataset"], c["variant"]) == (env, dataset, variant))
            values.append([c["iqm"], *c["iqm_ci"]] if c["final_scores"] else [np.nan] * 3)
        if over:
            a = over.get(variant)
            values.append([a["iqm"], *a["iqm_ci"]] if a else [np.nan] * 3)
        values = np.array(values)
        points[VARIANT_LABELS[variant]], intervals[VARIANT_LABELS[variant]] = values[:, 0], values[:, 1:].T
    fig, _ = plot_utils.plot_interval_estimates(points, intervals, metric_names=names,
                                                algorithms=[VARIANT_LABELS[v] for v in args.variants],
                                                xlabel="IQM of the final scores (95% CI)", row_height=0.6,
                                                xlabel_y_coordinate=-1.0 / len(args.variants),
                                                subfigure_width=4.0)
    fig.savefig(path + ".tmp.png", dpi=120, bbox_inches="tight")
    plot_results.plt.close(fig)
    os.replace(path + ".tmp.png", path)


def write_results(args: Args, out: str) -> dict:
    results = collect_results(args, out)
    curves = results.pop("curves")
    text = results_markdown(results, args)
    for name, content in (("results.md", text), ("results.json", json.dumps(results, indent=2) + "\n")):
        with open(os.path.join(out, name + ".tmp"), "w") as f:
            f.write(content)
        os.replace(os.path.join(out, name + ".tmp"), os.path.join(out, name))
    if args.readme:
        update_readme(args.readme, out, results_table(results, args))
    if curves:
        plot_iqm(results, args, os.path.join(out, "results_iqm.png"))
        plot_results.plot_curves(curves, os.path.join(out, "learning_curves.png"), "normalized_score")
    print(text)
    print(f"wrote {os.path.join(out, 'results.md')}, results.json"
          + (", results_iqm.png, learning_curves.png" if curves else "") + (f"; its table into {args.readme}"
                                                                           if args.readme else ""))
    return results


# ---- main ----
def parse_args(argv: List[str]):
    """Args from argv, and the flags after `--` (for every variant)."""
    variant_flags = []
    if "--" in argv:
        variant_flags, argv = argv[argv.index("--") + 1:], argv[:argv.index("--")]
    # a string option whose value starts with "--" would read as a flag: bind it (--world-model-flags "--x 1")
    joined, i = [], 0
    while i < len(argv):
        if argv[i] in ("--world-model-flags", "--slurm-additional") and i + 1 < len(argv):
            joined.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        elif argv[i] == "--task-flags":  # its values hold flags too: up to the next grid.py flag
            joined.append(argv[i])
            i += 1
            while i < len(argv) and not argv[i].startswith("--"):
                joined.append(argv[i])
                i += 1
        else:
            joined.append(argv[i])
            i += 1
    return tyro.cli(Args, args=joined), variant_flags


def check_args(args: Args) -> None:
    """Stops with one line on flags that cannot make a grid."""
    for flag in ("variants", "envs", "datasets", "seeds"):
        values = getattr(args, flag)
        if not values or len(set(values)) != len(values):
            raise SystemExit(f"error: --{flag} {' '.join(map(str, values))}: give each value once, at least one")
    tasks = grid_tasks(args)
    if len(set(tasks)) != len(tasks):
        raise SystemExit(f"error: --tasks {' '.join(args.tasks)}: give each value once")
    for flag in ("iterations", "max_parallel", "slurm_cpus_per_job", "slurm_time_min", "bootstrap_reps"):
        if getattr(args, flag) < 1:
            raise SystemExit(f"error: --{flag.replace('_', '-')} {getattr(args, flag)}: must be at least 1")
    pairs = len(tasks)
    if args.dataset_path and pairs > 1 and not ("{env}" in args.dataset_path and "{dataset}" in args.dataset_path):
        raise SystemExit(f"error: --dataset-path {args.dataset_path}: {pairs} (env, dataset) pairs need {{env}} and "
                         "{dataset} in it")
    if args.expert_dataset_path and len(grid_envs(args)) > 1 and "{env}" not in args.expert_dataset_path:
        raise SystemExit(f"error: --expert-dataset-path {args.expert_dataset_path}: {len(grid_envs(args))} envs need "
                         "{env} in it")


if __name__ == "__main__":
    args, variant_flags = parse_args(sys.argv[1:])
    check_args(args)
    out = os.path.abspath(args.output_dir)
    world_models, runs = make_specs(args, out, variant_flags)
    check_finished_settings(runs)
    # runs committed without their world models (another machine): one whose runs have all finished is not trained
    world_models = [w for w in world_models if os.path.isfile(w.world_model_path) or any(
        find_run(out, r.key, r.iterations)[0] != "finished" for r in runs if (r.env, r.dataset) == (w.env, w.dataset))]
    counts = [f"{len(getattr(args, f))} {f[:-1]}{'s' * (len(getattr(args, f)) > 1)}"
              for f in ("variants", *(("tasks",) if args.tasks else ("envs", "datasets")), "seeds")]
    print(f"grid: {' x '.join(counts)} = {len(runs)} runs of {args.iterations} iterations and {len(world_models)} "
          f"world model(s), in {out} ({args.executor}"
          + (f", {args.max_parallel} at a time)" if args.executor == "local" else ")"))
    if args.dry_run:
        for spec in world_models + runs:
            print(f"{label(spec)}: {describe(spec)}")
        sys.exit(0)
    if args.readme:  # a missing block stops the grid now, not after its runs
        readme_parts(args.readme, out)
    if args.results_only:
        write_results(args, out)
        sys.exit(0)
    for folder in ("logs", "status"):
        os.makedirs(os.path.join(out, folder), exist_ok=True)
    lock = open(os.path.join(out, ".grid.lock"), "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise SystemExit(f"error: {out}: another grid.py works on it now; wait for it, or stop it (Ctrl-C)")
    fetch_missing_d4rl_files(args)
    for env, dataset in grid_tasks(args):  # a missing data file stops here, not in every job
        if not os.path.isfile(dataset_file(args, env, dataset)):
            raise SystemExit(f"error: {dataset_file(args, env, dataset)}: no such file; "
                             "check --dataset-path / --data-dir")
    for env in grid_envs(args):
        if not os.path.isfile(expert_file(args, env)):
            raise SystemExit(f"error: {expert_file(args, env)}: no such file; check --expert-dataset-path / --data-dir")
    states = (run_local if args.executor == "local" else run_slurm)(args, world_models, runs)
    if states is None:  # SLURM jobs go on
        sys.exit(0)
    failed = [s for s in world_models + runs if states[s.key] in ("failed", "lost")]
    stopped = [s for s in world_models + runs if states[s.key] == "stopped"]
    for spec in failed:
        status = read_status(out, spec.key)
        message = status.get("message", "the job ended without a word; see its SLURM log in "
                             + os.path.join(out, "submitit"))
        print(f"failed: {label(spec)}: {message} (log {log_path(out, spec.key)})")
    if stopped:
        print(f"stopped: {len(stopped)} jobs ({', '.join(label(s) for s in stopped)}); "
              "rerun the same command to resume")
        sys.exit(1)
    write_results(args, out)
    sys.exit(1 if failed else 0)
