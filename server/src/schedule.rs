//! When a plan's actions run, on the controller's clock: the request's `ControllerClock`
//! (validated here) and the index the plan's actions carry on from, then the times and
//! `valid_until` stamped on the finished plan (docs/operations.md, "Closed-loop control").

use std::time::{SystemTime, UNIX_EPOCH};

use cvp_proto::v1 as pb;

use crate::error::ValidationError;

/// The longest clock-exchange round trip a request may claim.
pub const MAX_ROUND_TRIP_NS: i64 = 60_000_000_000;
/// How old (on the server's clock) an observation may be when its plan request arrives.
pub const MAX_OBSERVATION_AGE_NS: i64 = 60_000_000_000;
/// How far in the future an observation may look after the offset, beyond the round trip
/// (the offset is only known to ± round_trip / 2).
const FUTURE_SLACK_NS: i64 = 1_000_000_000;
/// Room a plan's times need after its observation on the controller's clock (a day: far more
/// than any plan and its queue), so that none of them saturates at i64's end.
const CLOCK_HEADROOM_NS: i64 = 86_400_000_000_000;

/// The server's clock: ns since the Unix epoch.
pub fn server_now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

/// A plan request's schedule, validated.
#[derive(Debug, Clone, Default)]
pub struct Schedule {
    pub clock: Option<pb::ControllerClock>,
    pub first_action_index: u32,
    /// Replans: action 0 (the first frozen one) runs at the observation.
    pub replan: bool,
    /// Server clock, when validation took the request.
    pub received_server_ns: i64,
}

impl Schedule {
    /// `clock` checked against the server's clock `now_ns`: a round trip within 0..60 s, and an
    /// observation neither older than 60 s (nor, for a replan, than `span_ns`, the time the
    /// plan's actions run from it: its plan would be stale before it is made) nor in the future
    /// once the offset is applied, with a day of room before the clock's end.
    pub fn new(
        clock: Option<pb::ControllerClock>,
        first_action_index: u32,
        replan: bool,
        span_ns: i64,
        now_ns: i64,
    ) -> Result<Self, ValidationError> {
        let invalid = |field, reason: String| ValidationError::Clock { field, reason };
        if let Some(c) = &clock {
            if !(0..=MAX_ROUND_TRIP_NS).contains(&c.round_trip_ns) {
                return Err(invalid(
                    "clock.round_trip_ns",
                    format!(
                        "{} ns, expected 0 ..= {MAX_ROUND_TRIP_NS} (60 s)",
                        c.round_trip_ns
                    ),
                ));
            }
            let Some(observed) = c.observation_time_ns.checked_add(c.offset_ns) else {
                return Err(invalid(
                    "clock.offset_ns",
                    format!(
                        "{} ns overflows with clock.observation_time_ns {}",
                        c.offset_ns, c.observation_time_ns
                    ),
                ));
            };
            if c.observation_time_ns
                .checked_add(CLOCK_HEADROOM_NS)
                .is_none()
            {
                return Err(invalid(
                    "clock.observation_time_ns",
                    format!(
                        "{} ns leaves the plan's action times no room before the clock's end \
                         (at most {} ns)",
                        c.observation_time_ns,
                        i64::MAX - CLOCK_HEADROOM_NS
                    ),
                ));
            }
            let age = now_ns.saturating_sub(observed);
            if replan && age >= span_ns {
                return Err(invalid(
                    "clock.observation_time_ns",
                    format!(
                        "the observation is {:.3} s old on the server's clock, and a replan's \
                         actions run for {:.3} s from it: its plan would be stale (past \
                         valid_until) before it is made",
                        age as f64 * 1e-9,
                        span_ns as f64 * 1e-9
                    ),
                ));
            }
            if age > MAX_OBSERVATION_AGE_NS {
                return Err(invalid(
                    "clock.observation_time_ns",
                    format!(
                        "the observation is {:.3} s old on the server's clock (clock.offset_ns \
                         {}), limit {} s: a stale observation, or a wrong offset",
                        age as f64 * 1e-9,
                        c.offset_ns,
                        MAX_OBSERVATION_AGE_NS / 1_000_000_000
                    ),
                ));
            }
            if age < -(c.round_trip_ns + FUTURE_SLACK_NS) {
                return Err(invalid(
                    "clock.observation_time_ns",
                    format!(
                        "the observation is {:.3} s in the future on the server's clock \
                         (clock.offset_ns {}, round trip {} ns): measure the offset again \
                         (SyncClock)",
                        -age as f64 * 1e-9,
                        c.offset_ns,
                        c.round_trip_ns
                    ),
                ));
            }
        }
        Ok(Self {
            clock,
            first_action_index,
            replan,
            received_server_ns: now_ns,
        })
    }

    /// Index and controller-clock time on each action, and the plan's schedule; the plan was
    /// completed at `completed_server_ns`; `rate` is the bundle's control rate (Hz).
    pub fn stamp(
        &self,
        actions: &mut [pb::Action],
        rate: f64,
        completed_server_ns: i64,
    ) -> pb::PlanSchedule {
        // Saturating: a hostile clock that passed the checks near i64's ends cannot overflow.
        let period_ns = (1e9 / rate).round() as i64;
        for (k, a) in actions.iter_mut().enumerate() {
            a.index = self.first_action_index.saturating_add(k as u32);
        }
        let mut schedule = pb::PlanSchedule {
            clock: self.clock,
            first_action_index: self.first_action_index,
            action_period_s: 1.0 / rate,
            ..Default::default()
        };
        if let Some(c) = &self.clock {
            let to_controller = |server_ns: i64| server_ns.saturating_sub(c.offset_ns);
            let after = |k: usize| {
                schedule_start(self.replan, c, to_controller(completed_server_ns))
                    .saturating_add((k as i64).saturating_mul(period_ns))
            };
            schedule.received_ns = to_controller(self.received_server_ns);
            schedule.completed_ns = to_controller(completed_server_ns);
            schedule.first_action_ns = after(0);
            for (k, a) in actions.iter_mut().enumerate() {
                a.time_ns = after(k);
            }
            schedule.valid_until_ns = after(actions.len());
        }
        schedule
    }
}

