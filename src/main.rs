//! The portloc command line: serve, locate offline, simulate, print the spec.

use clap::{Parser, Subcommand};
use portloc::config::Config;
use portloc::http::Application;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "portloc",
    version,
    about = "Locates a tanker's filling port from layered RPLIDAR scans",
    after_help = EXIT_CODES
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

/// The exit codes, in `--help` and the README (a test keeps them equal).
const EXIT_CODES: &str = "\
Exit codes:
  0  success (locate: the port was found)
  1  cannot read or write: a missing or unreadable file, a closed stdin, a failed start
  2  invalid input: what the service would refuse (400, 413, 415, a 422 other than
     no port), a bad flag or configuration
  3  locate: no port found (port-not-found or reference-not-found): the arm must not move";

#[derive(clap::Args, Debug)]
struct ServeArgs {
    /// A TOML config file (see docker/portloc.toml; default: none, built-in defaults); env and flags override it.
    #[arg(long, env = "PORTLOC_CONFIG")]
    config: Option<PathBuf>,
    /// Address to listen on (default 127.0.0.1:8080).
    #[arg(long, env = "PORTLOC_ADDR")]
    addr: Option<String>,
    /// Directory of the embedded SQLite database (default ./data).
    #[arg(long, env = "PORTLOC_DATA_DIR")]
    data_dir: Option<PathBuf>,
    /// PostgreSQL URL, for several replicas sharing captures and jobs (default: none, SQLite in --data-dir).
    #[arg(long, env = "PORTLOC_DATABASE_URL")]
    database_url: Option<String>,
    /// API key file: `SCOPE SHA256HEX NAME` lines (portloc keygen makes them; default: none,
    /// no keys, which only a loopback address or --allow-unauthenticated allows).
    #[arg(long = "api-keys", env = "PORTLOC_API_KEYS_FILE")]
    api_keys: Option<PathBuf>,
    /// Run without keys on a non-loopback address (default false). Anyone on the network can then use the service.
    #[arg(long, env = "PORTLOC_ALLOW_UNAUTHENTICATED")]
    allow_unauthenticated: Option<bool>,
    /// Largest request body in bytes, after gzip decoding (default 16 MiB).
    #[arg(long, env = "PORTLOC_MAX_BODY_BYTES")]
    max_body_bytes: Option<usize>,
    /// Locates running at once; past it, 503 with Retry-After (default 8).
    #[arg(long, env = "PORTLOC_MAX_CONCURRENT_LOCATES")]
    max_concurrent_locates: Option<usize>,
    /// Log as JSON lines (default false: text, coloured only on a terminal).
    #[arg(long, env = "PORTLOC_JSON_LOGS")]
    json_logs: Option<bool>,
    /// Job workers in this process (default 2).
    #[arg(long, env = "PORTLOC_JOB_CONCURRENCY")]
    job_concurrency: Option<usize>,
    /// How long a claimed job is held without a heartbeat, ms (default 30000; heartbeats every third of it).
    #[arg(long, env = "PORTLOC_JOB_LEASE_MS")]
    job_lease_ms: Option<u64>,
    /// Days finished jobs, unreferenced captures and results are kept (default: 30 days for jobs
    /// and captures, 90 for results; when set, all three this long). Idempotency keys: 24 h.
    #[arg(long, env = "PORTLOC_RETENTION_DAYS")]
    retention_days: Option<u64>,
    /// Hosts a job's callback_url may name (comma-separated; default: none, callbacks refused).
    #[arg(long, env = "PORTLOC_CALLBACK_ALLOW_HOSTS", value_delimiter = ',')]
    callback_allow_hosts: Option<Vec<String>>,
    /// Serve the Modbus TCP face for PLCs on host:port, e.g. 127.0.0.1:5020 (default: off).
    #[arg(long, env = "PORTLOC_MODBUS_ADDR")]
    modbus_addr: Option<String>,
    /// Client IPs or CIDRs that may connect to the Modbus face (comma-separated; default: none,
    /// loopback clients only). Required with a non-loopback --modbus-addr: Modbus has no authentication.
    #[arg(long, env = "PORTLOC_MODBUS_ALLOW_HOSTS", value_delimiter = ',')]
    modbus_allow_hosts: Option<Vec<String>>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the HTTP service.
    Serve(ServeArgs),
    /// Locate offline: prints what POST /v1/locate would answer.
    ///
    /// Reads what the service reads: a locate request as JSON or CBOR
    /// (by the extension .cbor, or by its first byte), gzip-compressed or
    /// not (by its magic bytes), at most 16 MiB once decompressed. Prints
    /// the answer (or the problem) as JSON on stdout.
    #[command(after_help = EXIT_CODES)]
    Locate {
        /// A locate request body (JSON or CBOR, gzip or not); "-" reads stdin.
        request: PathBuf,
    },
    /// Write a simulated locate request and its ground truth (the paper's rig).
    ///
    /// Prints one line: what it wrote and the scene's truth.
    Simulate {
        #[command(flatten)]
        scene: portloc::simulate::SceneOptions,
        /// Seed of the simulated range noise: the same seed, the same scan.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Where to write the request ("-": stdout).
        #[arg(long, default_value = "-")]
        out: PathBuf,
        /// Where to write the truth (default: next to --out, .truth.json; none when --out is "-").
        #[arg(long)]
        truth: Option<PathBuf>,
    },
    /// Print the OpenAPI document.
    Openapi,
    /// Make a new API key and the key-file line to add.
    ///
    /// Scopes: `read` may GET and HEAD every route (captures, jobs, results,
    /// plots, info, metrics, docs); `write` may also POST, PUT and DELETE
    /// (locate, store and append captures, submit and cancel jobs, bays and
    /// their calibrations).
    Keygen {
        /// The key's scope: read (GET, HEAD) or write (also POST, PUT, DELETE).
        #[arg(long, default_value = "read", value_parser = ["read", "write"])]
        scope: String,
        /// One word naming the key's holder (e.g. gateway), kept in the key file.
        #[arg(long)]
        name: String,
    },
}

