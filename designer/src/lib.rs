//! The design agent (paper §3.1): from a stack's white-box interface to admitted, schedulable
//! agent tools. Each step is its own module:
//!
//! 1. [`space`] — architecture comprehension: blueprint, profiles and the ONNX models' real I/O
//!    into a typed design space; [`recipe`] — the registered supervision recipes.
//! 2. [`gap`] — capabilities that exist but do not reach the planner, ranked with evidence from
//!    the base stack's per-frame failures on the frames each recipe targets, and the history.
//! 3. Spec first — a [`drivingagent_schemas::DesignSpec`] per candidate, before its module.
//! 4. [`generate`] — the built-in generator (a typed family grammar of residual adapters);
//!    [`llm`] — the same grammar chosen by a chat model, through a [`llm::Chat`] the caller gives.
//! 5. [`verify`] — module against spec and spec against space; violations are repair signals.
//! 6. [`train`] — the candidate attached to its frozen host, a probe, then the full run.
//! 7. [`gate`] — admission on `val` with a paired scene-bootstrap interval and budgets.
//! 8. [`export`] — ONNX, a complete profile, the rebound host and a new stack that validates.
//!
//! [`design`] runs them end to end, writes the [`log`] as it goes and resumes from it. It reads
//! the host models from the stack's own ONNX files (never from training code), so it works on
//! any stack built with the project's model toolchain. Deterministic given the seed (with the
//! LLM generator: given the seed and the model's answers, which the log records).

pub mod closed;
pub mod eval;
pub mod export;
pub mod gap;
pub mod gate;
pub mod generate;
pub mod llm;
pub mod log;
pub mod recipe;
pub mod space;
pub mod train;
pub mod verify;

use std::path::{Path, PathBuf};
use std::time::Instant;

use drivingagent_nn::train::TrainConfig;
use drivingagent_world::scene::{Slice, Split, VAL_SCENES, scene};
use serde::Serialize;
use serde_json::json;

use crate::eval::{Evaluator, FrameMetrics, Model, collect, metrics_of};
use crate::gap::Gap;
use crate::gate::Verdict;
use crate::generate::{Builtin, Generator};
use crate::log::DesignLog;
use crate::verify::RepairSignal;

#[derive(Debug, thiserror::Error)]
pub enum DesignError {
    #[error("stack: {0}")]
    Stack(String),
    #[error("model: {0}")]
    Model(String),
    #[error("{0}")]
    Io(String),
    #[error("export: {0}")]
    Export(String),
    #[error("no gap `{wanted}` in this stack; its gaps: {available}")]
    NoSuchGap { wanted: String, available: String },
    #[error("latency probe: {0}")]
    Latency(String),
    /// The LLM generator could not ask its model at all (first round of a gap): nothing can be
    /// designed without it, so the run stops here (the log keeps what was done).
    #[error("gap `{gap}`: {source}")]
    Generator {
        gap: String,
        #[source]
        source: generate::GenerateError,
    },
}

/// How much world and training: `smoke` for tests, `quick` for CI, `full` for the figures.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum DesignSize {
    Smoke,
    Quick,
    Full,
}

/// Scene counts and training steps of a size.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Budget {
    pub train_scenes: usize,
    /// Extra train-split scenes with a forced long-tail hazard.
    pub train_longtail_scenes: usize,
    pub val_scenes: usize,
    /// Extra val-split scenes (indices after the 150 of `val`) with a forced hazard: the
    /// long-tail slice, so that hazard frames are not too rare to measure.
    pub val_longtail_scenes: usize,
    /// Extra scenes of each split whose instruction changes to one the expert obeys (the
    /// instruction slice, `scene_with_instruction`): in `train` and `val` no instruction asks
    /// for anything, so there would be nothing to follow.
    pub train_instruction_scenes: usize,
    pub val_instruction_scenes: usize,
    pub probe_steps: usize,
    pub full_steps: usize,
}

