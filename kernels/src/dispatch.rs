//! The thin plumbing between kernels and wgpu: a pipeline cache keyed by
//! module, entry point and override constants; bind groups over whole
//! buffers; and [`Dispatch`], one recorded kernel launch. A pass is a fixed
//! list of dispatches over buffers that never move, recorded once.

use std::collections::HashMap;
use std::sync::Mutex;

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::shaders::Shader;

/// One kernel launch: pipeline, bindings and grid, ready to record.
#[derive(Debug)]
pub struct Dispatch {
    pub label: &'static str,
    pipeline: wgpu::ComputePipeline,
    bind_group: wgpu::BindGroup,
    workgroups: [u32; 3],
    /// Kept alive with the bind group that reads it.
    _uniform: Option<wgpu::Buffer>,
}

impl Dispatch {
    pub fn record(&self, pass: &mut wgpu::ComputePass<'_>) {
        if self.workgroups.iter().any(|&n| n == 0) {
            return;
        }
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups(self.workgroups[0], self.workgroups[1], self.workgroups[2]);
    }

    pub fn workgroups(&self) -> [u32; 3] {
        self.workgroups
    }
}

/// Records the dispatches, in order, into one compute pass.
pub fn record_all(encoder: &mut wgpu::CommandEncoder, dispatches: &[&Dispatch]) {
    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
        label: Some("d2vla"),
        timestamp_writes: None,
    });
    for d in dispatches {
        d.record(&mut pass);
    }
}

/// Records, submits and waits for the dispatches: for tests, benches and one-off work.
pub fn run(gpu: &Gpu, dispatches: &[&Dispatch]) -> Result<()> {
    let commands = gpu.scoped("recording kernels", || {
        let mut enc = gpu.device().create_command_encoder(&Default::default());
        record_all(&mut enc, dispatches);
        enc.finish()
    })?;
    gpu.submit_and_wait("running kernels", commands)
}

/// Splits a 1-D workgroup count over x and y so neither exceeds the limit.
pub fn grid_1d(gpu: &Gpu, groups: u32) -> [u32; 3] {
    let max = gpu.limits().max_compute_workgroups_per_dimension.max(1);
    if groups <= max {
        [groups, 1, 1]
    } else {
        [max, groups.div_ceil(max), 1]
    }
}

/// What a binding of an explicit layout holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Binding {
    Uniform,
    Read,
    ReadWrite,
}

/// Compiled pipelines, built once per (module, entry, constants).
#[derive(Default)]
pub struct PipelineCache {
    map: Mutex<HashMap<String, wgpu::ComputePipeline>>,
}

impl PipelineCache {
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
                detail: format!("{}::{entry} needs subgroups, which this device lacks", shader.name),
            });
        }
        let key = format!("{}::{entry}::{constants:?}::{layout:?}", shader.name);
        let mut map = self.map.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(p) = map.get(&key) {
            return Ok(p.clone());
        }
        let pipeline = gpu.scoped(&format!("building pipeline {key}"), || {
            let module = gpu.device().create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(shader.name),
                source: wgpu::ShaderSource::Wgsl(shader.source().into()),
            });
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
                                Binding::Read => wgpu::BufferBindingType::Storage { read_only: true },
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
                let bgl = gpu.device().create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                    label: Some(entry),
                    entries: &entries,
                });
                gpu.device().create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                    label: Some(entry),
                    bind_group_layouts: &[Some(&bgl)],
                    immediate_size: 0,
                })
            });
            gpu.device().create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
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

/// Builds a dispatch binding `uniform` (if any) at binding 0 and `buffers` at
/// the following bindings, in order.
pub fn dispatch<U: bytemuck::Pod>(
    gpu: &Gpu,
    label: &'static str,
    pipeline: wgpu::ComputePipeline,
    uniform: Option<&U>,
    buffers: &[&wgpu::Buffer],
    workgroups: [u32; 3],
) -> Result<Dispatch> {
    let max = gpu.limits().max_compute_workgroups_per_dimension;
    if workgroups.iter().any(|&n| n > max) {
        return Err(Error::Invalid {
            op: label,
            detail: format!("grid {workgroups:?} exceeds {max} workgroups per dimension"),
        });
    }
    gpu.scoped(label, || {
        let ubuf = uniform.map(|u| {
            use wgpu::util::DeviceExt;
            gpu.count_buffer();
            gpu.device().create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytemuck::bytes_of(u),
                usage: wgpu::BufferUsages::UNIFORM,
            })
        });
        let mut entries = Vec::new();
        let first = if let Some(b) = &ubuf {
            entries.push(wgpu::BindGroupEntry {
                binding: 0,
                resource: b.as_entire_binding(),
            });
            1
        } else {
            0
        };
        for (i, b) in buffers.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: first + i as u32,
                resource: b.as_entire_binding(),
            });
        }
        let bind_group = gpu.device().create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        });
        Dispatch {
            label,
            pipeline,
            bind_group,
            workgroups,
            _uniform: ubuf,
        }
    })
}
