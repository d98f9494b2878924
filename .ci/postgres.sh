#!/usr/bin/env bash
# Optional: a PostgreSQL server on loopback for the `guider tune` storage test (tests/commands/test_tune.py).
# Installs Debian's postgresql if it is missing, starts the cluster, creates a role and a database, installs the
# driver psycopg 3 ('psycopg[binary]', what SQLAlchemy 2.1 uses for postgresql:// URLs) into .venv (a test-only
# dependency, not in setup.cfg), and prints the variable to export:
#   eval "$(bash .ci/postgres.sh)"    # then: GUIDER_TEST_POSTGRES_URL=postgresql://guider:guider@127.0.0.1:PORT/guider_test
# Idempotent: a second run finds everything in place. Progress goes to stderr, only the export line to stdout.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ls /usr/lib/postgresql/*/bin/postgres >/dev/null 2>&1; then
    apt-get update -qq >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends postgresql >&2
fi
version=$(ls /usr/lib/postgresql | sort -V | tail -n 1)
pg_lsclusters -h | grep -q "^$version main " || pg_createcluster "$version" main >&2
pg_ctlcluster "$version" main start >&2 2>/dev/null || true  # "already running" is fine
port=$(pg_lsclusters -h | awk -v v="$version" '$1 == v && $2 == "main" {print $3}')
for _ in $(seq 100); do pg_isready -q -h 127.0.0.1 -p "$port" && break; sleep 0.1; done
pg_isready -q -h 127.0.0.1 -p "$port" || { echo "postgresql did not start on port $port" >&2; exit 1; }
psql_as_postgres() { su postgres -c "psql -p $port -qtAc \"$1\""; }
[ "$(psql_as_postgres "SELECT 1 FROM pg_roles WHERE rolname = 'guider'")" = 1 ] ||
    psql_as_postgres "CREATE ROLE guider LOGIN PASSWORD 'guider'" >&2
[ "$(psql_as_postgres "SELECT 1 FROM pg_database WHERE datname = 'guider_test'")" = 1 ] ||
    su postgres -c "createdb -p $port -O guider guider_test" >&2
if [ -x .venv/bin/python ] && ! .venv/bin/python -c "import psycopg" 2>/dev/null; then
    .venv/bin/python -m pip install -q 'psycopg[binary]' >&2
fi
echo "export GUIDER_TEST_POSTGRES_URL=postgresql://guider:guider@127.0.0.1:$port/guider_test"
