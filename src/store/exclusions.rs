//! Labels kept out of training (migrations/0011_exclusions.sql): a whole labeler's or single
//! labels, each with who, when and why; including again stamps the row rather than deleting
//! it, so the table is the history. `project::dataset` reads the live ones ([`live`]) and is
//! the only place that applies them.
//!
//! A labeler belongs to one project (`labelers.project_id`) and names are unique on the
//! server, so a labeler's exclusion is keyed by the labeler, not by a project.

use std::collections::HashSet;

use crate::store::Pool;
use serde::{Deserialize, Serialize};
use sqlx::Transaction;

use super::{StoreError, now_ms, retry_busy};

/// What is excluded: every label of a labeler (also those they make later), or one label.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Target {
    Labeler(String),
    Label(i64),
}

impl std::fmt::Display for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Target::Labeler(n) => write!(f, "labeler {n:?}"),
            Target::Label(id) => write!(f, "label {id}"),
        }
    }
}

/// What disabling a labeler does with the labels they made: kept in training (the default, as
/// before exclusions existed: disabling ends access, it does not judge the work) or excluded.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum DisabledLabels {
    #[default]
    Keep,
    Exclude,
}

crate::serde_names!(DisabledLabels, "choice for a disabled labeler's labels");

/// A refusal: nothing was written.
#[derive(Debug, thiserror::Error)]
pub enum ExclusionError {
    #[error("no labeler named {0:?}")]
    UnknownLabeler(String),
    #[error("no label {0}")]
    UnknownLabel(i64),
    #[error("label {0} was undone: it is in no export or job already")]
    LabelUndone(i64),
    #[error("{target} is not of project {project:?}")]
    OtherProject { target: Target, project: String },
    #[error("{0} is already excluded (exclusion {1})")]
    AlreadyExcluded(Target, i64),
    #[error("{0} is not excluded")]
    NotExcluded(Target),
    #[error("a reason must be at most 2000 characters, got {0}")]
    ReasonTooLong(usize),
    #[error(transparent)]
    Store(#[from] StoreError),
}

impl From<sqlx::Error> for ExclusionError {
    fn from(e: sqlx::Error) -> Self {
        ExclusionError::Store(StoreError::Sql(e))
    }
}

/// One exclusion, live (`included_at` null) or ended, with the labeler it concerns.
#[derive(Clone, Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct Exclusion {
    pub id: i64,
    /// `labeler` (all their labels) or `label` (one).
    pub kind: String,
    /// The labeler excluded, or the one who made the excluded label.
    pub labeler: String,
    /// The excluded label (kind `label`).
    pub label_id: Option<i64>,
    /// The labeler's project.
    pub project: String,
    pub reason: String,
    /// An API token's name, or `cli:<user>`.
    pub excluded_by: String,
    /// ms since the epoch.
    pub excluded_at: i64,
    pub included_by: Option<String>,
    pub included_at: Option<i64>,
    pub include_reason: Option<String>,
}

const SELECT: &str = "SELECT e.id, CASE WHEN e.labeler_id IS NULL THEN 'label' ELSE 'labeler' END \
     AS kind, lb.name AS labeler, e.label_id, p.name AS project, e.reason, e.excluded_by, \
     e.excluded_at, e.included_by, e.included_at, e.include_reason \
     FROM exclusions e LEFT JOIN labels l ON l.id = e.label_id \
     JOIN labelers lb ON lb.id = COALESCE(e.labeler_id, l.labeler_id) \
     JOIN projects p ON p.id = lb.project_id";

fn checked_reason(reason: &str) -> Result<&str, ExclusionError> {
    let reason = reason.trim();
    let n = reason.chars().count();
    if n > 2000 {
        return Err(ExclusionError::ReasonTooLong(n));
    }
    Ok(reason)
}

