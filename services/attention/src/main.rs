use clap::Parser;

#[tokio::main(flavor = "multi_thread")]
async fn main() -> anyhow::Result<()> {
    asor_runtime::init_tracing();
    let args = asor_attention::Args::parse();
    asor_attention::run(args, asor_runtime::shutdown_on_signal()).await
}
