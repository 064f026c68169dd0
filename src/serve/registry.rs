//! The models a server serves: every checkpoint under its runs folder, found by walking the
//! folder, identified by the category and model its own metadata names (not by folder names),
//! each behind a [`ModelWorker`]. [`ModelRegistry::refresh`] reloads checkpoints that appeared
//! or changed; one that cannot be loaded (half-written, corrupt) is skipped with a logged error
//! while the model it would replace keeps serving.
//!
//! Two checkpoints may name the same (category, model), e.g. `models/can-vaesp/` (the
//! generalising default) and `models/paper/can-vaesp/` (the paper's protocol): the one nearer
//! the root serves, and at the same depth the more recently written one (a training job's newer
//! checkpoint).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{SystemTime, UNIX_EPOCH};

use burn::prelude::Device;

use super::metrics::ServiceMetrics;
use super::proto;
use super::worker::{ModelWorker, WorkerSettings};
use crate::agent::Agent;
use crate::checkpoint::{Checkpoint, files};
use crate::mesh::procedural::Category;
use crate::model::{LatentLayout, ModelKind};

/// How deep below the runs folder checkpoints are looked for.
const MAX_DEPTH: usize = 4;

/// One served model.
pub struct ServedModel {
    /// The category it was trained on.
    pub category: Category,
    /// Which model.
    pub kind: ModelKind,
    /// What its latent columns mean.
    pub layout: LatentLayout,
    /// Its description for `GET /v1/models`.
    pub info: proto::ModelInfo,
    /// The viewpoint ranges it was trained on (where its plans draw candidates).
    pub ranges: crate::camera::ViewpointRanges,
    /// Its thread.
    pub worker: ModelWorker,
}

/// When and how big a checkpoint file was when last read: a change means "load it again".
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct FileStamp {
    modified: SystemTime,
    len: u64,
}

impl FileStamp {
    fn of(path: &Path) -> Option<Self> {
        let meta = std::fs::metadata(path).ok()?;
        Some(Self {
            modified: meta.modified().ok()?,
            len: meta.len(),
        })
    }
}

/// A loaded model and the file it came from.
struct Entry {
    model: Arc<ServedModel>,
    file: PathBuf,
    stamp: FileStamp,
}

/// What one [`ModelRegistry::refresh`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RefreshSummary {
    /// Checkpoints loaded (new or changed).
    pub loaded: Vec<PathBuf>,
    /// Checkpoints that failed to load, with the reason.
    pub failed: Vec<(PathBuf, String)>,
    /// Checkpoints not served because another one of the same model takes precedence.
    pub shadowed: Vec<PathBuf>,
    /// Models unloaded because their file disappeared.
    pub removed: usize,
}

/// The served models, keyed by (category, model).
pub struct ModelRegistry {
    root: PathBuf,
    device: Device,
    settings: WorkerSettings,
    metrics: Arc<ServiceMetrics>,
    models: RwLock<HashMap<(Category, ModelKind), Entry>>,
    /// Files that failed to load, as they were then, so that each is reported once, not on
    /// every refresh.
    failed: Mutex<HashMap<PathBuf, FileStamp>>,
    /// Files shadowed by another checkpoint of their model, reconsidered once a model is
    /// unloaded.
    shadowed: Mutex<HashMap<PathBuf, FileStamp>>,
    /// Links under the root that were not followed, each logged once.
    skipped_links: Mutex<std::collections::HashSet<PathBuf>>,
}

impl ModelRegistry {
    /// An empty registry over the checkpoints under `root`; call [`refresh`](Self::refresh) to
    /// load them.
    pub fn new(
        root: &Path,
        device: Device,
        settings: WorkerSettings,
        metrics: Arc<ServiceMetrics>,
    ) -> Self {
        Self {
            root: root.to_path_buf(),
            device,
            settings,
            metrics,
            models: RwLock::new(HashMap::new()),
            failed: Mutex::new(HashMap::new()),
            shadowed: Mutex::new(HashMap::new()),
            skipped_links: Mutex::new(std::collections::HashSet::new()),
        }
    }

