//! The HTTP adapter (axum): routing, body limits, problem responses,
//! request ids, compression, timeouts. Thin: the work is in `api` and `engine`.

mod bays;
mod extract;
mod locate;
pub mod openapi;
mod problem_response;
mod results;
mod store;

use crate::config::Config;
use crate::jobs::{JobRunner, JobRunnerConfig, JobStats, JobWaker};
use crate::problem::{Kind, Problem};
use crate::storage::Storage;
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use std::future::Future;
use std::sync::Arc;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tokio_util::sync::CancellationToken;
use tower_http::compression::CompressionLayer;
use tower_http::decompression::RequestDecompressionLayer;
use tower_http::request_id::{
    MakeRequestId, PropagateRequestIdLayer, RequestId, SetRequestIdLayer,
};
use tower_http::trace::TraceLayer;
use utoipa::OpenApi;

pub use problem_response::ProblemResponse;

/// What every handler can reach.
#[derive(Clone)]
pub struct AppState {
    pub config: Arc<Config>,
    pub locate_permits: Arc<Semaphore>,
    /// The inline locates that may decode and locate at once: one per core.
    /// A locate past them waits in its slot (it is not shed): more
    /// CPU-bound threads than cores only slow each other, and the database
    /// writer's thread with them, which every locate's record waits for.
    pub cpu_permits: Arc<Semaphore>,
    pub storage: Arc<dyn Storage>,
    pub job_waker: JobWaker,
    pub job_stats: Arc<JobStats>,
    /// API keys; `None` means auth is off (loopback, or explicitly allowed).
    pub keys: Option<Arc<crate::auth::KeyStore>>,
}

#[derive(Clone, Default)]
struct MakeId;

impl MakeRequestId for MakeId {
    fn make_request_id<B>(&mut self, _req: &axum::http::Request<B>) -> Option<RequestId> {
        let id: u128 = rand::random();
        HeaderValue::from_str(&format!("{id:032x}"))
            .ok()
            .map(RequestId::new)
    }
}

/// The service, bound and ready to run (zero-to-production's `Application`).
pub struct Application {
    listener: TcpListener,
    router: Router,
    runner: JobRunner,
    stop_jobs: CancellationToken,
    storage: Arc<dyn Storage>,
    /// The Modbus face, when configured: its listener and what it serves.
    modbus: Option<(
        TcpListener,
        crate::modbus::PlcFace,
        crate::modbus::ModbusConfig,
    )>,
}

