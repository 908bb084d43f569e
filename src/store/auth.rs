//! API tokens, labelers (invite links) and labeler sessions. Secrets are stored as SHA-256
//! hashes only; a looked-up hash is compared again in constant time.
//!
//! Every write here is either one statement or a transaction begun `IMMEDIATE` (the write lock
//! taken before the first read), and runs through [`retry_busy`]: taking access back must land
//! while labelers keep the database busy, also from a second process (`pairlab labeler
//! disable` beside the server).

use crate::store::Pool;
use serde::Serialize;
use subtle::ConstantTimeEq;

use super::exclusions::DisabledLabels;
use super::{StoreError, new_secret, now_ms, retry_busy, token_hash};

/// What a token may do (`api_tokens.role`, TEXT with the serde spellings).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Everything: the admin page, creating labelers and tokens, jobs.
    Admin,
    /// Read-only API access (export, stats).
    Reader,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Admin => "admin",
            Role::Reader => "reader",
        }
    }
    pub fn parse(s: &str) -> Option<Role> {
        match s {
            "admin" => Some(Role::Admin),
            "reader" => Some(Role::Reader),
            _ => None,
        }
    }
}

/// Records `token` (chosen by the caller, e.g. from PAIRLAB_ADMIN_TOKEN) unless it is known.
pub async fn ensure_token(
    pool: &Pool,
    name: &str,
    role: Role,
    token: &str,
) -> Result<(), StoreError> {
    insert_token(pool, name, role, token, None).await
}

async fn insert_token(
    pool: &Pool,
    name: &str,
    role: Role,
    token: &str,
    expires_at: Option<i64>,
) -> Result<(), StoreError> {
    let hash = token_hash(token);
    let hash = &hash;
    retry_busy("recording a token", move || async move {
        sqlx::query(
            "INSERT INTO api_tokens (name, role, token_hash, created_at, expires_at) \
             VALUES ($1, $2, $3, $4, $5) \
             ON CONFLICT (token_hash) DO UPDATE SET revoked_at = NULL WHERE api_tokens.name = 'from config'",
        )
        .bind(name)
        .bind(role)
        .bind(hash)
        .bind(now_ms())
        .bind(expires_at)
        .execute(pool)
        .await?;
        Ok(())
    })
    .await
}

/// `<data>/auth.epoch`: touched after every change that takes access back (a disabled
/// labeler, a revoked token, sessions pushed out), by whichever process made it; a server
/// that caches sessions drops its cache when the file's modification time changes, so the
/// change holds from the next request on.
pub fn epoch_path(data: &std::path::Path) -> std::path::PathBuf {
    data.join("auth.epoch")
}

/// Marks an access change (see [`epoch_path`]): rewrites the file, which moves its mtime —
/// strictly: a filesystem stamps mtimes from a coarse clock (a few ms), so a change within
/// the same tick as the one before (a labeler joining, then `labeler disable`) would leave the
/// mtime as it was and a server's cache unaware; the mtime is then set past the old one.
pub fn touch_epoch(data: &std::path::Path) -> std::io::Result<()> {
    let path = epoch_path(data);
    let before = std::fs::metadata(&path).and_then(|m| m.modified()).ok();
    std::fs::write(&path, now_ms().to_string())?;
    let file = std::fs::File::options().write(true).open(&path)?;
    let after = file.metadata()?.modified()?;
    if let Some(before) = before
        && after <= before
    {
        file.set_modified(before + std::time::Duration::from_micros(1))?;
    }
    Ok(())
}

/// The name of the token the server's `--admin-token` registers.
pub const CONFIG_TOKEN: &str = "from config";

/// Revokes every `from config` token other than `current` (the one configured now, if any):
/// an admin token given by flag lives only as long as the flag does. Returns how many.
pub async fn retire_config_tokens(pool: &Pool, current: Option<&str>) -> Result<u64, StoreError> {
    let keep = current.map(token_hash).unwrap_or_default();
    let keep = &keep;
    retry_busy("retiring --admin-token tokens", move || async move {
        Ok(sqlx::query(
            "UPDATE api_tokens SET revoked_at = $1 \
             WHERE name = $2 AND revoked_at IS NULL AND token_hash != $3",
        )
        .bind(now_ms())
        .bind(CONFIG_TOKEN)
        .bind(keep)
        .execute(pool)
        .await?
        .rows_affected())
    })
    .await
}

