//! A run folder as a job scheduler expects it: one writer at a time, no results left over from an
//! earlier finish, and a resume that continues *the run* rather than whatever the command line says.
//!
//! The resume rule: a resumed run keeps its own resolved configuration (the one in its checkpoint).
//! A config file or flag that would change the experiment — category, model, seed, batch size,
//! learning rate, architecture, GECO, data — is refused with a message naming every conflicting key.
//! The schedule (total steps, checkpoint and log intervals) and the metrics address may change:
//! given on the command line they are applied and logged; a config file's schedule is not taken
//! (a config file says how to *start* a run, and its 6,000 steps must not stretch a 30-step run).

use std::fs::{File, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::Path;

use anyhow::{Context, Result, bail};

use super::files;
use crate::config::TrainConfig;

/// The exclusive lock on a run folder, held for the life of the job.
///
/// It is an OS file lock (`flock` on Unix) on `RUN/.lock`: the kernel releases it when the process
/// ends however it ends, so a run killed with SIGKILL can be resumed at once, while a second job on
/// the same folder fails straight away, naming the holder's PID (written into the file).
#[derive(Debug)]
pub struct RunLock {
    _file: File,
}

/// The lock file's name inside a run folder.
pub const LOCK: &str = ".lock";

impl RunLock {
    /// Takes the lock on `folder` (which must exist), or fails naming the job that holds it.
    pub fn acquire(folder: &Path) -> Result<Self> {
        let path = folder.join(LOCK);
        let mut file = File::options()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open the run lock {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                let who = if holder.is_empty() {
                    "another process".to_string()
                } else {
                    format!("process {holder}")
                };
                bail!(
                    "run folder {} is in use by another training job ({who}); wait for it to \
                     finish or choose another --out",
                    folder.display()
                );
            }
            Err(TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("cannot lock {}", path.display()));
            }
        }
        file.set_len(0)?;
        file.rewind()?;
        write!(file, "{}", std::process::id())?;
        file.flush()?;
        Ok(Self { _file: file })
    }
}

/// Removes what an earlier finish left (`model.ckpt`, `summary.json`, `recon.png`, `curves.png`),
/// so that no later stage mixes a finished model with a checkpoint that has moved on. Returns the
/// names removed.
pub fn remove_finished_results(folder: &Path) -> Result<Vec<&'static str>> {
    let mut removed = Vec::new();
    for name in [files::MODEL, files::SUMMARY, files::RECON, files::CURVES] {
        let path = folder.join(name);
        match std::fs::remove_file(&path) {
            Ok(()) => removed.push(name),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                return Err(e)
                    .with_context(|| format!("cannot remove the stale {}", path.display()));
            }
        }
    }
    Ok(removed)
}

/// The schedule values a command line gave explicitly (each `None` when not given).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ScheduleOverrides {
    /// `--steps`: total optimisation steps.
    pub steps: Option<u64>,
    /// `--checkpoint-every`.
    pub checkpoint_every: Option<u64>,
    /// `--log-every`.
    pub log_every: Option<u64>,
}

impl ScheduleOverrides {
    /// `config` with these values applied.
    pub fn apply(&self, mut config: TrainConfig) -> TrainConfig {
        let t = &mut config.train;
        t.steps = self.steps.unwrap_or(t.steps);
        t.checkpoint_every = self.checkpoint_every.unwrap_or(t.checkpoint_every);
        t.log_every = self.log_every.unwrap_or(t.log_every);
        config
    }
}

/// The keys that may differ between a resumed run and the command line that resumes it.
const SCHEDULE_KEYS: [&str; 3] = ["train.steps", "train.checkpoint_every", "train.log_every"];

