//! The control tick on an OS thread of its own: it never shares a worker with HTTP, the
//! WebSocket or file I/O, so a flood of clients or a slow disk cannot delay a setpoint
//! (docs/design.md §13.2). The thread sleeps to absolute deadlines `1/rate_hz` apart (a missed
//! deadline is skipped, not caught up), applies the requests that arrived meanwhile at the tick
//! boundary, runs one [`Controller::tick`] on the store's snapshot and acks, sends through the
//! links' non-blocking sockets, and publishes the snapshot. It blocks on nothing else: events
//! and CSV rows go into bounded queues that other threads drain.

use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavMessage, MavResult};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::handle::Request;
use super::link::Link;
use super::record::Recorder;
use super::snapshot::{Publisher, StatsView};
use super::stats::SharedStats;
use super::telemetry::{Store, VehicleSnapshot};
use super::tick::{Controller, Wire};

/// The links as the tick's wire.
struct Links<'a>(&'a [Arc<Link>]);

impl Wire for Links<'_> {
    fn send(&mut self, j: usize, msg: &MavMessage) -> bool {
        self.0[j].send(msg)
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
                if let Err(p) = std::panic::catch_unwind(run) {
                    let msg = p
                        .downcast_ref::<&str>()
                        .map(|s| s.to_string())
                        .or_else(|| p.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "(no message)".into());
                    on_panic(msg);
                }
            })
    }

    fn run(mut self, mut requests: mpsc::Receiver<Request>, cancel: CancellationToken) {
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
            self.controller
                .tick(now, dt_s, &snap, &acks, &mut Links(&links));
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
                for j in 0..n {
                    if c.outbox()[j].is_some_and(|s| s.from_law) {
                        st.record_latency(compute_s + snap[j].attitude_age_s);
                    }
                }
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
