//! The server's connections: its own accept loop over hyper, because `axum::serve` runs without
//! hyper's timer, which silently turns the header-read timeout off. Here every connection has a
//! header-read timeout that also bounds how long a kept-alive connection may sit idle, the number
//! of open connections is capped (a connection over the cap is closed at once), and a shutdown
//! drains within a hard deadline, after which the connections still open are dropped: a client
//! that never finishes its headers cannot hold the process past its pod's grace period.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::Router;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, watch};
use tokio::task::JoinSet;

use super::metrics::{InFlight, ServiceMetrics};

/// How connections are bounded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConnectionLimits {
    /// A client must send a request's headers within this, and an idle kept-alive connection is
    /// closed after it.
    pub header_read_timeout: Duration,
    /// Connections open at once; one over the cap is closed as soon as it is accepted.
    pub max_connections: usize,
    /// How long a shutdown waits for the requests in flight before it drops every connection.
    pub drain_timeout: Duration,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        Self {
            header_read_timeout: Duration::from_secs(10),
            // A silent connection costs a descriptor and a few KB until the header timeout
            // closes it: far more than an attack of a thousand fits, and `serve` lowers the cap
            // to the descriptors it may open.
            max_connections: 10_000,
            // Below the 75 s grace period of deploy/k8s/server.yaml, and above the request
            // timeout, so a request already running is answered.
            drain_timeout: Duration::from_secs(65),
        }
    }
}

/// How a shutdown ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Drained {
    /// Connections open when the shutdown began.
    pub open: usize,
    /// Connections dropped at the deadline, their requests unanswered.
    pub dropped: usize,
    /// From the shutdown's start to the last connection's end.
    pub seconds: f64,
}

/// Serves `app` on `listener` until `shutdown` resolves, then stops accepting, lets each
/// connection finish its request in flight, and after `limits.drain_timeout` drops the rest.
pub async fn serve_connections(
    listener: TcpListener,
    app: Router,
    limits: ConnectionLimits,
    metrics: Arc<ServiceMetrics>,
    shutdown: impl Future<Output = ()>,
) -> Drained {
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout)
        .keep_alive(true);
    let slots = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let (stop, stopping) = watch::channel(false);
    let mut connections = JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        let accepted = tokio::select! {
            accepted = listener.accept() => accepted,
            () = &mut shutdown => break,
            // Reap finished connections as they end, so the set does not grow.
            Some(_) = connections.join_next(), if !connections.is_empty() => continue,
        };
        let stream = match accepted {
            Ok((stream, _peer)) => stream,
            Err(e) => {
                // Out of descriptors, typically: wait a little for connections to close.
                tracing::warn!("cannot accept a connection: {e}");
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        let Ok(permit) = slots.clone().try_acquire_owned() else {
            metrics.refused_connections.inc();
            tracing::debug!(
                "closed a connection over the cap of {} open connections",
                limits.max_connections
            );
            continue;
        };
        let _ = stream.set_nodelay(true);
        let connection =
            http.serve_connection(TokioIo::new(stream), TowerToHyperService::new(app.clone()));
        let mut stopping = stopping.clone();
        let open = InFlight::enter(&metrics.open_connections);
        connections.spawn(async move {
            let _held = (permit, open);
            tokio::pin!(connection);
            let ended = tokio::select! {
                ended = connection.as_mut() => ended,
                _ = stopping.changed() => {
                    // Finish the request in flight, then close (an idle connection closes now).
                    connection.as_mut().graceful_shutdown();
                    connection.await
                }
            };
            if let Err(e) = ended {
                tracing::debug!("a connection ended with an error: {e}");
            }
        });
    }
    drop(listener);
    let started = Instant::now();
    let open = connections.len();
    let _ = stop.send(true);
    let drained = tokio::time::timeout(limits.drain_timeout, async {
        while connections.join_next().await.is_some() {}
    })
    .await;
    let dropped = connections.len();
    if drained.is_err() {
        tracing::warn!(
            "{dropped} of {open} connections were still open {:.0} s after the shutdown began; dropping them",
            limits.drain_timeout.as_secs_f64()
        );
        connections.shutdown().await;
    }
    Drained {
        open,
        dropped,
        seconds: started.elapsed().as_secs_f64(),
    }
}

/// Raises this process's soft limit on open files to its hard limit (a server holds a descriptor
/// per connection, and the usual soft limit of 1,024 is far below the hard one); returns the
/// limit in force.
pub fn raise_open_file_limit() -> Option<u64> {
    #[cfg(unix)]
    {
        let mut limit = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: `getrlimit` and `setrlimit` read and write the struct passed by pointer.
        unsafe {
            if libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit) != 0 {
                return None;
            }
            if limit.rlim_cur < limit.rlim_max {
                let raised = libc::rlimit {
                    rlim_cur: limit.rlim_max,
                    rlim_max: limit.rlim_max,
                };
                if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) == 0 {
                    limit = raised;
                }
            }
        }
        Some(limit.rlim_cur)
    }
    #[cfg(not(unix))]
    {
        None
    }
}
