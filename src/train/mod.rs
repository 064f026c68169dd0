//! The trainer stage: optimises one of the three models on views rendered on demand, with the
//! GECO-constrained free-energy loss, checkpoints, resume, live metrics and pictures.
//!
//! A run lives in a folder: `checkpoint.ckpt` (latest, atomic), `config.toml` (resolved),
//! `metrics.jsonl`, and at the end `model.ckpt` (weights only), `recon.png` and `curves.png`.

mod held_out;
mod metrics;
mod pictures;
pub mod refit;
pub mod run_folder;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;

pub use held_out::{HeldOutBatch, HeldOutScore};
pub use metrics::{LiveMetrics, MetricsLog, StepMetrics, read_metrics};
pub use pictures::{curves_chart, reconstruction_sheet};
pub use run_folder::ScheduleOverrides;

use crate::checkpoint::{
    BestHeldOut, Checkpoint, CheckpointMeta, RngState, files, model_from_checkpoint,
    write_atomically,
};
use crate::config::{GecoConfig, TrainConfig};
use crate::data::{DataSource, Prefetcher};
use crate::mesh::library::MeshLibrary;
use crate::model::geco::{Geco, geco_loss};
use crate::model::{ComputeDevice, GenerativeModel, Gqn, ModelKind, Noise, Objective, Vae, Vaesp};
use crate::progress::format_duration;
use crate::render::VIEW_LEN;
use run_folder::RunLock;

/// How to run a training job.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// The configuration asked for (a config file). A new run trains it, with `overrides`; a
    /// resumed run must agree with it on every experiment key (see [`run_folder`]). `None` resumes
    /// with the run's own configuration (and is an error for a new run).
    pub config: Option<TrainConfig>,
    /// Values given on the command line.
    pub overrides: Overrides,
    /// Which model.
    pub model: ModelKind,
    /// The run folder.
    pub out: PathBuf,
    /// Continue the run in the folder from its checkpoint if there is one.
    pub resume: bool,
    /// Where the tensors live.
    pub device: ComputeDevice,
    /// Serve Prometheus metrics here while training.
    pub metrics_addr: Option<SocketAddr>,
    /// Set (by a signal handler) to a signal's number to stop the run: it finishes the current
    /// step, writes a checkpoint and returns [`TrainSummary::interrupted_by`] that signal.
    pub interrupt: Option<Arc<AtomicI32>>,
}

/// Command-line values over a config file: the schedule (which a resumed run takes) and the
/// experiment's batch size and seed (which a resumed run must already have).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Overrides {
    /// The schedule: total steps, checkpoint and log intervals.
    pub schedule: ScheduleOverrides,
    /// `--batch`.
    pub batch: Option<usize>,
    /// `--seed`.
    pub seed: Option<u64>,
}

impl Overrides {
    /// `config` with the batch size and seed given.
    fn experiment(&self, mut config: TrainConfig) -> TrainConfig {
        config.train.batch_size = self.batch.unwrap_or(config.train.batch_size);
        config.seed = self.seed.unwrap_or(config.seed);
        config
    }
}

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// Steps completed.
    pub step: u64,
    /// Whether the run reached its configured number of steps.
    pub finished: bool,
    /// The signal that stopped the run early, after its checkpoint was written.
    pub interrupted_by: Option<i32>,
    /// The last logged metrics.
    pub last: Option<StepMetrics>,
    /// The run folder.
    pub out: PathBuf,
}

/// The signal a handler stored in `interrupt` (see [`TrainOptions::interrupt`]), if one did: what
/// the training and the refit loops check before each step.
pub(crate) fn signal_received(interrupt: Option<&Arc<AtomicI32>>) -> Option<i32> {
    interrupt
        .map(|flag| flag.load(Ordering::SeqCst))
        .filter(|&signal| signal != 0)
}

/// Runs a training job to its configured number of steps, or until [`TrainOptions::interrupt`] is
/// set.
pub fn train(options: &TrainOptions) -> Result<TrainSummary> {
    match options.model {
        ModelKind::Vae => run::<Vae>(options),
        ModelKind::Gqn => run::<Gqn>(options),
        ModelKind::Vaesp => run::<Vaesp>(options),
    }
}

/// The state a run carries from step to step.
struct RunState {
    step: u64,
    geco: Geco,
    train_seconds: f64,
    last: Option<StepMetrics>,
    best_held_out: Option<BestHeldOut>,
}

impl RunState {
    /// The state before the first step.
    fn new(config: &TrainConfig) -> Self {
        Self {
            step: 0,
            geco: Geco::new(&config.geco),
            train_seconds: 0.0,
            last: None,
            best_held_out: None,
        }
    }

    /// The state a checkpoint's metadata records.
    fn restored(meta: CheckpointMeta) -> Self {
        Self {
            step: meta.step,
            geco: meta.geco,
            train_seconds: meta.train_seconds,
            last: meta
                .last_metrics
                .and_then(|m| serde_json::from_value(m).ok()),
            best_held_out: meta.best_held_out,
        }
    }
}

