fn main() -> anyhow::Result<()> {
    asor_runtime::main(asor_vision::SERVICE, asor_vision::ABOUT, asor_vision::run)
}
