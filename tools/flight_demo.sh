#!/usr/bin/env bash
# `make flight`: a vehicle team's chain on the second vehicle (docs/flight_logs.md), every stage a real process:
# fly the sysid mission with the PID on `auv-board --profile field` over a pty, logged to tlogs -> auv-import ->
# auv-train --variant attitude -> auv-eval -> auv-export -> auv-closed-loop (MPPI on that model, on the board).
# PROFILE=dvl: the board's dvl profile (a DVL's body velocities), the 6dof variant, scored against the board's truth
# log, the closed loop on the steps mission.
#
# Settings (environment): VENV (.venv), OUT (out; everything goes to $OUT/flight), PROFILE (field), VEHICLE (remus100), FLIGHTS
# (sysid flights, one tlog each, mission seeds 0..FLIGHTS-1; 4), FLIGHT_S (board s per flight; 300), SPEED (board
# time per wall time while no controller is in command: the flights are flown in lockstep, each control tick waiting
# for the runtime's command, so a loaded machine skips no tick; 5), TEST (flights in the test split; 1), SEGMENT_S (trajectory length, s; 120), TRAIN_ARGS
# (--short), CLOSED_LOOP_S (board s of the closed loop; 120), BOARD_DEPTH_M (depth the plant starts at; 20).
set -euo pipefail

VENV=${VENV:-.venv}
DIR=${OUT:-out}/flight
VEHICLE=${VEHICLE:-remus100}
FLIGHTS=${FLIGHTS:-4}
FLIGHT_S=${FLIGHT_S:-300}
SPEED=${SPEED:-5}
TEST=${TEST:-1}
SEGMENT_S=${SEGMENT_S:-120}
TRAIN_ARGS=${TRAIN_ARGS:---short}
CLOSED_LOOP_S=${CLOSED_LOOP_S:-120}
BOARD_DEPTH_M=${BOARD_DEPTH_M:-20}
PROFILE=${PROFILE:-field}
BIN=$VENV/bin
case $PROFILE in
    field) VARIANT=attitude MISSION=zigzag ;;
    dvl) VARIANT=6dof MISSION=steps ;;
    *) echo "flight: PROFILE=$PROFILE: expected field or dvl" >&2; exit 2 ;;
esac
MODEL=$DIR/flight_$VARIANT

BOARD_PID=
stop_board() {
    if [[ -n $BOARD_PID ]]; then
        kill "$BOARD_PID" 2>/dev/null || true
        wait "$BOARD_PID" 2>/dev/null || true
        BOARD_PID=
    fi
}
trap stop_board EXIT

mkdir -p "$DIR"
rm -f "$DIR"/sysid_*.tlog "$DIR/truth.csv"
echo "flight: $FLIGHTS sysid flights of $FLIGHT_S board s on auv-board --profile $PROFILE --vehicle $VEHICLE --lockstep"
# the plant starts BOARD_DEPTH_M down, with the surface modelled: a buoyant vehicle cannot fly above it; the board
# logs the plant's true state beside what its sensors report (the import scores against it)
"$BIN/auv-board" --initial-depth "$BOARD_DEPTH_M" --free-surface --profile "$PROFILE" --vehicle "$VEHICLE" \
    --lockstep --speed "$SPEED" --truth-log "$DIR/truth.csv" > "$DIR/board.out" 2> "$DIR/board.err" &
BOARD_PID=$!
for _ in $(seq 600); do  # 60 s: a loaded machine takes a while to start it
    [[ -s $DIR/board.out ]] && break
    kill -0 "$BOARD_PID" 2>/dev/null || { echo "flight: auv-board exited: $(tail -1 "$DIR/board.err")" >&2; exit 1; }
    sleep 0.1
done
PTY=$(head -1 "$DIR/board.out")
[[ -n $PTY ]] || { echo "flight: auv-board printed no port within 60 s" >&2; exit 1; }

for ((k = 0; k < FLIGHTS; k++)); do
    "$BIN/auv-runtime" --mission-seed "$k" --controller pid --vehicle "$VEHICLE" --mission sysid \
        --duration "$FLIGHT_S" --port "$PTY" --tlog "$DIR/sysid_$k.tlog" --log "$DIR/sysid_$k.csv" --status-every 0 \
        2> "$DIR/sysid_$k.err" | tail -1 > "$DIR/sysid_$k.json"
    echo "flight: sysid flight $k: $(tail -1 "$DIR/sysid_$k.err")"
done
stop_board
echo "flight: board: $(tail -1 "$DIR/board.out")"

TRUTH=()
for ((k = 0; k < FLIGHTS; k++)); do TRUTH+=(--truth-log "$DIR/truth.csv"); done
"$BIN/auv-import" "$DIR"/sysid_*.tlog --vehicle "$VEHICLE" --profile "$PROFILE" "${TRUTH[@]}" --out "$DIR/flight.npz" \
    --val 0 --test "$TEST" --min-segment "$SEGMENT_S" --segment-length "$SEGMENT_S"
# shellcheck disable=SC2086  # TRAIN_ARGS is a list of options
"$BIN/auv-train" "$DIR/flight.npz" --variant "$VARIANT" $TRAIN_ARGS --no-progress --out "$MODEL.pt"
"$BIN/auv-eval" "$MODEL.pt" "$DIR/flight.npz" --out "$DIR/eval.json"
"$BIN/auv-export" "$MODEL.pt" --dataset "$DIR/flight.npz" --out-dir "$DIR"
"$BIN/auv-closed-loop" "$MODEL.rollout.onnx" --vehicle "$VEHICLE" --mission "$MISSION" --duration "$CLOSED_LOOP_S" \
    --speed "$SPEED" --out-dir "$DIR/closed_loop"
echo "flight: tlogs, dataset, model and closed loop in $DIR"
