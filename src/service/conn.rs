//! Connections: the accept loop with a connection cap, header and idle timeouts, and the shutdown order
//! (fail readiness, keep answering for a moment so that load balancers see it, then drain: HTTP/1
//! connections close after their request, HTTP/2 ones get GOAWAY, and what is left at the grace deadline
//! is dropped).

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;

/// How long shutdown may take in all: after it, open streams and connections are dropped.
pub const SHUTDOWN_GRACE: Duration = Duration::from_millis(4500);

/// A TCP stream that notes when bytes last moved either way, for the idle timeout.
struct Watched {
    inner: TcpStream,
    /// Milliseconds since `epoch` at the last read or write.
    last: Arc<AtomicU64>,
    epoch: Instant,
}

impl Watched {
    fn touch(&self) {
        self.last.store(self.epoch.elapsed().as_millis() as u64, Ordering::Relaxed);
    }
}

impl AsyncRead for Watched {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let polled = Pin::new(&mut self.inner).poll_read(cx, buf);
        if buf.filled().len() > before {
            self.touch();
        }
        polled
    }
}

impl AsyncWrite for Watched {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        data: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let polled = Pin::new(&mut self.inner).poll_write(cx, data);
        if matches!(polled, Poll::Ready(Ok(n)) if n > 0) {
            self.touch();
        }
        polled
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// How connections are accepted and timed out.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Open connections at most; beyond it new ones are closed at once (health keeps answering once the
    /// timeouts below reclaim silent connections).
    pub max_connections: usize,
    /// A new connection must send its first request headers (HTTP/1) or bytes (HTTP/2) within this.
    pub header_timeout: Duration,
    /// A connection with no bytes either way for this long is closed (SSE keep-alives and HTTP/2 pings
    /// count, so live streams stay open).
    pub idle_timeout: Duration,
    /// After shutdown starts, readiness reports 503 this long before connections are drained.
    pub drain_delay: Duration,
    /// Shutdown takes at most this in all; then open connections are dropped.
    pub grace: Duration,
}

/// Serves `app` on `listener` until `stopping` fires, then drains within `limits.grace`.
pub(super) async fn serve_connections(
    listener: TcpListener,
    app: axum::Router,
    limits: ConnectionLimits,
    stopping: tokio_util::sync::CancellationToken,
) -> std::io::Result<()> {
    let mut builder = Builder::new(TokioExecutor::new());
    builder.http1().timer(TokioTimer::new()).header_read_timeout(limits.header_timeout).keep_alive(true);
    builder
        .http2()
        .timer(TokioTimer::new())
        .keep_alive_interval(Duration::from_secs(30))
        .keep_alive_timeout(Duration::from_secs(20))
        .max_concurrent_streams(256)
        // A large snapshot is megabytes: with hyper's 1 MiB windows and 16 KiB frames a client sends it in
        // hundreds of frames and waits for a window update every megabyte. The windows only let a client
        // send sooner what the request's size limit already admits.
        .initial_stream_window_size(8 << 20)
        .initial_connection_window_size(16 << 20)
        .max_frame_size(1 << 20);
    let builder = Arc::new(builder);
    let slots = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let epoch = Instant::now();
    loop {
        let accepted = tokio::select! {
            a = listener.accept() => a,
            () = stopping.cancelled() => break,
        };
        let (tcp, peer) = match accepted {
            Ok(a) => a,
            Err(e) => {
                // Out of descriptors and the like: wait for connections to close instead of spinning.
                tracing::warn!("accept failed: {e}");
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            tracing::warn!(%peer, max = limits.max_connections, "connection limit reached; closing a new one");
            drop(tcp);
            continue;
        };
        // Without TCP_NODELAY a small HTTP/2 frame written after another waits for the peer's delayed ACK
        // (up to 40 ms): measured, every NextActions answer took 44 ms at the median instead of under 1 ms.
        if let Err(e) = tcp.set_nodelay(true) {
            tracing::warn!("cannot set TCP_NODELAY: {e}");
        }
        let last = Arc::new(AtomicU64::new(epoch.elapsed().as_millis() as u64));
        let io = TokioIo::new(Watched { inner: tcp, last: last.clone(), epoch });
        let service = TowerToHyperService::new(app.clone());
        let conn = builder.serve_connection_with_upgrades(io, service).into_owned();
        let conn = graceful.watch(conn);
        let opened = epoch.elapsed().as_millis() as u64;
        tokio::spawn(async move {
            let _slot = slot;
            tokio::pin!(conn);
            let mut check = tokio::time::interval(Duration::from_millis(250));
            loop {
                tokio::select! {
                    result = &mut conn => {
                        if let Err(e) = result {
                            tracing::debug!(%peer, "connection ended: {e}");
                        }
                        return;
                    }
                    _ = check.tick() => {
                        let now = epoch.elapsed().as_millis() as u64;
                        let seen = last.load(Ordering::Relaxed);
                        let silent_since_open = seen == opened && now - opened >= limits.header_timeout.as_millis() as u64;
                        if silent_since_open || now - seen >= limits.idle_timeout.as_millis() as u64 {
                            tracing::debug!(%peer, "closing an idle connection");
                            return;
                        }
                    }
                }
            }
        });
    }
    drop(listener);
    // Readiness already reports 503 (the planner is shutting down); give probes a moment to see it.
    tokio::time::sleep(limits.drain_delay).await;
    let left = limits.grace.saturating_sub(limits.drain_delay);
    if tokio::time::timeout(left, graceful.shutdown()).await.is_err() {
        tracing::warn!("shutdown grace period over; dropping open connections");
    }
    Ok(())
}
