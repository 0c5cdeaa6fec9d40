//! The invariants of ARCHITECTURE.md that a reading of the sources can check:
//! the engine is pure (no IO, no async, no serde, no HTTP, no database, no
//! environment, no clock) and the engine's domain types are not DTOs.

use std::path::Path;

/// Paths and macros the engine must never use (as written in its sources).
const FORBIDDEN: &[&str] = &[
    "axum",
    "tokio",
    "serde",
    "sqlx",
    "reqwest",
    "hyper",
    "tracing",
    "metrics::",
    "std::fs",
    "std::net",
    "std::env",
    "std::process",
    "std::io",
    "std::thread",
    "Instant::now",
    "SystemTime",
    "println!",
    "eprintln!",
    "print!(",
    "dbg!(",
];

fn engine_sources() -> Vec<(String, String)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/engine");
    let mut out = Vec::new();
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "rs") {
            out.push((
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read_to_string(&p).unwrap(),
            ));
        }
    }
    assert!(
        out.len() >= 8,
        "the engine's sources were not found in {dir:?}"
    );
    out
}

#[test]
fn the_engine_does_no_io_and_knows_no_adapter() {
    let mut found = Vec::new();
    for (file, src) in engine_sources() {
        // unit tests (`#[cfg(test)]` to the end of the file) may read fixtures
        let code_part = src.split("#[cfg(test)]").next().unwrap_or("");
        for (n, line) in code_part.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            for f in FORBIDDEN {
                if code.contains(f) {
                    found.push(format!("src/engine/{file}:{}: {f}: {}", n + 1, line.trim()));
                }
            }
        }
    }
    assert!(
        found.is_empty(),
        "the engine must stay pure:\n{}",
        found.join("\n")
    );
}

#[test]
fn the_check_itself_finds_what_it_looks_for() {
    // a check that cannot fail proves nothing: the same scan over a line that
    // breaks the rule must flag it
    let line = "    let t = std::time::Instant::now(); eprintln!(\"{t:?}\");";
    let hits: Vec<&str> = FORBIDDEN
        .iter()
        .copied()
        .filter(|f| line.contains(f))
        .collect();
    assert!(
        hits.contains(&"Instant::now") && hits.contains(&"eprintln!"),
        "{hits:?}"
    );
    assert!(!FORBIDDEN.iter().any(|f| "let x = a.max(b);".contains(f)));
}
