//! The command line on a closed pipe (`portloc locate f | head -c 10`):
//! no panic, no noise, the exit code of the outcome.

use std::path::Path;
use std::process::{Command, Stdio};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_portloc"))
}

fn fixture_path(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
        .display()
        .to_string()
}

/// Runs `cmd` with stdout on a pipe whose reader is already closed: every
/// write fails with EPIPE.
fn run_into_closed_pipe(mut cmd: Command) -> (Option<i32>, String) {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = cmd
        .stdout(Stdio::from(writer))
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn locate_into_a_closed_pipe_exits_quietly_with_its_outcome() {
    let mut c = bin();
    c.arg("locate").arg(fixture_path("paper-front-s0.json"));
    let (code, stderr) = run_into_closed_pipe(c);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(stderr, "", "nothing to say");
    assert_eq!(code, Some(0), "found: exit 0 ({stderr})");

    // a refused scan keeps its exit code (2: invalid input)
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.json");
    std::fs::write(
        &bad,
        br#"{"scan": {"sensor": {"x_mm": 0, "y_mm": 0, "yaw_deg": 90}, "layers": []}}"#,
    )
    .unwrap();
    let mut c = bin();
    c.arg("locate").arg(&bad);
    let (code, stderr) = run_into_closed_pipe(c);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(code, Some(2), "{stderr}");
}

#[test]
fn large_outputs_into_a_closed_pipe_do_not_panic() {
    let mut c = bin();
    c.arg("openapi");
    let (code, stderr) = run_into_closed_pipe(c);
    assert_eq!((code, stderr.as_str()), (Some(0), ""));
    let mut c = bin();
    c.args([
        "simulate",
        "--position",
        "front",
        "--seed",
        "1",
        "--out",
        "-",
    ]);
    let dir = tempfile::tempdir().unwrap();
    c.arg("--truth").arg(dir.path().join("t.json"));
    let (code, stderr) = run_into_closed_pipe(c);
    assert_eq!((code, stderr.as_str()), (Some(0), ""));
}

#[test]
fn piped_into_head_as_in_a_shell() {
    // the shell pipeline of the issue; pipefail reports portloc's own exit code
    let script = format!(
        "set -o pipefail; {} locate {} | head -c 10 >/dev/null",
        env!("CARGO_BIN_EXE_portloc"),
        fixture_path("paper-front-s0.json")
    );
    let out = Command::new("bash").args(["-c", &script]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    let script = format!(
        "set -o pipefail; {} openapi | head -c 10 >/dev/null",
        env!("CARGO_BIN_EXE_portloc")
    );
    let out = Command::new("bash").args(["-c", &script]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.code(), Some(0), "{stderr}");
}
