//! Helpers shared by the integration tests.

use std::path::PathBuf;

/// The shared data folder, beside the repository (`../shared/data`): the same relative place in a
/// developer's checkout and in CI's clean clone.
pub fn shared_data() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data"))
}

/// Asserts that an error's file path and its message both name the file.
pub fn assert_names_file(err: &cifloc::ReadError, file: &str) {
    assert!(
        err.path
            .to_string_lossy()
            .ends_with(file.trim_start_matches('/'))
            || err.path.to_string_lossy() == file,
        "error path {} does not name {file}",
        err.path.display()
    );
    assert!(
        err.to_string().contains(&*err.path.to_string_lossy()),
        "{err}"
    );
}
