//! The renderer proper: pipelines, mesh upload, batched drawing and read-back.

use std::collections::HashMap;
use std::num::NonZeroU64;
use std::ops::Range;
use std::sync::Mutex;

use wgpu::util::DeviceExt;

use super::device::{self, GpuContext};
use super::images::{ImageBatch, VIEW_LEN};
use super::{IMAGE_SIZE, RenderError, RenderSettings};
use crate::camera::{Pose, projection_matrix};
use crate::mesh::{Mesh, Texture, Vertex};

const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
/// Bytes of one view in the planar `f32` output.
const VIEW_BYTES: u64 = (VIEW_LEN * size_of::<f32>()) as u64;
/// Views per submission at most: bounds the read-back buffers (≈ 177 MB); larger batches are
/// rendered in several submissions.
const MAX_VIEWS_PER_SUBMISSION: usize = 1024;
/// Workgroup side of `shaders/pack.wgsl`.
const PACK_WORKGROUP: u32 = 8;

/// Per-view uniform block of `shaders/mesh.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ViewUniform {
    view_proj: [[f32; 4]; 4],
    light_dir: [f32; 4],
    lighting: [f32; 4],
}

/// Uniform block of `shaders/pack.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct PackUniform {
    columns: u32,
    views: u32,
    size: u32,
    _pad: u32,
}

/// A mesh uploaded to the renderer's device, ready to be drawn any number of times.
///
/// Only the [`Renderer`] that uploaded it may draw it.
pub struct GpuMesh {
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    /// One material bind group and index range per part.
    parts: Vec<(wgpu::BindGroup, Range<u32>)>,
    /// Open surfaces are drawn with both faces; closed ones cull back faces.
    two_sided: bool,
    triangles: usize,
}

impl GpuMesh {
    /// Number of triangles drawn per view.
    pub fn triangle_count(&self) -> usize {
        self.triangles
    }

    /// Whether both faces are drawn (the mesh is not closed, so its inside may show).
    pub fn is_two_sided(&self) -> bool {
        self.two_sided
    }
}

/// One view to render: which mesh, from which camera pose.
#[derive(Clone, Copy)]
pub struct View<'a> {
    /// The mesh to draw.
    pub mesh: &'a GpuMesh,
    /// The camera.
    pub pose: Pose,
}

/// Render targets of one atlas size, kept between calls.
struct AtlasTargets {
    multisampled: Option<wgpu::TextureView>,
    resolved: wgpu::TextureView,
    depth: wgpu::TextureView,
}

/// Buffers that grow with the largest batch seen and are reused after that.
#[derive(Default)]
struct Scratch {
    view_uniforms: Option<(wgpu::Buffer, wgpu::BindGroup, usize)>,
    pack_uniforms: Option<(wgpu::Buffer, usize)>,
    output: Option<(wgpu::Buffer, wgpu::Buffer, usize)>,
    atlases: HashMap<(u32, u32), AtlasTargets>,
}

/// The offscreen renderer: one device, its pipelines, and reusable buffers.
pub struct Renderer {
    gpu: GpuContext,
    settings: RenderSettings,
    uniform_stride: u64,
    view_layout: wgpu::BindGroupLayout,
    material_layout: wgpu::BindGroupLayout,
    pack_layout: wgpu::BindGroupLayout,
    culled_pipeline: wgpu::RenderPipeline,
    two_sided_pipeline: wgpu::RenderPipeline,
    pack_pipeline: wgpu::ComputePipeline,
    sampler: wgpu::Sampler,
    white: wgpu::TextureView,
    scratch: Mutex<Scratch>,
}

impl Renderer {
    /// Opens the preferred adapter (a real GPU, else lavapipe) and builds the pipelines.
    pub fn new(settings: RenderSettings) -> Result<Self, RenderError> {
        Self::with_context(device::open()?, settings)
    }

