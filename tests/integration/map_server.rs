//! map_server maps: the real maps of ../shared/data, round trips, nav2's modes, and bad input.

use crate::common::{assert_names_file, shared_data};
use cifloc::geometry::pose2;
use cifloc::io::map_server::{read_map, read_metadata, write_map, MapMode};
use cifloc::map::{Cell, CellState, OccupancyGrid, FREE, OCCUPIED, UNKNOWN};
use cifloc::ReadErrorKind;
use nalgebra::Point2;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use std::fs;
use std::path::Path;

#[test]
fn reads_the_real_maps() {
    for (yaml, w, h, res) in [
        ("map-willow-garage/willow-full-0.05.yaml", 1165, 945, 0.05),
        ("map-willow-garage/willow-full.yaml", 584, 526, 0.1),
        ("map-ekumen-room309/ekumen_hq_room_309.yaml", 313, 127, 0.05),
        ("cases/intel/map.yaml", 763, 785, 0.05),
    ] {
        let map = read_map(&shared_data().join(yaml)).unwrap();
        assert_eq!((map.grid.width(), map.grid.height()), (w, h), "{yaml}");
        assert_eq!(map.grid.resolution_m(), res);
        let (free, occupied, unknown) = map.grid.state_counts();
        assert!(
            free > 0 && occupied > 0 && unknown > 0,
            "{yaml}: {free} {occupied} {unknown}"
        );
        assert_eq!(map.metadata.mode, MapMode::Trinary);
    }
    // Counted independently from the raw bytes: occ = 1 - p/255, free below 0.196 (p >= 206),
    // occupied above 0.65 (p <= 89). SOURCE.md: 254 alone is 43 % of the pixels.
    let willow = read_map(&shared_data().join("map-willow-garage/willow-full-0.05.yaml")).unwrap();
    let bytes = fs::read(shared_data().join("map-willow-garage/willow-full-0.05.pgm")).unwrap();
    let pixels = &bytes[bytes.len() - 1165 * 945..];
    let free_pixels = pixels.iter().filter(|&&p| p >= 206).count();
    let occupied_pixels = pixels.iter().filter(|&&p| p <= 89).count();
    let (free, occupied, _) = willow.grid.state_counts();
    assert_eq!((free, occupied), (free_pixels, occupied_pixels));
    let share_254 = pixels.iter().filter(|&&p| p == 254).count() as f64 / pixels.len() as f64;
    assert!((share_254 - 0.43).abs() < 0.01, "{share_254}");
    // Image row 0 is the top: the top-left pixel is grid cell (0, h-1).
    let ekumen =
        read_map(&shared_data().join("map-ekumen-room309/ekumen_hq_room_309.yaml")).unwrap();
    let bytes = fs::read(shared_data().join("map-ekumen-room309/ekumen_hq_room_309.pgm")).unwrap();
    let data = &bytes[bytes.len() - 313 * 127..];
    for (x, y) in [(0usize, 0usize), (150, 60), (312, 126), (100, 5)] {
        let pixel = data[y * 313 + x];
        let occ = 1.0 - pixel as f64 / 255.0;
        let expected = if occ > 0.65 {
            CellState::Occupied
        } else if occ < 0.196 {
            CellState::Free
        } else {
            CellState::Unknown
        };
        assert_eq!(
            ekumen.grid.state(Cell {
                col: x,
                row: 126 - y
            }),
            expected,
            "pixel {x},{y}"
        );
    }
    let c = ekumen.grid.cell_center(Cell { col: 0, row: 0 });
    assert!((c.x - (-2.93826 + 0.025)).abs() < 1e-9 && (c.y - (-2.02452 + 0.025)).abs() < 1e-9);
}

fn random_grid(seed: u64, w: usize, h: usize) -> OccupancyGrid {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let cells = (0..w * h)
        .map(|_| [FREE, OCCUPIED, UNKNOWN][rng.random_range(0..3)])
        .collect();
    OccupancyGrid::new(w, h, 0.05, pose2(-12.345678, 3.25, 0.7), cells).unwrap()
}

