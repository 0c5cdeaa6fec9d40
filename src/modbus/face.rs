//! The register block's behaviour: the handshake, busy/done, the heartbeat.
//!
//! The PLC writes the command block (HR 0–9) and, last or in the same FC16
//! write, a new non-zero `request_id` (HR 9). That starts one locate through
//! the `PlcBackend`. The result block (IR 100–123, mirrored at HR 100–123)
//! is replaced whole under one lock, so a single read never mixes two
//! results. Nothing runs without a new request_id: the face never acts on
//! its own.

use super::registers::{
    self as reg, Command, ResultBlock, State, Status, COMMAND_BASE, COMMAND_LEN, RESULT_BASE,
    RESULT_LEN,
};
use async_trait::async_trait;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::time::Instant;

/// What the PLC asked for, decoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlcRequest {
    pub request_id: u16,
    /// The bay's `plc_number`.
    pub bay: u16,
    /// The newest capture must be at most this old; `None`: any age.
    pub max_age: Option<Duration>,
    /// `None`: the bay's own tolerance.
    pub tolerance_mm: Option<f64>,
}

/// What a locate answered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlcAnswer {
    pub status: Status,
    pub centre_mm: [f64; 3],
    pub radius_mm: f64,
    pub confidence: f64,
    pub uncertainty_mm: f64,
    pub capture_age_s: f64,
}

impl PlcAnswer {
    /// An answer without figures.
    pub fn status(status: Status) -> PlcAnswer {
        PlcAnswer {
            status,
            centre_mm: [0.0; 3],
            radius_mm: 0.0,
            confidence: 0.0,
            uncertainty_mm: 0.0,
            capture_age_s: 0.0,
        }
    }
}

/// Runs a PLC's locate: the bay's newest capture, stored as a result.
#[async_trait]
pub trait PlcBackend: Send + Sync + 'static {
    async fn locate(&self, request: PlcRequest) -> PlcAnswer;
}

/// Why a register access is refused: the Modbus exception it answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// Exception 02: outside the map, or a write to the result block.
    IllegalAddress,
    /// Exception 03: a quantity outside 1–125 (reads) or 1–123 (writes).
    IllegalValue,
}

#[derive(Debug, Clone)]
pub struct FaceConfig {
    /// A locate that takes longer answers −5 (timeout).
    pub locate_timeout: Duration,
    /// The heartbeat's period.
    pub heartbeat: Duration,
}

impl Default for FaceConfig {
    fn default() -> Self {
        FaceConfig {
            locate_timeout: Duration::from_secs(30),
            heartbeat: Duration::from_secs(1),
        }
    }
}

#[derive(Debug, Default)]
struct Regs {
    command: [u16; COMMAND_LEN as usize],
    /// The last request_id that got an answer other than "busy".
    last_accepted: u16,
    busy: bool,
    result: ResultBlock,
}

struct Inner {
    regs: Mutex<Regs>,
    backend: Arc<dyn PlcBackend>,
    cfg: FaceConfig,
}

/// The PLC face: shared by every Modbus connection.
#[derive(Clone)]
pub struct PlcFace {
    inner: Arc<Inner>,
}

fn in_range(addr: u16, cnt: u16, base: u16, len: u16) -> bool {
    let (a, n) = (u32::from(addr), u32::from(cnt));
    a >= u32::from(base) && a + n <= u32::from(base) + u32::from(len)
}

impl PlcFace {
    pub fn new(backend: Arc<dyn PlcBackend>, cfg: FaceConfig) -> PlcFace {
        PlcFace {
            inner: Arc::new(Inner {
                regs: Mutex::new(Regs::default()),
                backend,
                cfg,
            }),
        }
    }

    fn regs(&self) -> std::sync::MutexGuard<'_, Regs> {
        // a panic while holding the lock leaves plain data behind: keep serving
        self.inner.regs.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// FC 04.
    pub fn read_input(&self, addr: u16, cnt: u16) -> Result<Vec<u16>, Refusal> {
        if !(1..=125).contains(&cnt) {
            return Err(Refusal::IllegalValue);
        }
        if !in_range(addr, cnt, RESULT_BASE, RESULT_LEN) {
            return Err(Refusal::IllegalAddress);
        }
        let block = self.regs().result.encode();
        let at = usize::from(addr - RESULT_BASE);
        Ok(block[at..at + usize::from(cnt)].to_vec())
    }

