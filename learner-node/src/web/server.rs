//! The operator page's HTTP server: hyper on a small private tokio runtime,
//! with the limits a hostile or unlucky client runs into, and the page's
//! synchronous handler run on blocking threads under `catch_unwind`.
//!
//! Why not tiny_http 0.12 (what the page used before): it discards an unread
//! body with `vec![0; Content-Length]` when a request is dropped, whatever the
//! handler did (a huge declared length aborts the process), waits on that
//! drain with no timeout, reads header lines with no length cap and starts a
//! thread per connection. None of that can be fixed through its API.
//!
//! What a client gets here instead:
//! - a header (request line included) over [`Limits::max_header_bytes`]: 431;
//! - a declared body over [`Limits::max_body_bytes`]: 413 before a byte of it
//!   is read, then the connection is closed; a chunked body is counted as it
//!   arrives and refused the same way;
//! - a header not complete within [`Limits::header_timeout`] (also how long an
//!   idle keep-alive connection is kept), a body not complete within
//!   [`Limits::body_timeout`]: the connection is closed (408 for the body);
//! - a response not taken within [`Limits::write_timeout`]: the connection is closed;
//! - more than [`Limits::max_connections`] connections, or more than
//!   [`Limits::max_connections_per_client`] from one address: 503 and closed,
//!   so one LAN host cannot lock the operator out;
//! - after [`Limits::max_requests_per_connection`] requests the connection closes.
//!
//! Idle connections cost a little memory, never a thread: the page keeps
//! answering while they wait for their timeout.

use std::collections::HashMap;
use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::task::{Context, Poll};
use std::time::Duration;

use bytes::Bytes;
use http_body_util::{BodyExt, Full, Limited};
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;

/// The server's limits. The defaults suit one operator's page on a LAN.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Request line plus headers, bytes.
    pub max_header_bytes: usize,
    /// Request body, bytes (an answer is about 100).
    pub max_body_bytes: usize,
    /// Time for a whole request header to arrive; also the keep-alive idle time.
    pub header_timeout: Duration,
    /// Time for a whole request body to arrive.
    pub body_timeout: Duration,
    /// Time a client may leave a response unread before the connection is closed.
    pub write_timeout: Duration,
    /// Open connections in all.
    pub max_connections: usize,
    /// Open connections from one client address.
    pub max_connections_per_client: usize,
    /// Requests served on one keep-alive connection before it is closed.
    pub max_requests_per_connection: usize,
    /// Threads running the handler (renders run on rayon inside each).
    pub workers: usize,
    /// Refused connections being told why at once (each holds its socket
    /// up to a second to read what it sent); beyond it a refused
    /// connection is closed at once, untold, so a flood of connections
    /// holds no more descriptors than this.
    pub max_refusing: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_header_bytes: 16 * 1024,
            max_body_bytes: 64 * 1024,
            header_timeout: Duration::from_secs(10),
            body_timeout: Duration::from_secs(10),
            write_timeout: Duration::from_secs(10),
            max_connections: 256,
            max_connections_per_client: 96,
            max_requests_per_connection: 1000,
            workers: 4,
            max_refusing: 32,
        }
    }
}

/// A request, read whole (its body within [`Limits::max_body_bytes`]).
#[derive(Debug, Clone)]
pub struct Request {
    pub method: String,
    /// Path and query, as sent (`/api/render?pair=…`).
    pub target: String,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
    pub peer: IpAddr,
}

impl Request {
    /// The first value of a header, by case-insensitive name.
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }

    /// The path without the query.
    pub fn path(&self) -> &str {
        self.target.split('?').next().unwrap_or("")
    }
}

/// A whole response.
#[derive(Debug, Clone, PartialEq)]
pub struct Response {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Response {
    pub fn new(status: u16, content_type: &str, body: impl Into<Vec<u8>>) -> Self {
        Self {
            status,
            headers: vec![("Content-Type".into(), content_type.into())],
            body: body.into(),
        }
    }

    /// `{"error": message}` with `status`.
    pub fn error(status: u16, message: impl Into<String>) -> Self {
        Self::new(
            status,
            "application/json",
            serde_json::json!({ "error": message.into() }).to_string(),
        )
    }

