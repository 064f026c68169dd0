//! The objects of a run, by split and instance id: the procedural generator's instances, or models
//! on disk (a ShapeNetCore v2 copy, or folders of OBJ models: [`MeshFiles`], a configuration's
//! `[data.meshes]`), picked by a [`MeshSelection`], which the configuration builds.
//!
//! Every stage that needs a training or test object asks a [`MeshLibrary`] for it, so a run
//! configured with meshes on disk trains, draws its pictures and is evaluated on those meshes
//! without any stage knowing where they came from. Models on disk are all loaded (and validated)
//! when the library is opened, before training starts: a missing or malformed mesh is an error
//! that names its file, never a failure halfway through a run.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::obj::{self, ObjOptions, UpAxis};
use super::procedural::{self, Category};
use super::{DEFAULT_TRIANGLE_BUDGET, Mesh, MeshError, shapenet};

/// Meshes on disk that a run trains and is evaluated on, in place of the procedural instances
/// (the paper's ShapeNet objects, or any OBJ models). `data.train_instances` and
/// `data.test_instances` pick positions `[first, end)` of the two lists.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "source", rename_all = "lowercase", deny_unknown_fields)]
pub enum MeshFiles {
    /// A ShapeNetCore v2 copy (`ROOT/<synset>/<model id>/models/model_normalized.obj`, +Y up).
    #[serde(rename = "shapenet")]
    ShapeNet {
        /// The copy's root folder.
        root: PathBuf,
        /// Model ids (folder names) of the training objects, in order.
        train_ids: Vec<String>,
        /// Model ids of the test objects.
        test_ids: Vec<String>,
        /// Models with more triangles are simplified to about this many.
        #[serde(default = "default_triangle_budget")]
        triangle_budget: usize,
    },
    /// Two folders of OBJ models, one model per sub-folder (its `.obj` files merged) or `.obj`
    /// file, taken in sorted order.
    Folders {
        /// The training models.
        train: PathBuf,
        /// The test models.
        test: PathBuf,
        /// The files' up axis (`y`, the default, or `z`).
        #[serde(default)]
        up: UpAxis,
        /// Models with more triangles are simplified to about this many.
        #[serde(default = "default_triangle_budget")]
        triangle_budget: usize,
    },
    /// The procedural training instances with the OBJ models of one folder among them: every
    /// `every`-th training id (those with `id % every == every − 1`) is one of the models, taken
    /// in turn, painted a colour of its own per id ([`procedural::paint`]), so that a few real
    /// shapes stand for many instances; the other training ids, and every validation and test
    /// id, stay procedural. `data.train_instances` are then procedural ids, as without meshes.
    Mixed {
        /// The real models (one per sub-folder or `.obj` file).
        folder: PathBuf,
        /// One training id in this many is a real model (at least 2).
        every: u64,
        /// The files' up axis (`y`, the default, or `z`).
        #[serde(default)]
        up: UpAxis,
        /// Models with more triangles are simplified to about this many.
        #[serde(default = "default_triangle_budget")]
        triangle_budget: usize,
    },
}

impl MeshFiles {
    /// Whether these meshes replace the procedural instances (ShapeNet, folders), so that the
    /// instance ranges pick list positions; `false` where they join them ([`MeshFiles::Mixed`]).
    pub fn replaces_procedural(&self) -> bool {
        !matches!(self, MeshFiles::Mixed { .. })
    }
}

fn default_triangle_budget() -> usize {
    DEFAULT_TRIANGLE_BUDGET
}

/// Which objects a library holds: the category, the meshes on disk (none: the procedural
/// generator), and each split's range of instance ids (procedural) or list positions (on disk).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeshSelection<'a> {
    /// The category of every object.
    pub category: Category,
    /// Meshes on disk, or `None` for the procedural generator.
    pub files: Option<&'a MeshFiles>,
    /// The training objects, `[first, end)`.
    pub train: [u64; 2],
    /// The validation objects (procedural only; meshes on disk have none).
    pub validation: [u64; 2],
    /// The test objects.
    pub test: [u64; 2],
}

