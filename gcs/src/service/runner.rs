//! The control tick on an OS thread of its own: it never shares a worker with HTTP, the
//! WebSocket or file I/O, so a flood of clients or a slow disk cannot delay a setpoint
//! (docs/design.md §13.2). The thread sleeps to absolute deadlines `1/rate_hz` apart (a missed
//! deadline is skipped, not caught up; when the vehicles stream at the tick's rate and in phase
//! the deadlines are moved, a little per tick, to just after their samples arrive:
//! [`super::phase`]), applies the requests that arrived meanwhile at the tick
//! boundary, runs one [`Controller::tick`] on the store's snapshot and acks, hands the tick's
//! frames to the sender thread in one batch, and publishes the snapshot. It blocks on nothing
//! else: events and CSV rows go into bounded queues that other threads drain.
//!
//! The sender thread ("gcs-send") encodes (sequence number, signature) and sends every frame of
//! a batch, in the order the tick produced them, through the links' non-blocking sockets. The
//! sends are most of the service's cost at N = 1000 (the kernel's UDP path, one `send_to` per
//! vehicle: every vehicle has its own socket, so no `sendmmsg` can batch them,
//! docs/performance.md); on their own thread they run beside the next tick's wait instead of
//! inside its compute time, on the other core. The telemetry-to-setpoint latency is taken as
//! each setpoint leaves, so it includes the hand-over.

use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavMessage, MavResult};
use mavlink::MAVLinkV2MessageRaw;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::handle::Request;
use super::link::Link;
use super::phase;
use super::record::Recorder;
use super::snapshot::{Publisher, StatsView};
use super::stats::SharedStats;
use super::telemetry::{Store, VehicleSnapshot};
use super::tick::{Controller, Wire};

/// How many vehicles' samples the phase lock reads per tick, at most.
const PHASE_SAMPLES: usize = 64;

/// A frame the tick sends, waiting for the sender thread.
struct Outgoing {
    link: usize,
    msg: MavMessage,
    /// For a setpoint from the law: when the attitude it used arrived (the latency's start).
    telemetry_at: Option<Instant>,
}

/// The tick's wire: a frame for a link with a peer joins the tick's batch (true); a link with
/// no peer yet has nobody to send to (false), as the tick has always been told. A datagram the
/// socket then refuses is counted as a send failure of its link (`LinkCounters`).
struct Batch<'a> {
    links: &'a [Arc<Link>],
    out: &'a mut Vec<Outgoing>,
}

impl Wire for Batch<'_> {
    fn send(&mut self, j: usize, msg: &MavMessage) -> bool {
        if self.links[j].peer().is_none() {
            return false;
        }
        self.out.push(Outgoing {
            link: j,
            msg: msg.clone(),
            telemetry_at: None,
        });
        true
    }
}

#[derive(Default)]
struct Pending {
    frames: Vec<Outgoing>,
    /// The tick thread has ended: send what is left and stop.
    closed: bool,
    /// The sender thread panicked with this message.
    failed: Option<String>,
}

/// The batches between the tick thread and the sender thread. Two vectors swap between them,
/// so that the steady state allocates nothing; a batch the sender has not taken yet when the
/// next one comes is extended, never dropped.
#[derive(Default)]
struct Queue {
    pending: Mutex<Pending>,
    wake: Condvar,
}

impl Queue {
    fn lock(&self) -> std::sync::MutexGuard<'_, Pending> {
        self.pending.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Hands `batch` over (leaving it empty): whether the sender is still alive, else its
    /// panic message.
    fn hand_over(&self, batch: &mut Vec<Outgoing>) -> Result<(), String> {
        let mut g = self.lock();
        if let Some(m) = &g.failed {
            return Err(format!("the sender thread panicked: {m}"));
        }
        if batch.is_empty() {
            return Ok(());
        }
        if g.frames.is_empty() {
            std::mem::swap(&mut g.frames, batch);
        } else {
            g.frames.append(batch);
        }
        drop(g);
        self.wake.notify_one();
        Ok(())
    }

    fn close(&self) {
        self.lock().closed = true;
        self.wake.notify_one();
    }

