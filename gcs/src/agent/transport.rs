//! The neighbour-state transport: how a vehicle's law state reaches its neighbours, and the
//! operator's station's plans reach every vehicle (docs/design.md §16.5). One trait, two
//! implementations: [`MemoryBus`] for lockstep tests (delivery after a delay in law time,
//! seeded loss, per receiver), and `ZenohTransport` (peer or client mode, explicit endpoints,
//! no scouting, a subscription per neighbour; cargo feature `zenoh`) for processes.
//!
//! The transport moves bytes; decoding, the fleet, neighbour and freshness checks are the
//! receiver's ([`super::neighbours::Neighbours`]), so that both implementations are judged by
//! the same code.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use super::plan::{PlanAsk, PlanDecodeError, PlanMsg};
use super::state::{self, FleetError, LawState};

/// Why a transport could not be opened or could not publish.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("key: {0}")]
    Key(#[from] FleetError),
    #[error("encoding the law state: {0}")]
    Encode(#[from] state::EncodeError),
    #[error("encoding the plan: {0}")]
    Plan(#[from] PlanDecodeError),
    #[error("this transport does not publish plans (open it as the station's)")]
    NoPlanPublisher,
    #[error("this transport publishes no vehicle state (it is the station's)")]
    NoStatePublisher,
    #[error("zenoh: {0}")]
    Zenoh(String),
}

/// Publishes this vehicle's law state and hands over what its neighbours published.
pub trait StateTransport {
    /// Publishes `msg` on this vehicle's key.
    fn publish(&mut self, msg: &LawState) -> Result<(), TransportError>;
    /// Hands every message received since the last call to `sink`, oldest first, as bytes:
    /// law states and plans alike (the receiver tells them apart by their magic).
    fn poll(&mut self, sink: &mut dyn FnMut(&[u8]));
    /// As [`Self::poll`], with each message's arrival time by this machine's clock (ns since
    /// the UNIX epoch) where the transport knows it: a message taken in at a tick may have
    /// arrived most of a tick earlier, and the clock offset estimation needs the arrival
    /// (docs/design.md §17.2). `None`: the caller takes the time of the poll.
    fn poll_timed(&mut self, sink: &mut dyn FnMut(&[u8], Option<u64>)) {
        self.poll(&mut |b| sink(b, None));
    }
    /// Publishes a plan on the fleet's plan key: the station's plans, and an agent's answer to
    /// a [`PlanAsk`].
    fn publish_plan(&mut self, msg: &PlanMsg) -> Result<(), TransportError> {
        let _ = msg;
        Err(TransportError::NoPlanPublisher)
    }
    /// Publishes an ask for a plan on the fleet's plan key.
    fn publish_ask(&mut self, ask: &PlanAsk) -> Result<(), TransportError> {
        let _ = ask;
        Err(TransportError::NoPlanPublisher)
    }
}

/// How one receiver's inbound messages are degraded on the in-memory bus.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inbound {
    /// Delivered this long (law time) after publication, s.
    pub delay_s: f64,
    /// Probability that a message is lost, 0..=1.
    pub loss: f64,
    /// Seed of the loss draws (deterministic runs).
    pub seed: u64,
}

impl Inbound {
    pub const PERFECT: Inbound = Inbound {
        delay_s: 0.0,
        loss: 0.0,
        seed: 1,
    };
}

#[derive(Debug)]
struct Endpoint {
    inbound: Inbound,
    rng: u64,
    /// (deliver at, bytes), in publication order; the delay is the same for all, so also in
    /// delivery order.
    queue: VecDeque<(f64, Vec<u8>)>,
    /// Messages not lost (delivered or still on their way), and lost.
    passed: u64,
    lost: u64,
}

#[derive(Debug, Default)]
struct Bus {
    now_s: f64,
    endpoints: Vec<Endpoint>,
}

/// An in-process bus in law time: every publication goes to every other endpoint (as a Zenoh
/// subscription to the fleet's keys would), delayed and thinned per receiver. The test moves
/// time on with [`MemoryBus::set_time`].
#[derive(Debug, Clone, Default)]
pub struct MemoryBus(Arc<Mutex<Bus>>);

impl MemoryBus {
    pub fn new() -> Self {
        Self::default()
    }

    /// A new endpoint whose inbound messages are degraded as `inbound` says.
    pub fn endpoint(&self, inbound: Inbound) -> MemoryTransport {
        let mut bus = self.0.lock().expect("bus lock");
        bus.endpoints.push(Endpoint {
            inbound,
            rng: inbound.seed.max(1),
            queue: VecDeque::new(),
            passed: 0,
            lost: 0,
        });
        MemoryTransport {
            bus: self.clone(),
            index: bus.endpoints.len() - 1,
            buf: Vec::new(),
        }
    }

    /// Law time now, s: messages whose delivery time has come are handed over by `poll`.
    pub fn set_time(&self, now_s: f64) {
        self.0.lock().expect("bus lock").now_s = now_s;
    }

    /// (passed, lost) of endpoint `index`'s inbound messages so far: passed ones are delivered
    /// or on their way.
    pub fn counts(&self, index: usize) -> (u64, u64) {
        let bus = self.0.lock().expect("bus lock");
        let e = &bus.endpoints[index];
        (e.passed, e.lost)
    }
}

/// One vehicle's end of a [`MemoryBus`].
#[derive(Debug)]
pub struct MemoryTransport {
    bus: MemoryBus,
    index: usize,
    buf: Vec<u8>,
}

impl MemoryTransport {
    /// This endpoint's index on its bus (for [`MemoryBus::counts`]).
    pub fn index(&self) -> usize {
        self.index
    }
}

/// xorshift64: a few lines, deterministic, enough for loss draws.
fn next_unit(rng: &mut u64) -> f64 {
    *rng ^= *rng << 13;
    *rng ^= *rng >> 7;
    *rng ^= *rng << 17;
    (*rng >> 11) as f64 / (1u64 << 53) as f64
}

impl MemoryTransport {
    /// Sends `self.buf` to every other endpoint, delayed and thinned per receiver.
    fn broadcast(&mut self) {
        let mut bus = self.bus.0.lock().expect("bus lock");
        let now_s = bus.now_s;
        for (i, e) in bus.endpoints.iter_mut().enumerate() {
            if i == self.index {
                continue;
            }
            if e.inbound.loss > 0.0 && next_unit(&mut e.rng) < e.inbound.loss {
                e.lost += 1;
                continue;
            }
            e.passed += 1;
            e.queue
                .push_back((now_s + e.inbound.delay_s, self.buf.clone()));
        }
    }
}

impl StateTransport for MemoryTransport {
    fn publish(&mut self, msg: &LawState) -> Result<(), TransportError> {
        self.buf.clear();
        msg.encode_into(&mut self.buf)?;
        self.broadcast();
        Ok(())
    }

    fn publish_plan(&mut self, msg: &PlanMsg) -> Result<(), TransportError> {
        self.buf = msg.encode()?;
        self.broadcast();
        Ok(())
    }

    fn publish_ask(&mut self, ask: &PlanAsk) -> Result<(), TransportError> {
        self.buf = ask.encode()?;
        self.broadcast();
        Ok(())
    }

    fn poll(&mut self, sink: &mut dyn FnMut(&[u8])) {
        let mut bus = self.bus.0.lock().expect("bus lock");
        let now_s = bus.now_s;
        let e = &mut bus.endpoints[self.index];
        // A tolerance of a nanosecond: a delay of a whole number of ticks arrives on its tick
        // although law time is a sum of floating-point steps.
        while e.queue.front().is_some_and(|(at, _)| *at <= now_s + 1e-9) {
            let (_, bytes) = e.queue.pop_front().expect("front checked");
            sink(&bytes);
        }
    }
}

#[cfg(feature = "zenoh")]
/// How a session joins the Zenoh network (docs/design.md §16.7): `Peer`, the default, talks to
/// the sessions it listens for or connects to directly (on one machine, explicit loopback
/// endpoints); `Client` talks only to the router it connects to (`gcs router`, or `zenohd`),
/// which forwards each publication to the sessions subscribed to its key.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum ZenohMode {
    #[default]
    Peer,
    Client,
}