    /// FC 03: the command block, or the result block's mirror.
    pub fn read_holding(&self, addr: u16, cnt: u16) -> Result<Vec<u16>, Refusal> {
        if !(1..=125).contains(&cnt) {
            return Err(Refusal::IllegalValue);
        }
        if in_range(addr, cnt, COMMAND_BASE, COMMAND_LEN) {
            let at = usize::from(addr - COMMAND_BASE);
            return Ok(self.regs().command[at..at + usize::from(cnt)].to_vec());
        }
        self.read_input(addr, cnt)
    }

    /// FC 06 and FC 16: only the command block is writable. A write that
    /// sets HR 9 to a new non-zero request_id starts the command.
    pub fn write(&self, addr: u16, values: &[u16]) -> Result<(), Refusal> {
        let cnt = u16::try_from(values.len()).map_err(|_| Refusal::IllegalValue)?;
        if !(1..=123).contains(&cnt) {
            return Err(Refusal::IllegalValue);
        }
        if !in_range(addr, cnt, COMMAND_BASE, COMMAND_LEN) {
            return Err(Refusal::IllegalAddress);
        }
        let at = usize::from(addr - COMMAND_BASE);
        let touches_id = (at..at + values.len()).contains(&reg::hr::REQUEST_ID);
        let mut regs = self.regs();
        regs.command[at..at + values.len()].copy_from_slice(values);
        if !touches_id {
            return Ok(());
        }
        let cmd = Command::decode(&regs.command);
        if cmd.request_id == 0 || cmd.request_id == regs.last_accepted {
            return Ok(()); // a rewrite never runs again
        }
        if regs.busy {
            // the running locate goes on; this request is answered "busy"
            let mut r = regs.result;
            r.response_id = cmd.request_id;
            r.state = State::Done;
            r.status = Some(Status::Busy);
            r.sequence = r.sequence.wrapping_add(1);
            regs.result = blank(r);
            count(Status::Busy);
            return Ok(());
        }
        regs.last_accepted = cmd.request_id;
        let Some(request) = validate(&cmd) else {
            let seq = regs.result.sequence.wrapping_add(1);
            regs.result = ResultBlock {
                response_id: cmd.request_id,
                state: State::Done,
                status: Some(Status::InvalidCommand),
                heartbeat: regs.result.heartbeat,
                sequence: seq,
                ..Default::default()
            };
            count(Status::InvalidCommand);
            return Ok(());
        };
        regs.busy = true;
        regs.result = ResultBlock {
            response_id: cmd.request_id,
            state: State::Busy,
            status: None,
            heartbeat: regs.result.heartbeat,
            sequence: regs.result.sequence,
            ..Default::default()
        };
        drop(regs);
        self.run(request);
        Ok(())
    }

    fn run(&self, request: PlcRequest) {
        let face = self.clone();
        let started = Instant::now();
        tokio::spawn(async move {
            let backend = face.inner.backend.clone();
            // its own task: a panic in the backend is an answer, not a
            // face stuck busy
            let work = tokio::spawn(async move { backend.locate(request).await });
            let answer = match tokio::time::timeout(face.inner.cfg.locate_timeout, work).await {
                Ok(Ok(a)) => a,
                Ok(Err(_)) => PlcAnswer::status(Status::Internal),
                Err(_) => PlcAnswer::status(Status::Timeout),
            };
            face.finish(request, answer, started.elapsed());
        });
    }

    fn finish(&self, request: PlcRequest, a: PlcAnswer, elapsed: Duration) {
        let mut regs = self.regs();
        regs.busy = false;
        regs.result = ResultBlock {
            response_id: request.request_id,
            state: State::Done,
            status: Some(a.status),
            heartbeat: regs.result.heartbeat,
            sequence: regs.result.sequence.wrapping_add(1),
            centre_mm: a.centre_mm,
            radius_mm: a.radius_mm,
            confidence: a.confidence,
            uncertainty_mm: a.uncertainty_mm,
            elapsed_ms: elapsed.as_secs_f64() * 1000.0,
            capture_age_s: a.capture_age_s,
        };
        count(a.status);
    }

