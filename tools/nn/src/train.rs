//! Training: the same [`ModelDef`] that writes ONNX builds a candle forward pass, so a trained
//! model and its exported file cannot drift apart (a test runs both and compares).
//!
//! CPU only, deterministic in the seed: batches are drawn by a seeded generator and candle's CPU
//! kernels are deterministic for a fixed thread count.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType as CDType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use sha2::{Digest, Sha256};

use crate::shape::{expand_dims, gather_positions, permutation, reshape_dims, resolve_axis};
use crate::{ModelDef, NnError, Op, Weights};

fn cerr(model: &str) -> impl Fn(candle_core::Error) -> NnError + '_ {
    move |e| NnError::Definition { model: model.to_string(), message: format!("candle: {}", candle_message(&e)) }
}

/// A candle error's message without the backtrace candle appends to it when `RUST_BACKTRACE`
/// is set (it would land in design logs and repair signals as forty lines of frames).
pub fn candle_message(e: &candle_core::Error) -> String {
    let text = e.to_string();
    text.lines().next().unwrap_or_default().to_string()
}

/// Run a definition forward with candle, parameters looked up by name.
pub fn forward(def: &ModelDef, param: &dyn Fn(&str) -> Tensor, inputs: &[Tensor]) -> Result<Vec<Tensor>, NnError> {
    let e = cerr(&def.name);
    let bad =
        |node: &str, m: String| NnError::Definition { model: def.name.clone(), message: format!("node `{node}`: {m}") };
    let mut values: HashMap<&str, Tensor> = HashMap::new();
    for ((name, _, _), t) in def.inputs.iter().zip(inputs) {
        values.insert(name.as_str(), t.clone());
    }
    for n in &def.nodes {
        let arg = |i: usize| -> Result<&Tensor, NnError> {
            values.get(n.inputs[i].as_str()).ok_or_else(|| NnError::Definition {
                model: def.name.clone(),
                message: format!("node `{}` reads `{}`, which nothing before it produces", n.name, n.inputs[i]),
            })
        };
        let out = match &n.op {
            Op::Linear { .. } => {
                let w = param(&format!("{}.weight", n.name));
                let b = param(&format!("{}.bias", n.name));
                arg(0)?.broadcast_matmul(&w).and_then(|y| y.broadcast_add(&b)).map_err(&e)?
            }
            Op::Relu => arg(0)?.relu().map_err(&e)?,
            Op::Tanh => arg(0)?.tanh().map_err(&e)?,
            Op::Sigmoid => candle_nn::ops::sigmoid(arg(0)?).map_err(&e)?,
            Op::Identity => arg(0)?.clone(),
            Op::AvgPool { k } => arg(0)?.avg_pool2d(*k).map_err(&e)?,
            Op::Add => arg(0)?.broadcast_add(arg(1)?).map_err(&e)?,
            Op::Mul => arg(0)?.broadcast_mul(arg(1)?).map_err(&e)?,
            Op::Flatten { axis } => {
                let x = arg(0)?;
                let dims = x.dims();
                let k = (*axis as usize).min(dims.len());
                let outer: usize = dims[..k].iter().product();
                let inner: usize = dims[k..].iter().product();
                x.reshape((outer, inner)).map_err(&e)?
            }
            Op::Concat { axis } => {
                let parts: Vec<&Tensor> = (0..n.inputs.len()).map(arg).collect::<Result<_, _>>()?;
                Tensor::cat(&parts, *axis as usize).map_err(&e)?
            }
            Op::Expand { shape } => {
                let x = arg(0)?;
                let to = expand_dims(x.dims(), shape).map_err(|m| NnError::Definition {
                    model: def.name.clone(),
                    message: format!("node `{}`: {m}", n.name),
                })?;
                x.broadcast_as(to).map_err(&e)?
            }
            Op::MatMul => arg(0)?.broadcast_matmul(arg(1)?).map_err(&e)?,
            Op::Max => arg(0)?.broadcast_maximum(arg(1)?).map_err(&e)?,
            Op::Softmax { axis } => {
                let x = arg(0)?;
                let a = resolve_axis(*axis, x.rank()).map_err(|m| bad(&n.name, m))?;
                candle_nn::ops::softmax(x, a).map_err(&e)?
            }
            Op::Transpose { perm } => {
                let x = arg(0)?;
                let p = permutation(perm, x.rank()).map_err(|m| bad(&n.name, m))?;
                x.permute(p).and_then(|t| t.contiguous()).map_err(&e)?
            }
            Op::Reshape { shape } => {
                let x = arg(0)?;
                let to = reshape_dims(x.dims(), shape).map_err(|m| bad(&n.name, m))?;
                x.contiguous().and_then(|t| t.reshape(to)).map_err(&e)?
            }
            Op::LayerNorm { epsilon, .. } => {
                let x = arg(0)?;
                let last =
                    x.rank().checked_sub(1).ok_or_else(|| bad(&n.name, "a scalar has no axis to normalise".into()))?;
                let w = param(&format!("{}.weight", n.name));
                let b = param(&format!("{}.bias", n.name));
                (|| {
                    let centred = x.broadcast_sub(&x.mean_keepdim(last)?)?;
                    let var = centred.sqr()?.mean_keepdim(last)?;
                    centred.broadcast_div(&(var + *epsilon as f64)?.sqrt()?)?.broadcast_mul(&w)?.broadcast_add(&b)
                })()
                .map_err(&e)?
            }
            Op::Gather { axis, indices } => {
                let x = arg(0)?;
                let a = resolve_axis(*axis, x.rank()).map_err(|m| bad(&n.name, m))?;
                let idx: Vec<u32> = gather_positions(indices, a, x.dim(a).map_err(&e)?)
                    .map_err(|m| bad(&n.name, m))?
                    .into_iter()
                    .map(|j| j as u32)
                    .collect();
                let idx = Tensor::from_vec(idx, indices.len(), x.device()).map_err(&e)?;
                x.index_select(&idx, a).map_err(&e)?
            }
            Op::ReduceSum { axes, keepdims } => {
                let mut x = arg(0)?.clone();
                let mut sorted = axes.clone();
                sorted.sort_unstable_by(|a, b| b.cmp(a));
                for a in sorted {
                    x = if *keepdims { x.sum_keepdim(a as usize) } else { x.sum(a as usize) }.map_err(&e)?;
                }
                x
            }
        };
        values.insert(n.output.as_str(), out);
    }
    def.outputs
        .iter()
        .map(|(o, _, _)| {
            values.get(o.as_str()).cloned().ok_or_else(|| NnError::Definition {
                model: def.name.clone(),
                message: format!("output `{o}` is produced by no node"),
            })
        })
        .collect()
}

