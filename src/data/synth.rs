//! Procedural shapes for the five categories of the paper, so that a user with no dataset
//! (and CI) can train end to end. Each shape is a union of closed primitives that may
//! overlap, like ShapeNet parts; the parameters (proportions, part styles, optional parts)
//! are drawn from a seeded RNG, so `generate(category, seed)` is deterministic.
//!
//! Frame: y up, x is the shape's length (airplane nose, car front, rifle muzzle at +x),
//! z is its width. Sizes are in arbitrary units (prepare normalizes them).
use crate::geometry::primitives::{
    cuboid, cylinder, ellipsoid, frustum, loft, prism, rotation_about, transform,
};
use crate::geometry::{Mesh, Rng};
use crate::{Error, Result};
use glam::{DVec2, DVec3};
use std::f64::consts::{FRAC_PI_2, PI, TAU};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Category {
    Airplane,
    Car,
    Chair,
    Rifle,
    Table,
}

impl Category {
    pub const ALL: [Category; 5] = [
        Category::Airplane,
        Category::Car,
        Category::Chair,
        Category::Rifle,
        Category::Table,
    ];

    /// The ShapeNet Core v1 synset id.
    pub fn synset_id(self) -> &'static str {
        match self {
            Category::Airplane => "02691156",
            Category::Car => "02958343",
            Category::Chair => "03001627",
            Category::Rifle => "04090263",
            Category::Table => "04379243",
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Category::Airplane => "airplane",
            Category::Car => "car",
            Category::Chair => "chair",
            Category::Rifle => "rifle",
            Category::Table => "table",
        }
    }
}