/// Revokes the live tokens named `name`; returns how many (0: none by that name).
/// One statement: nothing read first.
pub async fn revoke_token(pool: &Pool, name: &str) -> Result<u64, StoreError> {
    retry_busy(&format!("revoking token {name:?}"), move || async move {
        Ok(sqlx::query(
            "UPDATE api_tokens SET revoked_at = $1 WHERE name = $2 AND revoked_at IS NULL",
        )
        .bind(now_ms())
        .bind(name)
        .execute(pool)
        .await?
        .rows_affected())
    })
    .await
}

/// A token as listed (never its secret).
#[derive(Clone, Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct TokenInfo {
    pub id: i64,
    pub name: String,
    pub role: Role,
    pub created_at: i64,
    pub expires_at: Option<i64>,
    pub revoked_at: Option<i64>,
}

pub async fn tokens(pool: &Pool) -> Result<Vec<TokenInfo>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT id, name, role, created_at, expires_at, revoked_at FROM api_tokens ORDER BY id",
    )
    .fetch_all(pool)
    .await?)
}

/// Makes a new token; returns it (the only time it exists outside the caller's hands).
/// Makes a new token, valid for `ttl_ms` if given (else until revoked); returns it.
pub async fn create_token(
    pool: &Pool,
    name: &str,
    role: Role,
    ttl_ms: Option<i64>,
) -> Result<String, StoreError> {
    let name = checked_name("a token's name", name)?;
    if name == CONFIG_TOKEN {
        return Err(StoreError::Invalid(format!(
            "{CONFIG_TOKEN:?} is the name of the server's --admin-token; choose another"
        )));
    }
    let token = new_secret();
    insert_token(pool, name, role, &token, ttl_ms.map(|t| now_ms() + t)).await?;
    Ok(token)
}

pub async fn count_tokens(pool: &Pool, role: Role) -> Result<i64, StoreError> {
    Ok(sqlx::query_scalar(
        "SELECT COUNT(*) FROM api_tokens WHERE role = $1 AND revoked_at IS NULL \
             AND (expires_at IS NULL OR expires_at > $2)",
    )
    .bind(role)
    .bind(now_ms())
    .fetch_one(pool)
    .await?)
}

/// A looked-up token: its role and the hash that found it (compared again in constant time).
#[derive(sqlx::FromRow)]
struct TokenHit {
    role: Role,
    token_hash: Vec<u8>,
}

/// The role and name of a bearer token, if it is a live one (who made a change).
pub async fn token_who(pool: &Pool, token: &str) -> Result<Option<(Role, String)>, StoreError> {
    let hash = token_hash(token);
    let row: Option<(Role, String, Vec<u8>)> = sqlx::query_as(
        "SELECT role, name, token_hash FROM api_tokens WHERE token_hash = $1 \
         AND revoked_at IS NULL AND (expires_at IS NULL OR expires_at > $2)",
    )
    .bind(&hash)
    .bind(now_ms())
    .fetch_optional(pool)
    .await?;
    Ok(row.and_then(|(role, name, h)| bool::from(h.ct_eq(&hash)).then_some((role, name))))
}

/// The role of a bearer token, if it is a live one.
pub async fn token_role(pool: &Pool, token: &str) -> Result<Option<Role>, StoreError> {
    let hash = token_hash(token);
    let row: Option<TokenHit> = sqlx::query_as(
        "SELECT role, token_hash FROM api_tokens WHERE token_hash = $1 AND revoked_at IS NULL \
         AND (expires_at IS NULL OR expires_at > $2)",
    )
    .bind(&hash)
    .bind(now_ms())
    .fetch_optional(pool)
    .await?;
    Ok(row.and_then(|r| bool::from(r.token_hash.ct_eq(&hash)).then_some(r.role)))
}

