//! `GET /api/history` against an in-process service flying the paper scenario with
//! `vehicle-sim` over UDP loopback: the samples come at 5 Hz from the start, in time order,
//! hold the snapshot's own figures, `since_s` gives only what followed, and a bad query is
//! refused naming the field (issue 17: a page opened mid-flight fills its plots from it).

#[path = "support/api.rs"]
mod api_support;
mod support;

use std::collections::HashMap;
use std::time::Duration;

use api_support::*;
use gcs::service::history::{MAX_SAMPLES, SAMPLE_HZ};
use reqwest::StatusCode;
use serde_json::Value;
use support::{demo_config_ephemeral, start};

fn f32s(v: &Value) -> Vec<Option<f32>> {
    v.as_array()
        .expect("an array")
        .iter()
        .map(|x| x.as_f64().map(|x| x as f32))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_history_holds_the_flight_so_far_at_5_hz_with_the_snapshots_figures() {
    let f = start(demo_config_ephemeral(), |_| {}).await;
    let api = serve_api(f.handle.clone(), None).await;

    // Every snapshot the test sees, by its time in ms (as the history rounds it).
    let seen = std::sync::Arc::new(std::sync::Mutex::new(HashMap::new()));
    let watcher = {
        let seen = seen.clone();
        let mut rx = f.handle.subscribe_snapshots();
        tokio::spawn(async move {
            while rx.changed().await.is_ok() {
                let s = rx.borrow_and_update().clone();
                let key = (s.t_s * 1e3).round() as i64;
                let p: Vec<Option<[f64; 3]>> = s.vehicles.iter().map(|v| v.p_m).collect();
                seen.lock().unwrap().insert(key, (p, s.formation_error_m));
            }
        })
    };
    tokio::time::sleep(Duration::from_secs(4)).await;
    let h = api.get_ok("/api/history").await;
    watcher.abort();

    assert_eq!(h["sample_hz"], SAMPLE_HZ);
    assert_eq!(h["capacity"], MAX_SAMPLES as u64);
    assert_eq!(h["window_s"], 600.0);
    let t: Vec<f64> = numbers(&h["t_s"], h["t_s"].as_array().unwrap().len(), "t_s");
    let now_s = f.handle.snapshot().t_s;
    // From the first tick (the service started some seconds before the engagement) to now.
    assert!(
        t.len() as f64 >= now_s * SAMPLE_HZ * 0.8,
        "{} samples over {now_s:.1} s",
        t.len()
    );
    assert!(
        t.len() as f64 <= now_s * SAMPLE_HZ + 2.0,
        "{} samples over {now_s:.1} s",
        t.len()
    );
    assert!(
        t.windows(2).all(|w| w[0] < w[1]),
        "not in time order: {t:?}"
    );
    let mut gaps: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_by(f64::total_cmp);
    let median = gaps[gaps.len() / 2];
    assert!((0.15..=0.25).contains(&median), "median spacing {median} s");
    assert!(
        now_s - t[t.len() - 1] < 0.5,
        "the newest sample is old: {} vs {now_s}",
        t[t.len() - 1]
    );

    let names: Vec<&str> = h["vehicles"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["uav1", "uav2", "uav3", "uav4"]);
    for v in h["vehicles"].as_array().unwrap() {
        for key in [
            "p_m",
            "v_err_mps",
            "thrust_norm",
            "rate_sp_radps",
            "disturbance_mps2",
            "disturbance_fraction",
        ] {
            assert_eq!(
                v[key].as_array().map(Vec::len),
                Some(t.len()),
                "{} {key}",
                v["name"]
            );
        }
        // Flying in the law at the end: every figure there (no [disturbance]: no estimate).
        let last = t.len() - 1;
        assert!(
            v["p_m"][last].is_array() && v["rate_sp_radps"][last].is_array(),
            "{v}"
        );
        assert!(v["v_err_mps"][last].is_number() && v["thrust_norm"][last].is_number());
        assert!(v["disturbance_mps2"][last].is_null() && v["disturbance_fraction"][last].is_null());
    }

    // The samples are the snapshots': positions and formation error as published. A copy: the
    // recorder task still holds the map, and the lock must not be held across the awaits below.
    let seen = seen.lock().unwrap().clone();
    let ferr = f32s(&h["formation_error_m"]);
    let mut matched = 0;
    for (i, ts) in t.iter().enumerate() {
        let Some((p, e)) = seen.get(&((ts * 1e3).round() as i64)) else {
            continue;
        };
        matched += 1;
        assert_eq!(ferr[i], e.map(|e| e as f32), "formation error at t = {ts}");
        for (j, v) in h["vehicles"].as_array().unwrap().iter().enumerate() {
            let got = v["p_m"][i].as_array().map(|a| {
                a.iter()
                    .map(|x| x.as_f64().unwrap() as f32)
                    .collect::<Vec<_>>()
            });
            let want = p[j].map(|p| p.iter().map(|x| *x as f32).collect::<Vec<_>>());
            assert_eq!(got, want, "{} at t = {ts}", v["name"]);
        }
    }
    assert!(
        matched >= 5,
        "only {matched} of {} samples matched a snapshot the test saw",
        t.len()
    );

    // since_s: only what followed.
    let cut = t[t.len() / 2];
    let tail = api.get_ok(&format!("/api/history?since_s={cut}")).await;
    let tail_t: Vec<f64> = numbers(&tail["t_s"], tail["t_s"].as_array().unwrap().len(), "t_s");
    assert!(
        !tail_t.is_empty() && tail_t.iter().all(|x| *x > cut),
        "{tail_t:?} after {cut}"
    );
    assert_eq!(tail_t[0], t[t.len() / 2 + 1]);
    assert_eq!(
        tail["vehicles"][0]["p_m"].as_array().unwrap().len(),
        tail_t.len()
    );
    let none = api.get_ok("/api/history?since_s=1e9").await;
    assert_eq!(none["t_s"], serde_json::json!([]));

    // Refused, naming the query: not a number, unknown key, not finite.
    for q in ["since_s=soon", "since=3", "since_s=NaN", "since_s=inf"] {
        let r = api.get(&format!("/api/history?{q}")).await;
        assert_eq!(r.status, StatusCode::BAD_REQUEST, "{q}: {:?}", r.body);
        let field = r.body["error"]["field"].as_str().unwrap();
        assert!(field == "query" || field == "since_s", "{q}: {:?}", r.body);
    }
    f.service.stop().await;
}