#[cfg(feature = "zenoh")]
impl ZenohMode {
    /// The name Zenoh's configuration gives the mode.
    pub fn name(self) -> &'static str {
        match self {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
        }
    }
}

#[cfg(feature = "zenoh")]
/// Where a Zenoh session listens and whom it connects to, and in which mode. Multicast and
/// gossip scouting are off: every connection is one given here (`tcp/127.0.0.1:7447`), so
/// nothing depends on the network allowing multicast and no peer connects to peers it was told
/// of by others (gossip made a full mesh of every pair whatever the endpoints said).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ZenohEndpoints {
    pub mode: ZenohMode,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
}

#[cfg(feature = "zenoh")]
/// A vehicle's Zenoh session: one publisher on its own key, one subscriber on each neighbour's
/// state key, and a publisher and a subscriber on the plan key (for asks and answers); or the
/// station's: a publisher on the plan key and subscribers on the fleet's states and the plan
/// key (another station's plans, agents' answers).
pub struct ZenohTransport {
    session: zenoh::Session,
    /// The vehicle's state key (none for the station).
    publisher: Option<zenoh::pubsub::Publisher<'static>>,
    /// The plan key: the station's plans, asks and answers.
    plan_publisher: Option<zenoh::pubsub::Publisher<'static>>,
    /// Each with its ring of received messages, filled on Zenoh's thread as they arrive.
    subscribers: Vec<(zenoh::pubsub::Subscriber<()>, Arc<Mutex<Inbox>>)>,
    buf: Vec<u8>,
}

