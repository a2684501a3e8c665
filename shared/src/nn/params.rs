//! The parameter slab: every tensor of the model in one flat `Vec<f32>`, described by a
//! [`ParamLayout`] (name, PyTorch shape, offset, [`ParamGroup`], weight decay, init), and the
//! crate-private [`Net`] of handles the forward and backward use to find each layer's tensors.
//!
//! Tensor names and order are a stable contract (checkpoints, the PyTorch loader in
//! the top-level README, "Checkpoints"); [`ParamLayout::build`] is the one place that defines them.

use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::config::{ModelConfig, ENC_TOKENS};
use super::ops::{LayerNorm, Linear};
use crate::layout::OBS_GROUPS;

/// Which optimiser group a tensor belongs to; each group has its own learning rate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ParamGroup {
    /// The policy path: embeddings, encoder, decoder, μ/log σ head (the "actor").
    Policy,
    /// The V head (`head.v.*`).
    Value,
    /// The Q head (`head.q.*`).
    Q,
}

impl ParamGroup {
    /// All groups, in index order.
    pub const ALL: [ParamGroup; 3] = [ParamGroup::Policy, ParamGroup::Value, ParamGroup::Q];

    /// Position in [`ParamGroup::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// How a tensor is initialised.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// All zeros.
    Zeros,
    /// All ones (LayerNorm weights).
    Ones,
    /// Normal with mean 0 and this standard deviation.
    Normal(f32),
    /// Every element this value (the log σ bias: the initial log σ).
    Const(f32),
}

/// One tensor of the slab.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamEntry {
    /// Stable name, e.g. `enc.0.attn.qkv.weight`.
    pub name: String,
    /// PyTorch shape: `[out, in]` for linear weights, `[n]` for vectors.
    pub shape: Vec<usize>,
    /// First float in the slab.
    pub offset: usize,
    /// Optimiser group.
    pub group: ParamGroup,
    /// Whether AdamW's decoupled weight decay applies (matrices yes; biases, LayerNorm and
    /// embeddings no).
    pub decay: bool,
    /// Initialisation.
    pub init: Init,
}

impl ParamEntry {
    /// Number of floats.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    /// Never true: every tensor has at least one element.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// `offset..offset + len`.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// The tensors of one model configuration, in slab order (no padding between tensors).
#[derive(Clone, Debug, PartialEq)]
pub struct ParamLayout {
    entries: Vec<ParamEntry>,
    total: usize,
}

impl ParamLayout {
    /// Tensors in slab order.
    pub fn entries(&self) -> &[ParamEntry] {
        &self.entries
    }
    /// Floats in the slab.
    pub fn len(&self) -> usize {
        self.total
    }
    /// Never true for a valid config.
    pub fn is_empty(&self) -> bool {
        self.total == 0
    }
    /// The tensor called `name`.
    pub fn get(&self, name: &str) -> Option<&ParamEntry> {
        self.entries.iter().find(|e| e.name == name)
    }
    /// The slab entries of group `g`.
    pub fn group(&self, g: ParamGroup) -> impl Iterator<Item = &ParamEntry> {
        self.entries.iter().filter(move |e| e.group == g)
    }

    /// Fills `params` (the whole slab) with fresh initial values for the tensors `pick` selects,
    /// drawing them in slab order from `rng`.
    pub fn init(&self, params: &mut [f32], rng: &mut impl Rng, pick: impl Fn(&ParamEntry) -> bool) {
        for e in self.entries.iter().filter(|e| pick(e)) {
            let dst = &mut params[e.range()];
            match e.init {
                Init::Zeros => dst.fill(0.0),
                Init::Ones => dst.fill(1.0),
                Init::Normal(std) => {
                    let d = Normal::new(0.0f32, std).expect("init std is positive and finite");
                    dst.iter_mut().for_each(|v| *v = d.sample(rng));
                }
                Init::Const(c) => dst.fill(c),
            }
        }
    }

