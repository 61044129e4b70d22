//! The thin plumbing between kernels and wgpu: a pipeline cache keyed by
//! module, entry point and override constants; bind groups over whole
//! buffers; and [`Dispatch`], one recorded kernel launch. A pass is a fixed
//! list of dispatches over buffers that never move, recorded once.

use crate::error::{Error, Result};
use crate::gpu::Gpu;
pub use crate::gpu::{Binding, PipelineCache};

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
        if self.workgroups.contains(&0) {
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

/// GPU timestamps around each stage of one submission: a query set with two
/// queries per stage and the buffers to resolve and read them, made once.
pub struct StageTimer {
    queries: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
    stages: u32,
}

impl StageTimer {
    /// A timer for up to `stages` stages, or `None` where the device has no
    /// timestamp queries.
    pub fn new(gpu: &Gpu, stages: u32) -> Result<Option<Self>> {
        if !gpu.has_timestamps() || stages == 0 {
            return Ok(None);
        }
        let bytes = u64::from(2 * stages) * wgpu::QUERY_SIZE as u64;
        gpu.scoped("creating a stage timer", || {
            gpu.count_buffer();
            gpu.count_buffer();
            let dev = gpu.device();
            StageTimer {
                queries: dev.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("d2vla stage timer"),
                    ty: wgpu::QueryType::Timestamp,
                    count: 2 * stages,
                }),
                resolve: dev.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("d2vla stage timer resolve"),
                    size: bytes,
                    usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: false,
                }),
                readback: dev.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("d2vla stage timer readback"),
                    size: bytes,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                }),
                stages,
            }
        })
        .map(Some)
    }

    /// Records each stage as its own compute pass with timestamps at its
    /// start and end, submits once, waits, and returns each stage's GPU time.
    pub fn run(&self, gpu: &Gpu, stages: &[Vec<&Dispatch>]) -> Result<Vec<std::time::Duration>> {
        let n = stages.len() as u32;
        if n > self.stages {
            return Err(Error::Invalid {
                op: "stage timer",
                detail: format!("{n} stages, the timer holds {}", self.stages),
            });
        }
        let commands = gpu.scoped("recording timed stages", || {
            let mut enc = gpu.device().create_command_encoder(&Default::default());
            for (i, stage) in stages.iter().enumerate() {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("d2vla timed stage"),
                    timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                        query_set: &self.queries,
                        beginning_of_pass_write_index: Some(2 * i as u32),
                        end_of_pass_write_index: Some(2 * i as u32 + 1),
                    }),
                });
                for d in stage {
                    d.record(&mut pass);
                }
            }
            enc.resolve_query_set(&self.queries, 0..2 * n, &self.resolve, 0);
            let bytes = u64::from(2 * n) * wgpu::QUERY_SIZE as u64;
            enc.copy_buffer_to_buffer(&self.resolve, 0, &self.readback, 0, bytes);
            enc.finish()
        })?;
        gpu.submit_and_wait("running timed stages", commands)?;
        let (tx, rx) = std::sync::mpsc::channel();
        let bytes = u64::from(2 * n) * wgpu::QUERY_SIZE as u64;
        self.readback
            .map_async(wgpu::MapMode::Read, ..bytes, move |r| {
                let _ = tx.send(r);
            });
        gpu.wait("reading timestamps")?;
        rx.recv()
            .map_err(|e| Error::Readback(e.to_string()))?
            .map_err(|e| Error::Readback(e.to_string()))?;
        let ticks: Vec<u64> = {
            let view = self
                .readback
                .get_mapped_range(..bytes)
                .map_err(|e| Error::Readback(e.to_string()))?;
            bytemuck::cast_slice(&view).to_vec()
        };
        self.readback.unmap();
        let period = f64::from(gpu.queue().get_timestamp_period());
        Ok(ticks
            .chunks(2)
            .map(|t| {
                std::time::Duration::from_nanos((t[1].saturating_sub(t[0]) as f64 * period) as u64)
            })
            .collect())
    }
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
            gpu.device()
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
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

/// [`dispatch`] with bindings that may be ranges of buffers (a kernel that
/// reads a buffer larger than one storage binding binds a window of it per
/// dispatch): `uniform` (if any) at binding 0, `resources` after it, in order.
pub(crate) fn dispatch_ranges<U: bytemuck::Pod>(
    gpu: &Gpu,
    label: &'static str,
    pipeline: wgpu::ComputePipeline,
    uniform: Option<&U>,
    resources: &[wgpu::BindingResource<'_>],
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
            gpu.device()
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some(label),
                    contents: bytemuck::bytes_of(u),
                    usage: wgpu::BufferUsages::UNIFORM,
                })
        });
        let mut entries = Vec::new();
        if let Some(b) = &ubuf {
            entries.push(wgpu::BindGroupEntry {
                binding: 0,
                resource: b.as_entire_binding(),
            });
        }
        let first = entries.len() as u32;
        for (i, r) in resources.iter().enumerate() {
            entries.push(wgpu::BindGroupEntry {
                binding: first + i as u32,
                resource: r.clone(),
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
