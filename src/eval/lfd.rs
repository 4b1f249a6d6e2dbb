//! Light field descriptor and distance (Chen, Tian, Shen, Ouhyoung, "On Visual Similarity
//! Based 3D Model Retrieval", Eurographics 2003), following the protocol of the authors'
//! 3DRetrieval v1.8 code that GET3D / LION / QEMesh evaluations reuse:
//! - the mesh is centred on its bounding box and scaled to a longest side of 1, and seen
//!   through an orthographic [-1, 1]² window at 256×256;
//! - 10 camera sets, each a rotated dodecahedron; its 20 vertices form 10 antipodal pairs and
//!   a silhouette and its antipode's are mirror images with equal features, so 10 views per set;
//! - per silhouette: 35 ART coefficients (angular order 0..11 × radial order 0..2 without
//!   F00, magnitudes divided by |F00|, radius = the largest over the set's 10 images), 10
//!   Fourier descriptors of the outer contour's centroid distance (|X_k|/|X_0|, k = 1..10),
//!   circularity 4πA/P² and eccentricity ((I20−I02)² + 4 I11²)/(I20 + I02)², all capped to [0, 1]
//!   and quantized to a byte as ⌊256·v⌋ (Fourier descriptors ⌊512·v⌋), saturating at 255;
//! - distance = min over the 10×10 camera-set pairs and the 60 rotations of the dodecahedron
//!   of Σ over the 10 aligned views of (Σ|ΔART| + 2·Σ|ΔFD| + 2·|Δcirc| + |Δecc|).
//!
//! Known differences from the reference: silhouettes come from a CPU rasterizer (pixel centres
//! inside the projected triangle) instead of an OpenGL depth buffer; the ART integral uses the
//! exact basis at each pixel rather than a bilinearly interpolated 101×101 table; the contour
//! is the outer boundary of the largest 8-connected silhouette part (the reference erodes or
//! falls back to the bounding box for multi-part silhouettes); the 10 camera-set rotations are
//! drawn from a fixed seed (the reference ships 10 hand-picked sets).
use crate::geometry::{Mesh, Rng};
use glam::{DMat3, DQuat, DVec3};
use std::sync::OnceLock;

pub const IMAGE_SIZE: usize = 256;
pub const CAMERA_SETS: usize = 10;
pub const VIEWS: usize = 10;
pub const ART_COEFFS: usize = 35;
pub const FD_COEFFS: usize = 10;
/// Bytes per view: 35 ART, 10 FD, circularity, eccentricity, one zero pad byte.
pub const VIEW_BYTES: usize = 48;
const FD_START: usize = ART_COEFFS;
const CIRC: usize = FD_START + FD_COEFFS;
const ECC: usize = CIRC + 1;
const ART_ANGULAR: usize = 12;
const ART_RADIAL: usize = 3;
/// Seed of the camera-set rotations (fixed: every run and every tool using this code must
/// use the same cameras for LFD values to be comparable).
const CAMERA_SEED: u64 = 0x1fd_2003;

/// The quantized features of one shape: [camera set][view] → 48 bytes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LfdFeatures {
    pub views: Vec<[u8; VIEW_BYTES]>,
}

struct Cameras {
    /// Per camera set, the 10 view directions (unit vectors toward the camera).
    directions: Vec<[DVec3; VIEWS]>,
    /// For each of the 60 rotations of the dodecahedron, the view each view maps to.
    align: Vec<[u8; VIEWS]>,
}

fn dodecahedron_vertices() -> Vec<DVec3> {
    let phi = (1.0 + 5f64.sqrt()) / 2.0;
    let mut v = Vec::with_capacity(20);
    for sx in [-1.0, 1.0] {
        for sy in [-1.0, 1.0] {
            for sz in [-1.0, 1.0] {
                v.push(DVec3::new(sx, sy, sz));
            }
        }
    }
    for a in [-1.0, 1.0] {
        for b in [-1.0, 1.0] {
            v.push(DVec3::new(0.0, a / phi, b * phi));
            v.push(DVec3::new(a / phi, b * phi, 0.0));
            v.push(DVec3::new(a * phi, 0.0, b / phi));
        }
    }
    v.into_iter().map(|p| p.normalize()).collect()
}

