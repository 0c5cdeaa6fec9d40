//! Structured logs of the real binary (`--json-logs true`): every line is
//! JSON; a request's lines carry its request id, a job's lines its job id
//! (and a position's its index); no line holds a scan's samples.

mod common;
use common::*;
use serde_json::{json, Value};
use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The fields of the spans a line was logged in, innermost last.
fn spans(line: &Value) -> Vec<Value> {
    line["spans"].as_array().cloned().unwrap_or_default()
}

fn span_field(line: &Value, span: &str, field: &str) -> Option<String> {
    spans(line)
        .iter()
        .rev()
        .find(|s| s["name"] == span)
        .and_then(|s| s.get(field))
        .map(|v| {
            v.as_str()
                .map(str::to_string)
                .unwrap_or_else(|| v.to_string())
        })
}

fn message(line: &Value) -> &str {
    line["fields"]["message"].as_str().unwrap_or("")
}

/// `portloc serve` on a free port with a fresh data dir and `extra`
/// flags, its stdout collected line by line, once `/healthz` answers.
struct Served {
    child: std::process::Child,
    reader: std::thread::JoinHandle<Vec<String>>,
    base: String,
    client: reqwest::Client,
    _dir: tempfile::TempDir,
}

impl Served {
    async fn start(extra: &[&str]) -> Served {
        let dir = tempfile::tempdir().unwrap();
        let port = free_port();
        let mut child = Command::new(env!("CARGO_BIN_EXE_portloc"))
            .args([
                "serve",
                "--addr",
                &format!("127.0.0.1:{port}"),
                "--data-dir",
            ])
            .arg(dir.path())
            .args(extra)
            .env("RUST_LOG", "info")
            .env_remove("NO_COLOR")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let reader = std::thread::spawn(move || {
            std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
                .collect::<Vec<String>>()
        });
        let base = format!("http://127.0.0.1:{port}");
        let client = reqwest::Client::new();
        let deadline = Instant::now() + Duration::from_secs(60);
        while client
            .get(format!("{base}/healthz"))
            .send()
            .await
            .map(|r| r.status() != 200)
            .unwrap_or(true)
        {
            assert!(Instant::now() < deadline, "the service did not come up");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        Served {
            child,
            reader,
            base,
            client,
            _dir: dir,
        }
    }

    /// Stops it gracefully (SIGTERM); its exit status and its stdout lines.
    fn stop(mut self) -> (std::process::ExitStatus, Vec<String>) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let status = self.child.wait().unwrap();
        (status, self.reader.join().unwrap())
    }
}

