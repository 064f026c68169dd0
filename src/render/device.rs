//! Choosing the wgpu adapter and opening the device: a real GPU where there is one, Mesa's
//! software Vulkan (lavapipe) otherwise.

use super::RenderError;

/// Environment variable that picks an adapter by (case-insensitive) substring of its name, e.g.
/// `SHAPEPOSE_ADAPTER=llvmpipe` to force the software rasteriser on a machine with a GPU.
pub const ADAPTER_ENV: &str = "SHAPEPOSE_ADAPTER";

/// An open wgpu device with the adapter it came from (cloning shares the same device).
#[derive(Clone)]
pub struct GpuContext {
    /// The device that owns every buffer, texture and pipeline.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// Name, backend and type of the adapter, for logs and benchmark lines.
    pub info: wgpu::AdapterInfo,
}

/// A one-line description of an adapter: `name (backend, type)`.
pub fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}

/// How much an adapter is preferred: discrete GPUs first, software rasterisers last, and on the
/// same kind Vulkan before GL (lavapipe is faster and more complete than GL llvmpipe).
fn preference(device_type: wgpu::DeviceType, backend: wgpu::Backend) -> (u8, u8) {
    let kind = match device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    };
    let backend = match backend {
        wgpu::Backend::Vulkan => 0,
        wgpu::Backend::Metal | wgpu::Backend::Dx12 => 1,
        _ => 2,
    };
    (kind, backend)
}

/// Opens the preferred adapter (see [`ADAPTER_ENV`] to choose one by name).
pub fn open() -> Result<GpuContext, RenderError> {
    pollster::block_on(open_async())
}

async fn open_async() -> Result<GpuContext, RenderError> {
    let mut adapters = Vec::new();
    let chosen_by_env = std::env::var_os("WGPU_BACKEND").is_some();
    // Vulkan, Metal and DX12 first; GL only where none of those has an adapter (initialising GL on
    // a headless machine logs EGL errors, and GL llvmpipe is slower than lavapipe). WGPU_BACKEND,
    // where set, decides instead.
    for backends in [wgpu::Backends::PRIMARY, wgpu::Backends::GL] {
        let mut descriptor = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        if !chosen_by_env {
            descriptor.backends = backends;
        }
        adapters = wgpu::Instance::new(descriptor)
            .enumerate_adapters(wgpu::Backends::all())
            .await;
        if !adapters.is_empty() || chosen_by_env {
            break;
        }
    }
    let names: Vec<String> = adapters.iter().map(|a| describe(&a.get_info())).collect();
    tracing::debug!(?names, "found adapters");
    if let Ok(wanted) = std::env::var(ADAPTER_ENV) {
        let wanted = wanted.to_lowercase();
        adapters.retain(|a| a.get_info().name.to_lowercase().contains(&wanted));
        if adapters.is_empty() {
            return Err(RenderError::NoAdapter(format!(
                "{ADAPTER_ENV}={wanted} matches none of the adapters found: {names:?}"
            )));
        }
    }
    adapters.sort_by_key(|a| {
        let info = a.get_info();
        preference(info.device_type, info.backend)
    });
    // The preferred adapter first; where its device cannot be opened (a broken driver), the next.
    let mut failures = Vec::new();
    for adapter in adapters {
        let info = adapter.get_info();
        let opened = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("shapepose"),
                required_features: wgpu::Features::empty(),
                required_limits: wgpu::Limits::default().using_resolution(adapter.limits()),
                experimental_features: wgpu::ExperimentalFeatures::disabled(),
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            })
            .await;
        match opened {
            Ok((device, queue)) => {
                tracing::info!(adapter = %describe(&info), "opened render device");
                return Ok(GpuContext {
                    device,
                    queue,
                    info,
                });
            }
            Err(e) => {
                tracing::warn!(adapter = %describe(&info), error = %e, "cannot open device; trying the next adapter");
                failures.push(format!("{}: {e}", describe(&info)));
            }
        }
    }
    Err(RenderError::NoAdapter(if failures.is_empty() {
        "no GPU or software adapter found; on a machine without a GPU install Mesa's software \
         Vulkan driver (Debian/Ubuntu: apt-get install mesa-vulkan-drivers)"
            .into()
    } else {
        format!("no adapter could be opened: {}", failures.join("; "))
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn real_gpus_are_preferred_to_software_and_vulkan_to_gl() {
        use wgpu::{Backend, DeviceType};
        let mut adapters = [
            (DeviceType::Cpu, Backend::Gl),
            (DeviceType::Cpu, Backend::Vulkan),
            (DeviceType::IntegratedGpu, Backend::Vulkan),
            (DeviceType::DiscreteGpu, Backend::Gl),
            (DeviceType::DiscreteGpu, Backend::Vulkan),
        ];
        adapters.sort_by_key(|&(kind, backend)| preference(kind, backend));
        assert_eq!(
            adapters,
            [
                (DeviceType::DiscreteGpu, Backend::Vulkan),
                (DeviceType::DiscreteGpu, Backend::Gl),
                (DeviceType::IntegratedGpu, Backend::Vulkan),
                (DeviceType::Cpu, Backend::Vulkan),
                (DeviceType::Cpu, Backend::Gl),
            ]
        );
    }
}
