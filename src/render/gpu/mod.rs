//! The face render on the GPU (feature `wgpu`): a wgpu render pipeline (`shader.wgsl`)
//! that draws what [`crate::render::render`] draws — the same shaded monochrome image, mask,
//! `pix_to_face` and barycentrics — into offscreen targets, read back through a buffer with
//! rows padded to wgpu's 256-byte copy alignment.
//!
//! Conventions are the CPU renderer's, taken from where they live: vertex normals from
//! [`render::vertex_normals`], albedo, light directions and intensity from `render.rs`, the
//! raster depth offset from [`crate::camera`]. The vertex stage maps screen space `(X, Y)` (y
//! down) to clip space `(X, −Y)`, so the hardware's pixel centres — `(2j + 1)/size − 1` — are
//! exactly [`crate::camera::pixel_center_ndc`], and the depth test keeps the smallest raster
//! depth, the earlier triangle on ties (primitive order), as PyTorch3D does. What differs is the
//! coverage rule on pixel centres that lie exactly on an edge (the hardware's top-left rule
//! against PyTorch3D's strict inside test) and float rounding in the barycentrics: the
//! silhouette tolerances of `render_ref.md`, checked in `tests/gpu_render.rs`.
//!
//! The renderer works on any `wgpu::Device` + `Queue`; the pipeline shares burn's (see
//! [`GpuRenderer::new`]). Everything is async because a browser's WebGPU maps buffers
//! asynchronously; natively the futures complete at once (the device is polled to completion),
//! so `burn::tensor::try_read_sync` runs them.

mod readback;
#[cfg(test)]
mod tests;

pub use readback::*;

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};

use burn::backend::Wgpu;
use burn::tensor::wgpu::wgpu;
use burn::tensor::{Device, Tensor};
use cubecl_wgpu::{AutoCompiler, WgpuServer};
use wgpu::util::DeviceExt;

use crate::camera::{RASTER_DEPTH_OFFSET, check_points3};
use crate::error::{Result, SmirkError};
use crate::render::{self, ALBEDO, LIGHT_DIRECTIONS, LIGHT_INTENSITY, Render};

/// Raster depths (screen z + [`RASTER_DEPTH_OFFSET`]) from 0 to this map to the depth buffer's
/// [0, 1]; nearer than 0 is clipped, as PyTorch3D ignores negative depths. (The CPU rasterizer
/// has no far plane; a face in the crop has screen depths of a few units.)
pub const RASTER_FAR: f32 = 1000.0;

const SHADE_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba32Float;
const FACE_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Sint;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
/// One corner of a triangle: screen xyz, normal xyz, face index.
const CORNER_BYTES: u64 = 7 * 4;

/// The uniform block of `shader.wgsl` (`Params`).
#[repr(C)]
#[derive(Clone, Copy)]
struct Params {
    lights: [[f32; 4]; LIGHT_DIRECTIONS.len()],
    albedo: f32,
    light_intensity: f32,
    depth_offset: f32,
    depth_scale: f32,
}

impl Params {
    fn new() -> Self {
        Params {
            lights: render::unit_lights().map(|l| [l[0], l[1], l[2], 0.0]),
            albedo: ALBEDO,
            light_intensity: LIGHT_INTENSITY,
            depth_offset: RASTER_DEPTH_OFFSET,
            depth_scale: 1.0 / RASTER_FAR,
        }
    }

    fn bytes(&self) -> Vec<u8> {
        self.lights
            .iter()
            .flatten()
            .chain(&[
                self.albedo,
                self.light_intensity,
                self.depth_offset,
                self.depth_scale,
            ])
            .flat_map(|v| v.to_le_bytes())
            .collect()
    }
}

/// The WGSL source with `NUM_LIGHTS` from [`LIGHT_DIRECTIONS`].
fn shader_source() -> String {
    format!(
        "const NUM_LIGHTS: u32 = {}u;\n{}",
        LIGHT_DIRECTIONS.len(),
        include_str!("shader.wgsl")
    )
}

/// The render pipeline on one wgpu device (cheap to clone: wgpu handles).
#[derive(Debug, Clone)]
pub struct GpuRenderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::RenderPipeline,
    bind_group: wgpu::BindGroup,
}

fn gpu_error(what: &str, e: impl std::fmt::Display) -> SmirkError {
    SmirkError::Backend(format!("GPU render: {what}: {e}"))
}

/// Bytes per row of a `width`-texel copy, padded to wgpu's copy alignment.
pub fn padded_bytes_per_row(width: usize, bytes_per_texel: usize) -> usize {
    let align = wgpu::COPY_BYTES_PER_ROW_ALIGNMENT as usize;
    (width * bytes_per_texel).div_ceil(align) * align
}

