//! The live view's address, in front of the Foxglove SDK's server: it lets
//! in clients that offer the published ws-protocol spec's subprotocol name.
//!
//! The SDK's server (0.30.3) negotiates only `foxglove.sdk.v1` and
//! `foxglove.sdk.v1.1`, and answers a client offering `foxglove.websocket.v1`
//! (the spec's name, which Lichtblick, older Foxglove Studio builds and every
//! `@foxglove/ws-protocol` client offer) with HTTP 400. `foxglove.sdk.v1` is
//! that protocol under a new name: the same operations, fields and binary
//! frames (Foxglove's stated position, foxglove/discussions 1131), and the SDK
//! has no setting for the name nor a way to hand it an accepted stream. So
//! this layer owns the configured address, reads each connection's HTTP
//! upgrade request, and where the client offers the spec's name and none of
//! the SDK's, names `foxglove.sdk.v1` to the SDK's server (on 127.0.0.1, a
//! port of its own) and `foxglove.websocket.v1` back to the client in the
//! 101 reply; then it only copies bytes both ways. Every other request,
//! including one offering no known name (the SDK's 400 then), goes to the
//! SDK untouched. `Sec-WebSocket-Accept` does not depend on the subprotocol,
//! so the rewritten handshake is a valid one.

use std::io;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// The ws-protocol spec's subprotocol name.
pub const SPEC: &str = "foxglove.websocket.v1";
/// The SDK's name for the same protocol.
const SDK_V1: &str = "foxglove.sdk.v1";
/// The names the SDK's server negotiates itself.
const SDK_NAMES: [&str; 2] = [SDK_V1, "foxglove.sdk.v1.1"];
/// The longest HTTP head read (a browser's upgrade request is under 2 KiB).
const MAX_HEAD: usize = 16 * 1024;
/// How long a connection may take to send its head.
const HEAD_TIMEOUT: Duration = Duration::from_secs(10);
/// Connections served at once; more are closed at once (it is a viewer's port).
const MAX_CLIENTS: usize = 64;

/// Which subprotocol names a client's upgrade request offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Offer {
    /// One the SDK negotiates: passed on as it is.
    Sdk,
    /// Only the spec's name: renamed on the way in and out.
    Spec,
    /// Neither (or no head at all): passed on, the SDK refuses it.
    Neither,
}

/// The `Sec-WebSocket-Protocol` tokens of an HTTP head (lines after the first).
fn protocols(head: &str) -> impl Iterator<Item = &str> {
    head.split("\r\n")
        .skip(1)
        .filter_map(|line| line.split_once(':'))
        .filter(|(name, _)| name.trim().eq_ignore_ascii_case("sec-websocket-protocol"))
        .flat_map(|(_, value)| value.split(','))
        .map(str::trim)
}

fn offer(head: &str) -> Offer {
    if protocols(head).any(|p| SDK_NAMES.contains(&p)) {
        Offer::Sdk
    } else if protocols(head).any(|p| p == SPEC) {
        Offer::Spec
    } else {
        Offer::Neither
    }
}

/// `head` with its `Sec-WebSocket-Protocol` lines replaced by one naming
/// `to`, placed where the first was; a head without one is returned as it is.
fn rename_protocol(head: &str, to: &str) -> String {
    let mut out = String::with_capacity(head.len() + 16);
    let mut named = false;
    for (i, line) in head.split("\r\n").enumerate() {
        let is_protocol = i > 0
            && line.split_once(':').is_some_and(|(name, _)| {
                name.trim().eq_ignore_ascii_case("sec-websocket-protocol")
            });
        if is_protocol {
            if named {
                continue;
            }
            named = true;
            out += "Sec-WebSocket-Protocol: ";
            out += to;
        } else {
            out += line;
        }
        out += "\r\n";
    }
    // split adds one empty piece after the last CRLF: take its CRLF back.
    out.truncate(out.len() - 2);
    out
}

/// Reads an HTTP head (up to and including the blank line) and whatever
/// came after it in the same reads.
async fn read_head(stream: &mut TcpStream) -> io::Result<(Vec<u8>, Vec<u8>)> {
    let mut buf = Vec::with_capacity(2048);
    let mut chunk = [0u8; 2048];
    loop {
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let rest = buf.split_off(end + 4);
            return Ok((buf, rest));
        }
        if buf.len() > MAX_HEAD {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("an HTTP head longer than {MAX_HEAD} bytes"),
            ));
        }
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            return Err(io::ErrorKind::UnexpectedEof.into());
        }
        buf.extend_from_slice(&chunk[..n]);
    }
}

/// One viewer's connection: the handshake, renamed where needed, then bytes.
async fn serve(mut client: TcpStream, sdk: SocketAddr) -> io::Result<()> {
    let (head, rest) = tokio::time::timeout(HEAD_TIMEOUT, read_head(&mut client)).await??;
    let text = std::str::from_utf8(&head).unwrap_or("");
    let spec = offer(text) == Offer::Spec;
    let head = if spec {
        tracing::debug!(
            "a live-view client offering {SPEC} (the spec's name) is served as {SDK_V1}"
        );
        rename_protocol(text, SDK_V1).into_bytes()
    } else {
        head
    };
    let mut server = TcpStream::connect(sdk).await?;
    let _ = client.set_nodelay(true);
    let _ = server.set_nodelay(true);
    server.write_all(&head).await?;
    server.write_all(&rest).await?;
    if spec {
        let (reply, rest) = tokio::time::timeout(HEAD_TIMEOUT, read_head(&mut server)).await??;
        let reply = match std::str::from_utf8(&reply) {
            Ok(t) if protocols(t).any(|p| p == SDK_V1) => rename_protocol(t, SPEC).into_bytes(),
            _ => reply,
        };
        client.write_all(&reply).await?;
        client.write_all(&rest).await?;
    }
    tokio::io::copy_bidirectional(&mut client, &mut server).await?;
    Ok(())
}

