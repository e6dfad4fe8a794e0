//! Bad input gives a one-line error naming the file and the place, a non-zero exit, no panic.

use std::path::{Path, PathBuf};
use std::process::Command;

fn networks() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("networks")
}

/// Runs `marvin graph info FILE` and returns its stderr, asserting it failed cleanly.
fn fails(file: &Path) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(["graph", "info"])
        .arg(file)
        .output()
        .expect("marvin runs");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        !out.status.success(),
        "{}: expected failure",
        file.display()
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
    assert!(
        stderr.contains(&file.display().to_string()),
        "names the file: {stderr}"
    );
    stderr
}

/// Makes a FIFO at `path`.
fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.to_str().expect("utf8")).expect("path");
    // SAFETY: mkfifo with a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0, "mkfifo");
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).expect("temp file");
    p
}

#[test]
fn missing_empty_and_foreign_files() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = fails(&dir.path().join("nope.osm.pbf"));
    assert!(e.contains("No such file"), "{e}");
    let e = fails(&write(dir.path(), "empty.osm.pbf", b""));
    assert!(e.contains("empty"), "{e}");
    let e = fails(&write(
        dir.path(),
        "notes.osm.pbf",
        b"hello, this is not a map\n",
    ));
    assert!(e.contains("not an OpenStreetMap file"), "{e}");
    let e = fails(&write(
        dir.path(),
        "page.osm",
        b"<?xml version=\"1.0\"?>\n<html><body/></html>\n",
    ));
    assert!(e.contains("<html>"), "{e}");
    let e = fails(&write(
        dir.path(),
        "zip.osm.gz",
        &[0x1f, 0x8b, 8, 0, 1, 2, 3],
    ));
    assert!(e.contains("gzip"), "{e}");
}

#[test]
fn xml_syntax_error_names_the_line() {
    let broken = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/broken.osm");
    let e = fails(&broken);
    assert!(e.contains("line 6"), "{e}");
}

#[test]
fn truncated_xml_and_pbf() {
    let dir = tempfile::tempdir().expect("tempdir");
    let xml = std::fs::read(networks().join("xml/bautzen.osm")).expect("shipped");
    let e = fails(&write(dir.path(), "cut.osm", &xml[..xml.len() / 2]));
    assert!(e.contains("line"), "{e}");
    let pbf = std::fs::read(networks().join("monaco.osm.pbf")).expect("shipped");
    let e = fails(&write(dir.path(), "cut.osm.pbf", &pbf[..pbf.len() / 2]));
    assert!(e.contains("PBF block"), "{e}");
}

#[test]
fn corrupt_pbf_block_is_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut pbf = std::fs::read(networks().join("monaco.osm.pbf")).expect("shipped");
    // Scribble over compressed data in the middle of the file: zlib's checksum catches it.
    let mid = pbf.len() / 2;
    for b in &mut pbf[mid..mid + 64] {
        *b ^= 0x5a;
    }
    let e = fails(&write(dir.path(), "corrupt.osm.pbf", &pbf));
    assert!(e.contains("PBF block"), "{e}");
    assert!(e.contains("byte offset"), "{e}");
}

#[test]
fn extract_without_roads() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = fails(&write(
        dir.path(),
        "park.osm",
        b"<osm version=\"0.6\"><node id=\"1\" lat=\"1\" lon=\"1\"/><node id=\"2\" lat=\"1\" lon=\"1.001\"/>\
          <way id=\"3\"><nd ref=\"1\"/><nd ref=\"2\"/><tag k=\"highway\" v=\"footway\"/></way></osm>",
    ));
    assert!(e.contains("no drivable roads"), "{e}");
}

