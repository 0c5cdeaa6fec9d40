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
    /// Address to listen on.
    #[arg(long, env = "PORTLOC_ADDR", default_value = "127.0.0.1:8080")]
    addr: std::net::SocketAddr,
    /// Directory of the embedded SQLite database.
    #[arg(long, env = "PORTLOC_DATA_DIR", default_value = "./data")]
    data_dir: PathBuf,
    /// PostgreSQL URL, for several replicas sharing captures and jobs.
    #[arg(long, env = "PORTLOC_DATABASE_URL")]
    database_url: Option<String>,
    /// Largest request body in bytes (after gzip decoding).
    #[arg(long, env = "PORTLOC_MAX_BODY_BYTES", default_value_t = 16 * 1024 * 1024)]
    max_body_bytes: usize,
    /// Locates running at once; past it, 503 with Retry-After.
    #[arg(long, env = "PORTLOC_MAX_CONCURRENT_LOCATES", default_value_t = 8)]
    max_concurrent_locates: usize,
    /// Log as JSON lines.
    #[arg(long, env = "PORTLOC_JSON_LOGS")]
    json_logs: bool,
    /// Job workers in this process.
    #[arg(long, env = "PORTLOC_JOB_CONCURRENCY", default_value_t = 2)]
    job_concurrency: usize,
    /// How long a claimed job is held without a heartbeat (heartbeats every third of it).
    #[arg(long, env = "PORTLOC_JOB_LEASE_MS", default_value_t = 30_000)]
    job_lease_ms: u64,
    /// Days finished jobs and unreferenced captures are kept.
    #[arg(long, env = "PORTLOC_RETENTION_DAYS", default_value_t = 30)]
    retention_days: u64,
    /// Hosts a job's callback_url may name (comma-separated).
    #[arg(long, env = "PORTLOC_CALLBACK_ALLOW_HOSTS", value_delimiter = ',')]
    callback_allow_hosts: Vec<String>,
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
    init_tracing(a.json_logs);
    let mut cfg = Config {
        addr: a.addr,
        data_dir: a.data_dir,
        database_url: a.database_url,
        json_logs: a.json_logs,
        ..Config::default()
    };
    cfg.limits.max_body_bytes = a.max_body_bytes;
    cfg.limits.max_concurrent_locates = a.max_concurrent_locates;
    cfg.jobs.concurrency = a.job_concurrency.max(1);
    cfg.jobs.lease = std::time::Duration::from_millis(a.job_lease_ms.max(300));
    cfg.jobs.heartbeat = cfg.jobs.lease / 3;
    cfg.jobs.poll = cfg.jobs.poll.min(cfg.jobs.lease / 3);
    cfg.callback_allow_hosts = a.callback_allow_hosts;
    let keep = std::time::Duration::from_secs(24 * 3600 * a.retention_days.max(1));
    cfg.retention.finished_jobs = keep;
    cfg.retention.captures = keep;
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
                eprintln!("portloc: cannot listen: {e}");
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

fn write_out(path: &PathBuf, bytes: &[u8]) -> std::io::Result<()> {
    if path.as_os_str() == "-" {
        std::io::stdout().write_all(bytes)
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
                Ok((_, Some(r))) => {
                    println!("{}", serde_json::to_string_pretty(&r).unwrap_or_default());
                    ExitCode::SUCCESS
                }
                Ok((_, None)) => {
                    eprintln!("portloc: a capture_id needs the service; give an inline scan");
                    ExitCode::from(2)
                }
                Err(p) => {
                    println!("{}", serde_json::to_string_pretty(&p).unwrap_or_default());
                    ExitCode::from(if p.kind() == Some(portloc::problem::Kind::PortNotFound) {
                        3
                    } else {
                        2
                    })
                }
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
        Cmd::Openapi => {
            use utoipa::OpenApi;
            println!(
                "{}",
                portloc::http::openapi::ApiDoc::openapi()
                    .to_pretty_json()
                    .unwrap_or_default()
            );
            ExitCode::SUCCESS
        }
    }
}
