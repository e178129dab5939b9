//! Every plan-policy decision is charged in the frame's theoretical compute latency (the
//! paper's latency table has a row for its scheduler LLM): a fixed charge exactly, a measured
//! one at the decision's wall time, an asynchronous policy at its round trip, on the frame its
//! answer arrives; the FPS calculator's window and prediction see it, and the zero-shot policy
//! budgets for it.

use std::time::{Duration, Instant};

use crate::common::{fixture, frames};
use drivingagent_scheduler::fps::predicted_frame_ms;
use drivingagent_scheduler::log::Summary;
use drivingagent_scheduler::policy::{AllOn, PlanPolicy, PolicyContext, PolicyStats, Reply, ZeroShot};
use drivingagent_scheduler::{FrameRecord, InProcess, PolicyCharge, Scheduler, Settings};
use drivingagent_schemas::SchedulePlan;

fn settings(f: &crate::common::Fixture, charge: PolicyCharge) -> Settings {
    let mut s = Settings::from_stack(&f.stack.stack.value.scheduler);
    s.policy_charge = charge;
    s.min_plan_interval_ns = 0; // ask whenever the plan is stale
    s.max_plan_age_intervals = 0; // …which is every frame the budget allows
    s
}

/// The profiles' defaults, made now.
fn plan(cx: &PolicyContext) -> SchedulePlan {
    SchedulePlan {
        made_at_ns: cx.now_ns,
        effective_from_ns: cx.now_ns + 1,
        fps_requirement: None,
        tools: Vec::new(),
        rationale: None,
    }
}

/// A policy that takes `think` to answer.
struct Slow {
    think: Duration,
}

impl PlanPolicy for Slow {
    fn name(&self) -> &'static str {
        "slow"
    }
    fn request(&mut self, cx: &PolicyContext) -> Reply {
        std::thread::sleep(self.think);
        Reply::Plan(plan(cx))
    }
    fn stats(&self) -> PolicyStats {
        PolicyStats::default()
    }
    fn fork(&self) -> Option<Box<dyn PlanPolicy>> {
        None
    }
}

/// Answers through `poll`, `delay` after each request.
struct Remote {
    asked: Option<(Instant, SchedulePlan)>,
    delay: Duration,
}

impl PlanPolicy for Remote {
    fn name(&self) -> &'static str {
        "remote"
    }
    fn request(&mut self, cx: &PolicyContext) -> Reply {
        self.asked = Some((Instant::now(), plan(cx)));
        Reply::Pending
    }
    fn poll(&mut self) -> Option<Result<SchedulePlan, String>> {
        match &self.asked {
            Some((at, _)) if at.elapsed() >= self.delay => self.asked.take().map(|(_, p)| Ok(p)),
            _ => None,
        }
    }
    fn stats(&self) -> PolicyStats {
        PolicyStats::default()
    }
    fn fork(&self) -> Option<Box<dyn PlanPolicy>> {
        None
    }
}

fn run(sched: &mut Scheduler, n: usize, pause: Duration) -> (Vec<FrameRecord>, Summary) {
    let f = fixture();
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let mut rec = sched.record();
    let mut sum = Summary::new(&sched.g);
    let mut out = Vec::new();
    for fr in frames(n, n) {
        sched.step(&mut exec, &fr, &mut rec);
        sum.add(&rec, None);
        out.push(rec.clone());
        std::thread::sleep(pause);
    }
    (out, sum)
}

#[test]
fn a_fixed_charge_adds_exactly_its_ms_per_decision_and_the_fps_calculator_sees_it() {
    let f = fixture();
    let fixed = |charge| Scheduler::new(f.graph.clone(), settings(&f, charge), Box::new(AllOn));
    let (mut free, mut charged) = (fixed(PolicyCharge::Fixed(0.0)), fixed(PolicyCharge::Fixed(40.0)));
    let (a, sa) = run(&mut free, 40, Duration::ZERO);
    let (b, sb) = run(&mut charged, 40, Duration::ZERO);
    assert!(sb.policy_calls >= 10, "the policy was asked {} times", sb.policy_calls);
    assert_eq!(sb.policy_ms, 40.0 * sb.policy_calls as f64);
    assert_eq!(sa.policy_ms, 0.0);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.outcome, y.outcome, "the same plan runs the same tools");
        assert_eq!(y.policy_ms, 40.0 * y.policy_calls as f64, "frame {}", y.frame_id);
        assert!((y.theoretical_ms - x.theoretical_ms - y.policy_ms).abs() < 1e-9, "frame {}", y.frame_id);
    }
    let total = |s: &Summary| s.frame_ms.iter().sum::<f64>();
    assert!((total(&sb) - total(&sa) - sb.policy_ms).abs() < 1e-6);
    assert!(sb.avg_fps() < sa.avg_fps());
    // The calculator's achieved rate includes the decisions of its window (asked after the
    // feedback of their frame, so seen from the next frame on).
    let (last_a, last_b) = (a.last().unwrap(), b.last().unwrap());
    assert!(last_b.window_fps < last_a.window_fps, "{} vs {}", last_b.window_fps, last_a.window_fps);
    // The prediction counts the decisions' cost per frame so far beside the plan's tools.
    let per_frame = charged.state.bank.long.policy_ms_per_frame;
    assert!(per_frame > 0.0 && free.state.bank.long.policy_ms_per_frame == 0.0);
    let tools_ms = 1000.0 / last_a.predicted_fps;
    assert!((last_b.predicted_fps - 1000.0 / (tools_ms + per_frame)).abs() < 1e-9);
}

