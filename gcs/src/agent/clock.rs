//! Clock offset estimation between agents (docs/design.md §17.2): law time is each machine's
//! clock less the fleet's shared epoch, so two agents whose clocks disagree by 30 ms fly law
//! times 30 ms apart, and each carries its neighbours' `ξ` to the wrong instant. This module
//! measures the disagreement with the round trips the law states already make and moves every
//! agent's correction towards its neighbours', so that the fleet agrees on one time without a
//! master clock. Pure: no I/O, no clock; the caller says what its clock reads.
//!
//! The measurement is NTP's (RFC 5905 §8): vehicle `j` stamps its state `t1` (its corrected
//! clock); neighbour `k` receives it at `t2` (k's) and echoes `(j, t1, t2)` in a later state it
//! stamps `t3` (k's); `j` receives that at `t4` (j's). Then k's clock less j's is
//! `((t2 − t1) + (t3 − t4)) / 2`, wrong by half the difference between the two ways' delays,
//! and the round trip's own delay is `(t4 − t1) − (t3 − t2)`. Of the last [`FILTER_SAMPLES`]
//! samples of a neighbour the one with the shortest delay is kept (NTP's clock filter: queueing
//! only ever adds delay, and the least-delayed sample is the least asymmetric one).
//!
//! The correction follows a consensus: every [`UPDATE_S`], an agent moves its correction by
//! [`GAIN`] times the mean offset of its fresh neighbours, so that on a connected graph every
//! agent's corrected clock converges to one weighted mean of the initial clocks (no agent is
//! the reference, and one that dies changes nothing for the others). Before the vehicle flies
//! the correction steps; while it flies it slews at most [`MAX_SLEW`] (law time then runs at
//! most 0.05 % fast or slow, which the law does not notice), as NTP slews a running system.

/// Samples kept per neighbour for the minimum-delay filter.
pub const FILTER_SAMPLES: usize = 8;
/// Interval of the correction's updates, s (by the caller's clock).
pub const UPDATE_S: f64 = 1.0;
/// Fraction of the neighbours' mean offset taken per update: 1/2, so that each update moves an
/// agent halfway to its neighbours' mean (stable for every graph: the update is a convex
/// combination of the agent and its neighbours).
pub const GAIN: f64 = 0.5;
/// The correction's largest rate of change while flying, s per s.
pub const MAX_SLEW: f64 = 5e-4;
/// A round trip longer than this is not a measurement (an echo of a message queued this long
/// says little about the clocks), ns. Also how long after a change of the correction round
/// trips are refused: one that started before the change mixes two corrections.
pub const MAX_DELAY_NS: i64 = 200_000_000;
/// A neighbour whose newest sample is older than this is left out of the consensus, s.
pub const SAMPLE_MAX_AGE_S: f64 = 10.0;

/// One round trip's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The neighbour's corrected clock less ours, ns.
    pub offset_ns: i64,
    /// The round trip's delay, ns.
    pub delay_ns: i64,
    /// Our corrected clock when it completed, ns.
    pub at_ns: u64,
}

#[derive(Debug, Clone, Default)]
struct Peer {
    vehicle: u16,
    /// The neighbour's newest message: its send time (its clock), and when it arrived (ours).
    heard: Option<(u64, u64)>,
    samples: Vec<Sample>,
    next: usize,
}

impl Peer {
    fn best(&self) -> Option<Sample> {
        self.samples.iter().copied().min_by_key(|s| s.delay_ns)
    }
}

/// Echoes refused, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ClockRefused {
    /// Not from a neighbour.
    pub not_neighbour: u64,
    /// A negative or over-long round trip (a clock stepped in between, or a stale echo).
    pub delay: u64,
    /// Completed within [`MAX_DELAY_NS`] of a change of the correction.
    pub after_change: u64,
}

/// One agent's clock correction and what it has measured of its neighbours.
#[derive(Debug, Clone)]
pub struct ClockSync {
    own: u16,
    peers: Vec<Peer>,
    next_echo: usize,
    correction_ns: f64,
    last_update_ns: Option<u64>,
    /// Our corrected clock just after the correction last changed.
    changed_at_ns: Option<u64>,
    refused: ClockRefused,
    samples: u64,
}

impl ClockSync {
    /// The estimator of vehicle `own`, whose neighbours are `neighbours` (graph indices).
    pub fn new(own: u16, neighbours: &[u16]) -> Self {
        Self {
            own,
            peers: neighbours
                .iter()
                .map(|&vehicle| Peer {
                    vehicle,
                    ..Peer::default()
                })
                .collect(),
            next_echo: 0,
            correction_ns: 0.0,
            last_update_ns: None,
            changed_at_ns: None,
            refused: ClockRefused::default(),
            samples: 0,
        }
    }

