//! COMMAND_LONG with its COMMAND_ACK, one command at a time per vehicle, driven by the control
//! tick: the head of the queue is sent, resent after `command_timeout_s` with `confirmation`
//! counting up (as MAVLink asks), given `IN_PROGRESS` more time without resending, retried after
//! `TEMPORARILY_REJECTED`, and ended with its result or a timeout. The sequence's
//! [`Command`]s become MAVLink here and nowhere else.
//!
//! No socket and no clock: the tick passes `now_s`, the acks the receive path filed, and a
//! `send` that puts a frame on the wire (false when the link has no peer yet).

use std::collections::VecDeque;

use mavlink::dialects::common::{MavCmd, MavMessage, MavResult, COMMAND_LONG_DATA};

use super::machine::{Command, Outcome, Stream};

/// However many IN_PROGRESS acks a vehicle sends, a command waits at most this many timeouts
/// for its final result.
const IN_PROGRESS_TIMEOUTS: f64 = 10.0;
/// Commands waiting per vehicle; beyond it the oldest queued one is dropped (a flood of
/// operator commands must not grow memory).
const QUEUE: usize = 16;

const ATTITUDE_QUATERNION_ID: f32 = 31.0;
const LOCAL_POSITION_NED_ID: f32 = 32.0;
const EXTENDED_SYS_STATE_ID: f32 = 245.0;

/// The MAVLink command and its seven parameters.
pub fn mav_command(c: Command) -> (MavCmd, [f32; 7]) {
    match c {
        Command::Interval { stream, hz } => {
            let id = match stream {
                Stream::Attitude => ATTITUDE_QUATERNION_ID,
                Stream::Position => LOCAL_POSITION_NED_ID,
                Stream::ExtendedSysState => EXTENDED_SYS_STATE_ID,
            };
            let interval_us = (1e6 / hz).round() as f32;
            (
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [id, interval_us, 0.0, 0.0, 0.0, 0.0, 0.0],
            )
        }
        Command::SetMode(m) => {
            let (main, sub) = m.px4();
            (
                MavCmd::MAV_CMD_DO_SET_MODE,
                [1.0, main as f32, sub as f32, 0.0, 0.0, 0.0, 0.0],
            )
        }
        Command::Arm => (
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
        Command::Disarm => (
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
        Command::Takeoff => (MavCmd::MAV_CMD_NAV_TAKEOFF, [f32::NAN; 7]),
        Command::NavLand => (
            MavCmd::MAV_CMD_NAV_LAND,
            [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN],
        ),
    }
}

/// The COMMAND_LONG of attempt `confirmation` (0 first).
pub fn command_message(
    c: Command,
    target_system: u8,
    target_component: u8,
    confirmation: u8,
) -> MavMessage {
    let (command, p) = mav_command(c);
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        command,
        target_system,
        target_component,
        confirmation,
    })
}

#[derive(Debug, Clone, Copy)]
struct InFlight {
    cmd: Command,
    /// Attempts sent so far.
    attempts: u32,
    /// When the current attempt times out, s.
    deadline_s: f64,
    /// IN_PROGRESS was heard: wait for the final result until then, s.
    in_progress_until_s: Option<f64>,
    /// TEMPORARILY_REJECTED: resend at, s.
    resend_at_s: Option<f64>,
}

/// One vehicle's commands.
#[derive(Debug, Clone)]
pub struct CommandQueue {
    timeout_s: f64,
    attempts: u32,
    queue: VecDeque<Command>,
    current: Option<InFlight>,
    /// Commands dropped because the queue was full.
    pub dropped: u64,
}

impl CommandQueue {
    /// `attempts` per command, each waiting `timeout_s` for its ack.
    pub fn new(timeout_s: f64, attempts: u32) -> Self {
        Self {
            timeout_s,
            attempts: attempts.max(1),
            queue: VecDeque::with_capacity(4),
            current: None,
            dropped: 0,
        }
    }

    pub fn push(&mut self, c: Command) {
        if self.queue.len() == QUEUE {
            self.queue.pop_front();
            self.dropped += 1;
        }
        self.queue.push_back(c);
    }