/// Running sums over the steps since the last log record.
#[derive(Default)]
struct Window {
    steps: u64,
    loss: f64,
    recon_sse: f64,
    pred_sse: f64,
    kl_prior: f64,
    kl_transition: f64,
    pose_disagreement: Option<f64>,
    pose_contrast: Option<f64>,
    structural_dissimilarity: Option<f64>,
    constraint: f64,
    wait: Duration,
    elapsed: Duration,
}

fn run<M: GenerativeModel>(options: &TrainOptions) -> Result<TrainSummary> {
    let out = &options.out;
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create run folder {}", out.display()))?;
    let _lock = RunLock::acquire(out)?;
    let checkpoint_path = out.join(files::CHECKPOINT);
    let resumed = checkpoint_to_resume::<M>(options, &checkpoint_path)?;
    let config = run_config(options, resumed.as_ref())?;
    if let Some(summary) = resumed
        .as_ref()
        .and_then(|c| already_finished(c, &config, out))
    {
        return Ok(summary);
    }
    // Every object is generated or loaded (and a bad mesh on disk reported) before any work.
    let objects = Arc::new(
        MeshLibrary::open(config.mesh_selection()).context("cannot load the run's meshes")?,
    );
    write_atomically(&out.join(files::CONFIG), config.to_toml().as_bytes())?;

    let (device, gpu) = options.device.open(true)?;
    device.seed(config.seed);
    let mut model = M::init(&config.model, &device);
    let parameters = model.num_params();
    let mut optimizer = AdamConfig::new().with_epsilon(1e-8).init();
    let mut state = RunState::new(&config);
    if resumed.is_none()
        && let Some(source) = &config.train.init_from
    {
        model = fine_tune_start(source, &config, &device)?;
        tracing::info!(
            "starting {} from the weights of {}",
            M::KIND,
            source.display()
        );
    }
    if let Some(checkpoint) = resumed {
        model = model
            .try_load_record(ModuleRecord::from_bytes(Bytes::from_bytes_vec(
                checkpoint.model,
            ))?)
            .context("checkpoint weights do not fit this model")?;
        optimizer = optimizer.from_bytes(Bytes::from_bytes_vec(checkpoint.optimizer))?;
        state = RunState::restored(checkpoint.meta);
        tracing::info!(
            "resuming {} at step {} from {}",
            M::KIND,
            state.step,
            checkpoint_path.display()
        );
    }
    let mut reports = Reports {
        log: MetricsLog::open(
            &out.join(files::METRICS),
            Some(state.step).filter(|&s| s > 0),
        )?,
        progress: Progress::new(state.step, config.train.steps),
        live: start_live_metrics(options.metrics_addr, &config, M::KIND, &state)?,
        window: Window::default(),
        images_per_batch: (M::KIND.images_per_sample() * config.train.batch_size) as u64,
    };
    tracing::info!(
        "training {} on {} ({parameters} parameters) for steps {}..{} at batch {}, run folder {}",
        M::KIND,
        config.category,
        state.step,
        config.train.steps,
        config.train.batch_size,
        out.display()
    );

    let held_out = render_held_out(&config, M::KIND, &objects, gpu.clone(), &device)?;
    if let Some(batch) = &held_out {
        check_tolerance_needs_colour(&config.geco, batch.colourless_sse());
    }
    // Everything is ready to train: only now may an earlier finish's results go (a failure above
    // leaves them as they were).
    clear_earlier_results(out, state.step)?;
    let source = DataSource::for_run(&config, M::KIND, objects.clone());
    let mut prefetcher = Prefetcher::start(source, gpu.clone(), state.step, config.data.prefetch);
    let stop_at = config.train.steps;
    let mut saved_at = state.step;
    let mut interrupted_by = None;

    while state.step < stop_at {
        if let Some(signal) = signal_received(options.interrupt.as_ref()) {
            interrupted_by = Some(signal);
            break;
        }
        let started = Instant::now();
        let (batch, waited) = prefetcher.next_batch()?;
        assert_eq!(
            batch.step, state.step,
            "the prefetcher delivered another step's batch"
        );
        let observations = batch.into_observations(&device);
        let mut noise = Noise::for_step(config.seed, state.step, &device);
        let objective = model.objective(&observations, &mut noise, config.geco.image_error());
        let StepLoss {
            loss,
            terms,
            constraint,
            value: loss_value,
        } = finite_loss(&objective, &state, out)?;
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let learning_rate = config.train.learning_rate_at(state.step);
        model = optimizer.step(learning_rate, model, grads);
        state.geco.update(constraint);
        state.step += 1;

        let elapsed = started.elapsed();
        state.train_seconds += elapsed.as_secs_f64();
        reports.count_step(&terms, loss_value, constraint, waited, elapsed);
        let at_end = state.step == stop_at;
        let scored = match &held_out {
            Some(batch) if state.step.is_multiple_of(config.train.held_out_every) || at_end => {
                Some(score_held_out(
                    batch, &model, &config, &mut state, out, parameters,
                )?)
            }
            _ => None,
        };
        if state.step.is_multiple_of(config.train.log_every) || at_end {
            state.last = Some(reports.record(&state, learning_rate, scored)?);
        }
        if state.step.is_multiple_of(config.train.checkpoint_every) || at_end {
            save_checkpoint(
                &checkpoint_path,
                &model,
                Some(&optimizer),
                &config,
                &state,
                parameters,
            )?;
            saved_at = state.step;
            reports.live.lock().expect("metrics lock").checkpoints_total += 1;
        }
    }
    drop(prefetcher);
    if let Some(signal) = interrupted_by {
        // Also before the first step, so that the resume command below always has a run to resume.
        if saved_at != state.step || !checkpoint_path.exists() {
            save_checkpoint(
                &checkpoint_path,
                &model,
                Some(&optimizer),
                &config,
                &state,
                parameters,
            )?;
        }
        tracing::warn!(
            "stopped by {} at step {} of {}; checkpoint written to {}; resume with: {}",
            signal_name(signal),
            state.step,
            config.train.steps,
            checkpoint_path.display(),
            run_folder::resume_command(M::KIND.name(), out)
        );
    }

    let finished = state.step >= config.train.steps;
    if finished {
        finish_run(
            &model, &config, &state, parameters, &objects, out, &device, gpu,
        )?;
    }
    Ok(TrainSummary {
        step: state.step,
        finished,
        interrupted_by,
        last: state.last,
        out: out.clone(),
    })
}

