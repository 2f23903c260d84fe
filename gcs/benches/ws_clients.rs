//! Benchmark (not a test) of what WebSocket clients cost the service: `gcs demo` started as its
//! own process (so that its figures are its own), then, of that process, from /proc:
//!
//! 1. CPU (utime + stime, all threads) over SECONDS and resident memory with no client;
//! 2. the same with N clients on `/api/ws` that read everything and send nothing ("idle"), and
//!    the snapshots each got per second (the service must still serve them all at
//!    `service.ws_rate_hz`);
//! 3. with `--flood M`: resident memory (now and peak) after M more clients each sent one
//!    15 MiB frame (the most tungstenite accepts by default).
//!
//! ```text
//! cargo build --release --bins
//! cargo bench -p gcs --bench ws_clients -- [--gcs PATH] [--clients N] [--seconds S] [--flood M]
//! ```
//!
//! `--gcs` defaults to `$CARGO_TARGET_DIR/release/gcs` (else `target/release/gcs`); a binary
//! that has `--api-ws-max-clients` is given room for every client and a rate limit that lets
//! them all connect at once, so older binaries (before the limits) can be measured the same way.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, UdpSocket};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::StreamExt;

struct Args {
    gcs: PathBuf,
    clients: usize,
    seconds: f64,
    flood: usize,
}

fn args() -> Args {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target"));
    let mut a = Args {
        gcs: target.join("release/gcs"),
        clients: 1500,
        seconds: 10.0,
        flood: 0,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{k} needs a value"));
        match k.as_str() {
            "--gcs" => a.gcs = PathBuf::from(value()),
            "--clients" => a.clients = value().parse().expect("--clients N"),
            "--seconds" => a.seconds = value().parse().expect("--seconds S"),
            "--flood" => a.flood = value().parse().expect("--flood M"),
            // What `cargo bench` passes to every bench binary.
            "--bench" => {}
            other => panic!("unknown argument {other}"),
        }
    }
    a
}

fn udp_free(port: u32) -> bool {
    u16::try_from(port).is_ok_and(|p| UdpSocket::bind(("127.0.0.1", p)).is_ok())
}

/// `--port-offset K` with every MAVLink port of the demo free (PX4's scheme moved by K).
fn port_offset() -> u32 {
    let seed = std::process::id() ^ (Instant::now().elapsed().subsec_nanos());
    for i in 0..200u32 {
        let k = (seed.wrapping_mul(2654435761).wrapping_add(i * 7919)) % 40000;
        let ports = (0..4)
            .flat_map(|j| [14540 + k + j, 14580 + k + j, 18570 + k + j])
            .chain([14550 + k]);
        if ports.into_iter().all(udp_free) {
            return k;
        }
    }
    panic!("no free port offset for gcs demo");
}

fn clk_tck() -> f64 {
    // SAFETY: sysconf has no preconditions.
    (unsafe { libc::sysconf(libc::_SC_CLK_TCK) }) as f64
}

/// utime + stime of the process, s.
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("/proc/PID/stat");
    // After the command name, which may hold spaces, in parentheses.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split(' ').collect();
    let ticks: f64 = f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap();
    ticks / clk_tck()
}

/// A `/proc/PID/status` figure in MB (`VmRSS`, `VmHWM`).
fn mem_mb(pid: u32, key: &str) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status
        .lines()
        .find(|l| l.starts_with(key))
        .unwrap_or_else(|| panic!("{key} missing"));
    let kb: f64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    kb / 1024.0
}

