# Sourced by .ci/run: makes sure a PostgreSQL server answers at 127.0.0.1:5432 with trust
# auth for user postgres (machines of this kind run one; elsewhere it is installed from
# Debian's packages and started), then makes a fresh database for this run.
# Sets: HILT_CI_POSTGRES (the server's URL on that database).
pg_host=127.0.0.1
pg_answers() { pg_isready -q -h "$pg_host" -p 5432 2>/dev/null; }

if ! pg_answers; then
    if ! command -v pg_ctlcluster >/dev/null || [ -z "$(ls /etc/postgresql 2>/dev/null)" ]; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq >/dev/null
        apt-get install -y -qq postgresql >/dev/null
    fi
    version=$(ls /etc/postgresql | sort -n | tail -1)
    hba=/etc/postgresql/$version/main/pg_hba.conf
    # Trust on loopback, for the tests only (this is a CI machine).
    if ! grep -q '^host all all 127.0.0.1/32 trust' "$hba"; then
        sed -i 's/^\(host\|local\)\(.*\)\(scram-sha-256\|md5\|peer\)$/\1\2trust/' "$hba"
    fi
    # Started if it is not running (a fresh install may have started it: then it re-reads
    # pg_hba.conf).
    pg_ctlcluster --skip-systemctl-redirect "$version" main start ||
        pg_ctlcluster --skip-systemctl-redirect "$version" main reload
    for _ in $(seq 1 60); do pg_answers && break; sleep 0.5; done
    pg_answers || { echo "PostgreSQL did not start"; exit 1; }
fi

psql_admin() { PGOPTIONS="-c client_min_messages=warning" psql -q -v ON_ERROR_STOP=1 -h "$pg_host" -U postgres -d postgres "$@"; }
# Databases the suite made in earlier runs (tests/common/pg.rs names them hilt_t_…).
drop_test_databases() {
    psql_admin -At -c "SELECT datname FROM pg_database WHERE datname LIKE 'hilt\_t\_%'" |
        while read -r db; do psql_admin -c "DROP DATABASE IF EXISTS \"$db\" WITH (FORCE)"; done
}
drop_test_databases
psql_admin -c "DROP DATABASE IF EXISTS hilt_ci WITH (FORCE)" -c "CREATE DATABASE hilt_ci"
export HILT_CI_POSTGRES="postgres://postgres@$pg_host:5432/hilt_ci"
