//! Websocket connections to policy servers, used as openpi's protocol allows:
//! one request, one response, one at a time per connection. Requests of one
//! call are spread over the pool and run concurrently; a connection that fails
//! is reopened with bounded retries and exponential backoff.

use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rustls::{ClientConfig, ClientConnection, RootCertStore, StreamOwned};
use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, ServerName};

use tungstenite::client::IntoClientRequest;
use tungstenite::http::HeaderValue;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};
use vlaps_wire::Value;

use vlaps_wire as wire;

/// One request's answer: the URL that answered and the response, or the error.
type Answer = Result<(String, Value), String>;

/// How connections behave.
#[derive(Debug, Clone)]
pub struct Settings {
    pub api_key: Option<String>,
    /// For wss:// URLs ([`tls_config`]).
    pub tls: Option<Arc<ClientConfig>>,
    /// For one response (and for the metadata frame after connecting).
    pub timeout: Duration,
    pub connect_timeout: Duration,
    /// Reconnections after a failure before the call gives up.
    pub retries: u32,
    /// Waited before the first retry, doubled before each next one.
    pub backoff: Duration,
    /// The largest frame or message read from the server.
    pub max_message_bytes: usize,
}

/// Why one attempt failed.
#[derive(Debug)]
enum Failure {
    /// The connection broke, was refused or timed out: worth another attempt.
    Transport(String),
    /// The server answered with an error (a text frame): final.
    Server(String),
}

struct Connection {
    url: String,
    socket: Option<WebSocket<Deadline>>,
}

impl Connection {
    fn open(&mut self, settings: &Settings) -> Result<Value, Failure> {
        self.socket = None;
        let mut request =
            self.url.as_str().into_client_request().map_err(|e| {
                Failure::Server(format!("not a websocket URL (expected ws://host:port or wss://): {e}"))
            })?;
        let secure = match request.uri().scheme_str() {
            Some("ws") => false,
            Some("wss") => true,
            other => return Err(Failure::Server(format!("a {other:?} URL: expected ws:// or wss://"))),
        };
        if let Some(key) = &settings.api_key {
            let value = HeaderValue::from_str(&format!("Api-Key {key}"))
                .map_err(|_| Failure::Server("api_key holds characters a header cannot carry".into()))?;
            request.headers_mut().insert("Authorization", value);
        }
        let host = request.uri().host().unwrap_or("").trim_matches(['[', ']']).to_string();
        let port = request.uri().port_u16().unwrap_or(if secure { 443 } else { 80 });
        let addresses: Vec<_> = (host.as_str(), port)
            .to_socket_addrs()
            .map_err(|e| Failure::Transport(format!("cannot resolve {host}:{port}: {e}")))?
            .collect();
        let mut last_error = format!("{host}:{port} resolves to no address");
        let mut stream = None;
        for address in addresses {
            match TcpStream::connect_timeout(&address, settings.connect_timeout) {
                Ok(s) => {
                    stream = Some(s);
                    break;
                }
                Err(e) => last_error = format!("cannot connect: {e}"),
            }
        }
        let stream = stream.ok_or(Failure::Transport(last_error))?;
        stream.set_nodelay(true).map_err(io_failure)?;
        stream.set_read_timeout(Some(settings.timeout)).map_err(io_failure)?;
        stream.set_write_timeout(Some(settings.timeout)).map_err(io_failure)?;
        let stream = match secure {
            false => Transport::Plain(stream),
            true => Transport::Tls(Box::new(tls_handshake(stream, &host, settings)?)),
        };
        // openpi's client sets no size limits; here a server's frame header
        // must not make the host allocate what it claims. What a server sends
        // back (chunks, metadata) is far below these.
        let config = WebSocketConfig::default()
            .max_message_size(Some(settings.max_message_bytes))
            .max_frame_size(Some(settings.max_message_bytes));
        // timeout_s bounds the handshake as a whole too.
        let stream = Deadline { stream, until: Some(Instant::now() + settings.timeout) };
        let (socket, _) = tungstenite::client::client_with_config(request, stream, Some(config))
            .map_err(|e| Failure::Transport(format!("websocket handshake failed: {e}")))?;
        self.socket = Some(socket);
        // The server's first frame is its metadata.
        let metadata = self.receive(settings).map_err(|f| match f {
            Failure::Transport(m) => Failure::Transport(format!("waiting for the server's metadata frame: {m}")),
            other => other,
        })?;
        if !matches!(metadata, Value::Map(_)) {
            self.socket = None;
            return Err(Failure::Server(format!(
                "the server's metadata frame is {}, expected a map (openpi's server sends a dict)",
                kind_of(&metadata)
            )));
        }
        Ok(metadata)
    }