    pub fn with_header(mut self, name: &str, value: &str) -> Self {
        self.headers.push((name.into(), value.into()));
        self
    }
}

/// What the server runs for each request, on a blocking thread.
pub trait Handler: Send + Sync + 'static {
    fn handle(&self, req: &Request) -> Response;
    /// The answer to a request whose [`Handler::handle`] panicked (`message`
    /// is the panic's): the handler knows what was in flight.
    fn panicked(&self, req: &Request, message: &str) -> Response {
        let _ = req;
        Response::error(500, format!("the server failed on this request: {message}"))
    }
}

struct Shared {
    limits: Limits,
    /// Headers on every response, the server's own refusals included.
    always: Vec<(String, String)>,
    handler: Arc<dyn Handler>,
    open: Mutex<Open>,
    /// Refusals being told why now ([`Limits::max_refusing`]).
    refusing: AtomicUsize,
    /// Connections refused so far (the log names the first ten, then every hundredth).
    refused: AtomicUsize,
}

#[derive(Default)]
struct Open {
    total: usize,
    per_client: HashMap<IpAddr, usize>,
}

/// One admitted connection; leaving frees its place.
struct Admitted {
    shared: Arc<Shared>,
    ip: IpAddr,
}

impl Drop for Admitted {
    fn drop(&mut self) {
        // Counters only: a panic elsewhere cannot leave them half-updated, so a poisoned lock is safe to use.
        let mut open = self
            .shared
            .open
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        open.total = open.total.saturating_sub(1);
        if let Some(n) = open.per_client.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                open.per_client.remove(&self.ip);
            }
        }
    }
}

impl Shared {
    fn admit(self: &Arc<Self>, ip: IpAddr) -> Result<Admitted, String> {
        let mut open = self.open.lock().unwrap_or_else(PoisonError::into_inner);
        let mine = open.per_client.get(&ip).copied().unwrap_or(0);
        if open.total >= self.limits.max_connections {
            return Err(format!(
                "the page has {} connections open, its limit; try again in a few seconds",
                open.total
            ));
        }
        if mine >= self.limits.max_connections_per_client {
            return Err(format!(
                "{ip} has {mine} connections open, the limit for one client; close some and try again"
            ));
        }
        open.total += 1;
        *open.per_client.entry(ip).or_insert(0) += 1;
        Ok(Admitted {
            shared: self.clone(),
            ip,
        })
    }

    fn finish(&self, resp: Response, close: bool) -> hyper::Response<Full<Bytes>> {
        let mut out = hyper::Response::new(Full::new(Bytes::from(resp.body)));
        *out.status_mut() = hyper::StatusCode::from_u16(resp.status)
            .unwrap_or(hyper::StatusCode::INTERNAL_SERVER_ERROR);
        let headers = out.headers_mut();
        for (name, value) in self.always.iter().chain(resp.headers.iter()) {
            match (
                hyper::header::HeaderName::from_bytes(name.as_bytes()),
                hyper::header::HeaderValue::from_str(value),
            ) {
                (Ok(n), Ok(v)) => {
                    // The handler's value wins over the server's default of the same name.
                    headers.insert(n, v);
                }
                _ => {
                    tracing::warn!(header = %name, "a response header that is not valid HTTP was left out")
                }
            }
        }
        if close {
            headers.insert(
                hyper::header::CONNECTION,
                hyper::header::HeaderValue::from_static("close"),
            );
        }
        out
    }

