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
    let dir = std::env::temp_dir().join(format!("d2viz_app_worker_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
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
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/public/fixture_T_A.safetensors");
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
    let _ = std::fs::remove_dir_all(&dir);
}
