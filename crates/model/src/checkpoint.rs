//! Checkpoints: a directory with `config.json` (the [`ModelConfig`]) and
//! `model.safetensors` (every variable, running batch-norm statistics
//! included). Written under a temporary name and renamed, so a checkpoint
//! directory is either complete or absent.

use std::fs;
use std::path::{Path, PathBuf};

use candle_core::Var;
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};

use crate::ModelError;
use crate::config::ModelConfig;
use crate::model::AsorModel;

/// File name of the configuration inside a checkpoint.
pub const CONFIG_FILE: &str = "config.json";
/// File name of the weights inside a checkpoint.
pub const WEIGHTS_FILE: &str = "model.safetensors";

/// Writes `cfg` and the variables of `varmap` as a checkpoint at `dir`
/// (replacing an older one atomically). `extra` files (name, bytes) go
/// into the same directory (the trainer's state).
pub fn save(
    dir: &Path,
    cfg: &ModelConfig,
    varmap: &VarMap,
    extra: &[(&str, Vec<u8>)],
) -> Result<(), ModelError> {
    let parent = dir.parent().unwrap_or_else(|| Path::new("."));
    fs::create_dir_all(parent).map_err(|e| ModelError::io(parent, e))?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "checkpoint".into());
    let tmp = parent.join(format!(".{name}.partial"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(|e| ModelError::io(&tmp, e))?;
    }
    fs::create_dir_all(&tmp).map_err(|e| ModelError::io(&tmp, e))?;
    let json = serde_json::to_vec_pretty(cfg).map_err(|e| ModelError::Config(e.to_string()))?;
    write_synced(&tmp.join(CONFIG_FILE), &json)?;
    varmap.save(tmp.join(WEIGHTS_FILE))?;
    sync_file(&tmp.join(WEIGHTS_FILE))?;
    for (file, bytes) in extra {
        write_synced(&tmp.join(file), bytes)?;
    }
    sync_file(&tmp)?;
    let old = parent.join(format!(".{name}.old"));
    if dir.exists() {
        if old.exists() {
            fs::remove_dir_all(&old).map_err(|e| ModelError::io(&old, e))?;
        }
        fs::rename(dir, &old).map_err(|e| ModelError::io(dir, e))?;
    }
    fs::rename(&tmp, dir).map_err(|e| ModelError::io(dir, e))?;
    // The renames are durable before the old checkpoint goes: a power cut
    // leaves the new one or (moved aside, for `recover`) the old one.
    sync_file(parent)?;
    if old.exists() {
        fs::remove_dir_all(&old).map_err(|e| ModelError::io(&old, e))?;
    }
    Ok(())
}

/// Puts back the previous checkpoint if a [`save`] stopped in its swap,
/// after moving the old directory aside and before moving the new one in:
/// true when it did.
pub fn recover(dir: &Path) -> Result<bool, ModelError> {
    if dir.exists() {
        return Ok(false);
    }
    let parent = dir.parent().unwrap_or_else(|| Path::new("."));
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "checkpoint".into());
    let old = parent.join(format!(".{name}.old"));
    if old.join(CONFIG_FILE).is_file() {
        fs::rename(&old, dir).map_err(|e| ModelError::io(dir, e))?;
        return Ok(true);
    }
    Ok(false)
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    fs::write(path, bytes).map_err(|e| ModelError::io(path, e))?;
    sync_file(path)
}

/// Flushes a file, or a directory's entries, to the disk.
fn sync_file(path: &Path) -> Result<(), ModelError> {
    fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| ModelError::io(path, e))
}

/// Reads a checkpoint's configuration.
pub fn read_config(dir: &Path) -> Result<ModelConfig, ModelError> {
    let path = dir.join(CONFIG_FILE);
    let text = fs::read_to_string(&path).map_err(|e| ModelError::io(&path, e))?;
    let cfg: ModelConfig = serde_json::from_str(&text)
        .map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))?;
    cfg.validate()?;
    Ok(cfg)
}

/// Path of a checkpoint's weights.
pub fn weights_path(dir: &Path) -> PathBuf {
    dir.join(WEIGHTS_FILE)
}

/// Loads a checkpoint for inference (no discriminator): the network its
/// `config.json` describes, with its weights. A missing or misshaped
/// tensor is an error naming it.
pub fn load(dir: &Path, device: &Device) -> Result<AsorModel, ModelError> {
    let cfg = read_config(dir)?;
    let path = weights_path(dir);
    if !path.exists() {
        return Err(ModelError::io(
            &path,
            std::io::Error::from(std::io::ErrorKind::NotFound),
        ));
    }
    let tensors =
        candle_core::safetensors::load(&path, device).map_err(|e| ModelError::weights(&path, e))?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    AsorModel::new(&cfg, vb, false).map_err(|e| ModelError::weights(&path, e))
}

/// Builds a trainable model (discriminator included) in a fresh `VarMap`,
/// optionally loading a checkpoint's weights into it.
pub fn trainable(
    cfg: &ModelConfig,
    from: Option<&Path>,
    device: &Device,
) -> Result<(VarMap, AsorModel), ModelError> {
    let mut varmap = VarMap::new();
    let model = AsorModel::new(
        cfg,
        VarBuilder::from_varmap(&varmap, DType::F32, device),
        true,
    )?;
    if let Some(dir) = from {
        let path = weights_path(dir);
        varmap
            .load(&path)
            .map_err(|e| ModelError::weights(&path, e))?;
    }
    Ok((varmap, model))
}

/// The trainable variables of a [`trainable`] model with their names,
/// sorted by name, split as the optimisers take them: (everything but the
/// discriminator, the discriminator). Running batch-norm statistics are
/// not trainable.
pub fn split_vars(vm: &VarMap) -> (Vec<(String, Var)>, Vec<Var>) {
    let data = vm.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().filter(|k| !k.contains("running_")).collect();
    names.sort();
    let (mut net, mut dis) = (Vec::new(), Vec::new());
    for k in names {
        if k.starts_with(crate::DIS_PREFIX) {
            dis.push(data[k].clone());
        } else {
            net.push((k.clone(), data[k].clone()));
        }
    }
    (net, dis)
}