#[derive(Clone, Debug, Serialize, sqlx::FromRow, utoipa::ToSchema)]
pub struct Labeler {
    pub id: i64,
    pub name: String,
    pub created_at: i64,
    #[sqlx(try_from = "crate::store::Flag")]
    pub disabled: bool,
    /// The project whose pairs they label.
    pub project_id: i64,
    /// Their labels are kept out of training (a live labeler exclusion, `store::exclusions`).
    #[sqlx(try_from = "crate::store::Flag")]
    pub labels_excluded: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct NewLabeler {
    pub labeler: Labeler,
    /// The secret of the invite link `/join/<invite>`; shown once.
    pub invite: String,
}

/// A name shown to people (labelers, tokens): trimmed, 1 to 100 characters of printable text —
/// no control characters (NUL, newlines, escapes), no bidirectional overrides or isolates
/// (U+202A–U+202E, U+2066–U+2069, which make a name display as another), no zero-width or
/// other invisible format characters.
pub fn checked_name<'a>(what: &str, name: &'a str) -> Result<&'a str, StoreError> {
    let name = name.trim();
    let n = name.chars().count();
    if n == 0 || n > 100 {
        return Err(StoreError::Invalid(format!(
            "{what} must be 1 to 100 characters, got {n}"
        )));
    }
    let invisible = |c: char| {
        c.is_control()
            || matches!(c, '\u{200B}'..='\u{200F}' | '\u{202A}'..='\u{202E}' | '\u{2060}'..='\u{2069}' | '\u{061C}' | '\u{FEFF}' | '\u{00AD}')
    };
    if let Some(c) = name.chars().find(|&c| invisible(c)) {
        return Err(StoreError::Invalid(format!(
            "{what} must be printable text; it holds U+{:04X}",
            c as u32
        )));
    }
    Ok(name)
}

/// How long an invite link works unless told otherwise: 7 days.
pub const INVITE_TTL_MS: i64 = 7 * 24 * 3600 * 1000;

/// Sessions a labeler keeps at most (a new one pushes out the oldest).
pub const SESSIONS_PER_LABELER: i64 = 10;

/// Creates a labeler of project `project` (who is given only its pairs).
pub async fn create_labeler(
    pool: &Pool,
    name: &str,
    invite_ttl_ms: i64,
    project: i64,
) -> Result<NewLabeler, StoreError> {
    let name = checked_name("a labeler's name", name)?;
    let invite = new_secret();
    let now = now_ms();
    let hash = token_hash(&invite);
    let hash = &hash;
    // One statement: the unique name is the database's check, not a read before the write.
    let id = retry_busy(&format!("creating labeler {name:?}"), move || async move {
        let id: Result<i64, sqlx::Error> = sqlx::query_scalar(
            "INSERT INTO labelers (name, invite_hash, created_at, invite_expires_at, project_id) \
             VALUES ($1, $2, $3, $4, $5) RETURNING id",
        )
        .bind(name)
        .bind(hash)
        .bind(now)
        .bind(now + invite_ttl_ms)
        .bind(project)
        .fetch_one(pool)
        .await;
        match id {
            Err(sqlx::Error::Database(e)) if e.is_unique_violation() => Err(StoreError::Invalid(
                format!("a labeler named {name:?} already exists"),
            )),
            r => Ok(r?),
        }
    })
    .await?;
    Ok(NewLabeler {
        labeler: Labeler {
            id,
            name: name.to_string(),
            created_at: now,
            disabled: false,
            project_id: project,
            labels_excluded: false,
        },
        invite,
    })
}

pub async fn labelers(pool: &Pool) -> Result<Vec<Labeler>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT id, name, created_at, disabled_at IS NOT NULL AS disabled, project_id, \
         EXISTS (SELECT 1 FROM exclusions e WHERE e.labeler_id = labelers.id \
                 AND e.included_at IS NULL) AS labels_excluded \
         FROM labelers ORDER BY id",
    )
    .fetch_all(pool)
    .await?)
}

