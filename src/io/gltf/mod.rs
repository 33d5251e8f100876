//! glTF 2.0 binary (`.glb`) export of a skinned mesh with morph targets and keyframe
//! animation, from plain arrays (metres, row-major, as the rest of `io`).
//!
//! The JSON is built with `gltf-json`'s typed structures and the container written by the
//! `gltf` crate's `binary::Glb` (JSON chunk padded with spaces, BIN with zeros, both to four
//! bytes): maintained, light (serde, serde_json, byteorder) and built for wasm32 with its
//! default features off. This module lays out the binary buffer (one view per accessor, each
//! at a four-byte offset), fills the accessors' `min`/`max` where the specification requires
//! them (every `POSITION`, morph targets included, and animation inputs) and checks the input:
//! lengths, finite values, index ranges, a joint tree whose parents come first, increasing key
//! times. Nodes: the joints first (in the order given), then the mesh's node, both at the
//! scene's root as the specification asks of a skinned mesh.

use ::gltf::json::{
    self as gj, Index, Root,
    accessor::{ComponentType, GenericComponentType, Type},
    animation::{Channel, Interpolation, Property, Sampler, Target},
    buffer::{Target as ViewTarget, View},
    mesh::{Mode, MorphTarget as GjMorphTarget, Primitive, Semantic},
    scene::UnitQuaternion,
    validation::{Checked::Valid, USize64},
};

use crate::error::{Result, SmirkError};

/// A morph target: per-vertex position offsets (`V·3`) added with the mesh's weight.
#[derive(Debug, Clone, PartialEq)]
pub struct MorphTarget {
    pub name: String,
    pub positions: Vec<f32>,
}

/// The geometry: base positions, optional normals, triangles, morph targets and their default
/// weights (one per target).
#[derive(Debug, Clone, Copy)]
pub struct Mesh<'a> {
    /// `[V·3]`
    pub positions: &'a [f32],
    /// `[V·3]`, unit vectors.
    pub normals: Option<&'a [f32]>,
    pub triangles: &'a [[u32; 3]],
    pub targets: &'a [MorphTarget],
    pub weights: &'a [f32],
}

/// A joint node: its parent (an earlier joint, `None` for the root), its translation from the
/// parent and its rotation, a unit quaternion `[x, y, z, w]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    pub name: String,
    pub parent: Option<usize>,
    pub translation: [f32; 3],
    pub rotation: [f32; 4],
}

/// Linear blend skinning: the joints, each joint's inverse bind matrix (column-major 4x4, as
/// glTF stores it) and up to four influences per vertex (weights summing to one).
#[derive(Debug, Clone, PartialEq)]
pub struct Skin {
    pub joints: Vec<Joint>,
    pub inverse_bind: Vec<[f32; 16]>,
    /// `[V]`: joint indices per vertex (`JOINTS_0`).
    pub influences: Vec<[u16; 4]>,
    /// `[V]`: their weights (`WEIGHTS_0`).
    pub influence_weights: Vec<[f32; 4]>,
}

/// Keyframes at `times` (seconds, increasing), interpolated linearly (rotations by slerp).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Animation {
    pub name: String,
    pub times: Vec<f32>,
    /// `[T · targets]`: the morph weights at each key time, when animated.
    pub morph_weights: Option<Vec<f32>>,
    /// Per animated joint: its index in [`Skin::joints`] and a quaternion per key time.
    pub rotations: Vec<(usize, Vec<[f32; 4]>)>,
}

/// What one `.glb` holds: a mesh, optionally skinned, optionally animated.
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    pub name: &'a str,
    pub mesh: Mesh<'a>,
    pub skin: Option<&'a Skin>,
    pub animation: Option<&'a Animation>,
}

fn finite(what: &str, v: &[f32]) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(SmirkError::Invalid(format!(
            "{what}: value {i} is {} (not finite)",
            v[i]
        ))),
        None => Ok(()),
    }
}

fn len(what: &str, got: usize, want: usize) -> Result<()> {
    if got != want {
        return Err(SmirkError::shape(
            what,
            format!("{want} values"),
            got.to_string(),
        ));
    }
    Ok(())
}

