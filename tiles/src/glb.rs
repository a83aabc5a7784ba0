//! 3D Tiles 1.1 content: one glb (binary glTF 2.0) of POINTS per tile.
//!
//! - Positions in ECEF (EPSG:4978, see [`crate::crs::to_ecef`] for the heights), stored
//!   relative to the points' centre and quantized to normalized SHORTs
//!   (`KHR_mesh_quantization`) in 1 cm steps (coarser only past a 655 m box); the node's
//!   `translation` carries the centre and its `scale` 32767 steps, so the dequantized
//!   position is `translation + scale · q / 32767`. No `RTC_CENTER` and no tile transform:
//!   the offset lives in the node only.
//! - glTF is y-up and 3D Tiles applies the y-up → z-up rotation to glTF content, so ECEF
//!   (X, Y, Z) is written as glTF (X, Z, −Y).
//! - `COLOR_0`: the orthophoto's sRGB converted to linear (glTF colours are linear), as
//!   normalized UNSIGNED_SHORTs, so the 8-bit sRGB steps survive in the dark tones.
//! - `_FEATURE_ID_0` (`EXT_mesh_features`): per point, the tree's row in the property table
//!   (FLOAT: exact up to 2^24 trees, and any tree count fits).
//! - `EXT_structural_metadata`: a schema with class `tree` and one property table with a
//!   row per tree: `id` (UINT64, the stable tree id), `height_m`, `crown_diameter_m`,
//!   `isolated` (BOOLEAN), `confidence`.
//! - An unlit material (`KHR_materials_unlit`): points carry no normals to light.
//! - The three vertex streams compressed with meshoptimizer's vertex codec
//!   (`EXT_meshopt_compression`, required; the `meshopt` crate binds the reference
//!   encoder): their views point into a fallback buffer without bytes, and the extension
//!   into the GLB buffer. The property table stays uncompressed.
//!
//! The JSON is built with `serde_json` (the extension objects are not in `gltf-json`'s
//! types, and it has no normalized SHORT positions); the binary chunk is laid out by hand:
//! every buffer view (for compressed ones: its data) starts on an 8-byte boundary (the metadata spec asks that of property
//! values; glTF asks 4 of vertex data), and each vertex attribute has its own view with a
//! `byteStride` that is a multiple of 4 (SHORT VEC3 = 6 bytes padded to 8).
//!
//! A tile without points is still a valid glb: an asset with one empty scene.

use serde_json::{Value, json};

use crate::crs;
use crate::{TileOutput, TilesError};

const SHORT: u32 = 5122;
const UNSIGNED_SHORT: u32 = 5123;
const FLOAT: u32 = 5126;
const ARRAY_BUFFER: u32 = 34962;
const POINTS: u32 = 0;
/// Largest normalized SHORT: maps to 1.0.
const Q: f64 = 32767.0;

/// The sRGB transfer function inverted (IEC 61966-2-1): an 8-bit sRGB value to linear light
/// in [0, 1].
pub fn srgb_to_linear(c: u8) -> f64 {
    let c = c as f64 / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// The finest quantization step of positions, metres: a finer one holds nothing a viewer
/// shows (points are tens of centimetres apart) and costs the vertex codec bytes (its
/// deltas grow with the step count). LAS keeps the full precision.
const POSITION_STEP_M: f64 = 0.01;

/// The quantization of positions: per axis, the centre and the step; `q · step` spans at
/// most ±32767 steps (the node's `scale` is `step · 32767`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quantization {
    pub centre: [f64; 3],
    pub step: [f64; 3],
}

impl Quantization {
    /// The box of the points (glTF axes), in steps of [`POSITION_STEP_M`] or the box's
    /// half extent / 32767 where that is larger.
    pub fn of(points: &[[f64; 3]]) -> Self {
        let (lo, hi) = crate::las::point_extent(points);
        Self {
            centre: [0, 1, 2].map(|i| (lo[i] + hi[i]) * 0.5),
            step: [0, 1, 2].map(|i| ((hi[i] - lo[i]) * 0.5 / Q).max(POSITION_STEP_M)),
        }
    }

    pub fn quantize(&self, p: [f64; 3]) -> [i16; 3] {
        [0, 1, 2].map(|i| {
            ((p[i] - self.centre[i]) / self.step[i])
                .round()
                .clamp(-Q, Q) as i16
        })
    }

    /// The node's `scale`: a normalized SHORT's 1.0 in metres.
    pub fn scale(&self) -> [f64; 3] {
        self.step.map(|s| s * Q)
    }

