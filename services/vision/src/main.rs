fn main() -> anyhow::Result<()> {
    asor_runtime::main(asor_vision::run)
}
