//! The service's tasks under supervision: a task that panics is noticed as it ends and reported
//! (logged, counted, its vehicle marked failed) instead of silently ending that vehicle's flight
//! sequence; on shutdown every task is aborted and awaited.

use std::collections::HashMap;
use std::future::Future;

use tokio::task::{Id, JoinSet};
use tokio_util::sync::CancellationToken;

/// What a supervised task is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TaskInfo {
    /// "receive", "heartbeat", "flight", "control", "status", ...
    pub what: &'static str,
    /// The vehicle the task serves, if one.
    pub vehicle: Option<usize>,
}

/// A set of tasks and what each one is.
#[derive(Default)]
pub struct Supervisor {
    set: JoinSet<()>,
    tasks: HashMap<Id, TaskInfo>,
}

impl Supervisor {
    pub fn spawn(
        &mut self,
        what: &'static str,
        vehicle: Option<usize>,
        fut: impl Future<Output = ()> + Send + 'static,
    ) {
        let h = self.set.spawn(fut);
        self.tasks.insert(h.id(), TaskInfo { what, vehicle });
    }

    pub fn len(&self) -> usize {
        self.set.len()
    }

    pub fn is_empty(&self) -> bool {
        self.set.is_empty()
    }

    /// Watches the tasks until `cancel` fires, calling `on_failure` for every task that ends
    /// by panicking (with the panic's message) or returns although it should run forever; then
    /// aborts and awaits the rest.
    pub async fn run(
        mut self,
        cancel: CancellationToken,
        mut on_failure: impl FnMut(&TaskInfo, String) + Send,
    ) {
        loop {
            tokio::select! {
                biased;
                _ = cancel.cancelled() => break,
                next = self.set.join_next_with_id() => match next {
                    None => {
                        // Nothing left to watch: wait for the shutdown.
                        cancel.cancelled().await;
                        break;
                    }
                    Some(Ok((id, ()))) => {
                        if let Some(info) = self.tasks.remove(&id) {
                            on_failure(&info, "the task ended on its own".into());
                        }
                    }
                    Some(Err(e)) => {
                        let info = self.tasks.remove(&e.id());
                        if e.is_panic() {
                            let reason = panic_message(e.into_panic());
                            if let Some(info) = info {
                                on_failure(&info, format!("panicked: {reason}"));
                            }
                        }
                    }
                },
            }
        }
        self.set.abort_all();
        while self.set.join_next().await.is_some() {}
    }
}

fn panic_message(p: Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};
    use std::time::Duration;

    #[tokio::test]
    async fn a_panicking_task_is_reported_and_the_others_keep_running_until_shutdown() {
        let mut sup = Supervisor::default();
        let ticks = Arc::new(Mutex::new(0u32));
        let t = ticks.clone();
        sup.spawn("heartbeat", Some(0), async move {
            loop {
                *t.lock().unwrap() += 1;
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
        });
        sup.spawn("flight", Some(2), async {
            tokio::time::sleep(Duration::from_millis(20)).await;
            panic!("index out of bounds in the flight sequence");
        });
        let failures = Arc::new(Mutex::new(Vec::new()));
        let f = failures.clone();
        let cancel = CancellationToken::new();
        let c = cancel.clone();
        let watcher = tokio::spawn(sup.run(cancel, move |info, reason| {
            f.lock().unwrap().push((info.clone(), reason));
        }));
        tokio::time::sleep(Duration::from_millis(100)).await;
        {
            let got = failures.lock().unwrap();
            assert_eq!(got.len(), 1, "{got:?}");
            assert_eq!(
                got[0].0,
                TaskInfo {
                    what: "flight",
                    vehicle: Some(2)
                }
            );
            assert!(got[0].1.contains("index out of bounds"), "{}", got[0].1);
        }
        let before = *ticks.lock().unwrap();
        tokio::time::sleep(Duration::from_millis(30)).await;
        assert!(*ticks.lock().unwrap() > before, "the other task stopped");
        c.cancel();
        watcher.await.unwrap();
        let after = *ticks.lock().unwrap();
        tokio::time::sleep(Duration::from_millis(30)).await;
        assert_eq!(*ticks.lock().unwrap(), after, "aborted on shutdown");
    }
}
