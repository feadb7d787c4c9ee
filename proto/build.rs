fn main() -> Result<(), Box<dyn std::error::Error>> {
    // A protoc shipped inside a crates.io package: no system protobuf-compiler needed.
    std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?);
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("cvp_descriptor.bin"))
        .compile_protos(&["cvp/planner/v1/planner.proto"], &["."])?;
    println!("cargo:rerun-if-changed=cvp/planner/v1/planner.proto");
    Ok(())
}
