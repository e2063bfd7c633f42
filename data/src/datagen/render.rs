//! Headless rendering of a scene's views with `wgpu` (§5.6): RGB lit by the scene's directional
//! light and a point light at the camera, linear z-depth and node ids, at the pinhole intrinsics
//! of the view (window x = cx + fx X/Z, pixel c spanning [c, c+1] as in pyrender). Vulkan is
//! pinned: Mesa's lavapipe on machines without a GPU, the GPU's driver otherwise.

use crate::{DataError, Result};

/// One triangle mesh to draw, in world coordinates, with one colour per triangle.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DrawMesh {
    pub positions: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
    /// Linear RGB in [0, 1], per triangle.
    pub colors: Vec<[f32; 3]>,
    /// Written into the id target; 0 means nothing.
    pub id: u32,
}

/// A pinhole camera in the OpenCV convention.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DrawCamera {
    /// `T_world_cv` as rows.
    pub world_from_camera: [[f64; 4]; 4],
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub znear: f64,
    pub zfar: f64,
}

/// The lights of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DrawLights {
    /// Unit vector from the scene towards the directional light (world).
    pub towards_light: [f64; 3],
    /// Linear RGB times intensity.
    pub directional: [f32; 3],
    /// Intensity of the white point light at the camera.
    pub camera_point: f32,
}

/// The region whose geometry casts directional shadows (a sphere, world coordinates); geometry
/// outside it is lit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShadowRegion {
    pub centre: [f64; 3],
    pub radius: f64,
}

/// Side of the directional shadow map, as pyrender's.
const SHADOW_MAP: u32 = 2048;

/// One rendered frame, row-major from the top-left pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    /// `H x W x 3` sRGB bytes.
    pub rgb: Vec<u8>,
    /// Linear z-depth in metres; 0 where nothing was drawn.
    pub depth: Vec<f32>,
    /// The `id` of the mesh seen at each pixel, 0 for none.
    pub ids: Vec<u32>,
}

const SHADER: &str = r#"
struct Uniforms {
    cam_from_world: mat4x4<f32>,
    intr: vec4<f32>,      // fx, fy, cx, cy
    size: vec4<f32>,      // W, H, znear, zfar
    light_dir: vec4<f32>, // towards the light, world
    light_rgb: vec4<f32>, // colour x intensity; w = camera point light intensity
    cam_pos: vec4<f32>,
    // The shadow map's orthographic frame: rows u, v, w (w towards the light), centre c; radius.
    shadow_u: vec4<f32>,
    shadow_v: vec4<f32>,
    shadow_w: vec4<f32>,
    shadow_c: vec4<f32>,  // w = radius (0: no shadows)
};
@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var shadow_map: texture_depth_2d;
@group(0) @binding(2) var shadow_sampler: sampler_comparison;

struct VIn {
    @location(0) pos: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) color: vec3<f32>,
    @location(3) id: u32,
};
struct VOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) color: vec3<f32>,
    @location(3) @interpolate(flat) id: u32,
    @location(4) zcam: f32,
};
struct FOut {
    @location(0) color: vec4<f32>,
    @location(1) id: u32,
    @location(2) depth: f32,
};

// Light-space (u, v in [-1, 1], depth in [0, 1], 0 nearest the light) of a world point.
fn light_space(p: vec3<f32>) -> vec3<f32> {
    let q = p - u.shadow_c.xyz;
    let r = max(u.shadow_c.w, 1e-6);
    return vec3<f32>(dot(q, u.shadow_u.xyz) / r, dot(q, u.shadow_v.xyz) / r, (r - dot(q, u.shadow_w.xyz)) / (2.0 * r));
}

@vertex
fn vs_shadow(v: VIn) -> @builtin(position) vec4<f32> {
    let l = light_space(v.pos);
    return vec4<f32>(l.x, l.y, l.z, 1.0);
}

@vertex
fn vs(v: VIn) -> VOut {
    let p = u.cam_from_world * vec4<f32>(v.pos, 1.0);
    let z = p.z;
    var o: VOut;
    let x = 2.0 * (u.intr.z * z + u.intr.x * p.x) / u.size.x - z;
    let y = z - 2.0 * (u.intr.w * z + u.intr.y * p.y) / u.size.y;
    let zc = u.size.w / (u.size.w - u.size.z) * (z - u.size.z);
    o.clip = vec4<f32>(x, y, zc, z);
    o.world = v.pos;
    o.normal = v.normal;
    o.color = v.color;
    o.id = v.id;
    o.zcam = z;
    return o;
}