/// A labeler's session: the cookie's secret and the CSRF token its pages send back.
#[derive(Clone, Debug)]
pub struct Session {
    pub labeler: i64,
    pub name: String,
    /// The labeler's project.
    pub project: i64,
    pub csrf: String,
    /// When it expires (ms since the epoch).
    pub expires_at: i64,
}

/// A labeler found by an invite hash.
#[derive(sqlx::FromRow)]
struct Invited {
    id: i64,
    name: String,
    invite_hash: Vec<u8>,
    project_id: i64,
}

/// Opens a session for the invite's labeler; returns the cookie secret and the session.
pub async fn open_session(
    pool: &Pool,
    invite: &str,
    ttl_ms: i64,
) -> Result<Option<(String, Session)>, StoreError> {
    retry_busy("opening a session", || {
        open_session_once(pool, invite, ttl_ms)
    })
    .await
}

/// [`open_session`], one attempt: the labeler read and the session written in one
/// `IMMEDIATE` transaction, so a labeler disabled meanwhile (by another process) never gets a
/// session after the disable committed.
async fn open_session_once(
    pool: &Pool,
    invite: &str,
    ttl_ms: i64,
) -> Result<Option<(String, Session)>, StoreError> {
    let hash = token_hash(invite);
    let mut tx = crate::store::begin_write(pool).await?;
    let row: Option<Invited> = sqlx::query_as(
        "SELECT id, name, invite_hash, project_id FROM labelers WHERE invite_hash = $1 \
         AND disabled_at IS NULL \
         AND (invite_expires_at IS NULL OR invite_expires_at > $2)",
    )
    .bind(&hash)
    .bind(now_ms())
    .fetch_optional(&mut *tx)
    .await?;
    let Some(r) = row else { return Ok(None) };
    if !bool::from(r.invite_hash.ct_eq(&hash)) {
        return Ok(None);
    }
    let (secret, csrf, now) = (new_secret(), new_secret(), now_ms());
    sqlx::query(
        "INSERT INTO sessions (token_hash, labeler_id, csrf, created_at, expires_at) \
         VALUES ($1, $2, $3, $4, $5)",
    )
    .bind(token_hash(&secret))
    .bind(r.id)
    .bind(&csrf)
    .bind(now)
    .bind(now + ttl_ms)
    .execute(&mut *tx)
    .await?;
    // Expired sessions go, and a labeler keeps only their newest few: following an invite
    // link over and over cannot grow the table.
    sqlx::query("DELETE FROM sessions WHERE expires_at <= $1")
        .bind(now)
        .execute(&mut *tx)
        .await?;
    sqlx::query(
        "DELETE FROM sessions WHERE labeler_id = $1 AND token_hash NOT IN \
         (SELECT token_hash FROM sessions WHERE labeler_id = $1 \
          ORDER BY created_at DESC, token_hash DESC LIMIT $2)",
    )
    .bind(r.id)
    .bind(SESSIONS_PER_LABELER)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(Some((
        secret,
        Session {
            labeler: r.id,
            name: r.name,
            project: r.project_id,
            csrf,
            expires_at: now + ttl_ms,
        },
    )))
}

/// Disables the labeler named `name` and ends their sessions: their next request fails.
/// Returns whether there was such a labeler (a disabled one is left as it is).
///
/// One `IMMEDIATE` transaction (the write lock before the read: a deferred one failed with
/// `SQLITE_BUSY_SNAPSHOT` whenever a label was committed between its read and its write),
/// retried while the database is busy ([`retry_busy`]).
pub async fn disable_labeler(pool: &Pool, name: &str) -> Result<bool, StoreError> {
    disable_labeler_with(pool, name, DisabledLabels::Keep, "").await
}

/// [`disable_labeler`], with what becomes of their labels: with [`DisabledLabels::Exclude`] a
/// labeler exclusion (by `by`, reason `disabled`) is written in the same transaction, unless
/// one is live already.
pub async fn disable_labeler_with(
    pool: &Pool,
    name: &str,
    labels: DisabledLabels,
    by: &str,
) -> Result<bool, StoreError> {
    retry_busy(&format!("disabling labeler {name:?}"), || {
        disable_labeler_once(pool, name, labels, by)
    })
    .await
}

