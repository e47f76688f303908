//! How far two caches of one archive's frames are apart (`pvrkit cache
//! compare`): the features of another device, precision or pvrkit version
//! against a reference, over the episodes and steps both hold.

use std::collections::HashMap;
use std::path::Path;

use serde::Serialize;

use super::{Cache, Selection};
use crate::{Error, Result};

/// The differences, over every value of the rows both caches hold.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Comparison {
    pub reference_pvr: String,
    pub other_pvr: String,
    /// Episodes and rows both hold (matched by episode id and step).
    pub episodes: usize,
    pub rows: usize,
    /// Episodes of the reference the other cache lacks.
    pub missing: usize,
    pub max_abs_error: f64,
    /// The largest |value| of the reference's rows compared: the scale the
    /// error is relative to.
    pub reference_scale: f64,
    /// `max_abs_error / reference_scale`.
    pub relative_error: f64,
    /// The smallest cosine similarity of a row with its reference row.
    pub min_cosine: f64,
}

/// Compares `other` with `reference`, which must have the same feature dimension.
pub fn compare(reference: &Path, other: &Path) -> Result<Comparison> {
    let (a, b) = (Cache::open(reference)?, Cache::open(other)?);
    if a.manifest.feature_dim != b.manifest.feature_dim {
        return Err(Error::InvalidArgument(format!(
            "{} holds {}-d features, {} {}-d: not the same PVR",
            reference.display(),
            a.manifest.feature_dim,
            other.display(),
            b.manifest.feature_dim
        )));
    }
    let (fa, fb) = (
        a.load(&Selection::default())?,
        b.load(&Selection::default())?,
    );
    let by_id: HashMap<&str, &super::EpisodeSpan> = fb
        .episodes
        .iter()
        .map(|span| (span.id.as_str(), span))
        .collect();
    let mut comparison = Comparison {
        reference_pvr: a.manifest.key.pvr.clone(),
        other_pvr: b.manifest.key.pvr.clone(),
        episodes: 0,
        rows: 0,
        missing: 0,
        max_abs_error: 0.0,
        reference_scale: 0.0,
        relative_error: 0.0,
        min_cosine: 1.0,
    };
    for span in &fa.episodes {
        let Some(theirs) = by_id.get(span.id.as_str()) else {
            comparison.missing += 1;
            continue;
        };
        let steps: HashMap<u32, usize> =
            theirs.rows.clone().map(|row| (fb.step[row], row)).collect();
        comparison.episodes += 1;
        for row in span.rows.clone() {
            let Some(&their_row) = steps.get(&fa.step[row]) else {
                continue;
            };
            let (x, y) = (fa.row(row), fb.row(their_row));
            let (mut dot, mut xx, mut yy) = (0f64, 0f64, 0f64);
            for (&p, &q) in x.iter().zip(y) {
                let (p, q) = (f64::from(p), f64::from(q));
                comparison.max_abs_error = comparison.max_abs_error.max((p - q).abs());
                comparison.reference_scale = comparison.reference_scale.max(p.abs());
                dot += p * q;
                xx += p * p;
                yy += q * q;
            }
            let cosine = if xx > 0.0 && yy > 0.0 {
                dot / (xx * yy).sqrt()
            } else {
                1.0
            };
            comparison.min_cosine = comparison.min_cosine.min(cosine);
            comparison.rows += 1;
        }
    }
    if comparison.rows == 0 {
        return Err(Error::InvalidArgument(format!(
            "{} and {} hold no episode step in common",
            reference.display(),
            other.display()
        )));
    }
    comparison.relative_error = if comparison.reference_scale > 0.0 {
        comparison.max_abs_error / comparison.reference_scale
    } else {
        comparison.max_abs_error
    };
    Ok(comparison)
}