// Share of the directional light reaching `p` (3x3 PCF over the shadow map).
fn lit(p: vec3<f32>, n: vec3<f32>, l: vec3<f32>) -> f32 {
    if (u.shadow_c.w <= 0.0) { return 1.0; }
    let s = light_space(p);
    if (abs(s.x) > 1.0 || abs(s.y) > 1.0 || s.z > 1.0 || s.z < 0.0) { return 1.0; }
    let uv = vec2<f32>(0.5 + 0.5 * s.x, 0.5 - 0.5 * s.y);
    // Bias: two texels along the surface's slope, in depth units.
    let texel = 2.0 / f32(textureDimensions(shadow_map).x);
    let slope = sqrt(max(1.0 - dot(n, l) * dot(n, l), 0.0)) / max(dot(n, l), 0.05);
    let bias = (texel * (1.0 + 2.0 * slope)) * 0.5;
    var sum = 0.0;
    for (var dy = -1; dy <= 1; dy++) {
        for (var dx = -1; dx <= 1; dx++) {
            let o = vec2<f32>(f32(dx), f32(dy)) * texel * 0.5;
            sum += textureSampleCompareLevel(shadow_map, shadow_sampler, uv + o, s.z - bias);
        }
    }
    return sum / 9.0;
}

@fragment
fn fs(i: VOut) -> FOut {
    let to_cam = u.cam_pos.xyz - i.world;
    let d2 = max(dot(to_cam, to_cam), 1e-4);
    let v = normalize(to_cam);
    var n = normalize(i.normal);
    if (dot(n, v) < 0.0) { n = -n; }
    let l = normalize(u.light_dir.xyz);
    let pi = 3.14159265;
    let ndl = max(dot(n, l), 0.0);
    var shade = 0.0;
    if (ndl > 0.0) { shade = lit(i.world, n, l); }
    let radiance = u.light_rgb.xyz * ndl * shade + vec3<f32>(u.light_rgb.w / d2) * max(dot(n, v), 0.0);
    let lin = i.color * (0.04 + radiance / pi);
    var o: FOut;
    o.color = vec4<f32>(pow(clamp(lin, vec3<f32>(0.0), vec3<f32>(1.0)), vec3<f32>(1.0 / 2.2)), 1.0);
    o.id = i.id;
    o.depth = i.zcam;
    return o;
}
"#;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Vertex {
    pos: [f32; 3],
    normal: [f32; 3],
    color: [f32; 3],
    id: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Uniforms {
    cam_from_world: [[f32; 4]; 4],
    intr: [f32; 4],
    size: [f32; 4],
    light_dir: [f32; 4],
    light_rgb: [f32; 4],
    cam_pos: [f32; 4],
    shadow_u: [f32; 4],
    shadow_v: [f32; 4],
    shadow_w: [f32; 4],
    shadow_c: [f32; 4],
}

fn render_error(e: impl std::fmt::Display) -> DataError {
    DataError::Datagen(format!("renderer: {e}"))
}

/// For test suites: whether a renderer can start here. Without one the caller's test prints
/// `SKIPPED` and passes, unless `GRASPMOLMO_REQUIRE_RENDERER` is set (as `.ci/run` does), which
/// turns the missing renderer into a failure.
pub fn renderer_for_tests() -> bool {
    match Renderer::new(1, 1) {
        Ok(_) => true,
        Err(e) if std::env::var_os("GRASPMOLMO_REQUIRE_RENDERER").is_some() => {
            panic!("GRASPMOLMO_REQUIRE_RENDERER is set: {e}")
        }
        Err(e) => {
            eprintln!("SKIPPED: {e}");
            false
        }
    }
}

/// An offscreen renderer of a fixed size with one scene loaded.
pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::RenderPipeline,
    shadow_pipeline: wgpu::RenderPipeline,
    uniforms: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    shadow_bind_group: wgpu::BindGroup,
    shadow_map: wgpu::Texture,
    shadow_region: Option<ShadowRegion>,
    /// The light direction the shadow map holds (it depends on the light and the scene, not on
    /// the view, so it is drawn once per scene and light).
    shadow_drawn: std::cell::Cell<Option<[u32; 3]>>,
    targets: [wgpu::Texture; 4],
    readback: [wgpu::Buffer; 3],
    vertices: Option<(wgpu::Buffer, u32)>,
    width: u32,
    height: u32,
    /// Bytes per row of the readback buffers (a multiple of 256).
    padded_row: u32,
    /// The adapter's name, for logs.
    pub adapter: String,
}

