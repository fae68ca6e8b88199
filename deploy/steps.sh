# Sourced by deploy/setup.sh and models/setup-weights.sh: each step says what it does and
# how long it took (wall time), and the script its total at the end.
#   step "what"   # starts a step (ends the one before)
#   steps_done    # ends the last step, prints the total
STEPS_T0=${STEPS_T0:-$SECONDS}
STEP_NAME=""
STEP_T0=$SECONDS
STEPS_TAG="${STEPS_TAG:-setup}"

step_end() {
  if [[ -n "$STEP_NAME" ]]; then
    echo "$STEPS_TAG: done in $((SECONDS - STEP_T0)) s: $STEP_NAME"
    STEP_NAME=""
  fi
}

step() {
  step_end
  STEP_NAME="$1"
  STEP_T0=$SECONDS
  echo "$STEPS_TAG: [$(date -u +%H:%M:%S)] $1"
}

steps_done() {
  step_end
  local t=$((SECONDS - STEPS_T0))
  echo "$STEPS_TAG: all done in $((t / 60)) min $((t % 60)) s"
}
