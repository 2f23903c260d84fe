//! The Zenoh neighbour-state transport between sessions of one process over loopback TCP: peer
//! mode, explicit endpoints, scouting off. Each vehicle's state reaches its neighbours intact
//! and in order, paced messages all arrive (their one-way latency is printed), a session hears
//! neither its own publications nor a non-neighbour's (the station hears those), an agent's
//! session closed and reopened is heard again; and the same through a router (`gcs router`'s
//! `ZenohRouter`) with every session a client of it.
//!
//! Then the lockstep flights of `agent_lockstep.rs` (`support/agent_run.rs`) over Zenoh, one
//! session per agent (subscribed to its neighbours and the plan) and one for the station, a
//! full mesh of explicit loopback endpoints:
//! without degradation the flight is the in-memory bus's to the bit; agent 0's inbound 20 ms
//! late and 10 % lost (degraded on arrival, in law time, as the in-memory bus does) still
//! converges; plan changes, a late plan, an agent and the station killed and restarted.

#[path = "support/agent_run.rs"]
mod agent_run;

use std::collections::{HashMap, HashSet, VecDeque};
use std::net::TcpListener;
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};

use agent_run::{fly_run, late_and_lossy, settled_error_m, MemoryNet, Net, Run, SECONDS};
use gcs::agent::neighbours::Neighbours;
use gcs::agent::plan::{FleetMode, PlanMsg, PLAN_MAGIC};
use gcs::agent::state::LawState;
use gcs::agent::transport::{
    Inbound, StateTransport, ZenohEndpoints, ZenohMode, ZenohRouter, ZenohTransport,
    NEIGHBOUR_SAMPLES,
};
use gcs::law::ReferenceKind;
use nalgebra::Vector3;

/// A loopback port nobody listens on now.
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn state(vehicle: u16, seq: u64) -> LawState {
    LawState {
        fleet: "zt".into(),
        vehicle,
        seq,
        exchange: 0,
        law_time_s: seq as f64 * 0.02,
        sent_unix_ns: 0,
        active: true,
        xi_m: Vector3::new(vehicle as f64, seq as f64, -10.0),
        torque: None,
        position_m: None,
        echo: None,
        plan_seq: None,
        internals: None,
    }
}

/// Publishes from `from` (seq counting up) until `to`'s table holds a state of `from_index`,
/// polling `to`: routes and subscriptions take a moment to be declared after a session opens.
fn exchange_until_heard(
    from: &mut ZenohTransport,
    from_index: u16,
    to: &mut ZenohTransport,
    table: &mut Neighbours,
    slot: usize,
    seq: &mut u64,
) -> Duration {
    let start = Instant::now();
    loop {
        *seq += 1;
        from.publish(&state(from_index, *seq)).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        to.poll(&mut |b| {
            table.receive_bytes(b);
        });
        if table.fresh(slot, *seq as f64 * 0.02).is_some() {
            return start.elapsed();
        }
        assert!(
            start.elapsed() < Duration::from_secs(15),
            "no state of vehicle {from_index} heard in 15 s"
        );
    }
}

