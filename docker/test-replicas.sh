#!/usr/bin/env bash
# Runs the multi-replica deployment of docker/compose.yaml without containers: three `covplan serve`
# processes sharing a PostgreSQL schema, behind nginx with docker/nginx.conf (its upstreams pointed at
# the local processes), then checks that gRPC and REST calls through the proxy reach every replica,
# that a mission created through one call is driven and watched through others, and that the
# deployment keeps answering when a replica is killed. Needs nginx (apt-get install nginx-light), the
# PostgreSQL of this machine (127.0.0.1:5432, database `test`, or COVPLAN_TEST_POSTGRES) and a release
# build (cargo build --release). Cleans up after itself.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${COVPLAN_BIN:-target/release/covplan}
pg=${COVPLAN_TEST_POSTGRES:-postgres://postgres@127.0.0.1:5432/test}
schema="covplan_deploy_$$"
work=$(mktemp -d)
pids=()
cleanup() {
    for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done
    true
    psql "$pg" -qc "DROP SCHEMA IF EXISTS $schema CASCADE" >/dev/null 2>&1 || true
    rm -rf "$work"
}
trap cleanup EXIT
command -v nginx >/dev/null || { echo "nginx is not installed (apt-get install nginx-light)"; exit 1; }
[ -x "$bin" ] || { echo "no $bin: cargo build --release first"; exit 1; }
psql "$pg" -qc "CREATE SCHEMA $schema"
store="$pg?options=-csearch_path%3D$schema"
# trust auth ignores it; the setting is exercised as compose uses it.
echo "not-used-with-trust-auth" > "$work/postgres-password"

ports=(19101 19102 19103)
for i in 0 1 2; do
    "$bin" serve --addr "127.0.0.1:${ports[$i]}" --store "$store" --store-password-file "$work/postgres-password" \
        --store-lease 3 --log-format json 2> "$work/replica-$i.log" &
    pids[$i]=$!
done
for port in "${ports[@]}"; do
    for _ in $(seq 100); do curl -sf "http://127.0.0.1:$port/readyz" >/dev/null && break; sleep 0.2; done
    curl -sf "http://127.0.0.1:$port/readyz" >/dev/null || { echo "replica on $port not ready"; cat "$work"/replica-*.log; exit 1; }
done

sed -e "s/covplan-1:8080/127.0.0.1:${ports[0]}/; s/covplan-2:8080/127.0.0.1:${ports[1]}/; s/covplan-3:8080/127.0.0.1:${ports[2]}/" \
    -e "s/listen 8080 http2/listen 127.0.0.1:19180 http2/; s/listen 8081/listen 127.0.0.1:19181/" \
    -e "s#/tmp/covplan-nginx#$work/nginx#g" docker/nginx.conf > "$work/nginx.conf"
nginx -t -q -c "$work/nginx.conf" -p "$work"
nginx -c "$work/nginx.conf" -p "$work" -g "daemon off;" 2> "$work/nginx.log" &
pids[3]=$!
for _ in $(seq 50); do curl -sf http://127.0.0.1:19181/readyz >/dev/null && break; sleep 0.2; done
curl -sf http://127.0.0.1:19181/readyz >/dev/null || { echo "nginx not answering"; cat "$work/nginx.log"; exit 1; }
grpc=http://127.0.0.1:19180
rest=http://127.0.0.1:19181
scenarios=../shared/bench/scenarios/arl-sub-4r.jsonl

echo "== gRPC NextActions with mission ids through the proxy"
out=$("$bin" loadgen --target "$grpc" --scenarios "$scenarios" --concurrency 12 --seconds 10 --drive 12)
echo "$out"
echo "$out" | grep -q " 0 errors" || { echo "FAIL: errors through the proxy"; exit 1; }
for i in 0 1 2; do
    served=$(curl -s "http://127.0.0.1:${ports[$i]}/metrics" | awk '/^covplan_requests_total.*NextActions.*transport="grpc"/ {s += $2} END {print s + 0}')
    echo "replica $i answered $served gRPC NextActions calls"
    [ "$served" -gt 100 ] || { echo "FAIL: the proxy did not spread calls over replica $i"; exit 1; }
done

echo "== REST: create, drive and watch one mission through the proxy"
# A small site: six waypoints in a row, 5 m apart, all of interest, one robot at the first.
snapshot='{"waypoints":['
for i in 1 2 3 4 5 6; do snapshot+="{\"id\":$i,\"x\":$(( (i - 1) * 5 )),\"y\":0,\"interest\":true},"; done
snapshot="${snapshot%,}],\"edges\":[{\"a\":1,\"b\":2},{\"a\":2,\"b\":3},{\"a\":3,\"b\":4},{\"a\":4,\"b\":5},{\"a\":5,\"b\":6}],\"robots\":[{\"id\":1,\"waypoint\":1}]}"
curl -sf -X POST "$rest/v1/missions" -H 'content-type: application/json' \
    -d "{\"id\":\"deploy\",\"snapshot\":$snapshot}" >/dev/null
curl -sN "$rest/v1/missions/deploy/events" > "$work/events" &
watcher=$!
sleep 1
for _ in 1 2 3 4 5 6; do
    curl -sf -X POST "$rest/v1/next-actions" -H 'content-type: application/json' \
        -d "{\"missionId\":\"deploy\",\"snapshot\":$snapshot}" >/dev/null
done
sleep 2
kill $watcher 2>/dev/null || true
events=$(grep -c '^id:' "$work/events" || true)
echo "the watcher saw $events events (the state, then six steps)"
[ "$events" -eq 7 ] || { echo "FAIL: events"; cat "$work/events"; exit 1; }
step=$(curl -sf "$rest/v1/missions/deploy" | python3 -c 'import json,sys; print(json.load(sys.stdin)["state"]["step"])')
[ "$step" -eq 6 ] || { echo "FAIL: step $step"; exit 1; }

echo "== a replica killed: the proxy sends calls to the others"
kill -9 "${pids[1]}"
# nginx learns that the replica is gone from the first calls it sends there (each answered UNAVAILABLE,
# which clients retry); then it sends none.
"$bin" loadgen --target "$grpc" --scenarios "$scenarios" --concurrency 4 --seconds 2 2>/dev/null | sed 's/^/warm-up: /'
out=$("$bin" loadgen --target "$grpc" --scenarios "$scenarios" --concurrency 12 --seconds 10 --drive 12)
echo "$out"
errors=$(echo "$out" | sed -n 's/.* \([0-9]*\) errors.*/\1/p')
requests=$(echo "$out" | sed -n 's/^\([0-9]*\) requests.*/\1/p')
echo "after the kill: $errors errors in $requests requests"
[ $((errors * 100)) -le "$requests" ] || { echo "FAIL: more than 1 % errors"; exit 1; }
echo "PASS"
