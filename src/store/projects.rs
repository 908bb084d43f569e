//! Projects (labeling campaigns): several per server, each with its env, the question and
//! instructions its labelers see, example clips of good and bad behaviour, its batches and its
//! labelers (a labeler belongs to one project and is only given its pairs). Project 1,
//! `default`, holds everything made before projects and takes any env.

use crate::store::Pool;
use serde::Serialize;

use super::auth::checked_name;
use super::{StoreError, now_ms};

/// The project of data made without naming one.
pub const DEFAULT: &str = "default";

/// The default project's question (also what a new project asks unless told otherwise).
pub const DEFAULT_QUESTION: &str = "Which robot does the task better? Watch both.";

/// Longest question and instructions accepted (characters).
pub const MAX_QUESTION: usize = 500;
pub const MAX_INSTRUCTIONS: usize = 20_000;

#[derive(Clone, Debug, PartialEq, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct Project {
    pub id: i64,
    pub name: String,
    /// The one env its batches hold; absent: any (the default project).
    pub env_id: Option<String>,
    /// What the labeling page asks.
    pub question: String,
    /// Longer instructions shown on a labeler's first visit and on the `i` key (plain text;
    /// blank lines split paragraphs).
    pub instructions: String,
    /// Human labels wanted per pair of its batches, unless a batch says otherwise.
    pub labels_per_pair: i64,
    pub created_at: i64,
}

/// A project with its counts, for the list.
#[derive(Clone, Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct ProjectSummary {
    #[sqlx(flatten)]
    #[serde(flatten)]
    pub project: Project,
    pub batches: i64,
    pub pairs: i64,
    pub labelers: i64,
    pub labels: i64,
    pub examples: i64,
}

/// What a new project is made of.
#[derive(Clone, Debug, Default)]
pub struct NewProject {
    pub name: String,
    pub env_id: Option<String>,
    /// `None`: [`DEFAULT_QUESTION`].
    pub question: Option<String>,
    pub instructions: String,
    /// `None`: 1.
    pub labels_per_pair: Option<u32>,
}

const COLS: &str = "id, name, env_id, question, instructions, labels_per_pair, created_at";

fn checked_question(q: &str) -> Result<&str, StoreError> {
    let q = q.trim();
    if q.is_empty() || q.chars().count() > MAX_QUESTION {
        return Err(StoreError::Invalid(format!(
            "a project's question must be 1 to {MAX_QUESTION} characters"
        )));
    }
    Ok(q)
}

fn checked_instructions(i: &str) -> Result<&str, StoreError> {
    if i.chars().count() > MAX_INSTRUCTIONS {
        return Err(StoreError::Invalid(format!(
            "a project's instructions must be at most {MAX_INSTRUCTIONS} characters, got {}",
            i.chars().count()
        )));
    }
    Ok(i.trim())
}

fn checked_labels_per_pair(k: u32) -> Result<u32, StoreError> {
    if k > 100 {
        return Err(StoreError::Invalid(format!(
            "labels per pair must be 0 (synthetic labels only) to 100, got {k}"
        )));
    }
    Ok(k)
}

pub async fn create(pool: &Pool, p: &NewProject) -> Result<Project, StoreError> {
    let name = checked_name("a project's name", &p.name)?;
    let question = checked_question(p.question.as_deref().unwrap_or(DEFAULT_QUESTION))?;
    let instructions = checked_instructions(&p.instructions)?;
    let k = checked_labels_per_pair(p.labels_per_pair.unwrap_or(1))?;
    let now = now_ms();
    let r: Result<Project, sqlx::Error> = sqlx::query_as(&format!(
        "INSERT INTO projects (name, env_id, question, instructions, created_at, labels_per_pair) \
         VALUES ($1, $2, $3, $4, $5, $6) RETURNING {COLS}"
    ))
    .bind(name)
    .bind(&p.env_id)
    .bind(question)
    .bind(instructions)
    .bind(now)
    .bind(k as i64)
    .fetch_one(pool)
    .await;
    match r {
        Err(sqlx::Error::Database(e)) if e.is_unique_violation() => Err(StoreError::Invalid(
            format!("a project named {name:?} already exists"),
        )),
        r => Ok(r?),
    }
}