    /// The folder served.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The model for `category` and `kind`, if served.
    pub fn get(&self, category: Category, kind: ModelKind) -> Option<Arc<ServedModel>> {
        let models = read(&self.models);
        models.get(&(category, kind)).map(|e| e.model.clone())
    }

    /// Every served model, by category then model.
    pub fn list(&self) -> Vec<Arc<ServedModel>> {
        let models = read(&self.models);
        let mut list: Vec<_> = models.values().map(|e| e.model.clone()).collect();
        list.sort_by_key(|m| (m.category.name(), m.kind.name()));
        list
    }

    /// How many models are served.
    pub fn len(&self) -> usize {
        read(&self.models).len()
    }

    /// Whether no model is served.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Loads every checkpoint under the root that is new or changed since the last refresh,
    /// replaces the model it names (requests already queued on the old one still finish there),
    /// and unloads models whose file is gone. Blocking: run it off the async runtime.
    pub fn refresh(&self) -> RefreshSummary {
        let mut summary = RefreshSummary::default();
        let found = checkpoint_files(&self.root);
        {
            let mut noted = locked(&self.skipped_links);
            for (link, why) in &found.skipped_links {
                if noted.insert(link.clone()) {
                    tracing::warn!("not following the link {}: {why}", link.display());
                }
            }
        }
        for file in &found.files {
            let Some(stamp) = FileStamp::of(file) else {
                continue;
            };
            if self.is_current(file, stamp) {
                continue;
            }
            // Each file's load is isolated: a checkpoint that panics a constructor is recorded
            // as failed like any other, and the other files are still loaded.
            let loaded =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.load(file, stamp)))
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("loading it panicked")));
            match loaded {
                Ok(Loaded::Serving) => {
                    self.metrics.model_loads.with_label_values(&["ok"]).inc();
                    locked(&self.failed).remove(file);
                    summary.loaded.push(file.clone());
                }
                Ok(Loaded::Shadowed { by, what }) => {
                    tracing::warn!(
                        "not serving {}: {what} is served from {}, which takes precedence (nearer the runs folder, or as near and newer)",
                        file.display(),
                        by.display()
                    );
                    locked(&self.shadowed).insert(file.clone(), stamp);
                    summary.shadowed.push(file.clone());
                }
                Err(e) => {
                    let message = format!("{e:#}");
                    let mut failed = locked(&self.failed);
                    if failed.get(file) != Some(&stamp) {
                        self.metrics.model_loads.with_label_values(&["error"]).inc();
                        tracing::error!(
                            "skipped checkpoint {}: {message} (the model it would replace keeps serving)",
                            file.display()
                        );
                        failed.insert(file.clone(), stamp);
                        summary.failed.push((file.clone(), message));
                    }
                }
            }
        }
        let removed = self.unload_missing();
        summary.removed += removed;
        if removed > 0 {
            // A shadowed checkpoint may be the one to serve now: consider it at once.
            locked(&self.shadowed).clear();
            let again = self.refresh();
            summary.loaded.extend(again.loaded);
            summary.failed.extend(again.failed);
            summary.shadowed = again.shadowed;
        }
        let models = read(&self.models);
        self.metrics.models_loaded.set(models.len() as i64);
        summary
    }

    /// Unloads the models whose checkpoint file is gone (not found: an unreadable folder on a
    /// flaky volume does not unload anything); returns how many.
    fn unload_missing(&self) -> usize {
        let mut models = write(&self.models);
        let before = models.len();
        models.retain(|_, entry| {
            let gone = matches!(
                std::fs::metadata(&entry.file),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound
            );
            if gone {
                tracing::warn!(
                    "unloaded {} {}: {} is gone",
                    entry.model.category.name(),
                    entry.model.kind,
                    entry.file.display()
                );
            }
            !gone
        });
        before - models.len()
    }

    /// Whether `file` is already served as it is now, or already failed as it is now.
    fn is_current(&self, file: &Path, stamp: FileStamp) -> bool {
        let models = read(&self.models);
        let served = models.values().any(|e| e.file == file && e.stamp == stamp);
        let noted =
            |map: &Mutex<HashMap<PathBuf, FileStamp>>| locked(map).get(file) == Some(&stamp);
        served || noted(&self.failed) || noted(&self.shadowed)
    }

    /// Whether the checkpoint at `a` (written at `a_stamp`) takes precedence over the one at
    /// `b`: nearer the root, or as near and newer.
    fn takes_precedence(&self, a: &Path, a_stamp: FileStamp, b: &Path, b_stamp: FileStamp) -> bool {
        let depth = |p: &Path| p.strip_prefix(&self.root).unwrap_or(p).components().count();
        (depth(a), std::cmp::Reverse(a_stamp.modified))
            < (depth(b), std::cmp::Reverse(b_stamp.modified))
    }

    fn load(&self, file: &Path, stamp: FileStamp) -> anyhow::Result<Loaded> {
        let checkpoint = Checkpoint::load(file)?;
        let category = checkpoint.meta.config.category;
        let kind = checkpoint.meta.model;
        let key = (category, kind);
        {
            let models = read(&self.models);
            if let Some(other) = models.get(&key)
                && other.file != file
                && !self.takes_precedence(file, stamp, &other.file, other.stamp)
            {
                return Ok(Loaded::Shadowed {
                    by: other.file.clone(),
                    what: format!("{} {kind}", category.name()),
                });
            }
        }
        let agent = Agent::from_checkpoint(checkpoint, file, &self.device)?;
        let layout = agent.layout();
        let meta = agent.meta();
        let relative = file.strip_prefix(&self.root).unwrap_or(file);
        let info = proto::ModelInfo {
            category: category.name().to_string(),
            model: kind.name().to_string(),
            step: u32::try_from(meta.step).unwrap_or(u32::MAX),
            parameters: u32::try_from(meta.parameters).unwrap_or(u32::MAX),
            latent: Some(layout_message(layout)),
            checkpoint: relative.display().to_string(),
            train_seconds: meta.train_seconds,
            loaded_at: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64()),
        };
        let ranges = agent.config().data.viewpoint_ranges();
        let name = format!("{}-{kind}", category.name());
        let worker = ModelWorker::spawn(agent, &name, self.settings, self.metrics.clone())?;
        tracing::info!(
            "serving {} {kind} (step {}) from {}",
            category.name(),
            info.step,
            file.display()
        );
        let model = Arc::new(ServedModel {
            category,
            kind,
            layout,
            info,
            ranges,
            worker,
        });
        let mut models = write(&self.models);
        // A file rewritten with another model no longer serves the one it held.
        models.retain(|other, entry| *other == key || entry.file != file);
        models.insert(
            key,
            Entry {
                model,
                file: file.to_path_buf(),
                stamp,
            },
        );
        Ok(Loaded::Serving)
    }
}