#[test]
fn write_then_read_gives_the_same_grid() {
    let dir = tempfile::tempdir().unwrap();
    let grid = random_grid(3, 37, 21);
    let yaml = dir.path().join("sub/room.yaml");
    let pgm = write_map(&grid, &yaml).unwrap();
    assert_eq!(pgm, dir.path().join("sub/room.pgm"));
    let back = read_map(&yaml).unwrap();
    assert_eq!(back.grid.cells(), grid.cells());
    assert_eq!(back.grid.resolution_m(), grid.resolution_m());
    assert_eq!(back.grid.map_from_grid(), grid.map_from_grid());
    let text = fs::read_to_string(&yaml).unwrap();
    assert!(
        text.contains("image: room.pgm") && text.contains("mode: trinary"),
        "{text}"
    );
}

#[test]
fn yawed_origin_places_the_corners() {
    let dir = tempfile::tempdir().unwrap();
    // 4 x 2 image, origin at (1, 2) turned by +90 degrees: grid x runs along map +y.
    fs::write(
        dir.path().join("m.pgm"),
        b"P5\n4 2\n255\n\x00\xfe\xfe\xfe\xfe\xfe\xfe\xcd",
    )
    .unwrap();
    let yaml = dir.path().join("m.yaml");
    fs::write(
        &yaml,
        "image: m.pgm\nresolution: 0.5\norigin: [1.0, 2.0, 1.5707963267948966]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
    )
    .unwrap();
    let grid = read_map(&yaml).unwrap().grid;
    // Top-left pixel (occupied) is cell (0, 1); bottom-right (unknown) is cell (3, 0).
    assert_eq!(grid.state(Cell { col: 0, row: 1 }), CellState::Occupied);
    assert_eq!(grid.state(Cell { col: 3, row: 0 }), CellState::Unknown);
    assert_eq!(grid.state(Cell { col: 0, row: 0 }), CellState::Free);
    // Cell (0, 1) centre is (0.25, 0.75) in the grid frame -> map (1 - 0.75, 2 + 0.25).
    let c = grid.cell_center(Cell { col: 0, row: 1 });
    assert!((c - Point2::new(0.25, 2.25)).norm() < 1e-9, "{c}");
    let far = grid.corners()[2];
    assert!((far - Point2::new(0.0, 4.0)).norm() < 1e-9, "{far}");
    assert_eq!(
        grid.world_to_cell(&Point2::new(0.25, 2.25)),
        Some(Cell { col: 0, row: 1 })
    );
}

fn write_case(dir: &Path, image_name: &str, image: &[u8], extra: &str) -> std::path::PathBuf {
    fs::write(dir.join(image_name), image).unwrap();
    let yaml = dir.join("map.yaml");
    fs::write(
        &yaml,
        format!("image: {image_name}\nresolution: 0.1\norigin: [0, 0, 0]\noccupied_thresh: 0.65\nfree_thresh: 0.196\n{extra}"),
    )
    .unwrap();
    yaml
}

