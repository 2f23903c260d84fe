//! Which telemetry a link sends and when: one interval per message, changed by
//! MAV_CMD_SET_MESSAGE_INTERVAL as PX4 does (`< 0` stops, `> 0` sets µs, `0` restores the
//! default; HEARTBEAT is fixed at 1 Hz).
//!
//! Each link starts its streams at a phase of its own (see [`stagger_phase`]) so that a thousand
//! vehicles do not all send in the same physics tick.

/// The periodic messages of a link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    Heartbeat,
    AttitudeQuaternion,
    Attitude,
    LocalPositionNed,
    SysStatus,
    ExtendedSysState,
    HomePosition,
}

pub const STREAM_COUNT: usize = 7;

pub const ALL_STREAMS: [Stream; STREAM_COUNT] = [
    Stream::Heartbeat,
    Stream::AttitudeQuaternion,
    Stream::Attitude,
    Stream::LocalPositionNed,
    Stream::SysStatus,
    Stream::ExtendedSysState,
    Stream::HomePosition,
];

impl Stream {
    pub fn message_id(self) -> u32 {
        match self {
            Stream::Heartbeat => 0,
            Stream::SysStatus => 1,
            Stream::Attitude => 30,
            Stream::AttitudeQuaternion => 31,
            Stream::LocalPositionNed => 32,
            Stream::HomePosition => 242,
            Stream::ExtendedSysState => 245,
        }
    }

    pub fn from_message_id(id: u32) -> Option<Stream> {
        ALL_STREAMS.into_iter().find(|s| s.message_id() == id)
    }

    /// Streams that need the estimator: not sent before the vehicle is ready.
    pub fn needs_estimate(self) -> bool {
        matches!(
            self,
            Stream::AttitudeQuaternion
                | Stream::Attitude
                | Stream::LocalPositionNed
                | Stream::HomePosition
        )
    }
}

/// A fraction in [0, 1) spread evenly over vehicle indices (golden-ratio sequence).
pub fn stagger_phase(index: usize) -> f64 {
    (index as f64 * 0.618_033_988_749_894_9).fract()
}

/// Why a SET_MESSAGE_INTERVAL was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IntervalError {
    /// HEARTBEAT cannot be changed.
    Fixed,
    /// The simulator cannot stream this message.
    NotStreamable,
}

/// Intervals of one link, in seconds; `f64::INFINITY` = off.
#[derive(Debug, Clone)]
pub struct StreamTable {
    default_s: [f64; STREAM_COUNT],
    interval_s: [f64; STREAM_COUNT],
    next_due_s: [f64; STREAM_COUNT],
    phase: f64,
}

/// Interval for a rate, `INFINITY` for 0 Hz or less.
pub fn interval_for_hz(hz: f64) -> f64 {
    if hz > 0.0 {
        1.0 / hz
    } else {
        f64::INFINITY
    }
}

impl StreamTable {
    /// A table with the given default intervals, first messages at `t0_s + phase × interval`.
    pub fn new(default_s: [f64; STREAM_COUNT], phase: f64, t0_s: f64) -> Self {
        let mut next_due_s = [f64::INFINITY; STREAM_COUNT];
        for (k, d) in default_s.iter().enumerate() {
            if d.is_finite() {
                next_due_s[k] = t0_s + phase * d;
            }
        }
        Self {
            default_s,
            interval_s: default_s,
            next_due_s,
            phase,
        }
    }

    pub fn interval_s(&self, stream: Stream) -> f64 {
        self.interval_s[stream as usize]
    }

    /// MESSAGE_INTERVAL's `interval_us` for `stream`: -1 when off.
    pub fn interval_us(&self, stream: Stream) -> i32 {
        let i = self.interval_s(stream);
        if i.is_finite() {
            (i * 1e6).round() as i32
        } else {
            -1
        }
    }

    /// Applies MAV_CMD_SET_MESSAGE_INTERVAL for `message_id` at time `t_s`.
    pub fn set_interval_us(
        &mut self,
        message_id: u32,
        interval_us: f32,
        t_s: f64,
    ) -> Result<(), IntervalError> {
        let stream = Stream::from_message_id(message_id).ok_or(IntervalError::NotStreamable)?;
        if stream == Stream::Heartbeat {
            return Err(IntervalError::Fixed);
        }
        if !interval_us.is_finite() {
            return Err(IntervalError::NotStreamable);
        }
        let k = stream as usize;
        let interval = if interval_us < 0.0 {
            f64::INFINITY
        } else if interval_us == 0.0 {
            self.default_s[k]
        } else {
            f64::from(interval_us) * 1e-6
        };
        // PX4 keeps a stream's schedule when it is asked for the rate it already has
        // (MavlinkStream::set_interval only stores the interval; the next message still goes a
        // period after the last one): a ground station that asks again moves nothing.
        if interval == self.interval_s[k] {
            return Ok(());
        }
        self.interval_s[k] = interval;
        self.next_due_s[k] = if interval.is_finite() {
            t_s + self.phase * interval.min(0.1)
        } else {
            f64::INFINITY
        };
        Ok(())
    }