/// The live view's listening address, in front of the SDK's server.
pub struct Front {
    runtime: Option<tokio::runtime::Runtime>,
    port: u16,
}

impl Front {
    /// Binds the live view's address (`port` 0: a free one), before the
    /// SDK's server starts, so a taken port starts nothing.
    pub fn bind(bind: IpAddr, port: u16) -> io::Result<std::net::TcpListener> {
        let listener = std::net::TcpListener::bind((bind, port))?;
        listener.set_nonblocking(true)?;
        Ok(listener)
    }

    /// Serves `listener` (from [`Self::bind`]) in front of the SDK's server at `sdk`.
    pub fn start(listener: std::net::TcpListener, sdk: SocketAddr) -> io::Result<Self> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("live-view")
            .enable_io()
            .enable_time()
            .build()?;
        let port = listener.local_addr()?.port();
        let listener = {
            let _in_runtime = runtime.enter();
            TcpListener::from_std(listener)?
        };
        let slots = Arc::new(tokio::sync::Semaphore::new(MAX_CLIENTS));
        runtime.spawn(async move {
            loop {
                let (stream, peer) = match listener.accept().await {
                    Ok(c) => c,
                    Err(e) => {
                        // Out of descriptors and the like: wait, do not spin.
                        tracing::warn!("the live view cannot accept a connection: {e}");
                        tokio::time::sleep(Duration::from_millis(100)).await;
                        continue;
                    }
                };
                let Ok(slot) = slots.clone().try_acquire_owned() else {
                    tracing::warn!(%peer, "the live view has {MAX_CLIENTS} connections already; this one is closed");
                    continue;
                };
                tokio::spawn(async move {
                    if let Err(e) = serve(stream, sdk).await {
                        tracing::debug!(%peer, "live-view connection ended: {e}");
                    }
                    drop(slot);
                });
            }
        });
        Ok(Self {
            runtime: Some(runtime),
            port,
        })
    }

    /// The bound port.
    pub fn port(&self) -> u16 {
        self.port
    }

    /// Where the SDK's own server listens: this host only.
    pub fn sdk_bind() -> IpAddr {
        IpAddr::V4(Ipv4Addr::LOCALHOST)
    }

    /// Stops listening and closes what is still connected.
    pub fn stop(&mut self) {
        if let Some(r) = self.runtime.take() {
            r.shutdown_timeout(Duration::from_secs(1));
        }
    }
}

impl Drop for Front {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const REQUEST: &str = "GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n";

    fn with(protocol_lines: &str) -> String {
        format!("{REQUEST}{protocol_lines}\r\n")
    }

    #[test]
    fn offers_are_told_apart_by_whole_tokens_in_any_header_line() {
        assert_eq!(
            offer(&with("Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n")),
            Offer::Spec
        );
        assert_eq!(
            offer(&with("sec-websocket-protocol:  foxglove.websocket.v1 \r\n")),
            Offer::Spec
        );
        // The SDK's own name wins wherever it is offered.
        assert_eq!(
            offer(&with(
                "Sec-WebSocket-Protocol: foxglove.websocket.v1, foxglove.sdk.v1\r\n"
            )),
            Offer::Sdk
        );
        assert_eq!(
            offer(&with("Sec-WebSocket-Protocol: foxglove.websocket.v1\r\nSec-WebSocket-Protocol: foxglove.sdk.v1.1\r\n")),
            Offer::Sdk
        );
        for other in [
            "foxglove.websocket.v10",
            "foxglove.websocket",
            "x-foxglove.websocket.v1",
        ] {
            assert_eq!(
                offer(&with(&format!("Sec-WebSocket-Protocol: {other}\r\n"))),
                Offer::Neither,
                "{other}"
            );
        }
        assert_eq!(offer(&with("")), Offer::Neither);
        // Only header lines count, not the request line.
        assert_eq!(
            offer("GET /sec-websocket-protocol:foxglove.websocket.v1 HTTP/1.1\r\n\r\n"),
            Offer::Neither
        );
    }

    #[test]
    fn renaming_keeps_every_other_line_and_leaves_one_protocol_line() {
        let head = with("Sec-WebSocket-Protocol: a, foxglove.websocket.v1\r\nX-Other: 1\r\nsec-websocket-protocol: b\r\n");
        let renamed = rename_protocol(&head, SDK_V1);
        assert_eq!(
            renamed,
            format!("{REQUEST}Sec-WebSocket-Protocol: foxglove.sdk.v1\r\nX-Other: 1\r\n\r\n")
        );
        assert!(renamed.ends_with("\r\n\r\n"));
        let reply = "HTTP/1.1 101 Switching Protocols\r\nsec-websocket-protocol: foxglove.sdk.v1\r\nupgrade: websocket\r\n\r\n";
        assert_eq!(
            rename_protocol(reply, SPEC),
            "HTTP/1.1 101 Switching Protocols\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\nupgrade: websocket\r\n\r\n"
        );
        let refused = "HTTP/1.1 400 Bad Request\r\ncontent-length: 0\r\n\r\n";
        assert_eq!(rename_protocol(refused, SPEC), refused);
    }
}