/// Why the service could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error("cannot listen: {0}")]
    Listen(#[from] std::io::Error),
    #[error("storage: {0}")]
    Storage(#[from] crate::storage::StorageError),
    #[error("jobs: {0}")]
    Jobs(#[from] crate::jobs::RunnerError),
    #[error("api keys: {0}")]
    Auth(String),
}

/// How long a PostgreSQL call waits for a connection before it fails.
pub const PG_ACQUIRE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(3);

/// Opens the configured storage: PostgreSQL when a URL is given, else SQLite in the data dir.
pub async fn open_storage(
    config: &Config,
) -> Result<Arc<dyn Storage>, crate::storage::StorageError> {
    let options = crate::storage::StorageOptions {
        results_fsync: config.results_fsync,
        ..Default::default()
    };
    Ok(match &config.database_url {
        // Fail fast when the database is unreachable (sqlx retries a refused
        // connection until the acquire timeout): a 503 in seconds, not a hang.
        Some(url) => Arc::new(
            crate::storage::PgStorage::connect_with(
                url.parse()
                    .map_err(crate::storage::StorageError::Database)?,
                crate::storage::StorageOptions {
                    acquire_timeout: PG_ACQUIRE_TIMEOUT,
                    ..options
                },
            )
            .await?,
        ),
        None => {
            Arc::new(crate::storage::SqliteStorage::open_with(&config.data_dir, options).await?)
        }
    })
}

impl Application {
    /// Binds `config.addr` (port 0 picks a free port), opens storage and starts the workers.
    pub async fn build(config: Config) -> Result<Application, StartError> {
        let storage = open_storage(&config).await?;
        let listener = TcpListener::bind(config.addr).await?;
        Application::with_parts(config, listener, storage)
    }

    /// Builds around a listener and storage the caller made (tests).
    pub fn with_parts(
        config: Config,
        listener: TcpListener,
        storage: Arc<dyn Storage>,
    ) -> Result<Application, StartError> {
        prometheus(); // install the recorder before the first request
        let keys = match &config.auth.api_keys_file {
            Some(p) => Some(Arc::new(
                crate::auth::KeyStore::load(p).map_err(StartError::Auth)?,
            )),
            None => None,
        };
        let stop_jobs = CancellationToken::new();
        let j = &config.jobs;
        let runner_cfg = JobRunnerConfig {
            concurrency: j.concurrency.max(1),
            lease: j.lease,
            heartbeat_interval: j.heartbeat,
            poll_interval: j.poll,
            max_attempts: j.max_attempts,
            grace_period: j.grace_period,
            callback: crate::jobs::CallbackConfig {
                timeout: config.callback_timeout,
                ..Default::default()
            },
            ..Default::default()
        };
        let locator = Arc::new(crate::api::jobs::ApiLocator {
            storage: storage.clone(),
            limits: config.limits.scan_limits(),
            store_inline_scans: config.results_store_inline_scans,
        });
        let runner = JobRunner::spawn(storage.clone(), locator, runner_cfg, stop_jobs.clone())?;
        let modbus = match config.modbus.addr {
            None => None,
            Some(addr) => {
                let std_listener = std::net::TcpListener::bind(addr)?;
                std_listener.set_nonblocking(true)?;
                let listener = TcpListener::from_std(std_listener)?;
                let m = &config.modbus;
                let backend = Arc::new(crate::api::plc::BayPlc {
                    storage: storage.clone(),
                    limits: config.limits.scan_limits(),
                });
                let face = crate::modbus::PlcFace::new(
                    backend,
                    crate::modbus::FaceConfig {
                        locate_timeout: m.locate_timeout,
                        ..Default::default()
                    },
                );
                let cfg = crate::modbus::ModbusConfig {
                    allow_hosts: m.allow_hosts.clone(),
                    max_connections: m.max_connections,
                    idle_timeout: m.idle_timeout,
                    ..Default::default()
                };
                Some((listener, face, cfg))
            }
        };
        spawn_pruner(storage.clone(), config.retention.clone(), stop_jobs.clone());
        let state = AppState {
            locate_permits: Arc::new(Semaphore::new(config.limits.max_concurrent_locates.max(1))),
            cpu_permits: Arc::new(Semaphore::new(
                std::thread::available_parallelism().map_or(1, |n| n.get()),
            )),
            config: Arc::new(config),
            storage: storage.clone(),
            job_waker: runner.waker(),
            job_stats: runner.stats(),
            keys,
        };
        Ok(Application {
            listener,
            router: router(state),
            runner,
            stop_jobs,
            storage,
            modbus,
        })
    }

    /// Where the Modbus face listens, when it is on.
    pub fn modbus_addr(&self) -> Option<std::net::SocketAddr> {
        self.modbus
            .as_ref()
            .and_then(|(l, _, _)| l.local_addr().ok())
    }

    pub fn local_addr(&self) -> std::net::SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound listener has an address")
    }

    /// Serves until `shutdown` resolves: stops taking requests, drains those
    /// in flight, stops claiming jobs, lets running positions finish within
    /// the grace period and hands the rest back to the queue.
    pub async fn run_until(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        let stop = self.stop_jobs.clone();
        let modbus = self.modbus.map(|(listener, face, cfg)| {
            let stop = self.stop_jobs.clone();
            tracing::info!(addr = ?listener.local_addr().ok(), "modbus face listening");
            tokio::spawn(crate::modbus::serve(listener, face, cfg, async move {
                stop.cancelled().await
            }))
        });
        let served = axum::serve(self.listener, self.router)
            .with_graceful_shutdown(async move {
                shutdown.await;
                stop.cancel();
            })
            .await;
        self.stop_jobs.cancel();
        if let Some(m) = modbus {
            let _ = m.await;
        }
        self.runner.join().await;
        self.storage.close().await;
        served
    }
}

/// Prunes finished jobs, unreferenced captures and old idempotency keys on
/// a tokio interval (testable under paused time), until shutdown.
fn spawn_pruner(storage: Arc<dyn Storage>, r: crate::config::Retention, stop: CancellationToken) {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(r.every.max(std::time::Duration::from_secs(1)));
        loop {
            tokio::select! {
                _ = stop.cancelled() => return,
                _ = tick.tick() => {}
            }
            let policy = crate::storage::RetentionPolicy {
                finished_jobs: r.finished_jobs,
                captures: r.captures,
                idempotency_keys: r.idempotency_keys,
                results: r.results,
            };
            match storage.prune(policy).await {
                Ok(stats) => tracing::info!(?stats, "pruned"),
                Err(e) => tracing::warn!(error = %e, "prune failed"),
            }
        }
    });
}

