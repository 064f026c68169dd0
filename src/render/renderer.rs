//! The renderer proper: pipelines, mesh upload, batched drawing and read-back.
//!
//! A submission draws its views as 120×120 tiles of square atlases (at most
//! `tiles_per_side²` views per render pass), resolves each from MSAA, copies each atlas into one
//! mappable buffer, and then converts the RGBA8 texels into planar `f32` views on the CPU, on all
//! cores. Reading back bytes rather than floats moves a quarter of the data, which is what costs
//! on both a software rasteriser (memory bandwidth) and a real GPU (the bus).

use std::collections::HashMap;
use std::num::NonZeroU64;
use std::ops::Range;
use std::sync::Mutex;

use wgpu::util::DeviceExt;

use super::device::{self, GpuContext};
use super::images::{ImageBatch, VIEW_LEN};
use super::texture::{COLOR_FORMAT, upload_texture};
use super::{IMAGE_SIZE, RenderError, RenderOutput, RenderSettings};
use crate::camera::{Pose, projection_matrix};
use crate::mesh::{Mesh, Texture, Vertex};

const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
/// Views per submission at most, bounding the read-back buffer; larger batches take several.
const MAX_VIEWS_PER_SUBMISSION: usize = 1024;
/// Views per call at most: 16,384 views are 2.8 GB of floats; a larger request is an error, not an
/// out-of-memory abort.
pub const MAX_VIEWS_PER_CALL: usize = 16_384;
/// Atlas sizes whose targets are kept between calls at most.
const MAX_CACHED_ATLASES: usize = 16;
/// Bytes per RGBA8 texel.
const TEXEL_BYTES: u32 = 4;

/// Per-view uniform block of `shaders/mesh.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ViewUniform {
    view_proj: [[f32; 4]; 4],
    light_dir: [f32; 4],
    lighting: [f32; 4],
}

/// One part of an uploaded mesh: its material and index range.
struct GpuPart {
    material: wgpu::BindGroup,
    indices: Range<u32>,
    textured: bool,
}

/// A mesh's buffers and materials on one lane's device.
struct LaneMesh {
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    parts: Vec<GpuPart>,
}

/// A mesh uploaded to the renderer's devices, ready to be drawn any number of times.
///
/// Only the [`Renderer`] that uploaded it may draw it.
pub struct GpuMesh {
    /// The [`Renderer::id`] of the renderer that uploaded it.
    renderer: u64,
    /// One copy per lane, in lane order.
    lanes: Vec<LaneMesh>,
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
    resolved: wgpu::Texture,
    resolved_view: wgpu::TextureView,
    depth: wgpu::TextureView,
}

/// Where one render pass's views land in the read-back buffer.
struct PassLayout {
    grid: (u32, u32),
    /// Byte offset of this atlas in the read-back buffer.
    offset: u64,
    /// Bytes per atlas row in the read-back buffer (padded to 256).
    row_bytes: u32,
}

/// Buffers that grow with the largest batch seen and are reused after that.
#[derive(Default)]
struct Scratch {
    view_uniforms: Option<(wgpu::Buffer, wgpu::BindGroup, usize)>,
    read_back: Option<wgpu::Buffer>,
    atlases: HashMap<(u32, u32), AtlasTargets>,
}

/// The four variants of the mesh pipeline: closed or two-sided, textured or plain colour.
struct MeshPipelines {
    closed_plain: wgpu::RenderPipeline,
    closed_textured: wgpu::RenderPipeline,
    two_sided_plain: wgpu::RenderPipeline,
    two_sided_textured: wgpu::RenderPipeline,
}

impl MeshPipelines {
    fn get(&self, two_sided: bool, textured: bool) -> &wgpu::RenderPipeline {
        match (two_sided, textured) {
            (false, false) => &self.closed_plain,
            (false, true) => &self.closed_textured,
            (true, false) => &self.two_sided_plain,
            (true, true) => &self.two_sided_textured,
        }
    }
}

/// Views per lane below which a batch is not split across lanes (threads cost more than they
/// save on a handful of views).
const MIN_VIEWS_PER_LANE: usize = 8;