    /// What to add to this machine's clock, ns.
    pub fn correction_ns(&self) -> f64 {
        self.correction_ns
    }

    /// This machine's clock `raw_ns` corrected, ns since the UNIX epoch.
    pub fn corrected_ns(&self, raw_ns: u64) -> u64 {
        // In integers: an f64 of a UNIX time in ns resolves only 256 ns.
        (raw_ns as i128 + self.correction_ns.round() as i128).clamp(0, u64::MAX as i128) as u64
    }

    /// Takes in a neighbour's message: `sent_ns` its send time by its corrected clock, `echo`
    /// what it echoed (kept when it is an echo of ours), `received_ns` our corrected clock at
    /// its arrival. Returns the sample it completed, if any.
    pub fn receive(
        &mut self,
        from: u16,
        sent_ns: u64,
        echo: Option<(u16, u64, u64)>,
        received_ns: u64,
    ) -> Option<Sample> {
        let Some(peer) = self.peers.iter_mut().find(|p| p.vehicle == from) else {
            self.refused.not_neighbour += 1;
            return None;
        };
        peer.heard = Some((sent_ns, received_ns));
        let (to, t1, t2) = echo?;
        if to != self.own {
            return None;
        }
        if self
            .changed_at_ns
            .is_some_and(|c| received_ns.saturating_sub(c) < MAX_DELAY_NS as u64)
        {
            self.refused.after_change += 1;
            return None;
        }
        let (t1, t2, t3, t4) = (t1 as i128, t2 as i128, sent_ns as i128, received_ns as i128);
        let delay = (t4 - t1) - (t3 - t2);
        if !(0..=MAX_DELAY_NS as i128).contains(&delay) {
            self.refused.delay += 1;
            return None;
        }
        let offset = ((t2 - t1) + (t3 - t4)) / 2;
        let s = Sample {
            offset_ns: offset.clamp(i64::MIN as i128, i64::MAX as i128) as i64,
            delay_ns: delay as i64,
            at_ns: received_ns,
        };
        if peer.samples.len() < FILTER_SAMPLES {
            peer.samples.push(s);
        } else {
            peer.samples[peer.next] = s;
        }
        peer.next = (peer.next + 1) % FILTER_SAMPLES;
        self.samples += 1;
        Some(s)
    }

    /// The echo the next outgoing message carries: each neighbour's newest message in turn.
    pub fn next_echo(&mut self) -> Option<(u16, u64, u64)> {
        for _ in 0..self.peers.len() {
            let p = &self.peers[self.next_echo];
            self.next_echo = (self.next_echo + 1) % self.peers.len();
            if let Some((sent, received)) = p.heard {
                return Some((p.vehicle, sent, received));
            }
        }
        None
    }

    /// Moves the correction towards the neighbours' mean offset once per [`UPDATE_S`] of our
    /// corrected clock `now_ns`: stepped when `flying` is false, slewed when it is true.
    /// Returns the change, ns.
    pub fn update(&mut self, now_ns: u64, flying: bool) -> f64 {
        let Some(last) = self.last_update_ns else {
            self.last_update_ns = Some(now_ns);
            return 0.0;
        };
        let since_s = now_ns.saturating_sub(last) as f64 * 1e-9;
        if since_s < UPDATE_S {
            return 0.0;
        }
        self.last_update_ns = Some(now_ns);
        let max_age_ns = (SAMPLE_MAX_AGE_S * 1e9) as u64;
        let offsets: Vec<f64> = self
            .peers
            .iter()
            .filter_map(Peer::best)
            .filter(|s| now_ns.saturating_sub(s.at_ns) <= max_age_ns)
            .map(|s| s.offset_ns as f64)
            .collect();
        if offsets.is_empty() {
            return 0.0;
        }
        let mean = offsets.iter().sum::<f64>() / offsets.len() as f64;
        let mut change = GAIN * mean;
        if flying {
            let bound = MAX_SLEW * since_s * 1e9;
            change = change.clamp(-bound, bound);
        }
        self.correction_ns += change;
        self.changed_at_ns = Some((now_ns as i128 + change.round() as i128).max(0) as u64);
        // Every kept sample was measured against the old correction: shift it so that the
        // next update does not take the same offset again.
        // Likewise each neighbour's message held for echoing was timed by the old correction:
        // echoed after the change it would give its sender a round trip mixing two
        // corrections of ours (too long, or negative). The next message replaces it.
        for p in &mut self.peers {
            for s in &mut p.samples {
                s.offset_ns -= change.round() as i64;
            }
            p.heard = None;
        }
        change
    }