    /// +1 every period, wrapping, until `shutdown` resolves.
    pub async fn run_heartbeat(&self, shutdown: impl std::future::Future<Output = ()>) {
        let mut tick = tokio::time::interval(self.inner.cfg.heartbeat);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        tick.tick().await; // the first tick is immediate
        tokio::pin!(shutdown);
        loop {
            tokio::select! {
                _ = &mut shutdown => return,
                _ = tick.tick() => {
                    let mut regs = self.regs();
                    regs.result.heartbeat = regs.result.heartbeat.wrapping_add(1);
                }
            }
        }
    }
}

/// The result block without figures: response_id, state, status and
/// sequence kept.
fn blank(r: ResultBlock) -> ResultBlock {
    ResultBlock {
        response_id: r.response_id,
        state: r.state,
        status: r.status,
        heartbeat: r.heartbeat,
        sequence: r.sequence,
        ..Default::default()
    }
}

fn validate(cmd: &Command) -> Option<PlcRequest> {
    if cmd.command != reg::COMMAND_LOCATE || !cmd.reserved_clear || cmd.bay == 0 {
        return None;
    }
    Some(PlcRequest {
        request_id: cmd.request_id,
        bay: cmd.bay,
        max_age: (cmd.max_age_s != 0).then(|| Duration::from_secs(u64::from(cmd.max_age_s))),
        tolerance_mm: (cmd.tolerance_cmm != 0).then(|| f64::from(cmd.tolerance_cmm) / 100.0),
    })
}

fn count(s: Status) {
    metrics::counter!("portloc_modbus_results_total", "status" => s.as_str()).increment(1);
}

#[cfg(test)]
mod tests {
    use super::reg::{ir, words_i32, words_u32};
    use super::*;
    use tokio::sync::{mpsc, oneshot};

    /// A backend whose answers the test hands out one by one.
    struct Scripted {
        calls: mpsc::UnboundedSender<(PlcRequest, oneshot::Sender<PlcAnswer>)>,
    }

    #[async_trait]
    impl PlcBackend for Scripted {
        async fn locate(&self, request: PlcRequest) -> PlcAnswer {
            let (tx, rx) = oneshot::channel();
            self.calls.send((request, tx)).unwrap();
            match rx.await {
                Ok(a) => a,
                Err(_) => panic!("the test dropped the answer"),
            }
        }
    }

    type Calls = mpsc::UnboundedReceiver<(PlcRequest, oneshot::Sender<PlcAnswer>)>;

    fn face(cfg: FaceConfig) -> (PlcFace, Calls) {
        let (tx, rx) = mpsc::unbounded_channel();
        (PlcFace::new(Arc::new(Scripted { calls: tx }), cfg), rx)
    }

    fn found(x: f64) -> PlcAnswer {
        PlcAnswer {
            status: Status::Found,
            centre_mm: [x, -1.5, 170.0],
            radius_mm: 20.0,
            confidence: 0.97,
            uncertainty_mm: 0.12,
            capture_age_s: 3.0,
        }
    }

    fn block(f: &PlcFace) -> Vec<u16> {
        f.read_input(RESULT_BASE, RESULT_LEN).unwrap()
    }

    fn trigger(f: &PlcFace, bay: u16, id: u16) {
        f.write(0, &[1, bay, 0, 0, 0, 0, 0, 0, 0, id]).unwrap();
    }