    fn receive(&mut self, settings: &Settings) -> Result<Value, Failure> {
        let socket = self.socket.as_mut().ok_or_else(|| Failure::Transport("not connected".into()))?;
        // The whole response, however the server drips its bytes or pings.
        socket.get_mut().until = Some(Instant::now() + settings.timeout);
        loop {
            match socket.read() {
                Ok(Message::Binary(bytes)) => {
                    return wire::decode(&bytes)
                        .map_err(|e| Failure::Server(format!("the server sent a frame that is {e}")));
                }
                Ok(Message::Text(text)) => {
                    // openpi's server sends its traceback as text, then closes with 1011.
                    self.socket = None;
                    return Err(Failure::Server(format!("the server reported an error:\n{}", shown(text.as_str()))));
                }
                Ok(Message::Close(frame)) => {
                    self.socket = None;
                    let why = frame.map_or("no close frame".to_string(), |f| {
                        format!("code {}: {}", u16::from(f.code), f.reason.as_str())
                    });
                    return Err(Failure::Transport(format!("the server closed the connection ({why})")));
                }
                Ok(_) => continue, // ping, pong: tungstenite answers pings itself
                Err(tungstenite::Error::Io(e))
                    if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) =>
                {
                    self.socket = None;
                    return Err(Failure::Transport(format!(
                        "no answer within timeout_s = {}",
                        settings.timeout.as_secs_f64()
                    )));
                }
                Err(tungstenite::Error::Capacity(e)) => {
                    self.socket = None;
                    return Err(Failure::Server(format!(
                        "the server sent a frame or message larger than max_message_bytes = {} ({e})",
                        settings.max_message_bytes
                    )));
                }
                Err(e) => {
                    self.socket = None;
                    return Err(Failure::Transport(format!("the connection failed: {e}")));
                }
            }
        }
    }

    fn exchange(&mut self, request: &[u8], settings: &Settings) -> Result<Value, Failure> {
        let socket = self.socket.as_mut().ok_or_else(|| Failure::Transport("not connected".into()))?;
        if let Err(e) = socket.send(Message::Binary(request.to_vec().into())) {
            self.socket = None;
            return Err(Failure::Transport(format!("sending failed: {e}")));
        }
        self.receive(settings)
    }
}

/// Trusts the PEM certificates of `ca_file`, or else Mozilla's roots.
pub fn tls_config(ca_file: Option<&Path>) -> Result<Arc<ClientConfig>, String> {
    let mut roots = RootCertStore::empty();
    match ca_file {
        None => roots.extend(webpki_roots::TLS_SERVER_ROOTS.iter().cloned()),
        Some(path) => {
            let shown = path.display();
            let certificates = CertificateDer::pem_file_iter(path).map_err(|e| format!("ca_file {shown}: {e}"))?;
            for certificate in certificates {
                let certificate = certificate.map_err(|e| format!("ca_file {shown}: {e}"))?;
                roots.add(certificate).map_err(|e| format!("ca_file {shown}: a certificate it holds: {e}"))?;
            }
            if roots.is_empty() {
                return Err(format!("ca_file {shown}: no PEM certificate in it"));
            }
        }
    }
    // ring, not aws-lc-rs (which would need cmake to build); ring has no
    // post-quantum key exchange, hence its deprecation.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| format!("TLS: {e}"))?
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok(Arc::new(config))
}

