#!/usr/bin/env bash
# A throwaway PostgreSQL 15 cluster on 127.0.0.1 for benchmarks by hand (docs/perf.md), with
# PostgreSQL's durable defaults (fsync, synchronous_commit on; the tests' own cluster,
# tests/it/pg.rs, turns them off). Run as root or as any user; prints the server's URL.
#
#   scripts/pg-throwaway.sh start DIR PORT    # then: createdb -h 127.0.0.1 -p PORT -U pairlab NAME
#   scripts/pg-throwaway.sh stop DIR
set -euo pipefail
bin=${PAIRLAB_PG_BIN:-/usr/lib/postgresql/15/bin}
cmd=${1:?start DIR PORT | stop DIR}
dir=${2:?a folder for the cluster}
as_owner() {
    if [ "$(id -u)" = 0 ]; then runuser -u postgres -- "$@"; else "$@"; fi
}
case "$cmd" in
start)
    port=${3:?a port}
    mkdir -p "$dir"
    [ "$(id -u)" = 0 ] && chown postgres:postgres "$dir"
    as_owner "$bin/initdb" -D "$dir/data" -A trust -U pairlab -E UTF8 >/dev/null
    as_owner "$bin/pg_ctl" -D "$dir/data" -l "$dir/postgres.log" -w \
        -o "-p $port -k $dir -c listen_addresses=127.0.0.1 -c max_connections=200" start >/dev/null
    echo "postgres://pairlab@127.0.0.1:$port"
    ;;
stop)
    as_owner "$bin/pg_ctl" -D "$dir/data" -m fast stop >/dev/null
    rm -rf "$dir"
    ;;
*)
    echo "usage: $0 start DIR PORT | stop DIR" >&2
    exit 2
    ;;
esac
