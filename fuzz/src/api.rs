//! `api_request`: request bodies of the API's mutating endpoints, each as bytes through the
//! API's own JSON extractor (`gcs::api::error::ApiJson`, the 400s and the field they name) into
//! the typed request, then through the service's checks (`gcs::service::checks`) on a view of
//! the plan and, when accepted, committed to that plan the way the control thread commits it,
//! so that a sequence of requests reaches blends, cancels and gain changes under way.
//!
//! Input: requests separated by a 0x00 byte (never part of JSON text); each is one byte
//! choosing the endpoint (low 2 bits: PUT /api/formation, PUT /api/reference, PUT /api/gains,
//! POST /api/transition/cancel; bit 7: the formation is engaged, so changes blend; bit 6: a
//! vehicle is flying), one byte of law time to advance first (in 0.25 s), then the body.
//!
//! Invariants: no panic; every refusal names a field; what is accepted keeps the plan finite
//! and within condition (26), `‖v̇_d + δ̈_j‖ ≤ limit`, over the whole change.

use std::future::Future;
use std::pin::pin;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll, Waker};

use axum::body::Body;
use axum::extract::{FromRequest, Request};
use gcs::api::error::{ApiError, ApiJson};
use gcs::law::{FormationGraph, Gains};
use gcs::plan::FlightPlan;
use gcs::service::checks::{self, plan_error, PlanView};
use gcs::service::handle::{
    CancelRequest, FormationRequest, GainsPatch, ReferenceRequest, ServiceError,
};
use gcs::service::Config;
use serde::de::DeserializeOwned;

const DEMO: &str = include_str!("../../config/demo.toml");

fn demo() -> Arc<Config> {
    static CFG: OnceLock<Arc<Config>> = OnceLock::new();
    CFG.get_or_init(|| Arc::new(Config::parse(DEMO).expect("config/demo.toml")))
        .clone()
}

/// The plan and the tuning as the control thread holds them.
struct State {
    plan: FlightPlan,
    gains: Gains,
    graph: FormationGraph,
    cfg: Arc<Config>,
    t_law_s: f64,
    tuning_version: u64,
}

impl State {
    fn new() -> Self {
        let cfg = demo();
        let mut plan = FlightPlan::new(
            cfg.reference.clone(),
            cfg.accel_limit_mps2(),
            cfg.graph.names().to_vec(),
            cfg.graph.offsets().to_vec(),
        )
        .expect("the demo's plan");
        plan.set_max_transition_s(cfg.max_transition_s)
            .expect("the demo's max_transition_s");
        Self {
            plan,
            gains: cfg.gains,
            graph: cfg.graph.clone(),
            cfg,
            t_law_s: 0.0,
            tuning_version: 0,
        }
    }

    fn view(&self, engaged: bool, anyone_flying: bool) -> PlanView {
        PlanView {
            plan: self.plan.clone(),
            t_law_s: self.t_law_s,
            engaged,
            anyone_flying,
            gains: self.gains,
            graph: self.graph.clone(),
            tuning_version: self.tuning_version,
            cfg: self.cfg.clone(),
        }
    }
}

pub fn api_request(data: &[u8]) {
    let mut s = State::new();
    for segment in data.split(|&b| b == 0).take(16) {
        let [op, dt, body @ ..] = segment else {
            continue;
        };
        let engaged = op & 0x80 != 0;
        if engaged {
            s.t_law_s += f64::from(*dt) * 0.25;
            s.plan.prune(s.t_law_s);
        }
        let view = s.view(engaged, op & 0x40 != 0);
        match op & 3 {
            0 => formation(&mut s, &view, body),
            1 => reference(&mut s, &view, body),
            2 => gains(&mut s, &view, body),
            _ => cancel(&mut s, &view, body),
        }
        check_plan(&s);
    }
}

/// The body through the API's extractor: the typed request, or the 400 it answers.
fn extract<T: DeserializeOwned>(body: &[u8]) -> Option<T> {
    let req = Request::builder()
        .method("PUT")
        .uri("/api/x")
        .header("content-type", "application/json")
        .body(Body::from(body.to_vec()))
        .expect("request");
    let fut = pin!(ApiJson::<T>::from_request(req, &()));
    // A body already in memory: the extractor never waits.
    let Poll::Ready(r) = fut.poll(&mut Context::from_waker(Waker::noop())) else {
        panic!("the JSON extractor waited on a body in memory");
    };
    match r {
        Ok(ApiJson(v)) => Some(v),
        Err(e) => {
            check_api_error(&e, body);
            None
        }
    }
}

