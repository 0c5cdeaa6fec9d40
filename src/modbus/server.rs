//! Modbus TCP serving (tokio-modbus) with the robustness the crate leaves to
//! its users: a host allow-list, a connection limit, an idle timeout, TCP
//! keepalive, and a server that outlives any client.

use super::face::{PlcFace, Refusal};
use ipnet::IpNet;
use std::future::{self, Future};
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep};
use tokio_modbus::server::tcp::Server;
use tokio_modbus::{ExceptionCode, Request, Response};

#[derive(Debug, Clone, PartialEq)]
pub struct ModbusConfig {
    /// Client addresses allowed to connect; empty: loopback clients only.
    pub allow_hosts: Vec<IpNet>,
    pub max_connections: usize,
    /// A connection with no complete request answered for this long is closed.
    pub idle_timeout: Duration,
    /// TCP keepalive probes after this much silence.
    pub keepalive: Duration,
}

impl Default for ModbusConfig {
    fn default() -> Self {
        ModbusConfig {
            allow_hosts: Vec::new(),
            max_connections: 8,
            idle_timeout: Duration::from_secs(60),
            keepalive: Duration::from_secs(30),
        }
    }
}

/// A client's address in its plain form (an IPv4-mapped IPv6 address as IPv4).
fn canonical(ip: IpAddr) -> IpAddr {
    match ip {
        IpAddr::V6(v6) => v6.to_ipv4_mapped().map_or(ip, IpAddr::V4),
        v4 => v4,
    }
}

/// Whether a client may connect.
pub fn allowed(cfg: &ModbusConfig, peer: IpAddr) -> bool {
    let peer = canonical(peer);
    if cfg.allow_hosts.is_empty() {
        return peer.is_loopback();
    }
    cfg.allow_hosts.iter().any(|n| n.contains(&peer))
}

/// The service a connection gets: the face's registers.
struct Registers(PlcFace);

fn exception(r: Refusal) -> ExceptionCode {
    match r {
        Refusal::IllegalAddress => ExceptionCode::IllegalDataAddress,
        Refusal::IllegalValue => ExceptionCode::IllegalDataValue,
    }
}

impl tokio_modbus::server::Service for Registers {
    type Request = Request<'static>;
    type Response = Response;
    type Exception = ExceptionCode;
    type Future = future::Ready<Result<Response, ExceptionCode>>;

    fn call(&self, req: Request<'static>) -> Self::Future {
        let (fc, res) = match req {
            Request::ReadHoldingRegisters(a, n) => (
                "03",
                self.0
                    .read_holding(a, n)
                    .map(Response::ReadHoldingRegisters),
            ),
            Request::ReadInputRegisters(a, n) => (
                "04",
                self.0.read_input(a, n).map(Response::ReadInputRegisters),
            ),
            Request::WriteSingleRegister(a, v) => (
                "06",
                self.0
                    .write(a, &[v])
                    .map(|()| Response::WriteSingleRegister(a, v)),
            ),
            Request::WriteMultipleRegisters(a, vs) => {
                let n = vs.len() as u16;
                (
                    "16",
                    self.0
                        .write(a, &vs)
                        .map(|()| Response::WriteMultipleRegisters(a, n)),
                )
            }
            _ => {
                metrics::counter!("portloc_modbus_requests_total", "function" => "other", "outcome" => "exception_01").increment(1);
                return future::ready(Err(ExceptionCode::IllegalFunction));
            }
        };
        let res = res.map_err(exception);
        let outcome = match &res {
            Ok(_) => "ok",
            Err(ExceptionCode::IllegalDataAddress) => "exception_02",
            Err(_) => "exception_03",
        };
        metrics::counter!("portloc_modbus_requests_total", "function" => fc, "outcome" => outcome)
            .increment(1);
        future::ready(res)
    }
}

/// A connection's stream: holds its slot, and fails its reads once no
/// response has been written for the idle timeout (so a half-sent frame, or
/// a client that vanished without a FIN, frees its slot).
struct Guarded {
    stream: TcpStream,
    idle: Duration,
    deadline: Pin<Box<Sleep>>,
    _slot: OwnedSemaphorePermit,
    _open: OpenGauge,
}

struct OpenGauge;

impl OpenGauge {
    fn new() -> OpenGauge {
        metrics::gauge!("portloc_modbus_connections_open").increment(1.0);
        OpenGauge
    }
}

impl Drop for OpenGauge {
    fn drop(&mut self) {
        metrics::gauge!("portloc_modbus_connections_open").decrement(1.0);
    }
}

impl AsyncRead for Guarded {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        if self.deadline.as_mut().poll(cx).is_ready() {
            metrics::counter!("portloc_modbus_connections_closed_total", "reason" => "idle")
                .increment(1);
            return Poll::Ready(Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "no complete request within the idle timeout",
            )));
        }
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for Guarded {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let r = Pin::new(&mut self.stream).poll_write(cx, buf);
        if matches!(r, Poll::Ready(Ok(n)) if n > 0) {
            let at = Instant::now() + self.idle;
            self.deadline.as_mut().reset(at);
        }
        r
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }
}

fn refuse(reason: &'static str, peer: SocketAddr) {
    metrics::counter!("portloc_modbus_connections_refused_total", "reason" => reason).increment(1);
    tracing::warn!(%peer, reason, "modbus connection refused");
}

fn keepalive(stream: &TcpStream, after: Duration) -> io::Result<()> {
    let ka = socket2::TcpKeepalive::new()
        .with_time(after)
        .with_interval(Duration::from_secs(10));
    socket2::SockRef::from(stream).set_tcp_keepalive(&ka)
}

/// Serves the face on `listener` until `shutdown` resolves. A failing
/// accept (the process out of descriptors, say) is retried; no client can
/// end it.
pub async fn serve(
    listener: TcpListener,
    face: PlcFace,
    cfg: ModbusConfig,
    shutdown: impl Future<Output = ()> + Send,
) {
    let slots = Arc::new(Semaphore::new(cfg.max_connections));
    let cfg = Arc::new(cfg);
    let on_connected = {
        let (slots, cfg, face) = (slots.clone(), cfg.clone(), face.clone());
        move |stream: TcpStream, peer: SocketAddr| {
            let (slots, cfg, face) = (slots.clone(), cfg.clone(), face.clone());
            async move {
                if !allowed(&cfg, peer.ip()) {
                    refuse("host", peer);
                    return Ok(None); // dropped: closed at once
                }
                let Ok(slot) = slots.try_acquire_owned() else {
                    refuse("limit", peer);
                    return Ok(None);
                };
                if let Err(e) = keepalive(&stream, cfg.keepalive) {
                    tracing::debug!(%peer, error = %e, "keepalive not set");
                }
                let _ = stream.set_nodelay(true);
                metrics::counter!("portloc_modbus_connections_total").increment(1);
                let guarded = Guarded {
                    stream,
                    idle: cfg.idle_timeout,
                    deadline: Box::pin(tokio::time::sleep(cfg.idle_timeout)),
                    _slot: slot,
                    _open: OpenGauge::new(),
                };
                Ok(Some((Arc::new(Registers(face)), guarded)))
            }
        }
    };
    let server = Server::new(listener);
    let on_error = |e: io::Error| tracing::debug!(error = %e, "modbus connection ended");
    let run = async {
        loop {
            if let Err(e) = server.serve(&on_connected, on_error).await {
                tracing::warn!(error = %e, "modbus accept failed; retrying");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    };
    tokio::select! {
        _ = run => {}
        _ = face.run_heartbeat(future::pending()) => {}
        _ = shutdown => {}
    }
}
