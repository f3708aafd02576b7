#!/usr/bin/env bash
# The learned-policy acceptance runs (issue 3): datasets, training at a 6000-step budget, evaluation.
# Hours of CPU on a 2-core machine (a DT run is ~30 min), minutes on a GPU. `make acceptance-learned`.
#
#   OUT=runs/acceptance  JOBS=2 (parallel trainings, one torch thread each)  DEVICE=auto
#   SEEDS="0 1 2" (DT grid)  WARMUP=1000  STEPS_PER_EPOCH=3000  EPOCHS=2  PPO_TIMESTEPS=2000000
#   EVAL_EPISODES=30
#   ONLY=grid|swingup|ppo|all
set -euo pipefail
BIN=${BIN:-.venv/bin}
OUT=${OUT:-runs/acceptance}
JOBS=${JOBS:-2}
DEVICE=${DEVICE:-auto}
SEEDS=${SEEDS:-0 1 2}
WARMUP=${WARMUP:-1000}
STEPS_PER_EPOCH=${STEPS_PER_EPOCH:-3000}
EPOCHS=${EPOCHS:-2}
PPO_TIMESTEPS=${PPO_TIMESTEPS:-2000000}
EVAL_EPISODES=${EVAL_EPISODES:-30}
ONLY=${ONLY:-all}
export COLUMNS=${COLUMNS:-150}
mkdir -p "$OUT/logs"

have() { "$BIN/ctrlbox" datasets --json 2>/dev/null | grep -q "\"$1\""; }
collect() {  # name, then collect's arguments; classical data are cheap to redo, PPO's are not
  local id=$1; shift
  if have "$id"; then echo "dataset $id exists"; else "$BIN/ctrlbox" collect "$@"; fi
}

STAB=ctrlbox/stabilize/lqr-noisy-v0
SWING=ctrlbox/swingup/energy-lqr-noisy-v0
collect "$STAB" --task stabilize --behavior lqr --episodes 200 --action-noise 0.5 --name lqr-noisy
collect "$SWING" --task swingup --behavior energy+lqr --episodes 200 --action-noise 0.5 \
  --name energy-lqr-noisy
collect ctrlbox/stabilize/lqr-clean-v0 --task stabilize --behavior lqr --episodes 200 --name lqr-clean
# The noisy run's very states, labelled with the expert's command before the noise (DART-style):
# tells the wider state coverage of noisy data from the end of copying apart.
collect ctrlbox/stabilize/lqr-noisy-intended-v0 --task stabilize --behavior lqr --episodes 200 \
  --action-noise 0.5 --action-labels intended --name lqr-noisy-intended

if [[ $ONLY == all || $ONLY == ppo ]]; then
  PPO=(--ppo-option gamma=0.999 --ppo-option gae_lambda=0.98 --ppo-option batch_size=256
       --ppo-option reward_scale=250 --ppo-envs 8)
  collect ctrlbox/swingup/ppo-replay-v0 --task swingup --behavior ppo --quality replay \
    --ppo-timesteps "$PPO_TIMESTEPS" "${PPO[@]}" --name ppo-replay
  collect ctrlbox/swingup/ppo-expert-v0 --task swingup --behavior ppo --quality expert \
    --ppo-policy ctrlbox/swingup/ppo-replay-v0 --episodes 200 --name ppo-expert
fi

# One line a training run: NAME then `ctrlbox train` arguments.
jobs_file="$OUT/jobs.txt"
: > "$jobs_file"
add() { echo "$*" >> "$jobs_file"; }
if [[ $ONLY == all || $ONLY == grid || $ONLY == swingup ]]; then
  add bc-stab --model bc --dataset $STAB --seed 0
  add dlstm-stab --model dlstm --dataset $STAB --seed 0
  add dlstm-stab-clean --model dlstm --dataset ctrlbox/stabilize/lqr-clean-v0 --seed 0
  add dlstm-stab-intended --model dlstm --dataset ctrlbox/stabilize/lqr-noisy-intended-v0 --seed 0
  add dlstm-swing --model dlstm --dataset $SWING --seed 0
