"""Learning curves of rankirl runs: normalized score against iteration, mean +- std over seeds.

    python scripts/plot_results.py runs/halfcheetah-medium-replay__rankirl_* --out results.png

Each RUN_DIR is a directory a variant wrote (`{env}-{dataset}__{variant}__{seed}__{time}/progress.csv`). A row
per env: one panel per (env, dataset) compares the variants (the paper's figure 2); where an env's runs cover more
than one dataset (world models trained on medium-replay and on medium-expert), a last panel compares the datasets
(the paper's figure 1: more coverage, better policies), each dataset's curve the mean over all its runs, every
variant and seed. `--metric eval_return` plots raw returns instead, `--metric episode_length` the evaluation
episodes' mean length.
It also prints each run's final value (the mean of its last three evaluations: single evaluations swing) and,
per env, dataset and variant, their mean +- std over seeds and their interquartile mean (IQM) with its 95%
stratified bootstrap confidence interval (rliable; Agarwal et al., NeurIPS 2021), the statistics that
scripts/grid.py writes to results.md, the runs' stability in their second half (`swing`, `dips`: see
`stability`), and how fast and how high the seeds' mean curve goes (`curve_summary`).
"""

import csv
import os
from collections import defaultdict
from dataclasses import dataclass
from typing import List, Literal

import matplotlib

matplotlib.use("Agg")  # files only, no screen
import matplotlib.pyplot as plt
import numpy as np
import tyro


@dataclass
class Args:
    run_dirs: tyro.conf.Positional[List[str]]
    """run directories holding progress.csv"""
    out: str = "results.png"
    """the PNG to write"""
    metric: Literal["normalized_score", "eval_return", "episode_length"] = "normalized_score"
    """the progress.csv column to plot (episode_length: runs whose progress.csv has the column)"""
    bootstrap_reps: int = 2000
    """bootstrap resamples of the IQM's confidence interval"""
    bootstrap_seed: int = 0
    """seed of the bootstrap (fixed: the same runs give the same interval)"""


BOOTSTRAP_REPS, BOOTSTRAP_SEED, CONFIDENCE = 2000, 0, 0.95  # the defaults, shared with scripts/grid.py


def read_run(run_dir: str, metric: str):
    """(env, dataset, variant, iterations, values, seed) of one run directory."""
    name = os.path.basename(os.path.normpath(run_dir))
    parts = name.split("__")
    path = os.path.join(run_dir, "progress.csv")
    if len(parts) != 4 or "-" not in parts[0] or not os.path.isfile(path):
        raise SystemExit(f"error: {run_dir}: not a rankirl run directory "
                         f"({{env}}-{{dataset}}__{{variant}}__{{seed}}__{{time}} with progress.csv)")
    env, dataset = parts[0].split("-", 1)
    with open(path) as f:
        rows = list(csv.DictReader(f))
    if not rows or metric not in rows[0]:
        raise SystemExit(f"error: {path}: no {metric} column, or no rows; pick another --metric")
    iterations, values = np.array([int(r["iteration"]) for r in rows]), np.array([float(r[metric]) for r in rows])
    return env, dataset, parts[1], iterations, values, parts[2]


DIP_POINTS = 30  # an evaluation this far below its half's median counts as a dip


def stability(iterations, values) -> tuple:
    """(swing, dips) over the evaluations after the run's midpoint: swing is the mean absolute change between
    consecutive evaluations there, dips the number of evaluations more than DIP_POINTS below their median."""
    late = np.asarray(values, dtype=float)[np.asarray(iterations) > np.max(iterations) / 2]
    swing = float(np.abs(np.diff(late)).mean()) if len(late) > 1 else float("nan")
    dips = int((late < np.median(late) - DIP_POINTS).sum()) if len(late) else 0
    return swing, dips


def final_value(values: np.ndarray) -> float:
    """A run's final value: the mean of its last three evaluations (single evaluations swing)."""
    return float(np.mean(values[-3:]))


def iqm_interval(scores: np.ndarray, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED,
                 confidence: float = CONFIDENCE):
    """(IQM, lower, upper) of final scores [runs, tasks]: the 25% trimmed mean over all of them, and its percentile
    confidence interval by rliable's stratified bootstrap (runs resampled within each task)."""
    from rliable import library, metrics  # arch, scipy, pandas: seconds to import, needed only here

    scores = np.asarray(scores, dtype=np.float64).reshape(len(scores), -1)
    # rliable's StratifiedBootstrap draws its resamples from numpy's global RNG (not from random_state): seed that,
    # and put it back afterwards
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        iqm = lambda x: np.array([metrics.aggregate_iqm(x)])  # noqa: E731
        point, interval = library.get_interval_estimates({"runs": scores}, iqm, reps=reps,
                                                         confidence_interval_size=confidence)
    finally:
        np.random.set_state(state)
    return float(point["runs"][0]), float(interval["runs"][0, 0]), float(interval["runs"][1, 0])


def mean_std(curves):
    """Mean and std over seeds, at the iterations every seed evaluated."""
    common = sorted(set.intersection(*(set(it.tolist()) for it, _ in curves)))
    values = np.array([[dict(zip(it.tolist(), v))[i] for i in common] for it, v in curves])
    return np.array(common), values.mean(0), values.std(0)


REACHED = 80  # a mean curve at this score has learned the task: 80% of the way from random to expert


