//! `config_parse`: TOML text through `gcs::service::Config::parse`, what `gcs run --config`
//! reads. Invariants: no panic; a refusal names the key at fault (or the line of a TOML syntax
//! error) and a reason; an accepted configuration also passes the checks the service repeats
//! on a configuration built in code (`check_derived`) and starts a control loop
//! (`Controller::new`), i.e. nothing the parser accepts is refused later.

use std::sync::Arc;
use std::time::Instant;

use gcs::service::events::Events;
use gcs::service::fleet::Fleet;
use gcs::service::tick::Controller;
use gcs::service::Config;

pub fn config_parse(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match Config::parse(text) {
        Err(e) => {
            assert!(!e.key.trim().is_empty(), "a refusal without a key: {e:?}");
            assert!(
                !e.reason.trim().is_empty(),
                "a refusal without a reason: {e:?}"
            );
        }
        Ok(cfg) => {
            if let Err(e) = cfg.check_derived() {
                panic!("accepted by parse, refused by check_derived: {e}");
            }
            let n = cfg.vehicles.len();
            let fleet = Arc::new(Fleet::new(n));
            let events = Arc::new(Events::new(Instant::now()));
            if let Err(e) = Controller::new(cfg, Instant::now(), fleet, events) {
                panic!("accepted by parse, refused by the control loop: {e:#}");
            }
        }
    }
}