impl std::fmt::Display for Category {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Category {
    type Err = Error;
    /// Accepts the word (case-insensitive, plural too) or the ShapeNet synset id.
    fn from_str(s: &str) -> Result<Self> {
        let lower = s.trim().to_ascii_lowercase();
        let word = lower.strip_suffix('s').unwrap_or(&lower);
        Category::ALL.into_iter().find(|c| c.name() == word || c.synset_id() == lower).ok_or_else(|| {
            Error::config(format!(
                "unknown category '{s}' (use airplane, car, chair, rifle, table or their ShapeNet synset ids)"
            ))
        })
    }
}

/// Generate one shape. Deterministic in (category, seed).
pub fn generate(category: Category, seed: u64) -> Mesh {
    let mut rng = Rng::derive(seed, category as u64 + 1);
    let mut parts = Parts::default();
    match category {
        Category::Airplane => airplane(&mut rng, &mut parts),
        Category::Car => car(&mut rng, &mut parts),
        Category::Chair => chair(&mut rng, &mut parts),
        Category::Rifle => rifle(&mut rng, &mut parts),
        Category::Table => table(&mut rng, &mut parts),
    }
    parts.mesh
}

#[derive(Default)]
struct Parts {
    mesh: Mesh,
}

impl Parts {
    fn add(&mut self, m: Mesh) {
        self.mesh.append(&m);
    }
    /// Add a part and its mirror image across z = 0 (left/right pairs).
    fn add_mirrored_z(&mut self, m: Mesh) {
        let mirror = glam::DAffine3::from_scale(DVec3::new(1.0, 1.0, -1.0));
        self.add(transform(&m, &mirror));
        self.add(m);
    }
}

fn pick<T: Copy>(rng: &mut Rng, items: &[T]) -> T {
    items[rng.below(items.len())]
}

/// A leg from the floor (y = 0) up to `top`, in one of the leg styles.
#[derive(Clone, Copy)]
enum LegStyle {
    Square,
    Round,
    Tapered,
    Splayed,
}

fn leg(parts: &mut Parts, style: LegStyle, foot: DVec3, top: f64, thick: f64, splay_dir: DVec3) {
    let top_point = DVec3::new(foot.x, top, foot.z);
    match style {
        LegStyle::Square => parts.add(cuboid(
            (foot + top_point) * 0.5,
            DVec3::new(thick, top * 0.5, thick),
        )),
        LegStyle::Round => parts.add(cylinder(foot, top_point, thick, 12)),
        LegStyle::Tapered => parts.add(frustum(foot, top_point, thick * 0.5, thick * 1.2, 12)),
        LegStyle::Splayed => {
            let out_foot = foot + splay_dir * (0.15 * top);
            parts.add(frustum(out_foot, top_point, thick * 0.7, thick, 10));
        }
    }
}

fn chair(rng: &mut Rng, parts: &mut Parts) {
    let width = rng.range(0.8, 1.25);
    let depth = rng.range(0.75, 1.2);
    let seat_h = rng.range(0.8, 1.15);
    let seat_t = rng.range(0.05, 0.14);
    let thick = rng.range(0.035, 0.07);
    let (hw, hd) = (width * 0.5, depth * 0.5);
    // seat: a box, or a rounded cushion (short cylinder squashed to the seat size)
    if rng.bool(0.75) {
        parts.add(cuboid(
            DVec3::new(0.0, seat_h - seat_t * 0.5, 0.0),
            DVec3::new(hd, seat_t * 0.5, hw),
        ));
    } else {
        let disc = cylinder(
            DVec3::new(0.0, seat_h - seat_t, 0.0),
            DVec3::new(0.0, seat_h, 0.0),
            1.0,
            28,
        );
        parts.add(transform(
            &disc,
            &glam::DAffine3::from_scale(DVec3::new(hd, 1.0, hw)),
        ));
    }
    let leg_top = seat_h - seat_t * 0.5;
    match rng.below(5) {
        // swivel: column and a star base
        0 => {
            let base_h = rng.range(0.06, 0.12);
            parts.add(cylinder(
                DVec3::new(0.0, base_h, 0.0),
                DVec3::new(0.0, leg_top, 0.0),
                thick * 1.1,
                14,
            ));
            let arms = pick(rng, &[4usize, 5, 5, 6]);
            let reach = rng.range(0.35, 0.5) * width.max(depth);
            for a in 0..arms {
                let t = TAU * a as f64 / arms as f64;
                let end = DVec3::new(t.cos() * reach, base_h * 0.5, t.sin() * reach);
                parts.add(cylinder(
                    DVec3::new(0.0, base_h * 0.5, 0.0),
                    end,
                    base_h * 0.45,
                    8,
                ));
                parts.add(ellipsoid(
                    end - DVec3::Y * base_h * 0.1,
                    DVec3::splat(base_h * 0.5),
                    6,
                    10,
                ));
            }
        }
        // sled: two floor rails with uprights
        1 => {
            for s in [-1.0, 1.0] {
                let z = s * (hw - thick);
                parts.add(cuboid(
                    DVec3::new(0.0, thick * 0.5, z),
                    DVec3::new(hd, thick * 0.5, thick),
                ));
                for x in [-1.0, 1.0] {
                    let foot = DVec3::new(x * (hd - thick), 0.0, z);
                    leg(parts, LegStyle::Square, foot, leg_top, thick, DVec3::ZERO);
                }
            }
        }
        style => {
            let style = [
                LegStyle::Square,
                LegStyle::Round,
                LegStyle::Tapered,
                LegStyle::Splayed,
            ][style - 2 + rng.below(2)];
            let inset = rng.range(1.0, 2.5) * thick;
            for (x, z) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                let foot = DVec3::new(x * (hd - inset), 0.0, z * (hw - inset));
                leg(
                    parts,
                    style,
                    foot,
                    leg_top,
                    thick,
                    DVec3::new(x, 0.0, z).normalize(),
                );
            }
            if rng.bool(0.4) {
                // stretchers between the legs
                let y = leg_top * rng.range(0.2, 0.45);
                for z in [-1.0, 1.0] {
                    let c = DVec3::new(0.0, y, z * (hw - inset));
                    parts.add(cuboid(c, DVec3::new(hd - inset, thick * 0.4, thick * 0.4)));
                }
            }
        }
    }
    // back, at -x
    let back_h = rng.range(0.5, 1.2);
    let tilt = rng.range(0.0, 0.3);
    let back_t = rng.range(0.04, 0.1);
    let pivot = DVec3::new(-hd + back_t * 0.5, seat_h, 0.0);
    let tilt_map = rotation_about(pivot, DVec3::Z, tilt);
    let back_center = pivot + DVec3::Y * (back_h * 0.5);
    if rng.bool(0.6) {
        let back = cuboid(
            back_center,
            DVec3::new(back_t * 0.5, back_h * 0.5, hw * rng.range(0.8, 1.0)),
        );
        parts.add(transform(&back, &tilt_map));
    } else {
        // slats: posts, a top rail and vertical bars
        let rail_h = rng.range(0.08, 0.2);
        let top = pivot + DVec3::Y * (back_h - rail_h * 0.5);
        parts.add(transform(
            &cuboid(top, DVec3::new(back_t * 0.5, rail_h * 0.5, hw)),
            &tilt_map,
        ));
        let bars = 2 + rng.below(4);
        for b in 0..bars {
            let z = -hw + thick + (2.0 * (hw - thick)) * b as f64 / (bars - 1) as f64;
            let c = pivot + DVec3::new(0.0, back_h * 0.5, z);
            let bar = cuboid(c, DVec3::new(back_t * 0.35, back_h * 0.5, thick * 0.6));
            parts.add(transform(&bar, &tilt_map));
        }
    }
    if rng.bool(0.35) {
        // arms: a rest on two supports per side
        let arm_h = rng.range(0.2, 0.35);
        let rest = cuboid(
            DVec3::new(0.0, seat_h + arm_h, hw - thick),
            DVec3::new(hd * rng.range(0.8, 1.0), thick * 0.6, thick * 1.2),
        );
        let front_post = cuboid(
            DVec3::new(hd * 0.7, seat_h + arm_h * 0.5, hw - thick),
            DVec3::new(thick, arm_h * 0.5, thick),
        );
        parts.add_mirrored_z(rest);
        parts.add_mirrored_z(front_post);
    }
}

