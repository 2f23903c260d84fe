//! The model-based test of issue 15: random sequences of operator actions and faults against
//! the simulator in lockstep, with the service's invariants checked after every physics step.
//!
//! Actions: hold, resume and land of one vehicle (a landing taken back by a resume 0.5-3 s
//! later: the paper scenario has no ground) or the fleet's hold and resume; formation, reference and gains
//! changes, in and out of bounds (an out-of-bound one must be refused); cancel. Faults: stalls
//! of 0.1-3 s, a link cut and restored, loss bursts, NaN and non-unit attitude bursts, a
//! vehicle leaving OFFBOARD by itself (a pilot), a position glitch of 10 m.
//!
//! Invariants: every vehicle in the law has a neighbour in the law; no vehicle the operator or
//! a pilot took out is back in OFFBOARD before the operator resumes it; true speed and tilt
//! within the guard's bounds; at most a few events per vehicle per second; the law's state
//! finite. When the last action leaves every link up and nothing held (every fault cleared,
//! the fleet resumed), the formation re-forms: truth error under 5 cm within 60 s.
//!
//! CI runs the seeds in `CI_SEEDS`; `GCS_MODEL_SEEDS=N` runs seeds 1..=N instead and
//! `GCS_MODEL_SEED=S` only seed S. A failure prints its seed, the sequence and the last
//! events. When this test was written 26 of seeds 1-80 broke an invariant; what they found is
//! fixed (a pilot's switch within the offboard handshake, R28; a vehicle resumed tens of metres
//! from its place tipped over, now engaged with its error in `θ`; a vehicle resumed below the
//! floor held at once, now allowed back; a formation fitted outside the envelope; the law's
//! last rates flown for COM_OF_LOSS_T after a vehicle left the law) and seeds 1-400 pass
//! (`GCS_MODEL_SEEDS=400`, 26 s).

mod support;

use gcs::law::ReferenceKind;
use gcs::service::fleet::Phase;
use gcs::service::handle::{
    CancelRequest, FormationChangeSpec, GainsPatch, ReferenceRequest, VehicleAction,
};
use nalgebra::Vector3;
use support::demo_config_ephemeral;
use support::lockstep::LockstepFlight;
use vehicle_sim::faults::{Fault, Impairment};
use vehicle_sim::SimConfig;

/// Seeds run on every `./scripts/test-all`: 1-100, the 26 that failed among them included.
const CI_SEEDS: std::ops::RangeInclusive<u64> = 1..=100;
/// Actions and faults per sequence.
const STEPS: usize = 20;
const OFFBOARD: u8 = 6;
/// PX4's Hold (AUTO.LOITER), as a pilot's switch selects it.
const HOLD: (u8, u8) = (4, 3);
/// How long a command of the operator may take to show in the vehicle's mode (one command
/// round trip with retries), s.
const COMMAND_GRACE_S: f64 = 2.0;
/// Events about one vehicle within any second of a sequence.
const MAX_EVENTS_PER_S: usize = 6;
/// After a stall, or a vehicle's link cut, how long its true tilt and speed are PX4's and not
/// the service's, s: while no setpoint reaches it PX4 flies the last rate setpoint for
/// COM_OF_LOSS_T (1 s), then its failsafe's Hold levels the vehicle. Seed 21: a stall 50 ms
/// after an engagement left a 1.34 rad/s pitch setpoint flying for 1 s, 92° at the stall's
/// end; seed 112: a link cut 10 ms after one, 89.5°. Nothing the service does can prevent that
/// (docs/px4.md: COM_OF_LOSS_T).
const OPEN_LOOP_AFTER_S: f64 = 3.0;
/// The re-form after the last action: truth error, the time allowed once all fly, and how long
/// it must then stay under it.
const REFORM_M: f64 = 0.05;
const REFORM_WITHIN_S: f64 = 60.0;
const REFORM_HOLD_S: f64 = 5.0;

/// SplitMix64: small, seeded, the same on every machine.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