#[test]
fn export_writes_every_format() {
    let dir = tempfile::tempdir().expect("tempdir");
    for name in ["b.geojson", "b.svg", "b.png"] {
        let out = dir.path().join(name);
        let status = Command::new(env!("CARGO_BIN_EXE_marvin"))
            .args(["graph", "export"])
            .arg(networks().join("bautzen.osm.pbf"))
            .arg("-o")
            .arg(&out)
            .status()
            .expect("marvin runs");
        assert!(status.success(), "{name}");
        let bytes = std::fs::read(&out).expect("written");
        match name {
            "b.png" => assert_eq!(&bytes[1..4], b"PNG"),
            "b.svg" => assert!(String::from_utf8_lossy(&bytes).contains("<svg")),
            _ => {
                let v: serde_json::Value = serde_json::from_slice(&bytes).expect("valid JSON");
                let feats = v["features"].as_array().expect("features");
                assert_eq!(feats.len(), 79, "every segment, SCC and dropped");
                let in_scc = feats
                    .iter()
                    .filter(|f| f["properties"]["in_scc"] == true)
                    .count();
                assert_eq!(in_scc, 47);
                assert_eq!(feats[0]["geometry"]["type"], "LineString");
            }
        }
    }
}

#[test]
fn info_json_has_the_documented_keys() {
    let out = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(["graph", "info", "--json"])
        .arg(networks().join("bautzen.osm.pbf"))
        .output()
        .expect("marvin runs");
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    for key in [
        "file",
        "ways",
        "drivable_ways",
        "segments",
        "transitions",
        "scc_segments",
        "scc_transitions",
        "length_km",
        "missing_node_refs",
        "turn_restrictions_applied",
        "turn_restrictions_skipped",
    ] {
        assert!(v.get(key).is_some(), "missing key {key}");
    }
    assert_eq!(v["scc_segments"], 47);
}

#[test]
fn fuzz_found_overflowing_block_is_an_error() {
    // Found by fuzz/osm_pbf: a dense-node block whose coordinate arithmetic overflows inside
    // osmpbf (a panic with overflow checks on, garbage without). Block 2 is broken as well: the
    // first bad block is the one reported, whatever order the blocks were decoded in.
    let f = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz-overflow.osm.pbf");
    let e = fails(&f);
    assert!(e.contains("PBF block 1 "), "{e}");
}