#[test]
fn zero_shot_leaves_its_own_cost_out_of_the_tools_budget() {
    let f = fixture();
    let zero_shot = |charge| {
        let mut st = Settings::from_stack(&f.stack.stack.value.scheduler);
        st.policy_charge = charge;
        st.fps_requirement = 4.0; // 250 ms a frame
        Scheduler::new(f.graph.clone(), st, Box::new(ZeroShot::default()))
    };
    let (mut free, mut charged) = (zero_shot(PolicyCharge::Fixed(0.0)), zero_shot(PolicyCharge::Fixed(300.0)));
    let (_, sa) = run(&mut free, 60, Duration::ZERO);
    let (_, sb) = run(&mut charged, 60, Duration::ZERO);
    assert!(sb.policy_calls >= 2);
    let tools_ms = |s: &Scheduler| predicted_frame_ms(&s.g, &s.state.bank.long.active.actions);
    let per_frame = charged.state.bank.long.policy_ms_per_frame;
    assert!(per_frame > 10.0, "{per_frame}");
    assert!(
        tools_ms(&charged) < tools_ms(&free),
        "a plan with {:.1} ms of tools a frame when its decisions take {per_frame:.1} ms a frame (free: {:.1})",
        tools_ms(&charged),
        tools_ms(&free)
    );
    // Closer to the requirement than the same plans would be with the decisions on top.
    assert!(sb.avg_fps() > 1000.0 / (1000.0 / sa.avg_fps() + per_frame), "{} vs {}", sb.avg_fps(), sa.avg_fps());
}

#[test]
fn a_measured_charge_is_the_decisions_wall_time() {
    let f = fixture();
    let slow = Slow { think: Duration::from_millis(3) };
    let mut s = Scheduler::new(f.graph.clone(), settings(&f, PolicyCharge::Measured), Box::new(slow));
    let (recs, sum) = run(&mut s, 12, Duration::ZERO);
    assert!(sum.policy_calls >= 3);
    for r in recs.iter().filter(|r| r.policy_called()) {
        assert!(r.policy_ms >= 3.0, "frame {}: charged {} ms for a 3 ms decision", r.frame_id, r.policy_ms);
        assert!((r.policy_wall_us / 1e3 - r.policy_ms).abs() < 1e-9, "measured: charge = wall time");
        assert!(r.measured_ms >= r.policy_ms, "the wall time is in the measured compute too");
    }
    assert!(recs.iter().filter(|r| !r.policy_called()).all(|r| r.policy_ms == 0.0));
    assert!(sum.policy_ms_per_call() >= 3.0);
}

#[test]
fn an_asynchronous_policy_is_charged_its_round_trip_when_the_answer_arrives() {
    let f = fixture();
    let remote = Remote { asked: None, delay: Duration::from_millis(15) };
    let mut s = Scheduler::new(f.graph.clone(), settings(&f, PolicyCharge::Measured), Box::new(remote));
    let (recs, sum) = run(&mut s, 30, Duration::from_millis(2));
    let answered: Vec<&FrameRecord> = recs.iter().filter(|r| r.policy_ms > 0.0).collect();
    assert!(answered.len() >= 2, "{} answers", answered.len());
    for r in &answered {
        assert!(r.policy_ms >= 15.0, "frame {}: a 15 ms round trip charged {} ms", r.frame_id, r.policy_ms);
        // Charged where the answer came, not where it was asked (frames apart here).
        assert!(!r.policy_called(), "frame {}: a request's frame was charged", r.frame_id);
    }
    assert!((answered.iter().map(|r| r.policy_ms).sum::<f64>() - sum.policy_ms).abs() < 1e-9);
    // A fixed charge replaces the round trip.
    let remote = Remote { asked: None, delay: Duration::from_millis(15) };
    let mut s = Scheduler::new(f.graph.clone(), settings(&f, PolicyCharge::Fixed(651.45)), Box::new(remote));
    let (recs, _) = run(&mut s, 30, Duration::from_millis(2));
    let charged: Vec<f64> = recs.iter().map(|r| r.policy_ms).filter(|&ms| ms > 0.0).collect();
    assert!(!charged.is_empty() && charged.iter().all(|&ms| ms == 651.45), "{charged:?}");
}