/// The offscreen renderer: one or more lanes (a device each) that render parts of a batch in
/// parallel.
///
/// A real GPU gets one lane. A software rasteriser (lavapipe) gets one lane per core, up to
/// [`RenderSettings::max_cpu_lanes`]: lavapipe prepares each device's triangles on one thread, so
/// a second device keeps the second core busy.
pub struct Renderer {
    /// Tells this renderer's meshes from another's.
    id: u64,
    lanes: Vec<Lane>,
    settings: RenderSettings,
}

/// One device with its pipelines and reusable buffers.
struct Lane {
    index: usize,
    gpu: GpuContext,
    settings: RenderSettings,
    uniform_stride: u64,
    view_layout: wgpu::BindGroupLayout,
    material_layout: wgpu::BindGroupLayout,
    pipelines: MeshPipelines,
    sampler: wgpu::Sampler,
    white: wgpu::TextureView,
    scratch: Mutex<Scratch>,
}

impl Renderer {
    /// Opens the preferred adapter (a real GPU, else lavapipe), and on a software rasteriser one
    /// more device per core up to [`RenderSettings::max_cpu_lanes`], and builds the pipelines.
    pub fn new(settings: RenderSettings) -> Result<Self, RenderError> {
        validate_settings(&settings)?;
        let first = device::open()?;
        let lanes = if first.info.device_type == wgpu::DeviceType::Cpu {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            cores.min(settings.max_cpu_lanes).max(1)
        } else {
            1
        };
        let mut contexts = vec![first];
        for _ in 1..lanes {
            contexts.push(device::open()?);
        }
        Self::with_contexts(contexts, settings)
    }

    /// Builds the renderer on a device opened elsewhere (for example the one burn's wgpu backend
    /// trains on, so both share one device): one lane.
    pub fn with_context(gpu: GpuContext, settings: RenderSettings) -> Result<Self, RenderError> {
        validate_settings(&settings)?;
        Self::with_contexts(vec![gpu], settings)
    }

    /// Builds the lanes on already opened devices; callers validate `settings` first, before any
    /// device is opened.
    fn with_contexts(
        contexts: Vec<GpuContext>,
        settings: RenderSettings,
    ) -> Result<Self, RenderError> {
        let lanes: Vec<Lane> = contexts
            .into_iter()
            .enumerate()
            .map(|(index, gpu)| Lane::new(index, gpu, settings))
            .collect();
        tracing::info!(
            adapter = %device::describe(&lanes[0].gpu.info),
            lanes = lanes.len(),
            msaa = settings.msaa_samples,
            "renderer ready"
        );
        static NEXT_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let id = NEXT_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let renderer = Self {
            id,
            lanes,
            settings,
        };
        renderer.check_every_view_is_drawn()?;
        Ok(renderer)
    }

    /// Draws a small sphere in the first tiles of one pass and fails unless every view shows it:
    /// a backend that silently drops views (wgpu's GL backend once resolved only the last tile of
    /// each pass) is an error at start-up, not a run of black images.
    fn check_every_view_is_drawn(&self) -> Result<(), RenderError> {
        let sphere = crate::mesh::procedural::uv_sphere(
            0.3,
            glam::Vec3::ZERO,
            8,
            16,
            crate::mesh::Material::color("start-up check", [1.0, 1.0, 1.0]),
        );
        let mesh = self.upload(&sphere)?;
        let per_pass = (self.settings.tiles_per_side * self.settings.tiles_per_side) as usize;
        let poses: Vec<Pose> = (0..per_pass.clamp(1, 4))
            .map(|k| {
                crate::camera::Viewpoint::new(90.0 * k as f32, 20.0, 1.6)
                    .expect("a valid viewpoint")
                    .pose()
            })
            .collect();
        let images = self.render_poses(&mesh, &poses)?;
        let centre = IMAGE_SIZE / 2;
        let blank = (0..images.len())
            .filter(|&i| images.pixel(i, centre, centre).iter().all(|&v| v == 0.0))
            .count();
        if blank > 0 {
            return Err(RenderError::Gpu(format!(
                "{} drew {blank} of {} views of its start-up check black; its output cannot be \
                 trusted (WGPU_BACKEND chooses another backend)",
                device::describe(self.adapter_info()),
                images.len()
            )));
        }
        Ok(())
    }

