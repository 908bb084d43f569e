//! The PostgreSQL schema (`migrations-postgres/`) against the SQLite one (`migrations/`), on a
//! real PostgreSQL 15 (`tests/it/pg.rs`): the same tables, columns (type, NOT NULL, default),
//! primary and foreign keys, unique and other indexes (partial ones too), CHECK constraints and
//! triggers; and the triggers doing the same thing to the same rows, written with one query
//! text (`$N` placeholders) for both.

use std::collections::BTreeMap;

use sqlx::{Connection, Row};

use crate::pg;

/// One table's shape, in terms both databases can state.
#[derive(Debug, Default, PartialEq)]
struct Table {
    /// (name, type class, not null, has a default), in order.
    columns: Vec<(String, &'static str, bool, bool)>,
    primary_key: Vec<String>,
    /// (columns, table, columns), sorted.
    foreign_keys: Vec<(Vec<String>, String, Vec<String>)>,
    /// (columns, unique, partial), sorted; the primary key's own index left out.
    indexes: Vec<(Vec<String>, bool, bool)>,
    checks: usize,
}

type Schema = (BTreeMap<String, Table>, Vec<String>);

fn class(t: &str) -> &'static str {
    match t.to_ascii_lowercase().as_str() {
        "integer" | "bigint" => "integer",
        "real" | "double precision" => "real",
        "text" => "text",
        "blob" | "bytea" => "bytes",
        other => panic!("a column type neither side should have: {other}"),
    }
}

async fn sqlite_schema() -> Schema {
    let mut c = sqlx::SqliteConnection::connect("sqlite::memory:")
        .await
        .unwrap();
    pairlab::store::MIGRATOR.run(&mut c).await.unwrap();
    let tables: Vec<(String, String)> = sqlx::query_as(
        "SELECT name, sql FROM sqlite_master WHERE type = 'table'
         AND name NOT LIKE 'sqlite_%' AND name NOT LIKE '_sqlx%' ORDER BY name",
    )
    .fetch_all(&mut c)
    .await
    .unwrap();
    let mut out = BTreeMap::new();
    for (t, sql) in tables {
        let mut table = Table::default();
        let cols = sqlx::query(&format!("SELECT name, type, \"notnull\", dflt_value, pk FROM pragma_table_info('{t}') ORDER BY cid"))
            .fetch_all(&mut c)
            .await
            .unwrap();
        let mut pk: Vec<(i64, String)> = Vec::new();
        for r in cols {
            let name: String = r.get(0);
            let ty: String = r.get(1);
            let pkn: i64 = r.get(4);
            let notnull = r.get::<i64, _>(2) == 1 || pkn > 0;
            let default = r.get::<Option<String>, _>(3).is_some();
            if pkn > 0 {
                pk.push((pkn, name.clone()));
            }
            table.columns.push((name, class(&ty), notnull, default));
        }
        pk.sort();
        table.primary_key = pk.into_iter().map(|(_, n)| n).collect();
        let fks = sqlx::query(&format!(
            "SELECT id, seq, \"table\", \"from\", \"to\" FROM pragma_foreign_key_list('{t}') ORDER BY id, seq"
        ))
        .fetch_all(&mut c)
        .await
        .unwrap();
        let mut by_id: BTreeMap<i64, (Vec<String>, String, Vec<String>)> = BTreeMap::new();
        for r in fks {
            let e = by_id.entry(r.get(0)).or_default();
            e.1 = r.get(2);
            e.0.push(r.get(3));
            // A reference to a table's key without naming it is to its primary key: `id`.
            e.2.push(r.get::<Option<String>, _>(4).unwrap_or_else(|| "id".into()));
        }
        table.foreign_keys = by_id.into_values().collect();
        table.foreign_keys.sort();
        let idx = sqlx::query(&format!(
            "SELECT name, \"unique\", origin, partial FROM pragma_index_list('{t}')"
        ))
        .fetch_all(&mut c)
        .await
        .unwrap();
        for r in idx {
            let name: String = r.get(0);
            let origin: String = r.get(2);
            if origin == "pk" {
                continue;
            }
            let cols: Vec<String> = sqlx::query_scalar(&format!(
                "SELECT name FROM pragma_index_info('{name}') ORDER BY seqno"
            ))
            .fetch_all(&mut c)
            .await
            .unwrap();
            table
                .indexes
                .push((cols, r.get::<i64, _>(1) == 1, r.get::<i64, _>(3) == 1));
        }
        table.indexes.sort();
        table.checks = sql.matches("CHECK (").count() + sql.matches("CHECK(").count();
        out.insert(t, table);
    }
    let triggers: Vec<String> =
        sqlx::query_scalar("SELECT name FROM sqlite_master WHERE type = 'trigger' ORDER BY name")
            .fetch_all(&mut c)
            .await
            .unwrap();
    (out, triggers)
}

