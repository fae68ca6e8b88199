//! Who may open the live view, tried against the real telemetry service (issue 30):
//! - the Foxglove feed: an upgrade with `Origin: https://evil.example` is refused (403); one
//!   without `Origin` (a native client) and one from Foxglove's web app get
//!   `101 Switching Protocols` and the server's `serverInfo`; with the cap at 2, a third
//!   client is refused (503) while two are connected, and admitted once one leaves; a token
//!   feed refuses a client without the token and admits one with it;
//! - the dashboard: the token (once, in the URL) exchanges for a session cookie that is not
//!   the token (a random id, `HttpOnly`, `SameSite=Strict`, its `Max-Age` the configured
//!   expiry); the cookie lets requests in until it expires, then is refused; a cookie that
//!   holds the token itself lets nothing in; with `--http-tls` the dashboard speaks HTTPS
//!   with a certificate of the fleet's CA and the cookie is `Secure`; a connection that
//!   sends no request headers is closed after the header timeout, and one past the
//!   connection cap is closed at once.

mod fleet_common;
mod secure_common;

use fleet_common::{free_endpoint, write_route, Proc};
use futures_util::StreamExt;
use skylane_e2e::bin;
use std::io::{Read, Write};
use std::process::Command;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::{Error as WsError, Message};

const TOKEN: &str = "live-doors-e2e-token-0123456789";

/// `skylane-telemetry serve` with the live view on free loopback ports, the extra flags, and
/// the addresses it printed.
fn serve(t: &std::path::Path, extra: &[&str]) -> (Proc, serde_json::Value) {
    let routes = write_route(t, "doors");
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args(["serve", "--listen", &free_endpoint(), "--routes-dir"])
        .arg(&routes)
        .args(extra)
        .env("SKYLANE_LOG", "warn");
    let p = Proc::start(c, true);
    let addrs = p.next_json(Duration::from_secs(30), |v| {
        v.get("dashboard").is_some() || v.get("foxglove").is_some()
    });
    (p, addrs)
}

/// A Foxglove upgrade request to `url` with `origin`.
fn upgrade(
    url: &str,
    origin: Option<&str>,
) -> tokio_tungstenite::tungstenite::handshake::client::Request {
    let mut req = url.into_client_request().expect("request");
    req.headers_mut().insert(
        "sec-websocket-protocol",
        "foxglove.sdk.v1".parse().expect("header"),
    );
    if let Some(o) = origin {
        req.headers_mut()
            .insert("origin", o.parse().expect("origin"));
    }
    req
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Connects; Ok with the socket once its first message (the server's `serverInfo`) came, or
/// the HTTP status it was refused with.
async fn connect(url: &str, origin: Option<&str>) -> Result<Ws, u16> {
    match tokio_tungstenite::connect_async(upgrade(url, origin)).await {
        Ok((mut ws, resp)) => {
            assert_eq!(resp.status().as_u16(), 101);
            let first = tokio::time::timeout(Duration::from_secs(10), ws.next())
                .await
                .expect("serverInfo within 10 s")
                .expect("open")
                .expect("message");
            let Message::Text(t) = first else {
                panic!("first message: {first:?}")
            };
            let v: serde_json::Value = serde_json::from_str(t.as_str()).expect("json");
            assert_eq!(v["op"], "serverInfo", "{v}");
            Ok(ws)
        }
        Err(WsError::Http(r)) => Err(r.status().as_u16()),
        Err(e) => panic!("{url}: {e}"),
    }
}

#[test]
fn the_foxglove_feed_checks_origin_token_and_its_client_cap() {
    let tmp = tempfile::tempdir().expect("tmp");
    let (_tel, addrs) = serve(
        tmp.path(),
        &[
            "--http",
            "off",
            "--foxglove",
            "127.0.0.1:0",
            "--foxglove-max-clients",
            "2",
        ],
    );
    let url = addrs["foxglove"].as_str().expect("feed url").to_string();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        // A page elsewhere: refused before the upgrade.
        assert_eq!(
            connect(&url, Some("https://evil.example")).await.err(),
            Some(403)
        );
        assert_eq!(connect(&url, Some("null")).await.err(), Some(403));
        // A native client, and Foxglove's web app.
        let a = connect(&url, None).await.expect("a native client");
        let b = connect(&url, Some("https://app.foxglove.dev"))
            .await
            .expect("Foxglove's app");
        // Two is the cap: a third is refused while both are connected.
        assert_eq!(connect(&url, None).await.err(), Some(503));
        drop(a);
        drop(b);
        // Once one leaves, a client is admitted again.
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            match connect(&url, None).await {
                Ok(_) => break,
                Err(503) if Instant::now() < deadline => {
                    tokio::time::sleep(Duration::from_millis(100)).await
                }
                Err(s) => panic!("not admitted again: {s}"),
            }
        }
        // A request that is no upgrade at all gets 400, not the SDK.
        let addr = url.trim_start_matches("ws://").to_string();
        let mut s = std::net::TcpStream::connect(&addr).expect("tcp");
        s.write_all(b"POST / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            .expect("write");
        let mut got = String::new();
        let _ = s.read_to_string(&mut got);
        assert!(got.starts_with("HTTP/1.1 400 "), "{got}");
    });

    // With a token (it may listen off loopback then; loopback here): none, wrong, right.
    let token_file = tmp.path().join("fox-token");
    std::fs::write(&token_file, format!("{TOKEN}\n")).expect("token");
    let tf = token_file.display().to_string();
    let (_tel2, addrs) = serve(
        &tmp.path().join("t2"),
        &[
            "--http",
            "off",
            "--foxglove",
            "127.0.0.1:0",
            "--foxglove-token-file",
            &tf,
        ],
    );
    let url = addrs["foxglove"].as_str().expect("feed url").to_string();
    rt.block_on(async {
        assert_eq!(connect(&url, None).await.err(), Some(401));
        assert_eq!(
            connect(&format!("{url}/?token=not-the-token-0000000"), None)
                .await
                .err(),
            Some(401)
        );
        connect(&format!("{url}/?token={TOKEN}"), None)
            .await
            .expect("with the token");
        // The token does not excuse a foreign page.
        assert_eq!(
            connect(
                &format!("{url}/?token={TOKEN}"),
                Some("https://evil.example")
            )
            .await
            .err(),
            Some(403)
        );
    });
    // Off loopback without a token, the service does not start.
    let o = Command::new(bin("skylane-telemetry"))
        .args(["serve", "--http", "off", "--foxglove", "0.0.0.0:0"])
        .args(["--listen", &free_endpoint()])
        .output()
        .expect("run");
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--foxglove-token-file"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// One HTTP/1.1 request over a fresh connection: (status, headers lower-cased, body).
fn get(addr: &str, path: &str, headers: &[(&str, &str)]) -> (u16, Vec<(String, String)>, String) {
    let mut s = std::net::TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    let mut req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).expect("write");
    let mut raw = String::new();
    let _ = s.read_to_string(&mut raw);
    let (head, body) = raw.split_once("\r\n\r\n").unwrap_or((&raw, ""));
    let mut lines = head.lines();
    let status = lines
        .next()
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let hs = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    (status, hs, body.to_string())
}

