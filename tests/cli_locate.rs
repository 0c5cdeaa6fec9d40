//! The command line as a new user meets it: `portloc locate` reads what the
//! service reads (gzip, CBOR) and exits as each fixture's truth says, the
//! exit codes are in `--help` and the README alike, every option says its
//! default, `simulate` says what it wrote, `keygen` names the scopes.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_portloc"))
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn run(args: &[&str]) -> Output {
    bin().args(args).stdin(Stdio::null()).output().unwrap()
}

fn locate(path: &Path) -> (i32, Value, String) {
    let out = bin()
        .arg("locate")
        .arg(path)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let v = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    (
        out.status.code().unwrap_or(-1),
        v,
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Whether a port must be found, by fixture name (tests/fixtures/index.json,
/// written by make_fixtures.sh: a port outside the scanned heights exists,
/// its truth has a centre, but it must be refused).
fn must_find() -> std::collections::BTreeMap<String, bool> {
    let v: Value =
        serde_json::from_slice(&std::fs::read(fixtures().join("index.json")).unwrap()).unwrap();
    v.as_array()
        .unwrap()
        .iter()
        .map(|f| (f["name"].as_str().unwrap().to_string(), f["port"] == true))
        .collect()
}

/// Every request fixture (`NAME.json` or `NAME.json.gz`) with its truth.
fn request_fixtures() -> Vec<(PathBuf, Value)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(fixtures()).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        let Some(stem) = name
            .strip_suffix(".json.gz")
            .or_else(|| name.strip_suffix(".json"))
        else {
            continue;
        };
        if stem.ends_with(".truth") || stem == "index" {
            continue;
        }
        let truth = fixtures().join(format!("{stem}.truth.json"));
        let t: Value = serde_json::from_slice(
            &std::fs::read(&truth).unwrap_or_else(|e| panic!("{}: {e}", truth.display())),
        )
        .unwrap();
        out.push((p, t));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn locate_exits_as_every_fixtures_truth_says() {
    let all = request_fixtures();
    let gz = all
        .iter()
        .filter(|(p, _)| p.extension().is_some_and(|e| e == "gz"))
        .count();
    assert!(
        all.len() >= 30 && gz >= 29,
        "{} fixtures, {gz} gzip",
        all.len()
    );
    let expected = must_find();
    assert_eq!(expected.len(), all.len(), "every fixture is in index.json");
    for (path, truth) in &all {
        let name = path.file_name().unwrap().to_string_lossy();
        let stem = name.trim_end_matches(".gz").trim_end_matches(".json");
        let find = *expected
            .get(stem)
            .unwrap_or_else(|| panic!("{stem} is not in index.json"));
        let (code, v, stderr) = locate(path);
        if find {
            assert_eq!(code, 0, "{name}: {stderr} {v}");
            let (c, t) = (&v["center_mm"], &truth["center_mm"]);
            let e: f64 = ["x", "y", "z"]
                .iter()
                .map(|k| (c[k].as_f64().unwrap() - t[k].as_f64().unwrap()).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(e < 2.0, "{name}: centre {c} vs truth {t}: {e:.3} mm");
        } else {
            assert_eq!(code, 3, "{name}: {stderr} {v}");
            assert_eq!(v["type"], "/problems/port-not-found", "{name}: {v}");
        }
    }
}

#[test]
fn locate_reads_gzip_and_cbor_from_files_and_stdin() {
    let dir = tempfile::tempdir().unwrap();
    let json = std::fs::read(fixtures().join("paper-front-s0.json")).unwrap();
    let doc: Value = serde_json::from_slice(&json).unwrap();
    let mut cbor = Vec::new();
    ciborium::into_writer(&doc, &mut cbor).unwrap();
    let gzip = |b: &[u8]| {
        use std::io::Write;
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        e.write_all(b).unwrap();
        e.finish().unwrap()
    };
    let files = [
        ("req.cbor", cbor.clone()),   // by extension
        ("req.bin", cbor.clone()),    // by the first byte
        ("req.cbor.gz", gzip(&cbor)), // gzip by magic, then by extension
        ("req.data", gzip(&json)),    // gzip by magic, no extension
    ];
    let (_, reference, _) = locate(&fixtures().join("paper-front-s0.json"));
    for (name, bytes) in files {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        let (code, v, stderr) = locate(&p);
        assert_eq!(code, 0, "{name}: {stderr} {v}");
        assert_eq!(v["center_mm"], reference["center_mm"], "{name}");
    }
    // stdin, gzip
    let mut child = bin()
        .args(["locate", "-"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    std::io::Write::write_all(&mut child.stdin.take().unwrap(), &gzip(&json)).unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(0));
    // a cut gzip stream is invalid input
    let p = dir.path().join("cut.json.gz");
    let g = gzip(&json);
    std::fs::write(&p, &g[..g.len() / 2]).unwrap();
    let (code, _, stderr) = locate(&p);
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("gzip"), "{stderr}");
}

#[test]
fn locate_exit_codes_for_what_cannot_be_read_or_is_invalid() {
    let dir = tempfile::tempdir().unwrap();
    let (code, _, stderr) = locate(&dir.path().join("missing.json"));
    assert_eq!(code, 1, "{stderr}");
    assert!(stderr.contains("missing.json"), "{stderr}");
    let p = dir.path().join("bad.json");
    std::fs::write(&p, br#"{"scan": {"sensor": [302, 305, 90], "layers": []}}"#).unwrap();
    let (code, v, _) = locate(&p);
    assert_eq!(code, 2);
    assert_eq!(v["type"], "/problems/invalid-body", "{v}");
    assert_eq!(v["pointer"], "/scan/sensor", "{v}");
}

/// The "Exit codes:" block of a `--help`.
fn exit_code_lines(help: &str) -> Vec<String> {
    let block = help
        .split("Exit codes:")
        .nth(1)
        .unwrap_or_else(|| panic!("no exit codes in {help}"));
    block
        .lines()
        .skip(1) // the rest of the "Exit codes:" line
        .map(str::trim)
        .take_while(|l| !l.is_empty())
        .map(str::to_string)
        .collect()
}

#[test]
fn exit_codes_are_in_help_and_in_the_readme_alike() {
    let readme =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
    for args in [&["--help"][..], &["locate", "--help"][..]] {
        let out = run(args);
        assert!(out.status.success());
        let help = String::from_utf8(out.stdout).unwrap();
        let lines = exit_code_lines(&help);
        for code in ["0", "1", "2", "3"] {
            assert!(
                lines.iter().any(|l| l.starts_with(&format!("{code} "))),
                "{args:?}: no exit code {code} in {lines:?}"
            );
        }
        for l in &lines {
            assert!(
                readme.contains(l.as_str()),
                "README lacks the help line {l:?}"
            );
        }
    }
}

/// The options of a `--help` that take a value, each with its help text.
fn options(help: &str) -> Vec<(String, String)> {
    let mut out: Vec<(String, String)> = Vec::new();
    for line in help.lines() {
        let t = line.trim_start();
        if t.starts_with("--") || (t.starts_with('-') && t.contains(", --")) {
            let flag = t
                .split_whitespace()
                .find(|w| w.starts_with("--"))
                .unwrap()
                .to_string();
            let takes_value = t.contains('<');
            if takes_value {
                out.push((flag, t.to_string()));
            } else {
                out.push((String::new(), String::new()));
            }
        } else if let Some(last) = out.last_mut() {
            if !last.0.is_empty() {
                last.1.push(' ');
                last.1.push_str(t);
            }
        }
    }
    out.into_iter().filter(|(f, _)| !f.is_empty()).collect()
}

#[test]
fn every_option_says_its_default() {
    for (cmd, required) in [
        ("serve", &[][..]),
        ("simulate", &[][..]),
        ("keygen", &["--name"][..]),
    ] {
        let out = run(&[cmd, "--help"]);
        let help = String::from_utf8(out.stdout).unwrap();
        let opts = options(&help);
        assert!(!opts.is_empty(), "{help}");
        for (flag, text) in opts {
            if required.contains(&flag.as_str()) {
                continue;
            }
            assert!(
                text.to_ascii_lowercase().contains("default"),
                "{cmd} {flag}: no default in {text:?}"
            );
        }
    }
    // retention: what the flag says is what the configuration does
    let help = String::from_utf8(run(&["serve", "--help"]).stdout).unwrap();
    assert!(help.contains("30 days for jobs"), "{help}");
    assert!(help.contains("90 for results"), "{help}");
}

#[test]
fn simulate_says_in_one_line_what_it_wrote_and_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("req.json");
    let out = run(&[
        "simulate",
        "--seed",
        "3",
        "--out",
        out_path.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert_eq!(stdout.lines().count(), 1, "{stdout}");
    let truth: Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("req.truth.json")).unwrap()).unwrap();
    let c = &truth["center_mm"];
    for want in [
        format!("wrote {}", out_path.display()),
        format!("{}", dir.path().join("req.truth.json").display()),
        format!(
            "port at ({:.1}, {:.1}, {:.1}) mm",
            c["x"].as_f64().unwrap(),
            c["y"].as_f64().unwrap(),
            c["z"].as_f64().unwrap()
        ),
        "radius 20.0 mm".to_string(),
        "29 layers × 5 rotations".to_string(),
        "seed 3".to_string(),
    ] {
        assert!(stdout.contains(&want), "{stdout:?} lacks {want:?}");
    }
    // the request to stdout: the summary goes to stderr, the pipe stays clean
    let out = run(&["simulate", "--no-port"]);
    assert!(out.status.success());
    let _: Value = serde_json::from_slice(&out.stdout).expect("stdout is the request alone");
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(
        stderr.contains("wrote stdout") && stderr.contains("no port"),
        "{stderr}"
    );
}

#[test]
fn keygen_names_the_scopes() {
    let help = String::from_utf8(run(&["keygen", "--help"]).stdout).unwrap();
    assert!(help.contains("read") && help.contains("write"), "{help}");
    assert!(help.contains("possible values: read, write"), "{help}");
    let out = run(&["keygen", "--scope", "admin", "--name", "x"]);
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(
        stderr.contains("read") && stderr.contains("write"),
        "{stderr}"
    );
}