fn table(rng: &mut Rng, parts: &mut Parts) {
    let height = rng.range(0.65, 1.1);
    let top_t = rng.range(0.04, 0.1);
    let round = rng.bool(0.35);
    let length = rng.range(1.0, 2.4);
    let width = if round {
        length
    } else {
        rng.range(0.6, 1.0) * length
    };
    let (hl, hw) = (length * 0.5, width * 0.5);
    if round {
        let top = cylinder(
            DVec3::new(0.0, height - top_t, 0.0),
            DVec3::new(0.0, height, 0.0),
            1.0,
            40,
        );
        let oval = rng.range(0.6, 1.0);
        parts.add(transform(
            &top,
            &glam::DAffine3::from_scale(DVec3::new(hl, 1.0, hl * oval)),
        ));
    } else {
        parts.add(cuboid(
            DVec3::new(0.0, height - top_t * 0.5, 0.0),
            DVec3::new(hl, top_t * 0.5, hw),
        ));
    }
    let leg_top = height - top_t * 0.5;
    let thick = rng.range(0.03, 0.07) * length.sqrt();
    if round && rng.bool(0.7) || rng.bool(0.15) {
        // pedestal: column and a base disc or cross feet
        let column_r = rng.range(0.05, 0.12);
        parts.add(cylinder(
            DVec3::new(0.0, 0.02, 0.0),
            DVec3::new(0.0, leg_top, 0.0),
            column_r,
            16,
        ));
        if rng.bool(0.5) {
            let base_r = rng.range(0.25, 0.45) * length;
            parts.add(frustum(
                DVec3::ZERO,
                DVec3::new(0.0, 0.06, 0.0),
                base_r,
                base_r * 0.7,
                28,
            ));
        } else {
            for a in 0..4 {
                let t = FRAC_PI_2 * a as f64 + PI / 4.0;
                let end = DVec3::new(t.cos(), 0.0, t.sin()) * (0.4 * length) + DVec3::Y * 0.04;
                parts.add(cylinder(DVec3::new(0.0, 0.04, 0.0), end, 0.04, 8));
            }
        }
    } else {
        let style = pick(
            rng,
            &[
                LegStyle::Square,
                LegStyle::Round,
                LegStyle::Tapered,
                LegStyle::Splayed,
            ],
        );
        let inset = rng.range(1.5, 4.0) * thick;
        let (lx, lz) = if round {
            (hl * 0.6, hl * 0.6)
        } else {
            (hl - inset, hw - inset)
        };
        for (x, z) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            leg(
                parts,
                style,
                DVec3::new(x * lx, 0.0, z * lz),
                leg_top,
                thick,
                DVec3::new(x, 0.0, z).normalize(),
            );
        }
        if rng.bool(0.4) {
            // an apron under the top
            let apron_h = rng.range(0.05, 0.12);
            let c = DVec3::new(0.0, leg_top - apron_h * 0.5, 0.0);
            parts.add(cuboid(c, DVec3::new(lx, apron_h * 0.5, lz)));
        }
        if rng.bool(0.3) {
            // a lower shelf
            let y = height * rng.range(0.15, 0.35);
            parts.add(cuboid(
                DVec3::new(0.0, y, 0.0),
                DVec3::new(lx, top_t * 0.4, lz),
            ));
        }
    }
}

