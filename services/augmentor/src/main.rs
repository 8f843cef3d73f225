fn main() -> anyhow::Result<()> {
    asor_runtime::main(
        asor_augmentor::SERVICE,
        asor_augmentor::ABOUT,
        asor_augmentor::run,
    )
}
