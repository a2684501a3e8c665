//! ONNX export of the actor-critic: the deterministic policy as one inference graph.
//!
//! Input `obs [batch, 36]` (raw observations, as the simulator writes them); outputs
//! `actions [batch, k, 8]` (the greedy chunk: each action the mean of its Gaussian, fed back as
//! the next decoder token, exactly as `act` without sampling does) and `value [batch]` (V(s)).
//! The batch dimension is symbolic. What the graph does, in order:
//!
//! 1. the observation normaliser with the checkpoint's statistics folded in as constants
//!    (`clamp((obs − mean)·scale, ±clip)`, `scale = 1/(√var + eps)` computed here in f32 exactly
//!    as the model computes it);
//! 2. the five group embeddings as one `[36, 5·C]` block matrix, plus the type embedding;
//! 3. the encoder blocks (LayerNormalization, multi-head attention from MatMul/Softmax, tanh
//!    GELU from elementwise ops), the final LayerNorm and the V head on token 0;
//! 4. the k decoder steps unrolled, each feeding one token and appending its keys and values
//!    to a per-layer cache (the KV cache of `infer.rs`, as Concat nodes), with cross-attention
//!    keys and values computed once per layer from the encoder output.
//!
//! Opset 17 (LayerNormalization is the newest op used), IR version 8: what onnxruntime ≥ 1.14,
//! TensorRT 8.6 and tract read. The bytes depend only on the checkpoint (no time stamps, names
//! from a counter), so exporting twice gives the same file.

mod proto;

use std::collections::{BTreeMap, BTreeSet};

use prost::Message;
use shared::layout::{ACT_DIM, OBS_DIM, OBS_GROUPS};
use shared::nn::ActorCritic;

use proto::{attr_type, AttributeProto, DimValue, Dimension, GraphProto, ModelProto, NodeProto, OperatorSetIdProto};
use proto::{StringStringEntryProto, TensorProto, TensorShapeProto, TensorTypeProto, TypeProto, ValueInfoProto};

/// The ONNX operator set the graph is written against.
pub const OPSET: i64 = 17;
/// The IR version (ONNX 1.13, the first with opset 18; readers of opset 17 accept it).
const IR_VERSION: i64 = 8;
/// The name of the symbolic batch dimension.
pub const BATCH: &str = "batch";

/// What [`export`] wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Summary {
    /// Nodes of the graph.
    pub nodes: usize,
    /// Constant tensors (weights, normaliser statistics, shapes).
    pub initializers: usize,
    /// Floats in the constant tensors.
    pub constant_floats: usize,
    /// Operator types used, with their counts.
    pub ops: BTreeMap<String, usize>,
    /// Size of the file.
    pub bytes: usize,
}

/// The model as ONNX bytes, with `metadata` (key, value) pairs in the model's
/// `metadata_props`.
pub fn export(model: &ActorCritic, metadata: &[(String, String)]) -> (Vec<u8>, Summary) {
    let mut g = Builder::new(model);
    let (actions, value) = g.policy("obs");
    g.rename(&actions, "actions");
    g.rename(&value, "value");
    let k = model.config().chunk_len as i64;
    let graph = GraphProto {
        name: "liftrl_actor_critic".into(),
        doc_string: format!(
            "liftrl actor-critic, greedy chunk of k = {k}. obs: raw observations [batch, {OBS_DIM}] (normalised inside). \
             actions: [batch, {k}, {ACT_DIM}], the means fed back autoregressively. value: V(s) [batch]."
        ),
        input: vec![value_info("obs", &[Dim::Batch, Dim::Fixed(OBS_DIM as i64)])],
        output: vec![value_info("actions", &[Dim::Batch, Dim::Fixed(k), Dim::Fixed(ACT_DIM as i64)]), value_info("value", &[Dim::Batch])],
        node: std::mem::take(&mut g.nodes),
        initializer: std::mem::take(&mut g.inits),
    };
    let onnx = ModelProto {
        ir_version: IR_VERSION,
        producer_name: "liftrl".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        domain: "liftrl".into(),
        model_version: 1,
        doc_string: "Transformer actor-critic for the Franka Panda cube lift (liftrl).".into(),
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET }],
        metadata_props: metadata.iter().map(|(key, value)| StringStringEntryProto { key: key.clone(), value: value.clone() }).collect(),
        graph: Some(graph),
    };
    let bytes = onnx.encode_to_vec();
    let graph = onnx.graph.as_ref().expect("set above");
    let mut ops = BTreeMap::new();
    for n in &graph.node {
        *ops.entry(n.op_type.clone()).or_insert(0) += 1;
    }
    let summary = Summary {
        nodes: graph.node.len(),
        initializers: graph.initializer.len(),
        constant_floats: graph.initializer.iter().filter(|t| t.data_type == proto::FLOAT).map(|t| t.raw_data.len() / 4).sum(),
        ops,
        bytes: bytes.len(),
    };
    (bytes, summary)
}