fn init_tracing(json: bool) {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "info,tower_http=info".into());
    // colour only for a person at a terminal: never into a file or a pipe
    let ansi = std::io::stdout().is_terminal() && std::env::var_os("NO_COLOR").is_none();
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi);
    if json {
        b.json().with_current_span(true).init();
    } else {
        b.init();
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
    tracing::info!("shutdown signal received: draining");
}

fn serve(a: ServeArgs) -> ExitCode {
    portloc::malloc::keep_freed_memory();
    let overrides = portloc::config_file::Overrides {
        addr: a.addr,
        data_dir: a.data_dir,
        database_url: a.database_url,
        json_logs: a.json_logs,
        api_keys_file: a.api_keys,
        allow_unauthenticated: a.allow_unauthenticated,
        max_body_bytes: a.max_body_bytes,
        max_concurrent_locates: a.max_concurrent_locates,
        job_concurrency: a.job_concurrency,
        job_lease_ms: a.job_lease_ms,
        callback_allow_hosts: a.callback_allow_hosts,
        retention_days: a.retention_days,
        modbus_addr: a.modbus_addr,
        modbus_allow_hosts: a.modbus_allow_hosts,
    };
    let cfg: Config = match portloc::config_file::load(a.config.as_deref(), &overrides) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("portloc: bad configuration: {e}");
            return ExitCode::from(2);
        }
    };
    init_tracing(cfg.json_logs);
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("portloc: cannot start the runtime: {e}");
            return ExitCode::from(1);
        }
    };
    rt.block_on(async move {
        let app = match Application::build(cfg).await {
            Ok(a) => a,
            Err(e) => {
                eprintln!("portloc: cannot start: {e}");
                return ExitCode::from(1);
            }
        };
        tracing::info!(addr = %app.local_addr(), "portloc listening");
        match app.run_until(shutdown_signal()).await {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("portloc: {e}");
                ExitCode::from(1)
            }
        }
    })
}

/// Writes `text` and a newline to stdout. A reader that went away (EPIPE,
/// e.g. `portloc locate f | head -c 10`) is not a failure: the rest of the
/// output is unwanted, so the command ends quietly with the exit code it
/// would have had. Any other write error is reported, exit 1.
fn print_or(code: ExitCode, text: &str) -> ExitCode {
    let mut out = std::io::stdout().lock();
    let written = out
        .write_all(text.as_bytes())
        .and_then(|_| out.write_all(b"\n"))
        .and_then(|_| out.flush());
    match written {
        Ok(()) => code,
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => code,
        Err(e) => {
            let _ = writeln!(std::io::stderr(), "portloc: cannot write the output: {e}");
            ExitCode::from(1)
        }
    }
}

