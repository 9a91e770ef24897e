#!/usr/bin/env bash
# The CPU learning check: train the world model on the shipped data (data/, see data/README.md), run the three
# variants with the same seed, and write OUTDIR/summary.json with scores against the collected random and expert
# policies. COLLECT=1 first collects new D4RL-format data by online SAC into OUTDIR/data and uses that instead.
#
#   bash scripts/learning_check.sh OUTDIR
#
# Sized for 2 CPU cores (see the README for the measured time); the knobs below are environment variables, e.g.
# ITERATIONS=20 bash scripts/learning_check.sh /tmp/check. The three variants run at once, one thread each. Rerunning
# it skips finished stages (collection and world model when their files exist, a variant whose log ends in its final
# score) and resumes a variant that was stopped (SIGINT / SIGTERM) from its checkpoint, to the new ITERATIONS. The
# wall seconds of collection and world model add up in OUTDIR/times/ and each variant's in its progress.csv (kept
# across resumes), so `minutes` counts the work of earlier invocations too.
set -euo pipefail
OUT=$(realpath -m "${1:?usage: scripts/learning_check.sh OUTDIR}")
DATA_DIR=$(realpath -m "${DATA_DIR:-$(dirname "$0")/../data}")
COLLECT=${COLLECT:-0}
ENV=${ENV:-halfcheetah}
ENV_ID=${ENV_ID:-HalfCheetah-v4}
SEED=${SEED:-1}
SAC_STEPS=${SAC_STEPS:-60000}
ITERATIONS=${ITERATIONS:-80}
VARIANT_FLAGS=${VARIANT_FLAGS:---rollout-batch-size 10000 --rollout-length 5 --penalty max-std --penalty-coef 1.0 --expert-start-ratio 0.2}
COLLECT_FLAGS=${COLLECT_FLAGS:---random-size 20000 --medium-size 50000 --expert-size 20000}
WORLD_MODEL_FLAGS=${WORLD_MODEL_FLAGS:-}
PYTHON=${PYTHON:-python}
cd "$(dirname "$0")/.."
mkdir -p "$OUT/times"
export OMP_NUM_THREADS=1  # two jobs on two cores: one thread each (see README)

timed() {  # timed NAME COMMAND...: run it and record its wall seconds in $OUT/times/NAME
  local name=$1 start
  shift
  start=$(date +%s)
  "$@" || return  # a failure returns its status to the caller, whose set -e then stops the script
  echo $(( $(cat "$OUT/times/$name" 2>/dev/null || echo 0) + $(date +%s) - start )) > "$OUT/times/$name"
}

if [ "$COLLECT" = 1 ]; then
  DATA_DIR=$OUT/data
  echo "== collecting $ENV_ID data ($SAC_STEPS online SAC steps)"
  [ -f "$DATA_DIR/${ENV}_expert-v2.hdf5" ] || timed collect $PYTHON scripts/make_dataset.py --env-id "$ENV_ID" \
    --total-steps "$SAC_STEPS" --seed "$SEED" --data-dir "$DATA_DIR" $COLLECT_FLAGS > "$OUT/collect.log"
  [ ! -f "$OUT/collect.log" ] || tail -n 5 "$OUT/collect.log"  # no log: the data was made outside this script
fi
for name in medium_replay expert; do
  [ -f "$DATA_DIR/${ENV}_$name-v2.hdf5" ] \
    || { echo "error: $DATA_DIR/${ENV}_$name-v2.hdf5: no such file; set DATA_DIR, or COLLECT=1 to collect it" >&2; exit 1; }
done

echo "== world model on $ENV medium-replay"
[ -f "$OUT/runs/world_models/$ENV-medium-replay.pt" ] || timed world_model $PYTHON world_model.py --env "$ENV" --dataset medium-replay \
  --data-dir "$DATA_DIR" --seed "$SEED" --no-cuda --output-dir "$OUT/runs" $WORLD_MODEL_FLAGS > "$OUT/world_model.log"
[ ! -f "$OUT/world_model.log" ] || tail -n 1 "$OUT/world_model.log"

