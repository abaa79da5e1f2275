//! The loading worker: bad files and missing inputs come back as errors naming the file, the
//! worker stays usable afterwards, and a prediction file becomes a scene.

use std::path::Path;

use d2viz::app::worker::{Reply, Request, Worker, is_prediction_file};
use d2viz::engine::BackendChoice;

fn failed(r: Option<Reply>) -> (String, String) {
    match r {
        Some(Reply::Failed { what, error }) => (what, error),
        Some(Reply::Scene(_)) => panic!("expected an error, got a scene"),
        Some(_) => panic!("expected an error"),
        None => panic!("worker ended"),
    }
}

#[test]
fn garbage_files_are_errors_and_the_worker_goes_on() {
    let tmp = tempfile::Builder::new().prefix("d2viz-app-worker-").tempdir().unwrap();
    let dir = tmp.path();
    let junk = dir.join("junk.safetensors");
    std::fs::write(&junk, b"definitely not a safetensors file").unwrap();
    assert!(!is_prediction_file(&junk));

    let w = Worker::spawn(|| {});
    w.send(Request::OpenPrediction(junk.clone()));
    let (what, error) = failed(w.recv());
    assert!(what.contains("junk.safetensors") && !error.is_empty(), "{what}: {error}");

    w.send(Request::LoadModel { spec: junk.display().to_string(), backend: BackendChoice::Cpu });
    let (what, _) = failed(w.recv());
    assert!(what.contains("junk.safetensors"), "{what}");

    w.send(Request::Run { img1: dir.join("a.png"), img2: dir.join("b.png"), size: None });
    let (_, error) = failed(w.recv());
    assert!(error.contains("no checkpoint"), "{error}");

    // Still usable: a real prediction file opens.
    let packed = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/public/fixture_T_A.d2fx");
    let fixture = d2viz::parity::unpacked(&packed, &Path::new(env!("CARGO_TARGET_TMPDIR")).join("fixtures")).unwrap();
    assert!(is_prediction_file(&fixture));
    w.send(Request::OpenPrediction(fixture));
    match w.recv() {
        Some(Reply::Scene(s)) => {
            assert_eq!(s.sizes, [(512, 384), (512, 384)]);
            // The fixture has attention rows for 32 query tokens: the query snaps to one of them.
            let rows = &s.pred.attn_rows[&d2viz::prediction::Direction::OneToTwo];
            let t = d2viz::app::query::available_token(&s, d2viz::prediction::Direction::OneToTwo, 0).unwrap();
            assert!(rows.query_idx.contains(&t));
        }
        _ => panic!("expected a scene"),
    }
}

fn repo(p: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// A network run on a synthetic pair's images, then its analysis: the worker runs the network
/// again with the images swapped, finds the pair's ground truth beside the images and brings it
/// to the network's 224×224 input; a cancelled analysis runs nothing.
#[test]
fn analysis_runs_the_reverse_order_and_finds_the_ground_truth() {
    use d2viz::app::worker::{AnalysisOutcome, AnalyzeJob};
    use std::sync::Arc;
    use std::sync::atomic::AtomicBool;

    let w = Worker::spawn(|| {});
    w.send(Request::LoadModel { spec: repo("assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth").display().to_string(), backend: BackendChoice::Cpu });
    assert!(matches!(w.recv(), Some(Reply::ModelLoaded { .. })));
    let (img1, img2) = (repo("assets/synthetic/sphere_a/image1.png"), repo("assets/synthetic/sphere_a/image2.png"));
    w.send(Request::Run { img1, img2, size: None });
    let scene: Arc<d2viz::app::scene::Scene> = match w.recv() {
        Some(Reply::Scene(s)) => Arc::new(*s),
        _ => panic!("expected a scene"),
    };
    assert_eq!(w.network_runs(), 1);
    let job = |cancelled: bool| AnalyzeJob {
        scene: scene.clone(),
        reverse_run: scene.info.inputs.clone(),
        params: Default::default(),
        cancel: Arc::new(AtomicBool::new(cancelled)),
    };
    w.send(Request::Analyze(job(false)));
    let r = match w.recv() {
        Some(Reply::Analysis { scene: id, outcome: AnalysisOutcome::Done(r) }) => {
            assert_eq!(id, scene.cloud.generation);
            r
        }
        _ => panic!("expected an analysis"),
    };
    assert_eq!(w.network_runs(), 2, "the reverse run");
    assert!(r.both_orders && r.geometry.focal2.is_some() && r.geometry.flow_12.is_some());
    assert!(r.notes.is_empty(), "{:?}", r.notes);
    let gt = r.gt.as_ref().expect("the ground truth beside image1/image2");
    assert_eq!(gt.source, repo("assets/synthetic/sphere_a/gt.safetensors"));
    // 256×192 with its short side resized to 224, centre-cropped to 224×224: the focal scales by 224/192.
    assert_eq!((gt.dynamic[1].width, gt.dynamic[1].height), (224, 224));
    assert!((gt.focal[0] - 230.0 * 224.0 / 192.0).abs() < 1.0, "{:?}", gt.focal);
    assert_eq!(r.frusta.len(), 2);

    w.send(Request::Analyze(job(true)));
    assert!(matches!(w.recv(), Some(Reply::Analysis { outcome: AnalysisOutcome::Cancelled, .. })));
    assert_eq!(w.network_runs(), 2, "a cancelled analysis runs nothing");
    assert_eq!(w.jobs(), 4);
}
