//! `drivingagent export-nuscenes` as a user runs it.

use std::process::Command;

#[test]
fn export_writes_a_dataroot_the_loader_reads_and_rejects_a_bad_range() {
    let dir = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_drivingagent"))
        .args(["export-nuscenes", "--split", "val", "--scenes", "3..5", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("NuScenes(version=\"v1.0-drivingagent\""));
    let tables = dir.path().join(drivingagent_world::nuscenes::VERSION);
    for t in drivingagent_world::nuscenes::TABLES {
        assert!(tables.join(format!("{t}.json")).is_file(), "{t}");
    }
    let mut src = drivingagent_world::nuscenes::NuScenesSource::open(dir.path()).unwrap();
    let mut n = 0;
    while let Some(f) = drivingagent_world::stream::FrameSource::next_frame(&mut src).unwrap() {
        assert!(f.scene == "val-0003" || f.scene == "val-0004", "{}", f.scene);
        n += 1;
    }
    assert_eq!(n, 80);

    let o = Command::new(env!("CARGO_BIN_EXE_drivingagent"))
        .args(["export-nuscenes", "--scenes", "5..2", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--scenes must be A..B"));
}