async fn postgres_schema(url: &str) -> Schema {
    let mut c = sqlx::PgConnection::connect(url).await.unwrap();
    pairlab::store::POSTGRES_MIGRATOR.run(&mut c).await.unwrap();
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT table_name::text FROM information_schema.tables
         WHERE table_schema = 'public' AND table_name NOT LIKE '_sqlx%' ORDER BY 1",
    )
    .fetch_all(&mut c)
    .await
    .unwrap();
    let mut out = BTreeMap::new();
    for t in tables {
        let mut table = Table::default();
        let cols = sqlx::query(
            "SELECT column_name::text, data_type::text, is_nullable::text = 'NO',
                    column_default IS NOT NULL, is_identity::text = 'YES'
             FROM information_schema.columns WHERE table_schema = 'public' AND table_name = $1
             ORDER BY ordinal_position",
        )
        .bind(&t)
        .fetch_all(&mut c)
        .await
        .unwrap();
        for r in cols {
            let ty: String = r.get(1);
            // An identity is SQLite's rowid alias: neither counts as a default.
            let default = r.get::<bool, _>(3) && !r.get::<bool, _>(4);
            table
                .columns
                .push((r.get(0), class(&ty), r.get(2), default));
        }
        // Keys and indexes from the catalog, columns in key order.
        let keys = sqlx::query(
            "SELECT i.indisprimary, i.indisunique, i.indpred IS NOT NULL,
                    array(SELECT a.attname::text FROM unnest(i.indkey) WITH ORDINALITY k(n, o)
                          JOIN pg_attribute a ON a.attrelid = i.indrelid AND a.attnum = k.n
                          ORDER BY k.o)
             FROM pg_index i WHERE i.indrelid = ('public.' || $1)::regclass",
        )
        .bind(&t)
        .fetch_all(&mut c)
        .await
        .unwrap();
        for r in keys {
            let cols: Vec<String> = r.get(3);
            if r.get::<bool, _>(0) {
                table.primary_key = cols;
            } else {
                table.indexes.push((cols, r.get(1), r.get(2)));
            }
        }
        table.indexes.sort();
        let fks = sqlx::query(
            "SELECT array(SELECT a.attname::text FROM unnest(c.conkey) WITH ORDINALITY k(n, o)
                          JOIN pg_attribute a ON a.attrelid = c.conrelid AND a.attnum = k.n
                          ORDER BY k.o),
                    c.confrelid::regclass::text,
                    array(SELECT a.attname::text FROM unnest(c.confkey) WITH ORDINALITY k(n, o)
                          JOIN pg_attribute a ON a.attrelid = c.confrelid AND a.attnum = k.n
                          ORDER BY k.o)
             FROM pg_constraint c WHERE c.contype = 'f' AND c.conrelid = ('public.' || $1)::regclass",
        )
        .bind(&t)
        .fetch_all(&mut c)
        .await
        .unwrap();
        table.foreign_keys = fks
            .into_iter()
            .map(|r| {
                (
                    r.get(0),
                    r.get::<String, _>(1).trim_matches('"').to_string(),
                    r.get(2),
                )
            })
            .collect();
        table.foreign_keys.sort();
        let checks: i64 = sqlx::query_scalar(
            "SELECT count(*) FROM pg_constraint WHERE contype = 'c'
             AND conrelid = ('public.' || $1)::regclass",
        )
        .bind(&t)
        .fetch_one(&mut c)
        .await
        .unwrap();
        table.checks = checks as usize;
        out.insert(t, table);
    }
    let triggers: Vec<String> = sqlx::query_scalar(
        "SELECT DISTINCT trigger_name::text FROM information_schema.triggers ORDER BY 1",
    )
    .fetch_all(&mut c)
    .await
    .unwrap();
    (out, triggers)
}

#[tokio::test(flavor = "multi_thread")]
async fn postgres_and_sqlite_migrations_give_the_same_schema() {
    let Some(pg) = pg::server() else { return };
    let url = pg.database("schema").await;
    let (lite, lite_triggers) = sqlite_schema().await;
    let (post, post_triggers) = postgres_schema(&url).await;
    assert_eq!(
        lite.keys().collect::<Vec<_>>(),
        post.keys().collect::<Vec<_>>(),
        "tables"
    );
    assert!(lite.len() >= 20, "{:?}", lite.keys());
    for (name, t) in &lite {
        assert_eq!(
            t, &post[name],
            "table {name}: SQLite (left) and PostgreSQL (right)"
        );
    }
    assert_eq!(lite_triggers, post_triggers);
    // Applying again is a no-op on both (the migrators' checksums hold).
    let mut c = sqlx::PgConnection::connect(&url).await.unwrap();
    pairlab::store::POSTGRES_MIGRATOR.run(&mut c).await.unwrap();
}