    /// Marks in `due` the streams to send at `t_s` and schedules their next time.
    pub fn take_due(&mut self, t_s: f64, due: &mut [bool; STREAM_COUNT]) -> bool {
        let mut any = false;
        for ((is_due, next), interval) in due
            .iter_mut()
            .zip(&mut self.next_due_s)
            .zip(&self.interval_s)
        {
            *is_due = t_s + 1e-9 >= *next;
            if !*is_due {
                continue;
            }
            any = true;
            let mut n = *next + interval;
            if n <= t_s {
                n = t_s + interval;
            }
            *next = n;
        }
        any
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(table: &mut StreamTable, stream: Stream, dt: f64, seconds: f64) -> usize {
        let mut due = [false; STREAM_COUNT];
        let mut n = 0;
        let steps = (seconds / dt).round() as usize;
        for i in 0..steps {
            table.take_due(i as f64 * dt, &mut due);
            n += usize::from(due[stream as usize]);
        }
        n
    }

    fn defaults() -> [f64; STREAM_COUNT] {
        [1.0, 0.02, 0.02, 0.02, 0.2, 0.5, 2.0]
    }

    #[test]
    fn default_rates_are_kept_at_a_4ms_step() {
        let mut t = StreamTable::new(defaults(), 0.37, 0.0);
        assert_eq!(count(&mut t, Stream::AttitudeQuaternion, 0.004, 10.0), 500);
        let mut t = StreamTable::new(defaults(), 0.37, 0.0);
        assert_eq!(count(&mut t, Stream::Heartbeat, 0.004, 10.0), 10);
    }

    #[test]
    fn a_rate_that_does_not_divide_the_step_is_kept_on_average() {
        let mut t = StreamTable::new(defaults(), 0.0, 0.0);
        t.set_interval_us(32, 33_333.0, 0.0).unwrap();
        let n = count(&mut t, Stream::LocalPositionNed, 0.004, 10.0);
        assert!((299..=301).contains(&n), "{n}");
    }

    #[test]
    fn asking_again_for_the_rate_a_stream_has_keeps_its_schedule() {
        let mut t = StreamTable::new(defaults(), 0.3, 0.0);
        let before = t.next_due_s;
        let id = Stream::from_message_id(32).map(|s| s.message_id()).unwrap();
        let us = t.interval_us(Stream::from_message_id(32).unwrap()) as f32;
        t.set_interval_us(id, us, 5.123).unwrap();
        assert_eq!(t.next_due_s, before);
        t.set_interval_us(id, us * 2.0, 5.123).unwrap();
        assert_ne!(t.next_due_s, before, "a new rate starts a new schedule");
    }

    #[test]
    fn set_interval_semantics() {
        let mut t = StreamTable::new(defaults(), 0.0, 0.0);
        t.set_interval_us(31, -1.0, 0.0).unwrap();
        assert_eq!(t.interval_us(Stream::AttitudeQuaternion), -1);
        assert_eq!(count(&mut t, Stream::AttitudeQuaternion, 0.004, 1.0), 0);
        t.set_interval_us(31, 0.0, 0.0).unwrap();
        assert_eq!(t.interval_us(Stream::AttitudeQuaternion), 20_000);
        t.set_interval_us(31, 100_000.0, 0.0).unwrap();
        assert_eq!(count(&mut t, Stream::AttitudeQuaternion, 0.004, 2.0), 20);
        assert_eq!(t.set_interval_us(0, 100.0, 0.0), Err(IntervalError::Fixed));
        assert_eq!(
            t.set_interval_us(147, 100.0, 0.0),
            Err(IntervalError::NotStreamable)
        );
    }

    #[test]
    fn phases_spread_vehicles_over_a_period() {
        let mut buckets = [0usize; 5];
        for i in 0..1000 {
            buckets[(stagger_phase(i) * 5.0) as usize] += 1;
        }
        assert!(
            buckets.iter().all(|b| (180..=220).contains(b)),
            "{buckets:?}"
        );
    }
}