impl DesignSize {
    pub fn budget(self) -> Budget {
        match self {
            DesignSize::Smoke => Budget {
                train_scenes: 2,
                train_longtail_scenes: 1,
                val_scenes: 2,
                val_longtail_scenes: 2,
                train_instruction_scenes: 1,
                val_instruction_scenes: 2,
                probe_steps: 4,
                full_steps: 8,
            },
            DesignSize::Quick => Budget {
                train_scenes: 20,
                train_longtail_scenes: 10,
                val_scenes: 30,
                val_longtail_scenes: 30,
                train_instruction_scenes: 10,
                val_instruction_scenes: 30,
                probe_steps: 40,
                full_steps: 300,
            },
            DesignSize::Full => Budget {
                train_scenes: 600,
                train_longtail_scenes: 150,
                val_scenes: VAL_SCENES,
                val_longtail_scenes: 150,
                train_instruction_scenes: 150,
                val_instruction_scenes: 150,
                probe_steps: 150,
                full_steps: 4500,
            },
        }
    }
}

/// The adapters' learning rate (AdamW, warm-up + cosine). A tenth of the hosts': an adapter
/// starts as the identity on a trained host, and at the hosts' 3e-3 its first steps moved the
/// feature far enough to raise the held-out loss (every probe failed on the quick world).
pub const ADAPTER_LR: f64 = 3e-4;

/// How much the probe's held-out loss may rise and the candidate still go on to full training.
/// An adapter starts as the identity on a host already trained on these losses, so the summed
/// loss barely moves (on the full world a good adapter lowers it by about 1 %) and a short
/// probe's noise is of the same size: the probe screens out divergence and real harm, the gate
/// judges the targeted metric.
pub const PROBE_TOLERANCE: f64 = 0.01;

/// Scene ids of the long-tail slice start here (the bootstrap resamples by scene id, and the
/// general-split figures leave these scenes out).
const LONGTAIL_SCENE_ID: usize = 1_000_000;
/// Scene ids of the instruction slice start here.
const INSTRUCTION_SCENE_ID: usize = 2_000_000;

/// Measures a model's latency (the runner passes one over ONNX Runtime; the designer itself
/// does not run ONNX Runtime).
pub trait LatencyProbe {
    /// Median latency (ms) of one call with batch 1.
    fn median_ms(&self, model: &Path) -> Result<f64, String>;
}

#[derive(Clone, Debug)]
pub struct DesignOptions {
    pub stack: PathBuf,
    pub out: PathBuf,
    /// Gaps to design for (by name, field, tag or recipe); empty: every measurable gap.
    pub gaps: Vec<String>,
    pub size: DesignSize,
    pub seed: u64,
    /// Design rounds per gap (generation → verification → training → gate).
    pub rounds: usize,
    pub progress: bool,
    /// The training cache (weights keyed by model, data and configuration).
    pub cache: PathBuf,
}

#[derive(Clone, Debug, Serialize)]
pub struct CandidateRecord {
    pub candidate: String,
    pub gap: String,
    pub family: String,
    pub round: usize,
    /// Where it stopped: `verify`, `probe`, `gate` or `admitted`.
    pub stage: String,
    pub admitted: bool,
    pub reasons: Vec<String>,
    pub verdict: Option<Verdict>,
    pub stack: Option<PathBuf>,
    /// Whether this record was read back from an earlier run's log.
    pub resumed: bool,
}

#[derive(Debug, Serialize)]
pub struct DesignReport {
    pub gaps: Vec<Gap>,
    pub candidates: Vec<CandidateRecord>,
    pub budget: Budget,
    /// The base stack on the general val frames: L2 (m) and VAD collision (fraction).
    pub base_l2: f64,
    pub base_collision: f64,
    pub val_frames: usize,
    pub train_frames: usize,
    pub wall_s: f64,
}

