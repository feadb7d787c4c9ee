// Shared by the build scripts of the crates whose binaries and tests link libtorch
// (`include!`d from their build.rs; they depend on torch-sys directly to get its lib dir).
//
// - rpath to the venv's torch/lib, so binaries run without LD_LIBRARY_PATH, plus
//   `$ORIGIN/../lib` for relocated installs (the container image);
// - libtorch_cuda is linked with --no-as-needed when present, otherwise the default --as-needed
//   drops it and CUDA reports unavailable at run time (NOTES §6).
fn link_torch() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        println!("cargo:warning=torch-sys did not report its lib dir; no rpath set");
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    println!("cargo:rustc-link-arg=-Wl,-rpath,$ORIGIN/../lib");
    if std::path::Path::new(&lib).join("libtorch_cuda.so").exists() {
        println!("cargo:rustc-link-search=native={lib}");
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
    }
}
