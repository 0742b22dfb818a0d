//! Where setpoints go: the bus (the simulator consumes `setpoint`) or the PXI over UDP.

use std::net::{SocketAddr, UdpSocket};

use anyhow::Context;
use react_messages::pxi::{self, OutputMap};
use react_messages::N_FLAPS;
use react_runtime::FieldError;
use serde::{Deserialize, Serialize};

/// Which actuator the bridge drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BackendKind {
    /// Only the `setpoint` topic (the simulator applies it).
    Bus,
    /// One 4-double action datagram per tick to the PXI (PXI_PROTOCOL.md), and `setpoint`
    /// for the record.
    PxiUdp,
}

/// The `[pxi]` table: the lab's real-time target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PxiOutput {
    /// The PXI's action port.
    pub pxi_addr: String,
    /// Local address the datagrams leave from (`0.0.0.0:0`: any interface, any port).
    pub bind_addr: String,
    /// Per-flap `offset + scale · action` (lab default: scale 2.5, offset −2.5 for flaps
    /// 0–1, zero for the unfitted flaps 2–3).
    pub outputs: OutputMap,
}

impl Default for PxiOutput {
    fn default() -> Self {
        Self { pxi_addr: "127.0.0.1:16385".into(), bind_addr: "0.0.0.0:0".into(), outputs: OutputMap::default() }
    }
}

impl PxiOutput {
    pub fn validate(&self) -> Result<(), FieldError> {
        parse_addr(&self.pxi_addr).map_err(|e| FieldError::new("pxi.pxi_addr", e))?;
        parse_addr(&self.bind_addr).map_err(|e| FieldError::new("pxi.bind_addr", e))?;
        let m = &self.outputs;
        if let Some(i) = (0..4).find(|&i| !(m.scale[i].is_finite() && m.offset[i].is_finite())) {
            return Err(FieldError::new(format!("pxi.outputs[{i}]"), "scale and offset must be finite"));
        }
        if m.scale[..N_FLAPS].contains(&0.0) {
            return Err(FieldError::new("pxi.outputs.scale", "flaps 0 and 1 need a non-zero scale"));
        }
        Ok(())
    }
}

fn parse_addr(s: &str) -> Result<SocketAddr, String> {
    s.parse::<SocketAddr>().map_err(|e| format!("{s:?} is not an ip:port address: {e}"))
}

/// An open backend.
#[derive(Debug)]
pub enum Backend {
    Bus,
    PxiUdp { socket: UdpSocket, pxi: SocketAddr, outputs: OutputMap },
}

impl Backend {
    pub fn open(kind: BackendKind, pxi: &PxiOutput) -> anyhow::Result<Self> {
        match kind {
            BackendKind::Bus => Ok(Backend::Bus),
            BackendKind::PxiUdp => {
                let bind = parse_addr(&pxi.bind_addr).map_err(anyhow::Error::msg)?;
                let target = parse_addr(&pxi.pxi_addr).map_err(anyhow::Error::msg)?;
                let socket = UdpSocket::bind(bind).with_context(|| format!("binding the action socket to {bind}"))?;
                Ok(Backend::PxiUdp { socket, pxi: target, outputs: pxi.outputs })
            }
        }
    }

    /// Drives the flaps to `action` (already through the envelope).
    pub fn apply(&self, action: [f32; N_FLAPS]) -> std::io::Result<()> {
        match self {
            Backend::Bus => Ok(()),
            Backend::PxiUdp { socket, pxi, outputs } => {
                // The envelope guarantees finite actions; the check is the last line before the DAC.
                let out = outputs.to_outputs(action);
                if out.iter().any(|v| !v.is_finite()) {
                    return Err(std::io::Error::other(format!("refusing non-finite outputs {out:?}")));
                }
                socket.send_to(&pxi::encode_action(&out), pxi).map(|_| ())
            }
        }
    }

    pub fn describe(&self) -> String {
        match self {
            Backend::Bus => "bus (setpoint topic)".into(),
            Backend::PxiUdp { pxi, outputs, .. } => {
                format!("pxi-udp to {pxi} (scale {:?}, offset {:?})", outputs.scale, outputs.offset)
            }
        }
    }
}
