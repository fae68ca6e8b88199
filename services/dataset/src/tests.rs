use super::*;
use skylane_core::{Route, WorldKind, WorldSpec};

/// A dataset description for other modules' tests.
pub(crate) fn meta_for_tests() -> DatasetMeta {
    meta(8, 4)
}

fn meta(w: u32, h: u32) -> DatasetMeta {
    let route = Route::new(
        "t",
        WorldSpec {
            kind: WorldKind::Blocks,
            seed: 3,
        },
        vec![
            nalgebra::Point2::new(0.0, 0.0),
            nalgebra::Point2::new(0.0, 10.0),
        ],
    )
    .expect("route");
    DatasetMeta {
        format_version: DATASET_FORMAT_VERSION,
        route_toml: route.to_toml(),
        route_name: route.name.clone(),
        camera: CameraInfo {
            width: w,
            height: h,
            hfov_deg: 90.0,
        },
        aux_paths: 1,
        seed: 7,
        time_step_s: 0.25,
        sim_version: "test".into(),
        extra: BTreeMap::new(),
    }
}

fn frame(path: u32, step: u32, w: u32, h: u32) -> Frame {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 7 + step) as u8, (y * 3 + path) as u8, (x ^ y) as u8])
    });
    Frame {
        path,
        step,
        time_s: step as f64 * 0.25,
        pose: Pose::new(
            0.1 * step as f64,
            0.5 * step as f64,
            5.0,
            0.3 - 0.01 * step as f64,
        ),
        label: FrameLabel {
            yaw_rad: -0.2 + 0.01 * step as f64,
            next_waypoint: 1,
        },
        image: img,
    }
}

#[test]
fn round_trip_frames_poses_labels() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("d.mcap");
    let mut w = DatasetWriter::create(&path, &meta(16, 9)).expect("create");
    assert!(!path.exists(), "only the partial file exists while writing");
    let mut written = Vec::new();
    for p in 0..2 {
        for s in 0..30 {
            let f = frame(p, s, 16, 9);
            w.write(&f).expect("write");
            written.push(f);
        }
    }
    let summary = w.finish().expect("finish");
    assert_eq!(summary.frames, 60);
    assert_eq!(summary.paths, 2);
    assert!(path.exists() && !partial_path(&path).exists());

    let r = DatasetReader::open(&path).expect("open");
    assert_eq!(r.len(), 60);
    assert_eq!(r.meta(), &meta(16, 9));
    assert_eq!(r.sha256(), summary.sha256);
    assert_eq!(r.route().expect("route").name, "t");
    let read: Vec<Frame> = r.frames().collect::<Result<_, _>>().expect("frames");
    assert_eq!(read.len(), written.len());
    for (a, b) in read.iter().zip(&written) {
        assert_eq!(a.image, b.image);
        assert_eq!((a.path, a.step, a.label), (b.path, b.step, b.label));
        assert!((a.pose.x - b.pose.x).abs() < 1e-12 && (a.pose.yaw - b.pose.yaw).abs() < 1e-12);
    }
    let labels = r.labels().expect("labels");
    assert_eq!(labels.len(), 60);
    assert_eq!(labels[31].step, 1);
    assert_eq!(labels[31].path, 1);
}

#[test]
fn wrong_size_frame_is_refused_and_nothing_left_behind() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("d.mcap");
    let mut w = DatasetWriter::create(&path, &meta(16, 9)).expect("create");
    let e = w.write(&frame(0, 0, 8, 8)).expect_err("wrong size");
    assert!(e.to_string().contains("8x8"), "{e}");
    drop(w);
    assert!(!path.exists() && !partial_path(&path).exists());
}

#[test]
fn empty_dataset_is_refused() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("d.mcap");
    let w = DatasetWriter::create(&path, &meta(4, 4)).expect("create");
    assert!(w.finish().is_err());
    assert!(!path.exists());
}

#[test]
fn non_dataset_files_are_refused_with_the_path() {
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("junk.mcap");
    std::fs::write(&path, b"not an mcap file at all").expect("write");
    let e = DatasetReader::open(&path).expect_err("junk");
    assert!(e.to_string().contains("junk.mcap"), "{e}");
    let e = DatasetReader::open(&dir.path().join("missing.mcap")).expect_err("missing");
    assert!(e.to_string().contains("missing.mcap"), "{e}");
    // Truncated dataset: no summary.
    let good = dir.path().join("g.mcap");
    let mut w = DatasetWriter::create(&good, &meta(4, 4)).expect("create");
    w.write(&frame(0, 0, 4, 4)).expect("write");
    w.finish().expect("finish");
    let bytes = std::fs::read(&good).expect("read");
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("write");
    let e = DatasetReader::open(&cut).expect_err("truncated");
    assert!(e.to_string().contains("cut.mcap"), "{e}");
}

#[test]
fn pose_quaternion_round_trip() {
    for yaw in [-3.0, -1.0, 0.0, 0.5, 1.57, 3.1] {
        let p = Pose::new(1.0, -2.0, 5.0, yaw);
        let q = msgs::decode_pose(&msgs::encode_pose(0, &p)).expect("decode");
        assert!((q.yaw - p.yaw).abs() < 1e-12, "{yaw}: {}", q.yaw);
    }
}
