// `cargo test` binaries embed Python for the pyo3 wrapper tests; link them against the
// interpreter they were configured for rather than whatever libpython the system finds first.
fn main() {
    pyo3_build_config::add_libpython_rpath_link_args();
}