#[test]
fn modes_negate_ascii_pgm_and_png_follow_nav2() {
    let dir = tempfile::tempdir().unwrap();
    // Pixels 0, 100, 128, 254 on one row. occ = 1 - p/255: 1.0, 0.608, 0.498, 0.004.
    let pixels = [0u8, 100, 128, 254];
    let mut p5 = b"P5\n# comment\n4 1\n255\n".to_vec();
    p5.extend_from_slice(&pixels);
    let values = |extra: &str, image: &[u8], name: &str| -> Vec<i8> {
        let yaml = write_case(dir.path(), name, image, extra);
        read_map(&yaml).unwrap().grid.cells().to_vec()
    };
    assert_eq!(values("negate: 0\n", &p5, "a.pgm"), vec![100, -1, -1, 0]);
    assert_eq!(
        values("negate: 0\nmode: trinary\n", &p5, "a.pgm"),
        vec![100, -1, -1, 0]
    );
    // negate: occ = p/255: 0.0, 0.392, 0.502, 0.996.
    assert_eq!(values("negate: 1\n", &p5, "a.pgm"), vec![0, -1, -1, 100]);
    // scale: in-between values are 99 * (occ - free) / (occupied - free), rounded.
    let scaled = |occ: f64| ((occ - 0.196) / (0.65 - 0.196) * 99.0).round() as i8;
    assert_eq!(
        values("negate: 0\nmode: scale\n", &p5, "a.pgm"),
        vec![
            100,
            scaled(1.0 - 100.0 / 255.0),
            scaled(1.0 - 128.0 / 255.0),
            0
        ]
    );
    // raw: the pixel value is the cell value when it is 0..=100.
    assert_eq!(
        values("negate: 0\nmode: raw\n", &p5, "a.pgm"),
        vec![0, 100, -1, -1]
    );
    // The same pixels as ASCII P2 and as PNG.
    let p2 = b"P2\n4 1\n255\n0 100\n128 254\n";
    assert_eq!(values("negate: 0\n", p2, "b.pgm"), vec![100, -1, -1, 0]);
    let mut png = Vec::new();
    image::GrayImage::from_raw(4, 1, pixels.to_vec())
        .unwrap()
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    assert_eq!(values("negate: 0\n", &png, "c.png"), vec![100, -1, -1, 0]);
}

// ---- bad input: one test per kind, each naming the file ----

#[test]
fn missing_yaml() {
    let err = read_map(Path::new("/nonexistent/dir/map.yaml")).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::NotFound), "{err}");
    assert_names_file(&err, "/nonexistent/dir/map.yaml");
}

#[test]
fn image_that_does_not_exist() {
    let dir = tempfile::tempdir().unwrap();
    let yaml = dir.path().join("map.yaml");
    fs::write(&yaml, "image: nothere.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n").unwrap();
    let err = read_map(&yaml).unwrap_err();
    assert!(
        matches!(err.kind, ReadErrorKind::MissingReferencedFile(_)),
        "{err}"
    );
    assert_names_file(&err, "nothere.pgm");
}

#[test]
fn malformed_yaml_names_the_line() {
    let dir = tempfile::tempdir().unwrap();
    let yaml = dir.path().join("map.yaml");
    fs::write(
        &yaml,
        "image: a.pgm\nresolution: 0.05\norigin: [0, 0, 0\nnegate: 0\n",
    )
    .unwrap();
    let err = read_map(&yaml).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::Yaml(_)), "{err}");
    assert!(
        matches!(err.location, Some(cifloc::Location::Line(l)) if l >= 3),
        "{err}"
    );
    assert_names_file(&err, "map.yaml");
}

#[test]
fn missing_and_invalid_keys() {
    let dir = tempfile::tempdir().unwrap();
    let yaml = dir.path().join("map.yaml");
    let base = "image: a.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";
    fs::write(&yaml, base.replace("resolution: 0.05\n", "")).unwrap();
    let err = read_metadata(&yaml).unwrap_err();
    assert!(
        matches!(err.kind, ReadErrorKind::MissingKey("resolution")),
        "{err}"
    );
    assert_names_file(&err, "map.yaml");
    for (from, to, key) in [
        ("origin: [0, 0, 0]", "origin: [0, 0]", "origin"),
        ("origin: [0, 0, 0]", "origin: [0, a, 0]", "origin"),
        ("resolution: 0.05", "resolution: -1", "resolution"),
        ("resolution: 0.05", "resolution: .nan", "resolution"),
        ("negate: 0", "negate: 2", "negate"),
        ("free_thresh: 0.196", "free_thresh: 0.9", "free_thresh"),
        (
            "free_thresh: 0.196",
            "free_thresh: 0.196\nmode: fancy",
            "mode",
        ),
    ] {
        fs::write(&yaml, base.replace(from, to)).unwrap();
        let err = read_metadata(&yaml).unwrap_err();
        assert!(
            matches!(&err.kind, ReadErrorKind::InvalidValue { key: k, .. } if k == key),
            "{to}: {err}"
        );
    }
    // The message shows the list as written, so a non-finite element is visible.
    fs::write(&yaml, base.replace("[0, 0, 0]", "[.nan, 0, 0]")).unwrap();
    let message = read_metadata(&yaml).unwrap_err().to_string();
    assert!(message.contains("got [.nan, 0, 0]"), "{message}");
    fs::write(&yaml, "").unwrap();
    assert!(matches!(
        read_metadata(&yaml).unwrap_err().kind,
        ReadErrorKind::Empty
    ));
    fs::write(&yaml, "- just\n- a list\n").unwrap();
    assert!(matches!(
        read_metadata(&yaml).unwrap_err().kind,
        ReadErrorKind::Yaml(_)
    ));
}