    async fn serve(
        self: Arc<Self>,
        req: hyper::Request<Incoming>,
        peer: IpAddr,
        nth: usize,
    ) -> hyper::Response<Full<Bytes>> {
        let last = nth + 1 >= self.limits.max_requests_per_connection;
        let max = self.limits.max_body_bytes;
        let declared = req
            .headers()
            .get(hyper::header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.trim().parse::<u64>().ok());
        if let Some(n) = declared.filter(|n| *n > max as u64) {
            // Refused before a byte of it is read; the connection closes, so nothing is drained.
            return self.finish(
                Response::error(
                    413,
                    format!("the request body ({n} bytes) is over the page's limit of {max} bytes"),
                ),
                true,
            );
        }
        let (parts, body) = req.into_parts();
        let body =
            match tokio::time::timeout(self.limits.body_timeout, Limited::new(body, max).collect())
                .await
            {
                Err(_) => {
                    let s = self.limits.body_timeout.as_secs_f64();
                    return self.finish(
                        Response::error(
                            408,
                            format!("the request body did not arrive within {s:.0} s"),
                        ),
                        true,
                    );
                }
                Ok(Err(e)) if e.is::<http_body_util::LengthLimitError>() => {
                    return self.finish(
                        Response::error(
                            413,
                            format!("the request body is over the page's limit of {max} bytes"),
                        ),
                        true,
                    )
                }
                Ok(Err(e)) => {
                    return self.finish(
                        Response::error(400, format!("the request body could not be read: {e}")),
                        true,
                    )
                }
                Ok(Ok(c)) => c.to_bytes().to_vec(),
            };
        let request = Request {
            method: parts.method.as_str().to_string(),
            target: parts
                .uri
                .path_and_query()
                .map(|p| p.as_str().to_string())
                .unwrap_or_else(|| "/".into()),
            headers: parts
                .headers
                .iter()
                .map(|(n, v)| {
                    (
                        n.as_str().to_string(),
                        String::from_utf8_lossy(v.as_bytes()).into_owned(),
                    )
                })
                .collect(),
            body,
            peer,
        };
        let handler = self.handler.clone();
        let resp = tokio::task::spawn_blocking(move || run_handler(&*handler, &request))
            .await
            .unwrap_or_else(|e| {
                Response::error(500, format!("the server failed on this request: {e}"))
            });
        self.finish(resp, last)
    }
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".into())
}

/// The handler under `catch_unwind`: a panic becomes the handler's own 500,
/// and the thread goes on serving.
fn run_handler(handler: &dyn Handler, req: &Request) -> Response {
    match catch_unwind(AssertUnwindSafe(|| handler.handle(req))) {
        Ok(r) => r,
        Err(p) => {
            let message = panic_message(&*p);
            tracing::error!(method = %req.method, path = %req.path(), panic = %message, "a request failed with a panic; the page goes on serving");
            catch_unwind(AssertUnwindSafe(|| handler.panicked(req, &message))).unwrap_or_else(
                |_| Response::error(500, format!("the server failed on this request: {message}")),
            )
        }
    }
}