/// Writes `bytes` to `path` ("-": stdout). `Ok(false)`: stdout's reader
/// went away (EPIPE), which is no failure, but nothing more is to be said.
fn write_out(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<bool> {
    if path.as_os_str() == "-" {
        let mut out = std::io::stdout().lock();
        match out.write_all(bytes).and_then(|_| out.flush()) {
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(false),
            r => r.map(|()| true),
        }
    } else {
        std::fs::write(path, bytes).map(|()| true)
    }
}

/// The largest request `portloc locate` reads, once decompressed: the
/// service's default body limit.
fn max_request_bytes() -> usize {
    Config::default().limits.max_body_bytes
}

/// Reads a request file (or stdin) as the service reads a body: gzip by
/// its magic bytes, then JSON or CBOR (by the extension `.cbor` or by the
/// first byte: a CBOR map, major type 5). `Err` carries the exit code and
/// the message.
fn read_request(
    path: &std::path::Path,
) -> Result<(portloc::api::BodyFormat, Vec<u8>), (u8, String)> {
    use std::io::Read;
    let name = path.display();
    let mut raw = Vec::new();
    let read = if path.as_os_str() == "-" {
        std::io::stdin().read_to_end(&mut raw)
    } else {
        std::fs::File::open(path).and_then(|mut f| f.read_to_end(&mut raw))
    };
    read.map_err(|e| (1, format!("{name}: {e}")))?;
    let limit = max_request_bytes();
    let bytes = if raw.starts_with(&[0x1f, 0x8b]) {
        let mut out = Vec::new();
        flate2::read::MultiGzDecoder::new(&raw[..])
            .take(limit as u64 + 1)
            .read_to_end(&mut out)
            .map_err(|e| (2, format!("{name}: not a valid gzip stream: {e}")))?;
        out
    } else {
        raw
    };
    if bytes.len() > limit {
        return Err((
            2,
            format!("{name}: the request exceeds the limit of {limit} bytes"),
        ));
    }
    let stem = path
        .to_string_lossy()
        .trim_end_matches(".gz")
        .to_ascii_lowercase();
    let cbor = stem.ends_with(".cbor")
        || bytes
            .iter()
            .find(|b| !b.is_ascii_whitespace())
            .is_some_and(|b| b >> 5 == 5);
    let format = if cbor {
        portloc::api::BodyFormat::Cbor
    } else {
        portloc::api::BodyFormat::Json
    };
    Ok((format, bytes))
}

/// `portloc locate`: exit 0 found, 3 no port, 2 invalid, 1 cannot read.
fn locate(request: &std::path::Path) -> ExitCode {
    let (format, bytes) = match read_request(request) {
        Ok(r) => r,
        Err((code, msg)) => {
            eprintln!("portloc: {msg}");
            return ExitCode::from(code);
        }
    };
    let limits = Config::default().limits.scan_limits();
    match portloc::api::locate_inline_as(format, &bytes, limits) {
        Ok((_, Some(r))) => print_or(
            ExitCode::SUCCESS,
            &serde_json::to_string_pretty(&r).unwrap_or_default(),
        ),
        Ok((_, None)) => {
            eprintln!("portloc: a capture_id needs the service; give an inline scan");
            ExitCode::from(2)
        }
        Err(p) => {
            use portloc::problem::Kind;
            let not_found = matches!(p.kind(), Some(Kind::PortNotFound | Kind::ReferenceNotFound));
            print_or(
                ExitCode::from(if not_found { 3 } else { 2 }),
                &serde_json::to_string_pretty(&p).unwrap_or_default(),
            )
        }
    }
}

/// `portloc simulate`: writes the request and its truth, then says in one
/// line what it wrote and what the scene holds (on stderr when the request
/// went to stdout).
fn simulate(
    scene: &portloc::simulate::SceneOptions,
    seed: u64,
    out: &std::path::Path,
    truth: Option<PathBuf>,
) -> ExitCode {
    let (req, t) = match portloc::simulate::request(scene, seed) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("portloc: {e}");
            return ExitCode::from(2);
        }
    };
    let body = serde_json::to_vec(&req).unwrap_or_default();
    let truth_path =
        truth.or_else(|| (out.as_os_str() != "-").then(|| out.with_extension("truth.json")));
    let res = write_out(out, &body).and_then(|whole| match &truth_path {
        Some(p) => {
            std::fs::write(p, serde_json::to_vec_pretty(&t).unwrap_or_default()).map(|()| whole)
        }
        None => Ok(whole),
    });
    match res {
        Err(e) => {
            eprintln!("portloc: {e}");
            return ExitCode::from(1);
        }
        // the reader of stdout went away: end quietly (tests/cli_pipe.rs)
        Ok(false) => return ExitCode::SUCCESS,
        Ok(true) => {}
    }
    let line = simulate_summary(&req, &t, out, truth_path.as_ref(), body.len());
    if out.as_os_str() == "-" {
        eprintln!("{line}");
        ExitCode::SUCCESS
    } else {
        print_or(ExitCode::SUCCESS, &line)
    }
}