    /// What a glTF client computes: `translation + scale · max(q / 32767, −1)`.
    pub fn dequantize(&self, q: [i16; 3]) -> [f64; 3] {
        let scale = self.scale();
        [0, 1, 2].map(|i| self.centre[i] + scale[i] * (q[i] as f64 / Q).max(-1.0))
    }

    /// The largest dequantization error per axis: half a step.
    pub fn max_error(&self) -> [f64; 3] {
        self.step.map(|s| 0.5 * s)
    }
}

/// meshoptimizer's vertex codec over elements of `N` bytes, version 0 (the one
/// EXT_meshopt_compression specifies).
fn meshopt_encode<const N: usize>(bytes: &[u8]) -> Result<Vec<u8>, TilesError> {
    let elements: Vec<[u8; N]> = bytes
        .chunks_exact(N)
        .map(|c| c.try_into().expect("N bytes"))
        .collect();
    meshopt::encode_vertex_buffer_level(&elements, 2, Some(0)).map_err(TilesError::Meshopt)
}

/// ECEF (z up) to glTF (y up).
pub fn ecef_to_gltf(p: [f64; 3]) -> [f64; 3] {
    [p[0], p[2], -p[1]]
}

/// The binary chunk with its buffer views.
#[derive(Default)]
struct Bin {
    data: Vec<u8>,
    views: Vec<Value>,
}

impl Bin {
    /// Appends `bytes` as a new buffer view (8-byte aligned) and returns its index.
    fn view(&mut self, bytes: &[u8], stride: Option<usize>) -> usize {
        self.data.resize(self.data.len().next_multiple_of(8), 0);
        let mut v = json!({"buffer": 0, "byteOffset": self.data.len(), "byteLength": bytes.len()});
        if let Some(s) = stride {
            v["byteStride"] = json!(s);
            v["target"] = json!(ARRAY_BUFFER);
        }
        self.data.extend_from_slice(bytes);
        self.views.push(v);
        self.views.len() - 1
    }
}