/// The checkpoint a run continues from: `None` for a new run; an error when the folder holds
/// another kind's run, a checkpoint without `--resume`, or a finished model without a checkpoint.
fn checkpoint_to_resume<M: GenerativeModel>(
    options: &TrainOptions,
    checkpoint_path: &Path,
) -> Result<Option<Checkpoint>> {
    let out = &options.out;
    Ok(if checkpoint_path.exists() {
        if !options.resume {
            bail!(
                "{} already holds a checkpoint; pass --resume to continue that run or choose another --out",
                out.display()
            );
        }
        let checkpoint = Checkpoint::load(checkpoint_path)?;
        if checkpoint.meta.model != M::KIND {
            bail!(
                "{} holds a {} run, not {}; choose another --out",
                out.display(),
                checkpoint.meta.model,
                M::KIND
            );
        }
        Some(checkpoint)
    } else {
        if out.join(files::MODEL).is_file() {
            bail!(
                "{} holds a finished model (model.ckpt) but no training checkpoint ({}, which keeps \
                 the optimiser's state), so it can neither be resumed nor trained into without \
                 losing that model; choose another --out",
                out.display(),
                files::CHECKPOINT
            );
        }
        if options.resume {
            tracing::info!("no checkpoint in {}: starting a new run", out.display());
        }
        None
    })
}

/// The model held by the checkpoint `source` (`[train] init_from`) on `device`: a run of this
/// run's kind (checked by [`model_from_checkpoint`]) and architecture, before any refit (a
/// refitted planner transition fits the encoder it was fitted to, which the fine-tune moves).
fn fine_tune_start<M: GenerativeModel>(
    source: &Path,
    config: &TrainConfig,
    device: &Device,
) -> Result<M> {
    let checkpoint = Checkpoint::load(source)
        .with_context(|| format!("cannot read init_from {}", source.display()))?;
    let meta = &checkpoint.meta;
    ensure!(
        meta.config.model == config.model,
        "init_from {} has another architecture ([model]) than this run: {:?} against {:?}",
        source.display(),
        meta.config.model,
        config.model
    );
    ensure!(
        meta.refit.is_none(),
        "init_from {} holds a refitted planner transition; start from the run's {} (the state \
         before the refit)",
        source.display(),
        files::CHECKPOINT
    );
    let (model, _) = model_from_checkpoint(checkpoint, source, device)?;
    Ok(model)
}

/// The configuration of a run: a resumed run's own (see [`resumed_config`]), else the config
/// file's with the command line's overrides; validated.
fn run_config(options: &TrainOptions, resumed: Option<&Checkpoint>) -> Result<TrainConfig> {
    let config = match resumed {
        Some(c) => resumed_config(options, &c.meta)?,
        None => options.overrides.schedule.apply(
            options.overrides.experiment(
                options
                    .config
                    .clone()
                    .context("a new run needs a config file (--config)")?,
            ),
        ),
    };
    config.validate()?;
    Ok(config)
}

/// The summary of a resumed run that has nothing left to do: at its last step, its finish
/// complete; `None` otherwise.
fn already_finished(c: &Checkpoint, config: &TrainConfig, out: &Path) -> Option<TrainSummary> {
    // The summary is the last file a finish writes: with it, the finish is complete.
    if c.meta.step == config.train.steps
        && out.join(files::MODEL).is_file()
        && out.join(files::SUMMARY).is_file()
    {
        tracing::info!(
            "{} is already finished at step {}; nothing to train (pass a larger --steps to continue it)",
            out.display(),
            c.meta.step
        );
        return Some(TrainSummary {
            step: c.meta.step,
            finished: true,
            interrupted_by: None,
            last: c
                .meta
                .last_metrics
                .clone()
                .and_then(|m| serde_json::from_value(m).ok()),
            out: out.to_path_buf(),
        });
    }
    None
}

