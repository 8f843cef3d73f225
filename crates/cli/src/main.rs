//! The `asor` command. All logic lives in the `asor_cli` library.

fn main() -> anyhow::Result<()> {
    asor_cli::init_tracing();
    asor_cli::run(std::env::args_os())
}