/// A TCP stream whose writes fail after [`Limits::write_timeout`] without progress.
struct WriteDeadline {
    inner: TcpStream,
    timeout: Duration,
    stalled: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl WriteDeadline {
    fn progress<T>(&mut self, cx: &mut Context<'_>, r: Poll<io::Result<T>>) -> Poll<io::Result<T>> {
        match r {
            Poll::Ready(r) => {
                self.stalled = None;
                Poll::Ready(r)
            }
            Poll::Pending => {
                let timeout = self.timeout;
                let sleep = self
                    .stalled
                    .get_or_insert_with(|| Box::pin(tokio::time::sleep(timeout)));
                match sleep.as_mut().poll(cx) {
                    Poll::Ready(()) => Poll::Ready(Err(io::Error::new(
                        io::ErrorKind::TimedOut,
                        format!(
                            "the client took no response bytes for {:.0} s",
                            timeout.as_secs_f64()
                        ),
                    ))),
                    Poll::Pending => Poll::Pending,
                }
            }
        }
    }
}

impl AsyncRead for WriteDeadline {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for WriteDeadline {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let r = Pin::new(&mut self.inner).poll_write(cx, buf);
        self.progress(cx, r)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let r = Pin::new(&mut self.inner).poll_write_vectored(cx, bufs);
        self.progress(cx, r)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        let r = Pin::new(&mut self.inner).poll_flush(cx);
        self.progress(cx, r)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

async fn accept(listener: tokio::net::TcpListener, shared: Arc<Shared>) {
    loop {
        let (stream, peer) = match listener.accept().await {
            Ok(x) => x,
            Err(e) => {
                // Out of file descriptors, mostly: wait for connections to close instead of spinning.
                tracing::warn!(error = %e, "the operator page could not accept a connection; retrying in 100 ms");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let admitted = match shared.admit(peer.ip()) {
            Ok(a) => a,
            Err(why) => {
                let n = shared.refused.fetch_add(1, Ordering::Relaxed) + 1;
                let told =
                    shared.refusing.fetch_add(1, Ordering::AcqRel) < shared.limits.max_refusing;
                if n <= 10 || n.is_multiple_of(100) {
                    tracing::warn!(reason = %why, refused = n, "a connection to the operator page was refused{}", if told { "" } else { " and closed at once (too many refusals at a time)" });
                }
                if told {
                    let shared = shared.clone();
                    tokio::spawn(async move {
                        refuse(shared.always.clone(), stream, why).await;
                        shared.refusing.fetch_sub(1, Ordering::AcqRel);
                    });
                } else {
                    shared.refusing.fetch_sub(1, Ordering::AcqRel);
                    drop(stream);
                }
                continue;
            }
        };
        let _ = stream.set_nodelay(true);
        let shared = shared.clone();
        tokio::spawn(async move {
            let _admitted = admitted;
            let io = TokioIo::new(WriteDeadline {
                inner: stream,
                timeout: shared.limits.write_timeout,
                stalled: None,
            });
            let served = Arc::new(AtomicUsize::new(0));
            let svc = {
                let shared = shared.clone();
                hyper::service::service_fn(move |req| {
                    let nth = served.fetch_add(1, Ordering::Relaxed);
                    let shared = shared.clone();
                    async move { Ok::<_, Infallible>(shared.serve(req, peer.ip(), nth).await) }
                })
            };
            let conn = hyper::server::conn::http1::Builder::new()
                .timer(TokioTimer::new())
                // Header names as clients that compare them case-sensitively expect.
                .title_case_headers(true)
                .header_read_timeout(shared.limits.header_timeout)
                .max_header_size(shared.limits.max_header_bytes)
                .max_headers(64)
                .serve_connection(io, svc);
            if let Err(e) = conn.await {
                tracing::debug!(peer = %peer, error = %e, "an operator page connection ended with an error");
            }
        });
    }
}

/// 503 to a connection over the limits, then closed. The request it may have
/// sent is read and dropped for up to a second first: closing a socket with
/// unread data resets it, and the client would lose the explanation.
async fn refuse(always: Vec<(String, String)>, stream: TcpStream, why: String) {
    let body = serde_json::json!({ "error": why }).to_string();
    let mut head = format!(
        "HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\nRetry-After: 5\r\n",
        body.len()
    );
    for (n, v) in &always {
        head.push_str(&format!("{n}: {v}\r\n"));
    }
    head.push_str("\r\n");
    head.push_str(&body);
    // Short enough to fit the socket buffer at once.
    let _ = stream.try_write(head.as_bytes());
    {
        use std::os::fd::AsRawFd;
        // SAFETY: shutdown(2) on a descriptor this stream owns and keeps open.
        unsafe { libc::shutdown(stream.as_raw_fd(), libc::SHUT_WR) };
    }
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        let mut buf = [0u8; 4096];
        let mut read = 0;
        while read < 64 * 1024 && stream.readable().await.is_ok() {
            match stream.try_read(&mut buf) {
                Ok(0) => break,
                Ok(n) => read += n,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => continue,
                Err(_) => break,
            }
        }
    })
    .await;
}

/// The running server; dropping it stops it.
pub struct HttpServer {
    addr: SocketAddr,
    runtime: Option<tokio::runtime::Runtime>,
}

impl HttpServer {
    /// Serves `handler` on `std_listener` under `limits`, with `always` on every response.
    pub fn serve(
        std_listener: std::net::TcpListener,
        limits: Limits,
        always: Vec<(String, String)>,
        handler: Arc<dyn Handler>,
    ) -> io::Result<Self> {
        std_listener.set_nonblocking(true)?;
        let local = std_listener.local_addr()?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .max_blocking_threads(limits.workers.max(1))
            .thread_name("operator-page")
            .enable_io()
            .enable_time()
            .build()?;
        let listener = {
            let _in = runtime.enter();
            tokio::net::TcpListener::from_std(std_listener)?
        };
        let shared = Arc::new(Shared {
            limits,
            always,
            handler,
            open: Mutex::new(Open::default()),
            refusing: AtomicUsize::new(0),
            refused: AtomicUsize::new(0),
        });
        runtime.spawn(accept(listener, shared));
        Ok(Self {
            addr: local,
            runtime: Some(runtime),
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops accepting, closes every connection and waits (up to 5 s) for
    /// requests being handled.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_timeout(Duration::from_secs(5));
        }
    }
}

impl Drop for HttpServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};
    use std::net::TcpStream as Std;

