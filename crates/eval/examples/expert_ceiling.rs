//! The scripted expert through the evaluation harness on every paper task,
//! clean and at 2–3 distractors: the ceiling of the simulated tasks.
//!
//! `cargo run --release -p asor-eval --example expert_ceiling -- [TRIALS] [OUT_DIR] [SIZE]`
//! (defaults 20, `expert-eval`, 64) writes results.md, trials.csv, cells.csv,
//! report.json and success.png into OUT_DIR and prints the Markdown.

use asor_eval::{EvalConfig, ExpertPolicy, evaluate};
use asor_proto::TaskSpec;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let trials = args.next().map_or(Ok(20), |a| a.parse())?;
    let out = PathBuf::from(args.next().unwrap_or_else(|| "expert-eval".into()));
    let size = args.next().map_or(Ok(64), |a| a.parse())?;
    let cfg = EvalConfig::paper(TaskSpec::PAPER.to_vec(), trials, 1);
    let report = evaluate(&cfg, || Ok(ExpertPolicy::new(size)), &|done, total| {
        if done % 50 == 0 || done == total {
            eprintln!("{done}/{total}");
        }
    })?;
    report.write_all(&out)?;
    println!("{}", report.markdown());
    Ok(())
}
