//! Issue 15's bounded requests, over the API against the paper scenario on vehicle-sim (UDP):
//! gains and edge weights beyond the law's discrete-time stability at `rate_hz` refused naming
//! the one at fault and the bound; a transition too long refused, one under way cancelled; a
//! preset that changes nothing answered so; a stream of reference changes during blends never
//! holding up the control tick. Each names the finding it guards against; each fails on
//! `2fcdaa8`.

#[path = "support/api.rs"]
mod api_support;
mod support;

use std::time::Duration;

use api_support::*;
use serde_json::json;
use support::{demo_config_ephemeral, start};

fn kinds(events: &[serde_json::Value], kind: &str) -> usize {
    events.iter().filter(|e| e["kind"] == kind).count()
}

/// "Gains and edge weights up to 1e6 are accepted in flight with no link to the control rate":
/// `l_p = 1e6` put every vehicle in law_error, an edge `k = 1e6` flew the formation 60 m apart.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gains_and_edges_beyond_the_laws_stability_at_the_rate_are_refused_naming_them() {
    let f = start(demo_config_ephemeral(), |_| {}).await;
    let api = serve_api(f.handle.clone(), None).await;
    api.until_all_flying().await;
    let before = api.settings().await;
    let r = api.put("/api/gains", &json!({"l_p": 1e6})).await;
    let (field, reason) = assert_error(&r, 422, "l_p = 1e6");
    assert_eq!(field, "gains.l_p");
    assert!(
        reason.contains("50 Hz") && reason.contains("largest value"),
        "{reason}"
    );
    let edges = json!([
        {"a": "uav1", "b": "uav2", "k": 1e6},
        {"a": "uav1", "b": "uav3", "k": 3.0},
        {"a": "uav2", "b": "uav3", "k": 3.0},
        {"a": "uav2", "b": "uav4", "k": 3.0}
    ]);
    let r = api.put("/api/formation", &json!({"edges": edges})).await;
    let (field, reason) = assert_error(&r, 422, "edge k = 1e6");
    assert_eq!(field, "edges.uav1-uav2");
    assert!(reason.contains("50 Hz"), "{reason}");
    api.assert_unchanged(&before, "refused tuning").await;
    // Within the bound the same changes go through.
    let r = api.put("/api/gains", &json!({"l_p": 9.0})).await;
    assert_eq!(r.status, 200, "{:?}", r.body);
    tokio::time::sleep(Duration::from_secs(3)).await;
    let s = api.get_ok("/api/state").await;
    assert!(
        s["vehicles"]
            .as_array()
            .unwrap()
            .iter()
            .all(|v| v["phase"] == "flying"),
        "{s}"
    );
    f.service.stop().await;
}

