//! The operator console, tested as a person would use it: headless Chromium
//! (Debian's `chromium`, driven over W3C WebDriver by Debian's
//! `chromedriver`) against the real server. Install both with
//! `.ci/browser-setup`; without them these tests fail, they do not skip.
//!
//! The WebDriver client is the few commands below, over `reqwest` (already a
//! dependency). Every wait polls the page with a deadline; there is no fixed
//! sleep. Screenshots go to `target/browser/` (`console.png`,
//! `not-found.png`, `low-confidence.png`, `tablet.png`, `auth-key.png`; `failure-*.png` when a
//! wait times out).

mod common;

use base64::Engine as _;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const ELEMENT: &str = "element-6066-11e4-a832-4c1c4cd6e7a6";
const WAIT: Duration = Duration::from_secs(30);

fn browser_dir() -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("../browser");
    std::fs::create_dir_all(&d).expect("target/browser");
    d.canonicalize().unwrap_or(d)
}

fn which(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join(name))
            .find(|f| f.is_file())
    })
}

/// An executable from an environment variable, a fixed path or the PATH.
fn find_exe(var: &str, fixed: &[&str], names: &[&str]) -> Option<PathBuf> {
    if let Some(p) = std::env::var_os(var) {
        return Some(PathBuf::from(p));
    }
    fixed
        .iter()
        .map(PathBuf::from)
        .find(|p| p.is_file())
        .or_else(|| names.iter().find_map(|n| which(n)))
}