/// Outputs are written by renaming a temporary file over the path, which must never replace
/// what is not a regular file: a FIFO given to `-o` is refused and left as it is, a symlink is
/// written through and stays a link, and `-` writes to standard output.
#[test]
fn outputs_never_replace_what_is_not_a_regular_file() {
    use std::os::unix::fs::FileTypeExt;
    let dir = tempfile::tempdir().expect("tempdir");
    let export = |out: &Path, format: Option<&str>| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_marvin"));
        cmd.args(["graph", "export"])
            .arg(networks().join("bautzen.osm.pbf"))
            .arg("-o")
            .arg(out);
        if let Some(f) = format {
            cmd.args(["--format", f]);
        }
        cmd.output().expect("marvin runs")
    };
    let fifo = dir.path().join("pipe.geojson");
    mkfifo(&fifo);
    let o = export(&fifo, None);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("a FIFO"), "{err}");
    let kind = std::fs::symlink_metadata(&fifo)
        .expect("still there")
        .file_type();
    assert!(kind.is_fifo(), "the FIFO was replaced");

    // A device node of our own (the kind /dev/full is), so that a regression could only
    // replace a node in a temporary folder; creating one needs root, as CI runs.
    let dev = dir.path().join("full.geojson");
    let c = std::ffi::CString::new(dev.to_str().expect("utf8")).expect("path");
    // SAFETY: mknod with a valid NUL-terminated path; makedev(1, 7) is /dev/full's number.
    let made = unsafe { libc::mknod(c.as_ptr(), libc::S_IFCHR | 0o600, libc::makedev(1, 7)) };
    if made == 0 {
        let o = export(&dev, None);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("a device"), "{err}");
        let kind = std::fs::symlink_metadata(&dev)
            .expect("still there")
            .file_type();
        assert!(kind.is_char_device(), "the device node was replaced");
    }

    let real = dir.path().join("real.geojson");
    let link = dir.path().join("link.geojson");
    std::fs::write(&real, b"old").expect("write");
    std::os::unix::fs::symlink(&real, &link).expect("symlink");
    let o = export(&link, None);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let kind = std::fs::symlink_metadata(&link).expect("link").file_type();
    assert!(kind.is_symlink(), "the link was replaced");
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&real).expect("target")).expect("JSON");
    assert!(v["features"].is_array(), "written through the link");

    let o = export(Path::new("-"), Some("geojson"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON on stdout");
    assert!(v["features"].is_array());
    assert!(!Path::new("-").exists(), "wrote a file named -");
}

/// Inputs that cannot be files of a finite size are refused at once: `graph info /dev/zero`
/// would read until memory is gone, and a FIFO without a writer would block for ever.
#[test]
fn devices_and_fifos_are_not_inputs() {
    let e = fails(Path::new("/dev/zero"));
    assert!(e.contains("a device"), "{e}");
    let dir = tempfile::tempdir().expect("tempdir");
    let fifo = dir.path().join("extract.osm.pbf");
    mkfifo(&fifo);
    let e = fails(&fifo);
    assert!(e.contains("a FIFO"), "{e}");
}

/// A PBF block that cannot be read is reported at its own start offset, not at the offset of
/// the block before it.
#[test]
fn a_bad_pbf_block_is_named_by_its_own_offset() {
    let pbf = std::fs::read(networks().join("bautzen.osm.pbf")).expect("shipped");
    let mut r = osmpbf::BlobReader::new_seekable(std::io::Cursor::new(&pbf[..])).expect("reader");
    let mut starts = Vec::new();
    while let Some(h) = r.next_header_skip_blob() {
        let (_, offset) = h.expect("intact file");
        starts.push(offset.expect("seekable reader knows offsets").0);
    }
    assert!(starts.len() >= 2, "{starts:?}");
    // Break the header length of the second block: it can no longer be read at all.
    let bad = starts[1] as usize;
    let mut broken = pbf.clone();
    broken[bad..bad + 4].copy_from_slice(&u32::MAX.to_be_bytes());
    let dir = tempfile::tempdir().expect("tempdir");
    let e = fails(&write(dir.path(), "broken.osm.pbf", &broken));
    assert!(
        e.contains("PBF block 1") && e.contains(&format!("byte offset {bad})")),
        "{e} (block starts {starts:?})"
    );
}

/// A marvin built without the `sumo` feature (`cargo build --no-default-features`, no libpython)
/// refuses a SUMO run in one line that says how to get the feature, and still runs the same
/// scenario under the macroscopic model.
#[cfg(not(feature = "sumo"))]
#[test]
fn sumo_run_without_the_feature_says_how_to_get_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/bautzen.toml");
    let run = |traffic: &str, out: &str| {
        Command::new(env!("CARGO_BIN_EXE_marvin"))
            .arg("run")
            .arg(&scenario)
            .args(["--traffic", traffic, "--quiet", "--out"])
            .arg(dir.path().join(out))
            .output()
            .expect("marvin runs")
    };
    let out = run("sumo", "sumo");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
    assert!(
        stderr.contains("without the `sumo` feature") && stderr.contains("--traffic macro"),
        "{stderr}"
    );
    assert!(!dir.path().join("sumo/summary.json").exists());
    let out = run("macro", "macro");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(dir.path().join("macro/summary.json").is_file());
}