fn http_get(addr: SocketAddr, path: &str) -> Option<String> {
    let mut s = std::net::TcpStream::connect_timeout(&addr, Duration::from_secs(1)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut out = String::new();
    s.read_to_string(&mut out).ok()?;
    Some(out)
}

struct Server {
    child: Child,
    addr: SocketAddr,
}

impl Server {
    fn start(a: &Args) -> Server {
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let addr: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
        let help = Command::new(&a.gcs)
            .args(["demo", "--help"])
            .output()
            .unwrap_or_else(|e| panic!("{}: {e}", a.gcs.display()));
        let help = String::from_utf8_lossy(&help.stdout);
        let mut cmd = Command::new(&a.gcs);
        cmd.args(["demo", "--port-offset", &port_offset().to_string()])
            .args(["--api", &addr.to_string()]);
        if help.contains("--api-ws-max-clients") {
            let room = (a.clients + a.flood + 10).to_string();
            cmd.args(["--api-ws-max-clients", &room]).args([
                "--api-rate-limit",
                "100000",
                "--api-rate-burst",
                "100000",
            ]);
        }
        let child = cmd
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("gcs demo starts");
        let until = Instant::now() + Duration::from_secs(30);
        while !http_get(addr, "/api/health").is_some_and(|r| r.contains("\"status\":\"ok\"")) {
            assert!(
                Instant::now() < until,
                "gcs demo did not answer within 30 s"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        Server { child, addr }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        // Ctrl-C twice (land, then exit at once), then kill.
        for _ in 0..2 {
            // SAFETY: signalling our own child.
            unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGINT) };
            std::thread::sleep(Duration::from_millis(500));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// CPU share of one core and the resident memory after `seconds`.
async fn window(pid: u32, seconds: f64) -> (f64, f64) {
    let c0 = cpu_s(pid);
    let t0 = Instant::now();
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    let c1 = cpu_s(pid);
    (
        100.0 * (c1 - c0) / t0.elapsed().as_secs_f64(),
        mem_mb(pid, "VmRSS"),
    )
}

/// A client that sends one frame header claiming 15 MiB and then the payload, unmasked by a
/// zero key (valid, and no copy to make).
fn flood_one(addr: SocketAddr, payload: &[u8]) -> std::io::Result<()> {
    let mut s = std::net::TcpStream::connect(addr)?;
    write!(
        s,
        "GET /api/ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )?;
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        s.read_exact(&mut b)?;
        head.push(b[0]);
    }
    let mut frame = vec![0x82u8, 0x80 | 127];
    frame.extend_from_slice(&(payload.len() as u64).to_be_bytes());
    frame.extend_from_slice(&[0, 0, 0, 0]);
    s.write_all(&frame)?;
    s.set_write_timeout(Some(Duration::from_secs(10)))?;
    s.write_all(payload)
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let a = args();
    let server = Server::start(&a);
    let pid = server.child.id();
    println!(
        "gcs: {} (pid {pid}), API on {}",
        a.gcs.display(),
        server.addr
    );
    tokio::time::sleep(Duration::from_secs(5)).await;
    let (cpu0, rss0) = window(pid, a.seconds).await;
    println!("no client:      CPU {cpu0:6.1} % of a core, RSS {rss0:7.1} MB");

    let url = format!("ws://{}/api/ws", server.addr);
    let messages = Arc::new(AtomicU64::new(0));
    let mut refused = 0usize;
    let mut tasks = Vec::new();
    let t_connect = Instant::now();
    for batch in (0..a.clients).collect::<Vec<_>>().chunks(100) {
        let opened =
            futures::future::join_all(batch.iter().map(|_| tokio_tungstenite::connect_async(&url)))
                .await;
        for r in opened {
            match r {
                Ok((mut ws, _)) => {
                    let m = messages.clone();
                    tasks.push(tokio::spawn(async move {
                        while let Some(Ok(_)) = ws.next().await {
                            m.fetch_add(1, Ordering::Relaxed);
                        }
                    }));
                }
                Err(_) => refused += 1,
            }
        }
    }
    let served = tasks.len();
    println!(
        "{served} clients connected in {:.1} s ({refused} refused)",
        t_connect.elapsed().as_secs_f64()
    );
    tokio::time::sleep(Duration::from_secs(3)).await;
    let m0 = messages.load(Ordering::Relaxed);
    let me0 = cpu_s(std::process::id());
    let (cpu1, rss1) = window(pid, a.seconds).await;
    let me = 100.0 * (cpu_s(std::process::id()) - me0) / a.seconds;
    let per_client_hz =
        (messages.load(Ordering::Relaxed) - m0) as f64 / a.seconds / served.max(1) as f64;
    let still_open = tasks.iter().filter(|t| !t.is_finished()).count();
    println!(
        "{served} clients: CPU {cpu1:6.1} % of a core, RSS {rss1:7.1} MB ({:+.1} MB, {:.1} KB \
         a client); {per_client_hz:.1} messages/s per client; {still_open} still open; the \
         clients' own CPU {me:.0} % of a core",
        rss1 - rss0,
        (rss1 - rss0) * 1024.0 / served.max(1) as f64
    );

    if a.flood > 0 {
        let payload: Arc<Vec<u8>> = Arc::new(vec![b'x'; 15 << 20]);
        let addr = server.addr;
        let t0 = Instant::now();
        let outcomes: Vec<_> = (0..a.flood)
            .map(|_| {
                let p = payload.clone();
                std::thread::spawn(move || flood_one(addr, &p).is_ok())
            })
            .collect::<Vec<_>>()
            .into_iter()
            .map(|h| h.join().unwrap())
            .collect();
        let sent_whole = outcomes.iter().filter(|&&ok| ok).count();
        tokio::time::sleep(Duration::from_secs(2)).await;
        println!(
            "{} clients sent a 15 MiB frame each ({sent_whole} got all of it written, {:.1} s): \
             RSS {:.1} MB, peak {:.1} MB",
            a.flood,
            t0.elapsed().as_secs_f64(),
            mem_mb(pid, "VmRSS"),
            mem_mb(pid, "VmHWM")
        );
    }
    drop(server);
    for t in tasks {
        t.abort();
    }
}