async fn disable_labeler_once(
    pool: &Pool,
    name: &str,
    labels: DisabledLabels,
    by: &str,
) -> Result<bool, StoreError> {
    let mut tx = crate::store::begin_write(pool).await?;
    let id: Option<i64> = sqlx::query_scalar("SELECT id FROM labelers WHERE name = $1")
        .bind(name)
        .fetch_optional(&mut *tx)
        .await?;
    let Some(id) = id else { return Ok(false) };
    sqlx::query("UPDATE labelers SET disabled_at = $1 WHERE id = $2 AND disabled_at IS NULL")
        .bind(now_ms())
        .bind(id)
        .execute(&mut *tx)
        .await?;
    sqlx::query("DELETE FROM sessions WHERE labeler_id = $1")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    if labels == DisabledLabels::Exclude {
        super::exclusions::exclude_labeler_in(&mut tx, id, "disabled", by).await?;
    }
    tx.commit().await?;
    Ok(true)
}

/// A new invite link for the labeler named `name` (the old one stops working), valid for
/// `ttl_ms`; the labeler is enabled again. `None`: no such labeler.
pub async fn new_invite(
    pool: &Pool,
    name: &str,
    ttl_ms: i64,
) -> Result<Option<String>, StoreError> {
    let invite = new_secret();
    let hash = token_hash(&invite);
    let hash = &hash;
    // One statement: nothing read first.
    let n = retry_busy(
        &format!("a new invite for labeler {name:?}"),
        move || async move {
            Ok(sqlx::query(
                "UPDATE labelers SET invite_hash = $1, invite_expires_at = $2, disabled_at = NULL \
             WHERE name = $3",
            )
            .bind(hash)
            .bind(now_ms() + ttl_ms)
            .bind(name)
            .execute(pool)
            .await?
            .rows_affected())
        },
    )
    .await?;
    Ok((n > 0).then_some(invite))
}

/// A session found by its hash, with its labeler's name.
#[derive(sqlx::FromRow)]
struct SessionHit {
    labeler_id: i64,
    name: String,
    project_id: i64,
    csrf: String,
    token_hash: Vec<u8>,
    expires_at: i64,
}

/// The live session of a cookie secret.
pub async fn session(pool: &Pool, secret: &str) -> Result<Option<Session>, StoreError> {
    let hash = token_hash(secret);
    let row: Option<SessionHit> = sqlx::query_as(
        "SELECT s.labeler_id, l.name, l.project_id, s.csrf, s.token_hash, s.expires_at \
         FROM sessions s \
         JOIN labelers l ON l.id = s.labeler_id \
         WHERE s.token_hash = $1 AND s.expires_at > $2 AND l.disabled_at IS NULL",
    )
    .bind(&hash)
    .bind(now_ms())
    .fetch_optional(pool)
    .await?;
    Ok(row.and_then(|r| {
        bool::from(r.token_hash.ct_eq(&hash)).then_some(Session {
            labeler: r.labeler_id,
            name: r.name,
            project: r.project_id,
            csrf: r.csrf,
            expires_at: r.expires_at,
        })
    }))
}

#[cfg(test)]
mod name_tests {
    use super::checked_name;

    #[test]
    fn names_are_printable_text() {
        assert_eq!(checked_name("a name", "  Ann Lee ").unwrap(), "Ann Lee");
        assert_eq!(checked_name("a name", "Zoë 李").unwrap(), "Zoë 李");
        for bad in [
            "",
            "   ",
            "ann\u{0}",
            "evil\u{202E}gnp.exe",
            "a\nb",
            "x\u{200B}y",
            "\u{2066}z",
        ] {
            let e = checked_name("a name", bad).unwrap_err().to_string();
            assert!(e.contains("a name"), "{bad:?}: {e}");
        }
        assert!(
            checked_name("a name", &"é".repeat(100)).is_ok(),
            "100 characters, 200 bytes"
        );
        assert!(checked_name("a name", &"a".repeat(101)).is_err());
    }
}

crate::sql_text!(Role { Admin => "admin", Reader => "reader" });