/// The labeler (id, project) `target` concerns and, for a label, its id; refused when unknown,
/// undone or (with `project`) of another project.
async fn resolve(
    tx: &mut Transaction<'_, crate::store::Db>,
    target: &Target,
    project: Option<&str>,
) -> Result<(Option<i64>, Option<i64>), ExclusionError> {
    let (labeler, label, project_of): (Option<i64>, Option<i64>, String) = match target {
        Target::Labeler(name) => {
            let row: Option<(i64, String)> = sqlx::query_as(
                "SELECT lb.id, p.name FROM labelers lb JOIN projects p ON p.id = lb.project_id \
                 WHERE lb.name = $1",
            )
            .bind(name)
            .fetch_optional(&mut **tx)
            .await?;
            let (id, p) = row.ok_or_else(|| ExclusionError::UnknownLabeler(name.clone()))?;
            (Some(id), None, p)
        }
        Target::Label(id) => {
            let row: Option<(Option<i64>, String)> = sqlx::query_as(
                "SELECT l.undone_at, p.name FROM labels l JOIN pairs pr ON pr.id = l.pair_id \
                 JOIN batches b ON b.id = pr.batch_id JOIN projects p ON p.id = b.project_id \
                 WHERE l.id = $1",
            )
            .bind(id)
            .fetch_optional(&mut **tx)
            .await?;
            let (undone, p) = row.ok_or(ExclusionError::UnknownLabel(*id))?;
            if undone.is_some() {
                return Err(ExclusionError::LabelUndone(*id));
            }
            (None, Some(*id), p)
        }
    };
    if let Some(want) = project
        && want != project_of
    {
        return Err(ExclusionError::OtherProject {
            target: target.clone(),
            project: want.to_string(),
        });
    }
    Ok((labeler, label))
}

async fn live_id(
    tx: &mut Transaction<'_, crate::store::Db>,
    labeler: Option<i64>,
    label: Option<i64>,
) -> Result<Option<i64>, sqlx::Error> {
    sqlx::query_scalar(
        "SELECT id FROM exclusions WHERE included_at IS NULL \
         AND (labeler_id = $1 OR label_id = $2)",
    )
    .bind(labeler)
    .bind(label)
    .fetch_optional(&mut **tx)
    .await
}

async fn by_id(
    tx: &mut Transaction<'_, crate::store::Db>,
    id: i64,
) -> Result<Exclusion, sqlx::Error> {
    sqlx::query_as(&format!("{SELECT} WHERE e.id = $1"))
        .bind(id)
        .fetch_one(&mut **tx)
        .await
}

/// Inserts a live exclusion of labeler `labeler` unless one exists (what disabling with
/// [`DisabledLabels::Exclude`] does, inside its own transaction); returns it.
pub(super) async fn exclude_labeler_in(
    tx: &mut Transaction<'_, crate::store::Db>,
    labeler: i64,
    reason: &str,
    by: &str,
) -> Result<i64, sqlx::Error> {
    if let Some(id) = live_id(tx, Some(labeler), None).await? {
        return Ok(id);
    }
    sqlx::query_scalar(
        "INSERT INTO exclusions (labeler_id, reason, excluded_by, excluded_at) \
         VALUES ($1, $2, $3, $4) RETURNING id",
    )
    .bind(labeler)
    .bind(reason)
    .bind(by)
    .bind(now_ms())
    .fetch_one(&mut **tx)
    .await
}

/// Excludes `target` from training, recording `by` and `reason`. With `project`, the target
/// must be of that project. One `IMMEDIATE` transaction: every check before the write.
pub async fn exclude(
    pool: &Pool,
    target: &Target,
    project: Option<&str>,
    reason: &str,
    by: &str,
) -> Result<Exclusion, ExclusionError> {
    let reason = checked_reason(reason)?;
    retry_busy(&format!("excluding {target}"), move || async move {
        let mut tx = crate::store::begin_write(pool).await?;
        let (labeler, label) = match resolve(&mut tx, target, project).await {
            Ok(x) => x,
            Err(ExclusionError::Store(e)) => return Err(e),
            Err(e) => return Ok(Err(e)),
        };
        if let Some(id) = live_id(&mut tx, labeler, label).await? {
            return Ok(Err(ExclusionError::AlreadyExcluded(target.clone(), id)));
        }
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO exclusions (labeler_id, label_id, reason, excluded_by, excluded_at) \
             VALUES ($1, $2, $3, $4, $5) RETURNING id",
        )
        .bind(labeler)
        .bind(label)
        .bind(reason)
        .bind(by)
        .bind(now_ms())
        .fetch_one(&mut *tx)
        .await?;
        let e = by_id(&mut tx, id).await?;
        tx.commit().await?;
        Ok(Ok(e))
    })
    .await?
}

