//! Where a tensor lives. Every op dispatches on the device of its inputs; ops not yet written for a
//! device return `Error::NotOnDevice` rather than silently copying.

#[derive(Clone)]
pub enum Device {
    Cpu,
    #[cfg(feature = "wgpu")]
    Wgpu(crate::wgpu::WgpuDevice),
}

impl Device {
    /// The process-wide wgpu device (see `WgpuDevice::default_device`): the adapter named by
    /// `LGAA_ADAPTER`, else the first hardware GPU, else a software one such as lavapipe.
    #[cfg(feature = "wgpu")]
    pub fn wgpu() -> crate::Result<Device> {
        Ok(Device::Wgpu(crate::wgpu::WgpuDevice::default_device()?))
    }

    /// Device-to-host reads the process has made so far (0 without wgpu): a diagnostic for
    /// counting a computation's round trips (the difference over it).
    pub fn readbacks() -> usize {
        #[cfg(feature = "wgpu")]
        return crate::wgpu::WgpuDevice::readbacks();
        #[cfg(not(feature = "wgpu"))]
        0
    }

    /// Op calls the process has run in chunks because a tensor was past the wgpu per-binding
    /// limit (0 without wgpu): a diagnostic, counted like [`Device::readbacks`].
    pub fn split_ops() -> usize {
        #[cfg(feature = "wgpu")]
        return crate::wgpu::ops::split_ops();
        #[cfg(not(feature = "wgpu"))]
        0
    }

    pub fn is_cpu(&self) -> bool {
        matches!(self, Device::Cpu)
    }

    pub fn same(&self, other: &Device) -> bool {
        match (self, other) {
            (Device::Cpu, Device::Cpu) => true,
            #[cfg(feature = "wgpu")]
            (Device::Wgpu(a), Device::Wgpu(b)) => a.same(b),
            #[cfg(feature = "wgpu")]
            _ => false,
        }
    }
}

impl std::fmt::Debug for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Device::Cpu => f.write_str("cpu"),
            #[cfg(feature = "wgpu")]
            Device::Wgpu(d) => write!(f, "wgpu:{}", d.name()),
        }
    }
}

impl std::fmt::Display for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        std::fmt::Debug::fmt(self, f)
    }
}
