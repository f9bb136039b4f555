//! Getting a device: adapter choice, the device and queue, error capture, readbacks.
//!
//! Adapters are ranked: first those whose limits hold the tree kernels (storage buffers
//! per stage above all — Mesa's GL driver on llvmpipe offers 16, `tree.wgsl` binds 19),
//! then by type (discrete, integrated, virtual, other, software). An adapter that cannot
//! hold the tree is never picked; when none can, the error names each adapter and the
//! limit it misses.

use super::layout::tree_storage_buffers;
use super::GpuError;
use std::sync::{Arc, Mutex};

/// Which adapters a context may use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterKind {
    /// Any adapter, software (lavapipe/llvmpipe) included.
    Any,
    /// Only a hardware GPU (discrete, integrated or virtual).
    Hardware,
}

/// Workgroup storage the tree kernels declare (bytes): six `array<u32|f32, 256>`, two
/// `array<u32, 64>`, one `array<u32, 256>` and three scalars, rounded up.
const TREE_WORKGROUP_BYTES: u32 = 8 * 1024;

/// The limit an adapter misses for the tree kernels, if any.
pub fn missing_limit(limits: &wgpu::Limits) -> Option<String> {
    let need = tree_storage_buffers();
    if limits.max_storage_buffers_per_shader_stage < need {
        return Some(format!(
            "max_storage_buffers_per_shader_stage is {}, the tree kernels bind {need}",
            limits.max_storage_buffers_per_shader_stage
        ));
    }
    if limits.max_compute_invocations_per_workgroup < 256 || limits.max_compute_workgroup_size_x < 256 {
        return Some(format!(
            "max_compute_invocations_per_workgroup is {}, the tree kernels need 256",
            limits.max_compute_invocations_per_workgroup
        ));
    }
    if limits.max_compute_workgroup_storage_size < TREE_WORKGROUP_BYTES {
        return Some(format!(
            "max_compute_workgroup_storage_size is {}, the tree kernels need {TREE_WORKGROUP_BYTES}",
            limits.max_compute_workgroup_storage_size
        ));
    }
    None
}

/// Device, queue and the errors wgpu reports asynchronously.
pub struct GpuContext {
    /// The device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    pub(super) error: Arc<Mutex<Option<String>>>,
}

impl GpuContext {
    /// Opens the best adapter of the given kind (see the module docs).
    pub fn new(kind: AdapterKind) -> Result<Self, GpuError> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        let type_rank = |t: wgpu::DeviceType| match t {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Other => 3,
            wgpu::DeviceType::Cpu => 4,
        };
        let mut refused = Vec::new();
        let mut usable = Vec::new();
        for a in adapters {
            let info = a.get_info();
            let name = format!("{} ({:?}, {:?})", info.name, info.device_type, info.backend);
            let compute = a
                .get_downlevel_capabilities()
                .flags
                .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS);
            if !compute {
                refused.push(format!("{name}: no compute shaders"));
            } else if kind == AdapterKind::Hardware && info.device_type == wgpu::DeviceType::Cpu {
                refused.push(format!("{name}: a software adapter"));
            } else if let Some(why) = missing_limit(&a.limits()) {
                refused.push(format!("{name}: {why}"));
            } else {
                usable.push(a);
            }
        }
        let Some(adapter) = usable.into_iter().min_by_key(|a| type_rank(a.get_info().device_type)) else {
            let what = if kind == AdapterKind::Hardware {
                " that is a hardware GPU"
            } else {
                ""
            };
            let seen = if refused.is_empty() {
                String::from("; wgpu saw none")
            } else {
                format!("; refused: {}", refused.join("; "))
            };
            return Err(GpuError::NoAdapter(format!("{what}{seen}")));
        };
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("rats"),
            required_features: wgpu::Features::empty(),
            required_limits: wgpu::Limits {
                max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
                max_buffer_size: limits.max_buffer_size,
                max_storage_buffers_per_shader_stage: tree_storage_buffers(),
                max_compute_workgroup_storage_size: limits.max_compute_workgroup_storage_size,
                ..wgpu::Limits::downlevel_defaults()
            },
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| GpuError::Device {
            adapter: info.name.clone(),
            message: e.to_string(),
        })?;
        let error = Arc::new(Mutex::new(None));
        let sink = error.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock()
                .unwrap_or_else(|p| p.into_inner())
                .get_or_insert(e.to_string());
        }));
        let sink = error.clone();
        device.set_device_lost_callback(move |reason, msg| {
            sink.lock()
                .unwrap_or_else(|p| p.into_inner())
                .get_or_insert(format!("device lost ({reason:?}): {msg}"));
        });
        let ctx = GpuContext {
            device,
            queue,
            info,
            error,
        };
        ctx.check()?;
        Ok(ctx)
    }

    /// Adapter name and type, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) (Cpu)`.
    pub fn adapter(&self) -> String {
        format!("{} ({:?})", self.info.name, self.info.device_type)
    }

    /// True for a software adapter.
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// A dispatch error on this adapter.
    pub fn fail(&self, message: impl Into<String>) -> GpuError {
        GpuError::Dispatch {
            adapter: self.info.name.clone(),
            message: message.into(),
        }
    }

    /// The first error wgpu reported since the last check, if any.
    pub fn check(&self) -> Result<(), GpuError> {
        match self.error.lock().unwrap_or_else(|p| p.into_inner()).take() {
            Some(message) => Err(self.fail(message)),
            None => Ok(()),
        }
    }

    /// Makes the next check fail as a lost device would (for fault tests).
    pub(super) fn inject_fault(&self, message: &str) {
        self.error
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_or_insert(message.to_string());
    }

    /// Maps `slice` for reading and waits for it: the one place a readback blocks; fails on
    /// a device error (lost device, out of memory, validation) instead of returning data.
    pub fn map_read(&self, slice: &wgpu::BufferSlice) -> Result<(), GpuError> {
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| self.fail(e.to_string()))?;
        rx.recv()
            .map_err(|e| self.fail(e.to_string()))?
            .map_err(|e| self.fail(e.to_string()))?;
        self.check()
    }

    /// Reads `bytes` of `buffer` back (through `readback`, which must be large enough).
    pub fn read_back<T: bytemuck::Pod>(
        &self,
        buffer: &wgpu::Buffer,
        readback: &wgpu::Buffer,
        bytes: u64,
    ) -> Result<Vec<T>, GpuError> {
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(buffer, 0, readback, 0, bytes);
        self.queue.submit([enc.finish()]);
        let slice = readback.slice(..bytes);
        self.map_read(&slice)?;
        let out = {
            let view = slice.get_mapped_range().map_err(|e| self.fail(e.to_string()))?;
            bytemuck::cast_slice(&view).to_vec()
        };
        readback.unmap();
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_adapter_with_too_few_storage_buffers_is_refused_naming_the_limit() {
        // Mesa's GL driver on llvmpipe: 16 storage buffers per stage.
        let gl = wgpu::Limits {
            max_storage_buffers_per_shader_stage: 16,
            ..wgpu::Limits::downlevel_defaults()
        };
        let why = missing_limit(&gl).expect("refused");
        assert!(
            why.contains("max_storage_buffers_per_shader_stage is 16") && why.contains("20"),
            "{why}"
        );
        let vulkan = wgpu::Limits {
            max_storage_buffers_per_shader_stage: 32,
            ..wgpu::Limits::downlevel_defaults()
        };
        assert_eq!(missing_limit(&vulkan), None);
    }
}