fn bar(progress: bool, len: usize, prefix: &str) -> indicatif::ProgressBar {
    let b = if progress { indicatif::ProgressBar::new(len as u64) } else { indicatif::ProgressBar::hidden() };
    b.set_style(
        indicatif::ProgressStyle::with_template("  {prefix} [{bar:30}] {pos}/{len} {msg}")
            .unwrap()
            .progress_chars("=> "),
    );
    b.set_prefix(prefix.to_string());
    b
}

fn matches(g: &Gap, want: &str) -> bool {
    [&g.name, &g.field, &g.short, &g.recipe, &g.producer].iter().any(|s| s.as_str() == want)
}

/// Run the design agent end to end with the built-in generator.
pub fn design(opts: &DesignOptions, probe: &dyn LatencyProbe) -> Result<DesignReport, DesignError> {
    design_with(opts, probe, None)
}

/// Run the design agent end to end; with `chat`, candidates come from the LLM generator
/// ([`llm::LlmGenerator`]) instead of the built-in one, and every prompt and answer is logged.
pub fn design_with(
    opts: &DesignOptions,
    probe: &dyn LatencyProbe,
    chat: Option<&dyn llm::Chat>,
) -> Result<DesignReport, DesignError> {
    let t0 = Instant::now();
    let mut log = DesignLog::open(&opts.out.join("design-log.jsonl"))?;
    let space = space::DesignSpace::read(&opts.stack)?;
    log.record("space", json!({ "space": space.summary(), "size": opts.size, "seed": opts.seed }))?;
    let recipes = recipe::registry();
    let mut gaps = gap::find(&space, &recipes);
    for want in &opts.gaps {
        if !gaps.iter().any(|g| matches(g, want)) {
            let available: Vec<String> = gaps.iter().map(|g| format!("{} ({})", g.name, g.short)).collect();
            return Err(DesignError::NoSuchGap { wanted: want.clone(), available: available.join(", ") });
        }
    }
    if !opts.gaps.is_empty() {
        gaps.retain(|g| opts.gaps.iter().any(|w| matches(g, w)));
    }
    let b = opts.size.budget();
    let Some(host) = gaps.first().map(|g| g.host.clone()) else {
        // Nothing to design for: no world to render.
        log.record(
            "gaps",
            json!({ "gaps": [], "note": "no external capability outside the planner path that a recipe covers" }),
        )?;
        return Ok(DesignReport {
            gaps,
            candidates: vec![],
            budget: b,
            base_l2: 0.0,
            base_collision: 0.0,
            val_frames: 0,
            train_frames: 0,
            wall_s: t0.elapsed().as_secs_f64(),
        });
    };
    let mut needed: Vec<String> = gaps.iter().map(|g| g.field.clone()).collect();
    needed.extend(space.tool(&host).expect("a host").inputs.iter().map(|i| i.1.clone()));
    needed.sort();
    needed.dedup();
    let evaluator = Evaluator::new(&space, &needed)?;
    let train_scenes: Vec<_> = (0..b.train_scenes)
        .map(|i| (i, scene(Split::Train, i)))
        .chain((0..b.train_longtail_scenes).map(|i| (LONGTAIL_SCENE_ID + i, Slice::LongTail.scene(Split::Train, i))))
        .chain(
            (0..b.train_instruction_scenes)
                .map(|i| (INSTRUCTION_SCENE_ID + i, Slice::Instruction.scene(Split::Train, i))),
        )
        .collect();
    let val_scenes: Vec<_> = (0..b.val_scenes)
        .map(|i| (i, scene(Split::Val, i)))
        .chain((0..b.val_longtail_scenes).map(|i| (LONGTAIL_SCENE_ID + i, Slice::LongTail.scene(Split::Val, i))))
        .chain(
            (0..b.val_instruction_scenes).map(|i| (INSTRUCTION_SCENE_ID + i, Slice::Instruction.scene(Split::Val, i))),
        )
        .collect();
    let bar_r = bar(opts.progress, train_scenes.len() + val_scenes.len(), "rendering and encoding");
    let train = collect(&space, &evaluator, &needed, &train_scenes, &bar_r)?;
    let mut val = collect(&space, &evaluator, &needed, &val_scenes, &bar_r)?;
    bar_r.finish_and_clear();
    let general: Vec<bool> = val.ctx.iter().map(|c| c.scene < LONGTAIL_SCENE_ID).collect();
    let host_tool = space.tool(&host).expect("a host");
    let host = train::Host::import(&space, &host)?;
    let host_model = Model::new(host.def.clone(), &host.weights)?;
    let host_fields: Vec<String> = host_tool.inputs.iter().map(|i| i.1.clone()).collect();
    let base_plans = train::run_chunks(&host_model, &val, &host_fields)?;
    let base = metrics_of(&base_plans, &val);
    let gen_idx: Vec<usize> = (0..val.len()).filter(|&i| general[i]).collect();
    let mean = |f: &dyn Fn(&FrameMetrics) -> f64| {
        gen_idx.iter().map(|&i| f(&base[i])).sum::<f64>() / gen_idx.len().max(1) as f64
    };
    let (base_l2, base_collision) = (mean(&|m| m.l2), mean(&|m| m.collision));
    gap::rank(&mut gaps, &val, &base, &|g| log.rejections(g));
    log.record("gaps", json!({ "gaps": gaps }))?;

    // Full training on every training frame; the probe on every fourth, and its quality
    // checked on a slice it did not train on (every fourth frame from the third).
    let rows: Vec<usize> = (0..train.len()).collect();
    let probe_rows: Vec<usize> = rows.iter().copied().filter(|r| r % 4 == 0).collect();
    let held_back = train.subset(&rows.iter().copied().filter(|r| r % 4 == 2).collect::<Vec<_>>());
    let held_back_base = metrics_of(&train::run_chunks(&host_model, &held_back, &host_fields)?, &held_back);
    let mut records: Vec<CandidateRecord> = Vec::new();
    for g in gaps.iter().filter(|g| g.measurable) {
        let recipe = recipe::recipe(&g.recipe).expect("registered");
        let mut generator: Box<dyn Generator + '_> = match chat {
            Some(c) => Box::new(llm::LlmGenerator::new(c, opts.seed)),
            None => Box::new(Builtin::new(opts.seed)),
        };
        let mut repairs: Vec<RepairSignal> = Vec::new();
        let mut done = false;
        for round in 0..opts.rounds {
            let replayed = log.model_answer(&g.name, round);
            if let Some(a) = &replayed {
                generator.replay(a.clone());
            }
            let proposed = generator.propose(&space, g, round, &repairs);
            if let Some((prompt, answer)) = generator.last_exchange()
                && replayed.is_none()
            {
                log.record("model", json!({ "gap": g.name, "round": round, "prompt": prompt, "answer": answer }))?;
            }
            let candidates = match proposed {
                Ok(c) => c,
                Err(e @ generate::GenerateError::Model(_)) if round == 0 => {
                    log.record("generator", json!({ "gap": g.name, "round": round, "stopped": e.to_string() }))?;
                    return Err(DesignError::Generator { gap: g.name.clone(), source: e });
                }
                Err(e) => {
                    log.record("generator", json!({ "gap": g.name, "round": round, "stopped": e.to_string() }))?;
                    break;
                }
            };
            for c in candidates {
                let name = c.spec.name.clone();
                if let Some(v) = log.verdict_of(&name) {
                    let rec: CandidateRecord = restore(v);
                    if let Some(sig) =
                        v.get("repairs").and_then(|r| serde_json::from_value::<Vec<RepairSignal>>(r.clone()).ok())
                    {
                        repairs.extend(sig);
                    }
                    done |= rec.admitted;
                    records.push(rec);
                    continue;
                }
                log.record("candidate", json!({ "candidate": name, "gap": g.name, "round": round, "spec": c.spec }))?;
                let mut rec = CandidateRecord {
                    candidate: name.clone(),
                    gap: g.name.clone(),
                    family: c.spec.family.clone(),
                    round,
                    stage: "verify".into(),
                    admitted: false,
                    reasons: vec![],
                    verdict: None,
                    stack: None,
                    resumed: false,
                };
                let signals = verify::verify(&space, &c);
                if !signals.is_empty() {
                    rec.reasons = signals.iter().map(|s| s.to_string()).collect();
                    finish(&mut log, &rec, &signals)?;
                    repairs.extend(signals);
                    records.push(rec);
                    continue;
                }
                rec.stage = "probe".into();
                let comp = train::composite(&space, &c, &host)?;
                let cfg = |steps| TrainConfig {
                    steps,
                    batch: 32,
                    lr: ADAPTER_LR,
                    seed: opts.seed,
                    held_out: 0.1,
                    progress: opts.progress,
                };
                let probe_set = train::dataset(&comp, &train, &recipe, &probe_rows, true);
                let (probe_weights, probe_report) =
                    train::probe(&comp, &probe_set, &TrainConfig { progress: false, ..cfg(b.probe_steps) })?;
                let held = gate::held_back_quality(
                    &recipe,
                    &held_back,
                    &held_back_base,
                    &metrics_of(&train::plans(&comp, &probe_weights, &held_back)?, &held_back),
                );
                log.record(
                    "probe",
                    json!({
                        "candidate": name,
                        "held_out_loss": [probe_report.initial_held_out_loss, probe_report.held_out_loss],
                        "held_back": held,
                    }),
                )?;
                let fail = probe_failure(&probe_report).or_else(|| held.harm());
                if let Some((what, why)) = fail {
                    let s = RepairSignal {
                        candidate: name.clone(),
                        what: what.into(),
                        at: "probe".into(),
                        expected: "a falling, finite loss".into(),
                        found: why.clone(),
                    };
                    rec.reasons = vec![why];
                    finish(&mut log, &rec, std::slice::from_ref(&s))?;
                    repairs.push(s);
                    records.push(rec);
                    continue;
                }
                let scratch = opts.out.join("candidates").join(format!("{name}.onnx"));
                c.module.write_onnx(&c.init, &scratch).map_err(|e| DesignError::Model(e.to_string()))?;
                let latency_ms = probe.median_ms(&scratch).map_err(DesignError::Latency)?;
                rec.stage = "gate".into();
                let full_set = train::dataset(&comp, &train, &recipe, &rows, true);
                let (weights, full_report) = train::stage(&comp, &full_set, &cfg(b.full_steps), &opts.cache)?;
                if weights.values().flatten().any(|x| !x.is_finite()) {
                    let s = RepairSignal {
                        candidate: name.clone(),
                        what: "diverged".into(),
                        at: "full training".into(),
                        expected: "finite weights".into(),
                        found: "NaN or infinite weights".into(),
                    };
                    rec.reasons = vec![s.to_string()];
                    finish(&mut log, &rec, std::slice::from_ref(&s))?;
                    repairs.push(s);
                    records.push(rec);
                    continue;
                }
                let plans = train::plans(&comp, &weights, &val)?;
                let cand = metrics_of(&plans, &val);
                // The ablation: the external input zeroed (what the adapter reads when the
                // scheduler skips its producer).
                let ext = &c.spec.optional_inputs[0].field;
                let kept = val.fields.insert(ext.clone(), vec![0.0; val.fields[ext].len()]).expect("collected");
                let zeroed_plans = train::plans(&comp, &weights, &val);
                val.fields.insert(ext.clone(), kept);
                let zeroed = metrics_of(&zeroed_plans?, &val);
                let verdict = gate::judge(
                    &recipe,
                    &val,
                    &general,
                    &base,
                    &cand,
                    &zeroed,
                    c.spec.margin,
                    latency_ms,
                    c.spec.runtime.latency_budget_ms,
                    c.module.parameter_count(),
                    c.spec.runtime.parameter_budget,
                );
                let evidence = format!(
                    "probe: {} steps on {} frames, held-out loss {:.4} → {:.4}, {}; full: {} steps on {} frames (host `{}` frozen), held-out loss {}; recipe `{}` (losses {:?}, targeted frames ×{})",
                    b.probe_steps,
                    probe_rows.len(),
                    probe_report.initial_held_out_loss,
                    probe_report.held_out_loss,
                    held,
                    b.full_steps,
                    rows.len(),
                    g.host,
                    full_report.map_or("from the training cache".into(), |r| format!(
                        "{:.4} → {:.4}",
                        r.initial_held_out_loss, r.held_out_loss
                    )),
                    recipe.name,
                    recipe.losses,
                    recipe.targeted_weight
                );
                rec.reasons = verdict.reasons.clone();
                if verdict.admitted {
                    let dir = opts.out.join(&name);
                    let ex = export::export(&space, &c, &recipe, &weights, &verdict, evidence, &g.evidence, &dir)?;
                    rec.stage = "admitted".into();
                    rec.admitted = true;
                    rec.stack = Some(ex.stack);
                    rec.verdict = Some(verdict);
                    finish(&mut log, &rec, &[])?;
                    records.push(rec);
                    done = true;
                    break;
                }
                let signals: Vec<RepairSignal> = verdict
                    .reasons
                    .iter()
                    .map(|r| RepairSignal {
                        candidate: name.clone(),
                        what: if r.starts_with("no shown") {
                            "no_improvement"
                        } else if r.contains("budget") {
                            "budget"
                        } else {
                            "regression"
                        }
                        .into(),
                        at: "gate".into(),
                        expected: "admission".into(),
                        found: r.clone(),
                    })
                    .collect();
                rec.verdict = Some(verdict);
                finish(&mut log, &rec, &signals)?;
                repairs.extend(signals);
                records.push(rec);
            }
            if done {
                break;
            }
        }
    }
    Ok(DesignReport {
        gaps,
        candidates: records,
        budget: b,
        base_l2,
        base_collision,
        val_frames: gen_idx.len(),
        train_frames: train.len(),
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// Why a probe's training fails the screen (a repair-signal kind and the reason), if it does.
pub fn probe_failure(r: &drivingagent_nn::train::TrainReport) -> Option<(&'static str, String)> {
    if !(r.held_out_loss.is_finite() && r.train_loss.is_finite()) {
        Some((
            "diverged",
            format!("probe loss is not finite (held-out {}, last batch {})", r.held_out_loss, r.train_loss),
        ))
    } else if r.held_out_loss > r.initial_held_out_loss * (1.0 + PROBE_TOLERANCE) {
        Some((
            "regression",
            format!(
                "probe held-out loss rose: {:.4} → {:.4} (tolerance {:.0} %)",
                r.initial_held_out_loss,
                r.held_out_loss,
                PROBE_TOLERANCE * 100.0
            ),
        ))
    } else {
        None
    }
}

fn finish(log: &mut DesignLog, rec: &CandidateRecord, repairs: &[RepairSignal]) -> Result<(), DesignError> {
    let mut v = serde_json::to_value(rec).map_err(|e| DesignError::Io(e.to_string()))?;
    v["repairs"] = serde_json::to_value(repairs).map_err(|e| DesignError::Io(e.to_string()))?;
    log.record("verdict", v)
}

fn restore(v: &serde_json::Value) -> CandidateRecord {
    let s = |k: &str| v[k].as_str().unwrap_or_default().to_string();
    CandidateRecord {
        candidate: s("candidate"),
        gap: s("gap"),
        family: s("family"),
        round: v["round"].as_u64().unwrap_or(0) as usize,
        stage: s("stage"),
        admitted: v["admitted"].as_bool().unwrap_or(false),
        reasons: v["reasons"]
            .as_array()
            .map(|a| a.iter().filter_map(|x| x.as_str().map(String::from)).collect())
            .unwrap_or_default(),
        verdict: serde_json::from_value(v["verdict"].clone()).ok(),
        stack: v["stack"].as_str().map(PathBuf::from),
        resumed: true,
    }
}
