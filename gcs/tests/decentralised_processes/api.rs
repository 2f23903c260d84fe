//! The station's HTTP API as the process tests call it (`gcs run` on a port the test picks).

use std::time::{Duration, Instant};

use std::collections::BTreeMap;

use serde_json::{json, Value};

use crate::processes::{Fleet, Proc, Step, N, NAMES};

pub struct Api {
    rt: tokio::runtime::Runtime,
    client: reqwest::Client,
    base: String,
}

impl Api {
    pub fn new(port: u16) -> Self {
        Self {
            rt: tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap(),
            client: reqwest::Client::new(),
            base: format!("http://127.0.0.1:{port}"),
        }
    }

    pub fn at(&mut self, port: u16) {
        self.base = format!("http://127.0.0.1:{port}");
    }

    /// `method path` with `body`: the status and the JSON answer (`None`: no answer, the
    /// station is not up).
    pub fn call(&self, method: &str, path: &str, body: Option<Value>) -> Option<(u16, Value)> {
        let url = format!("{}{path}", self.base);
        self.rt.block_on(async {
            let req = match method {
                "GET" => self.client.get(&url),
                "PUT" => self.client.put(&url),
                _ => self.client.post(&url),
            };
            let req = match body {
                Some(b) => req.json(&b),
                None => req,
            };
            let r = req.timeout(Duration::from_secs(10)).send().await.ok()?;
            let status = r.status().as_u16();
            Some((status, r.json().await.unwrap_or(Value::Null)))
        })
    }

    pub fn ok(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        let (status, v) = self
            .call(method, path, body)
            .unwrap_or_else(|| panic!("{method} {path}: no answer"));
        assert_eq!(status, 200, "{method} {path}: {v}");
        v
    }

    /// `PUT /api/formation` with every vehicle's offset (`offsets_m`, x and y; z 0): the
    /// switch's law time and the blend's duration the station answered.
    pub fn change_formation(&self, offsets_m: &[[f64; 2]; N]) -> (f64, f64) {
        let offsets: BTreeMap<String, [f64; 3]> = (0..N)
            .map(|j| {
                (
                    NAMES[j].to_string(),
                    [offsets_m[j][0], offsets_m[j][1], 0.0],
                )
            })
            .collect();
        let answer = self.ok(
            "PUT",
            "/api/formation",
            Some(json!({ "offsets_m": offsets })),
        );
        (
            answer["start_law_s"].as_f64().unwrap(),
            answer["transition_s"].as_f64().unwrap(),
        )
    }

    /// `POST /api/fleet/land` (every vehicle answered ok), every agent's end, then the station
    /// stopped (SIGTERM, exit 0): each agent's exit status and summary, and the truth log.
    pub fn land_fleet(
        &self,
        fleet: &mut Fleet,
        station: &mut Proc,
    ) -> (Vec<Option<(std::process::ExitStatus, Value)>>, Vec<Step>) {
        let landed = self.ok("POST", "/api/fleet/land", None);
        for v in landed["vehicles"].as_array().unwrap() {
            assert_eq!(v["ok"], true, "{landed}");
        }
        let ends = fleet.finish(Duration::from_secs(60));
        station.signal("-TERM");
        let st = station.wait(Duration::from_secs(10));
        assert!(st.success(), "station: {st}\n{}", station.output());
        ends
    }

    /// Polls `GET /api/state` until `pred` holds, up to `timeout`; the state that passed.
    pub fn wait_state(
        &self,
        what: &str,
        timeout: Duration,
        pred: impl Fn(&Value) -> bool,
    ) -> Value {
        let until = Instant::now() + timeout;
        let mut last = Value::Null;
        while Instant::now() < until {
            if let Some((200, s)) = self.call("GET", "/api/state", None) {
                if pred(&s) {
                    return s;
                }
                last = s;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        panic!("{what}: not within {timeout:?}; last state: {last}");
    }
}

pub fn all_phase(s: &Value, phase: &str) -> bool {
    s["vehicles"]
        .as_array()
        .is_some_and(|v| v.len() == N && v.iter().all(|v| v["phase"] == phase))
}

pub fn all_flying_with_positions(s: &Value) -> bool {
    all_phase(s, "flying")
        && s["vehicles"]
            .as_array()
            .unwrap()
            .iter()
            .all(|v| v["in_law"] == true && v["p_m"].is_array() && v["link"] == "ok")
}

pub fn t_law(s: &Value) -> f64 {
    s["t_law_s"].as_f64().expect("law time")
}