#[test]
fn truncated_pgm_names_the_byte() {
    let dir = tempfile::tempdir().unwrap();
    let real = fs::read(shared_data().join("map-ekumen-room309/ekumen_hq_room_309.pgm")).unwrap();
    let yaml = write_case(
        dir.path(),
        "cut.pgm",
        &real[..real.len() / 2],
        "negate: 0\n",
    );
    let err = read_map(&yaml).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::Truncated(_)), "{err}");
    assert!(matches!(err.location, Some(cifloc::Location::Byte(_))));
    assert_names_file(&err, "cut.pgm");
}

#[test]
fn empty_and_garbage_images() {
    let dir = tempfile::tempdir().unwrap();
    let yaml = write_case(dir.path(), "empty.pgm", b"", "negate: 0\n");
    let err = read_map(&yaml).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::Empty), "{err}");
    assert_names_file(&err, "empty.pgm");
    let yaml = write_case(
        dir.path(),
        "junk.pgm",
        b"this is not an image at all",
        "negate: 0\n",
    );
    let err = read_map(&yaml).unwrap_err();
    assert!(
        matches!(
            err.kind,
            ReadErrorKind::UnknownFormat(_) | ReadErrorKind::Image(_)
        ),
        "{err}"
    );
    assert_names_file(&err, "junk.pgm");
    let yaml = write_case(
        dir.path(),
        "hdr.pgm",
        b"P5\n4 x\n255\n\0\0\0\0",
        "negate: 0\n",
    );
    let err = read_map(&yaml).unwrap_err();
    assert!(matches!(err.kind, ReadErrorKind::Image(_)), "{err}");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn no_yaml_bytes_make_the_reader_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let dir = tempfile::tempdir().unwrap();
        let yaml = dir.path().join("map.yaml");
        fs::write(&yaml, &bytes).unwrap();
        let _ = read_map(&yaml);
    }

    #[test]
    fn no_yaml_text_with_map_keys_makes_the_reader_panic(
        values in proptest::collection::vec("[-0-9a-z.\\[\\], ]{0,12}", 6)
    ) {
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join("a.pgm"), b"P5\n2 2\n255\n\0\x10\xfe\xcd").unwrap();
        let yaml = dir.path().join("map.yaml");
        let keys = ["image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"];
        let text: String = keys.iter().zip(&values).map(|(k, v)| format!("{k}: {v}\n")).collect();
        fs::write(&yaml, text).unwrap();
        let _ = read_map(&yaml);
    }

    #[test]
    fn no_image_bytes_make_the_reader_panic(
        header in prop_oneof![Just(b"P5\n".to_vec()), Just(b"P2\n".to_vec()), Just(b"\x89PNG\r\n\x1a\n".to_vec()), Just(vec![])],
        bytes in proptest::collection::vec(any::<u8>(), 0..300)
    ) {
        let dir = tempfile::tempdir().unwrap();
        let mut image = header;
        image.extend_from_slice(&bytes);
        let yaml = write_case(dir.path(), "x.pgm", &image, "negate: 0\n");
        let _ = read_map(&yaml);
    }
}
