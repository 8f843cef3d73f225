//! The flags and the start of the stages that run a checkpoint (attention,
//! vision, motor): how a model is loaded is theirs, the rest is this.

use std::path::{Path, PathBuf};

use anyhow::Context as _;

use crate::{ServeArgs, Shutdown, Stage, serve_labelled};

/// The files whose bytes make a checkpoint's id ([`model_id_of`]).
pub const ID_FILES: [&str; 2] = ["config.json", "model.safetensors"];

/// The id of the checkpoint in `dir` ([`asor_proto::model_id`] over
/// [`ID_FILES`]): what its stages stamp in their headers.
pub fn model_id_of(dir: &Path) -> std::io::Result<u64> {
    let files = ID_FILES
        .iter()
        .map(|f| std::fs::read(dir.join(f)))
        .collect::<std::io::Result<Vec<_>>>()?;
    Ok(asor_proto::model_id(files.iter().map(Vec::as_slice)))
}

/// The flags of a stage that runs a checkpoint: those of every service and
/// the checkpoint.
#[derive(Debug, Clone, clap::Args)]
pub struct CheckpointArgs {
    #[command(flatten)]
    pub serve: ServeArgs,
    /// Checkpoint directory (`config.json` + `model.safetensors`).
    #[arg(long)]
    pub checkpoint: PathBuf,
}

impl CheckpointArgs {
    /// Loads the checkpoint with `load`, makes the stage of it and its id
    /// ([`model_id_of`]) with `stage` and serves that until `shutdown`; its
    /// health reports carry the labels `checkpoint` (the directory) and
    /// `model` (the id, hex).
    pub async fn serve<M, E, S>(
        &self,
        load: impl FnOnce(&Path) -> Result<M, E>,
        stage: impl FnOnce(M, u64) -> S,
        shutdown: Shutdown,
    ) -> anyhow::Result<()>
    where
        E: std::error::Error + Send + Sync + 'static,
        S: Stage,
    {
        let dir = &self.checkpoint;
        let model =
            load(dir).with_context(|| format!("loading the checkpoint {}", dir.display()))?;
        let id = model_id_of(dir)
            .with_context(|| format!("reading the checkpoint {} for its id", dir.display()))?;
        tracing::info!(checkpoint = %dir.display(), model = %format!("{id:016x}"), "checkpoint loaded");
        let labels = [
            ("checkpoint".to_owned(), dir.display().to_string()),
            ("model".to_owned(), format!("{id:016x}")),
        ];
        serve_labelled(stage(model, id), &self.serve, &labels, shutdown).await
    }
}
