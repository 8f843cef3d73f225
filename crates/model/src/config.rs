//! Model configuration: which method, which sizes. A checkpoint's
//! `config.json` is exactly this struct, so loading a checkpoint rebuilds
//! the very network that wrote it.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::ModelError;

/// The four methods of the paper's Table 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// VAE-GAN + LSTM-MDN of Rahmatizadeh et al. (2017/18): no attention,
    /// trained on the demonstrations O_D only.
    NoAttention,
    /// Task-focused attention (Abolghasemi et al. 2019): the explicit,
    /// task-conditioned attention map and masked-frame encoder, trained on
    /// O_D only.
    Tfa,
    /// ASOR with implicit attention: the task joins the encoder's feature
    /// maps mid-network; trained on all ASOR streams.
    AsorIa,
    /// ASOR with explicit attention: attention map → masked frame →
    /// encoder; trained on all ASOR streams.
    AsorEa,
}

impl Method {
    /// All methods, in the paper's table order.
    pub const ALL: [Method; 4] = [
        Method::NoAttention,
        Method::Tfa,
        Method::AsorIa,
        Method::AsorEa,
    ];

    /// The command-line / file name of the method.
    pub fn name(self) -> &'static str {
        match self {
            Method::NoAttention => "no-attention",
            Method::Tfa => "tfa",
            Method::AsorIa => "asor-ia",
            Method::AsorEa => "asor-ea",
        }
    }

    /// Whether the method has an explicit attention network (and a masked
    /// frame, and a 6-channel generator).
    pub fn explicit_attention(self) -> bool {
        matches!(self, Method::Tfa | Method::AsorEa)
    }

    /// Whether the encoder takes the task specification (ASOR-IA).
    pub fn task_in_encoder(self) -> bool {
        matches!(self, Method::AsorIa)
    }

    /// Whether the method trains on the ASOR streams (O_DA, O_EA, O_EAC,
    /// O_RC) besides the demonstrations.
    pub fn asor_streams(self) -> bool {
        matches!(self, Method::AsorIa | Method::AsorEa)
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Method, ModelError> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                ModelError::Config(format!(
                    "unknown method {s:?} (expected one of no-attention, tfa, asor-ia, asor-ea)"
                ))
            })
    }
}

/// Every size of the networks. Widths follow the authors' `density`
/// scheme: `width` is the first conv's channel count (the authors' 16·d =
/// 128), doubling at each stride-2 stage up to 8·`width`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Which of the four methods.
    pub method: Method,
    /// Input frames are `size`×`size` RGB (a multiple of 16).
    pub size: usize,
    /// Channel width of the first stage.
    pub width: usize,
    /// Latent size d_z.
    pub dz: usize,
    /// Hidden units of each of the 3 LSTMs.
    pub hidden: usize,
    /// Mixture components of the MDN.
    pub mixtures: usize,
    /// Frames per training sequence (the authors' 4).
    pub seq_len: usize,
    /// Dataset rows (0.1 s each) between consecutive frames of a sequence,
    /// and control steps between policy steps at run time (the authors' 5).
    pub step_size: usize,
    /// Attention threshold t of `relu(sigmoid(·) − t)` (0.5).
    pub attention_threshold: f64,
    /// The attention classifier reads a mask-weighted *mean* of local
    /// features (a shallow stack of three stride-2 convolutions, 15-pixel
    /// receptive field, on the full frame) instead of the attention trunk's
    /// features: what it learns can only come from the pixels the mask
    /// opens, not from where the mask is or how large (with the trunk's
    /// frame-wide receptive field, or the masked frame, the mask's own
    /// shape carries the answer). Training only; run time never classifies.
    #[serde(default)]
    pub local_classifier: bool,
    /// The local classifier *sums* the features under the mask (the
    /// authors' `p_f = Σ p_i φ_i`) instead of averaging them: opening a
    /// cell then adds its content instead of diluting the rest.
    #[serde(default)]
    pub local_sum_pooling: bool,
}

