fn main() -> anyhow::Result<()> {
    asor_runtime::main(
        asor_attention::SERVICE,
        asor_attention::ABOUT,
        asor_attention::run,
    )
}