    struct Echo;
    impl Handler for Echo {
        fn handle(&self, req: &Request) -> Response {
            if req.path() == "/panic" {
                panic!("on purpose");
            }
            if req.path() == "/big" {
                return Response::new(200, "application/octet-stream", vec![7u8; BIG]);
            }
            Response::new(
                200,
                "text/plain",
                format!("{} {} {}", req.method, req.target, req.body.len()),
            )
        }
        fn panicked(&self, _: &Request, message: &str) -> Response {
            Response::error(500, format!("NOT done: {message}"))
        }
    }

    const BIG: usize = 64 << 20;

    fn server(limits: Limits) -> HttpServer {
        HttpServer::serve(
            std::net::TcpListener::bind("127.0.0.1:0").unwrap(),
            limits,
            vec![("X-Content-Type-Options".into(), "nosniff".into())],
            Arc::new(Echo),
        )
        .unwrap()
    }

    fn exchange(port: u16, raw: &[u8]) -> String {
        let mut s = Std::connect(("127.0.0.1", port)).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        s.write_all(raw).unwrap();
        let mut out = Vec::new();
        let _ = s.read_to_end(&mut out);
        String::from_utf8_lossy(&out).into_owned()
    }

    #[test]
    fn a_panicking_request_gets_the_handlers_500_and_the_threads_go_on_serving() {
        let s = server(Limits {
            workers: 1,
            ..Limits::default()
        });
        let port = s.local_addr().port();
        for _ in 0..3 {
            let r = exchange(
                port,
                b"GET /panic HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
            );
            assert!(r.starts_with("HTTP/1.1 500"), "{r}");
            assert!(r.contains("NOT done: on purpose"), "{r}");
            assert!(
                r.to_ascii_lowercase()
                    .contains("x-content-type-options: nosniff"),
                "{r}"
            );
        }
        let r = exchange(
            port,
            b"GET /ok HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        );
        assert!(
            r.starts_with("HTTP/1.1 200") && r.ends_with("GET /ok 0"),
            "{r}"
        );
        s.stop();
    }

    #[test]
    fn oversized_bodies_and_headers_are_refused_before_they_are_read() {
        let s = server(Limits::default());
        let port = s.local_addr().port();
        let r = exchange(
            port,
            b"POST /a HTTP/1.1\r\nHost: x\r\nContent-Length: 9223372036854775807\r\n\r\n",
        );
        assert!(r.starts_with("HTTP/1.1 413"), "{r}");
        assert!(r.contains("over the page's limit of 65536 bytes"), "{r}");
        // Chunked: counted as it arrives.
        let mut chunked =
            b"POST /a HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n".to_vec();
        for _ in 0..20 {
            chunked.extend_from_slice(b"1000\r\n");
            chunked.extend(std::iter::repeat_n(b'x', 4096));
            chunked.extend_from_slice(b"\r\n");
        }
        chunked.extend_from_slice(b"0\r\n\r\n");
        assert!(exchange(port, &chunked).starts_with("HTTP/1.1 413"));
        let long = format!(
            "GET /a HTTP/1.1\r\nHost: x\r\nX-Long: {}\r\n\r\n",
            "y".repeat(20_000)
        );
        assert!(exchange(port, long.as_bytes()).starts_with("HTTP/1.1 431"));
        // A body within the limit is read whole.
        let r = exchange(
            port,
            b"POST /a HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\nConnection: close\r\n\r\nhello",
        );
        assert!(r.ends_with("POST /a 5"), "{r}");
        s.stop();
    }

    #[test]
    fn refusals_beyond_their_cap_are_closed_at_once_and_the_page_still_answers() {
        let s = server(Limits {
            max_connections_per_client: 1,
            max_refusing: 4,
            ..Limits::default()
        });
        let port = s.local_addr().port();
        let idle = Std::connect(("127.0.0.1", port)).unwrap();
        // Once the server holds it, every other connection is refused.
        let until = std::time::Instant::now() + Duration::from_secs(5);
        while !exchange(port, b"GET /a HTTP/1.1\r\nHost: x\r\n\r\n").starts_with("HTTP/1.1 503") {
            assert!(
                std::time::Instant::now() < until,
                "the idle connection was never counted"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        // Twenty at once that send nothing and stay open: each told one
        // holds its socket up to a second, so only the cap's worth are told.
        let flood: Vec<Std> = (0..20)
            .map(|_| Std::connect(("127.0.0.1", port)).unwrap())
            .collect();
        let (mut told, mut closed) = (0, 0);
        for mut c in flood {
            c.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
            let mut got = vec![];
            let _ = c.read_to_end(&mut got);
            if got.starts_with(b"HTTP/1.1 503") {
                told += 1;
            } else if got.is_empty() {
                closed += 1;
            }
        }
        assert!(
            (1..=8).contains(&told) && closed >= 12,
            "told {told}, closed untold {closed}"
        );
        drop(idle);
        std::thread::sleep(Duration::from_millis(300));
        let r = exchange(
            port,
            b"GET /a HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        );
        assert!(r.starts_with("HTTP/1.1 200"), "{r}");
        s.stop();
    }

    #[test]
    fn slow_clients_time_out_and_connections_over_the_limit_get_503() {
        let s = server(Limits {
            header_timeout: Duration::from_millis(300),
            body_timeout: Duration::from_millis(300),
            max_connections_per_client: 3,
            ..Limits::default()
        });
        let port = s.local_addr().port();
        // A header that never ends is closed after the header timeout.
        let t = std::time::Instant::now();
        let r = exchange(port, b"GET /a HTTP/1.1\r\nHost: x\r\n");
        assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
        assert!(!r.contains("200 OK"), "{r}");
        // A body that never arrives: 408.
        let r = exchange(
            port,
            b"POST /a HTTP/1.1\r\nHost: x\r\nContent-Length: 10\r\n\r\nab",
        );
        assert!(r.starts_with("HTTP/1.1 408"), "{r}");
        // Three idle connections are the limit for one address; the fourth is told why.
        let idle: Vec<Std> = (0..3)
            .map(|_| Std::connect(("127.0.0.1", port)).unwrap())
            .collect();
        // The server counts them once it has accepted them, which a loaded
        // machine may take a while to do: ask until it has (or 5 s pass).
        let until = std::time::Instant::now() + Duration::from_secs(5);
        let r = loop {
            let r = exchange(port, b"GET /a HTTP/1.1\r\nHost: x\r\n\r\n");
            if r.starts_with("HTTP/1.1 503") || std::time::Instant::now() > until {
                break r;
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        assert!(
            r.starts_with("HTTP/1.1 503") && r.contains("limit for one client"),
            "{r}"
        );
        drop(idle);
        // Their places are freed when they time out or close.
        std::thread::sleep(Duration::from_millis(500));
        let r = exchange(
            port,
            b"GET /a HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        );
        assert!(r.starts_with("HTTP/1.1 200"), "{r}");
        s.stop();
    }

    #[test]
    fn a_client_that_does_not_read_its_response_is_cut_off_after_the_write_timeout() {
        let s = server(Limits {
            write_timeout: Duration::from_millis(300),
            ..Limits::default()
        });
        let port = s.local_addr().port();
        let mut c = Std::connect(("127.0.0.1", port)).unwrap();
        c.write_all(b"GET /big HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            .unwrap();
        // Socket buffers take a few MB; the rest of the 64 MB waits for a reader that never comes.
        std::thread::sleep(Duration::from_millis(1500));
        c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut got = 0usize;
        let mut buf = vec![0u8; 1 << 20];
        loop {
            match c.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => got += n,
            }
        }
        assert!(
            got < BIG / 2,
            "{got} bytes arrived: the stalled write was not cut off"
        );
        let r = exchange(
            port,
            b"GET /ok HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        );
        assert!(r.starts_with("HTTP/1.1 200"), "{r}");
        s.stop();
    }

    #[test]
    fn a_keep_alive_connection_closes_after_its_request_limit() {
        let s = server(Limits {
            max_requests_per_connection: 2,
            ..Limits::default()
        });
        let port = s.local_addr().port();
        let one = b"GET /n HTTP/1.1\r\nHost: x\r\n\r\n";
        let r = exchange(port, &[&one[..], &one[..], &one[..]].concat());
        assert_eq!(r.matches("HTTP/1.1 200").count(), 2, "{r}");
        assert!(r.to_ascii_lowercase().contains("connection: close"), "{r}");
        s.stop();
    }
}