    /// The adapter this renderer draws on.
    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.lanes[0].gpu.info
    }

    /// The settings it was built with.
    pub fn settings(&self) -> &RenderSettings {
        &self.settings
    }

    /// How many devices render in parallel.
    pub fn lane_count(&self) -> usize {
        self.lanes.len()
    }

    /// Uploads a mesh to every lane: vertex and index buffers, and one material (colour +
    /// mipmapped texture) per part. Closed meshes are drawn with back faces culled, open ones
    /// two-sided.
    ///
    /// Fails, rather than overrunning the device, when a buffer would exceed its size limit (a
    /// mesh of millions of triangles loaded with a huge triangle budget).
    pub fn upload(&self, mesh: &Mesh) -> Result<GpuMesh, RenderError> {
        let limit = self.lanes[0].gpu.device.limits().max_buffer_size;
        let bytes = size_of_val(mesh.vertices()).max(size_of_val(mesh.indices())) as u64;
        if bytes > limit {
            return Err(RenderError::Invalid(format!(
                "a mesh of {} triangles needs a {bytes}-byte buffer, over this device's limit of \
                 {limit} bytes; load it with a smaller triangle budget",
                mesh.triangle_count()
            )));
        }
        let lanes = self
            .lanes
            .iter()
            .map(|lane| lane.checked(|| lane.upload(mesh)))
            .collect::<Result<_, _>>()?;
        Ok(GpuMesh {
            renderer: self.id,
            lanes,
            // Back faces of a closed, outward-facing surface can never be seen; anything else
            // (open, or wound inside out) is drawn two-sided.
            two_sided: !mesh.is_closed_outward(),
            triangles: mesh.triangle_count(),
        })
    }

    /// Renders `mesh` from each of `poses`.
    pub fn render_poses(&self, mesh: &GpuMesh, poses: &[Pose]) -> Result<ImageBatch, RenderError> {
        let views: Vec<View<'_>> = poses.iter().map(|&pose| View { mesh, pose }).collect();
        self.render(&views)
    }

    /// Renders every view (each its own mesh and pose) and reads them back together as one
    /// `[views.len(), 3, 120, 120]` batch, in order.
    pub fn render(&self, views: &[View<'_>]) -> Result<ImageBatch, RenderError> {
        let mut batch = ImageBatch::default();
        self.render_into(views, &mut batch)?;
        Ok(batch)
    }

    /// Like [`Renderer::render`], but reuses `out`'s allocation: a hot loop that renders batch after
    /// batch into the same [`ImageBatch`] skips allocating (and page-faulting) 173 KB per view.
    pub fn render_into(&self, views: &[View<'_>], out: &mut ImageBatch) -> Result<(), RenderError> {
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
        if let Some(i) = views.iter().position(|v| v.mesh.renderer != self.id) {
            return Err(RenderError::Invalid(format!(
                "view {i} draws a mesh uploaded by another renderer; upload it to this one"
            )));
        }
        if views.len() > MAX_VIEWS_PER_CALL {
            return Err(RenderError::Invalid(format!(
                "{} views in one call; expected at most {MAX_VIEWS_PER_CALL} (render larger sets in parts)",
                views.len()
            )));
        }
        let data = out.values_mut();
        data.clear();
        data.resize(views.len() * VIEW_LEN, 0.0);
        // Contiguous shares of the batch, one per lane, each written straight into its part of
        // the output.
        let lanes = (views.len() / MIN_VIEWS_PER_LANE).clamp(1, self.lanes.len());
        let share = views.len().div_ceil(lanes).max(1);
        let work = self
            .lanes
            .iter()
            .zip(views.chunks(share).zip(data.chunks_mut(share * VIEW_LEN)));
        let results: Vec<Result<(), RenderError>> = if lanes == 1 {
            // Small batches stay on the calling thread: no spawn on the latency path.
            work.map(|(lane, (views, out))| lane.render(views, out))
                .collect()
        } else {
            std::thread::scope(|scope| {
                let handles: Vec<_> = work
                    .map(|(lane, (views, out))| scope.spawn(move || lane.render(views, out)))
                    .collect();
                handles
                    .into_iter()
                    .map(|h| {
                        h.join().unwrap_or_else(|_| {
                            Err(RenderError::ReadBack("a render lane panicked".into()))
                        })
                    })
                    .collect()
            })
        };
        if let Some(error) = results.into_iter().find_map(Result::err) {
            data.clear();
            return Err(error);
        }
        Ok(())
    }
}

impl Lane {
    fn new(index: usize, gpu: GpuContext, settings: RenderSettings) -> Self {
        let device = &gpu.device;
        // Dynamic offsets must be multiples of the alignment, and blocks must not overlap.
        let uniform_stride = (size_of::<ViewUniform>() as u64).next_multiple_of(u64::from(
            device.limits().min_uniform_buffer_offset_alignment,
        ));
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
        let shader = device.create_shader_module(wgpu::include_wgsl!("../../shaders/mesh.wgsl"));
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("mesh"),
            bind_group_layouts: &[Some(&view_layout), Some(&material_layout)],
            immediate_size: 0,
        });
        let (vertex_entry, fragment_entry) = match settings.output {
            RenderOutput::Color => ("vs_main", "fs_main"),
            RenderOutput::Depth => ("vs_depth", "fs_depth"),
        };
        let pipeline = |two_sided: bool, textured: bool| {
            let constants = [
                ("TEXTURED", if textured { 1.0 } else { 0.0 }),
                ("FAR", f64::from(crate::camera::FAR_PLANE)),
                ("DEPTH_UNITS", f64::from(super::DEPTH_UNITS)),
            ];
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some("mesh"),
                layout: Some(&layout),
                vertex: wgpu::VertexState {
                    module: &shader,
                    entry_point: Some(vertex_entry),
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
                    cull_mode: (!two_sided).then_some(wgpu::Face::Back),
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
                    count: settings.msaa_samples,
                    ..Default::default()
                },
                fragment: Some(wgpu::FragmentState {
                    module: &shader,
                    entry_point: Some(fragment_entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &constants,
                        ..Default::default()
                    },
                    targets: &[Some(COLOR_FORMAT.into())],
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        let pipelines = MeshPipelines {
            closed_plain: pipeline(false, false),
            closed_textured: pipeline(false, true),
            two_sided_plain: pipeline(true, false),
            two_sided_textured: pipeline(true, true),
        };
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
        Self {
            index,
            gpu,
            settings,
            uniform_stride,
            view_layout,
            material_layout,
            pipelines,
            sampler,
            white,
            scratch: Mutex::new(Scratch::default()),
        }
    }

    fn upload(&self, mesh: &Mesh) -> LaneMesh {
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
                let buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("material"),
                    contents: bytemuck::cast_slice(&[r, g, b, 1.0]),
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
                GpuPart {
                    material: bind_group,
                    indices: part.first_index..part.first_index + part.index_count,
                    textured: texture.is_some(),
                }
            })
            .collect();
        LaneMesh {
            vertices,
            indices,
            parts,
        }
    }

    /// Renders this lane's share of a batch into `out` (`views.len() * VIEW_LEN` values), in
    /// submissions of at most [`MAX_VIEWS_PER_SUBMISSION`] views.
    fn render(&self, views: &[View<'_>], out: &mut [f32]) -> Result<(), RenderError> {
        let mut scratch = self
            .scratch
            .lock()
            .map_err(|_| RenderError::ReadBack("an earlier render panicked".into()))?;
        let submissions = views
            .chunks(MAX_VIEWS_PER_SUBMISSION)
            .zip(out.chunks_mut(MAX_VIEWS_PER_SUBMISSION * VIEW_LEN));
        for (submission, out) in submissions {
            self.checked(|| self.render_submission(&mut scratch, submission, out))??;
        }
        Ok(())
    }

    /// Runs `work` on this lane's device inside validation and out-of-memory error scopes, so a
    /// GPU error becomes a [`RenderError`] instead of a panic in wgpu's default handler.
    fn checked<T>(&self, work: impl FnOnce() -> T) -> Result<T, RenderError> {
        let device = &self.gpu.device;
        let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out_of_memory = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let result = work();
        let errors = [
            pollster::block_on(out_of_memory.pop()),
            pollster::block_on(validation.pop()),
        ];
        match errors.into_iter().flatten().next() {
            Some(error) => Err(RenderError::Gpu(error.to_string())),
            None => Ok(result),
        }
    }

    /// Renders at most [`MAX_VIEWS_PER_SUBMISSION`] views in one submission and writes their
    /// planar floats into `out` (exactly `views.len() * VIEW_LEN` values).
    fn render_submission(
        &self,
        scratch: &mut Scratch,
        views: &[View<'_>],
        out: &mut [f32],
    ) -> Result<(), RenderError> {
        let device = &self.gpu.device;
        let per_pass = (self.settings.tiles_per_side * self.settings.tiles_per_side) as usize;
        let chunks: Vec<&[View<'_>]> = views.chunks(per_pass).collect();
        let mut layouts = Vec::with_capacity(chunks.len());
        let mut read_back_bytes = 0u64;
        for chunk in &chunks {
            let grid = atlas_grid(chunk.len());
            let row_bytes = (grid.0 * IMAGE_SIZE * TEXEL_BYTES)
                .next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT);
            layouts.push(PassLayout {
                grid,
                offset: read_back_bytes,
                row_bytes,
            });
            read_back_bytes += u64::from(row_bytes) * u64::from(grid.1 * IMAGE_SIZE);
        }
        self.prepare(scratch, views, &layouts, read_back_bytes);
        let (_, view_bind_group, _) = scratch.view_uniforms.as_ref().expect("prepared");
        let read_back = scratch.read_back.as_ref().expect("prepared");

        // Encode one render pass and one copy into the read-back buffer per atlas.
        let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("render batch"),
        });
        let mut first_view = 0;
        for (chunk, layout) in chunks.iter().zip(&layouts) {
            let targets = &scratch.atlases[&layout.grid];
            self.encode_pass(
                &mut encoder,
                targets,
                view_bind_group,
                chunk,
                first_view,
                layout.grid.0,
            );
            encoder.copy_texture_to_buffer(
                targets.resolved.as_image_copy(),
                wgpu::TexelCopyBufferInfo {
                    buffer: read_back,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: layout.offset,
                        bytes_per_row: Some(layout.row_bytes),
                        rows_per_image: None,
                    },
                },
                targets.resolved.size(),
            );
            first_view += chunk.len();
        }
        self.gpu.queue.submit([encoder.finish()]);

        // Map, then unpack every atlas tile into its planar view.
        let slice = read_back.slice(..read_back_bytes);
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
            let mut tiles = Vec::with_capacity(views.len());
            for (chunk, layout) in chunks.iter().zip(&layouts) {
                for k in 0..chunk.len() as u32 {
                    let (column, row) = (k % layout.grid.0, k / layout.grid.0);
                    let first_byte = layout.offset
                        + u64::from(row * IMAGE_SIZE) * u64::from(layout.row_bytes)
                        + u64::from(column * IMAGE_SIZE * TEXEL_BYTES);
                    tiles.push((first_byte as usize, layout.row_bytes as usize));
                }
            }
            unpack_tiles(&mapped, &tiles, out);
        }
        read_back.unmap();
        Ok(())
    }

    /// Writes the per-view uniforms and makes sure the uniform buffer, the read-back buffer and the
    /// atlas targets are large enough.
    fn prepare(
        &self,
        scratch: &mut Scratch,
        views: &[View<'_>],
        layouts: &[PassLayout],
        read_back_bytes: u64,
    ) {
        let device = &self.gpu.device;
        if scratch
            .view_uniforms
            .as_ref()
            .is_none_or(|(_, _, n)| *n < views.len())
        {
            let buffer = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("view uniforms"),
                size: views.len() as u64 * self.uniform_stride,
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
            scratch.view_uniforms = Some((buffer, bind_group, views.len()));
        }
        if scratch
            .read_back
            .as_ref()
            .is_none_or(|b| b.size() < read_back_bytes)
        {
            scratch.read_back = Some(device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("read-back"),
                size: read_back_bytes,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }));
        }
        // Each batch size has its own atlas sizes; keep the cache from growing without bound.
        if scratch.atlases.len() + layouts.len() > MAX_CACHED_ATLASES {
            scratch.atlases.clear();
        }
        for layout in layouts {
            scratch
                .atlases
                .entry(layout.grid)
                .or_insert_with(|| self.atlas_targets(layout.grid));
        }
        let projection = projection_matrix();
        let mut uniforms = vec![0u8; views.len() * self.uniform_stride as usize];
        for (view, block) in views
            .iter()
            .zip(uniforms.chunks_exact_mut(self.uniform_stride as usize))
        {
            let light = view.pose.rotation * self.settings.light_direction.normalize();
            let values = ViewUniform {
                view_proj: (projection * view.pose.view_matrix()).to_cols_array_2d(),
                light_dir: [light.x, light.y, light.z, 0.0],
                lighting: [self.settings.ambient, self.settings.diffuse, 0.0, 0.0],
            };
            block[..size_of::<ViewUniform>()].copy_from_slice(bytemuck::bytes_of(&values));
        }
        let (buffer, _, _) = scratch.view_uniforms.as_ref().expect("created above");
        self.gpu.queue.write_buffer(buffer, 0, &uniforms);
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
            Some(msaa) => (msaa, Some(&targets.resolved_view), wgpu::StoreOp::Discard),
            None => (&targets.resolved_view, None, wgpu::StoreOp::Store),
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
        let mut bound_mesh: Option<*const LaneMesh> = None;
        let mut bound_pipeline: Option<*const wgpu::RenderPipeline> = None;
        for (k, view) in chunk.iter().enumerate() {
            let (x, y) = (
                (k as u32 % columns) * IMAGE_SIZE,
                (k as u32 / columns) * IMAGE_SIZE,
            );
            let size = IMAGE_SIZE as f32;
            pass.set_viewport(x as f32, y as f32, size, size, 0.0, 1.0);
            pass.set_scissor_rect(x, y, IMAGE_SIZE, IMAGE_SIZE);
            let offset = ((first_view + k) as u64 * self.uniform_stride) as u32;
            pass.set_bind_group(0, view_bind_group, &[offset]);
            let mesh = &view.mesh.lanes[self.index];
            if bound_mesh != Some(mesh as *const LaneMesh) {
                pass.set_vertex_buffer(0, mesh.vertices.slice(..));
                pass.set_index_buffer(mesh.indices.slice(..), wgpu::IndexFormat::Uint32);
                bound_mesh = Some(mesh as *const LaneMesh);
            }
            for part in &mesh.parts {
                let pipeline = self.pipelines.get(view.mesh.two_sided, part.textured);
                if bound_pipeline != Some(pipeline as *const _) {
                    pass.set_pipeline(pipeline);
                    bound_pipeline = Some(pipeline as *const _);
                }
                pass.set_bind_group(1, &part.material, &[]);
                pass.draw_indexed(part.indices.clone(), 0, 0..1);
            }
        }
        // wgpu's GL backend resolves the multisampled atlas at the end of the pass with a blit
        // that the scissor test still clips: left at the last tile, only the last view of each
        // pass reached the resolved atlas (the rest stayed black). Open it to the whole atlas.
        let size = targets.resolved.size();
        pass.set_scissor_rect(0, 0, size.width, size.height);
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
        let texture = |label, format, sample_count, usage| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let resolved = texture(
            "atlas",
            COLOR_FORMAT,
            1,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
        );
        AtlasTargets {
            multisampled: (samples > 1).then(|| {
                texture(
                    "atlas (multisampled)",
                    COLOR_FORMAT,
                    samples,
                    wgpu::TextureUsages::RENDER_ATTACHMENT,
                )
                .create_view(&Default::default())
            }),
            resolved_view: resolved.create_view(&Default::default()),
            resolved,
            depth: texture(
                "atlas depth",
                DEPTH_FORMAT,
                samples,
                wgpu::TextureUsages::RENDER_ATTACHMENT,
            )
            .create_view(&Default::default()),
        }
    }
}

