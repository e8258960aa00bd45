// The build script of every binary crate that links libtorch (`include!`d by their
// build.rs). Lets the binary find libtorch at run time without LD_LIBRARY_PATH, by
// RUNPATHs relative to the binary itself ($ORIGIN), so a moved checkout or an installed
// copy still runs: `$ORIGIN/../lib` (an install or the image: bin/ beside lib/) and, when
// `LIBTORCH` (set by scripts/setup.sh) is inside the workspace, its lib/ relative to
// target/<profile>/ (and to target/<profile>/deps/ for test binaries). A libtorch
// elsewhere is the user's own: its absolute path is the last entry.

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    let mut paths = vec!["$ORIGIN/../lib".to_owned()];
    if let Ok(libtorch) = std::env::var("LIBTORCH") {
        let manifest = std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR");
        let workspace = std::path::Path::new(&manifest)
            .parent()
            .expect("a crate inside the workspace");
        match std::path::Path::new(&libtorch).strip_prefix(workspace) {
            Ok(inside) => {
                let inside = inside.join("lib");
                paths.push(format!("$ORIGIN/../../{}", inside.display()));
                paths.push(format!("$ORIGIN/../../../{}", inside.display()));
            }
            Err(_) => paths.push(format!("{libtorch}/lib")),
        }
    }
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", paths.join(":"));
}
