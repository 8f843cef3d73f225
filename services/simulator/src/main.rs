fn main() -> anyhow::Result<()> {
    asor_runtime::main(asor_sim::SERVICE, asor_sim::ABOUT, asor_sim::run)
}