/// Routes that answer without a key.
fn is_open(path: &str, http: &crate::config::Http) -> bool {
    path == "/healthz"
        || path == "/readyz"
        || path == "/"
        || path.starts_with("/console/")
        || path.starts_with("/problems/")
        || (http.open_docs
            && (path == "/openapi.json" || path == "/docs" || path.starts_with("/docs/")))
        || (http.open_metrics && path == "/metrics")
}

/// Bearer API keys: `read` for GET and HEAD, `write` for the rest.
async fn auth_mw(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let Some(keys) = &state.keys else {
        return next.run(req).await;
    };
    if is_open(req.uri().path(), &state.config.http) || req.method() == axum::http::Method::OPTIONS
    {
        return next.run(req).await;
    }
    let token = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| {
            v.strip_prefix("Bearer ")
                .or_else(|| v.strip_prefix("bearer "))
        })
        .map(str::trim);
    let Some((scope, _name)) = token.and_then(|t| keys.check(t)) else {
        let mut r = ProblemResponse(Problem::new(
            Kind::Unauthorized,
            "send Authorization: Bearer <key>",
        ))
        .into_response();
        r.headers_mut()
            .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        return r;
    };
    let needs = if matches!(
        *req.method(),
        axum::http::Method::GET | axum::http::Method::HEAD
    ) {
        crate::auth::Scope::Read
    } else {
        crate::auth::Scope::Write
    };
    if scope < needs {
        return ProblemResponse(Problem::new(
            Kind::Forbidden,
            "this key has the read scope; this request needs write",
        ))
        .into_response();
    }
    next.run(req).await
}

/// The process-wide Prometheus recorder.
pub fn prometheus() -> &'static metrics_exporter_prometheus::PrometheusHandle {
    static H: std::sync::OnceLock<metrics_exporter_prometheus::PrometheusHandle> =
        std::sync::OnceLock::new();
    H.get_or_init(|| {
        let b = metrics_exporter_prometheus::PrometheusBuilder::new()
            .set_buckets_for_metric(
                metrics_exporter_prometheus::Matcher::Suffix("_seconds".into()),
                &[
                    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0,
                ],
            )
            .and_then(|b| {
                b.set_buckets_for_metric(
                    metrics_exporter_prometheus::Matcher::Full("portloc_locate_confidence".into()),
                    &[0.1, 0.5, 0.8, 0.9, 0.95, 0.99, 0.999, 1.0],
                )
            })
            .expect("static buckets");
        let recorder = b.build_recorder();
        let handle = recorder.handle();
        // a second install in one process (tests) keeps the first recorder
        let _ = metrics::set_global_recorder(recorder);
        handle
    })
}

/// Request count and latency per route and status.
async fn metrics_mw(req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map(|m| m.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let method = req.method().to_string();
    let t = std::time::Instant::now();
    let resp = next.run(req).await;
    let status = resp.status().as_u16().to_string();
    metrics::counter!("portloc_http_requests_total", "route" => route.clone(), "method" => method.clone(), "status" => status.clone()).increment(1);
    metrics::histogram!("portloc_http_request_duration_seconds", "route" => route, "method" => method, "status" => status)
        .record(t.elapsed().as_secs_f64());
    resp
}

/// Prometheus metrics.
///
/// The text exposition of every counter and histogram: requests and latency
/// per route, method and status, locate outcomes and confidence, the job
/// queue and workers. Off (404) when `[http] metrics = false`.
#[utoipa::path(get, path = "/metrics", tag = "ops", responses((status = 200, description = "Prometheus text exposition", body = String, content_type = "text/plain")))]
async fn metrics_handler(State(state): State<AppState>) -> Response {
    if !state.config.http.metrics {
        return ProblemResponse(Problem::new(
            Kind::NotFound,
            "metrics are off in this configuration",
        ))
        .into_response();
    }
    let s = state.job_stats.snapshot();
    metrics::gauge!("portloc_jobs_running").set(s.running as f64);
    metrics::counter!("portloc_jobs_retries_total").absolute(s.retries);
    metrics::counter!("portloc_jobs_rescues_total").absolute(s.rescues);
    metrics::counter!("portloc_jobs_callback_failures_total").absolute(s.callback_failures);
    metrics::counter!("portloc_jobs_succeeded_total").absolute(s.succeeded);
    metrics::counter!("portloc_jobs_failed_total").absolute(s.failed);
    if let Ok(Ok(d)) = tokio::time::timeout(
        std::time::Duration::from_secs(2),
        state.storage.queue_depth(),
    )
    .await
    {
        metrics::gauge!("portloc_jobs_queued").set(d.queued as f64);
    }
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        prometheus().render(),
    )
        .into_response()
}

