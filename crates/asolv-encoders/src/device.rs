//! Where the tensors live: the CPU (burn's flex backend, with asolv's own kernels) or a GPU
//! (burn's CUDA or Vulkan backend, compiled in by the `cuda` and `vulkan` features).
//!
//! Every model takes a `burn::tensor::Device`, so the choice is made once, here. On a GPU
//! device asolv's CPU kernels step aside (they only take flex tensors) and burn's own ops run.

use std::sync::{Arc, Mutex};

use burn::tensor::{Device, Tensor};

/// The `--device` a command computes on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Compute {
    /// burn's flex backend and asolv's CPU kernels (f32, or bf16 with `--matmul bf16`).
    #[default]
    Cpu,
    /// The first NVIDIA GPU, through burn's CUDA backend (feature `cuda`).
    Cuda,
    /// The first GPU wgpu finds on Vulkan (feature `vulkan`).
    Vulkan,
}

impl Compute {
    pub const fn name(self) -> &'static str {
        match self {
            Compute::Cpu => "cpu",
            Compute::Cuda => "cuda",
            Compute::Vulkan => "vulkan",
        }
    }

    /// Whether this build can compute on it at all.
    pub const fn compiled(self) -> bool {
        match self {
            Compute::Cpu => true,
            Compute::Cuda => cfg!(feature = "cuda"),
            Compute::Vulkan => cfg!(feature = "vulkan"),
        }
    }

    /// Which of them `device` is (a device [`open`] gave).
    pub fn of(device: &Device) -> Compute {
        [Compute::Cuda, Compute::Vulkan].into_iter().find(|&c| construct(c).is_ok_and(|d| d == *device)).unwrap_or(Compute::Cpu)
    }

    /// The devices this build has, in `--device`'s spelling.
    pub fn available_in_build() -> Vec<&'static str> {
        [Compute::Cpu, Compute::Cuda, Compute::Vulkan].into_iter().filter(|c| c.compiled()).map(Compute::name).collect()
    }
}

impl std::fmt::Display for Compute {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// "cpu", "cuda" or "vulkan", as `--device` takes it.
impl std::str::FromStr for Compute {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "cpu" => Ok(Compute::Cpu),
            "cuda" => Ok(Compute::Cuda),
            "vulkan" => Ok(Compute::Vulkan),
            other => Err(format!("{other:?}: cpu, cuda or vulkan")),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error(
        "--device {0}: this asolv was built without the `{0}` feature (it has: {builds}); build one with `scripts/build-gpu.sh {0}` (docs/gpu.md)",
        builds = Compute::available_in_build().join(", ")
    )]
    NotCompiled(Compute),
    #[error("--device {device}: the device did not come up ({reason}){hint}", hint = hint(*device))]
    Unavailable { device: Compute, reason: String },
}

/// What to check when a compiled-in GPU backend finds no device.
fn hint(device: Compute) -> &'static str {
    match device {
        Compute::Cpu => "",
        Compute::Cuda => ". Check that `nvidia-smi` lists a GPU and that libcuda.so.1 (the NVIDIA driver) is on the library path; CUDA_PATH must hold nvvm/libdevice/libdevice.10.bc",
        Compute::Vulkan => ". Check that libvulkan.so.1 is on the library path and that a Vulkan driver is installed (an ICD file in /usr/share/vulkan/icd.d or /etc/vulkan/icd.d)",
    }
}

/// The device for `compute`, checked by a small computation on it: a GPU backend that finds no
/// adapter or driver fails on its first tensor, on a thread of its own, with a panic, which
/// becomes [`DeviceError::Unavailable`] carrying the backend's message.
pub fn open(compute: Compute) -> Result<Device, DeviceError> {
    let device = construct(compute)?;
    if compute != Compute::Cpu {
        probe(&device).map_err(|reason| DeviceError::Unavailable { device: compute, reason })?;
    }
    Ok(device)
}

fn construct(compute: Compute) -> Result<Device, DeviceError> {
    match compute {
        Compute::Cpu => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        Compute::Cuda => Ok(Device::cuda(0)),
        #[cfg(feature = "vulkan")]
        Compute::Vulkan => Ok(Device::vulkan(Default::default())),
        #[allow(unreachable_patterns)] // every device compiled in
        other => Err(DeviceError::NotCompiled(other)),
    }
}