struct Run {
    seed: u64,
    f: LockstepFlight,
    log: Vec<String>,
    /// Per vehicle: since when (sim time) the operator or a pilot has it out of OFFBOARD,
    /// until the operator resumes it.
    out_since_s: Vec<Option<f64>>,
    max_speed_mps: f64,
    max_tilt_deg: f64,
    /// Per vehicle: a pilot's switch (sim time) no heartbeat has shown the service yet, s.
    pilot_unseen_s: Vec<Option<f64>>,
    /// Per vehicle: until when its tilt and speed are PX4's after a stall or a link cut (sim
    /// time), s.
    open_loop_until_s: Vec<f64>,
}

impl Run {
    fn new(seed: u64) -> Self {
        let mut cfg = demo_config_ephemeral();
        // A slow constant drift north: the paper's climb of 1 m/s would leave the guard's
        // altitude ceiling within a long sequence.
        cfg.reference = ReferenceKind::Constant {
            velocity_mps: [0.3, 0.0, 0.0],
        };
        let (max_speed_mps, max_tilt_deg) = (cfg.safety.max_speed_mps, cfg.safety.max_tilt_deg);
        let mut sim = SimConfig::paper(4).unwrap();
        sim.ready_delay_s = 0.2;
        sim.seed = seed;
        let mut f = LockstepFlight::new(cfg, sim);
        f.engage(5.0);
        Self {
            seed,
            f,
            log: Vec::new(),
            out_since_s: vec![None; 4],
            max_speed_mps,
            max_tilt_deg,
            open_loop_until_s: vec![f64::NEG_INFINITY; 4],
            pilot_unseen_s: vec![None; 4],
        }
    }

    fn note(&mut self, what: String) {
        let t = self.f.sim.t_s();
        self.log.push(format!("t = {t:7.2} s  {what}"));
    }

    #[track_caller]
    fn fail(&self, why: String) -> ! {
        panic!(
            "seed {} broke an invariant at t = {:.2} s: {why}\nphases {:?}, hold causes {:?}, altitudes {:.1?} m\nsequence:\n  {}\nlast events:\n  {}\n(rerun: GCS_MODEL_SEED={} cargo test --release -p gcs --test model_based)",
            self.seed,
            self.f.sim.t_s(),
            self.f.controller.phases(),
            (0..4).map(|j| self.f.controller.hold_cause(j)).collect::<Vec<_>>(),
            self.f.truth().iter().map(|t| -t.p_ned_m.z).collect::<Vec<_>>(),
            self.log.join("\n  "),
            {
                let h = self.f.events.history();
                h[h.len().saturating_sub(12)..]
                    .iter()
                    .map(|e| format!("{:.2} {:?} {:?}", e.t_s, e.vehicle, e.kind))
                    .collect::<Vec<_>>()
                    .join("\n  ")
            },
            self.seed
        )
    }

    /// Every invariant that must hold at every instant.
    fn check(&mut self) {
        self.pilot_seen();
        let c = &self.f.controller;
        let in_law = c.in_law();
        let edges = c.law().graph().edges();
        for j in 0..in_law.len() {
            if in_law[j]
                && !edges
                    .iter()
                    .any(|e| (e.a == j && in_law[e.b]) || (e.b == j && in_law[e.a]))
            {
                self.fail(format!(
                    "vehicle {j} is in the law without a neighbour in it"
                ));
            }
        }
        if !c.states().iter().all(|s| s.is_finite()) {
            self.fail("the law's state is not finite".into());
        }
        let now = self.f.sim.t_s();
        for (j, t) in self.f.truth().iter().enumerate() {
            if let Some(since) = self.out_since_s[j] {
                if now > since + COMMAND_GRACE_S && t.main_mode == OFFBOARD {
                    self.fail(format!(
                        "vehicle {j}, taken out at t = {since:.2} s, is back in OFFBOARD"
                    ));
                }
            }
            if now < self.open_loop_until_s[j] {
                continue;
            }
            let speed = t.v_ned_mps.norm();
            if speed > self.max_speed_mps {
                self.fail(format!("vehicle {j} flies at {speed:.2} m/s"));
            }
            let tilt_deg = (t.q * Vector3::z()).z.clamp(-1.0, 1.0).acos().to_degrees();
            if tilt_deg > self.max_tilt_deg {
                self.fail(format!("vehicle {j} is tilted {tilt_deg:.1}°"));
            }
        }
    }

