//! The refit: a second, short stage after joint training that gives a VAE or VAEsp a belief
//! transition, the planner's, fitted to its frozen encoder.
//!
//! The planner scores a candidate by the belief its transition predicts against the preferred
//! image's posterior, so it needs the transition to predict where the encoder would put the next
//! view. Jointly trained, the transition does not: it learns from a KL term of weight one beside
//! an image error that GECO weights by up to 100 (the colour-faithful generalising runs keep the
//! multiplier at that cap), so it predicts latents that the decoder draws well, far from the
//! encoder's beliefs (held-out transition KL about 200 nats on the generalising can VAEsp). The
//! evaluation's `(encoded views)` rows measure what a transition that predicted the encoder's
//! belief exactly would reach; on the generalising can and mug VAEsps it came within 5-6x of the
//! oracle where the joint transition's plans reached at 10-19x.
//!
//! Fitting the joint transition itself to the encoder closed that gap but cost the one-step
//! predictions (can: SSIM 0.806 -> 0.746, MSE 0.0039 -> 0.0097), and adding the decoded error to
//! its loss kept the predictions and lost the reach again (docs/training.md). So the refit adds
//! a second transition, initialised as a copy of the joint one, trained alone on fresh view pairs
//! of the run's training objects with [`GenerativeModel::transition_fit`]; the planner's beliefs
//! come from it ([`GenerativeModel::predict_belief`]), the imagined views from the joint one
//! ([`GenerativeModel::imagined_latent`]). Encoder, decoder and joint transition keep their
//! weights.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicI32;
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;

use crate::checkpoint::{Checkpoint, RefitRecord, files, model_from_checkpoint, write_atomically};
use crate::config::{LrSchedule, TrainConfig};
use crate::data::{BatchRenderer, DataSource, Prefetcher, plan_batch};
use crate::mesh::library::{MeshLibrary, Split};
use crate::model::{
    ComputeDevice, GenerativeModel, LatentLayout, ModelKind, Observations, Vae, Vaesp,
};
use crate::progress::ProgressLog;

/// Mixed into the run's seed for the refit's training pairs, so they are not the joint run's.
const REFIT_STREAM: u64 = 0x7265_6669_7400_0000;

/// Mixed into the run's seed for the refit's held-out pairs.
const REFIT_HELD_OUT_STREAM: u64 = 0x7265_6669_7468_6f00;

/// View pairs of the held-out figure, scored before and after the refit.
const HELD_OUT_PAIRS: usize = 256;

/// What `shapepose refit` does.
#[derive(Debug, Clone)]
pub struct RefitOptions {
    /// The trained run: its `checkpoint.ckpt` (the joint training's last weights) where it has
    /// one, else its `model.ckpt`.
    pub run: PathBuf,
    /// Where the refitted `model.ckpt` goes (with `config.toml`); `None`: the run folder itself,
    /// which needs the run's `checkpoint.ckpt` to keep the joint weights.
    pub out: Option<PathBuf>,
    /// Optimisation steps.
    pub steps: u64,
    /// View pairs per step.
    pub batch_size: usize,
    /// Peak learning rate, decayed to zero by a cosine over the steps.
    pub learning_rate: f64,
    /// Where the tensors live.
    pub device: ComputeDevice,
    /// Set to a signal's number (by a handler), it stops the refit after the current step, which
    /// then writes the transition it has, recording the steps it took of those planned.
    pub interrupt: Option<Arc<AtomicI32>>,
}

impl Default for RefitOptions {
    /// 4,000 steps of 128 pairs at 1e-3. On the generalising can VAEsp the held-out transition KL
    /// fell 196 -> 20 nats in 300 steps and 17 in 1,500 (reach 0.0046 -> 0.0037); on the mug,
    /// 1,500 steps left the 5-step closed loop 21.7 degrees from the goal, 4,000 steps 10.7
    /// (docs/training.md).
    fn default() -> Self {
        Self {
            run: PathBuf::new(),
            out: None,
            steps: 4_000,
            batch_size: 128,
            learning_rate: 1e-3,
            device: ComputeDevice::Cpu,
            interrupt: None,
        }
    }
}

/// What a refit did: where it wrote the model, and its record (also kept in the checkpoint).
#[derive(Debug, Clone)]
pub struct RefitSummary {
    /// The refitted `model.ckpt`.
    pub model: PathBuf,
    /// Steps, batch, learning rate, held-out loss before and after, seconds.
    pub record: RefitRecord,
    /// The signal that stopped the refit before its planned steps, if one did.
    pub interrupted_by: Option<i32>,
}

