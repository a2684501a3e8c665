//! `liftrl export`: a checkpoint's deterministic policy as an ONNX graph (see `crate::onnx`).

use std::path::PathBuf;

use anyhow::Context;
use shared::nn::checkpoint;

use crate::viz::output;

/// What `liftrl export --help` explains after the options.
const HELP: &str = "\
The graph takes raw observations and returns the greedy action chunk and V(s):

  obs      float32 [batch, 36]     as the simulator writes them (the normaliser is inside)
  actions  float32 [batch, k, 8]   each action the mean of its Gaussian, fed back to the
                                   decoder for the next one (what `--mean-action` runs)
  value    float32 [batch]         V(s)

batch is symbolic. ONNX opset 17, IR version 8: onnxruntime 1.14 or newer, TensorRT 8.6,
tract. The model's config, fingerprint and the checkpoint's provenance are in the model's
metadata (`liftrl.*` keys). Exporting the same checkpoint twice gives the same bytes.

On the robot side (Python, `pip install onnxruntime numpy`):

  import numpy as np, onnxruntime as ort
  sess = ort.InferenceSession(\"policy.onnx\")
  actions, value = sess.run(None, {\"obs\": obs.astype(np.float32).reshape(-1, 36)})
  # run actions[:, 0] … actions[:, k-1] at the 50 Hz control rate, then query again

Examples:
  liftrl export --checkpoint runs/lift/checkpoints/final.safetensors --out policy.onnx
  liftrl export --checkpoint pre.safetensors --out pre.onnx --json";

/// Write a checkpoint's policy as ONNX; see [`HELP`].
#[derive(clap::Args, Debug)]
#[command(after_long_help = HELP)]
pub struct Args {
    /// The checkpoint (.safetensors) to export.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Output file (written atomically; its folder must exist).
    #[arg(long, default_value = "policy.onnx")]
    out: PathBuf,
    /// Print a JSON summary instead of the text line.
    #[arg(long)]
    json: bool,
}

/// Runs `liftrl export`.
pub fn run(args: Args) -> anyhow::Result<()> {
    output::check(&args.out)?;
    let ck = checkpoint::load(&args.checkpoint, None)
        .with_context(|| format!("--checkpoint {}: cannot export it", args.checkpoint.display()))?;
    let model = &ck.model;
    let mut metadata = vec![
        ("liftrl.model_config".to_string(), serde_json::to_string(model.config())?),
        ("liftrl.fingerprint".to_string(), format!("{:#018x}", model.fingerprint())),
    ];
    if let Some(p) = ck.train.as_ref().and_then(|t| t.provenance.clone()) {
        metadata.push(("liftrl.provenance".to_string(), p));
    }
    let (bytes, summary) = crate::onnx::export(model, &metadata);
    output::write(&args.out, &bytes)?;
    if args.json {
        let j = serde_json::json!({
            "out": args.out,
            "checkpoint": args.checkpoint,
            "checkpoint_provenance": crate::provenance::of_checkpoint(&ck),
            "opset": crate::onnx::OPSET,
            "chunk_len": model.config().chunk_len,
            "summary": summary,
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "wrote {} ({} bytes, {} nodes, {} constants holding {} floats; opset {}; outputs actions [batch, {}, 8], value [batch])",
            args.out.display(),
            summary.bytes,
            summary.nodes,
            summary.initializers,
            summary.constant_floats,
            crate::onnx::OPSET,
            model.config().chunk_len
        );
    }
    Ok(())
}
