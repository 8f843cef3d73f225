fn main() -> anyhow::Result<()> {
    asor_runtime::main(asor_camera::SERVICE, asor_camera::ABOUT, asor_camera::run)
}