#[test]
fn states_travel_between_peer_sessions_over_loopback() {
    let port = free_port();
    let listen = ZenohEndpoints {
        listen: vec![format!("tcp/127.0.0.1:{port}")],
        ..ZenohEndpoints::default()
    };
    let connect = ZenohEndpoints {
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        ..ZenohEndpoints::default()
    };
    let names = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let mut a = ZenohTransport::open("zt", "uav1", &names(&["uav2"]), &listen).unwrap();
    let mut b = ZenohTransport::open("zt", "uav2", &names(&["uav1"]), &connect).unwrap();
    // Vehicle 0 (a) and 1 (b) are neighbours.
    let mut at_a = Neighbours::new("zt", 0, vec![1], 1.0).unwrap();
    let mut at_b = Neighbours::new("zt", 1, vec![0], 1.0).unwrap();
    let (mut seq_a, mut seq_b) = (0, 0);
    exchange_until_heard(&mut b, 1, &mut a, &mut at_a, 0, &mut seq_b);
    exchange_until_heard(&mut a, 0, &mut b, &mut at_b, 0, &mut seq_a);

    // Once connected, a burst of a subscriber's ring arrives whole, in order, bit for bit
    // (after what a has so far); more than that between two polls, and the oldest go.
    std::thread::sleep(Duration::from_millis(100));
    a.poll(&mut |_| {});
    let burst = NEIGHBOUR_SAMPLES as u64;
    for _ in 0..burst {
        seq_b += 1;
        b.publish(&state(1, seq_b)).unwrap();
    }
    let mut got = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(5);
    while (got.len() as u64) < burst && Instant::now() < deadline {
        a.poll(&mut |bytes| got.push(LawState::decode(bytes).unwrap()));
        std::thread::sleep(Duration::from_millis(5));
    }
    let want: Vec<_> = (seq_b - burst + 1..=seq_b).map(|s| state(1, s)).collect();
    assert_eq!(got, want);

    // Paced at about 100 Hz for a second: every message arrives, and its one-way latency (the
    // two sessions share this process's clock) is printed, not bounded: the machine is shared.
    std::thread::sleep(Duration::from_millis(100));
    a.poll(&mut |_| {});
    let now_ns = || {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos() as u64
    };
    let mut latency_us = Vec::new();
    for _ in 0..100 {
        seq_b += 1;
        b.publish(&LawState {
            sent_unix_ns: now_ns(),
            ..state(1, seq_b)
        })
        .unwrap();
        // Polled every 50 µs until it is in, so that the figure is the transport's.
        let deadline = Instant::now() + Duration::from_secs(2);
        let before = latency_us.len();
        while latency_us.len() == before && Instant::now() < deadline {
            a.poll(&mut |bytes| {
                let m = LawState::decode(bytes).unwrap();
                latency_us.push((now_ns() - m.sent_unix_ns) as f64 / 1e3);
            });
            std::thread::sleep(Duration::from_micros(50));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(latency_us.len(), 100);
    latency_us.sort_by(f64::total_cmp);
    eprintln!(
        "one-way latency over loopback at 100 Hz: p50 {:.0} µs, p99 {:.0} µs",
        latency_us[49], latency_us[98]
    );

    // The subscriptions are on the neighbours' keys: a hears neither itself nor uav3, which is
    // connected to it and heard by a station connected to both.
    let port_c = free_port();
    let mut c = ZenohTransport::open(
        "zt",
        "uav3",
        &names(&["uav2"]),
        &ZenohEndpoints {
            listen: vec![format!("tcp/127.0.0.1:{port_c}")],
            connect: vec![format!("tcp/127.0.0.1:{port}")],
            ..ZenohEndpoints::default()
        },
    )
    .unwrap();
    let mut station = ZenohTransport::open_station(
        "zt",
        &ZenohEndpoints {
            connect: vec![
                format!("tcp/127.0.0.1:{port}"),
                format!("tcp/127.0.0.1:{port_c}"),
            ],
            ..ZenohEndpoints::default()
        },
    )
    .unwrap();
    let mut at_station = Neighbours::new("zt", 1000, vec![2], 1.0).unwrap();
    let mut seq_c = 0;
    exchange_until_heard(&mut c, 2, &mut station, &mut at_station, 0, &mut seq_c);
    for _ in 0..10 {
        seq_a += 1;
        a.publish(&state(0, seq_a)).unwrap();
        seq_c += 1;
        c.publish(&state(2, seq_c)).unwrap();
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(100));
    let mut heard_at_a = Vec::new();
    a.poll(&mut |bytes| heard_at_a.push(LawState::decode(bytes).unwrap().vehicle));
    assert!(
        heard_at_a.iter().all(|&v| v == 1),
        "a heard vehicles {heard_at_a:?}, its neighbour 1 only expected"
    );
    let mut heard_at_station = 0;
    station.poll(&mut |bytes| {
        heard_at_station += usize::from(LawState::decode(bytes).unwrap().vehicle == 2)
    });
    assert_eq!(heard_at_station, 10, "the station hears every vehicle");
    c.close().unwrap();
    station.close().unwrap();

    // b goes away and comes back on a new session: a hears it again.
    b.close().unwrap();
    let mut b = ZenohTransport::open("zt", "uav2", &names(&["uav1"]), &connect).unwrap();
    let mut again = Neighbours::new("zt", 0, vec![1], 1.0).unwrap();
    exchange_until_heard(&mut b, 1, &mut a, &mut again, 0, &mut seq_b);
    b.close().unwrap();
    a.close().unwrap();
}

/// The id the station's session probes with.
const STATION_ID: u16 = 1000;
/// The fleet id of connection probes: never delivered to the agent or the station.
const PROBE_FLEET: &str = "probe";
/// How long a settle or a connection waits before giving up.
const BUDGET: Duration = Duration::from_secs(10);

/// xorshift64, as the in-memory bus draws its losses.
fn next_unit(rng: &mut u64) -> f64 {
    *rng ^= *rng << 13;
    *rng ^= *rng >> 7;
    *rng ^= *rng << 17;
    (*rng >> 11) as f64 / (1u64 << 53) as f64
}

struct Inner {
    zenoh: ZenohTransport,
    inbound: Inbound,
    rng: u64,
    /// (deliver at, bytes): the inbound delay in law time, as the in-memory bus has it.
    queue: VecDeque<(f64, Vec<u8>)>,
    /// Newest `sent_unix_ns` of each vehicle's state that came in from the network.
    heard_ns: HashMap<u16, u64>,
    /// Probes heard, by id.
    probes: HashSet<u16>,
    /// The newest plan's sequence number that came in from the network.
    plan_seq: Option<u64>,
    passed: u64,
    lost: u64,
}

/// A Zenoh session whose inbound messages are thinned and delayed on arrival (in law time), and
/// which can tell the driver what came in from the network before the degradation.
struct Degraded {
    inner: Arc<Mutex<Inner>>,
    id: u16,
    clock: Arc<Mutex<f64>>,
}

impl Degraded {
    /// Takes in what the session received: probes and counts noted, the rest thinned and queued.
    fn pump(&self) {
        let now_s = *self.clock.lock().unwrap();
        let mut g = self.inner.lock().unwrap();
        let Inner {
            zenoh,
            inbound,
            rng,
            queue,
            heard_ns,
            probes,
            plan_seq,
            passed,
            lost,
        } = &mut *g;
        zenoh.poll(&mut |b| {
            if let Ok(m) = LawState::decode(b) {
                if m.fleet == PROBE_FLEET {
                    probes.insert(m.vehicle);
                    return;
                }
                let e = heard_ns.entry(m.vehicle).or_insert(0);
                *e = (*e).max(m.sent_unix_ns);
            } else if b.get(..2) == Some(&PLAN_MAGIC[..]) {
                if let Ok(p) = PlanMsg::decode(b) {
                    if p.fleet == PROBE_FLEET {
                        probes.insert(STATION_ID);
                        return;
                    }
                    *plan_seq = (*plan_seq).max(Some(p.seq));
                }
            }
            if inbound.loss > 0.0 && next_unit(rng) < inbound.loss {
                *lost += 1;
                return;
            }
            *passed += 1;
            queue.push_back((now_s + inbound.delay_s, b.to_vec()));
        });
    }

    fn probe(&self) {
        let mut g = self.inner.lock().unwrap();
        if self.id == STATION_ID {
            let msg = PlanMsg {
                fleet: PROBE_FLEET.into(),
                seq: 0,
                switch_at_s: 0.0,
                transition_s: 0.0,
                sent_unix_ns: 0,
                mode: FleetMode::Fly,
                reference: ReferenceKind::Hold,
                offsets_m: vec![Vector3::zeros()],
                gains: None,
            };
            g.zenoh.publish_plan(&msg).unwrap();
        } else {
            g.zenoh
                .publish(&LawState {
                    fleet: PROBE_FLEET.into(),
                    ..state(self.id, 0)
                })
                .unwrap();
        }
    }
}

impl StateTransport for Degraded {
    fn publish(&mut self, msg: &LawState) -> Result<(), gcs::agent::transport::TransportError> {
        self.inner.lock().unwrap().zenoh.publish(msg)
    }

    fn poll(&mut self, sink: &mut dyn FnMut(&[u8])) {
        self.pump();
        let now_s = *self.clock.lock().unwrap();
        let mut g = self.inner.lock().unwrap();
        // A tolerance of a nanosecond, as the in-memory bus: a delay of whole ticks arrives on
        // its tick.
        while g.queue.front().is_some_and(|(at, _)| *at <= now_s + 1e-9) {
            let (_, bytes) = g.queue.pop_front().unwrap();
            sink(&bytes);
        }
    }

    fn publish_plan(&mut self, msg: &PlanMsg) -> Result<(), gcs::agent::transport::TransportError> {
        self.inner.lock().unwrap().zenoh.publish_plan(msg)
    }

    fn publish_ask(
        &mut self,
        ask: &gcs::agent::plan::PlanAsk,
    ) -> Result<(), gcs::agent::transport::TransportError> {
        self.inner.lock().unwrap().zenoh.publish_ask(ask)
    }
}

/// The graph neighbours of vehicle `j` of the flights (Table I's graph).
fn graph_neighbours(j: usize) -> Vec<usize> {
    agent_run::formation_law()
        .graph()
        .neighbours(j)
        .iter()
        .map(|&(k, _)| k)
        .collect()
}

/// Zenoh sessions in this process: each listens on its own loopback port and connects to every
/// live one opened before it (a full mesh, nothing left to scouting).
#[derive(Default)]
struct ZenohNet {
    clock: Arc<Mutex<f64>>,
    live: Vec<(String, Weak<Mutex<Inner>>)>,
    /// Rounds whose budget ran out before every message was in.
    timeouts: u64,
}

impl Net for ZenohNet {
    type T = Degraded;

    fn endpoint(&mut self, vehicle: Option<usize>, inbound: Inbound) -> Degraded {
        self.live.retain(|(_, w)| w.strong_count() > 0);
        let listen = format!("tcp/127.0.0.1:{}", free_port());
        let endpoints = ZenohEndpoints {
            listen: vec![listen.clone()],
            connect: self.live.iter().map(|(e, _)| e.clone()).collect(),
            ..ZenohEndpoints::default()
        };
        let (zenoh, id) = match vehicle {
            Some(j) => (
                ZenohTransport::open(
                    "paper",
                    &format!("uav{}", j + 1),
                    &graph_neighbours(j)
                        .iter()
                        .map(|k| format!("uav{}", k + 1))
                        .collect::<Vec<_>>(),
                    &endpoints,
                )
                .unwrap(),
                j as u16,
            ),
            None => (
                ZenohTransport::open_station("paper", &endpoints).unwrap(),
                STATION_ID,
            ),
        };
        let inner = Arc::new(Mutex::new(Inner {
            zenoh,
            inbound,
            rng: inbound.seed.max(1),
            queue: VecDeque::new(),
            heard_ns: HashMap::new(),
            probes: HashSet::new(),
            plan_seq: None,
            passed: 0,
            lost: 0,
        }));
        self.live.push((listen, Arc::downgrade(&inner)));
        Degraded {
            inner,
            id,
            clock: self.clock.clone(),
        }
    }

    fn set_time(&mut self, t_s: f64) {
        *self.clock.lock().unwrap() = t_s;
    }

    fn settle(&mut self, waiting: &[(&Degraded, Vec<usize>)], since_unix_ns: u64) {
        let start = Instant::now();
        for (t, from) in waiting {
            loop {
                t.pump();
                let g = t.inner.lock().unwrap();
                let all = from.iter().all(|&k| {
                    g.heard_ns
                        .get(&(k as u16))
                        .is_some_and(|&ns| ns >= since_unix_ns)
                });
                drop(g);
                if all {
                    break;
                }
                if start.elapsed() > BUDGET {
                    self.timeouts += 1;
                    break;
                }
                std::thread::sleep(Duration::from_micros(20));
            }
        }
    }

    fn settle_plan(&mut self, waiting: &[&Degraded], seq: u64) {
        let start = Instant::now();
        for t in waiting {
            loop {
                t.pump();
                if t.inner.lock().unwrap().plan_seq >= Some(seq) {
                    break;
                }
                if start.elapsed() > BUDGET {
                    self.timeouts += 1;
                    break;
                }
                std::thread::sleep(Duration::from_micros(20));
            }
        }
    }

    fn ready(&mut self, transports: &[&Degraded]) {
        let start = Instant::now();
        let ids: Vec<u16> = transports.iter().map(|t| t.id).collect();
        loop {
            for t in transports {
                t.probe();
            }
            std::thread::sleep(Duration::from_millis(10));
            let mut all = true;
            for t in transports {
                t.pump();
                let g = t.inner.lock().unwrap();
                // An agent hears its neighbours and the station; the station hears everyone.
                let hears = |id: u16| {
                    t.id == STATION_ID
                        || id == STATION_ID
                        || graph_neighbours(t.id as usize).contains(&(id as usize))
                };
                all &= ids
                    .iter()
                    .all(|&id| id == t.id || !hears(id) || g.probes.contains(&id));
            }
            if all {
                // Probes leave nothing behind: only states and plans are queued.
                return;
            }
            assert!(
                start.elapsed() < BUDGET,
                "sessions {ids:?} not connected in {BUDGET:?}"
            );
        }
    }

    fn counts(&self, t: &Degraded) -> (u64, u64) {
        let g = t.inner.lock().unwrap();
        (g.passed, g.lost)
    }
}

/// Without degradation, the flight over Zenoh is the in-memory bus's to the bit: lockstep, every
/// message of a round is in before anyone steps, and the agents' tables order what they get by
/// law time, not by arrival.
#[test]
fn the_flight_over_zenoh_is_the_in_memory_flight_to_the_bit() {
    let run = Run {
        inbound: [Inbound::PERFECT; 4],
        seconds: SECONDS,
        changes: vec![],
        kill_agent: None,
        kill_station: None,
    };
    let start = Instant::now();
    let mut zn = ZenohNet::default();
    let over_zenoh = fly_run(&mut zn, &run);
    let wall = start.elapsed();
    let in_memory = fly_run(&mut MemoryNet::default(), &run);
    assert_eq!(zn.timeouts, 0);
    assert_eq!(over_zenoh.track, in_memory.track);
    let settled = settled_error_m(&over_zenoh.track);
    eprintln!(
        "over Zenoh: {} ticks in {wall:.1?} ({:.2} ms per lockstep tick), formation error over \
         40-60 s {settled:.2e} m",
        over_zenoh.track.len(),
        wall.as_secs_f64() * 1e3 / over_zenoh.track.len() as f64
    );
    assert!(settled < 1e-3, "{settled} m");
}

/// The test over Zenoh: one exchange per tick, agent 0's inbound 20 ms late and 10 %
/// lost: truth < 5 cm over 40-60 s.
#[test]
fn over_zenoh_one_agent_hearing_late_and_lossy_still_converges() {
    let run = Run {
        inbound: late_and_lossy(),
        seconds: SECONDS,
        changes: vec![],
        kill_agent: None,
        kill_station: None,
    };
    let mut zn = ZenohNet::default();
    let f = fly_run(&mut zn, &run);
    let worst = settled_error_m(&f.track);
    let (passed, lost) = zn.counts(f.agents[0].transport());
    let fraction = lost as f64 / (passed + lost) as f64;
    eprintln!("over Zenoh, late and lossy: {worst:.4} m over 40-60 s, lost {fraction:.3}");
    assert_eq!(zn.timeouts, 0);
    assert!(worst < 0.05, "{worst} m");
    assert!((0.07..0.13).contains(&fraction), "lost {fraction}");
}

#[test]
fn over_zenoh_a_plan_change_reaches_every_agent_and_switches_at_the_same_law_time() {
    let mut zn = ZenohNet::default();
    agent_run::a_plan_change_reaches_every_agent_and_switches_at_the_same_law_time(&mut zn);
    assert_eq!(zn.timeouts, 0);
}

#[test]
fn over_zenoh_a_plan_arriving_after_its_switch_applies_as_of_its_switch_time() {
    let mut zn = ZenohNet::default();
    agent_run::a_plan_arriving_after_its_switch_applies_as_of_its_switch_time(&mut zn);
    assert_eq!(zn.timeouts, 0);
}

#[test]
fn over_zenoh_an_agent_killed_and_restarted_rejoins_and_the_formation_reforms() {
    let mut zn = ZenohNet::default();
    agent_run::an_agent_killed_and_restarted_rejoins_and_the_formation_reforms(&mut zn);
    assert_eq!(zn.timeouts, 0);
}

#[test]
fn over_zenoh_the_fleets_plan_comes_back_from_the_agents_to_a_restarted_agent_and_station() {
    let mut zn = ZenohNet::default();
    agent_run::the_fleets_plan_comes_back_from_the_agents_to_a_restarted_agent_and_station(&mut zn);
    assert_eq!(zn.timeouts, 0);
}

#[test]
fn over_zenoh_the_station_killed_mid_flight_changes_nothing_and_a_new_one_shows_every_vehicle() {
    let mut zn = ZenohNet::default();
    agent_run::the_station_killed_mid_flight_changes_nothing_and_a_new_one_shows_every_vehicle(
        &mut zn,
    );
    assert_eq!(zn.timeouts, 0);
}

/// The router deployment: a router (`gcs router`'s) and every session a client of it: each
/// agent's state reaches its neighbours and the station, the station's plan every agent, and a
/// non-neighbour's state nobody but the station.
#[test]
fn through_a_router_client_sessions_hear_their_neighbours_and_the_plan() {
    let port = free_port();
    let router = ZenohRouter::open(&[format!("tcp/127.0.0.1:{port}")], &[]).unwrap();
    let client = ZenohEndpoints {
        mode: ZenohMode::Client,
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        ..ZenohEndpoints::default()
    };
    let name = |k: usize| format!("uav{}", k + 1);
    // A path 0 - 1 - 2: 0 and 2 are not neighbours.
    let hears = [vec![1], vec![0, 2], vec![1]];
    let mut agents: Vec<ZenohTransport> = (0..3)
        .map(|j| {
            let ns: Vec<String> = hears[j].iter().map(|&k| name(k)).collect();
            ZenohTransport::open("zr", &name(j), &ns, &client).unwrap()
        })
        .collect();
    let mut station = ZenohTransport::open_station("zr", &client).unwrap();
    let plan = PlanMsg {
        fleet: "zr".into(),
        seq: 1,
        switch_at_s: 0.0,
        transition_s: 0.0,
        sent_unix_ns: 0,
        mode: FleetMode::Fly,
        reference: ReferenceKind::Hold,
        offsets_m: vec![Vector3::zeros(); 3],
        gains: None,
    };
    // Publish a round, poll, until every session has heard what it subscribes to (routes are
    // declared through the router a moment after each session opens).
    let start = Instant::now();
    let mut heard: Vec<HashSet<u16>> = vec![HashSet::new(); 3];
    let mut plans = [0u32; 3];
    let mut at_station: HashSet<u16> = HashSet::new();
    let mut seq = 0;
    loop {
        seq += 1;
        for (j, a) in agents.iter_mut().enumerate() {
            a.publish(&LawState {
                fleet: "zr".into(),
                ..state(j as u16, seq)
            })
            .unwrap();
        }
        station.publish_plan(&plan).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        for (j, a) in agents.iter_mut().enumerate() {
            a.poll(&mut |b| match LawState::decode(b) {
                Ok(m) => {
                    heard[j].insert(m.vehicle);
                }
                Err(_) => {
                    assert_eq!(PlanMsg::decode(b).unwrap(), plan);
                    plans[j] += 1;
                }
            });
        }
        station.poll(&mut |b| {
            at_station.insert(LawState::decode(b).unwrap().vehicle);
        });
        let neighbours_heard =
            (0..3).all(|j| hears[j].iter().all(|&k| heard[j].contains(&(k as u16))));
        if neighbours_heard && plans.iter().all(|&p| p > 0) && at_station.len() == 3 {
            break;
        }
        assert!(
            start.elapsed() < BUDGET,
            "through the router in {BUDGET:?}: agents heard {heard:?}, plans {plans:?}, \
             the station {at_station:?}"
        );
    }
    for j in 0..3 {
        let want: HashSet<u16> = hears[j].iter().map(|&k| k as u16).collect();
        assert_eq!(heard[j], want, "agent {j} hears its neighbours only");
    }
    for a in agents {
        a.close().unwrap();
    }
    station.close().unwrap();
    router.close().unwrap();
}

/// `--zenoh-mode`: peer by default, client only with a router to connect to and nothing to
/// listen on, anything else refused by clap with the accepted values.
#[test]
fn zenoh_mode_is_peer_by_default_and_client_needs_a_router_and_no_listener() {
    use clap::Parser;
    use gcs::cli::{Cli, Command};
    let parse = |extra: &[&str]| {
        let mut args = vec![
            "gcs",
            "agent",
            "--config",
            "x.toml",
            "--vehicle",
            "uav1",
            "--epoch-unix-s",
            "1.8e9",
        ];
        args.extend(extra);
        match Cli::try_parse_from(args)
            .map_err(|e| e.to_string())?
            .command
        {
            Command::Agent(a) => a
                .validate()
                .map(|()| a.zenoh_mode.unwrap_or_default())
                .map_err(|e| e.to_string()),
            _ => unreachable!("parsed as agent"),
        }
    };
    let router = "tcp/127.0.0.1:7447";
    assert_eq!(parse(&["--listen", router]), Ok(ZenohMode::Peer));
    assert_eq!(
        parse(&["--zenoh-mode", "client", "--connect", router]),
        Ok(ZenohMode::Client)
    );
    for bad in [
        &["--zenoh-mode", "client"][..],
        &[
            "--zenoh-mode",
            "client",
            "--connect",
            router,
            "--listen",
            router,
        ],
    ] {
        let e = parse(bad).unwrap_err();
        assert!(e.contains("--zenoh-mode client"), "{bad:?}: {e}");
    }
    let e = parse(&["--zenoh-mode", "router", "--connect", router]).unwrap_err();
    assert!(e.contains("peer") && e.contains("client"), "{e}");
}
