//! Simulator throughput on one core: physics steps, renders, and both
//! together, at 64² and 128², in a cluttered scene with the expert acting.
//!
//! Run: `cargo bench -p asor-world --bench sim` (prints a table; the target in
//! the issue is ≥ 2 000 render + physics steps per second at 64²).

use asor_proto::TaskSpec;
use asor_world::expert::Expert;
use asor_world::{Clutter, SceneSpec, Sim, SimConfig};
use std::hint::black_box;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Runs `f` `n` times per trial over `trials` trials; returns the median rate per second.
fn rate(trials: usize, n: usize, mut f: impl FnMut()) -> f64 {
    let v = (0..trials)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..n {
                f();
            }
            n as f64 / t.elapsed().as_secs_f64()
        })
        .collect();
    median(v)
}

fn scene() -> SceneSpec {
    SceneSpec::for_task(TaskSpec::PAPER[0], Clutter::exactly(3), 11).expect("scene")
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let (trials, n) = if quick { (3, 50) } else { (7, 300) };
    let spec = scene();
    let cfg = SimConfig::default();
    let sub = (cfg.control_period * cfg.physics_hz as f32).round() as usize;
    println!(
        "scene: {} + {} distractors, physics {} Hz, control {} Hz ({} physics steps per control step), {} trials × {} iterations, median",
        spec.task.map(|t| t.to_string()).unwrap_or_default(),
        spec.objects.len() - 1,
        cfg.physics_hz,
        (1.0 / cfg.control_period).round(),
        sub,
        trials,
        n
    );
    // Drive the arm with the expert during the physics measurements so
    // contacts and a grasp happen, as in a recording.
    let physics_only = {
        let mut sim = Sim::new(
            &spec,
            SimConfig {
                physics_hz: cfg.physics_hz,
                control_period: 1.0 / cfg.physics_hz as f32,
                ..cfg
            },
        );
        let mut expert = Expert::new(spec.task.expect("task"), 1);
        rate(trials, n, || {
            let act = expert.act(&sim);
            sim.command(&act.pulses);
            sim.step();
        })
    };
    println!("{:<44} {:>10.0} /s", "physics step (1/60 s)", physics_only);
    for size in [64u32, 128] {
        let mut sim = Sim::new(&spec, cfg);
        let render = rate(trials, n, || {
            black_box(sim.render(size));
        });
        let mut sim = Sim::new(
            &spec,
            SimConfig {
                control_period: 1.0 / cfg.physics_hz as f32,
                ..cfg
            },
        );
        let mut expert = Expert::new(spec.task.expect("task"), 1);
        let both = rate(trials, n, || {
            let act = expert.act(&sim);
            black_box(sim.render(size));
            sim.command(&act.pulses);
            sim.step();
        });
        let mut sim = Sim::new(&spec, cfg);
        let mut expert = Expert::new(spec.task.expect("task"), 1);
        let control = rate(trials, n / 4, || {
            let act = expert.act(&sim);
            black_box(sim.render(size));
            sim.command(&act.pulses);
            sim.step();
        });
        println!(
            "{:<44} {:>10.0} /s",
            format!("render {size}x{size}"),
            render
        );
        println!(
            "{:<44} {:>10.0} /s   (target >= 2000 at 64x64: {})",
            format!("render + physics step {size}x{size}"),
            both,
            if size == 64 {
                if both >= 2000.0 { "met" } else { "NOT met" }
            } else {
                "-"
            }
        );
        println!(
            "{:<44} {:>10.0} /s   ({:.0}x real time)",
            format!("recorded step {size}x{size} (10 Hz: {sub} physics + 1 render)"),
            control,
            control * cfg.control_period as f64
        );
    }
}
