//! Service configuration: one struct, filled from flags, env and (later) a
//! config file, validated before the service starts.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, Clone)]
pub struct Config {
    pub addr: SocketAddr,
    /// Where the embedded SQLite database lives.
    pub data_dir: PathBuf,
    /// PostgreSQL instead of the embedded SQLite, for several replicas.
    pub database_url: Option<String>,
    pub limits: Limits,
    /// CORS: allowed origins; empty means CORS is off.
    pub cors_origins: Vec<String>,
    pub json_logs: bool,
    pub jobs: Jobs,
    /// Hosts (or host:port) a job's callback_url may name. Empty: none.
    pub callback_allow_hosts: Vec<String>,
    pub callback_timeout: Duration,
    pub retention: Retention,
    pub auth: Auth,
    pub http: Http,
    /// Keep a copy of an inline scan with each stored result.
    pub results_store_inline_scans: bool,
    /// Wait for each recorded result's commit to reach the disk (see
    /// `storage::StorageOptions::results_fsync`). Off by default.
    pub results_fsync: bool,
    /// The console's banner shows below this confidence.
    pub low_confidence: f64,
    /// The Modbus TCP face for PLCs; off unless `modbus.addr` is set.
    pub modbus: Modbus,
}

/// The Modbus TCP face (src/modbus/).
#[derive(Debug, Clone, PartialEq)]
pub struct Modbus {
    /// Where it listens; `None`: off.
    pub addr: Option<SocketAddr>,
    /// Client IPs or CIDRs that may connect; empty: loopback clients only.
    /// A non-loopback `addr` needs it.
    pub allow_hosts: Vec<ipnet::IpNet>,
    pub max_connections: usize,
    pub idle_timeout: Duration,
    /// A PLC locate that takes longer answers status −5.
    pub locate_timeout: Duration,
}

impl Default for Modbus {
    fn default() -> Self {
        Modbus {
            addr: None,
            allow_hosts: Vec::new(),
            max_connections: 8,
            idle_timeout: Duration::from_secs(60),
            locate_timeout: Duration::from_secs(30),
        }
    }
}

#[derive(Debug, Clone, Default)]
pub struct Auth {
    /// `SCOPE SHA256HEX NAME` lines; with it, every route but the open ones needs a key.
    pub api_keys_file: Option<PathBuf>,
    /// Needed to run without keys on a non-loopback address.
    pub allow_unauthenticated: bool,
}

#[derive(Debug, Clone)]
pub struct Http {
    /// Serve /metrics.
    pub metrics: bool,
    /// Serve /docs (Swagger UI).
    pub docs: bool,
    /// Serve them without a key even when auth is on.
    pub open_metrics: bool,
    pub open_docs: bool,
}

impl Default for Http {
    fn default() -> Self {
        Http {
            metrics: true,
            docs: true,
            open_metrics: false,
            open_docs: false,
        }
    }
}

/// How long finished jobs, unreferenced captures and idempotency keys are
/// kept, and how often the service prunes.
#[derive(Debug, Clone)]
pub struct Retention {
    pub finished_jobs: Duration,
    pub captures: Duration,
    /// Never less than 24 h, whatever is set.
    pub idempotency_keys: Duration,
    pub results: Duration,
    pub every: Duration,
}

impl Default for Retention {
    fn default() -> Self {
        let day = Duration::from_secs(24 * 3600);
        Retention {
            finished_jobs: day * 30,
            captures: day * 30,
            idempotency_keys: day,
            results: day * 90,
            every: Duration::from_secs(3600),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Jobs {
    pub concurrency: usize,
    pub lease: Duration,
    pub heartbeat: Duration,
    pub poll: Duration,
    pub max_attempts: u32,
    pub grace_period: Duration,
    /// Queued plus running jobs; past it, 429.
    pub max_queue: u64,
}

impl Default for Jobs {
    fn default() -> Self {
        Jobs {
            concurrency: 2,
            lease: Duration::from_secs(30),
            heartbeat: Duration::from_secs(10),
            poll: Duration::from_millis(500),
            max_attempts: 3,
            grace_period: Duration::from_secs(20),
            max_queue: 1000,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Limits {
    pub max_body_bytes: usize,
    pub max_layers: usize,
    pub max_samples_per_rotation: usize,
    /// Locates running at once; past it, 503 with Retry-After.
    pub max_concurrent_locates: usize,
    pub request_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_body_bytes: 16 * 1024 * 1024,
            max_layers: 4096,
            max_samples_per_rotation: 16384,
            max_concurrent_locates: 8,
            request_timeout: Duration::from_secs(30),
        }
    }
}

impl Limits {
    pub fn scan_limits(&self) -> crate::engine::ScanLimits {
        crate::engine::ScanLimits {
            max_layers: self.max_layers,
            max_samples_per_rotation: self.max_samples_per_rotation,
            ..Default::default()
        }
    }
}

impl Default for Config {
    fn default() -> Self {
        Config {
            addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            data_dir: PathBuf::from("./data"),
            database_url: None,
            limits: Limits::default(),
            cors_origins: Vec::new(),
            json_logs: false,
            jobs: Jobs::default(),
            callback_allow_hosts: Vec::new(),
            callback_timeout: Duration::from_secs(5),
            retention: Retention::default(),
            auth: Auth::default(),
            http: Http::default(),
            results_store_inline_scans: true,
            results_fsync: false,
            low_confidence: 0.9,
            modbus: Modbus::default(),
        }
    }
}