fn header<'a>(hs: &'a [(String, String)], name: &str) -> Option<&'a str> {
    hs.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
}

#[test]
fn the_dashboard_exchanges_its_token_for_an_expiring_session() {
    let tmp = tempfile::tempdir().expect("tmp");
    let token_file = tmp.path().join("token");
    std::fs::write(&token_file, format!("{TOKEN}\n")).expect("token");
    let tf = token_file.display().to_string();
    let (_tel, addrs) = serve(
        tmp.path(),
        &[
            "--foxglove",
            "off",
            "--http",
            "127.0.0.1:0",
            "--http-token-file",
            &tf,
            "--http-session-s",
            "3",
        ],
    );
    let url = addrs["dashboard"].as_str().expect("dashboard").to_string();
    let addr = url
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .to_string();

    assert_eq!(get(&addr, "/api/live", &[]).0, 401);
    let (st, hs, _) = get(&addr, &format!("/?token={TOKEN}"), &[]);
    assert_eq!(st, 303);
    assert_eq!(header(&hs, "location"), Some("/"));
    let cookie = header(&hs, "set-cookie").expect("a cookie").to_string();
    assert!(
        !cookie.contains(TOKEN),
        "the cookie is not the token: {cookie}"
    );
    let (pair, attrs) = cookie.split_once(';').expect("attributes");
    let (name, id) = pair.split_once('=').expect("name=value");
    assert_eq!(name, "skylane_session");
    assert!(
        id.len() == 64 && id.bytes().all(|b| b.is_ascii_hexdigit()),
        "a random id: {id}"
    );
    for want in ["HttpOnly", "SameSite=Strict", "Path=/", "Max-Age=3"] {
        assert!(attrs.contains(want), "{want}: {cookie}");
    }
    assert!(!attrs.contains("Secure"), "plain HTTP: {cookie}");
    // A second login is another session.
    let again = get(&addr, &format!("/?token={TOKEN}"), &[]);
    assert_ne!(header(&again.1, "set-cookie"), Some(cookie.as_str()));

    let session = format!("skylane_session={id}");
    let t0 = Instant::now();
    let (st, _, body) = get(&addr, "/api/live", &[("Cookie", &session)]);
    assert_eq!(st, 200, "{body}");
    // The token in a cookie is no key; a made-up session neither.
    let as_cookie = format!("skylane_token={TOKEN}");
    assert_eq!(get(&addr, "/api/live", &[("Cookie", &as_cookie)]).0, 401);
    let fake = format!("skylane_session={}", "ab".repeat(32));
    assert_eq!(get(&addr, "/api/live", &[("Cookie", &fake)]).0, 401);
    // Scripts may still present the token itself.
    let bearer = format!("Bearer {TOKEN}");
    assert_eq!(
        get(&addr, "/api/live", &[("Authorization", &bearer)]).0,
        200
    );
    // Past its expiry the session is refused.
    std::thread::sleep(
        Duration::from_secs(3).saturating_sub(t0.elapsed()) + Duration::from_millis(600),
    );
    let (st, _, body) = get(&addr, "/api/live", &[("Cookie", &session)]);
    assert_eq!(st, 401, "{body}");
    assert!(body.contains("session expired"), "{body}");

    // A connection that sends no request headers is closed after the header timeout
    // (skylane_telemetry::defaults::HTTP_HEADER_TIMEOUT).
    let limit = skylane_telemetry::defaults::HTTP_HEADER_TIMEOUT;
    let mut slow = std::net::TcpStream::connect(&addr).expect("connect");
    slow.write_all(b"GET /api/live HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        .expect("half a request");
    slow.set_read_timeout(Some(limit + Duration::from_secs(10)))
        .expect("timeout");
    let t1 = Instant::now();
    let mut buf = [0u8; 512];
    let n = slow.read(&mut buf).unwrap_or(0);
    let waited = t1.elapsed();
    assert!(
        waited >= limit - Duration::from_millis(500) && waited < limit + Duration::from_secs(5),
        "closed after {waited:?} (limit {limit:?}), {n} bytes: {}",
        String::from_utf8_lossy(&buf[..n])
    );
    println!("a silent connection was closed after {waited:?} (header timeout {limit:?})");

    // The connection cap: that many idle connections hold every slot; one more is closed at
    // once, without an answer.
    let cap = skylane_telemetry::defaults::HTTP_MAX_CONNECTIONS;
    let held: Vec<std::net::TcpStream> = (0..cap)
        .map(|_| std::net::TcpStream::connect(&addr).expect("connect"))
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    let mut extra = std::net::TcpStream::connect(&addr).expect("connect");
    extra
        .set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    let _ =
        extra.write_all(b"GET /api/live HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n");
    let t2 = Instant::now();
    let n = extra.read(&mut buf).unwrap_or(0);
    assert_eq!(n, 0, "one past the cap gets no answer");
    assert!(t2.elapsed() < Duration::from_secs(4), "closed at once");
    drop(held);
}

#[test]
fn the_dashboard_speaks_https_with_the_fleets_certificate() {
    let Some(curl) = ["/usr/bin/curl", "/usr/local/bin/curl"]
        .into_iter()
        .find(|p| std::path::Path::new(p).is_file())
    else {
        eprintln!("SKIPPED: no curl to speak HTTPS with");
        return;
    };
    let tmp = tempfile::tempdir().expect("tmp");
    let t = tmp.path();
    // The fleet's certificates, from `skylane certs init`.
    let certs = t.join("certs");
    let keys = t.join("keys");
    let fleet = secure_common::SecureFleet {
        router: &secure_common::free_tls_endpoint(),
        certs: &certs,
        router_config: &t.join("router.json5"),
        keys: &keys,
        store: &t.join("store"),
        state: &t.join("state"),
        routes: &t.join("routes"),
        drones: vec![],
    }
    .write(&t.join("fleet.toml"));
    secure_common::certs_init(&fleet, &[]);
    let token_file = t.join("token");
    std::fs::write(&token_file, format!("{TOKEN}\n")).expect("token");
    let tls_dir = certs.join("skylane-dashboard");
    let (_tel, addrs) = serve(
        &t.join("tel"),
        &[
            "--foxglove",
            "off",
            "--http",
            "127.0.0.1:0",
            "--http-token-file",
            &token_file.display().to_string(),
            "--http-tls",
            &tls_dir.display().to_string(),
        ],
    );
    let url = addrs["dashboard"].as_str().expect("dashboard").to_string();
    assert!(url.starts_with("https://127.0.0.1:"), "{url}");
    let o = Command::new(curl)
        .args(["-sS", "-D", "-", "-o", "/dev/null", "--cacert"])
        .arg(certs.join("ca.pem"))
        .arg(format!("{url}?token={TOKEN}"))
        .output()
        .expect("curl");
    let head = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "{head}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(head.starts_with("HTTP/1.1 303"), "{head}");
    let cookie = head
        .lines()
        .find(|l| l.to_ascii_lowercase().starts_with("set-cookie:"))
        .expect("cookie");
    assert!(cookie.contains("; Secure"), "{cookie}");
    assert!(!cookie.contains(TOKEN), "{cookie}");
    // Plain HTTP to the HTTPS port gets nothing.
    let addr = url.trim_start_matches("https://").trim_end_matches('/');
    let (st, _, _) = get(addr, "/api/live", &[]);
    assert_eq!(st, 0, "no plain HTTP answer");
}
