#!/usr/bin/env bash
# `make demo`: the whole system on an embedded zenoh router, in the foreground (Ctrl-C stops).
# A cracked gear whose crack appears at revolution 30, adaptive control from revolution 10,
# paced at real time; the web dashboard on http://127.0.0.1:8080/ and the Prometheus metrics on
# :9464 (both started by `meshguard up`), the fault alerts printed as they come.
set -euo pipefail
venv=${1:-.venv}
mg="$venv/bin/meshguard"
router="tcp/127.0.0.1:${MESHGUARD_PORT:-7447}"
data=${MESHGUARD_DATA:-var/demo}  # the demo's state directory (--state-dir)
creds="$data/credentials"  # `meshguard up` makes a fresh set here for its run
dashboard_port=${MESHGUARD_DASHBOARD_PORT:-8080}
exporter_port=${MESHGUARD_EXPORTER_PORT:-9464}
rm -rf "$data" && mkdir -p "$data"
pids=()
cleanup() { for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done; wait; }
trap cleanup EXIT INT TERM
"$mg" up --router "$router" --state-dir "$data" \
    --scenario "${MESHGUARD_SCENARIO:-cracked}" --fault-onset-rev 30 --control adaptive \
    --control-start-rev 10 --noise 0.07 ${MESHGUARD_DEMO_REVS:+--revs "$MESHGUARD_DEMO_REVS"} \
    --dashboard-port "$dashboard_port" --exporter-port "$exporter_port" 2>"$data/services.log" &
pids+=($!)
for _ in $(seq 100); do [ -e "$creds/viewer.json" ] && break; sleep 0.1; done
cat >&2 <<EOT
MeshGuard demo on $router (rig1): plant, allocator, controller and monitor, access control on
(credentials of this run: $creds).
  dashboard:  http://127.0.0.1:$dashboard_port/
  metrics:    http://127.0.0.1:$exporter_port/metrics   (Prometheus)
  the services' log: $data/services.log
From another terminal:
  $mg status --router $router --state-dir $data
  $mg echo control/state --count 3 --router $router --state-dir $data
  $mg alerts --history --router $router --state-dir $data
Following alerts below (the crack appears at revolution 30, i.e. after 3 s). Ctrl-C stops.
EOT
"$mg" alerts --router "$router" --state-dir "$data" &
pids+=($!)
status=0
wait "${pids[0]}" || status=$?
if [ "$status" -ne 0 ]; then
    echo "meshguard up ended with exit status $status; the end of $data/services.log:" >&2
    tail -n 5 "$data/services.log" >&2
fi
exit "$status"
