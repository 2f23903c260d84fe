//! The HTTP API (docs/api.md) against an in-process service flying the paper scenario with
//! `vehicle-sim` over UDP loopback: every endpoint's happy path, requests refused with the
//! documented status and nothing changed, the token rule, and the embedded dashboard.
//! The WebSocket is in `tests/api_ws.rs`.

#[path = "support/api.rs"]
mod api_support;
mod support;

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use api_support::*;
use gcs::service::{Service, ServiceOptions};
use reqwest::{Method, StatusCode};
use serde_json::{json, Value};
use support::{demo_config_ephemeral, start};

const NAMES: [&str; 4] = ["uav1", "uav2", "uav3", "uav4"];

/// The routes of docs/api.md §4 and their methods, as the OpenAPI document must name them.
const ROUTES: &[(&str, &[&str])] = &[
    ("/api/health", &["get"]),
    ("/api/state", &["get"]),
    ("/api/vehicles", &["get"]),
    ("/api/vehicles/{name}", &["get"]),
    ("/api/formation", &["get", "put"]),
    ("/api/reference", &["get", "put"]),
    ("/api/gains", &["get", "put"]),
    ("/api/transition/cancel", &["post"]),
    ("/api/vehicles/{name}/{action}", &["post"]),
    ("/api/fleet/{action}", &["post"]),
    ("/api/events", &["get"]),
    ("/api/history", &["get"]),
    ("/api/openapi.json", &["get"]),
    ("/api/ws", &["get"]),
];

/// A service with no simulator behind it (nothing flies): enough for what needs no vehicle.
async fn idle_service() -> Service {
    Service::start(
        demo_config_ephemeral(),
        ServiceOptions {
            status_lines: false,
            ..ServiceOptions::default()
        },
    )
    .await
    .expect("service starts")
}

fn square() -> Value {
    json!({"uav1": [2.0, 2.0, 0.0], "uav2": [-2.0, 2.0, 0.0], "uav3": [-2.0, -2.0, 0.0], "uav4": [2.0, -2.0, 0.0]})
}