    /// The layout and the handles of `cfg` (which must be valid).
    pub(crate) fn build(cfg: &ModelConfig) -> (ParamLayout, Net) {
        let mut b = LayoutBuilder::new();
        let (c, f, a, k, hh) = (cfg.d_model, cfg.d_ff, cfg.act_dim, cfg.chunk_len, cfg.head_hidden);
        let std = cfg.init_std;
        let resid_std = std / ((2 * (cfg.enc_layers + cfg.dec_layers)) as f32).sqrt();
        let ln = |b: &mut LayoutBuilder, name: &str, g: ParamGroup| LayerNorm {
            w: b.add(format!("{name}.weight"), vec![c], g, false, Init::Ones),
            b: b.add(format!("{name}.bias"), vec![c], g, false, Init::Zeros),
            dim: c,
            eps: cfg.ln_eps,
        };
        let lin = |b: &mut LayoutBuilder, name: &str, inp: usize, out: usize, std: f32, g: ParamGroup| Linear {
            w: b.add(format!("{name}.weight"), vec![out, inp], g, true, Init::Normal(std)),
            b: Some(b.add(format!("{name}.bias"), vec![out], g, false, Init::Zeros)),
            inp,
            out,
        };
        let pol = ParamGroup::Policy;

        // Encoder: one bias-free embedding per observation group; the type embedding plays the
        // role of their biases.
        let embed = OBS_GROUPS.map(|g| Linear {
            w: b.add(format!("enc.embed.{}.weight", g.name), vec![c, g.len], pol, true, Init::Normal(1.0 / (g.len as f32).sqrt())),
            b: None,
            inp: g.len,
            out: c,
        });
        let type_embed = b.add("enc.type_embed".into(), vec![ENC_TOKENS, c], pol, false, Init::Normal(std));
        let enc = (0..cfg.enc_layers)
            .map(|l| EncBlock {
                ln1: ln(&mut b, &format!("enc.{l}.ln1"), pol),
                qkv: lin(&mut b, &format!("enc.{l}.attn.qkv"), c, 3 * c, std, pol),
                out: lin(&mut b, &format!("enc.{l}.attn.out"), c, c, resid_std, pol),
                ln2: ln(&mut b, &format!("enc.{l}.ln2"), pol),
                fc1: lin(&mut b, &format!("enc.{l}.ff.fc1"), c, f, std, pol),
                fc2: lin(&mut b, &format!("enc.{l}.ff.fc2"), f, c, resid_std, pol),
            })
            .collect();
        let enc_ln = ln(&mut b, "enc.ln_f", pol);

        // Decoder: [start, a₁ … a_k]; the action tokens get a bias-free linear embedding plus
        // a learned position embedding (one per action position).
        let start = b.add("dec.start".into(), vec![c], pol, false, Init::Normal(std));
        let act_embed = Linear {
            w: b.add("dec.act_embed.weight".into(), vec![c, a], pol, true, Init::Normal(1.0 / (a as f32).sqrt())),
            b: None,
            inp: a,
            out: c,
        };
        let pos_embed = b.add("dec.pos_embed".into(), vec![k, c], pol, false, Init::Normal(std));
        let dec = (0..cfg.dec_layers)
            .map(|l| DecBlock {
                ln1: ln(&mut b, &format!("dec.{l}.ln1"), pol),
                qkv: lin(&mut b, &format!("dec.{l}.self_attn.qkv"), c, 3 * c, std, pol),
                out: lin(&mut b, &format!("dec.{l}.self_attn.out"), c, c, resid_std, pol),
                ln2: ln(&mut b, &format!("dec.{l}.ln2"), pol),
                cq: lin(&mut b, &format!("dec.{l}.cross_attn.q"), c, c, std, pol),
                ckv: lin(&mut b, &format!("dec.{l}.cross_attn.kv"), c, 2 * c, std, pol),
                cout: lin(&mut b, &format!("dec.{l}.cross_attn.out"), c, c, resid_std, pol),
                ln3: ln(&mut b, &format!("dec.{l}.ln3"), pol),
                fc1: lin(&mut b, &format!("dec.{l}.ff.fc1"), c, f, std, pol),
                fc2: lin(&mut b, &format!("dec.{l}.ff.fc2"), f, c, resid_std, pol),
            })
            .collect();
        let dec_ln = ln(&mut b, "dec.ln_f", pol);

        // Policy head. μ and log σ are two PyTorch-style tensors, laid out so that the two
        // weights form one [2A, C] matrix and the two biases one [2A] vector: one matmul.
        let init_raw = {
            let u = (cfg.init_log_std - cfg.log_std_min) / (cfg.log_std_max - cfg.log_std_min);
            (u / (1.0 - u)).ln() // logit: sigmoid(init_raw) = u
        };
        let mu_w = b.add("head.mu.weight".into(), vec![a, c], pol, true, Init::Normal(std));
        b.add("head.log_std.weight".into(), vec![a, c], pol, true, Init::Normal(std));
        let mu_b = b.add("head.mu.bias".into(), vec![a], pol, false, Init::Zeros);
        b.add("head.log_std.bias".into(), vec![a], pol, false, Init::Const(init_raw));
        let pi = Linear { w: mu_w, b: Some(mu_b), inp: c, out: 2 * a };

        let mlp = |b: &mut LayoutBuilder, name: &str, g: ParamGroup| Mlp {
            fc1: lin(b, &format!("{name}.fc1"), c, hh, 1.0 / (c as f32).sqrt(), g),
            fc2: lin(b, &format!("{name}.fc2"), hh, 1, std, g),
        };
        let v = mlp(&mut b, "head.v", ParamGroup::Value);
        let q = mlp(&mut b, "head.q", ParamGroup::Q);

        let layout = b.finish();
        let net = Net { embed, type_embed, enc, enc_ln, start, act_embed, pos_embed, dec, dec_ln, pi, v, q };
        (layout, net)
    }
}

/// Builds a [`ParamLayout`] tensor by tensor, in slab order: how every model on this core
/// (the transformer here, the learner's generators) names and places its tensors.
///
/// ```
/// use shared::nn::{Init, LayoutBuilder, ParamGroup};
/// let mut b = LayoutBuilder::new();
/// let fc = b.linear("fc", 3, 4, true, 0.1, ParamGroup::Policy);
/// let ln = b.layernorm("ln", 4, 1e-5, ParamGroup::Policy);
/// let layout = b.finish();
/// assert_eq!(layout.len(), 3 * 4 + 4 + 2 * 4);
/// assert_eq!((fc.w, ln.w), (0, 16));
/// ```
#[derive(Debug, Default)]
pub struct LayoutBuilder {
    entries: Vec<ParamEntry>,
    total: usize,
}

impl LayoutBuilder {
    /// An empty layout.
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends one tensor; returns its slab offset.
    pub fn add(&mut self, name: String, shape: Vec<usize>, group: ParamGroup, decay: bool, init: Init) -> usize {
        let offset = self.total;
        let e = ParamEntry { name, shape, offset, group, decay, init };
        self.total += e.len();
        self.entries.push(e);
        offset
    }