/// Which of a run's three object sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// The objects the model is trained on (`data.train_instances`).
    Train,
    /// Unseen objects that steer training: the held-out curve, `best.ckpt` and the run's pictures
    /// (`data.validation_instances`; procedural runs only, empty for meshes on disk).
    Validation,
    /// The unseen objects of the evaluation (`data.test_instances`), touched by nothing else.
    Test,
}

impl Split {
    fn key(self) -> &'static str {
        match self {
            Split::Train => "data.train_instances",
            Split::Validation => "data.validation_instances",
            Split::Test => "data.test_instances",
        }
    }
}

/// One split's objects: ids `[first, end)` of the generator, or loaded models.
#[derive(Debug, Clone)]
enum Objects {
    Procedural([u64; 2]),
    /// The loaded models, with their names; instance id `first + i` is `models[i]`.
    Loaded {
        first: u64,
        models: Vec<(String, Mesh)>,
    },
    /// Procedural ids `range` of which every `every`-th is one of `models`, painted
    /// ([`MeshFiles::Mixed`]).
    Mixed {
        range: [u64; 2],
        every: u64,
        models: Vec<(String, Mesh)>,
    },
}

/// The training, validation and test objects of a run.
#[derive(Debug, Clone)]
pub struct MeshLibrary {
    category: Category,
    train: Objects,
    validation: Objects,
    test: Objects,
}

impl MeshLibrary {
    /// The procedural instances `train`, `validation` and `test` (`[first, end)` each) of
    /// `category`.
    pub fn procedural(
        category: Category,
        train: [u64; 2],
        validation: [u64; 2],
        test: [u64; 2],
    ) -> Self {
        Self {
            category,
            train: Objects::Procedural(train),
            validation: Objects::Procedural(validation),
            test: Objects::Procedural(test),
        }
    }

    /// The objects `selection` names: with meshes on disk, the listed models, of which the
    /// training and test ranges pick positions `[first, end)` (every picked model is loaded now;
    /// such a library has no validation objects); with real models among procedural ones
    /// ([`MeshFiles::Mixed`]), the procedural instances of the three ranges with every model of
    /// the folder loaded now for the training ids it stands for; without meshes, the procedural
    /// instances of the three ranges.
    pub fn open(selection: MeshSelection<'_>) -> Result<Self, MeshError> {
        let Some(files) = selection.files else {
            return Ok(Self::procedural(
                selection.category,
                selection.train,
                selection.validation,
                selection.test,
            ));
        };
        if let MeshFiles::Mixed { every, .. } = files {
            let models = files
                .models(selection.category, Split::Train)?
                .into_iter()
                .map(|(name, load)| Ok((name, load()?)))
                .collect::<Result<Vec<_>, MeshError>>()?;
            return Ok(Self {
                train: Objects::Mixed {
                    range: selection.train,
                    every: *every,
                    models,
                },
                ..Self::procedural(
                    selection.category,
                    selection.train,
                    selection.validation,
                    selection.test,
                )
            });
        }
        let category = selection.category;
        let load = |split: Split, range: [u64; 2]| -> Result<Objects, MeshError> {
            let listed = files.models(category, split)?;
            let [lo, hi] = range;
            if hi as usize > listed.len() {
                return Err(MeshError::Invalid(format!(
                    "{} [{lo}, {hi}) picks models up to position {hi} but {} lists {}; \
                     expected a range within [0, {}]",
                    split.key(),
                    files.describe(split),
                    listed.len(),
                    listed.len()
                )));
            }
            let models = listed[lo as usize..hi as usize]
                .iter()
                .map(|(name, load)| Ok((name.clone(), load()?)))
                .collect::<Result<Vec<_>, MeshError>>()?;
            Ok(Objects::Loaded { first: lo, models })
        };
        Ok(Self {
            category,
            train: load(Split::Train, selection.train)?,
            validation: Objects::Loaded {
                first: 0,
                models: Vec::new(),
            },
            test: load(Split::Test, selection.test)?,
        })
    }