fn nearest_vertex(vertices: &[DVec3], p: DVec3) -> usize {
    (0..vertices.len())
        .min_by(|&a, &b| {
            (vertices[a] - p)
                .length()
                .total_cmp(&(vertices[b] - p).length())
        })
        .unwrap()
}

fn frame(p: DVec3, q: DVec3) -> DMat3 {
    let e1 = p.normalize();
    let e2 = (q - e1 * q.dot(e1)).normalize();
    DMat3::from_cols(e1, e2, e1.cross(e2))
}

/// The 60 rotations mapping the dodecahedron onto itself: one per image (a, b) of a fixed
/// directed edge (v0, n0), with a any vertex and b any of its three neighbours.
pub fn dodecahedron_rotations() -> Vec<DMat3> {
    let v = dodecahedron_vertices();
    let edge = (0..20)
        .filter(|&j| j != 0)
        .map(|j| (v[0] - v[j]).length())
        .fold(f64::INFINITY, f64::min);
    let vr = &v;
    let neighbours = |i: usize| {
        (0..20).filter(move |&j| j != i && ((vr[i] - vr[j]).length() - edge).abs() < 1e-9)
    };
    let n0 = neighbours(0).next().unwrap();
    let source = frame(v[0], v[n0]);
    let mut out = Vec::with_capacity(60);
    for a in 0..20 {
        for b in neighbours(a) {
            out.push(frame(v[a], v[b]) * source.transpose());
        }
    }
    out
}

fn cameras() -> &'static Cameras {
    static CAMERAS: OnceLock<Cameras> = OnceLock::new();
    CAMERAS.get_or_init(|| {
        let v = dodecahedron_vertices();
        // one representative per antipodal pair, and each vertex's pair index
        let mut class_of = vec![usize::MAX; 20];
        let mut reps = Vec::new();
        for i in 0..20 {
            if class_of[i] == usize::MAX {
                let anti = nearest_vertex(&v, -v[i]);
                class_of[i] = reps.len();
                class_of[anti] = reps.len();
                reps.push(i);
            }
        }
        let align = dodecahedron_rotations()
            .iter()
            .map(|r| {
                let mut row = [0u8; VIEWS];
                for (c, &rep) in reps.iter().enumerate() {
                    row[c] = class_of[nearest_vertex(&v, *r * v[rep])] as u8;
                }
                row
            })
            .collect();
        let mut rng = Rng::new(CAMERA_SEED);
        let directions = (0..CAMERA_SETS)
            .map(|s| {
                // set 0 is the canonical dodecahedron; the others uniformly random rotations
                let q = if s == 0 {
                    DQuat::IDENTITY
                } else {
                    DQuat::from_xyzw(rng.normal(), rng.normal(), rng.normal(), rng.normal())
                        .normalize()
                };
                let mut dirs = [DVec3::ZERO; VIEWS];
                for (c, &rep) in reps.iter().enumerate() {
                    dirs[c] = q * v[rep];
                }
                dirs
            })
            .collect();
        Cameras { directions, align }
    })
}

