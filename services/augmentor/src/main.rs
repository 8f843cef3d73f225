use clap::Parser;

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    let args = asor_augmentor::Args::parse();
    asor_runtime::init_tracing();
    let shutdown = asor_runtime::shutdown_on_signal();
    asor_augmentor::run(args, shutdown).await
}
