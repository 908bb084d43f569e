#!/usr/bin/env bash
# The object-store benchmark (src/bin/bench_objects.rs) against a SeaweedFS `weed mini` started
# here on loopback (.deps/bin/weed, from scripts/setup.sh), signatures enforced; stopped after.
# Usage: scripts/bench_objects.sh [--count N] [--kib K]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
weed="$root/.deps/bin/weed"
[ -x "$weed" ] || { echo "bench_objects: $weed is missing: run scripts/setup.sh" >&2; exit 1; }
work=$(mktemp -d)
port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
s3=$(port)
export AWS_ACCESS_KEY_ID=benchkey AWS_SECRET_ACCESS_KEY="bench-secret-$$" AWS_REGION=us-east-1
export AWS_ENDPOINT_URL="http://127.0.0.1:$s3"
flags=()
for f in master.port master.port.grpc volume.port volume.port.grpc filer.port filer.port.grpc \
         s3.port.grpc admin.port admin.port.grpc debug.port metricsPort; do
  flags+=("-$f=$(port)")
done
"$weed" mini -dir="$work/weed" -ip=127.0.0.1 -ip.bind=127.0.0.1 -master.telemetry=false \
  -admin.ui=false -webdav=false -s3.port.iceberg=0 -s3.port.lance=0 -s3.port="$s3" \
  -bucket=pairlab-bench "${flags[@]}" >"$work/weed.log" 2>&1 &
pid=$!
trap 'kill $pid 2>/dev/null; wait $pid 2>/dev/null; rm -rf "$work"' EXIT
mkdir -p "$work/weed"
cd "$root"
cargo build --bin bench_objects   # the dev profile is optimized (Cargo.toml)
for _ in $(seq 1 100); do
  curl -s -o /dev/null "http://127.0.0.1:$s3/" && break
  sleep 0.3
done
./target/debug/bench_objects --bucket pairlab-bench "$@"