/// A gzip that inflates into gigabytes of bytes that are not XML is refused from the first
/// megabytes, in bounded memory: the XML reader streams the inflated bytes and holds no more
/// than one element. Under a 1 GiB address-space limit, inflating the whole file first fails.
#[test]
fn a_gzip_bomb_is_refused_in_bounded_memory() {
    use std::io::Write as _;
    use std::os::unix::process::CommandExt as _;
    let dir = tempfile::tempdir().expect("tempdir");
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    gz.write_all(&vec![0u8; 64 << 20]).expect("deflate");
    let member = gz.finish().expect("gzip");
    // 24 gzip members of 64 MiB: 1.5 GiB once inflated.
    let bomb = write(dir.path(), "bomb.osm.gz", &member.repeat(24));
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_marvin"));
    cmd.args(["graph", "info"]).arg(&bomb);
    // SAFETY: setrlimit is async-signal-safe and touches no parent memory.
    unsafe {
        cmd.pre_exec(|| {
            let lim = libc::rlimit {
                rlim_cur: 1 << 30,
                rlim_max: 1 << 30,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let out = cmd.output().expect("marvin runs");
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert!(!e.contains("memory allocation"), "{e}");
    assert!(e.contains("bomb.osm.gz") && e.contains("line 1"), "{e}");
    assert_eq!(e.trim().lines().count(), 1, "{e}");
}

/// The gzip path still reads a real extract, with XML errors located by line.
#[test]
fn gzip_xml_reads_and_locates_errors() {
    use std::io::Write as _;
    let dir = tempfile::tempdir().expect("tempdir");
    let broken =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/broken.osm"))
            .expect("fixture");
    let plain = fails(&write(dir.path(), "broken.osm", &broken));
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    gz.write_all(&broken).expect("deflate");
    let zipped = fails(&write(
        dir.path(),
        "broken.osm.gz",
        &gz.finish().expect("gzip"),
    ));
    let at = |e: &str| e[e.find("line").expect("a line")..].to_string();
    assert_eq!(at(&plain), at(&zipped), "{plain} / {zipped}");
}

/// A scenario of a single `[region]` line and a fleet, its network given absolutely.
fn scenario(dir: &Path, region: &str, fleet: usize) -> PathBuf {
    let text = format!(
        "name = \"x\"\nnetwork = \"{}\"\nseed = 1\npasses = \"uniform:3\"\n[region]\n{region}\n\
         [fleet]\nsize = {fleet}\nobjective = \"paper\"\n[traffic]\nmodel = \"macro\"\n\
         [policy]\nname = \"greedy\"\n",
        networks().join("bautzen.osm.pbf").display()
    );
    write(dir, "x.toml", text.as_bytes())
}

/// Runs `marvin run` on a scenario expected to be refused before it runs; returns stderr.
fn run_refused(dir: &Path, sc: &Path, extra: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .arg("run")
        .arg(sc)
        .args(["--out", "r"])
        .args(extra)
        .current_dir(dir)
        .output()
        .expect("marvin runs");
    let e = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(1), "{e}");
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    assert!(!dir.join("r").exists(), "nothing written: {e}");
    e
}

#[test]
fn a_region_no_fleet_can_drive_is_refused_at_its_key() {
    let dir = tempfile::tempdir().expect("tempdir");
    // A bbox around one segment (44608017_0f, a motorway link): no cycle through it.
    let sc = scenario(
        dir.path(),
        "bbox = [14.4127, 51.18769, 14.41342, 51.18781]",
        1,
    );
    let e = run_refused(dir.path(), &sc, &[]);
    assert!(
        e.contains("x.toml:6: region.bbox") && e.contains("1 segment"),
        "{e}"
    );
    let sc = scenario(dir.path(), "segments = 1", 1);
    let e = run_refused(dir.path(), &sc, &[]);
    assert!(e.contains("x.toml:6: region.segments"), "{e}");
    // Outside the extract, and with lon and lat swapped: the error says where the roads are.
    let sc = scenario(dir.path(), "bbox = [0.0, 0.0, 1.0, 1.0]", 1);
    let e = run_refused(dir.path(), &sc, &[]);
    assert!(
        e.contains("x.toml:6: region.bbox") && e.contains("roads span lon 14.40"),
        "{e}"
    );
    assert!(!e.contains("no drivable roads"), "{e}");
    let sc = scenario(dir.path(), "bbox = [51.17, 14.40, 51.19, 14.44]", 1);
    let e = run_refused(dir.path(), &sc, &[]);
    assert!(e.contains("lon_min, lat_min"), "{e}");
}

#[test]
fn scenario_errors_found_late_still_name_their_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let sc = scenario(dir.path(), "", 60);
    let e = run_refused(dir.path(), &sc, &[]);
    assert!(
        e.contains("x.toml:8: fleet.size") && e.contains("47 segments"),
        "{e}"
    );
    let sc = scenario(dir.path(), "", 1);
    let e = run_refused(dir.path(), &sc, &["--policy", "marvin"]);
    assert!(e.contains("--policy marvin needs --weights"), "{e}");
    assert!(!e.contains(":0:"), "{e}");
}

/// `marvin ARGS` run in a scratch folder, asserting it failed in one line without a panic;
/// returns that line.
fn refused(args: &[&str]) -> String {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(args)
        .current_dir(dir.path())
        .output()
        .expect("marvin runs");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "{args:?}: expected failure");
    assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    assert_eq!(
        stderr.trim().lines().count(),
        1,
        "{args:?}: one line: {stderr}"
    );
    assert_eq!(
        std::fs::read_dir(dir.path()).expect("list").count(),
        0,
        "{args:?} wrote into the folder"
    );
    stderr
}

/// `bench model` refuses an empty batch (it panicked) and sizes past its bounds (they ran
/// until memory was gone), saying the range, which --help states too.
#[test]
fn bench_model_sizes_are_bounded() {
    let cases: &[(&[&str], &str)] = &[
        (
            &["--batch", "0"],
            "--batch 0: must be from 1 to 1000 graphs",
        ),
        (
            &["--batch", "5000"],
            "--batch 5000: must be from 1 to 1000 graphs",
        ),
        (
            &["--sizes", "25,200000"],
            "--sizes 200000: every size must be from 2",
        ),
        (&["--sizes", "0"], "--sizes 0: every size must be from 2"),
        (
            &["--train-size", "100000"],
            "--train-size 100000: must be from 2 to 1000",
        ),
        (
            &["--train-size", "0"],
            "--train-size 0: must be from 2 to 1000",
        ),
        (
            &["--micro-batch", "0"],
            "--micro-batch 0: must be at least 1",
        ),
    ];
    for (args, want) in cases {
        let e = refused(&[&["bench", "model"], *args].concat());
        assert!(e.contains(want), "{args:?}: {e}");
    }
    let e = refused(&["bench", "model", "--sizes", "20000"]);
    assert!(e.contains("to 10000 segments"), "{e}");
    let help = Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(["bench", "model", "--help"])
        .output()
        .expect("marvin runs");
    let help = String::from_utf8_lossy(&help.stdout);
    for bound in [
        "from 2 to 10000 segments",
        "from 1 to 1000",
        "from 2 to 1000",
    ] {
        assert!(help.contains(bound), "--help does not say {bound}: {help}");
    }
}

/// `--jobs 0` is refused by every command that has it, in the words of `report`'s check (it
/// was taken for 1 by `run`, `sweep` and `bench scenarios`).
#[test]
fn zero_jobs_are_refused_everywhere() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let scenario = root.join("scenarios/bautzen.toml");
    let sweep = root.join("sweeps/train.toml");
    let (scenario, sweep) = (
        scenario.to_str().expect("utf8"),
        sweep.to_str().expect("utf8"),
    );
    for args in [
        &["run", scenario, "--jobs", "0"][..],
        &["run", scenario, scenario, "--jobs", "0"],
        &["sweep", sweep, "--jobs", "0"],
        &["bench", "scenarios", "--scenarios", scenario, "--jobs", "0"],
        &[
            "report",
            "--dataset",
            "data",
            "--out",
            "report",
            "--jobs",
            "0",
        ],
    ] {
        let e = refused(args);
        assert!(e.contains("--jobs must be at least 1"), "{args:?}: {e}");
    }
}