    /// Each neighbour's best sample: (vehicle, offset, delay).
    pub fn estimates(&self) -> Vec<(u16, Option<Sample>)> {
        self.peers.iter().map(|p| (p.vehicle, p.best())).collect()
    }

    pub fn refused(&self) -> ClockRefused {
        self.refused
    }

    /// Round trips measured so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fleet of agents on a ring, each with its own clock error and drift, exchanging one
    /// state per 20 ms with a random one-way delay of `base` + up to `jitter` ns.
    struct World {
        sync: Vec<ClockSync>,
        /// Each machine's clock error at true time 0, ns, and its rate error.
        error_ns: Vec<f64>,
        drift: Vec<f64>,
        /// Messages on their way: (deliver at true ns, to, from, sent_ns, echo).
        queue: Vec<(u64, usize, usize, u64, Option<(u16, u64, u64)>)>,
        rng: u64,
    }

    impl World {
        fn new(error_ms: &[f64], drift_ppm: &[f64]) -> Self {
            let n = error_ms.len();
            Self {
                sync: (0..n)
                    .map(|j| {
                        let l = ((j + n - 1) % n) as u16;
                        let r = ((j + 1) % n) as u16;
                        ClockSync::new(j as u16, &[l, r])
                    })
                    .collect(),
                error_ns: error_ms.iter().map(|e| e * 1e6).collect(),
                drift: drift_ppm.iter().map(|d| d * 1e-6).collect(),
                queue: Vec::new(),
                rng: 0x2545_f491_4f6c_dd1d,
            }
        }

        fn raw_ns(&self, j: usize, true_ns: u64) -> u64 {
            (true_ns as f64 * (1.0 + self.drift[j]) + self.error_ns[j] + 1e18) as u64
        }

        fn corrected(&self, j: usize, true_ns: u64) -> u64 {
            self.sync[j].corrected_ns(self.raw_ns(j, true_ns))
        }

        fn uniform(&mut self) -> f64 {
            self.rng ^= self.rng << 13;
            self.rng ^= self.rng >> 7;
            self.rng ^= self.rng << 17;
            (self.rng >> 11) as f64 / (1u64 << 53) as f64
        }

        /// Flies `seconds` of true time; returns the largest change of any correction in one
        /// update.
        fn run(
            &mut self,
            from_s: f64,
            seconds: f64,
            base_ns: f64,
            jitter_ns: f64,
            flying: bool,
        ) -> f64 {
            let n = self.sync.len();
            let mut largest: f64 = 0.0;
            let ticks = (seconds / 0.02) as u64;
            let first = (from_s / 0.02) as u64;
            for tick in first..first + ticks {
                let now = tick * 20_000_000;
                self.queue.sort_by_key(|m| m.0);
                while self.queue.first().is_some_and(|m| m.0 <= now) {
                    let (at, to, from, sent, echo) = self.queue.remove(0);
                    let recv = self.corrected(to, at);
                    self.sync[to].receive(from as u16, sent, echo, recv);
                }
                for j in 0..n {
                    let sent = self.corrected(j, now);
                    let echo = self.sync[j].next_echo();
                    for k in [(j + n - 1) % n, (j + 1) % n] {
                        let d = base_ns + jitter_ns * self.uniform();
                        self.queue.push((now + d as u64, k, j, sent, echo));
                    }
                    let c = self.corrected(j, now);
                    largest = largest.max(self.sync[j].update(c, flying).abs());
                }
            }
            largest
        }

        /// Largest disagreement of two corrected clocks at true time `t_s`, ms.
        fn spread_ms(&self, t_s: f64) -> f64 {
            let t = (t_s * 1e9) as u64;
            let c: Vec<f64> = (0..self.sync.len())
                .map(|j| self.corrected(j, t) as f64)
                .collect();
            let max = c.iter().cloned().fold(f64::MIN, f64::max);
            let min = c.iter().cloned().fold(f64::MAX, f64::min);
            (max - min) * 1e-6
        }
    }