/// Ends the live exclusion of `target` (its labels go back into training), recording `by` and
/// `reason`; the row stays as history.
pub async fn include(
    pool: &Pool,
    target: &Target,
    project: Option<&str>,
    reason: &str,
    by: &str,
) -> Result<Exclusion, ExclusionError> {
    let reason = checked_reason(reason)?;
    retry_busy(&format!("including {target} again"), move || async move {
        let mut tx = crate::store::begin_write(pool).await?;
        let (labeler, label) = match resolve(&mut tx, target, project).await {
            Ok(x) => x,
            // An undone label may still hold an exclusion from before its undo.
            Err(ExclusionError::LabelUndone(_)) => (None, label_of(target)),
            Err(ExclusionError::Store(e)) => return Err(e),
            Err(e) => return Ok(Err(e)),
        };
        let Some(id) = live_id(&mut tx, labeler, label).await? else {
            return Ok(Err(ExclusionError::NotExcluded(target.clone())));
        };
        sqlx::query(
            "UPDATE exclusions SET included_by = $1, included_at = $2, include_reason = $3 \
             WHERE id = $4",
        )
        .bind(by)
        .bind(now_ms())
        .bind(reason)
        .bind(id)
        .execute(&mut *tx)
        .await?;
        let e = by_id(&mut tx, id).await?;
        tx.commit().await?;
        Ok(Ok(e))
    })
    .await?
}

fn label_of(t: &Target) -> Option<i64> {
    match t {
        Target::Label(id) => Some(*id),
        Target::Labeler(_) => None,
    }
}

/// The exclusions, oldest first: only the live ones, or (`history`) all; of one project's
/// labelers with `project`.
pub async fn list(
    pool: &Pool,
    history: bool,
    project: Option<i64>,
) -> Result<Vec<Exclusion>, StoreError> {
    Ok(sqlx::query_as(&format!(
        "{SELECT} WHERE ($1 OR e.included_at IS NULL) AND ($2 IS NULL OR lb.project_id = $2) \
         ORDER BY e.id"
    ))
    .bind(history)
    .bind(project)
    .fetch_all(pool)
    .await?)
}

/// The live exclusions as the label selection applies them: excluded labelers by name, and
/// single excluded labels by id.
#[derive(Clone, Debug, Default)]
pub struct Live {
    pub labelers: HashSet<String>,
    pub labels: HashSet<i64>,
}

impl Live {
    pub fn excludes(&self, labeler: &str, label: i64) -> bool {
        self.labels.contains(&label) || self.labelers.contains(labeler)
    }
}