fn table1_edges() -> Value {
    json!([
        {"a": "uav1", "b": "uav2", "k": 3.0},
        {"a": "uav1", "b": "uav3", "k": 3.0},
        {"a": "uav2", "b": "uav3", "k": 3.0},
        {"a": "uav2", "b": "uav4", "k": 3.0}
    ])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_endpoint_answers_on_a_flying_formation() {
    let f = start(demo_config_ephemeral(), |_| {}).await;
    let api = serve_api(f.handle.clone(), None).await;

    // ---- health ----
    // Health counts from the published snapshot, which `start` waited for.
    let h = eventually(Duration::from_secs(1), "health shows 4 flying", || async {
        let h = api.get_ok("/api/health").await;
        (h["flying"] == 4).then_some(h)
    })
    .await;
    assert_eq!(
        keys(&h),
        set(&[
            "status",
            "auth_required",
            "version",
            "uptime_s",
            "vehicles",
            "flying",
            "t_law_s",
            "mode",
            "replay_of"
        ])
    );
    assert_eq!(h["status"], "ok");
    assert_eq!(h["mode"], "live");
    assert!(h["replay_of"].is_null());
    // The replay's control exists only in `gcs replay`.
    let r = api.get("/api/replay").await;
    assert_eq!(r.status, StatusCode::NOT_FOUND, "{:?}", r.body);
    assert_eq!(r.body["error"]["field"], "replay");
    assert_eq!(h["auth_required"], false);
    assert_eq!(h["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(h["vehicles"], 4);
    assert_eq!(h["flying"], 4);
    assert!(number(&h["uptime_s"], "uptime_s") > 0.0);
    assert!(number(&h["t_law_s"], "t_law_s") >= 0.0);

    // ---- the snapshot, the vehicles ----
    let s = api.get_ok("/api/state").await;
    assert_flying_snapshot(&s, &NAMES);
    assert_eq!(s["reference"], json!({"kind": "paper_sinusoid"}));
    assert!(s["reference_transition"].is_null());
    assert!(s["formation_transition"].is_null());
    assert_eq!(s["edges"], table1_edges());
    let s2 = api.get_ok("/api/state").await;
    assert!(
        s2["seq"].as_u64() >= s["seq"].as_u64() && s2["t_s"].as_f64() >= s["t_s"].as_f64(),
        "the snapshot goes forward"
    );
    let vs = api.get_ok("/api/vehicles").await;
    let vs = vs.as_array().unwrap();
    assert_eq!(vs.len(), 4);
    for (v, n) in vs.iter().zip(NAMES) {
        assert_flying_vehicle(v, n);
    }
    for n in NAMES {
        let v = api.get_ok(&format!("/api/vehicles/{n}")).await;
        assert_flying_vehicle(&v, n);
    }

    // ---- formation, reference, gains as configured ----
    let fm = api.get_ok("/api/formation").await;
    assert_eq!(
        keys(&fm),
        set(&[
            "offsets_m",
            "current_offsets_m",
            "edges",
            "transition",
            "min_separation_m",
            "max_transition_s",
            "presets"
        ])
    );
    assert_eq!(fm["offsets_m"], square());
    assert_eq!(fm["current_offsets_m"], square());
    assert_eq!(fm["edges"], table1_edges());
    assert!(fm["transition"].is_null());
    assert_eq!(fm["min_separation_m"], 1.0);
    assert_eq!(fm["max_transition_s"], 600.0);
    assert_eq!(
        fm["presets"],
        json!(["square", "line", "wedge", "circle", "grid"])
    );

    let rf = api.get_ok("/api/reference").await;
    assert_eq!(
        keys(&rf),
        set(&[
            "reference",
            "v_d_mps",
            "transition",
            "limit_mps2",
            "max_transition_s",
            "kinds"
        ])
    );
    assert_eq!(rf["reference"], json!({"kind": "paper_sinusoid"}));
    let v_d = numbers(&rf["v_d_mps"], 3, "v_d_mps");
    assert!(
        (v_d[2] + 1.0).abs() < 1e-9,
        "paper v_d climbs at 1 m/s: {v_d:?}"
    );
    assert!(rf["transition"].is_null());
    let limit = number(&rf["limit_mps2"], "limit_mps2");
    // (26) with Table I: g − √3 (kθ1 + kθ2) = 9.8 − 4√3 ≈ 2.87 m/s², less the 10 % margin.
    assert!(limit > 0.0 && limit < 2.88, "limit {limit}");
    let kinds: BTreeSet<&str> = rf["kinds"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k.as_str().unwrap())
        .collect();
    assert_eq!(
        kinds,
        BTreeSet::from(["hold", "constant", "paper_sinusoid", "sinusoid"])
    );

    let g = api.get_ok("/api/gains").await;
    assert_eq!(keys(&g), set(&["gains", "report"]));
    assert_eq!(
        g["gains"],
        json!({"lambda": 5.0, "l_p": 8.0, "l_v": 3.0, "k_d": 5.0, "k_beta": 20.0, "k_q": 20.0,
               "k_omega": 30.0, "k_theta1": 2.0, "k_theta2": 2.0, "g_mps2": 9.8})
    );
    let rep = &g["report"];
    for k in [
        "delta_d_mps2",
        "compensation_mps2",
        "f_bound_mps2",
        "g_mps2",
        "cond26_margin_mps2",
    ] {
        number(&rep[k], k);
    }
    assert_eq!(rep["cond26_ok"], true);
    assert!(number(&rep["cond26_margin_mps2"], "margin") > 0.0);
    // No disturbance estimate, no gain design (gcs/tests/gains_design.rs has one).
    assert!(rep["trade_off"].is_null(), "{}", rep["trade_off"]);
    let thrust = rep["thrust"].as_array().unwrap();
    assert_eq!(thrust.len(), 4);
    for t in thrust {
        assert_eq!(t["ok"], true, "{t}");
        assert!(number(&t["thrust_bound_n"], "T^b") < number(&t["thrust_max_n"], "T_max"));
    }
    number(&rep["cond28"]["kbeta_kq"], "kbeta_kq");

    // ---- events: since, limit, tail ----
    let page = api.get_ok("/api/events?since=0").await;
    assert_eq!(keys(&page), set(&["events", "last_id"]));
    let evs = page["events"].as_array().unwrap();
    assert!(
        evs.len() >= 8,
        "connected/ready/engaged per vehicle at least: {evs:?}"
    );
    let ids: Vec<u64> = evs.iter().map(|e| e["id"].as_u64().unwrap()).collect();
    assert_eq!(
        ids[0], 1,
        "the history starts at 1 (fewer than 2000 events)"
    );
    assert!(ids.windows(2).all(|w| w[0] < w[1]), "ids increase: {ids:?}");
    assert_eq!(page["last_id"].as_u64(), ids.last().copied());
    for e in evs {
        for k in ["id", "t_s", "vehicle", "kind"] {
            assert!(e.get(k).is_some(), "event without {k}: {e}");
        }
    }
    for n in NAMES {
        assert!(
            evs.iter()
                .any(|e| e["vehicle"] == n && e["kind"] == "engaged"),
            "no engaged event for {n}"
        );
    }
    let mid = ids[ids.len() / 2];
    let p = api
        .get_ok(&format!("/api/events?since={mid}&limit=3"))
        .await;
    let pids: Vec<u64> = p["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["id"].as_u64().unwrap())
        .collect();
    assert_eq!(pids.len(), 3, "limit=3 after {mid}: {p}");
    assert!(pids.iter().all(|&i| i > mid));
    assert_eq!(pids[0], mid + 1, "the oldest after `since` first");
    assert_eq!(
        p["last_id"].as_u64(),
        Some(pids[2]),
        "last_id is the page's last"
    );
    let tail = api.get_ok("/api/events?tail=5").await;
    let tids: Vec<u64> = tail["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["id"].as_u64().unwrap())
        .collect();
    assert_eq!(tids.len(), 5);
    assert!(
        tids.windows(2).all(|w| w[0] + 1 == w[1]),
        "the newest 5 in order: {tids:?}"
    );
    assert!(tids[4] >= *ids.last().unwrap());
    assert_eq!(tail["last_id"].as_u64(), Some(tids[4]));
    // An empty page gives the newest id, to poll from.
    let empty = api
        .get_ok(&format!("/api/events?since={}", u64::MAX / 2))
        .await;
    assert_eq!(empty["events"], json!([]));
    assert!(empty["last_id"].as_u64().unwrap() >= tids[4]);

    // ---- the OpenAPI document ----
    let doc = api.get_ok("/api/openapi.json").await;
    assert!(
        doc["openapi"].as_str().unwrap().starts_with("3."),
        "{}",
        doc["openapi"]
    );
    let paths = doc["paths"].as_object().unwrap();
    for (p, methods) in ROUTES {
        let item = paths
            .get(*p)
            .unwrap_or_else(|| panic!("{p} missing from the OpenAPI document"));
        for m in *methods {
            assert!(
                item[m].is_object(),
                "{m} {p} missing from the OpenAPI document"
            );
        }
    }

    // ---- PUT /api/gains: one gain ----
    let r = api.put("/api/gains", &json!({"k_d": 4.5})).await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(r.body["gains"]["k_d"], 4.5);
    assert!(r.body["report"]["cond26_ok"] == true);
    let g2 = api.get_ok("/api/gains").await;
    let mut want = g["gains"].clone();
    want["k_d"] = json!(4.5);
    assert_eq!(g2["gains"], want, "only k_d changed");

    // ---- PUT /api/reference: a constant velocity over a 4 s blend ----
    let new_ref = json!({"kind": "constant", "velocity_mps": [0.5, 0.0, -0.5]});
    let r = api
        .put(
            "/api/reference",
            &json!({"reference": new_ref, "transition_s": 4.0}),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(
        keys(&r.body),
        set(&["reference", "transition_s", "start_law_s"])
    );
    assert_eq!(r.body["reference"], new_ref);
    assert_eq!(r.body["transition_s"], 4.0);
    // It starts a tick or two after the check, at the earliest at the law time it was asked.
    let start = number(&r.body["start_law_s"], "start_law_s");
    assert!(start > 0.0, "{start}");
    let rf2 = api.get_ok("/api/reference").await;
    assert_eq!(rf2["reference"], new_ref);
    assert_eq!(rf2["transition"]["duration_s"], 4.0);
    // The snapshot is published at the tick after the change: within a few ticks.
    let snap = eventually(
        Duration::from_secs(1),
        "the snapshot shows the reference",
        || async {
            let s = api.get_ok("/api/state").await;
            (s["reference"] == new_ref).then_some(s)
        },
    )
    .await;
    let rt = &snap["reference_transition"];
    assert_eq!(rt["duration_s"], 4.0, "{rt}");
    let p = number(&rt["progress"], "progress");
    assert!((0.0..0.5).contains(&p), "just started: {p}");
    let start_law = number(&rt["start_law_s"], "start_law_s");
    assert!((number(&snap["t_law_s"], "t_law_s") - start_law - p * 4.0).abs() < 1e-6);

    // ---- PUT /api/formation: the line preset ----
    let r = api.put("/api/formation", &json!({"preset": "line"})).await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let a = &r.body;
    assert_eq!(
        keys(a),
        set(&[
            "offsets_m",
            "assignment",
            "transition_s",
            "min_transition_s",
            "min_pair_distance_m",
            "closest_pair",
            "edges",
            "unchanged",
            "start_law_s"
        ])
    );
    assert_eq!(a["unchanged"], false);
    let slots: BTreeSet<u64> = NAMES
        .iter()
        .map(|n| a["assignment"][n].as_u64().unwrap())
        .collect();
    assert_eq!(slots, BTreeSet::from([0, 1, 2, 3]), "one slot each: {a}");
    let ts = number(&a["transition_s"], "transition_s");
    let min_ts = number(&a["min_transition_s"], "min_transition_s");
    assert!(ts >= min_ts && ts >= 1.0, "{ts} vs {min_ts}");
    assert!(number(&a["min_pair_distance_m"], "min_pair_distance_m") >= 1.0);
    assert_eq!(a["closest_pair"].as_array().unwrap().len(), 2);
    // A line along east at the current smallest pair distance (4 m), centred on the centroid.
    let mut ys: Vec<f64> = NAMES
        .iter()
        .map(|n| {
            let d = numbers(&a["offsets_m"][n], 3, "offset");
            assert!(d[0].abs() < 1e-9 && d[2].abs() < 1e-9, "{n}: {d:?}");
            d[1]
        })
        .collect();
    ys.sort_by(f64::total_cmp);
    for w in ys.windows(2) {
        assert!((w[1] - w[0] - 4.0).abs() < 1e-6, "spacing {ys:?}");
    }
    let fm2 = api.get_ok("/api/formation").await;
    assert_eq!(fm2["offsets_m"], a["offsets_m"]);
    assert_eq!(fm2["transition"]["duration_s"].as_f64(), Some(ts));
    assert_eq!(fm2["edges"], table1_edges());

    // ---- one vehicle: hold, resume, land ----
    let r = api.post("/api/vehicles/uav4/hold").await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(r.body["vehicle"], "uav4");
    assert_eq!(r.body["action"], "hold");
    assert_eq!(r.body["ok"], true);
    assert_eq!(r.body["phase"], "holding");
    assert!(
        r.body["results"]
            .as_array()
            .unwrap()
            .iter()
            .any(|x| x
                == &json!({"command": "MAV_CMD_DO_SET_MODE", "result": "MAV_RESULT_ACCEPTED"})),
        "the answer carries the COMMAND_ACK: {}",
        r.body
    );
    let v4 = eventually(
        Duration::from_secs(1),
        "the snapshot shows uav4 holding",
        || async {
            let v = api.get_ok("/api/vehicles/uav4").await;
            (v["phase"] == "holding").then_some(v)
        },
    )
    .await;
    assert_eq!(v4["in_law"], false);
    assert!(
        v4["v_est_mps"].is_null(),
        "law fields are null out of the law: {v4}"
    );
    assert_eq!(api.get_ok("/api/health").await["flying"], 3);

    let r = api.post("/api/vehicles/uav4/resume").await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(r.body["action"], "resume");
    assert_eq!(r.body["ok"], true);
    assert!(
        r.body["results"]
            .as_array()
            .unwrap()
            .iter()
            .any(|x| x["command"] == "MAV_CMD_DO_SET_MODE" && x["result"] == "MAV_RESULT_ACCEPTED"),
        "{}",
        r.body
    );
    eventually(Duration::from_secs(10), "uav4 flies again", || async {
        (api.get_ok("/api/vehicles/uav4").await["phase"] == "flying").then_some(())
    })
    .await;

    let r = api.post("/api/vehicles/uav4/land").await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(r.body["action"], "land");
    assert_eq!(r.body["ok"], true);
    assert_eq!(r.body["phase"], "landing");
    assert!(
        r.body["results"]
            .as_array()
            .unwrap()
            .iter()
            .any(|x| x
                == &json!({"command": "MAV_CMD_DO_SET_MODE", "result": "MAV_RESULT_ACCEPTED"})),
        "{}",
        r.body
    );

    // ---- the fleet lands ----
    let r = api.post("/api/fleet/land").await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(r.body["action"], "land");
    let per = r.body["vehicles"].as_array().unwrap();
    assert_eq!(per.len(), 4, "{}", r.body);
    let by: BTreeMap<&str, &Value> = per
        .iter()
        .map(|v| (v["vehicle"].as_str().unwrap(), v))
        .collect();
    for n in ["uav1", "uav2", "uav3"] {
        let v = by[n];
        assert_eq!(v["ok"], true, "{v}");
        assert_eq!(v["action"], "land");
        assert!(
            v["results"]
                .as_array()
                .unwrap()
                .iter()
                .any(|x| x["command"] == "MAV_CMD_DO_SET_MODE"
                    && x["result"] == "MAV_RESULT_ACCEPTED"),
            "{v}"
        );
    }
    // uav4 is already landing: listed, not commanded again.
    assert_eq!(by["uav4"]["ok"], false, "{}", by["uav4"]);
    assert!(
        by["uav4"]["reason"].as_str().unwrap().contains("landing"),
        "{}",
        by["uav4"]
    );
    eventually(
        Duration::from_secs(1),
        "health shows none flying",
        || async { (api.get_ok("/api/health").await["flying"] == 0).then_some(()) },
    )
    .await;
    f.service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_are_refused_with_their_status_and_change_nothing() {
    let f = start(demo_config_ephemeral(), |_| {}).await;
    let api = serve_api(f.handle.clone(), None).await;
    api.until_all_flying().await;
    let before = api.settings().await;
    assert!(before.formation["transition"].is_null());

    // Each case: the request, the status, and what `field` (or the reason) must name.
    async fn refused(
        api: &Api,
        before: &Settings,
        what: &str,
        r: Resp,
        status: u16,
    ) -> (String, String) {
        let fr = assert_error(&r, status, what);
        api.assert_unchanged(before, what).await;
        fr
    }

    // -- malformed bodies: 400 --
    for (path, text) in [
        ("/api/formation", r#"{"preset": "line""#),
        ("/api/reference", r#"{"reference": {"kind": "hold"}}}"#),
        ("/api/gains", "k_d = 4.5"),
        ("/api/gains", ""),
    ] {
        let what = format!("bad JSON to {path}: {text:?}");
        refused(&api, &before, &what, api.put_text(path, text).await, 400).await;
    }
    // Wrong shapes: 400.
    for (path, body) in [
        ("/api/gains", json!({"k_d": "fast"})),
        ("/api/gains", json!([4.5])),
        ("/api/reference", json!({"reference": {"kind": "warp"}})),
        ("/api/reference", json!({"transition_s": 3.0})),
        ("/api/formation", json!({"preset": "hexagon"})),
        ("/api/formation", json!({"offsets_m": {"uav1": [1.0, 2.0]}})),
    ] {
        let what = format!("wrong shape to {path}: {body}");
        refused(&api, &before, &what, api.put(path, &body).await, 400).await;
    }
    // Unknown keys: 400 naming the key.
    for (path, body, key) in [
        ("/api/gains", json!({"k_d": 4.5, "k_dd": 4.0}), "k_dd"),
        (
            "/api/reference",
            json!({"reference": {"kind": "hold"}, "speed": 3}),
            "speed",
        ),
        (
            "/api/reference",
            json!({"reference": {"kind": "constant", "velocity_mps": [1, 0, 0], "gust": 1}}),
            "gust",
        ),
        (
            "/api/formation",
            json!({"preset": "line", "colour": "red"}),
            "colour",
        ),
        (
            "/api/formation",
            json!({"edges": [{"a": "uav1", "b": "uav2", "k": 3.0, "weight": 1}]}),
            "weight",
        ),
    ] {
        let what = format!("unknown key {key} to {path}");
        let (field, reason) = refused(&api, &before, &what, api.put(path, &body).await, 400).await;
        assert!(
            field == key || reason.contains(key),
            "{what}: neither field {field:?} nor reason {reason:?} names {key}"
        );
    }
    // Contradictory or empty requests: 400.
    for body in [
        json!({}),
        json!({"preset": "line", "offsets_m": square()}),
        json!({"spacing_m": 3.0, "offsets_m": square()}),
    ] {
        let what = format!("formation {body}");
        refused(
            &api,
            &before,
            &what,
            api.put("/api/formation", &body).await,
            400,
        )
        .await;
    }
    // A number JSON cannot hold as f64 (1e400 overflows): 400.
    let text = r#"{"offsets_m": {"uav1": [1e400, 2, 0], "uav2": [-2, 2, 0], "uav3": [-2, -2, 0], "uav4": [2, -2, 0]}}"#;
    refused(
        &api,
        &before,
        "offset 1e400",
        api.put_text("/api/formation", text).await,
        400,
    )
    .await;
    refused(
        &api,
        &before,
        "gain 1e400",
        api.put_text("/api/gains", r#"{"k_d": 1e400}"#).await,
        400,
    )
    .await;

    // -- over 64 KiB: 413 --
    let big = json!({"k_d": 4.5, "pad": "x".repeat(70 * 1024)});
    refused(
        &api,
        &before,
        "70 KiB body",
        api.put("/api/gains", &big).await,
        413,
    )
    .await;
    let mut many = serde_json::Map::new();
    for i in 0..4000 {
        many.insert(format!("uav{i}"), json!([0.0, 0.0, 0.0]));
    }
    let big = json!({"offsets_m": many});
    assert!(serde_json::to_vec(&big).unwrap().len() > 64 * 1024);
    refused(
        &api,
        &before,
        "70 KiB of offsets",
        api.put("/api/formation", &big).await,
        413,
    )
    .await;

    // -- unknown vehicles --
    let mut offs = square();
    offs["uav9"] = json!([0.0, 6.0, 0.0]);
    let (field, reason) = refused(
        &api,
        &before,
        "uav9 in offsets_m",
        api.put("/api/formation", &json!({"offsets_m": offs})).await,
        422,
    )
    .await;
    assert_eq!(field, "offsets_m.uav9");
    assert!(reason.contains("uav9"), "{reason}");
    let mut missing = square();
    missing.as_object_mut().unwrap().remove("uav3");
    let (field, reason) = refused(
        &api,
        &before,
        "offsets without uav3",
        api.put("/api/formation", &json!({"offsets_m": missing}))
            .await,
        422,
    )
    .await;
    assert!(
        field.starts_with("offsets_m") && reason.contains("uav3"),
        "{field}: {reason}"
    );
    let r = api.get("/api/vehicles/uav9").await;
    let (field, reason) = refused(&api, &before, "GET uav9", r, 404).await;
    assert_eq!(field, "vehicle");
    assert!(reason.contains("uav9"), "{reason}");
    for action in ["hold", "resume", "land"] {
        let what = format!("POST uav9/{action}");
        let r = api.post(&format!("/api/vehicles/uav9/{action}")).await;
        refused(&api, &before, &what, r, 404).await;
    }
    // -- unknown actions and routes: 404 --
    for path in [
        "/api/vehicles/uav1/jump",
        "/api/vehicles/uav1/start",
        "/api/fleet/jump",
        "/api/nothing",
    ] {
        let r = api.post(path).await;
        refused(&api, &before, &format!("POST {path}"), r, 404).await;
    }
    let r = api.get("/api/nothing/here").await;
    refused(&api, &before, "GET /api/nothing/here", r, 404).await;
    // A bad query: 400.
    for q in ["since=abc", "limit=-1", "bogus=1"] {
        let r = api.get(&format!("/api/events?{q}")).await;
        refused(&api, &before, &format!("events?{q}"), r, 400).await;
    }

    // -- graphs the law cannot fly: 422 naming `edges` --
    let e = |a: &str, b: &str, k: f64| json!({"a": a, "b": b, "k": k});
    for (what, edges, says) in [
        (
            "a split graph",
            json!([e("uav1", "uav2", 3.0), e("uav3", "uav4", 3.0)]),
            "not connected",
        ),
        (
            "an asymmetric pair",
            json!([
                e("uav1", "uav2", 3.0),
                e("uav2", "uav1", 2.0),
                e("uav2", "uav3", 3.0),
                e("uav2", "uav4", 3.0)
            ]),
            "twice",
        ),
        (
            "a self-loop",
            json!([
                e("uav1", "uav1", 3.0),
                e("uav1", "uav2", 3.0),
                e("uav2", "uav3", 3.0),
                e("uav2", "uav4", 3.0)
            ]),
            "itself",
        ),
        (
            "a negative k",
            json!([
                e("uav1", "uav2", -3.0),
                e("uav1", "uav3", 3.0),
                e("uav2", "uav3", 3.0),
                e("uav2", "uav4", 3.0)
            ]),
            "gain",
        ),
        (
            "a zero k",
            json!([
                e("uav1", "uav2", 0.0),
                e("uav1", "uav3", 3.0),
                e("uav2", "uav3", 3.0),
                e("uav2", "uav4", 3.0)
            ]),
            "gain",
        ),
        (
            "an unknown vehicle in an edge",
            json!([
                e("uav1", "uav2", 3.0),
                e("uav1", "uav3", 3.0),
                e("uav2", "uav3", 3.0),
                e("uav2", "uav9", 3.0)
            ]),
            "uav9",
        ),
    ] {
        let r = api.put("/api/formation", &json!({"edges": edges})).await;
        let (field, reason) = refused(&api, &before, what, r, 422).await;
        assert_eq!(field, "edges", "{what}: {reason}");
        assert!(reason.contains(says), "{what}: {reason}");
    }
    // A valid offset change with an invalid graph changes neither.
    let r = api
        .put(
            "/api/formation",
            &json!({"offsets_m": {"uav1": [3, 3, 0], "uav2": [-3, 3, 0], "uav3": [-3, -3, 0], "uav4": [3, -3, 0]},
                    "edges": [e("uav1", "uav2", 3.0)]}),
        )
        .await;
    refused(&api, &before, "offsets with a split graph", r, 422).await;

    // -- too short for (26): 422 with the minimum --
    let wide =
        json!({"uav1": [6, 6, 0], "uav2": [-6, 6, 0], "uav3": [-6, -6, 0], "uav4": [6, -6, 0]});
    let r = api
        .put(
            "/api/formation",
            &json!({"offsets_m": wide, "transition_s": 0.2}),
        )
        .await;
    let (field, reason) = refused(&api, &before, "a 0.2 s formation change", r, 422).await;
    assert_eq!(field, "transition_s");
    assert!(reason.contains("shortest acceptable"), "{reason}");
    let r = api
        .put(
            "/api/reference",
            &json!({"reference": {"kind": "constant", "velocity_mps": [3.0, 0.0, -1.0]}, "transition_s": 0.1}),
        )
        .await;
    let (field, reason) = refused(&api, &before, "a 0.1 s reference blend", r, 422).await;
    assert_eq!(field, "transition_s");
    assert!(reason.contains("shortest acceptable"), "{reason}");
    // Other refused references.
    for (what, body) in [
        (
            "a negative blend",
            json!({"reference": {"kind": "hold"}, "transition_s": -1.0}),
        ),
        (
            "a zero blend",
            json!({"reference": {"kind": "hold"}, "transition_s": 0.0}),
        ),
        (
            "a reference too fast for (26)",
            json!({"reference": {"kind": "sinusoid", "offset_mps": [0, 0, 0], "amplitude_mps": [5, 0, 0], "omega_radps": [2, 0, 0]}}),
        ),
        (
            "a speed out of range",
            json!({"reference": {"kind": "constant", "velocity_mps": [1000.0, 0.0, 0.0]}}),
        ),
    ] {
        let r = api.put("/api/reference", &body).await;
        refused(&api, &before, what, r, 422).await;
    }

    // -- a blend that passes two vehicles closer than min_separation_m: 422 naming both --
    let swapped =
        json!({"uav1": [-2, 2, 0], "uav2": [2, 2, 0], "uav3": [-2, -2, 0], "uav4": [2, -2, 0]});
    let r = api
        .put("/api/formation", &json!({"offsets_m": swapped}))
        .await;
    let (field, reason) = refused(&api, &before, "uav1 and uav2 swapped", r, 422).await;
    assert!(field.starts_with("offsets_m"), "{field}");
    assert!(
        reason.contains("uav1") && reason.contains("uav2"),
        "{reason}"
    );
    // And one whose end points are too close.
    let close =
        json!({"uav1": [2, 2, 0], "uav2": [2.5, 2, 0], "uav3": [-2, -2, 0], "uav4": [2, -2, 0]});
    let r = api
        .put("/api/formation", &json!({"offsets_m": close}))
        .await;
    let (_, reason) = refused(&api, &before, "uav1 and uav2 0.5 m apart", r, 422).await;
    assert!(
        reason.contains("uav1") && reason.contains("uav2"),
        "{reason}"
    );
    // A preset spacing that cannot be.
    for s in [-1.0, 0.0, 1e9] {
        let r = api
            .put("/api/formation", &json!({"preset": "line", "spacing_m": s}))
            .await;
        let (field, _) = refused(&api, &before, &format!("spacing {s}"), r, 422).await;
        assert_eq!(field, "spacing_m");
    }

    // -- a step while flying, without force: 409 --
    let r = api
        .put(
            "/api/formation",
            &json!({"offsets_m": wide, "transition_s": 0.0}),
        )
        .await;
    let (_, reason) = refused(&api, &before, "a step while flying", r, 409).await;
    assert!(reason.contains("force"), "{reason}");

    // -- gains --
    for (name, v) in [
        ("k_d", -1.0),
        ("lambda", 0.0),
        ("k_theta1", -2.0),
        ("g_mps2", -9.8),
    ] {
        let r = api.put("/api/gains", &json!({ name: v })).await;
        let (field, _) = refused(&api, &before, &format!("{name} = {v}"), r, 422).await;
        assert_eq!(field, format!("gains.{name}"));
    }
    let r = api
        .put("/api/gains", &json!({"k_theta1": 3.0, "k_theta2": 3.0}))
        .await;
    let (field, reason) = refused(&api, &before, "kθ1 = kθ2 = 3 breaks (26)", r, 422).await;
    assert_eq!(field, "gains");
    assert!(reason.contains("(26)"), "{reason}");
    // (16): T^b = m (g + √3 (kθ1 + kθ2) + δ_d) above T_max = 64 N needs a larger g; with
    // g = 20 m/s² and 3 kg, T^b > 60 N plus the rest.
    let r = api.put("/api/gains", &json!({"g_mps2": 25.0})).await;
    let (_, reason) = refused(&api, &before, "g = 25 breaks (16)", r, 422).await;
    assert!(reason.contains("(16)"), "{reason}");

    // -- conflicts with the state: 409 --
    // Hold a vehicle twice: the first changes the state (so `before` is taken again).
    let r = api.post("/api/vehicles/uav4/hold").await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let held = api.settings().await;
    let r = api.post("/api/vehicles/uav4/hold").await;
    let (_, reason) = refused(&api, &held, "uav4 held twice", r, 409).await;
    assert!(reason.contains("holding"), "{reason}");
    // Resume of a vehicle that is flying.
    let r = api.post("/api/vehicles/uav1/resume").await;
    refused(&api, &held, "resume of a flying vehicle", r, 409).await;
    // A fleet start with autostart: every vehicle listed as refused, nothing changed.
    let r = api.post("/api/fleet/start").await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    for v in r.body["vehicles"].as_array().unwrap() {
        assert_eq!(v["ok"], false, "{v}");
        assert!(v["reason"].as_str().is_some_and(|s| !s.is_empty()), "{v}");
    }
    api.assert_unchanged(&held, "fleet/start").await;

    // A second formation change during a transition: 409; so are gains and a reference.
    let r = api
        .put(
            "/api/formation",
            &json!({"offsets_m": wide, "transition_s": 20.0}),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    let moving = api.settings().await;
    assert_eq!(moving.formation["transition"]["duration_s"], 20.0);
    let r = api.put("/api/formation", &json!({"preset": "line"})).await;
    let (_, reason) = refused(&api, &moving, "a change during a transition", r, 409).await;
    assert!(reason.contains("under way"), "{reason}");
    let r = api
        .put(
            "/api/formation",
            &json!({"offsets_m": square(), "transition_s": 0.0, "force": true}),
        )
        .await;
    refused(&api, &moving, "a forced step during a transition", r, 409).await;
    let r = api.put("/api/gains", &json!({"k_d": 4.0})).await;
    refused(&api, &moving, "gains during a transition", r, 409).await;
    let r = api
        .put("/api/reference", &json!({"reference": {"kind": "hold"}}))
        .await;
    refused(&api, &moving, "a reference during a transition", r, 409).await;
    f.service.stop().await;
}

/// `seq` is the "tick counter" (docs/api.md §3, `Snapshot::seq`): it goes up by one per control
/// tick, so over an interval it grows by `rate_hz` times the interval of `t_s`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_snapshot_seq_counts_control_ticks() {
    let service = idle_service().await;
    let api = serve_api(service.handle(), None).await;
    let mut seen = Vec::new();
    for _ in 0..4 {
        let s = api.get_ok("/api/state").await;
        seen.push((s["seq"].as_u64().unwrap(), number(&s["t_s"], "t_s")));
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let ticks = service.stats().ticks;
    let s = api.get_ok("/api/state").await;
    seen.push((s["seq"].as_u64().unwrap(), number(&s["t_s"], "t_s")));
    eprintln!("(seq, t_s): {seen:?}; ticks counted by the stats: {ticks}");
    for w in seen.windows(2) {
        let (ds, dt) = ((w[1].0 - w[0].0) as f64, w[1].1 - w[0].1);
        assert!(
            (ds - 50.0 * dt).abs() <= 0.1 * 50.0 * dt + 2.0,
            "seq went up {ds} over {dt:.3} s of ticks at 50 Hz: {seen:?}"
        );
    }
    // And it is the stats' tick count (the state was read just after it, within a tick or two).
    let last = seen.last().unwrap().0;
    assert!(
        last >= ticks && last <= ticks + 5,
        "seq {last} vs {ticks} ticks counted"
    );
    service.stop().await;
}

/// A method a route does not have: docs/api.md §1 says errors carry the JSON error body.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_method_a_route_lacks_is_refused_with_the_error_body() {
    let service = idle_service().await;
    let api = serve_api(service.handle(), None).await;
    let mut answers = Vec::new();
    for (m, path) in [
        (Method::DELETE, "/api/formation"),
        (Method::PUT, "/api/health"),
        (Method::GET, "/api/vehicles/uav1/hold"),
        (Method::POST, "/api/gains"),
    ] {
        let r = api.raw(m.clone(), path, None, None).await;
        eprintln!("{m} {path}: {} {:?} {:?}", r.status, r.content_type, r.body);
        answers.push((format!("{m} {path}"), r));
    }
    service.stop().await;
    for (what, r) in &answers {
        assert_eq!(r.status, StatusCode::METHOD_NOT_ALLOWED, "{what}");
        assert_error(r, 405, what);
    }
}

/// A JSON body sent without a JSON content type: refused with the error body, nothing changed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_without_a_json_content_type_is_refused() {
    let service = idle_service().await;
    let api = serve_api(service.handle(), None).await;
    let before = api.get_ok("/api/gains").await;
    for ct in ["text/plain", "application/x-www-form-urlencoded"] {
        let r = api
            .raw(
                Method::PUT,
                "/api/gains",
                Some((br#"{"k_d": 4.5}"#.to_vec(), ct)),
                None,
            )
            .await;
        // 415 (gcs/src/api/error.rs); docs/api.md §1 lists it under 400.
        assert!(
            r.status == StatusCode::UNSUPPORTED_MEDIA_TYPE || r.status == StatusCode::BAD_REQUEST,
            "{ct}: {} {:?}",
            r.status,
            r.body
        );
        let (field, _) = assert_error(&r, r.status.as_u16(), ct);
        assert_eq!(field, "content-type");
    }
    assert_eq!(api.get_ok("/api/gains").await, before);
    service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn beyond_loopback_the_api_needs_a_token_and_refuses_before_binding() {
    let any4: std::net::SocketAddr = "0.0.0.0:0".parse().unwrap();
    let any6: std::net::SocketAddr = "[::]:0".parse().unwrap();
    for a in [any4, any6] {
        let e = gcs::api::check_exposure(Some(a), false).expect_err("no token beyond loopback");
        assert!(e.to_string().contains("token"), "{e}");
        assert!(gcs::api::check_exposure(Some(a), true).is_ok());
    }
    assert!(gcs::api::check_exposure(Some("127.0.0.1:0".parse().unwrap()), false).is_ok());
    assert!(gcs::api::check_exposure(Some("[::1]:0".parse().unwrap()), false).is_ok());
    assert!(gcs::api::check_exposure(None, false).is_ok());

    let service = idle_service().await;
    // A port that is free now: if serve bound it before refusing, it would be taken (or the
    // error would be about listening, not about the token).
    let port = std::net::TcpListener::bind("0.0.0.0:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let addr: std::net::SocketAddr = format!("0.0.0.0:{port}").parse().unwrap();
    let e = gcs::api::serve(
        service.handle(),
        gcs::api::ApiOptions {
            addr,
            token: None,
            ..gcs::api::ApiOptions::default()
        },
    )
    .await
    .expect_err("0.0.0.0 without a token");
    let msg = e.to_string();
    assert!(
        msg.contains("token") && !msg.contains("cannot listen"),
        "{msg}"
    );
    let probe = std::net::TcpListener::bind(addr).expect("serve left the port unbound");
    drop(probe);
    assert!(
        std::net::TcpStream::connect(("127.0.0.1", port)).is_err(),
        "something listens on {port}"
    );
    // An empty token is no token.
    let e = gcs::api::serve(
        service.handle(),
        gcs::api::ApiOptions {
            addr: "127.0.0.1:0".parse().unwrap(),
            token: Some(String::new()),
            ..gcs::api::ApiOptions::default()
        },
    )
    .await
    .expect_err("an empty token");
    assert!(e.to_string().contains("empty"), "{e}");
    assert_eq!(service.handle().health().auth_required, false);
    service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_token_every_mutation_and_the_websocket_need_it() {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    use tokio_tungstenite::tungstenite::Error as WsError;

    let f = start(demo_config_ephemeral(), |_| {}).await;
    let mut api = serve_api(f.handle.clone(), Some("s3cret")).await;
    api.until_all_flying().await;
    // Requests below choose their token explicitly.
    api.token = None;

    let h = api.get_ok("/api/health").await;
    assert_eq!(h["auth_required"], true);
    // Reading needs it too (docs/api.md §2), with the health and the dashboard's files as the
    // only exceptions.
    for p in [
        "/api/state",
        "/api/vehicles",
        "/api/vehicles/uav1",
        "/api/formation",
        "/api/reference",
        "/api/gains",
        "/api/events?tail=3",
        "/api/openapi.json",
    ] {
        let r = api.get(p).await;
        let (field, _) = assert_error(&r, 401, &format!("GET {p} without the token"));
        assert_eq!(field, "authorization");
        let r = api.raw(Method::GET, p, None, Some("s3cret")).await;
        assert_eq!(
            r.status,
            StatusCode::OK,
            "GET {p} with the token: {:?}",
            r.body
        );
    }
    for p in ["/", "/app.js", "/api.js", "/style.css"] {
        assert_eq!(api.get(p).await.status, StatusCode::OK, "GET {p}");
    }
    // From here on, reads carry the token.
    api.token = Some("s3cret".into());
    let before = api.settings().await;

    // Without the token, or with a wrong one: 401, nothing changed.
    let wrong: [Option<&str>; 5] = [
        None,
        Some("wrong"),
        Some("s3cre"),
        Some("s3cret2"),
        Some("S3CRET"),
    ];
    for token in wrong {
        let what = |w: &str| format!("{w} with token {token:?}");
        for (path, body) in [
            ("/api/gains", json!({"k_d": 4.5})),
            ("/api/reference", json!({"reference": {"kind": "hold"}})),
            ("/api/formation", json!({"preset": "line"})),
        ] {
            let r = api.put_as(path, &body, token).await;
            let (field, _) = assert_error(&r, 401, &what(path));
            assert_eq!(field, "authorization");
        }
        for path in [
            "/api/vehicles/uav4/hold",
            "/api/fleet/land",
            "/api/fleet/hold",
        ] {
            let r = api.post_as(path, token).await;
            assert_error(&r, 401, &what(path));
        }
        api.assert_unchanged(&before, &what("mutations")).await;
    }
    // The query parameter is for the WebSocket only.
    let r = api
        .put_as("/api/gains?token=s3cret", &json!({"k_d": 4.5}), None)
        .await;
    assert_error(&r, 401, "PUT with ?token=");
    // Another scheme is not the bearer.
    let r = api
        .client
        .put(api.url("/api/gains"))
        .header("Authorization", "Basic s3cret")
        .json(&json!({"k_d": 4.5}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    api.assert_unchanged(&before, "query token, Basic").await;

    // With it: 200.
    let r = api
        .put_as("/api/gains", &json!({"k_d": 4.5}), Some("s3cret"))
        .await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(api.get_ok("/api/gains").await["gains"]["k_d"], 4.5);
    let r = api.post_as("/api/vehicles/uav4/hold", Some("s3cret")).await;
    assert_eq!(r.status, StatusCode::OK, "{:?}", r.body);
    assert_eq!(r.body["phase"], "holding");

    // The WebSocket: refused without the token (or with a wrong one), served with it.
    let ws = format!("ws://{}/api/ws", api.addr);
    for url in [
        ws.clone(),
        format!("{ws}?token=wrong"),
        format!("{ws}?tok=s3cret"),
    ] {
        match tokio_tungstenite::connect_async(url.as_str()).await {
            Err(WsError::Http(resp)) => assert_eq!(resp.status().as_u16(), 401, "{url}"),
            Err(e) => panic!("{url}: refused, but not with 401: {e}"),
            Ok(_) => panic!("{url}: the WebSocket was served without the token"),
        }
    }
    async fn hello(
        ws: &mut tokio_tungstenite::WebSocketStream<
            tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>,
        >,
    ) -> Value {
        use futures::StreamExt;
        let m = tokio::time::timeout(Duration::from_secs(5), ws.next())
            .await
            .expect("a first message")
            .unwrap()
            .unwrap();
        serde_json::from_str(m.to_text().unwrap()).unwrap()
    }
    let (mut c, _) = tokio_tungstenite::connect_async(format!("{ws}?token=s3cret"))
        .await
        .expect("?token= is accepted");
    assert_eq!(hello(&mut c).await["type"], "hello");
    let mut req = ws.as_str().into_client_request().unwrap();
    req.headers_mut()
        .insert("Authorization", "Bearer s3cret".parse().unwrap());
    let (mut c2, _) = tokio_tungstenite::connect_async(req)
        .await
        .expect("the header is accepted");
    assert_eq!(hello(&mut c2).await["type"], "hello");
    drop((c, c2));
    f.service.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_is_served_with_its_content_types_and_no_cors_by_default() {
    let service = idle_service().await;
    let api = serve_api(service.handle(), None).await;
    let r = api.get("/").await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(
        r.content_type.starts_with("text/html"),
        "{}",
        r.content_type
    );
    let html = r.body.as_str().expect("HTML text").to_string();
    assert!(html.contains("<html"), "{}", &html[..html.len().min(200)]);
    assert_eq!(
        api.get("/index.html").await.body.as_str(),
        Some(html.as_str())
    );
    // Every script and module index.html references, and the modules app.js imports.
    let mut scripts: Vec<String> = Vec::new();
    let quoted = |text: &str, after: &str| -> Vec<String> {
        text.match_indices(after)
            .filter_map(|(i, _)| {
                let rest = &text[i + after.len()..];
                let q = rest.chars().next()?;
                if q != '"' && q != '\'' {
                    return None;
                }
                rest[1..].split(q).next().map(str::to_string)
            })
            .collect()
    };
    scripts.extend(quoted(&html, "src="));
    // The import map's targets: `"name": "./path.js"`.
    for (i, _) in html.match_indices(".js\"") {
        let start = html[..i].rfind('"').unwrap() + 1;
        scripts.push(html[start..i + 3].to_string());
    }
    scripts.retain(|s| s.ends_with(".js") && !s.starts_with("http"));
    scripts.sort();
    scripts.dedup();
    assert!(scripts.iter().any(|s| s == "app.js"), "{scripts:?}");
    let app = api.get("/app.js").await;
    let app_text = app.body.as_str().unwrap_or("").to_string();
    for m in quoted(&app_text, "from ") {
        if m.starts_with("./") && m.ends_with(".js") {
            scripts.push(m);
        }
    }
    scripts.sort();
    scripts.dedup();
    for s in &scripts {
        let path = format!("/{}", s.trim_start_matches("./"));
        let r = api.get(&path).await;
        assert_eq!(r.status, StatusCode::OK, "{path}");
        assert!(
            r.content_type.starts_with("text/javascript")
                || r.content_type.starts_with("application/javascript"),
            "{path}: {}",
            r.content_type
        );
        assert!(!r.body.as_str().unwrap_or("").is_empty(), "{path} is empty");
    }
    eprintln!("dashboard scripts served: {scripts:?}");
    let css = api.get("/style.css").await;
    assert!(
        css.content_type.starts_with("text/css"),
        "{}",
        css.content_type
    );
    assert_eq!(
        api.get("/no/such/file.js").await.status,
        StatusCode::NOT_FOUND
    );

    // No CORS headers unless configured.
    let r = api
        .client
        .get(api.url("/api/health"))
        .header("Origin", "http://elsewhere.example")
        .send()
        .await
        .unwrap();
    assert!(r.headers().get("access-control-allow-origin").is_none());
    let cors = serve_api_with(service.handle(), None, Some("http://ui.example")).await;
    let r = cors
        .client
        .get(cors.url("/api/health"))
        .header("Origin", "http://ui.example")
        .send()
        .await
        .unwrap();
    assert_eq!(
        r.headers()
            .get("access-control-allow-origin")
            .and_then(|v| v.to_str().ok()),
        Some("http://ui.example")
    );
    service.stop().await;
}