/// The same statements, one text for both databases, and what the triggers made of them.
async fn exercise<DB>(c: &mut DB::Connection) -> Vec<(i64, i64, bool, String)>
where
    DB: sqlx::Database,
    for<'c> &'c mut DB::Connection: sqlx::Executor<'c, Database = DB>,
    for<'q> <DB as sqlx::Database>::Arguments<'q>: sqlx::IntoArguments<'q, DB>,
    i64: sqlx::Type<DB> + for<'q> sqlx::Encode<'q, DB> + for<'r> sqlx::Decode<'r, DB>,
    String: sqlx::Type<DB> + for<'q> sqlx::Encode<'q, DB> + for<'r> sqlx::Decode<'r, DB>,
    Vec<u8>: sqlx::Type<DB> + for<'q> sqlx::Encode<'q, DB>,
    bool: sqlx::Type<DB> + for<'r> sqlx::Decode<'r, DB>,
    usize: sqlx::ColumnIndex<DB::Row>,
{
    let run = |q: &'static str| sqlx::query::<DB>(q);
    run("INSERT INTO batches (env_id, policy, source, created_at) VALUES ($1, $2, $3, $4)")
        .bind("Pusher-v5".to_string())
        .bind("random".to_string())
        .bind("test".to_string())
        .bind(0i64)
        .execute(&mut *c)
        .await
        .unwrap();
    for k in 0..4i64 {
        run(
            "INSERT INTO trajectories (batch_id, env_id, object, seed, steps, episode_return,
             terminated, truncated, created_at) VALUES (1, $1, $2, $3, 100, 0.5, 0, 1, 0)",
        )
        .bind("Pusher-v5".to_string())
        .bind(format!("{k:064}"))
        .bind(k)
        .execute(&mut *c)
        .await
        .unwrap();
    }
    for (a, b) in [(1i64, 2i64), (3, 4)] {
        run(
            "INSERT INTO pairs (batch_id, traj_a, traj_b, seed, wanted, created_at)
             VALUES (1, $1, $2, 0, 2, 0)",
        )
        .bind(a)
        .bind(b)
        .execute(&mut *c)
        .await
        .unwrap();
    }
    run("INSERT INTO labelers (name, invite_hash, created_at) VALUES ($1, $2, 0)")
        .bind("ann".to_string())
        .bind(vec![1u8; 32])
        .execute(&mut *c)
        .await
        .unwrap();
    // Two leases on pair 1, one on pair 2; one of pair 1's expires, the other is answered.
    for (public, pair) in [("x1", 1i64), ("x2", 1), ("x3", 2)] {
        run(
            "INSERT INTO assignments (public_id, pair_id, labeler_id, left_is, state, leased_at,
             lease_until, created_at) VALUES ($1, $2, 1, 'a', 'open', 0, 1, 0)",
        )
        .bind(public.to_string())
        .bind(pair)
        .execute(&mut *c)
        .await
        .unwrap();
    }
    run("UPDATE assignments SET state = 'expired' WHERE public_id = $1")
        .bind("x1".to_string())
        .execute(&mut *c)
        .await
        .unwrap();
    run(
        "INSERT INTO labels (assignment_id, pair_id, labeler_id, choice, left_is, key,
         decision_ms, created_at) VALUES (2, 1, 1, 'left', 'a', '1', 900, 0)",
    )
    .execute(&mut *c)
    .await
    .unwrap();
    let rows =
        run("SELECT id, taken, queue_key IS NOT NULL AND queue_key >= 0 FROM pairs ORDER BY id")
            .fetch_all(&mut *c)
            .await
            .unwrap();
    let states = run("SELECT public_id, state FROM assignments ORDER BY public_id")
        .fetch_all(&mut *c)
        .await
        .unwrap();
    let states: Vec<String> = states
        .iter()
        .map(|r| format!("{}={}", r.get::<String, _>(0), r.get::<String, _>(1)))
        .collect();
    rows.iter()
        .map(|r| (r.get(0), r.get(1), r.get(2), states.join(",")))
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn the_triggers_do_the_same_on_both_databases() {
    let Some(pg) = pg::server() else { return };
    let url = pg.database("triggers").await;
    let mut lite = sqlx::SqliteConnection::connect("sqlite::memory:")
        .await
        .unwrap();
    pairlab::store::MIGRATOR.run(&mut lite).await.unwrap();
    let mut post = sqlx::PgConnection::connect(&url).await.unwrap();
    pairlab::store::POSTGRES_MIGRATOR
        .run(&mut post)
        .await
        .unwrap();
    let a = exercise::<sqlx::Sqlite>(&mut lite).await;
    let b = exercise::<sqlx::Postgres>(&mut post).await;
    assert_eq!(a, b);
    // Pair 1: two leases, one expired (its slot back): taken 1; pair 2: taken 1. Every pair
    // got a queue key; the answered lease is `answered`.
    let want = "x1=expired,x2=answered,x3=open".to_string();
    assert_eq!(a, [(1, 1, true, want.clone()), (2, 1, true, want)]);
    // The default project is there on both.
    let q = "SELECT id, name FROM projects ORDER BY id";
    let l: Vec<(i64, String)> = sqlx::query_as(q).fetch_all(&mut lite).await.unwrap();
    let p: Vec<(i64, String)> = sqlx::query_as(q).fetch_all(&mut post).await.unwrap();
    assert_eq!(l, p);
    assert_eq!(l, [(1, "default".to_string())]);
}