/// A lifting surface from `root` (leading-edge point) along `span_dir`: an airfoil-like
/// convex section of chord `root_chord` lofted to the tip, swept back by `sweep` (in x per
/// unit of span), tapered by `taper`.
fn wing(
    root: DVec3,
    span_dir: DVec3,
    span: f64,
    root_chord: f64,
    taper: f64,
    sweep: f64,
    thickness: f64,
) -> Mesh {
    let section = |origin: DVec3, chord: f64| -> Vec<DVec3> {
        // leading edge at +x, trailing edge at -x; thickness along the plane normal
        let up = span_dir.cross(DVec3::X).normalize();
        let n = 10;
        (0..n)
            .map(|i| {
                let t = TAU * i as f64 / n as f64;
                let x = 0.5 * (1.0 + t.cos()); // 1 at the leading edge
                let camber = (t.sin()) * thickness * chord * (1.0 - 0.6 * (1.0 - x));
                origin + DVec3::X * (x - 1.0) * chord + up * camber
            })
            .collect()
    };
    let tip = root + span_dir * span - DVec3::X * (sweep * span);
    loft(&[section(root, root_chord), section(tip, root_chord * taper)])
}

fn airplane(rng: &mut Rng, parts: &mut Parts) {
    let length = rng.range(3.0, 4.5);
    let radius = rng.range(0.16, 0.3);
    // fuselage: circular sections along x, tapering to nose and tail
    let nose = rng.range(0.08, 0.2);
    let tail_up = rng.range(0.0, 0.6) * radius;
    let stations = [-0.5, -0.42, -0.3, 0.2, 0.35, 0.45, 0.5];
    let scales = [0.15, 0.45, 0.85, 1.0, 0.9, 0.55, nose];
    let rings: Vec<Vec<DVec3>> = stations
        .iter()
        .zip(scales)
        .map(|(&s, r)| {
            let lift = if s < -0.2 {
                tail_up * (-0.2 - s) / 0.3
            } else {
                0.0
            };
            let c = DVec3::new(s * length, lift, 0.0);
            (0..16)
                .map(|i| {
                    let t = TAU * i as f64 / 16.0;
                    c + DVec3::new(0.0, t.sin(), t.cos()) * (radius * r)
                })
                .collect()
        })
        .collect();
    parts.add(loft(&rings));
    // main wings
    let span = rng.range(1.4, 2.4);
    let chord = rng.range(0.45, 0.9);
    let taper = rng.range(0.25, 0.6);
    let sweep = rng.range(0.05, 0.8);
    let wing_x = rng.range(0.0, 0.2) * length;
    let wing_y = rng.range(-0.6, 0.6) * radius;
    let dihedral = rng.range(-0.05, 0.15);
    let span_dir = DVec3::new(0.0, dihedral, 1.0).normalize();
    let main = wing(
        DVec3::new(wing_x + chord * 0.5, wing_y, 0.0),
        span_dir,
        span,
        chord,
        taper,
        sweep,
        0.12,
    );
    parts.add_mirrored_z(main);
    // horizontal tail
    let tail_x = -0.42 * length;
    let tail_span = span * rng.range(0.25, 0.4);
    let tail_chord = chord * rng.range(0.4, 0.6);
    let t_tail = rng.bool(0.25);
    let fin_h = rng.range(0.4, 0.8);
    let tail_y = if t_tail {
        tail_up + fin_h * 0.9
    } else {
        tail_up
    };
    let htail = wing(
        DVec3::new(tail_x + tail_chord, tail_y, 0.0),
        DVec3::Z,
        tail_span,
        tail_chord,
        0.6,
        sweep * 0.8,
        0.1,
    );
    parts.add_mirrored_z(htail);
    // vertical fin
    let fin = wing(
        DVec3::new(tail_x + tail_chord * 1.3, tail_up, 0.0),
        DVec3::Y,
        fin_h,
        tail_chord * 1.3,
        0.55,
        sweep + 0.3,
        0.1,
    );
    parts.add(fin);
    // engines: 0, 1 or 2 pairs of nacelles under the wings
    let pairs = pick(rng, &[0usize, 1, 1, 2]);
    let eng_r = rng.range(0.08, 0.14);
    for p in 0..pairs {
        let zf = span * (0.3 + 0.3 * p as f64);
        let x = wing_x + chord * 0.5 - sweep * zf + eng_r * 2.0;
        let y = wing_y + dihedral * zf - eng_r * 1.3;
        let nacelle = frustum(
            DVec3::new(x, y, zf),
            DVec3::new(x - eng_r * 6.0, y, zf),
            eng_r,
            eng_r * 0.7,
            14,
        );
        let pylon = cuboid(
            DVec3::new(x - eng_r * 3.0, y + eng_r, zf),
            DVec3::new(eng_r * 2.0, eng_r * 0.6, eng_r * 0.2),
        );
        parts.add_mirrored_z(nacelle);
        parts.add_mirrored_z(pylon);
    }
}