    /// The sender thread: every batch, in order, until closed and empty.
    fn send_loop(&self, links: &[Arc<Link>], stats: &SharedStats) {
        let mut batch: Vec<Outgoing> = Vec::new();
        let mut latencies_s: Vec<f64> = Vec::new();
        loop {
            {
                let mut g = self.lock();
                while g.frames.is_empty() && !g.closed {
                    g = self.wake.wait(g).unwrap_or_else(|p| p.into_inner());
                }
                if g.frames.is_empty() {
                    return;
                }
                std::mem::swap(&mut g.frames, &mut batch);
            }
            for o in batch.drain(..) {
                let link = &links[o.link];
                // A peer never goes back to none: the tick saw one.
                let Some(peer) = link.peer() else { continue };
                let mut raw = MAVLinkV2MessageRaw::new();
                let bytes = link.encode(&mut raw, &o.msg);
                link.send_encoded(bytes, peer);
                if let Some(t) = o.telemetry_at {
                    latencies_s.push(t.elapsed().as_secs_f64());
                }
            }
            if !latencies_s.is_empty() {
                stats.with(|st| {
                    for l in latencies_s.drain(..) {
                        st.record_latency(l);
                    }
                });
            }
        }
    }
}

/// Starts the sender thread of `queue`.
fn spawn_sender(
    queue: Arc<Queue>,
    links: Vec<Arc<Link>>,
    stats: Arc<SharedStats>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("gcs-send".into())
        .spawn(move || {
            let q = queue.clone();
            let run = std::panic::AssertUnwindSafe(move || q.send_loop(&links, &stats));
            if let Err(p) = std::panic::catch_unwind(run) {
                queue.lock().failed = Some(panic_message(p.as_ref()));
            }
        })
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into())
}

/// Closes the queue however the tick thread ends, so that the sender sends what is left and
/// stops.
struct CloseOnDrop(Arc<Queue>);

impl Drop for CloseOnDrop {
    fn drop(&mut self) {
        self.0.close();
    }
}

/// Everything the control thread owns.
pub struct ControlTask {
    pub controller: Controller,
    pub links: Vec<Arc<Link>>,
    pub store: Arc<Store>,
    pub stats: Arc<SharedStats>,
    pub publisher: Publisher,
    pub recorder: Option<Arc<Recorder>>,
    pub start: Instant,
}

impl ControlTask {
    /// Starts the thread; it runs until `cancel` fires. `on_panic` is called (on the thread)
    /// with the panic's message if the tick panics.
    pub(crate) fn spawn(
        self,
        requests: mpsc::Receiver<Request>,
        cancel: CancellationToken,
        on_panic: impl FnOnce(String) + Send + 'static,
    ) -> std::io::Result<std::thread::JoinHandle<()>> {
        std::thread::Builder::new()
            .name("gcs-tick".into())
            .spawn(move || {
                raise_priority();
                let run = std::panic::AssertUnwindSafe(move || self.run(requests, cancel));
                match std::panic::catch_unwind(run) {
                    Ok(Ok(())) => {}
                    Ok(Err(msg)) => on_panic(msg),
                    Err(p) => on_panic(panic_message(p.as_ref())),
                }
            })
    }

