//! Camera trajectories and intrinsics as text, the files MonST3R's evaluation reads:
//!
//! * `pred_traj.txt`: one line per frame, `index tx ty tz qx qy qz qw` (TUM order: translation,
//!   then the quaternion with w last), camera → world, OpenCV camera axes;
//! * `pred_intrinsics.txt`: one line per frame, the 9 numbers of K row by row, at network resolution.
//!
//! Numbers are written in Rust's shortest round-trip form, so reading them back is exact.
//! [`read_poses`] also reads known poses for `--poses`: TUM lines (8 numbers), 4×4 matrices one per
//! line (16 numbers) or over four lines (4 numbers each), or 3×4 `[R|t]` lines (12 numbers, KITTI).
//!
//! The MonST3R / D²USt3R demo writes its `pred_traj.txt` as `t x y z qw qx qy qz` (w first). A
//! norm check cannot tell the two orders apart, so 8-number lines are read in a [`QuatOrder`] the
//! caller names ([`QuatOrder::for_file`] picks it from the file's folder and says why).

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix4, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::dynamic::camera::Intrinsics;
use crate::error::{Error, Result};

/// The quaternion order of 8-number trajectory lines.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum QuatOrder {
    /// `t x y z qx qy qz qw` (TUM, d2viz).
    Xyzw,
    /// `t x y z qw qx qy qz` (the MonST3R / D²USt3R demo's `pred_traj.txt`).
    Wxyz,
}

impl QuatOrder {
    pub fn line_layout(self) -> &'static str {
        match self {
            QuatOrder::Xyzw => "t x y z qx qy qz qw",
            QuatOrder::Wxyz => "t x y z qw qx qy qz",
        }
    }

    /// The order of a trajectory file: `given` when the user named one, else by its folder (a
    /// MonST3R demo folder is w first, anything else TUM's w last). Returns the order and a
    /// sentence saying which and why, for the user to read.
    pub fn for_file(path: &Path, given: Option<QuatOrder>) -> (QuatOrder, String) {
        let dir = path.parent().unwrap_or(Path::new("."));
        let (order, why) = match given {
            Some(o) => (o, "as --traj-order says"),
            None if super::demo::is_demo_dir(dir) => (QuatOrder::Wxyz, "its folder is a MonST3R demo folder; --traj-order xyzw to change"),
            None => (QuatOrder::Xyzw, "TUM order; --traj-order wxyz to change"),
        };
        (order, format!("{}: 8-number lines read as `{}` ({why})", path.display(), order.line_layout()))
    }
}

/// Trajectory text for poses and their frame indices, the quaternion in `order`.
pub fn traj_text(poses: &[Isometry3<f64>], indices: &[usize], order: QuatOrder) -> String {
    let mut s = String::new();
    for (p, idx) in poses.iter().zip(indices) {
        let t = p.translation.vector;
        let q = p.rotation.coords; // [i, j, k, w]
        let _ = match order {
            QuatOrder::Xyzw => writeln!(s, "{idx} {} {} {} {} {} {} {}", t.x, t.y, t.z, q.x, q.y, q.z, q.w),
            QuatOrder::Wxyz => writeln!(s, "{idx} {} {} {} {} {} {} {}", t.x, t.y, t.z, q.w, q.x, q.y, q.z),
        };
    }
    s
}

/// `pred_traj.txt` text (TUM order) for poses and their frame indices.
pub fn tum_text(poses: &[Isometry3<f64>], indices: &[usize]) -> String {
    traj_text(poses, indices, QuatOrder::Xyzw)
}

/// `pred_intrinsics.txt` text.
pub fn intrinsics_text(ks: &[Intrinsics]) -> String {
    let mut s = String::new();
    for k in ks {
        let m = k.matrix();
        let row: Vec<String> = (0..3).flat_map(|r| (0..3).map(move |c| (r, c))).map(|(r, c)| m[(r, c)].to_string()).collect();
        let _ = writeln!(s, "{}", row.join(" "));
    }
    s
}

fn numbers(path: &Path, text: &str) -> Result<Vec<(usize, Vec<f64>)>> {
    let mut out = Vec::new();
    for (k, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let vals = line
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|t| !t.is_empty())
            .map(|t| t.parse::<f64>().map_err(|_| Error::file(path, format!("line {}: `{t}` is not a number", k + 1))))
            .collect::<Result<Vec<f64>>>()?;
        if let Some(v) = vals.iter().find(|v| !v.is_finite()) {
            return Err(Error::file(path, format!("line {}: {v} is not finite", k + 1)));
        }
        out.push((k + 1, vals));
    }
    Ok(out)
}

fn rigid(path: &Path, line: usize, r: Matrix3<f64>, t: Vector3<f64>) -> Result<Isometry3<f64>> {
    let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
    if ortho > 1e-3 || r.determinant() < 0.0 {
        return Err(Error::file(path, format!("line {line}: the rotation part is not a rotation (‖RᵀR − I‖ = {ortho:.2e}, det {:.3})", r.determinant())));
    }
    Ok(Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_matrix(&r)))
}

