//! Rate-limited warnings: a stream of like warnings (a rejection reason, a
//! failing publisher) logs its first, then at most one per [`WARN_EVERY`]
//! with the count of those not logged, so a flood of bad input cannot
//! flood the log.

use std::collections::HashMap;
use std::hash::Hash;
use std::ops::Index;
use std::time::{Duration, Instant};

/// One `warn!` per stream per this long.
pub const WARN_EVERY: Duration = Duration::from_secs(1);

/// Streams of warnings by key (`()` for a single stream); no I/O: the
/// caller logs when [`Warner::due`] says so, and passes the time.
#[derive(Debug, Clone)]
pub struct Warner<K = ()> {
    /// Per stream: when it was last logged, and how many since.
    last: HashMap<K, (Instant, u64)>,
}

impl<K> Default for Warner<K> {
    fn default() -> Self {
        Self { last: HashMap::new() }
    }
}

impl<K: Hash + Eq> Warner<K> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Whether to log `key`'s warning at `now`, and if so how many of its
    /// stream were not logged since the last that was.
    pub fn due(&mut self, key: K, now: Instant) -> Option<u64> {
        match self.last.get_mut(&key) {
            Some((at, quiet)) if now.saturating_duration_since(*at) < WARN_EVERY => {
                *quiet += 1;
                None
            }
            Some((at, quiet)) => {
                *at = now;
                Some(std::mem::take(quiet))
            }
            None => {
                self.last.insert(key, (now, 0));
                Some(0)
            }
        }
    }
}

/// When `key`'s stream was last logged, and how many since.
///
/// # Panics
/// If nothing was warned for `key`.
impl<K: Hash + Eq> Index<&K> for Warner<K> {
    type Output = (Instant, u64);

    fn index(&self, key: &K) -> &(Instant, u64) {
        &self.last[key]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_is_logged_then_one_per_period_with_the_count_not_logged() {
        let mut w = Warner::new();
        let t0 = Instant::now();
        let ms = |n: u64| t0 + Duration::from_millis(n);
        assert_eq!(w.due((), ms(0)), Some(0));
        assert_eq!(w.due((), ms(400)), None);
        assert_eq!(w.due((), ms(999)), None);
        assert_eq!(w.due((), ms(1000)), Some(2));
        assert_eq!(w.due((), ms(1500)), None);
        assert_eq!(w[&()], (ms(1000), 1));
        assert_eq!(w.due((), ms(5000)), Some(1));
        assert_eq!(w.due((), ms(6000)), Some(0));
    }

    #[test]
    fn streams_are_limited_apart() {
        let mut w = Warner::new();
        let t0 = Instant::now();
        assert_eq!(w.due("a", t0), Some(0));
        assert_eq!(w.due("b", t0), Some(0));
        assert_eq!(w.due("a", t0), None);
        assert_eq!(w[&"a"], (t0, 1));
        assert_eq!(w[&"b"], (t0, 0));
    }
}