/// The run's live metrics, served on `address` when one is given.
fn start_live_metrics(
    address: Option<SocketAddr>,
    config: &TrainConfig,
    kind: ModelKind,
    state: &RunState,
) -> Result<Arc<Mutex<LiveMetrics>>> {
    let labels = format!("category=\"{}\",model=\"{}\"", config.category, kind);
    let live = Arc::new(Mutex::new(LiveMetrics {
        labels,
        target_steps: config.train.steps,
        latest: state.last.clone(),
        ..LiveMetrics::default()
    }));
    if let Some(addr) = address {
        let server = metrics::start_exporter(addr, live.clone())
            .with_context(|| format!("cannot serve metrics on {addr}"))?;
        tracing::info!("metrics on http://{}/metrics", server.address());
    }
    Ok(live)
}

/// Warns when GECO's tolerance is at or above the error of the validation views' closest
/// colourless images (`colourless_sse`, their plain mean; all of it chroma, so the objective
/// counts it `geco.chroma_weight` times): a model can then meet its constraint while drawing no
/// colour at all; then nothing asks for colour once the shape is right, and GECO's falling
/// multiplier lets what colour there is fade (the generalising models trained at the paper
/// protocol's tolerances drew grey objects).
fn check_tolerance_needs_colour(geco: &GecoConfig, colourless_sse: f64) {
    let (tolerance, colourless) = (geco.tolerance, geco.chroma_weight * colourless_sse);
    if tolerance >= colourless {
        tracing::warn!(
            "geco.tolerance {tolerance} is at or above the error of a colourless image of the validation views ({colourless:.0} on average, chroma weight {}): a model can meet it without drawing any colour; a tolerance below {colourless:.0} makes colour pay",
            geco.chroma_weight
        );
    } else {
        tracing::info!(
            "geco.tolerance {tolerance}: {:.0}% of a colourless image's error on the validation views ({colourless:.0}, chroma weight {})",
            100.0 * tolerance / colourless,
            geco.chroma_weight
        );
    }
}

/// The run's fixed held-out batch, when it scores one (`train.held_out_every` > 0 and there are
/// validation objects).
fn render_held_out(
    config: &TrainConfig,
    kind: ModelKind,
    objects: &Arc<MeshLibrary>,
    gpu: Option<crate::render::GpuContext>,
    device: &Device,
) -> Result<Option<HeldOutBatch>> {
    let has_validation = !objects.is_empty(crate::mesh::library::Split::Validation);
    if config.train.held_out_every > 0 && !has_validation {
        tracing::warn!(
            "no validation objects (a run on meshes on disk has none): the held-out evaluation is off"
        );
    }
    (config.train.held_out_every > 0 && has_validation)
        .then(|| {
            HeldOutBatch::render(
                config,
                kind,
                objects.clone(),
                gpu.clone(),
                &device.clone().inner(),
            )
        })
        .transpose()
        .context("cannot render the held-out batch")
}

/// Removes an earlier finish's results from `out`, and for a new run (at `step` 0) a `best.ckpt`
/// left by an earlier one.
fn clear_earlier_results(out: &Path, step: u64) -> Result<()> {
    let mut removed = run_folder::remove_finished_results(out)?;
    if step == 0 && std::fs::remove_file(out.join(files::BEST)).is_ok() {
        removed.push(files::BEST);
    }
    if !removed.is_empty() {
        tracing::info!(
            "removed the earlier finish's {} from {}",
            removed.join(", "),
            out.display()
        );
    }
    Ok(())
}