    /// The category of every object.
    pub fn category(&self) -> Category {
        self.category
    }

    fn objects(&self, split: Split) -> &Objects {
        match split {
            Split::Train => &self.train,
            Split::Validation => &self.validation,
            Split::Test => &self.test,
        }
    }

    /// Whether `split` has no objects (the validation split of meshes on disk).
    pub fn is_empty(&self, split: Split) -> bool {
        let [lo, hi] = self.ids(split);
        lo == hi
    }

    /// The instance ids `[first, end)` of `split`.
    pub fn ids(&self, split: Split) -> [u64; 2] {
        match self.objects(split) {
            Objects::Procedural(range) | Objects::Mixed { range, .. } => *range,
            Objects::Loaded { first, models } => [*first, first + models.len() as u64],
        }
    }

    /// The mesh of instance `id` of `split` (generated, or a copy of the loaded one).
    ///
    /// # Panics
    /// If `id` lies outside [`ids`](Self::ids) of a split loaded from disk (ids come from the
    /// library's own ranges).
    pub fn mesh(&self, split: Split, id: u64) -> Mesh {
        self.named_mesh(split, id).1
    }

    /// Instance `id` of `split` with its name for reports: `"<category> <id>"` for a procedural
    /// instance, the model's folder or file name (painted: with `#<id>`) for one on disk.
    fn named_mesh(&self, split: Split, id: u64) -> (String, Mesh) {
        let procedural = || {
            (
                format!("{} {id}", self.category),
                procedural::instance(self.category, id),
            )
        };
        match self.objects(split) {
            Objects::Procedural(_) => procedural(),
            Objects::Loaded { first, models } => models[(id - first) as usize].clone(),
            Objects::Mixed { every, models, .. } if id % every == every - 1 => {
                let (name, mesh) = &models[(id / every) as usize % models.len()];
                (format!("{name} #{id}"), procedural::paint(mesh.clone(), id))
            }
            Objects::Mixed { .. } => procedural(),
        }
    }

    /// Every object of `split` with a name for reports: `"<category> <id>"` for procedural
    /// instances, the model id or folder name for models on disk.
    pub fn named_meshes(&self, split: Split) -> Vec<(String, Mesh)> {
        let [lo, hi] = self.ids(split);
        (lo..hi).map(|id| self.named_mesh(split, id)).collect()
    }
}

/// A deferred load of one listed model.
type Loader<'a> = Box<dyn Fn() -> Result<Mesh, MeshError> + 'a>;

impl MeshFiles {
    /// What lists `split`'s models, for messages.
    fn describe(&self, split: Split) -> String {
        match (self, split) {
            (MeshFiles::ShapeNet { .. }, Split::Train) => "data.meshes.train_ids".into(),
            (MeshFiles::ShapeNet { .. }, _) => "data.meshes.test_ids".into(),
            (MeshFiles::Folders { train, .. }, Split::Train) => train.display().to_string(),
            (MeshFiles::Folders { test, .. }, _) => test.display().to_string(),
            (MeshFiles::Mixed { folder, .. }, _) => folder.display().to_string(),
        }
    }

