//! `gcs router --listen tcp/IP:PORT`: a Zenoh router in this process, what `zenohd` does for
//! the decentralised mode's real deployment (docs/design.md §16.7), so that neither CI nor a
//! machine flying agents needs another binary. Agents and the station connect to it in client
//! mode (`gcs agent --zenoh-mode client --connect tcp/IP:PORT`); it forwards each publication to
//! the sessions subscribed to its key, and nothing else: no storage, no plugins, no admin space,
//! no scouting. The `zenohd` equivalent is
//! `zenohd -l tcp/IP:PORT --no-multicast-scouting --cfg 'scouting/gossip/enabled:false'
//! --rest-http-port none` (docs/design.md §16.7).

use clap::Args;

use super::Exit;
use crate::agent::transport::ZenohRouter;

/// Options of `gcs router`.
#[derive(Debug, Args)]
pub struct RouterArgs {
    /// An endpoint to listen on for agents, the station and other routers, `tcp/IP:PORT`
    /// (repeatable, at least one).
    #[arg(long, value_name = "ENDPOINT", required = true)]
    pub listen: Vec<String>,
    /// Another router to connect to, `tcp/IP:PORT` (repeatable): routers connected so route
    /// between their clients.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
}

impl RouterArgs {
    pub fn validate(&self) -> anyhow::Result<()> {
        for (option, list) in [("--listen", &self.listen), ("--connect", &self.connect)] {
            for e in list {
                if !crate::service::config::is_tcp_endpoint(e) {
                    anyhow::bail!("{option} {e:?}: expected tcp/IP:PORT (this build has TCP only)");
                }
            }
        }
        Ok(())
    }
}

/// Runs the router until SIGINT or SIGTERM.
pub fn main(args: RouterArgs) -> anyhow::Result<Exit> {
    super::init_tracing();
    args.validate()?;
    // Zenoh's runtimes refuse tokio's current-thread scheduler; one worker is enough to wait
    // for the signal.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let (listen, connect) = (args.listen.clone(), args.connect.clone());
        let router = tokio::task::spawn_blocking(move || ZenohRouter::open(&listen, &connect))
            .await?
            .map_err(|e| anyhow::anyhow!("Zenoh router: {e}"))?;
        tracing::info!(
            "zenoh router {}: listen {:?}, connect {:?}",
            router.id(),
            args.listen,
            args.connect
        );
        // A line on stdout for whoever started it (tests, scripts): it is ready.
        println!("router listening on {}", args.listen.join(" "));
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
        tokio::task::spawn_blocking(move || router.close())
            .await?
            .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
        Ok(Exit::Ok)
    })
}