/// Camera → world poses from a TUM (in TUM order) or matrix file (see the module doc), in file order.
pub fn read_poses(path: &Path) -> Result<Vec<Isometry3<f64>>> {
    read_poses_ordered(path, QuatOrder::Xyzw)
}

/// [`read_poses`] with 8-number lines in `order`.
pub fn read_poses_ordered(path: &Path, order: QuatOrder) -> Result<Vec<Isometry3<f64>>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_poses_ordered(path, &text, order)
}

pub fn parse_poses(path: &Path, text: &str) -> Result<Vec<Isometry3<f64>>> {
    parse_poses_ordered(path, text, QuatOrder::Xyzw)
}

pub fn parse_poses_ordered(path: &Path, text: &str, order: QuatOrder) -> Result<Vec<Isometry3<f64>>> {
    let lines = numbers(path, text)?;
    let Some(width) = lines.first().map(|l| l.1.len()) else {
        return Err(Error::file(path, "has no poses"));
    };
    if let Some((line, v)) = lines.iter().find(|l| l.1.len() != width) {
        return Err(Error::file(path, format!("line {line} has {} numbers, the first pose line {width}", v.len())));
    }
    let from_rows = |line: usize, v: &[f64]| -> Result<Isometry3<f64>> {
        let m = Matrix4::from_fn(|r, c| if r < 3 || v.len() == 16 { v.get(r * 4 + c).copied().unwrap_or(0.0) } else { [0.0, 0.0, 0.0, 1.0][c] });
        if v.len() == 16 && (m.row(3) - nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0)).abs().max() > 1e-6 {
            return Err(Error::file(path, format!("line {line}: the last row of a 4×4 pose must be 0 0 0 1")));
        }
        rigid(path, line, m.fixed_view::<3, 3>(0, 0).into_owned(), Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]))
    };
    match width {
        8 => lines
            .iter()
            .map(|(line, v)| {
                let q = match order {
                    QuatOrder::Xyzw => Quaternion::new(v[7], v[4], v[5], v[6]),
                    QuatOrder::Wxyz => Quaternion::new(v[4], v[5], v[6], v[7]),
                };
                if (q.norm() - 1.0).abs() > 1e-3 {
                    return Err(Error::file(path, format!("line {line}: quaternion norm {:.4}, expected 1 (read as `{}`)", q.norm(), order.line_layout())));
                }
                Ok(Isometry3::from_parts(Translation3::new(v[1], v[2], v[3]), UnitQuaternion::from_quaternion(q)))
            })
            .collect(),
        12 | 16 => lines.iter().map(|(line, v)| from_rows(*line, v)).collect(),
        4 => {
            if lines.len() % 4 != 0 {
                return Err(Error::file(path, format!("{} rows of 4 numbers do not make whole 4×4 matrices", lines.len())));
            }
            lines
                .chunks(4)
                .map(|c| {
                    let v: Vec<f64> = c.iter().flat_map(|l| l.1.iter().copied()).collect();
                    from_rows(c[0].0, &v)
                })
                .collect()
        }
        w => Err(Error::file(path, format!("pose lines have {w} numbers; expected 8 (TUM), 12 (3×4), 16 (4×4) or 4 (matrix rows)"))),
    }
}

/// `pred_traj.txt` back: `(index, camera → world)` per line.
pub fn read_tum(path: &Path) -> Result<Vec<(usize, Isometry3<f64>)>> {
    read_traj(path, QuatOrder::Xyzw)
}

/// A trajectory file of 8-number lines in `order` back: `(index, camera → world)` per line.
pub fn read_traj(path: &Path, order: QuatOrder) -> Result<Vec<(usize, Isometry3<f64>)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let lines = numbers(path, &text)?;
    if let Some((line, v)) = lines.iter().find(|l| l.1.len() != 8) {
        return Err(Error::file(path, format!("line {line} has {} numbers, expected 8 (`{}`)", v.len(), order.line_layout())));
    }
    let poses = parse_poses_ordered(path, &text, order)?;
    lines
        .iter()
        .zip(poses)
        .map(|((line, v), p)| {
            if v[0] < 0.0 || v[0].fract() != 0.0 {
                return Err(Error::file(path, format!("line {line}: frame index {} is not a whole number ≥ 0", v[0])));
            }
            Ok((v[0] as usize, p))
        })
        .collect()
}

/// A TUM file's lines as `(timestamp, camera → world)` (`groundtruth.txt`: `timestamp tx ty tz qx qy qz qw`).
pub fn read_stamped(path: &Path, order: QuatOrder) -> Result<Vec<(f64, Isometry3<f64>)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let lines = numbers(path, &text)?;
    if let Some((line, v)) = lines.iter().find(|l| l.1.len() != 8) {
        return Err(Error::file(path, format!("line {line} has {} numbers, expected 8 (`{}`)", v.len(), order.line_layout())));
    }
    let poses = parse_poses_ordered(path, &text, order)?;
    Ok(lines.iter().zip(poses).map(|((_, v), p)| (v[0], p)).collect())
}