    /// A linear layer `inp → out`: `<name>.weight` `[out, in]` (decayed, `Normal(std)`) and,
    /// with `bias`, `<name>.bias` `[out]` (zeros).
    pub fn linear(&mut self, name: &str, inp: usize, out: usize, bias: bool, std: f32, group: ParamGroup) -> Linear {
        let init = if std > 0.0 { Init::Normal(std) } else { Init::Zeros };
        let w = self.add(format!("{name}.weight"), vec![out, inp], group, true, init);
        let b = bias.then(|| self.add(format!("{name}.bias"), vec![out], group, false, Init::Zeros));
        Linear { w, b, inp, out }
    }

    /// A LayerNorm over `dim` features: `<name>.weight` (ones) and `<name>.bias` (zeros).
    pub fn layernorm(&mut self, name: &str, dim: usize, eps: f32, group: ParamGroup) -> LayerNorm {
        LayerNorm {
            w: self.add(format!("{name}.weight"), vec![dim], group, false, Init::Ones),
            b: self.add(format!("{name}.bias"), vec![dim], group, false, Init::Zeros),
            dim,
            eps,
        }
    }

    /// The finished layout.
    pub fn finish(self) -> ParamLayout {
        ParamLayout { entries: self.entries, total: self.total }
    }
}

/// An encoder block: pre-LN self-attention, then pre-LN GELU feed-forward.
#[derive(Clone, Debug)]
pub(crate) struct EncBlock {
    pub ln1: LayerNorm,
    pub qkv: Linear, // C → 3C
    pub out: Linear, // C → C
    pub ln2: LayerNorm,
    pub fc1: Linear, // C → F
    pub fc2: Linear, // F → C
}

/// A decoder block: pre-LN causal self-attention, pre-LN cross-attention to the encoder
/// output, pre-LN GELU feed-forward.
#[derive(Clone, Debug)]
pub(crate) struct DecBlock {
    pub ln1: LayerNorm,
    pub qkv: Linear, // C → 3C
    pub out: Linear, // C → C
    pub ln2: LayerNorm,
    pub cq: Linear,   // C → C, on decoder tokens
    pub ckv: Linear,  // C → 2C, on encoder output tokens
    pub cout: Linear, // C → C
    pub ln3: LayerNorm,
    pub fc1: Linear,
    pub fc2: Linear,
}

/// A scalar head: `fc2(gelu(fc1(x)))`, C → head_hidden → 1.
#[derive(Clone, Debug)]
pub(crate) struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

/// Where every layer's tensors live in the slab.
#[derive(Clone, Debug)]
pub(crate) struct Net {
    pub embed: [Linear; ENC_TOKENS], // per obs group, len_g → C, no bias
    pub type_embed: usize,           // [E, C]
    pub enc: Vec<EncBlock>,
    pub enc_ln: LayerNorm,
    pub start: usize,      // [C]
    pub act_embed: Linear, // A → C, no bias
    pub pos_embed: usize,  // [k, C]
    pub dec: Vec<DecBlock>,
    pub dec_ln: LayerNorm,
    pub pi: Linear, // C → 2A: μ | raw log σ
    pub v: Mlp,     // on encoder token 0
    pub q: Mlp,     // on the decoder token after a_k
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_tiles_the_slab_and_names_are_unique() {
        let cfg = ModelConfig::default();
        let (layout, _) = ParamLayout::build(&cfg);
        let mut next = 0;
        let mut names = std::collections::HashSet::new();
        for e in layout.entries() {
            assert_eq!(e.offset, next, "{} does not start where the previous tensor ended", e.name);
            assert!(names.insert(e.name.clone()), "duplicate name {}", e.name);
            next += e.len();
        }
        assert_eq!(next, layout.len());
        // The μ | log σ head: two tensors, one contiguous [2A, C] matrix and one [2A] vector.
        let (mw, sw) = (layout.get("head.mu.weight").unwrap(), layout.get("head.log_std.weight").unwrap());
        assert_eq!(mw.range().end, sw.offset);
        let (mb, sb) = (layout.get("head.mu.bias").unwrap(), layout.get("head.log_std.bias").unwrap());
        assert_eq!(mb.range().end, sb.offset);
        assert!(layout.group(ParamGroup::Value).all(|e| e.name.starts_with("head.v.")));
        assert!(layout.group(ParamGroup::Q).all(|e| e.name.starts_with("head.q.")));
    }

    /// The small preset's parameter count, pinned (README and bench report it).
    #[test]
    fn small_preset_size() {
        let (layout, _) = ParamLayout::build(&ModelConfig::default());
        assert_eq!(layout.len(), 180_626);
    }
}
