//! Moving a project's database to another one (`pairlab migrate --from sqlite://… --to
//! postgres://…`): every table, row for row, in one transaction on the destination, checked
//! by counts and a content hash per table before it commits.
//!
//! The destination must be fresh (its migrations applied, nothing of a project in it): a
//! copy into a database that already holds labels would merge two projects' ids. Its triggers
//! (`migrations-postgres/`) are off during the copy, since the rows already carry what they
//! made (the pairs' `taken` counts, the assignments' states), and on again before the commit.

use serde::Serialize;
use sha2::{Digest, Sha256};
use sqlx::Row;

use super::{Backend, Pool, StoreError};

/// One table copied.
#[derive(Clone, Debug, Serialize, PartialEq, Eq)]
pub struct TableCopy {
    pub table: String,
    pub rows: u64,
    /// SHA-256 (hex) of the table's rows in primary-key order, the same on both sides.
    pub sha256: String,
}

/// What a copy did.
#[derive(Clone, Debug, Serialize)]
pub struct CopyReport {
    pub tables: Vec<TableCopy>,
    pub rows: u64,
}

/// A column's kind, as the destination's schema types it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Int,
    Real,
    Text,
    Blob,
}

/// One value, read from either side.
#[derive(Clone, Debug, PartialEq)]
enum Value {
    Null,
    Int(i64),
    Real(f64),
    Text(String),
    Blob(Vec<u8>),
}

impl Value {
    fn hash_into(&self, h: &mut Sha256) {
        match self {
            Value::Null => h.update([0u8]),
            Value::Int(i) => {
                h.update([1u8]);
                h.update(i.to_le_bytes());
            }
            Value::Real(f) => {
                h.update([2u8]);
                h.update(f.to_bits().to_le_bytes());
            }
            Value::Text(s) => {
                h.update([3u8]);
                h.update((s.len() as u64).to_le_bytes());
                h.update(s.as_bytes());
            }
            Value::Blob(b) => {
                h.update([4u8]);
                h.update((b.len() as u64).to_le_bytes());
                h.update(b);
            }
        }
    }
}

fn read(row: &sqlx::any::AnyRow, i: usize, kind: Kind) -> Result<Value, sqlx::Error> {
    Ok(match kind {
        Kind::Int => row
            .try_get::<Option<i64>, _>(i)?
            .map_or(Value::Null, Value::Int),
        // An integral REAL may come back from SQLite as an integer.
        Kind::Real => match row.try_get::<Option<f64>, _>(i) {
            Ok(v) => v.map_or(Value::Null, Value::Real),
            Err(_) => row
                .try_get::<Option<i64>, _>(i)?
                .map_or(Value::Null, |v| Value::Real(v as f64)),
        },
        Kind::Text => row
            .try_get::<Option<String>, _>(i)?
            .map_or(Value::Null, Value::Text),
        Kind::Blob => row
            .try_get::<Option<Vec<u8>>, _>(i)?
            .map_or(Value::Null, Value::Blob),
    })
}

/// The tables to copy, parents before children (by their foreign keys), from the source.
async fn tables(from: &Pool) -> Result<Vec<String>, StoreError> {
    let names: Vec<String> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' \
         AND name <> '_sqlx_migrations' ORDER BY name",
    )
    .fetch_all(from)
    .await?;
    let mut parents = std::collections::BTreeMap::new();
    for n in &names {
        let p: Vec<String> =
            sqlx::query_scalar("SELECT DISTINCT \"table\" FROM pragma_foreign_key_list($1)")
                .bind(n)
                .fetch_all(from)
                .await?;
        parents.insert(n.clone(), p);
    }
    let mut order: Vec<String> = Vec::new();
    while order.len() < names.len() {
        let before = order.len();
        for n in &names {
            if !order.contains(n)
                && parents[n]
                    .iter()
                    .all(|p| p == n || order.contains(p) || !names.contains(p))
            {
                order.push(n.clone());
            }
        }
        if order.len() == before {
            return Err(StoreError::Invalid(
                "the source's foreign keys form a cycle".into(),
            ));
        }
    }
    Ok(order)
}

/// The destination's columns of `table`, in order, with their kinds.
async fn columns(tx: &mut super::Tx, table: &str) -> Result<Vec<(String, Kind)>, StoreError> {
    let cols: Vec<(String, String)> = sqlx::query_as(
        "SELECT CAST(column_name AS TEXT), CAST(data_type AS TEXT) FROM information_schema.columns \
         WHERE table_schema = current_schema() AND table_name = $1 ORDER BY ordinal_position",
    )
    .bind(table)
    .fetch_all(&mut **tx)
    .await?;
    if cols.is_empty() {
        return Err(StoreError::Invalid(format!(
            "the destination has no table {table:?}: is it a pairlab database of this version?"
        )));
    }
    cols.into_iter()
        .map(|(name, ty)| {
            let kind = match ty.as_str() {
                "bigint" | "integer" | "smallint" => Kind::Int,
                "double precision" | "real" => Kind::Real,
                "text" | "character varying" => Kind::Text,
                "bytea" => Kind::Blob,
                other => {
                    return Err(StoreError::Invalid(format!(
                        "{table}.{name}: a column of type {other}, which the copy does not know"
                    )));
                }
            };
            Ok((name, kind))
        })
        .collect()
}

/// The primary key's columns of `table` on the source (its rowid where it has none).
async fn key(from: &Pool, table: &str) -> Result<Vec<String>, StoreError> {
    let pk: Vec<(String, i64)> =
        sqlx::query_as("SELECT name, pk FROM pragma_table_info($1) WHERE pk > 0 ORDER BY pk")
            .bind(table)
            .fetch_all(from)
            .await?;
    Ok(pk.into_iter().map(|(n, _)| n).collect())
}

