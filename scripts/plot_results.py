"""Learning curves of rankirl runs: normalized score against iteration, mean +- std over seeds.

    python scripts/plot_results.py runs/halfcheetah-medium-replay__rankirl_* --out results.png

Each RUN_DIR is a directory a variant wrote (`{env}-{dataset}__{variant}__{seed}__{time}/progress.csv`). One
panel per env compares the variants (the paper's figure 2); when the runs cover more than one dataset (world
models trained on medium-replay and on medium-expert), a second row of panels compares the datasets (the paper's
figure 1: more coverage, better policies), each dataset's curve the mean over all its runs, every variant and
seed. `--metric eval_return` plots raw returns instead, `--metric episode_length` the evaluation episodes' mean length.
It also prints each run's final value (the mean of its last three evaluations: single evaluations swing), its
stability in the run's second half (`swing`, `dips`: see `stability`), and their mean +- std over seeds per env,
dataset and variant.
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
    """the progress.csv column to plot (episode_length: runs of this project since 2026-12-14)"""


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


def mean_std(curves):
    """Mean and std over seeds, at the iterations every seed evaluated."""
    common = sorted(set.intersection(*(set(it.tolist()) for it, _ in curves)))
    values = np.array([[dict(zip(it.tolist(), v))[i] for i in common] for it, v in curves])
    return np.array(common), values.mean(0), values.std(0)


def draw(ax, groups, title, metric, unit="seed"):
    for label, curves in sorted(groups.items()):
        x, mean, std = mean_std(curves)
        ax.plot(x, mean, label=f"{label} ({len(curves)} {unit}{'s' if len(curves) > 1 else ''})")
        ax.fill_between(x, mean - std, mean + std, alpha=0.2)
    ax.set_title(title)
    ax.set_xlabel("iteration")
    ax.set_ylabel(metric.replace("_", " "))
    ax.legend(fontsize=8)


if __name__ == "__main__":
    args = tyro.cli(Args)
    runs = [read_run(d, args.metric) for d in args.run_dirs]
    envs = sorted({r[0] for r in runs})
    datasets = sorted({r[1] for r in runs})
    rows = 2 if len(datasets) > 1 else 1
    fig, axes = plt.subplots(rows, len(envs), figsize=(6 * len(envs), 4 * rows), squeeze=False)
    for column, env in enumerate(envs):
        by_variant, by_dataset = defaultdict(list), defaultdict(list)
        for run_env, dataset, variant, iterations, values, _ in runs:
            if run_env == env:
                by_variant[f"{variant}, {dataset}" if rows > 1 else variant].append((iterations, values))
                by_dataset[f"{dataset} model"].append((iterations, values))
        draw(axes[0, column], by_variant, f"{env}: variants", args.metric)
        if rows > 1:
            draw(axes[1, column], by_dataset, f"{env}: world-model coverage (all variants)", args.metric, unit="run")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out + ".tmp.png", dpi=120)
    os.replace(args.out + ".tmp.png", args.out)
    print(f"wrote {args.out} from {len(runs)} runs")
    finals, stabilities = defaultdict(list), defaultdict(list)
    for env, dataset, variant, iterations, values, seed in runs:
        finals[env, dataset, variant].append((seed, values[-3:].mean()))
        stabilities[env, dataset, variant].append(stability(iterations, values))
    for (env, dataset, variant), seeds in sorted(finals.items()):
        per_seed = ", ".join(f"{value:.1f} (seed {seed})" for seed, value in seeds)
        over_seeds = np.array([value for _, value in seeds])
        swings, dips = np.array(stabilities[env, dataset, variant]).T
        print(f"{env} {dataset} {variant}: final {args.metric} {per_seed}; "
              f"mean {over_seeds.mean():.1f} +- {over_seeds.std():.1f}; second half: swing {np.mean(swings):.1f}, "
              f"dips {', '.join(str(int(d)) for d in dips)}")
    if len(datasets) > 1:
        for env in envs:
            for dataset in datasets:
                pooled = np.array([value for (e, d, _), seeds in finals.items() if (e, d) == (env, dataset)
                                   for _, value in seeds])
                if len(pooled):
                    print(f"{env} {dataset} model, all variants: final {args.metric} "
                          f"mean {pooled.mean():.1f} +- {pooled.std():.1f} over {len(pooled)} runs")
