//! The synthetic facility: anchors on the perimeter of a square, tags circling inside it, the
//! exact ranges between them, and the facility file (`--write-facility`) that matches them.
//!
//! Everything here is a pure function of the arguments, so the file the server runs with and
//! the ranges the load generator sends cannot disagree. The file is written with the `toml`
//! crate from the typed tables below (quoting and number formats are then the crate's job),
//! and validated with the server's own parser before it is written.

use anyhow::Context;
use belfry_proto::{AnchorId, GatewayId, TagId};
use serde::Serialize;

use crate::LoadgenArgs;

/// Anchors hang from a 3 m ceiling; tags are carried at 1 m (`tracking.tag_height_m`).
const ANCHOR_Z_M: f64 = 3.0;
pub(crate) const TAG_Z_M: f64 = 1.0;
/// Tag speed along its circle: walking pace, well inside the ETOA window of the written file.
pub(crate) const TAG_SPEED_MPS: f64 = 0.3;

/// Anchors and tag motion of the generated load: pure functions of the arguments, so the
/// facility file and the ranges cannot disagree.
#[derive(Debug)]
pub(crate) struct World {
    size_m: f64,
    pub(crate) anchors: Vec<(AnchorId, [f64; 3])>,
    pub(crate) tags: Vec<TagId>,
    /// Per tag: centre x, centre y, radius, angular speed (rad/s), phase (rad).
    motion: Vec<[f64; 5]>,
}

impl World {
    pub(crate) fn new(args: &LoadgenArgs) -> anyhow::Result<Self> {
        let s = args.size_m;
        let perimeter = 4.0 * s;
        let anchors = (0..args.anchors)
            .map(|j| {
                // Evenly along the perimeter from the corner (0, 0): four anchors are the
                // corners, any count is non-collinear.
                let d = perimeter * j as f64 / args.anchors as f64;
                let (x, y) = match (d / s) as u32 {
                    0 => (d, 0.0),
                    1 => (s, d - s),
                    2 => (3.0 * s - d, s),
                    _ => (0.0, 4.0 * s - d),
                };
                let id = AnchorId::new(&format!("A{}", j + 1))?;
                Ok((id, [x, y, ANCHOR_Z_M]))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let width = tag_width(args.all_tags());
        let tags = (0..args.all_tags())
            .map(|i| TagId::new(&format!("T{i:0width$}")).map_err(anyhow::Error::from))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let motion = (0..args.all_tags() as u64)
            .map(|i| {
                let u = |n: u64| unit(splitmix64(i.wrapping_mul(8).wrapping_add(n)));
                let r = s * 0.05 * (1.0 + 3.0 * u(2));
                [
                    s * (0.25 + 0.5 * u(0)),
                    s * (0.25 + 0.5 * u(1)),
                    r,
                    TAG_SPEED_MPS / r,
                    std::f64::consts::TAU * u(3),
                ]
            })
            .collect();
        Ok(Self {
            size_m: s,
            anchors,
            tags,
            motion,
        })
    }

    /// The exact distance from tag `i` at `tau` seconds into the run to anchor `j`.
    pub(crate) fn distance_m(&self, i: usize, tau: f64, j: usize) -> f64 {
        let [cx, cy, r, w, phi] = self.motion[i];
        let a = w * tau + phi;
        let (x, y) = (cx + r * a.cos(), cy + r * a.sin());
        let p = self.anchors[j].1;
        ((x - p[0]).powi(2) + (y - p[1]).powi(2) + (TAG_Z_M - p[2]).powi(2)).sqrt()
    }

    /// A `side x side` grid of rectangles over the square, `side = round(sqrt(n))` (none
    /// for 0).
    fn zones(&self, n: usize) -> Vec<ZoneTable> {
        if n == 0 {
            return Vec::new();
        }
        let side = ((n as f64).sqrt().round() as usize).max(1);
        let cell = self.size_m / side as f64;
        let mut out = Vec::with_capacity(side * side);
        for i in 0..side {
            for j in 0..side {
                let (x0, y0) = (i as f64 * cell, j as f64 * cell);
                out.push(ZoneTable {
                    id: format!("Z{i}-{j}"),
                    name: format!("Cell {i},{j}"),
                    polygon: vec![
                        [x0, y0],
                        [x0 + cell, y0],
                        [x0 + cell, y0 + cell],
                        [x0, y0 + cell],
                    ],
                });
            }
        }
        out
    }

    /// The facility file the server must run with for this load.
    ///
    /// # Errors
    /// The tables cannot be serialized (not expected: every value is a plain number or string).
    pub(crate) fn facility_toml(
        &self,
        args: &LoadgenArgs,
        gateways: &[GatewayId],
    ) -> anyhow::Result<String> {
        let c = self.size_m / 2.0;
        let file = FacilityFile {
            anchors: self
                .anchors
                .iter()
                .map(|(id, p)| AnchorTable {
                    id: id.as_str(),
                    position: *p,
                    ranging: "uwb",
                })
                .collect(),
            tracking: TrackingTable {
                model: "position",
                dims: 2,
                tag_height_m: TAG_Z_M,
                process_noise: 0.05,
                range_variance: 0.01,
                initial_position: [c, c],
                initial_variance: 100.0,
                init: "fixed",
                scale_correction: false,
                epoch_window_s: 0.05,
                reorder_window_s: args.reorder_window_s,
                nlos: NlosTable {
                    method: args.nlos_method.clone(),
                    max_speed_mps: 1.0,
                    window_factor: 4.0,
                },
            },
            server: ServerTable {
                http_listen: "127.0.0.1:0",
                udp_listen: "127.0.0.1:0",
            },
            storage: StorageTable {
                path: &args.db,
                store_frames: args.store_frames,
            },
            gateways: gateways
                .iter()
                .map(|g| GatewayTable {
                    id: g.as_str(),
                    key_hex: &args.key_hex,
                })
                .collect(),
            auth: AuthTable {
                read_tokens: vec![&args.token],
                admin_tokens: Vec::new(),
            },
            zones: self.zones(args.zones),
        };
        let body = toml::to_string(&file).context("the facility file")?;
        Ok(format!(
            "# Written by `belfry-loadgen --write-facility`: {} anchors on the perimeter of a\n\
             # {} m square, matching the ranges belfry-loadgen generates with the same --anchors\n\
             # and --size-m. reorder_window_s = {:?} so that the next epoch closes an epoch at\n\
             # once (a reorder window adds its own length to every estimate's delay).\n\n{body}",
            self.anchors.len(),
            self.size_m,
            args.reorder_window_s,
        ))
    }
}

// The facility file's tables, in the order and with the keys of `design.md`; only what this
// load needs. Serialized, never parsed: `belfry_core::config::Facility` is the parser.

#[derive(Serialize)]
struct FacilityFile<'a> {
    anchors: Vec<AnchorTable<'a>>,
    tracking: TrackingTable,
    server: ServerTable,
    storage: StorageTable<'a>,
    gateways: Vec<GatewayTable<'a>>,
    auth: AuthTable<'a>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    zones: Vec<ZoneTable>,
}

#[derive(Serialize)]
struct ZoneTable {
    id: String,
    name: String,
    polygon: Vec<[f64; 2]>,
}

#[derive(Serialize)]
struct AnchorTable<'a> {
    id: &'a str,
    position: [f64; 3],
    ranging: &'static str,
}

