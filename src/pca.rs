//! Principal components of a small set of feature vectors (one episode's
//! frames, a few hundred at most), for the report's 2-D trajectory figure and
//! the rerun inspection's 3-D trajectory.
//!
//! Features can be wide (2048-d, or 12 288-d for raw pixels) while an episode
//! has at most a few hundred frames, so the eigenvectors are taken of the
//! frames' Gram matrix (N × N) rather than of the d × d covariance: the
//! nonzero spectra are the same, and the projections are √λ·u.

use crate::{Error, Result};

/// Each row projected on the leading principal components.
#[derive(Clone, Debug, PartialEq)]
pub struct Projection {
    pub components: usize,
    /// Row-major, rows × components.
    pub coords: Vec<f32>,
    /// Share of the total variance each component explains.
    pub explained_variance_ratio: Vec<f64>,
}

impl Projection {
    pub fn row(&self, row: usize) -> &[f32] {
        &self.coords[row * self.components..(row + 1) * self.components]
    }
}

/// Projects `values` (row-major, rows × `dim`) on its first `components`
/// principal components. Signs are fixed so that each component's
/// largest-magnitude coordinate is positive (the same input always gives the
/// same picture). Components beyond the data's rank come out as zeros.
pub fn project(values: &[f32], dim: usize, components: usize) -> Result<Projection> {
    if dim == 0 || values.len() % dim != 0 {
        return Err(Error::InvalidArgument(format!(
            "PCA: {} values do not make rows of {dim}",
            values.len()
        )));
    }
    let rows = values.len() / dim;
    if rows < 2 {
        return Err(Error::InvalidArgument(format!(
            "PCA needs at least 2 rows, got {rows}"
        )));
    }
    // Centre in f64: features can carry a large common offset.
    let mut mean = vec![0f64; dim];
    for row in values.chunks_exact(dim) {
        for (m, &v) in mean.iter_mut().zip(row) {
            *m += v as f64;
        }
    }
    mean.iter_mut().for_each(|m| *m /= rows as f64);
    let centred: Vec<f64> = values
        .chunks_exact(dim)
        .flat_map(|row| row.iter().zip(&mean).map(|(&v, m)| v as f64 - m))
        .collect();
    let mut gram = vec![0f64; rows * rows];
    for i in 0..rows {
        let a = &centred[i * dim..(i + 1) * dim];
        for j in 0..=i {
            let b = &centred[j * dim..(j + 1) * dim];
            let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            gram[i * rows + j] = dot;
            gram[j * rows + i] = dot;
        }
    }
    let total: f64 = (0..rows).map(|i| gram[i * rows + i]).sum();

    let mut coords = vec![0f32; rows * components];
    let mut explained = vec![0f64; components];
    for component in 0..components.min(rows) {
        let (eigenvalue, mut vector) = leading_eigenpair(&gram, rows);
        if eigenvalue <= total * 1e-12 || eigenvalue <= 0.0 {
            break;
        }
        let largest =
            vector
                .iter()
                .copied()
                .fold(0f64, |best, v| if v.abs() > best.abs() { v } else { best });
        if largest < 0.0 {
            vector.iter_mut().for_each(|v| *v = -*v);
        }
        let scale = eigenvalue.sqrt();
        for (row, v) in vector.iter().enumerate() {
            coords[row * components + component] = (v * scale) as f32;
        }
        explained[component] = eigenvalue / total;
        // Deflate, so the next power iteration finds the next component.
        for i in 0..rows {
            for j in 0..rows {
                gram[i * rows + j] -= eigenvalue * vector[i] * vector[j];
            }
        }
    }
    Ok(Projection {
        components,
        coords,
        explained_variance_ratio: explained,
    })
}

/// The largest eigenvalue of a symmetric positive semi-definite matrix and
/// its unit eigenvector, by power iteration from a fixed start.
fn leading_eigenpair(matrix: &[f64], n: usize) -> (f64, Vec<f64>) {
    // A pseudo-random fixed start: the all-ones vector (or any regular
    // pattern) can be orthogonal to the leading eigenvector of centred data.
    let mut vector: Vec<f64> = (0..n)
        .map(|i| ((i as f64 * 12.9898 + 78.233).sin() * 43_758.545_3).fract() + 0.5)
        .collect();
    normalise(&mut vector);
    let mut eigenvalue = 0.0;
    let mut next = vec![0f64; n];
    for _ in 0..10_000 {
        for (i, out) in next.iter_mut().enumerate() {
            *out = matrix[i * n..(i + 1) * n]
                .iter()
                .zip(&vector)
                .map(|(a, b)| a * b)
                .sum();
        }
        let norm = normalise(&mut next);
        let change: f64 = next
            .iter()
            .zip(&vector)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        std::mem::swap(&mut vector, &mut next);
        let converged = (norm - eigenvalue).abs() <= 1e-12 * norm.max(1e-300) && change < 1e-10;
        eigenvalue = norm;
        if converged {
            break;
        }
    }
    (eigenvalue, vector)
}

fn normalise(vector: &mut [f64]) -> f64 {
    let norm = vector.iter().map(|v| v * v).sum::<f64>().sqrt();
    if norm > 0.0 {
        vector.iter_mut().for_each(|v| *v /= norm);
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_in_wide_space_has_one_component() {
        // Points along a fixed direction in 50-d, at positions -2..=2.
        let direction: Vec<f32> = (0..50).map(|i| ((i % 7) as f32) - 3.0).collect();
        let norm = direction.iter().map(|v| v * v).sum::<f32>().sqrt();
        let values: Vec<f32> = (-2..=2)
            .flat_map(|t| direction.iter().map(move |d| 10.0 + t as f32 * d / norm))
            .collect();
        let projection = project(&values, 50, 2).unwrap();
        let first: Vec<f32> = (0..5).map(|r| projection.row(r)[0]).collect();
        // The positions come back (up to sign, fixed: largest magnitude positive).
        for (got, want) in first.iter().zip([-2.0, -1.0, 0.0, 1.0, 2.0]) {
            assert!((got.abs() - f32::abs(want)).abs() < 1e-4, "{first:?}");
        }
        assert!((projection.explained_variance_ratio[0] - 1.0).abs() < 1e-9);
        assert!((0..5).all(|r| projection.row(r)[1].abs() < 1e-4));
    }

    #[test]
    fn matches_the_known_spectrum_of_a_rectangle() {
        // The corners of a 4 × 2 rectangle: variances 4 and 1 along x and y.
        let values = [2.0, 1.0, -2.0, 1.0, -2.0, -1.0, 2.0, -1.0];
        let projection = project(&values, 2, 2).unwrap();
        let ratios = &projection.explained_variance_ratio;
        assert!(
            (ratios[0] - 0.8).abs() < 1e-9 && (ratios[1] - 0.2).abs() < 1e-9,
            "{ratios:?}"
        );
        for row in 0..4 {
            let [x, y] = [values[2 * row], values[2 * row + 1]];
            assert!((projection.row(row)[0].abs() - x.abs()).abs() < 1e-5);
            assert!((projection.row(row)[1].abs() - y.abs()).abs() < 1e-5);
        }
    }

    #[test]
    fn refuses_ragged_input() {
        assert!(project(&[1.0, 2.0, 3.0], 2, 2).is_err());
        assert!(project(&[1.0, 2.0], 2, 2).is_err());
    }
}