/// TLS over `stream`, its handshake done: a certificate the roots do not
/// vouch for is final, not retried.
fn tls_handshake(
    mut stream: TcpStream,
    host: &str,
    settings: &Settings,
) -> Result<StreamOwned<ClientConnection, TcpStream>, Failure> {
    let config = settings.tls.clone().expect("a wss:// URL comes with a TLS config");
    let name = ServerName::try_from(host.to_string())
        .map_err(|e| Failure::Server(format!("'{host}' is not a TLS server name: {e}")))?;
    let mut connection =
        ClientConnection::new(config, name).map_err(|e| Failure::Server(format!("TLS to {host}: {e}")))?;
    while connection.is_handshaking() {
        if let Err(e) = connection.complete_io(&mut stream) {
            return Err(match e.get_ref().and_then(|inner| inner.downcast_ref::<rustls::Error>()) {
                Some(tls) => Failure::Server(format!(
                    "the TLS handshake failed: {tls} (a private CA's certificate goes in ca_file)"
                )),
                None => Failure::Transport(format!("the TLS handshake failed: {e}")),
            });
        }
    }
    Ok(StreamOwned::new(connection, stream))
}

fn io_failure(e: std::io::Error) -> Failure {
    Failure::Transport(e.to_string())
}

/// The connections of one worker, over one or more server replicas.
pub struct Pool {
    connections: Vec<Connection>,
    settings: Settings,
    /// The first server's metadata frame.
    pub metadata: Value,
    pub reconnections: AtomicU64,
    pub requests: AtomicU64,
}

impl Pool {
    /// `connections` connections, assigned to `urls` in turn, all opened now
    /// so that a wrong address fails at start-up.
    pub fn open(urls: &[String], connections: usize, settings: Settings) -> Result<Pool, String> {
        let mut pool = Pool {
            connections: (0..connections)
                .map(|i| Connection { url: urls[i % urls.len()].clone(), socket: None })
                .collect(),
            settings,
            metadata: Value::Nil,
            reconnections: AtomicU64::new(0),
            requests: AtomicU64::new(0),
        };
        for i in 0..pool.connections.len() {
            let metadata = pool.connect(i)?;
            if i == 0 {
                pool.metadata = metadata;
            }
        }
        Ok(pool)
    }

    fn connect(&mut self, i: usize) -> Result<Value, String> {
        let (settings, connection) = (&self.settings, &mut self.connections[i]);
        with_retries(settings, &self.reconnections, || connection.open(settings))
            .map_err(|e| format!("{}: {e}", connection.url))
    }

    /// Sends every request and returns the responses in order, each with the
    /// URL that answered it. `describe(i)` says what request `i` carried, for errors.
    pub fn call(
        &mut self,
        requests: &[Vec<u8>],
        describe: &(dyn Fn(usize) -> String + Sync),
    ) -> Result<Vec<(String, Value)>, String> {
        self.requests.fetch_add(requests.len() as u64, Ordering::Relaxed);
        // Request i goes to connection i % busy; only a call with work for
        // several connections pays for threads.
        let busy = self.connections.len().min(requests.len());
        let (settings, reconnections) = (&self.settings, &self.reconnections);
        let send = |c: usize, connection: &mut Connection| {
            let mut answered = Vec::new();
            for i in (c..requests.len()).step_by(busy) {
                let answer = with_retries(settings, reconnections, || {
                    if connection.socket.is_none() {
                        connection.open(settings)?;
                    }
                    connection.exchange(&requests[i], settings)
                })
                .map(|v| (connection.url.clone(), v))
                .map_err(|e| format!("{}: {e}; sent {}", connection.url, describe(i)));
                let failed = answer.is_err();
                answered.push((i, answer));
                if failed {
                    break;
                }
            }
            answered
        };
        let answered: Vec<(usize, Answer)> = match busy {
            0 => Vec::new(),
            1 => send(0, &mut self.connections[0]),
            _ => std::thread::scope(|scope| {
                let send = &send;
                let handles: Vec<_> = self.connections[..busy]
                    .iter_mut()
                    .enumerate()
                    .map(|(c, connection)| scope.spawn(move || send(c, connection)))
                    .collect();
                handles.into_iter().flat_map(|h| h.join().expect("a pool thread does not panic")).collect()
            }),
        };
        let mut answers: Vec<Option<Answer>> = (0..requests.len()).map(|_| None).collect();
        for (i, answer) in answered {
            answers[i] = Some(answer);
        }
        // A request left unsent follows a failed one on its connection, whose
        // error comes first in this order.
        answers.into_iter().flatten().collect()
    }
}

