//! The accept loop and what each connection may hold (docs/service.md, "Slow and abusive
//! clients"): HTTP/1.1 over hyper with a timer, so that a request head must arrive within
//! `--header-timeout` (which also closes a keep-alive connection idle that long), heads over
//! [`MAX_HEADER_BYTES`] answer 431, and at most `--max-connections` are open at once. When all
//! are taken, the connection idle the longest is closed to make room (its client reconnects);
//! when none is idle, the newcomer gets a 503 written by hand and is closed. On shutdown the
//! listener closes first, then every connection finishes its request in flight and closes.

use std::collections::HashMap;
use std::convert::Infallible;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::Router;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Notify, Semaphore};
use tower_service::Service;

use crate::metrics::Metrics;

/// Largest request head (start line and headers) in bytes; larger heads answer 431.
pub const MAX_HEADER_BYTES: usize = 64 << 10;

/// How long a newcomer waits for the room an evicted idle connection leaves.
const EVICTION_WAIT: Duration = Duration::from_secs(1);

/// How long an evicted connection with no request in flight may take to close by itself.
const EVICTION_GRACE: Duration = Duration::from_millis(500);

/// Newcomers waiting for room at once; more are refused at once.
const MAX_WAITING: usize = 64;

/// Per-connection limits of a server (`graspmolmo serve --max-connections --header-timeout`).
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Open connections at most (each holds a file descriptor and its buffers).
    pub max_connections: usize,
    /// Time a request head may take to arrive, counted from the end of the previous answer on a
    /// kept-alive connection.
    pub header_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_connections: 512,
            header_timeout: Duration::from_secs(10),
        }
    }
}

/// One open connection, as the accept loop sees it.
struct Conn {
    /// Requests of this connection being answered now.
    busy: AtomicUsize,
    /// Milliseconds since the registry's start at which it last became idle.
    idle_since_ms: AtomicU64,
    /// Asks the connection to finish what it is doing and close.
    close: Notify,
}

/// The open connections, for choosing one to close when all are taken.
struct Registry {
    start: Instant,
    next_id: AtomicU64,
    open: Mutex<HashMap<u64, Arc<Conn>>>,
}

impl Registry {
    fn now_ms(&self) -> u64 {
        self.start.elapsed().as_millis() as u64
    }

    fn add(&self) -> (u64, Arc<Conn>) {
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let conn = Arc::new(Conn {
            busy: AtomicUsize::new(0),
            idle_since_ms: AtomicU64::new(self.now_ms()),
            close: Notify::new(),
        });
        self.lock().insert(id, conn.clone());
        (id, conn)
    }

    fn remove(&self, id: u64) {
        self.lock().remove(&id);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<u64, Arc<Conn>>> {
        // A panic while holding this lock leaves the map consistent (single inserts/removes).
        self.open.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Asks the connection idle the longest to close; false when every connection is busy.
    fn evict_idlest(&self) -> bool {
        let open = self.lock();
        let idlest = open
            .values()
            .filter(|c| c.busy.load(Ordering::Relaxed) == 0)
            .min_by_key(|c| c.idle_since_ms.load(Ordering::Relaxed));
        match idlest {
            Some(c) => {
                // Not idle from now on, so that the next newcomer picks another one.
                c.idle_since_ms.store(u64::MAX, Ordering::Relaxed);
                c.close.notify_one();
                true
            }
            None => false,
        }
    }

    fn close_all(&self) {
        for c in self.lock().values() {
            c.close.notify_one();
        }
    }
}

/// Marks a connection busy while one of its requests is answered.
struct Busy<'a> {
    conn: &'a Conn,
    registry: &'a Registry,
}

impl<'a> Busy<'a> {
    fn new(conn: &'a Conn, registry: &'a Registry) -> Self {
        conn.busy.fetch_add(1, Ordering::Relaxed);
        Self { conn, registry }
    }
}

impl Drop for Busy<'_> {
    fn drop(&mut self) {
        if self.conn.busy.fetch_sub(1, Ordering::Relaxed) == 1 {
            // An evicted connection stays marked (u64::MAX) so it is not picked twice.
            let _ =
                self.conn
                    .idle_since_ms
                    .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |v| {
                        (v != u64::MAX).then(|| self.registry.now_ms())
                    });
        }
    }
}