    /// Builds the renderer on a device opened elsewhere (for example the one burn's wgpu backend
    /// trains on, so rendered images never leave the GPU).
    pub fn with_context(gpu: GpuContext, settings: RenderSettings) -> Result<Self, RenderError> {
        validate_settings(&settings)?;
        let device = &gpu.device;
        let uniform_stride = u64::from(device.limits().min_uniform_buffer_offset_alignment)
            .max(size_of::<ViewUniform>() as u64);
        let view_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("view"),
            entries: &[uniform_entry(0, wgpu::ShaderStages::VERTEX_FRAGMENT, true)],
        });
        let material_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("material"),
            entries: &[
                uniform_entry(0, wgpu::ShaderStages::FRAGMENT, false),
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let pack_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("pack"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: false },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage { read_only: false },
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
                uniform_entry(2, wgpu::ShaderStages::COMPUTE, true),
            ],
        });

        let mesh_shader = device.create_shader_module(wgpu::include_wgsl!("../../shaders/mesh.wgsl"));
        let mesh_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("mesh"),
            bind_group_layouts: &[Some(&view_layout), Some(&material_layout)],
            immediate_size: 0,
        });
        let samples = settings.msaa_samples;
        let mesh_pipeline = |cull_mode, label| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(label),
                layout: Some(&mesh_layout),
                vertex: wgpu::VertexState {
                    module: &mesh_shader,
                    entry_point: Some("vs_main"),
                    compilation_options: Default::default(),
                    buffers: &[Some(wgpu::VertexBufferLayout {
                        array_stride: size_of::<Vertex>() as u64,
                        step_mode: wgpu::VertexStepMode::Vertex,
                        attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x2],
                    })],
                },
                primitive: wgpu::PrimitiveState {
                    topology: wgpu::PrimitiveTopology::TriangleList,
                    front_face: wgpu::FrontFace::Ccw,
                    cull_mode,
                    ..Default::default()
                },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    depth_write_enabled: Some(true),
                    depth_compare: Some(wgpu::CompareFunction::Less),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: wgpu::MultisampleState {
                    count: samples,
                    ..Default::default()
                },
                fragment: Some(wgpu::FragmentState {
                    module: &mesh_shader,
                    entry_point: Some("fs_main"),
                    compilation_options: Default::default(),
                    targets: &[Some(COLOR_FORMAT.into())],
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        let culled_pipeline = mesh_pipeline(Some(wgpu::Face::Back), "mesh (closed)");
        let two_sided_pipeline = mesh_pipeline(None, "mesh (two-sided)");

        let pack_shader = device.create_shader_module(wgpu::include_wgsl!("../../shaders/pack.wgsl"));
        let pack_pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("pack"),
            bind_group_layouts: &[Some(&pack_layout)],
            immediate_size: 0,
        });
        let pack_pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("pack"),
            layout: Some(&pack_pipeline_layout),
            module: &pack_shader,
            entry_point: Some("cs_main"),
            compilation_options: Default::default(),
            cache: None,
        });
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("diffuse"),
            address_mode_u: wgpu::AddressMode::Repeat,
            address_mode_v: wgpu::AddressMode::Repeat,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            mipmap_filter: wgpu::MipmapFilterMode::Linear,
            ..Default::default()
        });
        let white_texture = Texture::new(1, 1, vec![255; 4]).expect("1×1 RGBA is 4 bytes");
        let white = upload_texture(&gpu, &white_texture);
        tracing::info!(adapter = %device::describe(&gpu.info), msaa = samples, "renderer ready");
        Ok(Self {
            gpu,
            settings,
            uniform_stride,
            view_layout,
            material_layout,
            pack_layout,
            culled_pipeline,
            two_sided_pipeline,
            pack_pipeline,
            sampler,
            white,
            scratch: Mutex::new(Scratch::default()),
        })
    }

    /// The adapter this renderer draws on.
    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.gpu.info
    }

    /// The settings it was built with.
    pub fn settings(&self) -> &RenderSettings {
        &self.settings
    }

    /// Uploads a mesh: vertex and index buffers, and one material (colour + mipmapped texture)
    /// per part. Closed meshes are drawn with back faces culled, open ones two-sided.
    pub fn upload(&self, mesh: &Mesh) -> GpuMesh {
        let device = &self.gpu.device;
        let vertices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("vertices"),
            contents: bytemuck::cast_slice(mesh.vertices()),
            usage: wgpu::BufferUsages::VERTEX,
        });
        let indices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("indices"),
            contents: bytemuck::cast_slice(mesh.indices()),
            usage: wgpu::BufferUsages::INDEX,
        });
        let textures: Vec<Option<wgpu::TextureView>> = mesh
            .materials()
            .iter()
            .map(|m| m.texture.as_ref().map(|t| upload_texture(&self.gpu, t)))
            .collect();
        let parts = mesh
            .parts()
            .iter()
            .map(|part| {
                let material = &mesh.materials()[part.material];
                let texture = textures[part.material].as_ref();
                let [r, g, b] = material.diffuse;
                let uniform = [r, g, b, if texture.is_some() { 1.0 } else { 0.0 }];
                let buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("material"),
                    contents: bytemuck::cast_slice(&uniform),
                    usage: wgpu::BufferUsages::UNIFORM,
                });
                let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some(&material.name),
                    layout: &self.material_layout,
                    entries: &[
                        wgpu::BindGroupEntry {
                            binding: 0,
                            resource: buffer.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 1,
                            resource: wgpu::BindingResource::TextureView(
                                texture.unwrap_or(&self.white),
                            ),
                        },
                        wgpu::BindGroupEntry {
                            binding: 2,
                            resource: wgpu::BindingResource::Sampler(&self.sampler),
                        },
                    ],
                });
                (
                    bind_group,
                    part.first_index..part.first_index + part.index_count,
                )
            })
            .collect();
        GpuMesh {
            vertices,
            indices,
            parts,
            two_sided: !mesh.is_watertight(),
            triangles: mesh.triangle_count(),
        }
    }

    /// Renders `mesh` from each of `poses`.
    pub fn render_poses(&self, mesh: &GpuMesh, poses: &[Pose]) -> Result<ImageBatch, RenderError> {
        let views: Vec<View<'_>> = poses.iter().map(|&pose| View { mesh, pose }).collect();
        self.render(&views)
    }

    /// Renders every view (each its own mesh and pose) and reads them back together as one
    /// `[views.len(), 3, 120, 120]` batch, in order.
    pub fn render(&self, views: &[View<'_>]) -> Result<ImageBatch, RenderError> {
        if let Some((i, v)) = views
            .iter()
            .enumerate()
            .find(|(_, v)| v.pose.to_array().iter().any(|x| !x.is_finite()))
        {
            return Err(RenderError::Invalid(format!(
                "view {i} has a non-finite pose {:?}; expected finite numbers",
                v.pose.to_array()
            )));
        }
        let mut data = Vec::with_capacity(views.len() * VIEW_LEN);
        let mut scratch = self
            .scratch
            .lock()
            .map_err(|_| RenderError::ReadBack("an earlier render panicked".into()))?;
        for submission in views.chunks(MAX_VIEWS_PER_SUBMISSION) {
            self.render_submission(&mut scratch, submission, &mut data)?;
        }
        Ok(ImageBatch::from_render(data))
    }

    /// Renders at most [`MAX_VIEWS_PER_SUBMISSION`] views in one submission and appends their
    /// planar floats to `out`.
    fn render_submission(
        &self,
        scratch: &mut Scratch,
        views: &[View<'_>],
        out: &mut Vec<f32>,
    ) -> Result<(), RenderError> {
        let device = &self.gpu.device;
        let queue = &self.gpu.queue;
        let per_pass = (self.settings.tiles_per_side * self.settings.tiles_per_side) as usize;
        let chunks: Vec<&[View<'_>]> = views.chunks(per_pass).collect();
        self.ensure_capacity(scratch, views.len(), chunks.len());

        // Phase 1: per-view and per-pass uniforms.
        let projection = projection_matrix();
        let mut uniforms = vec![0u8; views.len() * self.uniform_stride as usize];
        for (i, view) in views.iter().enumerate() {
            let light = view.pose.rotation * self.settings.light_direction;
            let block = ViewUniform {
                view_proj: (projection * view.pose.view_matrix()).to_cols_array_2d(),
                light_dir: [light.x, light.y, light.z, 0.0],
                lighting: [self.settings.ambient, self.settings.diffuse, 0.0, 0.0],
            };
            let at = i * self.uniform_stride as usize;
            uniforms[at..at + size_of::<ViewUniform>()].copy_from_slice(bytemuck::bytes_of(&block));
        }
        let (view_buffer, view_bind_group, _) = scratch.view_uniforms.as_ref().expect("ensured");
        queue.write_buffer(view_buffer, 0, &uniforms);
        let grids: Vec<(u32, u32)> = chunks.iter().map(|c| atlas_grid(c.len())).collect();
        let mut pack_uniforms = vec![0u8; chunks.len() * self.uniform_stride as usize];
        for (c, (chunk, &(columns, _))) in chunks.iter().zip(&grids).enumerate() {
            let block = PackUniform {
                columns,
                views: chunk.len() as u32,
                size: IMAGE_SIZE,
                _pad: 0,
            };
            let at = c * self.uniform_stride as usize;
            pack_uniforms[at..at + size_of::<PackUniform>()]
                .copy_from_slice(bytemuck::bytes_of(&block));
        }
        let (pack_buffer, _) = scratch.pack_uniforms.as_ref().expect("ensured");
        queue.write_buffer(pack_buffer, 0, &pack_uniforms);
        for &grid in &grids {
            if !scratch.atlases.contains_key(&grid) {
                let targets = self.atlas_targets(grid);
                scratch.atlases.insert(grid, targets);
            }
        }
        let (storage, staging, _) = scratch.output.as_ref().expect("ensured");

        // Phase 2: encode one render pass and one pack dispatch per chunk.
        let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("render batch"),
        });
        let mut first_view = 0usize;
        for (c, (chunk, &grid)) in chunks.iter().zip(&grids).enumerate() {
            let targets = &scratch.atlases[&grid];
            self.encode_pass(&mut encoder, targets, view_bind_group, chunk, first_view, grid.0);
            let pack_bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("pack"),
                layout: &self.pack_layout,
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: wgpu::BindingResource::TextureView(&targets.resolved),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: storage,
                            offset: first_view as u64 * VIEW_BYTES,
                            size: NonZeroU64::new(chunk.len() as u64 * VIEW_BYTES),
                        }),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: pack_buffer,
                            offset: 0,
                            size: NonZeroU64::new(size_of::<PackUniform>() as u64),
                        }),
                    },
                ],
            });
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("pack"),
                    timestamp_writes: None,
                });
                pass.set_pipeline(&self.pack_pipeline);
                let offset = (c as u64 * self.uniform_stride) as u32;
                pass.set_bind_group(0, &pack_bind_group, &[offset]);
                let groups = IMAGE_SIZE.div_ceil(PACK_WORKGROUP);
                pass.dispatch_workgroups(groups, groups, chunk.len() as u32);
            }
            first_view += chunk.len();
        }
        let bytes = views.len() as u64 * VIEW_BYTES;
        encoder.copy_buffer_to_buffer(storage, 0, staging, 0, bytes);
        queue.submit([encoder.finish()]);

        // Phase 3: map and read back.
        let slice = staging.slice(..bytes);
        let (sender, receiver) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |result| {
            let _ = sender.send(result);
        });
        device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| RenderError::ReadBack(e.to_string()))?;
        receiver
            .recv()
            .map_err(|e| RenderError::ReadBack(e.to_string()))?
            .map_err(|e| RenderError::ReadBack(e.to_string()))?;
        {
            let mapped = slice
                .get_mapped_range()
                .map_err(|e| RenderError::ReadBack(e.to_string()))?;
            out.extend_from_slice(bytemuck::cast_slice(&mapped));
        }
        staging.unmap();
        Ok(())
    }

    /// Encodes the render pass that draws `chunk` into the atlas, view `k` in tile `k`.
    fn encode_pass(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        targets: &AtlasTargets,
        view_bind_group: &wgpu::BindGroup,
        chunk: &[View<'_>],
        first_view: usize,
        columns: u32,
    ) {
        let (view, resolve_target, store) = match &targets.multisampled {
            Some(msaa) => (msaa, Some(&targets.resolved), wgpu::StoreOp::Discard),
            None => (&targets.resolved, None, wgpu::StoreOp::Store),
        };
        let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("views"),
            color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                view,
                depth_slice: None,
                resolve_target,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                    store,
                },
            })],
            depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                view: &targets.depth,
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
        let mut bound: Option<*const GpuMesh> = None;
        for (k, view) in chunk.iter().enumerate() {
            let (x, y) = ((k as u32 % columns) * IMAGE_SIZE, (k as u32 / columns) * IMAGE_SIZE);
            let size = IMAGE_SIZE as f32;
            pass.set_viewport(x as f32, y as f32, size, size, 0.0, 1.0);
            pass.set_scissor_rect(x, y, IMAGE_SIZE, IMAGE_SIZE);
            let offset = ((first_view + k) as u64 * self.uniform_stride) as u32;
            pass.set_bind_group(0, view_bind_group, &[offset]);
            let mesh = view.mesh;
            if bound != Some(mesh as *const GpuMesh) {
                pass.set_pipeline(if mesh.two_sided {
                    &self.two_sided_pipeline
                } else {
                    &self.culled_pipeline
                });
                pass.set_vertex_buffer(0, mesh.vertices.slice(..));
                pass.set_index_buffer(mesh.indices.slice(..), wgpu::IndexFormat::Uint32);
                bound = Some(mesh as *const GpuMesh);
            }
            for (material, range) in &mesh.parts {
                pass.set_bind_group(1, material, &[]);
                pass.draw_indexed(range.clone(), 0, 0..1);
            }
        }
    }

    /// Grows the reusable buffers to hold `views` views and `passes` passes.
    fn ensure_capacity(&self, scratch: &mut Scratch, views: usize, passes: usize) {
        let device = &self.gpu.device;
        if scratch.view_uniforms.as_ref().is_none_or(|(_, _, n)| *n < views) {
            let buffer = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("view uniforms"),
                size: views as u64 * self.uniform_stride,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("view"),
                layout: &self.view_layout,
                entries: &[wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &buffer,
                        offset: 0,
                        size: NonZeroU64::new(size_of::<ViewUniform>() as u64),
                    }),
                }],
            });
            scratch.view_uniforms = Some((buffer, bind_group, views));
        }
        if scratch.pack_uniforms.as_ref().is_none_or(|(_, n)| *n < passes) {
            let buffer = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("pack uniforms"),
                size: passes as u64 * self.uniform_stride,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            scratch.pack_uniforms = Some((buffer, passes));
        }
        if scratch.output.as_ref().is_none_or(|(_, _, n)| *n < views) {
            let size = views as u64 * VIEW_BYTES;
            let storage = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("planar views"),
                size,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let staging = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("read-back"),
                size,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            scratch.output = Some((storage, staging, views));
        }
    }

    /// Colour (multisampled and resolved) and depth targets for an atlas of `columns × rows` tiles.
    fn atlas_targets(&self, (columns, rows): (u32, u32)) -> AtlasTargets {
        let device = &self.gpu.device;
        let size = wgpu::Extent3d {
            width: columns * IMAGE_SIZE,
            height: rows * IMAGE_SIZE,
            depth_or_array_layers: 1,
        };
        let samples = self.settings.msaa_samples;
        let target = |label, format, sample_count, usage| {
            device
                .create_texture(&wgpu::TextureDescriptor {
                    label: Some(label),
                    size,
                    mip_level_count: 1,
                    sample_count,
                    dimension: wgpu::TextureDimension::D2,
                    format,
                    usage,
                    view_formats: &[],
                })
                .create_view(&Default::default())
        };
        AtlasTargets {
            multisampled: (samples > 1).then(|| {
                target(
                    "atlas (multisampled)",
                    COLOR_FORMAT,
                    samples,
                    wgpu::TextureUsages::RENDER_ATTACHMENT,
                )
            }),
            resolved: target(
                "atlas",
                COLOR_FORMAT,
                1,
                wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING,
            ),
            depth: target(
                "atlas depth",
                DEPTH_FORMAT,
                samples,
                wgpu::TextureUsages::RENDER_ATTACHMENT,
            ),
        }
    }
}

