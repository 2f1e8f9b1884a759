#!/usr/bin/env bash
# The GPU path in one run (issue 27 item 4), ending with one table:
#   1. `teamhoi bench learner` on $DEVICE in fp32, and 2. with bf16 autocast;
#   3. a $ITERATIONS-iteration local service run (`teamhoi train --local`) with the learner
#      and the discriminator on $DEVICE;
#   4. the single-process / service equivalence test
#      (tests/integration/test_service_train.py::test_first_iteration_matches_single_process)
#      with both learners on $DEVICE (TEAMHOI_TEST_DEVICE).
#
#   bash scripts/device-check.sh                 # on a CUDA machine (DEVICE=cuda, the default)
#   DEVICE=cpu bash scripts/device-check.sh      # the same steps on CPU
#
# Sizes (defaults: the paper-sized bench, the smoke preset, 20 iterations):
#   BENCH_ARGS  extra `teamhoi bench learner` arguments (e.g. tiny sizes)
#   TRAIN_ARGS  extra `teamhoi train` arguments (e.g. --set overrides)
#   ITERATIONS  iterations of the local run (20)
#   STEPS       which steps, comma list of bench,train,equivalence (all)
#   OUT_DIR     where logs and the run folder go (a new temporary folder)
# Exit status 0 only when every step ran passed. Each step's log is in $OUT_DIR.
set -uo pipefail
cd "$(dirname "$0")/.."

DEVICE=${DEVICE:-cuda}
ITERATIONS=${ITERATIONS:-20}
STEPS=${STEPS:-bench,train,equivalence}
BENCH_ARGS=${BENCH_ARGS:-}
TRAIN_ARGS=${TRAIN_ARGS:-}
OUT_DIR=${OUT_DIR:-$(mktemp -d -t teamhoi-device-check.XXXXXX)}
PY=${PY:-.venv/bin/python}
TEAMHOI=${TEAMHOI:-.venv/bin/teamhoi}
mkdir -p "$OUT_DIR"

ROWS=()
FAILED=0
row() { ROWS+=("$(printf '%-28s %-6s %8s  %s' "$1" "$2" "$3" "$4")"); }
want() { [[ ",$STEPS," == *",$1,"* ]]; }

# Run one step: name, log file, then the command; sets STATUS and SECONDS_TAKEN.
step() {
  local name=$1 log=$2
  shift 2
  echo "== $name: $*" >&2
  local t0=$SECONDS
  if "$@" >"$log" 2>&1; then STATUS=ok; else STATUS=FAIL; FAILED=1; fi
  SECONDS_TAKEN=$((SECONDS - t0))
  tail -n 3 "$log" >&2
}

DEVICE_NAME=$("$PY" - "$DEVICE" <<'EOF'
import sys, torch
dev = sys.argv[1]
if dev.startswith("cuda"):
    if not torch.cuda.is_available():
        print("NO-CUDA"); sys.exit(0)
    print(torch.cuda.get_device_name(torch.device(dev)).replace(" ", "_"))
else:
    print(f"cpu_{torch.get_num_threads()}_threads")
EOF
)
if [[ "$DEVICE_NAME" == "NO-CUDA" ]]; then
  echo "device-check: DEVICE=$DEVICE but torch sees no CUDA device (use DEVICE=cpu for the CPU path)" >&2
  exit 2
fi

bench_figures() {  # "X samples/s, fraction F" from a bench log
  local sps frac
  sps=$(sed -n 's/^learner samples\/s: \([0-9]*\).*/\1/p' "$1" | tail -n 1)
  frac=$(sed -n 's/^fraction of peak: \([0-9.]*\).*/\1/p' "$1" | tail -n 1)
  echo "${sps:-?} samples/s, fraction of peak ${frac:-?}"
}

if want bench; then
  for precision in none bf16; do
    log="$OUT_DIR/bench-$precision.log"
    # shellcheck disable=SC2086
    step "bench learner $precision" "$log" "$TEAMHOI" bench learner --devices "$DEVICE" --autocast "$precision" $BENCH_ARGS
    label=$([[ $precision == none ]] && echo fp32 || echo "bf16 autocast")
    row "bench learner $label" "$STATUS" "${SECONDS_TAKEN}s" "$(bench_figures "$log")"
  done
fi

if want train; then
  log="$OUT_DIR/train-local.log"
  run_dir="$OUT_DIR/train-local"
  # shellcheck disable=SC2086
  step "train --local" "$log" "$TEAMHOI" train --local --device "$DEVICE" --preset smoke \
    --iterations "$ITERATIONS" --output "$run_dir" $TRAIN_ARGS
  done_iters=$(find "$run_dir" -name metrics.jsonl -exec cat {} + 2>/dev/null | grep -c '"iteration"' || true)
  if [[ $STATUS == ok && "$done_iters" -lt "$ITERATIONS" ]]; then STATUS=FAIL; FAILED=1; fi
  row "train --local" "$STATUS" "${SECONDS_TAKEN}s" "$done_iters of $ITERATIONS iterations logged, learners on $DEVICE"
fi

if want equivalence; then
  log="$OUT_DIR/equivalence.log"
  step "equivalence" "$log" env TEAMHOI_TEST_DEVICE="$DEVICE" "$PY" -m pytest -x -q -p no:cacheprovider \
    tests/integration/test_service_train.py -k test_first_iteration_matches_single_process
  row "equivalence test" "$STATUS" "${SECONDS_TAKEN}s" "$(grep -Eo '[0-9]+ (passed|failed|skipped)[^=]*' "$log" | tail -n 1)"
fi

echo
echo "device check: DEVICE=$DEVICE ($DEVICE_NAME), logs in $OUT_DIR"
printf '%-28s %-6s %8s  %s\n' step status time result
for r in "${ROWS[@]}"; do echo "$r"; done
exit $FAILED