/// Converts RGBA8 atlas tiles into planar `[3, 120, 120]` floats in `[0, 1]`, one tile per view,
/// spread over the machine's cores. `tiles[i]` is the byte offset of view `i`'s top-left texel in
/// `texels` and the atlas's row pitch in bytes.
fn unpack_tiles(texels: &[u8], tiles: &[(usize, usize)], out: &mut [f32]) {
    let unpack_one = |(first, pitch): (usize, usize), view: &mut [f32]| {
        let plane = (IMAGE_SIZE * IMAGE_SIZE) as usize;
        let (red, rest) = view.split_at_mut(plane);
        let (green, blue) = rest.split_at_mut(plane);
        let width = IMAGE_SIZE as usize;
        for y in 0..width {
            let row = &texels[first + y * pitch..][..width * TEXEL_BYTES as usize];
            let at = y * width;
            for (x, texel) in row.chunks_exact(TEXEL_BYTES as usize).enumerate() {
                red[at + x] = f32::from(texel[0]) / 255.0;
                green[at + x] = f32::from(texel[1]) / 255.0;
                blue[at + x] = f32::from(texel[2]) / 255.0;
            }
        }
    };
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per_worker = tiles.len().div_ceil(workers).max(1);
    if workers == 1 || tiles.len() < 8 {
        for (&tile, view) in tiles.iter().zip(out.chunks_exact_mut(VIEW_LEN)) {
            unpack_one(tile, view);
        }
        return;
    }
    std::thread::scope(|scope| {
        for (tiles, out) in tiles
            .chunks(per_worker)
            .zip(out.chunks_mut(per_worker * VIEW_LEN))
        {
            scope.spawn(move || {
                for (&tile, view) in tiles.iter().zip(out.chunks_exact_mut(VIEW_LEN)) {
                    unpack_one(tile, view);
                }
            });
        }
    });
}

