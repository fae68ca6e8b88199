//! Fetching an artifact chunk by chunk, resumably.
//!
//! Each chunk is its own query with its own timeout ([`FollowerConfig::chunk_timeout`]); a
//! chunk that gets no reply (a timeout, an error reply, a link down) is asked for again, up
//! to [`FollowerConfig::chunk_retries`] more times after [`FollowerConfig::chunk_retry_wait`];
//! the chunks that came back whole stay. There is no deadline for the whole artifact: a slow
//! link fetches it slowly, chunk by chunk. When a chunk runs out of tries the fetch ends
//! (a transient [`Refusal::Fetch`]) and the chunks that came back are kept in a [`Partial`]:
//! the next try (the next manifest query) asks only for the rest.
//!
//! A chunk is checked as it arrives against the length the signed size and chunk size
//! allow: a longer reply ends the fetch before its bytes are copied, a shorter one too (both
//! are a peer's fault, refused with back-off). The signed manifest carries one sha256 for
//! the whole artifact, so the bytes themselves are verified once every chunk is in; when
//! they do not hash to it, every kept chunk is dropped (which one was wrong cannot be told).

use super::FollowerConfig;
use crate::manifest::ManifestBody;
use crate::refusal::Refusal;
use skylane_core::keys;

/// The chunks of one artifact fetched so far (at most one artifact is kept: the newest
/// tried; its size is bounded by [`FollowerConfig::max_artifact_bytes`]).
#[derive(Debug)]
pub(crate) struct Partial {
    sha256: String,
    artifact_size: u64,
    chunk_size: u64,
    chunks: Vec<Option<Vec<u8>>>,
}

impl Partial {
    fn new(body: &ManifestBody) -> Self {
        Self {
            sha256: body.artifact_sha256.clone(),
            artifact_size: body.artifact_size,
            chunk_size: body.chunk_size,
            chunks: vec![None; body.chunk_count() as usize],
        }
    }

    /// True when these chunks are of the artifact `body` signs, cut the same way.
    fn is_of(&self, body: &ManifestBody) -> bool {
        self.sha256 == body.artifact_sha256
            && self.artifact_size == body.artifact_size
            && self.chunk_size == body.chunk_size
    }

    /// Bytes held.
    pub(crate) fn bytes_held(&self) -> u64 {
        self.chunks.iter().flatten().map(|c| c.len() as u64).sum()
    }

    /// Chunks held.
    pub(crate) fn chunks_held(&self) -> usize {
        self.chunks.iter().filter(|c| c.is_some()).count()
    }

    fn missing(&self) -> Vec<u64> {
        (0..self.chunks.len() as u64)
            .filter(|&i| self.chunks[i as usize].is_none())
            .collect()
    }

    fn assemble(self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.bytes_held() as usize);
        for c in self.chunks.into_iter().flatten() {
            out.extend_from_slice(&c);
        }
        out
    }
}

/// What one chunk query came to.
enum ChunkReply {
    /// The chunk, of the expected length.
    Whole(Vec<u8>),
    /// No reply (timeout, error reply, no route): ask again.
    Missing(String),
}

/// Fetches the artifact `body` signs: the chunks `partial` holds for it are kept, the rest
/// asked for (see the module's documentation). On success the whole artifact is returned
/// (its sha256 is not checked here) and `partial` is empty; on failure `partial` holds what
/// came back, for the next try.
pub(crate) async fn fetch_artifact(
    session: &zenoh::Session,
    cfg: &FollowerConfig,
    body: &ManifestBody,
    partial: &mut Option<Partial>,
) -> Result<Vec<u8>, Refusal> {
    let mut p = match partial.take() {
        Some(p) if p.is_of(body) => {
            tracing::info!(
                sha256 = %body.artifact_sha256,
                chunks_kept = p.chunks_held(),
                chunks = p.chunks.len(),
                bytes_kept = p.bytes_held(),
                "resuming the artifact fetch: asking only for the chunks still missing"
            );
            p
        }
        _ => Partial::new(body),
    };
    match fill(session, cfg, body, &mut p).await {
        Ok(()) => Ok(p.assemble()),
        Err(r) => {
            *partial = Some(p);
            Err(r)
        }
    }
}