const COLOR: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const ID: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const DEPTH_OUT: wgpu::TextureFormat = wgpu::TextureFormat::R32Float;
const DEPTH_TEST: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// Keeps the Vulkan loader's display probing quiet on a headless machine. Mesa's implicit
/// `VK_LAYER_MESA_device_select` layer asks Wayland and X for the display's GPU and, with no
/// display, prints `error: XDG_RUNTIME_DIR is invalid or not set in the environment.` to stderr
/// (twice per instance) before a successful render, which reads as a failure. With neither
/// `WAYLAND_DISPLAY` nor `DISPLAY` set there is no display GPU to prefer, so this sets the
/// layer's documented off switch, `NODEVICE_SELECT=1`, unless the user set it. Call it at the
/// start of `main`, before any thread starts (it changes the process environment). Returns
/// whether it did, for a `-v` log line.
pub fn quiet_headless_vulkan() -> bool {
    let set = |k: &str| std::env::var_os(k).is_some_and(|v| !v.is_empty());
    if set("NODEVICE_SELECT") || set("WAYLAND_DISPLAY") || set("DISPLAY") {
        return false;
    }
    std::env::set_var("NODEVICE_SELECT", "1");
    true
}

impl Renderer {
    /// A renderer of `width x height` on the first Vulkan adapter.
    pub fn new(width: u32, height: u32) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(render_error(format!("image size {width}x{height}")));
        }
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::VULKAN,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            ..Default::default()
        }))
        .map_err(|e| {
            render_error(format!(
                "no Vulkan adapter ({e}); on a machine without a GPU install Mesa's software \
                 Vulkan (Debian: mesa-vulkan-drivers libvulkan1)"
            ))
        })?;
        let info = adapter.get_info();
        tracing::info!(
            adapter = %info.name,
            device_type = ?info.device_type,
            driver = %info.driver,
            "renderer: the first Vulkan adapter (high-performance preference)"
        );
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("graspmolmo-datagen"),
            required_features: wgpu::Features::empty(),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(render_error)?;
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("scene"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let uniform_entry = wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: None,
            entries: &[
                uniform_entry,
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Depth,
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Comparison),
                    count: None,
                },
            ],
        });
        let shadow_bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: None,
            entries: &[uniform_entry],
        });
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: None,
            bind_group_layouts: &[Some(&bgl)],
            immediate_size: 0,
        });
        let shadow_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: None,
            bind_group_layouts: &[Some(&shadow_bgl)],
            immediate_size: 0,
        });
        let attributes =
            wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x3, 3 => Uint32];
        let target = |format| {
            Some(wgpu::ColorTargetState {
                format,
                blend: None,
                write_mask: wgpu::ColorWrites::ALL,
            })
        };
        // The colour pass and the shadow pass draw the same vertices with a depth test.
        let pipeline_of = |label, layout, vs, fragment| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(label),
                layout: Some(layout),
                vertex: wgpu::VertexState {
                    module: &shader,
                    entry_point: Some(vs),
                    compilation_options: Default::default(),
                    buffers: &[Some(wgpu::VertexBufferLayout {
                        array_stride: std::mem::size_of::<Vertex>() as u64,
                        step_mode: wgpu::VertexStepMode::Vertex,
                        attributes: &attributes,
                    })],
                },
                primitive: wgpu::PrimitiveState {
                    topology: wgpu::PrimitiveTopology::TriangleList,
                    cull_mode: None,
                    ..Default::default()
                },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_TEST,
                    depth_write_enabled: Some(true),
                    depth_compare: Some(wgpu::CompareFunction::Less),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: Default::default(),
                fragment,
                multiview_mask: None,
                cache: None,
            })
        };
        let targets = [target(COLOR), target(ID), target(DEPTH_OUT)];
        let pipeline = pipeline_of(
            "scene",
            &layout,
            "vs",
            Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs"),
                compilation_options: Default::default(),
                targets: &targets,
            }),
        );
        let shadow_pipeline = pipeline_of("shadow", &shadow_layout, "vs_shadow", None);
        let uniforms = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("uniforms"),
            size: std::mem::size_of::<Uniforms>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let shadow_map = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("shadow map"),
            size: wgpu::Extent3d {
                width: SHADOW_MAP,
                height: SHADOW_MAP,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: DEPTH_TEST,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING,
            view_formats: &[],
        });
        let shadow_view = shadow_map.create_view(&Default::default());
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("shadow"),
            address_mode_u: wgpu::AddressMode::ClampToEdge,
            address_mode_v: wgpu::AddressMode::ClampToEdge,
            mag_filter: wgpu::FilterMode::Nearest,
            min_filter: wgpu::FilterMode::Nearest,
            compare: Some(wgpu::CompareFunction::LessEqual),
            ..Default::default()
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &bgl,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: uniforms.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::TextureView(&shadow_view),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: wgpu::BindingResource::Sampler(&sampler),
                },
            ],
        });
        let shadow_bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &shadow_bgl,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: uniforms.as_entire_binding(),
            }],
        });
        let texture = |format, usage| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: None,
                size: wgpu::Extent3d {
                    width,
                    height,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let out = wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC;
        let targets = [
            texture(COLOR, out),
            texture(ID, out),
            texture(DEPTH_OUT, out),
            texture(DEPTH_TEST, wgpu::TextureUsages::RENDER_ATTACHMENT),
        ];
        let padded_row = (width * 4).div_ceil(256) * 256;
        let readback = std::array::from_fn(|_| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size: padded_row as u64 * height as u64,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        });
        Ok(Self {
            device,
            queue,
            pipeline,
            shadow_pipeline,
            uniforms,
            bind_group,
            shadow_bind_group,
            shadow_map,
            shadow_region: None,
            shadow_drawn: std::cell::Cell::new(None),
            targets,
            readback,
            vertices: None,
            width,
            height,
            padded_row,
            adapter: format!("{} ({:?})", info.name, info.device_type),
        })
    }

    /// Uploads the meshes of a scene (replacing the previous one). Normals are per triangle.
    /// Geometry inside `shadows` casts and receives the directional light's shadows.
    pub fn load(&mut self, meshes: &[DrawMesh], shadows: Option<ShadowRegion>) -> Result<()> {
        self.shadow_region = shadows.filter(|r| r.radius > 0.0 && r.radius.is_finite());
        self.shadow_drawn.set(None);
        let mut vertices = Vec::new();
        for m in meshes {
            if m.colors.len() != m.triangles.len() {
                return Err(render_error(format!(
                    "mesh {}: {} colours for {} triangles",
                    m.id,
                    m.colors.len(),
                    m.triangles.len()
                )));
            }
            for (t, color) in m.triangles.iter().zip(&m.colors) {
                let c = t.map(|i| m.positions.get(i as usize).copied());
                let [Some(a), Some(b), Some(c)] = c else {
                    return Err(render_error(format!(
                        "mesh {}: triangle {t:?} indexes past {} vertices",
                        m.id,
                        m.positions.len()
                    )));
                };
                let n = crate::vec3::cross(crate::vec3::sub(b, a), crate::vec3::sub(c, a));
                let len = crate::vec3::length(n);
                if len <= 0.0 || !len.is_finite() {
                    continue;
                }
                let normal = n.map(|x| (x / len) as f32);
                for p in [a, b, c] {
                    vertices.push(Vertex {
                        pos: p.map(|x| x as f32),
                        normal,
                        color: *color,
                        id: m.id,
                    });
                }
            }
        }
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("vertices"),
            size: (std::mem::size_of::<Vertex>() * vertices.len().max(1)) as u64,
            usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.queue
            .write_buffer(&buffer, 0, bytemuck::cast_slice(&vertices));
        self.vertices = Some((buffer, vertices.len() as u32));
        Ok(())
    }

    /// Renders the loaded scene from `camera`.
    pub fn render(&self, camera: &DrawCamera, lights: &DrawLights) -> Result<Frame> {
        let t = camera.world_from_camera;
        // cam_from_world = [R^T, -R^T t], column-major for WGSL.
        let mut m = [[0f32; 4]; 4];
        for (c, col) in m.iter_mut().enumerate().take(3) {
            for (r, v) in col.iter_mut().enumerate().take(3) {
                *v = t[c][r] as f32;
            }
        }
        for r in 0..3 {
            m[3][r] = -(0..3).map(|k| t[k][r] * t[k][3]).sum::<f64>() as f32;
        }
        m[3][3] = 1.0;
        let d = crate::vec3::unit(lights.towards_light);
        // The shadow frame: w towards the light, u and v across it.
        let helper = if d[2].abs() < 0.9 {
            [0.0, 0.0, 1.0]
        } else {
            [1.0, 0.0, 0.0]
        };
        let su = crate::vec3::unit(crate::vec3::cross(helper, d));
        let sv = crate::vec3::cross(d, su);
        let f4 = |a: [f64; 3], w: f64| [a[0] as f32, a[1] as f32, a[2] as f32, w as f32];
        let (centre, radius) = self
            .shadow_region
            .map_or(([0.0; 3], 0.0), |r| (r.centre, r.radius));
        let u = Uniforms {
            shadow_u: f4(su, 0.0),
            shadow_v: f4(sv, 0.0),
            shadow_w: f4(d, 0.0),
            shadow_c: f4(centre, radius),
            cam_from_world: m,
            intr: [camera.fx, camera.fy, camera.cx, camera.cy].map(|x| x as f32),
            size: [
                self.width as f32,
                self.height as f32,
                camera.znear as f32,
                camera.zfar as f32,
            ],
            light_dir: [d[0] as f32, d[1] as f32, d[2] as f32, 0.0],
            light_rgb: [
                lights.directional[0],
                lights.directional[1],
                lights.directional[2],
                lights.camera_point,
            ],
            cam_pos: [t[0][3] as f32, t[1][3] as f32, t[2][3] as f32, 1.0],
        };
        self.queue
            .write_buffer(&self.uniforms, 0, bytemuck::bytes_of(&u));
        let views: Vec<wgpu::TextureView> = self
            .targets
            .iter()
            .map(|t| t.create_view(&Default::default()))
            .collect();
        let mut encoder = self.device.create_command_encoder(&Default::default());
        let light_key = [d[0] as f32, d[1] as f32, d[2] as f32].map(f32::to_bits);
        if self.shadow_region.is_some() && self.shadow_drawn.get() != Some(light_key) {
            self.shadow_drawn.set(Some(light_key));
            let view = self.shadow_map.create_view(&Default::default());
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("shadow"),
                color_attachments: &[],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Store,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if let Some((buffer, n)) = &self.vertices {
                pass.set_pipeline(&self.shadow_pipeline);
                pass.set_bind_group(0, &self.shadow_bind_group, &[]);
                pass.set_vertex_buffer(0, buffer.slice(..));
                pass.draw(0..*n, 0..1);
            }
        }
        {
            let attach = |view, clear| {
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
            let black = wgpu::Color::BLACK;
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("scene"),
                color_attachments: &[
                    attach(&views[0], black),
                    attach(&views[1], black),
                    attach(&views[2], black),
                ],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &views[3],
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
            if let Some((buffer, n)) = &self.vertices {
                pass.set_pipeline(&self.pipeline);
                pass.set_bind_group(0, &self.bind_group, &[]);
                pass.set_vertex_buffer(0, buffer.slice(..));
                pass.draw(0..*n, 0..1);
            }
        }
        for (texture, buffer) in self.targets.iter().zip(&self.readback) {
            encoder.copy_texture_to_buffer(
                texture.as_image_copy(),
                wgpu::TexelCopyBufferInfo {
                    buffer,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: 0,
                        bytes_per_row: Some(self.padded_row),
                        rows_per_image: Some(self.height),
                    },
                },
                wgpu::Extent3d {
                    width: self.width,
                    height: self.height,
                    depth_or_array_layers: 1,
                },
            );
        }
        self.queue.submit([encoder.finish()]);
        for b in &self.readback {
            b.slice(..).map_async(wgpu::MapMode::Read, |_| {});
        }
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(render_error)?;
        let (w, h) = (self.width as usize, self.height as usize);
        let rows = |i: usize| -> Result<Vec<[u8; 4]>> {
            let view = self.readback[i]
                .slice(..)
                .get_mapped_range()
                .map_err(render_error)?;
            let mut out = Vec::with_capacity(w * h);
            for r in 0..h {
                let row = &view[r * self.padded_row as usize..][..w * 4];
                out.extend(row.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]));
            }
            Ok(out)
        };
        let color = rows(0)?;
        let ids = rows(1)?;
        let depth = rows(2)?;
        for b in &self.readback {
            b.unmap();
        }
        Ok(Frame {
            width: w,
            height: h,
            rgb: color.iter().flat_map(|c| [c[0], c[1], c[2]]).collect(),
            depth: depth.iter().map(|c| f32::from_le_bytes(*c)).collect(),
            ids: ids.iter().map(|c| u32::from_le_bytes(*c)).collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The camera of these tests: at the origin, looking along +z, 64x48 pixels.
    fn camera() -> DrawCamera {
        DrawCamera {
            world_from_camera: [
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ],
            fx: 40.0,
            fy: 40.0,
            cx: 32.0,
            cy: 24.0,
            znear: 0.05,
            zfar: 100.0,
        }
    }

    /// A square of half side `h` at depth `z`, facing the camera.
    fn square(h: f64, z: f64, id: u32, color: [f32; 3]) -> DrawMesh {
        DrawMesh {
            positions: vec![[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            colors: vec![color; 2],
            id,
        }
    }

    /// A square facing the camera at z = 2 covering the image centre.
    #[test]
    fn a_square_in_front_of_the_camera_has_its_depth_and_id() {
        if !renderer_for_tests() {
            return;
        }
        let mut r = Renderer::new(64, 48).unwrap();
        let mesh = square(0.5, 2.0, 7, [0.5, 0.2, 0.1]);
        r.load(&[mesh], None).unwrap();
        let cam = camera();
        let lights = DrawLights {
            towards_light: [0.0, 0.0, -1.0],
            directional: [3.0, 3.0, 3.0],
            camera_point: 2.0,
        };
        let f = r.render(&cam, &lights).unwrap();
        // The square spans x in cx +- 40 * 0.25 = [22, 42) columns, rows [14, 34).
        for (v, u, inside) in [
            (24, 32, true),
            (14, 22, true),
            (33, 41, true),
            (13, 32, false),
            (24, 42, false),
            (24, 21, false),
        ] {
            let i = v * 64 + u;
            assert_eq!(f.ids[i] == 7, inside, "pixel ({u}, {v})");
            if inside {
                assert!((f.depth[i] - 2.0).abs() < 1e-6, "depth {}", f.depth[i]);
                assert!(f.rgb[3 * i] > f.rgb[3 * i + 2]);
            } else {
                assert_eq!((f.ids[i], f.depth[i]), (0, 0.0));
            }
        }
        let again = r.render(&cam, &lights).unwrap();
        assert_eq!(f, again);
    }

    /// A small square in front of a wall, lit from the camera's left: its shadow falls to the
    /// right on the wall, which is darker there than on the left.
    #[test]
    fn an_occluder_casts_its_shadow_along_the_light() {
        if !renderer_for_tests() {
            return;
        }
        let mut r = Renderer::new(64, 48).unwrap();
        let quad = |h, z, id| square(h, z, id, [0.6, 0.6, 0.6]);
        let region = ShadowRegion {
            centre: [0.0, 0.0, 2.75],
            radius: 1.5,
        };
        r.load(&[quad(2.0, 3.0, 1), quad(0.1, 2.5, 2)], Some(region))
            .unwrap();
        let cam = camera();
        let lights = DrawLights {
            towards_light: [-1.0, 0.0, -1.0],
            directional: [8.0, 8.0, 8.0],
            camera_point: 0.0,
        };
        let f = r.render(&cam, &lights).unwrap();
        // The wall at x = +0.5 (u = 32 + 40 * 0.5 / 3) is in the square's shadow, at x = -0.5
        // it is lit.
        let (shadowed, lit) = (24 * 64 + 39, 24 * 64 + 25);
        assert_eq!((f.ids[shadowed], f.ids[lit]), (1, 1));
        assert!(
            (f.rgb[3 * shadowed] as f64) < 0.6 * f.rgb[3 * lit] as f64,
            "shadowed {} lit {}",
            f.rgb[3 * shadowed],
            f.rgb[3 * lit]
        );
        // Without a shadow region both are lit alike.
        r.load(&[quad(2.0, 3.0, 1), quad(0.1, 2.5, 2)], None)
            .unwrap();
        let f = r.render(&cam, &lights).unwrap();
        assert_eq!(f.rgb[3 * shadowed], f.rgb[3 * lit]);
    }
}
