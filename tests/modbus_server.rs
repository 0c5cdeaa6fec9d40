//! The Modbus TCP server over real sockets, driven by tokio-modbus's own
//! client: function codes, exceptions, the connection limit, the host
//! allow-list, half-sent frames and vanishing clients. The backend is a
//! scripted one: the face's locate through a bay is tested with the bays.

use async_trait::async_trait;
use portloc::modbus::registers::{ir, words_i32};
use portloc::modbus::{
    serve, FaceConfig, ModbusConfig, PlcAnswer, PlcBackend, PlcFace, PlcRequest, Status,
};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::oneshot;
use tokio::time::Instant;
use tokio_modbus::client::{Reader, Writer};
use tokio_modbus::prelude::*;

/// Answers every locate at once with a port whose x is 1000 × the bay.
struct Instant305 {
    calls: AtomicUsize,
}

#[async_trait]
impl PlcBackend for Instant305 {
    async fn locate(&self, r: PlcRequest) -> PlcAnswer {
        self.calls.fetch_add(1, Ordering::SeqCst);
        PlcAnswer {
            status: if r.bay == 9 {
                Status::PortNotFound
            } else {
                Status::Found
            },
            centre_mm: [305.0 + f64::from(r.bay), 0.0, 170.0],
            radius_mm: 20.0,
            confidence: 0.99,
            uncertainty_mm: 0.1,
            capture_age_s: 1.0,
        }
    }
}

struct Server {
    addr: SocketAddr,
    backend: Arc<Instant305>,
    _stop: oneshot::Sender<()>,
}

async fn start(cfg: ModbusConfig) -> Server {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let backend = Arc::new(Instant305 {
        calls: AtomicUsize::new(0),
    });
    let face = PlcFace::new(backend.clone(), FaceConfig::default());
    let (tx, rx) = oneshot::channel::<()>();
    tokio::spawn(serve(listener, face, cfg, async {
        let _ = rx.await;
    }));
    Server {
        addr,
        backend,
        _stop: tx,
    }
}

async fn block(ctx: &mut client::Context) -> Vec<u16> {
    ctx.read_input_registers(100, 24).await.unwrap().unwrap()
}

async fn until_done(ctx: &mut client::Context, id: u16) -> Vec<u16> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let b = block(ctx).await;
        if b[ir::RESPONSE_ID] == id && b[ir::STATE] == 2 {
            return b;
        }
        assert!(Instant::now() < deadline, "no answer to {id}: {b:?}");
        tokio::task::yield_now().await;
    }
}

/// Reads until the server closes the connection; fails past the deadline.
async fn closed_by_server(s: &mut TcpStream, within: Duration) {
    let mut buf = [0u8; 64];
    let r = tokio::time::timeout(within, async {
        loop {
            match s.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(_) => continue,
            }
        }
    })
    .await;
    assert!(r.is_ok(), "the server kept the connection open");
}

#[tokio::test]
async fn the_handshake_over_tcp_with_every_supported_function() {
    let srv = start(ModbusConfig::default()).await;
    // any unit id is accepted
    let mut ctx = tcp::connect_slave(srv.addr, Slave(17)).await.unwrap();
    // FC 16: the command block with the request id in the same write
    ctx.write_multiple_registers(0, &[1, 7, 0, 0, 0, 0, 0, 0, 0, 1])
        .await
        .unwrap()
        .unwrap();
    let b = until_done(&mut ctx, 1).await;
    assert_eq!(b[ir::STATUS], 0);
    assert_eq!(words_i32([b[6], b[7]]), 312_000);
    // FC 03: the mirror and the command block
    let hr = ctx.read_holding_registers(100, 24).await.unwrap().unwrap();
    assert_eq!(hr[..3], b[..3]);
    assert_eq!(
        ctx.read_holding_registers(0, 10).await.unwrap().unwrap(),
        vec![1, 7, 0, 0, 0, 0, 0, 0, 0, 1]
    );
    // FC 06: a new bay, then the request id last
    ctx.write_single_register(1, 9).await.unwrap().unwrap();
    ctx.write_single_register(9, 2).await.unwrap().unwrap();
    let b = until_done(&mut ctx, 2).await;
    assert_eq!(b[ir::STATUS], 1, "port not found");
    // the probes
    let p = ctx.read_input_registers(120, 4).await.unwrap().unwrap();
    assert_eq!(p, vec![0x0102, 0x0304, 0x3F80, 0x0000]);
    assert_eq!(srv.backend.calls.load(Ordering::SeqCst), 2);
}