/// Writes a finished run's results: `model.ckpt`, its pictures and `summary.json` (last, so that
/// with it the finish is complete).
#[allow(clippy::too_many_arguments)]
fn finish_run<M: GenerativeModel>(
    model: &M,
    config: &TrainConfig,
    state: &RunState,
    parameters: usize,
    objects: &MeshLibrary,
    out: &Path,
    device: &Device,
    gpu: Option<crate::render::GpuContext>,
) -> Result<()> {
    save_checkpoint(
        &out.join(files::MODEL),
        model,
        None,
        config,
        state,
        parameters,
    )?;
    finish_pictures(model, config, objects, out, device, gpu)?;
    let summary = serde_json::json!({
        "category": config.category,
        "model": M::KIND,
        "step": state.step,
        "parameters": parameters,
        "train_seconds": state.train_seconds,
        "last_metrics": state.last,
        "best_held_out": state.best_held_out,
    });
    write_atomically(
        &out.join(files::SUMMARY),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    tracing::info!(
        "finished {} steps in {:.0} s; wrote {}",
        state.step,
        state.train_seconds,
        out.display()
    );
    Ok(())
}

/// The configuration of a resumed run: its own, with the command line's schedule applied (and
/// logged); refused if the command line asks for another experiment (see [`run_folder`]).
fn resumed_config(options: &TrainOptions, meta: &CheckpointMeta) -> Result<TrainConfig> {
    let run = &meta.config;
    let out = options.out.display();
    let requested = options
        .overrides
        .experiment(options.config.clone().unwrap_or_else(|| run.clone()));
    let conflicts = run_folder::experiment_conflicts(&requested, run);
    if !conflicts.is_empty() {
        bail!(
            "cannot resume {out} as a different experiment: the command line asks for {}; resume \
             with the run's own settings (leave out --config, or pass {out}/{}) or start a new run \
             in another --out",
            conflicts.join(", "),
            files::CONFIG
        );
    }
    let config = options.overrides.schedule.apply(run.clone());
    for (key, before, after) in [
        ("train.steps", run.train.steps, config.train.steps),
        (
            "train.checkpoint_every",
            run.train.checkpoint_every,
            config.train.checkpoint_every,
        ),
        (
            "train.log_every",
            run.train.log_every,
            config.train.log_every,
        ),
    ] {
        if before != after {
            tracing::info!("{key}: {before} -> {after} (from the command line)");
        }
    }
    if run.train.lr_schedule == crate::config::LrSchedule::Cosine
        && config.train.steps != run.train.steps
    {
        bail!(
            "cannot change the length of {out}: its cosine learning rate decays to zero at its \
             train.steps ({}), so --steps {} would change the rate of every remaining step; \
             start a new run in another --out",
            run.train.steps,
            config.train.steps
        );
    }
    if config.train.steps < meta.step {
        bail!(
            "{out} is at step {} but --steps {} would end before it; pass --steps of at least {}",
            meta.step,
            config.train.steps,
            meta.step
        );
    }
    Ok(config)
}

/// Scores the model on the held-out batch at the current step, logs it, and writes `best.ckpt` when
/// it is the lowest error so far.
fn score_held_out<M: GenerativeModel>(
    batch: &HeldOutBatch,
    model: &M,
    config: &TrainConfig,
    state: &mut RunState,
    out: &Path,
    parameters: usize,
) -> Result<HeldOutScore> {
    let score = batch.evaluate(&model.valid())?;
    let improved =
        score.mse.is_finite() && state.best_held_out.is_none_or(|best| score.mse < best.mse);
    if improved {
        state.best_held_out = Some(BestHeldOut {
            step: state.step,
            mse: score.mse,
        });
        save_checkpoint(
            &out.join(files::BEST),
            model,
            None,
            config,
            state,
            parameters,
        )?;
    }
    match state.best_held_out {
        Some(best) => tracing::info!(
            "held-out at step {}: pixel mse {:.5}, kl {:.2} (best {:.5} at step {}{})",
            state.step,
            score.mse,
            score.kl,
            best.mse,
            best.step,
            if improved {
                ", written to best.ckpt"
            } else {
                ""
            }
        ),
        None => tracing::warn!(
            "held-out at step {}: pixel mse {} is not finite",
            state.step,
            score.mse
        ),
    }
    Ok(score)
}

/// `SIGINT`, `SIGTERM` or the number.
fn signal_name(signal: i32) -> String {
    match signal {
        2 => "SIGINT".into(),
        15 => "SIGTERM".into(),
        other => format!("signal {other}"),
    }
}

/// The objective's scalar values, read back to the host once per step.
struct ObjectiveValues {
    recon_sse: f64,
    pred_sse: f64,
    kl_prior: f64,
    kl_transition: f64,
    pose_disagreement: Option<f64>,
    pose_contrast: Option<f64>,
    structural_dissimilarity: Option<f64>,
}

impl ObjectiveValues {
    fn read(objective: &Objective) -> Result<Self> {
        let mean = |t: &Tensor<1>| -> Result<f64> {
            let values: Vec<f32> = t
                .clone()
                .detach()
                .into_data()
                .try_into_vec()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            Ok(values.iter().map(|&v| v as f64).sum::<f64>() / values.len().max(1) as f64)
        };
        Ok(Self {
            recon_sse: mean(&objective.reconstruction_sse)?,
            pred_sse: mean(&objective.prediction_sse)?,
            kl_prior: mean(&objective.kl_prior)?,
            kl_transition: mean(&objective.kl_transition)?,
            pose_disagreement: objective.pose_disagreement.as_ref().map(mean).transpose()?,
            pose_contrast: objective.pose_contrast.as_ref().map(mean).transpose()?,
            structural_dissimilarity: objective
                .structural_dissimilarity
                .as_ref()
                .map(mean)
                .transpose()?,
        })
    }

    fn mean_sse(&self) -> f64 {
        0.5 * (self.recon_sse + self.pred_sse)
    }

    fn kl(&self) -> f64 {
        self.kl_prior + self.kl_transition
    }
}

impl Window {
    fn add(
        &mut self,
        terms: &ObjectiveValues,
        loss: f64,
        constraint: f64,
        wait: Duration,
        elapsed: Duration,
    ) {
        self.steps += 1;
        self.loss += loss;
        self.recon_sse += terms.recon_sse;
        self.pred_sse += terms.pred_sse;
        self.kl_prior += terms.kl_prior;
        self.kl_transition += terms.kl_transition;
        // The optional terms: a sum once a step has reported them.
        for (sum, term) in [
            (&mut self.pose_disagreement, terms.pose_disagreement),
            (&mut self.pose_contrast, terms.pose_contrast),
            (
                &mut self.structural_dissimilarity,
                terms.structural_dissimilarity,
            ),
        ] {
            if let Some(value) = term {
                *sum.get_or_insert(0.0) += value;
            }
        }
        self.constraint += constraint;
        self.wait += wait;
        self.elapsed += elapsed;
    }

    fn record(&self, step: u64, lambda: f64, elapsed_seconds: f64) -> StepMetrics {
        let n = self.steps.max(1) as f64;
        let seconds = self.elapsed.as_secs_f64().max(1e-9);
        StepMetrics {
            step,
            loss: self.loss / n,
            recon_mse: self.recon_sse / n / VIEW_LEN as f64,
            pred_mse: self.pred_sse / n / VIEW_LEN as f64,
            kl: (self.kl_prior + self.kl_transition) / n,
            kl_prior: self.kl_prior / n,
            kl_transition: self.kl_transition / n,
            lambda,
            constraint: self.constraint / n,
            steps_per_second: self.steps as f64 / seconds,
            data_wait: self.wait.as_secs_f64() / seconds,
            elapsed_seconds,
            learning_rate: None,
            held_out_mse: None,
            held_out_kl: None,
            pose_disagreement: self.pose_disagreement.map(|d| d / n),
            pose_contrast: self.pose_contrast.map(|c| c / n),
            structural_dissimilarity: self.structural_dissimilarity.map(|d| d / n),
        }
    }
}

/// Where a run reports as it trains: its metrics file, the progress line and the live metrics,
/// with the sums of the steps since the last record.
struct Reports {
    log: MetricsLog,
    progress: Progress,
    live: Arc<Mutex<LiveMetrics>>,
    window: Window,
    images_per_batch: u64,
}

impl Reports {
    /// Counts one finished step.
    fn count_step(
        &mut self,
        terms: &ObjectiveValues,
        loss: f64,
        constraint: f64,
        waited: Duration,
        elapsed: Duration,
    ) {
        self.window.add(terms, loss, constraint, waited, elapsed);
        let mut live = self.live.lock().expect("metrics lock");
        live.steps_total += 1;
        live.rendered_images_total += self.images_per_batch;
        live.data_wait_seconds_total += waited.as_secs_f64();
    }

    /// Writes the record of the steps since the last one, with the held-out score when one was
    /// taken at this step, to every report, and returns it.
    fn record(
        &mut self,
        state: &RunState,
        learning_rate: f64,
        scored: Option<HeldOutScore>,
    ) -> Result<StepMetrics> {
        let mut record = self
            .window
            .record(state.step, state.geco.lambda, state.train_seconds);
        record.learning_rate = Some(learning_rate);
        if let Some(score) = scored {
            record.held_out_mse = Some(score.mse);
            record.held_out_kl = Some(score.kl);
            self.live.lock().expect("metrics lock").held_out = Some((state.step, score.mse));
        }
        self.log
            .append(&record)
            .with_context(|| format!("cannot append to {}", self.log.path().display()))?;
        self.progress.report(&record);
        self.live.lock().expect("metrics lock").latest = Some(record.clone());
        self.window = Window::default();
        Ok(record)
    }
}

/// One step's loss: the tensor to differentiate and its values read back.
struct StepLoss {
    /// The GECO loss, with λ held constant.
    loss: Tensor<1>,
    /// The objective's terms.
    terms: ObjectiveValues,
    /// The GECO constraint `SSE − tolerance`.
    constraint: f64,
    /// The loss's value, read back from `loss` (one formula, [`geco_loss`]'s).
    value: f64,
}

/// The GECO loss of a step's objective with its values read back; an error (the last
/// checkpoint in `out` intact) when the loss is not finite.
fn finite_loss(objective: &Objective, state: &RunState, out: &Path) -> Result<StepLoss> {
    let terms = ObjectiveValues::read(objective)?;
    let constraint = state.geco.constraint(terms.mean_sse());
    let loss = geco_loss(objective, &state.geco);
    let loss_value = f64::from(loss.clone().into_scalar::<f32>());
    if !loss_value.is_finite() {
        bail!(
            "the loss became {loss_value} at step {} (reconstruction SSE {}, KL {}); the last checkpoint in {} is intact",
            state.step,
            terms.mean_sse(),
            terms.kl(),
            out.display()
        );
    }
    Ok(StepLoss {
        loss,
        terms,
        constraint,
        value: loss_value,
    })
}

/// Log lines with rate and ETA.
struct Progress {
    first_step: u64,
    target: u64,
    started: Instant,
}

impl Progress {
    fn new(first_step: u64, target: u64) -> Self {
        Self {
            first_step,
            target,
            started: Instant::now(),
        }
    }

    fn report(&self, m: &StepMetrics) {
        let done = (m.step - self.first_step) as f64;
        let rate = done / self.started.elapsed().as_secs_f64().max(1e-9);
        let eta = (self.target.saturating_sub(m.step)) as f64 / rate.max(1e-9);
        tracing::info!(
            "step {}/{} loss {:.1} recon_mse {:.5} pred_mse {:.5} kl {:.2} (prior {:.2}, transition {:.2}) lambda {:.3} | {:.2} steps/s, data wait {:.1}%, ETA {}",
            m.step,
            self.target,
            m.loss,
            m.recon_mse,
            m.pred_mse,
            m.kl,
            m.kl_prior,
            m.kl_transition,
            m.lambda,
            rate,
            100.0 * m.data_wait,
            format_duration(eta)
        );
    }
}

fn save_checkpoint<M: GenerativeModel>(
    path: &Path,
    model: &M,
    optimizer: Option<&burn::optim::ModuleOptimizer>,
    config: &TrainConfig,
    state: &RunState,
    parameters: usize,
) -> Result<()> {
    let model_bytes = model.clone().into_record().into_bytes()?.to_vec();
    let optimizer_bytes = match optimizer {
        Some(o) => o.into_bytes()?.to_vec(),
        None => Vec::new(),
    };
    let checkpoint = Checkpoint {
        meta: CheckpointMeta {
            model: M::KIND,
            step: state.step,
            config: config.clone(),
            geco: state.geco.clone(),
            rng: RngState {
                seed: config.seed,
                next_step: state.step,
            },
            parameters,
            train_seconds: state.train_seconds,
            last_metrics: state
                .last
                .as_ref()
                .map(|m| serde_json::to_value(m).expect("metrics serialise")),
            best_held_out: state.best_held_out,
            refit: None,
        },
        model: model_bytes,
        optimizer: optimizer_bytes,
    };
    checkpoint.save(path)?;
    Ok(())
}

/// The `recon.png` sheet of the model in a checkpoint file, on `count` test samples of its
/// category, computed on the CPU.
pub fn checkpoint_sheet(path: &Path, count: usize) -> Result<image::RgbImage> {
    fn sheet<M: GenerativeModel>(
        checkpoint: Checkpoint,
        path: &Path,
        count: usize,
    ) -> Result<image::RgbImage> {
        let device = Device::flex();
        let (model, meta) = model_from_checkpoint::<M>(checkpoint, path, &device)?;
        let objects = MeshLibrary::open(meta.config.mesh_selection())?;
        reconstruction_sheet(&model, &meta.config, &objects, &device, None, count)
    }
    let checkpoint = Checkpoint::load(path)?;
    match checkpoint.meta.model {
        ModelKind::Vae => sheet::<Vae>(checkpoint, path, count),
        ModelKind::Gqn => sheet::<Gqn>(checkpoint, path, count),
        ModelKind::Vaesp => sheet::<Vaesp>(checkpoint, path, count),
    }
}

fn finish_pictures<M: GenerativeModel>(
    model: &M,
    config: &TrainConfig,
    objects: &MeshLibrary,
    out: &Path,
    device: &Device,
    gpu: Option<crate::render::GpuContext>,
) -> Result<()> {
    let sheet = reconstruction_sheet(
        &model.valid(),
        config,
        objects,
        &device.clone().inner(),
        gpu,
        8,
    )?;
    crate::render::save_png(&sheet, &out.join(files::RECON))?;
    let records = read_metrics(&out.join(files::METRICS))?;
    crate::render::save_png(&curves_chart(&records), &out.join(files::CURVES))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::load_model;
    use crate::mesh::procedural::Category;
    use crate::model::test_support::random_batch;

    fn values(t: Tensor<4>) -> Vec<f32> {
        t.into_data().try_into_vec().unwrap()
    }

    /// The loss's value is GECO's `KL + λ·(SSE − tolerance)` plus the weighted terms, read back
    /// from the tensor that is differentiated; a NaN anywhere is an error that names the step
    /// and says the last checkpoint is intact.
    #[test]
    fn a_steps_loss_is_the_geco_loss_and_a_nan_one_is_an_error() {
        let device = Device::flex();
        let one = |v: f32| Tensor::<1>::from_floats([v], &device);
        let mut config = TrainConfig::for_category(Category::Can);
        config.geco.pose_agreement = 0.0;
        config.geco.pose_contrast = 10.0;
        let state = RunState::new(&config);
        let objective = |kl_prior: f32| Objective {
            reconstruction_sse: Tensor::<1>::from_floats([100.0, 300.0], &device),
            prediction_sse: Tensor::<1>::from_floats([200.0, 200.0], &device),
            kl_prior: one(kl_prior),
            kl_transition: one(5.0),
            pose_disagreement: Some(one(7.0)),
            pose_contrast: Some(one(0.5)),
            structural_dissimilarity: None,
        };
        let out = Path::new("run-folder");
        let step = finite_loss(&objective(20.0), &state, out).unwrap();
        let (lambda, tolerance) = (state.geco.lambda, config.geco.tolerance);
        // Mean SSE 200; the pose disagreement weighs 0 here, the contrast 10.
        let expected = 25.0 + 10.0 * 0.5 + lambda * (200.0 - tolerance);
        assert!(
            (step.value - expected).abs() <= 1e-5 * expected.abs(),
            "{} against {expected}",
            step.value
        );
        assert_eq!(step.constraint, 200.0 - tolerance);
        let err = finite_loss(&objective(f32::NAN), &state, out)
            .err()
            .expect("a NaN loss is an error")
            .to_string();
        assert!(err.contains("the loss became NaN at step 0"), "{err}");
        assert!(err.contains("run-folder is intact"), "{err}");
    }

    #[test]
    fn checkpoint_round_trip_gives_bit_identical_outputs_and_updates() {
        let device = Device::flex().autodiff();
        let config = TrainConfig::for_category(Category::Mug);
        device.seed(1);
        let mut model = Vaesp::init(&config.model, &device);
        let mut optimizer = AdamConfig::new().with_epsilon(1e-8).init();
        let geco = Geco::new(&config.geco);
        let batch = random_batch(2, true, &device);
        let step = |model: Vaesp, optimizer: &mut burn::optim::ModuleOptimizer, i: u64| {
            let loss = geco_loss(
                &model.objective(
                    &batch,
                    &mut Noise::for_step(0, i, &device),
                    config.geco.image_error(),
                ),
                &geco,
            );
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            optimizer.step(1e-3, model, grads)
        };
        model = step(model, &mut optimizer, 0);
        let state = RunState {
            step: 1,
            geco: geco.clone(),
            train_seconds: 0.5,
            last: None,
            best_held_out: None,
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(files::CHECKPOINT);
        save_checkpoint(
            &path,
            &model,
            Some(&optimizer),
            &config,
            &state,
            model.num_params(),
        )
        .unwrap();

        let (loaded, meta) = load_model::<Vaesp>(&path, &device).unwrap();
        assert_eq!(
            (meta.step, meta.model, meta.config),
            (1, ModelKind::Vaesp, config.clone())
        );
        let outputs = |m: &Vaesp| {
            let r = m.reconstruct(batch.first.clone(), batch.first_pose.clone());
            let p = m.predict(
                batch.first.clone(),
                batch.action.clone(),
                batch.next_pose.clone(),
            );
            (values(r), values(p))
        };
        assert_eq!(outputs(&model), outputs(&loaded));

        // The optimiser state comes back too: one more step from the saved state equals one more
        // step of the original.
        let checkpoint = Checkpoint::load(&path).unwrap();
        let mut restored_optimizer = AdamConfig::new()
            .with_epsilon(1e-8)
            .init()
            .from_bytes(Bytes::from_bytes_vec(checkpoint.optimizer))
            .unwrap();
        let continued = step(model, &mut optimizer, 1);
        let resumed = step(loaded, &mut restored_optimizer, 1);
        assert_eq!(outputs(&continued), outputs(&resumed));

        assert!(
            load_model::<Vae>(&path, &device)
                .unwrap_err()
                .to_string()
                .contains("vaesp")
        );
    }

    /// A fine-tune (`[train] init_from`) starts from the source's weights exactly, and refuses a
    /// source of another kind, another architecture, or one refitted for the planner.
    #[test]
    fn a_fine_tune_starts_from_the_source_weights_and_refuses_a_mismatch() {
        let device = Device::flex();
        let config = TrainConfig::for_category(Category::Mug);
        device.seed(2);
        let source = Vaesp::init(&config.model, &device);
        let state = RunState::new(&config);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(files::CHECKPOINT);
        let save = |config: &TrainConfig| {
            save_checkpoint(&path, &source, None, config, &state, 0).unwrap()
        };
        save(&config);
        let batch = random_batch(2, true, &device);
        let output =
            |m: &Vaesp| values(m.reconstruct(batch.first.clone(), batch.first_pose.clone()));
        // What the fine-tune would hold had it kept its own fresh weights from this seed.
        device.seed(3);
        let fresh = Vaesp::init(&config.model, &device);
        assert_ne!(
            output(&fresh),
            output(&source),
            "two seeds gave the same weights"
        );
        device.seed(3);
        let started: Vaesp = fine_tune_start(&path, &config, &device).unwrap();
        assert_eq!(output(&started), output(&source));

        let error = |result: Result<Vae>| format!("{:#}", result.unwrap_err());
        assert!(error(fine_tune_start(&path, &config, &device)).contains("holds a vaesp model"));
        let mut wider = config.clone();
        wider.model.encoder_channels[0] = 8;
        save(&wider);
        let message = format!(
            "{:#}",
            fine_tune_start::<Vaesp>(&path, &config, &device).unwrap_err()
        );
        assert!(message.contains("another architecture"), "{message}");

        save(&config);
        let mut checkpoint = Checkpoint::load(&path).unwrap();
        checkpoint.meta.refit = Some(crate::checkpoint::RefitRecord {
            steps: 10,
            planned_steps: None,
            batch_size: 2,
            learning_rate: 1e-3,
            held_out_kl_before: 1.0,
            held_out_kl_after: 0.5,
            seconds: 1.0,
        });
        checkpoint.save(&path).unwrap();
        let message = format!(
            "{:#}",
            fine_tune_start::<Vaesp>(&path, &config, &device).unwrap_err()
        );
        assert!(message.contains("refitted planner transition"), "{message}");
    }
}