async fn timeout_mw(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let limit = state.config.limits.request_timeout;
    match tokio::time::timeout(limit, next.run(req)).await {
        Ok(r) => r,
        Err(_) => ProblemResponse(Problem::new(
            Kind::Timeout,
            format!("no answer within {} ms", limit.as_millis()),
        ))
        .into_response(),
    }
}

/// Stamps the request id into problem bodies as `instance`.
async fn problem_instance_mw(req: Request, next: Next) -> Response {
    let id = req
        .headers()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    let resp = next.run(req).await;
    let is_problem = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/problem+json"));
    match (id, is_problem) {
        (Some(id), true) => {
            let (mut parts, body) = resp.into_parts();
            let Ok(bytes) = axum::body::to_bytes(body, 1 << 20).await else {
                return StatusCode::INTERNAL_SERVER_ERROR.into_response();
            };
            // a JSON object, so that extension members survive
            let Ok(serde_json::Value::Object(mut p)) = serde_json::from_slice(&bytes) else {
                return Response::from_parts(parts, axum::body::Body::from(bytes));
            };
            p.entry("instance").or_insert(id.into());
            let out = serde_json::to_vec(&p).unwrap_or_default();
            parts.headers.remove(header::CONTENT_LENGTH);
            Response::from_parts(parts, axum::body::Body::from(out))
        }
        _ => resp,
    }
}

/// Gives a redirect a body that names where it leads: `curl /docs` (the
/// Swagger UI's 303 to `/docs/`) then prints the new location instead of
/// nothing.
async fn redirect_body_mw(req: Request, next: Next) -> Response {
    let resp = next.run(req).await;
    let location = resp
        .headers()
        .get(header::LOCATION)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    match location {
        Some(loc) if resp.status().is_redirection() => {
            let (mut parts, _) = resp.into_parts();
            parts.headers.insert(
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/plain; charset=utf-8"),
            );
            parts.headers.remove(header::CONTENT_LENGTH);
            let body = format!(
                "Swagger UI is at {loc} (this address redirects there; curl -L follows).\n"
            );
            Response::from_parts(parts, axum::body::Body::from(body))
        }
        _ => resp,
    }
}