run_variant() {  # a variant whose log already ends in its final score is not run again; a stopped one resumes
  tail -n 1 "$OUT/$1.log" 2>/dev/null | grep -q "^final normalized score" && return
  local run_dir resume=()
  run_dir=$(ls -d "$OUT/runs/$ENV-medium-replay__rankirl_$1__"* 2>/dev/null | tail -n 1 || true)
  [ -n "$run_dir" ] && [ -f "$run_dir/checkpoint.pt" ] && resume=(--resume "$run_dir")
  # exec: the background job's PID is then python's own, so that a kill below reaches the variant, not a subshell
  exec $PYTHON "rankirl_$1.py" --env "$ENV" --dataset medium-replay --data-dir "$DATA_DIR" --output-dir "$OUT/runs" --seed "$SEED" \
    --iterations "$ITERATIONS" --no-cuda $VARIANT_FLAGS "${resume[@]}" >> "$OUT/$1.log" 2>&1
}
echo "== variants: $ITERATIONS iterations each, all three at once"
pids=()
for v in rank ml ml_rank; do run_variant $v & pids+=($!); done
for _ in "${pids[@]}"; do  # as each variant ends; the first to fail stops the others (they checkpoint on SIGTERM)
  wait -n && continue
  kill "${pids[@]}" 2>/dev/null || true  # the others may all have exited: under set -e a failed kill would end the script here
  wait
  echo "error: a variant failed; see $OUT/*.log" >&2
  exit 1
done
for v in rank ml ml_rank; do  # a variant stopped by a signal exits 0 but has not finished: no summary from it
  tail -n 1 "$OUT/$v.log" | grep "^final normalized score" \
    || { echo "error: rankirl_$v.py stopped before its last iteration; rerun this script to resume it" >&2; exit 1; }
done

$PYTHON - "$OUT" "$ENV" "$DATA_DIR" <<'EOF'
import csv, glob, json, os, sys
import h5py
import numpy as np
sys.path.insert(0, "scripts")
from plot_results import final_value, stability
out, env, data_dir = sys.argv[1:4]
times = {}
for stage in ("collect", "world_model"):
    path = os.path.join(out, "times", stage)
    times[stage] = int(open(path).read()) / 60 if os.path.exists(path) else None  # None: made outside this script
runs = {}
for variant in ("ml", "rank", "ml_rank"):
    run_dir = sorted(glob.glob(os.path.join(out, "runs", f"{env}-medium-replay__rankirl_{variant}__*")))[-1]  # the newest
    with open(os.path.join(run_dir, "progress.csv")) as f:
        runs[variant] = (run_dir, list(csv.DictReader(f)))
# the variants run at once: that stage lasts as long as the slowest, by each run's own clock (kept across resumes)
stage_minutes = dict(collect=times["collect"], world_model=times["world_model"],
                     variants=max(float(rows[-1]["wall_time_s"]) / 60 for _, rows in runs.values()))
minutes = sum(stage_minutes.values()) if None not in stage_minutes.values() else None
with h5py.File(os.path.join(data_dir, f"{env}_medium_replay-v2.hdf5"), "r") as f:
    random_return, expert_return = float(f.attrs["random_return"]), float(f.attrs["expert_return"])
    medium_replay_return = float(f.attrs["data_return"])
summary = dict(env=env, minutes=minutes, stage_minutes=stage_minutes, random_return=random_return, expert_return=expert_return,
               medium_replay_return=medium_replay_return, variants={})
for variant, (run_dir, rows) in runs.items():
    returns = [float(r["eval_return"]) for r in rows]
    final = final_value(returns)  # single evaluations swing: the mean of the last three
    # and the mean of the evaluations after the run's midpoint, which one swing at the end moves less
    second_half = float(np.mean([ret for r, ret in zip(rows, returns) if int(r["iteration"]) > int(rows[-1]["iteration"]) / 2]))
    score = lambda ret: 100 * (ret - random_return) / (expert_return - random_return)  # noqa: E731
    swing, dips = stability([int(r["iteration"]) for r in rows], [score(ret) for ret in returns])
    summary["variants"][variant] = dict(final_return=final, final_score=score(final), second_half_return=second_half,
                                        second_half_score=score(second_half), swing=swing if np.isfinite(swing) else None,
                                        dips=dips, run_dir=run_dir)  # no swing from a single late evaluation
with open(os.path.join(out, "summary.json.tmp"), "w") as f:
    json.dump(summary, f, indent=2)
os.replace(os.path.join(out, "summary.json.tmp"), os.path.join(out, "summary.json"))
print(json.dumps(summary, indent=2))
EOF
# the runs the summary used, not every run directory there (a crashed first attempt may have left one)
mapfile -t run_dirs < <($PYTHON -c 'import json, sys; [print(v["run_dir"]) for v in json.load(open(sys.argv[1]))["variants"].values()]' "$OUT/summary.json")
$PYTHON scripts/plot_results.py "${run_dirs[@]}" --out "$OUT/learning_curves.png" --metric eval_return