/// The tile grid `(columns, rows)` of an atlas holding `views` views: as square as possible, so
/// small batches get small targets (clearing a large target costs real time on lavapipe).
fn atlas_grid(views: usize) -> (u32, u32) {
    let columns = (views as f64).sqrt().ceil().max(1.0) as u32;
    let rows = (views as u32).div_ceil(columns).max(1);
    (columns, rows)
}

fn validate_settings(settings: &RenderSettings) -> Result<(), RenderError> {
    if !matches!(settings.msaa_samples, 1 | 4) {
        return Err(RenderError::Invalid(format!(
            "msaa_samples is {}; expected 1 or 4",
            settings.msaa_samples
        )));
    }
    if !(1..=32).contains(&settings.tiles_per_side) {
        return Err(RenderError::Invalid(format!(
            "tiles_per_side is {}; expected 1 to 32",
            settings.tiles_per_side
        )));
    }
    let numbers = [settings.ambient, settings.diffuse];
    if numbers.iter().any(|x| !x.is_finite() || *x < 0.0)
        || settings.light_direction.try_normalize().is_none()
    {
        return Err(RenderError::Invalid(
            "lighting strengths must be finite and non-negative, and the light direction non-zero"
                .into(),
        ));
    }
    Ok(())
}

fn uniform_entry(
    binding: u32,
    visibility: wgpu::ShaderStages,
    dynamic: bool,
) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: dynamic,
            min_binding_size: None,
        },
        count: None,
    }
}

