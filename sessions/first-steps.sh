#!/usr/bin/env bash
# The main job, first version (see the README): on the arm of the running daemon, or on the
# simulated arm started for it, power on, calibrate (eqs. 1-3), move to READY, move to a
# second pose (eqs. 5-11), float in zero-g (eq. 4) while a simulated hand pushes the arm,
# move back to READY, and print where the run logs are.
#
# Each step is one srtk command, as at the bench; the first one starts the simulated daemon
# if none runs (and says so), which is then left running: srtk status shows the arm,
# srtk plot LOG draws a run, srtk daemon stop ends it. Any failing step ends the script
# with that step's exit code.
set -euo pipefail

SECOND_POSE=(20 60 -120 10 30 0)  # deg: shoulder and elbow loaded, the wrist turned
PUSH=(--force 0 45 0 --for 0.5)   # N at the wrist centre (base frame), for 0.5 s
FLOAT_SECONDS=4

logs=()

step() {
    # Run one srtk command, show its output, and keep the log path it prints.
    local out rc=0
    printf '\n$ srtk %s\n' "$*"
    out=$(srtk "$@") || rc=$?
    if [[ -n $out ]]; then
        printf '%s\n' "$out"
    fi
    if ((rc != 0)); then
        echo "first-steps: 'srtk $*' failed (exit status $rc)" >&2
        exit "$rc"
    fi
    local log
    log=$(sed -n 's/^log: //p' <<<"$out" | tail -n 1)
    if [[ -n $log && (${#logs[@]} -eq 0 || ${logs[-1]} != "$log") ]]; then
        logs+=("$log")  # once: a --no-wait run's log is printed again by srtk wait
    fi
}

step status
step power on
step calibrate
step move-joint ready
step move-joint "${SECOND_POSE[@]}"
step zero-g --for "$FLOAT_SECONDS" --no-wait
step push "${PUSH[@]}"
step wait
step move-joint ready

printf '\nThe run logs of this job (HDF5; srtk plot LOG -o FIGURE.png draws one):\n'
printf '  %s\n' "${logs[@]}"
printf 'log directory: %s\n' "$(dirname "${logs[-1]}")"