    /// The tick loop until `cancel` fires; an error if the sender thread failed (the tick then
    /// ends as if it had panicked: nothing it computes would reach a vehicle).
    fn run(
        mut self,
        mut requests: mpsc::Receiver<Request>,
        cancel: CancellationToken,
    ) -> Result<(), String> {
        let period_s = 1.0 / self.controller.config().rate_hz;
        let period = Duration::from_secs_f64(period_s);
        let n = self.links.len();
        let mut snap: Vec<VehicleSnapshot> = Vec::with_capacity(n);
        let mut acks: Vec<(usize, u32, MavResult)> = Vec::new();
        let mut stats_view = StatsView::default();
        let mut stats_at = Instant::now();
        let mut next = Instant::now();
        let mut last = next;
        let links = self.links.clone();
        let queue = Arc::new(Queue::default());
        let close = CloseOnDrop(queue.clone());
        // It inherits the tick's scheduling class or nice value (set before it starts): what it
        // sends is the tick's output.
        let sender = spawn_sender(queue.clone(), links.clone(), self.stats.clone())
            .map_err(|e| format!("cannot start the sender thread: {e}"))?;
        let mut batch: Vec<Outgoing> = Vec::with_capacity(2 * n);
        // The phase lock needs samples once per tick; a few dozen vehicles spread over the fleet
        // tell the burst's phase as well as all of them.
        let cfg = self.controller.config();
        let lock_phase = cfg.telemetry_rate_hz == cfg.rate_hz;
        let lock_stride = n.div_ceil(PHASE_SAMPLES).max(1);
        let mut lock = phase::PhaseLock::default();
        let mut locked = false;
        while !cancel.is_cancelled() {
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            }
            let now = Instant::now();
            while next <= now {
                next += period;
            }
            // Requests that arrived since the last tick take effect at this boundary.
            while let Ok(req) = requests.try_recv() {
                self.controller.handle(req);
            }
            let dt_s = now.duration_since(last).as_secs_f64();
            last = now;
            self.store.snapshot_into(now, &mut snap);
            self.store.take_acks_into(&mut acks);
            if lock_phase {
                let ages = snap.iter().step_by(lock_stride).map(|v| v.attitude_age_s);
                let shift = lock.update(ages, period_s);
                if lock.locked() != locked {
                    locked = lock.locked();
                    tracing::info!(
                        "tick {} the telemetry's phase",
                        if locked {
                            "locked to"
                        } else {
                            "no longer locked to"
                        }
                    );
                }
                match shift {
                    Some(s) if s >= 0.0 => next += Duration::from_secs_f64(s),
                    Some(s) => next -= Duration::from_secs_f64(-s),
                    None => {}
                }
            }
            self.controller.tick(
                now,
                dt_s,
                &snap,
                &acks,
                &mut Batch {
                    links: &links,
                    out: &mut batch,
                },
            );
            let outbox = self.controller.outbox();
            for o in &mut batch {
                if matches!(o.msg, MavMessage::SET_ATTITUDE_TARGET(_))
                    && outbox[o.link].is_some_and(|s| s.from_law)
                {
                    o.telemetry_at = Duration::try_from_secs_f64(snap[o.link].attitude_age_s)
                        .ok()
                        .and_then(|age| now.checked_sub(age));
                }
            }
            queue.hand_over(&mut batch)?;
            if let Some(rec) = &self.recorder {
                for j in 0..n {
                    if let Some(row) = self.controller.csv_row(j) {
                        rec.csv_row(row);
                    }
                }
            }
            let compute_s = now.elapsed().as_secs_f64();
            let c = &self.controller;
            let in_law = c.in_law();
            let flying = in_law.iter().filter(|&&x| x).count();
            let all_in_law = c.flew().iter().zip(in_law).all(|(&f, &i)| !f || i);
            let all_flew = c.flew().iter().all(|&f| f);
            self.stats.with(|st| {
                st.record(dt_s, period_s, compute_s, &snap, in_law);
                st.record_coverage(c.t_law_s().is_some(), all_in_law, flying, all_flew);
            });
            if stats_at.elapsed() >= Duration::from_secs(1) {
                stats_at = Instant::now();
                let r = self.stats.recent();
                stats_view = StatsView {
                    ticks: r.ticks,
                    compute_p99_ms: r.compute_s.p99 * 1e3,
                    jitter_p99_ms: r.jitter_s.p99 * 1e3,
                };
            }
            let t_s = now.duration_since(self.start).as_secs_f64();
            let controller = &self.controller;
            self.publisher
                .publish(|s| controller.fill_snapshot(s, t_s, stats_view));
        }
        // The last batch (the landing's commands) goes out before the service exits.
        drop(close);
        sender
            .join()
            .map_err(|p| format!("the sender thread panicked: {}", panic_message(p.as_ref())))?;
        let failed = queue.lock().failed.take();
        match failed {
            Some(m) => Err(format!("the sender thread panicked: {m}")),
            None => Ok(()),
        }
    }
}

/// Asks the scheduler to prefer the tick over the service's other threads: the real-time class,
/// else a lower nice value. Only a privileged process may; otherwise the tick runs at the
/// normal priority (docs/design.md §13.2 has what each measured).
fn raise_priority() {
    // The real-time class first (it needs CAP_SYS_NICE, as root has): woken at its deadline the
    // thread preempts the API's workers at once, where a nice value still waits for the
    // scheduler's next slice (1500 WebSocket clients took the jitter p99 to 8 ms at nice -10 on
    // two cores). The thread sleeps between ticks, and Linux's real-time throttling keeps 5 % of
    // each core for other threads even if it never did.
    let param = libc::sched_param { sched_priority: 10 };
    // SAFETY: pid 0 is the calling thread; `param` outlives the call.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
        return;
    }
    // SAFETY: gettid and setpriority take and return plain integers.
    let r = unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, -10)
    };
    if r != 0 {
        tracing::debug!(
            "the control thread keeps the normal priority: {}",
            std::io::Error::last_os_error()
        );
    }
}
