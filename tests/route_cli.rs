//! End-to-end: the `skylane route` commands on the repository's routes and on bad files.

use skylane_e2e::{repo_root, skylane};
use std::fs;

/// The paper's Table 1: (route, length m, SAC rad).
const TABLE1: &[(&str, f64, f64)] = &[
    ("blocks-1", 145.90, 5.00),
    ("blocks-2", 239.39, 4.48),
    ("landscape-3", 267.22, 4.23),
    ("landscape-4", 412.16, 6.63),
];

#[test]
fn routes_match_table_1_within_half_a_percent() {
    for &(name, len, sac) in TABLE1 {
        let out = skylane()
            .args(["route", "info", name, "--json"])
            .output()
            .expect("run skylane");
        assert!(
            out.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
        assert_eq!(v["name"], name);
        let l = v["length_m"].as_f64().expect("length_m");
        let s = v["sac_rad"].as_f64().expect("sac_rad");
        assert!(v["waypoints"].as_u64().expect("waypoints") >= 2);
        assert!((l - len).abs() / len < 0.005, "{name}: length {l} vs {len}");
        assert!((s - sac).abs() / sac < 0.005, "{name}: SAC {s} vs {sac}");
        // Delivery routes stay inside ±150 m.
        let text = fs::read_to_string(repo_root().join(format!("fleet-config/routes/{name}.toml")))
            .expect("route file");
        let route: toml_like::Waypoints = toml_like::parse(&text);
        assert!(route
            .0
            .iter()
            .all(|(x, y)| x.abs() <= 150.0 && y.abs() <= 150.0));
    }
}

#[test]
fn route_info_by_path_and_plain_text() {
    let path = repo_root().join("fleet-config/routes/blocks-1.toml");
    let out = skylane()
        .args(["route", "info"])
        .arg(&path)
        .output()
        .expect("run");
    assert!(out.status.success());
    let s = String::from_utf8_lossy(&out.stdout);
    assert!(
        s.contains("145.9") && s.contains("5.00 rad") && s.contains("6 waypoints"),
        "{s}"
    );
}

#[test]
fn route_check_accepts_the_repository_routes() {
    let dir = repo_root().join("fleet-config/routes");
    let mut cmd = skylane();
    cmd.args(["route", "check"]);
    for &(name, _, _) in TABLE1 {
        cmd.arg(dir.join(format!("{name}.toml")));
    }
    let out = cmd.output().expect("run");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `skylane route info ... | head` with the reader already gone: the command ends with the
/// shell's status for a closed pipe (141) and prints no panic.
#[test]
fn a_closed_stdout_ends_the_command_quietly() {
    let (reader, writer) = std::io::pipe().expect("pipe");
    drop(reader);
    let out = skylane()
        .args(["route", "info", "blocks-1"])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .expect("run");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(141), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.trim().is_empty(), "nothing on stderr: {stderr}");
}

/// Each bad input gets a non-zero exit and an error naming the file and the field.
#[test]
fn route_check_refuses_each_bad_input() {
    let dir = tempfile::tempdir().expect("tmp");
    let good_world = "world = { kind = \"blocks\", seed = 1 }\n";
    let cases: &[(&str, String, &[&str])] = &[
        ("missing-key", "name = \"a\"\nwaypoints = [[0.0,0.0],[1.0,0.0]]\n".into(), &["world"]),
        (
            "unknown-key",
            format!("name = \"a\"\n{good_world}colour = 3\nwaypoints = [[0.0,0.0],[1.0,0.0]]\n"),
            &["colour"],
        ),
        ("one-waypoint", format!("name = \"a\"\n{good_world}waypoints = [[0.0,0.0]]\n"), &["waypoints", "at least 2"]),
        (
            "non-finite",
            format!("name = \"a\"\n{good_world}waypoints = [[0.0,0.0],[nan,0.0]]\n"),
            &["waypoints[1]", "finite"],
        ),
        (
            "identical",
            format!("name = \"a\"\n{good_world}waypoints = [[0.0,0.0],[2.0,0.0],[2.0,0.0]]\n"),
            &["waypoints[2]"],
        ),
        (
            "unknown-world",
            "name = \"a\"\nworld = { kind = \"moon\", seed = 1 }\nwaypoints = [[0.0,0.0],[1.0,0.0]]\n".into(),
            &["moon"],
        ),
        (
            "zero-altitude",
            format!("name = \"a\"\n{good_world}altitude_m = 0.0\nwaypoints = [[0.0,0.0],[1.0,0.0]]\n"),
            &["altitude_m"],
        ),
        (
            "negative-speed",
            format!("name = \"a\"\n{good_world}speed_mps = -1.0\nwaypoints = [[0.0,0.0],[1.0,0.0]]\n"),
            &["speed_mps"],
        ),
        ("not-toml", "<route><name>a</name></route>\n".into(), &[]),
    ];
    for (file, text, needles) in cases {
        let path = dir.path().join(format!("{file}.toml"));
        fs::write(&path, text).expect("write");
        let out = skylane()
            .args(["route", "check"])
            .arg(&path)
            .output()
            .expect("run");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{file}: accepted");
        assert!(
            err.contains(&format!("{file}.toml")),
            "{file}: error does not name the file: {err}"
        );
        for n in *needles {
            assert!(
                err.contains(n),
                "{file}: error does not mention `{n}`: {err}"
            );
        }
        assert!(!err.contains("panicked"), "{file}: panicked: {err}");
    }
    // A path that does not exist.
    let out = skylane()
        .args(["route", "check", "/no/such/route.toml"])
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/no/such/route.toml"));
    // The first bad file stops the check, after the good ones before it.
    let good = repo_root().join("fleet-config/routes/blocks-1.toml");
    let bad = dir.path().join("one-waypoint.toml");
    let out = skylane()
        .args(["route", "check"])
        .arg(&good)
        .arg(&bad)
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("blocks-1.toml: ok"));
}

/// A tiny reader for the waypoint arrays, so this test checks the files independently of
/// the code under test.
mod toml_like {
    pub struct Waypoints(pub Vec<(f64, f64)>);
    pub fn parse(text: &str) -> Waypoints {
        let start = text.find("waypoints").expect("waypoints key");
        let body = &text[start..];
        let mut out = Vec::new();
        for part in body.split('[').skip(2) {
            let inner = part.split(']').next().unwrap_or("");
            let nums: Vec<f64> = inner
                .split(',')
                .filter_map(|s| s.trim().parse().ok())
                .collect();
            if nums.len() == 2 {
                out.push((nums[0], nums[1]));
            }
        }
        Waypoints(out)
    }
}
