//! A training batch of sequences, as the SAC update consumes it.
//!
//! Alignment: a sequence of `S` transitions carries `S + 1` observations `s_0..s_S` (the
//! last is the next state of transition `S − 1`), the actions `a_0..a_{S−1}`, and the
//! previous actions `a_{−1}..a_{S−1}` (`a_{−1}` is zero at an episode start, else the
//! action before the sub-sequence), so critics see `(s_t, a_t, a_{t−1})` at position `t`.

use tch::{Device, Tensor};

/// Sequences `[B, ·]`, all on one device, `f32`.
#[derive(Debug)]
pub struct Batch {
    /// `[B, S+1, obs_dim]`: `s_0..s_S`.
    pub obs: Tensor,
    /// `[B, S+1, act_dim]`: `a_{t−1}` for `t = 0..=S`, i.e. `prev_action[:, t+1] =
    /// action[:, t]`.
    pub prev_action: Tensor,
    /// `[B, S, act_dim]`: `a_0..a_{S−1}`.
    pub action: Tensor,
    /// `[B, S]`: `r_t`, the reward of transition `t`.
    pub reward: Tensor,
    /// `[B, S]`: 1 where `s_{t+1}` is terminal (no bootstrap). A time limit is not
    /// terminal: the tunnel's episodes end by truncation and bootstrap from `s_S`.
    pub done: Tensor,
    /// `[B, S]`: 1 where transition `t` enters the losses; 0 for burn-in and padding.
    pub mask: Tensor,
}

impl Batch {
    /// `(B, S)`.
    pub fn dims(&self) -> (i64, i64) {
        let s = self.action.size();
        (s[0], s[1])
    }

    pub fn device(&self) -> Device {
        self.obs.device()
    }

    /// Checks the shapes against each other and the network sizes.
    pub fn validate(&self, obs_dim: usize, act_dim: usize) -> Result<(), String> {
        let a = self.action.size();
        if a.len() != 3 || a[1] < 1 {
            return Err(format!("action has shape {a:?}, expected [B, S ≥ 1, {act_dim}]"));
        }
        let (b, s) = (a[0], a[1]);
        let (o, ad) = (obs_dim as i64, act_dim as i64);
        for (name, t, want) in [
            ("obs", &self.obs, vec![b, s + 1, o]),
            ("prev_action", &self.prev_action, vec![b, s + 1, ad]),
            ("action", &self.action, vec![b, s, ad]),
            ("reward", &self.reward, vec![b, s]),
            ("done", &self.done, vec![b, s]),
            ("mask", &self.mask, vec![b, s]),
        ] {
            if t.size() != want {
                return Err(format!("{name} has shape {:?}, expected {want:?}", t.size()));
            }
            if t.kind() != tch::Kind::Float {
                return Err(format!("{name} is {:?}, expected f32", t.kind()));
            }
            if t.device() != self.obs.device() {
                return Err(format!("{name} is on another device than obs"));
            }
        }
        Ok(())
    }

    /// The batch on `device`.
    pub fn to_device(&self, device: Device) -> Self {
        Self {
            obs: self.obs.to_device(device),
            prev_action: self.prev_action.to_device(device),
            action: self.action.to_device(device),
            reward: self.reward.to_device(device),
            done: self.done.to_device(device),
            mask: self.mask.to_device(device),
        }
    }
}
