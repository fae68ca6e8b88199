//! A headless Chromium driven over the DevTools protocol, for the dashboard's tests.
//!
//! A small client of our own over `tokio-tungstenite` and `serde_json` rather than
//! `chromiumoxide`: the tests need five methods (`Target.createTarget`,
//! `Target.attachToTarget`, `Page.navigate`, `Runtime.evaluate`, `Page.captureScreenshot`,
//! and `Emulation.setDeviceMetricsOverride`), while chromiumoxide generates types for the
//! whole protocol — measured on this 2-core machine, its cold build alone took 310 s, over a
//! tenth of CI's 40-minute budget for the whole workspace; `tokio-tungstenite` is already in
//! the build (the `foxglove` SDK's WebSocket server uses it).
//!
//! Chromium runs as a child with a fresh profile folder, `--headless --no-sandbox
//! --disable-gpu` and every background connection off (the machine's network is closed).
#![allow(dead_code)]

use base64::Engine;
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// How long one DevTools command may take.
pub const COMMAND_TIMEOUT: Duration = Duration::from_secs(30);

/// The Chromium binary: `$CHROMIUM`, else Debian's `chromium` on the PATH.
pub fn chromium_bin() -> PathBuf {
    std::env::var_os("CHROMIUM").map_or_else(|| PathBuf::from("chromium"), PathBuf::from)
}

/// A headless Chromium with one page, stopped when dropped.
pub struct Browser {
    child: Child,
    _profile: tempfile::TempDir,
    rt: tokio::runtime::Runtime,
    ws: Ws,
    session: String,
    next_id: u64,
}

impl Browser {
    /// Starts Chromium with a window of `width` x `height` CSS pixels and opens a blank
    /// page.
    pub fn start(width: u32, height: u32) -> Self {
        let profile = tempfile::tempdir().expect("profile folder");
        let child = skylane_fleet::browser::headless_chromium(
            &chromium_bin(),
            profile.path(),
            width,
            height,
        )
        .args([
            "--disable-backgrounding-occluded-windows",
            "--remote-debugging-port=0",
            "--remote-debugging-address=127.0.0.1",
        ])
        .arg("about:blank")
        .stderr(Stdio::null())
        .spawn()
        .expect("start chromium (deploy/setup.sh installs Debian's chromium)");
        // Chromium writes its DevTools port and browser path here once it listens.
        let port_file = profile.path().join("DevToolsActivePort");
        let deadline = Instant::now() + Duration::from_secs(30);
        let url = loop {
            if let Ok(s) = std::fs::read_to_string(&port_file) {
                let mut l = s.lines();
                if let (Some(port), Some(path)) = (l.next(), l.next()) {
                    break format!("ws://127.0.0.1:{port}{path}");
                }
            }
            assert!(Instant::now() < deadline, "chromium did not open DevTools");
            std::thread::sleep(Duration::from_millis(50));
        };
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        let (ws, _) = rt
            .block_on(tokio_tungstenite::connect_async(url.as_str()))
            .expect("DevTools WebSocket");
        let mut b = Self {
            child,
            _profile: profile,
            rt,
            ws,
            session: String::new(),
            next_id: 0,
        };
        let target = b.call(
            None,
            "Target.createTarget",
            // No size here: Chromium refuses one for a tab ("Target position can only be
            // set for new windows"); the device metrics below set the page's size.
            json!({"url": "about:blank"}),
        );
        let id = target["targetId"].as_str().expect("target id").to_string();
        let att = b.call(
            None,
            "Target.attachToTarget",
            json!({"targetId": id, "flatten": true}),
        );
        b.session = att["sessionId"].as_str().expect("session").to_string();
        b.page("Page.enable", json!({}));
        b.page("Runtime.enable", json!({}));
        b.page(
            "Emulation.setDeviceMetricsOverride",
            json!({"width": width, "height": height, "deviceScaleFactor": 1, "mobile": false}),
        );
        b
    }

    /// Sends a command (to the page's session or the browser) and waits for its result.
    fn call(&mut self, session: Option<String>, method: &str, params: Value) -> Value {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({"id": id, "method": method, "params": params});
        if let Some(s) = session {
            msg["sessionId"] = Value::String(s);
        }
        let ws = &mut self.ws;
        self.rt.block_on(async {
            ws.send(Message::text(msg.to_string()))
                .await
                .expect("send to DevTools");
            let deadline = tokio::time::Instant::now() + COMMAND_TIMEOUT;
            loop {
                let m = tokio::time::timeout_at(deadline, ws.next())
                    .await
                    .unwrap_or_else(|_| panic!("{method}: no answer within {COMMAND_TIMEOUT:?}"))
                    .expect("DevTools closed")
                    .expect("DevTools message");
                let Message::Text(t) = m else { continue };
                let v: Value = serde_json::from_str(t.as_str()).expect("DevTools JSON");
                if v["id"].as_u64() == Some(id) {
                    if let Some(e) = v.get("error") {
                        panic!("{method}: {e}");
                    }
                    return v["result"].clone();
                }
            }
        })
    }

    /// A command to the page.
    pub fn page(&mut self, method: &str, params: Value) -> Value {
        let s = self.session.clone();
        self.call(Some(s), method, params)
    }

    /// Opens `url` and waits until the document has loaded.
    pub fn goto(&mut self, url: &str) {
        self.page("Page.navigate", json!({"url": url}));
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            // The old document can still answer right after navigate: check the address.
            let v = self.eval("[document.readyState, location.href]");
            if v[0] == "complete" && v[1].as_str().is_some_and(|h| h != "about:blank") {
                return;
            }
            assert!(Instant::now() < deadline, "{url} did not load: {v}");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Evaluates a JavaScript expression in the page (promises awaited) and returns its
    /// value as JSON.
    pub fn eval(&mut self, expression: &str) -> Value {
        let r = self.page(
            "Runtime.evaluate",
            json!({"expression": expression, "returnByValue": true, "awaitPromise": true}),
        );
        if let Some(e) = r.get("exceptionDetails") {
            panic!("{expression}: {e}");
        }
        r["result"]["value"].clone()
    }

    /// Polls `expression` until it is truthy; returns its value. Panics after `timeout`
    /// with the last value and `what`.
    pub fn wait_for(&mut self, what: &str, expression: &str, timeout: Duration) -> Value {
        let deadline = Instant::now() + timeout;
        loop {
            let v = self.eval(expression);
            let truthy = match &v {
                Value::Null => false,
                Value::Bool(b) => *b,
                Value::Number(n) => n.as_f64().is_some_and(|x| x != 0.0),
                Value::String(s) => !s.is_empty(),
                Value::Array(a) => !a.is_empty(),
                Value::Object(_) => true,
            };
            if truthy {
                return v;
            }
            assert!(
                Instant::now() < deadline,
                "{what}: not within {timeout:?} (last: {v})"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Saves a PNG screenshot of the page.
    pub fn screenshot(&mut self, path: &Path) {
        let r = self.page(
            "Page.captureScreenshot",
            json!({"format": "png", "captureBeyondViewport": true}),
        );
        let png = base64::engine::general_purpose::STANDARD
            .decode(r["data"].as_str().expect("screenshot data"))
            .expect("base64");
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d).expect("screenshot folder");
        }
        std::fs::write(path, png).expect("write screenshot");
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