/// Asks for every missing chunk of `p`, in windows of [`FollowerConfig::chunk_window`]
/// queries in flight, each chunk up to `1 + chunk_retries` times.
async fn fill(
    session: &zenoh::Session,
    cfg: &FollowerConfig,
    body: &ManifestBody,
    p: &mut Partial,
) -> Result<(), Refusal> {
    let n = body.chunk_count();
    let window = cfg.chunk_window.max(1);
    let mut tries = vec![0u32; n as usize];
    loop {
        let missing = p.missing();
        if missing.is_empty() {
            return Ok(());
        }
        let mut failed: Vec<(u64, String)> = Vec::new();
        for group in missing.chunks(window) {
            // Send every query of the window first (resolving `get` only sends it), then
            // collect the replies in order.
            let mut pending = Vec::with_capacity(group.len());
            for &i in group {
                let key = keys::artifact_chunk(&body.artifact_sha256, i);
                match session.get(key).timeout(cfg.chunk_timeout).await {
                    Ok(r) => pending.push((i, Some(r))),
                    Err(e) => {
                        failed.push((i, format!("query not sent: {e}")));
                        pending.push((i, None));
                    }
                }
            }
            for (i, replies) in pending {
                let Some(replies) = replies else { continue };
                match chunk_reply(body, i, p, replies).await? {
                    ChunkReply::Whole(bytes) => p.chunks[i as usize] = Some(bytes),
                    ChunkReply::Missing(why) => failed.push((i, why)),
                }
            }
        }
        for (i, why) in &failed {
            let t = &mut tries[*i as usize];
            *t += 1;
            if *t > cfg.chunk_retries {
                return Err(Refusal::Fetch(format!(
                    "chunk {i} of {n}: {why}, {t} tries of {:?} each; {} of {} bytes kept for \
                     the next try",
                    cfg.chunk_timeout,
                    p.bytes_held(),
                    body.artifact_size
                )));
            }
        }
        if !failed.is_empty() {
            tracing::debug!(
                sha256 = %body.artifact_sha256,
                chunks_missing = failed.len(),
                bytes_kept = p.bytes_held(),
                "chunks without a reply: asking again"
            );
            tokio::time::sleep(cfg.chunk_retry_wait).await;
        }
    }
}