/// Uploads an RGBA8 texture with a full mip chain (box-filtered on the CPU), so that labels seen
/// small in a 120×120 view are filtered rather than aliased.
fn upload_texture(gpu: &GpuContext, texture: &Texture) -> wgpu::TextureView {
    let levels = mip_chain(texture);
    let handle = gpu.device.create_texture(&wgpu::TextureDescriptor {
        label: Some("diffuse texture"),
        size: wgpu::Extent3d {
            width: texture.width,
            height: texture.height,
            depth_or_array_layers: 1,
        },
        mip_level_count: levels.len() as u32,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: COLOR_FORMAT,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    for (level, mip) in levels.iter().enumerate() {
        gpu.queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture: &handle,
                mip_level: level as u32,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            &mip.rgba,
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(mip.width * 4),
                rows_per_image: Some(mip.height),
            },
            wgpu::Extent3d {
                width: mip.width,
                height: mip.height,
                depth_or_array_layers: 1,
            },
        );
    }
    handle.create_view(&Default::default())
}

/// The texture and each half-size level below it, down to 1×1.
fn mip_chain(texture: &Texture) -> Vec<Texture> {
    let mut levels = vec![texture.clone()];
    while let Some(last) = levels.last().filter(|t| t.width > 1 || t.height > 1) {
        let (w, h) = ((last.width / 2).max(1), (last.height / 2).max(1));
        let mut rgba = Vec::with_capacity((w * h * 4) as usize);
        for y in 0..h {
            for x in 0..w {
                for c in 0..4 {
                    let mut sum = 0u32;
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let sx = (2 * x + dx).min(last.width - 1);
                        let sy = (2 * y + dy).min(last.height - 1);
                        sum += u32::from(last.rgba[((sy * last.width + sx) * 4 + c) as usize]);
                    }
                    rgba.push(((sum + 2) / 4) as u8);
                }
            }
        }
        levels.push(Texture::new(w, h, rgba).expect("mip level size matches its bytes"));
    }
    levels
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atlas_grid_is_square_and_holds_every_view() {
        assert_eq!(atlas_grid(1), (1, 1));
        assert_eq!(atlas_grid(2), (2, 1));
        assert_eq!(atlas_grid(5), (3, 2));
        assert_eq!(atlas_grid(64), (8, 8));
        for n in 1..200 {
            let (c, r) = atlas_grid(n);
            assert!((c * r) as usize >= n && c >= r);
        }
    }

    #[test]
    fn mip_chain_halves_down_to_one_texel_and_averages() {
        let texture = Texture::new(4, 2, [[0, 0, 0, 255], [255, 255, 255, 255]].repeat(4).concat())
            .unwrap();
        let levels = mip_chain(&texture);
        let sizes: Vec<(u32, u32)> = levels.iter().map(|t| (t.width, t.height)).collect();
        assert_eq!(sizes, [(4, 2), (2, 1), (1, 1)]);
        // Alternating black and white columns average to mid grey.
        assert_eq!(&levels[2].rgba, &[128, 128, 128, 255]);
    }

    #[test]
    fn bad_settings_are_rejected() {
        let bad = RenderSettings {
            msaa_samples: 2,
            ..RenderSettings::default()
        };
        assert!(validate_settings(&bad).unwrap_err().to_string().contains("expected 1 or 4"));
        let dark = RenderSettings {
            ambient: f32::NAN,
            ..RenderSettings::default()
        };
        assert!(validate_settings(&dark).is_err());
    }
}