pub async fn live(pool: &Pool) -> Result<Live, StoreError> {
    let rows: Vec<(Option<String>, Option<i64>)> = sqlx::query_as(
        "SELECT lb.name, e.label_id FROM exclusions e \
         LEFT JOIN labelers lb ON lb.id = e.labeler_id WHERE e.included_at IS NULL",
    )
    .fetch_all(pool)
    .await?;
    let mut live = Live::default();
    for (name, label) in rows {
        if let Some(n) = name {
            live.labelers.insert(n);
        }
        if let Some(l) = label {
            live.labels.insert(l);
        }
    }
    Ok(live)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::auth;
    use crate::store::labels::tests::{answer, fixture};
    use crate::store::labels::{self, Choice, RepeatGap};

    /// ann labels two pairs, bob one; returns the label ids (ann's two, bob's).
    async fn labeled() -> (Pool, Vec<i64>) {
        let mut f = fixture(3, 2, false).await;
        let mut c = f.pool.acquire().await.unwrap();
        let gap = RepeatGap::default();
        let held = labels::lease(&mut c, &mut f.rng, f.ann, 2, 1000, 60_000, gap)
            .await
            .unwrap();
        for h in &held {
            labels::submit(&mut c, f.ann, &answer(&h.id, Choice::Left), 1001)
                .await
                .unwrap();
        }
        let bobs = labels::lease(&mut c, &mut f.rng, f.bob, 1, 1000, 60_000, gap)
            .await
            .unwrap();
        labels::submit(&mut c, f.bob, &answer(&bobs[0].id, Choice::Right), 1002)
            .await
            .unwrap();
        drop(c);
        let ids: Vec<i64> = sqlx::query_scalar("SELECT id FROM labels ORDER BY id")
            .fetch_all(&f.pool)
            .await
            .unwrap();
        assert_eq!(ids.len(), 3);
        (f.pool, ids)
    }

    async fn rows(pool: &Pool) -> i64 {
        sqlx::query_scalar("SELECT COUNT(*) FROM exclusions")
            .fetch_one(pool)
            .await
            .unwrap()
    }

    #[tokio::test]
    async fn exclude_and_include_keep_history() {
        let (pool, ids) = labeled().await;
        let ann = Target::Labeler("ann".into());
        let e = exclude(&pool, &ann, None, " spam ", "tok").await.unwrap();
        assert_eq!((e.kind.as_str(), e.labeler.as_str()), ("labeler", "ann"));
        assert_eq!((e.reason.as_str(), e.project.as_str()), ("spam", "default"));
        let one = exclude(&pool, &Target::Label(ids[2]), None, "", "cli:me")
            .await
            .unwrap();
        assert_eq!((one.kind.as_str(), one.labeler.as_str()), ("label", "bob"));
        let l = live(&pool).await.unwrap();
        assert!(l.excludes("ann", 12345) && l.excludes("bob", ids[2]));
        assert!(!l.excludes("bob", ids[2] + 1));
        // Twice is refused, naming the live exclusion.
        let again = exclude(&pool, &ann, None, "", "tok").await.unwrap_err();
        assert!(matches!(again, ExclusionError::AlreadyExcluded(_, id) if id == e.id));
        let back = include(&pool, &ann, None, "fine after all", "tok2")
            .await
            .unwrap();
        assert_eq!(back.id, e.id);
        assert_eq!(back.included_by.as_deref(), Some("tok2"));
        assert!(!live(&pool).await.unwrap().labelers.contains("ann"));
        assert!(matches!(
            include(&pool, &ann, None, "", "tok").await.unwrap_err(),
            ExclusionError::NotExcluded(_)
        ));
        // History keeps the ended row; the live listing does not.
        assert_eq!(list(&pool, true, None).await.unwrap().len(), 2);
        assert_eq!(list(&pool, false, None).await.unwrap().len(), 1);
        // Excluded again: a new row.
        let e2 = exclude(&pool, &ann, None, "", "tok").await.unwrap();
        assert_ne!(e2.id, e.id);
        assert_eq!(rows(&pool).await, 3);
    }

    #[tokio::test]
    async fn refusals_write_nothing() {
        let (pool, ids) = labeled().await;
        let cases = [
            (Target::Labeler("nobody".into()), None),
            (Target::Label(ids[2] + 100), None),
            (Target::Labeler("ann".into()), Some("elsewhere")),
        ];
        for (t, p) in cases {
            let e = exclude(&pool, &t, p, "", "tok").await.unwrap_err();
            assert!(
                matches!(
                    e,
                    ExclusionError::UnknownLabeler(_)
                        | ExclusionError::UnknownLabel(_)
                        | ExclusionError::OtherProject { .. }
                ),
                "{t}: {e}"
            );
        }
        let long = "x".repeat(2001);
        assert!(matches!(
            exclude(&pool, &Target::Label(ids[0]), None, &long, "tok").await,
            Err(ExclusionError::ReasonTooLong(2001))
        ));
        sqlx::query("UPDATE labels SET undone_at = 5 WHERE id = $1")
            .bind(ids[0])
            .execute(&pool)
            .await
            .unwrap();
        assert!(matches!(
            exclude(&pool, &Target::Label(ids[0]), None, "", "tok").await,
            Err(ExclusionError::LabelUndone(_))
        ));
        assert_eq!(rows(&pool).await, 0);
    }

    #[tokio::test]
    async fn disabling_excludes_only_when_asked() {
        let (pool, _) = labeled().await;
        auth::disable_labeler_with(&pool, "bob", DisabledLabels::Keep, "tok")
            .await
            .unwrap();
        assert!(live(&pool).await.unwrap().labelers.is_empty());
        let found = auth::disable_labeler_with(&pool, "ann", DisabledLabels::Exclude, "tok")
            .await
            .unwrap();
        assert!(found);
        let l = live(&pool).await.unwrap();
        assert!(l.labelers.contains("ann") && !l.labelers.contains("bob"));
        let shown = auth::labelers(&pool).await.unwrap();
        let ann = shown.iter().find(|l| l.name == "ann").unwrap();
        let bob = shown.iter().find(|l| l.name == "bob").unwrap();
        assert!(ann.disabled && ann.labels_excluded);
        assert!(bob.disabled && !bob.labels_excluded);
        // Disabling again with exclude keeps the one live row.
        auth::disable_labeler_with(&pool, "ann", DisabledLabels::Exclude, "tok")
            .await
            .unwrap();
        assert_eq!(rows(&pool).await, 1);
        assert!(
            !auth::disable_labeler_with(&pool, "nobody", DisabledLabels::Exclude, "tok")
                .await
                .unwrap()
        );
        assert_eq!(rows(&pool).await, 1);
    }
}
