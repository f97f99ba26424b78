#!/usr/bin/env bash
# What a behaviour-preserving change must leave byte-identical: run it
# before and after the change and compare the two directories (diff -r).
#
#   scripts/behaviour.sh OUT_DIR [BIN_DIR]
#
# For the built-in scenario and every scenario file in config/ (TOML), it
# writes OUT_DIR/<name>.twin.json, `emloc twin --runs $RUNS --json` with
# the wall-clock `seconds` dropped, and for the streaming path
# OUT_DIR/<name>.demo.txt: `emloc demo` on loopback (emloc-filterd and one
# emloc-rx per receiver as processes), every estimate line it prints (status,
# ESS, mean, sd) and its comparison of the streamed estimates with the
# offline twin's (mean and covariance, relative), without the run's timing;
# and for the built-in scenario and config/scenarios/paper_phase.toml
# OUT_DIR/<name>.stream.jsonl: the daemon's estimate stream itself, every
# estimate as `emloc watch --json` prints it (full precision), from
# emloc-filterd and one emloc-rx per receiver on a free loopback port.
# BIN_DIR (default target/release) holds emloc, emloc-filterd, emloc-rx:
# copy the binaries of the "before" build elsewhere before rebuilding.
# RUNS (default 20) and DEMO_STEPS (default 30) scale it; DEMO=0 skips the
# streaming parts.
set -euo pipefail
out=${1:?usage: scripts/behaviour.sh OUT_DIR [BIN_DIR]}
bin=${2:-target/release}
runs=${RUNS:-20}
steps=${DEMO_STEPS:-30}
mkdir -p "$out"
strip_seconds='import json, sys
def drop(v):
    if isinstance(v, dict):
        return {k: drop(x) for k, x in v.items() if k != "seconds"}
    if isinstance(v, list):
        return [drop(x) for x in v]
    return v
for line in sys.stdin:
    line = line.strip()
    if line:
        print(json.dumps(drop(json.loads(line)), sort_keys=True))'
files=(builtin $(find config -name '*.toml' | sort))
for f in "${files[@]}"; do
    name=$(basename "$f" .toml)
    args=()
    [[ $f == builtin ]] || args=(--config "$f")
    "$bin/emloc" twin "${args[@]}" --runs "$runs" --json 2>/dev/null | python3 -c "$strip_seconds" > "$out/$name.twin.json"
    if [[ ${DEMO:-1} != 0 ]]; then
        # --sigmf scenarios (iq) need files beside them; the demo runs the simulators
        "$bin/emloc" demo "${args[@]}" --steps "$steps" --rate 10 2>&1 \
            | grep -E '^[A-Za-z0-9_-]+ k +[0-9]+ |streamed vs twin' > "$out/$name.demo.txt" || true
    fi
    echo "$name: $(wc -l < "$out/$name.twin.json") twin lines, $(wc -l < "$out/$name.demo.txt" 2>/dev/null || echo 0) demo lines"
done
[[ ${DEMO:-1} != 0 ]] || exit 0
stream() { # name [--config FILE]
    local name=$1; shift
    local port ep fd watch
    port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    ep=tcp/127.0.0.1:$port
    "$bin/emloc-filterd" "$@" --listen "$ep" --connect "$ep" 2>/dev/null &
    fd=$!
    "$bin/emloc" watch "$@" --json --count "$steps" --timeout-s 120 --connect "$ep" > "$out/$name.stream.jsonl" 2>/dev/null &
    watch=$!
    sleep 1
    local receivers
    receivers=$(python3 -c 'import sys, tomllib; print(" ".join(r["id"] for r in tomllib.load(open(sys.argv[1], "rb"))["receivers"]))' "${2:-config/paper.toml}")
    for r in $receivers; do
        "$bin/emloc-rx" "$@" -r "$r" --rate 20 --steps "$steps" --connect "$ep" 2>/dev/null &
    done
    wait "$watch" || true
    kill "$fd" 2>/dev/null || true
    wait 2>/dev/null || true
    echo "$name: $(wc -l < "$out/$name.stream.jsonl") streamed estimates"
}
stream builtin
stream paper_phase --config config/scenarios/paper_phase.toml

