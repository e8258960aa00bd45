//! Binaries find libtorch by $ORIGIN-relative RUNPATHs: see cli/build-rpath.rs.
include!("../cli/build-rpath.rs");
