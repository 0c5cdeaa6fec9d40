//! Layered configuration: built-in defaults, then a TOML file, then the
//! environment and command-line flags. Validated before the service starts;
//! a bad configuration is a clear message and exit code 2.

use crate::config::Config;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    pub addr: Option<String>,
    pub data_dir: Option<PathBuf>,
    pub database_url: Option<String>,
    pub json_logs: Option<bool>,
    #[serde(default)]
    pub limits: FileLimits,
    #[serde(default)]
    pub jobs: FileJobs,
    #[serde(default)]
    pub callbacks: FileCallbacks,
    #[serde(default)]
    pub auth: FileAuth,
    #[serde(default)]
    pub http: FileHttp,
    #[serde(default)]
    pub results: FileResults,
    #[serde(default)]
    pub console: FileConsole,
    #[serde(default)]
    pub modbus: FileModbus,
}

/// `[modbus]`: the Modbus TCP face for PLCs.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileModbus {
    pub addr: Option<String>,
    pub allow_hosts: Option<Vec<String>>,
    pub max_connections: Option<usize>,
    pub idle_timeout_ms: Option<u64>,
    pub locate_timeout_ms: Option<u64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileLimits {
    pub max_body_bytes: Option<usize>,
    pub max_layers: Option<usize>,
    pub max_samples_per_rotation: Option<usize>,
    pub max_concurrent_locates: Option<usize>,
    pub request_timeout_ms: Option<u64>,
    pub max_queue: Option<u64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileJobs {
    pub concurrency: Option<usize>,
    pub lease_ms: Option<u64>,
    pub heartbeat_ms: Option<u64>,
    pub max_attempts: Option<u32>,
    pub grace_period_ms: Option<u64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileCallbacks {
    pub allow_hosts: Option<Vec<String>>,
    pub timeout_ms: Option<u64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileAuth {
    pub api_keys_file: Option<PathBuf>,
    pub allow_unauthenticated: Option<bool>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileHttp {
    pub cors_origins: Option<Vec<String>>,
    pub metrics: Option<bool>,
    pub docs: Option<bool>,
    /// Serve /metrics and /docs without a key even when auth is on.
    pub open_metrics: Option<bool>,
    pub open_docs: Option<bool>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileResults {
    pub retention_days: Option<u64>,
    pub store_inline_scans: Option<bool>,
    pub fsync: Option<bool>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConsole {
    pub low_confidence: Option<f64>,
}

/// What was wrong with the configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read the config file {0}: {1}")]
    Read(PathBuf, std::io::Error),
    #[error("config file {0}: {1}")]
    Parse(PathBuf, String),
    #[error("{0}")]
    Invalid(String),
}

/// Overrides from the environment and the command line (flags win over env
/// through clap; both win over the file).
#[derive(Debug, Default, Clone)]
pub struct Overrides {
    pub addr: Option<String>,
    pub data_dir: Option<PathBuf>,
    pub database_url: Option<String>,
    pub json_logs: Option<bool>,
    pub api_keys_file: Option<PathBuf>,
    pub allow_unauthenticated: Option<bool>,
    pub max_body_bytes: Option<usize>,
    pub max_concurrent_locates: Option<usize>,
    pub job_concurrency: Option<usize>,
    pub job_lease_ms: Option<u64>,
    pub callback_allow_hosts: Option<Vec<String>>,
    pub retention_days: Option<u64>,
    pub modbus_addr: Option<String>,
    pub modbus_allow_hosts: Option<Vec<String>>,
}

fn ms(v: u64) -> Duration {
    Duration::from_millis(v)
}

/// Builds the configuration: defaults < file < overrides, then validates it.
pub fn load(file: Option<&Path>, o: &Overrides) -> Result<Config, ConfigError> {
    let f: FileConfig = match file {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).map_err(|e| ConfigError::Read(p.to_path_buf(), e))?;
            toml::from_str(&text).map_err(|e| ConfigError::Parse(p.to_path_buf(), e.to_string()))?
        }
        None => FileConfig::default(),
    };
    let mut c = Config::default();
    if let Some(a) = o.addr.clone().or(f.addr) {
        c.addr = a
            .parse()
            .map_err(|_| ConfigError::Invalid(format!("addr: {a:?} is not host:port")))?;
    }
    if let Some(d) = o.data_dir.clone().or(f.data_dir) {
        c.data_dir = d;
    }
    c.database_url = o.database_url.clone().or(f.database_url);
    c.json_logs = o.json_logs.or(f.json_logs).unwrap_or(false);
    let l = &mut c.limits;
    l.max_body_bytes = o
        .max_body_bytes
        .or(f.limits.max_body_bytes)
        .unwrap_or(l.max_body_bytes);
    l.max_layers = f.limits.max_layers.unwrap_or(l.max_layers);
    l.max_samples_per_rotation = f
        .limits
        .max_samples_per_rotation
        .unwrap_or(l.max_samples_per_rotation);
    l.max_concurrent_locates = o
        .max_concurrent_locates
        .or(f.limits.max_concurrent_locates)
        .unwrap_or(l.max_concurrent_locates);
    if let Some(t) = f.limits.request_timeout_ms {
        l.request_timeout = ms(t);
    }
    let j = &mut c.jobs;
    j.max_queue = f.limits.max_queue.unwrap_or(j.max_queue);
    j.concurrency = o
        .job_concurrency
        .or(f.jobs.concurrency)
        .unwrap_or(j.concurrency);
    if let Some(v) = o.job_lease_ms.or(f.jobs.lease_ms) {
        j.lease = ms(v);
        j.heartbeat = j.lease / 3;
        j.poll = j.poll.min(j.lease / 3);
    }
    if let Some(v) = f.jobs.heartbeat_ms {
        j.heartbeat = ms(v);
    }
    j.max_attempts = f.jobs.max_attempts.unwrap_or(j.max_attempts);
    if let Some(v) = f.jobs.grace_period_ms {
        j.grace_period = ms(v);
    }
    c.callback_allow_hosts = o
        .callback_allow_hosts
        .clone()
        .or(f.callbacks.allow_hosts)
        .unwrap_or_default();
    if let Some(v) = f.callbacks.timeout_ms {
        c.callback_timeout = ms(v);
    }
    c.auth.api_keys_file = o.api_keys_file.clone().or(f.auth.api_keys_file);
    c.auth.allow_unauthenticated = o
        .allow_unauthenticated
        .or(f.auth.allow_unauthenticated)
        .unwrap_or(false);
    c.cors_origins = f.http.cors_origins.unwrap_or_default();
    c.http.metrics = f.http.metrics.unwrap_or(true);
    c.http.docs = f.http.docs.unwrap_or(true);
    c.http.open_metrics = f.http.open_metrics.unwrap_or(false);
    c.http.open_docs = f.http.open_docs.unwrap_or(false);
    if let Some(d) = o.retention_days.or(f.results.retention_days) {
        let keep = Duration::from_secs(24 * 3600 * d);
        c.retention.finished_jobs = keep;
        c.retention.captures = keep;
        c.retention.results = keep;
    }
    c.results_store_inline_scans = f.results.store_inline_scans.unwrap_or(true);
    c.results_fsync = f.results.fsync.unwrap_or(false);
    if let Some(v) = f.console.low_confidence {
        c.low_confidence = v;
    }
    if let Some(a) = o.modbus_addr.clone().or(f.modbus.addr) {
        c.modbus.addr =
            Some(a.parse().map_err(|_| {
                ConfigError::Invalid(format!("modbus addr: {a:?} is not host:port"))
            })?);
    }
    if let Some(hosts) = o.modbus_allow_hosts.clone().or(f.modbus.allow_hosts) {
        c.modbus.allow_hosts = hosts
            .iter()
            .map(|h| {
                let h = h.trim();
                h.parse::<ipnet::IpNet>()
                    .or_else(|_| h.parse::<std::net::IpAddr>().map(ipnet::IpNet::from))
                    .map_err(|_| {
                        ConfigError::Invalid(format!(
                            "modbus allow_hosts: {h:?} is neither an IP address nor a CIDR"
                        ))
                    })
            })
            .collect::<Result<_, _>>()?;
    }
    if let Some(n) = f.modbus.max_connections {
        c.modbus.max_connections = n;
    }
    if let Some(v) = f.modbus.idle_timeout_ms {
        c.modbus.idle_timeout = ms(v);
    }
    if let Some(v) = f.modbus.locate_timeout_ms {
        c.modbus.locate_timeout = ms(v);
    }
    validate(&c)?;
    Ok(c)
}

pub fn validate(c: &Config) -> Result<(), ConfigError> {
    let bad = |m: String| Err(ConfigError::Invalid(m));
    let l = &c.limits;
    if l.max_body_bytes < 1024 {
        return bad("limits.max_body_bytes must be at least 1024".into());
    }
    if l.max_layers == 0 || l.max_samples_per_rotation == 0 || l.max_concurrent_locates == 0 {
        return bad("limits: max_layers, max_samples_per_rotation and max_concurrent_locates must be positive".into());
    }
    if l.request_timeout < Duration::from_millis(100) {
        return bad("limits.request_timeout_ms must be at least 100".into());
    }
    let j = &c.jobs;
    if j.concurrency == 0 || j.max_attempts == 0 || j.max_queue == 0 {
        return bad("jobs: concurrency, max_attempts and limits.max_queue must be positive".into());
    }
    if j.heartbeat >= j.lease {
        return bad("jobs.heartbeat_ms must be below jobs.lease_ms".into());
    }
    if let Some(a) = c.modbus.addr {
        if !a.ip().is_loopback() && c.modbus.allow_hosts.is_empty() {
            return bad(format!(
                "modbus addr {a} is not loopback: Modbus has no authentication, so give --modbus-allow-hosts (client IPs or CIDRs)"
            ));
        }
        if c.modbus.max_connections == 0 {
            return bad("modbus.max_connections must be positive".into());
        }
        if c.modbus.idle_timeout < Duration::from_secs(1) {
            return bad("modbus.idle_timeout_ms must be at least 1000".into());
        }
    }
    if !(0.0..=1.0).contains(&c.low_confidence) {
        return bad("console.low_confidence must be in [0, 1]".into());
    }
    if c.retention.finished_jobs < Duration::from_secs(3600) {
        return bad("results.retention_days must be at least 1".into());
    }
    if !c.addr.ip().is_loopback() && c.auth.api_keys_file.is_none() && !c.auth.allow_unauthenticated
    {
        return bad(format!(
            "addr {} is not loopback: give api keys (--api-keys FILE, PORTLOC_API_KEYS_FILE) or, knowingly, --allow-unauthenticated",
            c.addr
        ));
    }
    if let Some(p) = &c.auth.api_keys_file {
        crate::auth::KeyStore::load(p)
            .map_err(|e| ConfigError::Invalid(format!("api keys {}: {e}", p.display())))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(text: &str) -> tempfile::NamedTempFile {
        let mut f = tempfile::NamedTempFile::new().unwrap();
        std::io::Write::write_all(&mut f, text.as_bytes()).unwrap();
        f
    }

    #[test]
    fn layers_defaults_file_and_overrides() {
        let f = write(
            "addr = \"127.0.0.1:9000\"\n[limits]\nmax_body_bytes = 2048\n[jobs]\nconcurrency = 3\n",
        );
        let c = load(Some(f.path()), &Overrides::default()).unwrap();
        assert_eq!(c.addr.port(), 9000);
        assert_eq!(c.limits.max_body_bytes, 2048);
        assert_eq!(c.jobs.concurrency, 3);
        let o = Overrides {
            addr: Some("127.0.0.1:9001".into()),
            max_body_bytes: Some(4096),
            ..Default::default()
        };
        let c = load(Some(f.path()), &o).unwrap();
        assert_eq!(c.addr.port(), 9001);
        assert_eq!(c.limits.max_body_bytes, 4096);
    }

    #[test]
    fn the_modbus_face_needs_an_allow_list_off_loopback() {
        let o = |addr: &str, hosts: Option<Vec<&str>>| Overrides {
            modbus_addr: Some(addr.into()),
            modbus_allow_hosts: hosts.map(|h| h.into_iter().map(String::from).collect()),
            ..Default::default()
        };
        let c = load(None, &o("127.0.0.1:5020", None)).unwrap();
        assert_eq!(c.modbus.addr.unwrap().port(), 5020);
        assert!(c.modbus.allow_hosts.is_empty());
        let e = load(None, &o("0.0.0.0:5020", None))
            .unwrap_err()
            .to_string();
        assert!(e.contains("--modbus-allow-hosts"), "{e}");
        let c = load(
            None,
            &o("0.0.0.0:5020", Some(vec!["10.1.2.0/24", " 192.168.0.7"])),
        )
        .unwrap();
        assert_eq!(c.modbus.allow_hosts.len(), 2);
        assert!(
            c.modbus.allow_hosts[1].contains(&"192.168.0.7".parse::<std::net::IpAddr>().unwrap())
        );
        let e = load(None, &o("0.0.0.0:5020", Some(vec!["plc.local"])))
            .unwrap_err()
            .to_string();
        assert!(e.contains("plc.local"), "{e}");
        assert!(load(None, &o("nowhere", None)).is_err());
        assert!(load(None, &Overrides::default())
            .unwrap()
            .modbus
            .addr
            .is_none());
    }

    #[test]
    fn the_example_config_parses() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("docker/portloc.toml");
        let text = std::fs::read_to_string(p).unwrap();
        let _: FileConfig = toml::from_str(&text).unwrap();
    }

    #[test]
    fn bad_configs_are_refused_with_a_reason() {
        let cases = [
            ("[limits]\nmax_body_bytes = 10\n", "max_body_bytes"),
            ("tolerance = 3\n", "unknown field"),
            (
                "[jobs]\nlease_ms = 1000\nheartbeat_ms = 2000\n",
                "heartbeat",
            ),
            ("addr = \"0.0.0.0:8080\"\n", "not loopback"),
            ("addr = \"nonsense\"\n", "host:port"),
        ];
        for (text, want) in cases {
            let f = write(text);
            let e = load(Some(f.path()), &Overrides::default())
                .unwrap_err()
                .to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
        let f = write("addr = \"0.0.0.0:8080\"\n[auth]\nallow_unauthenticated = true\n");
        assert!(load(Some(f.path()), &Overrides::default()).is_ok());
    }
}
