fn main() -> anyhow::Result<()> {
    asor_runtime::main(asor_motor::SERVICE, asor_motor::ABOUT, asor_motor::run)
}