/// The registry's locks, whose data stays consistent even if a holder panicked (each update is a
/// single insert, remove or retain), so a poisoned lock is used as it is.
fn locked<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|e| e.into_inner())
}

/// See [`locked`].
fn read<T>(lock: &RwLock<T>) -> std::sync::RwLockReadGuard<'_, T> {
    lock.read().unwrap_or_else(|e| e.into_inner())
}

/// See [`locked`].
fn write<T>(lock: &RwLock<T>) -> std::sync::RwLockWriteGuard<'_, T> {
    lock.write().unwrap_or_else(|e| e.into_inner())
}

/// What a successful read of a checkpoint led to.
enum Loaded {
    /// It serves now.
    Serving,
    /// Another checkpoint of the same model takes precedence.
    Shadowed {
        /// That checkpoint.
        by: PathBuf,
        /// The model, for the log.
        what: String,
    },
}

/// The contract's description of a latent layout.
pub fn layout_message(layout: LatentLayout) -> proto::LatentLayout {
    let range = |r: std::ops::Range<usize>| proto::ColumnRange {
        start: r.start as u32,
        len: r.len() as u32,
    };
    proto::LatentLayout {
        dim: layout.dim() as u32,
        shape: layout.shape_columns().map(range),
        pose: Some(range(layout.pose_columns())),
    }
}