/// Serves `app` on `listener` until `shutdown` resolves, then waits for every connection to
/// finish its request in flight and close.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: Limits,
    metrics: Arc<Metrics>,
    shutdown: impl std::future::Future<Output = ()>,
) {
    let max = limits.max_connections.max(1);
    let room = Arc::new(Semaphore::new(max));
    let waiting = Arc::new(AtomicUsize::new(0));
    let registry = Arc::new(Registry {
        start: Instant::now(),
        next_id: AtomicU64::new(0),
        open: Mutex::new(HashMap::new()),
    });
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout)
        .max_header_size(MAX_HEADER_BYTES)
        .max_buf_size(MAX_HEADER_BYTES.max(8192) * 2);
    let http = Arc::new(http);
    tokio::pin!(shutdown);
    loop {
        let (stream, _peer) = tokio::select! {
            _ = &mut shutdown => break,
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    if !is_connection_error(&e) {
                        // Out of file descriptors (EMFILE) and the like: let the open
                        // connections finish or time out instead of spinning.
                        tracing::warn!("accept failed: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                    continue;
                }
            },
        };
        let permit = room.clone().try_acquire_owned().ok();
        let (room, waiting, registry, metrics) = (
            room.clone(),
            waiting.clone(),
            registry.clone(),
            metrics.clone(),
        );
        let app = app.clone();
        let http = http.clone();
        tokio::spawn(async move {
            let permit = match permit {
                Some(p) => p,
                None => {
                    let admitted = if waiting.fetch_add(1, Ordering::Relaxed) < MAX_WAITING
                        && registry.evict_idlest()
                    {
                        tokio::time::timeout(EVICTION_WAIT, room.acquire_owned())
                            .await
                            .ok()
                            .and_then(Result::ok)
                    } else {
                        None
                    };
                    waiting.fetch_sub(1, Ordering::Relaxed);
                    match admitted {
                        Some(p) => {
                            metrics.connection_closed("evicted");
                            p
                        }
                        None => {
                            metrics.connection_closed("refused");
                            refuse(stream, max).await;
                            return;
                        }
                    }
                }
            };
            metrics.connections.inc();
            let (id, conn) = registry.add();
            serve_connection(&http, stream, app, &conn, &registry, &metrics).await;
            registry.remove(id);
            metrics.connections.dec();
            drop(permit);
        });
    }
    // No new connections; ask the open ones to finish and close, then wait for them all.
    drop(listener);
    registry.close_all();
    let _ = room.acquire_many(max as u32).await;
}

/// Errors of one connection being accepted, after which the listener is fine.
fn is_connection_error(e: &std::io::Error) -> bool {
    use std::io::ErrorKind::*;
    matches!(
        e.kind(),
        ConnectionRefused | ConnectionAborted | ConnectionReset
    )
}

async fn serve_connection(
    http: &hyper::server::conn::http1::Builder,
    stream: TcpStream,
    app: Router,
    conn: &Conn,
    registry: &Registry,
    metrics: &Metrics,
) {
    let _ = stream.set_nodelay(true);
    let service = hyper::service::service_fn(|req: hyper::Request<Incoming>| {
        let mut app = app.clone();
        let busy = Busy::new(conn, registry);
        async move {
            let resp = app.call(req.map(Body::new)).await;
            drop(busy);
            Ok::<_, Infallible>(resp.unwrap_or_else(|e| match e {}))
        }
    });
    let served = http.serve_connection(TokioIo::new(stream), service);
    tokio::pin!(served);
    let result = tokio::select! {
        r = served.as_mut() => r,
        _ = conn.close.notified() => {
            served.as_mut().graceful_shutdown();
            loop {
                // A connection with a request in flight finishes it; one without (a head still
                // arriving, or idle) gets a moment, then is dropped.
                match tokio::time::timeout(EVICTION_GRACE, served.as_mut()).await {
                    Ok(r) => break r,
                    Err(_) if conn.busy.load(Ordering::Relaxed) == 0 => return,
                    Err(_) => continue,
                }
            }
        }
    };
    if let Err(e) = result {
        if e.is_timeout() {
            metrics.connection_closed("header_timeout");
        } else {
            tracing::debug!("connection ended: {e}");
        }
    }
}

/// Answers 503 on a connection there is no room for, and closes it.
async fn refuse(mut stream: TcpStream, max: usize) {
    let body = format!(
        "{{\"error\":{{\"status\":503,\"message\":\"the server holds its --max-connections ({max}) connections, each with a request in flight; retry later\"}}}}"
    );
    let head = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nretry-after: 1\r\nconnection: close\r\ncontent-length: {}\r\n\r\n",
        body.len()
    );
    let write = async {
        stream.write_all(head.as_bytes()).await?;
        stream.write_all(body.as_bytes()).await?;
        stream.shutdown().await
    };
    let _ = tokio::time::timeout(Duration::from_secs(1), write).await;
}

/// File descriptors kept for everything but client connections (the model's files, the
/// worker's, the blocking pool's, the refusals' own sockets).
const RESERVED_FDS: u64 = 64;

/// `max_connections`, or fewer when the process may not open that many files: raises the soft
/// open-file limit towards the hard one first, and warns when it still falls short.
pub fn fit_open_files(max_connections: usize) -> usize {
    let want = max_connections as u64 + RESERVED_FDS;
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit/setrlimit only read and write the struct passed.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } != 0 {
        return max_connections;
    }
    if lim.rlim_cur < want {
        let raised = libc::rlimit {
            rlim_cur: want.min(lim.rlim_max),
            rlim_max: lim.rlim_max,
        };
        // SAFETY: as above.
        if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &raised) } == 0 {
            lim.rlim_cur = raised.rlim_cur;
        }
    }
    if lim.rlim_cur >= want {
        return max_connections;
    }
    let fit = lim.rlim_cur.saturating_sub(RESERVED_FDS).max(1) as usize;
    tracing::warn!(
        "--max-connections {max_connections} needs {want} open files but the limit is {} (ulimit -n): serving at most {fit} connections",
        lim.rlim_cur
    );
    fit
}
