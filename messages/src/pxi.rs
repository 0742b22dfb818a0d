//! The lab's PXI UDP datagrams (PXI_PROTOCOL.md): packed big-endian f64, no header.
//! Pure encoding; sockets belong to the bridges and the simulator's emulation mode.

/// Doubles in an observation datagram (PXI → host).
pub const OBS_DOUBLES: usize = 90;
/// Bytes in an observation datagram.
pub const OBS_BYTES: usize = OBS_DOUBLES * 8;
/// Doubles in an action datagram (host → PXI).
pub const ACTION_DOUBLES: usize = 4;
pub const ACTION_BYTES: usize = ACTION_DOUBLES * 8;

/// Default observation layout of the lab's target.
pub mod layout {
    /// Base-pressure taps, Pa.
    pub const TAPS: std::ops::Range<usize> = 0..64;
    /// Streamwise force from the load cell (negative sign in the lab's frame), N.
    pub const DRAG: usize = 71;
    /// Actuator electrical power, flaps 0..3, W.
    pub const POWER: std::ops::Range<usize> = 74..78;
    /// Actuator supply voltage, flaps 0..3, V.
    pub const VOLTAGE: std::ops::Range<usize> = 78..82;
}

/// Why a datagram was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PxiError {
    #[error("datagram of {got} bytes, expected {expected}")]
    Size { got: usize, expected: usize },
    #[error("channel {index} is not finite ({value})")]
    NotFinite { index: usize, value: f64 },
}

/// Decodes an observation datagram into its 90 channels.
pub fn decode_observation(bytes: &[u8]) -> Result<[f64; OBS_DOUBLES], PxiError> {
    decode_doubles::<OBS_DOUBLES>(bytes)
}

/// Encodes 90 channels as an observation datagram.
pub fn encode_observation(channels: &[f64; OBS_DOUBLES], out: &mut [u8; OBS_BYTES]) {
    for (chunk, v) in out.chunks_exact_mut(8).zip(channels) {
        chunk.copy_from_slice(&v.to_be_bytes());
    }
}

/// Decodes an action datagram, refusing non-finite outputs.
pub fn decode_action(bytes: &[u8]) -> Result<[f64; ACTION_DOUBLES], PxiError> {
    let v = decode_doubles::<ACTION_DOUBLES>(bytes)?;
    if let Some((index, value)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(PxiError::NotFinite { index, value: *value });
    }
    Ok(v)
}

pub fn encode_action(outputs: &[f64; ACTION_DOUBLES]) -> [u8; ACTION_BYTES] {
    let mut out = [0u8; ACTION_BYTES];
    for (chunk, v) in out.chunks_exact_mut(8).zip(outputs) {
        chunk.copy_from_slice(&v.to_be_bytes());
    }
    out
}

fn decode_doubles<const N: usize>(bytes: &[u8]) -> Result<[f64; N], PxiError> {
    if bytes.len() != N * 8 {
        return Err(PxiError::Size { got: bytes.len(), expected: N * 8 });
    }
    let mut v = [0.0; N];
    for (x, chunk) in v.iter_mut().zip(bytes.chunks_exact(8)) {
        let mut b = [0u8; 8];
        b.copy_from_slice(chunk);
        *x = f64::from_be_bytes(b);
    }
    Ok(v)
}

/// Per-flap mapping from the normalised command to the analogue output:
/// `out = offset + scale · action` (lab default: scale 2.5, offset −2.5 for flaps 0–1,
/// zero for the unfitted flaps 2–3).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutputMap {
    pub scale: [f64; ACTION_DOUBLES],
    pub offset: [f64; ACTION_DOUBLES],
}

impl Default for OutputMap {
    fn default() -> Self {
        Self { scale: [2.5, 2.5, 0.0, 0.0], offset: [-2.5, -2.5, 0.0, 0.0] }
    }
}

impl OutputMap {
    pub fn to_outputs(&self, action: [f32; 2]) -> [f64; ACTION_DOUBLES] {
        let mut out = self.offset;
        for i in 0..2 {
            out[i] += self.scale[i] * f64::from(action[i]);
        }
        out
    }

    /// The normalised command an output datagram stands for (flaps 0 and 1).
    pub fn to_action(&self, outputs: &[f64; ACTION_DOUBLES]) -> Option<[f32; 2]> {
        let mut a = [0.0f32; 2];
        for i in 0..2 {
            if self.scale[i] == 0.0 {
                return None;
            }
            a[i] = ((outputs[i] - self.offset[i]) / self.scale[i]) as f32;
        }
        Some(a)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn observation_round_trips_big_endian() {
        let mut ch = [0.0; OBS_DOUBLES];
        ch[0] = -13.5;
        ch[layout::DRAG] = -1.357;
        let mut buf = [0u8; OBS_BYTES];
        encode_observation(&ch, &mut buf);
        assert_eq!(&buf[..8], &(-13.5f64).to_be_bytes());
        assert_eq!(decode_observation(&buf).unwrap(), ch);
        assert_eq!(decode_observation(&buf[..719]), Err(PxiError::Size { got: 719, expected: 720 }));
    }

    #[test]
    fn actions_map_like_the_lab() {
        let m = OutputMap::default();
        let out = m.to_outputs([1.0, -1.0]);
        assert_eq!(out, [0.0, -5.0, 0.0, 0.0]);
        assert_eq!(m.to_action(&out), Some([1.0, -1.0]));
        let bytes = encode_action(&out);
        assert_eq!(decode_action(&bytes).unwrap(), out);
        let bad = encode_action(&[f64::NAN, 0.0, 0.0, 0.0]);
        assert!(matches!(decode_action(&bad), Err(PxiError::NotFinite { index: 0, .. })));
    }
}
