//! Connection hygiene: the accept loop the server runs instead of `axum::serve`, so that slow
//! or many clients cannot lock labelers out. It speaks HTTP/1.1 only (see [`run`] for why not
//! cleartext HTTP/2), so one header timeout holds for every connection. A client must send a
//! request's headers within
//! `header_timeout` (which also closes keep-alive connections idle that long); at most
//! `max_connections` are open at once (one over it is answered 503 and closed); one client has
//! at most `per_client` requests in flight (more get 429) — a client being its credential (the
//! session cookie or bearer token) when the request has one, else its address, so that a team
//! of labelers behind one NAT address is not capped as one; a request's handler gets
//! `request_timeout` (then 408).

use std::collections::HashMap;
use std::convert::Infallible;
use std::net::{IpAddr, SocketAddr};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::extract::Request;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::server::graceful::GracefulShutdown;
use tokio::io::AsyncWriteExt;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tower::ServiceExt;

/// The limits of [`run`]; see docs/api.md ("Limits").
#[derive(Clone, Debug, PartialEq)]
pub struct ConnLimits {
    pub header_timeout: Duration,
    pub request_timeout: Duration,
    pub max_connections: usize,
    pub per_client: usize,
}

impl Default for ConnLimits {
    /// 10 s for headers, 300 s per request (uploads of large datasets included), half the
    /// process's open-file limit as the connection cap (each connection is a descriptor; the
    /// database, the data dir and job processes need the rest), 32 requests in flight per
    /// client address (a labeling page makes a handful at once).
    fn default() -> Self {
        ConnLimits {
            header_timeout: Duration::from_secs(10),
            request_timeout: Duration::from_secs(300),
            max_connections: open_file_limit().map_or(1024, |n| (n / 2).clamp(64, 65_536)),
            per_client: 32,
        }
    }
}

/// The soft RLIMIT_NOFILE of this process.
fn open_file_limit() -> Option<usize> {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `r` is a valid, writable rlimit.
    (unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut r) } == 0).then_some(r.rlim_cur as usize)
}

/// Who a request counts against: its credential's digest, or its address.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
enum Client {
    Credential([u8; 32]),
    Addr(IpAddr),
}