/// Writes the GLB container: 12-byte header, the JSON chunk padded with spaces and the BIN
/// chunk (if any) padded with zeros, each to 4 bytes.
fn container(gltf: &Value, bin: &[u8]) -> Vec<u8> {
    let mut json = serde_json::to_vec(gltf).expect("a JSON value serialises");
    json.resize(json.len().next_multiple_of(4), b' ');
    let bin_len = bin.len().next_multiple_of(4);
    let total = 12 + 8 + json.len() + if bin.is_empty() { 0 } else { 8 + bin_len };
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json);
    if !bin.is_empty() {
        out.extend_from_slice(&(bin_len as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(bin);
        out.resize(total, 0);
    }
    out
}

fn asset() -> Value {
    json!({"version": "2.0", "generator": format!("treeon {}", env!("CARGO_PKG_VERSION"))})
}

/// The metadata schema of the trees.
fn schema() -> Value {
    let scalar = |component: &str, description: &str| json!({"type": "SCALAR", "componentType": component, "description": description});
    json!({
        "id": "treeon_trees",
        "classes": {"tree": {
            "description": "One reconstructed tree",
            "properties": {
                "id": scalar("UINT64", "Stable tree id: 1 + the apex cell's index in the height raster"),
                "height_m": scalar("FLOAT32", "Tree height above ground, metres"),
                "crown_diameter_m": scalar("FLOAT32", "Crown diameter, metres"),
                "isolated": {"type": "BOOLEAN", "description": "The crown touches no other crown"},
                "confidence": scalar("FLOAT32", "Detection confidence in [0, 1]"),
            }
        }}
    })
}

/// Encodes the trees of a tile (dataset CRS `dataset_wkt`) as a 3D Tiles 1.1 glb.
pub fn encode(out: &TileOutput, dataset_wkt: &str) -> Result<Vec<u8>, TilesError> {
    // Local maps per 16 m cell (error < 0.05 mm, well under the quantization step):
    // PROJ on every point was most of the encoding time.
    let ecef = crs::to_ecef_local(dataset_wkt, &out.dataset_points())?;
    if ecef.is_empty() {
        return Ok(container(
            &json!({"asset": asset(), "scene": 0, "scenes": [{}]}),
            &[],
        ));
    }
    let gltf_pts: Vec<[f64; 3]> = ecef.into_iter().map(ecef_to_gltf).collect();
    let quant = Quantization::of(&gltf_pts);

    // Trees without points get no row: feature ids count the features present.
    let trees: Vec<usize> = (0..out.trees.len())
        .filter(|&i| !out.clouds[i].positions.is_empty())
        .collect();
    let linear: Vec<u16> = (0..=255u8)
        .map(|c| (srgb_to_linear(c) * 65535.0).round() as u16)
        .collect();
    let n = gltf_pts.len();
    let (mut pos, mut col, mut fid) = (
        Vec::with_capacity(8 * n),
        Vec::with_capacity(8 * n),
        Vec::with_capacity(4 * n),
    );
    let (mut qmin, mut qmax) = ([i16::MAX; 3], [i16::MIN; 3]);
    let mut world = gltf_pts.iter();
    for (row, &t) in trees.iter().enumerate() {
        let cloud = &out.clouds[t];
        for (c, p) in cloud.colours.iter().zip(world.by_ref()) {
            let q = quant.quantize(*p);
            for i in 0..3 {
                qmin[i] = qmin[i].min(q[i]);
                qmax[i] = qmax[i].max(q[i]);
                pos.extend_from_slice(&q[i].to_le_bytes());
                col.extend_from_slice(&linear[c[i] as usize].to_le_bytes());
            }
            pos.extend_from_slice(&[0, 0]); // pad the 6-byte element to the 8-byte stride
            col.extend_from_slice(&[0, 0]);
            fid.extend_from_slice(&(row as f32).to_le_bytes());
        }
    }

    // The vertex streams meshopt-compressed into the GLB buffer (0); their uncompressed
    // views live in the fallback buffer (1), which has no bytes (EXT_meshopt_compression).
    let mut bin = Bin::default();
    let mut fallback = 0usize;
    let mut vertex_view =
        |bin: &mut Bin, bytes: &[u8], stride: usize| -> Result<usize, TilesError> {
            let encoded = match stride {
                8 => meshopt_encode::<8>(bytes)?,
                _ => meshopt_encode::<4>(bytes)?,
            };
            let at = bin.view(&encoded, None);
            let compressed = bin.views[at].clone();
            bin.views[at] = json!({
                "buffer": 1, "byteOffset": fallback, "byteLength": bytes.len(),
                "byteStride": stride, "target": ARRAY_BUFFER,
                "extensions": {"EXT_meshopt_compression": {
                    "buffer": 0, "byteOffset": compressed["byteOffset"],
                    "byteLength": compressed["byteLength"], "byteStride": stride,
                    "count": bytes.len() / stride, "mode": "ATTRIBUTES",
                }}
            });
            fallback += bytes.len().next_multiple_of(8);
            Ok(at)
        };
    let pos_view = vertex_view(&mut bin, &pos, 8)?;
    let col_view = vertex_view(&mut bin, &col, 8)?;
    let fid_view = vertex_view(&mut bin, &fid, 4)?;
    let rows: Vec<&crate::TileTree> = trees.iter().map(|&t| &out.trees[t]).collect();
    let f32s = |f: &dyn Fn(&crate::TileTree) -> f32| -> Vec<u8> {
        rows.iter().flat_map(|t| f(t).to_le_bytes()).collect()
    };
    let ids: Vec<u8> = rows.iter().flat_map(|t| t.id.to_le_bytes()).collect();
    // BOOLEAN values are a bitstream: row i is bit i % 8 of byte i / 8.
    let mut isolated = vec![0u8; rows.len().div_ceil(8)];
    for (i, t) in rows.iter().enumerate() {
        if t.isolated {
            isolated[i / 8] |= 1 << (i % 8);
        }
    }
    let table = json!({
        "class": "tree",
        "count": rows.len(),
        "properties": {
            "id": {"values": bin.view(&ids, None)},
            "height_m": {"values": bin.view(&f32s(&|t| t.height_m as f32), None)},
            "crown_diameter_m": {"values": bin.view(&f32s(&|t| t.crown_diameter_m as f32), None)},
            "isolated": {"values": bin.view(&isolated, None)},
            "confidence": {"values": bin.view(&f32s(&|t| t.confidence), None)},
        }
    });

    let gltf = json!({
        "asset": asset(),
        "extensionsUsed": ["KHR_mesh_quantization", "EXT_meshopt_compression", "KHR_materials_unlit", "EXT_mesh_features", "EXT_structural_metadata"],
        "extensionsRequired": ["KHR_mesh_quantization", "EXT_meshopt_compression"],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "translation": quant.centre, "scale": quant.scale()}],
        "meshes": [{"primitives": [{
            "mode": POINTS,
            "material": 0,
            "attributes": {"POSITION": 0, "COLOR_0": 1, "_FEATURE_ID_0": 2},
            "extensions": {"EXT_mesh_features": {"featureIds": [
                {"featureCount": rows.len(), "attribute": 0, "propertyTable": 0}
            ]}}
        }]}],
        "materials": [{
            "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0},
            "extensions": {"KHR_materials_unlit": {}}
        }],
        "accessors": [
            {"bufferView": pos_view, "componentType": SHORT, "normalized": true, "count": n, "type": "VEC3",
             "min": qmin, "max": qmax},
            {"bufferView": col_view, "componentType": UNSIGNED_SHORT, "normalized": true, "count": n, "type": "VEC3"},
            {"bufferView": fid_view, "componentType": FLOAT, "count": n, "type": "SCALAR"},
        ],
        "bufferViews": bin.views,
        "buffers": [
            {"byteLength": bin.data.len().next_multiple_of(4)},
            {"byteLength": fallback, "extensions": {"EXT_meshopt_compression": {"fallback": true}}},
        ],
        "extensions": {"EXT_structural_metadata": {"schema": schema(), "propertyTables": [table]}},
    });
    Ok(container(&gltf, &bin.data))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::TileTree;
    use treeon_model::TreeCloud;

    /// Splits a glb into its JSON and BIN chunks, checking the container.
    pub(crate) fn parse(glb: &[u8]) -> (Value, Vec<u8>) {
        let u32_at = |o: usize| u32::from_le_bytes(glb[o..o + 4].try_into().unwrap()) as usize;
        assert_eq!(&glb[0..4], b"glTF");
        assert_eq!(u32_at(4), 2);
        assert_eq!(u32_at(8), glb.len());
        let json_len = u32_at(12);
        assert_eq!(&glb[16..20], b"JSON");
        assert_eq!(json_len % 4, 0);
        let json: Value = serde_json::from_slice(&glb[20..20 + json_len]).unwrap();
        let rest = 20 + json_len;
        if rest == glb.len() {
            return (json, Vec::new());
        }
        let bin_len = u32_at(rest);
        assert_eq!(&glb[rest + 4..rest + 8], b"BIN\0");
        assert_eq!(bin_len % 4, 0);
        assert_eq!(rest + 8 + bin_len, glb.len());
        (json, glb[rest + 8..].to_vec())
    }

    fn tree(id: u64, x: f64, isolated: bool) -> TileTree {
        TileTree {
            id,
            x,
            y: 523_750.0,
            ground_z: 201.5,
            height_m: 12.0 + id as f64,
            crown_area_m2: 50.0,
            crown_diameter_m: 8.0,
            crown_radius_m: 4.0,
            isolated,
            confidence: 0.5,
            crown: geo::Polygon::new(geo::LineString::new(vec![]), vec![]),
            scale: 1.0,
        }
    }

    /// Ten trees along a 100 m row, a few hundred points each, one tree without points.
    pub(crate) fn output() -> TileOutput {
        let mut out = TileOutput::default();
        for t in 0..10u64 {
            out.trees
                .push(tree(1000 + t, 638_500.0 + 10.0 * t as f64, t % 3 != 0));
            let k = if t == 4 { 0 } else { 300 + t as usize };
            let positions: Vec<[f32; 3]> = (0..k)
                .map(|i| {
                    let a = i as f32 * 0.37;
                    [4.0 * a.cos(), 4.0 * a.sin(), (i % 50) as f32 * 0.3]
                })
                .collect();
            out.clouds.push(TreeCloud {
                id: 1000 + t,
                colours: (0..k)
                    .map(|i| [(i % 256) as u8, 128, 255 - (i % 256) as u8])
                    .collect(),
                normals: vec![[0.0, 0.0, 1.0]; k],
                positions,
            });
        }
        out
    }

    /// A buffer view's bytes, decoded by meshoptimizer's decoder where it is compressed.
    pub(crate) fn view(json: &Value, bin: &[u8], i: usize) -> Vec<u8> {
        let v = &json["bufferViews"][i];
        let at = |v: &Value, k: &str| v[k].as_u64().unwrap() as usize;
        let Some(m) = v["extensions"].get("EXT_meshopt_compression") else {
            return bin[at(v, "byteOffset")..at(v, "byteOffset") + at(v, "byteLength")].to_vec();
        };
        assert_eq!(v["buffer"], 1);
        assert_eq!(m["buffer"], 0);
        assert_eq!(m["mode"], "ATTRIBUTES");
        let data = &bin[at(m, "byteOffset")..at(m, "byteOffset") + at(m, "byteLength")];
        assert_eq!(meshopt::decode_vertex_version(data), Some(0));
        let out: Vec<u8> = match at(m, "byteStride") {
            8 => meshopt::decode_vertex_buffer::<[u8; 8]>(data, at(m, "count"))
                .unwrap()
                .concat(),
            4 => meshopt::decode_vertex_buffer::<[u8; 4]>(data, at(m, "count"))
                .unwrap()
                .concat(),
            s => panic!("stride {s}"),
        };
        assert_eq!(out.len(), at(v, "byteLength"));
        out
    }

    #[test]
    fn srgb_to_linear_known_values() {
        assert_eq!(srgb_to_linear(0), 0.0);
        assert_eq!(srgb_to_linear(255), 1.0);
        // Linear segment below 0.04045 (10/255 = 0.0392).
        assert!((srgb_to_linear(10) - 10.0 / 255.0 / 12.92).abs() < 1e-12);
        // sRGB 128 is 21.6 % linear light; 188 is about half.
        assert!((srgb_to_linear(128) - 0.215_861).abs() < 1e-6);
        assert!((srgb_to_linear(188) - 0.502_886).abs() < 1e-6);
        // Strictly increasing: no two 8-bit values collide in 16-bit linear.
        let q: Vec<u16> = (0..=255u8)
            .map(|c| (srgb_to_linear(c) * 65535.0).round() as u16)
            .collect();
        assert!(q.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn quantization_round_trip_within_half_a_step() {
        let pts = [
            [4_052_935.61, 4_759_201.88, -1_205_922.23],
            [4_053_061.0, 4_759_150.0, -1_205_800.5],
            [4_052_990.123, 4_759_222.456, -1_205_870.789],
        ];
        let q = Quantization::of(&pts);
        // A 125 m wide tile: 1 cm steps (2 mm would fit its ±32767 steps).
        assert_eq!(q.step, [POSITION_STEP_M; 3]);
        let bound = q.max_error();
        for p in pts {
            let back = q.dequantize(q.quantize(p));
            for i in 0..3 {
                assert!(
                    (back[i] - p[i]).abs() <= bound[i] * (1.0 + 1e-9),
                    "axis {i}: {} vs {}",
                    back[i],
                    p[i]
                );
            }
        }
        // 62.7 m each side of the centre: 6270 steps (one either way by rounding).
        assert!((q.quantize(pts[0])[0] + 6270).abs() <= 1);
        assert!((q.quantize(pts[1])[0] - 6270).abs() <= 1);
        // A box wider than 655 m takes coarser steps, the extremes on ±32767.
        let wide = [[0.0, 0.0, 0.0], [2_000.0, 1.0, 0.0]];
        let q = Quantization::of(&wide);
        assert!((q.step[0] - 1_000.0 / Q).abs() < 1e-12 && q.step[1] == POSITION_STEP_M);
        assert_eq!(q.quantize(wide[1])[0], 32767);
        assert_eq!(q.quantize(wide[0])[0], -32767);
    }

    #[test]
    fn glb_positions_colours_and_metadata() {
        let out = output();
        let glb = encode(&out, "EPSG:31287").unwrap();
        let (json, bin) = parse(&glb);
        assert_eq!(
            json["extensionsRequired"],
            json!(["KHR_mesh_quantization", "EXT_meshopt_compression"])
        );
        assert_eq!(
            json["buffers"][1]["extensions"]["EXT_meshopt_compression"]["fallback"],
            true
        );
        let n = out.point_count();
        let acc = &json["accessors"];
        assert_eq!(acc[0]["count"], n);
        assert_eq!(acc[0]["componentType"], SHORT);
        assert_eq!(acc[0]["normalized"], true);

        // Dequantize as a client would and compare with PROJ + the closed form.
        let node = &json["nodes"][0];
        let get3 = |v: &Value| [0, 1, 2].map(|i| v[i].as_f64().unwrap());
        let q = Quantization {
            centre: get3(&node["translation"]),
            step: get3(&node["scale"]).map(|s| s / Q),
        };
        let want = crs::to_ecef("EPSG:31287", &out.dataset_points()).unwrap();
        let pos = view(&json, &bin, 0);
        // The quantization's bound, plus the local transform's (< 0.05 mm, see
        // crs::to_ecef_local).
        let bound = q.max_error().map(|b| b + 5e-5);
        for (i, w) in want.iter().enumerate() {
            let e = &pos[8 * i..8 * i + 6];
            let qi = [0, 1, 2].map(|k| i16::from_le_bytes([e[2 * k], e[2 * k + 1]]));
            let g = q.dequantize(qi);
            // glTF y-up back to ECEF, and the bound of each ECEF axis.
            let back = [g[0], -g[2], g[1]];
            let b = [bound[0], bound[2], bound[1]];
            for k in 0..3 {
                assert!(
                    (back[k] - w[k]).abs() <= b[k] * 1.0001,
                    "point {i} axis {k}"
                );
            }
        }
        // Colours: linear 16-bit of the sRGB inputs.
        let col = view(&json, &bin, 1);
        let c0 = out.clouds[0].colours[5];
        let got = u16::from_le_bytes([col[40], col[41]]);
        assert_eq!(got, (srgb_to_linear(c0[0]) * 65535.0).round() as u16);

        // Feature ids: per point the row of its tree; the tree without points has no row.
        let fm =
            &json["meshes"][0]["primitives"][0]["extensions"]["EXT_mesh_features"]["featureIds"][0];
        assert_eq!(fm["featureCount"], 9);
        let fid = view(&json, &bin, 2);
        let ids: Vec<f32> = fid
            .chunks(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(ids.len(), n);
        assert_eq!(ids[0], 0.0);
        assert_eq!(*ids.last().unwrap(), 8.0);
        let per_row: Vec<usize> = (0..9)
            .map(|r| ids.iter().filter(|v| **v == r as f32).count())
            .collect();
        let expected: Vec<usize> = out
            .clouds
            .iter()
            .map(|c| c.len())
            .filter(|k| *k > 0)
            .collect();
        assert_eq!(per_row, expected);

        // The property table: one row per tree with points, in feature-id order.
        let meta = &json["extensions"]["EXT_structural_metadata"];
        let table = &meta["propertyTables"][0];
        assert_eq!(table["count"], 9);
        let p = &table["properties"];
        let bv = |name: &str| view(&json, &bin, p[name]["values"].as_u64().unwrap() as usize);
        let tree_ids: Vec<u64> = bv("id")
            .chunks(8)
            .map(|c| u64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(
            tree_ids,
            [1000, 1001, 1002, 1003, 1005, 1006, 1007, 1008, 1009]
        );
        let heights: Vec<f32> = bv("height_m")
            .chunks(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(heights[4], 12.0 + 1005.0);
        // isolated: trees 0, 3, 6, 9 are not (rows 0, 3, 5, 8).
        let bits = bv("isolated");
        let isolated: Vec<bool> = (0..9).map(|i| bits[i / 8] >> (i % 8) & 1 == 1).collect();
        assert_eq!(
            isolated,
            [false, true, true, false, true, false, true, true, false]
        );
        assert!(meta["schema"]["classes"]["tree"]["properties"]["isolated"]["type"] == "BOOLEAN");
        // Every buffer view (the compressed ones: their data) is 8-byte aligned and inside
        // the GLB buffer; the fallback views fit the fallback buffer.
        let fallback = json["buffers"][1]["byteLength"].as_u64().unwrap();
        for v in json["bufferViews"].as_array().unwrap() {
            let (v, len) = match v["extensions"].get("EXT_meshopt_compression") {
                Some(m) => {
                    let end = v["byteOffset"].as_u64().unwrap() + v["byteLength"].as_u64().unwrap();
                    assert!(end <= fallback);
                    (m, bin.len())
                }
                None => (v, bin.len()),
            };
            let o = v["byteOffset"].as_u64().unwrap() as usize;
            assert_eq!(o % 8, 0);
            assert!(o + v["byteLength"].as_u64().unwrap() as usize <= len);
        }
        // Compressed: the vertex data takes fewer bytes than its 20 per point.
        assert!(bin.len() < 20 * n, "{} bytes for {n} points", bin.len());
    }

    #[test]
    fn empty_tile_is_a_valid_glb() {
        let glb = encode(&TileOutput::default(), "EPSG:31287").unwrap();
        let (json, bin) = parse(&glb);
        assert!(bin.is_empty());
        assert_eq!(json["asset"]["version"], "2.0");
        assert_eq!(json["scenes"], json!([{}]));
        assert!(json.get("meshes").is_none());
    }
}