fi
if [[ $ONLY == all || $ONLY == grid ]]; then
  for seed in $SEEDS; do
    add "dt-stab-default-s$seed" --model dt --dataset $STAB --seed "$seed"
    add "dt-stab-0.02-s$seed" --model dt --dataset $STAB --seed "$seed" \
      --model-option timestep_init=0.02
    add "dt-stab-none-s$seed" --model dt --dataset $STAB --seed "$seed" \
      --model-option timestep_init=none
  done
  add dt-stab-clean-default-s0 --model dt --dataset ctrlbox/stabilize/lqr-clean-v0 --seed 0
fi

train_one() {
  local name=$1; shift
  if [[ -f "$OUT/$name/learning_curve.json" ]] && \
     python3 -c "import json,sys; c=json.load(open(sys.argv[1])); sys.exit(len(c) < int(sys.argv[2]))" \
       "$OUT/$name/learning_curve.json" "$EPOCHS"; then
    echo "$name done already"; return
  fi
  local resume=()
  [[ -d "$OUT/$name" ]] && resume=(--resume)
  "$BIN/ctrlbox" train "$@" --out "$OUT/$name" --epochs "$EPOCHS" \
    --steps-per-epoch "$STEPS_PER_EPOCH" --warmup-steps "$WARMUP" --device "$DEVICE" \
    --eval-episodes "$EVAL_EPISODES" "${resume[@]}" > "$OUT/logs/$name.log" 2>&1 && echo "$name: $(tail -n 1 "$OUT/logs/$name.log")"
}
export -f train_one
export BIN OUT EPOCHS STEPS_PER_EPOCH WARMUP DEVICE EVAL_EPISODES
xargs -P "$JOBS" -L 1 bash -c 'train_one "$@"' _ < "$jobs_file"

if [[ -d "$OUT/dlstm-swing" ]]; then
  for handover in none lqr; do
    args=()
    [[ $handover == lqr ]] && args=(--handover lqr)
    "$BIN/ctrlbox" eval --controller dlstm --checkpoint "$OUT/dlstm-swing" --task swingup \
      --episodes "$EVAL_EPISODES" "${args[@]}" --json > "$OUT/logs/dlstm-swing-eval-$handover.json"
  done
fi
# The copycat diagnostic: the same checkpoints shown zeros instead of their past actions.
for name in dlstm-stab dlstm-stab-clean dlstm-stab-intended dt-stab-default-s0 dt-stab-clean-default-s0; do
  if [[ -d "$OUT/$name" ]]; then
    kind=${name%%-*}
    "$BIN/ctrlbox" eval --controller "$kind" --checkpoint "$OUT/$name" --task stabilize \
      --episodes "$EVAL_EPISODES" -o zero_action_inputs=true --json \
      > "$OUT/logs/$name-eval-zeroed.json"
  fi
done
python3 - "$OUT" <<'PY'
import glob, json, os, statistics, sys
out = sys.argv[1]
rows = {}
for f in sorted(glob.glob(f"{out}/*/learning_curve.json")):
    name = os.path.basename(os.path.dirname(f))
    curve = json.load(open(f))
    rows[name] = curve[-1]["return_mean"]
    steps = " ".join(f"{r['step']}: {r['return_mean']:.3f} ± {r['return_std']:.3f}" for r in curve)
    print(f"{name:26s} {steps}")
groups = {}
for name, ret in rows.items():
    if name.startswith("dt-stab-") and "-s" in name:
        groups.setdefault(name.rsplit("-s", 1)[0], []).append(ret)
for group, rets in groups.items():
    spread = statistics.pstdev(rets) if len(rets) > 1 else float("nan")
    print(f"{group:26s} over {len(rets)} seeds: mean {statistics.mean(rets):.3f}, "
          f"spread (std) {spread:.3f}, min {min(rets):.3f}, max {max(rets):.3f}")
for f in sorted(glob.glob(f"{out}/logs/*-eval-*.json")):
    s = json.loads(open(f).read().strip().splitlines()[-1])
    print(f"{os.path.basename(f)[:-5]:26s} {s['return_mean']:.3f} ± {s['return_std']:.3f}")
PY