impl ModelConfig {
    /// The authors' networks: 128², widths 128…1024, d_z 64, 3 × 100 LSTM,
    /// 10 mixtures.
    pub fn paper(method: Method) -> ModelConfig {
        ModelConfig {
            method,
            size: 128,
            width: 128,
            dz: 64,
            hidden: 100,
            mixtures: 10,
            seq_len: 4,
            step_size: 5,
            attention_threshold: 0.5,
            local_classifier: false,
            local_sum_pooling: false,
        }
    }

    /// The CPU-sized networks that train here in well under an hour:
    /// 64², widths 16…128, d_z 32, the authors' LSTM.
    pub fn cpu(method: Method) -> ModelConfig {
        ModelConfig {
            method,
            size: 64,
            width: 16,
            dz: 32,
            hidden: 100,
            mixtures: 10,
            seq_len: 4,
            step_size: 5,
            attention_threshold: 0.5,
            local_classifier: false,
            local_sum_pooling: false,
        }
    }

    /// A tiny configuration for tests.
    pub fn tiny(method: Method) -> ModelConfig {
        ModelConfig {
            method,
            size: 32,
            width: 4,
            dz: 8,
            hidden: 16,
            mixtures: 3,
            seq_len: 3,
            step_size: 5,
            attention_threshold: 0.5,
            local_classifier: false,
            local_sum_pooling: false,
        }
    }

    /// A named preset: `paper`, `cpu` or `tiny`.
    pub fn preset(name: &str, method: Method) -> Result<ModelConfig, ModelError> {
        match name {
            "paper" => Ok(ModelConfig::paper(method)),
            "cpu" => Ok(ModelConfig::cpu(method)),
            "tiny" => Ok(ModelConfig::tiny(method)),
            _ => Err(ModelError::Config(format!(
                "unknown config {name:?} (expected paper, cpu or tiny)"
            ))),
        }
    }

    /// Side of the attention grid (the authors' 16 at 128²: size / 8).
    pub fn att_side(&self) -> usize {
        self.size / 8
    }

    /// Channels the generator produces: 6 (frame + masked frame) with
    /// explicit attention, else 3.
    pub fn gen_channels(&self) -> usize {
        if self.method.explicit_attention() {
            6
        } else {
            3
        }
    }

    /// Checks the sizes make a network.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |m: String| Err(ModelError::Config(m));
        if self.size < 32 || !self.size.is_multiple_of(16) {
            return bad(format!(
                "size {} must be a multiple of 16, at least 32",
                self.size
            ));
        }
        if self.width == 0 || self.dz == 0 || self.hidden == 0 || self.mixtures == 0 {
            return bad("width, dz, hidden and mixtures must be positive".into());
        }
        if self.seq_len < 2 {
            return bad(format!("seq_len {} must be at least 2", self.seq_len));
        }
        if self.step_size == 0 {
            return bad("step_size must be positive".into());
        }
        if !(0.0..1.0).contains(&self.attention_threshold) {
            return bad(format!(
                "attention_threshold {} must be in [0, 1)",
                self.attention_threshold
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn method_names_round_trip() {
        for m in Method::ALL {
            assert_eq!(m.name().parse::<Method>().unwrap(), m);
            let json = serde_json::to_string(&m).unwrap();
            assert_eq!(json, format!("\"{}\"", m.name()));
        }
        assert!("asor".parse::<Method>().is_err());
    }

    #[test]
    fn presets_validate_and_bad_sizes_do_not() {
        for m in Method::ALL {
            for p in ["paper", "cpu", "tiny"] {
                ModelConfig::preset(p, m).unwrap().validate().unwrap();
            }
        }
        let mut c = ModelConfig::cpu(Method::AsorEa);
        c.size = 72;
        assert!(c.validate().is_err());
        assert!(ModelConfig::preset("huge", Method::Tfa).is_err());
    }
}