/// When a plan's first action runs, controller clock: a replan's at its observation (its frozen
/// prefix runs from there), a cold plan's at its expected arrival.
fn schedule_start(replan: bool, c: &pb::ControllerClock, completed_ns: i64) -> i64 {
    if replan {
        c.observation_time_ns
    } else {
        completed_ns.saturating_add(c.round_trip_ns / 2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW: i64 = 1_800_000_000_000_000_000;
    /// 21 actions at 10 Hz.
    const SPAN: i64 = 2_100_000_000;

    fn clock(offset_ns: i64, round_trip_ns: i64, observation_time_ns: i64) -> pb::ControllerClock {
        pb::ControllerClock {
            offset_ns,
            round_trip_ns,
            observation_time_ns,
        }
    }

    #[test]
    fn clock_nonsense_names_its_field() {
        let offset = NOW - 5_000_000_000; // the controller clock started 5 s ago
        let field = |c| match Schedule::new(Some(c), 0, false, SPAN, NOW) {
            Err(e) => e.field(),
            Ok(_) => "accepted",
        };
        assert_eq!(field(clock(offset, 1_000_000, 4_900_000_000)), "accepted");
        assert_eq!(
            field(clock(offset, -1, 4_900_000_000)),
            "clock.round_trip_ns"
        );
        assert_eq!(
            field(clock(offset, 61_000_000_000, 0)),
            "clock.round_trip_ns"
        );
        assert_eq!(field(clock(i64::MAX, 0, 1)), "clock.offset_ns");
        // 90 s old, and 10 s ahead of the server.
        let old = 5_000_000_000 - 90_000_000_000;
        assert_eq!(field(clock(offset, 0, old)), "clock.observation_time_ns");
        assert_eq!(
            field(clock(offset, 0, 15_000_000_000)),
            "clock.observation_time_ns"
        );
        // A replan's observation older than its actions run: stale before it is made (a cold
        // plan's actions run from its arrival).
        let stale = clock(offset, 0, 5_000_000_000 - SPAN);
        assert!(matches!(
            Schedule::new(Some(stale), 0, true, SPAN, NOW),
            Err(e) if e.field() == "clock.observation_time_ns" && e.to_string().contains("stale")
        ));
        assert_eq!(field(stale), "accepted");
        // An observation at the top of i64: no room for the plan's times.
        let top = i64::MAX - 1;
        assert_eq!(field(clock(NOW - top, 0, top)), "clock.observation_time_ns");
        // No clock: nothing to check.
        assert!(Schedule::new(None, 0, false, SPAN, NOW).is_ok());
        // Accepted clocks near i64's ends, and the last indices, stamp without overflowing.
        let mut actions = vec![pb::Action::default(); 20];
        for (obs, offset) in [(i64::MAX - 10, NOW - (i64::MAX - 10)), (i64::MIN + 10, 0)] {
            if let Ok(s) = Schedule::new(Some(clock(offset, 0, obs)), u32::MAX - 3, true, SPAN, NOW)
            {
                s.stamp(&mut actions, 10.0, i64::MAX);
            }
            let cold = Schedule::new(Some(clock(offset, 0, obs)), 0, false, SPAN, NOW);
            if let Ok(s) = cold {
                s.stamp(&mut actions, 10.0, i64::MIN);
            }
        }
    }

    #[test]
    fn actions_are_stamped_on_the_controller_clock() {
        let offset = 1_000; // server = controller + 1 µs
        let c = clock(offset, 4_000_000, NOW - 50_000_000);
        let mut actions = vec![pb::Action::default(); 3];
        let replan = Schedule::new(Some(c), 7, true, SPAN, NOW).unwrap();
        let s = replan.stamp(&mut actions, 10.0, NOW + 200_000_000);
        let idx: Vec<u32> = actions.iter().map(|a| a.index).collect();
        assert_eq!(idx, [7, 8, 9]);
        // A replan's first action runs at the observation, one period per action after.
        assert_eq!(actions[0].time_ns, c.observation_time_ns);
        assert_eq!(actions[2].time_ns, c.observation_time_ns + 200_000_000);
        assert_eq!(s.valid_until_ns, c.observation_time_ns + 300_000_000);
        assert_eq!(s.completed_ns, NOW + 200_000_000 - offset);
        // A cold plan's first action: at its expected arrival.
        let cold = Schedule::new(Some(c), 0, false, SPAN, NOW).unwrap();
        let s = cold.stamp(&mut actions, 10.0, NOW + 200_000_000);
        assert_eq!(s.first_action_ns, s.completed_ns + 2_000_000);
        assert_eq!(actions[0].index, 0);
        // Without a clock: indices, no times.
        let mut actions = vec![pb::Action::default(); 3];
        let s = Schedule::default().stamp(&mut actions, 10.0, NOW);
        assert_eq!((actions[1].time_ns, s.valid_until_ns), (0, 0));
    }
}
