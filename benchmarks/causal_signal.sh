#!/usr/bin/env bash
# Regenerates docs/results/causal_signal.md's figures on the current dynamics:
# observational logs -> interventional collection (seed 10) -> fit with and without it ->
# interventional check on fresh states (seed 11) -> validate (held-out baselines, criteria).
#   bash benchmarks/causal_signal.sh OUT_DIR [EPISODES=8] [STATES=20] [CHECK_STATES=6]
# Every command runs at nice 10; each step is skipped when its output exists (rerun-safe).
set -euo pipefail
OUT=${1:?usage: causal_signal.sh OUT_DIR [episodes] [states] [check_states]}
EPISODES=${2:-8}; STATES=${3:-20}; CHECK_STATES=${4:-6}
TASKS=straight,roundabout,tjunction
mkdir -p "$OUT"
run() { echo "+ $*" >&2; /usr/bin/time -f "  (%e s wall, %U s user)" nice -n 10 "$@"; }
# logs: scripted drivers with perturbation bursts; respawning drives (full 500 steps) and
# drives that end at their first failure (most of the logged collisions)
for t in ${TASKS//,/ }; do
  [ -e "$OUT/logs_$t/rollout.mcap" ] || run python -m crrl_mj.envs.rollout task=$t episodes=$EPISODES steps=500 \
    seed=200 camera=false perturb=0.03 respawn=true out="$OUT/logs_$t" > "$OUT/logs_$t.txt" 2>&1
  [ -e "$OUT/logsf_$t/rollout.mcap" ] || run python -m crrl_mj.envs.rollout task=$t episodes=$((EPISODES * 5)) \
    steps=500 seed=300 camera=false perturb=0.03 respawn=false out="$OUT/logsf_$t" > "$OUT/logsf_$t.txt" 2>&1
done
LOGS=$(ls "$OUT"/logs_*/rollout.mcap "$OUT"/logsf_*/rollout.mcap)
[ -e "$OUT/collect_s10.csv" ] || run python -m crrl_mj.envs.intervention mode=collect tasks=$TASKS states=$STATES \
  draws=8 rollouts=5 seed=10 out="$OUT/collect_s10.csv" > "$OUT/collect_s10.txt" 2>&1
[ -e "$OUT/m_obs.npz" ] || run python -m crrl_mj.causal fit $LOGS out="$OUT/m_obs.npz" refine=false | tee "$OUT/fit_obs.txt"
[ -e "$OUT/m_full.npz" ] || run python -m crrl_mj.causal fit $LOGS out="$OUT/m_full.npz" refine=false \
  interventions="$OUT/collect_s10.csv" | tee "$OUT/fit_full.txt"
[ -e "$OUT/check_s11_obs.csv" ] || run python -m crrl_mj.envs.intervention model="$OUT/m_obs.npz" tasks=$TASKS \
  states=$CHECK_STATES rollouts=20 seed=11 out="$OUT/check_s11_obs.csv" > "$OUT/check_s11_obs.txt" 2>&1
[ -e "$OUT/check_s11_full.csv" ] || run python -m crrl_mj.envs.intervention model="$OUT/m_full.npz" \
  rescore="$OUT/check_s11_obs.csv" out="$OUT/check_s11_full.csv" > "$OUT/check_s11_full.txt" 2>&1
for m in obs full; do
  fi=""; [ $m = full ] && fi="fit_interventions=$OUT/collect_s10.csv"
  [ -e "$OUT/validate_$m.txt" ] || { run python -m crrl_mj.causal validate $LOGS folds=5 $fi \
    interventions="$OUT/check_s11_$m.csv" > "$OUT/validate_$m.txt" 2>&1 || echo "  validate exit $?" >> "$OUT/validate_$m.txt"; }
done
# more interventional data (seed 12, twice the states): m_full2 on seeds 10 + 12
[ -e "$OUT/collect_s12.csv" ] || run python -m crrl_mj.envs.intervention mode=collect tasks=$TASKS \
  states=$((STATES * 2)) draws=8 rollouts=5 seed=12 out="$OUT/collect_s12.csv" > "$OUT/collect_s12.txt" 2>&1
[ -e "$OUT/m_full2.npz" ] || run python -m crrl_mj.causal fit $LOGS out="$OUT/m_full2.npz" refine=false \
  interventions="$OUT/collect_s10.csv,$OUT/collect_s12.csv" | tee "$OUT/fit_full2.txt"
[ -e "$OUT/check_s11_full2.csv" ] || run python -m crrl_mj.envs.intervention model="$OUT/m_full2.npz" \
  rescore="$OUT/check_s11_obs.csv" out="$OUT/check_s11_full2.csv" > "$OUT/check_s11_full2.txt" 2>&1
[ -e "$OUT/validate_full2.txt" ] || { run python -m crrl_mj.causal validate $LOGS folds=5 \
  fit_interventions="$OUT/collect_s10.csv,$OUT/collect_s12.csv" interventions="$OUT/check_s11_full2.csv" \
  > "$OUT/validate_full2.txt" 2>&1 || echo "  validate exit $?" >> "$OUT/validate_full2.txt"; }
tail -n 3 "$OUT"/validate_*.txt