/// Runs `attempt`, reopening after transport failures up to `settings.retries`
/// times with doubling waits; a server error ends it at once.
fn with_retries(
    settings: &Settings,
    reconnections: &AtomicU64,
    mut attempt: impl FnMut() -> Result<Value, Failure>,
) -> Result<Value, String> {
    let mut wait = settings.backoff;
    let mut tries = 0;
    loop {
        match attempt() {
            Ok(value) => return Ok(value),
            Err(Failure::Server(message)) => return Err(message),
            Err(Failure::Transport(message)) if tries >= settings.retries => {
                let attempts = settings.retries + 1;
                return Err(format!("{message} (after {attempts} attempt{})", if attempts == 1 { "" } else { "s" }));
            }
            Err(Failure::Transport(_)) => {
                std::thread::sleep(wait);
                wait *= 2;
                tries += 1;
                reconnections.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// The most of a server's error text kept: its end, where a traceback names the error.
const MAX_SHOWN_ERROR: usize = 8 << 10;

/// A server's error text as it is shown and recorded: control characters
/// (terminal escapes among them) dropped, and only its last `MAX_SHOWN_ERROR` bytes.
fn shown(text: &str) -> String {
    let clean: String = text.trim_end().chars().filter(|c| !c.is_control() || *c == '\n' || *c == '\t').collect();
    if clean.len() <= MAX_SHOWN_ERROR {
        return clean;
    }
    let mut start = clean.len() - MAX_SHOWN_ERROR;
    while !clean.is_char_boundary(start) {
        start += 1;
    }
    format!("[{} bytes cut]...{}", start, &clean[start..])
}

/// "a list", "an integer", ...: what a frame that should have been a map was.
fn kind_of(value: &Value) -> &'static str {
    match value {
        Value::Nil => "nil",
        Value::Boolean(_) => "a boolean",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a string",
        Value::Binary(_) => "bytes",
        Value::Array(_) => "a list",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension value",
    }
}

/// The bytes under the websocket: TCP, or TLS over it for wss://.
enum Transport {
    Plain(TcpStream),
    Tls(Box<StreamOwned<ClientConnection, TcpStream>>),
}

impl Transport {
    fn tcp(&self) -> &TcpStream {
        match self {
            Transport::Plain(tcp) => tcp,
            Transport::Tls(tls) => &tls.sock,
        }
    }
}

impl Read for Transport {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match self {
            Transport::Plain(tcp) => tcp.read(buf),
            Transport::Tls(tls) => tls.read(buf),
        }
    }
}

impl Write for Transport {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            Transport::Plain(tcp) => tcp.write(buf),
            Transport::Tls(tls) => tls.write(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            Transport::Plain(tcp) => tcp.flush(),
            Transport::Tls(tls) => tls.flush(),
        }
    }
}

/// The socket under the websocket: each read gives up at `until`, so that
/// `timeout_s` bounds a whole response (or handshake), not each read.
struct Deadline {
    stream: Transport,
    until: Option<Instant>,
}

impl Read for Deadline {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if let Some(until) = self.until {
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "the response's deadline passed"));
            }
            self.stream.tcp().set_read_timeout(Some(left))?;
        }
        self.stream.read(buf)
    }
}

impl Write for Deadline {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.stream.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.stream.flush()
    }
}