#[tokio::test]
async fn json_logs_carry_request_and_job_ids_and_never_a_scan() {
    let served = Served::start(&["--json-logs", "true"]).await;
    let (base, client) = (served.base.clone(), served.client.clone());

    // a locate, a refused locate and a job, each with a known request id
    let body = fixture("paper-front-s0");
    let r = client
        .post(format!("{base}/v1/locate"))
        .header("content-type", "application/json")
        .header("x-request-id", "req-locate-1")
        .body(body.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let mut bad: Value = serde_json::from_slice(&body).unwrap();
    bad["scan"]["layers"][0]["distance_mm"][3] = json!(-1.0);
    let r = client
        .post(format!("{base}/v1/locate"))
        .header("x-request-id", "req-locate-bad")
        .json(&bad)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    let mut job: Value = serde_json::from_slice(&body).unwrap();
    let scan = job.as_object_mut().unwrap().remove("scan").unwrap();
    job["positions"] = json!([{"label": "a", "scan": scan}, {"label": "b", "scan": scan}]);
    let r = client
        .post(format!("{base}/v1/jobs"))
        .header("x-request-id", "req-job-1")
        .json(&job)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let job_id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let v: Value = client
            .get(format!("{base}/v1/jobs/{job_id}"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        if v["status"] == "succeeded" {
            break;
        }
        assert!(Instant::now() < deadline, "the job did not finish: {v}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // let the last lines out, then stop it gracefully
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (status, raw) = served.stop();
    assert!(status.success(), "{status}");
    let text = raw.join("\n");

    // every line is JSON
    let lines: Vec<Value> = raw
        .iter()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    assert!(lines.len() > 5, "{text}");

    // no scan: the samples of the fixture and the refused value never appear
    for needle in ["distance_mm", "angle_deg", "\"layers\"", "305.0"] {
        assert!(!text.contains(needle), "{needle} is logged:\n{text}");
    }

    // request lines: each carries its request id; the known ids appear
    for l in &lines {
        if spans(l).iter().any(|s| s["name"] == "request") {
            let id = span_field(l, "request", "request_id").unwrap();
            assert!(!id.is_empty() && id != "-", "{l}");
        }
    }
    let of_request = |id: &str| -> Vec<&Value> {
        lines
            .iter()
            .filter(|l| span_field(l, "request", "request_id").as_deref() == Some(id))
            .collect()
    };
    let locate = of_request("req-locate-1");
    assert!(
        locate
            .iter()
            .any(|l| l["fields"]["status"] == 200 && l["fields"]["latency"].is_string()),
        "the access line of the locate: {locate:?}"
    );
    assert!(
        of_request("req-locate-bad")
            .iter()
            .any(|l| l["fields"]["status"] == 422),
        "{text}"
    );
    let submit = of_request("req-job-1");
    assert!(
        submit.iter().any(|l| message(l) == "job submitted"
            && span_field(l, "request", "job_id").as_deref() == Some(job_id.as_str())),
        "the submission names the job: {submit:?}"
    );
    // health probes get ids made by the service
    assert!(
        lines.iter().any(
            |l| span_field(l, "request", "path").as_deref() == Some("/healthz")
                && span_field(l, "request", "request_id").is_some_and(|i| i.len() == 32)
        ),
        "{text}"
    );

    // job lines: claimed, each position with its index, finished; all with the job id
    let of_job: Vec<&Value> = lines
        .iter()
        .filter(|l| spans(l).iter().any(|s| s["job_id"] == job_id.as_str()))
        .collect();
    assert!(
        of_job.iter().any(|l| message(l) == "job claimed"),
        "{of_job:?}"
    );
    for index in ["0", "1"] {
        assert!(
            of_job.iter().any(|l| message(l) == "position located"
                && span_field(l, "position", "index").as_deref() == Some(index)
                && span_field(l, "position", "job_id").as_deref() == Some(job_id.as_str())),
            "position {index}: {of_job:?}"
        );
    }
    assert!(
        of_job
            .iter()
            .any(|l| message(l) == "job finished" && l["fields"]["status"] == "succeeded"),
        "{of_job:?}"
    );

    // nothing else is logged outside a request or a job but the process's own lines
    let process_level = [
        "portloc listening",
        "shutdown signal received: draining",
        "pruned",
    ];
    for l in &lines {
        let named = spans(l)
            .iter()
            .any(|s| s["name"] == "request" || s.get("job_id").is_some());
        assert!(
            named || process_level.contains(&message(l)),
            "a line without a request or job id: {l}"
        );
    }
}

/// Text logs into a pipe or a file have no ANSI colour codes: colour is
/// for a terminal only.
#[tokio::test]
async fn text_logs_into_a_pipe_have_no_colour_codes() {
    let served = Served::start(&[]).await;
    // a request: an access line with its span fields, which tracing colours on a terminal
    let r = served
        .client
        .get(format!("{}/v1/nothing-here", served.base))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    let (status, lines) = served.stop();
    assert!(status.success(), "{status}");
    let text = lines.join("\n");
    assert!(text.contains("portloc listening"), "{text}");
    assert!(text.contains("/v1/nothing-here"), "{text}");
    assert!(
        !text.contains('\u{1b}'),
        "ANSI escape codes in a pipe: {text:?}"
    );
}
