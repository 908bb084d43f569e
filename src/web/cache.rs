//! One small cache type for the server's short-lived answers (open-pair counts, a labeler's
//! touched pairs, looked-up sessions): each entry is trusted for a fixed time after it was
//! put, then asked for again. Callers hold it behind their own lock, so a check and a put
//! that must agree (the session cache's access epoch) happen under one lock.

use std::collections::HashMap;
use std::hash::Hash;

/// Entries trusted for `ttl_ms` milliseconds after they were put; past `max_entries`, stale
/// entries are dropped on the next put (and if all are fresh, the whole map).
#[derive(Debug)]
pub struct TtlCache<K, V> {
    ttl_ms: i64,
    max_entries: usize,
    entries: HashMap<K, (i64, V)>,
}

impl<K: Eq + Hash, V: Clone> TtlCache<K, V> {
    pub fn new(ttl_ms: i64, max_entries: usize) -> TtlCache<K, V> {
        TtlCache {
            ttl_ms,
            max_entries,
            entries: HashMap::new(),
        }
    }

    /// The value put for `key` less than the TTL before `now` (milliseconds).
    pub fn get(&self, key: &K, now: i64) -> Option<V> {
        match self.entries.get(key) {
            Some((at, v)) if now - at < self.ttl_ms => Some(v.clone()),
            _ => None,
        }
    }

    pub fn put(&mut self, key: K, value: V, now: i64) {
        if self.entries.len() >= self.max_entries {
            let ttl = self.ttl_ms;
            self.entries.retain(|_, (at, _)| now - *at < ttl);
            if self.entries.len() >= self.max_entries {
                self.entries.clear();
            }
        }
        self.entries.insert(key, (now, value));
    }

    pub fn remove(&mut self, key: &K) {
        self.entries.remove(key);
    }

    pub fn clear(&mut self) {
        self.entries.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_entry_is_trusted_for_its_ttl_then_asked_for_again() {
        let mut c = TtlCache::new(1000, 10);
        c.put(1, "a", 5_000);
        assert_eq!(c.get(&1, 5_000), Some("a"));
        assert_eq!(c.get(&1, 5_999), Some("a"));
        assert_eq!(c.get(&1, 6_000), None);
        assert_eq!(c.get(&2, 5_000), None);
        c.remove(&1);
        assert_eq!(c.get(&1, 5_000), None);
    }

    #[test]
    fn a_full_cache_drops_stale_entries_first_and_never_grows_past_its_bound() {
        let mut c = TtlCache::new(1000, 3);
        c.put(1, 1, 0);
        c.put(2, 2, 0);
        c.put(3, 3, 900);
        // Full: 1 and 2 are stale at 1,500 and go; 3 stays.
        c.put(4, 4, 1_500);
        assert_eq!(c.entries.len(), 2);
        assert_eq!(c.get(&3, 1_500), Some(3));
        c.put(5, 5, 1_500);
        // Full of fresh entries: cleared rather than grown.
        c.put(6, 6, 1_600);
        assert_eq!(c.entries.len(), 1);
        assert_eq!(c.get(&6, 1_600), Some(6));
    }
}
