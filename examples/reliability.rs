//! The envelope study and its reliability diagram.
//!
//! `cargo run --example reliability -- [FIRST_SEED] [COUNT] [--svg docs/reliability.svg]`
//! locates COUNT envelope scenes (default: seeds 10000..15000, the asserted
//! study of tests/engine_calibration.rs; about 80 s in release), prints the
//! tables per range band, and
//! with `--svg` draws confidence against hit rate per bin, with the counts,
//! for the tolerances 0.5, 1 and 2 mm. `--dump` prints one line per located
//! scene; `--no-probes` turns off the wall returns' bound (FitParams), and
//! the other flags (below) set the edge and wall-return models, for tuning
//! on seeds 1000..4000.

use portloc::engine::metrics::ReliabilityBin;
use portloc::engine::study::{self, TOLERANCES_MM};

fn svg(tables: &[(Vec<ReliabilityBin>, f64)], n_scenes: usize) -> String {
    let (w, h, m) = (560.0, 560.0, 60.0);
    let side = w - 2.0 * m;
    let x = |c: f64| m + c * side;
    let y = |c: f64| h - m - c * side;
    let colours = ["#1b6ca8", "#d1495b", "#2e8540"];
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"{w}\" height=\"{h}\" fill=\"white\"/>\n\
         <text x=\"{}\" y=\"24\" text-anchor=\"middle\" font-size=\"15\">Reliability over {n_scenes} envelope scenes (5 bins)</text>\n\
         <line x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"#999\" stroke-dasharray=\"4 4\"/>\n\
         <rect x=\"{m}\" y=\"{m}\" width=\"{side}\" height=\"{side}\" fill=\"none\" stroke=\"black\"/>\n",
        w / 2.0,
        x(0.0),
        y(0.0),
        x(1.0),
        y(1.0)
    );
    for k in 0..=5 {
        let v = k as f64 / 5.0;
        s += &format!(
            "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{v:.1}</text>\n<text x=\"{}\" y=\"{}\" text-anchor=\"end\">{v:.1}</text>\n",
            x(v),
            h - m + 18.0,
            m - 6.0,
            y(v) + 4.0
        );
    }
    s += &format!(
        "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">mean confidence in the bin</text>\n\
         <text x=\"16\" y=\"{}\" text-anchor=\"middle\" transform=\"rotate(-90 16 {})\">hit rate (error within tolerance)</text>\n",
        w / 2.0,
        h - 20.0,
        h / 2.0,
        h / 2.0
    );
    for (t, (table, ece)) in tables.iter().enumerate() {
        let c = colours[t];
        let pts: Vec<&ReliabilityBin> = table.iter().filter(|b| b.n > 0).collect();
        let path: Vec<String> = pts
            .iter()
            .map(|b| format!("{:.1},{:.1}", x(b.mean_confidence), y(b.hit_rate)))
            .collect();
        s += &format!(
            "<polyline points=\"{}\" fill=\"none\" stroke=\"{c}\" stroke-width=\"1.5\"/>\n",
            path.join(" ")
        );
        for b in pts {
            let r = 3.0 + (b.n as f64).sqrt() * 0.6;
            s += &format!(
                "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"{r:.1}\" fill=\"{c}\" fill-opacity=\"0.5\"/>\n\
                 <text x=\"{:.1}\" y=\"{:.1}\" fill=\"{c}\">n={}</text>\n",
                x(b.mean_confidence),
                y(b.hit_rate),
                x(b.mean_confidence) + r + 2.0,
                y(b.hit_rate) - 4.0 - 12.0 * t as f64,
                b.n
            );
        }
        s += &format!(
            "<text x=\"{}\" y=\"{}\" fill=\"{c}\">tolerance {} mm: ECE {ece:.3}</text>\n",
            m + 10.0,
            m + 18.0 + 16.0 * t as f64,
            TOLERANCES_MM[t]
        );
    }
    s + "</svg>\n"
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let svg_out = args
        .iter()
        .position(|a| a == "--svg")
        .and_then(|i| args.get(i + 1).cloned());
    // tuning: --footprint F sets the footprint sigma fraction (--footprint-open
    // where the hole is read from missing returns); --probe-depth,
    // --probe-depth-open and --probe-soft the wall returns' model
    let value_of = |flag: &str| -> Option<f64> {
        let i = args.iter().position(|a| a == flag)?;
        args.get(i + 1)?.parse().ok()
    };
    let mut params = portloc::engine::fit::FitParams::default();
    if let Some(f) = value_of("--footprint") {
        params.footprint_sigma_fraction = f;
    }
    if let Some(f) = value_of("--footprint-open") {
        params.footprint_sigma_fraction_open = f;
    }
    // --no-probes: the wall returns of layers without edges do not bound
    // the circle; --no-ties: an edge's sigma is the gap at its split alone;
    // --gap-mixed F: the fraction of the half footprint taken off a gap with
    // a surface behind (FitParams)
    if args.iter().any(|a| a == "--no-probes") {
        params.wall_return_probes = false;
    }
    if args.iter().any(|a| a == "--no-ties") {
        params.split_sigma_from_ties = false;
    }
    if let Some(f) = value_of("--gap-mixed") {
        params.behind_gap_mixed_fraction = f;
    }
    if let Some(f) = value_of("--probe-depth") {
        params.probe_depth_fraction = f;
    }
    if let Some(f) = value_of("--probe-depth-open") {
        params.probe_depth_fraction_open = f;
    }
    if let Some(f) = value_of("--probe-soft") {
        params.probe_softness_fraction = f;
    }
    let flag_values: Vec<usize> = [
        "--svg",
        "--footprint",
        "--footprint-open",
        "--probe-depth",
        "--probe-depth-open",
        "--probe-soft",
        "--gap-mixed",
    ]
    .iter()
    .filter_map(|f| args.iter().position(|a| a == f).map(|i| i + 1))
    .collect();
    let nums: Vec<u64> = args
        .iter()
        .enumerate()
        .filter(|(i, _)| !flag_values.contains(i))
        .filter_map(|(_, a)| a.parse().ok())
        .collect();
    let first = nums.first().copied().unwrap_or(10_000);
    let count = nums.get(1).copied().unwrap_or(5000);
    let records = study::run_with(first..first + count, &params);
    print!("{}", study::report(&records));
    if args.iter().any(|a| a == "--dump") {
        // one line per located scene: seed range behind rotations error conf(0.5, 1, 2) nse(x, y, z)
        for r in &records {
            if let (Ok((e, c)), Some(n)) = (&r.outcome, r.normalised_sq_error) {
                println!(
                    "dump {} {:.1} {} {} {e:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4}",
                    r.seed, r.range_mm, r.behind, r.rotations, c[0], c[1], c[2], n[0], n[1], n[2]
                );
            }
        }
    }
    if let Some(path) = svg_out {
        let all: Vec<&study::Record> = records.iter().collect();
        let s = study::summary(&all);
        std::fs::write(&path, svg(&s.reliability, records.len())).expect("write the SVG");
        println!("wrote {path}");
    }
}