/// A subscriber's messages with their arrival times, oldest first. A ring, not a FIFO: a full
/// FIFO makes the session's thread that delivers into it wait for the thread that drains it
/// (four of sixteen `gcs agent`s hung so when every session still heard its own publications,
/// docs/design.md §17.5); a ring drops its oldest messages instead, and the neighbour table
/// keeps only the newest anyway.
#[cfg(feature = "zenoh")]
struct Inbox {
    capacity: usize,
    queue: VecDeque<(u64, Vec<u8>)>,
}

#[cfg(feature = "zenoh")]
impl Inbox {
    fn push(&mut self, arrived_ns: u64, bytes: Vec<u8>) {
        if self.queue.len() == self.capacity {
            self.queue.pop_front();
        }
        self.queue.push_back((arrived_ns, bytes));
    }
}

/// Samples a subscriber holds between polls. A vehicle's subscriber hears one neighbour (one
/// state a tick), so 16 is sixteen ticks of it; the station's hears the whole fleet, 256 as
/// Zenoh's default FIFO (a tick of a 256-vehicle fleet).
#[cfg(feature = "zenoh")]
pub const NEIGHBOUR_SAMPLES: usize = 16;
#[cfg(feature = "zenoh")]
const FLEET_SAMPLES: usize = 256;

/// A link's batch, bytes (Zenoh's default is 65 535, allocated per link and direction): a law
/// state is about 100 bytes and a plan a few hundred; larger messages are fragmented.
#[cfg(feature = "zenoh")]
const BATCH_BYTES: u16 = 8192;

#[cfg(feature = "zenoh")]
fn zerr(e: impl std::fmt::Display) -> TransportError {
    TransportError::Zenoh(e.to_string())
}

/// Zenoh's thread pools of an agent's or the station's process when `ZENOH_RUNTIME` is not
/// set (a router keeps Zenoh's own: it is the hub of every message): its five runtimes (app, acceptor, tx,
/// rx with two workers, net) handed over to one runtime of one worker. A session of `gcs` moves
/// about a hundred small messages a second; with six threads each message crossed two or three
/// of them, and the context switches were most of an agent's CPU (docs/design.md §17.5: 2.0 %
/// of a core per agent at N = 16 with six threads, 1.2 % with one).
#[cfg(feature = "zenoh")]
pub const ZENOH_RUNTIME_DEFAULT: &str =
    "(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), rx: (handover: app), net: (handover: app))";

/// Sets `ZENOH_RUNTIME` to [`ZENOH_RUNTIME_DEFAULT`] unless the environment has it, once, before
/// the first session: Zenoh reads it when it starts its first runtime. Setting the environment
/// races only with C code reading it on another thread at that instant (Rust's own readers take
/// std's lock); `gcs` opens its first session before any other thread of its own reads it.
#[cfg(feature = "zenoh")]
fn zenoh_runtime_default() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("ZENOH_RUNTIME").is_none() {
            std::env::set_var("ZENOH_RUNTIME", ZENOH_RUNTIME_DEFAULT);
        }
    });
}

#[cfg(feature = "zenoh")]
/// The configuration of every session `gcs` opens: `mode` as given ("router" for
/// `gcs router`), multicast and gossip scouting off, the endpoints, smaller batches.
fn zenoh_config(
    mode: &str,
    listen: &[String],
    connect: &[String],
) -> Result<zenoh::Config, TransportError> {
    let mut config = zenoh::Config::default();
    let json = |v: &[String]| serde_json::to_string(v).expect("strings serialise");
    for (key, value) in [
        ("mode", format!("\"{mode}\"")),
        ("scouting/multicast/enabled", "false".to_string()),
        ("scouting/gossip/enabled", "false".to_string()),
        ("listen/endpoints", json(listen)),
        ("connect/endpoints", json(connect)),
        ("transport/link/tx/batch_size", BATCH_BYTES.to_string()),
        ("transport/link/rx/buffer_size", BATCH_BYTES.to_string()),
    ] {
        config.insert_json5(key, &value).map_err(zerr)?;
    }
    Ok(config)
}