/// What a walk of the runs folder found.
#[derive(Debug, Default, PartialEq, Eq)]
struct Found {
    /// The checkpoint of every run folder, sorted.
    files: Vec<PathBuf>,
    /// Links to folders that were not followed, and why.
    skipped_links: Vec<(PathBuf, String)>,
}

/// The checkpoint of every run folder under `root` (its `model.ckpt`, else its
/// `checkpoint.ckpt`). Links to folders are followed (a run folder linked in, a Kubernetes
/// volume's `..data` link) unless they lead out of `root` or back to a folder already walked.
fn checkpoint_files(root: &Path) -> Found {
    let mut found = Found::default();
    let Ok(canonical_root) = root.canonicalize() else {
        return found;
    };
    let mut walked = std::collections::HashSet::from([canonical_root.clone()]);
    let mut folders = vec![(root.to_path_buf(), 0)];
    while let Some((folder, depth)) = folders.pop() {
        let finished = folder.join(files::MODEL);
        let training = folder.join(files::CHECKPOINT);
        if finished.is_file() {
            found.files.push(finished);
        } else if training.is_file() {
            found.files.push(training);
        }
        if depth >= MAX_DEPTH {
            continue;
        }
        let Ok(entries) = std::fs::read_dir(&folder) else {
            continue;
        };
        for entry in entries.flatten() {
            let Ok(kind) = entry.file_type() else {
                continue;
            };
            let path = entry.path();
            if kind.is_dir() {
                // A folder already reached through a link is not searched twice.
                if path.canonicalize().is_ok_and(|c| walked.insert(c)) {
                    folders.push((path, depth + 1));
                }
            } else if kind.is_symlink() {
                let Ok(target) = path.canonicalize() else {
                    found
                        .skipped_links
                        .push((path, "it leads nowhere (a broken link)".into()));
                    continue;
                };
                if !target.is_dir() {
                    continue;
                }
                if !target.starts_with(&canonical_root) {
                    found.skipped_links.push((
                        path,
                        format!(
                            "it leads to {}, outside the runs folder {}",
                            target.display(),
                            canonical_root.display()
                        ),
                    ));
                } else if walked.insert(target) {
                    folders.push((path, depth + 1));
                } else {
                    found.skipped_links.push((
                        path,
                        "it leads to a folder already searched (a loop, or a second name for one folder)".into(),
                    ));
                }
            }
        }
    }
    found.files.sort();
    found
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linked_run_folders_are_found_and_loops_and_links_out_of_the_root_are_skipped() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("runs");
        let elsewhere = dir.path().join("elsewhere");
        for folder in [root.join("real"), elsewhere.join("outside")] {
            std::fs::create_dir_all(&folder).unwrap();
        }
        std::fs::write(root.join("real").join(files::MODEL), b"x").unwrap();
        std::fs::create_dir_all(root.join("..data/linked")).unwrap();
        std::fs::write(root.join("..data/linked").join(files::CHECKPOINT), b"x").unwrap();
        std::fs::write(elsewhere.join("outside").join(files::MODEL), b"x").unwrap();
        let link = |target: &Path, name: &str| {
            std::os::unix::fs::symlink(target, root.join(name)).unwrap();
        };
        link(&root.join("..data/linked"), "linked-run");
        link(&elsewhere.join("outside"), "outside-run");
        link(&root, "loop");
        link(&dir.path().join("missing"), "broken");
        let found = checkpoint_files(&root);
        // The linked folder is found once, under whichever name the walk met first.
        assert_eq!(found.files.len(), 2, "{found:?}");
        assert!(found.files.contains(&root.join("real").join(files::MODEL)));
        assert!(
            found
                .files
                .iter()
                .any(|f| f.ends_with(Path::new("linked").join(files::CHECKPOINT))
                    || f.ends_with(Path::new("linked-run").join(files::CHECKPOINT))),
            "{found:?}"
        );
        let skipped: HashMap<_, _> = found.skipped_links.into_iter().collect();
        assert!(skipped[&root.join("outside-run")].contains("outside the runs folder"));
        assert!(skipped[&root.join("loop")].contains("already searched"));
        assert!(skipped[&root.join("broken")].contains("broken"));
    }
}