/// The tile grid `(columns, rows)` of an atlas holding `views` views: as square as possible, so
/// small batches get small targets (clearing and resolving a large target costs real time on
/// lavapipe).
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
    if settings.output == RenderOutput::Depth && settings.msaa_samples != 1 {
        return Err(RenderError::Invalid(format!(
            "depth output is drawn without multisampling; expected msaa_samples 1, got {}",
            settings.msaa_samples
        )));
    }
    let strengths = [settings.ambient, settings.diffuse];
    if strengths.iter().any(|x| !x.is_finite() || *x < 0.0)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renderer_and_meshes_can_be_shared_across_threads() {
        // The trainer renders on a producer thread while it optimises on another.
        fn shareable<T: Send + Sync>() {}
        shareable::<Renderer>();
        shareable::<GpuMesh>();
    }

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
    fn unpack_places_each_tile_in_its_planar_view() {
        // A 2×1 atlas of two views, rows padded to 1024 bytes; view 1's texel (3, 2) is special.
        let pitch = 1024;
        let mut texels = vec![0u8; pitch * IMAGE_SIZE as usize];
        let tile1 = (IMAGE_SIZE * TEXEL_BYTES) as usize;
        let at = tile1 + 2 * pitch + 3 * TEXEL_BYTES as usize;
        texels[at..at + 4].copy_from_slice(&[255, 51, 0, 255]);
        let mut out = vec![-1.0; 2 * VIEW_LEN];
        unpack_tiles(&texels, &[(0, pitch), (tile1, pitch)], &mut out);
        let batch = ImageBatch::from_planar(out).unwrap();
        assert_eq!(batch.pixel(1, 3, 2), [1.0, 0.2, 0.0]);
        assert_eq!(batch.pixel(0, 3, 2), [0.0, 0.0, 0.0]);
        assert_eq!(batch.pixel(1, 2, 3), [0.0, 0.0, 0.0]);
    }

    #[test]
    fn bad_settings_are_rejected() {
        let bad = RenderSettings {
            msaa_samples: 2,
            ..RenderSettings::default()
        };
        assert!(
            validate_settings(&bad)
                .unwrap_err()
                .to_string()
                .contains("expected 1 or 4")
        );
        let dark = RenderSettings {
            ambient: f32::NAN,
            ..RenderSettings::default()
        };
        assert!(validate_settings(&dark).is_err());
    }
}