    /// Polls the block until `pred` holds; paused time makes this instant.
    async fn until(f: &PlcFace, pred: impl Fn(&[u16]) -> bool) -> Vec<u16> {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let b = block(f);
            if pred(&b) {
                return b;
            }
            assert!(
                Instant::now() < deadline,
                "block never became as expected: {b:?}"
            );
            tokio::task::yield_now().await;
        }
    }

    #[tokio::test(start_paused = true)]
    async fn a_found_port_in_registers() {
        let (f, mut calls) = face(FaceConfig::default());
        f.write(0, &[1, 7, 30, 50, 0, 0, 0, 0, 0]).unwrap();
        assert!(calls.try_recv().is_err(), "nothing runs before request_id");
        f.write(9, &[41]).unwrap();
        let (req, tx) = calls.recv().await.unwrap();
        assert_eq!(req.bay, 7);
        assert_eq!(req.max_age, Some(Duration::from_secs(30)));
        assert_eq!(req.tolerance_mm, Some(0.5));
        let b = block(&f);
        assert_eq!((b[ir::RESPONSE_ID], b[ir::STATE]), (41, 1), "busy");
        tokio::time::advance(Duration::from_millis(8)).await;
        tx.send(found(305.25)).unwrap();
        let b = until(&f, |b| b[ir::STATE] == 2).await;
        assert_eq!(b[ir::RESPONSE_ID], 41);
        assert_eq!(b[ir::STATUS], 0);
        assert_eq!(words_u32([b[4], b[5]]), 1);
        assert_eq!(words_i32([b[6], b[7]]), 305_250);
        assert_eq!(words_i32([b[8], b[9]]), -1_500);
        assert_eq!(b[ir::CONFIDENCE_PERMILLE], 970);
        assert_eq!(b[ir::UNCERTAINTY_UM], 120);
        assert_eq!(b[ir::ELAPSED_MS], 8);
        assert_eq!(b[ir::CAPTURE_AGE_S], 3);
        // the mirror
        assert_eq!(f.read_holding(RESULT_BASE, RESULT_LEN).unwrap(), b);
        assert_eq!(
            f.read_holding(0, 10).unwrap(),
            vec![1, 7, 30, 50, 0, 0, 0, 0, 0, 41]
        );
    }

    #[tokio::test(start_paused = true)]
    async fn a_repeated_request_id_never_runs_again() {
        let (f, mut calls) = face(FaceConfig::default());
        trigger(&f, 7, 5);
        let (_, tx) = calls.recv().await.unwrap();
        tx.send(found(1.0)).unwrap();
        until(&f, |b| b[ir::STATE] == 2).await;
        // a reconnecting PLC rewrites its whole block
        trigger(&f, 7, 5);
        f.write(9, &[5]).unwrap();
        tokio::task::yield_now().await;
        assert!(calls.try_recv().is_err(), "the arm must not move twice");
        assert_eq!(words_u32([block(&f)[4], block(&f)[5]]), 1);
        // zero never runs
        f.write(9, &[0]).unwrap();
        assert!(calls.try_recv().is_err());
        // a new id does
        trigger(&f, 7, 6);
        assert_eq!(calls.recv().await.unwrap().0.request_id, 6);
    }

    #[tokio::test(start_paused = true)]
    async fn a_new_id_while_busy_is_refused_and_the_running_one_goes_on() {
        let (f, mut calls) = face(FaceConfig::default());
        trigger(&f, 7, 10);
        let (_, tx) = calls.recv().await.unwrap();
        trigger(&f, 7, 11);
        let b = block(&f);
        assert_eq!((b[ir::RESPONSE_ID], b[ir::STATE]), (11, 2));
        assert_eq!(b[ir::STATUS] as i16, -4);
        assert!(calls.try_recv().is_err(), "11 does not run");
        tx.send(found(2.0)).unwrap();
        let b = until(&f, |b| b[ir::RESPONSE_ID] == 10).await;
        assert_eq!((b[ir::STATE], b[ir::STATUS]), (2, 0));
        assert_eq!(words_u32([b[4], b[5]]), 2, "two results written");
        // 11 was never accepted: written again, it runs now
        f.write(9, &[11]).unwrap();
        assert_eq!(calls.recv().await.unwrap().0.request_id, 11);
    }

    #[tokio::test(start_paused = true)]
    async fn invalid_commands() {
        let (f, mut calls) = face(FaceConfig::default());
        for (i, cmd) in [
            [2u16, 7, 0, 0, 0, 0, 0, 0, 0, 1], // unknown command
            [1, 0, 0, 0, 0, 0, 0, 0, 0, 2],    // bay 0
            [1, 7, 0, 0, 0, 0, 9, 0, 0, 3],    // reserved not zero
        ]
        .iter()
        .enumerate()
        {
            f.write(0, cmd).unwrap();
            let b = block(&f);
            assert_eq!(b[ir::RESPONSE_ID], cmd[9], "case {i}");
            assert_eq!((b[ir::STATE], b[ir::STATUS] as i16), (2, -7), "case {i}");
        }
        assert!(calls.try_recv().is_err());
    }

    #[tokio::test(start_paused = true)]
    async fn a_slow_locate_times_out() {
        let (f, mut calls) = face(FaceConfig {
            locate_timeout: Duration::from_secs(2),
            ..Default::default()
        });
        trigger(&f, 7, 1);
        let (_, _tx) = calls.recv().await.unwrap();
        tokio::time::advance(Duration::from_millis(2001)).await;
        let b = until(&f, |b| b[ir::STATE] == 2).await;
        assert_eq!(b[ir::STATUS] as i16, -5);
        assert_eq!(b[ir::ELAPSED_MS], 2001);
    }

    #[tokio::test(start_paused = true)]
    async fn a_panicking_backend_is_an_internal_error_not_a_stuck_face() {
        let (f, mut calls) = face(FaceConfig::default());
        trigger(&f, 7, 1);
        let (_, tx) = calls.recv().await.unwrap();
        drop(tx); // Scripted panics
        let b = until(&f, |b| b[ir::STATE] == 2).await;
        assert_eq!(b[ir::STATUS] as i16, -1);
        trigger(&f, 7, 2);
        assert!(calls.recv().await.is_some(), "the face is not stuck busy");
    }

    #[tokio::test(start_paused = true)]
    async fn the_heartbeat_beats_every_second() {
        let (f, _calls) = face(FaceConfig::default());
        let (stop_tx, stop_rx) = oneshot::channel::<()>();
        let h = tokio::spawn({
            let f = f.clone();
            async move { f.run_heartbeat(async { stop_rx.await.unwrap_or(()) }).await }
        });
        tokio::task::yield_now().await;
        assert_eq!(block(&f)[ir::HEARTBEAT], 0);
        for want in 1..=3u16 {
            tokio::time::advance(Duration::from_secs(1)).await;
            until(&f, |b| b[ir::HEARTBEAT] == want).await;
        }
        stop_tx.send(()).unwrap();
        h.await.unwrap();
    }

    #[test]
    fn the_map_refuses_what_is_not_in_it() {
        let (f, _calls) = {
            let (tx, rx) = mpsc::unbounded_channel();
            (
                PlcFace::new(Arc::new(Scripted { calls: tx }), FaceConfig::default()),
                rx,
            )
        };
        assert_eq!(f.read_input(0, 1), Err(Refusal::IllegalAddress));
        assert_eq!(f.read_input(99, 2), Err(Refusal::IllegalAddress));
        assert_eq!(f.read_input(120, 5), Err(Refusal::IllegalAddress));
        assert_eq!(f.read_input(124, 1), Err(Refusal::IllegalAddress));
        assert_eq!(f.read_input(100, 0), Err(Refusal::IllegalValue));
        assert_eq!(
            f.read_holding(8, 3),
            Err(Refusal::IllegalAddress),
            "spans HR 9–10"
        );
        assert_eq!(f.read_holding(50, 1), Err(Refusal::IllegalAddress));
        assert_eq!(f.read_holding(65535, 1), Err(Refusal::IllegalAddress));
        assert_eq!(
            f.write(100, &[1]),
            Err(Refusal::IllegalAddress),
            "the result block is read only"
        );
        assert_eq!(f.write(10, &[1]), Err(Refusal::IllegalAddress));
        assert_eq!(f.write(5, &[0; 6]), Err(Refusal::IllegalAddress));
        assert_eq!(f.write(0, &[]), Err(Refusal::IllegalValue));
        assert_eq!(
            f.read_input(120, 4).unwrap(),
            vec![0x0102, 0x0304, 0x3F80, 0]
        );
    }

    #[tokio::test(start_paused = true)]
    async fn a_read_never_mixes_two_results() {
        let (f, mut calls) = face(FaceConfig::default());
        let reader = tokio::spawn({
            let f = f.clone();
            async move {
                for _ in 0..2000 {
                    let b = block(&f);
                    if b[ir::STATE] == 2 && b[ir::STATUS] == 0 {
                        // each result's x encodes its request_id
                        let x = words_i32([b[6], b[7]]);
                        assert_eq!(x, i32::from(b[ir::RESPONSE_ID]) * 1000);
                    }
                    tokio::task::yield_now().await;
                }
            }
        });
        for id in 1..=50u16 {
            trigger(&f, 7, id);
            let (_, tx) = calls.recv().await.unwrap();
            tx.send(found(f64::from(id))).unwrap();
            until(&f, |b| b[ir::RESPONSE_ID] == id && b[ir::STATE] == 2).await;
        }
        reader.await.unwrap();
    }
}
