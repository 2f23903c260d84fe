//! `--record DIR`: a MAVLink telemetry log (`flight.tlog`, every frame sent and received, each
//! preceded by its 64-bit big-endian microsecond Unix timestamp, the format pymavlink's `mavutil`
//! reads) and a CSV of the law's internals per tick per vehicle (`law.csv`).
//!
//! Writing happens on a thread of its own fed by a bounded channel, so a slow disk never delays
//! the control tick; what does not fit is dropped and counted rather than blocking.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;
use std::time::{SystemTime, UNIX_EPOCH};

enum Item {
    Frame { t_us: u64, bytes: Vec<u8> },
    CsvRow(String),
    Flush,
}

/// Handle to the recorder thread.
#[derive(Debug)]
pub struct Recorder {
    tx: SyncSender<Item>,
    dropped: AtomicU64,
    dir: PathBuf,
}

/// Column names of `law.csv`.
pub const LAW_CSV_HEADER: &str = "t_law_s,vehicle,active,p_x_m,p_y_m,p_z_m,q_w,q_x,q_y,q_z,\
omega_x_radps,omega_y_radps,omega_z_radps,F_x_mps2,F_y_mps2,F_z_mps2,thrust_n,thrust_norm,clamped,\
rate_sp_x_radps,rate_sp_y_radps,rate_sp_z_radps,omega_d_x_radps,omega_d_y_radps,omega_d_z_radps,\
beta_x,beta_y,beta_z,Omega_x_radps,Omega_y_radps,Omega_z_radps,theta_x,theta_y,theta_z,\
theta_dot_x,theta_dot_y,theta_dot_z,psi_x,psi_y,psi_z,xi_hat_x,xi_hat_y,xi_hat_z,u_x,u_y,u_z,\
vd_x_mps,vd_y_mps,vd_z_mps,delta_x_m,delta_y_m,delta_z_m,d_comp_x_mps2,d_comp_y_mps2,d_comp_z_mps2,\
telemetry_age_s,dt_s";

impl Recorder {
    /// Creates `dir` and starts the writer.
    pub fn start(dir: &Path) -> std::io::Result<(Recorder, JoinHandle<std::io::Result<()>>)> {
        std::fs::create_dir_all(dir)?;
        let tlog = BufWriter::new(File::create(dir.join("flight.tlog"))?);
        let mut csv = BufWriter::new(File::create(dir.join("law.csv"))?);
        writeln!(csv, "{LAW_CSV_HEADER}")?;
        let (tx, rx) = sync_channel(1 << 16);
        let handle = std::thread::Builder::new()
            .name("gcs-recorder".into())
            .spawn(move || write_loop(rx, tlog, csv))?;
        Ok((
            Recorder {
                tx,
                dropped: AtomicU64::new(0),
                dir: dir.to_path_buf(),
            },
            handle,
        ))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn put(&self, item: Item) {
        if let Err(TrySendError::Full(_)) = self.tx.try_send(item) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Records one frame's bytes, stamped now.
    pub fn frame(&self, bytes: &[u8]) {
        let t_us = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_micros() as u64);
        self.put(Item::Frame {
            t_us,
            bytes: bytes.to_vec(),
        });
    }

    /// Appends a `law.csv` row (without newline).
    pub fn csv_row(&self, row: String) {
        self.put(Item::CsvRow(row));
    }

    pub fn flush(&self) {
        let _ = self.tx.send(Item::Flush);
    }

    /// Items that could not be queued because the writer was behind.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

fn write_loop(
    rx: Receiver<Item>,
    mut tlog: BufWriter<File>,
    mut csv: BufWriter<File>,
) -> std::io::Result<()> {
    // Frames are stamped by the tasks that send or receive them and may reach this thread a few
    // microseconds out of order; readers of a tlog expect time never to go back.
    let mut last_us = 0u64;
    for item in rx {
        match item {
            Item::Frame { t_us, bytes } => {
                last_us = last_us.max(t_us);
                tlog.write_all(&last_us.to_be_bytes())?;
                tlog.write_all(&bytes)?;
            }
            Item::CsvRow(row) => {
                csv.write_all(row.as_bytes())?;
                csv.write_all(b"\n")?;
            }
            Item::Flush => {
                tlog.flush()?;
                csv.flush()?;
            }
        }
    }
    tlog.flush()?;
    csv.flush()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tlog_has_big_endian_timestamps_before_each_frame() {
        let dir = std::env::temp_dir().join(format!("gcs-rec-{}", std::process::id()));
        let (rec, h) = Recorder::start(&dir).unwrap();
        rec.frame(&[0xFD, 1, 2, 3]);
        rec.frame(&[0xFD, 9]);
        rec.csv_row("1,uav1".into());
        drop(rec);
        h.join().unwrap().unwrap();
        let bytes = std::fs::read(dir.join("flight.tlog")).unwrap();
        assert_eq!(bytes.len(), 8 + 4 + 8 + 2);
        let t = u64::from_be_bytes(bytes[..8].try_into().unwrap());
        let now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap()
            .as_micros() as u64;
        assert!(
            now - t < 10_000_000,
            "timestamp {t} is not recent µs since the epoch"
        );
        assert_eq!(&bytes[8..12], &[0xFD, 1, 2, 3]);
        let csv = std::fs::read_to_string(dir.join("law.csv")).unwrap();
        assert_eq!(csv.lines().nth(1), Some("1,uav1"));
        assert!(csv.starts_with("t_law_s,vehicle"));
        std::fs::remove_dir_all(dir).ok();
    }
}