/// Every input's length, range and finiteness; returns the vertex count.
fn check(scene: &Scene) -> Result<usize> {
    let m = &scene.mesh;
    if !m.positions.len().is_multiple_of(3) || m.positions.is_empty() {
        return Err(SmirkError::shape(
            "positions",
            "V·3 values, V > 0",
            m.positions.len().to_string(),
        ));
    }
    let v = m.positions.len() / 3;
    finite("positions", m.positions)?;
    if let Some(n) = m.normals {
        len("normals", n.len(), v * 3)?;
        finite("normals", n)?;
    }
    if let Some(bad) = m.triangles.iter().flatten().find(|&&i| i as usize >= v) {
        return Err(SmirkError::Invalid(format!(
            "triangles: vertex index {bad} out of range ({v} vertices)"
        )));
    }
    len("morph weights", m.weights.len(), m.targets.len())?;
    finite("morph weights", m.weights)?;
    for t in m.targets {
        len(
            &format!("morph target {:?}", t.name),
            t.positions.len(),
            v * 3,
        )?;
        finite(&format!("morph target {:?}", t.name), &t.positions)?;
    }
    let joints = match scene.skin {
        Some(s) => {
            for (i, j) in s.joints.iter().enumerate() {
                match j.parent {
                    None if i == 0 => {}
                    Some(p) if p < i => {}
                    _ => {
                        return Err(SmirkError::Invalid(format!(
                            "joint {i} ({}): parent {:?}; the root comes first and parents \
                             precede children",
                            j.name, j.parent
                        )));
                    }
                }
                finite(&format!("joint {}", j.name), &j.translation)?;
                finite(&format!("joint {}", j.name), &j.rotation)?;
            }
            len(
                "inverse bind matrices",
                s.inverse_bind.len(),
                s.joints.len(),
            )?;
            finite("inverse bind matrices", s.inverse_bind.as_flattened())?;
            len("JOINTS_0", s.influences.len(), v)?;
            len("WEIGHTS_0", s.influence_weights.len(), v)?;
            finite("WEIGHTS_0", s.influence_weights.as_flattened())?;
            if let Some(bad) = s
                .influences
                .iter()
                .flatten()
                .find(|&&j| j as usize >= s.joints.len())
            {
                return Err(SmirkError::Invalid(format!(
                    "JOINTS_0: joint {bad} out of range ({} joints)",
                    s.joints.len()
                )));
            }
            s.joints.len()
        }
        None => 0,
    };
    if let Some(a) = scene.animation {
        finite("animation times", &a.times)?;
        if a.times.is_empty() || a.times.windows(2).any(|w| w[1] <= w[0]) || a.times[0] < 0.0 {
            return Err(SmirkError::Invalid(
                "animation times: at least one, non-negative and strictly increasing".into(),
            ));
        }
        if let Some(w) = &a.morph_weights {
            len(
                "animated morph weights",
                w.len(),
                a.times.len() * m.targets.len(),
            )?;
            finite("animated morph weights", w)?;
        }
        for (j, q) in &a.rotations {
            if *j >= joints {
                return Err(SmirkError::Invalid(format!(
                    "animated joint {j} out of range ({joints} joints)"
                )));
            }
            len("animated rotations", q.len(), a.times.len())?;
            finite("animated rotations", q.as_flattened())?;
        }
    }
    Ok(v)
}

/// The binary buffer and the JSON accessors into it, one view each.
struct Builder {
    root: Root,
    bin: Vec<u8>,
}

impl Builder {
    /// Append `bytes` as a view and an accessor of `count` elements of `ty`.
    #[allow(clippy::too_many_arguments)]
    fn accessor(
        &mut self,
        bytes: &[u8],
        count: usize,
        component: ComponentType,
        ty: Type,
        target: Option<ViewTarget>,
        bounds: Option<(Vec<f32>, Vec<f32>)>,
    ) -> Index<gj::Accessor> {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        let offset = self.bin.len();
        self.bin.extend_from_slice(bytes);
        let view = self.root.push(View {
            buffer: Index::new(0),
            byte_length: USize64::from(bytes.len()),
            byte_offset: Some(USize64::from(offset)),
            byte_stride: None,
            name: None,
            target: target.map(Valid),
            extensions: None,
            extras: Default::default(),
        });
        let (min, max) = match bounds {
            Some((lo, hi)) => (Some(lo.into()), Some(hi.into())),
            None => (None, None),
        };
        self.root.push(gj::Accessor {
            buffer_view: Some(view),
            byte_offset: None,
            count: USize64::from(count),
            component_type: Valid(GenericComponentType(component)),
            extensions: None,
            extras: Default::default(),
            type_: Valid(ty),
            min,
            max,
            name: None,
            normalized: false,
            sparse: None,
        })
    }

