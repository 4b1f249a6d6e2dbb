//! Why an extraction came out empty, in words a user can act on: the input encloses no
//! volume (a single open triangle, a flat sheet, the points of a flat PoNQ) or it
//! collapses under the normalisation into [-1, 1]³ (a stray 1e30 coordinate).
use super::check::is_degenerate;
use super::extract::ExtractInput;
use super::predicates::{collinear, orient};
use crate::geometry::Mesh;
use glam::DVec3;

/// Whether every point lies in one plane (or on one line, or is one point), exactly.
fn coplanar(points: &[DVec3]) -> bool {
    let Some(&a) = points.first() else {
        return true;
    };
    let Some(&b) = points.iter().find(|&&p| p != a) else {
        return true;
    };
    let Some(&c) = points.iter().find(|&&p| !collinear(a, b, p)) else {
        return true;
    };
    points.iter().all(|&p| orient(a, b, c, p) == 0.0)
}

/// Edges used by exactly one face.
fn boundary_edges(mesh: &Mesh) -> usize {
    let mut e: Vec<(u32, u32)> = mesh
        .triangles
        .iter()
        .flat_map(|t| (0..3).map(move |k| (t[k].min(t[(k + 1) % 3]), t[k].max(t[(k + 1) % 3]))))
        .collect();
    e.sort_unstable();
    let mut count = 0;
    let mut i = 0;
    while i < e.len() {
        let j = (i..e.len()).find(|&j| e[j] != e[i]).unwrap_or(e.len());
        count += (j - i == 1) as usize;
        i = j;
    }
    count
}

/// The reason a remesh of `input` (as loaded) produced no faces; `normalized` is the same
/// mesh in the [-1, 1] frame the pipeline ran in.
pub fn empty_remesh_reason(input: &Mesh, normalized: &Mesh) -> String {
    let faces = |m: &Mesh| {
        (0..m.triangles.len())
            .filter(|&t| !is_degenerate(m.triangle(t)))
            .count()
    };
    let (before, after) = (faces(input), faces(normalized));
    if after * 2 < before || normalized.surface_area() < 1e-12 {
        let (lo, hi) = input.bounds().unwrap_or((DVec3::ZERO, DVec3::ZERO));
        let far = input
            .positions
            .iter()
            .copied()
            .max_by(|a, b| a.abs().max_element().total_cmp(&b.abs().max_element()))
            .unwrap_or(DVec3::ZERO);
        return format!(
            "the shape collapses under normalisation: its bounding box spans {:.3e} (from {lo} to {hi}), so scaled into [-1, 1]³ only {after} of its {before} faces keep any area (total area {:.3e}); a stray far-away vertex such as [{:e}, {:e}, {:e}] is the usual cause: remove it or rescale the file",
            (hi - lo).max_element(),
            normalized.surface_area(),
            far.x,
            far.y,
            far.z
        );
    }
    if coplanar(&input.positions) {
        return format!(
            "the input encloses no volume: all {} of its faces lie in one plane (a flat sheet or a single triangle), and a watertight remesh needs a surface around a solid",
            input.triangles.len()
        );
    }
    let open = boundary_edges(input);
    if open > 0 {
        return format!(
            "the input encloses no volume the extraction could find: it is an open surface ({open} boundary edges, signed volume {:.3e} in the [-1, 1] frame); close it or give it thickness",
            normalized.signed_volume()
        );
    }
    "the extraction labelled no tet inside (are the faces oriented consistently, with normals pointing out?)".to_string()
}

/// The reason an extraction of `input` produced no faces.
pub fn empty_extraction_reason(input: &ExtractInput) -> String {
    let finite: Vec<DVec3> = input
        .points
        .iter()
        .copied()
        .filter(|p| p.is_finite())
        .collect();
    if finite.len() < 4 {
        return format!(
            "the PoNQ has {} finite points; at least 4 off one plane are needed to enclose a volume",
            finite.len()
        );
    }
    if coplanar(&finite) {
        return format!(
            "the PoNQ encloses no volume: all {} of its points lie in one plane (a flat sheet)",
            finite.len()
        );
    }
    let zero = input
        .normals
        .iter()
        .filter(|n| !(n.length_squared() > 0.25))
        .count();
    if zero * 2 > input.points.len() {
        return format!(
            "the extraction labelled no tet inside: {zero} of the {} points have no usable normal (zero or cancelled), so no tet gets inside votes",
            input.points.len()
        );
    }
    format!(
        "the extraction labelled no tet inside: none of the {} points' normals vote a Delaunay tet inside (do the normals point outward? is grid_scale {} the PoNQ's resolution?)",
        input.points.len(),
        input.grid_scale
    )
}