#[test]
fn an_installed_plan_is_the_decision_the_policy_is_not_asked_again_at_once() {
    let f = fixture();
    let mut st = Settings::from_stack(&f.stack.stack.value.scheduler);
    st.policy_charge = PolicyCharge::Fixed(651.45);
    st.min_plan_interval_ns = 10_000_000_000; // 10 s of event time
    let mut s = Scheduler::new(f.graph.clone(), st, Box::new(AllOn));
    let stream = frames(6, 6);
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let mut rec = s.record();
    s.step(&mut exec, &stream[0], &mut rec);
    let actions = s.state.bank.long.active.actions.clone();
    drivingagent_scheduler::oracle::install(&mut s, &actions, stream[1].event_time_ns);
    for fr in &stream[1..] {
        s.step(&mut exec, fr, &mut rec);
        assert_eq!(rec.policy_calls, 0, "frame {}: asked again right after an install", fr.frame_id);
        assert_eq!(rec.policy_ms, 0.0);
    }
}

/// A decision's time is the policy's, not the scheduler's: neither the first frame's initial
/// plan (asked in `activate_plan`, before the control output) nor a renewal (after it) is in
/// the frame's overhead, and the overhead by phase leaves each out of its phase; each decision
/// is a span of the frame's trace.
#[test]
fn the_overhead_leaves_every_decision_out_the_first_frames_too() {
    let f = fixture();
    let think = Duration::from_millis(3);
    let mut s = Scheduler::new(f.graph.clone(), settings(&f, PolicyCharge::Measured), Box::new(Slow { think }));
    let (recs, sum) = run(&mut s, 12, Duration::ZERO);
    assert!(sum.policy_calls >= 3);
    assert!(recs[0].policy_called(), "the initial plan is asked on the first frame");
    let think_ns = think.as_nanos() as u64;
    for r in &recs {
        assert_eq!(r.trace.policy_calls.len(), r.policy_calls as usize, "frame {}: a span per decision", r.frame_id);
        assert!(r.trace.policy_calls.iter().all(|&(a, b)| b - a >= think_ns), "frame {}", r.frame_id);
        assert!(
            r.overhead_ns < think_ns,
            "frame {}: overhead {} µs holds a {} ms decision",
            r.frame_id,
            r.overhead_ns / 1000,
            think.as_millis()
        );
        let split = r.trace.phase_overhead_ns(r.overhead_ns);
        assert!(split.iter().all(|&ns| ns < think_ns), "frame {}: {split:?}", r.frame_id);
        assert_eq!(split.iter().sum::<u64>(), r.overhead_ns, "frame {}: the phases and the rest add up", r.frame_id);
    }
    // The control path still waits for the first frame's plan (it governs that frame).
    assert!(recs[0].control_path_ns >= think_ns);
}

/// timing.csv carries the overhead by phase, a column per phase of `Scheduler::step` and the
/// rest, adding up to `overhead_us` (to its rounding); the decision's 3 ms is in none of them.
#[test]
fn timing_csv_has_the_overhead_by_phase() {
    let f = fixture();
    let mut s = Scheduler::new(
        f.graph.clone(),
        settings(&f, PolicyCharge::Measured),
        Box::new(Slow { think: Duration::from_millis(3) }),
    );
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let timing = crate::common::Shared::default();
    let mut log =
        drivingagent_scheduler::log::FrameLog::new(&f.graph, Box::new(std::io::sink()), Box::new(timing.clone()))
            .unwrap();
    let mut rec = s.record();
    for fr in frames(8, 8) {
        s.step(&mut exec, &fr, &mut rec);
        log.write(&f.graph, &rec, None).unwrap();
    }
    log.flush().unwrap();
    let text = timing.text();
    let mut rd = csv::Reader::from_reader(text.as_bytes());
    let header: Vec<String> = rd.headers().unwrap().iter().map(String::from).collect();
    let phases: Vec<String> = drivingagent_scheduler::trace::PHASES
        .iter()
        .map(|p| format!("{p}_us"))
        .chain(["outside_phases_us".to_string()])
        .collect();
    assert!(header.ends_with(&phases), "{header:?}");
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let (over, first) = (col("overhead_us"), col(&phases[0]));
    let rows: Vec<csv::StringRecord> = rd.records().map(|r| r.unwrap()).collect();
    assert_eq!(rows.len(), 8);
    for r in &rows {
        let v = |i: usize| r[i].parse::<f64>().unwrap();
        let sum: f64 = (first..first + phases.len()).map(v).sum();
        assert!((sum - v(over)).abs() <= 0.01 * phases.len() as f64, "{r:?}: the phases add up to {sum}");
        assert!(v(over) < 3000.0, "{r:?}: the decision is not overhead");
    }
}