/// What an edit changes (`None`: left as it is). A project's env is not editable: its batches
/// hold that env.
#[derive(Clone, Debug, Default)]
pub struct ProjectEdit {
    pub question: Option<String>,
    pub instructions: Option<String>,
    /// For batches added from now on (a batch keeps the redundancy it was made with).
    pub labels_per_pair: Option<u32>,
}

/// Changes project `name` (checked as [`create`] checks); gives it back as it is now.
pub async fn update(pool: &Pool, name: &str, e: &ProjectEdit) -> Result<Project, StoreError> {
    let p = named(pool, name).await?;
    let question = e.question.as_deref().map(checked_question).transpose()?;
    let instructions = e
        .instructions
        .as_deref()
        .map(checked_instructions)
        .transpose()?;
    let k = e.labels_per_pair.map(checked_labels_per_pair).transpose()?;
    Ok(sqlx::query_as(&format!(
        "UPDATE projects SET question = COALESCE($2, question), \
         instructions = COALESCE($3, instructions), \
         labels_per_pair = COALESCE($4, labels_per_pair) WHERE id = $1 RETURNING {COLS}"
    ))
    .bind(p.id)
    .bind(question)
    .bind(instructions)
    .bind(k.map(|k| k as i64))
    .fetch_one(pool)
    .await?)
}

pub async fn by_name(pool: &Pool, name: &str) -> Result<Option<Project>, StoreError> {
    Ok(
        sqlx::query_as(&format!("SELECT {COLS} FROM projects WHERE name = $1"))
            .bind(name.trim())
            .fetch_optional(pool)
            .await?,
    )
}

/// The project named `name`, or an error naming it and the projects there are.
pub async fn named(pool: &Pool, name: &str) -> Result<Project, StoreError> {
    if let Some(p) = by_name(pool, name).await? {
        return Ok(p);
    }
    let names: Vec<String> = sqlx::query_scalar("SELECT name FROM projects ORDER BY id")
        .fetch_all(pool)
        .await?;
    Err(StoreError::Invalid(format!(
        "no project named {name:?} (there are: {})",
        names.join(", ")
    )))
}

pub async fn by_id(pool: &Pool, id: i64) -> Result<Option<Project>, StoreError> {
    Ok(
        sqlx::query_as(&format!("SELECT {COLS} FROM projects WHERE id = $1"))
            .bind(id)
            .fetch_optional(pool)
            .await?,
    )
}

pub async fn list(pool: &Pool) -> Result<Vec<ProjectSummary>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT p.id, p.name, p.env_id, p.question, p.instructions, p.labels_per_pair, \
         p.created_at, \
         (SELECT COUNT(*) FROM batches b WHERE b.project_id = p.id) AS batches, \
         (SELECT COUNT(*) FROM pairs q JOIN batches b ON b.id = q.batch_id \
          WHERE b.project_id = p.id) AS pairs, \
         (SELECT COUNT(*) FROM labelers l WHERE l.project_id = p.id) AS labelers, \
         (SELECT COUNT(*) FROM labels x JOIN pairs q ON q.id = x.pair_id \
          JOIN batches b ON b.id = q.batch_id \
          WHERE b.project_id = p.id AND x.undone_at IS NULL) AS labels, \
         (SELECT COUNT(*) FROM project_examples e WHERE e.project_id = p.id) AS examples \
         FROM projects p ORDER BY p.id",
    )
    .fetch_all(pool)
    .await?)
}

/// Good or bad behaviour.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExampleKind {
    Good,
    Bad,
}

crate::serde_names!(ExampleKind, "example kind");