    fn run_checked(&mut self, seconds: f64) {
        let steps = (seconds * self.f.sim.config().physics_hz).round() as u64;
        for _ in 0..steps {
            self.f.step();
            self.check();
        }
    }

    /// A pilot's switch takes a vehicle out once a heartbeat has shown it to the service: PX4
    /// sends one a second, so a switch the service's own OFFBOARD switch undoes before the next
    /// (seed 188: Hold 0.5 s before the end of a warm-up) is one nobody could have seen.
    fn pilot_seen(&mut self) {
        if self.pilot_unseen_s.iter().all(Option::is_none) {
            return;
        }
        let snap = self.f.snapshot();
        for j in 0..4 {
            let Some(at_s) = self.pilot_unseen_s[j] else {
                continue;
            };
            if snap.vehicles[j].mode == Some("HOLD") {
                self.out_since_s[j].get_or_insert(at_s);
                self.pilot_unseen_s[j] = None;
            } else if self.f.truth()[j].main_mode == OFFBOARD {
                self.pilot_unseen_s[j] = None;
                self.note(format!(
                    "vehicle {j} back in OFFBOARD before a heartbeat showed the pilot's Hold"
                ));
            }
        }
    }

    fn stall_checked(&mut self, seconds: f64) {
        self.f.stall(seconds);
        let until = self.f.sim.t_s() + OPEN_LOOP_AFTER_S;
        self.open_loop_until_s.fill(until);
        self.check();
    }

    fn resumed(&mut self, j: usize) {
        self.out_since_s[j] = None;
    }

    fn taken_out(&mut self, j: usize) {
        let now = self.f.sim.t_s();
        self.out_since_s[j].get_or_insert(now);
    }

    fn operator(&mut self, j: Option<usize>, action: VehicleAction) {
        let refused: Vec<(usize, String)> = match j {
            Some(j) => self
                .f
                .command(j, action)
                .err()
                .map(|e| vec![(j, e)])
                .unwrap_or_default(),
            None => self.f.fleet(action),
        };
        let who: Vec<usize> = j.map_or((0..4).collect(), |j| vec![j]);
        for &k in &who {
            if refused.iter().any(|(r, _)| *r == k) {
                continue;
            }
            match action {
                VehicleAction::Hold | VehicleAction::Land => self.taken_out(k),
                VehicleAction::Resume => self.resumed(k),
                VehicleAction::Start => {}
            }
        }
        self.note(format!(
            "operator {action:?} {} -> refused {refused:?}",
            j.map_or("fleet".to_string(), |j| format!("vehicle {j}"))
        ));
    }

