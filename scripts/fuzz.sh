#!/usr/bin/env bash
# Runs the coverage-guided fuzz targets of fuzz/ (cargo fuzz, libFuzzer; docs/fuzzing.md), each
# for a given time or number of executions under a memory limit, seeded from the project's
# files (fuzz/make_seeds.py), and prints a table: executions, coverage, crashes.
#
#   bash scripts/fuzz.sh                          # every target, 10 minutes or 10 M runs each
#   bash scripts/fuzz.sh --time 60 npy answer     # two targets, a minute each
#   bash scripts/fuzz.sh --jobs 2 --rss-mb 2048   # two targets at a time, 2 GiB each
#
# Options: --time S (per target, default 600), --runs N (default 10000000: whichever comes
# first), --rss-mb MB (libFuzzer's -rss_limit_mb, default 2048: more is an out-of-memory
# finding), --timeout S (one input, default 10: longer is a hang finding), --jobs J (targets
# run side by side, default 1), --sanitizer none|address (default none: the parsers are safe
# Rust, and the build takes half as long; address also checks the unsafe code they reach).
# Needs the nightly toolchain and cargo-fuzz (`cargo install cargo-fuzz`); pyarrow for the
# parquet seeds is installed in a venv under ~/.cache/graspmolmo/fuzz-venv.
# Crashes are written to fuzz/artifacts/<target>/ (replay one: `cargo +nightly fuzz run
# <target> <file>`); the grown corpus stays in fuzz/corpus/<target>/ for the next run. Exit
# status 1 when any target found a crash, a hang or an out-of-memory input.
set -euo pipefail
cd "$(dirname "$0")/.."

time_s=600
runs=10000000
rss=2048
timeout=10
jobs=1
sanitizer=none
targets=()
while [ $# -gt 0 ]; do
    case "$1" in
        --time) time_s="$2"; shift 2 ;;
        --runs) runs="$2"; shift 2 ;;
        --rss-mb) rss="$2"; shift 2 ;;
        --timeout) timeout="$2"; shift 2 ;;
        --jobs) jobs="$2"; shift 2 ;;
        --sanitizer) sanitizer="$2"; shift 2 ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d'; exit 0 ;;
        -*) echo "scripts/fuzz.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
        *) targets+=("$1"); shift ;;
    esac
done

if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
    echo "scripts/fuzz.sh: needs the nightly toolchain and cargo-fuzz:" >&2
    echo "  rustup toolchain install nightly && cargo +nightly install cargo-fuzz" >&2
    exit 2
fi
all=$(cd fuzz && cargo +nightly fuzz list)
if [ ${#targets[@]} -eq 0 ]; then
    mapfile -t targets <<<"$all"
fi
for t in "${targets[@]}"; do
    grep -qx "$t" <<<"$all" || { echo "scripts/fuzz.sh: no target $t (have: $(echo $all))" >&2; exit 2; }
done

# Seeds: the formats' small valid inputs, refreshed each run beside the grown corpus.
venv="${GRASPMOLMO_TEST_CACHE:-$HOME/.cache/graspmolmo}/fuzz-venv"
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import pyarrow' 2>/dev/null; then
    python3 -m venv "$venv" && "$venv/bin/pip" install -q pyarrow \
        || echo "scripts/fuzz.sh: pyarrow did not install; the parquet target starts unseeded" >&2
fi
py="$venv/bin/python"; [ -x "$py" ] || py=python3
seeds=$(mktemp -d)
trap 'rm -rf "$seeds"' EXIT
"$py" fuzz/make_seeds.py "$seeds" >/dev/null

echo "fuzz: building the targets (sanitizer $sanitizer)"
(cd fuzz && cargo +nightly fuzz build -s "$sanitizer")

logs=fuzz/logs
mkdir -p "$logs"
run_one() {
    local t="$1"
    mkdir -p "fuzz/corpus/$t" "fuzz/artifacts/$t"
    [ -d "$seeds/$t" ] && cp -n "$seeds/$t"/* "fuzz/corpus/$t/" 2>/dev/null || true
    local start=$SECONDS stamp
    # Findings are counted from this run (the folder keeps earlier runs' until removed).
    stamp=$(mktemp)
    (cd fuzz && cargo +nightly fuzz run -s "$sanitizer" "$t" "corpus/$t" -- \
        -max_total_time="$time_s" -runs="$runs" -rss_limit_mb="$rss" -malloc_limit_mb="$rss" \
        -timeout="$timeout" -print_final_stats=1) >"$logs/$t.log" 2>&1 || true
    local secs=$((SECONDS - start))
    local execs cov ft crashes
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$logs/$t.log" | grep -o '[0-9]*$' | tail -1)
    cov=$(grep -oE 'cov: [0-9]+' "$logs/$t.log" | tail -1 | grep -oE '[0-9]+')
    ft=$(grep -oE 'ft: [0-9]+' "$logs/$t.log" | tail -1 | grep -oE '[0-9]+')
    crashes=$(find "fuzz/artifacts/$t" -type f -newer "$stamp" \( -name 'crash-*' -o -name 'oom-*' -o -name 'timeout-*' \) | wc -l)
    rm -f "$stamp"
    printf '%s\t%s\t%s\t%s\t%s\t%s\n' "$t" "$secs" "${execs:-?}" "${cov:-?}" "${ft:-?}" "$crashes"
}
export -f run_one
export seeds sanitizer time_s runs rss timeout logs
echo "fuzz: running, ${time_s} s or ${runs} executions per target, ${jobs} at a time (logs in $logs/)"
printf '%s\n' "${targets[@]}" | xargs -P "$jobs" -I{} bash -c 'run_one {}' | tee "$logs/summary.tsv"
echo
printf '%-18s %8s %12s %8s %8s %8s\n' target seconds executions cov features findings
awk -F'\t' '{printf "%-18s %8s %12s %8s %8s %8s\n", $1, $2, $3, $4, $5, $6}' "$logs/summary.tsv"
if awk -F'\t' '$6 > 0 {found=1} END {exit !found}' "$logs/summary.tsv"; then
    echo "fuzz: findings in fuzz/artifacts/ (replay: cd fuzz && cargo +nightly fuzz run TARGET FILE)"
    exit 1
fi
