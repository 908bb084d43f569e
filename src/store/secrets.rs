//! Secrets every server of a project shares (0013): the media padding key.

use crate::store::Pool;

use super::{StoreError, now_ms};

/// The project's media key: the stored one, or else `candidate` (a data dir's old
/// `media.key`, or fresh random bytes) stored now. The insert is made only if no key is
/// there, and the key is read back after it, so servers starting at once all end up with the
/// same key, whichever insert won.
pub async fn media_key(pool: &Pool, candidate: [u8; 32]) -> Result<[u8; 32], StoreError> {
    sqlx::query(
        "INSERT INTO secrets (name, value, created_at) VALUES ('media_key', $1, $2)
         ON CONFLICT (name) DO NOTHING",
    )
    .bind(candidate.to_vec())
    .bind(now_ms())
    .execute(pool)
    .await?;
    let v: Vec<u8> = sqlx::query_scalar("SELECT value FROM secrets WHERE name = 'media_key'")
        .fetch_one(pool)
        .await?;
    v.try_into().map_err(|v: Vec<u8>| {
        StoreError::Invalid(format!(
            "the stored media key is {} bytes, not 32; delete the secrets row 'media_key' to make a new one",
            v.len()
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn the_first_key_stored_is_the_one_everyone_gets() {
        let pool = crate::store::memory_pool().await;
        let a = media_key(&pool, [1; 32]).await.unwrap();
        assert_eq!(a, [1; 32]);
        // A second server with another candidate gets the first key.
        assert_eq!(media_key(&pool, [2; 32]).await.unwrap(), [1; 32]);
        sqlx::query("UPDATE secrets SET value = $1 WHERE name = 'media_key'")
            .bind(vec![0u8])
            .execute(&pool)
            .await
            .unwrap();
        let e = media_key(&pool, [3; 32]).await.unwrap_err().to_string();
        assert!(e.contains("1 bytes, not 32"), "{e}");
    }
}
