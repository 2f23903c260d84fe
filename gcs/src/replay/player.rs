//! The playback cursor: where in the recording the replay is, whether it plays and how fast.
//! Pure: the wall clock comes in as seconds, so that seeking, speed and the end of the
//! recording are tested without waiting.

use serde::{Deserialize, Serialize};

use crate::service::handle::{ErrorKind, ServiceError};

/// Slowest and fastest playback, times real time.
pub const MIN_SPEED: f64 = 0.01;
pub const MAX_SPEED: f64 = 100.0;

/// `PUT /api/replay`: any of the three.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReplayPatch {
    pub playing: Option<bool>,
    /// Times real time, in [0.01, 100].
    pub speed: Option<f64>,
    /// Seek to this many seconds after the recording's first record, in [0, duration_s].
    pub t_s: Option<f64>,
}

/// The cursor.
#[derive(Debug, Clone, PartialEq)]
pub struct Cursor {
    duration_us: u64,
    playing: bool,
    speed: f64,
    /// Where the cursor was at `anchor_wall_s`, µs (fractional, so that slow speeds advance).
    anchor_us: f64,
    anchor_wall_s: f64,
}

impl Cursor {
    /// At the start, playing at `speed` (in range) from `now_s` on.
    pub fn new(duration_us: u64, speed: f64, playing: bool, now_s: f64) -> Self {
        Self {
            duration_us,
            playing,
            speed: speed.clamp(MIN_SPEED, MAX_SPEED),
            anchor_us: 0.0,
            anchor_wall_s: now_s,
        }
    }

    pub fn duration_us(&self) -> u64 {
        self.duration_us
    }

    pub fn playing(&self) -> bool {
        self.playing
    }

    pub fn speed(&self) -> f64 {
        self.speed
    }

    fn position_us(&self, now_s: f64) -> f64 {
        let t = if self.playing {
            self.anchor_us + (now_s - self.anchor_wall_s).max(0.0) * self.speed * 1e6
        } else {
            self.anchor_us
        };
        t.clamp(0.0, self.duration_us as f64)
    }

    fn anchor(&mut self, now_s: f64) {
        self.anchor_us = self.position_us(now_s);
        self.anchor_wall_s = now_s;
    }

    /// Where the cursor is at `now_s`, µs since the recording's start; at the end it stops
    /// playing (and stays there).
    pub fn at(&mut self, now_s: f64) -> u64 {
        let t = self.position_us(now_s);
        if self.playing && t >= self.duration_us as f64 {
            self.anchor(now_s);
            self.playing = false;
        }
        t.floor() as u64
    }

    /// Applies `p` at `now_s`, or refuses it whole; playing from the end starts again from the
    /// beginning.
    pub fn apply(&mut self, p: &ReplayPatch, now_s: f64) -> Result<(), ServiceError> {
        let bad = |field: &str, reason: String| {
            Err(ServiceError::new(ErrorKind::Unprocessable, field, reason))
        };
        if let Some(s) = p.speed {
            if !(s.is_finite() && (MIN_SPEED..=MAX_SPEED).contains(&s)) {
                return bad(
                    "speed",
                    format!("must be in [{MIN_SPEED}, {MAX_SPEED}] times real time, got {s}"),
                );
            }
        }
        let duration_s = self.duration_us as f64 / 1e6;
        if let Some(t) = p.t_s {
            if !(t.is_finite() && (0.0..=duration_s).contains(&t)) {
                return bad(
                    "t_s",
                    format!("must be in [0, {duration_s}] s (the recording's length), got {t}"),
                );
            }
        }
        self.anchor(now_s);
        if let Some(s) = p.speed {
            self.speed = s;
        }
        if let Some(t) = p.t_s {
            self.anchor_us = (t * 1e6).round().min(self.duration_us as f64);
        }
        if let Some(play) = p.playing {
            if play && !self.playing && self.anchor_us >= self.duration_us as f64 && p.t_s.is_none()
            {
                self.anchor_us = 0.0;
            }
            self.playing = play;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn patch(playing: Option<bool>, speed: Option<f64>, t_s: Option<f64>) -> ReplayPatch {
        ReplayPatch {
            playing,
            speed,
            t_s,
        }
    }

    #[test]
    fn plays_at_its_speed_and_pauses_where_it_is() {
        let mut c = Cursor::new(10_000_000, 1.0, true, 100.0);
        assert_eq!(c.at(100.0), 0);
        assert_eq!(c.at(101.5), 1_500_000);
        c.apply(&patch(None, Some(4.0), None), 101.5).unwrap();
        assert_eq!(c.at(102.0), 3_500_000);
        c.apply(&patch(Some(false), None, None), 102.0).unwrap();
        assert_eq!(c.at(150.0), 3_500_000, "paused: the cursor stays");
        assert!(!c.playing());
        c.apply(&patch(Some(true), None, None), 150.0).unwrap();
        assert_eq!(c.at(150.25), 4_500_000);
    }

    #[test]
    fn seeks_exactly_and_refuses_what_is_out_of_range() {
        let mut c = Cursor::new(10_000_000, 1.0, false, 0.0);
        c.apply(&patch(None, None, Some(7.25)), 3.0).unwrap();
        assert_eq!(c.at(9.0), 7_250_000);
        // Seeking while playing plays on from there.
        c.apply(&patch(Some(true), None, Some(2.0)), 9.0).unwrap();
        assert_eq!(c.at(10.0), 3_000_000);
        for bad in [
            patch(None, None, Some(10.5)),
            patch(None, None, Some(-1.0)),
            patch(None, None, Some(f64::NAN)),
            patch(None, Some(0.0), None),
            patch(None, Some(1000.0), None),
            // One bad field refuses the whole patch.
            patch(Some(false), Some(2.0), Some(99.0)),
        ] {
            let before = c.clone();
            let e = c.apply(&bad, 10.0).unwrap_err();
            assert_eq!(e.kind, ErrorKind::Unprocessable, "{bad:?}");
            assert_eq!(c, before, "{bad:?} changed the cursor");
        }
    }

    #[test]
    fn stops_at_the_end_and_plays_again_from_the_start() {
        let mut c = Cursor::new(2_000_000, 2.0, true, 0.0);
        assert_eq!(c.at(0.5), 1_000_000);
        assert!(c.playing());
        assert_eq!(c.at(5.0), 2_000_000);
        assert!(!c.playing(), "still playing past the end");
        assert_eq!(c.at(50.0), 2_000_000);
        c.apply(&patch(Some(true), None, None), 50.0).unwrap();
        assert_eq!(c.at(50.25), 500_000, "play at the end starts again");
        // Slow speeds still advance.
        let mut slow = Cursor::new(2_000_000, MIN_SPEED, true, 0.0);
        assert_eq!(slow.at(1.0), 10_000);
    }
}
