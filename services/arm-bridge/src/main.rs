fn main() -> anyhow::Result<()> {
    asor_runtime::main(
        asor_arm_bridge::SERVICE,
        asor_arm_bridge::ABOUT,
        asor_arm_bridge::run,
    )
}