#[tokio::test]
async fn exceptions_01_02_03() {
    let srv = start(ModbusConfig::default()).await;
    let mut ctx = tcp::connect(srv.addr).await.unwrap();
    assert_eq!(
        ctx.read_coils(0, 1).await.unwrap(),
        Err(ExceptionCode::IllegalFunction)
    );
    assert_eq!(
        ctx.read_discrete_inputs(0, 1).await.unwrap(),
        Err(ExceptionCode::IllegalFunction)
    );
    assert_eq!(
        ctx.read_input_registers(0, 1).await.unwrap(),
        Err(ExceptionCode::IllegalDataAddress)
    );
    assert_eq!(
        ctx.read_holding_registers(10, 1).await.unwrap(),
        Err(ExceptionCode::IllegalDataAddress)
    );
    assert_eq!(
        ctx.write_single_register(100, 1).await.unwrap(),
        Err(ExceptionCode::IllegalDataAddress),
        "the result block is read only"
    );
    assert_eq!(
        ctx.write_multiple_registers(105, &[1, 2]).await.unwrap(),
        Err(ExceptionCode::IllegalDataAddress)
    );
    // the connection still serves after exceptions
    assert_eq!(block(&mut ctx).await.len(), 24);
}

#[tokio::test]
async fn a_half_frame_and_a_vanished_client_never_stop_the_server() {
    let srv = start(ModbusConfig {
        idle_timeout: Duration::from_millis(300),
        ..Default::default()
    })
    .await;
    // half an MBAP header, then gone
    let mut s = TcpStream::connect(srv.addr).await.unwrap();
    s.write_all(&[0x00, 0x01, 0x00]).await.unwrap();
    drop(s);
    // a header announcing 11 bytes, 2 of them sent, and the client stays:
    // its slot is freed by the idle timeout, not held forever
    let mut stuck = TcpStream::connect(srv.addr).await.unwrap();
    stuck
        .write_all(&[0x00, 0x02, 0x00, 0x00, 0x00, 0x0B, 0x01, 0x10])
        .await
        .unwrap();
    // meanwhile another client is served
    let mut ctx = tcp::connect(srv.addr).await.unwrap();
    ctx.write_multiple_registers(0, &[1, 3, 0, 0, 0, 0, 0, 0, 0, 5])
        .await
        .unwrap()
        .unwrap();
    assert_eq!(until_done(&mut ctx, 5).await[ir::STATUS], 0);
    closed_by_server(&mut stuck, Duration::from_secs(10)).await;
    // garbage (a wrong protocol id) closes only that connection
    let mut junk = TcpStream::connect(srv.addr).await.unwrap();
    junk.write_all(&[0, 1, 0x12, 0x34, 0, 6, 1, 4, 0, 100, 0, 24])
        .await
        .unwrap();
    closed_by_server(&mut junk, Duration::from_secs(10)).await;
    // the first client went idle past the timeout meanwhile: a new
    // connection finds the server and its result as they were
    drop(ctx);
    let mut again = tcp::connect(srv.addr).await.unwrap();
    assert_eq!(block(&mut again).await[ir::RESPONSE_ID], 5);
}

#[tokio::test]
async fn the_connection_limit() {
    let srv = start(ModbusConfig {
        max_connections: 2,
        ..Default::default()
    })
    .await;
    let mut a = tcp::connect(srv.addr).await.unwrap();
    let mut b = tcp::connect(srv.addr).await.unwrap();
    assert_eq!(block(&mut a).await.len(), 24);
    assert_eq!(block(&mut b).await.len(), 24);
    let mut third = TcpStream::connect(srv.addr).await.unwrap();
    closed_by_server(&mut third, Duration::from_secs(10)).await;
    // a slot freed is a slot again
    drop(a);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let mut c = tcp::connect(srv.addr).await.unwrap();
        if let Ok(Ok(Ok(regs))) =
            tokio::time::timeout(Duration::from_millis(500), c.read_input_registers(100, 24)).await
        {
            assert_eq!(regs.len(), 24);
            break;
        }
        assert!(Instant::now() < deadline, "the freed slot never came back");
    }
    assert_eq!(block(&mut b).await.len(), 24);
}

#[tokio::test]
async fn hosts_outside_the_allow_list_are_closed_at_once() {
    let srv = start(ModbusConfig {
        allow_hosts: vec!["10.9.8.0/24".parse().unwrap()],
        ..Default::default()
    })
    .await;
    let mut s = TcpStream::connect(srv.addr).await.unwrap();
    closed_by_server(&mut s, Duration::from_secs(10)).await;
    let srv = start(ModbusConfig {
        allow_hosts: vec!["127.0.0.1/32".parse().unwrap()],
        ..Default::default()
    })
    .await;
    let mut ctx = tcp::connect(srv.addr).await.unwrap();
    assert_eq!(block(&mut ctx).await.len(), 24);
}
