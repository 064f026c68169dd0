//! The ShapeNetCore v2 folder layout: `ROOT/<synset>/<model_id>/models/model_normalized.obj`.
//!
//! ShapeNet cannot be downloaded here, but a user who has it points `--shapenet ROOT` at it and
//! every later stage can use its models in place of the procedural ones.

use std::path::{Path, PathBuf};

use super::obj::{self, ObjOptions};
use super::procedural::Category;
use super::{Mesh, MeshError};

/// The OBJ file of one model.
pub fn model_path(root: &Path, category: Category, model_id: &str) -> PathBuf {
    root.join(category.shapenet_synset())
        .join(model_id)
        .join("models")
        .join("model_normalized.obj")
}

/// The ids of a category's models that have a `model_normalized.obj`, sorted.
pub fn list_models(root: &Path, category: Category) -> Result<Vec<String>, MeshError> {
    let synset_dir = root.join(category.shapenet_synset());
    let entries = std::fs::read_dir(&synset_dir).map_err(|cause| MeshError::Io {
        path: synset_dir.clone(),
        cause,
    })?;
    let mut ids: Vec<String> = entries
        .filter_map(Result::ok)
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|id| model_path(root, category, id).is_file())
        .collect();
    ids.sort();
    Ok(ids)
}

/// Loads one model (ShapeNet is +Y up), normalised and simplified per `options`.
pub fn load_model(
    root: &Path,
    category: Category,
    model_id: &str,
    options: &ObjOptions,
) -> Result<Mesh, MeshError> {
    let path = model_path(root, category, model_id);
    if !path.is_file() {
        return Err(MeshError::Invalid(format!(
            "no ShapeNet model '{model_id}' for {category}: expected {}",
            path.display()
        )));
    }
    obj::load(&path, options)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_and_loads_models_in_the_shapenet_layout() {
        let root = tempfile::tempdir().unwrap();
        for id in ["b2", "a1"] {
            let path = model_path(root.path(), Category::Mug, id);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(&path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n").unwrap();
        }
        // A folder without the model file is not a model.
        std::fs::create_dir_all(root.path().join("03797390/empty/models")).unwrap();
        let ids = list_models(root.path(), Category::Mug).unwrap();
        assert_eq!(ids, ["a1", "b2"]);
        let mesh = load_model(root.path(), Category::Mug, "a1", &ObjOptions::default()).unwrap();
        assert_eq!(mesh.triangle_count(), 1);
        let err = load_model(root.path(), Category::Mug, "zz", &ObjOptions::default()).unwrap_err();
        assert!(err.to_string().contains("no ShapeNet model 'zz'"), "{err}");
        assert!(list_models(root.path(), Category::Can).is_err());
    }
}