pub fn router(state: AppState) -> Router {
    let api = Router::new()
        .route("/v1/locate", post(locate::locate))
        .route(
            "/v1/captures",
            post(store::create_capture).get(store::list_captures),
        )
        .route(
            "/v1/captures/{id}",
            get(store::get_capture).delete(store::delete_capture),
        )
        .route("/v1/captures/{id}/layers", post(store::append_layers))
        .route("/v1/jobs", post(store::create_job).get(store::list_jobs))
        .route("/v1/jobs/{id}", get(store::get_job))
        .route("/v1/jobs/{id}/cancel", post(store::cancel_job))
        .route("/v1/jobs/{id}/plot.svg", get(results::job_plot))
        .route("/v1/bays", get(bays::list_bays))
        .route(
            "/v1/bays/{bay_id}",
            get(bays::get_bay)
                .put(bays::put_bay)
                .delete(bays::delete_bay),
        )
        .route(
            "/v1/bays/{bay_id}/calibrations",
            post(bays::create_calibration).get(bays::list_calibrations),
        )
        .route(
            "/v1/bays/{bay_id}/calibrations/{calibration_id}",
            get(bays::get_calibration),
        )
        .route(
            "/v1/bays/{bay_id}/calibrations/{calibration_id}/apply",
            post(bays::apply_calibration),
        )
        .route(
            "/v1/bays/{bay_id}/calibrations/{calibration_id}/plot.svg",
            get(bays::calibration_plot),
        )
        .route("/v1/results", get(results::list_results))
        .route("/v1/results/{id}", get(results::get_result))
        .route("/v1/results/{id}/plot.svg", get(results::result_plot))
        .route("/", get(results::console_index))
        .route("/console/app.js", get(results::console_js))
        .route("/console/style.css", get(results::console_css))
        .route("/v1/info", get(info))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/problems/{slug}", get(problem_doc))
        .route("/openapi.json", get(openapi_json))
        .route("/metrics", get(metrics_handler))
        .method_not_allowed_fallback(|| async {
            ProblemResponse(Problem::new(
                Kind::MethodNotAllowed,
                "this route does not take that method",
            ))
        })
        .fallback(|| async { ProblemResponse(Problem::new(Kind::NotFound, "no such route")) })
        .layer(middleware::from_fn_with_state(state.clone(), timeout_mw))
        .route_layer(middleware::from_fn(metrics_mw))
        .with_state(state.clone());
    let mut app = api;
    if state.config.http.docs {
        let docs: Router = utoipa_swagger_ui::SwaggerUi::new("/docs")
            .url("/docs/openapi.json", openapi::ApiDoc::openapi())
            .into();
        app = app.merge(docs.layer(middleware::from_fn(redirect_body_mw)));
    }
    app = app.layer(middleware::from_fn_with_state(state.clone(), auth_mw));
    if !state.config.cors_origins.is_empty() {
        let origins: Vec<HeaderValue> = state
            .config
            .cors_origins
            .iter()
            .filter_map(|o| o.parse().ok())
            .collect();
        app = app.layer(
            tower_http::cors::CorsLayer::new()
                .allow_origin(origins)
                .allow_methods([
                    axum::http::Method::GET,
                    axum::http::Method::POST,
                    axum::http::Method::DELETE,
                ])
                .allow_headers([
                    header::AUTHORIZATION,
                    header::CONTENT_TYPE,
                    header::HeaderName::from_static("idempotency-key"),
                ]),
        );
    }
    app.layer(middleware::from_fn(problem_instance_mw))
        .layer(CompressionLayer::new().gzip(true))
        .layer(
            RequestDecompressionLayer::new()
                .gzip(true)
                .pass_through_unaccepted(true), // read_body answers the 415 problem
        )
        .layer(
            // One span per request, around every line logged while handling
            // it: method, path (never the query or the body), the request id
            // and, once a job is made, its id. One access line at the end.
            TraceLayer::new_for_http()
                .make_span_with(|req: &axum::http::Request<axum::body::Body>| {
                    let id = req.headers().get("x-request-id").and_then(|v| v.to_str().ok()).unwrap_or("-");
                    tracing::info_span!("request", method = %req.method(), path = %req.uri().path(), request_id = %id, job_id = tracing::field::Empty)
                })
                .on_request(())
                .on_response(
                    tower_http::trace::DefaultOnResponse::new()
                        .level(tracing::Level::INFO)
                        .latency_unit(tower_http::LatencyUnit::Micros),
                )
                .on_failure(
                    tower_http::trace::DefaultOnFailure::new()
                        .level(tracing::Level::WARN)
                        .latency_unit(tower_http::LatencyUnit::Micros),
                ),
        )
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(SetRequestIdLayer::x_request_id(MakeId))
}

/// Liveness.
///
/// `ok` while the process serves requests, whatever the storage.
#[utoipa::path(get, path = "/healthz", tag = "ops", security(()), responses((status = 200, description = "The process is alive", body = String)))]
async fn healthz() -> &'static str {
    "ok"
}

/// Readiness.
///
/// 200 when the storage answers and the workers run; 503 (a
/// storage-unavailable problem with the same members) when it does not.
/// Inline locates work either way.
#[utoipa::path(get, path = "/readyz", tag = "ops", security(()), responses(
    (status = 200, description = "Ready: storage and workers up", body = crate::api::dto::Readiness),
    (status = 503, description = "Not ready: a storage-unavailable problem with `Retry-After`; its extra members `state` (`degraded`), `storage`, `workers` and `locate` are those of the ready answer. Locate with an inline scan still works", body = crate::problem::Problem, content_type = "application/problem+json",
        headers(("Retry-After" = u32, description = "Seconds to wait before asking again")))))]