fn car(rng: &mut Rng, parts: &mut Parts) {
    let length = rng.range(3.6, 5.0);
    let width = rng.range(1.6, 2.0);
    let wheel_r = rng.range(0.3, 0.42);
    let clearance = wheel_r * rng.range(0.4, 0.7);
    let body_h = rng.range(0.45, 0.75);
    let (hl, hw) = (length * 0.5, width * 0.5);
    // lower body: a side profile with sloped nose and tail, extruded across the width
    let nose_drop = rng.range(0.1, 0.35) * body_h;
    let tail_drop = rng.range(0.0, 0.25) * body_h;
    let y0 = clearance;
    let y1 = clearance + body_h;
    let body_profile = [
        DVec2::new(-hl, y0),
        DVec2::new(hl, y0),
        DVec2::new(hl, y1 - nose_drop - 0.1),
        DVec2::new(hl - 0.4, y1 - nose_drop * 0.3),
        DVec2::new(-hl + 0.2, y1 - tail_drop * 0.3),
        DVec2::new(-hl, y1 - tail_drop),
    ];
    parts.add(prism(&body_profile, DVec3::ZERO, DVec3::X, DVec3::Y, width));
    // cabin: a trapezoid (sedan / hatchback / van proportions)
    let cab_h = rng.range(0.35, 0.7);
    let cab_len = length * rng.range(0.35, 0.65);
    let cab_x = rng.range(-0.15, 0.05) * length;
    let front_slope = rng.range(0.2, 0.5) * cab_len;
    let rear_slope = rng.range(0.05, 0.4) * cab_len;
    let yb = y1 - 0.05;
    let cabin = [
        DVec2::new(cab_x - cab_len * 0.5, yb),
        DVec2::new(cab_x + cab_len * 0.5, yb),
        DVec2::new(cab_x + cab_len * 0.5 - front_slope, yb + cab_h),
        DVec2::new(cab_x - cab_len * 0.5 + rear_slope, yb + cab_h),
    ];
    parts.add(prism(
        &cabin,
        DVec3::ZERO,
        DVec3::X,
        DVec3::Y,
        width * rng.range(0.8, 0.95),
    ));
    // wheels: cylinders along z, partly inside the body
    let axle = hl - wheel_r * rng.range(1.3, 2.0);
    let wheel_w = rng.range(0.18, 0.3);
    for x in [-axle, axle] {
        let zc = hw - wheel_w * 0.4;
        let wheel = cylinder(
            DVec3::new(x, wheel_r, zc - wheel_w * 0.5),
            DVec3::new(x, wheel_r, zc + wheel_w * 0.5),
            wheel_r,
            20,
        );
        parts.add_mirrored_z(wheel);
    }
    if rng.bool(0.25) {
        // rear spoiler on two posts
        let y = y1 - tail_drop + 0.12;
        parts.add(cuboid(
            DVec3::new(-hl + 0.15, y, 0.0),
            DVec3::new(0.12, 0.025, hw * 0.85),
        ));
        let post = cuboid(
            DVec3::new(-hl + 0.15, y - 0.07, hw * 0.5),
            DVec3::new(0.03, 0.07, 0.03),
        );
        parts.add_mirrored_z(post);
    }
}