    /// Nothing queued or waiting.
    pub fn is_idle(&self) -> bool {
        self.current.is_none() && self.queue.is_empty()
    }

    /// An ack from the vehicle: ends, extends or retries the command in flight if it is for
    /// it (anything else is a late ack of an earlier attempt and is ignored).
    pub fn on_ack(
        &mut self,
        now_s: f64,
        command: u32,
        result: MavResult,
        done: &mut Vec<(Command, Outcome)>,
    ) {
        let Some(f) = &mut self.current else { return };
        if mav_command(f.cmd).0 as u32 != command {
            return;
        }
        match result {
            MavResult::MAV_RESULT_ACCEPTED => {
                done.push((f.cmd, Outcome::Accepted));
                self.current = None;
            }
            MavResult::MAV_RESULT_IN_PROGRESS => {
                f.in_progress_until_s
                    .get_or_insert(now_s + self.timeout_s * IN_PROGRESS_TIMEOUTS);
            }
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED if f.attempts < self.attempts => {
                f.resend_at_s = Some(now_s + self.timeout_s / 2.0);
                f.deadline_s = f64::INFINITY;
            }
            other => {
                done.push((f.cmd, Outcome::Refused(format!("{other:?}"))));
                self.current = None;
            }
        }
    }

    /// Sends what is due at `now_s` (the next command, or another attempt) through `send`, and
    /// ends commands that ran out of attempts.
    pub fn poll(
        &mut self,
        now_s: f64,
        mut send: impl FnMut(Command, u8) -> bool,
        done: &mut Vec<(Command, Outcome)>,
    ) {
        loop {
            if let Some(f) = &mut self.current {
                let resend = f.resend_at_s.is_some_and(|t| now_s >= t);
                let waiting_final = f.in_progress_until_s.is_some();
                if waiting_final {
                    if f.in_progress_until_s.is_some_and(|t| now_s >= t) {
                        done.push((
                            f.cmd,
                            Outcome::Timeout {
                                attempts: f.attempts,
                            },
                        ));
                        self.current = None;
                        continue;
                    }
                    return;
                }
                if !(resend || now_s >= f.deadline_s) {
                    return;
                }
                if f.attempts >= self.attempts {
                    done.push((
                        f.cmd,
                        Outcome::Timeout {
                            attempts: f.attempts,
                        },
                    ));
                    self.current = None;
                    continue;
                }
                let confirmation = f.attempts.min(255) as u8;
                f.attempts += 1;
                f.resend_at_s = None;
                f.deadline_s = now_s + self.timeout_s;
                if !send(f.cmd, confirmation) {
                    done.push((f.cmd, Outcome::NoPeer));
                    self.current = None;
                    continue;
                }
                return;
            }
            let Some(cmd) = self.queue.pop_front() else {
                return;
            };
            self.current = Some(InFlight {
                cmd,
                attempts: 0,
                deadline_s: f64::NEG_INFINITY,
                in_progress_until_s: None,
                resend_at_s: None,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::machine::Mode;

    fn run(
        q: &mut CommandQueue,
        now_s: f64,
        sent: &mut Vec<(Command, u8)>,
        done: &mut Vec<(Command, Outcome)>,
    ) {
        q.poll(
            now_s,
            |c, k| {
                sent.push((c, k));
                true
            },
            done,
        );
    }

    #[test]
    fn a_lost_ack_is_retried_with_the_confirmation_counting_up_and_the_retry_is_matched() {
        let mut q = CommandQueue::new(1.0, 4);
        let (mut sent, mut done) = (Vec::new(), Vec::new());
        q.push(Command::Arm);
        run(&mut q, 0.0, &mut sent, &mut done);
        run(&mut q, 0.5, &mut sent, &mut done);
        run(&mut q, 1.0, &mut sent, &mut done);
        assert_eq!(sent, [(Command::Arm, 0), (Command::Arm, 1)]);
        q.on_ack(
            1.1,
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM as u32,
            MavResult::MAV_RESULT_ACCEPTED,
            &mut done,
        );
        assert_eq!(done, [(Command::Arm, Outcome::Accepted)]);
        assert!(q.is_idle());
    }

    #[test]
    fn in_progress_waits_for_the_final_ack_without_resending_but_not_forever() {
        let mut q = CommandQueue::new(0.1, 4);
        let (mut sent, mut done) = (Vec::new(), Vec::new());
        q.push(Command::SetMode(Mode::Offboard));
        run(&mut q, 0.0, &mut sent, &mut done);
        let id = MavCmd::MAV_CMD_DO_SET_MODE as u32;
        q.on_ack(0.05, id, MavResult::MAV_RESULT_IN_PROGRESS, &mut done);
        for k in 1..100 {
            q.on_ack(
                k as f64 * 0.02,
                id,
                MavResult::MAV_RESULT_IN_PROGRESS,
                &mut done,
            );
            run(&mut q, k as f64 * 0.02, &mut sent, &mut done);
        }
        assert_eq!(sent.len(), 1, "never resent while in progress");
        assert_eq!(done.len(), 1);
        assert!(matches!(done[0].1, Outcome::Timeout { .. }), "{done:?}");
    }

    #[test]
    fn a_refusal_ends_the_command_with_its_result_and_the_next_one_goes() {
        let mut q = CommandQueue::new(1.0, 4);
        let (mut sent, mut done) = (Vec::new(), Vec::new());
        q.push(Command::SetMode(Mode::Offboard));
        q.push(Command::Arm);
        run(&mut q, 0.0, &mut sent, &mut done);
        q.on_ack(
            0.1,
            MavCmd::MAV_CMD_DO_SET_MODE as u32,
            MavResult::MAV_RESULT_DENIED,
            &mut done,
        );
        run(&mut q, 0.1, &mut sent, &mut done);
        assert_eq!(
            done,
            [(
                Command::SetMode(Mode::Offboard),
                Outcome::Refused("MAV_RESULT_DENIED".into())
            )]
        );
        assert_eq!(sent.last(), Some(&(Command::Arm, 0)));
    }

    #[test]
    fn temporarily_rejected_is_tried_again_and_no_ack_at_all_is_a_timeout() {
        let mut q = CommandQueue::new(0.2, 3);
        let (mut sent, mut done) = (Vec::new(), Vec::new());
        q.push(Command::NavLand);
        run(&mut q, 0.0, &mut sent, &mut done);
        q.on_ack(
            0.01,
            MavCmd::MAV_CMD_NAV_LAND as u32,
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
            &mut done,
        );
        run(&mut q, 0.05, &mut sent, &mut done);
        run(&mut q, 0.11, &mut sent, &mut done);
        assert_eq!(sent.len(), 2, "resent after half a timeout");
        for k in 0..20 {
            run(&mut q, 0.2 + k as f64 * 0.1, &mut sent, &mut done);
        }
        assert_eq!(sent.len(), 3);
        assert_eq!(done, [(Command::NavLand, Outcome::Timeout { attempts: 3 })]);
    }

    #[test]
    fn no_peer_ends_the_command_at_once_and_a_full_queue_drops_the_oldest() {
        let mut q = CommandQueue::new(1.0, 4);
        let mut done = Vec::new();
        q.push(Command::Arm);
        q.poll(0.0, |_, _| false, &mut done);
        assert_eq!(done, [(Command::Arm, Outcome::NoPeer)]);
        for _ in 0..QUEUE + 5 {
            q.push(Command::Disarm);
        }
        assert_eq!(q.dropped, 5);
    }

    #[test]
    fn commands_become_the_px4_command_longs_they_always_were() {
        let (c, p) = mav_command(Command::SetMode(Mode::Hold));
        assert_eq!(c, MavCmd::MAV_CMD_DO_SET_MODE);
        assert_eq!(&p[..3], &[1.0, 4.0, 3.0]);
        let (c, p) = mav_command(Command::Interval {
            stream: Stream::Position,
            hz: 50.0,
        });
        assert_eq!(c, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL);
        assert_eq!(&p[..2], &[32.0, 20_000.0]);
        assert!(mav_command(Command::Takeoff).1.iter().all(|x| x.is_nan()));
    }
}
