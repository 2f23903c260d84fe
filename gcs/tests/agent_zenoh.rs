//! The Zenoh neighbour-state transport between sessions of one process over loopback TCP: peer
//! mode, explicit endpoints, multicast scouting off. Each vehicle's state reaches the others
//! intact and in order, paced messages all arrive (their one-way latency is printed), a
//! session's own publications come back to it and the receiver's table drops them as its own,
//! and an agent's session closed and reopened is heard again.

use std::net::TcpListener;
use std::time::{Duration, Instant};

use gcs::agent::neighbours::Neighbours;
use gcs::agent::state::LawState;
use gcs::agent::transport::{StateTransport, ZenohEndpoints, ZenohTransport};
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
        connect: vec![],
    };
    let connect = ZenohEndpoints {
        listen: vec![],
        connect: vec![format!("tcp/127.0.0.1:{port}")],
    };
    let mut a = ZenohTransport::open("zt", "uav1", &listen).unwrap();
    let mut b = ZenohTransport::open("zt", "uav2", &connect).unwrap();
    // Vehicle 0 (a) and 1 (b) are neighbours.
    let mut at_a = Neighbours::new("zt", 0, vec![1], 1.0).unwrap();
    let mut at_b = Neighbours::new("zt", 1, vec![0], 1.0).unwrap();
    let (mut seq_a, mut seq_b) = (0, 0);
    exchange_until_heard(&mut b, 1, &mut a, &mut at_a, 0, &mut seq_b);
    exchange_until_heard(&mut a, 0, &mut b, &mut at_b, 0, &mut seq_a);

    // Once connected, a burst arrives whole, in order, bit for bit (after what a has so far:
    // its own echoes among them).
    std::thread::sleep(Duration::from_millis(100));
    a.poll(&mut |_| {});
    let mut got = Vec::new();
    for _ in 0..50 {
        seq_b += 1;
        b.publish(&state(1, seq_b)).unwrap();
    }
    let deadline = Instant::now() + Duration::from_secs(5);
    while got.len() < 50 && Instant::now() < deadline {
        a.poll(&mut |bytes| got.push(LawState::decode(bytes).unwrap()));
        std::thread::sleep(Duration::from_millis(5));
    }
    let want: Vec<_> = (seq_b - 49..=seq_b).map(|s| state(1, s)).collect();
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

    // The subscriber is on the fleet's keys, its own included: the table drops those.
    seq_a += 1;
    a.publish(&state(0, seq_a)).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    a.poll(&mut |bytes| {
        at_a.receive_bytes(bytes);
    });
    assert!(at_a.dropped().own >= 1, "{:?}", at_a.dropped());

    // b goes away and comes back on a new session: a hears it again.
    b.close().unwrap();
    let mut b = ZenohTransport::open("zt", "uav2", &connect).unwrap();
    let mut again = Neighbours::new("zt", 0, vec![1], 1.0).unwrap();
    exchange_until_heard(&mut b, 1, &mut a, &mut again, 0, &mut seq_b);
    b.close().unwrap();
    a.close().unwrap();
}