/// Fits a belief transition to the encoder of the finished model in `options.run` and writes the
/// result (see the module documentation).
pub fn refit(options: &RefitOptions) -> Result<RefitSummary> {
    ensure!(options.steps > 0, "a refit needs at least one step");
    ensure!(
        options.batch_size > 0,
        "a refit needs at least one pair per step"
    );
    ensure!(
        options.learning_rate.is_finite() && options.learning_rate > 0.0,
        "the refit's learning rate must be a positive number, not {}",
        options.learning_rate
    );
    let (source, checkpoint) = joint_checkpoint(&options.run)?;
    let out = options.out.clone().unwrap_or_else(|| options.run.clone());
    if same_folder(&out, &options.run) && source.ends_with(files::MODEL) {
        bail!(
            "{} holds no {} (the joint training's weights), so refitting in place would replace its \
             only copy of the model; pass --out, another folder",
            options.run.display(),
            files::CHECKPOINT
        );
    }
    match checkpoint.meta.model {
        ModelKind::Vae => run::<Vae>(options, &source, checkpoint, &out),
        ModelKind::Vaesp => run::<Vaesp>(options, &source, checkpoint, &out),
        ModelKind::Gqn => bail!(
            "{} holds a GQN, which has no transition to refit (its latent does not depend on the \
             viewpoint)",
            source.display()
        ),
    }
}

/// The joint training's weights in `run`: `checkpoint.ckpt`, else `model.ckpt`; refused when
/// they were refitted already (a refit starts from the joint weights, so that it can be rerun)
/// or the run has not finished.
fn joint_checkpoint(run: &Path) -> Result<(PathBuf, Checkpoint)> {
    let source = crate::checkpoint::find_checkpoint(run, [files::CHECKPOINT, files::MODEL])?;
    let checkpoint = Checkpoint::load(&source)?;
    if checkpoint.meta.refit.is_some() {
        bail!(
            "{} was refitted already; refit the run's joint weights (its {}) instead",
            source.display(),
            files::CHECKPOINT
        );
    }
    let (step, steps) = (checkpoint.meta.step, checkpoint.meta.config.train.steps);
    if step < steps {
        bail!(
            "{} is a run still training (step {step} of {steps}); finish it ({}) before refitting",
            source.display(),
            super::run_folder::resume_command(checkpoint.meta.model.name(), run)
        );
    }
    Ok((source, checkpoint))
}