/// A model being trained: its definition and its parameters as candle variables.
pub struct Trainable {
    pub def: ModelDef,
    vars: BTreeMap<String, Var>,
    /// Name prefixes of parameters that training leaves unchanged (a frozen host).
    frozen: Vec<String>,
}

impl Trainable {
    pub fn new(def: ModelDef, weights: &Weights) -> Result<Trainable, NnError> {
        let model = def.name.clone();
        let e = cerr(&model);
        let mut vars = BTreeMap::new();
        for (name, shape) in def.parameters() {
            let w = weights.get(&name).ok_or_else(|| NnError::Definition {
                model: def.name.clone(),
                message: format!("missing weight `{name}`"),
            })?;
            let t = Tensor::from_slice(w, shape.as_slice(), &Device::Cpu).map_err(&e)?;
            vars.insert(name, Var::from_tensor(&t).map_err(&e)?);
        }
        Ok(Trainable { def, vars, frozen: Vec::new() })
    }

    pub fn forward(&self, inputs: &[Tensor]) -> Result<Vec<Tensor>, NnError> {
        forward(&self.def, &|n| self.vars[n].as_tensor().clone(), inputs)
    }

    pub fn weights(&self) -> Result<Weights, NnError> {
        let e = cerr(&self.def.name);
        self.vars
            .iter()
            .map(|(k, v)| Ok((k.clone(), v.as_tensor().flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(&e)?)))
            .collect()
    }

