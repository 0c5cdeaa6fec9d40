//! Exponential backoff with full jitter.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::future::Future;
use std::sync::Mutex;
use std::time::Duration;

/// `delay(n) = uniform(0, min(cap, base * 2^(n-1)))` for the n-th retry
/// ("full jitter"), so retries of many jobs spread out instead of arriving
/// together.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    pub base: Duration,
    pub cap: Duration,
}

impl Backoff {
    /// The largest delay of the `attempt`-th retry (`attempt >= 1`).
    pub fn ceiling(&self, attempt: u32) -> Duration {
        let doublings = attempt.saturating_sub(1).min(62);
        let factor = 1u64 << doublings;
        let nanos = (self.base.as_nanos()).saturating_mul(u128::from(factor));
        let cap = self.cap.as_nanos();
        Duration::from_nanos(nanos.min(cap).min(u128::from(u64::MAX)) as u64)
    }

    /// A full-jitter delay for the `attempt`-th retry.
    pub fn delay(&self, attempt: u32, rng: &mut impl Rng) -> Duration {
        let ceiling = self.ceiling(attempt).as_nanos() as u64;
        Duration::from_nanos(rng.gen_range(0..=ceiling))
    }
}

/// The seeded jitter source shared by the workers and the callback task.
#[derive(Debug)]
pub(crate) struct Jitter(Mutex<ChaCha8Rng>);

impl Jitter {
    pub(crate) fn new(seed: u64) -> Jitter {
        Jitter(Mutex::new(ChaCha8Rng::seed_from_u64(seed)))
    }

    /// A full-jitter delay of the `attempt`-th retry.
    pub(crate) fn delay(&self, backoff: &Backoff, attempt: u32) -> Duration {
        let mut rng = self.0.lock().unwrap_or_else(|e| e.into_inner());
        backoff.delay(attempt, &mut *rng)
    }
}

/// Runs a storage write, trying again a few times on a database error (a
/// lost lease is an answer, not an error). `None` if it never worked.
pub(crate) async fn persist<T, E, F, Fut>(what: &str, mut op: F) -> Option<T>
where
    E: std::fmt::Display,
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, E>>,
{
    let mut pause = Duration::from_millis(100);
    for attempt in 1..=4 {
        match op().await {
            Ok(v) => return Some(v),
            Err(e) if attempt < 4 => {
                tracing::warn!(error = %e, attempt, "could not {what}; trying again");
                tokio::time::sleep(pause).await;
                pause *= 4;
            }
            Err(e) => tracing::error!(error = %e, "could not {what}"),
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ceiling_doubles_up_to_the_cap() {
        let b = Backoff {
            base: Duration::from_secs(1),
            cap: Duration::from_secs(10),
        };
        let c: Vec<u64> = (1..=6).map(|n| b.ceiling(n).as_secs()).collect();
        assert_eq!(c, vec![1, 2, 4, 8, 10, 10]);
        assert_eq!(b.ceiling(0), Duration::from_secs(1));
        assert_eq!(b.ceiling(u32::MAX), Duration::from_secs(10));
    }

    #[test]
    fn jitter_stays_below_the_ceiling_and_is_seeded() {
        let b = Backoff {
            base: Duration::from_millis(100),
            cap: Duration::from_secs(5),
        };
        let mut r1 = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut r2 = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for n in 1..20 {
            let d = b.delay(n, &mut r1);
            assert!(d <= b.ceiling(n));
            assert_eq!(d, b.delay(n, &mut r2));
        }
    }
}
