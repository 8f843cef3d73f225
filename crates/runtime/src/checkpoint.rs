//! The flags and the start of the stages that run a checkpoint (attention,
//! vision, motor): how a model is loaded is theirs, the rest is this.

use std::path::{Path, PathBuf};

use anyhow::Context as _;

use crate::{ServeArgs, Shutdown, Stage, serve};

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
    /// Loads the checkpoint with `load`, makes the stage of it with `stage`
    /// and serves that until `shutdown`.
    pub async fn serve<M, E, S>(
        &self,
        load: impl FnOnce(&Path) -> Result<M, E>,
        stage: impl FnOnce(M) -> S,
        shutdown: Shutdown,
    ) -> anyhow::Result<()>
    where
        E: std::error::Error + Send + Sync + 'static,
        S: Stage,
    {
        let dir = &self.checkpoint;
        let model =
            load(dir).with_context(|| format!("loading the checkpoint {}", dir.display()))?;
        tracing::info!(checkpoint = %dir.display(), "checkpoint loaded");
        serve(stage(model), &self.serve, shutdown).await
    }
}
