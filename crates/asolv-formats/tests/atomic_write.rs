//! Atomic writes: a failed or abandoned write leaves the previous file as it was and no temporary
//! file behind, which is what lets a killed training job resume from its last checkpoint.

use std::path::Path;

use asolv_formats::pickle_write::{ListFile, Pickled};
use asolv_formats::{AtomicFile, FormatError, persist_atomic, write_atomic};

fn entries(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    names
}

#[test]
fn write_atomic_replaces_the_file_and_leaves_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("progress.json");
    write_atomic(&path, b"first").unwrap();
    write_atomic(&path, b"second").unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"second");
    assert_eq!(entries(dir.path()), ["progress.json"]);
}

#[test]
fn a_failing_writer_keeps_the_old_file_and_removes_its_partial_output() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("step.optim");
    std::fs::write(&path, b"complete state").unwrap();
    let result: Result<(), FormatError> = persist_atomic(&path, |tmp| {
        std::fs::write(tmp, b"half").unwrap();
        Err(FormatError::Npy("writer gave up".into()))
    });
    assert!(matches!(result, Err(FormatError::Npy(ref m)) if m == "writer gave up"), "{result:?}");
    assert_eq!(std::fs::read(&path).unwrap(), b"complete state");
    assert_eq!(entries(dir.path()), ["step.optim"]);
}

#[test]
fn a_failed_rename_is_an_error_naming_the_target_and_cleans_up() {
    let dir = tempfile::tempdir().unwrap();
    // A non-empty folder where the file should go: the rename must fail.
    let path = dir.path().join("occupied");
    std::fs::create_dir(&path).unwrap();
    std::fs::write(path.join("inside"), b"x").unwrap();
    let err = write_atomic(&path, b"data").unwrap_err();
    assert!(matches!(&err, FormatError::Io { path: p, .. } if p == &path), "{err:?}");
    assert!(err.to_string().starts_with(&format!("cannot write {}: ", path.display())), "{err}");
    assert_eq!(entries(dir.path()), ["occupied"]);
}

/// A read error says "read" (a write's says "write", above), and the reason once, as `{:#}`
/// (what the CLI prints) walks the source chain too.
#[test]
fn a_read_error_says_read_and_gives_the_reason_once() {
    fn with_chain(e: &dyn std::error::Error) -> String {
        let mut text = e.to_string();
        let mut source = e.source();
        while let Some(cause) = source {
            text = format!("{text}: {cause}");
            source = cause.source();
        }
        text
    }
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("absent.npy");
    let read = with_chain(&asolv_formats::npy::read_f32(&missing).unwrap_err());
    assert!(read.starts_with(&format!("cannot read {}: ", missing.display())), "{read}");
    let reason = std::fs::read(&missing).unwrap_err().to_string();
    assert_eq!(read.matches(&reason).count(), 1, "{read}");
}

#[test]
fn an_atomic_file_appears_only_on_commit_and_an_abandoned_one_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("dataset.pickle");
    std::fs::write(&path, b"previous").unwrap();
    let mut file = AtomicFile::create(&path).unwrap();
    file.write_all(b"part").unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"previous", "nothing visible before commit");
    drop(file);
    assert_eq!(entries(dir.path()), ["dataset.pickle"]);
    assert_eq!(std::fs::read(&path).unwrap(), b"previous");

    let mut file = AtomicFile::create(&path).unwrap();
    file.write_all(b"new ").unwrap();
    file.write_all(b"content").unwrap();
    file.commit().unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"new content");
    assert_eq!(entries(dir.path()), ["dataset.pickle"]);
}

/// A streamed pickle export that stops part-way (an episode fails to load, say) drops its
/// `ListFile`: no target, no temporary.
#[test]
fn a_streamed_list_abandoned_part_way_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("toto.pickle");
    let mut list = ListFile::create(&path).unwrap();
    list.push(&Pickled::Int(1)).unwrap();
    drop(list);
    assert_eq!(entries(dir.path()), Vec::<String>::new());
}
