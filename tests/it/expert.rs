use asor_cli::expert_check::check;
use asor_proto::TaskSpec;
use asor_world::Clutter;

/// The scripted expert completes every paper task, clean and cluttered, on
/// a few seeded episodes (the full 50-per-cell table is `asor sim expert`).
#[test]
fn expert_succeeds_on_every_task_clean_and_cluttered() {
    let mut failures = Vec::new();
    for clutter in [Clutter::NONE, Clutter::PAPER] {
        for task in TaskSpec::PAPER {
            let cell = check(task, clutter, 3, 42).unwrap();
            if cell.successes < cell.trials {
                failures.push(format!(
                    "{task} at {clutter}: {}/{} (seeds {:?})",
                    cell.successes, cell.trials, cell.failed_seeds
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
