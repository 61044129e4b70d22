//! The GPU context: which adapter we run on, the device and queue, the limits
//! and features the kernels rely on, and the conversion of every wgpu failure
//! into a [`Result`].
//!
//! Adapter choice follows wgpu's own conventions: `WGPU_BACKEND` (a comma list
//! such as `vulkan` or `gl`), `WGPU_ADAPTER_NAME` (a case-insensitive
//! substring of the adapter's name) and `WGPU_POWER_PREF` (`low` or `high`).
//! Hardware adapters win over software ones; when there is no hardware
//! adapter, a software one (lavapipe on Vulkan, llvmpipe through GL) is used,
//! and [`Gpu::describe`] says which.
//!
//! An application that already owns a `wgpu::Device` hands it over with
//! [`Gpu::from_device`]; no second device is opened.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};
use crate::shader::Shader;

/// How to pick an adapter. `Default` means: any backend, any adapter,
/// hardware first. [`GpuOptions::from_env`] reads wgpu's variables.
#[derive(Clone, Debug, Default)]
pub struct GpuOptions {
    pub backends: Option<wgpu::Backends>,
    pub adapter_name: Option<String>,
    pub power: Option<wgpu::PowerPreference>,
}

impl GpuOptions {
    pub fn from_env() -> Self {
        GpuOptions {
            backends: wgpu::Backends::from_env(),
            adapter_name: std::env::var("WGPU_ADAPTER_NAME")
                .ok()
                .filter(|s| !s.is_empty()),
            power: wgpu::PowerPreference::from_env(),
        }
    }

    /// Options for one backend, keeping the rest from the environment.
    pub fn backend(backend: wgpu::Backends) -> Self {
        GpuOptions {
            backends: Some(backend),
            ..GpuOptions::from_env()
        }
    }
}

/// What an adapter is, as `d2vla info` prints it.
#[derive(Clone, Debug)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: wgpu::Backend,
    pub device_type: wgpu::DeviceType,
    pub driver: String,
    pub driver_info: String,
}

impl AdapterSummary {
    fn from_info(info: &wgpu::AdapterInfo) -> Self {
        AdapterSummary {
            name: info.name.clone(),
            backend: info.backend,
            device_type: info.device_type,
            driver: info.driver.clone(),
            driver_info: info.driver_info.clone(),
        }
    }
}

impl std::fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} ({:?}, {:?}; driver {} {})",
            self.name, self.backend, self.device_type, self.driver, self.driver_info
        )
    }
}

fn new_instance(backends: wgpu::Backends) -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = backends;
    wgpu::Instance::new(desc)
}

/// Every adapter wgpu finds on these backends (all backends when `None`).
pub fn enumerate_adapters(backends: Option<wgpu::Backends>) -> Vec<AdapterSummary> {
    let backends = backends.unwrap_or(wgpu::Backends::all());
    let instance = new_instance(backends);
    pollster::block_on(instance.enumerate_adapters(backends))
        .iter()
        .map(|a| AdapterSummary::from_info(&a.get_info()))
        .collect()
}

/// Lower is better: hardware first (the preferred kind of it first), software last.
fn adapter_rank(info: &wgpu::AdapterInfo, power: Option<wgpu::PowerPreference>) -> (u8, u8) {
    use wgpu::DeviceType as T;
    let kind = match (info.device_type, power) {
        (T::IntegratedGpu, Some(wgpu::PowerPreference::LowPower)) => 0,
        (T::DiscreteGpu, _) => 0,
        (T::IntegratedGpu, _) => 1,
        (T::VirtualGpu, _) => 2,
        (T::Other, _) => 3,
        (T::Cpu, _) => 4,
    };
    let backend = match info.backend {
        wgpu::Backend::Vulkan => 0,
        wgpu::Backend::Metal => 0,
        wgpu::Backend::Dx12 => 1,
        wgpu::Backend::Gl => 2,
        _ => 3,
    };
    (kind, backend)
}

/// Shared between the context and wgpu's callbacks.
#[derive(Default)]
struct Health {
    lost: Mutex<Option<String>>,
    uncaptured: Mutex<Option<String>>,
    /// Buffers the kernels have created on this device (tensors, uniforms,
    /// staging): a recorded pass must not add to it per call.
    buffers_created: std::sync::atomic::AtomicU64,
}