fn check_api_error(e: &ApiError, body: &[u8]) {
    assert!(!e.field.trim().is_empty(), "a 400 without a field: {e:?}");
    assert!(!e.reason.trim().is_empty(), "a 400 without a reason: {e:?}");
    let _ = body;
}

fn refused(e: &ServiceError) {
    assert!(
        !e.field.trim().is_empty(),
        "a refusal without a field: {e:?}"
    );
    assert!(
        !e.reason.trim().is_empty(),
        "a refusal without a reason: {e:?}"
    );
}

fn formation(s: &mut State, view: &PlanView, body: &[u8]) {
    let Some(req) = extract::<FormationRequest>(body) else {
        return;
    };
    let names = view.graph.names().to_vec();
    // ServiceHandle::set_formation: the shape, then a preset placed on the current offsets.
    let (mut spec, preset) = match req.to_spec(&names) {
        Ok(x) => x,
        Err(e) => return refused(&e),
    };
    if let Some((preset, spacing)) = preset {
        let now = view.plan.offsets.current(view.t_law_s);
        let (offsets, assignment) = gcs::plan::preset_offsets(preset, &now, spacing);
        spec.offsets_m = Some(offsets);
        spec.assignment = Some(assignment);
    }
    let planned = match checks::plan_formation(view, &spec, view.t_law_s) {
        Ok(p) => p,
        Err(e) => return refused(&e),
    };
    // Controller::commit_formation.
    if let Some(c) = planned.offsets {
        if let Err(e) = s.plan.commit_offsets(s.t_law_s, c) {
            return refused(&plan_error(e, "transition_s"));
        }
    }
    if let Some(mut g) = planned.graph {
        g.set_offsets(s.plan.offsets.target().to_vec())
            .expect("checked offsets fit the checked graph");
        s.graph = g;
        s.tuning_version += 1;
    }
}

fn reference(s: &mut State, view: &PlanView, body: &[u8]) {
    let Some(req) = extract::<ReferenceRequest>(body) else {
        return;
    };
    match checks::plan_reference(view, &req, view.t_law_s) {
        Ok(c) => {
            if let Err(e) = s.plan.commit_reference(s.t_law_s, c) {
                refused(&plan_error(e, "reference"));
            }
        }
        Err(e) => refused(&e),
    }
}

fn gains(s: &mut State, view: &PlanView, body: &[u8]) {
    let Some(patch) = extract::<GainsPatch>(body) else {
        return;
    };
    match checks::plan_gains(view, &patch) {
        Ok(p) => {
            if let Err(e) = s.plan.set_limit(s.t_law_s, p.limit_mps2) {
                return refused(&plan_error(e, "gains"));
            }
            s.gains = p.gains;
            s.tuning_version += 1;
        }
        Err(e) => refused(&e),
    }
}

fn cancel(s: &mut State, view: &PlanView, body: &[u8]) {
    let Some(req) = extract::<CancelRequest>(body) else {
        return;
    };
    match checks::plan_cancel(view, &req, view.t_law_s) {
        Ok(p) => {
            if let Some(c) = p.formation {
                if let Err(e) = s.plan.commit_offsets(s.t_law_s, c) {
                    return refused(&plan_error(e, "what"));
                }
            }
            if let Some(c) = p.reference {
                if let Err(e) = s.plan.commit_reference(s.t_law_s, c) {
                    refused(&plan_error(e, "what"));
                }
            }
        }
        Err(e) => refused(&e),
    }
}

/// The plan from now to the end of every change under way: finite, and within (26).
fn check_plan(s: &State) {
    let t0 = s.t_law_s;
    let end = |w: Option<(f64, f64)>| w.map_or(t0, |(a, d)| a + d);
    let t1 = end(s.plan.offsets.transition(t0)).max(end(s.plan.reference.blend_window(t0)));
    let limit = s.plan.limit_mps2();
    let n = s.graph.names().len();
    const SAMPLES: usize = 64;
    for k in 0..=SAMPLES {
        let t = t0 + (t1 - t0) * k as f64 / SAMPLES as f64;
        for j in 0..n {
            let r = s.plan.vehicle_reference(j, t);
            assert!(
                [r.v, r.v_dot, r.v_ddot, r.v_dddot]
                    .iter()
                    .all(|x| x.iter().all(|c| c.is_finite())),
                "vehicle {j}'s reference is not finite at t = {t} s: {r:?}"
            );
            let a = r.v_dot.norm();
            assert!(
                a <= limit * (1.0 + 1e-6) + 1e-9,
                "vehicle {j}: ‖v̇_d + δ̈_j‖ = {a} m/s² > limit {limit} m/s² at t = {t} s"
            );
        }
    }
}
