use clap::Parser;

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    asor_runtime::init_tracing();
    let args = asor_motor::Args::parse();
    asor_motor::run(args, asor_runtime::shutdown_on_signal()).await
}