    /// `f32` elements of `width` components (`ty`), with their per-component bounds if asked.
    fn floats(
        &mut self,
        v: &[f32],
        width: usize,
        ty: Type,
        target: Option<ViewTarget>,
        bounded: bool,
    ) -> Index<gj::Accessor> {
        let bounds = bounded.then(|| bounds(v, width));
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.accessor(
            &bytes,
            v.len() / width,
            ComponentType::F32,
            ty,
            target,
            bounds,
        )
    }
}

/// Per-component minimum and maximum of `v`, `width` components per element.
fn bounds(v: &[f32], width: usize) -> (Vec<f32>, Vec<f32>) {
    let mut lo = vec![f32::INFINITY; width];
    let mut hi = vec![f32::NEG_INFINITY; width];
    for e in v.chunks_exact(width) {
        for k in 0..width {
            lo[k] = lo[k].min(e[k]);
            hi[k] = hi[k].max(e[k]);
        }
    }
    (lo, hi)
}

fn extras(value: serde_json::Value) -> Result<gj::Extras> {
    let raw = serde_json::value::to_raw_value(&value)
        .map_err(|e| SmirkError::Invalid(format!("glTF extras: {e}")))?;
    Ok(Some(raw))
}

/// The `.glb` bytes of `scene`, or an error naming the first bad input.
pub fn to_glb(scene: &Scene) -> Result<Vec<u8>> {
    let v = check(scene)?;
    let m = &scene.mesh;
    let mut b = Builder {
        root: Root {
            asset: gj::Asset {
                generator: Some(format!("smirk-rs {}", env!("CARGO_PKG_VERSION"))),
                ..Default::default()
            },
            ..Default::default()
        },
        bin: Vec::new(),
    };
    let array = Some(ViewTarget::ArrayBuffer);
    let mut attributes = std::collections::BTreeMap::new();
    let pos = b.floats(m.positions, 3, Type::Vec3, array, true);
    attributes.insert(Valid(Semantic::Positions), pos);
    if let Some(n) = m.normals {
        let acc = b.floats(n, 3, Type::Vec3, array, false);
        attributes.insert(Valid(Semantic::Normals), acc);
    }
    if let Some(s) = scene.skin {
        let bytes: Vec<u8> = s
            .influences
            .iter()
            .flatten()
            .flat_map(|j| j.to_le_bytes())
            .collect();
        let acc = b.accessor(&bytes, v, ComponentType::U16, Type::Vec4, array, None);
        attributes.insert(Valid(Semantic::Joints(0)), acc);
        let acc = b.floats(
            s.influence_weights.as_flattened(),
            4,
            Type::Vec4,
            array,
            false,
        );
        attributes.insert(Valid(Semantic::Weights(0)), acc);
    }
    let idx: Vec<u8> = m
        .triangles
        .iter()
        .flatten()
        .flat_map(|i| i.to_le_bytes())
        .collect();
    let indices = b.accessor(
        &idx,
        m.triangles.len() * 3,
        ComponentType::U32,
        Type::Scalar,
        Some(ViewTarget::ElementArrayBuffer),
        None,
    );
    let targets: Vec<GjMorphTarget> = m
        .targets
        .iter()
        .map(|t| GjMorphTarget {
            positions: Some(b.floats(&t.positions, 3, Type::Vec3, array, true)),
            normals: None,
            tangents: None,
        })
        .collect();
    let names: Vec<&str> = m.targets.iter().map(|t| t.name.as_str()).collect();
    let mesh = b.root.push(gj::Mesh {
        extensions: None,
        extras: if names.is_empty() {
            None
        } else {
            extras(serde_json::json!({ "targetNames": names }))?
        },
        name: Some(scene.name.to_string()),
        primitives: vec![Primitive {
            attributes,
            extensions: None,
            extras: Default::default(),
            indices: Some(indices),
            material: None,
            mode: Valid(Mode::Triangles),
            targets: (!targets.is_empty()).then_some(targets),
        }],
        weights: (!m.weights.is_empty()).then(|| m.weights.to_vec()),
    });

    let mut scene_nodes = Vec::new();
    let skin = match scene.skin {
        Some(s) => {
            // Joint nodes are 0..J, in order, so a joint's index is its node's.
            for (i, j) in s.joints.iter().enumerate() {
                let children: Vec<Index<gj::Node>> = (i + 1..s.joints.len())
                    .filter(|&c| s.joints[c].parent == Some(i))
                    .map(|c| Index::new(c as u32))
                    .collect();
                b.root.push(gj::Node {
                    name: Some(j.name.clone()),
                    children: (!children.is_empty()).then_some(children),
                    translation: Some(j.translation),
                    rotation: Some(UnitQuaternion(j.rotation)),
                    ..Default::default()
                });
            }
            scene_nodes.push(Index::new(0));
            let ibm = b.floats(s.inverse_bind.as_flattened(), 16, Type::Mat4, None, false);
            Some(b.root.push(gj::Skin {
                extensions: None,
                extras: Default::default(),
                inverse_bind_matrices: Some(ibm),
                joints: (0..s.joints.len() as u32).map(Index::new).collect(),
                name: Some(format!("{} skin", scene.name)),
                skeleton: Some(Index::new(0)),
            }))
        }
        None => None,
    };
    let mesh_node = b.root.push(gj::Node {
        name: Some(scene.name.to_string()),
        mesh: Some(mesh),
        skin,
        ..Default::default()
    });
    scene_nodes.push(mesh_node);
    if let Some(a) = scene.animation {
        animation(&mut b, a, mesh_node, m.targets.len());
    }
    let sc = b.root.push(gj::Scene {
        extensions: None,
        extras: Default::default(),
        name: Some(scene.name.to_string()),
        nodes: scene_nodes,
    });
    b.root.scene = Some(sc);
    while !b.bin.len().is_multiple_of(4) {
        b.bin.push(0);
    }
    b.root.push(gj::Buffer {
        byte_length: USize64::from(b.bin.len()),
        name: None,
        uri: None,
        extensions: None,
        extras: Default::default(),
    });
    let json = gj::serialize::to_vec(&b.root)
        .map_err(|e| SmirkError::Invalid(format!("glTF JSON: {e}")))?;
    let glb = ::gltf::binary::Glb {
        header: ::gltf::binary::Header {
            magic: *b"glTF",
            version: 2,
            length: 0, // to_vec computes it
        },
        json: json.into(),
        bin: Some(b.bin.into()),
    };
    glb.to_vec()
        .map_err(|e| SmirkError::Invalid(format!("writing the GLB container: {e}")))
}