/// An example clip of a project.
#[derive(Clone, Debug, PartialEq, Serialize, sqlx::FromRow)]
pub struct Example {
    pub id: i64,
    pub project_id: i64,
    pub kind: ExampleKind,
    pub caption: String,
    pub video: String,
    pub poster: String,
}

pub async fn add_example(
    pool: &Pool,
    project: i64,
    kind: ExampleKind,
    caption: &str,
    video: &str,
    poster: &str,
) -> Result<i64, StoreError> {
    if caption.chars().count() > MAX_QUESTION {
        return Err(StoreError::Invalid(format!(
            "an example's caption must be at most {MAX_QUESTION} characters"
        )));
    }
    Ok(sqlx::query_scalar(
        "INSERT INTO project_examples (project_id, kind, caption, video, poster, created_at) \
         VALUES ($1, $2, $3, $4, $5, $6) RETURNING id",
    )
    .bind(project)
    .bind(kind)
    .bind(caption.trim())
    .bind(video)
    .bind(poster)
    .bind(now_ms())
    .fetch_one(pool)
    .await?)
}

/// A project's examples, good ones first, in the order they were added.
pub async fn examples(pool: &Pool, project: i64) -> Result<Vec<Example>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT id, project_id, kind, caption, video, poster FROM project_examples \
         WHERE project_id = $1 ORDER BY kind = 'bad', id",
    )
    .bind(project)
    .fetch_all(pool)
    .await?)
}

pub async fn example(pool: &Pool, id: i64) -> Result<Option<Example>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT id, project_id, kind, caption, video, poster FROM project_examples WHERE id = $1",
    )
    .bind(id)
    .fetch_optional(pool)
    .await?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn projects_are_named_once_checked_and_listed_with_their_counts() {
        let pool = crate::store::memory_pool().await;
        let d = named(&pool, DEFAULT).await.unwrap();
        assert_eq!((d.id, d.env_id.as_deref()), (1, None));
        let p = create(
            &pool,
            &NewProject {
                name: " reach ".into(),
                env_id: Some("Pusher-v5".into()),
                question: None,
                instructions: "Push the puck.\n\nIgnore the arm's colour.".into(),
                labels_per_pair: Some(3),
            },
        )
        .await
        .unwrap();
        assert_eq!((p.name.as_str(), p.labels_per_pair), ("reach", 3));
        assert_eq!(p.question, DEFAULT_QUESTION);
        let again = create(
            &pool,
            &NewProject {
                name: "reach".into(),
                ..Default::default()
            },
        )
        .await
        .unwrap_err();
        assert!(again.to_string().contains("already exists"), "{again}");
        let long = create(
            &pool,
            &NewProject {
                name: "x".into(),
                question: Some("?".repeat(MAX_QUESTION + 1)),
                ..Default::default()
            },
        )
        .await
        .unwrap_err();
        assert!(long.to_string().contains("question"), "{long}");
        let missing = named(&pool, "nope").await.unwrap_err().to_string();
        assert!(
            missing.contains("\"nope\"") && missing.contains("default, reach"),
            "{missing}"
        );
        add_example(&pool, p.id, ExampleKind::Bad, "drops it", "v1", "p1")
            .await
            .unwrap();
        add_example(&pool, p.id, ExampleKind::Good, "pushes it", "v2", "p2")
            .await
            .unwrap();
        let ex = examples(&pool, p.id).await.unwrap();
        assert_eq!(
            ex.iter().map(|e| e.kind).collect::<Vec<_>>(),
            [ExampleKind::Good, ExampleKind::Bad]
        );
        let l = list(&pool).await.unwrap();
        assert_eq!(l.len(), 2);
        assert_eq!((l[1].project.id, l[1].examples, l[1].pairs), (p.id, 2, 0));
    }
}

crate::sql_text!(ExampleKind { Good => "good", Bad => "bad" });