/// Every key, other than the schedule's, whose value differs between `requested` and the run's
/// own `run` configuration, as `key = requested (the run has run)`.
pub fn experiment_conflicts(requested: &TrainConfig, run: &TrainConfig) -> Vec<String> {
    let as_value = |c: &TrainConfig| toml::Value::try_from(c).expect("a TrainConfig serialises");
    let mut conflicts = Vec::new();
    differences("", &as_value(requested), &as_value(run), &mut conflicts);
    conflicts.retain(|(key, _)| !SCHEDULE_KEYS.contains(&key.as_str()));
    conflicts
        .into_iter()
        .map(|(key, text)| format!("{key} = {text}"))
        .collect()
}

fn differences(prefix: &str, a: &toml::Value, b: &toml::Value, out: &mut Vec<(String, String)>) {
    match (a, b) {
        (toml::Value::Table(a), toml::Value::Table(b)) => {
            let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
            keys.sort();
            keys.dedup();
            for key in keys {
                let name = if prefix.is_empty() {
                    key.clone()
                } else {
                    format!("{prefix}.{key}")
                };
                match (a.get(key), b.get(key)) {
                    (Some(x), Some(y)) => differences(&name, x, y, out),
                    (x, y) => out.push((name, describe(x, y))),
                }
            }
        }
        _ if a != b => out.push((prefix.to_string(), describe(Some(a), Some(b)))),
        _ => {}
    }
}

fn describe(requested: Option<&toml::Value>, run: Option<&toml::Value>) -> String {
    let text = |v: Option<&toml::Value>| v.map_or("(not set)".to_string(), |v| v.to_string());
    format!("{} (the run has {})", text(requested), text(run))
}

/// The command that resumes the run of `model` in `folder`.
pub fn resume_command(model: &str, folder: &Path) -> String {
    format!(
        "shapepose train --model {model} --out {} --resume",
        folder.display()
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::procedural::Category;

    #[test]
    fn conflicts_name_every_experiment_key_and_ignore_the_schedule() {
        let run = TrainConfig::for_category(Category::Can);
        let mut requested = run.clone();
        requested.train.steps = 99;
        requested.train.log_every = 3;
        assert!(experiment_conflicts(&requested, &run).is_empty());

        requested.category = Category::Mug;
        requested.train.batch_size = 4;
        requested.geco.tolerance = 1.0;
        let conflicts = experiment_conflicts(&requested, &run);
        assert_eq!(conflicts.len(), 3, "{conflicts:?}");
        assert!(conflicts.contains(&"category = \"mug\" (the run has \"can\")".to_string()));
        assert!(conflicts.contains(&"train.batch_size = 4 (the run has 32)".to_string()));
        assert!(
            conflicts
                .iter()
                .any(|c| c.starts_with("geco.tolerance = 1.0"))
        );
    }

    #[test]
    fn schedule_overrides_apply_only_what_was_given() {
        let config = TrainConfig::for_category(Category::Can);
        let given = ScheduleOverrides {
            steps: Some(7),
            ..Default::default()
        };
        let applied = given.apply(config.clone());
        assert_eq!(applied.train.steps, 7);
        assert_eq!(applied.train.log_every, config.train.log_every);
    }

    #[test]
    fn a_second_lock_on_a_folder_fails_naming_the_holder_and_the_first_release_frees_it() {
        let dir = tempfile::tempdir().unwrap();
        let first = RunLock::acquire(dir.path()).unwrap();
        let err = RunLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("in use by another training job")
                && err.contains(&std::process::id().to_string()),
            "{err}"
        );
        drop(first);
        RunLock::acquire(dir.path()).unwrap();
    }

    #[test]
    fn finished_results_are_removed_and_named() {
        let dir = tempfile::tempdir().unwrap();
        for name in [files::MODEL, files::RECON, files::CHECKPOINT] {
            std::fs::write(dir.path().join(name), b"x").unwrap();
        }
        let removed = remove_finished_results(dir.path()).unwrap();
        assert_eq!(removed, [files::MODEL, files::RECON]);
        assert!(dir.path().join(files::CHECKPOINT).exists());
        assert!(!dir.path().join(files::MODEL).exists());
    }
}