/// The silhouette seen from `dir`: orthographic, window [-1, 1]², `IMAGE_SIZE`² pixels,
/// a pixel covered when its centre is inside a projected triangle.
pub fn render_silhouette(positions: &[DVec3], triangles: &[[u32; 3]], dir: DVec3) -> Vec<bool> {
    let up = if dir.y.abs() < 0.9 {
        DVec3::Y
    } else {
        DVec3::X
    };
    let u = up.cross(dir).normalize();
    let w = dir.cross(u);
    let half = IMAGE_SIZE as f64 / 2.0;
    let projected: Vec<(f64, f64)> = positions
        .iter()
        .map(|p| ((p.dot(u) + 1.0) * half, (p.dot(w) + 1.0) * half))
        .collect();
    let mut image = vec![false; IMAGE_SIZE * IMAGE_SIZE];
    for t in triangles {
        let [a, b, c] = [
            projected[t[0] as usize],
            projected[t[1] as usize],
            projected[t[2] as usize],
        ];
        let area = (b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0);
        if area == 0.0 || !area.is_finite() {
            continue;
        }
        let s = area.signum();
        let x0 = (a.0.min(b.0).min(c.0) - 0.5).ceil().max(0.0) as usize;
        let x1 = ((a.0.max(b.0).max(c.0) - 0.5).floor()).min(IMAGE_SIZE as f64 - 1.0);
        let y0 = (a.1.min(b.1).min(c.1) - 0.5).ceil().max(0.0) as usize;
        let y1 = ((a.1.max(b.1).max(c.1) - 0.5).floor()).min(IMAGE_SIZE as f64 - 1.0);
        if x1 < 0.0 || y1 < 0.0 {
            continue;
        }
        let edge = |p: (f64, f64), q: (f64, f64), x: f64, y: f64| {
            s * ((q.0 - p.0) * (y - p.1) - (q.1 - p.1) * (x - p.0))
        };
        for y in y0..=y1 as usize {
            let py = y as f64 + 0.5;
            for x in x0..=x1 as usize {
                let px = x as f64 + 0.5;
                if edge(a, b, px, py) >= 0.0
                    && edge(b, c, px, py) >= 0.0
                    && edge(c, a, px, py) >= 0.0
                {
                    image[y * IMAGE_SIZE + x] = true;
                }
            }
        }
    }
    image
}

