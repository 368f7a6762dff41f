//! The clinic service's HTTP/1 listener (hyper, serving the axum router), with the limits a
//! service on a clinic's network needs and `axum::serve` does not set:
//!
//! - at most `max_connections` connections at once (past it, a connection waits in the
//!   kernel's accept queue until one closes);
//! - `header_read_timeout_s` for each request head, the first and the next on a kept-alive
//!   connection: a client that connects and sends nothing, or a header a byte at a time, is
//!   closed (hyper's own timeout, which needs a timer that `axum::serve` does not give it);
//! - the TLS handshake, where the service speaks HTTPS, inside the connection's own task and
//!   under the same timeout, so a slow handshake never holds the door for the next client;
//! - on shutdown, no new connection; those open finish their request, for 5 s at most.
//!
//! Upgraded connections (the Foxglove WebSocket) leave hyper's timeouts behind: their own
//! limits are in [`crate::foxglove`].

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ConnectInfo;
use axum::Router;
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::TcpListener;
use tokio::sync::{watch, Semaphore};
use tokio_rustls::TlsAcceptor;
use tracing::{debug, warn};

/// How long open connections have to finish once the service stops.
const DRAIN: Duration = Duration::from_secs(5);

/// The listener's limits (from the clinic config).
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Connections open at once, at most.
    pub max_connections: usize,
    /// A connection that has not sent a whole request head within this is closed.
    pub header_read_timeout: Duration,
}

/// Serves `app` on `listener` (through `tls` when given) until `shutdown` completes.
pub async fn serve(
    listener: TcpListener,
    tls: Option<TlsAcceptor>,
    app: Router,
    limits: Limits,
    shutdown: impl Future<Output = ()>,
) {
    let permits = Arc::new(Semaphore::new(limits.max_connections));
    let (stopping, watcher) = watch::channel(false);
    tokio::pin!(shutdown);
    loop {
        let permit = tokio::select! {
            p = permits.clone().acquire_owned() => match p {
                Ok(p) => p,
                Err(_) => break,
            },
            _ = &mut shutdown => break,
        };
        let (tcp, peer) = tokio::select! {
            a = listener.accept() => match a {
                Ok(c) => c,
                Err(e) => {
                    // Out of descriptors, or a connection reset before it was taken.
                    warn!("accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        let _ = tcp.set_nodelay(true);
        let (app, tls, watcher) = (app.clone(), tls.clone(), watcher.clone());
        tokio::spawn(async move {
            let _permit = permit;
            let timeout = limits.header_read_timeout;
            match tls {
                None => connection(tcp, peer, app, timeout, watcher).await,
                Some(acceptor) => match tokio::time::timeout(timeout, acceptor.accept(tcp)).await {
                    Ok(Ok(stream)) => connection(stream, peer, app, timeout, watcher).await,
                    Ok(Err(e)) => debug!("TLS handshake from {peer} failed: {e}"),
                    Err(_) => debug!("TLS handshake from {peer} took over {timeout:?}: closed"),
                },
            }
        });
    }
    drop(listener);
    let _ = stopping.send(true);
    // Every connection holds a permit until it is closed: all of them back, all closed.
    let all = u32::try_from(limits.max_connections).unwrap_or(u32::MAX);
    if tokio::time::timeout(DRAIN, permits.acquire_many(all))
        .await
        .is_err()
    {
        warn!("connections still open {DRAIN:?} after the shutdown: left to the exit");
    }
}

/// One connection: HTTP/1 with keep-alive and upgrades, each request told its peer.
async fn connection<I>(
    io: I,
    peer: SocketAddr,
    app: Router,
    timeout: Duration,
    mut stopping: watch::Receiver<bool>,
) where
    I: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let service =
        hyper::service::service_fn(move |mut req: hyper::Request<hyper::body::Incoming>| {
            req.extensions_mut().insert(ConnectInfo(peer));
            let mut app = app.clone();
            async move { tower_service::Service::call(&mut app, req).await }
        });
    let mut builder = http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(timeout)
        .keep_alive(true);
    let conn = builder
        .serve_connection(TokioIo::new(io), service)
        .with_upgrades();
    tokio::pin!(conn);
    let done = tokio::select! {
        r = conn.as_mut() => Some(r),
        _ = stopping.wait_for(|s| *s) => None,
    };
    let result = match done {
        Some(r) => r,
        None => {
            // The service stops: the request in progress finishes, no next one is read.
            conn.as_mut().graceful_shutdown();
            conn.await
        }
    };
    if let Err(e) = result {
        debug!("connection from {peer}: {e}");
    }
}
