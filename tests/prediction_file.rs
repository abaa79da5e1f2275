//! Damaged prediction files (issue 8 item 2): every tensor is checked against the views and
//! `true_shape` before anything uses it. A damaged required part is a one-line error naming its
//! key; a damaged optional part (attention rows, dynamic-mask logits) is dropped with a warning
//! naming its key, and the rest of the file still opens.

use std::collections::BTreeMap;
use std::path::Path;

use d2viz::prediction::{Direction, Prediction};
use safetensors::Dtype;

/// A prediction file as its tensors: name → (dtype, shape, little-endian bytes).
#[derive(Clone)]
struct File(BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>);

fn f32s(n: usize) -> Vec<u8> {
    (0..n).flat_map(|i| (0.5 + (i % 7) as f32 * 0.1).to_le_bytes()).collect()
}

fn i32s(v: &[i32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

impl File {
    /// A 32×48 view 1 (2×3 tokens) and a 48×32 view 2 (3×2 tokens), rows for 2 view-1 queries.
    fn valid() -> Self {
        let (h1, w1, h2, w2) = (32, 48, 48, 32);
        let mut m = BTreeMap::new();
        let mut f = |k: &str, shape: Vec<usize>| {
            let n = shape.iter().product();
            m.insert(k.to_string(), (Dtype::F32, shape, f32s(n)));
        };
        f("view1.img", vec![1, 3, h1, w1]);
        f("view2.img", vec![1, 3, h2, w2]);
        f("pred1.pts3d", vec![1, h1, w1, 3]);
        f("pred1.conf", vec![1, h1, w1]);
        f("pred2.pts3d_in_other_view", vec![1, h2, w2, 3]);
        f("pred2.conf", vec![1, h2, w2]);
        f("pred1.dyn_logit", vec![1, h1, w1]);
        f("attn.1to2.rows", vec![2, 2, 2, 6]);
        m.insert("view1.true_shape".into(), (Dtype::I32, vec![1, 2], i32s(&[h1 as i32, w1 as i32])));
        m.insert("view2.true_shape".into(), (Dtype::I32, vec![1, 2], i32s(&[h2 as i32, w2 as i32])));
        m.insert("attn.1to2.query_idx".into(), (Dtype::I32, vec![2], i32s(&[0, 5])));
        File(m)
    }

    fn with(mut self, key: &str, dtype: Dtype, shape: Vec<usize>, bytes: Vec<u8>) -> Self {
        self.0.insert(key.into(), (dtype, shape, bytes));
        self
    }

    fn without(mut self, key: &str) -> Self {
        self.0.remove(key);
        self
    }

    fn load(&self, dir: &Path, name: &str) -> (String, d2viz::Result<(Prediction, Vec<String>)>) {
        let views: Vec<(&str, safetensors::tensor::TensorView<'_>)> = self
            .0
            .iter()
            .map(|(k, (d, s, b))| (k.as_str(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        let path = dir.join(name);
        std::fs::write(&path, safetensors::serialize(views, None).unwrap()).unwrap();
        (path.display().to_string(), Prediction::load_with_warnings(&path))
    }
}

fn scratch() -> tempfile::TempDir {
    tempfile::Builder::new().prefix("d2viz-prediction-file-").tempdir().unwrap()
}

#[test]
fn a_valid_file_opens_without_warnings() {
    let dir = scratch();
    let (_, r) = File::valid().load(dir.path(), "ok.safetensors");
    let (p, warnings) = r.unwrap();
    assert!(warnings.is_empty(), "{warnings:?}");
    assert_eq!(p.attn_rows[&Direction::OneToTwo].query_idx, [0, 5]);
    assert!(p.dyn_logit1.is_some());
}

#[test]
fn damaged_required_parts_are_one_line_errors_naming_the_key() {
    let dir = scratch();
    let i64s = |v: &[i64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let cases = [
        // true_shape disagrees with the image (and so with the pointmaps)
        ("shape_vs_img", File::valid().with("view1.true_shape", Dtype::I32, vec![1, 2], i32s(&[48, 32])), "`view1.true_shape`"),
        ("shape_rank", File::valid().with("view2.true_shape", Dtype::I32, vec![2], i32s(&[48, 32])), "`view2.true_shape`"),
        ("shape_negative", File::valid().with("view1.true_shape", Dtype::I32, vec![1, 2], i32s(&[-32, 48])), "`view1.true_shape` holds -32"),
        // an i64 beyond 32 bits is refused, not narrowed
        ("shape_wide", File::valid().with("view1.true_shape", Dtype::I64, vec![1, 2], i64s(&[32 + (1 << 32), 48])), "beyond 32-bit"),
        ("pts_vs_img", File::valid().with("pred1.pts3d", Dtype::F32, vec![1, 48, 32, 3], f32s(48 * 32 * 3)), "`pred1.pts3d` has shape"),
        ("conf_rank", File::valid().with("pred2.conf", Dtype::F32, vec![48, 32], f32s(48 * 32)), "`pred2.conf` has shape"),
        ("img_rank", File::valid().with("view2.img", Dtype::F32, vec![3, 48, 32], f32s(3 * 48 * 32)), "`view2.img` has shape"),
        ("img_empty", File::valid().with("view2.img", Dtype::F32, vec![1, 3, 0, 32], vec![]), "`view2.img`"),
        ("missing", File::valid().without("pred2.pts3d_in_other_view"), "`pred2.pts3d_in_other_view`"),
    ];
    for (name, file, says) in cases {
        let (path, r) = file.load(dir.path(), &format!("{name}.safetensors"));
        let e = r.err().unwrap_or_else(|| panic!("{name}: opened")).to_string();
        assert!(e.contains(&path) && e.contains(says) && !e.contains('\n'), "{name}: {e}");
    }
}

#[test]
fn damaged_optional_parts_are_dropped_with_a_warning_naming_the_key() {
    let dir = scratch();
    let rows = |shape: Vec<usize>| {
        let n = shape.iter().product();
        File::valid().with("attn.1to2.rows", Dtype::F32, shape, f32s(n))
    };
    let idx = |v: &[i32]| File::valid().with("attn.1to2.query_idx", Dtype::I32, vec![v.len()], i32s(v));
    let cases = [
        ("rows_rank2", rows(vec![4, 6]), "`attn.1to2.rows`"),
        ("rows_count", rows(vec![2, 2, 3, 6]), "`attn.1to2.rows`"),
        ("rows_keys", rows(vec![2, 2, 2, 7]), "`attn.1to2.rows`"),
        ("idx_range", idx(&[0, 6]), "query token 6 is outside the 6 tokens"),
        ("idx_negative", idx(&[-1, 2]), "`attn.1to2.query_idx` holds -1"),
        ("idx_rank", File::valid().with("attn.1to2.query_idx", Dtype::I32, vec![1, 2], i32s(&[0, 1])), "`attn.1to2.query_idx`"),
        ("idx_missing", File::valid().without("attn.1to2.query_idx"), "`attn.1to2.rows` dropped: no `attn.1to2.query_idx`"),
    ];
    for (name, file, says) in cases {
        let (path, r) = file.load(dir.path(), &format!("{name}.safetensors"));
        let (p, warnings) = r.unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(p.attn_rows.is_empty(), "{name}: rows kept");
        assert!(p.dyn_logit1.is_some(), "{name}: the rest is kept");
        assert!(warnings.len() == 1 && warnings[0].contains(&path) && warnings[0].contains(says), "{name}: {warnings:?}");
    }
    let (_, r) = File::valid().with("pred1.dyn_logit", Dtype::F32, vec![1, 48, 32], f32s(48 * 32)).load(dir.path(), "dyn.safetensors");
    let (p, warnings) = r.unwrap();
    assert!(p.dyn_logit1.is_none() && p.attn_rows.len() == 1);
    assert!(warnings.len() == 1 && warnings[0].contains("`pred1.dyn_logit` dropped"), "{warnings:?}");
}

/// `analyze --pred` on a file with damaged rows: runs, and says what it dropped.
#[test]
fn the_cli_reports_what_it_dropped() {
    let dir = scratch();
    let bad = File::valid().with("attn.1to2.query_idx", Dtype::I32, vec![2], i32s(&[0, 99]));
    let (path, _) = bad.load(dir.path(), "rows.safetensors");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_d2viz"))
        .args(["analyze", "--pred", &path, "--out"])
        .arg(dir.path().join("out"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.lines().any(|l| l.starts_with("warning:") && l.contains("`attn.1to2.query_idx` dropped")), "{stderr}");
}