def curve_summary(curves) -> tuple:
    """How fast and how high the seeds' mean curve goes (the report's figure 2 compares both): (the first iteration
    it reaches REACHED, None if never; its peak; the peak's iteration)."""
    x, mean, _ = mean_std(curves)
    reached = x[mean >= REACHED]
    return (int(reached[0]) if len(reached) else None), float(mean.max()), int(x[mean.argmax()])


DATASET_ORDER = ("random", "medium", "medium-replay", "medium-expert", "expert")  # D4RL's, the panels' columns


def draw(ax, groups, title, metric, colors, unit="seed"):
    for label in (label for label in colors if label in groups):  # the legend in the colors' order
        curves = groups[label]
        x, mean, std = mean_std(curves)
        ax.plot(x, mean, color=colors[label], label=f"{label} ({len(curves)} {unit}{'s' if len(curves) > 1 else ''})")
        ax.fill_between(x, mean - std, mean + std, color=colors[label], alpha=0.2)
    ax.set_title(title)
    ax.set_xlabel("iteration")
    ax.set_ylabel(metric.replace("_", " "))
    ax.legend(fontsize=8)


def plot_curves(runs, out: str, metric: str) -> list:
    """The figure, a row per env: a panel per (env, dataset) comparing the variants (the paper's figure 2) and, where
    an env has runs on several datasets, a last panel comparing their world models, each dataset's curve pooled over
    every variant and seed (figure 1). -> the panels' titles, row by row"""
    by_task, by_env = defaultdict(lambda: defaultdict(list)), defaultdict(lambda: defaultdict(list))
    for env, dataset, variant, iterations, values, _ in runs:
        by_task[env, dataset][variant].append((iterations, values))
        by_env[env][f"{dataset} model"].append((iterations, values))
    envs = sorted(by_env)
    datasets = sorted({d for _, d in by_task}, key=lambda d: (DATASET_ORDER.index(d) if d in DATASET_ORDER
                                                              else len(DATASET_ORDER), d))
    coverage = [env for env in envs if len(by_env[env]) > 1]
    columns = len(datasets) + bool(coverage)
    fig, axes = plt.subplots(len(envs), columns, figsize=(5.5 * columns, 3.8 * len(envs)), squeeze=False)
    # one color per variant and per dataset, the same in every panel
    colors = {v: f"C{i}" for i, v in enumerate(sorted({r[2] for r in runs}))}
    colors |= {f"{d} model": f"C{len(colors) + i}" for i, d in enumerate(datasets)}
    titles = []
    for row, env in enumerate(envs):
        for column, dataset in enumerate(datasets):
            if (env, dataset) in by_task:
                titles.append(f"{env} {dataset}: variants")
                draw(axes[row, column], by_task[env, dataset], titles[-1], metric, colors)
            else:
                axes[row, column].axis("off")
        if env in coverage:
            titles.append(f"{env}: world-model coverage (every variant)")
            draw(axes[row, -1], by_env[env], titles[-1], metric, colors, unit="run")
        elif coverage:
            axes[row, -1].axis("off")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out + ".tmp.png", dpi=120)
    plt.close(fig)
    os.replace(out + ".tmp.png", out)
    return titles


if __name__ == "__main__":
    args = tyro.cli(Args)
    runs = [read_run(d, args.metric) for d in args.run_dirs]
    datasets = sorted({r[1] for r in runs})
    plot_curves(runs, args.out, args.metric)
    print(f"wrote {args.out} from {len(runs)} runs")
    finals, stabilities, curves = defaultdict(list), defaultdict(list), defaultdict(list)
    for env, dataset, variant, iterations, values, seed in runs:
        finals[env, dataset, variant].append((seed, final_value(values)))
        stabilities[env, dataset, variant].append(stability(iterations, values))
        curves[env, dataset, variant].append((iterations, values))
    for (env, dataset, variant), seeds in sorted(finals.items()):
        per_seed = ", ".join(f"{value:.1f} (seed {seed})" for seed, value in seeds)
        over_seeds = np.array([value for _, value in seeds])
        iqm, lower, upper = iqm_interval(over_seeds, args.bootstrap_reps, args.bootstrap_seed)
        swings, dips = np.array(stabilities[env, dataset, variant]).T
        reached, peak, peak_iteration = curve_summary(curves[env, dataset, variant])
        print(f"{env} {dataset} {variant}: final {args.metric} {per_seed}; "
              f"mean {over_seeds.mean():.1f} +- {over_seeds.std():.1f}; IQM {iqm:.1f} [{lower:.1f}, {upper:.1f}] "
              f"({CONFIDENCE:.0%} stratified bootstrap CI); second half: swing {np.mean(swings):.1f}, "
              f"dips {', '.join(str(int(d)) for d in dips)}; mean curve: reaches {REACHED} at iteration "
              f"{reached or '-'}, peak {peak:.1f} at {peak_iteration}")
    if len(datasets) > 1:
        for env in sorted({r[0] for r in runs}):
            for dataset in datasets:
                pooled = np.array([value for (e, d, _), seeds in finals.items() if (e, d) == (env, dataset)
                                   for _, value in seeds])
                if len(pooled):
                    print(f"{env} {dataset} model, all variants: final {args.metric} "
                          f"mean {pooled.mean():.1f} +- {pooled.std():.1f} over {len(pooled)} runs")
