//! Compiles `csrc/half_rows.cpp` (the f16 feature-row products with their autograd
//! backward) against the libtorch that torch-sys found, with torch-sys's own flags, at the
//! profile's optimisation level (-O3 in release; the test suite's `ci` profile: -O1, 25 s
//! instead of 37 s for this one file, most of it libtorch's headers).

fn main() {
    println!("cargo:rerun-if-changed=csrc/half_rows.cpp");
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    // torch-sys (`links = "tch"`) passes its libtorch lib folder on; headers sit beside it.
    let lib = std::path::PathBuf::from(
        std::env::var("DEP_TCH_LIBTORCH_LIB").expect("torch-sys passes DEP_TCH_LIBTORCH_LIB"),
    );
    let root = lib
        .parent()
        .expect("libtorch lib folder has a parent")
        .to_path_buf();
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".to_owned());
    cc::Build::new()
        .cpp(true)
        .pic(true)
        .warnings(false)
        .include(root.join("include"))
        .include(root.join("include/torch/csrc/api/include"))
        .flag("-std=c++17")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .flag("-DGLOG_USE_GLOG_EXPORT")
        // at::parallel_for is OpenMP inline code; the binary links libtorch's own libgomp.
        .flag("-fopenmp")
        .file("csrc/half_rows.cpp")
        .compile("envdrop_half_rows");
}
