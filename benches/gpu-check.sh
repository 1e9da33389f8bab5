#!/usr/bin/env bash
# The GPU check, in one go: builds the release binaries, prints `logan-gpu info`, runs
# every bench module, trains the paper preset on the bundled data/G-R for a fixed number
# of steps, and prints one summary table (adapter, each bench's headline number, shapes
# per second of the paper's step, device memory, projected time of the paper's 400 + 600
# epochs on 10,000 shapes).
#
#   bash benches/gpu-check.sh              on a GPU (a discrete one first, as logan-gpu
#                                          picks; LOGAN_ADAPTER=name for another): 8 minutes at most
#   bash benches/gpu-check.sh --lavapipe   reduced sizes on Mesa's CPU driver (installed
#                                          first where no Vulkan driver is, as .ci/ does)
#   options: --out DIR (keep the logs and results there; default a new temporary folder)
#
# Needs only this repository and the Rust toolchain. Each bench module and the training
# run get a share of the time budget (GPU_CHECK_BUDGET_S, default 480 s with the
# build): one that runs out is stopped and shows as "no result" in the table.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

lavapipe=0
out=""
while [ $# -gt 0 ]; do
    case "$1" in
        --lavapipe | --quick) lavapipe=1 ;;
        --out)
            out=${2:?--out needs a folder}
            shift
            ;;
        -h | --help)
            sed -n '2,16p' "$0"
            exit 0
            ;;
        *)
            echo "gpu-check: unknown argument '$1' (see --help)" >&2
            exit 2
            ;;
    esac
    shift
done

if [ "$lavapipe" = 1 ]; then
    # The CPU driver even where a GPU is present; the paper's network at batch 4, 4 steps.
    bash .ci/ensure-vulkan.sh
    export LOGAN_ADAPTER=${LOGAN_ADAPTER:-llvmpipe}
    budget=${GPU_CHECK_BUDGET_S:-1200}
    bench_flags=(--quick)
    limit=4 batch=4
else
    budget=${GPU_CHECK_BUDGET_S:-480}
    bench_flags=()
    # The paper's batch of 32 on 2 x 128 shapes: 8 steps an epoch, 2 epochs (the second
    # is the one timed: the first also creates the pipelines).
    limit=128 batch=32
fi
out=${out:-$(mktemp -d "${TMPDIR:-/tmp}/logan-gpu-check.XXXXXX")}
mkdir -p "$out"
bin=${CARGO_TARGET_DIR:-target}/release
start=$SECONDS
left() { echo $((budget - (SECONDS - start))); }
# `limited SECONDS COMMAND..`: the command, stopped after that long where coreutils'
# timeout exists.
limited() {
    local s=$1
    shift
    if command -v timeout >/dev/null; then
        timeout --kill-after=10 "$s" "$@"
    else
        "$@"
    fi
}
section() { echo; echo "== $* [$((SECONDS - start)) s]"; }

section "build (release)"
cargo build --release -p logan-gpu -p logan-benches

section "logan-gpu info"
"$bin/logan-gpu" info

# Every module in its own process, so one that fails or runs out of time loses only its
# own numbers. Time left after the build: 60% for the benches (shared equally among the
# modules still to run), the rest for training and the summary.
mapfile -t modules < <("$bin/bench" --list)
bench_until=$((SECONDS + $(left) * 6 / 10))
for i in "${!modules[@]}"; do
    m=${modules[$i]}
    share=$(((bench_until - SECONDS) / (${#modules[@]} - i)))
    [ "$share" -lt 10 ] && share=10
    section "bench $m (at most $share s)"
    if ! limited "$share" "$bin/bench" --json --only "$m" "${bench_flags[@]}" \
        >"$out/bench-$m.json" 2> >(tee "$out/bench-$m.log" >&2); then
        echo "gpu-check: bench $m failed or ran out of time" >&2
    fi
done

train_s=$(($(left) - 15))
[ "$train_s" -lt 30 ] && train_s=30
section "train-ae --preset paper, batch $batch, $((2 * limit / batch)) steps an epoch, 2 epochs (at most $train_s s)"
if ! limited "$train_s" "$bin/logan-gpu" train-ae --preset paper --data data/G-R \
    --out "$out/paper" --force --limit "$limit" --batch "$batch" --epochs 2 --checkpoint-every 2; then
    echo "gpu-check: training failed or ran out of time" >&2
fi

section "summary"
"$bin/bench" --summary "$out" | tee "$out/summary.txt"
echo "results and logs: $out ($((SECONDS - start)) s in all)"
