//! Camera trajectories and intrinsics as text, the files MonST3R's evaluation reads:
//!
//! * `pred_traj.txt`: one line per frame, `index tx ty tz qx qy qz qw` (TUM order: translation,
//!   then the quaternion with w last), camera → world, OpenCV camera axes;
//! * `pred_intrinsics.txt`: one line per frame, the 9 numbers of K row by row, at network resolution.
//!
//! Numbers are written in Rust's shortest round-trip form, so reading them back is exact.
//! [`read_poses`] also reads known poses for `--poses`: TUM lines (8 numbers), 4×4 matrices one per
//! line (16 numbers) or over four lines (4 numbers each), or 3×4 `[R|t]` lines (12 numbers, KITTI).

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix4, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::dynamic::camera::Intrinsics;
use crate::error::{Error, Result};

/// `pred_traj.txt` text for poses and their frame indices.
pub fn tum_text(poses: &[Isometry3<f64>], indices: &[usize]) -> String {
    let mut s = String::new();
    for (p, idx) in poses.iter().zip(indices) {
        let t = p.translation.vector;
        let q = p.rotation.coords; // [i, j, k, w]
        let _ = writeln!(s, "{idx} {} {} {} {} {} {} {}", t.x, t.y, t.z, q.x, q.y, q.z, q.w);
    }
    s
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

/// Camera → world poses from a TUM or matrix file (see the module doc), in file order.
pub fn read_poses(path: &Path) -> Result<Vec<Isometry3<f64>>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_poses(path, &text)
}

pub fn parse_poses(path: &Path, text: &str) -> Result<Vec<Isometry3<f64>>> {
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
                let q = Quaternion::new(v[7], v[4], v[5], v[6]);
                if (q.norm() - 1.0).abs() > 1e-3 {
                    return Err(Error::file(path, format!("line {line}: quaternion norm {:.4}, expected 1 (TUM: index tx ty tz qx qy qz qw)", q.norm())));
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
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let poses = parse_poses(path, &text)?;
    let lines = numbers(path, &text)?;
    Ok(lines.iter().zip(poses).map(|((_, v), p)| (v[0] as usize, p)).collect())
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