/// One LINEAR sampler per animated property: the morph weights of `mesh_node`, each joint's
/// rotation.
fn animation(b: &mut Builder, a: &Animation, mesh_node: Index<gj::Node>, targets: usize) {
    let input = b.floats(&a.times, 1, Type::Scalar, None, true);
    let mut samplers = Vec::new();
    let mut channels = Vec::new();
    let mut add = |output: Index<gj::Accessor>, node: Index<gj::Node>, path: Property| {
        let sampler = Index::new(samplers.len() as u32);
        samplers.push(Sampler {
            extensions: None,
            extras: Default::default(),
            input,
            interpolation: Valid(Interpolation::Linear),
            output,
        });
        channels.push(Channel {
            sampler,
            target: Target {
                extensions: None,
                extras: Default::default(),
                node,
                path: Valid(path),
            },
            extensions: None,
            extras: Default::default(),
        });
    };
    if let Some(w) = a.morph_weights.as_ref().filter(|_| targets > 0) {
        let out = b.floats(w, 1, Type::Scalar, None, false);
        add(out, mesh_node, Property::MorphTargetWeights);
    }
    for (j, q) in &a.rotations {
        let out = b.floats(q.as_flattened(), 4, Type::Vec4, None, false);
        add(out, Index::new(*j as u32), Property::Rotation);
    }
    b.root.push(gj::Animation {
        extensions: None,
        extras: Default::default(),
        channels,
        name: Some(a.name.clone()),
        samplers,
    });
}

#[cfg(test)]
mod tests;