/// Ok when 1 + 2 + 3 comes back as 6 from `device`; else what the backend said (its panics,
/// on any thread, while the sum was tried), or the wrong sum.
fn probe(device: &Device) -> Result<(), String> {
    probe_with(|| Tensor::<1>::from_floats([1.0, 2.0, 3.0], device).sum().into_scalar::<f32>())
}

fn probe_with(sum_one_two_three: impl FnOnce() -> f32 + std::panic::UnwindSafe) -> Result<(), String> {
    // The panic hook is the process's: one probe at a time swaps it (two at once would each
    // restore the other's, and lose messages).
    static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());
    let _only = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let said: Arc<Mutex<Vec<String>>> = Arc::default();
    let previous = std::panic::take_hook();
    let sink = Arc::clone(&said);
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let message = payload.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| payload.downcast_ref::<String>().cloned());
        sink.lock().unwrap_or_else(|e| e.into_inner()).push(message.unwrap_or_else(|| "a panic".into()));
    }));
    let sum = std::panic::catch_unwind(sum_one_two_three);
    std::panic::set_hook(previous);
    // The first message is the backend's own; later ones only say that its reply never came.
    let first = said.lock().unwrap_or_else(|e| e.into_inner()).first().map(|m| elide_long_lists(m));
    match sum {
        Ok(s) if s == 6.0 => Ok(()),
        Ok(s) => Err(format!("1 + 2 + 3 came back as {s}")),
        Err(_) => Err(first.unwrap_or_else(|| "the first computation panicked".into())),
    }
}

/// `message` with every bracketed list of over 80 characters cut to `[...]`: cudarc, missing
/// libcuda, lists the 34 file names it tried (1,100 characters) inside its one-line reason.
fn elide_long_lists(message: &str) -> String {
    let mut out = String::with_capacity(message.len());
    let mut rest = message;
    while let Some(open) = rest.find('[') {
        let Some(len) = rest[open..].find(']') else { break };
        out.push_str(&rest[..open]);
        out.push_str(if len > 80 { "[...]" } else { &rest[open..=open + len] });
        rest = &rest[open + len + 1..];
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spellings_round_trip_and_a_wrong_one_lists_the_right_ones() {
        for c in [Compute::Cpu, Compute::Cuda, Compute::Vulkan] {
            assert_eq!(c.name().parse::<Compute>().unwrap(), c);
        }
        assert_eq!("gpu".parse::<Compute>().unwrap_err(), "\"gpu\": cpu, cuda or vulkan");
    }

    #[test]
    fn the_cpu_is_flex_and_computes() {
        let device = open(Compute::Cpu).unwrap();
        assert_eq!(device, Device::flex());
        assert_eq!(Compute::of(&device), Compute::Cpu);
        probe(&device).unwrap();
    }

    #[test]
    fn a_device_not_compiled_in_says_how_to_build_it() {
        for c in [Compute::Cuda, Compute::Vulkan].into_iter().filter(|c| !c.compiled()) {
            let message = open(c).unwrap_err().to_string();
            assert!(message.contains(&format!("without the `{c}` feature")), "{message}");
            assert!(message.contains(&format!("scripts/build-gpu.sh {c}")), "{message}");
            assert!(message.contains("it has: cpu"), "{message}");
        }
    }

    #[test]
    fn a_panicking_first_computation_becomes_its_message() {
        // What a GPU backend without an adapter does, reproduced on the CPU: the panic's own
        // message comes back, not a crash.
        let reason = probe_with(|| panic!("no adapter found on the requested graphics API")).unwrap_err();
        assert_eq!(reason, "no adapter found on the requested graphics API");
        assert_eq!(probe_with(|| 5.0).unwrap_err(), "1 + 2 + 3 came back as 5");
        // The backend's panic, not the caller's that follows it; its long list of names cut.
        let names = (0..34).map(|i| format!("\"libcuda.so.{i}\"")).collect::<Vec<_>>().join(", ");
        let reason = probe_with(move || {
            let backend = std::thread::spawn(move || panic!("Unable to load \"cuda\" - searched for library names: [{names}]. Ensure [x] ..."));
            backend.join().expect("the reply never came")
        })
        .unwrap_err();
        assert_eq!(reason, "Unable to load \"cuda\" - searched for library names: [...]. Ensure [x] ...");
    }
}
