//! Compiles `vln/v1/*.proto` with the vendored protoc (nothing from the system).

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    set_protoc(&protoc);
    let files: Vec<String> = std::fs::read_dir("vln/v1")?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "proto"))
        .map(|p| p.display().to_string())
        .collect();
    println!("cargo:rerun-if-changed=vln/v1");
    for f in &files {
        println!("cargo:rerun-if-changed={f}");
    }
    tonic_prost_build::configure()
        .protoc_arg("--experimental_allow_proto3_optional")
        .compile_protos(&files, &[".".to_string()])?;
    Ok(())
}

#[allow(unsafe_code)]
fn set_protoc(protoc: &std::path::Path) {
    // SAFETY: the build script sets this before starting any thread.
    unsafe { std::env::set_var("PROTOC", protoc) };
}