    /// The trainable parameters as candle variables (for training loops of their own, e.g. the
    /// policy trainer's GRPO); frozen ones are left out.
    pub fn vars(&self) -> Vec<Var> {
        self.vars.iter().filter(|(k, _)| !self.is_frozen(k)).map(|(_, v)| v.clone()).collect()
    }

    /// Freeze every parameter whose name starts with `prefix`: [`train`] leaves it unchanged
    /// (gradients still flow through it to the parameters before it).
    pub fn freeze(&mut self, prefix: &str) {
        self.frozen.push(prefix.to_string());
    }

    fn is_frozen(&self, name: &str) -> bool {
        self.frozen.iter().any(|p| name.starts_with(p.as_str()))
    }
}

/// One supervised output: model output `output` is scored against `data` (`dims` per sample)
/// by `loss`, with loss weight `weight`.
#[derive(Clone, Debug, Default)]
pub struct Target {
    pub output: usize,
    pub dims: Vec<usize>,
    pub data: Vec<f32>,
    pub weight: f32,
    pub loss: Loss,
}

/// How a target scores its output.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum Loss {
    /// Mean squared error against the target values.
    #[default]
    Mse,
    /// Clearance of a planned path from other agents. The output is a path of `(x, y)` waypoints
    /// (`2 · steps` values); the target holds, per sample, `agents × steps` records
    /// `(x, y, half_x, half_y, valid)`: an agent's centre at that step and the half-extents, along
    /// x and y, of the ego box and the agent's together (the contact distances). With the ego
    /// centre `ego_shift` ahead of the waypoint, `d = ‖((ex − x)/half_x, (ey − y)/half_y)‖` is 1
    /// where the two boxes touch along an axis; the loss is the mean over samples of
    /// `Σ valid · relu(margin − d)²` over agents and steps: zero when every agent is clear.
    Clearance { steps: usize, ego_shift: f32, margin: f32 },
}

/// A supervised data set: per model input, samples of `dims` f32 values; one or more targets.
#[derive(Clone, Debug, Default)]
pub struct Dataset {
    pub inputs: Vec<(Vec<usize>, Vec<f32>)>,
    pub targets: Vec<Target>,
    /// Per-sample weights of the loss (empty: all 1).
    pub weights: Vec<f32>,
}