/// `pred_intrinsics.txt` back.
pub fn read_intrinsics(path: &Path) -> Result<Vec<Intrinsics>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    numbers(path, &text)?
        .into_iter()
        .map(|(line, v)| {
            if v.len() != 9 {
                return Err(Error::file(path, format!("line {line} has {} numbers, expected 9 (K row by row)", v.len())));
            }
            Ok(Intrinsics::from_matrix(&Matrix3::from_row_slice(&v)))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(k: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(k, -2.0 * k, 0.5), UnitQuaternion::from_euler_angles(0.1 * k, -0.3, 0.7 * k))
    }

    #[test]
    fn tum_and_intrinsics_round_trip_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let poses: Vec<_> = (0..3).map(|k| pose(k as f64 + 0.123456789)).collect();
        let p = dir.path().join("pred_traj.txt");
        std::fs::write(&p, tum_text(&poses, &[4, 7, 9])).unwrap();
        let back = read_tum(&p).unwrap();
        assert_eq!(back.iter().map(|b| b.0).collect::<Vec<_>>(), [4, 7, 9]);
        for (a, (_, b)) in poses.iter().zip(&back) {
            assert!((a.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-15);
        }
        let ks = [Intrinsics::upstream(412.25, 512, 384), Intrinsics { fx: 1.0 / 3.0, fy: 2.0, cx: 3.5, cy: 4.25 }];
        let p = dir.path().join("pred_intrinsics.txt");
        std::fs::write(&p, intrinsics_text(&ks)).unwrap();
        assert_eq!(read_intrinsics(&p).unwrap(), ks);
        assert_eq!(std::fs::read_to_string(&p).unwrap().lines().next().unwrap(), "412.25 0 256 0 412.25 192 0 0 1");
    }

    #[test]
    fn both_quaternion_orders_and_the_default_by_folder() {
        let poses: Vec<_> = (0..3).map(|k| pose(k as f64 + 0.5)).collect();
        let text = traj_text(&poses, &[0, 1, 2], QuatOrder::Wxyz);
        let got = parse_poses_ordered(Path::new("p.txt"), &text, QuatOrder::Wxyz).unwrap();
        assert!(poses.iter().zip(&got).all(|(a, b)| (a.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-15));
        // The same numbers read w last are other rotations (and still of norm 1: nothing to detect).
        let wrong = parse_poses(Path::new("p.txt"), &text).unwrap();
        assert!(poses.iter().zip(&wrong).all(|(a, b)| a.rotation.angle_to(&b.rotation) > 1e-3));
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("pred_traj.txt");
        std::fs::write(&p, &text).unwrap();
        let (order, note) = QuatOrder::for_file(&p, None);
        assert_eq!(order, QuatOrder::Xyzw);
        assert!(note.contains("`t x y z qx qy qz qw` (TUM order"), "{note}");
        std::fs::write(dir.path().join("frame_0000.npy"), b"").unwrap();
        let (order, note) = QuatOrder::for_file(&p, None);
        assert_eq!(order, QuatOrder::Wxyz);
        assert!(note.contains("MonST3R demo folder"), "{note}");
        assert_eq!(QuatOrder::for_file(&p, Some(QuatOrder::Xyzw)).0, QuatOrder::Xyzw);
        let e = read_traj(&p, QuatOrder::Xyzw).map(|_| ()).and_then(|_| read_traj(&dir.path().join("none.txt"), QuatOrder::Xyzw).map(|_| ()));
        assert!(e.unwrap_err().to_string().contains("none.txt"));
    }

    #[test]
    fn matrix_pose_files_in_every_layout() {
        let poses: Vec<_> = (0..2).map(|k| pose(k as f64 + 1.0)).collect();
        let rows = |p: &Isometry3<f64>, n: usize| p.to_homogeneous().transpose().iter().take(n).map(|v| v.to_string()).collect::<Vec<_>>();
        let one_line16: String = poses.iter().map(|p| rows(p, 16).join(" ") + "\n").collect();
        let one_line12: String = poses.iter().map(|p| rows(p, 12).join(",") + "\n").collect();
        let four_lines: String = poses.iter().map(|p| rows(p, 16).chunks(4).map(|c| c.join(" ") + "\n").collect::<String>()).collect();
        for text in [one_line16, one_line12, format!("# cam to world\n{four_lines}")] {
            let got = parse_poses(Path::new("p.txt"), &text).unwrap();
            for (a, b) in poses.iter().zip(&got) {
                assert!((a.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-12);
            }
        }
    }

    #[test]
    fn bad_pose_files_name_the_line() {
        for (text, needle) in [
            ("0 0 0 0 0 0 0 2\n", "quaternion norm"),
            ("1 2 3\n", "expected 8 (TUM)"),
            ("0 0 0 0 0 0 0 1\n0 0 0 0 0 0 1\n", "line 2 has 7 numbers"),
            ("2 0 0 0 0 1 0 0 0 0 1 0\n", "not a rotation"),
            ("0 0 0 x 0 0 0 1\n", "`x` is not a number"),
            ("", "no poses"),
        ] {
            let e = parse_poses(Path::new("p.txt"), text).unwrap_err().to_string();
            assert!(e.contains(needle), "{text:?}: {e}");
        }
    }
}