    /// The models of `split` in order, each with its name and how to load it.
    fn models(
        &self,
        category: Category,
        split: Split,
    ) -> Result<Vec<(String, Loader<'_>)>, MeshError> {
        match self {
            MeshFiles::ShapeNet {
                root,
                train_ids,
                test_ids,
                triangle_budget,
            } => {
                let ids = if split == Split::Train {
                    train_ids
                } else {
                    test_ids
                };
                let options = ObjOptions {
                    triangle_budget: *triangle_budget,
                    ..ObjOptions::default()
                };
                Ok(ids
                    .iter()
                    .map(|id| {
                        let load: Loader<'_> =
                            Box::new(move || shapenet::load_model(root, category, id, &options));
                        (id.clone(), load)
                    })
                    .collect())
            }
            MeshFiles::Folders {
                train,
                test,
                up,
                triangle_budget,
            } => {
                let folder = if split == Split::Train { train } else { test };
                folder_models(folder, *up, *triangle_budget)
            }
            MeshFiles::Mixed {
                folder,
                up,
                triangle_budget,
                ..
            } => folder_models(folder, *up, *triangle_budget),
        }
    }
}

/// The OBJ models of `folder` ([`model_paths`]), each with its name and how to load it.
fn folder_models(
    folder: &Path,
    up: UpAxis,
    triangle_budget: usize,
) -> Result<Vec<(String, Loader<'static>)>, MeshError> {
    let options = ObjOptions {
        up,
        triangle_budget,
    };
    Ok(model_paths(folder)?
        .into_iter()
        .map(|path| {
            let name = model_name(&path);
            let load: Loader<'static> = Box::new(move || obj::load(&path, &options));
            (name, load)
        })
        .collect())
}

/// The models in `folder`, sorted: each sub-folder (its `.obj` files merged into one model) and
/// each `.obj` file.
pub fn model_paths(folder: &Path) -> Result<Vec<PathBuf>, MeshError> {
    let entries = std::fs::read_dir(folder).map_err(|cause| MeshError::Io {
        path: folder.to_path_buf(),
        cause,
    })?;
    let mut paths: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir() || p.extension().is_some_and(|e| e.eq_ignore_ascii_case("obj")))
        .collect();
    paths.sort();
    if paths.is_empty() {
        return Err(MeshError::Invalid(format!(
            "{} holds no OBJ models; expected one sub-folder or .obj file per model",
            folder.display()
        )));
    }
    Ok(paths)
}

