# Source this: `step NAME CMD...` runs CMD and prints `[timing] NAME: N s` (also when it fails,
# then returns its status); `timing_summary` prints every step's line again at the end, so a CI
# log shows where the time went in one place. Used by scripts/test.sh and .ci/run.
TIMING_LINES=()
TIMING_START=${TIMING_START:-$(date +%s)}
export TIMING_START
step() {
    local name=$1 t0 rc=0
    shift
    t0=$(date +%s)
    echo "[step] $name: $*"
    "$@" || rc=$?
    local line="[timing] $name: $(( $(date +%s) - t0 )) s$([ $rc = 0 ] || echo " (failed, status $rc)")"
    echo "$line"
    TIMING_LINES+=("$line")
    return $rc
}
timing_summary() {
    echo "---- timing ----"
    printf '%s\n' "${TIMING_LINES[@]}"
    echo "[timing] total since start: $(( $(date +%s) - TIMING_START )) s"
}