    fn one_step(&mut self, rng: &mut Rng) {
        let j = rng.below(4);
        match rng.below(16) {
            0 => self.operator(Some(j), VehicleAction::Hold),
            1 | 2 => self.operator(Some(j), VehicleAction::Resume),
            3 => {
                // The paper scenario has no ground: a landing left alone sinks through where the
                // ground would be, into the guard's floor, and no resume brings it back (as it
                // should not). So the operator takes the landing back a little later.
                self.operator(Some(j), VehicleAction::Land);
                let d = rng.uniform(0.5, 3.0);
                self.run_checked(d);
                self.operator(Some(j), VehicleAction::Resume);
            }
            4 => self.operator(None, VehicleAction::Hold),
            5 => self.operator(None, VehicleAction::Resume),
            6 => {
                let presets = [
                    gcs::plan::presets::Preset::Line,
                    gcs::plan::presets::Preset::Square,
                    gcs::plan::presets::Preset::Wedge,
                ];
                let preset = presets[rng.below(presets.len())];
                let t = self.f.t_law_s().unwrap_or(0.0);
                let current = self.f.controller.plan().offsets.current(t);
                let offsets = gcs::plan::preset_offsets(preset, &current, Some(4.0)).0;
                let transition_s =
                    [None, Some(rng.uniform(2.0, 10.0)), Some(1e300), Some(0.01)][rng.below(4)];
                let r = self.f.controller.set_formation(FormationChangeSpec {
                    offsets_m: Some(offsets),
                    edges: None,
                    transition_s,
                    force: false,
                    assignment: None,
                });
                if transition_s == Some(1e300) && r.is_ok() {
                    self.fail("a formation transition of 1e300 s was accepted".into());
                }
                self.note(format!(
                    "formation {preset:?} in {transition_s:?} s -> {:?}",
                    r.map(|a| a.transition_s).map_err(|e| e.reason)
                ));
            }
            7 => {
                let absurd = rng.below(3) == 0;
                let v = if absurd {
                    [100.0, 0.0, 0.0]
                } else {
                    [
                        rng.uniform(-0.5, 0.5),
                        rng.uniform(-0.5, 0.5),
                        // Level or climbing: a long descent meets the guard's floor (as it should).
                        rng.uniform(-0.2, 0.0),
                    ]
                };
                let r = self.f.controller.set_reference(ReferenceRequest {
                    reference: ReferenceKind::Constant { velocity_mps: v },
                    transition_s: None,
                });
                if absurd && r.is_ok() {
                    self.fail("a reference of 100 m/s was accepted".into());
                }
                self.note(format!(
                    "reference {v:.2?} -> {:?}",
                    r.map(|a| a.transition_s).map_err(|e| e.reason)
                ));
            }
            8 => {
                let absurd = rng.below(2) == 0;
                let l_p = if absurd { 1e6 } else { rng.uniform(0.5, 1.5) };
                let r = self.f.controller.set_gains(GainsPatch {
                    l_p: Some(l_p),
                    ..GainsPatch::default()
                });
                if absurd && r.is_ok() {
                    self.fail("l_p = 1e6 was accepted".into());
                }
                self.note(format!(
                    "gains l_p = {l_p} -> {:?}",
                    r.map(|_| ()).map_err(|e| e.reason)
                ));
            }
            9 => {
                let r = self.f.controller.cancel_transition(CancelRequest {
                    what: None,
                    mode: None,
                });
                self.note(format!(
                    "cancel -> {:?}",
                    r.map(|_| ()).map_err(|e| e.reason)
                ));
            }
            10 => {
                let s = rng.uniform(0.1, 3.0);
                self.note(format!("stall {s:.2} s"));
                self.stall_checked(s);
            }
            11 => {
                let d = rng.uniform(0.5, 3.0);
                self.note(format!("link of vehicle {j} cut for {d:.2} s"));
                let until = self.f.sim.t_s() + d + OPEN_LOOP_AFTER_S;
                self.open_loop_until_s[j] = self.open_loop_until_s[j].max(until);
                self.f
                    .sim
                    .inject(Fault::LinkCut {
                        vehicle: j,
                        duration_s: Some(d),
                    })
                    .unwrap();
            }
            12 => {
                let d = rng.uniform(0.5, 3.0);
                let lossy = Impairment {
                    loss: 0.4,
                    ..Impairment::default()
                };
                self.note(format!("40 % loss both ways for {d:.2} s"));
                self.f
                    .sim
                    .inject(Fault::Impair {
                        uplink: lossy,
                        downlink: lossy,
                    })
                    .unwrap();
                self.run_checked(d);
                self.f
                    .sim
                    .inject(Fault::Impair {
                        uplink: Impairment::default(),
                        downlink: Impairment::default(),
                    })
                    .unwrap();
            }
            13 => {
                let d = rng.uniform(0.1, 1.5);
                if rng.below(2) == 0 {
                    self.note(format!("NaN attitude from vehicle {j} for {d:.2} s"));
                    self.f
                        .sim
                        .inject(Fault::NanAttitude {
                            vehicle: j,
                            duration_s: d,
                        })
                        .unwrap();
                } else {
                    self.note(format!("non-unit attitude from vehicle {j} for {d:.2} s"));
                    self.f.downlink.non_unit_until_s[j] = self.f.sim.t_s() + d;
                }
            }
            14 => {
                // A switch to the mode it is already in (a held vehicle, one warming up
                // for a resume) is no change anyone can see: only a visible one takes it out.
                let t = &self.f.truth()[j];
                let visible = (t.main_mode, t.sub_mode) != HOLD;
                self.note(format!(
                    "a pilot switches vehicle {j} to Hold{}",
                    if visible {
                        ""
                    } else {
                        " (it is in Hold already)"
                    }
                ));
                self.f.pilot_mode(j, HOLD.0, HOLD.1);
                if visible {
                    self.pilot_unseen_s[j] = Some(self.f.sim.t_s());
                }
            }
            _ => {
                let d = rng.uniform(0.3, 2.0);
                self.note(format!(
                    "vehicle {j}'s position jumps 10 m north for {d:.2} s"
                ));
                self.f.downlink.position_jump_m[j] = Vector3::new(10.0, 0.0, 0.0);
                self.run_checked(d);
                self.f.downlink.position_jump_m[j] = Vector3::zeros();
            }
        }
        let d = rng.uniform(0.5, 4.0);
        self.run_checked(d);
    }