    /// Clocks 30 ms, -25 ms, 0 and 7 ms off with 40 ppm of drift between them: before anyone
    /// flies the corrections step, and within 20 s the four agree to well under a millisecond
    /// (the delay's jitter of 2 ms each way bounds the error by half the asymmetry).
    #[test]
    fn four_agents_agree_on_one_time_within_a_millisecond() {
        let mut w = World::new(&[30.0, -25.0, 0.0, 7.0], &[20.0, -20.0, 0.0, 10.0]);
        assert!(w.spread_ms(0.0) > 54.0);
        w.run(0.0, 20.0, 1e6, 2e6, false);
        let spread = w.spread_ms(20.0);
        assert!(spread < 0.5, "spread after 20 s {spread:.3} ms");
        for s in &w.sync {
            assert!(s.samples() > 100);
            assert_eq!((s.refused().not_neighbour, s.refused().delay), (0, 0));
            // A sample is off by at most half its delay beyond the least possible one (2 ms
            // there and back): the clocks' own spread plus that, and the drift since.
            for (_, e) in s.estimates() {
                let e = e.unwrap();
                let bound_ns = spread * 1e6 + (e.delay_ns as f64 - 2e6) / 2.0 + 1e5;
                assert!(
                    (e.offset_ns as f64).abs() <= bound_ns,
                    "{e:?} vs {bound_ns}"
                );
            }
        }
        // It keeps agreeing while the clocks drift apart at up to 40 ppm.
        w.run(20.0, 30.0, 1e6, 2e6, false);
        let spread = w.spread_ms(50.0);
        assert!(spread < 0.5, "spread after 50 s {spread:.3} ms");
    }

    /// Flying, a correction moves at most MAX_SLEW per second of clock, however far off it is.
    #[test]
    fn a_flying_agent_slews_instead_of_stepping() {
        let mut w = World::new(&[30.0, 0.0, 0.0, 0.0], &[0.0; 4]);
        let largest = w.run(0.0, 10.0, 1e6, 0.0, true);
        assert!(
            largest <= MAX_SLEW * (UPDATE_S + 0.02) * 1e9 + 1.0,
            "{largest}"
        );
        assert!(largest > 0.9 * MAX_SLEW * 1e9, "it does move: {largest}");
        let before = w.spread_ms(10.0);
        assert!(
            before > 15.0,
            "10 s of slew cannot take out 30 ms: {before}"
        );
        w.run(10.0, 120.0, 1e6, 0.0, true);
        assert!(w.spread_ms(130.0) < 0.5, "{}", w.spread_ms(130.0));
    }

    /// With a constant one-way delay each way the offset is exact; with asymmetric delays it is
    /// off by half the asymmetry, as NTP's is.
    #[test]
    fn one_round_trip_gives_the_offset_and_the_delay() {
        let mut a = ClockSync::new(0, &[1]);
        // a sends at 1000 (its clock); b, 250 ahead, receives it at 1000 + 10 + 250 and
        // echoes it at 1300 (b's clock), which a receives 30 later by true time: 1300 - 250 + 30.
        let got = a.receive(1, 1300, Some((0, 1000, 1260)), 1080);
        let s = got.unwrap();
        assert_eq!(s.delay_ns, 40);
        // True offset 250; the delays 10 and 30 differ by 20: off by 10.
        assert_eq!(s.offset_ns, 240);
        // An echo of someone else's message completes nothing but is remembered for echoing.
        assert!(a.receive(1, 1400, Some((5, 1, 2)), 1200).is_none());
        assert_eq!(a.next_echo(), Some((1, 1400, 1200)));
        // A stranger's message is counted; an impossible round trip is refused.
        assert!(a.receive(9, 1, None, 2).is_none());
        assert!(a.receive(1, 10, Some((0, 5_000, 6)), 1).is_none());
        assert_eq!(
            a.refused(),
            ClockRefused {
                not_neighbour: 1,
                delay: 1,
                after_change: 0
            }
        );
    }

    /// An agent that hears nobody keeps its clock; one whose neighbour falls silent leaves it
    /// out once its newest sample is old.
    #[test]
    fn no_fresh_sample_no_change() {
        let mut a = ClockSync::new(0, &[1]);
        assert_eq!(a.next_echo(), None);
        assert_eq!(a.update(0, false), 0.0);
        assert_eq!(a.update(2_000_000_000, false), 0.0);
        a.receive(1, 1_000_500, Some((0, 1_000_000, 1_000_400)), 1_000_100);
        let change = a.update(4_000_000_000, false);
        assert!(change != 0.0);
        assert_eq!(a.update(20_000_000_000, false), 0.0, "sample 16 s old");
    }
}