/// Whether two paths name one folder (compared canonically where both exist).
fn same_folder(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

fn run<M: GenerativeModel>(
    options: &RefitOptions,
    source: &Path,
    checkpoint: Checkpoint,
    out: &Path,
) -> Result<RefitSummary> {
    let started = Instant::now();
    let meta = checkpoint.meta.clone();
    let config = &meta.config;
    let objects = Arc::new(
        MeshLibrary::open(config.mesh_selection()).context("cannot load the run's meshes")?,
    );
    let (device, gpu) = options.device.open(true)?;
    let (model, _) = model_from_checkpoint::<M>(checkpoint, source, &device)?;
    let mut model = model
        .with_belief_transition()
        .only_belief_transition_trains();
    let layout = LatentLayout::of(M::KIND, &config.model);

    let held_out = held_out_pairs(config, &objects, gpu.clone(), &device)?;
    let score = |model: &M| -> Result<f64> {
        let kl = model
            .valid()
            .transition_fit(&held_out, layout)
            .context("this model has no transition")?;
        Ok(f64::from(kl.into_scalar::<f32>()))
    };
    let before = score(&model)?;
    tracing::info!(
        "fitting a belief transition to the encoder of {} ({} {}, step {}) for {} steps of {} \
         pairs; held-out transition KL {before:.3}",
        source.display(),
        config.category,
        M::KIND,
        meta.step,
        options.steps,
        options.batch_size
    );

    let pairs = DataSource {
        batch_size: options.batch_size,
        with_partner: false,
        seed: config.seed ^ REFIT_STREAM,
        ..DataSource::for_run(config, M::KIND, objects.clone())
    };
    let schedule = crate::config::ScheduleConfig {
        learning_rate: options.learning_rate,
        steps: options.steps,
        lr_schedule: LrSchedule::Cosine,
        warmup_steps: 0,
        ..config.train.clone()
    };
    let mut prefetcher = Prefetcher::start(pairs, gpu, 0, config.data.prefetch);
    let mut optimizer = AdamConfig::new().with_epsilon(1e-8).init();
    let mut progress = ProgressLog::new("refit: steps", options.steps as usize);
    let mut taken = 0;
    let mut interrupted_by = None;
    for step in 0..options.steps {
        if let Some(signal) = super::signal_received(options.interrupt.as_ref()) {
            interrupted_by = Some(signal);
            break;
        }
        let (batch, _) = prefetcher.next_batch()?;
        let loss = model
            .transition_fit(&batch.into_observations(&device), layout)
            .context("this model has no transition")?;
        let value = f64::from(loss.clone().into_scalar::<f32>());
        ensure!(
            value.is_finite(),
            "the refit's loss is {value} at step {step}: the transition diverged (try a lower \
             --learning-rate); nothing was written"
        );
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optimizer.step(schedule.learning_rate_at(step), model, grads);
        taken = step + 1;
        progress.tick(taken as usize);
    }
    drop(prefetcher);
    if let Some(signal) = interrupted_by {
        ensure!(
            taken > 0,
            "stopped by signal {signal} before the refit's first step; nothing was written"
        );
        let existing = out.join(files::MODEL);
        if let Ok(previous) = Checkpoint::load(&existing)
            && previous
                .meta
                .refit
                .is_some_and(|r| r.planned_steps.is_none())
        {
            bail!(
                "stopped by signal {signal} after {taken} of {} steps; {} holds a finished refit, \
                 which a partial one would replace, so nothing was written",
                options.steps,
                existing.display()
            );
        }
        tracing::warn!(
            "stopped by signal {signal} after {taken} of {} steps; writing the transition fitted \
             so far (run the refit again for all of them: it starts from the joint weights)",
            options.steps
        );
    }
    let after = score(&model)?;

    let record = RefitRecord {
        steps: taken,
        planned_steps: interrupted_by.map(|_| options.steps),
        batch_size: options.batch_size,
        learning_rate: options.learning_rate,
        held_out_kl_before: before,
        held_out_kl_after: after,
        seconds: started.elapsed().as_secs_f64(),
    };
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create the output folder {}", out.display()))?;
    let model_path = out.join(files::MODEL);
    Checkpoint {
        meta: crate::checkpoint::CheckpointMeta {
            refit: Some(record),
            parameters: model.num_params(),
            ..meta.clone()
        },
        model: model.into_record().into_bytes()?.to_vec(),
        optimizer: Vec::new(),
    }
    .save(&model_path)?;
    if !same_folder(out, &options.run) {
        write_atomically(&out.join(files::CONFIG), config.to_toml().as_bytes())?;
    }
    tracing::info!(
        "refitted in {:.0} s: held-out transition KL {before:.3} -> {after:.3}; wrote {}",
        record.seconds,
        model_path.display()
    );
    Ok(RefitSummary {
        model: model_path,
        record,
        interrupted_by,
    })
}

/// The fixed held-out pairs of the refit's figure: of the run's validation objects where it has
/// them (procedural runs), else of its training objects from a stream of their own (runs on
/// meshes on disk have no validation split), on `device`.
fn held_out_pairs(
    config: &TrainConfig,
    objects: &Arc<MeshLibrary>,
    gpu: Option<crate::render::GpuContext>,
    device: &Device,
) -> Result<Observations> {
    let split = if objects.is_empty(Split::Validation) {
        tracing::warn!(
            "no validation objects (a run on meshes on disk has none): the refit's held-out pairs \
             are views of training objects"
        );
        Split::Train
    } else {
        Split::Validation
    };
    let source = DataSource {
        split,
        batch_size: HELD_OUT_PAIRS,
        with_partner: false,
        seed: config.seed ^ REFIT_HELD_OUT_STREAM,
        ..DataSource::for_run(config, ModelKind::Vae, objects.clone())
    };
    let batch = BatchRenderer::new(&source, gpu)?
        .render(0, plan_batch(&source, 0))
        .context("cannot render the refit's held-out pairs")?;
    Ok(batch.into_observations(&device.clone().inner()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::test_support::save_metadata_only;
    use crate::mesh::procedural::Category;

    /// A checkpoint file of an untrained can VAE at `step` in `dir`, named `file`, of a run of
    /// `steps` steps.
    fn save(dir: &Path, file: &str, step: u64, steps: u64) {
        let mut config = TrainConfig::for_category(Category::Can);
        config.train.steps = steps;
        save_metadata_only(&dir.join(file), ModelKind::Vae, config, step);
    }

    #[test]
    fn a_run_still_training_is_refused_and_named_with_its_resume_command() {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path(), files::CHECKPOINT, 10, 4000);
        let err = joint_checkpoint(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("still training (step 10 of 4000)") && err.contains("--resume"),
            "{err}"
        );
        // At its last step the run is finished, and its joint weights are the refit's source.
        save(dir.path(), files::CHECKPOINT, 4000, 4000);
        let (source, _) = joint_checkpoint(dir.path()).unwrap();
        assert!(source.ends_with(files::CHECKPOINT));
    }
}
