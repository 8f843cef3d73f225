use clap::Parser;

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    let args = asor_arm_bridge::Args::parse();
    asor_runtime::init_tracing();
    let shutdown = asor_runtime::shutdown_on_signal();
    asor_arm_bridge::run(args, shutdown).await
}