/// The device the kernels run on.
#[derive(Clone)]
pub struct Gpu {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    limits: wgpu::Limits,
    features: wgpu::Features,
    max_binding: u64,
    health: Arc<Health>,
    /// The compiled pipelines of every [`crate::Kernels`] on this device:
    /// a second engine (or a second `Kernels`) on the same device builds
    /// none of those the first one built. Kept while any clone lives.
    pipelines: Arc<PipelineCache>,
}

impl std::fmt::Debug for Gpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gpu")
            .field("adapter", &self.info.name)
            .field("backend", &self.info.backend)
            .finish()
    }
}

impl Gpu {
    /// Picks an adapter as wgpu's environment variables say, else the best one.
    pub fn new() -> Result<Self> {
        Self::with_options(&GpuOptions::from_env())
    }

    pub fn with_options(opts: &GpuOptions) -> Result<Self> {
        let backends = opts.backends.unwrap_or(wgpu::Backends::all());
        let instance = new_instance(backends);
        let adapters = pollster::block_on(instance.enumerate_adapters(backends));
        let backend_name = opts.backends.map(|b| format!("{b:?}"));
        if adapters.is_empty() {
            return Err(Error::NoAdapter {
                backend: backend_name,
                detail: "wgpu found none; on Debian, `apt-get install mesa-vulkan-drivers` \
                         provides the lavapipe software adapter"
                    .into(),
            });
        }
        let chosen = match &opts.adapter_name {
            Some(wanted) => {
                let wanted_lc = wanted.to_lowercase();
                adapters
                    .into_iter()
                    .find(|a| a.get_info().name.to_lowercase().contains(&wanted_lc))
                    .ok_or_else(|| Error::NoAdapter {
                        backend: backend_name.clone(),
                        detail: format!(
                            "none is named like WGPU_ADAPTER_NAME='{wanted}'; found: {}",
                            enumerate_adapters(Some(backends))
                                .iter()
                                .map(|a| a.name.clone())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    })?
            }
            None => adapters
                .into_iter()
                .min_by_key(|a| adapter_rank(&a.get_info(), opts.power))
                .expect("non-empty"),
        };
        Self::open(&chosen)
    }

    fn open(adapter: &wgpu::Adapter) -> Result<Self> {
        let info = adapter.get_info();
        // Request only what the kernels use: subgroups for the CPU-adapter GEMM.
        // Subgroups for the CPU-adapter kernels; timestamp queries for the
        // profiled calls' per-stage GPU times.
        let wanted = wgpu::Features::SUBGROUP | wgpu::Features::TIMESTAMP_QUERY;
        let features = adapter.features() & wanted;
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("d2vla"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::RequestDevice {
            adapter: info.name.clone(),
            reason: e.to_string(),
        })?;
        let health = Arc::new(Health::default());
        let h = health.clone();
        device.set_device_lost_callback(move |reason, msg| {
            *h.lost.lock().unwrap_or_else(|p| p.into_inner()) = Some(format!("{reason:?}: {msg}"));
        });
        let h = health.clone();
        device.on_uncaptured_error(Arc::new(move |err: wgpu::Error| {
            let mut slot = h.uncaptured.lock().unwrap_or_else(|p| p.into_inner());
            if slot.is_none() {
                *slot = Some(err.to_string());
            }
        }));
        Ok(Self::assemble(device, queue, info, health))
    }

    /// Wraps a device the application already owns. The application keeps its
    /// own error and device-lost callbacks: we never replace them, and catch
    /// the errors of our own calls with error scopes instead.
    pub fn from_device(device: wgpu::Device, queue: wgpu::Queue) -> Self {
        let info = device.adapter_info();
        Self::assemble(device, queue, info, Arc::new(Health::default()))
    }

    fn assemble(
        device: wgpu::Device,
        queue: wgpu::Queue,
        info: wgpu::AdapterInfo,
        health: Arc<Health>,
    ) -> Self {
        let limits = device.limits();
        let features = device.features();
        let max_binding = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        Gpu {
            device,
            queue,
            info,
            limits,
            features,
            max_binding,
            health,
            pipelines: Arc::default(),
        }
    }

    /// Lowers the largest storage binding the kernels will use, so tests can
    /// exercise the splitting of large tensors with small ones. Never raises it.
    pub fn with_max_binding_size(mut self, bytes: u64) -> Self {
        self.max_binding = self.max_binding.min(bytes.max(16));
        self
    }

    /// The device's pipelines, shared by every clone of this `Gpu`.
    pub(crate) fn pipelines(&self) -> &PipelineCache {
        &self.pipelines
    }

    /// Compute pipelines built on this device so far (by every `Kernels`).
    pub fn pipelines_built(&self) -> usize {
        self.pipelines.built()
    }

    /// Buffers created through this crate on this device so far.
    pub fn buffers_created(&self) -> u64 {
        self.health
            .buffers_created
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    pub(crate) fn count_buffer(&self) {
        self.health
            .buffers_created
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }

    pub fn device(&self) -> &wgpu::Device {
        &self.device
    }
    pub fn queue(&self) -> &wgpu::Queue {
        &self.queue
    }
    pub fn info(&self) -> &wgpu::AdapterInfo {
        &self.info
    }
    pub fn limits(&self) -> &wgpu::Limits {
        &self.limits
    }
    /// Whether the device takes timestamp queries (per-stage GPU times).
    pub fn has_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    pub fn features(&self) -> wgpu::Features {
        self.features
    }
    /// The largest storage binding (bytes) one tensor part may take.
    pub fn max_binding_size(&self) -> u64 {
        self.max_binding
    }
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }
    /// Subgroup operations with a fixed subgroup size, as the subgroup GEMM needs.
    pub fn subgroup_size(&self) -> Option<u32> {
        (self.features.contains(wgpu::Features::SUBGROUP)
            && self.info.subgroup_min_size == self.info.subgroup_max_size)
            .then_some(self.info.subgroup_min_size)
    }

    /// One line per fact that matters to the kernels.
    pub fn describe(&self) -> String {
        let l = &self.limits;
        format!(
            "adapter: {}\nbackend: {:?}\ndevice type: {:?}{}\ndriver: {} {}\n\
             max storage binding: {} MiB (kernels use {} MiB)\nmax buffer: {} MiB\n\
             storage buffers per stage: {}\nworkgroup storage: {} KiB\ninvocations per workgroup: {}\n\
             subgroups: {}\nshader-f16: {}\ntimestamp queries: {}",
            self.info.name,
            self.info.backend,
            self.info.device_type,
            if self.is_software() { " (software adapter)" } else { "" },
            self.info.driver,
            self.info.driver_info,
            l.max_storage_buffer_binding_size >> 20,
            self.max_binding >> 20,
            l.max_buffer_size >> 20,
            l.max_storage_buffers_per_shader_stage,
            l.max_compute_workgroup_storage_size >> 10,
            l.max_compute_invocations_per_workgroup,
            match self.subgroup_size() {
                Some(n) => format!("yes, size {n}"),
                None if self.features.contains(wgpu::Features::SUBGROUP) => format!(
                    "yes, size {}..{} (varies: not used)",
                    self.info.subgroup_min_size, self.info.subgroup_max_size
                ),
                None => "no".into(),
            },
            if self.features.contains(wgpu::Features::SHADER_F16) { "enabled" } else { "not requested" },
            if self.has_timestamps() { "yes (profiled calls time each stage on the GPU)" } else { "no (profiled calls use host clocks)" },
        )
    }

    /// An error if the device was lost or a call outside a scope failed.
    pub fn check(&self) -> Result<()> {
        if let Some(msg) = self
            .health
            .lost
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
        {
            return Err(Error::DeviceLost(msg));
        }
        if let Some(msg) = self
            .health
            .uncaptured
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
        {
            return Err(Error::Validation {
                context: "an earlier call".into(),
                message: msg,
            });
        }
        Ok(())
    }

    /// Runs `f` with wgpu's errors captured, turning them into our errors.
    pub fn scoped<T>(&self, context: &str, f: impl FnOnce() -> T) -> Result<T> {
        self.check()?;
        let internal = self.device.push_error_scope(wgpu::ErrorFilter::Internal);
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f();
        let v = pollster::block_on(validation.pop());
        let o = pollster::block_on(oom.pop());
        let i = pollster::block_on(internal.pop());
        if let Some(e) = o {
            let _ = e;
            return Err(Error::OutOfMemory {
                context: context.into(),
            });
        }
        if let Some(e) = v {
            return Err(Error::Validation {
                context: context.into(),
                message: e.to_string(),
            });
        }
        if let Some(e) = i {
            return Err(Error::Internal {
                context: context.into(),
                message: e.to_string(),
            });
        }
        self.check()?;
        Ok(out)
    }

    /// Submits recorded work and waits for it to finish.
    pub fn submit_and_wait(&self, context: &str, commands: wgpu::CommandBuffer) -> Result<()> {
        self.scoped(context, || self.queue.submit([commands]))?;
        self.wait(context)
    }

    /// Waits until the GPU is idle.
    pub fn wait(&self, context: &str) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| match e {
                wgpu::PollError::Timeout => Error::Internal {
                    context: context.into(),
                    message: "timed out waiting for the GPU".into(),
                },
                other => Error::DeviceLost(format!("{context}: {other}")),
            })?;
        self.check()
    }

    /// Destroys the device, as a driver reset would. For tests of recovery.
    pub fn destroy_device(&self) {
        self.device.destroy();
    }
}