impl GpuRenderer {
    /// Build the pipeline on `device` (e.g. the one burn's wgpu runtime runs on: its
    /// `WgpuSetup` from `Device::wgpu_options().init_with_setup_async()`). Shader and pipeline
    /// errors are returned, not raised on the device.
    pub async fn new(device: wgpu::Device, queue: wgpu::Queue) -> Result<Self> {
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("smirk render/gpu/shader.wgsl"),
            source: wgpu::ShaderSource::Wgsl(shader_source().into()),
        });
        let uniforms = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("smirk render params"),
            contents: &Params::new().bytes(),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("smirk render params"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }],
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("smirk render params"),
            layout: &layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: uniforms.as_entire_binding(),
            }],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("smirk render"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let attributes = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Uint32];
        let target = |format| {
            Some(wgpu::ColorTargetState {
                format,
                blend: None,
                write_mask: wgpu::ColorWrites::ALL,
            })
        };
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("smirk render"),
            layout: Some(&pipeline_layout),
            vertex: wgpu::VertexState {
                module: &module,
                entry_point: Some("vs_main"),
                compilation_options: Default::default(),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: CORNER_BYTES,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &attributes,
                })],
            },
            // Both windings: PyTorch3D culls nothing.
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::TriangleList,
                cull_mode: None,
                ..Default::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: Default::default(),
            fragment: Some(wgpu::FragmentState {
                module: &module,
                entry_point: Some("fs_main"),
                compilation_options: Default::default(),
                targets: &[target(SHADE_FORMAT), target(FACE_FORMAT)],
            }),
            multiview_mask: None,
            cache: None,
        });
        if let Some(e) = scope.pop().await {
            return Err(gpu_error("building the pipeline", e));
        }
        Ok(GpuRenderer {
            device,
            queue,
            pipeline,
            bind_group,
        })
    }

    /// The wgpu device this renders on.
    pub fn device(&self) -> &wgpu::Device {
        &self.device
    }

    /// [`render::render`] on the GPU: the same arguments, the same [`Render`].
    pub async fn render(
        &self,
        screen_vertices: &[f32],
        model_vertices: &[f32],
        faces: &[[u32; 3]],
        triangles: &[u32],
        size: usize,
    ) -> Result<Render> {
        self.draw(
            screen_vertices,
            model_vertices,
            faces,
            triangles,
            size,
            None,
        )
        .await?
        .read()
        .await
    }

    /// [`Self::render`] whose shaded image also stays on the GPU: the draw's shade target is
    /// copied, on the GPU, into the storage of a burn tensor on `device` (burn-wgpu on this
    /// renderer's wgpu device), returned as the `[1, 1, size, size]` render value (the CPU
    /// render's `image` is it in each channel). The host [`Render`] comes later from
    /// [`DrawnRender::read`], which nothing on the GPU waits for.
    ///
    /// burn has no public way to wrap a wgpu buffer in a tensor, so this goes the other way:
    /// an empty burn tensor of the padded copy layout (`size` rows of
    /// [`padded_bytes_per_row`]`(size, 16)` bytes, RGBA f32 texels), its wgpu buffer and
    /// offset from cubecl-wgpu (`Client::get_resource::<WgpuServer>`), burn's queued work
    /// flushed to the shared queue first (so whatever used that memory before is done with it
    /// when the copy lands; the kernels that read the tensor are recorded later, so they run
    /// after it), then the draw and `copy_texture_to_buffer` into it, and a slice of its value
    /// channel.
    pub async fn render_to_tensor(
        &self,
        screen_vertices: &[f32],
        model_vertices: &[f32],
        faces: &[[u32; 3]],
        triangles: &[u32],
        size: usize,
        device: &Device,
    ) -> Result<(Tensor<4>, DrawnRender)> {
        render::check_size(size)?;
        let texels = padded_bytes_per_row(size, 16) / 16;
        let target = Tensor::<3>::empty([size, texels, 4], device);
        let cube = target
            .try_into_primitive::<Wgpu>()
            .map_err(|e| gpu_error("the render's tensor is not on burn-wgpu", format!("{e:?}")))?;
        if !cube.is_contiguous() {
            return Err(gpu_error(
                "the render's tensor",
                format!("burn allocated it strided ({:?})", cube.meta.strides()),
            ));
        }
        let bytes = (size * texels * 16) as u64;
        let resource = cube
            .client
            .get_resource::<WgpuServer<AutoCompiler>>(cube.handle.clone())
            .map_err(|e| gpu_error("the render tensor's buffer", e))?;
        let (buffer, offset) = (&resource.resource().buffer, resource.resource().offset);
        if resource.resource().size < bytes || offset % 16 != 0 {
            return Err(gpu_error(
                "the render tensor's buffer",
                format!(
                    "{} bytes at offset {offset}, need {bytes} at a multiple of 16",
                    resource.resource().size
                ),
            ));
        }
        cube.client
            .flush()
            .map_err(|e| gpu_error("flushing burn's queued work", e))?;
        let drawn = self
            .draw(
                screen_vertices,
                model_vertices,
                faces,
                triangles,
                size,
                Some((buffer, offset)),
            )
            .await?;
        drop(resource);
        let value = Tensor::<3>::from_primitive::<Wgpu>(cube)
            .slice([0..size, 0..size, 3..4])
            .reshape([1, 1, size, size]);
        Ok((value, drawn))
    }

    /// Validate, draw and submit: the targets copied into a readback buffer and, with
    /// `target`, the shade target also into `target` (buffer, offset) with the same padded
    /// rows. Returns once the commands are submitted and their errors checked.
    async fn draw(
        &self,
        screen_vertices: &[f32],
        model_vertices: &[f32],
        faces: &[[u32; 3]],
        triangles: &[u32],
        size: usize,
        target: Option<(&wgpu::Buffer, u64)>,
    ) -> Result<DrawnRender> {
        if screen_vertices.len() != model_vertices.len() {
            return Err(SmirkError::shape(
                "model vertices",
                format!("{} values, as the screen vertices", screen_vertices.len()),
                format!("{} values", model_vertices.len()),
            ));
        }
        let nv = check_points3("screen vertices", screen_vertices)?;
        render::check_mesh(nv, faces, triangles)?;
        render::check_size(size)?;
        let normals = render::vertex_normals(model_vertices, faces, triangles)?;

        // Each drawn triangle's three corners, in the order given (the tie-break order).
        let mut corners = Vec::with_capacity(triangles.len() * 3 * CORNER_BYTES as usize);
        for &t in triangles {
            for &v in &faces[t as usize] {
                let k = 3 * v as usize;
                for x in screen_vertices[k..k + 3].iter().chain(&normals[k..k + 3]) {
                    corners.extend_from_slice(&x.to_le_bytes());
                }
                corners.extend_from_slice(&t.to_le_bytes());
            }
        }

        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        // No triangles: no vertex buffer (an empty one cannot be bound), the cleared targets.
        let vertex_buffer = (!triangles.is_empty()).then(|| {
            self.device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("smirk render corners"),
                    contents: &corners,
                    usage: wgpu::BufferUsages::VERTEX,
                })
        });
        let extent = wgpu::Extent3d {
            width: size as u32,
            height: size as u32,
            depth_or_array_layers: 1,
        };
        let texture = |label, format| {
            self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size: extent,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
                view_formats: &[],
            })
        };
        let shade = texture("smirk render shade", SHADE_FORMAT);
        let face = texture("smirk render face", FACE_FORMAT);
        let depth = texture("smirk render depth", DEPTH_FORMAT);
        let view = |t: &wgpu::Texture| t.create_view(&Default::default());
        let (shade_view, face_view, depth_view) = (view(&shade), view(&face), view(&depth));

        // Readback: both targets into one buffer, rows padded to the copy alignment.
        let shade_row = padded_bytes_per_row(size, 16);
        let face_row = padded_bytes_per_row(size, 4);
        let face_offset = shade_row * size;
        let readback = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("smirk render readback"),
            size: (face_offset + face_row * size) as u64,
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });

        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("smirk render"),
            });
        {
            let attachment = |view, clear| {
                Some(wgpu::RenderPassColorAttachment {
                    view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(clear),
                        store: wgpu::StoreOp::Store,
                    },
                })
            };
            // Background: barycentrics −1 and value 0, face −1, as the CPU render's.
            let background = wgpu::Color {
                r: -1.0,
                g: -1.0,
                b: -1.0,
                a: 0.0,
            };
            let no_face = wgpu::Color {
                r: -1.0,
                g: 0.0,
                b: 0.0,
                a: 0.0,
            };
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("smirk render"),
                color_attachments: &[
                    attachment(&shade_view, background),
                    attachment(&face_view, no_face),
                ],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if let Some(vertex_buffer) = &vertex_buffer {
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &self.bind_group, &[]);
                pass.set_vertex_buffer(0, vertex_buffer.slice(..));
                pass.draw(0..(triangles.len() * 3) as u32, 0..1);
            }
        }
        let copies = [
            (&shade, &readback, 0, shade_row),
            (&face, &readback, face_offset as u64, face_row),
        ];
        let on_device = target.map(|(buffer, offset)| (&shade, buffer, offset, shade_row));
        for (texture, buffer, offset, row) in copies.into_iter().chain(on_device) {
            encoder.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset,
                        bytes_per_row: Some(row as u32),
                        rows_per_image: Some(size as u32),
                    },
                },
                extent,
            );
        }
        self.queue.submit([encoder.finish()]);
        if let Some(e) = oom.pop().await {
            return Err(gpu_error("out of memory", e));
        }
        if let Some(e) = scope.pop().await {
            return Err(gpu_error("drawing", e));
        }
        Ok(DrawnRender {
            device: self.device.clone(),
            size,
            readback,
            shade_row,
            face_row,
            face_offset,
        })
    }
}
