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
    about = "Locates a tanker's filling port from layered RPLIDAR scans"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args, Debug)]
struct ServeArgs {
    /// A TOML config file (see docker/portloc.toml); env and flags override it.
    #[arg(long, env = "PORTLOC_CONFIG")]
    config: Option<PathBuf>,
    /// Address to listen on (default 127.0.0.1:8080).
    #[arg(long, env = "PORTLOC_ADDR")]
    addr: Option<String>,
    /// Directory of the embedded SQLite database (default ./data).
    #[arg(long, env = "PORTLOC_DATA_DIR")]
    data_dir: Option<PathBuf>,
    /// PostgreSQL URL, for several replicas sharing captures and jobs.
    #[arg(long, env = "PORTLOC_DATABASE_URL")]
    database_url: Option<String>,
    /// API key file: `SCOPE SHA256HEX NAME` lines (portloc keygen makes them).
    #[arg(long = "api-keys", env = "PORTLOC_API_KEYS_FILE")]
    api_keys: Option<PathBuf>,
    /// Run without keys on a non-loopback address. Anyone on the network can then use the service.
    #[arg(long, env = "PORTLOC_ALLOW_UNAUTHENTICATED")]
    allow_unauthenticated: Option<bool>,
    /// Largest request body in bytes, after gzip decoding (default 16 MiB).
    #[arg(long, env = "PORTLOC_MAX_BODY_BYTES")]
    max_body_bytes: Option<usize>,
    /// Locates running at once; past it, 503 with Retry-After (default 8).
    #[arg(long, env = "PORTLOC_MAX_CONCURRENT_LOCATES")]
    max_concurrent_locates: Option<usize>,
    /// Log as JSON lines.
    #[arg(long, env = "PORTLOC_JSON_LOGS")]
    json_logs: Option<bool>,
    /// Job workers in this process (default 2).
    #[arg(long, env = "PORTLOC_JOB_CONCURRENCY")]
    job_concurrency: Option<usize>,
    /// How long a claimed job is held without a heartbeat, ms (heartbeats every third of it).
    #[arg(long, env = "PORTLOC_JOB_LEASE_MS")]
    job_lease_ms: Option<u64>,
    /// Days finished jobs, unreferenced captures and results are kept.
    #[arg(long, env = "PORTLOC_RETENTION_DAYS")]
    retention_days: Option<u64>,
    /// Hosts a job's callback_url may name (comma-separated).
    #[arg(long, env = "PORTLOC_CALLBACK_ALLOW_HOSTS", value_delimiter = ',')]
    callback_allow_hosts: Option<Vec<String>>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the HTTP service.
    Serve(ServeArgs),
    /// Locate offline: prints what POST /v1/locate would answer.
    Locate {
        /// A locate request body (JSON); "-" reads stdin.
        request: PathBuf,
    },
    /// Write a simulated locate request and its ground truth.
    Simulate {
        #[command(flatten)]
        scene: portloc::simulate::SceneOptions,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Where to write the request ("-": stdout).
        #[arg(long, default_value = "-")]
        out: PathBuf,
        /// Where to write the truth (default: next to --out, .truth.json).
        #[arg(long)]
        truth: Option<PathBuf>,
    },
    /// Print the OpenAPI document.
    Openapi,
    /// Make a new API key and the key-file line to add.
    Keygen {
        #[arg(long, default_value = "read")]
        scope: String,
        #[arg(long)]
        name: String,
    },
}

fn init_tracing(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "info,tower_http=info".into());
    let b = tracing_subscriber::fmt().with_env_filter(filter);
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

fn write_out(path: &PathBuf, bytes: &[u8]) -> std::io::Result<()> {
    if path.as_os_str() == "-" {
        let mut out = std::io::stdout().lock();
        match out.write_all(bytes).and_then(|_| out.flush()) {
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
            r => r,
        }
    } else {
        std::fs::write(path, bytes)
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Serve(a) => serve(a),
        Cmd::Locate { request } => {
            let bytes = if request.as_os_str() == "-" {
                let mut v = Vec::new();
                if let Err(e) = std::io::Read::read_to_end(&mut std::io::stdin(), &mut v) {
                    eprintln!("portloc: {e}");
                    return ExitCode::from(1);
                }
                v
            } else {
                match std::fs::read(&request) {
                    Ok(b) => b,
                    Err(e) => {
                        eprintln!("portloc: {}: {e}", request.display());
                        return ExitCode::from(1);
                    }
                }
            };
            match portloc::api::locate_inline(&bytes, Config::default().limits.scan_limits()) {
                Ok((_, Some(r))) => print_or(
                    ExitCode::SUCCESS,
                    &serde_json::to_string_pretty(&r).unwrap_or_default(),
                ),
                Ok((_, None)) => {
                    eprintln!("portloc: a capture_id needs the service; give an inline scan");
                    ExitCode::from(2)
                }
                Err(p) => print_or(
                    ExitCode::from(if p.kind() == Some(portloc::problem::Kind::PortNotFound) {
                        3
                    } else {
                        2
                    }),
                    &serde_json::to_string_pretty(&p).unwrap_or_default(),
                ),
            }
        }
        Cmd::Simulate {
            scene,
            seed,
            out,
            truth,
        } => match portloc::simulate::request(&scene, seed) {
            Ok((req, t)) => {
                let body = serde_json::to_vec(&req).unwrap_or_default();
                let truth_path = truth
                    .or_else(|| (out.as_os_str() != "-").then(|| out.with_extension("truth.json")));
                let res = write_out(&out, &body).and_then(|_| match &truth_path {
                    Some(p) => std::fs::write(p, serde_json::to_vec_pretty(&t).unwrap_or_default()),
                    None => Ok(()),
                });
                match res {
                    Ok(()) => ExitCode::SUCCESS,
                    Err(e) => {
                        eprintln!("portloc: {e}");
                        ExitCode::from(1)
                    }
                }
            }
            Err(e) => {
                eprintln!("portloc: {e}");
                ExitCode::from(2)
            }
        },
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
