//! Keeps `tests/faults/run.sh` (the fault trials users run on their own machines) working: one
//! trial of each kind against the binary cargo built, all of which must pass.

mod common;

#[test]
fn fault_trials_pass() {
    let script = common::repo_file("tests/faults/run.sh");
    let o = std::process::Command::new("bash").arg(&script).arg("--quick").env("PWM", common::pwm_binary()).env_remove("PWM_FAILPOINT").output().unwrap();
    let t = common::text(&o);
    let summary = t.lines().last().unwrap_or_default().to_string();
    assert!(o.status.success() && summary.contains(" passed, 0 failed"), "fault trials failed:\n{t}");
}
