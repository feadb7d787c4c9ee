//! Deadlines: when a request arrived, its `grpc-timeout`, and answering DEADLINE_EXCEEDED before
//! tonic's own timer drops the call.

use std::future::Future;
use std::time::{Duration, Instant};

use tonic::{Request, Status};

use crate::error::ServiceError;

/// When a request's headers arrived, stamped by the interceptor (`lib.rs`) before its body is
/// read: the start of its deadline, as tonic's own `grpc-timeout` timer.
#[derive(Debug, Clone, Copy)]
pub struct Arrived(pub Instant);

/// A call still in its handler (all of `PlanOnce`, a `Plan` until its response) answers
/// DEADLINE_EXCEEDED this long before the client's deadline: at the deadline itself tonic's own
/// timer drops the call with CANCELLED ("Timeout expired").
pub const DEADLINE_MARGIN: Duration = Duration::from_millis(5);

/// When a request arrived and its deadline (`grpc-timeout` from then; one too far to represent
/// is none), read once per call by its handler.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    pub arrived: Instant,
    pub deadline: Option<Instant>,
}

impl Timing {
    pub fn of<T>(request: &Request<T>) -> Self {
        let arrived = request
            .extensions()
            .get::<Arrived>()
            .map_or_else(Instant::now, |a| a.0);
        let deadline = request
            .metadata()
            .get("grpc-timeout")
            .and_then(|v| v.to_str().ok())
            .and_then(parse_grpc_timeout)
            .and_then(|d| arrived.checked_add(d));
        Self { arrived, deadline }
    }

    /// Whether a call dropped at `now` was dropped by its deadline: at or past it, or shortly
    /// before, by a tenth of the timeout between 5 and 100 ms. The client's clock started the
    /// deadline before the request arrived here (its own overhead, one network hop), so its
    /// cancellation can reach us that much before our own reading of the deadline.
    pub fn past_deadline(&self, now: Instant) -> bool {
        self.deadline.is_some_and(|d| {
            let slack = (d.duration_since(self.arrived) / 10)
                .clamp(DEADLINE_MARGIN, Duration::from_millis(100));
            now + slack >= d
        })
    }

    /// DEADLINE_EXCEEDED for this request at `now`.
    pub fn exceeded(&self, now: Instant) -> Option<ServiceError> {
        let d = self.deadline?;
        Some(ServiceError::DeadlineExceeded {
            elapsed_ms: now.duration_since(self.arrived).as_millis(),
            deadline_ms: d.duration_since(self.arrived).as_millis(),
        })
    }
}

/// `work` (a handler's part before its response), answered DEADLINE_EXCEEDED just before the
/// deadline: at the deadline tonic's own timer would drop the call with CANCELLED.
pub async fn within_deadline<T>(
    timing: Timing,
    work: impl Future<Output = Result<T, Status>>,
) -> Result<T, Status> {
    let Some(d) = timing.deadline else {
        return work.await;
    };
    let answer_at = d.checked_sub(DEADLINE_MARGIN).unwrap_or(d);
    tokio::time::timeout_at(answer_at.into(), work)
        .await
        .unwrap_or_else(|_| Err(timing.exceeded(Instant::now()).expect("a deadline").into()))
}

/// Deadline from the `grpc-timeout` header, by the rule of tonic's own timer (its
/// `try_parse_grpc_timeout`, which every server call also passes through), so that the two read
/// every value alike: `<value><unit>` with the value at most 8 characters that parse as a `u64`
/// (digits, or a `+` and digits, which tonic accepts although the gRPC spec says digits) and the
/// unit one of H M S m u n; anything else is ignored by both, as if absent. Where both apply, ours
/// fires first and answers DEADLINE_EXCEEDED (`within_deadline`).
pub fn parse_grpc_timeout(value: &str) -> Option<Duration> {
    if !value.is_ascii() || value.is_empty() {
        return None;
    }
    let (digits, unit) = value.split_at(value.len() - 1);
    if digits.len() > 8 {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_header_parses_by_tonics_rule() {
        let secs = Duration::from_secs;
        for (value, want) in [
            // Every unit.
            ("2H", Some(secs(7200))),
            ("3M", Some(secs(180))),
            ("5S", Some(secs(5))),
            ("100m", Some(Duration::from_millis(100))),
            ("7u", Some(Duration::from_micros(7))),
            ("9n", Some(Duration::from_nanos(9))),
            ("0S", Some(secs(0))),
            // At most 8 characters of value, no overflow at the largest.
            ("99999999H", Some(secs(99_999_999 * 3600))),
            ("00000005S", Some(secs(5))),
            ("123456789S", None),
            ("18446744073709551615S", None),
            // Signs: `+` parses as a u64 (tonic's timer applies it too), `-` does not.
            ("+5S", Some(secs(5))),
            ("+0000005S", Some(secs(5))),
            ("-5S", None),
            // Junk.
            ("", None),
            ("S", None),
            ("12", None),
            ("x", None),
            ("5s", None),
            ("5 S", None),
            ("5.5S", None),
            ("0x5S", None),
            ("5é", None),
            ("5SS", None),
        ] {
            assert_eq!(parse_grpc_timeout(value), want, "grpc-timeout: {value:?}");
        }
    }

    #[test]
    fn a_deadline_counts_from_arrival_and_trips_within_the_margin() {
        let arrived = Instant::now();
        let t = Timing {
            arrived,
            deadline: Some(arrived + Duration::from_millis(100)),
        };
        assert!(!t.past_deadline(arrived));
        assert!(!t.past_deadline(arrived + Duration::from_millis(80)));
        assert!(
            t.past_deadline(arrived + Duration::from_millis(91)),
            "within a tenth"
        );
        // The slack is at most 100 ms: a 2 s deadline dropped 60 ms early by the client's clock.
        let two = Timing {
            arrived,
            deadline: Some(arrived + Duration::from_secs(2)),
        };
        assert!(two.past_deadline(arrived + Duration::from_millis(1940)));
        assert!(!two.past_deadline(arrived + Duration::from_millis(1800)));
        match t.exceeded(arrived + Duration::from_millis(120)) {
            Some(ServiceError::DeadlineExceeded {
                elapsed_ms: 120,
                deadline_ms: 100,
            }) => {}
            other => panic!("{other:?}"),
        }
        let none = Timing {
            arrived,
            deadline: None,
        };
        assert!(!none.past_deadline(arrived + Duration::from_secs(3600)));
        assert!(none.exceeded(arrived).is_none());
    }
}