    /// Every fault cleared, the fleet resumed: it must re-form.
    fn finish(&mut self) {
        for j in 0..4 {
            let _ = self.f.sim.inject(Fault::LinkRestore { vehicle: j });
            self.f.downlink.position_jump_m[j] = Vector3::zeros();
            self.f.downlink.non_unit_until_s[j] = f64::NEG_INFINITY;
        }
        self.f
            .sim
            .inject(Fault::Impair {
                uplink: Impairment::default(),
                downlink: Impairment::default(),
            })
            .unwrap();
        self.run_checked(3.0);
        self.operator(None, VehicleAction::Resume);
        let until = self.f.sim.t_s() + 30.0;
        let mut asked_again = false;
        while !self
            .f
            .controller
            .phases()
            .iter()
            .all(|p| *p == Phase::Flying)
        {
            if self.f.sim.t_s() > until {
                self.fail("the fleet does not fly again within 30 s of the resume".into());
            }
            // A vehicle whose own failsafe switched it (Hold to Land after an offboard loss)
            // while the resume took it into OFFBOARD is held for the pilot (R28), as a
            // pilot's switch would be: the operator, told so, resumes it once more.
            let retook = (0..4).any(|j| {
                self.f.controller.hold_cause(j) == Some(gcs::service::machine::HoldCause::Pilot)
            });
            if retook && !asked_again && self.f.sim.t_s() > until - 25.0 {
                asked_again = true;
                self.operator(None, VehicleAction::Resume);
            }
            self.run_checked(0.1);
        }
        let all_fly_s = self.f.sim.t_s();
        self.note("every vehicle flies".into());
        // Re-formed: under REFORM_M for REFORM_HOLD_S without a break, starting within
        // REFORM_WITHIN_S of every vehicle flying.
        let mut below_since_s: Option<f64> = None;
        let reformed_s = loop {
            self.run_checked(0.1);
            let now = self.f.sim.t_s();
            if self.f.formation_error_m() < REFORM_M {
                let since = *below_since_s.get_or_insert(now);
                if now - since >= REFORM_HOLD_S {
                    break since - all_fly_s;
                }
            } else {
                below_since_s = None;
                if now > all_fly_s + REFORM_WITHIN_S {
                    self.fail(format!(
                        "no re-form: truth error {:.3} m {REFORM_WITHIN_S} s after every vehicle flies",
                        self.f.formation_error_m()
                    ));
                }
            }
        };
        let busiest = self.f.busiest_second();
        if busiest > MAX_EVENTS_PER_S {
            self.fail(format!(
                "{busiest} events about one vehicle within one second"
            ));
        }
        eprintln!(
            "seed {}: {STEPS} steps, re-formed to {REFORM_M} m {:.1} s after every vehicle flew again (and stayed {REFORM_HOLD_S} s); busiest second {busiest} events",
            self.seed,
            reformed_s
        );
    }
}

fn seeds() -> Vec<u64> {
    if let Some(s) = std::env::var("GCS_MODEL_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        return vec![s];
    }
    match std::env::var("GCS_MODEL_SEEDS")
        .ok()
        .and_then(|s| s.parse::<u64>().ok())
    {
        Some(n) => (1..=n).collect(),
        None => CI_SEEDS.collect(),
    }
}

#[test]
fn random_operator_actions_and_faults_never_break_an_invariant_and_the_fleet_reforms() {
    for seed in seeds() {
        let mut rng = Rng(seed);
        let mut run = Run::new(seed);
        run.run_checked(10.0);
        for _ in 0..STEPS {
            run.one_step(&mut rng);
        }
        run.finish();
    }
}