/// Centre of the covered pixels' bounding box, or None for an empty image.
fn silhouette_centre(image: &[bool]) -> Option<(f64, f64)> {
    let (mut x0, mut x1, mut y0, mut y1) = (usize::MAX, 0, usize::MAX, 0);
    for (i, _) in image.iter().enumerate().filter(|(_, &c)| c) {
        let (x, y) = (i % IMAGE_SIZE, i / IMAGE_SIZE);
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    (x0 != usize::MAX).then(|| ((x0 + x1) as f64 / 2.0, (y0 + y1) as f64 / 2.0))
}

fn max_radius(image: &[bool], (cx, cy): (f64, f64)) -> f64 {
    let mut r: f64 = 0.0;
    for (i, _) in image.iter().enumerate().filter(|(_, &c)| c) {
        let (x, y) = ((i % IMAGE_SIZE) as f64, (i / IMAGE_SIZE) as f64);
        r = r.max(((x - cx).powi(2) + (y - cy).powi(2)).sqrt());
    }
    r
}

fn quantize(v: f64, scale: f64) -> u8 {
    let q = (scale * v).floor();
    if q.is_nan() || q < 0.0 {
        0
    } else {
        q.min(255.0) as u8
    }
}

/// 35 ART magnitudes |F_mn| / |F_00| in the MPEG-7 order: (m=0, n=1), (m=0, n=2), then
/// m = 1..11 each with n = 0..2. Radial basis cos(π n ρ), angular e^{-i m θ}.
fn art_coefficients(image: &[bool], (cx, cy): (f64, f64), radius: f64) -> [f64; ART_COEFFS] {
    let mut re = [[0f64; ART_RADIAL]; ART_ANGULAR];
    let mut im = [[0f64; ART_RADIAL]; ART_ANGULAR];
    let inv_r = if radius > 0.0 { 1.0 / radius } else { 0.0 };
    for (i, _) in image.iter().enumerate().filter(|(_, &c)| c) {
        let dx = (i % IMAGE_SIZE) as f64 - cx;
        let dy = (i / IMAGE_SIZE) as f64 - cy;
        let d = (dx * dx + dy * dy).sqrt();
        let rho = d * inv_r;
        if rho > 1.0 {
            continue;
        }
        let (c1, s1) = if d > 0.0 {
            (dx / d, dy / d)
        } else {
            (1.0, 0.0)
        };
        let r1 = (std::f64::consts::PI * rho).cos();
        let radial = [1.0, r1, 2.0 * r1 * r1 - 1.0];
        // cos(mθ), sin(mθ) by the angle-addition recurrence
        let (mut cm, mut sm) = (1.0, 0.0);
        for m in 0..ART_ANGULAR {
            for n in 0..ART_RADIAL {
                re[m][n] += radial[n] * cm;
                im[m][n] -= radial[n] * sm;
            }
            let next_c = cm * c1 - sm * s1;
            sm = sm * c1 + cm * s1;
            cm = next_c;
        }
    }
    let f00 = re[0][0].hypot(im[0][0]);
    let mut out = [0f64; ART_COEFFS];
    if f00 > 0.0 {
        let mut k = 0;
        for (m, n) in (1..ART_RADIAL)
            .map(|n| (0, n))
            .chain((1..ART_ANGULAR).flat_map(|m| (0..ART_RADIAL).map(move |n| (m, n))))
        {
            out[k] = re[m][n].hypot(im[m][n]) / f00;
            k += 1;
        }
    }
    out
}

const NEIGHBOURS: [(i64, i64); 8] = [
    (1, 0),
    (1, 1),
    (0, 1),
    (-1, 1),
    (-1, 0),
    (-1, -1),
    (0, -1),
    (1, -1),
];

/// Mask of the largest 8-connected group of covered pixels.
fn largest_component(image: &[bool]) -> Vec<bool> {
    let n = IMAGE_SIZE as i64;
    let mut label = vec![0u32; image.len()];
    let (mut best_label, mut best_size, mut next) = (0u32, 0usize, 1u32);
    let mut stack = Vec::new();
    for start in 0..image.len() {
        if !image[start] || label[start] != 0 {
            continue;
        }
        let mut size = 0;
        label[start] = next;
        stack.push(start);
        while let Some(p) = stack.pop() {
            size += 1;
            let (x, y) = ((p % IMAGE_SIZE) as i64, (p / IMAGE_SIZE) as i64);
            for (dx, dy) in NEIGHBOURS {
                let (qx, qy) = (x + dx, y + dy);
                if qx >= 0 && qy >= 0 && qx < n && qy < n {
                    let q = (qy * n + qx) as usize;
                    if image[q] && label[q] == 0 {
                        label[q] = next;
                        stack.push(q);
                    }
                }
            }
        }
        if size > best_size {
            best_size = size;
            best_label = next;
        }
        next += 1;
    }
    label.iter().map(|&l| l == best_label && l != 0).collect()
}

/// Outer boundary of a (single-part) mask by Moore-neighbour tracing, as pixel coordinates.
fn trace_contour(mask: &[bool]) -> Vec<(i64, i64)> {
    let n = IMAGE_SIZE as i64;
    let inside = |x: i64, y: i64| x >= 0 && y >= 0 && x < n && y < n && mask[(y * n + x) as usize];
    let Some(start) = mask.iter().position(|&c| c) else {
        return Vec::new();
    };
    let start = ((start % IMAGE_SIZE) as i64, (start / IMAGE_SIZE) as i64);
    // The raster-first pixel's west neighbour is outside the shape: enter from there.
    let start_back = 4usize;
    let (mut cur, mut back) = (start, start_back);
    let mut contour = vec![start];
    for _ in 0..4 * IMAGE_SIZE * IMAGE_SIZE {
        let mut found = None;
        for step in 1..=8 {
            let d = (back + step) % 8;
            let (x, y) = (cur.0 + NEIGHBOURS[d].0, cur.1 + NEIGHBOURS[d].1);
            if inside(x, y) {
                found = Some((d, (x, y)));
                break;
            }
        }
        let Some((d, next)) = found else { break }; // isolated pixel
                                                    // The neighbour checked just before `next` is outside and adjacent to `next`:
                                                    // express it as a direction from `next`.
        let prev_d = (d + 7) % 8;
        let outside = (cur.0 + NEIGHBOURS[prev_d].0, cur.1 + NEIGHBOURS[prev_d].1);
        let rel = (outside.0 - next.0, outside.1 - next.1);
        back = NEIGHBOURS.iter().position(|&o| o == rel).unwrap_or(4);
        cur = next;
        if cur == start && back == start_back {
            break;
        }
        if cur == start {
            // Jacob's criterion failed to fire (entered the start from another side): keep going
            // but never add the start twice in a row.
            if contour.last() != Some(&start) {
                contour.push(cur);
            }
            continue;
        }
        contour.push(cur);
    }
    contour
}

fn fourier_descriptors(image: &[bool], (cx, cy): (f64, f64)) -> [f64; FD_COEFFS] {
    let contour = trace_contour(&largest_component(image));
    let mut out = [0f64; FD_COEFFS];
    let n = contour.len();
    if n < 8 {
        return out;
    }
    let dist: Vec<f64> = contour
        .iter()
        .map(|&(x, y)| ((x as f64 - cx).powi(2) + (y as f64 - cy).powi(2)).sqrt())
        .collect();
    let magnitude = |k: usize| {
        let (mut re, mut im) = (0.0, 0.0);
        let step = -std::f64::consts::TAU * k as f64 / n as f64;
        for (t, &r) in dist.iter().enumerate() {
            let (s, c) = (step * t as f64).sin_cos();
            re += r * c;
            im += r * s;
        }
        re.hypot(im)
    };
    let dc = magnitude(0);
    if dc > 0.0 {
        for k in 1..=FD_COEFFS {
            if k < n / 2 + 1 {
                out[k - 1] = magnitude(k) / dc;
            }
        }
    }
    out
}

fn circularity(image: &[bool]) -> f64 {
    let n = IMAGE_SIZE as i64;
    let mut area = 0usize;
    let mut perimeter = 0usize;
    for (i, _) in image.iter().enumerate().filter(|(_, &c)| c) {
        area += 1;
        let (x, y) = ((i % IMAGE_SIZE) as i64, (i / IMAGE_SIZE) as i64);
        let on_edge = NEIGHBOURS.iter().any(|&(dx, dy)| {
            let (qx, qy) = (x + dx, y + dy);
            qx >= 0 && qy >= 0 && qx < n && qy < n && !image[(qy * n + qx) as usize]
        });
        perimeter += on_edge as usize;
    }
    if perimeter == 0 {
        return 0.0;
    }
    (4.0 * std::f64::consts::PI * area as f64 / (perimeter * perimeter) as f64).min(1.0)
}

fn eccentricity(image: &[bool], (cx, cy): (f64, f64)) -> f64 {
    let (mut i20, mut i02, mut i11, mut count) = (0.0, 0.0, 0.0, 0usize);
    for (i, _) in image.iter().enumerate().filter(|(_, &c)| c) {
        let dx = (i % IMAGE_SIZE) as f64 - cx;
        let dy = (i / IMAGE_SIZE) as f64 - cy;
        i20 += dx * dx;
        i02 += dy * dy;
        i11 += dx * dy;
        count += 1;
    }
    if count <= 1 || i20 + i02 <= 0.0 {
        return 0.0;
    }
    (((i20 - i02).powi(2) + 4.0 * i11 * i11) / (i20 + i02).powi(2)).min(1.0)
}

/// The LFD features of a mesh (any scale and position: it is normalized here).
pub fn lfd_features(mesh: &Mesh) -> LfdFeatures {
    let (lo, hi) = mesh.bounds().unwrap_or((DVec3::ZERO, DVec3::ZERO));
    let centre = (lo + hi) * 0.5;
    let extent = (hi - lo).max_element();
    let scale = if extent > 0.0 && extent.is_finite() {
        1.0 / extent
    } else {
        1.0
    };
    let positions: Vec<DVec3> = mesh
        .positions
        .iter()
        .map(|&p| (p - centre) * scale)
        .collect();
    let cams = cameras();
    let mut views = Vec::with_capacity(CAMERA_SETS * VIEWS);
    for set in &cams.directions {
        let images: Vec<Vec<bool>> = set
            .iter()
            .map(|&d| render_silhouette(&positions, &mesh.triangles, d))
            .collect();
        let centres: Vec<Option<(f64, f64)>> =
            images.iter().map(|im| silhouette_centre(im)).collect();
        let radius = images
            .iter()
            .zip(&centres)
            .filter_map(|(im, c)| c.map(|c| max_radius(im, c)))
            .fold(0.0, f64::max);
        for (image, centre) in images.iter().zip(&centres) {
            let mut bytes = [0u8; VIEW_BYTES];
            if let Some(c) = *centre {
                for (k, v) in art_coefficients(image, c, radius).iter().enumerate() {
                    bytes[k] = quantize(*v, 256.0);
                }
                for (k, v) in fourier_descriptors(image, c).iter().enumerate() {
                    bytes[FD_START + k] = quantize(*v, 512.0);
                }
                bytes[CIRC] = quantize(circularity(image), 256.0);
                bytes[ECC] = quantize(eccentricity(image, c), 256.0);
            }
            views.push(bytes);
        }
    }
    LfdFeatures { views }
}

fn view_cost(a: &[u8; VIEW_BYTES], b: &[u8; VIEW_BYTES]) -> u32 {
    let mut art = 0u32;
    for k in 0..ART_COEFFS {
        art += a[k].abs_diff(b[k]) as u32;
    }
    let mut fd_circ = 0u32;
    for k in FD_START..=CIRC {
        fd_circ += a[k].abs_diff(b[k]) as u32;
    }
    art + 2 * fd_circ + a[ECC].abs_diff(b[ECC]) as u32
}

/// The light field distance: an integer, 0 for identical features.
pub fn lfd_distance(a: &LfdFeatures, b: &LfdFeatures) -> u32 {
    let align = &cameras().align;
    let mut best = u32::MAX;
    let mut cost = [[0u32; VIEWS]; VIEWS];
    for sa in 0..CAMERA_SETS {
        for sb in 0..CAMERA_SETS {
            for (va, row) in cost.iter_mut().enumerate() {
                for (vb, c) in row.iter_mut().enumerate() {
                    *c = view_cost(&a.views[sa * VIEWS + va], &b.views[sb * VIEWS + vb]);
                }
            }
            for rot in align {
                let total: u32 = (0..VIEWS).map(|v| cost[rot[v] as usize][v]).sum();
                best = best.min(total);
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn rotations_form_the_dodecahedral_group() {
        let rots = dodecahedron_rotations();
        assert_eq!(rots.len(), 60);
        let v = dodecahedron_vertices();
        for r in &rots {
            assert!((r.determinant() - 1.0).abs() < 1e-9);
            for p in &v {
                let q = *r * *p;
                assert!((v[nearest_vertex(&v, q)] - q).length() < 1e-9);
            }
        }
        // all distinct, and each alignment a permutation of the 10 views
        for i in 0..60 {
            for j in 0..i {
                assert!(!(rots[i] - rots[j]).abs_diff_eq(DMat3::ZERO, 1e-9));
            }
        }
        for row in &cameras().align {
            let mut seen = [false; VIEWS];
            row.iter().for_each(|&c| seen[c as usize] = true);
            assert!(seen.iter().all(|&s| s));
        }
    }

    #[test]
    fn contour_of_a_square_is_its_border() {
        let mut image = vec![false; IMAGE_SIZE * IMAGE_SIZE];
        for y in 10..20 {
            for x in 30..40 {
                image[y * IMAGE_SIZE + x] = true;
            }
        }
        let c = trace_contour(&largest_component(&image));
        assert_eq!(c.len(), 36, "a 10×10 square has 36 border pixels");
        assert!(
            (circularity(&image) - (4.0 * std::f64::consts::PI * 100.0 / (36.0 * 36.0))).abs()
                < 1e-12
        );
        assert!(eccentricity(&image, (34.5, 14.5)) < 1e-12);
    }
}