fn rifle(rng: &mut Rng, parts: &mut Parts) {
    let barrel_len = rng.range(1.6, 2.6);
    let barrel_r = rng.range(0.025, 0.05);
    let recv_len = rng.range(0.7, 1.1);
    let recv_h = rng.range(0.14, 0.24);
    let recv_w = rng.range(0.08, 0.13);
    // receiver from x = 0 to recv_len, barrel forward of it
    parts.add(cuboid(
        DVec3::new(recv_len * 0.5, 0.0, 0.0),
        DVec3::new(recv_len * 0.5, recv_h * 0.5, recv_w * 0.5),
    ));
    let by = recv_h * rng.range(0.1, 0.3);
    parts.add(cylinder(
        DVec3::new(recv_len * 0.9, by, 0.0),
        DVec3::new(recv_len + barrel_len, by, 0.0),
        barrel_r,
        12,
    ));
    if rng.bool(0.6) {
        // handguard around the rear part of the barrel
        let hg = barrel_len * rng.range(0.3, 0.6);
        parts.add(cylinder(
            DVec3::new(recv_len, by, 0.0),
            DVec3::new(recv_len + hg, by, 0.0),
            barrel_r * rng.range(2.0, 3.0),
            12,
        ));
    }
    // stock: a side profile behind the receiver
    let stock_len = rng.range(0.7, 1.1);
    let drop = rng.range(0.05, 0.25);
    let butt_h = rng.range(0.25, 0.4);
    let stock = [
        DVec2::new(0.05, recv_h * 0.45),
        DVec2::new(0.05, -recv_h * 0.45),
        DVec2::new(-stock_len, -drop - butt_h),
        DVec2::new(-stock_len, -drop + 0.02),
    ];
    parts.add(prism(
        &stock,
        DVec3::ZERO,
        DVec3::X,
        DVec3::Y,
        recv_w * rng.range(0.8, 1.1),
    ));
    // pistol grip, tilted back
    let grip_x = recv_len * rng.range(0.1, 0.3);
    let grip = cuboid(
        DVec3::new(grip_x, -recv_h * 0.5 - 0.12, 0.0),
        DVec3::new(0.05, 0.14, recv_w * 0.4),
    );
    parts.add(transform(
        &grip,
        &rotation_about(DVec3::new(grip_x, -recv_h * 0.5, 0.0), DVec3::Z, -0.35),
    ));
    // magazine: straight or curved (two tilted boxes)
    if rng.bool(0.85) {
        let mag_x = recv_len * rng.range(0.45, 0.7);
        let mag_len = rng.range(0.2, 0.45);
        let mag = cuboid(
            DVec3::new(mag_x, -recv_h * 0.5 - mag_len * 0.5 + 0.02, 0.0),
            DVec3::new(0.06, mag_len * 0.5, recv_w * 0.35),
        );
        let tilt = rng.range(0.0, 0.35);
        parts.add(transform(
            &mag,
            &rotation_about(DVec3::new(mag_x, -recv_h * 0.5, 0.0), DVec3::Z, tilt),
        ));
    }
    if rng.bool(0.5) {
        // scope on two rings
        let sy = recv_h * 0.5 + rng.range(0.08, 0.14);
        let sl = recv_len * rng.range(0.6, 0.9);
        let sr = rng.range(0.035, 0.06);
        let x0 = recv_len * 0.1;
        parts.add(cylinder(
            DVec3::new(x0, sy, 0.0),
            DVec3::new(x0 + sl, sy, 0.0),
            sr,
            14,
        ));
        parts.add(frustum(
            DVec3::new(x0 + sl, sy, 0.0),
            DVec3::new(x0 + sl + 0.12, sy, 0.0),
            sr,
            sr * 1.5,
            14,
        ));
        for f in [0.25, 0.75] {
            let x = x0 + sl * f;
            parts.add(cuboid(
                DVec3::new(x, (recv_h * 0.5 + sy) * 0.5, 0.0),
                DVec3::new(0.03, (sy - recv_h * 0.5) * 0.5, 0.025),
            ));
        }
    } else {
        // iron sight at the muzzle
        let x = recv_len + barrel_len - 0.08;
        parts.add(cuboid(
            DVec3::new(x, by + barrel_r + 0.03, 0.0),
            DVec3::new(0.02, 0.03, 0.01),
        ));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn categories_parse_from_words_and_synsets() {
        for c in Category::ALL {
            assert_eq!(c.name().parse::<Category>().unwrap(), c);
            assert_eq!(c.synset_id().parse::<Category>().unwrap(), c);
        }
        assert_eq!("Chairs".parse::<Category>().unwrap(), Category::Chair);
        assert!("sofa".parse::<Category>().is_err());
    }

    #[test]
    fn shapes_are_seeded_varied_and_positive() {
        for c in Category::ALL {
            let a = generate(c, 3);
            assert_eq!(a, generate(c, 3));
            assert_ne!(a, generate(c, 4));
            a.validate().unwrap();
            assert!(a.signed_volume() > 0.0, "{c}");
        }
    }
}