impl Dataset {
    pub fn len(&self) -> usize {
        self.targets.first().map_or(0, |t| t.data.len().checked_div(t.dims.iter().product()).unwrap_or(0))
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A fingerprint of the data, for the training cache.
    pub fn fingerprint(&self) -> String {
        let mut h = Sha256::new();
        for (dims, v) in &self.inputs {
            h.update(format!("{dims:?}"));
            h.update(bytemuck_f32(v));
        }
        for t in &self.targets {
            h.update(format!("{} {:?} {} {:?}", t.output, t.dims, t.weight, t.loss));
            h.update(bytemuck_f32(&t.data));
        }
        h.update(bytemuck_f32(&self.weights));
        format!("{:x}", h.finalize())
    }

    #[allow(clippy::type_complexity)]
    fn batch(&self, rows: &[usize]) -> Result<(Vec<Tensor>, Vec<Tensor>, Tensor), candle_core::Error> {
        let take = |dims: &[usize], v: &[f32]| -> Result<Tensor, candle_core::Error> {
            let per: usize = dims.iter().product();
            let mut out = Vec::with_capacity(rows.len() * per);
            for &r in rows {
                out.extend_from_slice(&v[r * per..(r + 1) * per]);
            }
            let mut shape = vec![rows.len()];
            shape.extend_from_slice(dims);
            Tensor::from_vec(out, shape, &Device::Cpu)
        };
        let inputs = self.inputs.iter().map(|(d, v)| take(d, v)).collect::<Result<Vec<_>, _>>()?;
        let targets = self.targets.iter().map(|t| take(&t.dims, &t.data)).collect::<Result<Vec<_>, _>>()?;
        let w: Vec<f32> = rows.iter().map(|&r| self.weights.get(r).copied().unwrap_or(1.0)).collect();
        let w = Tensor::from_vec(w, rows.len(), &Device::Cpu)?;
        Ok((inputs, targets, w))
    }

    /// The summed, weighted loss of a model's outputs against every target.
    fn loss(&self, outputs: &[Tensor], targets: &[Tensor], w: &Tensor) -> Result<Tensor, candle_core::Error> {
        let mut total: Option<Tensor> = None;
        for (t, y) in self.targets.iter().zip(targets) {
            let l = match t.loss {
                Loss::Mse => weighted_mse(&outputs[t.output], y, w)?,
                Loss::Clearance { steps, ego_shift, margin } => {
                    weighted_clearance(&outputs[t.output], y, w, steps, ego_shift, margin)?
                }
            };
            let l = (l * t.weight as f64)?;
            total = Some(match total {
                None => l,
                Some(acc) => (acc + l)?,
            });
        }
        total.ok_or_else(|| candle_core::Error::Msg("no targets".into()))
    }
}

fn bytemuck_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[derive(Clone, Debug)]
pub struct TrainConfig {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    /// Share of samples held out for the check after training.
    pub held_out: f64,
    pub progress: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig { steps: 600, batch: 64, lr: 3e-3, seed: 0, held_out: 0.1, progress: true }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct TrainReport {
    pub steps: usize,
    pub train_loss: f64,
    pub held_out_loss: f64,
    pub initial_held_out_loss: f64,
}

/// candle allocates a fresh buffer for every intermediate tensor (AdamW alone makes about ten per
/// parameter tensor and step). glibc serves buffers above its mmap threshold with `mmap` and
/// returns them with `munmap`, so each step page-faults its whole working set in again: for
/// stack A (2.8 M parameters) that was half the training time. Keep freed memory in the heap.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator thresholds; it is safe to call at any time.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

/// The learning rate at `step`: a linear warm-up over the first 5 % of the steps, then a cosine
/// decay to 2 % of `cfg.lr` at the last step. A constant rate leaves the weights wherever the
/// last noisy batches put them; the decay lets the run settle.
pub fn learning_rate(cfg: &TrainConfig, step: usize) -> f64 {
    let warm = (cfg.steps / 20).max(1);
    if step < warm {
        return cfg.lr * (step + 1) as f64 / warm as f64;
    }
    let p = (step - warm) as f64 / (cfg.steps - warm).max(1) as f64;
    let floor = 0.02;
    cfg.lr * (floor + (1.0 - floor) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()))
}

fn weighted_mse(pred: &Tensor, target: &Tensor, w: &Tensor) -> Result<Tensor, candle_core::Error> {
    let d = (pred - target)?.sqr()?;
    let per_sample = d.flatten_from(1)?.mean(1)?;
    (per_sample * w)?.mean_all()
}

/// See [`Loss::Clearance`].
fn weighted_clearance(
    path: &Tensor,
    agents: &Tensor,
    w: &Tensor,
    steps: usize,
    ego_shift: f32,
    margin: f32,
) -> Result<Tensor, candle_core::Error> {
    let b = path.dim(0)?;
    let path = path.reshape((b, 1, steps, 2))?;
    let agents = agents.reshape((b, (), steps, 5))?;
    let field = |t: &Tensor, i: usize| t.narrow(3, i, 1);
    let dx = ((field(&path, 0)? + ego_shift as f64)?.broadcast_sub(&field(&agents, 0)?)? / field(&agents, 2)?)?;
    let dy = (field(&path, 1)?.broadcast_sub(&field(&agents, 1)?)? / field(&agents, 3)?)?;
    let d = ((dx.sqr()? + dy.sqr()?)? + 1e-6)?.sqrt()?;
    let gap = d.affine(-1.0, margin as f64)?.relu()?.sqr()?;
    let per_sample = (gap * field(&agents, 4)?)?.flatten_from(1)?.sum(1)?;
    (per_sample * w)?.mean_all()
}

/// Train `model` onto the data's targets (each target's weighted loss, summed) with AdamW.
pub fn train(model: &mut Trainable, data: &Dataset, cfg: &TrainConfig) -> Result<TrainReport, NnError> {
    let name = model.def.name.clone();
    let e = cerr(&name);
    let n = data.len();
    if n < 2 {
        return Err(NnError::Definition {
            model: name.clone(),
            message: format!("{n} training sample(s): need at least 2"),
        });
    }
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = crate::export::SplitMix::new(cfg.seed);
    for i in (1..n).rev() {
        order.swap(i, (rng.next() % (i as u64 + 1)) as usize);
    }
    let cut = ((n as f64 * cfg.held_out) as usize).clamp(1, n - 1);
    let (held, train_rows) = order.split_at(cut);
    let eval = |m: &Trainable, rows: &[usize]| -> Result<f64, NnError> {
        let mut total = 0.0;
        for chunk in rows.chunks(256) {
            let (x, y, w) = data.batch(chunk).map_err(&e)?;
            let p = m.forward(&x)?;
            total += data.loss(&p, &y, &w).and_then(|l| l.to_scalar::<f32>()).map_err(&e)? as f64 * chunk.len() as f64;
        }
        Ok(total / rows.len() as f64)
    };
    let initial_held_out_loss = eval(model, held)?;
    keep_freed_memory();
    let mut opt =
        AdamW::new(model.vars(), ParamsAdamW { lr: cfg.lr, weight_decay: 1e-4, ..Default::default() }).map_err(&e)?;
    let bar =
        if cfg.progress { indicatif::ProgressBar::new(cfg.steps as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("  {prefix} [{bar:30}] {pos}/{len} loss {msg}")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_prefix(name.clone());
    let mut last = f64::NAN;
    for step in 0..cfg.steps {
        opt.set_learning_rate(learning_rate(cfg, step));
        let rows: Vec<usize> = (0..cfg.batch.min(train_rows.len()))
            .map(|_| train_rows[(rng.next() % train_rows.len() as u64) as usize])
            .collect();
        let (x, y, w) = data.batch(&rows).map_err(&e)?;
        let p = model.forward(&x)?;
        let loss = data.loss(&p, &y, &w).map_err(&e)?;
        opt.backward_step(&loss).map_err(&e)?;
        if step % 20 == 0 || step + 1 == cfg.steps {
            last = loss.to_scalar::<f32>().map_err(&e)? as f64;
            bar.set_message(format!("{last:.4}"));
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(TrainReport { steps: cfg.steps, train_loss: last, held_out_loss: eval(model, held)?, initial_held_out_loss })
}

/// Train once and cache: the weights are stored under `cache_dir` keyed by a hash of the model
/// definition, the data and the configuration, so they are rebuilt only when one of them changes.
/// Returns the weights and whether they came from the cache.
pub fn train_cached(
    def: &ModelDef,
    data: &Dataset,
    cfg: &TrainConfig,
    cache_dir: &Path,
) -> Result<(Weights, Option<TrainReport>, PathBuf), NnError> {
    train_cached_from(def, &def.init_weights(cfg.seed), data, cfg, cache_dir)
}

/// [`train_cached`] from given initial weights (part of the cache key).
pub fn train_cached_from(
    def: &ModelDef,
    init: &Weights,
    data: &Dataset,
    cfg: &TrainConfig,
    cache_dir: &Path,
) -> Result<(Weights, Option<TrainReport>, PathBuf), NnError> {
    train_cached_frozen(def, init, data, cfg, cache_dir, &[])
}

/// [`train_cached_from`] with the parameters under the `frozen` name prefixes left unchanged
/// (an adapter trained against a frozen host). The prefixes are part of the cache key.
pub fn train_cached_frozen(
    def: &ModelDef,
    init: &Weights,
    data: &Dataset,
    cfg: &TrainConfig,
    cache_dir: &Path,
    frozen: &[String],
) -> Result<(Weights, Option<TrainReport>, PathBuf), NnError> {
    let extra = (!frozen.is_empty()).then(|| format!("frozen {frozen:?}"));
    let path = cache_path(cache_dir, def, None, extra, init, &data.fingerprint(), cfg);
    load_or_train(def, init, &mut || Ok(Cow::Borrowed(data)), cfg, &path, frozen)
}

/// The cache file of `def` trained from `init` with `cfg` on the data `data_key` names:
/// `<cache_dir>/<model>[-<tag>]-<key>.safetensors`, the key a hash of the definition, `extra`
/// (if any), the initial weights, `data_key` and the configuration, in that order.
fn cache_path(
    cache_dir: &Path,
    def: &ModelDef,
    tag: Option<&str>,
    extra: Option<String>,
    init: &Weights,
    data_key: &str,
    cfg: &TrainConfig,
) -> PathBuf {
    let mut h = Sha256::new();
    h.update(format!("{def:?}"));
    if let Some(extra) = extra {
        h.update(extra);
    }
    for (k, v) in init {
        h.update(k);
        h.update(bytemuck_f32(v));
    }
    h.update(data_key);
    h.update(format!("{:?}", (cfg.steps, cfg.batch, cfg.lr, cfg.seed, cfg.held_out, "warm-up + cosine")));
    let key = format!("{:x}", h.finalize());
    let tag = tag.map(|t| format!("-{t}")).unwrap_or_default();
    cache_dir.join(format!("{}{tag}-{}.safetensors", def.name, &key[..16]))
}

/// Train once and cache, for data that is costly to build: the cache key is `key` (which must
/// name everything the data is built from) with the definition, the initial weights and the
/// configuration, and `data` is called only when the weights are not in the cache. The file is
/// `<cache_dir>/<model>-<tag>-<key>.safetensors`.
pub fn train_cached_keyed(
    def: &ModelDef,
    init: &Weights,
    tag: &str,
    key: &str,
    data: &mut dyn FnMut() -> Result<Dataset, NnError>,
    cfg: &TrainConfig,
    cache_dir: &Path,
) -> Result<(Weights, Option<TrainReport>, PathBuf), NnError> {
    let path = cache_path(cache_dir, def, Some(tag), None, init, &format!("keyed data {key}"), cfg);
    load_or_train(def, init, &mut || data().map(Cow::Owned), cfg, &path, &[])
}

/// The cached weights at `path`, or train them (and store them there).
fn load_or_train<'d>(
    def: &ModelDef,
    init: &Weights,
    data: &mut dyn FnMut() -> Result<Cow<'d, Dataset>, NnError>,
    cfg: &TrainConfig,
    path: &Path,
    frozen: &[String],
) -> Result<(Weights, Option<TrainReport>, PathBuf), NnError> {
    let e = cerr(&def.name);
    if path.is_file() {
        let tensors = candle_core::safetensors::load(path, &Device::Cpu).map_err(&e)?;
        let weights: Weights = tensors
            .into_iter()
            .map(|(k, t)| {
                Ok((
                    k,
                    t.flatten_all()
                        .and_then(|t| t.to_dtype(CDType::F32))
                        .and_then(|t| t.to_vec1::<f32>())
                        .map_err(&e)?,
                ))
            })
            .collect::<Result<_, NnError>>()?;
        return Ok((weights, None, path.to_path_buf()));
    }
    let data = data()?;
    let mut model = Trainable::new(def.clone(), init)?;
    for p in frozen {
        model.freeze(p);
    }
    let report = train(&mut model, &data, cfg)?;
    let cache_dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(cache_dir)
        .map_err(|source| NnError::Write { path: cache_dir.display().to_string(), source })?;
    let tensors: HashMap<String, Tensor> = model.vars.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    let tmp = path.with_extension("safetensors.tmp");
    candle_core::safetensors::save(&tensors, &tmp).map_err(&e)?;
    std::fs::rename(&tmp, path).map_err(|source| NnError::Write { path: path.display().to_string(), source })?;
    Ok((model.weights()?, Some(report), path.to_path_buf()))
}