fn le_bytes(data: &[f32]) -> Vec<u8> {
    data.iter().flat_map(|v| v.to_le_bytes()).collect()
}

enum Dim {
    Batch,
    Fixed(i64),
}

fn value_info(name: &str, dims: &[Dim]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| Dimension {
            value: Some(match d {
                Dim::Batch => DimValue::DimParam(BATCH.into()),
                Dim::Fixed(n) => DimValue::DimValue(*n),
            }),
        })
        .collect();
    let tensor = TensorTypeProto { elem_type: proto::FLOAT, shape: Some(TensorShapeProto { dim }) };
    ValueInfoProto { name: name.into(), r#type: Some(TypeProto { tensor_type: Some(tensor) }), doc_string: String::new() }
}

fn int(name: &str, i: i64) -> AttributeProto {
    AttributeProto { name: name.into(), i, r#type: attr_type::INT, ..Default::default() }
}
fn float(name: &str, f: f32) -> AttributeProto {
    AttributeProto { name: name.into(), f, r#type: attr_type::FLOAT, ..Default::default() }
}
fn ints(name: &str, ints: &[i64]) -> AttributeProto {
    AttributeProto { name: name.into(), ints: ints.to_vec(), r#type: attr_type::INTS, ..Default::default() }
}

/// Builds the node list and the constants; value names come from a counter.
struct Builder<'m> {
    m: &'m ActorCritic,
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
    /// Constants already made, by name (shape vectors, scalars and the decoder's weights,
    /// which every step reads, are shared).
    made: BTreeSet<String>,
    next: usize,
    c: i64,
    heads: i64,
    dh: i64,
}

impl<'m> Builder<'m> {
    fn new(m: &'m ActorCritic) -> Self {
        let cfg = m.config();
        let (c, heads) = (cfg.d_model as i64, cfg.n_heads as i64);
        Self { m, nodes: Vec::new(), inits: Vec::new(), made: BTreeSet::new(), next: 0, c, heads, dh: c / heads }
    }

    /// A model tensor: its shape and floats.
    fn tensor(&self, name: &str) -> (&[usize], &[f32]) {
        let e = self.m.layout().get(name).unwrap_or_else(|| panic!("the model has no tensor `{name}`"));
        (&e.shape, &self.m.params()[e.range()])
    }

    /// The constant `name`, made by `raw` (its little-endian bytes) the first time only.
    fn constant(&mut self, name: String, dims: &[i64], data_type: i32, raw: impl FnOnce(&Self) -> Vec<u8>) -> String {
        if !self.made.contains(&name) {
            let raw_data = raw(self);
            self.made.insert(name.clone());
            self.inits.push(TensorProto { dims: dims.to_vec(), data_type, name: name.clone(), raw_data });
        }
        name
    }
    fn floats(&mut self, name: String, dims: &[i64], data: &[f32]) -> String {
        debug_assert_eq!(dims.iter().product::<i64>() as usize, data.len(), "{name}");
        self.constant(name, dims, proto::FLOAT, |_| le_bytes(data))
    }
    fn scalar(&mut self, v: f32) -> String {
        self.floats(format!("const.f32.{v:e}"), &[], &[v])
    }
    fn i64s(&mut self, data: &[i64]) -> String {
        let name = format!("const.i64.{data:?}");
        self.constant(name, &[data.len() as i64], proto::INT64, |_| data.iter().flat_map(|v| v.to_le_bytes()).collect())
    }
    fn index(&mut self, i: i64) -> String {
        self.constant(format!("const.index.{i}"), &[], proto::INT64, |_| i.to_le_bytes().to_vec())
    }

    /// A node with `outputs` fresh outputs.
    fn node_n(&mut self, op: &str, inputs: &[&str], attribute: Vec<AttributeProto>, outputs: usize) -> Vec<String> {
        let output: Vec<String> = (0..outputs)
            .map(|o| format!("{}_{}{}", op.to_lowercase(), self.next, if outputs > 1 { format!(".{o}") } else { String::new() }))
            .collect();
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: output.clone(),
            name: format!("{op}_{}", self.next),
            op_type: op.into(),
            attribute,
        });
        self.next += 1;
        output
    }
    fn node(&mut self, op: &str, inputs: &[&str], attribute: Vec<AttributeProto>) -> String {
        self.node_n(op, inputs, attribute, 1).pop().expect("one output")
    }
    fn op(&mut self, op: &str, inputs: &[&str]) -> String {
        self.node(op, inputs, Vec::new())
    }
    /// Renames the graph value `from` (the output of the last node that made it) to `to`.
    fn rename(&mut self, from: &str, to: &str) {
        let n = self.nodes.iter_mut().rev().find(|n| n.output.iter().any(|o| o == from)).expect("a node makes the value");
        for o in &mut n.output {
            if o == from {
                *o = to.into();
            }
        }
    }

    /// `x·Wᵀ (+ b)` for the model's linear layer `name` (weight `[out, in]`, stored here
    /// transposed for MatMul).
    fn linear(&mut self, x: &str, name: &str, bias: bool) -> String {
        let weight = format!("{name}.weight");
        let (out, inp) = {
            let s = self.tensor(&weight).0;
            (s[0], s[1])
        };
        let wt = self.constant(format!("{weight}.T"), &[inp as i64, out as i64], proto::FLOAT, |b| {
            let w = b.tensor(&weight).1;
            le_bytes(&(0..inp * out).map(|j| w[(j % out) * inp + j / out]).collect::<Vec<_>>())
        });
        let y = self.op("MatMul", &[x, &wt]);
        if !bias {
            return y;
        }
        let b = self.param(&format!("{name}.bias"));
        self.op("Add", &[&y, &b])
    }
    /// A model tensor as a constant of its own shape.
    fn param(&mut self, name: &str) -> String {
        let dims: Vec<i64> = self.tensor(name).0.iter().map(|&d| d as i64).collect();
        self.constant(name.into(), &dims, proto::FLOAT, |b| le_bytes(b.tensor(name).1))
    }
    fn layer_norm(&mut self, x: &str, name: &str) -> String {
        let (w, b) = (self.param(&format!("{name}.weight")), self.param(&format!("{name}.bias")));
        let eps = self.m.config().ln_eps;
        self.node("LayerNormalization", &[x, &w, &b], vec![int("axis", -1), float("epsilon", eps)])
    }
    /// GELU, tanh approximation: `x/2 · (1 + tanh(√(2/π)·(x + 0.044715·x³)))`.
    fn gelu(&mut self, x: &str) -> String {
        let (c, s, half, one) =
            (self.scalar(0.044_715), self.scalar((2.0 / std::f32::consts::PI).sqrt()), self.scalar(0.5), self.scalar(1.0));
        let x2 = self.op("Mul", &[x, x]);
        let x3 = self.op("Mul", &[&x2, x]);
        let cx3 = self.op("Mul", &[&x3, &c]);
        let inner = self.op("Add", &[x, &cx3]);
        let inner = self.op("Mul", &[&inner, &s]);
        let t = self.op("Tanh", &[&inner]);
        let t1 = self.op("Add", &[&t, &one]);
        let hx = self.op("Mul", &[x, &half]);
        self.op("Mul", &[&hx, &t1])
    }
    fn feed_forward(&mut self, x: &str, prefix: &str, ln: &str) -> String {
        let h = self.layer_norm(x, &format!("{prefix}{ln}"));
        let h = self.linear(&h, &format!("{prefix}ff.fc1"), true);
        let h = self.gelu(&h);
        let h = self.linear(&h, &format!("{prefix}ff.fc2"), true);
        self.op("Add", &[x, &h])
    }
    /// Splits the last axis of `x` into `parts` equal pieces of C.
    fn split(&mut self, x: &str, parts: usize) -> Vec<String> {
        let sizes = self.i64s(&vec![self.c; parts]);
        self.node_n("Split", &[x, &sizes], vec![int("axis", -1)], parts)
    }
    /// `[B, t, C]` → `[B, H, t, dh]`, or `[B, H, dh, t]` with `keys_t` (keys ready for Q·Kᵀ).
    fn heads(&mut self, x: &str, t: i64, keys_t: bool) -> String {
        let shape = self.i64s(&[0, t, self.heads, self.dh]);
        let r = self.op("Reshape", &[x, &shape]);
        let perm: &[i64] = if keys_t { &[0, 2, 3, 1] } else { &[0, 2, 1, 3] };
        self.node("Transpose", &[&r], vec![ints("perm", perm)])
    }
    /// softmax(Q·Kᵀ/√dh)·V for `q [B, H, tq, dh]`, `kt [B, H, dh, tk]`, `v [B, H, tk, dh]`,
    /// merged back to `[B, tq, C]`.
    fn attend(&mut self, q: &str, kt: &str, v: &str, tq: i64) -> String {
        let scale = self.scalar(1.0 / (self.dh as f32).sqrt());
        let s = self.op("MatMul", &[q, kt]);
        let s = self.op("Mul", &[&s, &scale]);
        let p = self.node("Softmax", &[&s], vec![int("axis", -1)]);
        let y = self.op("MatMul", &[&p, v]);
        let y = self.node("Transpose", &[&y], vec![ints("perm", &[0, 2, 1, 3])]);
        let shape = self.i64s(&[0, tq, self.c]);
        self.op("Reshape", &[&y, &shape])
    }
    /// Token `i` of `x [B, T, C]`: `[B, C]`.
    fn token(&mut self, x: &str, i: i64) -> String {
        let idx = self.index(i);
        self.node("Gather", &[x, &idx], vec![int("axis", 1)])
    }
    fn mlp_head(&mut self, x: &str, name: &str) -> String {
        let h = self.linear(x, &format!("{name}.fc1"), true);
        let h = self.gelu(&h);
        self.linear(&h, &format!("{name}.fc2"), true)
    }

    /// The whole policy from the raw observations `obs`; returns (actions, value).
    fn policy(&mut self, obs: &str) -> (String, String) {
        let cfg = self.m.config().clone();
        let (c, e) = (self.c as usize, OBS_GROUPS.len());

        // 1. Normaliser.
        let norm = self.m.obs_norm();
        let scale: Vec<f32> = norm.var().iter().map(|&v| 1.0 / (v.sqrt() + cfg.obs_norm_eps)).collect();
        let mean = norm.mean().to_vec();
        let mean = self.floats("obs_norm.mean".into(), &[OBS_DIM as i64], &mean);
        let scale = self.floats("obs_norm.scale".into(), &[OBS_DIM as i64], &scale);
        let (lo, hi) = (self.scalar(-cfg.obs_clip), self.scalar(cfg.obs_clip));
        let x = self.op("Sub", &[obs, &mean]);
        let x = self.op("Mul", &[&x, &scale]);
        let x = self.op("Clip", &[&x, &lo, &hi]);

        // 2. Group embeddings as one block matrix [36, 5C] → tokens [B, 5, C].
        let mut w = vec![0.0f32; OBS_DIM * e * c];
        for (gi, grp) in OBS_GROUPS.iter().enumerate() {
            let (_, wg) = self.tensor(&format!("enc.embed.{}.weight", grp.name)); // [C, len]
            for j in 0..c {
                for i in 0..grp.len {
                    w[(grp.offset + i) * e * c + gi * c + j] = wg[j * grp.len + i];
                }
            }
        }
        let w = self.floats("enc.embed.block.T".into(), &[OBS_DIM as i64, (e * c) as i64], &w);
        let tok = self.op("MatMul", &[&x, &w]);
        let shape = self.i64s(&[0, e as i64, self.c]);
        let tok = self.op("Reshape", &[&tok, &shape]);
        let type_embed = self.param("enc.type_embed");
        let mut x = self.op("Add", &[&tok, &type_embed]);

        // 3. Encoder, final LayerNorm, V head on token 0.
        let t = e as i64;
        for l in 0..cfg.enc_layers {
            let p = format!("enc.{l}.");
            let h = self.layer_norm(&x, &format!("{p}ln1"));
            let qkv = self.linear(&h, &format!("{p}attn.qkv"), true);
            let [q, k, v]: [String; 3] = self.split(&qkv, 3).try_into().expect("three parts");
            let (q, k, v) = (self.heads(&q, t, false), self.heads(&k, t, true), self.heads(&v, t, false));
            let y = self.attend(&q, &k, &v, t);
            let y = self.linear(&y, &format!("{p}attn.out"), true);
            x = self.op("Add", &[&x, &y]);
            x = self.feed_forward(&x, &p, "ln2");
        }
        let mem = self.layer_norm(&x, "enc.ln_f");
        let tok0 = self.token(&mem, 0);
        let v = self.mlp_head(&tok0, "head.v");
        let flat = self.i64s(&[-1]);
        let value = self.op("Reshape", &[&v, &flat]);

        // 4. Decoder: cross-attention keys/values once per layer, then k steps with a KV cache.
        let mut cross = Vec::new();
        for l in 0..cfg.dec_layers {
            let kv = self.linear(&mem, &format!("dec.{l}.cross_attn.kv"), true);
            let [k, v]: [String; 2] = self.split(&kv, 2).try_into().expect("two parts");
            cross.push((self.heads(&k, t, true), self.heads(&v, t, false)));
        }
        let batch = self.node("Shape", &[obs], vec![int("start", 0), int("end", 1)]);
        let rest = self.i64s(&[1, self.c]);
        let start_shape = self.node("Concat", &[&batch, &rest], vec![int("axis", 0)]);
        let start = self.param("dec.start");
        let mut xt = self.op("Expand", &[&start, &start_shape]); // [B, 1, C]
        let mut cache: Vec<Option<(String, String)>> = vec![None; cfg.dec_layers];
        let mut means = Vec::new();
        let (_, pos) = self.tensor("dec.pos_embed");
        let pos = pos.to_vec();
        for step in 0..cfg.chunk_len {
            for (l, (ck, cv)) in cross.iter().enumerate() {
                let p = format!("dec.{l}.");
                let h = self.layer_norm(&xt, &format!("{p}ln1"));
                let qkv = self.linear(&h, &format!("{p}self_attn.qkv"), true);
                let [q, k, v]: [String; 3] = self.split(&qkv, 3).try_into().expect("three parts");
                let (q, k, v) = (self.heads(&q, 1, false), self.heads(&k, 1, true), self.heads(&v, 1, false));
                let (k, v) = match cache[l].take() {
                    None => (k, v),
                    Some((pk, pv)) => {
                        (self.node("Concat", &[&pk, &k], vec![int("axis", 3)]), self.node("Concat", &[&pv, &v], vec![int("axis", 2)]))
                    }
                };
                let y = self.attend(&q, &k, &v, 1);
                cache[l] = Some((k, v));
                let y = self.linear(&y, &format!("{p}self_attn.out"), true);
                xt = self.op("Add", &[&xt, &y]);
                let h = self.layer_norm(&xt, &format!("{p}ln2"));
                let q = self.linear(&h, &format!("{p}cross_attn.q"), true);
                let q = self.heads(&q, 1, false);
                let y = self.attend(&q, ck, cv, 1);
                let y = self.linear(&y, &format!("{p}cross_attn.out"), true);
                xt = self.op("Add", &[&xt, &y]);
                xt = self.feed_forward(&xt, &p, "ln3");
            }
            let out = self.layer_norm(&xt, "dec.ln_f");
            let mu = self.linear(&out, "head.mu", true); // [B, 1, 8]
            if step + 1 < cfg.chunk_len {
                let emb = self.linear(&mu, "dec.act_embed", false);
                let pe = self.floats(format!("dec.pos_embed.{step}"), &[self.c], &pos[step * c..(step + 1) * c]);
                xt = self.op("Add", &[&emb, &pe]);
            }
            means.push(mu);
        }
        let refs: Vec<&str> = means.iter().map(String::as_str).collect();
        let actions = if refs.len() == 1 { self.op("Identity", &refs) } else { self.node("Concat", &refs, vec![int("axis", 1)]) };
        (actions, value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::nn::ModelConfig;

    fn model(k: usize) -> ActorCritic {
        ActorCritic::new(ModelConfig::preset("small", k).unwrap(), 3).unwrap()
    }

    #[test]
    fn the_graph_reads_back_with_the_declared_inputs_outputs_and_every_weight() {
        let m = model(4);
        let (bytes, summary) = export(&m, &[("liftrl.test".into(), "yes".into())]);
        let onnx = ModelProto::decode(bytes.as_slice()).unwrap();
        assert_eq!((onnx.ir_version, onnx.opset_import[0].version), (IR_VERSION, OPSET));
        assert_eq!(onnx.metadata_props[0].value, "yes");
        let g = onnx.graph.unwrap();
        let names = |v: &[ValueInfoProto]| v.iter().map(|v| v.name.clone()).collect::<Vec<_>>();
        assert_eq!(names(&g.input), ["obs"]);
        assert_eq!(names(&g.output), ["actions", "value"]);
        let batch = &g.input[0].r#type.as_ref().unwrap().tensor_type.as_ref().unwrap().shape.as_ref().unwrap().dim[0];
        assert_eq!(batch.value, Some(DimValue::DimParam(BATCH.into())));
        // Every value a node reads is the graph input, a constant or an earlier node's output.
        let mut known: std::collections::HashSet<String> = g.initializer.iter().map(|t| t.name.clone()).collect();
        known.insert("obs".into());
        for n in &g.node {
            for i in &n.input {
                assert!(known.contains(i), "{} reads `{i}` before it is made", n.name);
            }
            known.extend(n.output.iter().cloned());
        }
        assert!(known.contains("actions") && known.contains("value"));
        // The constants hold the policy path and V head: every parameter except the Q head's
        // (and log σ's, unused by the greedy chunk) is in the file once, plus the block-matrix
        // embedding, the normaliser and k − 1 position rows.
        let skipped: usize = m
            .layout()
            .entries()
            .iter()
            .filter(|e| {
                e.name.starts_with("head.q.")
                    || e.name.starts_with("head.log_std")
                    || e.name.starts_with("enc.embed.")
                    || e.name == "dec.pos_embed"
            })
            .map(|e| e.len())
            .sum();
        let k = m.config().chunk_len;
        let c = m.config().d_model;
        let expected = m.num_params() - skipped + OBS_DIM * 5 * c + 2 * OBS_DIM + (k - 1) * c + 7 /* scalars: clip ±, GELU 4, attention scale */;
        assert_eq!(summary.constant_floats, expected);
        assert_eq!(summary.nodes, g.node.len());
    }

    #[test]
    fn export_is_deterministic_and_depends_on_the_weights() {
        let (a, _) = export(&model(4), &[]);
        let (b, _) = export(&model(4), &[]);
        assert_eq!(a, b);
        let mut other = model(4);
        other.params_mut()[0] += 1.0;
        assert_ne!(export(&other, &[]).0, a);
    }

    #[test]
    fn chunk_length_one_has_a_single_decoder_step() {
        let (_, s1) = export(&model(1), &[]);
        let (_, s4) = export(&model(4), &[]);
        assert_eq!(s1.ops.get("Concat"), Some(&1), "the batch shape only: {:?}", s1.ops);
        assert!(s4.nodes > s1.nodes);
    }
}