fn quoted(name: &str) -> String {
    format!("\"{}\"", name.replace('"', "\"\""))
}

/// Hash of `rows` (each a list of values), in the order given.
fn digest(rows: &[Vec<Value>]) -> String {
    let mut h = Sha256::new();
    for r in rows {
        for v in r {
            v.hash_into(&mut h);
        }
    }
    hex::encode(h.finalize())
}

async fn select_all(
    exec: impl sqlx::Executor<'_, Database = super::Db>,
    table: &str,
    cols: &[(String, Kind)],
    key: &[String],
) -> Result<Vec<Vec<Value>>, StoreError> {
    let list = cols
        .iter()
        .map(|(c, _)| quoted(c))
        .collect::<Vec<_>>()
        .join(", ");
    let order = if key.is_empty() {
        list.clone()
    } else {
        key.iter().map(|k| quoted(k)).collect::<Vec<_>>().join(", ")
    };
    let rows = sqlx::query(&format!(
        "SELECT {list} FROM {} ORDER BY {order}",
        quoted(table)
    ))
    .fetch_all(exec)
    .await?;
    rows.iter()
        .map(|r| {
            cols.iter()
                .enumerate()
                .map(|(i, (c, k))| {
                    read(r, i, *k).map_err(|e| {
                        StoreError::Invalid(format!("{table}.{c}: a value that is not {k:?}: {e}"))
                    })
                })
                .collect()
        })
        .collect()
}

/// Copies every table of the SQLite database `from` into the fresh PostgreSQL database `to`
/// (both opened, so their migrations ran), in one transaction on `to`: all of it or nothing.
/// Refuses a destination that already has a project's rows, naming the table.
pub async fn copy(from: &Pool, to: &Pool) -> Result<CopyReport, StoreError> {
    if Backend::of(from) != Backend::Sqlite || Backend::of(to) != Backend::Postgres {
        return Err(StoreError::Invalid(
            "a database copy goes from SQLite (--from sqlite:…) to PostgreSQL (--to postgres://…)"
                .into(),
        ));
    }
    let order = tables(from).await?;
    let mut tx = to.begin_with("BEGIN ISOLATION LEVEL SERIALIZABLE").await?;
    for t in &order {
        let n: i64 = sqlx::query_scalar(&format!("SELECT COUNT(*) FROM {}", quoted(t)))
            .fetch_one(&mut *tx)
            .await?;
        // The migrations' own row: the default project.
        let seeded = if t == "projects" { 1 } else { 0 };
        if n > seeded {
            return Err(StoreError::Invalid(format!(
                "the destination is not fresh: its table {t} has {n} rows; copy into a new, \
                 empty database"
            )));
        }
    }
    for t in &order {
        sqlx::query(&format!("ALTER TABLE {} DISABLE TRIGGER USER", quoted(t)))
            .execute(&mut *tx)
            .await?;
    }
    sqlx::query("DELETE FROM projects")
        .execute(&mut *tx)
        .await?;
    let mut report = CopyReport {
        tables: Vec::new(),
        rows: 0,
    };
    for t in &order {
        let cols = columns(&mut tx, t).await?;
        let key = key(from, t).await?;
        let rows = select_all(from, t, &cols, &key).await?;
        let list = cols
            .iter()
            .map(|(c, _)| quoted(c))
            .collect::<Vec<_>>()
            .join(", ");
        let marks = (1..=cols.len())
            .map(|i| format!("${i}"))
            .collect::<Vec<_>>()
            .join(", ");
        let insert = format!("INSERT INTO {} ({list}) VALUES ({marks})", quoted(t));
        for r in &rows {
            let mut q = sqlx::query(&insert);
            for v in r {
                q = match v {
                    Value::Null => q.bind(None::<i64>),
                    Value::Int(i) => q.bind(*i),
                    Value::Real(f) => q.bind(*f),
                    Value::Text(s) => q.bind(s.clone()),
                    Value::Blob(b) => q.bind(b.clone()),
                };
            }
            q.execute(&mut *tx).await?;
        }
        // Identities go on after the highest copied id.
        if cols.iter().any(|(c, _)| c == "id") {
            sqlx::query(&format!(
                "SELECT CAST(setval(pg_get_serial_sequence($1, 'id'), \
                 COALESCE((SELECT MAX(id) FROM {}), 0) + 1, false) AS BIGINT) \
                 WHERE pg_get_serial_sequence($1, 'id') IS NOT NULL",
                quoted(t)
            ))
            .bind(t)
            .fetch_optional(&mut *tx)
            .await?;
        }
        let back = select_all(&mut *tx, t, &cols, &key).await?;
        let (sent, got) = (digest(&rows), digest(&back));
        if rows.len() != back.len() || sent != got {
            return Err(StoreError::Invalid(format!(
                "table {t}: {} rows read, {} in the destination, hashes {sent} and {got}: \
                 nothing was committed",
                rows.len(),
                back.len()
            )));
        }
        report.rows += rows.len() as u64;
        report.tables.push(TableCopy {
            table: t.clone(),
            rows: rows.len() as u64,
            sha256: sent,
        });
    }
    for t in &order {
        sqlx::query(&format!("ALTER TABLE {} ENABLE TRIGGER USER", quoted(t)))
            .execute(&mut *tx)
            .await?;
    }
    tx.commit().await?;
    Ok(report)
}