/// What a binding of an explicit layout holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Binding {
    Uniform,
    Read,
    ReadWrite,
}

/// Compiled pipelines, built once per (module, entry, constants), and the
/// shader modules they come from, parsed and validated once per shader.
#[derive(Default)]
pub struct PipelineCache {
    map: Mutex<HashMap<String, wgpu::ComputePipeline>>,
    modules: Mutex<HashMap<&'static str, wgpu::ShaderModule>>,
}

impl PipelineCache {
    /// Pipelines built so far.
    pub fn built(&self) -> usize {
        self.map.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// A pipeline whose bind group layout wgpu derives from what the entry
    /// point uses once overrides are applied.
    pub fn get(
        &self,
        gpu: &Gpu,
        shader: &Shader,
        entry: &str,
        constants: &[(&str, f64)],
    ) -> Result<wgpu::ComputePipeline> {
        self.get_with_layout(gpu, shader, entry, constants, None)
    }

    /// A pipeline with an explicit layout (bindings 0.. in order), for
    /// entry points where overrides decide which bindings are read.
    pub fn get_with_layout(
        &self,
        gpu: &Gpu,
        shader: &Shader,
        entry: &str,
        constants: &[(&str, f64)],
        layout: Option<&[Binding]>,
    ) -> Result<wgpu::ComputePipeline> {
        if shader.needs_subgroups && !gpu.features().contains(wgpu::Features::SUBGROUP) {
            return Err(Error::Invalid {
                op: "building a pipeline",
                detail: format!(
                    "{}::{entry} needs subgroups, which this device lacks",
                    shader.name
                ),
            });
        }
        let key = format!("{}::{entry}::{constants:?}::{layout:?}", shader.name);
        let mut map = self.map.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(p) = map.get(&key) {
            return Ok(p.clone());
        }
        let module = {
            let mut modules = self.modules.lock().unwrap_or_else(|p| p.into_inner());
            match modules.get(shader.name) {
                Some(m) => m.clone(),
                None => {
                    let m =
                        gpu.scoped(&format!("building shader module {}", shader.name), || {
                            gpu.device()
                                .create_shader_module(wgpu::ShaderModuleDescriptor {
                                    label: Some(shader.name),
                                    source: wgpu::ShaderSource::Wgsl(shader.source().into()),
                                })
                        })?;
                    modules.insert(shader.name, m.clone());
                    m
                }
            }
        };
        let pipeline = gpu.scoped(&format!("building pipeline {key}"), || {
            let pipeline_layout = layout.map(|bindings| {
                let entries: Vec<_> = bindings
                    .iter()
                    .enumerate()
                    .map(|(i, b)| wgpu::BindGroupLayoutEntry {
                        binding: i as u32,
                        visibility: wgpu::ShaderStages::COMPUTE,
                        ty: wgpu::BindingType::Buffer {
                            ty: match b {
                                Binding::Uniform => wgpu::BufferBindingType::Uniform,
                                Binding::Read => {
                                    wgpu::BufferBindingType::Storage { read_only: true }
                                }
                                Binding::ReadWrite => {
                                    wgpu::BufferBindingType::Storage { read_only: false }
                                }
                            },
                            has_dynamic_offset: false,
                            min_binding_size: None,
                        },
                        count: None,
                    })
                    .collect();
                let bgl = gpu
                    .device()
                    .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                        label: Some(entry),
                        entries: &entries,
                    });
                gpu.device()
                    .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                        label: Some(entry),
                        bind_group_layouts: &[Some(&bgl)],
                        immediate_size: 0,
                    })
            });
            gpu.device()
                .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(entry),
                    layout: pipeline_layout.as_ref(),
                    module: &module,
                    entry_point: Some(entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants,
                        zero_initialize_workgroup_memory: false,
                    },
                    cache: None,
                })
        })?;
        map.insert(key, pipeline.clone());
        Ok(pipeline)
    }
}