impl Client {
    fn of(headers: &axum::http::HeaderMap, peer: IpAddr) -> Client {
        use sha2::Digest;
        let bearer = headers
            .get(axum::http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        let session = super::auth::cookie_in(headers, super::auth::SESSION_COOKIE);
        match bearer.or(session) {
            Some(secret) => Client::Credential(sha2::Sha256::digest(secret.as_bytes()).into()),
            None => Client::Addr(peer),
        }
    }
}

/// Requests in flight per client.
#[derive(Clone, Default)]
struct InFlight(Arc<Mutex<HashMap<Client, usize>>>);

/// One request counted against its client until dropped.
struct Slot(InFlight, Client);

impl InFlight {
    fn enter(&self, client: Client, cap: usize) -> Option<Slot> {
        let mut m = self.0.lock().expect("in-flight map");
        let n = m.entry(client.clone()).or_insert(0);
        if *n >= cap {
            return None;
        }
        *n += 1;
        Some(Slot(self.clone(), client))
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        let mut m = (self.0).0.lock().expect("in-flight map");
        if let Some(n) = m.get_mut(&self.1) {
            *n -= 1;
            if *n == 0 {
                m.remove(&self.1);
            }
        }
    }
}

fn refusal(status: StatusCode, message: &str) -> Response {
    let code = match status {
        StatusCode::TOO_MANY_REQUESTS => "too_many_requests",
        StatusCode::REQUEST_TIMEOUT => "request_timeout",
        _ => "unavailable",
    };
    let mut r = (
        status,
        axum::Json(serde_json::json!({"error": {"code": code, "message": message}})),
    )
        .into_response();
    r.headers_mut()
        .insert("retry-after", axum::http::HeaderValue::from_static("1"));
    r
}

/// Serves `app` on `listener` under `limits` until `shutdown` resolves, then lets the
/// connections finish their requests in flight.
pub async fn run(
    listener: TcpListener,
    app: Router,
    limits: ConnLimits,
    shutdown: impl std::future::Future<Output = ()>,
) -> std::io::Result<()> {
    let conns = Arc::new(Semaphore::new(limits.max_connections));
    let in_flight = InFlight::default();
    let graceful = GracefulShutdown::new();
    // HTTP/1.1 only: cleartext HTTP/2 (h2c, prior knowledge) is turned off. hyper's HTTP/2
    // server has no header timeout (only keep-alive pings, which a slow client's HTTP/2 stack
    // answers by itself), so an h2c connection could hold its descriptor with no request in
    // it far longer than `header_timeout`; and nothing needs h2c: browsers speak HTTP/2 only
    // over TLS, and a TLS-terminating proxy talks HTTP/1.1 to its backend. An h2c client's
    // preface is answered as a malformed HTTP/1 request and the connection closed.
    let mut builder = auto::Builder::new(TokioExecutor::new()).http1_only();
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout);
    tokio::pin!(shutdown);
    loop {
        let (stream, peer): (tokio::net::TcpStream, SocketAddr) = tokio::select! {
            r = listener.accept() => match r {
                Ok(x) => x,
                Err(e) => {
                    // Out of descriptors and the like: wait, rather than spin.
                    tracing::warn!("accepting a connection: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        // No Nagle: a response written in two pieces would otherwise wait for the client's
        // delayed ACK (40 ms on Linux) on keep-alive connections.
        let _ = stream.set_nodelay(true);
        let Ok(permit) = conns.clone().try_acquire_owned() else {
            tokio::spawn(async move {
                let mut s = stream;
                let _ = tokio::time::timeout(
                    Duration::from_secs(1),
                    s.write_all(
                        b"HTTP/1.1 503 Service Unavailable\r\nretry-after: 1\r\ncontent-length: 0\r\nconnection: close\r\n\r\n",
                    ),
                )
                .await;
            });
            continue;
        };
        let app = app.clone();
        let in_flight = in_flight.clone();
        let (cap, timeout) = (limits.per_client, limits.request_timeout);
        let svc = hyper::service::service_fn(move |req: Request<hyper::body::Incoming>| {
            let app = app.clone();
            let slot = in_flight.enter(Client::of(req.headers(), peer.ip()), cap);
            async move {
                let Some(_slot) = slot else {
                    return Ok::<_, Infallible>(refusal(
                        StatusCode::TOO_MANY_REQUESTS,
                        "too many requests in flight from this client; retry shortly",
                    ));
                };
                let req = req.map(Body::new);
                Ok(
                    match tokio::time::timeout(timeout, app.oneshot(req)).await {
                        Ok(r) => r.unwrap_or_else(|e: Infallible| match e {}),
                        Err(_) => refusal(
                            StatusCode::REQUEST_TIMEOUT,
                            "the request took longer than the server's request timeout",
                        ),
                    },
                )
            }
        });
        let conn = builder
            .serve_connection(TokioIo::new(stream), svc)
            .into_owned();
        let conn = graceful.watch(conn);
        tokio::spawn(async move {
            let _ = conn.await;
            drop(permit);
        });
    }
    drop(listener);
    graceful.shutdown().await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_flight_slots_are_capped_per_client_and_given_back() {
        let f = InFlight::default();
        let a = Client::Addr("10.0.0.1".parse().unwrap());
        let b = Client::Addr("10.0.0.2".parse().unwrap());
        let s1 = f.enter(a.clone(), 2).unwrap();
        let _s2 = f.enter(a.clone(), 2).unwrap();
        assert!(f.enter(a.clone(), 2).is_none(), "a third request from a");
        assert!(f.enter(b, 2).is_some(), "another client is not affected");
        drop(s1);
        assert!(
            f.enter(a, 2).is_some(),
            "a slot comes back when a request ends"
        );
    }

    #[test]
    fn a_client_is_its_credential_else_its_address() {
        use axum::http::{HeaderMap, HeaderValue};
        let ip: IpAddr = "10.0.0.1".parse().unwrap();
        let mut h = HeaderMap::new();
        assert_eq!(Client::of(&h, ip), Client::Addr(ip));
        h.insert(
            "cookie",
            HeaderValue::from_static("a=b; pairlab_session=s1"),
        );
        let s1 = Client::of(&h, ip);
        h.insert("cookie", HeaderValue::from_static("pairlab_session=s2"));
        let s2 = Client::of(&h, ip);
        assert!(
            matches!(s1, Client::Credential(_)) && s1 != s2,
            "two labelers behind one address"
        );
        h.insert("authorization", HeaderValue::from_static("Bearer t"));
        assert_ne!(Client::of(&h, ip), s2, "the bearer token wins");
    }

    #[test]
    fn the_connection_cap_follows_the_open_file_limit() {
        let n = open_file_limit().unwrap();
        assert_eq!(
            ConnLimits::default().max_connections,
            (n / 2).clamp(64, 65_536)
        );
    }
}