/// "`transition_s` has no upper bound": 1e300 was accepted and then every change refused, even
/// with `force`, with no way to cancel.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_transition_too_long_is_refused_and_one_under_way_can_be_cancelled() {
    let f = start(demo_config_ephemeral(), |_| {}).await;
    let api = serve_api(f.handle.clone(), None).await;
    api.until_all_flying().await;
    let r = api
        .put(
            "/api/formation",
            &json!({"preset": "line", "transition_s": 1e300}),
        )
        .await;
    let (field, reason) = assert_error(&r, 422, "transition_s = 1e300");
    assert_eq!(field, "transition_s");
    assert!(reason.contains("600"), "{reason}");
    let r = api
        .put(
            "/api/formation",
            &json!({"preset": "line", "spacing_m": 3.0, "transition_s": 120.0}),
        )
        .await;
    assert_eq!(r.status, 200, "{:?}", r.body);
    let since = api.last_event_id().await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let fm = api.get_ok("/api/formation").await;
    assert!(fm["transition"].is_object(), "{fm}");
    // Another change is refused while it runs, as before; the cancel is not.
    let r = api
        .put("/api/formation", &json!({"preset": "square"}))
        .await;
    assert_error(&r, 409, "a change during the transition");
    let r = api
        .raw(
            reqwest::Method::POST,
            "/api/transition/cancel",
            Some((br#"{"mode": "hold"}"#.to_vec(), "application/json")),
            None,
        )
        .await;
    assert_eq!(r.status, 200, "{:?}", r.body);
    let d = r.body["formation"]["transition_s"].as_f64().unwrap();
    assert!(d >= 1.0 && d < 30.0, "cancel over {d} s");
    assert!(r.body["reference"].is_null());
    tokio::time::sleep(Duration::from_secs_f64(d + 1.5)).await;
    let fm = api.get_ok("/api/formation").await;
    assert!(
        fm["transition"].is_null(),
        "still moving after the cancel: {fm}"
    );
    let events = api.events_since(since).await;
    assert_eq!(kinds(&events, "formation_changed"), 1, "{events:?}");
    let r = api
        .raw(
            reqwest::Method::POST,
            "/api/transition/cancel",
            Some((b"{}".to_vec(), "application/json")),
            None,
        )
        .await;
    let (field, _) = assert_error(&r, 409, "nothing to cancel");
    assert_eq!(field, "what");
    let r = api
        .put(
            "/api/formation",
            &json!({"preset": "square", "spacing_m": 4.0}),
        )
        .await;
    assert_eq!(r.status, 200, "changes go through again: {:?}", r.body);
    f.service.stop().await;
}

/// "A preset that changes nothing answers so and starts no blend".
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_preset_that_changes_nothing_says_so_and_starts_nothing() {
    let f = start(demo_config_ephemeral(), |_| {}).await;
    let api = serve_api(f.handle.clone(), None).await;
    api.until_all_flying().await;
    // The configured square is 4 m on a side: the square preset at 4 m is the same.
    let since = api.last_event_id().await;
    let r = api
        .put(
            "/api/formation",
            &json!({"preset": "square", "spacing_m": 4.0}),
        )
        .await;
    assert_eq!(r.status, 200, "{:?}", r.body);
    assert_eq!(r.body["unchanged"], true, "{:?}", r.body);
    assert_eq!(r.body["transition_s"], 0.0);
    assert!(api.get_ok("/api/formation").await["transition"].is_null());
    assert_eq!(
        kinds(&api.events_since(since).await, "formation_changed"),
        0
    );
    f.service.stop().await;
}

/// "Reference requests nest": each PUT during a blend wrapped the previous one, a request cost
/// 575 ms of the control task at depth 130, and from about 110 every request caused a stall.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_of_reference_changes_during_blends_never_holds_up_the_tick() {
    let f = start(demo_config_ephemeral(), |_| {}).await;
    let api = serve_api(f.handle.clone(), None).await;
    api.until_all_flying().await;
    let since = api.last_event_id().await;
    let mut accepted = 0;
    for k in 0..150 {
        let v = if k % 2 == 0 { 0.3 } else { -0.3 };
        let r = api
            .put(
                "/api/reference",
                &json!({"reference": {"kind": "constant", "velocity_mps": [v, 0.0, 0.0]}, "transition_s": 3.0}),
            )
            .await;
        match r.status.as_u16() {
            200 => accepted += 1,
            // Refusals name their reason (a change of mind that would break (26)).
            _ => {
                assert_error(&r, r.status.as_u16(), "a reference change");
            }
        }
        tokio::time::sleep(Duration::from_millis(40)).await;
    }
    eprintln!("150 reference changes 40 ms apart during blends: {accepted} accepted");
    assert!(accepted >= 100, "{accepted}");
    let events = api.events_since(since).await;
    assert_eq!(kinds(&events, "stall"), 0, "the tick was held up");
    let s = api.get_ok("/api/state").await;
    assert!(
        s["vehicles"]
            .as_array()
            .unwrap()
            .iter()
            .all(|v| v["phase"] == "flying"),
        "{s}"
    );
    f.service.stop().await;
}