/// "wrote /tmp/req.json (29 layers × 5 rotations, 52200 samples, 1.0 MB) and
/// /tmp/req.truth.json: port at (305.0, 0.0, 170.0) mm, radius 20.0 mm, true yaw 92.50°".
fn simulate_summary(
    req: &portloc::api::dto::LocateRequest,
    t: &portloc::simulate::TruthDto,
    out: &std::path::Path,
    truth: Option<&PathBuf>,
    bytes: usize,
) -> String {
    let (heights, rotations, samples) = req.scan.as_ref().map_or((0, 0, 0), |s| {
        let mut z: Vec<f64> = s.layers.iter().map(|l| l.z_mm).collect();
        z.sort_by(f64::total_cmp);
        z.dedup();
        let samples: usize = s.layers.iter().map(|l| l.angle_deg.len()).sum();
        (z.len(), s.layers.len(), samples)
    });
    let per = rotations.checked_div(heights).unwrap_or(0);
    let target = if out.as_os_str() == "-" {
        "stdout".to_string()
    } else {
        out.display().to_string()
    };
    let truth_part = truth.map_or(String::new(), |p| format!(" and {}", p.display()));
    let scene = match (&t.center_mm, t.radius_mm) {
        (Some(c), Some(r)) => format!(
            "port at ({:.1}, {:.1}, {:.1}) mm, radius {r:.1} mm",
            c.x, c.y, c.z
        ),
        _ => "no port (a locate must answer port-not-found)".to_string(),
    };
    format!(
        "wrote {target} ({heights} layers × {per} rotations, {samples} samples, {:.2} MB){truth_part}: {scene}, true yaw {:.2}°, seed {}",
        bytes as f64 / 1e6,
        t.true_yaw_deg,
        t.seed
    )
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Serve(a) => serve(a),
        Cmd::Locate { request } => locate(&request),
        Cmd::Simulate {
            scene,
            seed,
            out,
            truth,
        } => simulate(&scene, seed, &out, truth),
        Cmd::Keygen { scope, name } => {
            let scope: portloc::auth::Scope = match scope.parse() {
                Ok(s) => s,
                Err(e) => {
                    eprintln!("portloc: {e}");
                    return ExitCode::from(2);
                }
            };
            if name.split_whitespace().count() != 1 {
                eprintln!("portloc: --name must be one word");
                return ExitCode::from(2);
            }
            let (token, line) = portloc::auth::keygen(scope, &name);
            let code = print_or(ExitCode::SUCCESS, &format!("key:  {token}\nline: {line}"));
            eprintln!("Give the key to the client (Authorization: Bearer <key>); add the line to the key file. The key is not stored anywhere.");
            code
        }
        Cmd::Openapi => {
            use utoipa::OpenApi;
            print_or(
                ExitCode::SUCCESS,
                &portloc::http::openapi::ApiDoc::openapi()
                    .to_pretty_json()
                    .unwrap_or_default(),
            )
        }
    }
}