async fn readyz(State(state): State<AppState>) -> Response {
    let db = tokio::time::timeout(std::time::Duration::from_secs(2), state.storage.ping()).await;
    let db_ok = matches!(db, Ok(Ok(())));
    use crate::api::dto::{
        Readiness, ReadinessStatusDto, ReadinessStorageDto, ReadinessWorkersDto,
    };
    let storage = ReadinessStorageDto {
        backend: state.storage.backend().to_string(),
        ok: db_ok,
    };
    let workers = ReadinessWorkersDto {
        running: state.job_stats.snapshot().running,
    };
    if db_ok {
        let body = Readiness {
            status: ReadinessStatusDto::Ready,
            storage,
            workers,
            locate: "ok".into(),
        };
        return (StatusCode::OK, Json(body)).into_response();
    }
    // Not ready: a storage-unavailable problem, with the same members as extensions.
    let detail = match db {
        Ok(Err(e)) => format!("the storage check failed: {e}"),
        _ => "the storage did not answer within 2 s".to_string(),
    };
    tracing::warn!(%detail, "not ready");
    let p = Problem::new(Kind::StorageUnavailable, detail).retry_after(5);
    let mut body = serde_json::to_value(&p).unwrap_or_default();
    if let Some(o) = body.as_object_mut() {
        o.insert("state".into(), "degraded".into());
        o.insert(
            "storage".into(),
            serde_json::to_value(&storage).unwrap_or_default(),
        );
        o.insert(
            "workers".into(),
            serde_json::to_value(&workers).unwrap_or_default(),
        );
        o.insert("locate".into(), "ok".into());
    }
    (
        StatusCode::SERVICE_UNAVAILABLE,
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/problem+json"),
            ),
            (header::RETRY_AFTER, HeaderValue::from(5u32)),
        ],
        serde_json::to_vec(&body).unwrap_or_default(),
    )
        .into_response()
}

#[derive(serde::Serialize, utoipa::ToSchema)]
pub struct InfoLimits {
    pub max_body_bytes: usize,
    pub max_layers: usize,
    pub max_samples_per_rotation: usize,
    pub max_concurrent_locates: usize,
    pub request_timeout_ms: u64,
}

#[derive(serde::Serialize, utoipa::ToSchema)]
pub struct InfoConsole {
    /// The console's banner shows below this confidence.
    pub low_confidence: f64,
    /// Whether API calls need a key.
    pub auth: bool,
}

#[derive(serde::Serialize, utoipa::ToSchema)]
pub struct Info {
    pub console: InfoConsole,
    pub name: &'static str,
    pub version: &'static str,
    pub build: &'static str,
    pub storage: String,
    pub limits: InfoLimits,
}

/// Version, build, storage and limits.
///
/// The service's name, version and build (debug or release), the storage
/// backend, the configured limits and what the console needs to know.
#[utoipa::path(get, path = "/v1/info", tag = "ops", responses((status = 200, description = "Version, build, storage and limits", body = Info)))]
async fn info(State(state): State<AppState>) -> Json<Info> {
    let l = &state.config.limits;
    Json(Info {
        console: InfoConsole {
            low_confidence: state.config.low_confidence,
            auth: state.keys.is_some(),
        },
        name: "portloc",
        version: env!("CARGO_PKG_VERSION"),
        build: if cfg!(debug_assertions) {
            "debug"
        } else {
            "release"
        },
        storage: if state.config.database_url.is_some() {
            "postgres".into()
        } else {
            "sqlite".into()
        },
        limits: InfoLimits {
            max_body_bytes: l.max_body_bytes,
            max_layers: l.max_layers,
            max_samples_per_rotation: l.max_samples_per_rotation,
            max_concurrent_locates: l.max_concurrent_locates,
            request_timeout_ms: l.request_timeout.as_millis() as u64,
        },
    })
}

/// What a problem type means.
///
/// Every problem's `type` is `/problems/<slug>`; this describes it: title,
/// HTTP status and when it happens.
#[utoipa::path(get, path = "/problems/{slug}", tag = "ops", security(()), params(("slug" = String, Path, description = "A problem type's slug")),
    responses((status = 200, description = "What a problem type means", body = crate::api::dto::ProblemTypeDoc),
              (status = 404, description = "No such problem type", body = Problem, content_type = "application/problem+json")))]
async fn problem_doc(extract::ProblemPath(slug): extract::ProblemPath<String>) -> Response {
    match Kind::from_slug(&slug) {
        Some(k) => Json(crate::api::dto::ProblemTypeDoc {
            type_: format!("/problems/{}", k.slug()),
            title: k.title().into(),
            status: k.status(),
            description: k.describe().into(),
        })
        .into_response(),
        None => ProblemResponse(Problem::new(
            Kind::NotFound,
            format!("no problem type {slug:?}"),
        ))
        .into_response(),
    }
}

/// This OpenAPI document.
///
/// The OpenAPI 3.1 document the clients are generated from (committed as
/// `openapi/openapi.json`).
#[utoipa::path(get, path = "/openapi.json", tag = "ops", responses((status = 200, description = "This OpenAPI document", body = Object)))]
async fn openapi_json() -> Json<utoipa::openapi::OpenApi> {
    Json(openapi::ApiDoc::openapi())
}