#[derive(Serialize)]
struct TrackingTable {
    model: &'static str,
    dims: u8,
    tag_height_m: f64,
    process_noise: f64,
    range_variance: f64,
    initial_position: [f64; 2],
    initial_variance: f64,
    init: &'static str,
    scale_correction: bool,
    epoch_window_s: f64,
    reorder_window_s: f64,
    nlos: NlosTable,
}

#[derive(Serialize)]
struct NlosTable {
    method: String,
    max_speed_mps: f64,
    window_factor: f64,
}

#[derive(Serialize)]
struct ServerTable {
    http_listen: &'static str,
    udp_listen: &'static str,
}

#[derive(Serialize)]
struct StorageTable<'a> {
    path: &'a str,
    store_frames: bool,
}

#[derive(Serialize)]
struct GatewayTable<'a> {
    id: &'a str,
    key_hex: &'a str,
}

#[derive(Serialize)]
struct AuthTable<'a> {
    read_tokens: Vec<&'a str>,
    admin_tokens: Vec<&'a str>,
}

/// Digits of the tag numbers, at least five so ids look alike across runs.
pub(crate) fn tag_width(tags: usize) -> usize {
    tags.saturating_sub(1).to_string().len().max(5)
}

/// A well-mixed 64-bit hash: deterministic per-tag motion without a random-number crate.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A hash mapped to [0, 1).
fn unit(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

pub(crate) fn gateway_ids(args: &LoadgenArgs) -> anyhow::Result<Vec<GatewayId>> {
    let ids: Vec<String> = if args.gateways == 1 {
        vec![args.gateway_id.clone()]
    } else {
        (1..=args.gateways)
            .map(|j| format!("{}-{j}", args.gateway_id))
            .collect()
    };
    ids.iter()
        .map(|s| GatewayId::new(s).with_context(|| format!("gateway id {s:?}")))
        .collect()
}
