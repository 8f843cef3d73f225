fn main() -> anyhow::Result<()> {
    asor_runtime::main(asor_arm_bridge::run)
}
