#!/usr/bin/env bash
# The paper's experiment at the scale this machine allows, resumable (docs/evaluation.md).
#
#   bash benchmarks/paper_experiment.sh            # every stage; re-run it to continue
#   EPISODES=100 SEEDS="0 1 2" bash benchmarks/paper_experiment.sh
#   REPORT_OUT=docs/results/paper NOTES=docs/results/paper/notes.md STAGE=report bash benchmarks/paper_experiment.sh
#   STAGE=eval bash benchmarks/paper_experiment.sh # only the evaluations (training done)
#
# 1. Causal training for every scenario x training seed into $OUT/<scenario>/seed_<seed>
#    (`python -m crrl_mj.train`, $EPISODES episodes of 500 steps; the paper's scale is 2,000).
#    The default, 100 episodes (the main job's scale), is what fits about 2.5 h of this 2-core
#    machine for the whole script: per run ~3 min collect + fit and ~10 min training at 85 env
#    steps/s, 9 runs; then ~70 min for the 720 evaluation episodes and ~12 min for the 120 of the
#    literal-rules row.
#    A run folder that exists is continued in place (`resume=`: finished stages are skipped,
#    training continues from checkpoints/last.pt), so the script picks up where a previous
#    invocation stopped; copy a run folder's checkpoints/ and causal_model.npz to another machine
#    to continue there.
# 2. The four-condition ablation of every seed's models on the three scenarios, 20 episodes
#    each, recovery timeout 30 (the paper's), pooled + per seed + paired tests with Holm
#    (`python -m crrl_mj.eval seeds=[...]`): $EVAL_OUT/ablation.
# 3. The sensitivity row: D vs B on the T-junction under the paper's literal recovery rules
#    (`recovery_rules=paper_literal`): $EVAL_OUT/literal_tjunction.
# 4. The report (`python -m crrl_mj.eval.paper_report`): $REPORT_OUT/README.md with the paper's
#    tables beside ours, the seed statistics and curves, the training runs' recovery diagnostics,
#    each risk model's calibration on its training logs, the sensitivity row and the excluded
#    episodes; $NOTES (optional) is the hand-written reading inserted into it.
# Wall times go to $EVAL_OUT/timing.txt (a continued run as resume_train_<scenario>_seed_<k>;
# the report sums each stage's invocations). Nothing is overwritten: eval folders that exist get
# a fresh _1, _2, ... sibling (the eval CLI's rule).
set -euo pipefail
cd "$(dirname "$0")/.."

EPISODES="${EPISODES:-100}"
PRESET="${PRESET:-default}"          # smoke: a seconds-long check of this script
EVAL_EPISODES="${EVAL_EPISODES:-20}"
EVAL_STEPS="${EVAL_STEPS:-500}"
SEEDS="${SEEDS:-0 1 2}"
SCENARIOS="${SCENARIOS:-straight roundabout tjunction}"
OUT="${OUT:-runs/paper_experiment}"
EVAL_OUT="${EVAL_OUT:-runs/paper_experiment_eval}"
REPORT_OUT="${REPORT_OUT:-$EVAL_OUT/report}"
NOTES="${NOTES:-}"
STAGE="${STAGE:-all}"   # all | train | eval | report
case "$STAGE" in all|train|eval|report) ;; *) echo "error: STAGE=$STAGE: expected all, train, eval or report" >&2; exit 1;; esac
case "$EPISODES" in ''|*[!0-9]*) echo "error: EPISODES=$EPISODES: expected a positive integer" >&2; exit 1;; esac

mkdir -p "$EVAL_OUT"
log_time() { echo "$(date -u +%FT%TZ) $1 $2 s" >> "$EVAL_OUT/timing.txt"; }

if [[ "$STAGE" == all || "$STAGE" == train ]]; then
  for scenario in $SCENARIOS; do
    for seed in $SEEDS; do
      run="$OUT/$scenario/seed_$seed"
      start=$(date +%s)
      if [[ -f "$run/config.json" ]]; then
        echo "== continuing $run"
        python -m crrl_mj.train resume="$run"
        stage="resume_train_${scenario}_seed_${seed}"  # a finished run: a ~30 s check
      else
        echo "== training $run"
        python -m crrl_mj.train task="$scenario" seed="$seed" preset="$PRESET" episodes="$EPISODES" out="$OUT"
        stage="train_${scenario}_seed_${seed}"
      fi
      log_time "$stage" $(( $(date +%s) - start ))
    done
  done
fi

if [[ "$STAGE" == all || "$STAGE" == eval ]]; then
  seed_list="[$(echo $SEEDS | tr ' ' ',')]"
  scenario_list="[$(echo $SCENARIOS | tr ' ' ',')]"
  common=(episodes="$EVAL_EPISODES" max_steps="$EVAL_STEPS" recovery_timeout=30)
  models=("causal_trained=\"$OUT/{scenario}/seed_{seed}/checkpoints/last.pt\""
          "risk_model=\"$OUT/{scenario}/seed_{seed}/causal_model.npz\"")
  start=$(date +%s)
  python -m crrl_mj.eval seeds="$seed_list" scenarios="$scenario_list" "${common[@]}" "${models[@]}" \
      out="$EVAL_OUT/ablation"
  log_time ablation $(( $(date +%s) - start ))
  if [[ " $SCENARIOS " == *" tjunction "* ]]; then
    start=$(date +%s)
    python -m crrl_mj.eval seeds="$seed_list" conditions=[B,D] scenarios=[tjunction] \
        recovery_rules=paper_literal "${common[@]}" "${models[@]}" out="$EVAL_OUT/literal_tjunction"
    log_time literal_tjunction $(( $(date +%s) - start ))
  fi
fi

if [[ "$STAGE" == all || "$STAGE" == report ]]; then
  report_args=(experiment="$OUT" evaluation="$EVAL_OUT" out="$REPORT_OUT" force=true)
  [[ -n "$NOTES" ]] && report_args+=(notes="$NOTES")
  python -m crrl_mj.eval.paper_report "${report_args[@]}"
fi