#[cfg(feature = "zenoh")]
impl ZenohTransport {
    /// Opens a vehicle's session and declares the publisher on
    /// `formation/<fleet>/<vehicle>/state` and one subscriber on
    /// `formation/<fleet>/<k>/state` for each `k` of `neighbours` (vehicle names), and one on
    /// `formation/<fleet>/plan`: a vehicle hears its neighbours and the plan, not the fleet,
    /// and not its own publications. Blocking (Zenoh's `wait`): call it from a plain thread or
    /// a multi-threaded tokio runtime's blocking section.
    pub fn open(
        fleet: &str,
        vehicle: &str,
        neighbours: &[String],
        endpoints: &ZenohEndpoints,
    ) -> Result<Self, TransportError> {
        use zenoh::Wait;
        let own_key = state::state_key(fleet, vehicle)?;
        let mut keys = vec![super::plan::plan_key(fleet)?];
        for k in neighbours {
            keys.push(state::state_key(fleet, k)?);
        }
        let mut t = Self::session(endpoints)?;
        t.publisher = Some(t.session.declare_publisher(own_key).wait().map_err(zerr)?);
        t.plan_publisher = Some(
            t.session
                .declare_publisher(keys[0].clone())
                .wait()
                .map_err(zerr)?,
        );
        for key in keys {
            t.subscribe(key, NEIGHBOUR_SAMPLES)?;
        }
        Ok(t)
    }

    /// Opens the operator's station's session: a publisher on `formation/<fleet>/plan`, a
    /// subscriber on every vehicle's state, `formation/<fleet>/*/state`, and one on the plan key
    /// (other sessions' plans and asks). Blocking, as [`Self::open`].
    pub fn open_station(fleet: &str, endpoints: &ZenohEndpoints) -> Result<Self, TransportError> {
        use zenoh::Wait;
        let plan_key = super::plan::plan_key(fleet)?;
        let fleet_key = state::fleet_states_key(fleet)?;
        let mut t = Self::session(endpoints)?;
        t.plan_publisher = Some(
            t.session
                .declare_publisher(plan_key.clone())
                .wait()
                .map_err(zerr)?,
        );
        t.subscribe(fleet_key, FLEET_SAMPLES)?;
        t.subscribe(plan_key, NEIGHBOUR_SAMPLES)?;
        Ok(t)
    }

    /// A session without publishers or subscribers yet.
    fn session(endpoints: &ZenohEndpoints) -> Result<Self, TransportError> {
        use zenoh::Wait;
        zenoh_runtime_default();
        let config = zenoh_config(endpoints.mode.name(), &endpoints.listen, &endpoints.connect)?;
        let session = zenoh::open(config).wait().map_err(zerr)?;
        Ok(Self {
            session,
            publisher: None,
            plan_publisher: None,
            subscribers: Vec::new(),
            buf: Vec::new(),
        })
    }

    /// Adds a subscriber on `key` holding `samples` between polls; only other sessions'
    /// publications (the station hears no plan of its own). Each message is timed as Zenoh's
    /// thread hands it over.
    fn subscribe(&mut self, key: String, samples: usize) -> Result<(), TransportError> {
        use zenoh::Wait;
        let inbox = Arc::new(Mutex::new(Inbox {
            capacity: samples.max(1),
            queue: VecDeque::with_capacity(samples.max(1)),
        }));
        let into = inbox.clone();
        let s = self
            .session
            .declare_subscriber(key)
            .allowed_origin(zenoh::sample::Locality::Remote)
            .callback(move |sample| {
                let arrived_ns = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos() as u64);
                let bytes = sample.payload().to_bytes().into_owned();
                into.lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .push(arrived_ns, bytes);
            })
            .wait()
            .map_err(zerr)?;
        self.subscribers.push((s, inbox));
        Ok(())
    }

    /// Puts `bytes` (a plan or an ask) on the fleet's plan key.
    fn put_on_plan_key(&self, bytes: Vec<u8>) -> Result<(), TransportError> {
        use zenoh::Wait;
        let Some(p) = &self.plan_publisher else {
            return Err(TransportError::NoPlanPublisher);
        };
        p.put(bytes).wait().map_err(zerr)
    }

    /// Closes the session (its sockets and tasks).
    pub fn close(self) -> Result<(), TransportError> {
        use zenoh::Wait;
        self.session.close().wait().map_err(zerr)
    }
}