/// The reply to chunk `i`, cut off at the length the signed size and chunk size allow.
async fn chunk_reply(
    body: &ManifestBody,
    i: u64,
    p: &Partial,
    replies: zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>,
) -> Result<ChunkReply, Refusal> {
    let expected = body
        .chunk_size
        .min(body.artifact_size - i * body.chunk_size);
    let reply = match replies.recv_async().await {
        Ok(r) => r,
        Err(_) => return Ok(ChunkReply::Missing("no reply".into())),
    };
    let sample = match reply.into_result() {
        Ok(s) => s,
        Err(e) => {
            let why = e.payload().try_to_string().map_or_else(
                |_| "an error reply".to_string(),
                |s| format!("error reply: {s}"),
            );
            return Ok(ChunkReply::Missing(why));
        }
    };
    let payload = sample.payload();
    let len = payload.len() as u64;
    if len > expected {
        return Err(Refusal::Oversized {
            chunk: i,
            got: len,
            expected,
        });
    }
    if len < expected {
        return Err(Refusal::Truncated {
            expected: body.artifact_size,
            got: p.bytes_held() + len,
        });
    }
    Ok(ChunkReply::Whole(payload.to_bytes().into_owned()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body(size: u64, chunk: u64) -> ManifestBody {
        ManifestBody {
            artifact_size: size,
            chunk_size: chunk,
            artifact_sha256: "ab".repeat(32),
            ..crate::manifest::tests::body()
        }
    }

    #[test]
    fn a_partial_keeps_its_chunks_for_the_same_artifact_only() {
        let b = body(10, 4);
        let mut p = Partial::new(&b);
        assert_eq!(p.missing(), vec![0, 1, 2]);
        p.chunks[0] = Some(vec![1; 4]);
        p.chunks[2] = Some(vec![3; 2]);
        assert_eq!((p.chunks_held(), p.bytes_held()), (2, 6));
        assert_eq!(p.missing(), vec![1]);
        assert!(p.is_of(&b));
        // Another artifact, or the same cut another way: nothing is kept.
        assert!(!p.is_of(&body(10, 5)));
        assert!(!p.is_of(&ManifestBody {
            artifact_sha256: "cd".repeat(32),
            ..b.clone()
        }));
        p.chunks[1] = Some(vec![2; 4]);
        assert_eq!(
            p.assemble(),
            [[1u8; 4].as_slice(), &[2; 4], &[3; 2]].concat()
        );
    }

    use std::collections::HashMap;
    use std::sync::{Arc, Mutex};
    use zenoh::Wait;

    /// A real Zenoh session on loopback serving `artifact` in chunks of `chunk`, leaving
    /// unanswered the first `silent(i)` queries for chunk `i`; counts the queries per chunk.
    struct Serving {
        _session: zenoh::Session,
        _queryable: zenoh::query::Queryable<()>,
        asked: Arc<Mutex<HashMap<u64, u32>>>,
        ep: String,
    }

    fn serve(artifact: Vec<u8>, chunk: usize, silent: fn(u64) -> u32) -> Serving {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .expect("bind")
            .local_addr()
            .expect("addr")
            .port();
        let ep = format!("tcp/127.0.0.1:{port}");
        let cfg = skylane_zenoh::ZenohSettings {
            listen: vec![ep.clone()],
            ..Default::default()
        }
        .build()
        .expect("cfg");
        let session = zenoh::open(cfg).wait().expect("zenoh");
        let asked = Arc::new(Mutex::new(HashMap::<u64, u32>::new()));
        let a2 = asked.clone();
        let queryable = session
            .declare_queryable(keys::ARTIFACT_ALL)
            .callback(move |q| {
                let Some(i) = q
                    .key_expr()
                    .as_str()
                    .rsplit('/')
                    .next()
                    .and_then(|s| s.parse::<u64>().ok())
                else {
                    return;
                };
                let n = {
                    let mut m = a2.lock().expect("lock");
                    let n = m.entry(i).or_default();
                    *n += 1;
                    *n
                };
                if n <= silent(i) {
                    return; // dropped unanswered: the query ends without a reply
                }
                let from = i as usize * chunk;
                if from >= artifact.len() {
                    q.reply_err("no such chunk").wait().expect("reply");
                    return;
                }
                let bytes = artifact[from..(from + chunk).min(artifact.len())].to_vec();
                q.reply(q.key_expr().clone(), bytes).wait().expect("reply");
            })
            .wait()
            .expect("queryable");
        Serving {
            _session: session,
            _queryable: queryable,
            asked,
            ep,
        }
    }

    fn client(ep: &str) -> zenoh::Session {
        let cfg = skylane_zenoh::ZenohSettings {
            connect: vec![ep.to_string()],
            ..Default::default()
        }
        .build()
        .expect("cfg");
        let s = zenoh::open(cfg).wait().expect("zenoh");
        // Until the server's queryable is reachable (an error reply for a chunk past the
        // end), so that every query of the test reaches it.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        loop {
            let replies = s
                .get(keys::artifact_chunk(&"ab".repeat(32), 1 << 20))
                .timeout(std::time::Duration::from_millis(500))
                .wait()
                .expect("get");
            if replies.recv().is_ok() {
                return s;
            }
            assert!(std::time::Instant::now() < deadline, "no queryable");
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }

    fn cfg(retries: u32) -> FollowerConfig {
        let key = ed25519_dalek::SigningKey::from_bytes(&[9u8; 32]).verifying_key();
        let mut c = FollowerConfig::new("r", key, "aa".repeat(32), "/nonexistent");
        c.chunk_timeout = std::time::Duration::from_secs(2);
        c.chunk_retry_wait = std::time::Duration::from_millis(10);
        c.chunk_window = 2;
        c.chunk_retries = retries;
        c
    }

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .expect("rt")
    }

    #[test]
    fn a_chunk_without_a_reply_is_asked_again_and_the_rest_is_not() {
        let artifact: Vec<u8> = (0..1000u32).map(|i| (i % 251) as u8).collect();
        // Chunk 2 of 4 goes unanswered twice.
        let srv = serve(artifact.clone(), 300, |i| if i == 2 { 2 } else { 0 });
        let b = body(1000, 300);
        let rt = rt();
        let got = rt.block_on(async {
            let s = client(&srv.ep);
            let mut partial = None;
            let r = fetch_artifact(&s, &cfg(2), &b, &mut partial).await;
            assert!(partial.is_none());
            r
        });
        assert_eq!(got.expect("fetched"), artifact);
        let asked = srv.asked.lock().expect("lock").clone();
        assert_eq!(asked[&2], 3, "{asked:?}");
        for i in [0, 1, 3] {
            assert_eq!(asked[&i], 1, "chunk {i} asked once: {asked:?}");
        }
    }

    #[test]
    fn a_fetch_out_of_tries_keeps_its_chunks_and_the_next_asks_only_for_the_rest() {
        let artifact: Vec<u8> = (0..1000u32).map(|i| (i % 253) as u8).collect();
        // Chunk 1 goes unanswered three times: the first fetch (1 retry) runs out of tries.
        let srv = serve(artifact.clone(), 300, |i| if i == 1 { 2 } else { 0 });
        let b = body(1000, 300);
        let rt = rt();
        rt.block_on(async {
            let s = client(&srv.ep);
            let mut partial = None;
            let e = fetch_artifact(&s, &cfg(1), &b, &mut partial)
                .await
                .expect_err("out of tries");
            assert!(
                matches!(&e, Refusal::Fetch(m) if m.contains("chunk 1 of 4") && m.contains("700 of 1000 bytes kept")),
                "{e}"
            );
            let p = partial.as_ref().expect("kept");
            assert_eq!((p.chunks_held(), p.bytes_held()), (3, 700));
            let got = fetch_artifact(&s, &cfg(1), &b, &mut partial)
                .await
                .expect("resumed");
            assert_eq!(got, artifact);
            assert!(partial.is_none());
        });
        let asked = srv.asked.lock().expect("lock").clone();
        assert_eq!(asked[&1], 3, "{asked:?}");
        for i in [0, 2, 3] {
            assert_eq!(asked[&i], 1, "chunk {i} not asked again: {asked:?}");
        }
    }
}
