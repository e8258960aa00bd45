//! Lets the binary find libtorch at run time without LD_LIBRARY_PATH: an rpath to the
//! libtorch that tch was built against (`LIBTORCH`, set by scripts/setup.sh).
fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    if let Ok(libtorch) = std::env::var("LIBTORCH") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{libtorch}/lib");
    }
}
