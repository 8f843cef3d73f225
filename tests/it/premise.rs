use asor_cli::premise::measure;

/// The method's premise, checked: a simple classifier tells pasted cut-outs
/// from rendered objects on held-out samples.
#[test]
fn pasted_objects_are_measurably_different_from_rendered_ones() {
    let r = measure(60, 64, 3).unwrap();
    eprintln!("{r:#?}");
    assert!(r.test_samples >= 30, "{r:?}");
    assert!(
        r.accuracy >= 0.9,
        "pasted and rendered objects are not separable enough: {r:?}"
    );
    // Each artifact points the expected way: hard edges, no sensor noise, no shadow.
    assert!(r.pasted_mean[0] > r.rendered_mean[0], "edges: {r:?}");
    assert!(r.pasted_mean[1] < r.rendered_mean[1], "noise: {r:?}");
    assert!(r.pasted_mean[2] > r.rendered_mean[2], "shadow: {r:?}");
}