#[cfg(feature = "zenoh")]
/// A Zenoh router in this process (`gcs router`, what `zenohd` does): it forwards each
/// publication of its clients and peers to the sessions subscribed to its key.
pub struct ZenohRouter {
    session: zenoh::Session,
}

#[cfg(feature = "zenoh")]
impl ZenohRouter {
    /// Opens a router listening on `listen` and connected to the routers of `connect`
    /// (`tcp/IP:PORT` each). Blocking, as [`ZenohTransport::open`].
    pub fn open(listen: &[String], connect: &[String]) -> Result<Self, TransportError> {
        use zenoh::Wait;
        let session = zenoh::open(zenoh_config("router", listen, connect)?)
            .wait()
            .map_err(zerr)?;
        Ok(Self { session })
    }

    /// The router's Zenoh id (in its log line).
    pub fn id(&self) -> String {
        self.session.zid().to_string()
    }

    /// Closes the router (its clients lose their connection).
    pub fn close(self) -> Result<(), TransportError> {
        use zenoh::Wait;
        self.session.close().wait().map_err(zerr)
    }
}

#[cfg(feature = "zenoh")]
impl StateTransport for ZenohTransport {
    fn publish(&mut self, msg: &LawState) -> Result<(), TransportError> {
        use zenoh::Wait;
        self.buf.clear();
        msg.encode_into(&mut self.buf)?;
        let Some(p) = &self.publisher else {
            return Err(TransportError::NoStatePublisher);
        };
        p.put(self.buf.as_slice()).wait().map_err(zerr)
    }

    fn poll(&mut self, sink: &mut dyn FnMut(&[u8])) {
        self.poll_timed(&mut |b, _| sink(b));
    }

    fn poll_timed(&mut self, sink: &mut dyn FnMut(&[u8], Option<u64>)) {
        for (_, inbox) in &self.subscribers {
            // Taken out whole so that Zenoh's thread never waits on the sink.
            let taken = std::mem::take(&mut inbox.lock().unwrap_or_else(|p| p.into_inner()).queue);
            for (arrived_ns, bytes) in &taken {
                sink(bytes, Some(*arrived_ns));
            }
        }
    }

    fn publish_plan(&mut self, msg: &PlanMsg) -> Result<(), TransportError> {
        self.put_on_plan_key(msg.encode()?)
    }

    fn publish_ask(&mut self, ask: &PlanAsk) -> Result<(), TransportError> {
        self.put_on_plan_key(ask.encode()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn msg(vehicle: u16, seq: u64) -> LawState {
        LawState {
            fleet: "f".into(),
            vehicle,
            seq,
            exchange: 0,
            law_time_s: seq as f64 * 0.02,
            sent_unix_ns: 0,
            active: true,
            xi_m: Vector3::new(1.0, 2.0, 3.0),
            torque: None,
            position_m: None,
            echo: None,
            plan_seq: None,
            internals: None,
        }
    }

    fn collect(t: &mut impl StateTransport) -> Vec<LawState> {
        let mut got = Vec::new();
        t.poll(&mut |b| got.push(LawState::decode(b).unwrap()));
        got
    }

    #[test]
    fn memory_bus_delivers_to_the_others_after_their_delay() {
        let bus = MemoryBus::new();
        let mut a = bus.endpoint(Inbound::PERFECT);
        let mut b = bus.endpoint(Inbound {
            delay_s: 0.04,
            ..Inbound::PERFECT
        });
        a.publish(&msg(0, 1)).unwrap();
        assert!(collect(&mut a).is_empty(), "not to itself");
        assert!(collect(&mut b).is_empty(), "not before its delay");
        b.publish(&msg(1, 1)).unwrap();
        assert_eq!(collect(&mut a), vec![msg(1, 1)], "a's inbound is undelayed");
        bus.set_time(0.02);
        assert!(collect(&mut b).is_empty());
        bus.set_time(0.04);
        assert_eq!(collect(&mut b), vec![msg(0, 1)]);
    }

    #[test]
    fn memory_bus_loses_the_fraction_it_is_told_to() {
        let bus = MemoryBus::new();
        let mut a = bus.endpoint(Inbound::PERFECT);
        let b = bus.endpoint(Inbound {
            loss: 0.1,
            seed: 7,
            ..Inbound::PERFECT
        });
        for seq in 0..10_000 {
            a.publish(&msg(0, seq)).unwrap();
        }
        let (passed, lost) = bus.counts(b.index());
        assert_eq!(passed + lost, 10_000);
        assert!((900..1100).contains(&lost), "lost {lost} of 10 000");
    }
}
