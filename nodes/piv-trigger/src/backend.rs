//! What fires the cameras: nothing beyond the bus (the simulator answers PivTrigger with
//! synthetic frames), or a delay generator reached over TCP with a line command (e.g.
//! `*TRG` to a DG645-class generator).

use std::time::Duration;

use react_runtime::FieldError;
use serde::{Deserialize, Serialize};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BackendKind {
    Bus,
    Tcp,
}

/// The `[tcp]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TcpConfig {
    /// The instrument, `host:port` (a DG645 listens on 5025).
    pub addr: String,
    /// Sent for every burst, followed by `terminator`.
    pub command: String,
    pub terminator: String,
    /// Asked after connecting and after every trigger; the instrument must answer a line
    /// within `timeout_ms` (`*OPC?` answers `1` once the trigger is processed). Empty:
    /// fire and forget.
    pub confirm: String,
    pub timeout_ms: u64,
}

impl Default for TcpConfig {
    fn default() -> Self {
        Self {
            addr: "127.0.0.1:5025".into(),
            command: "*TRG".into(),
            terminator: "\n".into(),
            confirm: "*OPC?".into(),
            timeout_ms: 500,
        }
    }
}

impl TcpConfig {
    pub fn validate(&self) -> Result<(), FieldError> {
        if self.addr.rsplit_once(':').is_none_or(|(h, p)| h.is_empty() || p.parse::<u16>().is_err()) {
            return Err(FieldError::new("tcp.addr", format!("{:?} is not host:port", self.addr)));
        }
        if self.command.trim().is_empty() {
            return Err(FieldError::new("tcp.command", "must not be empty"));
        }
        if !(10..=60_000).contains(&self.timeout_ms) {
            return Err(FieldError::new("tcp.timeout_ms", format!("expected 10 to 60000, got {}", self.timeout_ms)));
        }
        Ok(())
    }
}

/// Why a trigger did not reach the instrument.
#[derive(Debug, thiserror::Error)]
pub enum TriggerError {
    #[error("cannot connect to the delay generator at {addr}: {source}")]
    Connect { addr: String, source: std::io::Error },
    #[error("the delay generator at {addr} did not answer {what:?} within {timeout:?}")]
    NoAnswer { addr: String, what: String, timeout: Duration },
    #[error("talking to the delay generator at {addr}: {source}")]
    Io { addr: String, source: std::io::Error },
    #[error("the delay generator at {addr} closed the connection")]
    Closed { addr: String },
}

/// A connection to the instrument, reopened on the next trigger after any failure.
#[derive(Debug)]
pub struct DelayGenerator {
    cfg: TcpConfig,
    conn: Option<BufReader<TcpStream>>,
}

impl DelayGenerator {
    pub fn new(cfg: TcpConfig) -> Self {
        Self { cfg, conn: None }
    }

    fn timeout(&self) -> Duration {
        Duration::from_millis(self.cfg.timeout_ms)
    }

    /// Connects and checks that the instrument answers.
    pub async fn connect(&mut self) -> Result<(), TriggerError> {
        let addr = self.cfg.addr.clone();
        let stream = tokio::time::timeout(self.timeout(), TcpStream::connect(&addr))
            .await
            .map_err(|_| TriggerError::NoAnswer {
                addr: addr.clone(),
                what: "connect".into(),
                timeout: self.timeout(),
            })?
            .map_err(|source| TriggerError::Connect { addr: addr.clone(), source })?;
        let _ = stream.set_nodelay(true);
        self.conn = Some(BufReader::new(stream));
        if !self.cfg.confirm.is_empty() {
            let q = self.cfg.confirm.clone();
            self.ask(&q).await?;
        }
        Ok(())
    }

    async fn send(&mut self, line: &str) -> Result<(), TriggerError> {
        let addr = self.cfg.addr.clone();
        let term = self.cfg.terminator.clone();
        let conn = self.conn.as_mut().ok_or(TriggerError::Closed { addr: addr.clone() })?;
        let msg = format!("{line}{term}");
        conn.get_mut().write_all(msg.as_bytes()).await.map_err(|source| TriggerError::Io { addr, source })
    }

    /// Sends a query and waits for its line.
    async fn ask(&mut self, q: &str) -> Result<String, TriggerError> {
        self.send(q).await?;
        let (addr, timeout) = (self.cfg.addr.clone(), self.timeout());
        let conn = self.conn.as_mut().ok_or(TriggerError::Closed { addr: addr.clone() })?;
        let mut line = String::new();
        match tokio::time::timeout(timeout, conn.read_line(&mut line)).await {
            Err(_) => Err(TriggerError::NoAnswer { addr, what: q.to_string(), timeout }),
            Ok(Err(source)) => Err(TriggerError::Io { addr, source }),
            Ok(Ok(0)) => Err(TriggerError::Closed { addr }),
            Ok(Ok(_)) => Ok(line.trim().to_string()),
        }
    }

    /// Fires one burst. Any failure drops the connection (the next trigger reconnects).
    pub async fn trigger(&mut self) -> Result<(), TriggerError> {
        if self.conn.is_none() {
            self.connect().await?;
        }
        let cmd = self.cfg.command.clone();
        let r = async {
            self.send(&cmd).await?;
            if !self.cfg.confirm.is_empty() {
                let q = self.cfg.confirm.clone();
                self.ask(&q).await?;
            }
            Ok(())
        }
        .await;
        if r.is_err() {
            self.conn = None;
        }
        r
    }
}