fn tools() -> (PathBuf, PathBuf) {
    let driver = find_exe(
        "PORTLOC_CHROMEDRIVER",
        &["/usr/bin/chromedriver"],
        &["chromedriver"],
    );
    let chromium = find_exe(
        "PORTLOC_CHROMIUM",
        &["/usr/bin/chromium"],
        &["chromium", "chromium-browser"],
    );
    match (driver, chromium) {
        (Some(d), Some(c)) => (d, c),
        (d, c) => panic!(
            "the browser tests need Debian's chromium and chromium-driver \
             (chromedriver: {}, chromium: {}): run `.ci/browser-setup` \
             (or set PORTLOC_CHROMEDRIVER / PORTLOC_CHROMIUM)",
            d.map_or("not found".into(), |p| p.display().to_string()),
            c.map_or("not found".into(), |p| p.display().to_string()),
        ),
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// A chromedriver process with one Chromium session; both end on drop.
struct Browser {
    child: Child,
    port: u16,
    http: reqwest::Client,
    session: String,
    out: PathBuf,
    _profile: tempfile::TempDir,
}

impl Drop for Browser {
    fn drop(&mut self) {
        // Close the session (and so Chromium) with a plain blocking request,
        // then stop chromedriver and anything left in its process group.
        use std::io::{Read, Write};
        if let Ok(mut s) = std::net::TcpStream::connect(("127.0.0.1", self.port)) {
            let _ = s.set_read_timeout(Some(Duration::from_secs(10)));
            let _ = write!(
                s,
                "DELETE /session/{} HTTP/1.1\r\nHost: 127.0.0.1:{}\r\nConnection: close\r\n\r\n",
                self.session, self.port
            );
            let mut buf = Vec::new();
            let _ = s.read_to_end(&mut buf);
        }
        let pgid = self.child.id();
        let _ = Command::new("kill")
            .args(["-TERM", "--", &format!("-{pgid}")])
            .stderr(Stdio::null())
            .status();
        let _ = self.child.kill();
        let _ = self.child.wait();
        if !std::thread::panicking() {
            let _ = std::fs::remove_file(self.out.join(format!("chromedriver-{}.log", self.port)));
        }
    }
}

impl Browser {
    async fn start(width: u32, height: u32) -> Browser {
        let (driver, chromium) = tools();
        let port = free_port();
        let log = std::fs::File::create(browser_dir().join(format!("chromedriver-{port}.log")))
            .expect("chromedriver log");
        let mut cmd = Command::new(&driver);
        cmd.arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(log);
        std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
        let child = cmd.spawn().unwrap_or_else(|e| {
            panic!(
                "cannot start {}: {e}: run `.ci/browser-setup`",
                driver.display()
            )
        });
        let http = reqwest::Client::builder()
            .timeout(Duration::from_secs(60))
            .build()
            .unwrap();
        let profile = tempfile::tempdir().expect("a profile dir");
        let mut b = Browser {
            child,
            port,
            http,
            session: String::new(),
            out: browser_dir(),
            _profile: profile,
        };
        // chromedriver is up when /status says ready
        let deadline = Instant::now() + WAIT;
        loop {
            if let Ok(Some(st)) = b.child.try_wait() {
                panic!("chromedriver exited at start ({st}): run `.ci/browser-setup`");
            }
            let ready = async {
                let r = b.http.get(b.url("/status")).send().await.ok()?;
                let v: Value = r.json().await.ok()?;
                v["value"]["ready"].as_bool()
            }
            .await;
            if ready == Some(true) {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "chromedriver did not become ready"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "pageLoadStrategy": "normal",
            "goog:loggingPrefs": {"browser": "ALL"},
            "goog:chromeOptions": {
                "binary": chromium.display().to_string(),
                "args": [
                    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync",
                    "--disable-dev-shm-usage", "--hide-scrollbars",
                    format!("--window-size={width},{height}"),
                    format!("--user-data-dir={}", b._profile.path().display()),
                ],
            },
        }}});
        let v = b
            .raw(reqwest::Method::POST, "/session", Some(caps))
            .await
            .unwrap_or_else(|e| panic!("no browser session: {e}"));
        b.session = v["sessionId"].as_str().expect("a session id").to_string();
        b.cmd(
            reqwest::Method::POST,
            "/timeouts",
            Some(json!({"script": 30000, "pageLoad": 30000, "implicit": 0})),
        )
        .await
        .unwrap();
        b
    }

    fn url(&self, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.port)
    }

    async fn raw(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<Value>,
    ) -> Result<Value, String> {
        let mut rq = self.http.request(method.clone(), self.url(path));
        if let Some(b) = body {
            rq = rq.json(&b);
        } else if method == reqwest::Method::POST {
            rq = rq.json(&json!({}));
        }
        let r = rq.send().await.map_err(|e| format!("{path}: {e}"))?;
        let status = r.status();
        let v: Value = r.json().await.map_err(|e| format!("{path}: {e}"))?;
        if !status.is_success() {
            return Err(format!("{path}: {status}: {}", v["value"]));
        }
        Ok(v["value"].clone())
    }

    async fn cmd(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<Value>,
    ) -> Result<Value, String> {
        self.raw(method, &format!("/session/{}{path}", self.session), body)
            .await
    }

    async fn goto(&self, url: &str) {
        self.cmd(reqwest::Method::POST, "/url", Some(json!({"url": url})))
            .await
            .unwrap();
    }

    async fn set_window(&self, width: u32, height: u32) {
        self.cmd(
            reqwest::Method::POST,
            "/window/rect",
            Some(json!({"width": width, "height": height})),
        )
        .await
        .unwrap();
    }

    /// Sizes the window so that the page itself (the viewport) is
    /// `width` × `height`, as on a screen of that size.
    async fn set_viewport(&self, width: u32, height: u32) {
        self.set_window(width, height).await;
        let v = self
            .js("return [window.innerWidth, window.innerHeight];", json!([]))
            .await;
        let (iw, ih) = (v[0].as_i64().unwrap(), v[1].as_i64().unwrap());
        let w = (2 * width as i64 - iw).max(width as i64) as u32;
        let h = (2 * height as i64 - ih).max(height as i64) as u32;
        if (w, h) != (width, height) {
            self.set_window(w, h).await;
        }
    }

    async fn find(&self, css: &str) -> String {
        let v = self
            .cmd(
                reqwest::Method::POST,
                "/element",
                Some(json!({"using": "css selector", "value": css})),
            )
            .await
            .unwrap_or_else(|e| panic!("no element {css}: {e}"));
        // W3C names the key `element-6066-11e4-a832-4c1c4cd6e7a6`; some
        // chromedriver builds use another suffix: take the reference given.
        v.get(ELEMENT)
            .or_else(|| v.as_object().and_then(|o| o.values().next()))
            .and_then(Value::as_str)
            .unwrap_or_else(|| panic!("no element reference for {css}: {v}"))
            .to_string()
    }

    /// A real click (pointer events), as a person would.
    async fn click(&self, css: &str) {
        let id = self.find(css).await;
        self.cmd(reqwest::Method::POST, &format!("/element/{id}/click"), None)
            .await
            .unwrap_or_else(|e| panic!("click {css}: {e}"));
    }

    /// Clears a field and types into it, key by key.
    async fn fill(&self, css: &str, text: &str) {
        let id = self.find(css).await;
        self.cmd(reqwest::Method::POST, &format!("/element/{id}/clear"), None)
            .await
            .unwrap_or_else(|e| panic!("clear {css}: {e}"));
        self.cmd(
            reqwest::Method::POST,
            &format!("/element/{id}/value"),
            Some(json!({"text": text})),
        )
        .await
        .unwrap_or_else(|e| panic!("type into {css}: {e}"));
    }

    /// The rendered text of an element.
    async fn text(&self, css: &str) -> String {
        let id = self.find(css).await;
        self.cmd(reqwest::Method::GET, &format!("/element/{id}/text"), None)
            .await
            .unwrap()
            .as_str()
            .unwrap_or_default()
            .to_string()
    }

    async fn displayed(&self, css: &str) -> bool {
        let id = self.find(css).await;
        self.cmd(
            reqwest::Method::GET,
            &format!("/element/{id}/displayed"),
            None,
        )
        .await
        .unwrap()
        .as_bool()
        .unwrap_or(false)
    }

    async fn js(&self, script: &str, args: Value) -> Value {
        self.cmd(
            reqwest::Method::POST,
            "/execute/sync",
            Some(json!({"script": script, "args": args})),
        )
        .await
        .unwrap_or_else(|e| panic!("script failed: {e}\n{script}"))
    }

    async fn js_async(&self, script: &str, args: Value) -> Value {
        self.cmd(
            reqwest::Method::POST,
            "/execute/async",
            Some(json!({"script": script, "args": args})),
        )
        .await
        .unwrap_or_else(|e| panic!("async script failed: {e}\n{script}"))
    }

    /// Polls `script` (a function body) until it returns something other
    /// than null or false; on the deadline saves a screenshot and fails
    /// with what the page shows.
    /// Waits for job `id`'s row in the jobs list to match `attrs` (CSS
    /// attribute selectors), then gives its text.
    async fn job_row(&self, id: &str, attrs: &str, what: &str) -> String {
        let script = format!(
            "return !!document.querySelector('#jobs tr[data-id=\"' + arguments[0] + '\"]{attrs}');"
        );
        self.wait_for(what, &script, json!([id])).await;
        self.text(&format!("#jobs tr[data-id=\"{id}\"]")).await
    }

    async fn wait_for(&self, what: &str, script: &str, args: Value) -> Value {
        let deadline = Instant::now() + WAIT;
        loop {
            let v = self.js(script, args.clone()).await;
            if !(v.is_null() || v == Value::Bool(false)) {
                return v;
            }
            if Instant::now() > deadline {
                let shot = format!(
                    "failure-{}.png",
                    what.replace(|c: char| !c.is_alphanumeric(), "-")
                );
                self.screenshot(&shot).await;
                let page = self
                    .js(
                        "const t = s => { const e = document.querySelector(s); return e ? e.innerText : null; };
                         return {conn: t('#conn'), form_error: t('#form-error'), answer: t('#answer'),
                                 banner: t('#banner'), key: document.querySelector('#key-dialog').open,
                                 results_note: t('#results-note')};",
                        json!([]),
                    )
                    .await;
                panic!(
                    "timed out after {WAIT:?} waiting for {what}; the page shows {page}; see {}\nbrowser log: {}",
                    self.out.join(shot).display(),
                    self.log().await
                );
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    async fn screenshot(&self, name: &str) -> PathBuf {
        let v = self
            .cmd(reqwest::Method::GET, "/screenshot", None)
            .await
            .unwrap();
        let png = base64::engine::general_purpose::STANDARD
            .decode(v.as_str().expect("base64 png"))
            .expect("a png");
        let p = self.out.join(name);
        std::fs::write(&p, png).unwrap();
        p
    }

    /// The browser console since the last call (chromedriver's log extension).
    async fn log(&self) -> Value {
        self.cmd(
            reqwest::Method::POST,
            "/se/log",
            Some(json!({"type": "browser"})),
        )
        .await
        .unwrap_or(Value::Null)
    }

    /// Fails on any script error the page logged. Failed fetches the page
    /// expects (401, 403, 422) are logged by Chromium as resource errors.
    async fn assert_no_script_errors(&self) {
        let log = self.log().await;
        let bad: Vec<&Value> = log
            .as_array()
            .map(|a| {
                a.iter()
                    .filter(|e| e["level"] == "SEVERE")
                    .filter(|e| {
                        !e["message"]
                            .as_str()
                            .unwrap_or("")
                            .contains("Failed to load resource")
                    })
                    .collect()
            })
            .unwrap_or_default();
        assert!(bad.is_empty(), "the page logged errors: {bad:?}");
    }
}

/// Stores a fixture's scan as a capture; returns its id.
async fn post_capture(app: &common::TestApp, fixture: &str, key: Option<&str>) -> String {
    let body: Value = serde_json::from_slice(&common::fixture(fixture)).unwrap();
    let mut rq = app.client.post(app.url("/v1/captures")).json(&body["scan"]);
    if let Some(k) = key {
        rq = rq.bearer_auth(k);
    }
    let r = rq.send().await.unwrap();
    assert_eq!(r.status(), 201, "{fixture}: {}", r.text().await.unwrap());
    let v: Value = r.json().await.unwrap();
    v["id"].as_str().unwrap().to_string()
}

/// A number as the page shows it ("1,234.5 mm", "99.9 %").
fn shown_number(s: &str) -> f64 {
    let t: String = s
        .chars()
        .filter(|c| c.is_ascii_digit() || *c == '.' || *c == '-')
        .collect();
    t.parse()
        .unwrap_or_else(|_| panic!("not a number on the page: {s:?}"))
}

/// One coordinate of the answer's centre, as shown.
async fn shown_axis(b: &Browser, axis: &str) -> f64 {
    shown_number(
        &b.text(&format!("#answer-center [data-axis=\"{axis}\"] .n"))
            .await,
    )
}

const WAIT_OPTION: &str =
    "return !!document.querySelector('#capture option[value=\"' + arguments[0] + '\"]');";

async fn fill_locate_form(b: &Browser, capture: &str) {
    b.wait_for("the capture in the picker", WAIT_OPTION, json!([capture]))
        .await;
    b.click("#capture").await;
    b.click(&format!("#capture option[value=\"{capture}\"]"))
        .await;
    for (field, value) in [
        ("#port-lo", "152"),
        ("#port-hi", "208"),
        ("#radius", "20"),
        ("#ref-lo", "170"),
        ("#ref-hi", "190"),
        ("#ref-ideal", "180"),
        ("#tolerance", "5"),
    ] {
        b.fill(field, value).await;
    }
    let chosen = b
        .js(
            "return document.querySelector('#capture').value;",
            json!([]),
        )
        .await;
    assert_eq!(chosen, capture, "the picker holds the capture clicked");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn console_locates_a_stored_capture_and_shows_the_plot_and_the_banner() {
    let app = common::spawn_app().await;
    let front = post_capture(&app, "paper-front-s0", None).await;
    let flat = post_capture(&app, "no-port", None).await;
    let truth = common::truth("paper-front-s0");
    // a calibration run over three slide positions, for the jobs list
    let mut positions = vec![json!({"label": "front", "capture_id": front})];
    for (label, fx) in [("y-50", "paper-y-50-s0"), ("y+50", "paper-y+50-s0")] {
        positions.push(json!({"label": label, "capture_id": post_capture(&app, fx, None).await}));
    }
    let job = json!({
        "positions": positions,
        "port": {"window_deg": [152, 208], "radius_mm": 20.0},
        "reference": {"window_deg": [170, 190], "ideal_deg": 180.0},
        "tolerance_mm": 1.0,
        "truth_mm": truth["center_mm"],
    });
    let r = app.post_job(&job, None).await;
    assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());
    let job_id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    let b = Browser::start(1920, 1080).await;
    b.set_viewport(1920, 1080).await;
    b.goto(&app.url("/")).await;
    assert_eq!(
        b.js("return document.title;", json!([])).await,
        "portloc · operator console"
    );
    // the list refreshes on its own: the status chip says live
    b.wait_for(
        "the live status",
        "return document.querySelector('#conn').textContent.startsWith('live') || null;",
        json!([]),
    )
    .await;

    // --- a port that is there
    fill_locate_form(&b, &front).await;
    b.click("#locate-submit").await;
    b.wait_for(
        "the answer's centre",
        "const e = document.querySelector('#answer-center');
         return e && e.offsetParent !== null && e.innerText.trim() !== '' ? e.innerText : null;",
        json!([]),
    )
    .await;
    let result_id = b
        .js(
            "return document.querySelector('#answer').dataset.resultId;",
            json!([]),
        )
        .await
        .as_str()
        .unwrap()
        .to_string();
    assert!(!result_id.is_empty(), "the answer names its result");
    let (x, y, z) = (
        shown_axis(&b, "x").await,
        shown_axis(&b, "y").await,
        shown_axis(&b, "z").await,
    );
    let radius = shown_number(&b.text("#answer-radius .main").await);
    let uncertainty = shown_number(&b.text("#answer-uncertainty .main").await);
    let confidence = shown_number(&b.text("#answer-confidence .main").await);

    // the JSON tab shows the answer the page got; the shown values are its values
    b.click("#tab-json").await;
    assert!(b.displayed("#json").await, "the JSON tab shows the JSON");
    let json_text = b.text("#json").await;
    let answer: Value = serde_json::from_str(&json_text)
        .unwrap_or_else(|e| panic!("#json is not JSON ({e}): {json_text:.300}"));
    let c = &answer["center_mm"];
    for (shown, key) in [(x, "x"), (y, "y"), (z, "z")] {
        let v = c[key].as_f64().unwrap();
        assert!(
            (shown - v).abs() <= 0.051,
            "centre {key}: shown {shown}, JSON {v}"
        );
    }
    assert!((radius - answer["radius_mm"].as_f64().unwrap()).abs() <= 0.0051);
    assert!((uncertainty - answer["uncertainty_mm"].as_f64().unwrap()).abs() <= 0.0051);
    // and it says what dominates the uncertainty, as the reply does
    let dominant = answer["diagnostics"]["fit"]["dominant_uncertainty"]
        .as_str()
        .expect("the fit names its dominant uncertainty")
        .replace('_', " ");
    let sub = b.text("#answer-uncertainty .sub").await;
    assert!(
        sub.contains(&dominant),
        "{sub:?} does not name {dominant:?}"
    );
    let conf = answer["confidence"].as_f64().unwrap() * 100.0;
    assert!(
        (confidence - conf).abs() <= 0.051 || (conf > 99.9 && confidence >= 99.9),
        "confidence: shown {confidence} %, JSON {conf} %"
    );
    // and they are where the port is
    let t = &truth["center_mm"];
    assert!((x - t["x"].as_f64().unwrap()).abs() <= 1.0, "x {x} vs 305");
    assert!((z - t["z"].as_f64().unwrap()).abs() <= 1.0, "z {z} vs 170");
    assert!((radius - 20.0).abs() <= 1.0, "radius {radius}");
    assert_eq!(answer["result_id"], result_id);
    // a sure answer raises no banner
    assert!(
        !b.displayed("#banner").await,
        "no banner for a confident answer"
    );

    // --- the result appears in the list; clicking it opens its plot
    b.wait_for(
        "the result in the list",
        "return !!document.querySelector('#results tr[data-id=\"' + arguments[0] + '\"]');",
        json!([result_id]),
    )
    .await;
    b.click(&format!("#results tr[data-id=\"{result_id}\"]"))
        .await;
    assert!(
        b.displayed("#plot").await,
        "clicking a result shows the plot tab"
    );
    b.wait_for(
        "the plot to load",
        "const p = document.querySelector('#plot'); const i = document.querySelector('#plot img');
         return p.dataset.state === 'loaded' && i && i.complete && i.naturalWidth > 0 || null;",
        json!([]),
    )
    .await;
    let svg = b
        .js_async(
            "const done = arguments[arguments.length - 1];
             const i = document.querySelector('#plot img');
             fetch(i.src).then(r => r.text()).then(t => done({svg: t, w: i.getBoundingClientRect().width}))
               .catch(e => done({error: String(e)}));",
            json!([]),
        )
        .await;
    let svg_text = svg["svg"]
        .as_str()
        .unwrap_or_else(|| panic!("no SVG: {svg}"));
    assert!(svg_text.contains("<svg"), "the plot is an SVG");
    assert!(
        svg_text.contains("fit-circle"),
        "the plot shows the fitted circle"
    );
    assert!(
        svg["w"].as_f64().unwrap() > 400.0,
        "the plot is shown large: {}",
        svg["w"]
    );

    // --- the job: listed with its status, its plot shows the fused centre
    let row = b
        .job_row(
            &job_id,
            "[data-status=\"succeeded\"]",
            "the job to succeed in the list",
        )
        .await;
    assert!(
        row.contains("3/3") && row.contains("SUCCEEDED"),
        "job row: {row}"
    );
    b.click(&format!("#jobs tr[data-id=\"{job_id}\"]")).await;
    let fused = b
        .js_async(
            "const done = arguments[arguments.length - 1];
             const poll = () => {
               const p = document.querySelector('#plot'), i = document.querySelector('#plot img');
               if (p.dataset.state === 'loaded' && i && i.alt.includes(arguments[0]))
                 fetch(i.src).then(r => r.text()).then(t => done(t)).catch(e => done(String(e)));
               else setTimeout(poll, 100);
             };
             poll();",
            json!([job_id]),
        )
        .await;
    assert!(
        fused.as_str().unwrap_or("").contains("id=\"fused\""),
        "the job plot shows the fused centre"
    );
    b.wait_for(
        "the job JSON",
        "return document.querySelector('#json').textContent.includes(arguments[0]) || null;",
        json!([job_id]),
    )
    .await;

    // --- a bay, calibrated from the three positions: listed with its
    // calibration state; its row opens the calibration's plot
    let bay = json!({"sensor": {"x_mm": 302.0, "y_mm": 305.0, "yaw_deg": 90.0},
                     "port": {"window_deg": [152, 208], "radius_mm": 20.0},
                     "reference": {"window_deg": [170, 190], "ideal_deg": 180.0},
                     "plc_number": 4, "description": "gantry 4"});
    let r = app
        .client
        .put(app.url("/v1/bays/bay-4"))
        .json(&bay)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let cal_positions: Vec<Value> = positions
        .iter()
        .map(|p| json!({"label": p["label"], "capture_id": p["capture_id"], "truth_mm": truth["center_mm"]}))
        .collect();
    let r = app
        .post_json(
            "/v1/bays/bay-4/calibrations",
            json!({"positions": cal_positions}).to_string(),
        )
        .await;
    assert_eq!(r.status(), 202);
    let cal: Value = r.json().await.unwrap();
    let cal_id = cal["id"].as_str().unwrap().to_string();
    let done = app.poll_job(&cal_id).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    b.wait_for(
        "the calibrated bay in the list",
        "return !!document.querySelector('#bays tr[data-bay=\"bay-4\"][data-calibration=\"applied\"]');",
        json!([]),
    )
    .await;
    let row = b.text("#bays tr[data-bay=\"bay-4\"]").await;
    assert!(
        row.contains("gantry 4") && row.contains("applied"),
        "bay row: {row}"
    );
    // the run is in the jobs list too, named as a calibration of its bay
    let job_row = b
        .job_row(
            &cal_id,
            "[data-job-kind=\"calibration\"]",
            "the calibration run in the jobs list",
        )
        .await;
    assert!(
        job_row.contains("calibration of bay-4"),
        "job row: {job_row}"
    );
    b.click("#bays tr[data-bay=\"bay-4\"]").await;
    let cal_svg = b
        .js_async(
            "const done = arguments[arguments.length - 1];
             const poll = () => {
               const p = document.querySelector('#plot'), i = document.querySelector('#plot img');
               if (p.dataset.state === 'loaded' && i && i.alt.includes(arguments[0]))
                 fetch(i.src).then(r => r.text()).then(t => done(t)).catch(e => done(String(e)));
               else setTimeout(poll, 100);
             };
             poll();",
            json!([cal_id]),
        )
        .await;
    assert_eq!(
        cal_svg
            .as_str()
            .unwrap_or("")
            .matches("class=\"position\"")
            .count(),
        3,
        "the calibration plot shows each position"
    );

    // back to the located result for the picture of the screen
    b.click(&format!("#results tr[data-id=\"{result_id}\"]"))
        .await;
    b.wait_for(
        "the result plot again",
        "const i = document.querySelector('#plot img');
         return i && i.alt.includes(arguments[0]) && document.querySelector('#plot').dataset.state === 'loaded' || null;",
        json!([result_id]),
    )
    .await;
    b.js("window.scrollTo(0, 0);", json!([])).await;
    let shot = b.screenshot("console.png").await;
    eprintln!("screenshot: {}", shot.display());
    // The README's picture of the console is this screenshot:
    // `PORTLOC_DOCS_SCREENSHOT=1 cargo test --test browser_console` renews
    // docs/console.png (kept out of ordinary runs, which must not dirty
    // the tree).
    let png = std::fs::read(&shot).unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"), "a PNG");
    let width = u32::from_be_bytes(png[16..20].try_into().unwrap());
    assert!(width >= 1200, "the screenshot is {width} px wide");
    let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/console.png");
    if std::env::var_os("PORTLOC_DOCS_SCREENSHOT").is_some() {
        std::fs::write(&docs, &png).unwrap();
        eprintln!("wrote {}", docs.display());
    }
    assert!(
        std::fs::read(&docs).is_ok_and(|d| d.starts_with(b"\x89PNG")),
        "docs/console.png, the README's screenshot (PORTLOC_DOCS_SCREENSHOT=1 makes it)"
    );

    // --- a flat wall: no port, a banner the operator cannot miss
    fill_locate_form(&b, &flat).await;
    b.click("#locate-submit").await;
    b.wait_for(
        "the not-found answer",
        "return document.querySelector('#answer').dataset.outcome === 'not_found' || null;",
        json!([]),
    )
    .await;
    b.wait_for(
        "the banner",
        "const e = document.querySelector('#banner'); return e.offsetParent !== null && !e.hidden || null;",
        json!([]),
    )
    .await;
    assert!(b.displayed("#banner").await);
    let banner = b.text("#banner").await;
    assert!(
        banner.to_lowercase().contains("port not found"),
        "banner: {banner}"
    );
    assert!(banner.contains("DO NOT MOVE THE ARM"), "banner: {banner}");
    assert!(
        !b.displayed("#answer-center").await,
        "no centre for a missing port"
    );
    assert!(b.text("#answer").await.contains("PORT NOT FOUND"));
    // the banner holds through the automatic refreshes
    b.wait_for(
        "the not-found result in the list",
        "return !!document.querySelector('#results tr[data-outcome=\"not_found\"]');",
        json!([]),
    )
    .await;
    assert!(
        b.displayed("#banner").await,
        "the banner stays after a refresh"
    );
    let shot = b.screenshot("not-found.png").await;
    eprintln!("screenshot: {}", shot.display());

    // --- a port found, but not surely enough at a tolerance of 0.05 mm
    fill_locate_form(&b, &front).await;
    b.fill("#tolerance", "0.05").await;
    b.click("#locate-submit").await;
    b.wait_for(
        "the low-confidence banner",
        "const e = document.querySelector('#banner');
         return !e.hidden && e.dataset.kind === 'warning' && document.querySelector('#answer').classList.contains('low') || null;",
        json!([]),
    )
    .await;
    let banner = b.text("#banner").await;
    assert!(
        banner.contains("DO NOT MOVE THE ARM") && banner.to_lowercase().contains("low confidence"),
        "banner: {banner}"
    );
    assert!(
        banner.contains("±0.05 mm"),
        "the banner names the tolerance asked: {banner}"
    );
    let shown_conf = shown_number(&b.text("#answer-confidence .main").await);
    assert!(
        shown_conf < 90.0,
        "confidence {shown_conf} % below the 90 % threshold"
    );
    b.screenshot("low-confidence.png").await;

    // --- a tablet in portrait: the same page, one column, no sideways scroll
    b.set_viewport(820, 1180).await;
    let wide = b
        .wait_for(
            "the narrow layout",
            "return window.innerWidth <= 820 ? document.documentElement.scrollWidth : null;",
            json!([]),
        )
        .await;
    let inner = b.js("return window.innerWidth;", json!([])).await;
    assert!(
        wide.as_f64().unwrap() <= inner.as_f64().unwrap() + 1.0,
        "the page scrolls sideways on a tablet: {wide} > {inner}"
    );
    let h = b
        .js(
            "return document.querySelector('#locate-submit').getBoundingClientRect().height;",
            json!([]),
        )
        .await;
    assert!(h.as_f64().unwrap() >= 44.0, "touch-sized buttons: {h}");
    b.js("window.scrollTo(0, 0);", json!([])).await;
    b.screenshot("tablet.png").await;

    b.assert_no_script_errors().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn console_asks_for_a_key_and_a_write_key_to_locate() {
    let keys_dir = tempfile::tempdir().unwrap();
    let (read, read_line) = portloc::auth::keygen(portloc::auth::Scope::Read, "console");
    let (write, write_line) = portloc::auth::keygen(portloc::auth::Scope::Write, "gateway");
    let keys = keys_dir.path().join("keys");
    std::fs::write(&keys, format!("{read_line}\n{write_line}\n")).unwrap();
    let app = common::spawn_app_with(|c| c.auth.api_keys_file = Some(keys.clone())).await;
    let front = post_capture(&app, "paper-front-s0", Some(&write)).await;

    let b = Browser::start(1280, 900).await;
    b.goto(&app.url("/")).await;
    let dialog_open = "return document.querySelector('#key-dialog').open || null;";
    let dialog_closed = "return !document.querySelector('#key-dialog').open || null;";
    b.wait_for("the key dialog", dialog_open, json!([])).await;
    assert!(b.displayed("#key-input").await);

    // a wrong key is refused, and the page asks again
    b.fill("#key-input", "plk_wrong").await;
    b.click("#key-submit").await;
    b.wait_for(
        "the refusal",
        "const d = document.querySelector('#key-dialog');
         return d.open && document.querySelector('#key-message').textContent.includes('refused') || null;",
        json!([]),
    )
    .await;
    b.screenshot("auth-key.png").await;

    // a read key shows the lists and the captures
    b.fill("#key-input", &read).await;
    b.click("#key-submit").await;
    b.wait_for("the dialog to close", dialog_closed, json!([]))
        .await;
    let stored = b
        .js("return sessionStorage.getItem('portloc.key');", json!([]))
        .await;
    assert_eq!(stored, read.as_str(), "the key is kept for the tab");
    fill_locate_form(&b, &front).await;

    // locating with a read key: 403, a clear message, and a new ask
    b.click("#locate-submit").await;
    b.wait_for(
        "the write-key ask",
        "const d = document.querySelector('#key-dialog');
         return d.open && document.querySelector('#key-message').textContent.includes('write key') || null;",
        json!([]),
    )
    .await;
    assert!(b.text("#form-error").await.contains("write key"));
    b.fill("#key-input", &write).await;
    b.click("#key-submit").await;
    b.wait_for("the dialog to close", dialog_closed, json!([]))
        .await;
    b.click("#locate-submit").await;
    b.wait_for(
        "the answer with a write key",
        "const e = document.querySelector('#answer-center');
         return e && e.offsetParent !== null && e.innerText.trim() !== '' || null;",
        json!([]),
    )
    .await;
    let x = shown_axis(&b, "x").await;
    assert!((x - 305.0).abs() <= 1.0, "x {x}");
    // the plot is fetched with the key too
    b.wait_for(
        "the plot with a key",
        "const i = document.querySelector('#plot img');
         return document.querySelector('#plot').dataset.state === 'loaded' && i && i.naturalWidth > 0 || null;",
        json!([]),
    )
    .await;

    // a reload in the same tab keeps the key: no dialog
    b.goto(&app.url("/")).await;
    b.wait_for(
        "the lists after a reload",
        "return document.querySelector('#conn').textContent.startsWith('live') || null;",
        json!([]),
    )
    .await;
    assert_eq!(
        b.js(
            "return document.querySelector('#key-dialog').open;",
            json!([])
        )
        .await,
        false
    );
    b.assert_no_script_errors().await;
}