/// The name of the model at `path` in reports: its folder or file name.
pub fn model_name(path: &Path) -> String {
    path.file_name()
        .unwrap_or_default()
        .to_string_lossy()
        .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    const TRIANGLE: &str = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
    const QUAD: &str = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n";

    /// The OBJ models in `train` and `test`, as mugs.
    fn folders(train: &Path, test: &Path) -> MeshFiles {
        MeshFiles::Folders {
            train: train.to_path_buf(),
            test: test.to_path_buf(),
            up: UpAxis::Y,
            triangle_budget: DEFAULT_TRIANGLE_BUDGET,
        }
    }

    /// Opens positions `ranges` (training, test) of `files`.
    fn open(files: &MeshFiles, ranges: [[u64; 2]; 2]) -> Result<MeshLibrary, MeshError> {
        MeshLibrary::open(MeshSelection {
            category: Category::Mug,
            files: Some(files),
            train: ranges[0],
            validation: [0, 0],
            test: ranges[1],
        })
    }

    #[test]
    fn folders_give_their_models_in_sorted_order_by_position() {
        let dir = tempfile::tempdir().unwrap();
        let (train, test) = (dir.path().join("train"), dir.path().join("test"));
        std::fs::create_dir_all(train.join("b-quad")).unwrap();
        std::fs::create_dir_all(&test).unwrap();
        std::fs::write(train.join("b-quad/part.obj"), QUAD).unwrap();
        std::fs::write(train.join("a-triangle.obj"), TRIANGLE).unwrap();
        std::fs::write(train.join("notes.txt"), "not a model").unwrap();
        std::fs::write(test.join("t.obj"), QUAD).unwrap();

        let library = open(&folders(&train, &test), [[0, 2], [0, 1]]).unwrap();
        assert_eq!(library.ids(Split::Train), [0, 2]);
        assert_eq!(library.mesh(Split::Train, 0).triangle_count(), 1);
        assert_eq!(library.mesh(Split::Train, 1).triangle_count(), 2);
        let names: Vec<String> = library
            .named_meshes(Split::Train)
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        assert_eq!(names, ["a-triangle.obj", "b-quad"]);

        // Positions [1, 2) pick the second model only, as instance id 1.
        let library = open(&folders(&train, &test), [[1, 2], [0, 1]]).unwrap();
        assert_eq!(library.ids(Split::Train), [1, 2]);
        assert_eq!(library.mesh(Split::Train, 1).triangle_count(), 2);

        // A range past the list names the key, the folder and how many it holds.
        let err = open(&folders(&train, &test), [[0, 3], [0, 1]])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("data.train_instances [0, 3)") && err.contains("lists 2"),
            "{err}"
        );
    }

    #[test]
    fn mixed_models_stand_for_every_nth_training_id_painted_and_the_rest_stays_procedural() {
        let dir = tempfile::tempdir().unwrap();
        let folder = dir.path().join("real");
        std::fs::create_dir_all(&folder).unwrap();
        std::fs::write(folder.join("a-triangle.obj"), TRIANGLE).unwrap();
        std::fs::write(folder.join("b-quad.obj"), QUAD).unwrap();
        let files = MeshFiles::Mixed {
            folder,
            every: 3,
            up: UpAxis::Y,
            triangle_budget: DEFAULT_TRIANGLE_BUDGET,
        };
        let library = MeshLibrary::open(MeshSelection {
            category: Category::Mug,
            files: Some(&files),
            train: [0, 12],
            validation: [2000, 2004],
            test: [1000, 1004],
        })
        .unwrap();
        assert_eq!(library.ids(Split::Train), [0, 12]);
        // Ids 2, 5, 8 and 11 are the two models in turn; the others are procedural mugs.
        for id in 0..12 {
            let mesh = library.mesh(Split::Train, id);
            match id {
                2 | 8 => assert_eq!(mesh.triangle_count(), 1, "{id}"),
                5 | 11 => assert_eq!(mesh.triangle_count(), 2, "{id}"),
                _ => assert_eq!(mesh, procedural::instance(Category::Mug, id), "{id}"),
            }
        }
        let (two, eight) = (library.mesh(Split::Train, 2), library.mesh(Split::Train, 8));
        assert_eq!(two.vertices(), eight.vertices());
        assert_ne!(
            two.materials(),
            eight.materials(),
            "each id painted its own"
        );
        assert_eq!(library.named_meshes(Split::Train)[2].0, "a-triangle.obj #2");
        assert_eq!(library.named_meshes(Split::Train)[3].0, "mug 3");
        // Validation and test objects stay procedural.
        assert_eq!(library.ids(Split::Validation), [2000, 2004]);
        assert_eq!(
            library.mesh(Split::Test, 1001),
            procedural::instance(Category::Mug, 1001)
        );
    }

    #[test]
    fn a_bad_model_on_disk_is_an_error_naming_its_file_when_the_library_opens() {
        let dir = tempfile::tempdir().unwrap();
        let (train, test) = (dir.path().join("train"), dir.path().join("test"));
        std::fs::create_dir_all(&train).unwrap();
        std::fs::create_dir_all(&test).unwrap();
        std::fs::write(train.join("good.obj"), TRIANGLE).unwrap();
        std::fs::write(
            test.join("broken.obj"),
            "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n",
        )
        .unwrap();
        let err = open(&folders(&train, &test), [[0, 1], [0, 1]])
            .unwrap_err()
            .to_string();
        assert!(err.contains("non-finite"), "{err}");

        let empty = dir.path().join("empty");
        std::fs::create_dir_all(&empty).unwrap();
        let err = open(&folders(&train, &empty), [[0, 1], [0, 1]])
            .unwrap_err()
            .to_string();
        assert!(err.contains("holds no OBJ models"), "{err}");
    }
}
